"""SimDriver and the oracle against the simulator itself, and the rendered perception path."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from more.core.capture import CaptureWriter
from more.core.errors import MoreError
from more.core.geometry import chamfer_np
from more.plan import mpc as M
from more.plan.driver import Executed, Observation, SceneFault, Trajectory
from more.plan.episode import (
    DESCENT_CLEARANCE_M,
    EpisodeConfig,
    EpisodeLog,
    Runner,
    run_episode,
    transit_path,
)
from more.sim import assets as A
from more.sim import bodies as B
from more.sim import render as R
from more.sim.driver import SimDriver, SimDriverConfig, SimOracle
from more.sim.tasks import get_task, make_goal

BOX = get_task("push-box")


def test_a_scene_is_a_function_of_its_seed() -> None:
    with SimDriver(SimDriverConfig(BOX, 3)) as a, SimDriver(SimDriverConfig(BOX, 3)) as b:
        oa, ob = a.observe(), b.observe()
        np.testing.assert_array_equal(oa.object_points, ob.object_points)
        # The tool cloud where the simulated tool's bodies are (at rest: no lag behind
        # the command), from pybullet's poses and the tool's own samples.
        local, owner = A.tool_samples(a.tool.id, len(oa.tool_points))
        T = np.stack([a.scene.rigid_pose(h) for h in a.parts])[owner]
        bodies = np.einsum("nij,nj->ni", T[:, :3, :3], local) + T[:, :3, 3]
        np.testing.assert_allclose(oa.tool_points, bodies, atol=1e-6)
    with SimDriver(SimDriverConfig(BOX, 4)) as c:
        assert not np.allclose(c.observe().object_points, oa.object_points)


def test_a_too_fast_command_is_clipped_and_reported() -> None:
    with SimDriver(SimDriverConfig(BOX, 0)) as d:
        start = d.pose.copy()
        target = start.copy()
        target[1, 3] += 0.05  # 5 cm in one 50 ms period: 1 m/s against 0.25 m/s
        ex = d.execute(Trajectory(target[None]))
        assert len(ex.clipped) == 1 and "step 50.0 mm" in ex.clipped[0]
        moved = d.observe().tool_pose[:3, 3] - start[:3, 3]
        np.testing.assert_allclose(moved, [0.0, d.limits.max_speed * d.control_dt, 0.0], atol=1e-9)


def test_an_object_under_the_table_is_a_scene_fault() -> None:
    """The scene's own stability check, on a box moved through the table: a SceneFault
    (the run goes on with the next trial), not a fault that stops the run."""
    with SimDriver(SimDriverConfig(BOX, 0)) as d:
        d.scene._c.resetBasePositionAndOrientation(d.body.handle, [0.45, 0.0, -0.3], [0, 0, 0, 1])
        with pytest.raises(SceneFault, match=r"simulation unstable \(\w+\)"):
            d.execute(Trajectory(d.pose[None]))


def test_the_oracle_predicts_what_executing_the_candidate_then_does() -> None:
    with SimDriver(SimDriverConfig(BOX, 1)) as d:
        obs = d.observe()
        cfg = M.MPCConfig(contacts=3, directions=1)
        c = M.push_candidates(obs.object_points, obs.tool_pose, d.tool_points_at, cfg, 8,
                              np.random.default_rng(0), d.limits.clamp)  # fmt: skip
        b = 1
        top = float(obs.object_points[:, 2].max()) + 0.06
        d.execute(transit_path(d, d.pose, c.start[b], top))
        here = d.observe().object_points
        one = M.Candidates(c.start[b : b + 1], c.poses[b : b + 1], c.widths[b : b + 1],
                           c.tool_seq[b : b + 1], c.kind)  # fmt: skip
        pred = SimOracle(d).predict(np.repeat(here[None], 8, 0), one)[0]
        np.testing.assert_array_equal(d.observe().object_points, here)  # state restored
        actual = []
        for k in range(c.poses.shape[1]):
            d.execute(Trajectory(c.poses[b, k : k + 1]))
            actual.append(d.observe().object_points)
        actual_a = np.stack(actual)
        assert np.linalg.norm(actual_a[-1].mean(0) - here.mean(0)) > 0.01  # the push moved it
        np.testing.assert_allclose(pred, actual_a, atol=2e-4)


def test_the_oracle_refuses_deformable_scenes() -> None:
    with SimDriver(SimDriverConfig(get_task("push-toy"), 0)) as d, pytest.raises(MoreError):
        SimOracle(d)


def test_unknown_tasks_and_objects_are_refused() -> None:
    with pytest.raises(MoreError, match="unknown task 'push-cat'"):
        get_task("push-cat")
    with pytest.raises(MoreError, match="needs a rigid object"):
        get_task("push-box", "deform/teddy")
    # A misspelt id names the nearest ones of the task's family (issue: bad input).
    with pytest.raises(
        MoreError, match=r"unknown object id 'rigid/prim_cubee'.*nearest: rigid/prim_cube"
    ):
        get_task("push-box", "rigid/prim_cubee")
    with pytest.raises(MoreError, match=r"'deform/tedy' \(nearest: rigid/"):
        get_task("push-box", "deform/tedy")  # the task's family is suggested


@pytest.mark.slow
def test_the_goal_is_reproducible_and_the_oracle_planner_reaches_it() -> None:
    goal = make_goal(SimDriverConfig(BOX, 0))
    np.testing.assert_array_equal(goal, make_goal(SimDriverConfig(BOX, 0)))
    with SimDriver(SimDriverConfig(BOX, 0)) as d:
        start = d.observe().object_points
        assert chamfer_np(start, goal, "l2") > 0.01  # the hidden pushes moved it
        log = EpisodeLog({}, goal)
        s = run_episode(d, SimOracle(d), goal, EpisodeConfig(max_steps=6), log, 8)
    assert s["status"] == "success" and s["final_cd"] < 0.01


def test_a_push_comes_down_clear_of_an_object_seen_short_of_its_near_face() -> None:
    """A fused cloud can miss the face that the tool pushes by more than the standoff.
    Here the seen box is the true one moved 18 mm away from the tool: its push starts
    6 mm inside the true box. The transit comes down clear of the seen box and moves in
    at push height, which nudges the true box sideways; coming down at the start
    pressed its edge into the table (the box went through it)."""
    with SimDriver(SimDriverConfig(BOX, 0)) as d:
        runner = Runner(d, EpisodeConfig(), EpisodeLog({}, np.zeros((1, 3))), 8)
        true0 = runner.observe("probe").object_points
        one = M.MPCConfig(contacts=1, directions=1)
        c = M.push_candidates(true0, d.pose, d.tool_points_at, one, 8, np.random.default_rng(0))
        push = c.poses[0, -1, :3, 3] - c.start[0, :3, 3]
        push[2] = 0.0
        push /= np.linalg.norm(push)
        obs = runner.hist.latest
        seen = (true0 + 0.018 * push).astype(np.float32)
        runner.hist.push(Observation(seen, obs.tool_points, obs.tool_pose, obs.width, obs.stamp))
        c = M.push_candidates(seen, d.pose, d.tool_points_at, one, 8, np.random.default_rng(0))
        start_xy = c.start[0, :2, 3]
        lowest = []
        execute = d.execute

        def watched(traj: Trajectory) -> Executed:
            for k in range(len(traj.poses)):  # one waypoint at a time, to watch the box
                ex = execute(Trajectory(traj.poses[k : k + 1]))
                lowest.append(float(d._points()[:, 2].min()))
                T = traj.poses[k]
                if T[2, 3] > c.start[0, 2, 3] + 1e-6:  # above push height: the descent
                    foot = d.tool_points_at(T, 0.0)[:, :2]
                    gap = np.sqrt(((foot[:, None] - seen[None, :, :2]) ** 2).sum(-1)).min()
                    assert gap >= DESCENT_CLEARANCE_M or T[2, 3] > seen[:, 2].max() + 0.02
            return ex

        d.execute = watched
        runner.transit_to(c.start[0], c.poses[0, -1, :3, 3] - c.start[0, :3, 3])
        d.execute = execute
        true1 = d._points()
    np.testing.assert_allclose(d.pose[:2, 3], start_xy, atol=1e-9)  # it got to the start
    assert min(lowest) > -0.002, min(lowest)  # the box stayed on the table
    moved = (true1 - true0).mean(0)
    assert abs(moved[2]) < 0.002 and 0.002 < float(moved[:2] @ push[:2]) < 0.012, moved


@pytest.mark.slow
def test_a_grasped_toy_follows_the_gripper() -> None:
    with SimDriver(SimDriverConfig(get_task("manipulate-toy"), 1)) as d:
        runner = Runner(d, EpisodeConfig(), EpisodeLog({}, np.zeros((1, 3))), 8)
        runner.observe("probe")
        runner.grasp()
        before = runner.hist.latest.object_points.mean(0)
        up = d.pose.copy()
        up[2, 3] += 0.03
        ends = up[None, :3, 3]
        c = M.moves_to(d.pose, d.width, ends, runner.hist.clouds(8)[1], d.tool_points_at,
                       M.MPCConfig(), 8)  # fmt: skip
        runner.run_candidate(c, 0, c.poses.shape[1] - 1, "plan")
        rise = runner.hist.latest.object_points.mean(0) - before
    assert rise[2] > 0.02, rise


# ----------------------------------------------------------------------------- rendered


def _rig(tmp: Path, world: str = "robot", drop: str | None = None) -> tuple[Path, Path]:
    """A 4-camera capture (one blank frame, true poses in ground_truth.json) and an exact
    rig file for it."""
    rng = np.random.default_rng(5)
    cams = {f"cam{k}": R.d455_camera("848x480", "inverse_brown_conrady", rng) for k in range(4)}
    poses = R.sample_camera_poses(4, rng, (0.45, 0.0, 0.0), (0.45, 0.55), (0.35, 0.45))
    cap = tmp / "cap"
    w = CaptureWriter(cap, cams)
    blank = {s: np.zeros((c.height, c.width, 3), np.uint8) for s, c in cams.items()}
    w.write_frame(0, blank, {s: np.zeros((c.height, c.width), np.uint16) for s, c in cams.items()})
    T = dict(zip(cams, poses, strict=True))
    w.write_ground_truth({"world": "sim", "cameras": {s: {"T_world_cam": T[s].tolist()}
                                                      for s in cams}})  # fmt: skip
    rig = {"world": world, "cameras": {s: {**c.to_json(), "T_world_cam": T[s].tolist()}
                                       for s, c in cams.items() if s != drop}}  # fmt: skip
    path = tmp / "rig.json"
    path.write_text(json.dumps(rig))
    return cap, path


def test_rendered_perception_sees_the_true_cloud_and_follows_its_motion(tmp_path: Path) -> None:
    cap, rig = _rig(tmp_path)
    cfg = SimDriverConfig(BOX, 2, "rendered", rig, cap)
    with SimDriver(cfg) as d, SimDriver(SimDriverConfig(BOX, 2)) as truth:
        first = d.observe().object_points
        true0 = truth.observe().object_points
        assert first.shape == (512, 3)
        assert _on_surface(first, truth) < 0.0008
        c = M.push_candidates(true0, d.pose, d.tool_points_at, M.MPCConfig(contacts=1,
                              directions=1), 8, np.random.default_rng(0))  # fmt: skip
        for drv in (d, truth):
            drv.execute(transit_path(drv, drv.pose, c.start[0], float(true0[:, 2].max()) + 0.06))
            drv.execute(Trajectory(c.poses[0]))
        seen, true1 = d.observe().object_points, truth.observe().object_points
        on_surface = _on_surface(seen, truth)
    moved = true1.mean(0) - true0.mean(0)
    assert np.linalg.norm(moved) > 0.01
    # Tracking is frame to frame; here it jumps the whole push at once.
    np.testing.assert_allclose(seen.mean(0) - first.mean(0), moved, atol=0.004)
    assert on_surface < 0.0008, on_surface


def _on_surface(seen: np.ndarray, truth: SimDriver) -> float:
    """Mean distance from each seen point to the true object's surface mesh, as Open3D's
    ray-casting scene measures it (one way: the cameras never see the face the object
    rests on). The rendered rig's points lie 0.6 mm off it, a rig moved 2 mm 0.9 mm; the
    nearest of the 512 true points, used before, was 2.6 mm off for perfect surface
    points and let a rig 2 mm off pass."""
    from tests.mesh_distance import point_to_mesh

    verts, faces = B.surface_mesh(truth.scene, truth.body)
    return float(point_to_mesh(verts, faces, seen).mean())


def test_a_rig_file_of_another_capture_or_world_is_refused(tmp_path: Path) -> None:
    cap, rig = _rig(tmp_path, drop="cam3")
    with pytest.raises(MoreError, match="another capture"):
        SimDriver(SimDriverConfig(BOX, 0, "rendered", rig, cap))
    cap, rig = _rig(tmp_path / "b", world="board")
    with pytest.raises(MoreError, match="world is 'board'"):
        SimDriver(SimDriverConfig(BOX, 0, "rendered", rig, cap))
