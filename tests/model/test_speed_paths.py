"""The faster inference paths compute what the paths they replaced computed.

Each reference below is the implementation the model used before (core's FPS,
``torch.gather`` with an expanded index, ``nn.MultiheadAttention``, every expert run
and one picked, the patch MLP on the concatenated group maximum, the 3-nearest-centre
interpolation by gathered tokens, the contact features by ``torch.cdist``, the gate's
rigidity statistic by ``rigidity_error``): the whole model with the references patched
in must give the same outputs, in float64 to 1e-7 (float64 rounding, amplified by
random weights), on fixed weights. On these weights a 1e-15 m change of every input
point moves the gate logits by 7e-9 and the predictions by 2e-9 m (measured), so
float64 rounding in another order reaches 1e-8; a path that computes something else
moves them by far more than 1e-7.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from more.core.geometry import farthest_point_sample, rigidity_error
from more.model import encoders as E
from more.model import experts as X
from more.model import world_model as W
from more.model.config import model_config
from more.model.world_model import build_model, rollout
from tests.model.test_world_model import _perturbed


def reference_gather(x: Tensor, idx: Tensor) -> Tensor:
    b = x.shape[0]
    flat = idx.reshape(b, -1)
    out = torch.gather(x, 1, flat.unsqueeze(-1).expand(-1, -1, x.shape[-1]))
    return out.reshape(*idx.shape, x.shape[-1])


def reference_attention(self: E.Attention, x: Tensor, context: Tensor | None = None) -> Tensor:
    kv = x if context is None else context
    out, _ = F.multi_head_attention_forward(
        x.transpose(0, 1), kv.transpose(0, 1), kv.transpose(0, 1), self.width, self.heads,
        self.in_proj_weight, self.in_proj_bias, None, None, False, 0.0,
        self.out_proj.weight, self.out_proj.bias, training=False, need_weights=False,
    )  # fmt: skip
    return out.transpose(0, 1)


def reference_patch_embed(
    self: E.PatchEmbed, points: Tensor, centres_idx: Tensor, members: Tensor
) -> Tensor:
    centres = reference_gather(points, centres_idx)
    local = reference_gather(points, members) - centres.unsqueeze(2)
    f = self.first(local)
    f = torch.cat([f, f.amax(dim=2, keepdim=True).expand_as(f)], dim=-1)
    tokens = self.second(f).amax(dim=2)
    return tokens + self.pos(E.fourier_features(centres, self.frequencies))


def reference_static(self: E.StaticEncoder, points: Tensor) -> tuple[Tensor, ...]:
    cfg = self.cfg
    centres_idx, members = E.group_points(points, cfg.object_patches, cfg.object_group)
    tokens = self.embed(points, centres_idx, members)
    for blk in self.blocks:
        tokens = blk(tokens)
    tokens = self.norm(tokens)
    centres = reference_gather(points, centres_idx)
    dist, idx = torch.cdist(points, centres).topk(min(3, cfg.object_patches), largest=False)
    w = 1.0 / (dist + 1e-4)
    w = w / w.sum(dim=-1, keepdim=True)
    interp = (reference_gather(tokens, idx) * w.unsqueeze(-1)).sum(dim=2)
    own = self.point_pos(E.fourier_features(points, cfg.pe_frequencies))
    return self.point_out(torch.cat([interp, own], dim=-1)), tokens, centres_idx, members


def reference_contact_features(
    current: Tensor, tool_now: Tensor, tool_next: Tensor, tool_step: Tensor, scale: float
) -> Tensor:
    mm, parts = 0.001 * scale, []
    for tool in (tool_next, tool_now):
        d, j = torch.cdist(current, tool).min(dim=-1)
        v = (reference_gather(tool, j) - current) / mm
        parts.append(v / (1.0 + v.norm(dim=-1, keepdim=True)))
        parts.append(torch.exp(-d / (X.CONTACT_RANGE * scale)).unsqueeze(-1))
    step = tool_step / (0.005 * scale)
    parts.append(step.unsqueeze(1).expand(-1, current.shape[1], -1))
    return torch.cat(parts, dim=-1)


def reference_step_rigidity(obj_hist: Tensor) -> Tensor:
    return rigidity_error(obj_hist[:, :-1].double(), obj_hist[:, 1:].double())


def reference_routed(
    self: W.WorldModel, route: Tensor, fused: Tensor, cur: Tensor, step: Tensor, mp: object
) -> Tensor:
    outs = torch.stack([e(fused, cur, step, mp) for e in self.experts], dim=1)
    return outs[torch.arange(outs.shape[0]), route]


def test_farthest_points_picks_what_core_fps_picks() -> None:
    g = torch.Generator().manual_seed(0)
    clouds = torch.randn(6, 300, 3, generator=g)
    # Ties: a cloud of repeated points, and one on a coarse lattice (equal distances).
    clouds[1] = clouds[1, :10].repeat(30, 1)
    clouds[2] = torch.randint(0, 3, (300, 3), generator=g).float()
    for k in (1, 2, 17, 64):
        torch.testing.assert_close(
            E.farthest_points(clouds, k), farthest_point_sample(clouds, k), rtol=0, atol=0
        )


def test_gather_equals_torch_gather() -> None:
    g = torch.Generator().manual_seed(1)
    x = torch.randn(4, 50, 7, generator=g)
    for shape in ((4, 9), (4, 9, 5)):
        idx = torch.randint(0, 50, shape, generator=g)
        assert torch.equal(E.gather(x, idx), reference_gather(x, idx))


def test_attention_has_multihead_attentions_weights_and_outputs() -> None:
    torch.manual_seed(3)
    mha = nn.MultiheadAttention(32, 4, batch_first=True)
    torch.manual_seed(3)
    mine = E.Attention(32, 4)
    for k, v in mha.state_dict().items():
        assert torch.equal(v, mine.state_dict()[k]), k  # same names, same initial draws
    x, c = torch.randn(3, 11, 32), torch.randn(3, 5, 32)
    with torch.no_grad():
        torch.testing.assert_close(mine(x), mha(x, x, x, need_weights=False)[0])
        torch.testing.assert_close(mine(x, c), mha(x, c, c, need_weights=False)[0])


def test_attention_by_products_is_scaled_dot_product_attention(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Slices of 3 (batch, head) pairs leave a remainder of 1 of the 10; one slice holds all.
    g = torch.Generator().manual_seed(4)
    q = torch.randn(5, 2, 17, 8, generator=g, dtype=torch.float64)
    k = torch.randn(5, 2, 6, 8, generator=g, dtype=torch.float64)
    v = torch.randn(5, 2, 6, 8, generator=g, dtype=torch.float64)
    ref = F.scaled_dot_product_attention(q, k, v)
    for rows in (3, 10):
        monkeypatch.setattr(E, "_ATTENTION_SLICE", rows * 17 * 6)
        torch.testing.assert_close(E._attention_by_products(q, k, v), ref, rtol=0, atol=1e-12)
    # bfloat16 in, bfloat16 out, within its rounding of the float64 result.
    low = E._attention_by_products(q.bfloat16(), k.bfloat16(), v.bfloat16())
    assert low.dtype == torch.bfloat16
    torch.testing.assert_close(low.double(), ref, rtol=0, atol=0.05)
    # Under the network's autocast the scores stay float32, so the output is the same.
    with torch.autocast("cpu", dtype=torch.bfloat16):
        again = E._attention_by_products(q.bfloat16(), k.bfloat16(), v.bfloat16())
    torch.testing.assert_close(again, low, rtol=0, atol=0)
    # The module: the same outputs without a gradient (this path) as with one (the kernel).
    attn = E.Attention(16, 2).double()
    x, c = torch.randn(3, 9, 16, dtype=torch.float64), torch.randn(3, 4, 16, dtype=torch.float64)
    for context in (None, c):
        with torch.no_grad():
            fast = attn(x, context)
        torch.testing.assert_close(fast, attn(x, context).detach(), rtol=0, atol=1e-12)


def test_step_rigidity_error_is_rigidity_error_of_each_step() -> None:
    g = torch.Generator().manual_seed(5)
    base = torch.randn(4, 1, 50, 3, generator=g, dtype=torch.float64) * 0.3
    # Steps that bend the cloud, then rigid ones, then a flat cloud and a point.
    bent = base + 0.02 * torch.randn(4, 5, 50, 3, generator=g, dtype=torch.float64).cumsum(1)
    angles = torch.linspace(0.0, 0.5, 5, dtype=torch.float64)
    c, s = angles.cos(), angles.sin()
    z, o = torch.zeros_like(c), torch.ones_like(c)
    rot = torch.stack([c, -s, z, s, c, z, z, z, o], dim=-1).view(5, 3, 3)
    rigid = base @ rot.mT + torch.tensor([0.1, -0.2, 0.05], dtype=torch.float64)
    flat = bent.clone()
    flat[..., 2] = 0.0
    point = torch.zeros_like(bent)
    # A mirrored frame: the best orthogonal map is a reflection, the best rotation is not.
    mirror = torch.cat([base, base * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)], 1)
    for hist in (bent, flat, point, mirror):
        torch.testing.assert_close(
            X.step_rigidity_error(hist), reference_step_rigidity(hist), rtol=1e-9, atol=1e-12
        )
    assert float(reference_step_rigidity(bent).min()) > 1e-3
    # A rigid step leaves float64 rounding: the cancellation of the closed form keeps it
    # far below the 1e-5 that motion_statistics adds.
    assert float(X.step_rigidity_error(rigid).max()) < 1e-7
    assert float(X.step_rigidity_error(rigid.float()).max()) < 1e-6


SLOW = pytest.mark.slow


@pytest.mark.parametrize(
    "method",
    ["more", "implicit-moe", pytest.param("single-expert", marks=SLOW),
     pytest.param("implicit-router", marks=SLOW)],
)  # fmt: skip
def test_the_model_with_the_old_paths_gives_the_same_rollout(
    method: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    torch.manual_seed(1)
    model = build_model(model_config("tiny", method, object_points=64, tool_points=16))
    with torch.no_grad():  # weights away from their zero-initialised heads
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    model = model.double().eval()
    g = torch.Generator().manual_seed(2)
    obj = (torch.randn(6, 8, 64, 3, generator=g) * 0.04).double()
    tool = (torch.randn(6, 11, 16, 3, generator=g) * 0.01 + 0.08).double()
    with torch.no_grad():
        fast = rollout(model, obj, tool, 3)
        with monkeypatch.context() as m:
            m.setattr(E, "gather", reference_gather)
            m.setattr(E, "farthest_points", farthest_point_sample)
            m.setattr(E.Attention, "forward", reference_attention)
            m.setattr(W.WorldModel, "_routed", reference_routed)
            m.setattr(E.PatchEmbed, "forward", reference_patch_embed)
            m.setattr(E.StaticEncoder, "forward", reference_static)
            m.setattr(W, "contact_features", reference_contact_features)
            m.setattr(X, "step_rigidity_error", reference_step_rigidity)
            slow = rollout(model, obj, tool, 3)
        # One history expanded over the batch (a planner's candidates) is encoded once,
        # at the first step only, and the rollout is the one of its copy.
        batches: list[int] = []
        static = E.StaticEncoder.forward

        def counted(self: E.StaticEncoder, points: Tensor) -> tuple[Tensor, ...]:
            batches.append(points.shape[0])
            return static(self, points)

        with monkeypatch.context() as m:
            m.setattr(E.StaticEncoder, "forward", counted)
            shared = rollout(model, obj[:1].expand_as(obj), tool, 3)
        assert batches == [1, 6, 6]
        apart = rollout(model, obj[:1].expand_as(obj).contiguous(), tool, 3)
    torch.testing.assert_close(fast.preds, slow.preds, rtol=0, atol=1e-7)
    torch.testing.assert_close(shared.preds, apart.preds, rtol=0, atol=1e-7)
    if method == "more":  # the gate routed these samples to more than one expert
        assert fast.routes[0] is not None and len(fast.routes[0].unique()) > 1
        for a, b in zip(fast.logits, slow.logits, strict=True):
            assert a is not None and b is not None
            torch.testing.assert_close(a, b, rtol=0, atol=1e-7)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_label_routing_without_the_gate_gives_the_same_bits(precision: str) -> None:
    """A planner with a fixed route skips the gate (``logits=False``): every expert's
    rollout is the same bits as with the gate run beside it, and no logits come back."""
    torch.manual_seed(3)
    model = build_model(model_config("tiny", "more", object_points=64, tool_points=16))
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    model.eval().precision = precision
    g = torch.Generator().manual_seed(4)
    obj = torch.randn(4, 8, 64, 3, generator=g) * 0.04
    tool = torch.randn(4, 11, 16, 3, generator=g) * 0.01 + 0.08
    calls: list[int] = []
    gate = X.Gate.forward

    def counted(self: X.Gate, *args: Tensor | None) -> Tensor:
        calls.append(1)
        return gate(self, *args)

    with torch.inference_mode(), pytest.MonkeyPatch.context() as m:
        m.setattr(X.Gate, "forward", counted)
        for k in range(3):
            labels = torch.full((4,), k)
            full = rollout(model, obj, tool, 3, "label", labels)
            n = len(calls)
            lean = rollout(model, obj, tool, 3, "label", labels, logits=False)
            assert len(calls) == n == 3 * (k + 1)  # the gate ran in `full` only
            assert all(lg is not None for lg in full.logits)
            assert lean.logits == [None, None, None]
            assert torch.equal(full.preds, lean.preds)
            assert not torch.equal(full.preds, obj[:, -1:].expand_as(full.preds))
        # Where the gate routes, it runs whatever logits says.
        routed = rollout(model, obj, tool, 3, "gate", logits=False)
        assert all(lg is not None for lg in routed.logits)
        assert torch.equal(routed.preds, rollout(model, obj, tool, 3, "gate").preds)
    # A softly mixing model (implicit-router) mixes by the gate under any routing: a
    # planner's fixed route with logits=False gives its soft rollout.
    soft = build_model(model_config("tiny", "implicit-router", object_points=64, tool_points=16))
    with torch.no_grad():
        for p in soft.parameters():
            p.add_(0.05 * torch.randn_like(p))
    soft.eval()
    with torch.inference_mode():
        labels = torch.zeros(4, dtype=torch.long)
        lean = rollout(soft, obj, tool, 3, "label", labels, logits=False)
        assert torch.equal(lean.preds, rollout(soft, obj, tool, 3, "soft").preds)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_unordered_groups_and_nearest_centres_give_the_same_bits(precision: str) -> None:
    """The encoders take the kNN groups and the 3 nearest centres unordered: the same
    rollout, bit for bit, as with them nearest first."""
    torch.manual_seed(5)
    model = build_model(model_config("tiny", "more"))
    _perturbed(model, scale=0.05, seed=5)  # in eval mode
    model.precision = precision
    g = torch.Generator().manual_seed(6)
    obj = torch.randn(4, 8, 512, 3, generator=g) * 0.04
    tool = torch.randn(4, 11, 100, 3, generator=g) * 0.01 + 0.08
    original = E.smallest_k
    asked: list[bool] = []

    def nearest_first(d: Tensor, k: int, ordered: bool = True) -> Tensor:
        asked.append(ordered)
        return original(d, k)

    with torch.inference_mode():
        mine = rollout(model, obj, tool, 3)
        with pytest.MonkeyPatch.context() as m:
            m.setattr(E, "smallest_k", nearest_first)
            theirs = rollout(model, obj, tool, 3)
    assert asked and not any(asked)  # every call asked for no order
    assert torch.equal(mine.preds, theirs.preds)
    for a, b in zip(mine.logits, theirs.logits, strict=True):
        assert a is not None and b is not None and torch.equal(a, b)
