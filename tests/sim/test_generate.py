"""`more sim generate`: determinism, resume, slices, crash safety and bad input."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from more.core.capture import open_capture
from more.core.episode import list_shards, read_manifest, read_shard
from more.core.errors import MoreError
from more.sim.generate import GenerateConfig, generate
from more.tools.cli import main
from tests.sim.conftest import outputs_with_and_without_avx512


def _cfg(out: Path, **kw: object) -> GenerateConfig:
    base: dict[str, object] = dict(
        regime="rigid_np",
        episodes=6,
        out=out,
        seed=3,
        shard_size=2,
        frames=20,
        object_points=64,
        tool_points=16,
        progress=False,
    )
    base.update(kw)
    return GenerateConfig(**base)


def _arrays(folder: Path) -> list[np.ndarray]:
    return [e.object_points for p in list_shards(folder) for e in read_shard(p)]


@pytest.mark.parametrize("backend", ["pybullet", "sapien"])
def test_same_seed_same_arrays(tmp_path: Path, backend: str) -> None:
    generate(_cfg(tmp_path / "a", backend=backend))
    generate(_cfg(tmp_path / "b", backend=backend, workers=2))
    a, b = _arrays(tmp_path / "a"), _arrays(tmp_path / "b")
    assert len(a) == 6 and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    c = _arrays(generate(_cfg(tmp_path / "c", backend=backend, seed=4)).out)
    assert not np.array_equal(a[0], c[0])


def test_fewer_shards_than_workers_says_so_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Two workers and one shard of 2 episodes: one worker has nothing to do, which a
    user asking for two would not guess; a dataset with a shard per worker says nothing."""
    generate(_cfg(tmp_path / "one", episodes=2, workers=2, progress=True))
    err = capsys.readouterr().err
    assert "2 episodes make 1 shard(s) at --shard-size 2, for 2 workers: 1 will" in err
    generate(_cfg(tmp_path / "two", episodes=4, workers=2, progress=True))
    assert "nothing to do" not in capsys.readouterr().err


def test_resume_completes_missing_shards_only(tmp_path: Path) -> None:
    out = tmp_path / "d"
    generate(_cfg(out))
    full = _arrays(out)
    victim = list_shards(out)[1]
    kept = {p.name: p.stat().st_mtime_ns for p in list_shards(out) if p != victim}
    victim.unlink()
    result = generate(_cfg(out))
    assert result.shards_written == [victim.name] and result.shards_skipped == 2
    assert {p.name: p.stat().st_mtime_ns for p in list_shards(out) if p.name != victim.name} == kept
    assert all(np.array_equal(x, y) for x, y in zip(full, _arrays(out), strict=True))
    assert read_manifest(out)["episodes"] == 6


def test_a_folder_begun_on_another_asset_library_is_not_resumed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A rebuilt deformable library draws other shapes from the same seeds: the manifest
    records the library, and a resume on another one is refused before anything runs."""
    from more.core.io import write_json_atomic
    from more.sim import assets as A

    out = tmp_path / "d"
    generate(_cfg(out, episodes=2))
    manifest = read_manifest(out)
    assert manifest["config"]["asset_library"] == A.library_digest()
    victim = list_shards(out)[0]
    victim.unlink()
    # The library as it would be had one more shape failed its checks.
    monkeypatch.setattr(A, "DEFORM_IDS", A.DEFORM_IDS[:-1])
    assert A.library_digest() != manifest["config"]["asset_library"]
    with pytest.raises(MoreError, match=r"begun on another asset library.*deform_library"):
        generate(_cfg(out, episodes=2))
    assert not victim.exists()  # nothing ran
    # A folder begun before datasets recorded their library resumes, and stays unrecorded.
    del manifest["config"]["asset_library"]
    write_json_atomic(out / "manifest.json", manifest)
    generate(_cfg(out, episodes=2))
    assert victim.exists() and "asset_library" not in read_manifest(out)["config"]
    # A node with another library (the driver's matched the folder): its task refuses
    # before drawing anything, naming the node.
    from more.sim.generate import EpisodeSpec, ShardJob, make_shard

    cfg = _cfg(tmp_path / "e", episodes=2)
    job = ShardJob(EpisodeSpec.from_config(cfg), 0, range(2), tmp_path,
                   {**cfg.dataset_config, "asset_library": "0" * 12})  # fmt: skip
    with pytest.raises(MoreError, match=r"has asset library \w+, the dataset 0{12}"):
        make_shard(job, lambda n: None)
    assert not list(tmp_path.glob("shard-*"))


def test_slices_together_make_the_whole_dataset(tmp_path: Path) -> None:
    whole = _arrays(generate(_cfg(tmp_path / "whole")).out)
    for i in range(3):
        generate(_cfg(tmp_path / "sliced", shard=f"{i}/3"))
    assert [p.name for p in list_shards(tmp_path / "sliced")] == [
        "shard-00000.h5",
        "shard-00001.h5",
        "shard-00002.h5",
    ]
    assert all(
        np.array_equal(x, y) for x, y in zip(whole, _arrays(tmp_path / "sliced"), strict=True)
    )
    assert read_manifest(tmp_path / "sliced")["episodes"] == 6


def test_kill_during_generation_then_resume(tmp_path: Path) -> None:
    out = tmp_path / "k"
    cmd = [
        sys.executable,
        "-m",
        "more.tools.cli",
        "sim",
        "generate",
        "--regime",
        "rigid_np",
        "--episodes",
        "40",
        "--out",
        str(out),
        "--seed",
        "3",
        "--shard-size",
        "2",
        "--frames",
        "20",
        "--object-points",
        "64",
        "--tool-points",
        "16",
        "--no-progress",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300  # generous: a loaded machine starts pybullet slowly
    while time.time() < deadline and len(list_shards(out) if out.exists() else []) < 2:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert out.exists(), "the generator wrote nothing within 300 s"
    done = len(list_shards(out))
    assert 2 <= done < 20, done
    for p in list_shards(out):  # every shard under a real name is complete
        assert len(read_shard(p)) == 2
    assert subprocess.run(cmd, capture_output=True).returncode == 0
    assert len(list_shards(out)) == 20
    assert not [p for p in out.iterdir() if ".tmp-" in p.name]
    assert read_manifest(out)["episodes"] == 40


def test_bad_input_is_refused_and_nothing_is_overwritten(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "e"
    generate(_cfg(out, episodes=2))
    before = {p.name: p.read_bytes() for p in list_shards(out)}
    base = ["sim", "generate", "--out", str(out), "--episodes", "2"]
    cases = [
        (["--regime", "deform_np"], "different dataset"),
        (["--regime", "rigid_np", "--seed", "9"], "different dataset"),
        (["--regime", "soft"], "unknown regime"),
        (["--regime", "rigid_np", "--episodes", "-1"], "must be positive"),
        (["--regime", "deform_p", "--backend", "sapien"], "use --backend pybullet"),
        (["--regime", "rigid_np", "--shard", "3/2"], "--shard"),
        (["--regime", "rigid_np", "--split", "holdout"], "unknown split"),
    ]
    for extra, message in cases:
        assert main(base + extra) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
    assert {p.name: p.read_bytes() for p in list_shards(out)} == before
    stranger = tmp_path / "f"
    stranger.mkdir()
    (stranger / "notes.txt").write_text("mine")
    with pytest.raises(MoreError, match="not empty"):
        generate(_cfg(stranger))
    assert (stranger / "notes.txt").read_text() == "mine"


def test_instability_flags_a_folding_body_but_not_rigid_motion_or_a_squeeze() -> None:
    from scipy.spatial.transform import Rotation

    from more.sim.bodies import MIN_RADIUS_RATIO, instability

    rng = np.random.default_rng(0)
    first = rng.normal(scale=0.01, size=(256, 3)) + np.array([0.5, 0.0, 0.06])
    extent0 = float(np.ptp(first, axis=0).max())
    dt = 0.05
    centre = first.mean(0)

    # A rigid tumble of 20 degrees plus a 2 cm slide in one frame keeps the radius.
    R = Rotation.from_rotvec([0.2, 0.3, 0.1]).as_matrix()
    tumbled = (first - centre) @ R.T + centre + np.array([0.02, 0.0, 0.0])
    assert instability(tumbled, first, first, extent0, dt) == ""

    # An honest squeeze of 4 % per frame passes frame by frame ...
    before = first
    for k in range(1, 12):
        now = centre + (first - centre) * (1 - 0.04 * k)
        reason = instability(now, before, first, extent0, dt)
        if 1 - 0.04 * k >= MIN_RADIUS_RATIO:
            assert reason == "", k
        else:  # ... until the body is squeezed to under 0.6 of its radius.
            assert reason == "collapsed", k
        before = now

    # Folding in by a third within one frame, as pybullet's FEM sometimes does.
    folded = centre + (first - centre) * 0.66
    assert instability(folded, first, first, extent0, dt) == "collapsed"
    # A rebound out of a fold is caught too.
    assert instability(first, folded, first, extent0, dt) == "collapsed"


def test_generate_and_render_rig_refuse_each_others_folders(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from more.core.folders import MARKER_NAME, folder_kind

    data, cap = tmp_path / "data", tmp_path / "cap"
    generate(_cfg(data, episodes=1))
    assert folder_kind(data) == "dataset" and (data / MARKER_NAME).is_file()
    render = ["sim", "render-rig", "--scene", "board", "--cameras", "1", "--poses", "1",
              "--resolution", "848x480", "--no-progress"]  # fmt: skip
    assert main([*render, "--out", str(cap)]) == 0
    assert folder_kind(cap) == "capture"
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    capsys.readouterr()
    assert main([*render, "--out", str(data)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "episode dataset" in err[0] and "camera capture" in err[0], err
    argv = ["sim", "generate", "--regime", "rigid_np", "--episodes", "1", "--out", str(cap)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "camera capture" in err[0] and "episode dataset" in err[0], err
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
    # A resume adds frames only with the settings the capture was rendered with: another
    # scene or render option would mix two captures in one folder (it did; the truth file
    # of one scene then described the other's frames).
    more = [a if a != "1" or k != 7 else "2" for k, a in enumerate(render)]
    assert more[6:8] == ["--poses", "2"]
    for other in (["--scene", "object"], ["--supersample", "3"], ["--no-holes"]):
        changed = [*more, *other] if other[0] != "--scene" else [*more[:3], "object", *more[4:]]
        capsys.readouterr()
        assert main([*changed, "--out", str(cap)]) == 2
        assert "rendered with other settings" in capsys.readouterr().err
    assert main([*more, "--out", str(cap)]) == 0  # the same settings: one frame more
    assert len(open_capture(cap).frames) == 2


_EPISODE_DIGESTS = """
import hashlib, sys
import numpy as np
from more.sim import generate as G
for arg in sys.argv[1:]:
    regime, seed, split, index = arg.split(":")
    spec = G.EpisodeSpec(regime, "pybullet", int(seed), 24, 512, 100, 20.0, split)
    ep = G.simulate_episode(spec, int(index))
    h = hashlib.sha256()
    for name in ("object_points", "tool_points", "tool_poses"):
        h.update(np.ascontiguousarray(getattr(ep, name, None)).tobytes())
    print(arg, type(ep).__name__, h.hexdigest())
"""


@pytest.mark.slow  # two interpreters, four episodes each, about 20 s
def test_episodes_do_not_depend_on_numpys_cpu_kernels() -> None:
    # numpy's AVX512 exp, log, atan2 and acos differ from the C library's in the last
    # bit even on scalars (the soft body's Young's modulus, a push's yaw); the FEM turned
    # that into other episodes. With those kernels off, the episodes must be bit for bit
    # the same. Episode 0 of the deform_np test draw below differed before the fix; on a
    # CPU without AVX512 both runs take the same path.
    cases = ["deform_np:3:test:0", "deform_np:3:test:5", "deform_p:2:all:1", "rigid_np:1:all:3"]
    on, off = outputs_with_and_without_avx512(_EPISODE_DIGESTS, cases)
    assert on.count(" Episode ") == len(cases), on
    assert on == off


def test_an_object_whose_mesh_does_not_load_is_a_discard() -> None:
    """pybullet_data's random_urdfs/168 is all NaN vertices: an episode that draws it is
    left out (``unusable_asset``) and the next attempt runs; it raised, and stopped the
    run at the same shard on every rerun (seed 2 draws it at episode 576)."""
    from more.sim.generate import EpisodeSpec, _draw, episode_rng, simulate_with_retries

    spec = EpisodeSpec("rigid_np", "pybullet", 2, 24, 64, 20, 20.0, "all")

    def drawn(i: int) -> str:
        return _draw(spec, episode_rng(2, "rigid_np", i, 0)[0]).object_id

    index = next(i for i in range(2000) if drawn(i) == "rigid/rand_168")
    assert index == 576
    episode, discards = simulate_with_retries(spec, index)
    assert [(d.attempt, d.reason, d.object_id) for d in discards][:1] == [
        (0, "unusable_asset", "rigid/rand_168")
    ]
    assert episode is not None and episode.object_id != "rigid/rand_168"
