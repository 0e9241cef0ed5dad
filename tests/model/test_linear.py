"""The model's linear layers (more.model.encoders.linear): float32 CPU inference on
oneDNN's inner product, everything else on ``F.linear``; the same products to float32
rounding, checked against float64."""

from __future__ import annotations

import os
import subprocess
import sys
from typing import Any

import pytest
import torch
import torch.autograd.forward_ad as fwAD
import torch.nn.functional as F
from torch import Tensor, nn

from more.model import encoders as E
from more.model import traced as T
from more.model.config import model_config
from more.model.world_model import WorldModel, build_model

pytestmark = pytest.mark.skipif(not E.ONEDNN_LINEAR, reason="this torch has no oneDNN")


def _inputs() -> dict[str, Tensor]:
    g = torch.Generator().manual_seed(0)
    return {
        "3-d": torch.randn(4, 50, 48, generator=g),
        "4-d": torch.randn(2, 3, 50, 48, generator=g),
        "expanded": torch.randn(1, 50, 48, generator=g).expand(4, -1, -1),
        "transposed": torch.randn(4, 48, 50, generator=g).transpose(1, 2),
        "empty": torch.randn(0, 48, generator=g),
    }


def _weights(name: str) -> Tensor:
    g = torch.Generator().manual_seed(1)
    if name == "rows":  # a slice of rows, as the attention's q and k, v projections take
        return torch.randn(96, 48, generator=g)[32:64]
    if name == "columns":  # not contiguous
        return torch.randn(32, 96, generator=g)[:, ::2]
    return torch.randn(32, 48, generator=g)


@pytest.mark.parametrize("name", [*_inputs(), "1-d"])
@pytest.mark.parametrize("weights", ["plain", "rows", "columns"])
@pytest.mark.parametrize("bias", [True, False])
def test_onednn_products_match_float64(name: str, weights: str, bias: bool) -> None:
    x = torch.randn(48) if name == "1-d" else _inputs()[name]
    w = _weights(weights)
    b = torch.randn(32, generator=torch.Generator().manual_seed(2)) if bias else None
    with torch.inference_mode():
        mine = E.linear(x, w, b)
        mkl = F.linear(x, w, b)
    want = F.linear(x.double(), w.double(), None if b is None else b.double())
    assert mine.shape == want.shape and mine.dtype == torch.float32
    # float32 sums of 48 products of unit normals: errors of a few 1e-6 at most
    torch.testing.assert_close(mine.double(), want, rtol=0, atol=2e-5)
    torch.testing.assert_close(mine, mkl, rtol=0, atol=2e-5)


def _ops(fn: nn.Module, *args: Tensor) -> set[str]:
    """The ops a trace of ``fn`` records."""
    graph = torch.jit.trace(fn, args, check_trace=False).inlined_graph
    return {node.kind() for node in graph.nodes()}


def test_only_float32_cpu_inference_goes_to_onednn(monkeypatch: pytest.MonkeyPatch) -> None:
    lin, lin64 = E.Linear(48, 32), E.Linear(48, 32).double()
    x = torch.randn(4, 50, 48)
    with torch.inference_mode():
        assert "mkldnn::_linear_pointwise" in _ops(lin, x)
        assert "aten::linear" in _ops(lin64, x.double())
        with torch.autocast("cpu", dtype=torch.bfloat16):  # bf16: torch's own path
            assert "aten::linear" in _ops(lin, x)
        monkeypatch.setattr(E, "ONEDNN_LINEAR", False)
        assert "aten::linear" in _ops(lin, x)
    monkeypatch.setattr(E, "ONEDNN_LINEAR", True)
    x.requires_grad_(True)
    out = lin(x)  # gradients: F.linear and its backward
    out.sum().backward()
    assert x.grad is not None
    torch.testing.assert_close(x.grad, lin.weight.sum(0).expand_as(x))


def _tiny() -> WorldModel:
    torch.manual_seed(0)
    model = build_model(model_config("tiny")).eval()
    assert isinstance(model, WorldModel)
    return model


@pytest.mark.filterwarnings("ignore:TF32 acceleration:UserWarning")  # torch's, from flags()
def test_fallbacks_are_f_linear(monkeypatch: pytest.MonkeyPatch) -> None:
    """What oneDNN's op refuses or gets wrong goes to ``F.linear``: no input features, a
    bias that broadcasts, forward-mode AD (its tangent), oneDNN switched off."""
    x, w = torch.randn(5, 48), torch.randn(32, 48)
    with torch.inference_mode():
        for args in ((torch.randn(5, 0), torch.randn(32, 0), torch.randn(32)),
                     (x, w, torch.randn(1))):  # fmt: skip
            assert torch.equal(E.linear(*args), F.linear(*args))
        with torch.backends.mkldnn.flags(enabled=False):
            assert "aten::linear" in _ops(E.Linear(48, 32), x)
    dx = torch.randn(5, 48)
    with torch.no_grad():
        jvp = torch.func.jvp(lambda v: E.linear(v, w), (x,), (dx,))
    torch.testing.assert_close(jvp[1], F.linear(dx, w))
    with torch.no_grad(), fwAD.dual_level():  # forward AD without torch.func
        out = fwAD.unpack_dual(E.linear(fwAD.make_dual(x, dx), w))
    assert out.tangent is not None
    torch.testing.assert_close(out.tangent, F.linear(dx, w))


def test_scripting_can_be_switched_off_before_import() -> None:
    code = "from more.model import encoders as E; print(E.ONEDNN_LINEAR, E._onednn_linear)"
    env = {**os.environ, "MORE_ONEDNN_LINEAR": "0"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, check=True)  # fmt: skip
    assert out.stdout.split() == ["False", "None"]


def test_every_linear_layer_of_the_model_is_routed(monkeypatch: pytest.MonkeyPatch) -> None:
    """No layer is left on MKL (modules and functional calls alike), and the model's
    float32 predictions move by float32 rounding only when its layers change library."""
    model = _tiny()
    plain = [m for m in model.modules() if isinstance(m, nn.Linear) and type(m) is not E.Linear]
    assert plain == []
    g = torch.Generator().manual_seed(0)
    obj = torch.randn(6, 8, 512, 3, generator=g) * 0.04
    tool = torch.randn(6, 9, 100, 3, generator=g) * 0.01 + 0.08
    with torch.inference_mode():
        mine = model(obj, tool)
        ops = _ops(_Next(model), obj, tool)
        assert "mkldnn::_linear_pointwise" in ops and "aten::linear" not in ops
        monkeypatch.setattr(E, "ONEDNN_LINEAR", False)
        theirs = model(obj, tool)
        ops = _ops(_Next(model), obj, tool)
        assert "mkldnn::_linear_pointwise" not in ops and "aten::linear" in ops
    assert mine.logits is not None and theirs.logits is not None
    torch.testing.assert_close(mine.next, theirs.next, rtol=0, atol=1e-6)
    torch.testing.assert_close(mine.logits, theirs.logits, rtol=0, atol=1e-4)


class _Next(nn.Module):
    def __init__(self, model: WorldModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, obj: Tensor, tool: Tensor) -> Tensor:
        return self.model(obj, tool).next


@pytest.mark.filterwarnings("ignore:TF32 acceleration:UserWarning")  # torch's, from flags()
def test_a_trace_is_kept_per_linear_library(monkeypatch: pytest.MonkeyPatch) -> None:
    model = _tiny()
    fixed = T.FixedRoute(model)
    obj = torch.randn(4, 8, 512, 3) * 0.04
    tool = torch.randn(4, 9, 100, 3) * 0.01 + 0.08
    labels = torch.zeros(4, dtype=torch.long)
    outs = {}
    with torch.inference_mode():
        for onednn in (True, False):
            monkeypatch.setattr(E, "ONEDNN_LINEAR", onednn)
            want = model(obj, tool, "label", labels, False).next
            for _ in range(3):  # the second call records
                outs[onednn] = fixed(obj, tool, "label", labels, False).next
                assert torch.equal(outs[onednn], want)
    assert len(T._traces(model).done) == 2
    # oneDNN turned off by torch's own flags: the MKL trace serves, none is added.
    done, served = T._traces(model).done, []

    def counted(trace: Any, on: bool) -> Any:
        def call(*args: Tensor) -> Tensor:
            served.append(on)
            return trace(*args)

        return call

    for key, trace in list(done.items()):
        done[key] = counted(trace, key[-1])
    monkeypatch.setattr(E, "ONEDNN_LINEAR", True)
    with torch.inference_mode(), torch.backends.mkldnn.flags(enabled=False):
        assert not E.onednn_linear_on()
        out = fixed(obj, tool, "label", labels, False).next
    assert served == [False] and torch.equal(out, outs[False])
    assert len(done) == 2


def test_an_mlps_gelu_runs_inside_the_first_layers_onednn_call(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """In float32 CPU inference the GELU is oneDNN's post-op of the first product (no
    separate pass); it equals torch's GELU of torch's product to float32 rounding, and
    with gradients on, or oneDNN off, the layers run as torch's ops."""
    mlp = E.mlp(64, 128, 32)
    x = torch.randn(6, 300, 64) * 2.0
    first, _, last = mlp
    want = F.linear(F.gelu(F.linear(x, first.weight, first.bias)), last.weight, last.bias)
    with torch.inference_mode():
        ops = _ops(mlp, x)
        assert "aten::gelu" not in ops and "mkldnn::_linear_pointwise" in ops
        torch.testing.assert_close(mlp(x), want, rtol=0, atol=2e-6)
        monkeypatch.setattr(E, "ONEDNN_LINEAR", False)
        assert {"aten::gelu", "aten::linear"} <= _ops(mlp, x)
        torch.testing.assert_close(mlp(x), want, rtol=0, atol=0)
    monkeypatch.setattr(E, "ONEDNN_LINEAR", True)
    got = mlp(x)  # gradients on: torch's ops, whose backward exists
    got.sum().backward()
    assert first.weight.grad is not None
    torch.testing.assert_close(got.detach(), want.detach(), rtol=0, atol=0)
