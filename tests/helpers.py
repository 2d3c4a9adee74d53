"""Small hand-built scenes for tests: a straight two-lane road and a focal vehicle on it."""

from __future__ import annotations

import numpy as np
import torch

from pih.scene import AgentTracks, LaneGraph, MapAreas, Scene

#: Every SceneFeatures field the network reads at the current step (the no-peeking tests compare them).
MODEL_INPUTS = (
    "x_tar",
    "x_tar_valid",
    "x_obs",
    "x_obs_valid",
    "obs_agent_index",
    "x_road",
    "x_road_valid",
    "road_lane_id",
    "road_paths",
    "road_paths_valid",
    "road_paths_real",
    "road_fallback",
)


def assert_same_model_inputs(a: Scene, b: Scene) -> None:
    """Every model input of scenes ``a`` and ``b`` is identical (and so is their agent frame)."""
    from pih.features import scene_features

    fa, fb = scene_features(a), scene_features(b)
    for name in MODEL_INPUTS:
        np.testing.assert_array_equal(np.asarray(getattr(fa, name)), np.asarray(getattr(fb, name)), err_msg=name)
    assert fa.origin_m.tolist() == fb.origin_m.tolist() and fa.yaw_rad == fb.yaw_rad


def straight_lanes(length_m: float = 100.0, pieces: int = 4, width_m: float = 3.5) -> LaneGraph:
    """Two parallel eastbound lanes (y = 0 and y = width) cut into ``pieces`` segments each."""
    ids, lefts, rights, succ, pred, ln, rn = [], [], [], [], [], [], []
    seg = length_m / pieces
    for lane in range(2):
        y = lane * width_m
        for k in range(pieces):
            lid = 100 * (lane + 1) + k
            x0, x1 = -20.0 + k * seg, -20.0 + (k + 1) * seg
            xs = np.linspace(x0, x1, 6)
            lefts.append(np.stack([xs, np.full(6, y + width_m / 2)], -1))
            rights.append(np.stack([xs, np.full(6, y - width_m / 2)], -1))
            ids.append(lid)
            succ.append([lid + 1] if k < pieces - 1 else [])
            pred.append([lid - 1] if k > 0 else [])
            ln.append(200 + k if lane == 0 else None)
            rn.append(100 + k if lane == 1 else None)
    return LaneGraph.build(ids, lefts, rights, [False] * len(ids), ["VEHICLE"] * len(ids), succ, pred, ln, rn)


def straight_scene(
    speed_mps: float = 10.0, steps: int = 50, observed: int = 20, neighbours: int = 2, lanes: LaneGraph | None = None
) -> Scene:
    """Focal vehicle at constant speed along y = 0 (current position x = 0), plus neighbours."""
    t = np.arange(steps) - (observed - 1)
    a = 1 + neighbours
    pos = np.zeros((a, steps, 2))
    pos[0, :, 0] = speed_mps * t * 0.1
    for i in range(1, a):
        pos[i, :, 0] = 15.0 * i + 8.0 * t * 0.1
        pos[i, :, 1] = 3.5 * (i % 2)
    vel = np.zeros((a, steps, 2))
    vel[0, :, 0] = speed_mps
    vel[1:, :, 0] = 8.0
    agents = AgentTracks(
        track_id=np.array([f"a{i}" for i in range(a)]),
        object_type=np.array(["vehicle"] * a),
        object_category=np.array([3] + [2] * (a - 1)),
        position_m=pos,
        heading_rad=np.zeros((a, steps)),
        velocity_mps=vel,
        valid=np.ones((a, steps), dtype=bool),
        size_m=np.tile([4.5, 2.0], (a, 1)),
    )
    return Scene(
        scenario_id="straight",
        city="test",
        timestamps_ns=np.arange(steps, dtype=np.int64) * 100_000_000,
        num_observed=observed,
        focal_index=0,
        agents=agents,
        lanes=lanes or straight_lanes(),
        areas=MapAreas.build(),
    )


def masked_max(x: torch.Tensor, valid: torch.Tensor, dim: int) -> torch.Tensor:
    """The plain masked max the network's fast paths must match: max of ``x`` over ``dim`` where
    ``valid`` (x without its last axis) is True; 0 if none is."""
    filled = x.masked_fill(~valid.unsqueeze(-1), torch.finfo(x.dtype).min)
    out = filled.amax(dim=dim)
    vdim = dim + 1 if dim < 0 else dim  # valid has no feature axis
    return torch.where(valid.any(dim=vdim).unsqueeze(-1), out, torch.zeros_like(out))


def plain_mcg(mcg, context: torch.Tensor, state: torch.Tensor, valid: torch.Tensor):
    """MCG_N spelled out, the reference of the fast inference: block k sees the running means of
    the input and k outputs; the pool is the masked max over the valid states."""
    s_outs: list[torch.Tensor] = []
    c_outs: list[torch.Tensor] = []
    for k, block in enumerate(mcg.blocks):
        s_in, c_in = (state + sum(s_outs)) / (k + 1), (context + sum(c_outs)) / (k + 1)
        gated = block.state_mlp.net(s_in) * block.context_mlp.net(c_in).unsqueeze(-2)
        s_outs.append(gated)
        c_outs.append(masked_max(gated, valid, dim=-2))
    n = len(mcg.blocks) + 1
    return (context + sum(c_outs)) / n, (state + sum(s_outs)) / n


def cut_scene(scene: Scene, num_timesteps: int, scenario_id: str) -> Scene:
    """``scene`` with only its first ``num_timesteps`` steps (tracks and timestamps), renamed."""
    import dataclasses

    t = int(num_timesteps)
    ag = scene.agents
    agents = dataclasses.replace(
        ag,
        position_m=ag.position_m[:, :t].copy(),
        heading_rad=ag.heading_rad[:, :t].copy(),
        velocity_mps=ag.velocity_mps[:, :t].copy(),
        valid=ag.valid[:, :t].copy(),
        size_m=ag.size_m.copy(),
    )
    return scene.replace(scenario_id=scenario_id, agents=agents, timestamps_ns=scene.timestamps_ns[:t].copy())
