"""The deformable library's build: every procedural candidate meshed and checked in FEM.

``more sim library`` runs, for each candidate of :mod:`more.sim.shapes`:

1. the surface and its tetrahedral mesh (:func:`more.sim.assets.load_deform`, within
   :data:`~more.sim.assets.DEFORM_MAX_NODES`; a mesh tetgen cannot mesh is reported and
   skipped, its cache file never written);
2. three episodes in pybullet FEM at the softest material of the randomisation range
   (:data:`CHECK_YOUNGS_PA`): a drop onto the table, a push with the flat pusher and a
   two-finger grasp and lift. They run through the generator's own settle / plan /
   play steps, so a check fails for exactly the reasons an episode is discarded
   (:func:`more.sim.bodies.instability`, ``grasp_slip``).

A candidate that fails is left out of the library with its reason. The outcome is
the small JSON :data:`LIBRARY_JSON` shipped with the package (id, family,
parameters, FEM nodes, passed, reason): users and CI read it and never rerun the
checks; ``more sim library --check`` reruns them and compares.

The build is cached per candidate (``$MORE_CACHE_DIR/library/``, atomic), so a
rerun resumes; candidates run in worker processes with a progress bar, and one still
running after :data:`CHECK_TIMEOUT_S` is killed and left out as timed out (pybullet's
``loadSoftBody`` never returns on some meshes).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from more.core.errors import MoreError
from more.core.io import atomic_path
from more.sim import shapes as S

LIBRARY_JSON = Path(__file__).with_name("deform_library.json")
"""The shipped outcome of the build (package data)."""
LIBRARY_VERSION = 2
"""Bump when the checks change, so cached outcomes are recomputed."""
CHECK_YOUNGS_PA = 3.0e3
"""Young's modulus of the checks: the softest of the randomisation range (the least stable)."""
CHECK_PARAMS = {
    "youngs_modulus": CHECK_YOUNGS_PA,
    "poisson_ratio": 0.35,
    "damping": 0.02,
    "mass": 0.1,
    "friction": 0.8,
    "table_friction": 0.6,
}
"""The checks' material: the softest Young's modulus of :mod:`more.sim.interactions`'s
range, the other parameters mid-range."""
CHECKS = (("push", "tool/flat_pusher"), ("grasp", "tool/two_finger_gripper"))
"""(action, tool) of the checks, played one after the other after the drop (the settle)."""
CHECK_PLACEMENT = (0.45, 0.0, 0.3)
BLOW_UPS = ("non_finite", "velocity", "bbox_growth", "fell_through", "escaped", "collapsed")
"""Discard reasons that fail a candidate. ``grasp_slip`` (a flat sheet slides out of the
fingers) is no blow-up: it is recorded as ``graspable: false`` and the shape stays."""
CHECK_TIMEOUT_S = 180.0
"""A candidate's checks take about 6 s of one core: one still running after this long is
stuck in pybullet and is killed."""
CHECK_FRAMES = 8
"""Frames of each check (0.35 s at 20 Hz): a faster push and grasp than generation's,
which is the harsher test (and keeps the build cheap)."""


@dataclass
class Outcome:
    id: str
    family: str
    params: dict[str, object]
    fem_nodes: int
    passed: bool
    reason: str
    graspable: bool = True

    def as_json(self) -> dict[str, object]:
        return dict(self.__dict__)


def _identity(asset_id: str) -> tuple[str, dict[str, object]]:
    """A candidate's family and parameters (``base`` and none for the first shapes)."""
    if asset_id in S.candidate_ids():
        return S.family_of(asset_id), S.candidate_params(asset_id)
    return "base", {}


def check_candidate(asset_id: str) -> Outcome:
    """Mesh ``asset_id`` and run its three checks; never raises for a bad shape."""
    from more.sim import assets as A

    family, params = _identity(asset_id)
    try:
        d = A.load_deform(asset_id)
    except MoreError as exc:
        return Outcome(asset_id, family, params, 0, False, f"mesh: {exc}")
    reason = _run_checks(asset_id)
    if reason and not reason.endswith("grasp_slip"):
        return Outcome(asset_id, family, params, len(d.nodes), False, reason)
    return Outcome(asset_id, family, params, len(d.nodes), True, "", graspable=not reason)


def _run_checks(asset_id: str) -> str:
    """Drop, push, then grasp in one scene, through the generator's steps: the first
    ``stage: discard reason``, or ``""``."""
    from more.sim import assets as A
    from more.sim import bodies as B
    from more.sim import generate as G
    from more.sim.scene import make_scene

    n, (x, y, yaw) = 128, CHECK_PLACEMENT
    dt = B.SOFT_PHYSICS_DT
    scene = make_scene("pybullet", dt)
    try:
        scene.add_table(CHECK_PARAMS["table_friction"])
        body = B.add_object(scene, asset_id, dict(CHECK_PARAMS), x, y, yaw, np.arange(n), n)
        tools = []
        for k, (action, tool_id) in enumerate(CHECKS):  # parked apart, high above the table
            tool = A.load_tool(tool_id)
            parked = np.eye(4)
            parked[:3, 3] = [x, y, G.PARK_HEIGHT_M + 0.5 * k]
            parts = [
                scene.add_kinematic(p, T, B.TOOL_FRICTION)
                for p, T in zip(tool.parts, tool.part_poses(parked, 0.05), strict=True)
            ]
            tools.append((action, tool, parts, parked))
        first = B.material_points(scene, body)
        G._settle(scene, body, dt, scene.step)
        points0 = B.material_points(scene, body)
        reason = B.instability(points0, points0, first, float(np.ptp(first, axis=0).max()), 1.0)
        if reason:
            return f"drop: {reason}"
        rng = np.random.default_rng(0)
        for action, tool, parts, parked in tools:
            spec = G.EpisodeSpec("deform_np", "pybullet", 0, CHECK_FRAMES, n, 32, 20.0, "all")
            draw = G._Draw(
                asset_id, action, tool, dict(CHECK_PARAMS), CHECK_PLACEMENT, np.arange(n)
            )
            points0 = B.material_points(scene, body)
            plan = G._plan_tool(draw, scene, body, points0, CHECK_FRAMES, rng)
            played = G._play(
                spec, draw, scene, body, parts, plan, points0, round(1.0 / 20.0 / dt), scene.step
            )
            if isinstance(played, str):
                return f"{action}: {played}"
            for h, T in zip(parts, tool.part_poses(parked, 0.05), strict=True):  # out of the way
                scene.drive_kinematic(h, T[:3, 3].tolist(), [0.0, 0.0, 0.0, 1.0], teleport=True)
        return ""
    finally:
        scene.close()


def _cache_path(asset_id: str) -> Path:
    """A candidate's cached check, keyed by the check's version and the meshes' (a mesh
    rebuilt by a PROCESSING_VERSION bump is checked again, not read from the old one)."""
    from more.sim.assets import cache_dir
    from more.sim.meshes import PROCESSING_VERSION

    name = f"{asset_id.replace('/', '__')}-v{LIBRARY_VERSION}-p{PROCESSING_VERSION}.json"
    return cache_dir() / "library" / name


def _cached_check(asset_id: str) -> dict[str, object]:
    path = _cache_path(asset_id)
    if path.exists():
        try:
            return dict(json.loads(path.read_text()))
        except (OSError, ValueError):
            pass  # a damaged entry is simply recomputed
    out = check_candidate(asset_id).as_json()
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(out))
    return out


def _check_task(asset_id: str, tick: object) -> dict[str, object]:
    return _cached_check(asset_id)


def _timed_out(asset_id: str, why: str) -> dict[str, object]:
    """The outcome of a candidate whose checks were killed, cached like any other."""
    family, params = _identity(asset_id)
    out = Outcome(asset_id, family, params, 0, False, f"{why}: stuck in pybullet").as_json()
    with atomic_path(_cache_path(asset_id)) as tmp:
        tmp.write_text(json.dumps(out))
    return out


UNCHECKED = "unchecked: the build stopped before this one; `more sim library` resumes it"


def cached_outcomes() -> list[dict[str, object]]:
    """The outcomes the cache holds now (a build stopped early, or one still running);
    a candidate not checked yet is listed as left out, with :data:`UNCHECKED`."""
    out = []
    for i in sorted(S.candidate_ids()):
        try:
            out.append(dict(json.loads(_cache_path(i).read_text())))
        except (OSError, ValueError):
            out.append(
                Outcome(i, S.family_of(i), S.candidate_params(i), 0, False, UNCHECKED).as_json()
            )
    return out


def build(
    ids: list[str] | None = None, workers: int = 1, progress: bool = True, fresh: bool = False
) -> tuple[list[dict[str, object]], float]:
    """Check ``ids`` (default: every candidate), resuming from the cache; (outcomes, seconds).

    ``fresh`` ignores cached outcomes (what ``--check`` does).
    """
    from tqdm import tqdm

    # Round-robin over the families, so that a build stopped early covers each of them.
    ids = (
        sorted(S.candidate_ids(), key=lambda i: (int(i.rsplit("_", 1)[1]), i))
        if ids is None
        else ids
    )
    if fresh:
        for i in ids:
            _cache_path(i).unlink(missing_ok=True)
    t0 = time.perf_counter()
    results: dict[str, dict[str, object]] = {}
    bar = tqdm(total=len(ids), desc="deformable library", unit="shape", disable=not progress)
    from more.core.executor import Done, LocalProcesses

    # Worker processes even for one worker: only a process can be killed when stuck.
    try:
        with LocalProcesses(max(1, workers)) as ex:
            for o in ex.map(_check_task, ids, retries=0, timeout_s=CHECK_TIMEOUT_S):
                i = ids[o.index]
                results[i] = o.value if isinstance(o, Done) else _timed_out(i, o.reason)
                bar.update(1)
                bar.set_postfix(failed=sum(not r["passed"] for r in results.values()))
    finally:
        bar.close()
    return [results[i] for i in sorted(ids) if i in results], time.perf_counter() - t0


def write_library(outcomes: list[dict[str, object]], path: Path = LIBRARY_JSON) -> None:
    """Write the library JSON atomically (one candidate a line, so diffs stay readable)."""
    body = ",\n".join(json.dumps(o, sort_keys=True) for o in outcomes)
    header = {
        "library_seed": S.LIBRARY_SEED,
        "library_version": LIBRARY_VERSION,
        "check_params": CHECK_PARAMS,
    }
    with atomic_path(path) as tmp:
        tmp.write_text(
            f'{{"header": {json.dumps(header, sort_keys=True)},\n"candidates": [\n{body}\n]}}\n'
        )


def read_library(path: Path = LIBRARY_JSON) -> list[dict[str, object]]:
    """The shipped outcomes; one ``MoreError`` line naming the file and the rebuild command."""
    try:
        return list(json.loads(path.read_text())["candidates"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise MoreError(
            f"{path}: cannot read the deformable library ({type(exc).__name__}: {exc}); "
            "rebuild it with `more sim library`"
        ) from None


def compare(shipped: list[dict[str, object]], fresh: list[dict[str, object]]) -> list[str]:
    """Lines describing every candidate whose fresh outcome differs from the shipped one."""
    by_id = {str(o["id"]): o for o in shipped}
    out = []
    for o in fresh:
        old = by_id.get(str(o["id"]))
        if old is None:
            out.append(f"{o['id']}: not in the shipped library")
        elif (old["passed"], old["params"], old["fem_nodes"]) != (
            o["passed"],
            o["params"],
            o["fem_nodes"],
        ):
            out.append(
                f"{o['id']}: shipped passed={old['passed']} nodes={old['fem_nodes']} "
                f"({old['reason']}), now passed={o['passed']} nodes={o['fem_nodes']} "
                f"({o['reason']})"
            )
    return out


@dataclass
class LibraryConfig:
    """``more sim library``: build (or re-check) the deformable library."""

    workers: int = 2
    """Parallel worker processes."""
    check: bool = False
    """Rerun the checks, ignoring cached outcomes, and compare with the shipped library."""
    limit: int = 0
    """With --check: re-check only this many candidates (spread over the families); 0: all."""
    out: Path | None = None
    """Where the build writes the library JSON (default: the shipped
    sim/deform_library.json of the installed package)."""
    summary: bool = False
    """Print the library's split: objects per family and split, and the held-out tools."""
    cached_only: bool = False
    """Write the library from the outcomes cached so far, running nothing (a partial build)."""
    progress: bool = True

    def __post_init__(self) -> None:
        if self.workers < 1 or self.limit < 0:
            raise MoreError("--workers must be positive and --limit not negative")
        if self.summary and (self.check or self.cached_only):
            raise MoreError("--summary prints the library; give it alone (not with --check "
                            "or --cached-only)")  # fmt: skip
        if self.cached_only and self.out is None:
            raise MoreError(
                "--cached-only writes a partial library; give --out FILE (the shipped "
                f"{LIBRARY_JSON.name} is replaced only by a full build)"
            )
        self.out = LIBRARY_JSON if self.out is None else Path(self.out)
        if self.out.is_dir():
            raise MoreError(f"--out {self.out} is a folder; give the library JSON file to write")


def run_library(cfg: LibraryConfig) -> tuple[list[str], float, list[dict[str, object]]]:
    """Build or check; returns (lines to print, seconds, outcomes)."""
    if cfg.summary:
        return split_summary(), 0.0, []
    if cfg.check:
        shipped = read_library()
        ids = [str(o["id"]) for o in shipped if o["reason"] != UNCHECKED]
        if cfg.limit:
            ids = [ids[k] for k in np.linspace(0, len(ids) - 1, cfg.limit).round().astype(int)]
        fresh, seconds = build(ids, cfg.workers, cfg.progress, fresh=True)
        diff = compare(shipped, fresh)
        head = f"re-checked {len(fresh)} candidate(s) in {seconds:.0f} s: "
        return [head + (f"{len(diff)} differ" if diff else "all as shipped"), *diff], seconds, fresh
    if cfg.cached_only:
        outcomes, seconds = cached_outcomes(), 0.0
    else:
        outcomes, seconds = build(None, cfg.workers, cfg.progress)
    assert cfg.out is not None  # set by __post_init__
    write_library(outcomes, cfg.out)
    passed = sum(bool(o["passed"]) for o in outcomes)
    lines = [f"{cfg.out}: {passed} of {len(outcomes)} candidates passed in {seconds:.0f} s"]
    lines += [f"  left out {o['id']}: {o['reason']}" for o in outcomes
              if not o["passed"] and o["reason"] != UNCHECKED]  # fmt: skip
    unchecked = sum(o["reason"] == UNCHECKED for o in outcomes)
    if unchecked:
        lines.append(f"  {unchecked} not checked yet: `more sim library` resumes the build")
    return lines, seconds, outcomes


def split_summary() -> list[str]:
    """Markdown tables: objects per family and split (held-out families marked), tools."""
    from collections import Counter

    from more.sim import assets as A

    lines = ["| Family | train | val | test | held out |", "|---|---|---|---|---|"]
    for kind in ("rigid", "deform"):
        counts = Counter((A.object_family(i), A.split_of(i)) for i in A.object_ids(kind))
        for fam in sorted({f for f, _ in counts}):
            held = [s for s, fams in A.HELD_OUT_FAMILIES.items() if fam in fams]
            row = " | ".join(str(counts[(fam, s)]) for s in ("train", "val", "test"))
            lines.append(
                f"| `{fam}` | {row} | {held[0] + ' (whole family)' if held else 'instances'} |"
            )
    lines += ["", "| Tool split | tools |", "|---|---|"]
    for split in ("test", "val"):
        lines.append(f"| {split} | {', '.join(f'`{t}`' for t in A.tool_ids(split))} |")
    lines.append(f"| train | {len(A.tool_ids('train'))} tools |")
    return lines
