"""Reusable network blocks: one block per idea, used by every encoder and predictor."""

from pih.layers.context_gating import MCG, ContextGating, masked_softmax
from pih.layers.cross import CrossNetwork
from pih.layers.mlp import MLP
from pih.layers.polyline import PATH_SCALE_M, PointSetEncoder, PolylineEncoder, waypoint_inputs

__all__ = [
    "MLP",
    "ContextGating",
    "MCG",
    "masked_softmax",
    "CrossNetwork",
    "PolylineEncoder",
    "PointSetEncoder",
    "waypoint_inputs",
    "PATH_SCALE_M",
]
