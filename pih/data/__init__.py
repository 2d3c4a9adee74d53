"""Dataset readers. One interface over every format: :func:`find_scenes`, :func:`read_scene`,
:func:`detect_format` (the registry lives in :mod:`pih.data.formats`)."""

from __future__ import annotations


def find_scenes(root):
    """Every scene source of every format at or below ``root`` (sorted)."""
    from pih.data.formats import find_scenes as _find

    return _find(root)


def read_scene(path):
    """Read the scene at ``path`` (format detected; ``scene.extras["format"]`` names it)."""
    from pih.data.formats import read_scene as _read

    return _read(path)


def detect_format(path) -> str:
    """The name of the format of the scene source ``path``."""
    from pih.data.formats import detect_format as _detect

    return _detect(path)


__all__ = ["find_scenes", "read_scene", "detect_format"]
