"""The scene nodes of one tab, layer by layer: each layer's nodes are redrawn only when the
view fields its drawer reads changed (viewer.layers), and a node whose spec is unchanged is left
alone, so an edit sends only what changed.

Node names form a tree (``/map/lanes``, ``/pih/lateral/paths``, ...): the registry's
``Layer.node``. Not thread-safe by itself: the session calls :meth:`LayerCanvas.draw` with its
draw lock held, inside ``client.atomic()``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from viewer.draw import NodeSpec
from viewer.layers import LAYERS, layer_key, layer_specs


def same_spec(a: NodeSpec | None, b: NodeSpec) -> bool:
    """True if ``a`` and ``b`` would draw the same node (arrays compared by value)."""
    if a is None or a.kind != b.kind or a.args.keys() != b.args.keys():
        return False
    for k, v in a.args.items():
        w = b.args[k]
        if isinstance(v, np.ndarray) or isinstance(w, np.ndarray):
            if not (
                isinstance(v, np.ndarray)
                and isinstance(w, np.ndarray)
                and v.shape == w.shape
                and v.dtype == w.dtype
                and np.array_equal(v, w)
            ):
                return False
        elif v != w:
            return False
    return True


class LayerCanvas:
    """The nodes one tab shows on ``scene`` (its ``client.scene``): ``nodes`` maps names to handles."""

    def __init__(self, scene) -> None:
        self.scene = scene
        self.nodes: dict[str, Any] = {}
        self._specs: dict[str, NodeSpec] = {}
        self._layer_nodes: dict[str, list[str]] = {}
        self._layer_keys: dict[str, Any] = {}

    def draw(self, view: dict) -> None:
        """Redraw each layer whose inputs changed; remove the nodes of layers switched off
        (``view["layers"]``: key -> on)."""
        for layer in (lay.key for lay in LAYERS):
            if not view["layers"][layer]:
                self.remove_layer(layer)
                continue
            key = layer_key(layer, view)
            if self._layer_keys.get(layer) == key and layer in self._layer_nodes:
                continue
            specs = layer_specs(layer, view)
            names = [sp.name for sp in specs]
            for old in self._layer_nodes.get(layer, []):
                if old not in names:
                    self._remove_node(old)
            for sp in specs:
                self._add_node(sp)
            self._layer_nodes[layer] = names
            self._layer_keys[layer] = key

    def remove_layer(self, layer: str) -> None:
        for name in self._layer_nodes.pop(layer, []):
            self._remove_node(name)
        self._layer_keys.pop(layer, None)

    def _remove_node(self, name: str) -> None:
        self._specs.pop(name, None)
        h = self.nodes.pop(name, None)
        if h is not None:
            try:
                h.remove()
            except Exception:  # noqa: BLE001 - already gone with its parent
                pass

    def _add_node(self, s: NodeSpec) -> None:
        """Add (or replace) one node; a node whose spec is unchanged is left alone."""
        old = self._specs.get(s.name)
        if s.name in self.nodes and same_spec(old, s):
            return
        if s.kind == "label" and old is not None and old.kind == "label" and s.name in self.nodes:
            # Cheaper than a new node: only text / position change (score labels on every edit).
            h = self.nodes[s.name]
            if old.args["text"] != s.args["text"]:
                h.text = s.args["text"]
            if old.args["position"] != s.args["position"]:
                h.position = s.args["position"]
            if all(old.args[k] == s.args[k] for k in s.args if k not in ("text", "position")):
                self._specs[s.name] = s
                return
        self._specs[s.name] = s
        sc = self.scene
        a = dict(s.args)
        if s.kind == "segments":
            h = sc.add_line_segments(s.name, a.pop("points"), a.pop("colors"), **a)
        elif s.kind == "points":
            h = sc.add_point_cloud(s.name, a.pop("points"), a.pop("colors"), **a)
        elif s.kind == "mesh":
            h = sc.add_mesh_simple(s.name, a.pop("vertices"), a.pop("faces"), **a)
        elif s.kind == "label":
            h = sc.add_label(s.name, a.pop("text"), **a)
        else:
            raise ValueError(f"unknown node kind {s.kind}")
        self.nodes[s.name] = h
