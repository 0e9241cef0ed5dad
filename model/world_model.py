"""MoRE, its learned baselines and the heuristic, behind one predict-the-next-cloud interface.

A model maps

- ``obj_hist (B, H', N, 3)``: the last H' object clouds, the current one last;
- ``tool_hist (B, H'+1, M, 3)``: the tool clouds at the same frames plus the
  next one, i.e. the commanded tool motion (the action);

to the next object cloud ``(B, N, 3)``, all in metres in the world frame.
Internally every cloud is centred on the current object centroid and scaled by
``coord_scale``; predictions are mapped back.

Routing (``routing=``): ``"gate"`` picks one expert per sample by the gate's
argmax (inference, and MoRE's joint fine-tuning); ``"label"`` picks the
expert of the sample's regime label (MoRE's warm-up stage); ``"soft"`` mixes
the experts by the gate's softmax (the implicit-router baseline).
:func:`rollout` feeds predictions back into the history for multi-step
prediction.

``WorldModel.precision`` (``fp32`` or ``bf16``, :mod:`more.model.device`) is the
precision of the network's layers at inference; the geometric inputs are computed
before them and each expert's last step after them, in the input's dtype.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, NamedTuple

import torch
from torch import Tensor, nn

from more.core.errors import MoreError
from more.core.geometry import object_centre
from more.model.config import ModelConfig
from more.model.device import network_precision
from more.model.encoders import Block, MotionEncoder, StaticEncoder, mlp
from more.model.experts import (
    CONTACT_FEATURES,
    DisplacementExpert,
    Gate,
    MotionPrior,
    RigidExpert,
    contact_features,
    grip_statistics,
    motion_prior,
    motion_statistics,
    tool_statistics,
)

Routing = Literal["gate", "label", "soft"]


class Prediction(NamedTuple):
    next: Tensor
    """``(B, N, 3)`` predicted next object cloud, metres, world frame."""
    logits: Tensor | None
    """``(B, K)`` gate logits, or None for methods without a gate."""
    route: Tensor | None
    """``(B,)`` index of the expert that produced ``next`` (hard routing), else None."""


class Geometry(NamedTuple):
    """The inputs of the network, in scaled coordinates, computed before it in the
    input's dtype whatever the network's precision."""

    oh: Tensor
    """``(B, H', N, 3)`` object history, centred on the current centroid."""
    th: Tensor
    """``(B, H'+1, M, 3)`` tool history and the commanded next tool cloud."""
    cur: Tensor
    """``(B, N, 3)`` the current object cloud."""
    tool_step: Tensor
    """``(B, 3)`` the tool's commanded mean step."""
    contact: Tensor | None
    """``(B, N, CONTACT_FEATURES)`` :func:`~more.model.experts.contact_features`, or None."""
    prior: MotionPrior | None
    """:func:`~more.model.experts.motion_prior`, or None."""
    stats: Tensor | None
    """The gate's hand-made statistics, or None."""


class WorldModel(nn.Module):
    """The learned models: MoRE and the learned baselines (``cfg.method`` picks)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.method == "heuristic":
            raise MoreError("the heuristic has no network; build it with build_model()")
        self.cfg = cfg
        moe = cfg.method == "implicit-moe"
        self.static = StaticEncoder(cfg)
        self.motion = MotionEncoder(cfg, moe=moe)
        self.fusion = nn.ModuleList(
            Block(cfg, moe=moe, cross=True) for _ in range(cfg.fusion_blocks)
        )
        self.fusion_norm = nn.LayerNorm(cfg.width)
        self.contact = mlp(CONTACT_FEATURES, cfg.width, cfg.width) if cfg.tool_contact else None
        scaled, prior = cfg.tool_contact, cfg.motion_prior
        heads: list[nn.Module]
        if cfg.method in ("single-expert", "implicit-moe"):
            heads = [DisplacementExpert(cfg.width, tool_scaled=scaled, prior=prior)]
            self.gate: Gate | None = None
        else:
            heads = [
                RigidExpert(cfg.width, scaled, prior)
                if kind == "rigid_np"
                else DisplacementExpert(
                    cfg.width, cfg.grasp_follows_tool and kind == "deform_p", scaled, prior
                )
                for kind in cfg.experts
            ]
            # The statistics' width, read off a tiny dummy history (no RNG draw, so the
            # weights' initialisation does not depend on which statistics are on).
            h = cfg.history
            dummy = torch.linspace(0.0, 1.0, (h + 1) * 4 * 3).reshape(1, h + 1, 4, 3)
            probe = self._gate_statistics(dummy[:, :h], dummy, cfg.coord_scale)
            self.gate = Gate(cfg.width, len(heads), 0 if probe is None else probe.shape[-1])
        self.experts = nn.ModuleList(heads)
        self.precision = "fp32"
        """Inference precision of the network's layers, ``fp32`` or ``bf16``
        (:func:`more.model.device.network_precision`); not part of the weights."""

    @property
    def mixes(self) -> bool:
        """Whether the gate mixes the experts softly under any routing (implicit-router)."""
        return self.gate is not None and self.cfg.mixes_softly

    def _gate_statistics(self, oh: Tensor, th: Tensor, scale: float) -> Tensor | None:
        """The hand-made statistics the config hands the gate, side by side, or None."""
        cfg = self.cfg
        parts = [motion_statistics(oh)] if cfg.gate_motion_stats else []
        if cfg.gate_tool_stats:
            parts.append(tool_statistics(oh, th, scale))
        if cfg.gate_grip_stats:
            parts.append(grip_statistics(oh, th, scale))
        return torch.cat(parts, dim=-1) if parts else None

    def forward(
        self,
        obj_hist: Tensor,
        tool_hist: Tensor,
        routing: Routing = "gate",
        labels: Tensor | None = None,
        logits: bool = True,
    ) -> Prediction:
        """``logits=False`` skips the gate and its statistics where the labels route
        (``routing="label"``): they would only be reported. A planner whose route is fixed
        saves about a tenth of a ``tiny`` rollout; the predictions are the same bits.
        Where the gate chooses or mixes the experts (``"gate"``, and ``"soft"``, which a
        softly mixing model always uses) it runs whatever ``logits`` says."""
        cfg = self.cfg
        if self.mixes:
            routing = "soft"
        logits = logits or routing != "label"
        scale = cfg.coord_scale
        centre = object_centre(obj_hist[:, -1])  # (B, 1, 3)
        oh = (obj_hist - centre.unsqueeze(1)) * scale
        th = (tool_hist - centre.unsqueeze(1)) * scale
        cur = oh[:, -1]
        tool_step = th[:, -1].mean(dim=1) - th[:, -2].mean(dim=1)  # (B, 3), scaled units
        # The geometric inputs first, in float32 whatever the network's precision.
        feats = None
        if self.contact is not None:
            feats = contact_features(cur, th[:, -2], th[:, -1], tool_step, scale)
        prior = motion_prior(oh, th, scale) if cfg.motion_prior else None
        gated = self.gate is not None and logits
        stats = self._gate_statistics(oh, th, scale) if gated else None
        geo = Geometry(oh, th, cur, tool_step, feats, prior, stats)
        shared = shares_history(obj_hist)
        with network_precision(self.precision, obj_hist.device.type):
            pred, out, route = self._network(geo, shared, routing, labels, gated)
        return Prediction(pred / scale + centre, out, route)

    def _network(
        self, geo: Geometry, shared: bool, routing: Routing, labels: Tensor | None, gated: bool
    ) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """The encoders, the fusion, the gate (where ``gated``) and the routed experts, in
        scaled coordinates: ``(next cloud, logits, route)``, in the input's dtype."""
        oh, th, cur, tool_step, feats, mp, stats = geo
        if shared:
            once, _, idx, members = self.static(cur[:1])
            b = oh.shape[0]
            point_feats = once.expand(b, -1, -1)
            centres_idx, members = idx.expand(b, -1), members.expand(b, -1, -1)
        else:
            point_feats, _, centres_idx, members = self.static(cur)
        tokens = self.motion(oh, th, centres_idx, members)
        fused = point_feats
        if self.contact is not None and feats is not None:
            fused = fused + self.contact(feats)
        for blk in self.fusion:
            fused = blk(fused, tokens)
        fused = self.fusion_norm(fused)
        logits = None
        if self.gate is not None and gated:
            logits = self.gate(fused, tokens, stats).to(oh.dtype)
        route: Tensor | None = None
        if self.gate is None:
            pred = self.experts[0](fused, cur, tool_step, mp)
        elif routing == "soft":
            assert logits is not None  # forward() runs the gate where it mixes
            outs = torch.stack([e(fused, cur, tool_step, mp) for e in self.experts], dim=1)
            pred = (outs * logits.softmax(dim=-1)[:, :, None, None]).sum(dim=1)
        else:
            if routing == "label":
                if labels is None:
                    raise ValueError("routing='label' needs labels")
                route = labels
            else:
                assert logits is not None
                route = logits.argmax(dim=-1)
            if self.training:
                outs = torch.stack([e(fused, cur, tool_step, mp) for e in self.experts], dim=1)
                # Select with a gather rather than a one-hot product so that the rigid
                # expert's output comes through bit-exact (exactly rigid); touch every
                # expert so DDP sees all parameters used in every step.
                pred = outs[torch.arange(outs.shape[0], device=outs.device), route]
                pred = pred + 0.0 * outs.sum(dim=1)
            else:
                pred = self._routed(route, fused, cur, tool_step, mp)
        return pred, logits, route

    def _routed(
        self, route: Tensor, fused: Tensor, cur: Tensor, step: Tensor, mp: MotionPrior | None
    ) -> Tensor:
        """Hard routing at inference: each expert runs only on the samples routed to it
        (the others' outputs would be thrown away), and its output is copied through
        unchanged, so the rigid expert's stays exactly rigid."""
        experts = route.unique()
        if len(experts) == 1:
            return self.experts[int(experts[0])](fused, cur, step, mp)
        pred = torch.empty_like(cur)
        for k in experts.tolist():
            sel = (route == k).nonzero().squeeze(1)
            sub = None if mp is None else MotionPrior(*(x[sel] for x in mp))
            pred[sel] = self.experts[k](fused[sel], cur[sel], step[sel], sub)
        return pred


def shares_history(obj_hist: Tensor) -> bool:
    """One history expanded over the batch (a planner's candidates all start from the
    observation): ``WorldModel.forward`` encodes its geometry once, for every sample."""
    return obj_hist.shape[0] > 1 and obj_hist.stride(0) == 0


class HeuristicModel(nn.Module):
    """The heuristic baseline: every object point moves with the tool's mean translation."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.precision = "fp32"
        """As :attr:`WorldModel.precision`; the heuristic has no network to run in it."""

    def forward(
        self,
        obj_hist: Tensor,
        tool_hist: Tensor,
        routing: Routing = "gate",
        labels: Tensor | None = None,
        logits: bool = True,
    ) -> Prediction:
        step = tool_hist[:, -1].mean(dim=1) - tool_hist[:, -2].mean(dim=1)  # (B, 3)
        return Prediction(obj_hist[:, -1] + step.unsqueeze(1), None, None)


Model = WorldModel | HeuristicModel


def build_model(cfg: ModelConfig) -> Model:
    return HeuristicModel(cfg) if cfg.method == "heuristic" else WorldModel(cfg)


class Rollout(NamedTuple):
    preds: Tensor
    """``(B, S, N, 3)`` predicted clouds for the S steps."""
    logits: list[Tensor | None]
    """gate logits per step."""
    routes: list[Tensor | None]


def rollout(
    model: Callable[..., Prediction],
    obj_hist: Tensor,
    tool_seq: Tensor,
    steps: int,
    routing: Routing = "gate",
    labels: Tensor | None = None,
    truth: Tensor | None = None,
    detach: bool = True,
    logits: bool = True,
) -> Rollout:
    """Predict ``steps`` clouds autoregressively.

    Args:
        obj_hist: ``(B, H', N, 3)`` the history up to the current frame t.
        tool_seq: ``(B, H' + steps, M, 3)`` tool clouds of frames t-H'+1 .. t+steps.
        truth: ``(B, steps, N, 3)``; when given, the history is filled with the true
            clouds instead of the predictions (teacher forcing).
        detach: cut the gradient through the predictions fed back into the history
            (the paper's self-rollout).
        logits: as ``WorldModel.forward``'s (False: no gate logits under label routing).
    """
    h = obj_hist.shape[1]
    if tool_seq.shape[1] != h + steps:
        raise ValueError(f"tool_seq has {tool_seq.shape[1]} frames, need {h + steps}")
    hist = obj_hist
    preds, gate_logits, routes = [], [], []
    for s in range(steps):
        p = model(hist, tool_seq[:, s : s + h + 1], routing, labels, logits)
        preds.append(p.next)
        gate_logits.append(p.logits)
        routes.append(p.route)
        if s + 1 < steps:
            fed = truth[:, s] if truth is not None else p.next.detach() if detach else p.next
            hist = torch.cat([hist[:, 1:], fed.unsqueeze(1)], dim=1)
    return Rollout(torch.stack(preds, dim=1), gate_logits, routes)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
