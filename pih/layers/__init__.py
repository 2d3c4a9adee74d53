"""Reusable network blocks: one block per idea, used by every encoder and predictor."""

from pih.layers.context_gating import MCG, ContextGating, masked_max
from pih.layers.cross import CrossNetwork
from pih.layers.mlp import MLP
from pih.layers.polyline import PointSetEncoder, PolylineEncoder

__all__ = ["MLP", "ContextGating", "MCG", "masked_max", "CrossNetwork", "PolylineEncoder", "PointSetEncoder"]
