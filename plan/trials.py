"""``more run``: probe-then-MPC trials of one method on one task, resumable.

Layout of ``--out DIR`` (one folder per task and method, so several runs and
methods can share a DIR and ``more report`` reads them all):

    DIR/<task>/goals/goal_<seed>.npy           the goal cloud of each trial (made once)
    DIR/<task>/<method>/trial_<seed>.json      the trial's summary (written last: "done")
    DIR/<task>/<method>/trial_<seed>.h5        everything observed, predicted and chosen
    DIR/<task>/<method>/trial_<seed>.rrd       the same as a rerun recording
    DIR/<task>/<method>/config.json            the resolved run config

A rerun skips trials whose summary exists, so a crash loses at most the trial in
flight. A driver fault writes that trial's log and summary (status ``fault``),
stops the robot and ends the run with a non-zero exit. A simulated scene that blew up
(:class:`SceneFault`) ends only its own trial as a fault: the run goes on with the
next scene, and says at the end how many trials faulted (the report counts them).

:mod:`more.plan` knows only the :class:`Driver` protocol; the command wires in the
driver, the goals and the oracle through :class:`Factories`.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, NamedTuple

import numpy as np
import tyro
from tqdm import tqdm

from more.core.errors import MoreError
from more.core.executor import Failed, Tick, check_parallel, fetch, make_executor
from more.core.folders import check_folder, claim_folder
from more.core.io import atomic_path, file_sha256, move_aside, read_json, write_json_atomic
from more.plan import mpc as M
from more.plan.driver import Driver, DriverFault, PerceptionLost, SceneFault
from more.plan.episode import EpisodeConfig, EpisodeLog, check_goal, route_index, run_episode

BASELINES = ("heuristic", "single-expert", "oracle")
NO_GOAL = "no_goal"
"""Status of a trial whose goal could not be made (the scene went unstable): not counted."""
MAX_SEEDS_PER_TRIAL = 2
"""Seeds drawn per trial asked for, at most, when some of them have no goal."""


GOAL_SUFFIXES = (".npy", ".ply")
PERCEPTIONS = ("ground-truth", "rendered")


@dataclass
class RunConfig:
    """``more run``: probe-then-plan MPC trials on a (simulated) robot. The real robot's
    own options (--robot, --twin, --dry-run, --sync, --clear-error, ...) are listed by
    ``more run --driver real --help``."""

    task: str
    """push-box | push-toy | manipulate-toy"""
    out: Path
    """Run folder: DIR/<task>/<method>/trial_<seed>.{json,h5,rrd}; a rerun resumes."""
    ckpt: Path | None = None
    """A training run folder (its newest checkpoint). Needed unless --baseline is
    heuristic or oracle."""
    baseline: str | None = None
    """heuristic | single-expert (then --ckpt is a single-expert run) | oracle (the
    simulator itself as the model)."""
    driver: str = "sim"
    """sim (the simulated robot) | real (an xArm with RealSense cameras, or its twin:
    --robot xarm://IP | --twin; see docs/real.md)"""
    trials: int = 10
    """How many trials: trial k runs scene seed ``seed + k``. A seed whose goal cannot be
    made (the hidden actions blew the scene up) is recorded as ``no_goal`` and the next
    seed after the last runs in its place (at most twice as many seeds as trials)."""
    perception: str = "ground-truth"
    """ground-truth | rendered (render the rig, fuse through the calibrated --rig)"""
    rig: Path | None = None
    """The calibrated rig file (more calib rig --world robot), for rendered perception."""
    rig_capture: Path | None = None
    """The rendered capture that rig was calibrated from (its true camera poses render)."""
    goal: Path | None = None
    """A goal cloud for every trial, world frame, metres, instead of the hidden random
    actions: a .ply (``more fuse`` writes one) or a .npy float array (N, 3)."""
    object: str | None = None
    """Another object for the task: an asset id, or your own mesh file (.obj, .stl, .ply, ...;
    metres, see docs/simulation.md)."""
    tool: str | None = None
    """Another pushing tool for a push task: a tool id, or your own mesh file (see
    docs/simulation.md)."""
    object_points: int = 512
    """Object points the driver observes (must match the model's)."""
    tool_points: int = 100
    """Tool points the driver observes (must match the model's)."""
    episode: Annotated[EpisodeConfig, tyro.conf.arg(name="")] = field(default_factory=EpisodeConfig)
    """The episode and planner options (--probes, --max-steps, --threshold, --seed,
    --mpc.*), declared once in :class:`~more.plan.episode.EpisodeConfig`."""
    device: str = "cpu"
    """Where the model plans: auto, cpu, cuda or cuda:N (the planner runs on the model's
    device)."""
    precision: str = "fp32"
    """fp32, or bf16: the model's matrix products in bfloat16, geometry in float32;
    about 1.7-2x faster planning on a CPU with AVX512-BF16 (docs/model.md)."""
    threads: int = 0
    """torch CPU threads (0: torch's default)."""
    workers: int = 0
    """Trials run at once: 0 or 1 one after another here, N > 1 in N processes; with
    --ray, the most tasks in flight (0: every CPU of the cluster)."""
    ray: str | None = None
    """Run the trials as Ray tasks (one simulator each): local, auto or HOST:PORT; the
    checkpoint goes once into Ray's object store. See docs/scale.md."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        check_parallel(self.workers, self.ray)
        if self.baseline is not None and self.baseline not in BASELINES:
            raise MoreError(
                f"unknown baseline {self.baseline!r}; choose one of {', '.join(BASELINES)}"
            )
        if self.ckpt is None and self.baseline not in ("heuristic", "oracle"):
            raise MoreError("--ckpt RUN is needed (or --baseline heuristic|oracle)")
        if self.perception not in PERCEPTIONS:
            raise MoreError(
                f"unknown perception {self.perception!r}; choose one of {', '.join(PERCEPTIONS)}"
            )
        for name in ("trials", "object_points", "tool_points"):
            if getattr(self, name) < 1:
                raise MoreError(f"--{name.replace('_', '-')} must be at least 1")
        if self.threads < 0:
            raise MoreError("--threads must be >= 0")
        from more.model.device import check_device, check_precision

        check_device(self.device)
        check_precision(self.precision)
        if self.goal is not None and Path(self.goal).suffix.lower() not in GOAL_SUFFIXES:
            raise MoreError(f"--goal {self.goal}: a goal cloud is a .ply or a .npy file")

    @property
    def seed(self) -> int:
        """The first trial's scene seed."""
        return self.episode.seed

    @property
    def threshold(self) -> float:
        return self.episode.threshold

    def trial_episode(self, seed: int) -> EpisodeConfig:
        """The episode options of the trial on scene seed ``seed``."""
        return dataclasses.replace(self.episode, seed=seed)

    def settings(self) -> dict[str, Any]:
        """Every option, flat: the run's, the episode's and the planner's (see :data:`SETTINGS`)."""
        run = dataclasses.asdict(self)
        episode = run.pop("episode")
        mpc = {_mpc_key(k): v for k, v in episode.pop("mpc").items()}
        flat: dict[str, Any] = json.loads(json.dumps({**run, **episode, **mpc}, default=str))
        # The goal file by its content too: the same path rewritten is another goal.
        goal = None if self.goal is None else Path(self.goal)
        if goal is not None and goal.is_file():
            flat["goal_sha256"] = file_sha256(goal)
        return flat


def _mpc_key(name: str) -> str:
    # The planner's clearance is not the episode's transit clearance.
    return "mpc_clearance_m" if name == "clearance_m" else name


class Factories(NamedTuple):
    """What a driver backend provides to the trial loop."""

    driver: Callable[[int], Driver]
    """scene seed -> a ready driver"""
    goal: Callable[[int], np.ndarray]
    """scene seed -> the goal cloud"""
    oracle: Callable[[Driver], M.Predictor] | None


@dataclass
class Loaded:
    method: str
    predictor: Callable[[Driver], M.Predictor]
    history: int
    info: dict[str, Any] = field(default_factory=dict)
    model: Any = None
    """The world model behind ``predictor`` (None for the oracle)."""


@dataclass
class Shipped:
    """A :class:`Loaded` method as plain data for a task in another process: the model's
    config and weights (put once into Ray's object store), not the checkpoint's path."""

    method: str
    history: int
    info: dict[str, Any]
    model_config: Any
    weights: dict[str, Any] | None


def ship(loaded: Loaded) -> Shipped:
    model = loaded.model
    if model is None:
        return Shipped(loaded.method, loaded.history, loaded.info, None, None)
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    return Shipped(loaded.method, loaded.history, loaded.info, model.cfg, state)


def unship(s: Shipped, fac: Factories, device: str = "cpu") -> Loaded:
    """Rebuild the method inside a task, from the weights rather than from disk, on
    ``device`` (the run's ``--device``, resolved where the task runs)."""
    if s.model_config is None:
        if fac.oracle is None:
            raise MoreError(f"{s.method}: this driver has no oracle")
        oracle = fac.oracle
        return Loaded(s.method, lambda d: oracle(d), s.history, s.info)
    from more.model.device import resolve_device
    from more.model.world_model import build_model

    model = build_model(s.model_config)
    if s.weights:
        model.load_state_dict(s.weights)
    model.to(resolve_device(device))
    model.precision = s.info.get("precision", "fp32")
    model.eval()
    return Loaded(s.method, lambda d: M.ModelPredictor(model, s.history), s.history, s.info,
                  model)  # fmt: skip


def load_method(cfg: RunConfig, fac: Factories) -> Loaded:
    """The predictor the trials plan with, checked against the driver's point counts."""
    from more.model.checkpoint import load_model
    from more.model.config import ModelConfig
    from more.model.device import resolve_device
    from more.model.world_model import build_model

    # Asked of every run, a baseline's too: a --device that is not there gets its one line.
    device = resolve_device(cfg.device)
    if cfg.baseline == "oracle":
        if fac.oracle is None:
            raise MoreError(f"driver {cfg.driver} has no oracle")
        oracle = fac.oracle
        return Loaded("oracle", lambda d: oracle(d), 8)
    if cfg.baseline == "heuristic":
        mc = ModelConfig(method="heuristic", object_points=cfg.object_points,
                         tool_points=cfg.tool_points)  # fmt: skip
        if cfg.ckpt is not None:  # take the history length of the model it is compared to
            _, like, _ = load_model(cfg.ckpt)
            mc = dataclasses.replace(like, method="heuristic")
        model, step = build_model(mc), 0
    else:
        assert cfg.ckpt is not None
        model, mc, step = load_model(cfg.ckpt, str(device))
        if cfg.baseline == "single-expert" and mc.method != "single-expert":
            raise MoreError(f"--baseline single-expert: {cfg.ckpt} is a {mc.method!r} run")
    if (mc.object_points, mc.tool_points) != (cfg.object_points, cfg.tool_points):
        raise MoreError(
            f"{cfg.ckpt}: the model takes {mc.object_points} object / {mc.tool_points} tool "
            f"points, the driver gives {cfg.object_points} / {cfg.tool_points} "
            "(set --object-points/--tool-points, or use a matching checkpoint)"
        )
    model.precision = cfg.precision
    info = {"ckpt": str(cfg.ckpt) if cfg.ckpt else None, "step": step, "size": mc.name,
            "precision": cfg.precision}  # fmt: skip
    return Loaded(mc.method, lambda d: M.ModelPredictor(model, mc.history), mc.history, info,
                  model)  # fmt: skip


SETTINGS = (
    "perception", "rig", "rig_capture", "goal", "goal_sha256", "object", "tool",
    "object_points", "tool_points",
    *(f.name for f in dataclasses.fields(EpisodeConfig) if f.name not in ("mpc", "seed")),
    *(_mpc_key(f.name) for f in dataclasses.fields(M.MPCConfig)),
    "ckpt", "step", "precision",
    # The real driver's (absent from a sim run's settings): a twin's, a dry run's and a
    # robot's trials are not one experiment, nor are two tool mounts.
    "driver", "twin", "robot", "dry_run", "tool_mount_m", "segmenter",
)  # fmt: skip
"""What the trials of one folder share: a rerun with other values would mix them."""


def _setting_defaults() -> dict[str, Any]:
    """Each setting's default as its config.json holds it (the settings that have one)."""
    fields = [*dataclasses.fields(RunConfig), *dataclasses.fields(EpisodeConfig)]
    out = {f.name: f.default for f in fields if f.default is not dataclasses.MISSING}
    out |= {_mpc_key(f.name): f.default for f in dataclasses.fields(M.MPCConfig)
            if f.default is not dataclasses.MISSING}  # fmt: skip
    flat: dict[str, Any] = json.loads(json.dumps(out, default=str))
    return {k: v for k, v in flat.items() if k in SETTINGS}


def _check_same_settings(folder: Path, resolved: dict[str, Any]) -> None:
    """Refuse to add trials with other settings to a folder that already holds some.

    A folder with a config but no trial (a start that failed before its first trial)
    holds nothing to mix with, so its config is simply replaced.
    """
    path = folder / "config.json"
    if not path.is_file() or not any(folder.glob("trial_*.json")):
        return
    old = read_json(path, "a trials config")
    if not isinstance(old, dict):
        raise MoreError(f"{path}: a trials config is a JSON object")
    diff = settings_differ(old, resolved)
    if diff:
        k, was = diff[0], {**_setting_defaults(), **old}
        raise MoreError(
            f"{folder} holds trials run with {k}={was.get(k)!r} (now {resolved.get(k)!r}); "
            "choose another --out, or rerun with the same settings to resume"
        )


def settings_differ(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """The settings (in :data:`SETTINGS` order) in which two trials configs differ. A key
    that one config lacks is an option added since, at its default then; a key with no
    default (``goal_sha256``) counts only where both have it."""
    defaults = _setting_defaults()
    fa, fb = {**defaults, **a}, {**defaults, **b}
    return [k for k in SETTINGS if (k in a or k in b) and k in fa and k in fb and fa[k] != fb[k]]


def goal_folder(cfg: RunConfig, task_dir: Path) -> Path:
    """Where a run keeps the goal of each seed, shared by every method run into the same
    ``--out`` with the same goal-making settings (object, tool, point counts, perception,
    rig): ``goals/<perception>/`` for the defaults, as folders written before this key
    have it, else a subfolder named by a digest of them. A method run with another
    object used to plan to the first run's goals."""
    import hashlib

    rig = None
    if cfg.rig is not None and Path(cfg.rig).is_file():  # by content: a moved rig agrees
        rig = file_sha256(Path(cfg.rig))
    made = {"object": cfg.object, "tool": cfg.tool, "object_points": cfg.object_points,
            "tool_points": cfg.tool_points, "rig": rig,
            "rig_capture": None if cfg.rig_capture is None else str(cfg.rig_capture)}  # fmt: skip
    base = task_dir / "goals" / cfg.perception
    fields = {f.name: f.default for f in dataclasses.fields(RunConfig)}
    plain = {k: fields[k] for k in made}
    if made == plain:
        return base
    return base / hashlib.sha256(json.dumps(made, sort_keys=True).encode()).hexdigest()[:12]


def _goal(cfg: RunConfig, fac: Factories, seed: int, folder: Path) -> np.ndarray:
    if cfg.goal is not None:
        return read_goal(cfg.goal)
    path = folder / f"goal_{seed:04d}.npy"
    if path.is_file():
        return read_goal(path)
    goal = check_goal(fac.goal(seed), f"goal of seed {seed}")
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.save(fh, goal)
    return goal


def read_goal(path: Path) -> np.ndarray:
    """A goal cloud ``(N, 3)`` float32, metres, from a .npy array or a .ply point cloud."""
    path = Path(path)
    if not path.is_file():
        raise MoreError(f"{path}: no such goal file")
    if path.suffix.lower() == ".ply":
        # Open3D reads every PLY flavour more fuse (and other tools) write.
        import open3d as o3d

        points = np.asarray(o3d.io.read_point_cloud(path).points)
        if len(points) == 0:
            raise MoreError(f"{path}: no points in this .ply (not a point cloud, or truncated)")
        return check_goal(points, str(path))
    try:
        goal = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError):
        raise MoreError(
            f"{path}: not a .npy point cloud (truncated, pickled or another format); "
            "save an (N, 3) float array with numpy.save, or give the .ply of more fuse"
        ) from None
    if not np.issubdtype(goal.dtype, np.number):
        raise MoreError(f"{path}: a goal cloud holds numbers, got dtype {goal.dtype}")
    return check_goal(goal.astype(np.float64), str(path))


def check_run(cfg: RunConfig) -> None:
    """Everything ``run_trials`` can check before it writes: input folders and the goal."""
    from more.model.checkpoint import check_ckpt

    if cfg.ckpt is not None:
        check_ckpt(cfg.ckpt, "--ckpt")  # a run folder or a shipped name
    if cfg.goal is not None:
        read_goal(cfg.goal)
    check_folder(cfg.out, "trials", allow_unmarked=_unmarked_trials(cfg.out))


def _unmarked_trials(out: Path) -> bool:
    """True for a trials folder written before folders were marked: it resumes as one.

    A failed start of those versions left only ``<task>/<method>/config.json``.
    """
    return any(Path(out).glob("*/*/trial_*.json")) or any(Path(out).glob("*/*/config.json"))


def run_trials(
    cfg: RunConfig, fac: Factories, make_factories: Callable[[RunConfig], Factories] | None = None
) -> dict[str, Any]:
    """Run (or resume) the trials; returns the per-method summary.

    Every input is checked (the method, its checkpoint, the goal, the folder's kind)
    before anything is written. With ``--workers N`` or ``--ray`` each trial is a task
    that builds its own driver from ``make_factories(cfg)`` (a module-level function,
    so that it travels to other processes) and its method from the weights shared once.
    """
    import torch

    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    check_run(cfg)
    loaded = load_method(cfg, fac)
    if cfg.episode.route is not None:
        route_index(loaded.model, cfg.episode.route)
    task_dir = cfg.out / cfg.task
    folder = task_dir / loaded.method
    resolved = {**cfg.settings(), "method": loaded.method, **loaded.info}
    resolved = json.loads(json.dumps(resolved, default=str))
    _check_same_settings(folder, resolved)
    parallel = cfg.ray is not None or cfg.workers > 1
    if parallel and make_factories is None:
        raise MoreError(f"--driver {cfg.driver} runs its trials in one process: "
                        "leave out --ray and --workers")  # fmt: skip
    claim_folder(cfg.out, "trials", allow_unmarked=_unmarked_trials(cfg.out))
    folder.mkdir(parents=True, exist_ok=True)
    write_json_atomic(folder / "config.json", resolved)
    seeds: list[int] = []
    summaries: dict[int, dict[str, Any]] = {}
    bar = tqdm(total=cfg.trials, desc=f"{cfg.task} {loaded.method}", unit="trial",
               disable=not cfg.progress)  # fmt: skip
    with make_executor(cfg.workers, cfg.ray) as ex:  # in this process unless parallel
        method = ex.share(ship(loaded)) if parallel else loaded
        where = make_factories if parallel else fac
        try:
            # A seed whose hidden actions blow the scene up has no goal: the next seed
            # after the last takes its place, so N trials are N goals reached for.
            # Whether a seed has a goal does not depend on the method, so every
            # method runs the same seeds.
            cap = MAX_SEEDS_PER_TRIAL * cfg.trials
            while (short := cfg.trials - _with_goal(summaries, seeds)) > 0:
                if len(seeds) >= cap:
                    bar.write(f"note: only {cfg.trials - short} of the first {len(seeds)} "
                              f"seeds have a goal; {cfg.trials - short} trials")  # fmt: skip
                    break
                start = cfg.seed + len(seeds)
                new = range(start, start + min(short, cap - len(seeds)))
                seeds += new
                for s in new:
                    if _stem(folder, s).with_suffix(".json").is_file():
                        summaries[s] = read_json(_stem(folder, s).with_suffix(".json"),
                                                 "a trial summary")  # fmt: skip
                bar.update(_with_goal(summaries, new))
                jobs = [TrialJob(cfg, s, folder, method, where) for s in new if s not in summaries]
                for outcome in ex.map(run_trial, jobs):
                    job = jobs[outcome.index]
                    if isinstance(outcome, Failed):
                        raise MoreError(f"trial {job.seed}: {outcome.reason} ({outcome.tries} "
                                        "tries); rerun the same command to resume")  # fmt: skip
                    summary, fault = outcome.value
                    summaries[job.seed] = summary
                    if summary.get("status") == NO_GOAL:
                        bar.set_postfix_str(f"seed {job.seed}: no goal, the next seed instead")
                        continue
                    bar.update(1)
                    if summary.get("final_cd") is not None:
                        cd = summary["final_cd"] * 1e3
                        bar.set_postfix_str(f"trial {job.seed}: CD {cd:.1f} mm")
                    if fault is not None:
                        raise DriverFault(f"trial {job.seed}: {fault}; its log is "
                                          f"{_stem(folder, job.seed)}.h5")  # fmt: skip
        finally:
            bar.close()
    faulted = [s for s in seeds if summaries.get(s, {}).get("status") == "fault"]
    if faulted:
        first = summaries[faulted[0]]
        ran = _with_goal(summaries, seeds)
        print(f"note: {len(faulted)} of {ran} trials ended in a fault, counted as failures "
              f"(trial {faulted[0]}: {first.get('message')})")  # fmt: skip
    return summarise([summaries[s] for s in seeds if s in summaries], cfg.threshold)


def _with_goal(summaries: dict[int, dict[str, Any]], seeds: Iterable[int]) -> int:
    """How many of ``seeds`` ran as trials (had a goal)."""
    return sum(s in summaries and summaries[s].get("status") != NO_GOAL for s in seeds)


def _stem(folder: Path, seed: int) -> Path:
    return folder / f"trial_{seed:04d}"


@dataclass
class TrialJob:
    """One trial as a task: the run's config, its scene seed and where its files go."""

    cfg: RunConfig
    seed: int
    folder: Path
    method: Any
    """A :class:`Loaded` (in this process) or a handle to its :class:`Shipped` weights."""
    factories: Any
    """:class:`Factories` (in this process) or the function that makes them."""


def run_trial(job: TrialJob, tick: Tick) -> tuple[dict[str, Any], str | None]:
    """The task body: goal, driver, probe-then-MPC episode, log and summary files.

    Returns the summary and the message of a driver fault that must stop the run (None
    when there was none, or when it was a :class:`SceneFault`, which the summary holds).
    """
    cfg, seed = job.cfg, job.seed
    fac = job.factories if isinstance(job.factories, Factories) else job.factories(cfg)
    method = fetch(job.method)
    loaded = method if isinstance(method, Loaded) else unship(method, fac, cfg.device)
    task_dir, stem = cfg.out / cfg.task, _stem(job.folder, seed)
    done = stem.with_suffix(".json")
    if done.is_file():  # a retried task whose first try finished but did not report
        return read_json(done, "a trial summary"), None
    meta = {"task": cfg.task, "method": loaded.method, "seed": seed,
            "threshold": cfg.threshold, "perception": cfg.perception}  # fmt: skip
    try:
        goal = _goal(cfg, fac, seed, goal_folder(cfg, task_dir))
    except (SceneFault, PerceptionLost) as exc:
        # The hidden actions blew this scene up, or left the object where the rig does not
        # see it: it has no goal, and no trial (the same for every method, since making a
        # goal does not depend on it). Any other fault stops the run.
        summary = {**meta, "status": NO_GOAL, "message": str(exc)}
        write_json_atomic(done, summary)
        return summary, None
    # A log without its summary is an attempt that was cut short (Ctrl-C, a lost
    # machine): this rerun writes its own, and the old is kept beside it.
    for suffix in (".h5", ".rrd"):
        move_aside(stem.with_suffix(suffix))
    log = EpisodeLog(meta, goal)
    driver = fac.driver(seed)
    fault: str | None = None
    try:
        predictor = loaded.predictor(driver)
        run_episode(driver, predictor, goal, cfg.trial_episode(seed), log, loaded.history)
    except SceneFault:
        pass  # this scene blew up; the log says so (status fault) and the next one runs
    except DriverFault as exc:
        fault = str(exc)
    finally:
        driver.close()  # stops the robot, whatever happened
        if log.frames:
            log.write(stem)
    summary = log.summary()
    write_json_atomic(done, summary)
    return summary, fault


def success_finals(trials: list[dict[str, Any]]) -> np.ndarray:
    """The final distances that may count as successes: of the trials that ended
    without a fault (a success at a threshold is a final distance under it)."""
    return np.array([t["final_cd"] for t in trials
                     if t.get("final_cd") is not None and t.get("status") != "fault"])  # fmt: skip


def summarise(trials: list[dict[str, Any]], threshold: float) -> dict[str, Any]:
    """Success rate and final-distance statistics over the trials that reached an end.

    Trials without a goal are left out. A trial that faulted after observing counts
    with the distance it had reached; one that faulted before any distance (during
    the approach or grasp) has no final distance: it is counted under ``faults`` and
    as a failure, not in the distances.
    """
    trials = [t for t in trials if t.get("status") != NO_GOAL]
    final = np.array([t["final_cd"] for t in trials if t.get("final_cd") is not None])
    # A fault is a failure at any threshold (under a looser one than the trial ran at,
    # the distance it had reached when it faulted would read as a success).
    wins = int((success_finals(trials) < threshold).sum())
    return {
        "success_rate": wins / len(trials) if trials else 0.0,
        "final_cd_mean": float(final.mean()) if len(final) else float("nan"),
        "final_cd_median": float(np.median(final)) if len(final) else float("nan"),
        "trials": len(trials),
        "faults": sum(t.get("status") == "fault" for t in trials),
    }
