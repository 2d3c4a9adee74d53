"""PiH checkpoints: the typed config, the weights (free-move anchors included) and, for
training checkpoints, the optimiser and scheduler state. Writes are atomic."""

from __future__ import annotations

import pickle
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pih.config import from_dict, to_dict
from pih.errors import CheckpointError, PiHError
from pih.model import VARIANTS, ModelConfig, PiH
from pih.paths import atomic_write

FORMAT = "pih-checkpoint"
VERSION = 1
BUNDLED = {"full": "pih_full.pt", "road_only": "pih_road_only.pt"}


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run; saved in every checkpoint."""

    variant: str = "full"
    model: ModelConfig = field(default_factory=ModelConfig)
    steps: int = 20000
    batch_size: int = 64  # per process
    lr: float = 5e-4
    min_lr: float = 1e-5
    grad_clip: float = 5.0
    seed: int = 0
    map_drop_augment: float = 0.0  # share of samples read from a map-dropped copy of the cache
    mix_share: float = 0.0  # share of samples drawn at random from a second (mix) cache
    mirror_prob: float = 0.0  # share of samples mirrored left-right (driving side flips too)
    init_checkpoint: str = ""  # fine-tune: start from these weights and free-move anchors
    val_every: int = 1000
    val_scenes: int = 500
    checkpoint_every: int = 500


def bundled_checkpoint(variant: str = "full") -> Path:
    """Path of a checkpoint shipped inside the package."""
    if variant not in BUNDLED:
        raise CheckpointError(f"no bundled checkpoint for variant {variant!r} (have {sorted(BUNDLED)})")
    return Path(str(resources.files("pih") / "checkpoints" / BUNDLED[variant]))


def _plain(x: Any) -> Any:
    """``x`` with numpy scalars / arrays turned into Python numbers / lists, so that the payload
    holds only what ``torch.load(weights_only=True)`` accepts (tensors and plain containers)."""
    if isinstance(x, torch.Tensor):
        return x
    if isinstance(x, dict):
        return {_plain(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x] if isinstance(x, list) else tuple(_plain(v) for v in x)
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x


def save_checkpoint(
    path: Path | str,
    model: PiH,
    train_cfg: TrainConfig,
    step: int,
    history: list[dict],
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any = None,
    extra: dict | None = None,
) -> None:
    """Write atomically (:func:`pih.paths.atomic_write`): a temporary file beside it, then os.replace.

    Everything is stored as tensors and plain containers (see :func:`_plain`), so the file loads
    with ``weights_only=True``. A failed or interrupted write removes its temporary file; stale
    ones left by a killed process (older than an hour) are removed by the next save.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "variant": train_cfg.variant,
        "train_config": to_dict(train_cfg),
        "state_dict": model.state_dict(),
        "step": int(step),
        "history": history,
        "extra": extra or {},
    }
    if optimizer is not None:
        payload["optimizer"] = optimizer.state_dict()
    if scheduler is not None:
        payload["scheduler"] = scheduler.state_dict()
    payload = _plain(payload)
    atomic_write(path, lambda tmp: torch.save(payload, tmp))


def read_checkpoint(path: Path | str) -> dict:
    """The raw payload, with one-line errors for missing, corrupt or foreign files."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file is missing")
    try:
        # weights_only: unpickling a checkpoint must never run code from the file (a crafted
        # __reduce__ would otherwise run at load time).
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        refused = _refused_global(str(e))
        if refused:  # a pickle that asks for a class or function: refused, never called
            raise CheckpointError(
                f"{path}: refusing to load: the checkpoint holds Python objects beyond tensors "
                f"and plain containers ({refused})"
            ) from None
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({e.__class__.__name__})") from None
    except Exception as e:  # torch raises many types for corrupt files
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({e.__class__.__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a PiH checkpoint (no '{FORMAT}' format tag)")
    if payload.get("version") != VERSION:
        raise CheckpointError(
            f"{path}: PiH checkpoint version {payload.get('version')} is not supported (need {VERSION})"
        )
    return payload


def _refused_global(msg: str) -> str:
    """The class or function a weights-only load refused, from torch's (long) message; "" when
    the message is about something else (a corrupt file)."""
    m = re.search(r"GLOBAL ([\w.]+)", msg)
    return f"it asks for {m.group(1)}" if m else ""


def load_model(path: Path | str) -> tuple[PiH, TrainConfig, dict]:
    """(model in eval mode, its TrainConfig, the payload) of a checkpoint."""
    payload = read_checkpoint(path)
    try:
        cfg = from_dict(TrainConfig, payload["train_config"])
        state = payload["state_dict"]
        model = PiH(cfg.model, state["free_move_anchors"])
        model.load_state_dict(state)
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: checkpoint does not match the PiH model ({str(e).splitlines()[0]})") from None
    model.eval()
    return model, cfg, payload


def variant_config(name: str, base: ModelConfig | None = None) -> ModelConfig:
    """The ModelConfig of a named variant (see model.VARIANTS)."""
    import dataclasses

    if name not in VARIANTS:
        raise PiHError(f"unknown variant {name!r}; choose one of {', '.join(VARIANTS)}")
    return dataclasses.replace(base or ModelConfig(), **VARIANTS[name])
