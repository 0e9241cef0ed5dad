"""``more data info | check | show`` through the ``more`` dispatcher."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from more.core.episode import REGIMES, Episode, rebuild_manifest, shard_name, write_shard
from more.tools.cli import main


def _episode(i: int) -> Episode:
    rng = np.random.default_rng(i)
    T = 8
    obj = rng.normal(scale=0.03, size=(1, 64, 3)) + np.linspace(0, 0.1, T)[:, None, None]
    return Episode(
        object_points=obj.astype(np.float32),
        tool_points=rng.normal(scale=0.01, size=(T, 10, 3)).astype(np.float32),
        regime=REGIMES[i % 3],
        action_kind=("push", "reach", "grasp")[i % 3],
        object_id=f"toy{i % 4}",
        tool_id="finger",
        params={"mass": 0.05 * (i + 1), "friction": 0.3 + 0.1 * (i % 2)},
        seed=100 + i,
        simulator="sapien" if i % 3 == 0 else "pybullet",
        simulator_version="3.0.3" if i % 3 == 0 else "3.2.7",
        dt=0.05,
        tool_poses=np.tile(np.eye(4, dtype=np.float32), (T, 1, 1)),
    )


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    folder = tmp_path / "data" / "mixed"
    k = 0
    for s, n in enumerate((4, 3)):
        write_shard(
            folder / shard_name(s),
            [_episode(k + i) for i in range(n)],
            shard_info={"discarded": [{"episode": n, "reason": "exploded"}]},
        )
        k += n
        rebuild_manifest(folder, {"episodes": 7, "seed": 0})
    return folder


def test_info(dataset: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["data", "info", str(dataset.parent)]) == 0
    out = capsys.readouterr().out
    assert "2 shards, 7 episodes" in out
    for word in ("rigid_np", "deform_p", "toy3", "finger", "mass", "friction", "exploded"):
        assert word in out
    assert "frames per episode:  8" in out
    assert "0.05 – 0.35" in out  # the mass range


def test_check_good_then_corrupt(dataset: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["data", "check", str(dataset)]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == "2 shards, 7 episodes ok"
    with h5py.File(dataset / shard_name(1), "r+") as f:
        f["episodes/000002/object_points"][0, 0, 0] = np.nan
    assert main(["data", "check", str(dataset)]) == 1
    lines = capsys.readouterr().out.strip().splitlines()
    faults = [line for line in lines if line.startswith("fault:")]
    assert len(faults) == 1 and "shard-00001.h5: episode 000002" in faults[0]
    assert lines[-1].startswith("2 shards, 4 episodes ok")


def test_check_shows_a_bar_over_the_shards(
    dataset: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A large dataset takes minutes to read through: a bar counts the shards (on
    stderr; the report stays on stdout), one unit per shard, a bad one included."""
    from more.core.episode import check_dataset

    ticks: list[int] = []
    with h5py.File(dataset / shard_name(0), "r+") as f:
        f["episodes/000001/object_points"][0, 0, 0] = np.nan
    assert not check_dataset(dataset, progress=ticks.append).ok
    assert ticks == [1, 1]
    assert main(["data", "check", str(dataset)]) == 1
    captured = capsys.readouterr()
    assert "check: 100%" in captured.err and "2/2" in captured.err, captured.err
    assert "check:" not in captured.out
    assert main(["data", "check", str(dataset), "--no-progress"]) == 1
    assert "check:" not in capsys.readouterr().err


def test_check_manifest_disagrees(dataset: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_shard(dataset / shard_name(2), [_episode(20)])  # written but not in the manifest
    assert main(["data", "check", str(dataset)]) == 1
    assert "not listed in" in capsys.readouterr().out


def test_show_png(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import matplotlib.image

    out = tmp_path / "ep5.png"
    assert main(["data", "show", str(dataset), "--episode", "5", "--out", str(out)]) == 0
    assert out.stat().st_size > 1000
    img = matplotlib.image.imread(out)
    h, w = img.shape[:2]
    assert 200 <= h <= 600 and w > 3 * h  # a strip of six panels
    assert list(tmp_path.glob("*.tmp-*")) == []


def test_show_rrd(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "ep0.rrd"
    assert main(["data", "show", str(dataset), "--episode", "0", "--out", str(out)]) == 0
    assert out.stat().st_size > 0


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--episode", "0", "--out", "ep.jpg"], "unknown output type '.jpg'"),
        (["--episode", "7", "--out", "ep.png"], "episode 7 out of range"),
    ],
)
def test_show_refuses(
    dataset: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    args: list[str],
    words: str,
) -> None:
    args = [a if not a.startswith("ep.") else str(tmp_path / a) for a in args]
    assert main(["data", "show", str(dataset), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("more: error:") and words in err[0]
    assert not any(tmp_path.glob("ep.*"))


def test_not_a_dataset(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["data", "info", str(tmp_path)]) == 2
    assert "no dataset here" in capsys.readouterr().err
