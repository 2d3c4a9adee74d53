"""The traffic simulator: all agents vectorised, 10 Hz, each following a dense reference path.

Longitudinal control is IDM against the leader on the same lanes and against virtual stop
lines (split-phase traffic lights, stop signs, random stops); lateral control is pure pursuit
on a unicycle model with bounded acceleration, jerk and yaw rate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pih.data.synth.behaviours import _Plan
from pih.data.synth.constants import DT_S, EVENT_STEP_RANGE, SIM_STEPS, WINDOW_SLACK, _needed_length, _Retry
from pih.data.synth.geometry import _wrap
from pih.data.synth.routing import _finalize, _MapInfo, _Raw
from pih.data.synth.traffic import _Agent


@dataclass
class _SimOut:
    """Noise-free simulated states, [A, SIM_STEPS] (positions [A, SIM_STEPS, 2])."""

    pos: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    yaw_rate: np.ndarray
    s: np.ndarray
    lane: np.ndarray
    path: np.ndarray  # [A, S, 2] reference paths
    v_cap: np.ndarray  # [A, S] curvature speed envelope along the paths, m/s


def _signal_stops(rng: np.random.Generator, info: _MapInfo, plan: _Plan, lane_at: np.ndarray) -> list[list[tuple]]:
    """Split-phase traffic lights: stop records (s, t_on, t_off, wait) at every intersection
    entry on each agent's path. One approach (heading bin) is green at a time, so lanes from
    different approaches never conflict; the focal's approach gets the timing its plan needs."""
    a, s_len = lane_at.shape
    ref = plan.entry_heading if plan.entry_heading is not None else float(rng.uniform(-np.pi, np.pi))
    prev, cur = lane_at[:, :-1], lane_at[:, 1:]
    is_entry = (prev >= 0) & (cur >= 0) & info.entry[np.maximum(prev, 0)] & info.inter[np.maximum(cur, 0)]
    rows, cols = np.nonzero(is_entry)
    per_agent: list[list[tuple]] = [[] for _ in range(a)]
    if len(rows) == 0:
        return per_agent
    bins = np.rint(_wrap(info.h_end[prev[rows, cols]] - ref) / (np.pi / 2)).astype(int) % 4
    t_nominal = int(WINDOW_SLACK / 2 + np.mean(EVENT_STEP_RANGE[plan.behaviour]))
    inf = SIM_STEPS + 1
    green: dict[int, tuple[int, int]] = {}
    if plan.behaviour == "stop" and plan.cause == "light":
        g0 = t_nominal + int(rng.integers(15, 50)) if rng.random() < 0.7 else inf
        green[0] = (g0, inf)
    else:
        g0 = 0 if rng.random() < 0.55 else int(rng.integers(0, max(t_nominal - 45, 1)))
        green[0] = (g0, inf)
    others = [x for x in rng.permutation(4).tolist() if x != 0]
    t = 0
    for x in others:
        dur = int(rng.integers(50, 100))
        if t + dur + 15 > g0:
            break
        green[x] = (t, t + dur)
        t += dur + 15
    for r, c, bn in zip(rows, cols, bins):
        s_stop = float(c + 1) - 3.0
        g = green.get(int(bn))
        if g is None:
            per_agent[r].append((s_stop, 0, inf, 10**6))
            continue
        if g[0] > 0:
            per_agent[r].append((s_stop, 0, g[0], 10**6))
        if g[1] < inf:
            per_agent[r].append((s_stop, g[1], inf, 10**6))
    return per_agent


def _prepare_paths(
    info: _MapInfo, raws: list[_Raw], offsets: np.ndarray, a_lat: np.ndarray, b_comf: np.ndarray, n_pts: int
) -> tuple[np.ndarray, ...]:
    """Resampled reference paths of B agents and what the simulator reads from them:
    path [B, S, 2], unit tangent [B, S, 2], lane [B, S], slane [B, S], speed envelope [B, S],
    lane offsets M [B, N] (arc length on the path where each lane starts; NaN: not on it)."""
    b = len(raws)
    ds = 1.0
    path = np.empty((b, n_pts, 2))
    lane_at = np.empty((b, n_pts), dtype=np.int64)
    slane_at = np.empty((b, n_pts))
    for i, raw in enumerate(raws):
        path[i], lane_at[i], slane_at[i] = _finalize(raw, n_pts, ds)
    tang = np.gradient(path, axis=1)
    tang /= np.maximum(np.linalg.norm(tang, axis=-1, keepdims=True), 1e-9)
    if np.any(offsets != 0):
        path = path + offsets[:, None, None] * np.stack([-tang[..., 1], tang[..., 0]], -1)
    # Speed envelope from path curvature: v <= sqrt(a_lat / kappa), reached with comfortable braking.
    yaw_path = np.unwrap(np.arctan2(tang[..., 1], tang[..., 0]), axis=1)
    kappa = np.abs(np.gradient(yaw_path, axis=1)) / ds
    c = np.cumsum(np.pad(kappa, ((0, 0), (3, 3)), mode="edge"), axis=1)
    kappa = (c[:, 6:] - c[:, :-6]) / 6.0
    kappa = np.pad(kappa, ((0, 0), (0, n_pts - kappa.shape[1])), mode="edge")
    vc2 = np.minimum(a_lat[:, None] / np.maximum(kappa, 1e-4), 40.0**2)
    s_grid = np.arange(n_pts) * ds
    env = np.minimum.accumulate((vc2 + 2 * b_comf[:, None] * s_grid)[:, ::-1], axis=1)[:, ::-1]
    v_cap = np.sqrt(np.maximum(env - 2 * b_comf[:, None] * s_grid, 0.0))
    # One extra all-NaN column, read for "no lane" (index -1).
    M = np.full((b, info.lanes.num_lanes + 1), np.nan)
    cover = np.zeros((b, info.lanes.num_lanes + 1))  # within-lane arc length where the path joins the lane
    for i in range(b):
        on = lane_at[i] >= 0
        if not on.any():
            continue
        ls, first = np.unique(lane_at[i][on], return_index=True)
        k = np.flatnonzero(on)[first]
        M[i, ls] = k * ds - slane_at[i, k]
        cover[i, ls] = np.where(k > 0, slane_at[i, k] - 1.0, 0.0)
        for l in ls:
            for q in info.siblings[l]:
                if np.isnan(M[i, q]):
                    M[i, q] = M[i, l] + info.length[l] - info.length[q]
    return path, tang, lane_at, slane_at, v_cap, M, cover


def _simulate(rng: np.random.Generator, info: _MapInfo, plan: _Plan, agents: list[_Agent]) -> _SimOut:
    """Run all agents for SIM_STEPS steps of DT_S (vectorised over agents). A triggered focal
    manoeuvre replaces the focal's path at ``plan.trigger_step``."""
    a = len(agents)
    v_cap_all = max(float(ag.vdes_t.max()) for ag in agents)
    n_pts = int(max(ag.s_init for ag in agents) + _needed_length(v_cap_all) + 30)
    offsets = np.array([ag.lateral_offset_m for ag in agents])
    a_lat = np.array([ag.a_lat for ag in agents])
    b_comf = np.array([ag.b_comf for ag in agents])
    path, tang, lane_at, slane_at, v_cap, M, cover = _prepare_paths(
        info, [ag.raw for ag in agents], offsets, a_lat, b_comf, n_pts
    )
    # Stops: the agents' own, plus traffic lights for those that obey them.
    sig = _signal_stops(rng, info, plan, lane_at)
    stops = [list(ag.stops) + (sig[i] if ag.follows_signals else []) for i, ag in enumerate(agents)]
    k_max = max(1, max(len(x) for x in stops)) + (2 if plan.trigger is not None else 0)
    stop_s = np.full((a, k_max), 1e9)
    stop_on = np.full((a, k_max), SIM_STEPS + 1)
    stop_off = np.full((a, k_max), SIM_STEPS + 1)
    stop_wait = np.full((a, k_max), 10**6)
    for i, row in enumerate(stops):
        for j, (s_k, on_k, off_k, w_k) in enumerate(row):
            stop_s[i, j], stop_on[i, j], stop_off[i, j], stop_wait[i, j] = s_k, on_k, off_k, w_k

    half = np.array([ag.size_m[0] / 2 for ag in agents])
    a_max = np.array([ag.a_max for ag in agents])
    headway = np.array([ag.headway_s for ag in agents])
    gap0 = np.array([ag.gap_m for ag in agents])
    w_max = np.array([ag.yaw_rate_max for ag in agents])
    wa_max = np.array([ag.yaw_acc_max for ag in agents]) * DT_S
    sq_ab = 2.0 * np.sqrt(a_max * b_comf)
    vdes = np.stack([ag.vdes_t for ag in agents])
    jerk = 8.0 * DT_S

    s = np.array([ag.s_init for ag in agents])
    v = np.array([ag.v_init for ag in agents])
    ar = np.arange(a)
    base = ar * n_pts
    px, py = path[..., 0].ravel(), path[..., 1].ravel()  # flat [A * S] lookups are the cheapest gathers
    tx, ty = tang[..., 0].ravel(), tang[..., 1].ravel()
    lane_flat, slane_flat, vcap_flat = lane_at.ravel().copy(), slane_at.ravel().copy(), v_cap.ravel().copy()
    last = n_pts - 1
    k0 = np.minimum((s + 0.5).astype(np.int64), last) + base
    x, y = px[k0].copy(), py[k0].copy()
    yaw = np.arctan2(ty[k0], tx[k0])
    acc_prev = np.zeros(a)
    w_prev = np.zeros(a)
    released = np.zeros((a, k_max), dtype=bool)
    waited = np.zeros((a, k_max))
    is_self = np.eye(a, dtype=bool)
    win = np.arange(-1, 5)[None, :]
    has_stops = bool((stop_s < 1e8).any())
    out_x, out_y = np.empty((SIM_STEPS, a)), np.empty((SIM_STEPS, a))
    out_yaw, out_v, out_acc, out_w, out_s = (np.empty((SIM_STEPS, a)) for _ in range(5))
    out_lane = np.empty((SIM_STEPS, a), dtype=np.int64)
    inf_row = np.full(a, np.inf)
    for t in range(SIM_STEPS):
        if t == plan.trigger_step:
            assert plan.trigger is not None  # a trigger step comes with its trigger
            made = plan.trigger(float(s[0]), float(v[0]))
            if made is None:
                raise _Retry("the focal's manoeuvre has no room where the focal is")
            raw0, extra, keep_old = made
            p0, t0, l0, sl0, vc0, m0, c0 = _prepare_paths(info, [raw0], offsets[:1], a_lat[:1], b_comf[:1], n_pts)
            px[:n_pts], py[:n_pts] = p0[0, :, 0], p0[0, :, 1]
            tx[:n_pts], ty[:n_pts] = t0[0, :, 0], t0[0, :, 1]
            lane_flat[:n_pts], slane_flat[:n_pts], vcap_flat[:n_pts] = l0[0], sl0[0], vc0[0]
            M[0], cover[0] = m0[0], c0[0]
            path[0], v_cap[0] = p0[0], vc0[0]
            if not keep_old:
                stop_s[0], stop_on[0] = 1e9, SIM_STEPS + 1
            free_cols = np.flatnonzero(stop_s[0] >= 1e8)
            for col, (s_k, on_k, off_k, w_k) in zip(free_cols, extra):
                stop_s[0, col], stop_on[0, col], stop_off[0, col], stop_wait[0, col] = s_k, on_k, off_k, w_k
                released[0, col], waited[0, col] = False, 0
            has_stops = bool((stop_s < 1e8).any())
        k = np.minimum((s + 0.5).astype(np.int64), last)
        kf = k + base
        lane_cur = lane_flat[kf]
        out_x[t], out_y[t], out_yaw[t], out_v[t], out_s[t], out_lane[t] = x, y, yaw, v, s, lane_cur
        # Leader on the same lanes: centre gap g[i, j] along agent i's path to agent j.
        slane_cur = slane_flat[kf]
        g = M[:, lane_cur] + (slane_cur - s[:, None])  # lane -1 reads M's all-NaN last column
        g[~((g > 0.1) & (slane_cur >= cover[:, lane_cur])) | is_self] = np.inf
        j = g.argmin(1)
        g_v = g[ar, j] - half - half[j]
        dv = v - v[j]
        # Stop lines and virtual obstacles.
        if has_stops:
            g_s = stop_s - (s + half)[:, None]
            if t > 0:
                switching = (stop_on == t) & ~released
                if switching.any():
                    released |= switching & (g_s < (v * v / 8.0)[:, None])
            active = (stop_on <= t) & (stop_off > t) & ~released & (g_s > -2.0)
            slow = v < 0.3
            if slow.any():
                waited += active & (g_s < (gap0 + 3.0)[:, None]) & slow[:, None]
                released |= waited >= stop_wait
                active &= ~released
            g_stop = np.where(active, g_s, np.inf).min(1)
        else:
            g_stop = inf_row
        # IDM acceleration against the tighter of both constraints.
        v0 = np.maximum(np.minimum(vdes[:, t], vcap_flat[kf]), 0.1)
        vv = v * v
        s_star = gap0 + np.maximum(0.0, v * headway + v * dv / sq_ab)
        inter_v = np.square(s_star / np.maximum(g_v, 0.2))  # inf gap -> 0
        s_star_s = gap0 + v * headway + vv / sq_ab
        inter_s = np.square(s_star_s / np.maximum(g_stop, 0.2))
        acc = a_max * (1.0 - np.square(np.square(v / v0)) - np.maximum(inter_v, inter_s))
        # Drivers brake for a stop line at the constant deceleration that ends 1 m before it.
        d_req = vv / (2.0 * np.maximum(g_stop - 1.0, 0.1))
        acc = np.where(d_req > 0.6 * b_comf, np.minimum(acc, -d_req), acc)
        acc = np.minimum(np.maximum(np.minimum(np.maximum(acc, acc_prev - jerk), acc_prev + jerk), -6.0), 3.0)
        v_new = v + acc * DT_S
        stopped = v_new <= 0.0
        if stopped.any():
            v_new = np.where(stopped, 0.0, v_new)
            acc = np.where(stopped, -v / DT_S, acc)
            acc_prev = np.where(stopped, 0.0, acc)
        else:
            acc_prev = acc
        # Pure pursuit on the reference path, bounded yaw rate and yaw acceleration.
        v_avg = 0.5 * (v + v_new)
        kl = np.minimum((s + 0.5 + np.minimum(np.maximum(2.0 + 0.45 * v, 2.5), 12.0)).astype(np.int64), last) + base
        dx, dy = px[kl] - x, py[kl] - y
        dist = np.maximum(np.hypot(dx, dy), 1.0)
        alpha = np.arctan2(dy, dx) - yaw
        w = v_avg * 2.0 * np.sin(alpha) / dist
        w = np.minimum(np.maximum(w, np.maximum(-w_max, w_prev - wa_max)), np.minimum(w_max, w_prev + wa_max))
        out_acc[t], out_w[t] = acc, w
        heading_mid = yaw + (0.5 * DT_S) * w
        step = v_avg * DT_S
        x_prev, y_prev = x, y
        x = x + step * np.cos(heading_mid)
        y = y + step * np.sin(heading_mid)
        yaw = yaw + w * DT_S
        v, w_prev = v_new, w
        # Progress along the path: every 4th step the nearest reference point in a short window
        # ahead, in between the displacement projected on the path tangent (cheaper, same result).
        if t % 4 == 3:
            kk = np.minimum(np.maximum(k[:, None] + win, 0), last) + base[:, None]
            ex, ey = x[:, None] - px[kk], y[:, None] - py[kk]
            best = kk[ar, (ex * ex + ey * ey).argmin(1)]
            s = np.maximum(best - base + (x - px[best]) * tx[best] + (y - py[best]) * ty[best], 0.0)
        else:
            s = s + (x - x_prev) * tx[kf] + (y - y_prev) * ty[kf]
    out_pos = np.stack([out_x.T, out_y.T], -1)
    return _SimOut(
        out_pos,
        out_yaw.T.copy(),
        out_v.T.copy(),
        out_acc.T.copy(),
        out_w.T.copy(),
        out_s.T.copy(),
        out_lane.T.copy(),
        path,
        v_cap,
    )
