"""Traced fixed-route steps (more.model.traced) replay the model's own calls: the same bits
as the model on every input, on the shipped weights and a planner's push candidates."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from more.core.geometry import argmin_last, smallest_k, squared_distance_factors
from more.model import traced as T
from more.model.checkpoint import load_model
from more.model.config import model_config
from more.model.world_model import WorldModel, build_model, rollout
from more.plan import mpc as M
from more.sim.driver import SimDriver, SimDriverConfig
from more.sim.tasks import get_task

H, STEPS, B = 8, 6, 6


@pytest.fixture(scope="module")
def scene() -> tuple[torch.Tensor, torch.Tensor]:
    """A push-box observation as a still history, and six push candidates' tool clouds."""
    with SimDriver(SimDriverConfig(get_task("push-box"), 0)) as d:
        obs = d.observe()
        cands = M.push_candidates(
            obs.object_points, obs.tool_pose, d.tool_points_at, M.MPCConfig(), H,
            np.random.default_rng(0),
        )  # fmt: skip
    hist = torch.as_tensor(np.repeat(obs.object_points[None], H, axis=0), dtype=torch.float32)
    tool = torch.as_tensor(cands.tool_seq[:: len(cands.tool_seq) // B][:B], dtype=torch.float32)
    return hist, tool[:, : H + STEPS]


def _model(name: str, precision: str) -> WorldModel:
    model = load_model(name)[0]
    assert isinstance(model, WorldModel)
    model.precision = precision
    return model


@pytest.mark.parametrize(
    ("name", "precision"),
    [("more-small-v1", "bf16"), ("single-expert-small-v1", "fp32"),
     pytest.param("more-small-v1", "fp32", marks=pytest.mark.slow),
     pytest.param("single-expert-small-v1", "bf16", marks=pytest.mark.slow)],
)  # fmt: skip
def test_traced_rollouts_are_the_models_bits(
    name: str, precision: str, scene: tuple[torch.Tensor, torch.Tensor]
) -> None:
    hist, tool = scene
    model = _model(name, precision)
    fixed = T.FixedRoute(model)
    # Each candidate's tool reaches other object points from one step to the next: a
    # trace that kept the NumPy nearest-point search of its recording as a constant
    # would contact the wrong points in every replay.
    cur = hist[-1].expand(B, -1, -1)
    near = [argmin_last(torch.bmm(*_factors(cur, tool[:, H + s]))) for s in range(STEPS)]
    assert all(not torch.equal(near[s], near[s + 1]) for s in range(STEPS - 1))
    with torch.inference_mode():
        for route in range(len(model.experts)):
            labels = torch.full((B,), route)
            # The planner's history (one observation expanded over the batch: its first
            # step encodes it once) and a history of its own per sample.
            for oh in (hist.expand(B, -1, -1, -1), hist.expand(B, -1, -1, -1).contiguous()):
                eager = rollout(model, oh, tool, STEPS, "label", labels, logits=False)
                moved = (eager.preds[:, -1] - hist[-1]).norm(dim=-1).mean()
                assert float(moved) > 1e-3  # the clouds move: the inputs differ step to step
                # A key is traced on its second call, and a trace's graph is optimised
                # after its first run: the expanded history's first step runs traced
                # in the second and third rollouts.
                for _ in range(3):
                    again = rollout(fixed, oh, tool, STEPS, "label", labels, logits=False)
                    assert torch.equal(again.preds, eager.preds)
                    assert again.logits == [None] * STEPS
                    for mine, theirs in zip(again.routes, eager.routes, strict=True):
                        assert (mine is None) == (theirs is None)  # None without a gate
                        assert mine is None or theirs is None or torch.equal(mine, theirs)
    # Per route, the expanded history's first step and every other step: two traces each.
    assert len(T._traces(model).done) == 2 * len(model.experts)


def _factors(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    xa, ya = squared_distance_factors(x, y)
    return xa, ya.mT


def test_calls_a_trace_cannot_serve_go_to_the_model(
    scene: tuple[torch.Tensor, torch.Tensor],
) -> None:
    hist, tool = scene
    model = _model("more-small-v1", "fp32")
    fixed = T.FixedRoute(model)
    oh, step_tool = hist.expand(B, -1, -1, -1).contiguous(), tool[:, : H + 1]
    mixed = torch.tensor([0, 1, 2, 0, 1, 2])
    zeros = torch.zeros(B, dtype=torch.long)
    cases = [("gate", None, True), ("label", mixed, False), ("label", zeros, True)]
    with torch.inference_mode():
        for _ in range(3):
            for routing, labels, logits in cases:
                mine = fixed(oh, step_tool, routing, labels, logits)
                theirs = model(oh, step_tool, routing, labels, logits)
                assert torch.equal(mine.next, theirs.next)
                assert (mine.logits is None) == (theirs.logits is None) == (not logits)
                if mine.logits is not None and theirs.logits is not None:
                    assert torch.equal(mine.logits, theirs.logits)
    labels = torch.zeros(B, dtype=torch.long)
    for _ in range(3):  # with gradients: the model itself
        out = fixed(oh, step_tool, "label", labels, False)
    assert out.next.requires_grad
    assert T._traces(model).done == {}


def test_the_planner_traces_and_keeps_its_predictions(
    scene: tuple[torch.Tensor, torch.Tensor],
) -> None:
    """``ModelPredictor`` with traced steps against one without: the same predictions,
    for chunks of two sizes (30 candidates in chunks of 24)."""
    hist, _ = scene
    model = _model("more-small-v1", "bf16")
    with SimDriver(SimDriverConfig(get_task("push-box"), 0)) as d:
        obs = d.observe()
        cands = M.push_candidates(obs.object_points, obs.tool_pose, d.tool_points_at,
                                  M.MPCConfig(), H, np.random.default_rng(1))  # fmt: skip
    cands = M.Candidates(cands.start[:30], cands.poses[:30], cands.widths[:30],
                         cands.tool_seq[:30], cands.kind)  # fmt: skip
    plain = M.ModelPredictor(model, H, trace=False)
    fast = M.ModelPredictor(model, H)
    plain.route = fast.route = 0
    want = plain.predict(hist.numpy(), cands)
    for _ in range(3):
        assert np.array_equal(fast.predict(hist.numpy(), cands), want)
    shapes = {key[0][0] for key in T._traces(model).done}
    assert shapes == {24, 6}


def test_traces_stop_at_the_cap_and_later_keys_run_the_model(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    model = _tiny()
    monkeypatch.setattr(T, "MAX_TRACES", 1)
    fixed = T.FixedRoute(model)
    g = torch.Generator().manual_seed(1)
    with torch.inference_mode():
        for b in (3, 4):  # two keys: two batch sizes
            obj = torch.randn(b, 8, 64, 3, generator=g) * 0.04
            tool = torch.randn(b, 9, 16, 3, generator=g) * 0.01 + 0.08
            labels = torch.zeros(b, dtype=torch.long)
            for _ in range(3):
                mine = fixed(obj, tool, "label", labels, False).next
                assert torch.equal(mine, model(obj, tool, "label", labels, False).next)
    assert [key[0][0] for key in T._traces(model).done] == [3]


def _tiny() -> WorldModel:
    torch.manual_seed(0)
    model = build_model(model_config("tiny", "more", object_points=64, tool_points=16))
    assert isinstance(model, WorldModel)
    with torch.no_grad():  # weights away from their zero-initialised heads
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model.eval()


def _inputs(b: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obj = torch.randn(b, 8, 64, 3, generator=g) * 0.04
    tool = torch.randn(b, 9, 16, 3, generator=g) * 0.01 + 0.08
    return obj, tool, torch.zeros(b, dtype=torch.long)


def test_a_trace_replays_the_numpy_kernels_on_its_inputs() -> None:
    """The registered ops are in a trace's graph and follow its inputs; a NumPy call
    there would have been kept as the recording's result."""
    g = torch.Generator().manual_seed(5)
    first, second = torch.rand(4, 30, 50, generator=g), torch.rand(4, 30, 50, generator=g)

    def kernels(d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return smallest_k(d, 3), argmin_last(d)

    with torch.inference_mode():
        traced = torch.jit.trace(kernels, (first,), check_trace=False)
        for d in (first, second):
            for mine, want in zip(traced(d), kernels(d), strict=True):
                assert torch.equal(mine, want)
        assert not torch.equal(kernels(first)[0], kernels(second)[0])
    graph = str(traced.inlined_graph)
    assert "more::smallest_k" in graph and "more::argmin_last" in graph


def test_a_failed_recording_runs_the_model_and_is_not_retried(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    model = _tiny()
    fixed = T.FixedRoute(model)
    obj, tool, labels = _inputs(3, 1)
    calls: list[int] = []

    def broken(*args: object, **kwargs: object) -> None:
        calls.append(1)
        raise RuntimeError("unsupported op")

    monkeypatch.setattr(T.torch.jit, "trace", broken)
    with torch.inference_mode():
        want = model(obj, tool, "label", labels, False).next
        for _ in range(4):
            assert torch.equal(fixed(obj, tool, "label", labels, False).next, want)
    assert calls == [1] and T._traces(model).done == {}
    assert "tracing a fixed-route step failed (unsupported op)" in capsys.readouterr().err


def test_replaced_weights_drop_the_traces_and_autocast_runs_the_model() -> None:
    model = _tiny()
    fixed = T.FixedRoute(model)
    obj, tool, labels = _inputs(3, 2)
    with torch.inference_mode():
        for _ in range(3):
            fixed(obj, tool, "label", labels, False)
        assert len(T._traces(model).done) == 1
        # New tensors in place of the old (assign=True), as a loader may do.
        state = {k: v + 0.01 if v.is_floating_point() else v for k, v in model.state_dict().items()}
        model.load_state_dict(state, assign=True)
        want = model(obj, tool, "label", labels, False).next
        for _ in range(3):
            assert torch.equal(fixed(obj, tool, "label", labels, False).next, want)
        assert len(T._traces(model).done) == 1  # traced again, on the new weights
        # A caller's autocast: a trace does not hold the regions that turn it off.
        with torch.autocast("cpu", dtype=torch.bfloat16):
            want = model(obj, tool, "label", labels, False).next
            obj2, tool2, labels2 = _inputs(4, 3)
            for _ in range(3):
                fixed(obj2, tool2, "label", labels2, False)
            assert torch.equal(fixed(obj, tool, "label", labels, False).next, want)
        assert len(T._traces(model).done) == 1
