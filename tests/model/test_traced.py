"""Traced fixed-route steps (more.model.traced) replay the model's own calls: the same bits
as the model on every input, on the shipped weights and a planner's push candidates."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from more.core.geometry import argmin_last, squared_distance_factors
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
                for _ in range(2):  # a key is traced on its second call
                    again = rollout(fixed, oh, tool, STEPS, "label", labels, logits=False)
                    assert torch.equal(again.preds, eager.preds)
                    assert again.logits == [None] * STEPS
                    assert all(torch.equal(r, labels) for r in again.routes if r is not None)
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
    for _ in range(2):
        assert np.array_equal(fast.predict(hist.numpy(), cands), want)
    shapes = {key[0][0] for key in T._traces(model).done}
    assert shapes == {24, 6}


def test_traces_stop_at_the_cap_and_later_keys_run_the_model(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    torch.manual_seed(0)
    model = build_model(model_config("tiny", "more", object_points=64, tool_points=16))
    assert isinstance(model, WorldModel)
    model.eval()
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
