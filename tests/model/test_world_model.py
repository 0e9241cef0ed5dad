"""The architecture against invariants it must hold by construction."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from more.core.errors import MoreError
from more.core.geometry import rigidity_error
from more.model.config import METHODS, model_config
from more.model.encoders import MoEFeedForward
from more.model.experts import (
    CONTACT_FEATURES,
    contact_features,
    grip_statistics,
    tool_statistics,
)
from more.model.world_model import (
    HeuristicModel,
    WorldModel,
    build_model,
    count_parameters,
    rollout,
)
from tests.model.conftest import M, N, small_config


def _inputs(b: int = 3, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obj = torch.randn(b, 1, N, 3, generator=g) * 0.03 + torch.tensor([0.5, 0.0, 0.05])
    drift = torch.linspace(0, 0.02, 8).view(1, 8, 1, 1) * torch.tensor([1.0, 0.3, 0.0])
    obj_hist = obj + drift
    tool = torch.randn(b, 1, M, 3, generator=g) * 0.005 + torch.tensor([0.45, 0.0, 0.05])
    tool_hist = tool + torch.linspace(0, 0.03, 9).view(1, 9, 1, 1) * torch.tensor([1.0, 0, 0])
    return obj_hist, tool_hist


def _perturbed(model: torch.nn.Module, scale: float = 0.3, seed: int = 1) -> torch.nn.Module:
    """Random non-trivial weights (a new model's heads are their priors)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * scale)
    return model.eval()


def test_rigid_expert_is_exactly_rigid() -> None:
    model = _perturbed(build_model(small_config()))
    obj_hist, tool_hist = _inputs()
    labels = torch.zeros(3, dtype=torch.long)  # rigid_np is expert 0
    pred = model(obj_hist, tool_hist, routing="label", labels=labels).next
    cur = obj_hist[:, -1]
    moved = (pred - cur).norm(dim=-1).mean()
    assert moved > 1e-3, "the perturbed rigid head should move the cloud"
    # Pairwise distances are preserved and the best rigid fit leaves no residual.
    assert torch.allclose(
        torch.cdist(pred.double(), pred.double()),
        torch.cdist(cur.double(), cur.double()),
        atol=2e-6,
    )
    assert float(rigidity_error(cur.double(), pred.detach().double()).max()) < 1e-6


def _rot_z(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _spinning_history(
    b: int, angle: float, step: torch.Tensor, tool_ratio: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Clouds turning by ``angle`` about z and sliding by ``step`` every frame, pushed by a
    tool that moves at a constant step and then ``tool_ratio`` times it at the next frame."""
    g = torch.Generator().manual_seed(3)
    base = torch.randn(b, N, 3, generator=g, dtype=torch.float64) * 0.03
    frames = []
    for k in range(8):
        frames.append(base @ _rot_z(k * angle).T + k * step + torch.tensor([0.5, 0.0, 0.05]))
    obj_hist = torch.stack(frames, dim=1)
    tool = torch.randn(b, 1, M, 3, generator=g, dtype=torch.float64) * 0.005 + 0.4
    moves = torch.tensor([float(k) for k in range(8)] + [7.0 + tool_ratio], dtype=torch.float64)
    tool_hist = tool + moves.view(1, 9, 1, 1) * torch.tensor([0.004, 0.0, 0.0], dtype=torch.float64)
    return obj_hist.float(), tool_hist.float()


def test_experts_start_at_the_constant_velocity_guess_or_carried() -> None:
    """A fresh model's heads are their priors: the last step repeated, scaled by the tool."""
    model = build_model(small_config()).eval()
    step = torch.tensor([0.003, 0.001, 0.0], dtype=torch.float64)
    angle = 0.05  # rad per frame
    for ratio in (2.0, 0.0):
        obj_hist, tool_hist = _spinning_history(3, angle, step, ratio)
        cur, prev = obj_hist[:, -1].double(), obj_hist[:, -2].double()
        centre = cur.mean(dim=1, keepdim=True)
        # rigid_np: the same turn about the centroid and the same centroid slide, by
        # `ratio` times the last step's. (The ratio's (0.1 mm)^2 regulariser shortens it
        # by 6e-4 here: a few micrometres.)
        slide = centre - prev.mean(dim=1, keepdim=True)
        want = (cur - centre) @ _rot_z(ratio * angle).T + centre + ratio * slide
        pred = model(obj_hist, tool_hist, "label", torch.zeros(3, dtype=torch.long)).next
        assert torch.allclose(pred.double(), want, atol=1e-5), ratio
        assert float(rigidity_error(cur, pred.detach().double()).max()) < 1e-6
        # deform_np: every point repeats its last step, scaled.
        pred = model(obj_hist, tool_hist, "label", torch.full((3,), 1)).next
        assert torch.allclose(pred.double(), cur + ratio * (cur - prev), atol=1e-5), ratio
        # deform_p (grasp_follows_tool): carried along with the tool's mean translation.
        tool_step = tool_hist[:, -1].mean(dim=1) - tool_hist[:, -2].mean(dim=1)
        pred = model(obj_hist, tool_hist, "label", torch.full((3,), 2)).next
        assert torch.allclose(pred, obj_hist[:, -1] + tool_step[:, None], atol=1e-6)


def test_hard_gate_routes_to_one_expert() -> None:
    """Each sample's prediction is its routed expert's alone, on a batch that the gate
    splits between experts (the samples' points jitter by 0-10 mm a frame): a batch
    routed to one expert would leave the per-expert scatter of ``_routed`` untried."""
    torch.manual_seed(0)  # the initial weights too: the routes depend on them
    model = _perturbed(build_model(small_config()), scale=0.5, seed=6)
    obj_hist, tool_hist = _inputs(b=6)
    g = torch.Generator().manual_seed(7)
    jitter = torch.arange(6).view(6, 1, 1, 1) * 0.002
    obj_hist = obj_hist + torch.randn(obj_hist.shape, generator=g) * jitter
    out = model(obj_hist, tool_hist, routing="gate")
    assert out.logits is not None and out.route is not None
    assert len(out.route.unique()) > 1, out.route
    assert torch.equal(out.route, out.logits.argmax(dim=-1))
    for k in range(3):
        by_label = model(obj_hist, tool_hist, "label", torch.full((6,), k)).next
        rows = out.route == k
        # Each expert runs on its own rows only, a smaller batch: the same to float
        # rounding, not always to the bit (other kernels for other batch sizes).
        torch.testing.assert_close(out.next[rows], by_label[rows], rtol=0, atol=1e-5)


@pytest.mark.parametrize("method", [m for m in METHODS if m != "heuristic"])
def test_every_method_trains_on_one_code_path(method: str) -> None:
    model = build_model(small_config(method))
    assert isinstance(model, WorldModel)
    obj_hist, tool_hist = _inputs()
    seq = torch.cat([tool_hist, tool_hist[:, -1:] + 0.003, tool_hist[:, -1:] + 0.006], dim=1)
    r = rollout(model.train(), obj_hist, seq, 3, routing="label", labels=torch.tensor([0, 1, 2]))
    assert r.preds.shape == (3, 3, N, 3)
    gate_term = sum(lg.square().mean() for lg in r.logits if lg is not None)
    (r.preds.square().mean() + gate_term).backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None for g in grads), "every parameter takes part in the loss"
    has_gate = model.gate is not None
    assert has_gate == (method in ("more", "implicit-router", "no-self-rollout"))
    has_moe = any(isinstance(m, MoEFeedForward) for m in model.modules())
    assert has_moe == (method == "implicit-moe")


def test_implicit_router_mixes_softly() -> None:
    model = _perturbed(build_model(small_config("implicit-router")), scale=0.05)
    obj_hist, tool_hist = _inputs()
    out = model(obj_hist, tool_hist, routing="label", labels=torch.zeros(3, dtype=torch.long))
    assert out.route is None and out.logits is not None  # label routing is ignored: soft
    w = out.logits.softmax(-1)
    # The same weights in a MoRE model give each expert's output on its own.
    twin = build_model(small_config("more")).eval()
    twin.load_state_dict(model.state_dict())
    each = torch.stack(
        [twin(obj_hist, tool_hist, "label", torch.full((3,), k)).next for k in range(3)], dim=1
    )
    assert torch.allclose(out.next, (w[:, :, None, None] * each).sum(1), atol=1e-6)


def test_rollout_feeds_predictions_back() -> None:
    model = _perturbed(build_model(small_config()))
    obj_hist, tool_hist = _inputs()
    seq = torch.cat([tool_hist, tool_hist[:, -1:] + 0.004], dim=1)
    r = rollout(model, obj_hist, seq, 2)
    first = model(obj_hist, seq[:, :9]).next
    hist2 = torch.cat([obj_hist[:, 1:], first[:, None]], dim=1)
    second = model(hist2, seq[:, 1:10]).next
    assert torch.allclose(r.preds[:, 0], first) and torch.allclose(r.preds[:, 1], second)
    truth = torch.zeros(3, 2, N, 3) + obj_hist[:, -1:]
    forced = rollout(model, obj_hist, seq, 2, truth=truth)
    hist_true = torch.cat([obj_hist[:, 1:], truth[:, :1]], dim=1)
    assert torch.allclose(forced.preds[:, 1], model(hist_true, seq[:, 1:10]).next)


def test_heuristic_moves_every_point_with_the_tool() -> None:
    model = build_model(small_config("heuristic"))
    assert isinstance(model, HeuristicModel)
    obj_hist, tool_hist = _inputs()
    step = tool_hist[:, -1].mean(1) - tool_hist[:, -2].mean(1)
    pred = model(obj_hist, tool_hist).next
    assert torch.allclose(pred - obj_hist[:, -1], step[:, None].expand(-1, N, -1), atol=1e-6)


def test_paper_1b_has_about_a_billion_parameters_on_meta() -> None:
    with torch.device("meta"):
        model = build_model(model_config("paper-1b"))
    n = count_parameters(model)
    assert abs(n - 1e9) / 1e9 < 0.10, n
    assert next(model.parameters()).device.type == "meta"


def test_sizes_grow() -> None:
    counts = [count_parameters(build_model(model_config(s))) for s in ("tiny", "small", "base")]
    assert counts[0] < counts[1] < counts[2]


def test_static_encoder_pretrained_load_and_freeze(tmp_path: Path) -> None:
    src = _perturbed(build_model(small_config()))
    dst = build_model(small_config())
    assert isinstance(src, WorldModel) and isinstance(dst, WorldModel)
    path = tmp_path / "enc.safetensors"
    save_file({k: v.contiguous() for k, v in src.static.state_dict().items()}, str(path))
    dst.static.load_pretrained(path)
    for k, v in src.static.state_dict().items():
        assert torch.equal(v, dst.static.state_dict()[k])
    dst.static.freeze()
    assert not any(p.requires_grad for p in dst.static.parameters())
    assert any(p.requires_grad for p in dst.motion.parameters())

    partial = dict(src.static.state_dict())
    dropped = sorted(partial)[0]
    del partial[dropped]
    partial["extra.weight"] = torch.zeros(2)
    save_file({k: v.contiguous() for k, v in partial.items()}, str(tmp_path / "bad.safetensors"))
    with pytest.raises(MoreError) as err:
        dst.static.load_pretrained(tmp_path / "bad.safetensors")
    assert dropped in str(err.value) and "extra.weight" in str(err.value)
    (tmp_path / "junk.safetensors").write_bytes(b"not a tensor file")
    with pytest.raises(MoreError, match="not a safetensors file"):
        dst.static.load_pretrained(tmp_path / "junk.safetensors")


def test_config_rejects_bad_values() -> None:
    with pytest.raises(MoreError, match="unknown method"):
        model_config("tiny", "magic")
    with pytest.raises(MoreError, match="unknown config"):
        model_config("huge")
    with pytest.raises(MoreError, match="patches"):
        model_config("tiny", object_points=16)


def test_grip_statistics_place_the_tool_on_the_object() -> None:
    # Analytic scenes in scaled units: a box-shaped cloud with known RMS spread, and a
    # tool that is two fingers either side of it, a pusher beside it or a plate above it.
    scale = 10.0
    g = torch.Generator().manual_seed(0)
    half = torch.tensor([0.2, 0.1, 0.05])
    cloud = (torch.rand(N, 3, generator=g) * 2 - 1) * half
    # RMS spreads, plus the 0.1 mm that keeps a flat cloud from dividing by zero.
    radius = float(cloud[:, :2].std(dim=0).norm()) + 1e-4 * scale
    depth = float(cloud[:, 2].std()) + 1e-4 * scale
    finger = torch.randn(M // 2, 3, generator=g) * 0.01
    fingers = torch.cat(
        [finger + torch.tensor([0.0, 0.15, 0.0]), finger - torch.tensor([0.0, 0.15, 0.0])]
    )
    fingers = fingers - fingers.mean(dim=0)  # centroid exactly on the object's
    beside = torch.tensor([0.3, 0.4, 0.0])
    above = torch.tensor([0.0, 0.0, 0.12])

    def stats(step: torch.Tensor, tool_shape: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
        # The object moves by `step` a frame and the tool moves with it, `offset` from
        # the object's centroid; everything is centred on the current centroid, as the
        # model does.
        frames = torch.arange(9, dtype=torch.float32).view(9, 1, 1)
        obj = cloud + frames[:8] * step
        tool = tool_shape + cloud.mean(dim=0) + offset + frames * step
        centre = obj[-1].mean(dim=0)
        return grip_statistics((obj - centre)[None], (tool - centre)[None], scale)[0]

    rise = torch.tensor([0.0, 0.0, 0.0005 * scale])  # 0.5 mm a step: one unit
    lifted = stats(rise, fingers, torch.zeros(3))
    assert torch.allclose(lifted[:7], torch.full((7,), math.log(2.0)), atol=1e-4)
    assert math.isclose(float(lifted[7]), math.log(8.0), abs_tol=1e-4)
    # The finger centroid is on the object's: no distance, level now, one step up next.
    expected = torch.tensor([0.0, 0.0, 0.0, float(rise[2]) / depth])
    assert torch.allclose(lifted[8:], expected, atol=1e-4)
    push = torch.tensor([0.04, 0.0, 0.0])
    pushed = stats(push, fingers * 0.2, beside)
    assert torch.allclose(pushed[:8], torch.zeros(8), atol=1e-4)
    expected = torch.tensor([0.5 / radius, float((beside + push)[:2].norm()) / radius, 0, 0])
    assert torch.allclose(pushed[8:], expected, atol=1e-3)
    pressed = stats(torch.zeros(3), fingers * 0.2, above)
    assert torch.allclose(pressed[8:], torch.tensor([0, 0, 0.12 / depth, 0.12 / depth]), atol=1e-3)


def test_tool_statistics_tell_carried_from_pushed() -> None:
    # Analytic histories, in the model's scaled units: 4 mm steps times the scale.
    scale = 10.0
    step = 0.004 * scale
    frames = torch.arange(8, dtype=torch.float32).view(1, 8, 1, 1)
    obj = torch.randn(1, 1, N, 3) * 0.3
    tool = torch.randn(1, 1, M, 3) * 0.05 + torch.tensor([-0.5, 0.0, 0.0])
    up, along = torch.tensor([0.0, 0.0, step]), torch.tensor([step, 0.0, 0.0])
    carried = tool_statistics(obj + frames * up, tool + frames * up, scale)
    pushed = tool_statistics(obj + frames * along, tool + frames * along, scale)
    approach = tool_statistics(obj + 0 * frames, tool + frames * along, scale)
    lift, slip = slice(0, 7), slice(7, 14)
    assert torch.allclose(carried[0, lift], torch.ones(7), atol=1e-4)
    assert torch.allclose(pushed[0, lift], torch.zeros(7), atol=1e-4)
    assert float(carried[0, slip].max()) < -8.0 and float(pushed[0, slip].max()) < -8.0
    # The tool moving past a still object slips by the whole step.
    expected = torch.log(torch.tensor(step + 1e-4))
    assert torch.allclose(approach[0, slip], expected.expand(7), atol=1e-4)


def test_contact_features_locate_the_tool_from_each_point() -> None:
    scale = 10.0
    mm = 0.001 * scale
    # Two object points on the x axis, 0 and 40 mm; a two-point tool 3 mm left of the
    # first one now, touching it at the next frame (a 3 mm step along +x).
    cur = torch.tensor([[[0.0, 0, 0], [40.0, 0, 0]]]) * mm
    now = torch.tensor([[[-3.0, 0, 0], [-3.0, 0, 5.0]]]) * mm
    nxt = now + torch.tensor([3.0, 0, 0]) * mm
    step = nxt.mean(dim=1) - now.mean(dim=1)
    f = contact_features(cur, now, nxt, step, scale)
    assert f.shape == (1, 2, CONTACT_FEATURES)
    # Next frame: point 0 is touched (vector 0, indicator 1); point 1 sees the tool
    # 40 mm back, squashed to 40 / 41 of a unit vector along -x.
    assert torch.allclose(f[0, 0, :4], torch.tensor([0.0, 0, 0, 1]), atol=1e-6)
    assert torch.allclose(f[0, 1, :3], torch.tensor([-40 / 41, 0, 0]), atol=1e-5)
    assert f[0, 1, 3] == pytest.approx(math.exp(-40 / 5), rel=1e-4)
    # Now: 3 mm away, indicator exp(-3/5); the step is 3 mm = 0.6 of the 5 mm unit.
    assert torch.allclose(f[0, 0, 4:7], torch.tensor([-3 / 4, 0, 0]), atol=1e-5)
    assert f[0, 0, 7] == pytest.approx(math.exp(-3 / 5), rel=1e-4)
    assert torch.allclose(f[0, :, 8:], torch.tensor([0.6, 0, 0]).expand(2, 3), atol=1e-5)


@pytest.mark.parametrize("prior", [False, True])
def test_tool_scaled_experts_start_still_and_rigid_stays_rigid(prior: bool) -> None:
    cfg = small_config(tool_contact=True, motion_prior=prior)
    model = build_model(cfg).eval()
    obj_hist, tool_hist = _inputs()
    cur = obj_hist[:, -1]
    if not prior:  # without the prior a new model predicts "nothing moves", or carried
        rest = model(obj_hist, tool_hist, "label", torch.full((3,), 1)).next
        assert torch.allclose(rest, cur, atol=1e-6)
        step = tool_hist[:, -1].mean(dim=1) - tool_hist[:, -2].mean(dim=1)
        carried = model(obj_hist, tool_hist, "label", torch.full((3,), 2)).next
        assert torch.allclose(carried, cur + step[:, None], atol=1e-6)
    model = _perturbed(model)
    pred = model(obj_hist, tool_hist, "label", torch.zeros(3, dtype=torch.long)).next
    assert float((pred - cur).norm(dim=-1).mean()) > 1e-3
    assert float(rigidity_error(cur.double(), pred.detach().double()).max()) < 1e-6
    model = _perturbed(build_model(cfg), scale=0.05)  # displacements of a few cm
    shift = torch.tensor([0.2, -0.1, 0.05])
    a = model(obj_hist, tool_hist).next
    b = model(obj_hist + shift, tool_hist + shift).next
    assert torch.allclose(a + shift, b, atol=2e-5)
