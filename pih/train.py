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
from pih.cache import FeatureCache, load_cache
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


def free_move_paths(cache: FeatureCache) -> np.ndarray:
    """Ground-truth paths [S, M, 2] of the moving focal agents in a cache (for K-means)."""
    moving = ~np.asarray(cache.arrays["standing"])
    return np.asarray(cache.arrays["gt_path"])[moving].astype(np.float64)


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
            acc.add(out.trajectories.numpy(), out.scores.numpy(), out.trajectory_valid.numpy(),
                    batch.future_xy.numpy(), batch.future_valid.numpy())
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


def mixed_batch(cache: FeatureCache, augment: FeatureCache | None, share: float, idx: np.ndarray,
                step: int, seed: int) -> PiHBatch:
    """The batch of ``idx``; with an augmentation cache, each sample comes from it with
    probability ``share`` (drawn from rng(seed, step), so resumed runs see the same batches)."""
    batch = batch_from_arrays(cache.arrays, idx)
    if augment is None or share <= 0:
        return batch
    take = np.random.default_rng([seed, step, 1]).random(len(idx)) < share
    if take.any():
        aug = batch_from_arrays(augment.arrays, idx[take])
        rows = torch.from_numpy(np.flatnonzero(take))
        for name in BATCH_FIELDS:
            getattr(batch, name)[rows] = getattr(aug, name)
    return batch


def train(cfg: TrainConfig, train_cache_path: Path, out_dir: Path, val_cache_path: Path | None = None,
          resume: bool = False, progress: bool = True, threads: int | None = None,
          stop_at: int | None = None, augment_cache_path: Path | None = None) -> TrainResult:
    """Train a model; the final weights-only checkpoint is ``out_dir/model.pt``.

    ``out_dir/last.pt`` holds the full training state (optimiser, scheduler) for --resume.
    ``stop_at`` ends this run early at that step (after saving last.pt), to be resumed later.
    ``augment_cache_path``: a map-dropped cache of the same scenes (``pih cache --max-drop-rate``),
    read for a ``cfg.map_drop_augment`` share of the samples.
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

    cache = load_cache(train_cache_path)
    if cache.feature_config != cfg.model.features:
        raise PiHError(f"{train_cache_path}: cache was built with another FeatureConfig than the model's")
    val_cache = load_cache(val_cache_path) if val_cache_path else None
    augment = None
    if not 0.0 <= cfg.map_drop_augment <= 1.0:
        raise PiHError(f"--map-drop-augment {cfg.map_drop_augment} is outside 0..1 (a share of the samples)")
    if cfg.map_drop_augment > 0:
        if augment_cache_path is None:
            raise PiHError("map_drop_augment > 0 needs an augmentation cache (--augment-cache)")
        augment = load_cache(augment_cache_path)
        if augment.scenario_ids != cache.scenario_ids:
            raise PiHError(f"{augment_cache_path}: augmentation cache does not hold the training cache's scenes")
    out_dir = Path(out_dir)
    last_path = out_dir / "last.pt"

    anchors = None
    if cfg.model.uses_free_move:
        m = cfg.model.features.anchors.num_waypoints
        anchors = torch.zeros(cfg.model.num_free_move, m, 2)
        if rank == 0:
            try:
                anchors = torch.from_numpy(fit_free_move_anchors(free_move_paths(cache), cfg.model.num_free_move, cfg.seed))
            except ValueError as e:
                raise PiHError(f"{train_cache_path}: cannot fit free-move anchors: {e}") from None
        if distributed:
            anchors = anchors.to(device)
            dist.broadcast(anchors, src=0)
            anchors = anchors.cpu()
    model = PiH(cfg.model, anchors).to(device)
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
            save_checkpoint(path, model, cfg, step, history, optimizer if with_state else None,
                            scheduler if with_state else None)

    bar = tqdm(total=cfg.steps, initial=step, desc=f"train {cfg.variant}", unit="step",
               disable=not progress or rank != 0, dynamic_ncols=True)
    t_last, samples_since = time.perf_counter(), 0
    throughput = 0.0
    running: dict[str, float] = {}
    model.train()
    end = cfg.steps if stop_at is None else min(stop_at, cfg.steps)
    while step < end:
        idx = step_indices(cache.num_scenes, step, cfg.batch_size, world, rank, cfg.seed)
        batch: PiHBatch = mixed_batch(cache, augment, cfg.map_drop_augment, idx, step, cfg.seed).to(device)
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
        bar.set_postfix(loss=f"{running['total']:.3f}", samples_s=f"{throughput:.0f}", lr=f"{scheduler.get_last_lr()[0]:.1e}")
        bar.update(1)
        if val_cache is not None and rank == 0 and (step % cfg.val_every == 0 or step == cfg.steps):
            metrics = evaluate_cache(model, val_cache, cfg.val_scenes)
            history.append({"step": step, "loss": dict(running), "val": metrics, "samples_per_s": throughput})
            bar.write(f"step {step}: val minADE {metrics['K6']['minADE']:.3f} minFDE {metrics['K6']['minFDE']:.3f} "
                      f"MR {metrics['K6']['MR']:.3f} (K=6, {metrics['num_scenes']} scenes)")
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
