"""Training: Adam + cosine schedule on a feature cache, one process or many through torchrun.

Data order is a pure function of (seed, step): epoch e uses permutation rng(seed, e) of the
cache and global step s takes the next world_size * batch_size indices, rank r its slice. So
``--resume`` continues exactly from the saved step with the saved optimiser and scheduler
states, and every rank of a distributed run sees different samples of the same order.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from pih.anchors import fit_free_move_anchors
from pih.cache import FeatureCache, free_move_paths, load_cache
from pih.checkpoint import TrainConfig, read_checkpoint, save_checkpoint
from pih.config import from_dict
from pih.errors import PiHError
from pih.features import BATCH_FIELDS, PiHBatch, batch_from_arrays
from pih.metrics import MetricAccumulator
from pih.model import PiH


def step_indices(num_samples: int, step: int, batch_size: int, world_size: int, rank: int, seed: int) -> np.ndarray:
    """Indices of rank ``rank``'s batch at global ``step`` (drop-last epochs of the cache)."""
    g = batch_size * world_size
    per_epoch = num_samples // g
    if per_epoch == 0:
        raise PiHError(f"cache holds {num_samples} scenes, fewer than one global batch of {g}")
    epoch, k = divmod(step, per_epoch)
    perm = np.random.default_rng([seed, epoch]).permutation(num_samples)
    start = k * g + rank * batch_size
    return np.sort(perm[start : start + batch_size])  # sorted: faster memory-mapped reads


def evaluate_cache(model: PiH, cache: FeatureCache, limit: int, batch_size: int = 128) -> dict:
    """K=6 / K=1 metrics of the model on the first ``limit`` scenes of a cache."""
    acc = MetricAccumulator()
    n = min(limit, cache.num_scenes)
    model.eval()
    with torch.inference_mode():
        for start in range(0, n, batch_size):
            idx = slice(start, min(n, start + batch_size))
            batch = batch_from_arrays(cache.arrays, idx)
            out = model(batch)
            acc.add(
                out.trajectories.numpy(),
                out.scores.numpy(),
                out.trajectory_valid.numpy(),
                batch.future_xy.numpy(),
                batch.future_valid.numpy(),
            )
    model.train()
    return acc.summary()


def _dist_env() -> tuple[int, int, int]:
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


@dataclass
class TrainResult:
    """The weights-only checkpoint (None if the run stopped early), the step reached, the model."""

    checkpoint: Path | None
    step: int
    model: PiH


def mixed_batch(
    cache: FeatureCache,
    augment: FeatureCache | None,
    share: float,
    idx: np.ndarray,
    step: int,
    seed: int,
    mix: FeatureCache | None = None,
    mix_share: float = 0.0,
    mirror_prob: float = 0.0,
) -> PiHBatch:
    """The batch of ``idx``; with an augmentation cache, each sample comes from it with
    probability ``share``; with a mix cache, each sample is replaced by a random sample of it with
    probability ``mix_share``; then each is mirrored with probability ``mirror_prob``. All draws
    come from rng(seed, step), so resumed runs see the same batches."""
    batch = batch_from_arrays(cache.arrays, idx)
    rng = np.random.default_rng([seed, step, 1])
    if augment is not None and share > 0:
        take = rng.random(len(idx)) < share
        if take.any():
            _put(batch, np.flatnonzero(take), batch_from_arrays(augment.arrays, idx[take]))
    if mix is not None and mix_share > 0:
        take = rng.random(len(idx)) < mix_share
        if take.any():
            other = np.sort(rng.integers(0, mix.num_scenes, int(take.sum())))
            _put(batch, np.flatnonzero(take), batch_from_arrays(mix.arrays, other))
    if mirror_prob > 0:
        flip = rng.random(len(idx)) < mirror_prob
        if flip.any():
            mirror_batch(batch, torch.from_numpy(flip))
    return batch


def _put(batch: PiHBatch, rows: np.ndarray, other: PiHBatch) -> None:
    r = torch.from_numpy(rows)
    for name in BATCH_FIELDS:
        getattr(batch, name)[r] = getattr(other, name)


def mirror_batch(batch: PiHBatch, flip: torch.Tensor) -> None:
    """Mirror the samples where ``flip`` [B] is True about the agent's heading axis (y -> -y), in
    place: agents, lanes (left and right turns swap), candidate paths and ground truth. A
    right-hand-traffic scene becomes a left-hand-traffic one."""
    from pih.features import AGENT_INDEX, ROAD_INDEX

    f = flip.view(-1, 1)
    for name in ("y", "vy", "ay", "sin_yaw"):
        i = AGENT_INDEX[name]
        batch.x_tar[..., i] = torch.where(f, -batch.x_tar[..., i], batch.x_tar[..., i])  # [B, T]
        batch.x_obs[..., i] = torch.where(f.unsqueeze(-1), -batch.x_obs[..., i], batch.x_obs[..., i])  # [B, P, T]
    fr = flip.view(-1, 1, 1)
    for name in ("y", "dir_y"):
        i = ROAD_INDEX[name]
        batch.x_road[..., i] = torch.where(fr, -batch.x_road[..., i], batch.x_road[..., i])
    left, right = ROAD_INDEX["turn_left"], ROAD_INDEX["turn_right"]
    l_val, r_val = batch.x_road[..., left].clone(), batch.x_road[..., right].clone()
    batch.x_road[..., left] = torch.where(fr, r_val, l_val)
    batch.x_road[..., right] = torch.where(fr, l_val, r_val)
    sign = torch.where(flip, -1.0, 1.0)
    batch.road_paths[..., 1] *= sign.view(-1, 1, 1)
    batch.future_xy[..., 1] *= sign.view(-1, 1)
    batch.gt_path[..., 1] *= sign.view(-1, 1)


class ConcatArray:
    """Rows of several [S_i, ...] arrays seen as one [sum S_i, ...] array (no copy)."""

    def __init__(self, parts: list[np.ndarray]) -> None:
        self.parts = parts
        self.offsets = np.cumsum([0] + [len(p) for p in parts])
        self.shape = (int(self.offsets[-1]),) + tuple(parts[0].shape[1:])
        self.dtype = parts[0].dtype

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, index):
        rows = np.arange(len(self))[index] if isinstance(index, slice) else np.asarray(index)
        part = np.searchsorted(self.offsets, rows, side="right") - 1
        out = np.empty((len(rows),) + self.shape[1:], dtype=self.dtype)
        for k in np.unique(part):
            sel = part == k
            out[sel] = self.parts[k][rows[sel] - self.offsets[k]]
        return out

    def __array__(self, dtype=None, copy=None):
        out = np.concatenate([np.asarray(p) for p in self.parts])
        return out if dtype is None else out.astype(dtype)


def load_caches(paths: list[Path]) -> FeatureCache:
    """One FeatureCache over several caches of the same FeatureConfig (rows concatenated)."""
    caches = [load_cache(p) for p in paths]
    if len(caches) == 1:
        return caches[0]
    cfg = caches[0].feature_config
    for p, c in zip(paths, caches):
        if c.feature_config != cfg:
            raise PiHError(f"{p}: cache was built with another FeatureConfig than {paths[0]}")
    arrays = {n: ConcatArray([c.arrays[n] for c in caches]) for n in BATCH_FIELDS}
    return FeatureCache(
        path=Path(paths[0]),
        arrays=arrays,  # type: ignore[arg-type]
        feature_config=cfg,
        scenario_ids=sum((c.scenario_ids for c in caches), []),
        behaviours=sum((c.behaviours for c in caches), []),
    )


def train(
    cfg: TrainConfig,
    train_cache_path: Path | list[Path],
    out_dir: Path,
    val_cache_path: Path | None = None,
    resume: bool = False,
    progress: bool = True,
    threads: int | None = None,
    stop_at: int | None = None,
    augment_cache_path: Path | list[Path] | None = None,
    mix_cache_path: Path | list[Path] | None = None,
) -> TrainResult:
    """Train a model; the final weights-only checkpoint is ``out_dir/model.pt``.

    ``out_dir/last.pt`` holds the full training state (optimiser, scheduler) for --resume.
    ``stop_at`` ends this run early at that step (after saving last.pt), to be resumed later.
    ``augment_cache_path``: a map-dropped cache of the same scenes (``pih cache --max-drop-rate``;
    one per training cache, in the same order), read for a ``cfg.map_drop_augment`` share of the samples.
    Several training caches are read as
    one. ``mix_cache_path``: cache(s) drawn at random for a ``cfg.mix_share`` of the samples (e.g.
    synthetic scenes beside real ones). ``cfg.init_checkpoint`` starts from trained weights and keeps
    their free-move anchors (fine-tuning).
    """
    rank, world, local_rank = _dist_env()
    distributed = world > 1
    use_cuda = torch.cuda.is_available()
    device = torch.device(f"cuda:{local_rank}" if use_cuda else "cpu")
    if distributed and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(cfg.seed)

    cache = load_caches(train_cache_path if isinstance(train_cache_path, list) else [train_cache_path])
    mix = None
    if cfg.mix_share > 0:
        if mix_cache_path is None:
            raise PiHError("mix_share > 0 needs a mix cache (--mix-cache)")
        mix = load_caches(mix_cache_path if isinstance(mix_cache_path, list) else [mix_cache_path])
        if mix.feature_config != cfg.model.features:
            raise PiHError("the mix cache was built with another FeatureConfig than the model's")
    for name, v in (("--mix-share", cfg.mix_share), ("--mirror", cfg.mirror_prob)):
        if not 0.0 <= v <= 1.0:
            raise PiHError(f"{name} {v} is outside 0..1 (a share of the samples)")
    if cache.feature_config != cfg.model.features:
        raise PiHError(f"{train_cache_path}: cache was built with another FeatureConfig than the model's")
    val_cache = load_cache(val_cache_path) if val_cache_path else None
    augment = None
    if not 0.0 <= cfg.map_drop_augment <= 1.0:
        raise PiHError(f"--map-drop-augment {cfg.map_drop_augment} is outside 0..1 (a share of the samples)")
    if cfg.map_drop_augment > 0:
        if augment_cache_path is None:
            raise PiHError("map_drop_augment > 0 needs an augmentation cache (--augment-cache)")
        augment = load_caches(augment_cache_path if isinstance(augment_cache_path, list) else [augment_cache_path])
        if augment.scenario_ids != cache.scenario_ids:
            raise PiHError(f"{augment_cache_path}: augmentation cache does not hold the training cache's scenes")
    out_dir = Path(out_dir)
    last_path = out_dir / "last.pt"

    anchors = None
    init_state = None
    if cfg.init_checkpoint:
        from pih.checkpoint import load_model

        init_model, init_cfg, _ = load_model(cfg.init_checkpoint)
        if init_cfg.model != cfg.model:
            raise PiHError(f"{cfg.init_checkpoint}: holds another model config than this run's ({init_cfg.variant})")
        init_state = init_model.state_dict()
        if cfg.model.uses_free_move:
            anchors = init_state["free_move_anchors"].clone()
    elif cfg.model.uses_free_move:
        m = cfg.model.features.anchors.num_waypoints
        anchors = torch.zeros(cfg.model.num_free_move, m, 2)
        if rank == 0:
            try:
                anchors = torch.from_numpy(
                    fit_free_move_anchors(free_move_paths(cache), cfg.model.num_free_move, cfg.seed)
                )
            except ValueError as e:
                raise PiHError(f"{train_cache_path}: cannot fit free-move anchors: {e}") from None
        if distributed:
            anchors = anchors.to(device)
            dist.broadcast(anchors, src=0)
            anchors = anchors.cpu()
    model = PiH(cfg.model, anchors).to(device)
    if init_state is not None:
        model.load_state_dict(init_state)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=cfg.steps, eta_min=cfg.min_lr)
    step, history = 0, []
    if resume:
        if not last_path.is_file():
            raise PiHError(f"{last_path}: nothing to resume (no training checkpoint)")
        payload = read_checkpoint(last_path)
        saved = from_dict(TrainConfig, payload["train_config"])
        if saved != cfg:
            raise PiHError(f"{last_path}: was trained with another config; resume with the same options")
        model.load_state_dict(payload["state_dict"])
        optimizer.load_state_dict(payload["optimizer"])
        scheduler.load_state_dict(payload["scheduler"])
        step, history = int(payload["step"]), list(payload["history"])
    step_module: torch.nn.Module = _LossStep(model)
    if distributed:
        step_module = torch.nn.parallel.DistributedDataParallel(step_module)

    def save(path: Path, with_state: bool) -> None:
        if rank == 0:
            save_checkpoint(
                path, model, cfg, step, history, optimizer if with_state else None, scheduler if with_state else None
            )

    bar = tqdm(
        total=cfg.steps,
        initial=step,
        desc=f"train {cfg.variant}",
        unit="step",
        disable=not progress or rank != 0,
        dynamic_ncols=True,
    )
    t_last, samples_since = time.perf_counter(), 0
    throughput = 0.0
    running: dict[str, float] = {}
    model.train()
    end = cfg.steps if stop_at is None else min(stop_at, cfg.steps)
    while step < end:
        idx = step_indices(cache.num_scenes, step, cfg.batch_size, world, rank, cfg.seed)
        batch: PiHBatch = mixed_batch(
            cache, augment, cfg.map_drop_augment, idx, step, cfg.seed, mix, cfg.mix_share, cfg.mirror_prob
        ).to(device)
        losses = step_module(batch)
        optimizer.zero_grad(set_to_none=True)
        losses.total.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        scheduler.step()
        step += 1
        samples_since += cfg.batch_size * world
        for k, v in losses.as_floats().items():
            running[k] = v if k not in running else 0.95 * running[k] + 0.05 * v
        now = time.perf_counter()
        if now - t_last > 5.0 or step == cfg.steps:
            throughput = samples_since / (now - t_last)
            t_last, samples_since = now, 0
        bar.set_postfix(
            loss=f"{running['total']:.3f}", samples_s=f"{throughput:.0f}", lr=f"{scheduler.get_last_lr()[0]:.1e}"
        )
        bar.update(1)
        if val_cache is not None and rank == 0 and (step % cfg.val_every == 0 or step == cfg.steps):
            metrics = evaluate_cache(model, val_cache, cfg.val_scenes)
            history.append({"step": step, "loss": dict(running), "val": metrics, "samples_per_s": throughput})
            bar.write(
                f"step {step}: val minADE {metrics['K6']['minADE']:.3f} minFDE {metrics['K6']['minFDE']:.3f} "
                f"MR {metrics['K6']['MR']:.3f} (K=6, {metrics['num_scenes']} scenes)"
            )
        if step % cfg.checkpoint_every == 0 or step == end:
            save(last_path, with_state=True)
    bar.close()
    done = step == cfg.steps
    if done:
        save(out_dir / "model.pt", with_state=False)
    if distributed:
        dist.barrier()
    return TrainResult(out_dir / "model.pt" if done else None, step, model)


class _LossStep(torch.nn.Module):
    """forward = the model's teacher-forced loss, so DDP all-reduces the gradients of it."""

    def __init__(self, model: PiH) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: PiHBatch):
        return self.model.loss(batch)
