"""Sampling MPC on a point-cloud world model: candidates, batched rollout, cost, choice.

One replan (:func:`plan`):

    observed cloud -> candidates   (push: 16 contacts x 3 directions; grasp: 128 moves)
                   -> predictor.predict: every candidate rolled out at once, (B, S, N, 3)
                   -> cost: bidirectional Chamfer (L2, metres) to the goal, every step
                   -> optional MPPI / CEM refinement of the best candidates' end points
                   -> the best candidate *and* the best stop step

A candidate is a straight tool path from a start pose to an end pose, one
waypoint per control period, with the tool's orientation kept. Push candidates
start just off a contact point and drive through it; the executor moves the tool
to the start first (a transit above the object), so their rollout history is the
object at rest with the tool waiting at the start. Grasp candidates start at the
current (grasping) tool pose and keep the real history.

The predictor is anything with ``predict(obj_hist, candidates)``: the learned
models and the heuristic through :class:`ModelPredictor`, or the simulator
itself (the sim driver's oracle). The planner never knows which.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import NamedTuple, Protocol, TypeVar

import numpy as np
import open3d as o3d
import torch

from more.core.errors import MoreError
from more.core.geometry import chamfer_distance, fps_np, rotation_z
from more.model.traced import FixedRoute
from more.model.world_model import Model, WorldModel, rollout
from more.plan.driver import DriverFault

T = TypeVar("T")
R = TypeVar("R")

REFINERS = ("none", "mppi", "cem")


@dataclass(frozen=True)
class MPCConfig:
    contacts: int = 16
    """Contact points sampled (FPS) on the observed cloud, non-prehensile."""
    directions: int = 3
    """Push directions per contact, spread about the inward normal."""
    spread_deg: float = 30.0
    """Half-angle of that spread (directions = 1 pushes along the normal only)."""
    push_m: float = 0.03
    """How far a push drives past its contact point, metres."""
    standoff_m: float = 0.012
    """Gap between the tool face and the contact point at a push's start."""
    push_frames: int = 10
    """Waypoints (= rollout steps) of a push."""
    grasp_samples: int = 128
    """Tool displacements sampled after a grasp."""
    cube_m: float = 0.14
    """Edge of the cube the grasp displacements are drawn from (uniformly)."""
    grasp_frames: int = 10
    clearance_m: float = 0.004
    """Lowest gap between the tool and the table."""
    refine: str = "none"
    """none | mppi | cem: refine the end points of the best candidates."""
    refine_iters: int = 2
    refine_elites: int = 4
    refine_samples: int = 24
    """Perturbed candidates per iteration (all elites together)."""
    refine_sigma_m: float = 0.01
    temperature: float = 0.1
    """MPPI temperature, relative to the spread of the sampled costs."""
    obstacle_weight: float = 0.0
    """Weight of the obstacle term: the share of predicted object points and tool
    waypoints inside any obstacle box (0 disables it)."""
    obstacles: tuple[tuple[float, float, float, float, float, float], ...] = ()
    """Axis-aligned boxes (xmin, xmax, ymin, ymax, zmin, zmax), world frame."""

    def __post_init__(self) -> None:
        if self.refine not in REFINERS:
            raise MoreError(f"unknown refiner {self.refine!r}; choose one of {', '.join(REFINERS)}")
        for name in ("contacts", "directions", "push_frames", "grasp_samples", "grasp_frames",
                     "refine_elites", "refine_samples"):  # fmt: skip
            if getattr(self, name) < 1:
                raise MoreError(f"mpc {name} must be at least 1")
        if self.refine_iters < 0:
            raise MoreError("mpc refine_iters must be >= 0")
        for name in ("push_m", "cube_m", "refine_sigma_m", "temperature"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise MoreError(f"mpc {name} must be a positive number, got {v}")
        for name in ("spread_deg", "standoff_m", "clearance_m", "obstacle_weight"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise MoreError(f"mpc {name} must be a number >= 0, got {v}")


class Candidates(NamedTuple):
    start: np.ndarray
    """``(B, 4, 4)`` tool pose the candidate starts from."""
    poses: np.ndarray
    """``(B, S, 4, 4)`` its waypoints."""
    widths: np.ndarray
    """``(B, S)`` gripper openings."""
    tool_seq: np.ndarray
    """``(B, H' + S, M, 3)`` tool clouds: the rollout's tool history, then the waypoints."""
    kind: str
    """``push`` (the executor transits to ``start`` first) or ``move`` (starts here)."""


class Predictor(Protocol):
    """A world model as the planner sees it."""

    def predict(self, obj_hist: np.ndarray, cands: Candidates) -> np.ndarray:
        """``(B, S, N, 3)`` predicted object clouds from ``obj_hist (H', N, 3)``."""
        ...

    def gate(self, obj_hist: np.ndarray, tool_hist: np.ndarray) -> np.ndarray | None:
        """Gate probabilities ``(K,)`` on a history (``tool_hist (H'+1, M, 3)``), or None."""
        ...


class ModelPredictor:
    """A world model (learned or heuristic) behind the :class:`Predictor` interface.

    ``route``: the expert chosen by the probe phase. Planning rollouts start from a
    history that need not show the object's motion (push candidates start at rest),
    so the gate's choice on the probe history is kept for them (``routing="label"``).
    None lets the gate route every rollout step itself.
    """

    def __init__(
        self, model: Model, history: int, chunk: int | None = None, trace: bool = True
    ) -> None:
        """``chunk``: candidates rolled out per model call; by default 24 on a CPU and 64
        elsewhere. It bounds memory, and on a CPU a batch whose activations stay in cache
        is faster: the replan of 48 candidates (``bench/mpc.py``, 2 cores, 2 MiB of L2)
        took 0.81 / 2.38 s for ``tiny`` / ``small`` in chunks of 24 against 0.91 / 2.97 s
        in one chunk of 48, and 0.86 / 2.54 s in chunks of 16, alternated in one run. The
        tensors are built on the model's device, so the planner runs wherever the model
        was put. ``trace``: roll out under a fixed route with traced steps
        (:mod:`more.model.traced`; the same bits, on a CPU); False runs the model."""
        self.model = model.eval()
        self._steps = FixedRoute(model) if trace and isinstance(model, WorldModel) else model
        self.history = history
        self.route: int | None = None
        param = next(iter(model.parameters()), None)
        self.device = param.device if param is not None else torch.device("cpu")
        self.chunk = chunk if chunk is not None else 24 if self.device.type == "cpu" else 64

    def _tensor(self, x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(x, dtype=torch.float32).to(self.device)

    @torch.inference_mode()
    def gate(self, obj_hist: np.ndarray, tool_hist: np.ndarray) -> np.ndarray | None:
        out = self.model(self._tensor(obj_hist[None]), self._tensor(tool_hist[None]), "gate")
        if out.logits is None:
            return None
        return out.logits.softmax(dim=-1)[0].cpu().numpy().astype(np.float64)

    @torch.inference_mode()
    def predict(
        self, obj_hist: np.ndarray, cands: Candidates, sequential: bool = False
    ) -> np.ndarray:
        """Roll every candidate out, in chunks of ``self.chunk`` (one at a time when
        ``sequential``).

        On a CPU with several torch threads and at least as many chunks, the chunks
        run side by side, one per Python thread, each op on one core, instead of one
        chunk after another with every op split over the cores. A chunk's ops are
        small (a ``tiny`` replan is about 94 000 of them), and splitting each costs a
        synchronisation. The replan of 48 candidates on 2 cores, before and after
        alternated in one run (docs/planning.md): ``small`` 2.49-2.94 -> 2.16-2.59 s
        in fp32 and 1.31-1.50 -> 1.09-1.26 s in bf16; ``tiny`` gains less than the
        noise of those rounds. The predictions are the same bits
        (``tests/plan/test_mpc.py``).
        """
        b, steps = cands.poses.shape[:2]
        size = 1 if sequential else self.chunk
        hist = self._tensor(obj_hist)

        def chunk(i: int) -> np.ndarray:
            tool = self._tensor(cands.tool_seq[i : i + size])
            n = tool.shape[0]
            oh = hist.expand(n, *obj_hist.shape)
            if self.route is None:
                r = rollout(self.model, oh, tool, steps, "gate")
            else:
                labels = torch.full((n,), self.route, dtype=torch.long, device=self.device)
                r = rollout(self._steps, oh, tool, steps, "label", labels, logits=False)
            return r.preds.cpu().numpy()

        starts = range(0, b, size)
        threads = torch.get_num_threads()
        # Side by side only where every core gets a chunk: a machine with more cores
        # than chunks keeps splitting each op over all of them (not measured here).
        if self.device.type != "cpu" or sequential or threads < 2 or len(starts) < threads:
            return np.concatenate([chunk(i) for i in starts])
        return np.concatenate(side_by_side(chunk, starts, threads))


def side_by_side(fn: Callable[[T], R], items: Iterable[T], threads: int) -> list[R]:
    """``[fn(x) for x in items]``, ``threads`` Python threads at once, torch's ops one core
    each inside (:meth:`ModelPredictor.predict`'s chunks, and ``bench/model.py``'s). Grad
    and inference mode are per thread: each call runs under the caller's."""
    inference, grad = torch.is_inference_mode_enabled(), torch.is_grad_enabled()

    def call(x: T) -> R:
        with torch.inference_mode(inference), torch.set_grad_enabled(grad):
            return fn(x)

    with intra_op_threads(1), ThreadPoolExecutor(threads) as pool:
        return list(pool.map(call, items))


@contextlib.contextmanager
def intra_op_threads(n: int) -> Iterator[None]:
    """torch's intra-op thread count set to ``n`` inside, and put back after."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


# ----------------------------------------------------------------------------- candidates


def outward_normals(points: np.ndarray, k: int = 16) -> np.ndarray:
    """Unit normals of a cloud (Open3D PCA over k neighbours), flipped away from its centroid."""
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k))
    n = np.asarray(pc.normals)
    flip = np.einsum("ij,ij->i", n, points - points.mean(axis=0)) < 0
    n[flip] *= -1.0
    return n


def _linear(start: np.ndarray, end: np.ndarray, frames: int) -> np.ndarray:
    """``(B, S, 3)`` waypoints from (but excluding) ``start (B, 3)`` to ``end (B, 3)``."""
    a = np.arange(1, frames + 1) / frames
    return start[:, None] + a[None, :, None] * (end - start)[:, None]


def _assemble(
    start: np.ndarray,
    end: np.ndarray,
    frames: int,
    widths: np.ndarray,
    tool_at: ToolAt,
    tool_hist: np.ndarray | None,
    history: int,
    kind: str,
) -> Candidates:
    """Waypoints, poses and tool clouds of straight paths ``start (B, 4, 4) -> end (B, 3)``."""
    pos = _linear(start[:, :3, 3], end, frames)  # (B, S, 3)
    poses = np.repeat(start[:, None], frames, axis=1).copy()
    poses[:, :, :3, 3] = pos
    # Orientation is fixed along a path, so the tool cloud just translates.
    at_start = np.stack([tool_at(T, float(w[0])) for T, w in zip(start, widths, strict=True)])
    moving = at_start[:, None] + (pos - start[:, None, :3, 3])[:, :, None]
    if tool_hist is None:  # the tool has waited at the start (after a transit)
        past = np.repeat(at_start[:, None], history, axis=1)
    else:
        past = np.repeat(tool_hist[None], len(start), axis=0)
    tool_seq = np.concatenate([past, moving], axis=1).astype(np.float32)
    return Candidates(start, poses, np.repeat(widths[:, :1], frames, axis=1), tool_seq, kind)


class ToolAt(Protocol):
    def __call__(self, pose: np.ndarray, width: float, /) -> np.ndarray: ...


def tool_extent(tool_local: np.ndarray, direction: np.ndarray) -> float:
    """How far the tool reaches from its origin along ``direction`` (tool cloud at identity)."""
    return float((tool_local @ direction).max())


def push_candidates(
    cloud: np.ndarray,
    tool_pose: np.ndarray,
    tool_at: ToolAt,
    cfg: MPCConfig,
    history: int,
    rng: np.random.Generator,
    clamp: ToolClamp | None = None,
) -> Candidates:
    """Contacts x directions straight pushes on ``cloud (N, 3)``, tool orientation kept.

    Contacts are FPS-spread over the points whose outward normal is mostly
    horizontal (side faces); the push height is the contact's, kept clear of the table.
    """
    normals = outward_normals(cloud)
    side = np.flatnonzero(np.abs(normals[:, 2]) < 0.7)
    if len(side) < cfg.contacts:
        side = np.arange(len(cloud))
    start_idx = int(rng.integers(len(side)))
    pick = side[fps_np(cloud[side].astype(np.float32), min(cfg.contacts, len(side)), start_idx)]
    R = tool_pose[:3, :3]
    local = tool_at(np.eye(4), 0.0)  # tool cloud in its own frame
    local = local @ R.T  # rotated as the tool is held, origin at 0
    bottom = -float(local[:, 2].min())
    centre = cloud.mean(axis=0)
    angles = np.radians(np.linspace(-cfg.spread_deg, cfg.spread_deg, cfg.directions))
    if cfg.directions == 1:
        angles = np.zeros(1)
    starts, ends = [], []
    for i in pick:
        n = normals[i].copy()
        n[2] = 0.0
        if np.linalg.norm(n) < 1e-6:
            n = cloud[i] - centre
            n[2] = 0.0
        n /= max(np.linalg.norm(n), 1e-9)
        for a in angles:
            d = rotation_z(float(a)) @ -n  # into the object
            z = max(float(min(cloud[i, 2], centre[2])), bottom + cfg.clearance_m)
            contact = np.array([cloud[i, 0], cloud[i, 1], z])
            s = contact - d * (cfg.standoff_m + tool_extent(local, d))
            e = contact + d * cfg.push_m
            T = tool_pose.copy()
            T[:3, 3] = s
            starts.append(T)
            ends.append(e)
    start, end = np.stack(starts), np.stack(ends)
    if clamp is not None:
        start[:, :3, 3] = clamp(start[:, :3, 3])
        end = clamp(end)
    widths = np.zeros((len(start), 1))
    return _assemble(start, end, cfg.push_frames, widths, tool_at, None, history, "push")


class ToolClamp(Protocol):
    def __call__(self, p: np.ndarray, /) -> np.ndarray: ...


def move_candidates(
    tool_pose: np.ndarray,
    width: float,
    tool_hist: np.ndarray,
    tool_at: ToolAt,
    cfg: MPCConfig,
    history: int,
    rng: np.random.Generator,
    clamp: ToolClamp | None = None,
    samples: int | None = None,
) -> Candidates:
    """Grasped-object moves: displacements uniform in a ``cube_m`` cube from the tool pose."""
    n = cfg.grasp_samples if samples is None else samples
    delta = rng.uniform(-cfg.cube_m / 2, cfg.cube_m / 2, (n, 3))
    return moves_to(
        tool_pose, width, tool_pose[:3, 3] + delta, tool_hist, tool_at, cfg, history, clamp
    )


def moves_to(
    tool_pose: np.ndarray,
    width: float,
    ends: np.ndarray,
    tool_hist: np.ndarray,
    tool_at: ToolAt,
    cfg: MPCConfig,
    history: int,
    clamp: ToolClamp | None = None,
) -> Candidates:
    if clamp is not None:
        ends = clamp(ends)
    start = np.repeat(tool_pose[None], len(ends), axis=0)
    widths = np.full((len(ends), 1), width)
    return _assemble(start, ends, cfg.grasp_frames, widths, tool_at, tool_hist, history, "move")


# ----------------------------------------------------------------------------- cost and choice


def cost(preds: np.ndarray, goal: np.ndarray, cands: Candidates, cfg: MPCConfig) -> np.ndarray:
    """``(B, S)``: bidirectional L2 Chamfer (m) of every predicted step to the goal, plus
    the optional obstacle term."""
    p = torch.as_tensor(preds, dtype=torch.float32)
    g = torch.as_tensor(goal, dtype=torch.float32)
    c = chamfer_distance(p, g, variant="l2", reduction="none").numpy().astype(np.float64)
    if cfg.obstacle_weight > 0 and cfg.obstacles:
        c = c + cfg.obstacle_weight * _obstacle_share(preds, cands, cfg.obstacles)
    # A rollout that diverged (non-finite points) is never the best.
    return np.where(np.isfinite(c), c, np.inf)


def _obstacle_share(
    preds: np.ndarray, cands: Candidates, boxes: tuple[tuple[float, ...], ...]
) -> np.ndarray:
    inside_obj = np.zeros(preds.shape[:3], bool)
    inside_tool = np.zeros(cands.poses.shape[:2], bool)
    tool_pos = cands.poses[:, :, :3, 3]
    for x0, x1, y0, y1, z0, z1 in boxes:
        lo, hi = np.array([x0, y0, z0]), np.array([x1, y1, z1])
        inside_obj |= np.all((preds >= lo) & (preds <= hi), axis=-1)
        inside_tool |= np.all((tool_pos >= lo) & (tool_pos <= hi), axis=-1)
    # A tool that has entered an obstacle stays penalised for the rest of its path.
    hit = np.maximum.accumulate(inside_tool, axis=1)
    return inside_obj.mean(axis=-1) + hit.astype(np.float64)


class Choice(NamedTuple):
    candidate: int
    """Which candidate."""
    stop: int
    """Execute waypoints ``0 .. stop`` (inclusive)."""
    cost: float
    prediction: np.ndarray
    """``(N, 3)`` the predicted cloud at the stop step."""
    candidates: Candidates
    """The pool the choice was made from (refined candidates appended)."""
    costs: np.ndarray
    """``(B, S)`` costs of that pool."""


def choose(costs: np.ndarray) -> tuple[int, int]:
    """The best (candidate, stop step) over every candidate and every step; a fault when
    no candidate has a finite cost (every rollout diverged)."""
    if not np.isfinite(costs).any():
        raise DriverFault(f"every one of the {costs.shape[0]} candidates' predicted clouds "
                          "is non-finite: the model diverged")  # fmt: skip
    flat = int(np.argmin(costs))
    return flat // costs.shape[1], flat % costs.shape[1]


def _concat(a: Candidates, b: Candidates) -> Candidates:
    return Candidates(
        np.concatenate([a.start, b.start]),
        np.concatenate([a.poses, b.poses]),
        np.concatenate([a.widths, b.widths]),
        np.concatenate([a.tool_seq, b.tool_seq]),
        a.kind,
    )


def _subset(c: Candidates, idx: np.ndarray) -> Candidates:
    return Candidates(c.start[idx], c.poses[idx], c.widths[idx], c.tool_seq[idx], c.kind)


def plan(
    predictor: Predictor,
    obj_hist: np.ndarray,
    goal: np.ndarray,
    cands: Candidates,
    cfg: MPCConfig,
    rng: np.random.Generator,
    tool_at: ToolAt,
    history: int,
    clamp: ToolClamp | None = None,
) -> Choice:
    """Roll out every candidate, score every step, optionally refine, and choose."""
    preds = predictor.predict(obj_hist, cands)
    costs = cost(preds, goal, cands, cfg)
    for _ in range(cfg.refine_iters if cfg.refine != "none" else 0):
        extra = _perturbed(cands, costs, cfg, rng, tool_at, history, clamp)
        p2 = predictor.predict(obj_hist, extra)
        c2 = cost(p2, goal, extra, cfg)
        if cfg.refine == "mppi":
            # The exp(-cost / temperature)-weighted mean of the perturbed end points,
            # scored as one more candidate (temperature relative to the cost spread).
            best = c2.min(axis=1)
            # Over the finite costs only: one diverged sample (+inf) made the spread NaN
            # and every weight with it; a diverged sample gets weight 0.
            ok = np.isfinite(best)
            if not ok.any():
                break
            spread = max(float(best[ok].std()), 1e-9)
            w = np.zeros_like(best)
            w[ok] = np.exp(-(best[ok] - best[ok].min()) / (cfg.temperature * spread))
            end = (w[:, None] * extra.poses[:, -1, :3, 3]).sum(axis=0) / w.sum()
            k = int(np.argmin(best))
            mean = _retarget(_subset(extra, np.array([k])), end[None], tool_at, history, clamp)
            pm = predictor.predict(obj_hist, mean)
            extra = _concat(extra, mean)
            p2 = np.concatenate([p2, pm])
            c2 = np.concatenate([c2, cost(pm, goal, mean, cfg)])
        cands = _concat(cands, extra)
        preds = np.concatenate([preds, p2])
        costs = np.concatenate([costs, c2])
    b, s = choose(costs)
    return Choice(b, s, float(costs[b, s]), preds[b, s], cands, costs)


def _retarget(
    c: Candidates,
    ends: np.ndarray,
    tool_at: ToolAt,
    history: int,
    clamp: ToolClamp | None,
) -> Candidates:
    """The same starts as ``c`` with new end points ``(B, 3)``."""
    if clamp is not None:
        ends = clamp(ends)
    tool_hist = None if c.kind == "push" else c.tool_seq[0, :history]
    frames = c.poses.shape[1]
    return _assemble(c.start, ends, frames, c.widths[:, :1], tool_at, tool_hist, history, c.kind)


def _perturbed(
    cands: Candidates,
    costs: np.ndarray,
    cfg: MPCConfig,
    rng: np.random.Generator,
    tool_at: ToolAt,
    history: int,
    clamp: ToolClamp | None,
) -> Candidates:
    """New candidates around the elites' end points (each keeps its elite's start).

    MPPI perturbs each elite's end with Gaussian noise of ``refine_sigma_m``; CEM
    draws the ends from the Gaussian fitted to the elites' ends. Pushes move their
    end in the horizontal plane only.
    """
    best = costs.min(axis=1)
    elites = np.argsort(best)[: cfg.refine_elites]
    ends = cands.poses[elites, -1, :3, 3]
    per = max(1, cfg.refine_samples // len(elites))
    src = np.repeat(elites, per)
    mask = np.array([1.0, 1.0, 0.0 if cands.kind == "push" else 1.0])
    noise = rng.normal(0.0, 1.0, (len(src), 3)) * mask
    if cfg.refine == "cem":
        sd = ends.std(axis=0) + cfg.refine_sigma_m
        new_ends = ends.mean(axis=0) + noise * sd
    else:
        new_ends = np.repeat(ends, per, axis=0) + noise * cfg.refine_sigma_m
    if cands.kind == "push":
        new_ends[:, 2] = np.repeat(ends[:, 2], per)
    return _retarget(_subset(cands, src), new_ends, tool_at, history, clamp)
