"""Parameter counts of every named size, against a count written out from the architecture.

The independent count below follows docs/model.md's description of the network
layer by layer (linear layers, layer norms, multi-head attention), not the
modules' code; the gate's statistics widths come from their documented shapes:
motion and tool statistics 2 (H'-1) each, grip statistics H'+4. The models are
built on torch's meta device, so even paper-1b takes no memory.
"""

from __future__ import annotations

import re

import pytest
import torch

from more.model import config as config_module
from more.model.config import SIZES, ModelConfig, model_config
from more.model.experts import CONTACT_FEATURES
from more.model.world_model import build_model, count_parameters


def linear(i: int, o: int) -> int:
    return i * o + o


def mlp(i: int, h: int, o: int) -> int:
    return linear(i, h) + linear(h, o)


def norm(d: int) -> int:
    return 2 * d


def attention(d: int) -> int:
    return 4 * d * d + 4 * d  # q, k, v and out projections with biases


def block(c: ModelConfig, cross: bool = False, moe: bool = False) -> int:
    d = c.width
    hidden = d * (c.fusion_ffn_ratio if cross else c.ffn_ratio)
    experts = len(c.experts)
    ff = linear(d, experts) + experts * mlp(d, hidden, d) if moe else mlp(d, hidden, d)
    return norm(d) * (3 if cross else 2) + attention(d) + ff


def expected(c: ModelConfig) -> int:
    d, h = c.width, c.history
    pe = 3 + 6 * c.pe_frequencies
    patch = mlp(3, d // 2, d // 2) + mlp(d, d, d) + mlp(pe, d, d)
    moe = c.method == "implicit-moe"  # mixture feed-forwards in the motion and fusion blocks
    static = patch + c.static_blocks * block(c) + norm(d) + mlp(pe, d, d) + mlp(2 * d, d, d)
    motion = mlp(3 * (h - 1) + pe, d, d) + mlp(3 * (h + 1) + pe, d, d) + 2 * mlp(pe, d, d)
    motion += 2 * d + c.motion_blocks * block(c, moe=moe) + norm(d)
    fusion = c.fusion_blocks * block(c, cross=True, moe=moe) + norm(d)
    contact = mlp(CONTACT_FEATURES, d, d) if c.tool_contact else 0
    extra = int(c.tool_contact) + int(c.motion_prior)  # per-head scale outputs
    if c.method in ("single-expert", "implicit-moe"):
        heads, gate = mlp(d, d, 3 + extra), 0
    else:
        heads = sum(
            mlp(2 * d, d, 9 + extra) if kind == "rigid_np" else mlp(d, d, 3 + extra)
            for kind in c.experts
        )
        stats = (2 * (h - 1)) * (int(c.gate_motion_stats) + int(c.gate_tool_stats))
        stats += (h + 4) * int(c.gate_grip_stats)
        gate = mlp(3 * d + stats, d, len(c.experts))
    return static + motion + fusion + contact + heads + gate


@pytest.mark.parametrize("size", list(SIZES))
@pytest.mark.parametrize("method", ["more", "single-expert", "implicit-router", "implicit-moe"])
def test_parameter_count_matches_the_architecture(size: str, method: str) -> None:
    cfg = model_config(size, method)
    with torch.device("meta"):
        model = build_model(cfg)
    assert count_parameters(model) == expected(cfg)


def test_the_size_table_in_the_config_docstring_is_true() -> None:
    doc = config_module.__doc__ or ""
    rows = re.findall(r"^\| (\S+) \| .* \| ([\d.]+) ([MB]) \|$", doc, re.MULTILINE)
    assert [r[0] for r in rows] == list(SIZES)
    for size, value, unit in rows:
        count = expected(model_config(size))
        shown = count / (1e6 if unit == "M" else 1e9)
        digits = len(value.split(".")[1]) if "." in value else 0
        assert round(shown, digits) == float(value), (size, count)
