"""Point-cloud encoders: grouped point tokens, the static geometry encoder and the motion encoder.

Shapes: B batch, N object points, M tool points, G patches, k points per patch,
d the width. All clouds arrive centred on the current object centroid and
multiplied by ``ModelConfig.coord_scale`` (see :mod:`more.model.world_model`).

The static encoder has the Point-BERT / Uni3D shape: FPS centres, kNN groups, a
two-stage mini-PointNet per patch, transformer blocks over the patch tokens, and
per-point features propagated back from the patches (inverse-distance
interpolation over the three nearest centres, as PointNet++ does).
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Callable, Iterator
from pathlib import Path

import torch
import torch.autograd.forward_ad as _forward_ad
import torch.nn.functional as F
from torch import Tensor, nn

from more.core.errors import MoreError
from more.core.geometry import smallest_k
from more.model.config import ModelConfig
from more.model.weights import read_safetensors, state_mismatch


def fourier_features(x: Tensor, frequencies: int) -> Tensor:
    """``(..., 3)`` -> ``(..., 3 + 6 * frequencies)``: x, sin and cos of x at octave frequencies."""
    freqs = (2.0 ** torch.arange(frequencies, device=x.device, dtype=x.dtype)) * math.pi
    ang = (x.unsqueeze(-1) * freqs).flatten(-2)
    return torch.cat([x, ang.sin(), ang.cos()], dim=-1)


def _onednn_linear_op(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "none", [], "")


def _onednn_linear_gelu_op(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "gelu", [], "none")


def _scripted_onednn_linear(
    op: Callable[[Tensor, Tensor, Tensor | None], Tensor] = _onednn_linear_op,
    reference: Callable[[Tensor, Tensor, Tensor | None], Tensor] = F.linear,
) -> Callable[[Tensor, Tensor, Tensor | None], Tensor] | None:
    """``op`` (:func:`_onednn_linear_op` by default) scripted and tried once against
    ``reference``, or None where this torch cannot
    (built without oneDNN, no ``torch.jit.script``, no source to script from, or without
    the private hooks :func:`linear` reads).

    Scripted: ``torch.jit.trace`` cannot record the op's list of optional scalars (a
    traced fixed-route step would fail), but records a call of a scripted function; and
    a call from Python costs less than the op's own binding (38 against 67 us, a
    4 x 50 x 48 input)."""
    if os.environ.get("MORE_ONEDNN_LINEAR", "1") == "0":
        return None
    try:
        hooks = (  # what linear() reads to leave autograd's other modes to F.linear
            hasattr(_forward_ad, "_current_level")
            and hasattr(torch._C._functorch, "peek_interpreter_stack")
            and hasattr(torch._C, "_get_mkldnn_enabled")
        )
        if not hooks or not torch.backends.mkldnn.is_available():
            return None
        fn = torch.jit.script(op)
        with torch.no_grad():
            x = torch.linspace(-3.0, 3.0, 24).reshape(4, 6)
            w, b = torch.linspace(-1.0, 1.0, 30).reshape(5, 6), torch.linspace(-0.5, 0.5, 5)
            ok = torch.allclose(fn(x, w, b), reference(x, w, b), rtol=1e-6, atol=1e-6)
        return fn if bool(ok) else None
    except Exception:  # any fault of an optional fast path: F.linear serves
        return None


_onednn_linear = _scripted_onednn_linear()
_onednn_linear_gelu = _scripted_onednn_linear(
    _onednn_linear_gelu_op, lambda x, w, b: F.gelu(F.linear(x, w, b))
)

ONEDNN_LINEAR = _onednn_linear is not None
"""Whether :func:`linear` sends float32 CPU inference to oneDNN: where this torch has
it, unless ``MORE_ONEDNN_LINEAR=0`` (the benches switch it off to compare; a trace
keeps what was set when it was recorded)."""


def linear(x: Tensor, weight: Tensor, bias: Tensor | None = None, gelu: bool = False) -> Tensor:
    """``F.linear``; in float32 CPU inference, oneDNN's inner product.

    torch sends a float32 ``F.linear`` on a CPU to MKL's sgemm and a bfloat16 one to
    oneDNN. On this project's AMD EPYC machines (the only CPUs it was measured on;
    ``MORE_ONEDNN_LINEAR=0`` turns it off) MKL's sgemm ran at half of what oneDNN gets
    from the same cores: 1024^3 at 88 against 188 GFLOP/s on one core, 179 against 361
    on two, and the fusion's 48 x 256 x 64 -> 256 at 97 against 204 (``bench/model.py``
    prints both rates). ``torch.ops.mkldnn._linear_pointwise`` is torch's own op for it
    (what inductor's CPU backend calls), here as a scripted function. Its sums run in
    another order, so outputs differ from MKL's in the last bits (at most 1.4e-7 m in a
    ``more-small-v1`` prediction). ``F.linear`` keeps everything else: gradients,
    forward-mode AD and ``torch.func`` transforms, autocast, ``mkldnn.flags(enabled=False)``,
    other devices and dtypes, and shapes oneDNN refuses (no input features, a bias
    that broadcasts).

    ``gelu``: ``F.gelu`` of the product; on oneDNN as the inner product's own post-op,
    which saves a pass over the layer's output (an MLP's first layer).
    """
    fast = _onednn_linear
    if (
        fast is not None
        and onednn_linear_on()
        and x.device.type == "cpu"
        and x.dtype == torch.float32
        and weight.dtype == torch.float32
        and x.ndim >= 1
        and weight.ndim == 2
        and 0 < weight.shape[1] == x.shape[-1]
        and (bias is None or (bias.dtype == torch.float32 and bias.shape == weight.shape[:1]))
        and not torch.is_grad_enabled()
        and not torch.is_autocast_enabled("cpu")
        and _forward_ad._current_level == -1
        and torch._C._functorch.peek_interpreter_stack() is None
    ):
        if gelu and _onednn_linear_gelu is not None:
            return _onednn_linear_gelu(x, weight, bias)
        y = fast(x, weight, bias)
    else:
        y = F.linear(x, weight, bias)
    return F.gelu(y) if gelu else y


def onednn_linear_on() -> bool:
    """Whether float32 CPU inference of :func:`linear` goes to oneDNN now (the switch,
    and oneDNN not turned off by ``torch.backends.mkldnn.flags``): what a trace keeps."""
    return ONEDNN_LINEAR and _onednn_linear is not None and torch._C._get_mkldnn_enabled()


@contextlib.contextmanager
def onednn_linear(enabled: bool) -> Iterator[None]:
    """:data:`ONEDNN_LINEAR` set to ``enabled`` inside (where oneDNN is there at all):
    for comparisons. The flag is the process's: not for use while other threads run the
    model."""
    global ONEDNN_LINEAR
    was = ONEDNN_LINEAR
    ONEDNN_LINEAR = enabled and _onednn_linear is not None
    try:
        yield
    finally:
        ONEDNN_LINEAR = was


class Linear(nn.Linear):
    """``nn.Linear`` (its parameters, names and initialisation) through :func:`linear`."""

    def forward(self, x: Tensor) -> Tensor:
        return linear(x, self.weight, self.bias)


class MLP(nn.Sequential):
    """Linear, GELU, Linear (an ``nn.Sequential``'s parameter names); in float32 CPU
    inference the GELU runs inside the first layer's oneDNN call (:func:`linear`)."""

    def forward(self, x: Tensor) -> Tensor:
        if len(self) != 3:  # a slice of it (``mlp(...)[1:]``): the layers in turn
            return super().forward(x)
        first, _, last = self
        assert isinstance(first, nn.Linear)
        return last(linear(x, first.weight, first.bias, gelu=True))


def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return MLP(Linear(d_in, d_hidden), nn.GELU(), Linear(d_hidden, d_out))


def gather(x: Tensor, idx: Tensor) -> Tensor:
    """``x (B, N, C)`` at ``idx (B, ...)`` -> ``(B, ..., C)``.

    Rows of the flattened ``(B N, C)`` array picked by ``index_select``: the same values
    as ``torch.gather`` along N with an index expanded over C, about 3x faster on a CPU
    (one contiguous row copy per index instead of one element per index and channel).
    """
    b, n, c = x.shape
    offsets = torch.arange(b, device=idx.device).mul_(n).view(b, *([1] * (idx.ndim - 1)))
    rows = (idx + offsets).reshape(-1)
    return x.reshape(b * n, c).index_select(0, rows).reshape(*idx.shape, c)


def farthest_points(points: Tensor, k: int) -> Tensor:
    """:func:`~more.core.geometry.farthest_point_sample` from index 0, ``(B, N, 3)`` -> ``(B, k)``.

    The same float64 arithmetic and the same first-maximum rule, so the same indices
    (``tests/model/test_speed_paths.py`` compares them), but with the coordinates held as
    three contiguous ``(B, N)`` planes: each of the k - 1 rounds is then a few flat
    elementwise operations, instead of a reduction over a last axis of size 3 that
    costs a CPU several times more. It is the loop that dominated the encoders' time.
    """
    pts = points.detach().to(torch.float64)
    bsz, n = pts.shape[:2]
    if not 1 <= k <= n:
        raise ValueError(f"k must be in [1, N={n}], got {k}")
    planes = pts.permute(2, 0, 1).contiguous()  # (3, B, N)
    idx = torch.zeros(bsz, k, dtype=torch.long, device=points.device)
    min_d2 = torch.full((bsz, n), float("inf"), dtype=torch.float64, device=points.device)
    last = idx[:, :1]
    for i in range(1, k):
        at = torch.gather(planes, 2, last.unsqueeze(0).expand(3, -1, -1))  # (3, B, 1)
        diff = planes - at
        diff.square_()
        d2 = diff[0].add_(diff[1]).add_(diff[2])  # summed x, y, z in that order, as sum(-1)
        torch.minimum(min_d2, d2, out=min_d2)
        last = min_d2.argmax(dim=-1, keepdim=True)  # first maximum on ties
        idx[:, i : i + 1] = last
    return idx


def group_points(points: Tensor, num_patches: int, group: int) -> tuple[Tensor, Tensor]:
    """FPS centres and their kNN groups: ``(B, G)`` centre indices and ``(B, G, k)`` members."""
    with torch.no_grad():
        centres_idx = farthest_points(points.detach().float(), num_patches)
        centres = gather(points.detach(), centres_idx)
        # Unordered: every use of a group is a maximum over its members.
        members = smallest_k(torch.cdist(centres, points.detach()), group, ordered=False)
    return centres_idx, members


class MoEFeedForward(nn.Module):
    """A mixture-of-experts feed-forward layer (Switch style: top-1 token routing).

    Used only by the ``implicit-moe`` baseline. Every expert runs densely on
    every token and the top-1 mask selects, which is simple and, at K = 3 small
    experts, cheaper on a CPU than gathering tokens per expert. The kept output
    is scaled by its router probability so the router gets a gradient.
    """

    def __init__(self, width: int, hidden: int, experts: int) -> None:
        super().__init__()
        self.router = Linear(width, experts)
        self.experts = nn.ModuleList(mlp(width, hidden, width) for _ in range(experts))

    def forward(self, x: Tensor) -> Tensor:
        probs = self.router(x).softmax(dim=-1)  # (..., K)
        top = probs.argmax(dim=-1, keepdim=True)
        weight = torch.zeros_like(probs).scatter(-1, top, probs.gather(-1, top))
        outs = torch.stack([e(x) for e in self.experts], dim=-1)  # (..., d, K)
        return (outs * weight.unsqueeze(-2)).sum(dim=-1)


class Attention(nn.Module):
    """Multi-head attention with ``nn.MultiheadAttention``'s parameters, names and
    initialisation (so checkpoints load either way), computed batch-first.

    ``nn.MultiheadAttention`` works sequence-first inside and projects q, k and v one
    by one; here self-attention projects them in one matmul and cross-attention the
    keys and values in one, and the heads go to ``F.scaled_dot_product_attention``
    without a transpose of the batch (tests/model/test_speed_paths.py checks the
    outputs against ``nn.MultiheadAttention`` on the same weights).
    """

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.width, self.heads = width, heads
        self.in_proj_weight = nn.Parameter(torch.empty(3 * width, width))
        self.in_proj_bias = nn.Parameter(torch.empty(3 * width))
        self.out_proj = Linear(width, width)
        # The draws and fills of nn.MultiheadAttention._reset_parameters, in its order.
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.in_proj_bias)
        nn.init.zeros_(self.out_proj.bias)

    def forward(self, x: Tensor, context: Tensor | None = None) -> Tensor:
        """``x (B, L, d)`` attends to itself, or to ``context (B, S, d)``."""
        d, h = self.width, self.heads
        b, n, _ = x.shape
        w, bias = self.in_proj_weight, self.in_proj_bias
        if context is None:
            qkv = linear(x, w, bias).view(b, n, 3, h, d // h).permute(2, 0, 3, 1, 4)
            q, k, v = qkv[0], qkv[1], qkv[2]
        else:
            s = context.shape[1]
            q = linear(x, w[:d], bias[:d]).view(b, n, h, d // h).transpose(1, 2)
            kv = linear(context, w[d:], bias[d:]).view(b, s, 2, h, d // h)
            kv = kv.permute(2, 0, 3, 1, 4)
            k, v = kv[0], kv[1]
        if q.device.type == "cpu" and not torch.is_grad_enabled():
            out = _attention_by_products(q, k, v)
        else:
            out = F.scaled_dot_product_attention(q, k, v)  # (B, h, L, d / h)
        return self.out_proj(out.transpose(1, 2).reshape(b, n, d))


def _attention_by_products(q: Tensor, k: Tensor, v: Tensor) -> Tensor:
    """``softmax(q k^T / sqrt(e)) v`` as batched products over slices of the (batch, head)
    pairs, the scores and the softmax in float32 at least: what
    ``F.scaled_dot_product_attention`` computes, for CPU inference.

    Its flash kernel for a CPU works in blocks that suit long sequences: the fusion's 512
    queries x 40 keys of width 16 at batch 48 took it 8-11 ms, against 4.5-6.5 ms here in
    float32 and in bfloat16 (whose softmax is slower than float32's on a CPU). In
    bfloat16 the scores are float32 as the kernel's are (mean error against float64
    4.2e-4, the kernel's 3.8e-4; bfloat16 scores gave 6.4e-4). Slices of 2**18 scores
    (1 MiB) stay in cache; the whole (192, 512, 40) at once took 4.5-17 ms from one run
    to the next. Training keeps the fused kernel and its backward.
    """
    b, h, n, e = q.shape
    s = k.shape[2]
    wide = torch.promote_types(q.dtype, torch.float32)
    qs, ks, vs = q.reshape(b * h, n, e), k.reshape(b * h, s, e), v.reshape(b * h, s, e)
    out = torch.empty(b * h, n, e, dtype=v.dtype, device=v.device)
    rows = max(1, _ATTENTION_SLICE // (n * s))
    with torch.autocast(q.device.type, enabled=False):  # autocast would make them bf16
        for i in range(0, b * h, rows):
            scores = torch.bmm(qs[i : i + rows].to(wide), ks[i : i + rows].to(wide).mT)
            weights = scores.mul_(e**-0.5).softmax(dim=-1).to(v.dtype)
            torch.bmm(weights, vs[i : i + rows], out=out[i : i + rows])
    return out.view(b, h, n, e)


_ATTENTION_SLICE = 1 << 18
"""Scores per slice in :func:`_attention_by_products`."""


class Block(nn.Module):
    """Pre-norm transformer block; self-attention, or cross-attention when ``context`` is given."""

    def __init__(self, cfg: ModelConfig, moe: bool = False, cross: bool = False) -> None:
        super().__init__()
        d = cfg.width
        ratio = cfg.fusion_ffn_ratio if cross else cfg.ffn_ratio
        self.norm_q = nn.LayerNorm(d)
        self.norm_kv = nn.LayerNorm(d) if cross else None
        self.attn = Attention(d, cfg.heads)
        self.norm_ff = nn.LayerNorm(d)
        hidden = d * ratio
        self.ff: nn.Module = (
            MoEFeedForward(d, hidden, len(cfg.experts)) if moe else mlp(d, hidden, d)
        )

    def forward(self, x: Tensor, context: Tensor | None = None) -> Tensor:
        q = self.norm_q(x)
        if (context is None) != (self.norm_kv is None):
            raise ValueError("a cross-attention block needs a context, a self-attention one none")
        kv = None if context is None or self.norm_kv is None else self.norm_kv(context)
        x = x + self.attn(q, kv)
        return x + self.ff(self.norm_ff(x))


class PatchEmbed(nn.Module):
    """Mini-PointNet over each kNN group (Point-BERT's two-stage shape), plus a centre encoding."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.width
        self.first = mlp(3, d // 2, d // 2)
        self.second = mlp(d, d, d)
        self.pos = mlp(3 + 6 * cfg.pe_frequencies, d, d)
        self.frequencies = cfg.pe_frequencies

    def forward(self, points: Tensor, centres_idx: Tensor, members: Tensor) -> Tensor:
        centres = gather(points, centres_idx)  # (B, G, 3)
        local = gather(points, members) - centres.unsqueeze(2)  # (B, G, k, 3)
        f = self.first(local)
        # second(cat[f, max over the group]) with its first layer split in two: the
        # pooled half is the same for every member, so it is projected once per group
        # and broadcast (half the FLOPs, and no (B, G, k, d) concatenation).
        lin, h = self.second[0], f.shape[-1]
        assert isinstance(lin, nn.Linear)
        # (contiguous halves: a column slice as the weight makes addmm 2x slower here)
        x = linear(f, lin.weight[:, :h].contiguous(), lin.bias)
        x = x + linear(f.amax(dim=2, keepdim=True), lin.weight[:, h:].contiguous())
        tokens = self.second[1:](x).amax(dim=2)
        return tokens + self.pos(fourier_features(centres, self.frequencies))


class StaticEncoder(nn.Module):
    """Geometry of the current object cloud -> per-point features and patch tokens."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.width
        self.embed = PatchEmbed(cfg)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.static_blocks))
        self.norm = nn.LayerNorm(d)
        self.point_pos = mlp(3 + 6 * cfg.pe_frequencies, d, d)
        self.point_out = mlp(2 * d, d, d)

    def forward(self, points: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``points (B, N, 3)`` -> ``(point_features (B, N, d), tokens (B, G, d),
        centres_idx (B, G), members (B, G, k))``."""
        cfg = self.cfg
        centres_idx, members = group_points(points, cfg.object_patches, cfg.object_group)
        tokens = self.embed(points, centres_idx, members)
        for blk in self.blocks:
            tokens = blk(tokens)
        tokens = self.norm(tokens)
        # Propagate patch tokens back to points: inverse-distance weights over the 3 nearest
        # centres (PointNet++ feature propagation), then mix with each point's own position.
        centres = gather(points, centres_idx)
        near = min(3, cfg.object_patches)
        to_centres = torch.cdist(points, centres)
        # Unordered, the same bits: a partition puts the third nearest third, and the
        # sum of the weights below adds the first two (in either order) before it.
        idx = smallest_k(to_centres, near, ordered=False)
        dist = to_centres.gather(-1, idx)
        w = 1.0 / (dist + 1e-4)
        w = w / w.sum(dim=-1, keepdim=True)
        # The weights as a (B, N, G) matrix with 3 nonzeros a row, applied by one bmm:
        # the same sum as gathering 3 tokens per point and weighting them, 2x faster on
        # a CPU (the gather copies N x 3 token rows; measured 45 -> 20 ms, small, B 48).
        weights = dist.new_zeros(*dist.shape[:-1], tokens.shape[1]).scatter(-1, idx, w)
        interp = torch.bmm(weights, tokens)
        own = self.point_pos(fourier_features(points, cfg.pe_frequencies))
        return self.point_out(torch.cat([interp, own], dim=-1)), tokens, centres_idx, members

    def freeze(self) -> None:
        """Stop training this encoder (the paper keeps its Uni3D encoder frozen)."""
        for p in self.parameters():
            p.requires_grad_(False)

    def load_pretrained(self, path: Path | str) -> None:
        """Load encoder weights from a local safetensors file (keys as in ``state_dict()``).

        A file whose keys or shapes do not match gets one error naming the
        missing, unexpected and mis-shaped keys. Nothing is unpickled.
        """
        path = Path(path)
        if not path.is_file():
            raise MoreError(f"{path}: no such pretrained encoder file")
        state = read_safetensors(path)
        mine = self.state_dict()
        missing, unexpected, bad = state_mismatch(mine, state)
        shapes = [f"{k} {tuple(state[k].shape)} != {tuple(mine[k].shape)}" for k in bad]
        if missing or unexpected or shapes:
            parts = []
            if missing:
                parts.append(f"missing keys: {', '.join(_short(missing))}")
            if unexpected:
                parts.append(f"unexpected keys: {', '.join(_short(unexpected))}")
            if shapes:
                parts.append(f"shape mismatches: {', '.join(_short(shapes))}")
            raise MoreError(
                f"{path}: not a static-encoder checkpoint for this config; " + "; ".join(parts)
            )
        self.load_state_dict(state)


def _short(items: list[str], n: int = 6) -> list[str]:
    return items if len(items) <= n else [*items[:n], f"... {len(items) - n} more"]


class MotionEncoder(nn.Module):
    """Dynamic tokens from the object history and the tool history, mixed by self-attention.

    Object: each point's displacements to its current position over the history,
    with a Fourier encoding of the current position, projected point-wise and
    max-pooled into the static encoder's patches (points keep their identity over
    time, so the same groups apply to every frame). Tool: the same over the past,
    current and next (commanded) tool clouds, pooled into FPS patches of the
    current tool cloud.
    """

    def __init__(self, cfg: ModelConfig, moe: bool = False) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.width
        pe = 3 + 6 * cfg.pe_frequencies
        self.obj_point = mlp(3 * (cfg.history - 1) + pe, d, d)
        self.tool_point = mlp(3 * (cfg.history + 1) + pe, d, d)
        self.obj_pos = mlp(pe, d, d)
        self.tool_pos = mlp(pe, d, d)
        self.kind = nn.Parameter(torch.zeros(2, d))
        self.blocks = nn.ModuleList(Block(cfg, moe=moe) for _ in range(cfg.motion_blocks))
        self.norm = nn.LayerNorm(d)

    def forward(
        self, obj_hist: Tensor, tool_hist: Tensor, centres_idx: Tensor, members: Tensor
    ) -> Tensor:
        """``obj_hist (B, H', N, 3)``, ``tool_hist (B, H'+1, M, 3)`` -> ``(B, G + G_tool, d)``."""
        cfg = self.cfg
        f = cfg.pe_frequencies
        cur = obj_hist[:, -1]
        rel = (obj_hist[:, :-1] - cur.unsqueeze(1)) * MOTION_GAIN
        obj_in = torch.cat([rel.permute(0, 2, 1, 3).flatten(2), fourier_features(cur, f)], dim=-1)
        obj_tok = gather(self.obj_point(obj_in), members).amax(dim=2)
        obj_tok = obj_tok + self.obj_pos(fourier_features(gather(cur, centres_idx), f))

        tool_cur = tool_hist[:, -2]
        trel = (tool_hist - tool_cur.unsqueeze(1)) * MOTION_GAIN
        tool_in = torch.cat(
            [trel.permute(0, 2, 1, 3).flatten(2), fourier_features(tool_cur, f)], -1
        )
        t_idx, t_members = group_points(tool_cur, cfg.tool_patches, cfg.tool_group)
        tool_tok = gather(self.tool_point(tool_in), t_members).amax(dim=2)
        tool_tok = tool_tok + self.tool_pos(fourier_features(gather(tool_cur, t_idx), f))

        tokens = torch.cat([obj_tok + self.kind[0], tool_tok + self.kind[1]], dim=1)
        for blk in self.blocks:
            tokens = blk(tokens)
        return self.norm(tokens)


MOTION_GAIN = 10.0
"""Extra gain on displacements: a 5 mm step is 0.05 after ``coord_scale``, 0.5 after this."""
