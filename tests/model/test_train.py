"""Training: it learns, resumes bit for bit, refuses bad input, and DDP matches one process."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from more.core.episode import list_shards
from more.core.errors import MoreError
from more.model import checkpoint as C
from more.model.data import Batch, ShardStream, scan
from more.model.train import Objective, TrainConfig, lr_at, noisy, train, train_step
from more.model.world_model import WorldModel, build_model
from tests.model.conftest import M, N, small_config, write_dataset

pytestmark = pytest.mark.timeout(600)


def _cfg(data: Path, out: Path, **over: object) -> TrainConfig:
    base: dict[str, object] = dict(
        data=data,
        out=out,
        config="tiny",
        object_points=N,
        tool_points=M,
        steps=6,
        batch_size=4,
        workers=0,
        log_every=1,
        val_every=3,
        checkpoint_every=3,
        lr_warmup=2,
        progress=False,
    )
    base.update(over)
    return TrainConfig(**base)


def test_a_fixed_batch_is_learned(synth_data: Path) -> None:
    cfg = _cfg(synth_data, Path("unused"), lr=3e-3)
    mcfg = cfg.model_config()
    refs = scan(synth_data, "train", mcfg)
    batch = next(iter(ShardStream(refs, mcfg, 12, seed=0)))
    assert isinstance(batch, Batch)
    torch.manual_seed(0)
    model = build_model(mcfg)
    assert isinstance(model, WorldModel)
    objective = Objective(model, cfg)
    optim = torch.optim.AdamW(model.parameters(), lr=cfg.lr)
    params = list(model.parameters())
    first = train_step(objective, optim, params, batch, cfg.lr, True, cfg.clip)
    for _ in range(60):
        last = train_step(objective, optim, params, batch, cfg.lr, True, cfg.clip)
    assert float(last[1]) < 0.3 * float(first[1]), (first, last)  # MSE falls by > 3x
    assert float(last[2]) < 0.5 * float(first[2])  # the gate learns the labels


@pytest.mark.parametrize("noise", [0.0, 1e-3])
def test_resume_is_bit_for_bit(synth_data: Path, tmp_path: Path, noise: float) -> None:
    straight = train(_cfg(synth_data, tmp_path / "straight", history_noise_m=noise))
    assert straight.steps == 6
    # A crash after the step-3 checkpoint: the same run, its later checkpoint gone.
    train(_cfg(synth_data, tmp_path / "cut", history_noise_m=noise))
    ckpts = tmp_path / "cut/checkpoints"
    shutil.rmtree(ckpts / "step-00000006")
    (ckpts / "latest.json").write_text(json.dumps({"step": 3, "dir": "step-00000003"}))
    resumed = train(_cfg(synth_data, tmp_path / "cut", steps=6, resume=True, history_noise_m=noise))
    a = load_file(str(tmp_path / "straight/checkpoints/step-00000006/model.safetensors"))
    b = load_file(str(tmp_path / "cut/checkpoints/step-00000006/model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    oa = load_file(str(tmp_path / "straight/checkpoints/step-00000006/optim.safetensors"))
    ob = load_file(str(tmp_path / "cut/checkpoints/step-00000006/optim.safetensors"))
    assert all(torch.equal(oa[k], ob[k]) for k in oa)
    assert resumed.final_loss == straight.final_loss
    rows = list(csv.DictReader(open(tmp_path / "cut/metrics.csv")))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5, 6]
    assert list((tmp_path / "cut/tb").glob("events.out.tfevents.*"))
    assert json.loads((tmp_path / "cut/config.json").read_text())["model"]["object_points"] == N


def test_validation_data_problems_are_said(
    synth_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """More val batches than the val split has windows: said once (its windows are seen
    several times); a val episode with NaN points is refused like a training one (it was
    dropped without a word)."""
    from more.core.episode import read_shard

    # The synthetic val split: 6 episodes of 16 frames, 36 windows; 10 batches of 4 want 40.
    train(_cfg(synth_data, tmp_path / "r", steps=1, val_batches=10, checkpoint_every=1))
    assert "note: the val split holds 36 window(s)" in capsys.readouterr().out
    bad = tmp_path / "bad"
    shutil.copytree(synth_data, bad)
    shard = next(s for s in sorted(bad.glob("*/shard-*.h5"))
                 if any(e.info.get("object_split") == "val" for e in read_shard(s)))  # fmt: skip
    k = next(i for i, e in enumerate(read_shard(shard)) if e.info.get("object_split") == "val")
    with h5py.File(shard, "r+") as f:  # a shard damaged after it was written (checked then)
        f[f"episodes/{k:06d}/object_points"][2, 5] = np.nan
    with pytest.raises(MoreError, match=r"val split: .*NaN"):
        train(_cfg(bad, tmp_path / "r2", steps=1, checkpoint_every=1))


def test_validation_runs_every_val_every_steps(synth_data: Path, tmp_path: Path) -> None:
    """--val-every is kept off the log steps too (it ran only where a log step fell on it:
    log 4, val 3 validated at 12, 24, ...)."""
    train(_cfg(synth_data, tmp_path / "r", steps=7, log_every=4, val_every=3, checkpoint_every=7))
    rows = list(csv.DictReader(open(tmp_path / "r/metrics.csv")))
    assert [int(r["step"]) for r in rows] == [3, 4, 6, 7]
    assert [bool(r["val_mse_cm2"]) for r in rows] == [True, False, True, True]


def test_two_stage_schedule_and_lr(synth_data: Path, tmp_path: Path) -> None:
    train(_cfg(synth_data, tmp_path / "r", steps=10, warmup_fraction=0.3, checkpoint_every=10))
    stages = [r["stage"] for r in csv.DictReader(open(tmp_path / "r/metrics.csv"))]
    assert stages == ["warm"] * 3 + ["joint"] * 7
    cfg = _cfg(synth_data, tmp_path, steps=100, lr=1e-3, lr_warmup=10, lr_final_ratio=0.1)
    assert lr_at(0, cfg) == pytest.approx(1e-4)
    assert lr_at(9, cfg) == pytest.approx(1e-3)
    assert lr_at(100, cfg) == pytest.approx(1e-4)
    assert lr_at(10, cfg) > lr_at(50, cfg) > lr_at(99, cfg)


def test_crash_mid_checkpoint_keeps_the_previous_one(
    synth_data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A crash while step 6's checkpoint is written (its files written, the rename not
    done): step 3's stays the newest, loads, and a resume redoes steps 4-6."""
    train(_cfg(synth_data, tmp_path / "r", steps=3))
    real_replace = C.os.replace

    def crash(src: object, dst: object) -> None:
        if "step-00000006" in str(dst):
            raise KeyboardInterrupt  # the power goes, say
        real_replace(src, dst)

    monkeypatch.setattr(C.os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(synth_data, tmp_path / "r", steps=6, resume=True))
    monkeypatch.undo()
    left = list((tmp_path / "r/checkpoints").glob("step-00000006*"))
    assert left and all(".tmp-" in p.name for p in left)  # half-done, under its temporary name
    step, folder = C.latest(tmp_path / "r") or (None, None)
    assert step == 3 and folder is not None and folder.name == "step-00000003"
    _, cfg, s = C.load_model(tmp_path / "r")
    assert s == 3 and cfg.object_points == N
    assert train(_cfg(synth_data, tmp_path / "r", steps=6, resume=True)).steps == 6
    assert (C.latest(tmp_path / "r") or (0, None))[0] == 6
    assert not list((tmp_path / "r/checkpoints").glob("*.tmp-*"))  # the leftover cleared


def test_a_resume_on_other_data_or_ranks_is_refused(synth_data: Path, tmp_path: Path) -> None:
    """--data may move (a path on another machine: the same manifests), but a resume on
    other data (it trained on, and skipped the batches of, another dataset, and the
    provenance named the first) or under another number of ranks is refused in one line,
    before anything is written."""
    from tests.model.conftest import write_dataset

    train(_cfg(synth_data, tmp_path / "r", steps=2))
    moved = tmp_path / "moved"
    shutil.copytree(synth_data, moved)
    assert train(_cfg(moved, tmp_path / "r", steps=3, resume=True)).steps == 3
    other = write_dataset(tmp_path / "other", per_regime=8)
    with pytest.raises(MoreError, match="trained on other data than"):
        train(_cfg(other, tmp_path / "r", steps=4, resume=True))
    state = tmp_path / "r" / "checkpoints" / "step-00000003" / "state.json"
    saved = json.loads(state.read_text())
    state.write_text(json.dumps({**saved, "world": 2}))  # as torchrun with 2 ranks wrote it
    with pytest.raises(MoreError, match="trained on 2 rank"):
        train(_cfg(synth_data, tmp_path / "r", steps=4, resume=True))
    assert C.latest(tmp_path / "r") == (3, state.parent)  # nothing trained, nothing written


def test_refuses_overwrite_and_foreign_configs(synth_data: Path, tmp_path: Path) -> None:
    train(_cfg(synth_data, tmp_path / "r", steps=3))
    with pytest.raises(MoreError, match="already holds a run"):
        train(_cfg(synth_data, tmp_path / "r", steps=3))
    with pytest.raises(MoreError, match="another config"):
        train(_cfg(synth_data, tmp_path / "r", steps=6, method="single-expert", resume=True))
    with pytest.raises(MoreError, match="nothing to resume"):
        train(_cfg(synth_data, tmp_path / "new", resume=True))
    # Weights from one config do not load into another, and the error names keys.
    other = build_model(small_config("single-expert"))
    latest = C.latest(tmp_path / "r")
    assert latest is not None
    with pytest.raises(MoreError, match=r"do not fit config tiny .*unexpected .*another config"):
        C.load_weights(other, latest[1] / "model.safetensors", "tiny")


def test_bad_datasets_get_one_line(synth_data: Path, tmp_path: Path) -> None:
    with pytest.raises(MoreError, match=r"object / .* tool points, but config tiny expects 512"):
        train(_cfg(synth_data, tmp_path / "a", object_points=None, tool_points=None))
    only_train = write_dataset(tmp_path / "only_train", per_regime=4, splits=("train",))
    with pytest.raises(MoreError, match="the test split is empty"):
        scan(only_train, "test", small_config())
    # NaN inside one episode: the run stops and names that episode.
    bad = write_dataset(tmp_path / "nan", per_regime=4, splits=("train",))
    shard = list_shards(bad / "deform_np")[0]
    with h5py.File(shard, "r+") as f:
        ds = f["episodes/000002/object_points"]
        arr = ds[()]
        arr[5, 7, 1] = np.nan
        ds[...] = arr
    with pytest.raises(MoreError, match=r"episode 2 .* NaN/inf value\(s\) in object_points"):
        train(_cfg(bad, tmp_path / "b", steps=20, batch_size=2))


def test_heuristic_run_needs_no_training(synth_data: Path, tmp_path: Path) -> None:
    result = train(_cfg(synth_data, tmp_path / "h", method="heuristic"))
    assert result.steps == 0
    model, cfg, _ = C.load_model(tmp_path / "h")
    assert cfg.method == "heuristic" and not list(model.parameters())


@pytest.mark.slow
def test_torchrun_two_cpu_ranks_match_one_process(tmp_path: Path) -> None:
    data = write_dataset(tmp_path / "data", per_regime=8, shard_size=2)
    out = tmp_path / "ddp"
    steps, batch = 3, 8
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
        "-m", "more.tools.cli", "train", "--data", str(data), "--out", str(out),
        "--object-points", str(N), "--tool-points", str(M), "--steps", str(steps),
        "--batch-size", str(batch), "--workers", "0", "--log-every", "1",
        "--checkpoint-every", str(steps), "--lr-warmup", "1", "--threads", "1",
        "--no-progress",
    ]  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    digests = [json.loads((out / f"ranks/rank-{r}.json").read_text()) for r in (0, 1)]
    assert digests[0]["sha256"] == digests[1]["sha256"], "the replicas diverged"
    ddp_losses = [float(r["loss"]) for r in csv.DictReader(open(out / "metrics.csv"))]

    # One process, same seed, same global batches: rank 0's and rank 1's halves together.
    cfg = _cfg(data, tmp_path / "unused", steps=steps, batch_size=batch, lr_warmup=1)
    mcfg = cfg.model_config()
    refs = scan(data, "train", mcfg)
    halves = [iter(ShardStream(refs, mcfg, batch // 2, cfg.seed, r, 2)) for r in (0, 1)]
    torch.manual_seed(cfg.seed)
    model = build_model(mcfg)
    assert isinstance(model, WorldModel)
    objective = Objective(model, cfg)
    params = list(model.parameters())
    optim = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    warm = round(cfg.warmup_fraction * steps)
    single = []
    for step in range(steps):
        parts = [next(h) for h in halves]
        assert all(isinstance(p, Batch) for p in parts)
        b = Batch(*(torch.cat(xs) for xs in zip(*parts, strict=True)))
        stats = train_step(objective, optim, params, b, lr_at(step, cfg), step < warm, cfg.clip)
        single.append(float(stats[0]))
    # Stated tolerance: 1e-4 relative (float32 reductions in a different order).
    assert np.allclose(ddp_losses, single, rtol=1e-4), (ddp_losses, single)
    # Weights: Adam divides by sqrt(v), so an entry whose gradient is ~0 can step by up to
    # lr either way on a rounding difference. Bound: no entry off by more than 2 lr per step,
    # and 99% of entries agree to 1e-5 (most entries have real gradients).
    final = load_file(str(out / f"checkpoints/step-{steps:08d}/model.safetensors"))
    diffs = torch.cat([(final[k] - v).abs().flatten() for k, v in model.state_dict().items()])
    assert float(diffs.max()) <= 2 * cfg.lr * steps, float(diffs.max())
    assert float((diffs > 1e-5).float().mean()) < 0.01, float((diffs > 1e-5).float().mean())


def test_tracking_noise_is_a_new_smooth_field_in_every_frame() -> None:
    """The field's RMS length is the one asked; two frames of it on a still rigid cloud
    leave the rigid-fit residual of two independent fields (RMS r * sqrt 2, less the
    little a rigid motion absorbs); and neighbouring points move alike."""
    from more.model.experts import step_rigidity_error
    from more.model.train import tracking_noise

    torch.manual_seed(0)
    cloud = torch.randn(512, 3, dtype=torch.float64) * torch.tensor([0.04, 0.03, 0.02])
    still = cloud.expand(4, 8, 512, 3).clone()
    noise = tracking_noise(still, 5e-4)
    assert noise.dtype == still.dtype and noise.shape == still.shape
    assert float(noise.square().sum(-1).mean().sqrt()) == pytest.approx(5e-4, rel=1e-6)
    each = tracking_noise(still, torch.tensor([0.0, 1e-4, 2e-4, 3e-4]))
    lengths = each.square().sum(-1).mean(dim=(1, 2)).sqrt()
    assert torch.allclose(lengths, torch.tensor([0.0, 1e-4, 2e-4, 3e-4], dtype=torch.float64))
    residual = step_rigidity_error(still + noise)  # (4, 7), metres
    assert 0.8 * 5e-4 * 2**0.5 < float(residual.mean()) < 5e-4 * 2**0.5
    assert float(step_rigidity_error(still).max()) < 1e-9
    nearest = torch.cdist(cloud, cloud).topk(2, largest=False).indices[:, 1]
    near = (noise - noise[:, :, nearest]).norm(dim=-1).mean()
    far = (noise - noise[:, :, torch.randperm(512)]).norm(dim=-1).mean()
    assert float(near) < 0.5 * float(far)


def test_a_run_from_before_an_option_resumes_with_it_off(synth_data: Path, tmp_path: Path) -> None:
    """config.json written before --history-noise-m existed: --resume continues it (the
    option reads as off), and asking for the option on it is refused."""
    train(_cfg(synth_data, tmp_path / "r", steps=3))
    path = tmp_path / "r/config.json"
    stored = json.loads(path.read_text())
    del stored["train"]["history_noise_m"]
    path.write_text(json.dumps(stored))
    assert train(_cfg(synth_data, tmp_path / "r", steps=6, resume=True)).steps == 6
    with pytest.raises(MoreError, match="history_noise_m"):
        train(_cfg(synth_data, tmp_path / "r", steps=9, resume=True, history_noise_m=1e-3))


def test_history_noise_is_in_the_histories_only_and_drawn_per_step(synth_data: Path) -> None:
    cfg = _cfg(synth_data, Path("unused"), history_noise_m=1e-3)
    mcfg = cfg.model_config()
    batch = next(iter(ShardStream(scan(synth_data, "train", mcfg), mcfg, 4, seed=0)))
    assert isinstance(batch, Batch)
    a, again, other = noisy(batch, cfg, 5, 0), noisy(batch, cfg, 5, 0), noisy(batch, cfg, 6, 0)
    assert torch.equal(a.obj_hist, again.obj_hist)  # the same step draws the same
    assert not torch.equal(a.obj_hist, other.obj_hist)
    assert not torch.equal(a.obj_hist, noisy(batch, cfg, 5, 1).obj_hist)  # another rank
    rms = (a.obj_hist - batch.obj_hist).square().sum(-1).mean(dim=(1, 2)).sqrt()
    assert float(rms.min()) > 0 and float(rms.max()) <= 1e-3 * (1 + 1e-5)
    assert len(set(rms.tolist())) == len(rms)  # drawn per window
    assert torch.equal(a.target, batch.target) and torch.equal(a.tool_seq, batch.tool_seq)
    off = _cfg(synth_data, Path("unused"))
    assert noisy(batch, off, 5, 0) is batch


def test_a_longer_resume_keeps_the_first_runs_warm_up(synth_data: Path, tmp_path: Path) -> None:
    """Started for 4 steps (label routing for 2), resumed to 10: the warm-up stays 2 steps
    (recomputed from the new --steps it was 5, and steps 5 went back to label routing
    after joint fine-tuning)."""
    train(_cfg(synth_data, tmp_path / "r", steps=4, warmup_fraction=0.5, checkpoint_every=4))
    train(_cfg(synth_data, tmp_path / "r", steps=10, warmup_fraction=0.5, checkpoint_every=5,
               resume=True))  # fmt: skip
    stages = [r["stage"] for r in csv.DictReader(open(tmp_path / "r/metrics.csv"))]
    assert stages == ["warm"] * 2 + ["joint"] * 8


def test_a_resume_may_spell_the_run_folder_otherwise(synth_data: Path, tmp_path: Path) -> None:
    train(_cfg(synth_data, tmp_path / "r", steps=2))
    (tmp_path / "elsewhere").mkdir()
    other = tmp_path / "elsewhere" / ".." / "r"  # another spelling (or a moved folder)
    assert train(_cfg(synth_data, other, steps=3, resume=True)).steps == 3


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_a_crashed_writers_leftover_checkpoint_is_cleared(synth_data: Path, tmp_path: Path) -> None:
    """A checkpoint folder half-written by a process that died (another pid than this
    one's) is removed when the run resumes; it was kept for good, a whole copy of the
    weights and the optimiser each time."""
    from more.core.io import _HOST, TMP_MARK

    train(_cfg(synth_data, tmp_path / "r", steps=3))
    dead = _dead_pid()
    half = tmp_path / "r" / "checkpoints" / f"step-00000006{TMP_MARK}{_HOST}-{dead}"
    half.mkdir()
    (half / "model.safetensors").write_bytes(b"half")
    rank_file = tmp_path / "r" / "ranks" / f"rank-1.json{TMP_MARK}{_HOST}-{dead}"
    rank_file.parent.mkdir(exist_ok=True)
    rank_file.write_text("{")
    train(_cfg(synth_data, tmp_path / "r", steps=6, resume=True))
    assert not half.exists() and not rank_file.exists()


def test_a_damaged_optimiser_state_gets_one_line(synth_data: Path, tmp_path: Path) -> None:
    """A resume continues AdamW's moments: a checkpoint saved with them that lost them
    is refused (it restarted the optimiser fresh without a word), and a truncated file
    gets one line (it was safetensors' traceback)."""
    train(_cfg(synth_data, tmp_path / "r", steps=3))
    optim = tmp_path / "r" / "checkpoints" / "step-00000003" / "optim.safetensors"
    good = optim.read_bytes()
    optim.write_bytes(good[: len(good) // 2])
    with pytest.raises(MoreError, match="not a safetensors file"):
        train(_cfg(synth_data, tmp_path / "r", steps=6, resume=True))
    optim.unlink()
    with pytest.raises(MoreError, match="missing, but the checkpoint was saved with its optim"):
        train(_cfg(synth_data, tmp_path / "r", steps=6, resume=True))
    optim.write_bytes(good)
    assert train(_cfg(synth_data, tmp_path / "r", steps=6, resume=True)).steps == 6


def test_a_row_cut_by_a_crash_is_dropped_and_the_checkpoint_row_kept(
    synth_data: Path, tmp_path: Path
) -> None:
    """metrics.csv: a row cut by a crash after its first digit (``1`` of ``12,joint,...``)
    is dropped on resume (it was kept as step 1); TensorBoard keeps the row of the checkpoint's own
    step (its purge dropped it, and the resumed run never logs it again)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    train(_cfg(synth_data, tmp_path / "r", steps=3, checkpoint_every=3))
    with open(tmp_path / "r/metrics.csv", "a") as fh:
        fh.write("1")  # cut mid-row
    train(_cfg(synth_data, tmp_path / "r", steps=5, checkpoint_every=5, resume=True))
    rows = list(csv.DictReader(open(tmp_path / "r/metrics.csv")))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5]
    acc = EventAccumulator(str(tmp_path / "r/tb"))
    acc.Reload()
    tag = next(t for t in acc.Tags()["scalars"] if "loss" in t)
    assert sorted({e.step for e in acc.Scalars(tag)}) == [1, 2, 3, 4, 5]


def test_history_noise_is_refused_over_more_ranks_than_its_seeds_keep_apart(
    synth_data: Path,
) -> None:
    """noisy()'s seed gives the rank 8 bits: rank 256 at step s drew rank 0's noise of
    step s xor 1 (checked here on the noise itself), so such a run is refused."""
    from more.model.train import NOISE_RANKS, check_noise_ranks

    cfg = _cfg(synth_data, Path("unused"), history_noise_m=1e-3)
    mcfg = cfg.model_config()
    batch = next(iter(ShardStream(scan(synth_data, "train", mcfg), mcfg, 4, seed=0)))
    assert isinstance(batch, Batch)
    same = noisy(batch, cfg, 5, NOISE_RANKS).obj_hist
    assert torch.equal(same, noisy(batch, cfg, 4, 0).obj_hist)  # the collision (5 xor 1)
    check_noise_ranks(cfg, NOISE_RANKS)
    with pytest.raises(MoreError, match="at most 256 ranks"):
        check_noise_ranks(cfg, NOISE_RANKS + 1)
    check_noise_ranks(_cfg(synth_data, Path("unused")), 10_000)  # no noise, no limit


def test_fewer_shards_than_loader_processes_are_said(synth_data: Path) -> None:
    """Each loader process streams whole shards: with fewer shards than processes the
    extra ones ended without a word (the run slower than --workers asked)."""
    from more.model.train import loader_notes

    cfg = _cfg(synth_data, Path("unused"))
    refs = scan(synth_data, "train", cfg.model_config())
    shards = len({r.shard for r in refs})
    assert loader_notes(_cfg(synth_data, Path("unused"), workers=shards), refs, 1) == []
    notes = loader_notes(_cfg(synth_data, Path("unused"), workers=shards), refs, 2)
    assert len(notes) == 1 and f"{shards} shard(s) for {2 * shards} loader" in notes[0]
    mixed = _cfg(synth_data, Path("unused"), mix="rigid_np=1,deform_p=1", workers=2)
    per = [len({r.shard for r in refs if (synth_data / n) in r.shard.parents})
           for n in ("rigid_np", "deform_p")]  # fmt: skip
    got = loader_notes(mixed, refs, max(per) // 2 + 1)
    assert len(got) == 2 and all(line.startswith("note: --mix ") for line in got)


def test_a_fine_tune_resumes_after_its_base_is_gone(synth_data: Path, tmp_path: Path) -> None:
    """--init only seeds step 0: a resume (the base run deleted, or on another machine)
    continues from its checkpoint; a fresh start still needs the base."""
    train(_cfg(synth_data, tmp_path / "base", steps=2))
    train(_cfg(synth_data, tmp_path / "tuned", steps=3, init=str(tmp_path / "base")))
    shutil.rmtree(tmp_path / "base")
    again = _cfg(synth_data, tmp_path / "tuned", steps=6, resume=True, init=str(tmp_path / "base"))
    assert train(again).steps == 6
    with pytest.raises(MoreError, match="not a run folder"):
        _cfg(synth_data, tmp_path / "fresh", init=str(tmp_path / "base"))
