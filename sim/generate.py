"""Episodes -> shards: the simulation data stage behind ``more sim generate``.

Data flow of one episode (:func:`simulate_episode`):

    seed -> object, tool, action, physics   (domain randomisation)
         -> build scene, drop the object, let it settle
         -> plan the tool path from the settled state  (push | reach | grasp)
         -> for each frame: drive the tool over the physics substeps, step,
            read the object's pose / FEM nodes, carry the material points
         -> stability checks -> Episode, or a Discard with its reason

Data flow of a dataset (:func:`generate`): the episodes are cut into shards of
``shard_size``; a run makes only the shards whose files are missing (resume)
and, with ``--shard I/N``, only shards ``k`` with ``k % N == I`` (cluster slices).
Each shard is one task (:func:`make_shard`) on an executor (``core/executor.py``:
this process, ``--workers N`` local processes, or ``--ray`` tasks): the task
simulates the shard's episodes, reports each to the progress bar and writes the
shard file atomically into the dataset folder. The driver rebuilds the manifest
from the shard files after each shard (on Ray: once, at the end), so a crash at
any point loses at most the shards in flight, and the next run completes the rest
without duplicating any. A task whose process dies is retried, then listed under
the manifest's ``failed`` and the run ends with one line and a non-zero exit.

Determinism: episode ``j`` (attempt ``a``) draws everything from
``SeedSequence([seed, regime, j, a])``, and each episode runs in a fresh scene,
so the arrays do not depend on workers, slices or resumes.
"""

from __future__ import annotations

import os
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from more.core.episode import (
    FORMAT_VERSION,
    MANIFEST_NAME,
    REGIMES,
    Episode,
    list_shards,
    read_manifest,
    rebuild_manifest,
    shard_name,
    write_manifest,
    write_shard,
)
from more.core.errors import MoreError
from more.core.executor import Failed, Outcome, check_parallel, make_executor
from more.core.folders import check_folder, claim_folder
from more.core.io import remove_stale_temporaries
from more.sim import assets as A
from more.sim import bodies as B
from more.sim import interactions as I
from more.sim.scene import BACKENDS, Scene, make_scene, pose_to_pos_quat

GENERATOR_VERSION = 3
"""Bump when the generated data changes for the same config and seed."""
MAX_SETTLE_S = 1.2
SETTLED_SPEED_MPS = 0.02
PARK_HEIGHT_M = 1.0
"""Tools wait this high above the table while the object settles."""
MAX_ATTEMPTS = 3
"""Seeds tried per episode index before it is left out (each failure is recorded)."""
MIN_GRASP_FOLLOW = 0.5
"""A grasp is kept only when the object's centroid rises by at least this share of the lift."""

REGIME_CODE = {name: k for k, name in enumerate(REGIMES)}


@dataclass
class GenerateConfig:
    """``more sim generate``: simulate interaction episodes into HDF5 shards."""

    # Plain strings checked in __post_init__ (not Literal choices), so that a bad
    # value gets the toolkit's one-line error rather than tyro's boxed message.
    regime: str
    """Physical regime: rigid_np (rigid push/pull), deform_np (deformable push/pull) or
    deform_p (deformable grasp)."""
    episodes: int
    """Number of episodes in the whole dataset (all slices together)."""
    out: Path
    """Dataset folder; created if missing, resumed if it holds this same dataset."""
    seed: int = 0
    """Dataset seed; the same seed gives identical arrays on the same backend."""
    backend: str = "pybullet"
    """Physics backend. SAPIEN (PhysX CPU) simulates rigid bodies only."""
    workers: int = 0
    """Parallel workers (about one per core): 0 or 1 runs in this process, N > 1 starts N
    processes; with --ray, the most tasks in flight (0: every CPU of the cluster)."""
    ray: str | None = None
    """Run the shards as Ray tasks: local (a private instance here), auto (the cluster
    of ``ray start``) or HOST:PORT of a head node; see docs/scale.md."""
    shard: str = "0/1"
    """Slice I/N: make only shards k with k % N == I (a Slurm array index, say)."""
    shard_size: int = 16
    """Episodes per shard file."""
    frames: int = 24
    """Recorded frames per episode (>= 20: 8 history + 3 predicted + rollout)."""
    object_points: int = 512
    tool_points: int = 100
    control_hz: float = 20.0
    """Frames per second of the recording (the control rate)."""
    split: str = "all"
    """Draw objects from this split of the asset library (``all`` keeps the held-out ones too)."""
    tool_split: str = "train"
    """Draw tools from this split of the tool library: train (no held-out tool enters the
    data), val, test (data for ``more eval --split test-tools``) or all."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if self.regime not in REGIMES:
            raise MoreError(f"unknown regime {self.regime!r}; choose one of {', '.join(REGIMES)}")
        if self.backend not in BACKENDS:
            raise MoreError(
                f"unknown backend {self.backend!r}; choose one of {', '.join(BACKENDS)}"
            )
        if self.regime != "rigid_np" and self.backend == "sapien":
            raise MoreError(f"regime {self.regime} needs deformable bodies: use --backend pybullet")
        check_parallel(self.workers, self.ray)
        for name in ("episodes", "shard_size", "object_points", "tool_points"):
            if getattr(self, name) < 1:
                raise MoreError(
                    f"--{name.replace('_', '-')} must be positive, got {getattr(self, name)}"
                )
        if self.frames < 20:
            raise MoreError(
                f"--frames must be >= 20 (8 history + 3 predicted + rollout), got {self.frames}"
            )
        B.check_control_hz(self.control_hz)
        if self.seed < 0:
            raise MoreError(f"--seed must be >= 0, got {self.seed}")
        for name in ("split", "tool_split"):
            if getattr(self, name) not in ("all", "train", "val", "test"):
                raise MoreError(f"unknown {name.replace('_', ' ')} {getattr(self, name)!r}; "
                                "choose all, train, val or test")  # fmt: skip
        self.slice_index, self.slice_count = parse_slice(self.shard)

    @property
    def dataset_config(self) -> dict[str, object]:
        """What identifies the dataset: two runs into one folder must agree on all of it."""
        keep = (
            "regime",
            "episodes",
            "seed",
            "backend",
            "shard_size",
            "frames",
            "object_points",
            "tool_points",
            "control_hz",
            "split",
            "tool_split",
        )
        d = {k: v for k, v in asdict(self).items() if k in keep}
        d["generator_version"] = GENERATOR_VERSION
        d["asset_library"] = A.library_digest()
        d["format_version"] = FORMAT_VERSION
        return d

    @property
    def num_shards(self) -> int:
        return -(-self.episodes // self.shard_size)

    def shard_episodes(self, k: int) -> range:
        return range(k * self.shard_size, min((k + 1) * self.shard_size, self.episodes))


def parse_slice(text: str) -> tuple[int, int]:
    try:
        i_text, n_text = text.split("/")
        i, n = int(i_text), int(n_text)
    except ValueError:
        raise MoreError(f"--shard must look like I/N (e.g. 3/16), got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise MoreError(f"--shard {text}: need 0 <= I < N")
    return i, n


# --------------------------------------------------------------------------- one episode


@dataclass
class Discard:
    """An episode left out, and why (recorded in the shard and the manifest)."""

    episode: int
    attempt: int
    reason: str
    object_id: str = ""


@dataclass
class StepTimer:
    """Wall time spent inside ``Scene.step`` (the bare physics), and building the world.

    ``setup_s``: the fresh world and its bodies (the simulator's reset, the shapes),
    paid once per episode so that an episode's bits never depend on the episodes run
    before it in the same process.
    """

    physics_s: float = 0.0
    setup_s: float = 0.0
    steps: int = 0
    episodes: int = 0


@dataclass
class EpisodeSpec:
    regime: str
    backend: str
    seed: int
    frames: int
    object_points: int
    tool_points: int
    control_hz: float
    split: str
    tool_split: str = "train"

    @classmethod
    def from_config(cls, cfg: GenerateConfig) -> EpisodeSpec:
        return cls(
            cfg.regime,
            cfg.backend,
            cfg.seed,
            cfg.frames,
            cfg.object_points,
            cfg.tool_points,
            cfg.control_hz,
            cfg.split,
            cfg.tool_split,
        )


def episode_rng(
    seed: int, regime: str, index: int, attempt: int
) -> tuple[np.random.Generator, int]:
    ss = np.random.SeedSequence([seed, REGIME_CODE[regime], index, attempt])
    return np.random.default_rng(ss), int(ss.generate_state(1, dtype=np.uint32)[0])


@dataclass
class _Draw:
    """Everything an episode draws from its seed, in the order it draws it."""

    object_id: str
    action: str
    tool: A.ToolAsset
    params: dict[str, float]
    placement: tuple[float, float, float]
    perm: np.ndarray


def _draw(spec: EpisodeSpec, rng: np.random.Generator) -> _Draw:
    family = "rigid" if spec.regime == "rigid_np" else "deform"
    objects = A.object_ids(family, spec.split)
    if spec.regime == "deform_p":  # shapes whose library grasp slipped would be discarded
        objects = [i for i in objects if A.graspable(i)] or objects
    object_id = str(rng.choice(objects))
    action = str(rng.choice(I.ACTIONS_BY_REGIME[spec.regime]))
    tool = A.load_tool(str(rng.choice(I.tools_for(spec.regime, action, spec.tool_split))))
    params = I.sample_physics(spec.regime, rng)
    params["tool_friction"] = B.TOOL_FRICTION
    x, y, yaw = I.sample_placement(rng)
    perm = rng.permutation(spec.object_points)  # per-episode order of the shared point set
    return _Draw(object_id, action, tool, params, (x, y, yaw), perm)


def _settle(scene: Scene, body: B.Body, dt_phys: float, step: Callable[[], None]) -> int:
    """Let the object come to rest before anything touches it; returns the steps taken."""
    settle_steps = 0
    while True:
        for _ in range(round(B.SETTLE_S / dt_phys)):
            step()
        settle_steps += round(B.SETTLE_S / dt_phys)
        if not np.isfinite(B.material_points(scene, body)).all():
            return settle_steps
        moving = (
            body.rigid and np.linalg.norm(scene.rigid_velocity(body.handle)) > SETTLED_SPEED_MPS
        )
        if not moving or settle_steps * dt_phys >= MAX_SETTLE_S:
            return settle_steps


def _plan_tool(
    d: _Draw, scene: Scene, body: B.Body, points0: np.ndarray, frames: int,
    rng: np.random.Generator,
) -> I.Plan:  # fmt: skip
    """The tool's path from the settled state: a grasp, or a push (a reach is a push)."""
    if d.action == "grasp":
        return I.plan_grasp(d.tool, points0, frames, rng)
    mesh = B.surface_mesh(scene, body)
    return I.plan_push(d.tool, points0, mesh, frames, rng, reach=(d.action == "reach"))


def _play(
    spec: EpisodeSpec, d: _Draw, scene: Scene, body: B.Body, parts: list[int], plan: I.Plan,
    points0: np.ndarray, substeps: int, step: Callable[[], None],
) -> tuple[np.ndarray, np.ndarray] | str:  # fmt: skip
    """Drive the tool along ``plan`` and record both clouds, or return a discard reason."""
    tool, dt_ctrl = d.tool, 1.0 / spec.control_hz
    tool_local, owner = A.tool_samples(tool.id, spec.tool_points)
    obj = np.empty((spec.frames, spec.object_points, 3))
    tl = np.empty((spec.frames, spec.tool_points, 3))
    # Tool paths keep their orientation, so each part's quaternion is fixed and
    # only positions change: precomputing them keeps the per-step Python cost
    # below the physics cost.
    part_T0 = tool.part_poses(plan.tool_poses[0], float(plan.widths[0]))
    quats = [pose_to_pos_quat(T)[1] for T in part_T0]
    sub_pos = _substep_positions(tool, plan, substeps)  # (frames-1, substeps, parts, 3)
    for h, T, q in zip(parts, part_T0, quats, strict=True):
        scene.drive_kinematic(h, T[:3, 3].tolist(), q, teleport=True)
    obj[0], tl[0] = points0, B.tool_points_world(part_T0, tool_local, owner)
    extent0 = float(np.ptp(points0, axis=0).max())
    pos_list = sub_pos.tolist()
    for k in range(1, spec.frames):
        for s in range(substeps):
            for i, h in enumerate(parts):
                scene.drive_kinematic(h, pos_list[k - 1][s][i], quats[i])
            step()
        obj[k] = B.material_points(scene, body)
        if d.action == "grasp" and k == plan.info["close_frames"]:
            part_T = tool.part_poses(plan.tool_poses[k], float(plan.widths[k]))
            B.anchor_pinched_nodes(scene, body, tool, parts, part_T)
        reason = B.instability(obj[k], obj[k - 1], points0, extent0, dt_ctrl, body.rigid)
        if reason:
            return reason
    # The tool's clouds follow its plan, not the physics: all frames at once, the same
    # bits as frame by frame (tests/sim/test_scene_fast_paths.py).
    frames_T = [tool.part_poses(plan.tool_poses[k], float(plan.widths[k]))
                for k in range(1, spec.frames)]  # fmt: skip
    tl[1:] = B.tool_points_world(frames_T, tool_local, owner)
    if d.action == "grasp":
        rise = obj[-1, :, 2].mean() - obj[0, :, 2].mean()
        lift = plan.tool_poses[-1, 2, 3] - plan.tool_poses[0, 2, 3]
        if rise < MIN_GRASP_FOLLOW * lift:
            return "grasp_slip"
    return obj, tl


def simulate_episode(
    spec: EpisodeSpec, index: int, attempt: int = 0, timer: StepTimer | None = None
) -> Episode | Discard:
    """Simulate episode ``index`` of a dataset (see the module docstring)."""
    rng, episode_seed = episode_rng(spec.seed, spec.regime, index, attempt)
    d = _draw(spec, rng)
    x, y, yaw = d.placement
    rigid = spec.regime == "rigid_np"
    dt_phys = B.RIGID_PHYSICS_DT if rigid else B.SOFT_PHYSICS_DT
    substeps = max(1, round(1.0 / spec.control_hz / dt_phys))
    timer = timer if timer is not None else StepTimer()

    try:  # the object's mesh first (loaded once, cached): one that does not load is left out
        A.canonical_samples(d.object_id, spec.object_points)
    except MoreError:
        # pybullet_data's random_urdfs/168 is all NaN vertices: drawing it stopped the run
        # at the same shard on every rerun. A discard keeps every other episode's draws.
        return Discard(index, attempt, "unusable_asset", d.object_id)
    t_setup = time.perf_counter()
    scene = make_scene(spec.backend, dt_phys)

    def step() -> None:
        t0 = time.perf_counter()
        scene.step()
        timer.physics_s += time.perf_counter() - t0
        timer.steps += 1

    try:
        scene.add_table(d.params["table_friction"])
        body = B.add_object(scene, d.object_id, d.params, x, y, yaw, d.perm, spec.object_points)
        parked = np.eye(4)
        parked[:3, 3] = [x, y, PARK_HEIGHT_M]
        parts = [
            scene.add_kinematic(p, T, B.TOOL_FRICTION)
            for p, T in zip(d.tool.parts, d.tool.part_poses(parked, 0.05), strict=True)
        ]
        timer.setup_s += time.perf_counter() - t_setup
        settle_steps = _settle(scene, body, dt_phys, step)
        points0 = B.material_points(scene, body)
        if not np.isfinite(points0).all():
            return Discard(index, attempt, "non_finite", d.object_id)
        plan = _plan_tool(d, scene, body, points0, spec.frames, rng)
        played = _play(spec, d, scene, body, parts, plan, points0, substeps, step)
        if isinstance(played, str):
            return Discard(index, attempt, played, d.object_id)
        version = scene.version
    finally:
        scene.close()
    timer.episodes += 1
    obj, tl = played
    info: dict[str, object] = {
        "episode_index": index,
        "attempt": attempt,
        "dataset_seed": spec.seed,
        "object_split": A.split_of(d.object_id),
        "tool_split": A.tool_split_of(d.tool.id),
        "placement": [x, y, yaw],
        "control_hz": spec.control_hz,
        "physics_dt": dt_phys,
        "settle_steps": settle_steps,
        "gripper_width": plan.widths.tolist(),
        **body.info,
        **plan.info,
    }
    return Episode(
        object_points=obj.astype(np.float32),
        tool_points=tl.astype(np.float32),
        regime=spec.regime,
        action_kind=d.action,
        object_id=d.object_id,
        tool_id=d.tool.id,
        params=d.params,
        seed=episode_seed,
        simulator=spec.backend,
        simulator_version=version,
        dt=1.0 / spec.control_hz,
        tool_poses=plan.tool_poses.astype(np.float32),
        info=info,
    )


def _substep_positions(tool: A.ToolAsset, plan: I.Plan, substeps: int) -> np.ndarray:
    """Part positions at every physics substep, (frames-1, substeps, parts, 3).

    Tool position and gripper width are interpolated linearly between frames; the
    last substep of frame k lands exactly on the plan's frame k.
    """
    a = np.arange(1, substeps + 1) / substeps  # (S,)
    pos = plan.tool_poses[:, :3, 3]
    tool_pos = pos[:-1, None] + a[None, :, None] * (pos[1:] - pos[:-1])[:, None]  # (F-1,S,3)
    width = plan.widths[:-1, None] + a[None] * (plan.widths[1:] - plan.widths[:-1])[:, None]
    R = plan.tool_poses[0, :3, :3]
    out = []
    for part in tool.parts:
        offset = np.asarray(part.T_tool_part)[:3, 3]
        local = offset[None, None] + part.finger * (width[..., None] / 2.0) * np.array([0, 1, 0])
        out.append(tool_pos + local @ R.T)
    return np.stack(out, axis=2)


def simulate_with_retries(
    spec: EpisodeSpec, index: int, timer: StepTimer | None = None
) -> tuple[Episode | None, list[Discard]]:
    """Try up to :data:`MAX_ATTEMPTS` seeds for episode ``index``."""
    discards: list[Discard] = []
    for attempt in range(MAX_ATTEMPTS):
        result = simulate_episode(spec, index, attempt, timer)
        if isinstance(result, Episode):
            return result, discards
        discards.append(result)
    return None, discards


# --------------------------------------------------------------------------- the dataset


@dataclass
class GenerateResult:
    out: Path
    shards_written: list[str]
    shards_skipped: int
    episodes_written: int
    discarded: dict[str, int]
    seconds: float
    failed: list[dict[str, object]] = field(default_factory=list)
    """Shards whose task died on every try: ``{"file", "shard", "reason", "tries"}``."""


def _check_folder(cfg: GenerateConfig) -> dict[str, object]:
    """Refuse a folder that holds something other than this dataset; return the config
    to record (a folder begun before datasets recorded their library keeps none)."""
    want = cfg.dataset_config
    if not cfg.out.exists():
        return want
    if not cfg.out.is_dir():
        raise MoreError(f"{cfg.out}: exists and is not a folder")
    manifest = cfg.out / MANIFEST_NAME
    if manifest.exists():
        old = read_manifest(cfg.out).get("config", {})
        if "asset_library" not in old:  # begun before datasets recorded their library
            want.pop("asset_library")
        elif old["asset_library"] != want["asset_library"]:
            raise MoreError(
                f"{cfg.out} was begun on another asset library (asset_library "
                f"{old['asset_library']}, installed {want['asset_library']}: "
                "sim/deform_library.json was rebuilt); its seeds would draw other shapes, so "
                "finish it with the library it began on, or choose another --out"
            )
        diff = [f"{k}={old.get(k)!r} (asked {v!r})" for k, v in want.items() if old.get(k) != v]
        if diff:
            raise MoreError(
                f"{cfg.out} holds a different dataset ({', '.join(diff)}); "
                "choose another --out, or repeat its settings to resume"
            )
    elif any(p for p in cfg.out.iterdir() if not p.name.startswith(".")):
        raise MoreError(
            f"{cfg.out} is not empty and holds no manifest.json; "
            "refusing to write a dataset into it"
        )
    return want


@dataclass(frozen=True)
class ShardJob:
    """One task: simulate shard ``shard``'s episodes and write its file into ``out``."""

    spec: EpisodeSpec
    shard: int
    episodes: range
    out: Path
    config: dict[str, object]


@dataclass
class ShardDone:
    shard: int
    episodes: int
    discarded: list[dict[str, object]]


def check_writable(folder: Path) -> None:
    """Refuse, in one line, a dataset folder this process cannot create files in."""
    probe = folder / f".write-probe-{socket.gethostname()}-{os.getpid()}"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise MoreError(
            f"{folder}: {socket.gethostname()} cannot write the dataset folder "
            f"({exc.strerror or exc}); --out must be a path every node reads and writes"
        ) from None


def make_shard(job: ShardJob, tick: Callable[[int], None]) -> ShardDone:
    """The task body: every episode of the shard (with retries), then one atomic write."""
    check_writable(job.out)
    want, have = job.config.get("asset_library"), A.library_digest()
    if want is not None and have != want:  # checked on the node that draws
        raise MoreError(
            f"{socket.gethostname()} has asset library {have}, the dataset "
            f"{want}: its seeds would draw other shapes; install the same "
            "sim/deform_library.json and pybullet_data on every node"
        )
    eps: list[Episode] = []
    records: list[dict[str, object]] = []
    for j in job.episodes:
        ep, discards = simulate_with_retries(job.spec, j)
        if ep is not None:
            eps.append(ep)
        records += [asdict(d) for d in discards]
        tick(1)
    info = {"shard": job.shard, "discarded": records, "config": job.config}
    write_shard(job.out / shard_name(job.shard), eps, shard_info=info)
    return ShardDone(job.shard, len(eps), records)


def generate(cfg: GenerateConfig) -> GenerateResult:
    """Make the missing shards of ``cfg``'s slice; see the module docstring."""
    t_start = time.perf_counter()
    check_folder(cfg.out, "dataset", allow_unmarked=True)
    config = _check_folder(cfg)
    with make_executor(cfg.workers, cfg.ray) as ex:
        claim_folder(cfg.out, "dataset", allow_unmarked=True)
        check_writable(cfg.out)
        remove_stale_temporaries(cfg.out)
        if not (cfg.out / MANIFEST_NAME).exists():
            write_manifest(cfg.out, config, [])  # claims the folder for this dataset at once
        existing = {p.name for p in list_shards(cfg.out)}
        mine = [k for k in range(cfg.num_shards) if k % cfg.slice_count == cfg.slice_index]
        todo = [k for k in mine if shard_name(k) not in existing]
        spec = EpisodeSpec.from_config(cfg)
        jobs = [ShardJob(spec, k, cfg.shard_episodes(k), cfg.out.resolve(), config) for k in todo]
        result = GenerateResult(cfg.out, [], len(mine) - len(todo), 0, {}, 0.0)
        if cfg.progress and 0 < len(mine) < ex.workers:
            episodes = sum(len(cfg.shard_episodes(k)) for k in mine)
            print(f"{cfg.out}: {episodes} episodes make {len(mine)} shard(s) at --shard-size "
                  f"{cfg.shard_size}, for {ex.workers} workers: {ex.workers - len(mine)} "
                  "will have nothing to do (a smaller --shard-size makes more shards, for a "
                  "new dataset)", file=sys.stderr)  # fmt: skip
        total = sum(len(j.episodes) for j in jobs)
        bar = tqdm(total=total, desc=f"generate {cfg.regime}", unit="ep",
                   disable=not cfg.progress)  # fmt: skip
        try:
            for outcome in ex.map(make_shard, jobs, progress=bar.update):
                _record(result, jobs[outcome.index], outcome)
                if not ex.distributed:  # on a cluster: once, at the end (a rescan per shard)
                    rebuild_manifest(cfg.out, config)
                bar.set_postfix(shards=len(result.shards_written),
                                discarded=sum(result.discarded.values()))  # fmt: skip
        finally:
            bar.close()
            remove_stale_temporaries(cfg.out)  # left by tasks whose process died
            rebuild_manifest(cfg.out, config, result.failed)
    result.seconds = time.perf_counter() - t_start
    if result.failed:
        first = result.failed[0]
        raise MoreError(
            f"{cfg.out}: {len(result.failed)} shard(s) failed after {first['tries']} tries "
            f"({first['file']}: {first['reason']}); the rest are written, the manifest lists "
            "the failures; rerun the same command to try them again"
        )
    return result


def _record(result: GenerateResult, job: ShardJob, outcome: Outcome) -> None:
    if isinstance(outcome, Failed):
        result.failed.append({"file": shard_name(job.shard), "shard": job.shard,
                              "reason": outcome.reason, "tries": outcome.tries})  # fmt: skip
        return
    done: ShardDone = outcome.value
    result.shards_written.append(shard_name(done.shard))
    result.episodes_written += done.episodes
    for d in done.discarded:
        reason = str(d["reason"])
        result.discarded[reason] = result.discarded.get(reason, 0) + 1
