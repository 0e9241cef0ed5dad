"""The sim MPC tasks and their goals.

| task | regime | object | tool | goal |
|---|---|---|---|---|
| push-box | rigid_np | a flat box (held out of training) | round pusher | 2 hidden random pushes |
| push-toy | deform_np | a soft teddy (held out) | round pusher | 2 hidden random pushes |
| manipulate-toy | deform_p | a soft ellipsoid | two-finger gripper | grasp, 2 hidden moves |

A goal is made by :func:`make_goal`: a fresh scene of the trial's seed (the very
scene the trial starts from), a hidden random action sequence drawn from the same
families the planner samples (pokes at random contacts; moves in the 14 cm cube),
and the object's true points at the end. So every goal is reachable by construction.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from more.core.errors import MoreError

if TYPE_CHECKING:
    from more.sim.driver import SimDriverConfig


@dataclass(frozen=True)
class Task:
    name: str
    code: int
    """Seeds the scene: ``default_rng([seed, code])``."""
    regime: str
    object_id: str
    tool_id: str
    prehensile: bool
    hidden_actions: int = 2
    hidden_m: float = 0.03
    """How far each hidden push drives past contact (a hidden move reaches up to this far
    along each axis)."""
    youngs_modulus: tuple[float, float] | None = None
    """The task's own Young's modulus range (Pa), where it needs one; else the dataset's."""


TASKS: dict[str, Task] = {
    t.name: t
    for t in (
        Task("push-box", 1, "rigid_np", "rigid/prim_flat_box", "tool/cylinder_pusher", False),
        Task("push-toy", 2, "deform_np", "deform/teddy", "tool/cylinder_pusher", False),
        # pybullet's FEM squeezed between two stiff kinematic fingers often sinks through
        # the table or blows up (3 of 6 seeds failed for the cylinder at the dataset's
        # range of the time, 15-120 kPa; 0 of 6 for this ellipsoid at 15-40 kPa). The
        # dataset now draws 3-30 kPa: this range is its stiff end and a little past it.
        Task(
            "manipulate-toy",
            3,
            "deform_p",
            "deform/ellipsoid",
            "tool/two_finger_gripper",
            True,
            youngs_modulus=(1.5e4, 4e4),
        ),
    )
}


def get_task(name: str, object_id: str | None = None, tool: str | None = None) -> Task:
    """Task ``name``, with another object or tool: a library id, or a mesh file.

    A mesh file gets the checks the library's assets get (:func:`more.sim.assets.
    object_file_id`, :func:`~more.sim.assets.tool_file_id`); a bad one is refused with
    one line, before any trial starts.
    """
    from more.sim import assets as A

    if name not in TASKS:
        raise MoreError(f"unknown task {name!r}; choose one of {', '.join(TASKS)}")
    task = TASKS[name]
    family: Literal["rigid", "deform"] = "rigid" if task.regime == "rigid_np" else "deform"
    if object_id is not None:
        if _is_file(object_id):
            object_id = A.object_file_id(object_id, family)
        elif object_id not in A.object_ids(family):
            other = "deform" if family == "rigid" else "rigid"
            if object_id in A.object_ids(other):
                raise MoreError(f"task {name} needs a {family} object; {object_id!r} is {other}")
            raise A.unknown_object(object_id, family)
        task = dataclasses.replace(task, object_id=object_id)
    if tool is not None:
        if task.prehensile:
            raise MoreError(
                f"task {name} grasps with the two-finger gripper; another tool cannot grasp"
            )
        if _is_file(tool):
            tool = A.tool_file_id(tool)
        elif A.load_tool(tool).kind != "pushing":
            raise MoreError(f"task {name} pushes; {tool} is not a pushing tool")
        task = dataclasses.replace(task, tool_id=tool)
    return task


def _is_file(name: str) -> bool:
    """A path to a mesh (by its suffix, or because it exists), not an asset id."""
    from more.sim.assets import MESH_SUFFIXES

    return Path(name).suffix.lower() in MESH_SUFFIXES or Path(name).is_file()


def make_goal(cfg: SimDriverConfig) -> np.ndarray:
    """The goal cloud ``(N, 3)`` of the trial ``cfg`` sets up: see the module docstring.

    The hidden actions run on true points; with rendered perception the goal is then
    what the rig sees of the end state (fused like every observation), so goal and
    observations are the same kind of cloud (both miss the face the object rests on).
    """
    from more.plan.episode import EpisodeConfig, EpisodeLog, Runner, random_action
    from more.sim.driver import RigPerception, SimDriver

    task = cfg.task
    episode = EpisodeConfig(seed=10_000 + cfg.seed)  # hidden actions: not the trial's draws
    truth = dataclasses.replace(cfg, perception="ground-truth", rig=None, rig_capture=None)
    with SimDriver(truth) as driver:
        runner = Runner(driver, episode, EpisodeLog({}, np.zeros((1, 3))), 8)
        runner.observe("probe")
        if task.prehensile:
            runner.grasp()
        for _ in range(task.hidden_actions):
            random_action(runner, task.hidden_m, "plan")
        if cfg.perception == "ground-truth":
            return runner.hist.latest.object_points.copy()
        perception = RigPerception(cfg)
        try:
            return driver.seen_by(perception).copy()
        finally:
            perception.close()
