"""PiH: Planning-inspired Hierarchical trajectory prediction, with a visual debugging app."""

__version__ = "0.1.0"
