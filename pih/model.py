"""PiH composed from its stages (docs/design.md: Network): encoders -> lateral -> longitudinal ->
decoder -> selector, and its loss with teacher forcing.

``PiH.forward`` (inference) returns a :class:`PiHOutput` holding every intermediate the viewer,
the recorder and the metrics read; ``PiH.loss`` runs the teacher-forced training pass.
Legend: B batch, L anchors, M waypoints (goal candidates) per path, Lb = L̄ chosen paths,
Mb = M̄ chosen goals per path, N = Lb*Mb decoded trajectories, K modes, F future steps, H hidden.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields

import torch
import torch.nn.functional as F
from torch import nn

from pih.features import ROAD_INDEX, FeatureConfig, PiHBatch
from pih.layers import MLP, masked_softmax
from pih.modules.decoder import TrajectoryDecoder
from pih.modules.encoders import SpatialEncoder, TemporalEncoder
from pih.modules.lateral import LateralPredictor
from pih.modules.longitudinal import LongitudinalPredictor
from pih.modules.selector import select_trajectories

LATERAL_KINDS = ("hybrid", "road", "free", "none")


@dataclass(frozen=True)
class ModelConfig:
    """Network size, which stages exist (the paper's ablation rows) and the loss weights."""

    hidden: int = 64  # H
    mcg_blocks: int = 6  # N
    cross_layers: int = 3
    lateral: str = "hybrid"  # hybrid | road (road-following only) | free (free-move only) | none (goal-only)
    use_temporal: bool = True
    num_free_move: int = 64
    goal_only_stride: int = 2  # goal-only candidates: every 2nd lane-segment point (~4 m apart)
    alpha: float = 8.0  # lateral loss weight
    beta: float = 4.0  # longitudinal loss weight
    gamma: float = 0.4  # trajectory loss weight
    features: FeatureConfig = field(default_factory=FeatureConfig)

    def __post_init__(self) -> None:
        if self.lateral not in LATERAL_KINDS:
            raise ValueError(f"lateral must be one of {LATERAL_KINDS}, got {self.lateral!r}")

    @property
    def uses_free_move(self) -> bool:
        return self.lateral in ("hybrid", "free")

    @property
    def uses_road_following(self) -> bool:
        return self.lateral in ("hybrid", "road")


#: The variants of the paper's tables, by name.
VARIANTS: dict[str, dict] = {
    "full": {},
    "road_only": {"lateral": "road"},
    "free_only": {"lateral": "free"},
    "no_temporal": {"use_temporal": False},
    "goal_only": {"lateral": "none", "use_temporal": False},
    "goal_only_temporal": {"lateral": "none"},
    "fm28": {"num_free_move": 28},
    "fm38": {"num_free_move": 38},
    "fm48": {"num_free_move": 48},
}


@dataclass
class PiHOutput:
    """Every stage's result for a batch (agent frame, metres). Goal-only models have L = 0 and
    one virtual "path" (Lb = 1) whose goal candidates are lane-centreline points.

    anchors [B, L, M, 2], anchor_valid [B, L], anchor_is_road [B, L]; lateral_prob [B, L];
    lateral_offset [B, L, M, 2]; path_index [B, Lb] (-1 = none), path_prob [B, Lb],
    path_valid [B, Lb], path_xy [B, Lb, M, 2]; goal_candidates [B, Lb, G, 2], goal_prob
    [B, Lb, G], goal_offset [B, Lb, G, 2]; goal_index [B, Lb, Mb], goal_xy [B, Lb, Mb, 2],
    joint_prob [B, Lb, Mb], mode_valid [B, Lb, Mb]; decoded [B, Lb, Mb, F, 2]; assignment
    [B, Lb*Mb] (cluster of each decoded trajectory, -1 invalid); trajectories [B, K, F, 2],
    scores [B, K], trajectory_valid [B, K].
    """

    anchors: torch.Tensor
    anchor_valid: torch.Tensor
    anchor_is_road: torch.Tensor
    lateral_prob: torch.Tensor
    lateral_offset: torch.Tensor
    path_index: torch.Tensor
    path_prob: torch.Tensor
    path_valid: torch.Tensor
    path_xy: torch.Tensor
    goal_candidates: torch.Tensor
    goal_prob: torch.Tensor
    goal_offset: torch.Tensor
    goal_index: torch.Tensor
    goal_xy: torch.Tensor
    joint_prob: torch.Tensor
    mode_valid: torch.Tensor
    decoded: torch.Tensor
    assignment: torch.Tensor
    trajectories: torch.Tensor
    scores: torch.Tensor
    trajectory_valid: torch.Tensor

    def item(self, i: int) -> PiHOutput:
        """The i-th sample of the batch, keeping a batch axis of 1."""
        return PiHOutput(**{f.name: getattr(self, f.name)[i : i + 1] for f in fields(self)})

    def numpy(self) -> dict:
        return {f.name: getattr(self, f.name).detach().cpu().numpy() for f in fields(self)}


@dataclass
class PiHLosses:
    """Scalar losses of one training batch (total and its parts, before weighting)."""

    total: torch.Tensor
    lateral_cls: torch.Tensor
    lateral_reg: torch.Tensor
    goal_cls: torch.Tensor
    goal_reg: torch.Tensor
    trajectory: torch.Tensor

    def as_floats(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name).detach()) for f in fields(self)}


def _bce_on_probs(probs: torch.Tensor, label: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """[N] binary cross entropy of softmax probabilities [N, C] against one-hot labels [N]."""
    target = F.one_hot(label, probs.shape[-1]).to(probs.dtype)
    p = probs.clamp(1e-6, 1 - 1e-6)
    bce = -(target * p.log() + (1 - target) * (1 - p).log()) * valid
    return bce.sum(-1)


class PiH(nn.Module):
    """The PiH network. ``free_move_anchors`` [K_f, M, 2] are fixed (fitted by K-means)."""

    # Buffers (register_buffer), declared for the type checker.
    free_move_anchors: torch.Tensor
    arc_frac: torch.Tensor

    def __init__(self, cfg: ModelConfig, free_move_anchors: torch.Tensor | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        h, n = cfg.hidden, cfg.mcg_blocks
        m = cfg.features.anchors.num_waypoints
        self.m = m
        if cfg.uses_free_move:
            if free_move_anchors is None:
                free_move_anchors = torch.zeros(cfg.num_free_move, m, 2)
            if tuple(free_move_anchors.shape) != (cfg.num_free_move, m, 2):
                raise ValueError(
                    f"free-move anchors must be [{cfg.num_free_move}, {m}, 2], got {tuple(free_move_anchors.shape)}"
                )
        else:
            free_move_anchors = torch.zeros(0, m, 2)
        self.register_buffer("free_move_anchors", free_move_anchors.float().clone())
        self.register_buffer("arc_frac", (torch.arange(m, dtype=torch.float32) + 1) / m, persistent=False)
        self.spatial = SpatialEncoder(h, n)
        self.temporal = TemporalEncoder(h, n, cfg.cross_layers) if cfg.use_temporal else None
        self.fuse = MLP(2 * h if cfg.use_temporal else h, h, h)
        self.lateral = LateralPredictor(h, n, m) if cfg.lateral != "none" else None
        self.longitudinal = LongitudinalPredictor(h, n)
        self.decoder = TrajectoryDecoder(h, cfg.features.future_steps)

    # ------------------------------------------------------------------ shared parts

    def encode(self, batch: PiHBatch) -> torch.Tensor:
        """Z_tar [B, H] = MLP([Z_spat; Z_temp])."""
        c_tar, z_spat = self.spatial(
            batch.x_tar, batch.x_tar_valid, batch.x_obs, batch.x_obs_valid, batch.x_road, batch.x_road_valid
        )
        if self.temporal is None:
            return self.fuse(z_spat)
        z_temp = self.temporal(c_tar, batch.x_tar, batch.x_tar_valid, batch.x_obs, batch.x_obs_valid)
        return self.fuse(torch.cat([z_spat, z_temp], dim=-1))

    def anchors(self, batch: PiHBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(anchors [B, L, M, 2], valid [B, L], is_road [B, L]) of this variant."""
        b, dev = batch.batch_size, batch.x_tar.device
        parts, valid, road = [], [], []
        if self.cfg.uses_road_following:
            parts.append(batch.road_paths)
            valid.append(batch.road_paths_valid)
            road.append(torch.ones_like(batch.road_paths_valid))
        if self.cfg.uses_free_move:
            kf = self.free_move_anchors.shape[0]
            parts.append(self.free_move_anchors.unsqueeze(0).expand(b, -1, -1, -1))
            valid.append(torch.ones(b, kf, dtype=torch.bool, device=dev))
            road.append(torch.zeros(b, kf, dtype=torch.bool, device=dev))
        if not parts:
            e = torch.zeros(b, 0, dtype=torch.bool, device=dev)
            return torch.zeros(b, 0, self.m, 2, device=dev), e, e
        return torch.cat(parts, 1), torch.cat(valid, 1), torch.cat(road, 1)

    def anchor_embeddings(self, batch: PiHBatch) -> torch.Tensor:
        """E_P [B, L, H] in the order of :meth:`anchors`; free-move anchors embedded once."""
        assert self.lateral is not None
        b = batch.batch_size
        parts = []
        if self.cfg.uses_road_following:
            parts.append(self.lateral.embed(batch.road_paths, is_road=True))  # [B, L_r, H]
        if self.cfg.uses_free_move:
            e_free = self.lateral.embed(self.free_move_anchors, is_road=False)  # [K_f, H]
            parts.append(e_free.unsqueeze(0).expand(b, -1, -1))
        return torch.cat(parts, 1)

    def centreline_goals(self, batch: PiHBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Goal-only candidates: lane-centreline points plus the agent's own position (always
        valid, so a scene without lanes still has one goal). ([B, G, 2], arc frac [B, G], valid)."""
        b = batch.batch_size
        stride = self.cfg.goal_only_stride
        xy = batch.x_road[:, :, ::stride][..., [ROAD_INDEX["x"], ROAD_INDEX["y"]]].reshape(b, -1, 2)  # [B, R*D/s, 2]
        valid = batch.x_road_valid[:, :, ::stride].reshape(b, -1)
        xy = torch.cat([torch.zeros(b, 1, 2, device=xy.device), xy], 1)
        valid = torch.cat([torch.ones(b, 1, dtype=torch.bool, device=xy.device), valid], 1)
        frac = (xy.norm(dim=-1) / self.cfg.features.anchors.length_m).clamp(max=2.0)
        return xy, frac, valid

    # ------------------------------------------------------------------ training

    def loss(self, batch: PiHBatch) -> PiHLosses:
        """Teacher-forced loss: longitudinal on the ground-truth anchor, decoder on the true goal."""
        cfg = self.cfg
        b = batch.batch_size
        bi = torch.arange(b, device=batch.x_tar.device)
        z = self.encode(batch)  # [B, H]
        final = batch.future_xy[:, -1]  # [B, 2]
        moving = ~batch.standing
        zero = z.sum() * 0.0
        if self.lateral is not None:
            anchors, valid, _ = self.anchors(batch)
            logits, offsets, e_p = self.lateral(z, self.anchor_embeddings(batch), valid)
            probs = masked_softmax(logits, valid)
            # Lateral label: least mean distance to the GT path over its real waypoints.
            real = batch.gt_path_real.to(anchors.dtype)  # [B, M]
            real = torch.where(moving.unsqueeze(-1), real, torch.ones_like(real))
            dist = (anchors - batch.gt_path.unsqueeze(1)).norm(dim=-1)  # [B, L, M]
            mean_d = (dist * real.unsqueeze(1)).sum(-1) / real.sum(-1, keepdim=True).clamp(min=1)
            label = mean_d.masked_fill(~valid, float("inf")).argmin(-1)  # [B]
            lat_cls = (_bce_on_probs(probs, label, valid) * moving).sum() / moving.sum().clamp(min=1)
            off = offsets[bi, label]  # [B, M, 2]
            target = batch.gt_path - anchors[bi, label]
            reg = F.smooth_l1_loss(off, target, reduction="none").sum(-1) * batch.gt_path_real  # [B, M]
            lat_reg = reg.sum() / batch.gt_path_real.sum().clamp(min=1)
            # Teacher forcing: goals on the ground-truth anchor refined by its (detached) offset.
            cand = anchors[bi, label] + off.detach()  # [B, M, 2]
            arc = self.arc_frac.expand(b, -1)
            cand_valid = torch.ones(b, self.m, dtype=torch.bool, device=cand.device)
            context = e_p[bi, label]  # [B, H]
        else:
            lat_cls = lat_reg = zero
            cand, arc, cand_valid = self.centreline_goals(batch)
            context = z
        g_logits, g_off, e_g = self.longitudinal(context, cand, arc, cand_valid)
        g_probs = masked_softmax(g_logits, cand_valid)
        g_dist = (cand - final.unsqueeze(1)).norm(dim=-1).masked_fill(~cand_valid, float("inf"))
        g_label = g_dist.argmin(-1)  # [B]
        goal_cls = _bce_on_probs(g_probs, g_label, cand_valid).mean()
        goal_reg = F.smooth_l1_loss(g_off[bi, g_label], final - cand[bi, g_label], reduction="none").sum(-1).mean()
        traj = self.decoder(z, context, e_g[bi, g_label], final)  # [B, F, 2]
        fv = batch.future_valid.to(traj.dtype)
        traj_l = (F.smooth_l1_loss(traj, batch.future_xy, reduction="none").sum(-1) * fv).sum() / fv.sum().clamp(min=1)
        total = cfg.alpha * (lat_cls + lat_reg) + cfg.beta * (goal_cls + goal_reg) + cfg.gamma * traj_l
        return PiHLosses(total, lat_cls, lat_reg, goal_cls, goal_reg, traj_l)

    # ------------------------------------------------------------------ inference

    @torch.no_grad()
    def forward(
        self, batch: PiHBatch, num_paths: int = 6, num_goals: int = 8, num_modes: int = 6, timings: dict | None = None
    ) -> PiHOutput:
        """Full hierarchical inference with the trajectory selector (L̄, M̄, K).

        ``timings``, if given, receives "selector_ms" (the K-means selector's share)."""
        b = batch.batch_size
        dev = batch.x_tar.device
        bi = torch.arange(b, device=dev)
        z = self.encode(batch)
        anchors, valid, is_road = self.anchors(batch)
        if self.lateral is not None:
            logits, offsets, e_p = self.lateral(z, self.anchor_embeddings(batch), valid)
            probs = masked_softmax(logits, valid)  # [B, L]
            lb = min(num_paths, anchors.shape[1])
            path_prob, path_index = probs.topk(lb, dim=-1)  # [B, Lb]
            path_valid = torch.gather(valid, 1, path_index) & (path_prob > 0)
            path_xy = (anchors + offsets)[bi.unsqueeze(1), path_index]  # [B, Lb, M, 2]
            context = e_p[bi.unsqueeze(1), path_index]  # [B, Lb, H]
            cand = path_xy
            arc = self.arc_frac.expand(b, lb, -1)
            cand_valid = path_valid.unsqueeze(-1).expand(-1, -1, self.m)
        else:
            offsets = torch.zeros_like(anchors)
            probs = torch.zeros(b, 0, device=dev)
            lb = 1
            path_index = torch.full((b, 1), -1, dtype=torch.long, device=dev)
            path_prob = torch.ones(b, 1, device=dev)
            path_valid = torch.ones(b, 1, dtype=torch.bool, device=dev)
            path_xy = torch.zeros(b, 1, self.m, 2, device=dev)
            g_xy, g_arc, g_valid = self.centreline_goals(batch)
            cand, arc, cand_valid = g_xy.unsqueeze(1), g_arc.unsqueeze(1), g_valid.unsqueeze(1)
            context = z.unsqueeze(1)
            num_goals = num_goals * num_paths  # the same trajectory budget, all from one goal set
        g = cand.shape[2]
        g_logits, g_off, e_g = self.longitudinal(
            context.reshape(b * lb, -1),
            cand.reshape(b * lb, g, 2),
            arc.reshape(b * lb, g),
            cand_valid.reshape(b * lb, g),
        )
        g_probs = masked_softmax(g_logits, cand_valid.reshape(b * lb, g)).reshape(b, lb, g)
        g_off = g_off.reshape(b, lb, g, 2)
        e_g = e_g.reshape(b, lb, g, -1)
        mb = min(num_goals, g)
        goal_prob, goal_index = g_probs.topk(mb, dim=-1)  # [B, Lb, Mb]
        goal_xy = torch.gather(cand + g_off, 2, goal_index.unsqueeze(-1).expand(-1, -1, -1, 2))
        e_goal = torch.gather(e_g, 2, goal_index.unsqueeze(-1).expand(-1, -1, -1, e_g.shape[-1]))
        mode_valid = torch.gather(cand_valid, 2, goal_index) & (goal_prob > 0) & path_valid.unsqueeze(-1)
        joint = path_prob.unsqueeze(-1) * goal_prob * mode_valid
        decoded = self.decoder(
            z[:, None, None].expand(-1, lb, mb, -1), context.unsqueeze(2).expand(-1, -1, mb, -1), e_goal, goal_xy
        )
        t_sel = time.perf_counter()
        sel = select_trajectories(
            decoded.reshape(b, lb * mb, -1, 2), joint.reshape(b, -1), mode_valid.reshape(b, -1), num_modes
        )
        if timings is not None:
            timings["selector_ms"] = (time.perf_counter() - t_sel) * 1e3
        return PiHOutput(
            anchors=anchors,
            anchor_valid=valid,
            anchor_is_road=is_road,
            lateral_prob=probs,
            lateral_offset=offsets,
            path_index=path_index.masked_fill(~path_valid, -1),
            path_prob=path_prob * path_valid,
            path_valid=path_valid,
            path_xy=path_xy,
            goal_candidates=cand,
            goal_prob=g_probs,
            goal_offset=g_off,
            goal_index=goal_index,
            goal_xy=goal_xy,
            joint_prob=joint,
            mode_valid=mode_valid,
            decoded=decoded,
            assignment=sel.assignment,
            trajectories=sel.trajectories,
            scores=sel.scores,
            trajectory_valid=sel.valid,
        )
