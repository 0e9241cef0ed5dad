"""A fake robot with analytic physics for the planner's tests.

The object is a rigid cloud that moves with the tool's translation on every step that
starts with the tool below the object's top and its footprint within ``REACH_M`` of
the cloud in the plane (a push: a push candidate starts a standoff from the cloud), and
stays put otherwise (a transit above it, or coming down clear of it and moving in).
The heuristic model predicts exactly this for a push, which gives the planner a
known-perfect model.
"""

from __future__ import annotations

import numpy as np

from more.plan.driver import (
    Executed,
    Limits,
    Observation,
    PerceptionLost,
    SceneFault,
    Trajectory,
    clip_waypoints,
)
from more.plan.mpc import MPCConfig

REACH_M = MPCConfig().standoff_m + 0.002
"""A push's standoff and 2 mm: a transit's last step, which ends at a push's start,
starts at least 5 mm farther out (``descent_point`` backs off in 5 mm steps)."""


def box_cloud(n: int = 256, size: float = 0.06, seed: int = 0) -> np.ndarray:
    """Points on the surface of a cube of edge ``size`` resting on z = 0 at (0.45, 0)."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-0.5, 0.5, (n, 3))
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = np.sign(p[np.arange(n), axis]) * 0.5
    return (p * size + np.array([0.45, 0.0, size / 2])).astype(np.float32)


class FakeDriver:
    control_dt = 0.05
    object_points = 256
    tool_points = 20
    prehensile = False

    def __init__(self, lose_after: int | None = None, blow_up_after: int | None = None) -> None:
        self.limits = Limits(workspace_min=(0.2, -0.3, 0.01))
        self.cloud = box_cloud(self.object_points).astype(np.float64)
        self.pose = np.eye(4)
        self.pose[:3, 3] = [0.3, 0.0, 0.15]
        self.width = 0.0
        self.observed = 0
        self.lose_after = lose_after
        self.blow_up_after = blow_up_after
        self.closed = False
        ring = np.linspace(0, 2 * np.pi, self.tool_points, endpoint=False)
        self.local = np.stack([0.01 * np.cos(ring), 0.01 * np.sin(ring), np.zeros_like(ring)], 1)

    def observe(self) -> Observation:
        self.observed += 1
        if self.lose_after is not None and self.observed > self.lose_after:
            raise PerceptionLost("perception lost: the object left every camera's view")
        if self.blow_up_after is not None and self.observed > self.blow_up_after:
            raise SceneFault("simulation unstable (fell_through) at step 3")
        tool = self.tool_points_at(self.pose).astype(np.float32)
        stamp = self.observed * self.control_dt
        return Observation(self.cloud.astype(np.float32), tool, self.pose.copy(), self.width, stamp)

    def tool_points_at(self, pose: np.ndarray, width: float | None = None) -> np.ndarray:
        return self.local @ pose[:3, :3].T + pose[:3, 3]

    def grasp(self) -> None:
        raise AssertionError("not prehensile")

    def release(self) -> None:
        pass

    def execute(self, trajectory: Trajectory) -> Executed:
        ex = clip_waypoints(self.pose, trajectory, self.limits, self.control_dt, self.width)
        for T in ex.poses:
            step = T[:3, 3] - self.pose[:3, 3]
            low = self.pose[2, 3] < self.cloud[:, 2].max()
            foot = self.tool_points_at(self.pose)[:, :2]
            gap = np.sqrt(((foot[:, None] - self.cloud[None, :, :2]) ** 2).sum(-1)).min()
            if low and gap < REACH_M:
                self.cloud = self.cloud + np.array([step[0], step[1], 0.0])
            self.pose = T.copy()
        return ex

    def close(self) -> None:
        self.closed = True
