"""Episode schema, HDF5 shards and dataset folders (core/episode.py)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from more.core.episode import (
    FORMAT_VERSION,
    MANIFEST_NAME,
    REGIMES,
    Episode,
    check_dataset,
    dataset_shards,
    episode_at,
    find_datasets,
    iter_episodes,
    list_shards,
    read_episode,
    read_manifest,
    read_shard,
    read_shard_info,
    rebuild_manifest,
    shard_name,
    summarise,
    write_manifest,
    write_shard,
)
from more.core.errors import MoreError
from more.core.io import remove_stale_temporaries


def make_episode(i: int = 0, T: int = 5, N: int = 16, M: int = 4, poses: bool = True) -> Episode:
    rng = np.random.default_rng(i)
    return Episode(
        object_points=rng.normal(size=(T, N, 3)).astype(np.float32),
        tool_points=rng.normal(size=(T, M, 3)).astype(np.float32),
        regime=REGIMES[i % 3],
        action_kind="push",
        object_id=f"obj{i % 2}",
        tool_id="box",
        params={"mass": 0.1 + i, "friction": 0.5},
        seed=i,
        simulator="pybullet",
        simulator_version="3.2.7",
        dt=1 / 30,
        tool_poses=np.tile(np.eye(4, dtype=np.float32), (T, 1, 1)) if poses else None,
        info={"push_dir": np.array([1.0, 0.0, 0.0]), "size": np.float32(0.05)},
    )


def good_shard(tmp_path: Path, n: int = 3) -> Path:
    path = tmp_path / shard_name(0)
    write_shard(path, [make_episode(i, poses=i % 2 == 0) for i in range(n)])
    return path


def refused(path: Path, *words: str, lazy: bool = False) -> str:
    with pytest.raises(MoreError) as exc:
        read_shard(path, lazy=lazy)
    msg = str(exc.value)
    assert "\n" not in msg
    assert str(path) in msg
    for w in words:
        assert w in msg, msg
    return msg


# --------------------------------------------------------------------------- round trip


def test_round_trip_equal(tmp_path: Path) -> None:
    eps = [make_episode(i, poses=i % 2 == 0) for i in range(4)]
    path = tmp_path / shard_name(3)
    write_shard(path, eps, shard_info={"discarded": [{"episode": 9, "reason": "blowup"}]})
    back = read_shard(path)
    assert back == eps
    assert back[1].tool_poses is None
    assert back[0].info == {"push_dir": [1.0, 0.0, 0.0], "size": pytest.approx(0.05)}
    assert isinstance(back[0].seed, int) and isinstance(back[0].dt, float)
    assert back[0].object_points.dtype == np.float32
    assert read_shard(path, lazy=True) == eps
    assert read_episode(path, 2) == eps[2]
    n, info = read_shard_info(path)
    assert n == 4 and info == {"discarded": [{"episode": 9, "reason": "blowup"}]}
    with h5py.File(path) as f:
        assert f.attrs["format_version"] == FORMAT_VERSION
        assert sorted(f["episodes"]) == ["000000", "000001", "000002", "000003"]
        assert json.loads(f["episodes/000000"].attrs["params"])["friction"] == 0.5
    assert list(iter_episodes([tmp_path])) == eps


def test_lazy_read_is_memory_mapped(tmp_path: Path) -> None:
    path = good_shard(tmp_path)
    ep = read_shard(path, lazy=True)[0]
    assert isinstance(ep.object_points, np.memmap)
    assert not ep.object_points.flags.writeable
    assert np.array_equal(ep.object_points, make_episode(0).object_points)


def test_write_refuses_an_invalid_episode(tmp_path: Path) -> None:
    bad = make_episode(0)
    bad.object_points = bad.object_points.astype(np.float64)
    path = tmp_path / shard_name(0)
    with pytest.raises(MoreError, match=r"episode 000001: object_points: dtype float64"):
        write_shard(path, [make_episode(1), bad])
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("change", "fault"),
    [
        ({"regime": "liquid"}, "regime 'liquid'"),
        ({"action_kind": "throw"}, "action_kind"),
        ({"object_points": np.zeros((1, 4, 3), np.float32)}, "at least 2"),
        ({"tool_points": np.zeros((4, 4, 3), np.float32)}, "tool_points: 4 frames"),
        ({"tool_poses": np.zeros((5, 3, 4), np.float32)}, "tool_poses: shape"),
        ({"params": {"mass": float("inf")}}, "params['mass']"),
        ({"dt": 0.0}, "dt"),
        ({"seed": 1.5}, "seed"),
        ({"info": {"x": object()}}, "info"),
    ],
)
def test_validate_faults(change: dict, fault: str) -> None:
    ep = make_episode(0)
    for k, v in change.items():
        setattr(ep, k, v)
    with pytest.raises(MoreError, match=r"^here: ") as exc:
        ep.validate("here")
    assert fault in str(exc.value)


# --------------------------------------------------------------------------- bad files


def test_truncated_file_refused(tmp_path: Path) -> None:
    path = good_shard(tmp_path)
    size = path.stat().st_size
    with open(path, "r+b") as fh:
        fh.truncate(size // 2)
    refused(path, "HDF5", "truncated")
    with pytest.raises(MoreError, match="truncated"):
        read_shard_info(path)


def test_not_hdf5_refused(tmp_path: Path) -> None:
    path = tmp_path / shard_name(0)
    path.write_text("hello")
    refused(path, "not a readable HDF5 file")


def test_nan_point_refused(tmp_path: Path) -> None:
    path = good_shard(tmp_path)
    with h5py.File(path, "r+") as f:
        f["episodes/000001/object_points"][2, 3, 1] = np.nan
    refused(path, "episode 000001", "object_points", "NaN/inf")
    read_shard(path, lazy=True)  # lazy reads skip the finite scan by design


def test_wrong_shape_refused(tmp_path: Path) -> None:
    path = good_shard(tmp_path)
    with h5py.File(path, "r+") as f:
        del f["episodes/000002/tool_points"]
        f["episodes/000002/tool_points"] = np.zeros((5, 4, 2), np.float32)
    refused(path, "episode 000002", "tool_points", "shape (5, 4, 2)")
    refused(path, "episode 000002", "shape", lazy=True)


def test_missing_field_refused(tmp_path: Path) -> None:
    path = good_shard(tmp_path)
    with h5py.File(path, "r+") as f:
        del f["episodes/000000"].attrs["regime"]
    refused(path, "episode 000000", "missing attribute 'regime'")
    path2 = good_shard(tmp_path / "b")
    with h5py.File(path2, "r+") as f:
        del f["episodes/000001/object_points"]
    refused(path2, "episode 000001", "missing dataset 'object_points'")


def test_wrong_dtype_refused(tmp_path: Path) -> None:
    path = good_shard(tmp_path)
    with h5py.File(path, "r+") as f:
        del f["episodes/000000/object_points"]
        f["episodes/000000/object_points"] = np.zeros((5, 16, 3), np.float64)
    refused(path, "episode 000000", "object_points", "dtype float64", "float32")


def test_wrong_format_version_refused(tmp_path: Path) -> None:
    path = good_shard(tmp_path)
    with h5py.File(path, "r+") as f:
        f.attrs["format_version"] = 99
    refused(path, "format_version 99")


def test_missing_file_refused(tmp_path: Path) -> None:
    refused(tmp_path / "nope.h5", "no such shard file")


# --------------------------------------------------------------------------- crash safety

_WRITER = textwrap.dedent(
    """
    import sys
    import numpy as np
    from more.core.episode import Episode, write_shard
    T, N = 50, 512
    pts = np.zeros((T, N, 3), np.float32)
    tool = np.zeros((T, 100, 3), np.float32)
    ep = Episode(pts, tool, "rigid_np", "push", "o", "t", {"mass": 1.0}, 0, "pybullet", "3", 0.1)
    print("ready", flush=True)
    write_shard(sys.argv[1], [ep] * 600)
    print("done", flush=True)
    """
)


def test_kill_during_write_leaves_no_half_shard(tmp_path: Path) -> None:
    final = tmp_path / shard_name(0)
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(final)], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "ready"
    deadline = time.monotonic() + 20
    while not any(".tmp-" in p.name for p in tmp_path.iterdir()) and not final.exists():
        assert time.monotonic() < deadline, "writer never started its temporary file"
        time.sleep(0.005)
    time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    if final.exists():  # the rename won the race: then the shard must be complete
        assert len(read_shard(final, lazy=True)) == 600
    else:
        leftovers = [p for p in tmp_path.iterdir() if ".tmp-" in p.name]
        assert leftovers, "expected the crashed writer's temporary file"
        assert list_shards(tmp_path) == []
        assert sorted(remove_stale_temporaries(tmp_path)) == sorted(leftovers)
        assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- dataset folders


def make_dataset(folder: Path, sizes: tuple[int, ...] = (3, 2)) -> list[Episode]:
    eps: list[Episode] = []
    for s, n in enumerate(sizes):
        batch = [make_episode(len(eps) + i) for i in range(n)]
        eps += batch
        write_shard(
            folder / shard_name(s),
            batch,
            shard_info={"discarded": [{"episode": n + s, "reason": "blowup"}] * (s + 1)},
        )
        rebuild_manifest(folder, {"regime": "mixed", "out": folder})
    return eps


def test_shard_names_and_listing(tmp_path: Path) -> None:
    assert shard_name(12) == "shard-00012.h5"
    for i in (2, 0, 100000, 1):
        write_shard(tmp_path / shard_name(i), [make_episode(i)])
    (tmp_path / (shard_name(5) + ".tmp-99999")).write_bytes(b"half")
    (tmp_path / "notes.txt").write_text("x")
    assert [p.name for p in list_shards(tmp_path)] == [
        "shard-00000.h5",
        "shard-00001.h5",
        "shard-00002.h5",
        "shard-100000.h5",
    ]


def test_manifest_rebuild(tmp_path: Path) -> None:
    folder = tmp_path / "ds"
    make_dataset(folder)
    m = read_manifest(folder)
    assert m["format_version"] == 1
    assert m["config"] == {"regime": "mixed", "out": str(folder)}
    assert [(s["file"], s["episodes"]) for s in m["shards"]] == [
        ("shard-00000.h5", 3),
        ("shard-00001.h5", 2),
    ]
    assert m["shards"][1]["discarded"] == [{"episode": 3, "reason": "blowup"}] * 2
    assert m["episodes"] == 5
    assert m["discarded"] == {"blowup": 3}
    # a shard written later (another slice) shows up at the next rebuild
    write_shard(folder / shard_name(7), [make_episode(9)])
    assert rebuild_manifest(folder, {})["episodes"] == 6


def test_manifest_malformed(tmp_path: Path) -> None:
    with pytest.raises(MoreError, match="no manifest"):
        read_manifest(tmp_path)
    (tmp_path / MANIFEST_NAME).write_text("{not json")
    with pytest.raises(MoreError, match="not valid JSON"):
        read_manifest(tmp_path)
    write_manifest(tmp_path, {}, [{"file": "shard-00000.h5", "episodes": 2}])
    m = json.loads((tmp_path / MANIFEST_NAME).read_text())
    m["episodes"] = 7
    (tmp_path / MANIFEST_NAME).write_text(json.dumps(m))
    with pytest.raises(MoreError, match="'episodes' is 7 but the shards list 2"):
        read_manifest(tmp_path)


def test_find_datasets_summary_and_episode_at(tmp_path: Path) -> None:
    a = make_dataset(tmp_path / "a")
    b = make_dataset(tmp_path / "sub" / "b", sizes=(1,))
    assert find_datasets(tmp_path) == [tmp_path / "a", tmp_path / "sub" / "b"]
    assert find_datasets(tmp_path / "a") == [tmp_path / "a"]
    assert len(dataset_shards(tmp_path)) == 3
    s = summarise(tmp_path)
    assert s["episodes"] == 6 and s["shards"] == 3
    assert sum(s["regimes"].values()) == 6
    assert s["frames"] == {"min": 5, "max": 5}
    assert s["object_points"] == {"min": 16, "max": 16}
    assert s["params"]["mass"]["min"] == pytest.approx(0.1)
    assert s["params"]["mass"]["max"] == pytest.approx(4.1)
    assert s["discarded"] == {"blowup": 4}
    assert episode_at(tmp_path, 4) == a[4]
    assert episode_at(tmp_path, 5) == b[0]
    with pytest.raises(MoreError, match="out of range"):
        episode_at(tmp_path, 6)
    (tmp_path / "empty").mkdir()
    with pytest.raises(MoreError, match="no dataset"):
        summarise(tmp_path / "empty")


def test_find_datasets_follows_folder_links_once(tmp_path: Path) -> None:
    make_dataset(tmp_path / "store" / "rigid")
    make_dataset(tmp_path / "store" / "soft", sizes=(1,))
    mix = tmp_path / "mix"
    mix.mkdir()
    (mix / "rigid").symlink_to(tmp_path / "store" / "rigid", target_is_directory=True)
    (mix / "soft").symlink_to(tmp_path / "store" / "soft", target_is_directory=True)
    (mix / "loop").symlink_to(mix, target_is_directory=True)  # must not recurse forever
    assert find_datasets(mix) == [mix / "rigid", mix / "soft"]
    assert summarise(mix)["episodes"] == 6


def test_check_dataset(tmp_path: Path) -> None:
    folder = tmp_path / "ds"
    make_dataset(folder)
    report = check_dataset(folder)
    assert report.ok and report.shards == 2 and report.episodes == 5 and not report.warnings
    (folder / (shard_name(9) + ".tmp-424242")).write_bytes(b"x")
    with h5py.File(folder / shard_name(1), "r+") as f:
        f["episodes/000000/tool_points"][0, 0, 0] = np.inf
    report = check_dataset(folder)
    assert not report.ok and report.episodes == 3
    assert len(report.faults) == 1 and "shard-00001.h5: episode 000000" in report.faults[0]
    assert len(report.warnings) == 1 and "tmp-424242" in report.warnings[0]


def test_one_slices_rebuild_keeps_another_slices_failures(tmp_path: Path) -> None:
    """Slice 0 lists shard 1 as failed; slice 1's rebuilds keep the record while shard 1
    has no file, a newer record of the same shard replaces it, and making it drops it."""
    write_shard(tmp_path / shard_name(0), [make_episode(0)])
    lost = {"file": shard_name(1), "shard": 1, "reason": "worker died", "tries": 3}
    assert rebuild_manifest(tmp_path, {}, [lost])["failed"] == [lost]
    write_shard(tmp_path / shard_name(2), [make_episode(2)])  # the other slice goes on
    m = rebuild_manifest(tmp_path, {})
    assert m["failed"] == [lost] and m["episodes"] == 2
    assert read_manifest(tmp_path)["failed"] == [lost]
    again = {**lost, "reason": "timed out after 5 s"}
    other = {"file": shard_name(3), "shard": 3, "reason": "worker died", "tries": 3}
    assert rebuild_manifest(tmp_path, {}, [other, again])["failed"] == [again, other]
    write_shard(tmp_path / shard_name(1), [make_episode(1)])  # a rerun makes shard 1
    m = rebuild_manifest(tmp_path, {})
    assert m["failed"] == [other] and m["episodes"] == 3
    write_shard(tmp_path / shard_name(3), [make_episode(3)])
    assert "failed" not in rebuild_manifest(tmp_path, {})


def test_concurrent_rebuilds_see_every_shard(tmp_path: Path) -> None:
    import threading

    def slice_writer(s: int) -> None:
        for j in range(3):
            write_shard(tmp_path / shard_name(10 * s + j), [make_episode(s)])
            rebuild_manifest(tmp_path, {"slice": s})

    threads = [threading.Thread(target=slice_writer, args=(s,)) for s in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    m = read_manifest(tmp_path)
    assert m["episodes"] == 12 and len(m["shards"]) == 12
