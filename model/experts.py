"""The gate and the motion experts (MLP heads over the fused per-point features).

- :class:`RigidExpert` predicts one 6D rotation and a translation about the
  current centroid and warps the current cloud: its output is a rigid motion of
  the input by construction (up to float rounding).
- :class:`DisplacementExpert` predicts one displacement per point; with
  ``follows_tool`` the displacement is a residual on the tool's translation this step
  (the prehensile expert: a grasped object is carried by the gripper).

Both start at "nothing moves" (zero displacement, identity rotation), which is
also what most frames of an episode show before the tool touches the object. With a
:class:`MotionPrior` (``motion_prior`` in the config) they start instead at "keeps
moving as in the last step", scaled by how the tool's speed changed; see
:func:`motion_prior`.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from more.core.geometry import (
    argmin_last,
    best_rigid_fit,
    rotation_6d_to_matrix,
    scale_rotation,
    squared_distance_factors,
)
from more.model.device import full_precision
from more.model.encoders import gather, mlp


def pool(features: Tensor) -> Tensor:
    """``(B, N, d)`` -> ``(B, 2d)``: mean and max over points."""
    return torch.cat([features.mean(dim=1), features.amax(dim=1)], dim=-1)


class Gate(nn.Module):
    """Two-layer MLP over pooled fused features and pooled motion tokens -> K logits.

    With ``stats > 0`` it also reads :func:`motion_statistics` of the object history.
    """

    def __init__(self, width: int, experts: int, stats: int = 0) -> None:
        super().__init__()
        self.net = mlp(3 * width + stats, width, experts)

    def forward(self, fused: Tensor, motion_tokens: Tensor, stats: Tensor | None = None) -> Tensor:
        parts = [pool(fused), motion_tokens.mean(dim=1)]
        if stats is not None:
            parts.append(stats)
        return self.net(torch.cat(parts, dim=-1))


def motion_statistics(obj_hist: Tensor) -> Tensor:
    """``(B, H', N, 3)`` -> ``(B, 2 (H'-1))``: per history step, how far the cloud moved and
    how far that move is from the best rigid motion (log-scaled).

    The second number is what tells a rigid object from a deformable one; the model
    could learn it from the motion tokens, but handing it to the gate directly is
    cheap (one 3x3 SVD per step) and makes routing reliable on unseen shapes.
    """
    with torch.no_grad():  # statistics of the input: no gradient flows through them
        prev, cur = obj_hist[:, :-1], obj_hist[:, 1:]
        moved = (cur - prev).norm(dim=-1).mean(dim=-1)  # (B, H'-1)
        nonrigid = step_rigidity_error(obj_hist).to(obj_hist.dtype)
    return torch.cat([torch.log(moved + 1e-4), torch.log(nonrigid + 1e-5)], dim=-1)


def step_rigidity_error(obj_hist: Tensor) -> Tensor:
    """``(B, H', N, 3)`` -> ``(B, H'-1)`` float64: :func:`~more.core.geometry.rigidity_error`
    of each history step, frame k onto frame k + 1, in closed form.

    With uniform weights the best rigid fit leaves ``|a|^2 + |b|^2 - 2 (s1 + s2 + d s3)``
    of squared residual (Kabsch: a and b centred, s the singular values of their 3x3
    covariance, d the sign that keeps the rotation proper), so no fitted cloud is formed;
    and each frame is centred once, not once per step that it ends and once per step that
    it starts. It is 3x faster than ``rigidity_error`` on an MPC batch (48 x 7 steps of
    512 points: 16.5 -> 5.5 ms for the gate's statistics). The float64 cancellation leaves
    about 1.5e-8 r of a rigid step's residual, r the cloud's RMS radius (scaled units;
    0.1-0.3 for the objects here), under the 1e-5 that :func:`motion_statistics`
    adds and under float32 input's own rounding (about 6e-8 r); float64 input fitted
    exactly, as ``rigidity_error`` fits it, reads about 1e-15.
    ``tests/model/test_speed_paths.py`` compares the two.
    """
    x = obj_hist.double()
    x = x - x.mean(dim=-2, keepdim=True)
    n = x.shape[-2]
    sq = x.square().sum(dim=(-1, -2))  # (B, H')
    cov = x[:, 1:].mT @ x[:, :-1]  # (B, H'-1, 3, 3): sum_n b_n a_n^T
    u, sv, vh = torch.linalg.svd(cov)
    d = torch.sign(torch.linalg.det(u) * torch.linalg.det(vh))
    d = torch.where(d == 0, 1.0, d)
    trace = sv[..., 0] + sv[..., 1] + d * sv[..., 2]
    residual = (sq[:, :-1] + sq[:, 1:] - 2.0 * trace).clamp_min(0.0) / n
    return residual.sqrt()


def tool_statistics(obj_hist: Tensor, tool_hist: Tensor, scale: float) -> Tensor:
    """``(B, H', N, 3)``, ``(B, >=H', M, 3)`` -> ``(B, 2 (H'-1))``: per history step, the
    object centroid's vertical step (in units of 4 mm, clamped to +-5) and how far the
    object's centroid step is from the tool's (log-scaled).

    ``motion_statistics`` tells rigid from deformable but not carried from pushed: a
    pushed object also follows the tool along the push. A carried one follows it in
    every direction, off the table too, so the lift and the slip separate the two.
    Inputs are in the model's scaled coordinates (metres times ``scale``).
    """
    h = obj_hist.shape[1]
    with torch.no_grad():
        obj_c = obj_hist.mean(dim=2)  # (B, H', 3)
        tool_c = tool_hist[:, :h].mean(dim=2)
        d_obj, d_tool = obj_c[:, 1:] - obj_c[:, :-1], tool_c[:, 1:] - tool_c[:, :-1]
        lift = (d_obj[..., 2] / (0.004 * scale)).clamp(-5.0, 5.0)
        slip = torch.log((d_obj - d_tool).norm(dim=-1) + 1e-4)
    return torch.cat([lift, slip], dim=-1)


def grip_statistics(obj_hist: Tensor, tool_hist: Tensor, scale: float) -> Tensor:
    """``(B, H', N, 3)``, ``(B, H'+1, M, 3)`` -> ``(B, H'+4)``: where the tool sits on the
    object, and how the object rises, in forms that stay readable when it moves slowly.

    - per history step, the centroid's vertical step as a signed log (0.5 mm per unit),
      then the same over the whole history;
    - at the current and the commanded next frame, the tool centroid's horizontal
      distance from the object centroid over the object's horizontal RMS radius, and its
      height above the object centroid over the object's vertical RMS spread (each
      spread plus 0.1 mm, so a flat cloud does not divide by zero; both clamped to +-10).

    :func:`tool_statistics` misses the two ends of a grasp: while the fingers close the
    object does not move, and late in the lift it rises under a millimetre a step, so a
    grasp looks like a slow push. Two fingers either side of an object put the tool's
    centroid over the object's (distance near 0, height about level); a pusher's centroid
    sits at least an object radius away and a press's sits above it. On the validation
    split, a gate refitted on a frozen ``small`` run's features with these numbers added
    routed 100 % of deform_p windows, against 98.4 % without them.
    Inputs are in the model's scaled coordinates (metres times ``scale``).
    """
    h = obj_hist.shape[1]
    with torch.no_grad():
        obj, tool = obj_hist, tool_hist[:, : h + 1]
        obj_c, tool_c = obj.mean(dim=2), tool.mean(dim=2)  # (B, H', 3), (B, H'+1, 3)
        unit = 0.0005 * scale

        def slog(x: Tensor) -> Tensor:
            return torch.sign(x) * torch.log1p(x.abs() / unit)

        rise = obj_c[:, 1:, 2] - obj_c[:, :-1, 2]
        total = obj_c[:, -1:, 2] - obj_c[:, :1, 2]
        spread = obj[:, -1].std(dim=1)  # (B, 3)
        radius = spread[:, :2].norm(dim=-1, keepdim=True) + 1e-4 * scale
        depth = spread[:, 2:] + 1e-4 * scale
        off = tool_c[:, h - 1 :] - obj_c[:, -1:]  # (B, 2, 3): current and next tool frame
        where = torch.cat([off[..., :2].norm(dim=-1) / radius, off[..., 2] / depth], dim=-1)
    return torch.cat([slog(rise), slog(total), where.clamp(-10.0, 10.0)], dim=-1)


CONTACT_FEATURES = 11
"""Width of :func:`contact_features`."""

CONTACT_RANGE = 0.005
"""Metres: the length scale of the contact indicators in :func:`contact_features`."""


def contact_features(
    current: Tensor, tool_now: Tensor, tool_next: Tensor, tool_step: Tensor, scale: float
) -> Tensor:
    """``(B, N, 3)``, ``(B, M, 3)``, ``(B, M, 3)``, ``(B, 3)`` -> ``(B, N, 11)``: where the
    tool is from each object point.

    Per point: the vector to the nearest tool point at the next (commanded) frame and
    at the current one, each squashed to unit length as it grows (``v / (1 + |v|)``
    at 1 mm per unit), two contact indicators ``exp(-d / 5 mm)``, and the tool's mean
    step (``tool_step``, in units of 5 mm). The motion tokens carry the same
    information in patches, but a pushed point moves only where the tool reaches it,
    and handing the network that distance per point is what particle-dynamics models
    do with their tool-object edges.
    Inputs are in the model's scaled coordinates (metres times ``scale``).
    """
    mm = 0.001 * scale
    parts = []
    # Autocast off: under training's --amp a bfloat16 product would pick other neighbours.
    with torch.no_grad(), full_precision(current.device.type):
        for tool in (tool_next, tool_now):
            # The nearest tool point by squared distances in matrix form (torch.cdist's
            # own form for clouds this size, without its square root of every pair),
            # then the distance exactly, from the vector to it.
            xa, ya = squared_distance_factors(current, tool)
            v = (gather(tool, argmin_last(torch.bmm(xa, ya.mT))) - current) / mm
            norm = v.norm(dim=-1, keepdim=True)
            parts.append(v / (1.0 + norm))
            parts.append(torch.exp(-norm * (mm / (CONTACT_RANGE * scale))))
        step = tool_step / (0.005 * scale)
        parts.append(step.unsqueeze(1).expand(-1, current.shape[1], -1))
    return torch.cat(parts, dim=-1)


MAX_PRIOR_RATIO = 3.0
"""Upper clamp of the tool-speed ratio that scales :func:`motion_prior`."""


class MotionPrior(NamedTuple):
    """The last step's motion of the object, scaled to the tool's commanded step."""

    rot: Tensor
    """``(B, 3, 3)`` the best rigid rotation of the last step, its angle scaled."""
    shift: Tensor
    """``(B, 3)`` the centroid's last step, scaled."""
    disp: Tensor
    """``(B, N, 3)`` each point's last step, scaled."""


def motion_prior(obj_hist: Tensor, tool_hist: Tensor, scale: float) -> MotionPrior:
    """``(B, H', N, 3)``, ``(B, H'+1, M, 3)`` -> the constant-velocity guess for the next step.

    A pushed object keeps doing roughly what it did in the last step, in proportion to
    how far the tool goes this step: the ratio is the tool's commanded centroid step
    projected on its last one, over the last one's squared length (plus (0.1 mm)^2, so a
    tool at rest gives 0), clamped to [0, 3]. The rotation (best rigid fit of the last
    step) has its angle scaled by that ratio; the centroid step and each point's step
    are scaled by it. No gradient flows through it (it is a statistic of the input).

    On the validation and training windows of a 120-episode rigid_np set, this guess
    alone, rolled out over 3 steps, has an RMSE of 2.18 mm against the heuristic's
    3.69 mm; on deform_np it is a little worse than the heuristic (2.28 against
    2.17 mm) and on a grasp (deform_p), where the tool's own step is the better guess,
    much worse (3.04 against 1.38 mm).
    Inputs are in the model's scaled coordinates (metres times ``scale``).
    """
    h = obj_hist.shape[1]
    with torch.no_grad():
        prev, cur = obj_hist[:, -2], obj_hist[:, -1]
        tool_c = tool_hist[:, h - 2 : h + 1].mean(dim=2)  # frames t-1, t, t+1
        last, step = tool_c[:, 1] - tool_c[:, 0], tool_c[:, 2] - tool_c[:, 1]
        eps = (1e-4 * scale) ** 2
        ratio = (step * last).sum(-1) / (last.square().sum(-1) + eps)
        ratio = ratio.clamp(0.0, MAX_PRIOR_RATIO)
        rot, _ = best_rigid_fit(prev.double(), cur.double())
        rot = scale_rotation(rot, ratio.double()).to(obj_hist.dtype)
        shift = ratio[:, None] * (cur.mean(dim=1) - prev.mean(dim=1))
        disp = ratio[:, None, None] * (cur - prev)
    return MotionPrior(rot, shift, disp)


class RigidExpert(nn.Module):
    """SE(3) head: 6D rotation + translation, applied about the centroid of the current cloud.

    With ``tool_scaled`` the translation also gets a learned multiple of the tool's step.
    With ``prior`` the learned rotation is applied after the prior's and the translation
    adds a learned multiple (starting at 1) of the prior's shift, so the head starts at
    the constant-velocity guess.
    """

    def __init__(self, width: int, tool_scaled: bool = False, prior: bool = False) -> None:
        super().__init__()
        self.tool_scaled = tool_scaled
        self.prior = prior
        self.net = mlp(2 * width, width, 9 + int(tool_scaled) + int(prior))
        last = self.net[-1]
        assert isinstance(last, nn.Linear)
        nn.init.zeros_(last.weight)
        with torch.no_grad():
            last.bias.zero_()
            last.bias[0] = last.bias[4] = 1.0
            if prior:
                last.bias[-1] = 1.0

    def forward(
        self, fused: Tensor, current: Tensor, tool_step: Tensor, prior: MotionPrior | None = None
    ) -> Tensor:
        """``tool_step (B, 3)``: the tool's mean translation from now to the next frame."""
        if self.prior and prior is None:
            raise ValueError("this expert was built with a motion prior; pass one")
        out = self.net(pool(fused)).to(current.dtype)
        # The motion itself in float32 even under autocast: a bfloat16 rotation or
        # product would bend the cloud by a fraction of a millimetre.
        with full_precision(current.device.type):
            rot = rotation_6d_to_matrix(out[:, :6])  # (B, 3, 3)
            centre = current.mean(dim=1, keepdim=True)
            shift = out[:, 6:9]
            if self.tool_scaled:
                shift = shift + out[:, 9:10] * tool_step
            if prior is not None and self.prior:
                rot = rot @ prior.rot
                shift = shift + out[:, -1:] * prior.shift
            return (current - centre) @ rot.mT + centre + shift[:, None]


class DisplacementExpert(nn.Module):
    """Per-point head: one displacement per point, added to the current cloud.

    With ``tool_scaled`` each point also moves by a learned multiple of the tool's step
    (a point in contact moves with the tool). With ``prior`` each point also moves by a
    learned multiple of its prior step, starting at 1, or at 0 for a ``follows_tool``
    head (a grasped object follows the fingers, not its own last step).
    """

    def __init__(
        self,
        width: int,
        follows_tool: bool = False,
        tool_scaled: bool = False,
        prior: bool = False,
    ) -> None:
        super().__init__()
        self.follows_tool = follows_tool
        self.tool_scaled = tool_scaled
        self.prior = prior
        self.net = mlp(width, width, 3 + int(tool_scaled) + int(prior))
        last = self.net[-1]
        assert isinstance(last, nn.Linear)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        if prior and not follows_tool:
            with torch.no_grad():
                last.bias[-1] = 1.0

    def forward(
        self, fused: Tensor, current: Tensor, tool_step: Tensor, prior: MotionPrior | None = None
    ) -> Tensor:
        """As :meth:`RigidExpert.forward`."""
        base = current + tool_step[:, None] if self.follows_tool else current
        out = self.net(fused).to(current.dtype)
        disp = out[..., :3]
        if self.tool_scaled:
            disp = disp + out[..., 3:4] * tool_step[:, None]
        if self.prior:
            if prior is None:
                raise ValueError("this expert was built with a motion prior; pass one")
            disp = disp + out[..., -1:] * prior.disp
        return base + disp
