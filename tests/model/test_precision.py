"""Inference in bfloat16 (``--precision bf16``): the network's products in bfloat16,
everything geometric in float32, so the rigid expert stays exactly rigid.

The float32 forward of the same weights is the reference; rigidity is the invariant.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from torch import nn

from more.core.errors import MoreError
from more.core.geometry import chamfer_distance, rigidity_error
from more.model.device import check_precision
from more.model.experts import contact_features
from more.model.world_model import WorldModel, build_model
from tests.model.conftest import small_config
from tests.model.test_world_model import _inputs, _perturbed


def _linear_dtypes(model: nn.Module, run: Callable[[], object]) -> set[torch.dtype]:
    """The dtypes the model's linear layers produced while ``run()`` ran."""
    seen: set[torch.dtype] = set()
    hooks = [
        m.register_forward_hook(lambda _m, _i, out: seen.add(out.dtype))
        for m in model.modules()
        if isinstance(m, nn.Linear)
    ]
    try:
        run()
    finally:
        for h in hooks:
            h.remove()
    return seen


def _model(scale: float) -> WorldModel:
    model = _perturbed(build_model(small_config(tool_contact=True, motion_prior=True)), scale)
    assert isinstance(model, WorldModel)
    return model


@pytest.mark.parametrize("expert", [1, 2])
@torch.no_grad()
def test_bf16_runs_the_layers_in_bfloat16_and_stays_near_float32(expert: int) -> None:
    model = _model(0.05)  # displacements of a few centimetres
    obj_hist, tool_hist = _inputs()
    labels = torch.full((3,), expert)
    outs = {}
    for precision in ("fp32", "bf16"):
        model.precision = precision

        def run(p: str = precision) -> None:
            outs[p] = model(obj_hist, tool_hist, "label", labels)

        want = torch.float32 if precision == "fp32" else torch.bfloat16
        assert _linear_dtypes(model, run) == {want}
    a, b = outs["fp32"], outs["bf16"]
    assert b.next.dtype == torch.float32 and b.logits is not None
    assert b.logits.dtype == torch.float32
    cur = obj_hist[:, -1]
    moved = float((a.next - cur).norm(dim=-1).mean())
    err = float((b.next - a.next).norm(dim=-1).mean())
    assert moved > 1e-3
    # bfloat16 keeps 8 significant bits (0.4 %) per product; a few layers deep, the
    # predicted motion is still within a few per cent of the float32 one.
    assert 0.0 < err < 0.05 * moved, (err, moved)
    assert torch.allclose(b.logits, a.logits, atol=0.05 * float(a.logits.abs().max()))


@torch.no_grad()
def test_the_rigid_expert_stays_exactly_rigid_in_bf16_and_under_training_autocast() -> None:
    model = _model(0.3)
    obj_hist, tool_hist = _inputs()
    cur = obj_hist[:, -1]
    rigid = torch.zeros(3, dtype=torch.long)
    model.precision = "bf16"
    pred = model(obj_hist, tool_hist, "label", rigid).next
    assert float((pred - cur).norm(dim=-1).mean()) > 1e-3
    assert float(rigidity_error(cur.double(), pred.double()).max()) < 1e-6
    # fp32 inside an autocast the caller opened (training's --amp): the caller's
    # autocast holds for the layers, and the rigid motion is still float32.
    model.precision = "fp32"
    with torch.autocast("cpu", dtype=torch.bfloat16):
        seen = _linear_dtypes(model, lambda: model(obj_hist, tool_hist, "label", rigid))
        pred = model(obj_hist, tool_hist, "label", rigid).next
    assert seen == {torch.bfloat16}
    assert pred.dtype == torch.float32
    assert float(rigidity_error(cur.double(), pred.double()).max()) < 1e-6


def test_the_geometric_inputs_ignore_an_outer_autocast() -> None:
    # Training's --amp opens autocast around the whole forward: the contact features'
    # nearest tool points and the Chamfer minima must not move to bfloat16 products.
    g = torch.Generator().manual_seed(6)
    cur = torch.randn(2, 64, 3, generator=g) * 0.3
    now = torch.randn(2, 20, 3, generator=g) * 0.3 + 0.2
    nxt = now + 0.01
    step = (nxt - now).mean(dim=1)
    plain = contact_features(cur, now, nxt, step, 10.0)
    cd = chamfer_distance(cur, now, reduction="none")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        torch.testing.assert_close(
            contact_features(cur, now, nxt, step, 10.0), plain, rtol=0, atol=0
        )
        torch.testing.assert_close(chamfer_distance(cur, now, reduction="none"), cd)


def test_an_unknown_precision_gets_one_line() -> None:
    assert check_precision("bf16") == "bf16"
    with pytest.raises(MoreError, match="--precision 'fp16': choose fp32, or bf16"):
        check_precision("fp16")
