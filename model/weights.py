"""Reading safetensors weights and comparing them with a module's state (shared by the
checkpoint loader and the pretrained-encoder loader)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
from safetensors.torch import load_file

from more.core.errors import MoreError


def read_safetensors(path: Path) -> dict[str, torch.Tensor]:
    try:
        return load_file(str(path))
    except Exception as exc:  # safetensors raises its own error types
        raise MoreError(f"{path}: not a safetensors file ({exc})") from None


def state_mismatch(
    mine: Mapping[str, torch.Tensor], state: Mapping[str, torch.Tensor]
) -> tuple[list[str], list[str], list[str]]:
    """Sorted ``(missing, unexpected, mis-shaped)`` keys of ``state`` against ``mine``."""
    missing = sorted(set(mine) - set(state))
    unexpected = sorted(set(state) - set(mine))
    shapes = sorted(k for k in mine if k in state and state[k].shape != mine[k].shape)
    return missing, unexpected, shapes
