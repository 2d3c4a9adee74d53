"""The viewer's drawer of each layer of the registry (``pih.display.LAYERS``), by key.

A drawer turns the session's view (a dict: ``drawing``, ``dropped``, ``frame``, ``target``,
``stages``, ``cmp_stages``, ...) into node specs; ``reads`` names the view fields it depends on,
so the session redraws a layer only when one of them changed. The recorder attaches its
loggers to the same keys in ``pih/record.py``; a test checks that no layer lacks either.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from pih.display import LAYER, LAYERS, Layer
from viewer import draw
from viewer.draw import NodeSpec

__all__ = ["DRAWERS", "Drawer", "LAYERS", "Layer", "drawer", "layer_key", "layer_specs"]

#: View fields that hold a prediction: compared by identity (a new prediction is a new object).
_BY_IDENTITY = frozenset({"prediction", "compare_prediction"})


@dataclass(frozen=True)
class Drawer:
    """How the viewer draws one layer: ``draw(view) -> [NodeSpec]``, redrawn when ``reads`` change."""

    layer: Layer
    draw: Callable[[dict], list[NodeSpec]]
    reads: tuple[str, ...]


DRAWERS: dict[str, Drawer] = {}


def drawer(key: str, *reads: str) -> Callable:
    """Register the decorated ``fn(view) -> [NodeSpec]`` as the drawer of layer ``key``."""

    def register(fn: Callable[[dict], list[NodeSpec]]) -> Callable[[dict], list[NodeSpec]]:
        if key not in LAYER:
            raise KeyError(f"drawer for {key!r}, which is not a layer of pih.display.LAYERS")
        if key in DRAWERS:
            raise KeyError(f"layer {key!r} has two drawers")
        DRAWERS[key] = Drawer(LAYER[key], fn, tuple(reads))
        return fn

    return register


def layer_key(key: str, view: dict) -> tuple:
    """What layer ``key`` was drawn from: equal keys mean the drawn nodes are still right."""
    return tuple(id(view.get(r)) if r in _BY_IDENTITY else view.get(r) for r in DRAWERS[key].reads)


def layer_specs(key: str, view: dict) -> list[NodeSpec]:
    """The nodes of layer ``key`` for ``view`` (none before a scene, or before a prediction
    for a layer of a model stage)."""
    if view.get("drawing") is None:
        return []
    d = DRAWERS[key]
    if d.layer.from_prediction and view.get("stages") is None:
        return []
    return d.draw(view)


# ------------------------------------------------------------------------------ the scene


@drawer("lanes", "index", "dropped")
def _lanes(v: dict) -> list[NodeSpec]:
    return v["drawing"].lanes(v["dropped"])


@drawer("lane_ids", "index", "dropped")
def _lane_ids(v: dict) -> list[NodeSpec]:
    d = v["drawing"]
    return d.lane_ids(v["dropped"], d.view_box()[0])


@drawer("drivable", "index")
def _drivable(v: dict) -> list[NodeSpec]:
    return v["drawing"].drivable_nodes()


@drawer("crosswalks", "index")
def _crosswalks(v: dict) -> list[NodeSpec]:
    return v["drawing"].crosswalk_nodes()


@drawer("agents", "index", "frame", "target")
def _agents(v: dict) -> list[NodeSpec]:
    return v["drawing"].agent_nodes(v.get("frame"), v.get("target"))


@drawer("history", "index", "frame", "target")
def _history(v: dict) -> list[NodeSpec]:
    return v["drawing"].history_nodes(v.get("frame"), v.get("target"))


@drawer("future_gt", "index", "frame", "target")
def _future_gt(v: dict) -> list[NodeSpec]:
    return v["drawing"].future_nodes(v.get("frame"), v.get("target"))


# ------------------------------------------------------------------------------ the model's stages


@drawer("road_anchors", "prediction")
def _road_anchors(v: dict) -> list[NodeSpec]:
    return draw.road_anchor_nodes(v["stages"], v["drawing"].origin)


@drawer("free_anchors", "prediction")
def _free_anchors(v: dict) -> list[NodeSpec]:
    return draw.free_anchor_nodes(v["stages"], v["drawing"].origin)


@drawer("paths", "prediction")
def _paths(v: dict) -> list[NodeSpec]:
    return draw.path_nodes(v["stages"], v["drawing"].origin)


@drawer("goals", "prediction")
def _goals(v: dict) -> list[NodeSpec]:
    return draw.goal_nodes(v["stages"], v["drawing"].origin)


@drawer("decoded", "prediction")
def _decoded(v: dict) -> list[NodeSpec]:
    return draw.decoded_nodes(v["stages"], v["drawing"].origin)


@drawer("final", "prediction", "compare_prediction")
def _final(v: dict) -> list[NodeSpec]:
    g, gc, o = v["stages"], v.get("cmp_stages"), v["drawing"].origin
    out = draw.final_nodes(g, o, tag="PiH " if gc is not None else "")
    if gc is not None:
        out += draw.final_nodes(gc, o, root="/compare/prediction", color=draw.COMPARE, tag="road ", z=draw.Z["compare"])
    return out


def missing() -> list[str]:
    """Keys of registered layers without a drawer (a test keeps this empty)."""
    return [lay.key for lay in LAYERS if lay.key not in DRAWERS]
