"""The one predictor entry point: Scene + checkpoint -> PiHOutput (eval, viewer, recorder, bench).

It also maps agent-frame outputs back to the world frame for drawing.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from pih.checkpoint import TrainConfig, bundled_checkpoint, load_model
from pih.features import SceneFeatures, collate, scene_features
from pih.model import PiH, PiHOutput
from pih.runtime import tune_allocator
from pih.scene import Scene


@dataclass(frozen=True)
class SelectorSettings:
    """Trajectory selector sizes: L̄ paths, M̄ goals per path, K final modes."""

    num_paths: int = 6
    num_goals: int = 8
    num_modes: int = 6


@dataclass
class Prediction:
    """One scene's prediction: its features, the model's output (batch of 1) and stage timings."""

    scene: Scene
    features: SceneFeatures
    output: PiHOutput
    timings_ms: dict[str, float] = field(default_factory=dict)

    def to_world(self, xy_agent: np.ndarray) -> np.ndarray:
        """Points [..., 2] from the focal agent frame to the world frame."""
        return self.features.frame.world_from_agent(xy_agent)

    def world_trajectories(self) -> np.ndarray:
        """[K, F, 2] final trajectories in the world frame."""
        return self.to_world(self.output.trajectories[0].numpy())


class Predictor:
    """A loaded PiH model with its config; thread-safe for inference (no state is mutated)."""

    def __init__(self, model: PiH, train_cfg: TrainConfig, name: str = "") -> None:
        tune_allocator()
        self.model = model.eval()
        self.train_cfg = train_cfg
        self.name = name or train_cfg.variant
        self.checkpoint: Path | None = None  # the file it was loaded from (results cache keys hash it)

    @classmethod
    def from_checkpoint(cls, path: Path | str | None = None, variant: str = "full") -> Predictor:
        """Load ``path``, or the bundled checkpoint of ``variant`` when no path is given."""
        ckpt = Path(path) if path is not None else bundled_checkpoint(variant)
        model, cfg, _ = load_model(ckpt)
        pred = cls(model, cfg, name=cfg.variant)
        pred.checkpoint = ckpt
        return pred

    @property
    def feature_config(self):
        return self.train_cfg.model.features

    def features(self, scene: Scene, with_future: bool = True) -> SceneFeatures:
        return scene_features(scene, self.feature_config, with_future=with_future)

    def run(
        self, features: list[SceneFeatures], sel: SelectorSettings = SelectorSettings(), timings: dict | None = None
    ) -> PiHOutput:
        """The network and selector on a list of featurised scenes (one batch)."""
        batch = collate(features)
        with torch.inference_mode():
            return self.model(batch, sel.num_paths, sel.num_goals, sel.num_modes, timings=timings)

    def predict(self, scene: Scene, sel: SelectorSettings = SelectorSettings(), with_future: bool = True) -> Prediction:
        """Featurise and predict one scene, timing each stage (milliseconds). ``with_future``
        False: no ground truth is read (for a target without a full future; no metrics)."""
        t0 = time.perf_counter()
        f = self.features(scene, with_future=with_future)
        t1 = time.perf_counter()
        timings: dict[str, float] = {}
        out = self.run([f], sel, timings)
        t2 = time.perf_counter()
        selector_ms = timings.get("selector_ms", 0.0)
        return Prediction(
            scene=scene,
            features=f,
            output=out,
            timings_ms={
                "features": (t1 - t0) * 1e3,
                "network": (t2 - t1) * 1e3 - selector_ms,
                "selector": selector_ms,
                "total": (t2 - t0) * 1e3,
            },
        )
