"""``more data import-runs``: trial logs become dataset episodes, frame for frame."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from more.core.episode import (
    Episode,
    check_dataset,
    list_shards,
    read_manifest,
    read_shard,
    read_shard_info,
    write_shard,
)
from more.core.folders import require_kind
from more.model.config import model_config
from more.model.data import scan
from more.tools.cli import main
from tests.plan.test_report import _run


def assert_episode_is_log(ep: Episode, log: Path) -> None:
    """The episode's arrays are a piece of the trial log's observations, frame for frame,
    with no step in it that the tool could not take in one period."""
    a = int(ep.info["first_frame"])
    s = slice(a, a + ep.num_frames)
    with h5py.File(log, "r") as f:
        g = f["frames"]
        assert np.array_equal(ep.object_points, g["object_points"][s])
        assert np.array_equal(ep.tool_points, g["tool_points"][s])
        assert ep.tool_poses is not None
        # The schema's poses are float32; the log keeps the driver's float64.
        assert np.array_equal(ep.tool_poses, g["tool_pose"][s].astype(np.float32))
        assert ep.dt == pytest.approx(np.median(np.diff(g["stamp"][()])))
    steps = np.linalg.norm(np.diff(ep.tool_points, axis=0), axis=-1).max(axis=-1)
    assert steps.max() <= 1.5 * 0.25 * ep.dt


def test_imported_episodes_are_the_trial_logs_observations(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    runs, out = tmp_path / "runs", tmp_path / "data"
    _run(runs, seed=0)
    _run(runs, seed=1)
    argv = ["data", "import-runs", str(runs), "--regime", "rigid_np", "--out", str(out),
            "--shard-size", "1", "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    require_kind(out, "dataset", "--out")
    report = check_dataset(out)
    # The trials: probes, then pushes, each after a transit (the fake driver teleports its
    # tool there: 22-120 mm in one period); the pieces between transits are episodes,
    # those shorter than a training window (the probe's, a last push cut short) are not.
    # Seed 0 logged 41 frames (transits before frames 1, 12, 23, 34), seed 1 26 (1, 12, 23).
    assert report.ok and report.episodes == 5 and read_manifest(out)["episodes"] == 5
    logs = sorted((runs / "push-fake" / "heuristic").glob("trial_*.h5"))
    episodes = [ep for shard in sorted(out.glob("shard-*.h5")) for ep in read_shard(shard)]
    for ep in episodes:
        log = next(p for p in logs if str(ep.info["source"]).endswith(p.name))
        assert_episode_is_log(ep, log)
        assert ep.regime == "rigid_np" and ep.action_kind == "push" and ep.simulator == "sim"
        assert ep.info["object_split"] == "train"
    assert [ep.info["first_frame"] for ep in episodes] == [1, 12, 23, 1, 12]
    for log in logs:  # every transit lies between two episodes, never inside one
        with h5py.File(log, "r") as f:
            tool = f["frames/tool_points"][()]
        jumps = np.flatnonzero(np.linalg.norm(np.diff(tool, axis=0), axis=-1).max(-1) > 0.02) + 1
        mine = [ep for ep in episodes if str(ep.info["source"]).endswith(log.name)]
        for ep in mine:
            a = int(ep.info["first_frame"])
            assert not any(a < j < a + ep.num_frames for j in jumps)
    # Stamps of wall time (a twin renders each frame for seconds, unevenly): the phases
    # still cut at the transits only (a rule on the stamps cut the pushes apart).
    jittered = tmp_path / "jittered"
    shutil.copytree(runs, jittered)
    rng = np.random.default_rng(0)
    for log in sorted(jittered.glob("*/*/trial_*.h5")):
        with h5py.File(log, "r+") as f:
            steps = rng.uniform(1.0, 3.5, len(f["frames/stamp"]))
            f["frames/stamp"][...] = np.cumsum(steps)
    again = tmp_path / "data2"
    assert main([*argv[:2], str(jittered), *argv[3:6], str(again), *argv[7:]]) == 0
    firsts = [
        ep.info["first_frame"] for s in sorted(again.glob("shard-*.h5")) for ep in read_shard(s)
    ]
    assert firsts == [1, 12, 23, 1, 12]
    # The training reader takes them as they are.
    mcfg = model_config("tiny", "more", object_points=256, tool_points=20)
    assert len(scan(out, "train", mcfg)) == 5
    # A rerun keeps what is written, from another directory and with relative paths too.
    capsys.readouterr()
    assert main(argv) == 0
    assert "0 shard(s) written, 2 kept" in capsys.readouterr().out
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp_path)
        rel = ["data", "import-runs", "runs", "--regime", "rigid_np", "--out", "data",
               "--shard-size", "1", "--no-progress"]  # fmt: skip
        assert main(rel) == 0
        assert "0 shard(s) written, 2 kept" in capsys.readouterr().out
        # A shard written before sources were absolute holds the paths as typed.
        first = sorted(out.glob("shard-*.h5"))[0]
        typed = [str(p) for p in sorted(Path("runs").glob("*/*/trial_*.h5"))[:1]]
        _, kept_info = read_shard_info(first)
        write_shard(first, read_shard(first), {**kept_info, "sources": typed})
        assert main(rel) == 0
        assert "0 shard(s) written, 2 kept" in capsys.readouterr().out
        write_shard(first, read_shard(first), {**kept_info, "sources": ["elsewhere.h5"]})
        assert main(rel) == 2  # other trials than this import's: refused
        # A shard of whole logs (an import from before logs were cut at their transits):
        # refused, not kept with its transits.
        write_shard(first, read_shard(first), {"sources": typed, "discarded": []})
        capsys.readouterr()
        assert main(rel) == 2
        assert "holds whole trial logs" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "says"),
    [(["--regime", "soft"], "is not one of"), (["--regime", "rigid_np", "--split", "x"], "--split"),
     (["--regime", "rigid_np", "--shard-size", "0"], "--shard-size")],
)  # fmt: skip
def test_bad_imports_exit_2_with_one_line(
    tmp_path: Path, argv: list[str], says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    # Refused while parsing: no folder is read, none is written.
    assert main(["data", "import-runs", str(tmp_path), *argv, "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0], err
    assert not (tmp_path / "d").exists()


def test_a_folder_that_is_not_trials_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = tmp_path / "data"
    _run(tmp_path / "runs")
    assert main(["data", "import-runs", str(tmp_path / "runs"), "--regime", "rigid_np",
                 "--out", str(data), "--no-progress"]) == 0  # fmt: skip
    capsys.readouterr()
    # A dataset is no trials folder, and trials are no dataset.
    assert main(["data", "import-runs", str(data), "--regime", "rigid_np", "--out",
                 str(tmp_path / "d2")]) == 2  # fmt: skip
    assert main(["data", "import-runs", str(tmp_path / "runs"), "--regime", "rigid_np",
                 "--out", str(tmp_path / "runs")]) == 2  # fmt: skip
    assert len(capsys.readouterr().err.strip().splitlines()) == 2


def test_trials_of_another_regimes_task_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """push-box trials imported as deform_p (grasps) were written, labelled wrong, exit 0:
    a task of the simulator's has its regime, and another --regime is refused."""
    runs = tmp_path / "runs"
    _run(runs)
    (runs / "push-fake").rename(runs / "push-box")  # the trials of a known rigid task
    argv = ["data", "import-runs", str(runs), "--out", str(tmp_path / "d"), "--no-progress"]
    assert main([*argv, "--regime", "deform_p"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "simulated push-box trials, which are rigid_np" in err[0], err
    assert not (tmp_path / "d").exists()
    assert main([*argv, "--regime", "rigid_np"]) == 0
    # A folder of two tasks: --tasks picks the ones of the regime given.
    shutil.copytree(runs / "push-box", runs / "manipulate-toy")
    out = ["--out", str(tmp_path / "grasps"), "--no-progress"]
    assert main(["data", "import-runs", str(runs), "--regime", "deform_p", *out]) == 2
    capsys.readouterr()
    assert main(["data", "import-runs", str(runs), "--regime", "deform_p", "--tasks",
                 "manipulate-toy", *out]) == 0  # fmt: skip
    sources = [e.info["source"] for sh in list_shards(tmp_path / "grasps") for e in read_shard(sh)]
    assert sources and all(src.startswith("manipulate-toy/") for src in sources)
    # A real robot's trials take the regime given (a soft object pushed as push-box).
    config = runs / "push-box" / "heuristic" / "config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "driver": "real"}))
    real = ["--out", str(tmp_path / "real"), "--no-progress", "--tasks", "push-box"]
    assert main(["data", "import-runs", str(runs), "--regime", "deform_np", *real]) == 0
