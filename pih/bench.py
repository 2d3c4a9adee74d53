"""`pih bench`: per-stage latency at batch 1, batched throughput, FLOPs vs the machine's own
matmul rate, and training throughput, measured in one run on the same scenes.

FLOPs are those torch's FlopCounterMode counts (matmuls) in one batch-64 inference, less the
selector's. ``matmul_share`` divides them by the network's own time (the forward pass less the
K-means selector, which runs inside it, and without the collate before it): the share of the
machine's dense matmul rate that the network reaches. ``run_matmul_share`` divides the same FLOPs
by the whole of predictor.run (collate, network and selector), a lower bound. The rates are
medians of rounds that time one batch and then the matmul, so a drift of the machine's speed hits
both. ``one_thread`` repeats that at one torch thread, the setting of each `pih eval` worker."""

from __future__ import annotations

import platform
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from pih.features import collate
from pih.modules.selector import select_trajectories
from pih.predictor import Predictor, SelectorSettings
from pih.scene import Scene


def _median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3)


def matmul_gflops(n: int = 1024, repeats: int = 10) -> float:
    """Dense float32 matmul rate of this machine (the same torch threads as the model)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    ms = _median_ms(lambda: a @ b, repeats)
    return 2 * n**3 / (ms * 1e-3) / 1e9


def _alternating(run, rounds: int, flops: int) -> dict:
    """``run()`` (a dict of ms per part, "network" and "run" among them) and the matmul rate,
    timed in alternating rounds; the shares are taken round by round (each batch against the
    matmul rate measured just after it) and their median reported, with the quartiles."""
    run()
    parts: dict[str, list[float]] = {}
    mm_rates, shares, run_shares = [], [], []
    for _ in range(rounds):
        ms = run()
        for k, v in ms.items():
            parts.setdefault(k, []).append(v)
        rate = matmul_gflops(repeats=3)
        mm_rates.append(rate)
        shares.append(flops / (ms["network"] * 1e-3) / 1e9 / rate)
        run_shares.append(flops / (ms["run"] * 1e-3) / 1e9 / rate)
    net_ms = float(np.median(parts["network"]))
    return {
        "batch_ms": {k: float(np.median(v)) for k, v in parts.items()},
        "achieved_gflops": flops / (net_ms * 1e-3) / 1e9,
        "matmul_gflops": float(np.median(mm_rates)),
        "matmul_share": float(np.median(shares)),
        "matmul_share_quartiles": [float(q) for q in np.percentile(shares, [25, 75])],
        "run_matmul_share": float(np.median(run_shares)),
        "share_by_round": [float(v) for v in shares],
    }


def run_bench(
    predictor: Predictor,
    scenes: list[Scene],
    repeats: int = 50,
    batch: int = 64,
    train_steps: int = 5,
    sel: SelectorSettings = SelectorSettings(),
) -> dict:
    """All figures of `pih bench` (see the module docstring), as a JSON-ready dict."""
    if not scenes:
        raise ValueError("bench needs at least one scene")
    # Batch-1 latency per stage, cycling through the scenes; medians per stage.
    stage: dict[str, list[float]] = {"features": [], "network": [], "selector": [], "total": []}
    predictor.predict(scenes[0], sel)
    for i in range(repeats):
        t = predictor.predict(scenes[i % len(scenes)], sel).timings_ms
        for k in stage:
            stage[k].append(t[k])
    latency = {k: float(np.median(v)) for k, v in stage.items()}

    # Batched throughput of the whole pipeline (features + network + selector).
    batch_scenes = [scenes[i % len(scenes)] for i in range(batch)]
    feats = [predictor.features(s) for s in batch_scenes]

    def pipeline() -> None:
        predictor.run([predictor.features(s) for s in batch_scenes], sel)

    pipe_ms = _median_ms(pipeline, max(3, repeats // 10))

    batch_t = collate(feats)
    with FlopCounterMode(display=False) as counter, torch.inference_mode():
        out = predictor.model(batch_t, sel.num_paths, sel.num_goals, sel.num_modes)
    # The K-means selector runs inside forward but is not network work: its matmuls are not counted.
    with FlopCounterMode(display=False) as sel_counter, torch.inference_mode():
        select_trajectories(
            out.decoded.flatten(1, 2), out.joint_prob.flatten(1), out.mode_valid.flatten(1), sel.num_modes
        )
    flops = counter.get_total_flops() - sel_counter.get_total_flops()

    # One batch as predictor.run runs it, timed in its parts (ms): collate, the network (the
    # forward pass less its selector) and the K-means selector.
    def run() -> dict[str, float]:
        t: dict[str, float] = {}
        t0 = time.perf_counter()
        batch_in = collate(feats)
        t1 = time.perf_counter()
        with torch.inference_mode():
            predictor.model(batch_in, sel.num_paths, sel.num_goals, sel.num_modes, timings=t)
        t2 = time.perf_counter()
        forward_ms = (t2 - t1) * 1e3
        return {
            "run": (t2 - t0) * 1e3,
            "collate": (t1 - t0) * 1e3,
            "network": forward_ms - t["selector_ms"],
            "selector": t["selector_ms"],
        }

    # The network and the machine's matmul rate are timed in alternation, round by round: this
    # machine's speed drifts by up to 2x with its neighbours' load, and two figures taken a
    # minute apart would put that drift into their ratio.
    rounds = max(5, repeats // 6)
    two = _alternating(run, rounds, flops)
    # The same at one torch thread: what each `pih eval` worker runs (one thread per worker).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        one = _alternating(run, max(3, rounds // 2), flops)
    finally:
        torch.set_num_threads(threads)

    # Training throughput (teacher-forced loss + backward + Adam step) on a copy of the model.
    import copy

    model = copy.deepcopy(predictor.model).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)

    def train_step() -> None:
        loss = model.loss(batch_t).total
        opt.zero_grad()
        loss.backward()
        opt.step()

    train_ms = _median_ms(train_step, train_steps)
    return {
        "latency_ms": latency,
        "throughput_scenes_per_s": batch / (pipe_ms * 1e-3),
        "network_gflop_per_scene": flops / batch / 1e9,
        **two,
        "one_thread": one,
        "train_samples_per_s": batch / (train_ms * 1e-3),
        "batch": batch,
        "num_scenes": len(scenes),
        "torch_threads": torch.get_num_threads(),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip()
        + f", {torch.get_num_threads()} threads",
        "model": predictor.name,
    }


def default_bench_scenes(root: Path) -> list[Scene]:
    from pih.evaluate import load_scenes

    return load_scenes(root, progress=False).scenes
