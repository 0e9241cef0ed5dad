"""The gate and the motion experts (MLP heads over the fused per-point features).

- :class:`RigidExpert` predicts one 6D rotation and a translation about the
  current centroid and warps the current cloud: its output is a rigid motion of
  the input by construction (up to float rounding).
- :class:`DisplacementExpert` predicts one displacement per point.

Both start at "nothing moves" (zero displacement, identity rotation), which is
also what most frames of an episode show before the tool touches the object.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from more.core.geometry import rotation_6d_to_matrix
from more.model.encoders import mlp


def pool(features: Tensor) -> Tensor:
    """``(B, N, d)`` -> ``(B, 2d)``: mean and max over points."""
    return torch.cat([features.mean(dim=1), features.amax(dim=1)], dim=-1)


class Gate(nn.Module):
    """Two-layer MLP over pooled fused features and pooled motion tokens -> K logits."""

    def __init__(self, width: int, experts: int) -> None:
        super().__init__()
        self.net = mlp(3 * width, width, experts)

    def forward(self, fused: Tensor, motion_tokens: Tensor) -> Tensor:
        return self.net(torch.cat([pool(fused), motion_tokens.mean(dim=1)], dim=-1))


class RigidExpert(nn.Module):
    """SE(3) head: 6D rotation + translation, applied about the centroid of the current cloud."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.net = mlp(2 * width, width, 9)
        last = self.net[-1]
        assert isinstance(last, nn.Linear)
        nn.init.zeros_(last.weight)
        with torch.no_grad():
            last.bias.copy_(torch.tensor([1.0, 0, 0, 0, 1.0, 0, 0, 0, 0]))

    def forward(self, fused: Tensor, current: Tensor) -> Tensor:
        out = self.net(pool(fused))
        rot = rotation_6d_to_matrix(out[:, :6])  # (B, 3, 3)
        centre = current.mean(dim=1, keepdim=True)
        return (current - centre) @ rot.mT + centre + out[:, None, 6:]


class DisplacementExpert(nn.Module):
    """Per-point head: one displacement per point, added to the current cloud."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.net = mlp(width, width, 3)
        last = self.net[-1]
        assert isinstance(last, nn.Linear)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    def forward(self, fused: Tensor, current: Tensor) -> Tensor:
        return current + self.net(fused)
