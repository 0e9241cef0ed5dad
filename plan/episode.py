"""The probe -> gate -> plan -> execute -> observe -> replan loop, on any :class:`Driver`.

:func:`run_episode` drives one trial:

1. **probe**: a few short random pokes (or, after a grasp, small random moves) so
   that the history holds the object's response; the gate reads it and its choice
   is recorded (and kept for the planning rollouts, see ``ModelPredictor.route``);
2. **plan**: sample candidates on the latest observation, roll them out, choose the
   best candidate and stop step (:mod:`more.plan.mpc`);
3. **execute** the chosen waypoints one control period at a time, observing after
   each one; push candidates are reached by a transit above the object first, which
   comes down clear of the object and moves in at push height;
4. repeat until the Chamfer distance to the goal is under the threshold, the step
   budget is spent, or the driver faults.

Everything observed, predicted and chosen goes to an :class:`EpisodeLog`, which is
written (HDF5 + rerun ``.rrd``, both atomic) whether the episode succeeds, runs out
of steps or faults. A fault stops the robot (``driver.close()`` by the caller) and
is re-raised after the log is on disk, so the command exits non-zero.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from more.core.episode import REGIMES
from more.core.errors import MoreError
from more.core.geometry import chamfer_np
from more.core.io import atomic_path
from more.core.show import recording
from more.plan import mpc as M
from more.plan.driver import (
    Driver,
    DriverFault,
    Executed,
    Observation,
    PerceptionLost,
    Trajectory,
)

PHASES = ("probe", "transit", "plan")


@dataclass(frozen=True)
class EpisodeConfig:
    probes: int = 2
    """Random pokes (or grasped moves) before planning."""
    probe_m: float = 0.015
    """How far a probe poke drives past contact."""
    grasp_probe_m: float = 0.03
    """How far a grasped probe moves: exactly this far, in a random direction at least
    ``LIFT_MIN_DEG`` above the horizontal."""
    max_steps: int = 6
    """Planning steps (replans) at most."""
    threshold: float = 0.01
    """Success: bidirectional L2 Chamfer distance to the goal below this, metres."""
    clearance_m: float = 0.03
    """Height of a transit above the object's top."""
    route: str | None = None
    """The expert the planning rollouts use, by regime (rigid_np, deform_np, deform_p),
    instead of the probes' gate reading: for an object whose kind you know. The probes
    still run and their reading is still logged. Through cameras the shipped gate takes a
    rigid object for deform_np (docs/real.md). Models that route to one expert only."""
    mpc: M.MPCConfig = field(default_factory=M.MPCConfig)
    seed: int = 0
    """Seed of the probes' random moves. ``more run``: the first trial's scene seed
    (trial k runs seed + k, and its probes draw from that seed)."""

    def __post_init__(self) -> None:
        if not (np.isfinite(self.threshold) and self.threshold > 0):
            raise MoreError(f"episode: threshold must be a positive number, got {self.threshold}")
        if self.max_steps < 1 or self.probes < 0:
            raise MoreError("episode: max_steps >= 1 and probes >= 0 are required")
        for name in ("probe_m", "grasp_probe_m", "clearance_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise MoreError(f"episode: {name} must be a positive number, got {v}")
        if self.route is not None and self.route not in REGIMES:
            raise MoreError(f"unknown --route {self.route!r}; choose one of {', '.join(REGIMES)}")


def check_goal(goal: np.ndarray, where: str) -> np.ndarray:
    """A finite ``(N, 3)`` goal cloud as float32 (any N: Chamfer needs no correspondence)."""
    goal = np.asarray(goal)
    if goal.ndim != 2 or goal.shape[1] != 3 or len(goal) < 1:
        raise MoreError(f"{where}: a goal cloud is (N, 3), got {goal.shape}")
    if not np.isfinite(goal).all():
        bad = int((~np.isfinite(goal)).any(axis=1).sum())
        raise MoreError(f"{where}: the goal cloud has {bad} non-finite point(s)")
    return goal.astype(np.float32)


class History:
    """The last ``H' + 1`` observations (the model reads H' of them plus the next tool)."""

    def __init__(self, length: int) -> None:
        self.obs: deque[Observation] = deque(maxlen=length)

    def push(self, obs: Observation) -> None:
        self.obs.append(obs)

    @property
    def latest(self) -> Observation:
        return self.obs[-1]

    def clouds(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """``(n, N, 3)`` objects and ``(n, M, 3)`` tools, padded at the front by repeating
        the oldest frame when fewer were observed (the object at rest)."""
        frames = list(self.obs)[-n:]
        frames = [frames[0]] * (n - len(frames)) + frames
        return (
            np.stack([o.object_points for o in frames]),
            np.stack([o.tool_points for o in frames]),
        )


class EpisodeLog:
    """Everything one trial saw and chose, written as HDF5 and a rerun recording."""

    def __init__(self, meta: dict[str, Any], goal: np.ndarray) -> None:
        self.meta = dict(meta)
        self.goal = goal
        self.frames: list[tuple[Observation, int]] = []
        self.steps: list[dict[str, Any]] = []
        self.clips: list[str] = []
        self.status = "running"
        self.message = ""

    def frame(self, obs: Observation, phase: str) -> None:
        self.frames.append((obs, PHASES.index(phase)))

    def clip(self, executed: Executed) -> None:
        self.clips.extend(f"frame {len(self.frames)}: {c}" for c in executed.clipped)

    def summary(self) -> dict[str, Any]:
        """``cd_per_step``: the distance to the goal after probing, then after each step."""
        cds = [self.meta["cd_probed"]] if "cd_probed" in self.meta else []
        cds += [s["cd_after"] for s in self.steps]
        return {
            **self.meta,
            "status": self.status,
            "message": self.message,
            "cd_per_step": cds,
            "final_cd": cds[-1] if cds else None,
            "steps": len(self.steps),
            "clipped": len(self.clips),
        }

    def write(self, stem: Path) -> None:
        import h5py

        stem.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(stem.with_suffix(".h5")) as tmp, h5py.File(tmp, "w") as f:
            f.attrs["summary"] = json.dumps(self.summary())
            f.attrs["clips"] = json.dumps(self.clips)
            f.create_dataset("goal", data=self.goal)
            if self.frames:
                g = f.create_group("frames")
                obs = [o for o, _ in self.frames]
                g.create_dataset("object_points", data=np.stack([o.object_points for o in obs]))
                g.create_dataset("tool_points", data=np.stack([o.tool_points for o in obs]))
                g.create_dataset("tool_pose", data=np.stack([o.tool_pose for o in obs]))
                g.create_dataset("width", data=np.array([o.width for o in obs]))
                g.create_dataset("stamp", data=np.array([o.stamp for o in obs]))
                g.create_dataset("phase", data=np.array([p for _, p in self.frames], np.int8))
                g.attrs["phases"] = json.dumps(PHASES)
            if self.steps:
                g = f.create_group("steps")
                for key in ("cd_before", "cd_after", "cost", "stop", "frame", "candidates"):
                    g.create_dataset(key, data=np.array([s[key] for s in self.steps]))
                for key in ("prediction", "poses"):
                    g.create_dataset(key, data=np.stack([s[key] for s in self.steps]))
                gates = [s["gate"] for s in self.steps]
                if all(x is not None for x in gates):
                    g.create_dataset("gate", data=np.stack(gates))
        self._write_rrd(stem.with_suffix(".rrd"))

    def _write_rrd(self, path: Path) -> None:
        with recording(path, "more-mpc") as r:
            r.text("summary", json.dumps(self.summary(), indent=1))
            r.points("goal", self.goal, static=True)
            planned = {s["frame"]: s for s in self.steps}
            for k, (obs, phase) in enumerate(self.frames):
                r.at(k, obs.stamp)
                r.points("object", obs.object_points)
                r.points("tool", obs.tool_points)
                r.event("phase", PHASES[phase])
                if k in planned:
                    r.points("prediction", planned[k]["prediction"])
                    r.scalar("cost/chamfer", planned[k]["cd_before"])


# ----------------------------------------------------------------------------- motions


def _steps_between(a: np.ndarray, b: np.ndarray, step: float) -> np.ndarray:
    n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
    return a + (np.arange(1, n + 1) / n)[:, None] * (b - a)


def transit_path(
    driver: Driver, start: np.ndarray, target: np.ndarray, top: float,
    via: np.ndarray | None = None,
) -> Trajectory:  # fmt: skip
    """Up to ``top``, across, and down to ``target``, inside the speed limit (orientation
    of ``target``). With ``via`` (a position at ``target``'s height), down there instead,
    then across to ``target`` at that height."""
    step = 0.9 * driver.limits.max_speed * driver.control_dt
    a = start[:3, 3]
    b = target[:3, 3]
    low = b if via is None else np.asarray(via, dtype=np.float64)
    z = max(top, a[2], b[2])
    up = np.array([a[0], a[1], z])
    over = np.array([low[0], low[1], z])
    pts = [
        _steps_between(a, up, step),
        _steps_between(up, over, step),
        _steps_between(over, low, step),
    ]
    if np.linalg.norm(b - low) > 0.0:
        pts.append(_steps_between(low, b, step))
    pos = np.concatenate(pts)
    poses = np.repeat(target[None], len(pos), axis=0).copy()
    poses[:, :3, 3] = pos
    return Trajectory(poses, None)


DESCENT_CLEARANCE_M = 0.02
"""How far, in the plane, the tool's footprint stays from the observed object where a
push's transit comes down (:func:`descent_point`)."""

DESCENT_STEP_M = 0.005
DESCENT_BACK_MAX_M = 0.1


def descent_point(
    driver: Driver, target: np.ndarray, direction: np.ndarray, cloud: np.ndarray
) -> np.ndarray:
    """Where a push's transit comes down: the start ``target`` moved back against the
    push ``direction``, in steps of 5 mm, until the tool's footprint is
    :data:`DESCENT_CLEARANCE_M` clear of every point of ``cloud`` in the plane (at most
    10 cm back, and inside the workspace). Returns the position, at ``target``'s height.

    A push starts only a standoff (12 mm) from the observed cloud, and a cloud fused
    from cameras can miss the side that faces the tool by more than that: on the demo's
    calibrated rig, the fused push-box's near face sat 3-7 mm inside the true one. A
    tool that comes down on the object's edge presses it into the table (in the
    simulator the box went through it). Coming down clear and moving in at push height
    turns the same error into a nudge sideways.
    """
    d = np.array([direction[0], direction[1], 0.0], dtype=np.float64)
    if np.linalg.norm(d) < 1e-9:  # no horizontal push: back away from the object instead
        d = np.array([*(cloud.mean(axis=0)[:2] - target[:2, 3]), 0.0])
    d /= max(float(np.linalg.norm(d)), 1e-9)
    obj = np.asarray(cloud, dtype=np.float64)[:, :2]
    pose = target.copy()
    for k in range(round(DESCENT_BACK_MAX_M / DESCENT_STEP_M) + 1):
        pose[:3, 3] = driver.limits.clamp(target[:3, 3] - k * DESCENT_STEP_M * d)
        foot = driver.tool_points_at(pose, 0.0)[:, :2]
        gap = np.sqrt(((foot[:, None] - obj[None]) ** 2).sum(-1).min())
        if gap >= DESCENT_CLEARANCE_M:
            break
    return pose[:3, 3].copy()


def _tool_bottom(driver: Driver, pose: np.ndarray) -> float:
    pts = driver.tool_points_at(pose, 0.0)
    return float(pose[2, 3] - pts[:, 2].min())


class Runner:
    """One trial's state: the driver, the history and the log."""

    def __init__(self, driver: Driver, cfg: EpisodeConfig, log: EpisodeLog, history: int) -> None:
        self.driver = driver
        self.cfg = cfg
        self.log = log
        self.h = history
        self.hist = History(history + 1)
        self.rng = np.random.default_rng([cfg.seed, 7])

    def observe(self, phase: str) -> Observation:
        obs = self.driver.observe()
        if not np.isfinite(obs.object_points).all():  # a distance to it would be no distance
            raise PerceptionLost("the driver's object cloud holds non-finite points")
        self.hist.push(obs)
        self.log.frame(obs, phase)
        return obs

    def move(self, traj: Trajectory, phase: str, observe_each: bool) -> None:
        if observe_each:
            for k in range(len(traj.poses)):
                w = None if traj.widths is None else traj.widths[k : k + 1]
                self.log.clip(self.driver.execute(Trajectory(traj.poses[k : k + 1], w)))
                self.observe(phase)
        else:
            self.log.clip(self.driver.execute(traj))
            self.observe(phase)

    def transit_to(self, target: np.ndarray, push: np.ndarray | None = None) -> None:
        """Over the object to ``target``; for a push (its horizontal ``push`` direction),
        down clear of the object first (:func:`descent_point`)."""
        obs = self.hist.latest
        top = float(obs.object_points[:, 2].max()) + _tool_bottom(self.driver, target)
        via = None if push is None else descent_point(self.driver, target, push,
                                                      obs.object_points)  # fmt: skip
        path = transit_path(self.driver, obs.tool_pose, target, top + self.cfg.clearance_m, via)
        self.move(path, "transit", observe_each=False)

    def run_candidate(self, cands: M.Candidates, b: int, stop: int, phase: str) -> None:
        if cands.kind == "push":
            self.transit_to(cands.start[b], cands.poses[b, -1, :3, 3] - cands.start[b, :3, 3])
        traj = Trajectory(cands.poses[b, : stop + 1], cands.widths[b, : stop + 1])
        self.move(traj, phase, observe_each=True)

    def candidates(self, mpc: M.MPCConfig) -> M.Candidates:
        obs = self.hist.latest
        clamp = self.driver.limits.clamp
        if self.driver.prehensile:
            _, tools = self.hist.clouds(self.h)
            return M.move_candidates(obs.tool_pose, obs.width, tools, self.driver.tool_points_at,
                                     mpc, self.h, self.rng, clamp)  # fmt: skip
        return M.push_candidates(obs.object_points, obs.tool_pose, self.driver.tool_points_at,
                                 mpc, self.h, self.rng, clamp)  # fmt: skip

    def lift(self, distance: float) -> M.Candidates:
        """One grasped move of ``distance`` in a random direction (azimuth uniform,
        elevation uniform in ``LIFT_MIN_DEG``..90 degrees), clamped to the workspace."""
        obs = self.hist.latest
        azimuth = self.rng.uniform(0.0, 2.0 * np.pi)
        elevation = np.radians(self.rng.uniform(LIFT_MIN_DEG, 90.0))
        direction = np.array([np.cos(azimuth) * np.cos(elevation),
                              np.sin(azimuth) * np.cos(elevation), np.sin(elevation)])  # fmt: skip
        end = obs.tool_pose[:3, 3] + distance * direction
        _, tools = self.hist.clouds(self.h)
        return M.moves_to(obs.tool_pose, obs.width, end[None], tools, self.driver.tool_points_at,
                          self.cfg.mpc, self.h, self.driver.limits.clamp)  # fmt: skip

    def grasp(self) -> None:
        """Open, come down around the object's centre, close."""
        obs = self.hist.latest
        centre = obs.object_points.mean(axis=0)
        target = obs.tool_pose.copy()
        bottom = _tool_bottom(self.driver, target)
        target[:3, 3] = [centre[0], centre[1], max(centre[2], bottom + self.cfg.mpc.clearance_m)]
        across = obs.tool_pose[:3, 1]  # fingers close along the tool's y axis
        half = float(np.abs((obs.object_points - centre) @ across).max())
        opening = min(self.driver.limits.max_width, 2.0 * half + 0.04)
        self.move(Trajectory(obs.tool_pose[None], np.array([opening])), "transit", False)
        self.transit_to(target)
        self.driver.grasp()
        self.observe("transit")

    def obj_history(self, cands: M.Candidates) -> np.ndarray:
        if cands.kind == "push":  # the object at rest while the tool transits
            return np.repeat(self.hist.latest.object_points[None], self.h, axis=0)
        return self.hist.clouds(self.h)[0]

    def gate(self, predictor: M.Predictor) -> np.ndarray | None:
        objs, tools = self.hist.clouds(self.h + 1)
        return predictor.gate(objs[:-1], tools)


LIFT_MIN_DEG = 30.0
"""A grasped probe's least elevation: enough lift to show the object is carried."""


def random_action(runner: Runner, distance: float, phase: str) -> None:
    """One random poke (push past contact by ``distance``) or grasped move.

    A grasped probe moves ``distance`` up and sideways, never down: it lifts the
    object off the table the way a grasp-and-manipulate motion starts, and does not
    press it into the table. Its length is fixed, as a poke's is, so every probe
    moves the object enough for the gate to read (a point drawn in a cube can land
    next to the start and show nothing). Other grasped moves (the hidden goal
    actions) are drawn in the planner's cube."""
    mpc = runner.cfg.mpc
    if runner.driver.prehensile and phase == "probe":
        cands = runner.lift(distance)
    elif runner.driver.prehensile:
        cands = runner.candidates(dataclasses.replace(mpc, cube_m=2.0 * distance))
    else:
        cands = runner.candidates(dataclasses.replace(mpc, push_m=distance))
    b = int(runner.rng.integers(len(cands.start)))
    runner.run_candidate(cands, b, cands.poses.shape[1] - 1, phase)


def route_index(model: Any, regime: str) -> int:
    """The index of ``regime``'s expert in ``model``, for ``--route``; a model without
    experts to pick, or without that one, is refused."""
    cfg = getattr(model, "cfg", None)
    if cfg is None or not cfg.gated:
        raise MoreError(
            "--route needs a model that routes each object to one expert (more, "
            "no-self-rollout); this planner does not"
        )
    if regime not in cfg.experts:
        raise MoreError(
            f"--route {regime}: the model has no such expert ({', '.join(cfg.experts)})"
        )
    return int(cfg.experts.index(regime))


def run_episode(
    driver: Driver,
    predictor: M.Predictor,
    goal: np.ndarray,
    cfg: EpisodeConfig,
    log: EpisodeLog,
    history: int,
    progress: Any = None,
) -> dict[str, Any]:
    """Probe, then plan and execute until success, the step budget, or a fault.

    The log is filled as it goes; the caller writes it (also after a fault).
    """
    t0 = time.perf_counter()
    runner = Runner(driver, cfg, log, history)
    try:
        runner.observe("probe")
        log.meta["cd_start"] = chamfer_np(runner.hist.latest.object_points, goal, "l2")
        if driver.prehensile:
            runner.grasp()
        reads = []
        for _ in range(cfg.probes):
            random_action(runner, cfg.grasp_probe_m if driver.prehensile else cfg.probe_m, "probe")
            reads.append(runner.gate(predictor))
        if not reads:
            reads.append(runner.gate(predictor))
        # The gate's reading of each probe's response, averaged: one probe that looks
        # unlike anything in training does not decide alone.
        got = [r for r in reads if r is not None]
        probs = np.mean(np.stack(got), axis=0) if got else None
        log.meta["gate_probe"] = None if probs is None else probs.tolist()
        route = None if probs is None else int(np.argmax(probs))
        if cfg.route is not None:
            route = route_index(getattr(predictor, "model", None), cfg.route)
        log.meta["route"] = route
        log.meta["route_from"] = (
            "--route" if cfg.route is not None else (None if route is None else "gate")
        )
        if hasattr(predictor, "route"):
            predictor.route = route
        # The distance to the goal of the latest observation, carried from step to step.
        cd = log.meta["cd_probed"] = chamfer_np(runner.hist.latest.object_points, goal, "l2")
        for _ in range(cfg.max_steps):
            if cd < cfg.threshold:
                break
            cands = runner.candidates(cfg.mpc)
            t1 = time.perf_counter()
            choice = M.plan(predictor, runner.obj_history(cands), goal, cands, cfg.mpc, runner.rng,
                            driver.tool_points_at, history, driver.limits.clamp)  # fmt: skip
            plan_s = time.perf_counter() - t1
            gate_now = runner.gate(predictor)
            frame = len(log.frames)
            pool = choice.candidates
            runner.run_candidate(pool, choice.candidate, choice.stop, "plan")
            after = chamfer_np(runner.hist.latest.object_points, goal, "l2")
            poses = np.full_like(pool.poses[choice.candidate], np.nan)
            poses[: choice.stop + 1] = pool.poses[choice.candidate, : choice.stop + 1]
            log.steps.append({
                "cd_before": cd, "cd_after": after, "cost": choice.cost, "stop": choice.stop,
                "frame": frame, "candidates": len(pool.start), "prediction": choice.prediction,
                "poses": poses, "gate": gate_now, "plan_s": plan_s,
            })  # fmt: skip
            if progress is not None:
                progress(len(log.steps), after)
            cd = after
        log.status = "success" if cd < cfg.threshold else "max_steps"
    except DriverFault as exc:
        log.status = "fault"
        log.message = str(exc)
        raise
    finally:
        log.meta["wall_s"] = time.perf_counter() - t0
    return log.summary()
