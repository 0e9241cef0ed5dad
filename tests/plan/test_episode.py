import dataclasses
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from more.core.errors import MoreError
from more.core.geometry import chamfer_np
from more.plan.driver import DriverFault, Observation
from more.plan.episode import LIFT_MIN_DEG, EpisodeConfig, EpisodeLog, Runner
from more.plan.report import ReportConfig, report
from more.plan.trials import Factories, RunConfig, run_trials
from tests.plan.conftest import FakeDriver, box_cloud

GOAL = box_cloud(256) + np.array([0.03, 0.012, 0.0], np.float32)


def _cfg(out: Path, **kw: object) -> RunConfig:
    base: dict[str, object] = {"task": "push-fake", "out": out, "baseline": "heuristic",
                               "object_points": 256, "tool_points": 20, "trials": 2,
                               "progress": False}  # fmt: skip
    return RunConfig(**{**base, **kw})


def _factories(drivers: list[FakeDriver], lose_after: int | None = None) -> Factories:
    def make(seed: int) -> FakeDriver:
        drivers.append(FakeDriver(lose_after))
        return drivers[-1]

    return Factories(make, lambda seed: GOAL, None)


def test_an_exact_model_reaches_the_goal_and_everything_is_logged(tmp_path: Path) -> None:
    drivers: list[FakeDriver] = []
    res = run_trials(_cfg(tmp_path), _factories(drivers))
    assert res["trials"] == 2 and res["success_rate"] == 1.0
    assert all(d.closed for d in drivers)
    folder = tmp_path / "push-fake" / "heuristic"
    s = json.loads((folder / "trial_0000.json").read_text())
    assert s["status"] == "success" and s["final_cd"] < 0.01
    with h5py.File(folder / "trial_0000.h5") as f:
        frames = f["frames/object_points"][:]
        assert len(frames) == drivers[0].observed  # every observation is in the log
        np.testing.assert_allclose(f["goal"][:], GOAL)
        steps = f["steps"]
        assert len(steps["cd_before"]) == s["steps"] >= 1
        # The logged distance after the last step is the last frame's true distance.
        assert steps["cd_after"][-1] == pytest.approx(chamfer_np(frames[-1], GOAL, "l2"), rel=1e-5)
        # With an exact model, the predicted cloud of the chosen step is what happened.
        k = int(steps["frame"][0]) + int(steps["stop"][0])  # transit frame + executed waypoints
        np.testing.assert_allclose(steps["prediction"][0], frames[k + 1], atol=1e-5)
    assert (folder / "trial_0000.rrd").stat().st_size > 1000


def test_a_rerun_skips_finished_trials(tmp_path: Path) -> None:
    drivers: list[FakeDriver] = []
    run_trials(_cfg(tmp_path), _factories(drivers))
    run_trials(_cfg(tmp_path, trials=3), _factories(drivers))
    assert len(drivers) == 3  # 2, then only the new third one


def test_lost_perception_stops_safely_and_keeps_the_log(tmp_path: Path) -> None:
    drivers: list[FakeDriver] = []
    with pytest.raises(DriverFault, match="perception lost"):
        run_trials(_cfg(tmp_path), _factories(drivers, lose_after=9))
    assert len(drivers) == 1 and drivers[0].closed  # stopped; no second trial
    folder = tmp_path / "push-fake" / "heuristic"
    s = json.loads((folder / "trial_0000.json").read_text())
    assert s["status"] == "fault" and "perception lost" in s["message"]
    with h5py.File(folder / "trial_0000.h5") as f:
        assert len(f["frames/object_points"]) == 9
        assert json.loads(f.attrs["summary"])["status"] == "fault"


def test_a_blown_up_scene_ends_its_trial_and_the_run_goes_on(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    drivers: list[FakeDriver] = []

    def make(seed: int) -> FakeDriver:
        drivers.append(FakeDriver(blow_up_after=9 if seed == 1 else None))
        return drivers[-1]

    res = run_trials(_cfg(tmp_path, trials=3), Factories(make, lambda seed: GOAL, None))
    assert len(drivers) == 3 and all(d.closed for d in drivers)  # trial 2 still ran
    assert res["trials"] == 3 and res["faults"] == 1
    folder = tmp_path / "push-fake" / "heuristic"
    s = json.loads((folder / "trial_0001.json").read_text())
    assert s["status"] == "fault" and "simulation unstable" in s["message"]
    assert [json.loads((folder / f"trial_{k:04d}.json").read_text())["status"] != "fault"
            for k in (0, 2)] == [True, True]  # fmt: skip
    assert "note: 1 of 3 trials ended in a fault" in capsys.readouterr().out


def test_report_writes_the_summary_and_the_plots(tmp_path: Path) -> None:
    run_trials(_cfg(tmp_path), _factories([]))
    res = report(ReportConfig([tmp_path]))
    got = json.loads((tmp_path / "mpc.json").read_text())
    assert got == json.loads(json.dumps(res))
    r = got["tasks"]["push-fake"]["heuristic"]
    assert set(r) == {"success_rate", "final_cd_mean", "final_cd_median", "trials", "faults"}
    assert r["trials"] == 2 and got["threshold"] == 0.01
    for name in ("push-fake_cd_steps.png", "push-fake_success.png", "mpc.md"):
        assert (tmp_path / name).stat().st_size > 0
    with pytest.raises(MoreError, match="no trials"):
        report(ReportConfig([tmp_path / "push-fake" / "goals"]))


def test_a_goal_with_nan_is_refused(tmp_path: Path) -> None:
    bad = GOAL.copy()
    bad[3, 1] = np.nan
    path = tmp_path / "goal.npy"
    np.save(path, bad)
    with pytest.raises(MoreError, match="1 non-finite point"):
        run_trials(_cfg(tmp_path, goal=path), _factories([]))


def test_a_grasped_probe_lifts_by_its_whole_length() -> None:
    # A point drawn in a cube can land next to the start; a probe must always move
    # the object far enough for the gate to read, and always upwards.
    runner = Runner(FakeDriver(), EpisodeConfig(), EpisodeLog({}, GOAL), 8)
    start = runner.observe("probe").tool_pose[:3, 3]
    elevations = []
    for _ in range(50):
        cands = runner.lift(0.03)
        step = cands.poses[0, -1, :3, 3] - start
        assert np.linalg.norm(step) == pytest.approx(0.03, abs=1e-9)
        elevations.append(np.degrees(np.arcsin(step[2] / np.linalg.norm(step))))
        # The waypoints go straight there.
        path = cands.poses[0, :, :3, 3] - start
        assert np.allclose(np.cross(path, step), 0.0, atol=1e-12)
    assert min(elevations) >= LIFT_MIN_DEG - 1e-9
    assert max(elevations) - min(elevations) > 30.0  # directions vary


def test_route_overrides_the_gate_and_keeps_its_reading(tmp_path: Path) -> None:
    """--route: the planning rollouts use the named expert; the probes' gate reading is
    still what the gate read (same scene, same probes); bad names and gate-less planners
    get one line before anything is written."""
    import torch

    from more.model.config import model_config
    from more.model.world_model import build_model
    from more.plan import mpc as M
    from more.plan.episode import run_episode
    from tests.model.test_world_model import _perturbed

    torch.manual_seed(0)
    cfg = model_config("tiny", "more", object_points=256, tool_points=20)
    model = _perturbed(build_model(cfg), 0.1)
    logs = {}
    for route in (None, "rigid_np", "deform_p"):
        pred = M.ModelPredictor(model, cfg.history)
        log = EpisodeLog({}, GOAL)
        ep = EpisodeConfig(max_steps=1, route=route)
        run_episode(FakeDriver(), pred, GOAL, ep, log, cfg.history)
        want = cfg.experts.index(route) if route else int(np.argmax(log.meta["gate_probe"]))
        assert log.meta["route"] == pred.route == want
        assert log.meta["route_from"] == ("gate" if route is None else "--route")
        logs[route] = log.meta["gate_probe"]
    assert logs[None] == logs["rigid_np"] == logs["deform_p"]
    with pytest.raises(MoreError, match="unknown --route 'rigid'"):
        EpisodeConfig(route="rigid")
    with pytest.raises(MoreError, match="routes each object to one expert"):
        run_trials(_cfg(tmp_path, episode=EpisodeConfig(route="rigid_np")), _factories([]))
    assert not (tmp_path / "push-fake").exists()


def test_a_folder_from_before_an_option_takes_only_trials_with_its_default(
    tmp_path: Path,
) -> None:
    """A trials config.json that lacks a setting (written before the option existed) had
    the default then: more trials at the default join it, others are refused."""
    run_trials(_cfg(tmp_path, trials=1), _factories([]))
    path = tmp_path / "push-fake" / "heuristic" / "config.json"
    old = json.loads(path.read_text())
    del old["route"], old["probes"]
    path.write_text(json.dumps(old))
    assert run_trials(_cfg(tmp_path, trials=2), _factories([]))["trials"] == 2
    old = json.loads(path.read_text())
    del old["probes"]
    path.write_text(json.dumps(old))
    with pytest.raises(MoreError, match=r"probes=2 \(now 1\)"):
        run_trials(_cfg(tmp_path, trials=3, episode=EpisodeConfig(probes=1)), _factories([]))


def test_twin_dry_run_and_robot_trials_do_not_share_a_folder(tmp_path: Path) -> None:
    """A folder of twin trials refuses a dry run's or a robot's, and a sim run's (the
    settings say which driver ran); the same twin settings resume."""
    from more.plan.trials import _check_same_settings
    from more.tools.robot_cmds import RealRunConfig

    twin = RealRunConfig(task="push-box", out=tmp_path, driver="real", twin=True,
                         baseline="heuristic", rig=tmp_path / "rig.json",
                         goal=tmp_path / "goal.npy")  # fmt: skip
    folder = tmp_path / "twin-trials"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps(twin.settings()))
    (folder / "trial_0000.json").write_text("{}")
    _check_same_settings(folder, twin.settings())
    robot = dataclasses.replace(twin, twin=False, robot="xarm://192.168.1.200")
    for other, key in [(dataclasses.replace(robot, dry_run=True), "twin"),
                       (robot, "twin"), (dataclasses.replace(twin, tool_mount_m=0.08),
                       "tool_mount_m")]:  # fmt: skip
        with pytest.raises(MoreError, match=f"run with ({key})="):
            _check_same_settings(folder, other.settings())
    sim = tmp_path / "sim"  # a sim folder, then made a twin's
    run_trials(_cfg(sim, trials=1), _factories([]))
    path = sim / "push-fake" / "heuristic" / "config.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "driver": "real", "twin": True}))
    with pytest.raises(MoreError, match="run with driver='real'"):
        run_trials(_cfg(sim, trials=2), _factories([]))


def test_a_rerun_keeps_the_log_of_an_attempt_that_was_cut_short(tmp_path: Path) -> None:
    run_trials(_cfg(tmp_path, trials=2), _factories([]))
    folder = tmp_path / "push-fake" / "heuristic"
    h5, rrd = folder / "trial_0001.h5", folder / "trial_0001.rrd"
    before = h5.read_bytes(), rrd.read_bytes()
    (folder / "trial_0001.json").unlink()  # cut short after its log, before its summary
    kept_0 = (folder / "trial_0000.h5").read_bytes()
    assert run_trials(_cfg(tmp_path, trials=2), _factories([]))["trials"] == 2
    assert (folder / "trial_0001.h5.replaced-1").read_bytes() == before[0]
    assert (folder / "trial_0001.rrd.replaced-1").read_bytes() == before[1]
    assert h5.is_file() and (folder / "trial_0001.json").is_file()
    assert (folder / "trial_0000.h5").read_bytes() == kept_0  # a finished trial is not rerun
    assert not list(folder.glob("trial_0000.*.replaced-*"))


def test_a_retried_task_whose_first_try_finished_reruns_nothing(tmp_path: Path) -> None:
    """A task retried after its worker died between the summary and the reply: it
    returns the summary on disk, drives nothing and moves no log aside."""
    from more.plan.trials import TrialJob, load_method, run_trial

    cfg = _cfg(tmp_path, trials=1)
    run_trials(cfg, _factories([]))
    folder = tmp_path / "push-fake" / "heuristic"
    before = (folder / "trial_0000.h5").read_bytes()
    drivers: list[FakeDriver] = []
    fac = _factories(drivers)
    summary, fault = run_trial(TrialJob(cfg, 0, folder, load_method(cfg, fac), fac), lambda n: None)
    assert fault is None and summary == json.loads((folder / "trial_0000.json").read_text())
    assert drivers == [] and (folder / "trial_0000.h5").read_bytes() == before
    assert not list(folder.glob("*.replaced-*"))


def test_a_cloud_with_a_nan_point_is_no_success(tmp_path: Path) -> None:
    """A driver's cloud with a NaN point ends the trial as a fault (perception lost); its
    Chamfer distance to the goal used to read 0 (a perfect match), a success."""

    class Nan(FakeDriver):
        def observe(self) -> Observation:
            obs = super().observe()
            if self.observed > 6:
                pts = obs.object_points.copy()
                pts[5] = np.nan
                obs = obs._replace(object_points=pts)
            return obs

    drivers: list[FakeDriver] = []

    def make(seed: int) -> FakeDriver:
        drivers.append(Nan())
        return drivers[-1]

    with pytest.raises(DriverFault, match="non-finite points"):
        run_trials(_cfg(tmp_path, trials=1), Factories(make, lambda seed: GOAL, None))
    s = json.loads((tmp_path / "push-fake" / "heuristic" / "trial_0000.json").read_text())
    assert s["status"] == "fault" and "non-finite" in s["message"]
    nan = box_cloud(256)
    nan[0] = np.nan
    assert np.isnan(chamfer_np(nan, GOAL, "l2")) and np.isnan(chamfer_np(nan, GOAL))


def test_goals_are_kept_per_goal_making_settings(tmp_path: Path) -> None:
    """Methods run into one --out share the goal of each seed only where the settings
    that make it agree: another object, tool, point count or rig gets its own folder
    (the first run's goals were planned to); the defaults keep the folder of old runs."""
    from more.plan.trials import goal_folder

    base = _cfg(tmp_path, object_points=512, tool_points=100)
    plain = goal_folder(base, tmp_path / "push-fake")
    assert plain == tmp_path / "push-fake" / "goals" / "ground-truth"
    rig = tmp_path / "rig.json"
    rig.write_text("{}")
    others = [dataclasses.replace(base, object="rigid/other"), dataclasses.replace(base, tool="t"),
              dataclasses.replace(base, object_points=300),
              dataclasses.replace(base, perception="rendered", rig=rig)]  # fmt: skip
    folders = {goal_folder(c, tmp_path / "push-fake") for c in others}
    assert len(folders) == len(others) and plain not in folders
    # The same settings, another method (or the same rig moved): the same goals.
    moved = tmp_path / "elsewhere.json"
    moved.write_text("{}")
    again = dataclasses.replace(base, perception="rendered", rig=moved, baseline="oracle")
    assert goal_folder(again, tmp_path / "push-fake") in folders
    assert (
        goal_folder(dataclasses.replace(base, baseline="oracle"), tmp_path / "push-fake") == plain
    )
