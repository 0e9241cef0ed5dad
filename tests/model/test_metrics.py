"""Evaluation: metrics against independent computations, the heuristic on analytic motion,
and the out.json schema."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from more.core.episode import Episode, read_shard, rebuild_manifest, shard_name, write_shard
from more.core.errors import MoreError
from more.model.checkpoint import load_model
from more.model.data import episode_windows
from more.model.metrics import EvalConfig, run_eval, step_metrics
from more.model.train import TrainConfig, train
from tests.model.conftest import M, N, synth_episode


def test_step_metrics_match_independent_computations() -> None:
    rng = np.random.default_rng(0)
    target = rng.normal(size=(2, N, 3)) * 0.05
    pred = target + rng.normal(size=(2, N, 3)) * 0.002
    m = step_metrics(torch.tensor(pred), torch.tensor(target), torch.tensor(target), "deform_np")
    rmse = np.sqrt(((pred - target) ** 2).sum(-1).mean(-1))
    assert np.allclose(m["rmse"].numpy(), rmse)
    for b in range(2):  # Chamfer (squared) against scipy's KD-tree
        d_ab = cKDTree(target[b]).query(pred[b])[0]
        d_ba = cKDTree(pred[b]).query(target[b])[0]
        assert math.isclose(float(m["cd"][b]), (d_ab**2).mean() + (d_ba**2).mean(), rel_tol=1e-9)
    assert "laplacian" in m and "rigidity" not in m
    # Rigidity: zero for a rotated copy, positive for a bent one.
    c, s = np.cos(0.3), np.sin(0.3)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    cur = torch.tensor(target)
    turned = torch.tensor(target @ rot.T + 0.01)
    assert float(step_metrics(turned, turned, cur, "rigid_np")["rigidity"].max()) < 1e-12
    bent = turned.clone()
    bent[:, :10] += 0.01
    assert float(step_metrics(bent, turned, cur, "rigid_np")["rigidity"].min()) > 1e-3


def _episodes() -> list[Episode]:
    # Test-split episodes where the object moves exactly with the tool from frame 0.
    eps = [synth_episode("rigid_np", k, "test", turn=0.0, contact=0) for k in range(3)]
    eps += [synth_episode("deform_np", 10 + k, "test") for k in range(2)]
    eps += [synth_episode("rigid_np", 20 + k, "train") for k in range(4)]
    eps += [synth_episode("deform_p", 30 + k, "train") for k in range(4)]
    return eps


def _analytic_dataset(root: Path) -> Path:
    write_shard(root / shard_name(0), _episodes())
    rebuild_manifest(root, {"synthetic": True})
    return root


def test_eval_schema_and_heuristic_exact_on_analytic_motion(tmp_path: Path) -> None:
    data = _analytic_dataset(tmp_path / "data")
    run = tmp_path / "run"
    common = dict(object_points=N, tool_points=M, workers=0, progress=False, batch_size=4)
    train(TrainConfig(data=data, out=run, steps=4, checkpoint_every=4, **common))
    out = tmp_path / "eval" / "out.json"
    cfg = EvalConfig(ckpt=[str(run), "heuristic"], data=data, json=out, progress=False)
    res, md = run_eval(cfg)
    on_disk = json.loads(out.read_text())
    assert on_disk["split"] == "test" and on_disk["episodes"] == 5
    assert set(on_disk["methods"]) == {"more", "heuristic"}
    for method in on_disk["methods"].values():
        assert set(method) == {"rigid_np", "deform_np"}
        for regime, vals in method.items():
            assert set(vals) == {"rmse", "cd", "rigidity", "laplacian"}
            assert (vals["rigidity"] is None) == (regime != "rigid_np")
            assert (vals["laplacian"] is None) == (regime == "rigid_np")
    assert set(on_disk["gate_accuracy"]) == {"rigid_np", "deform_np"}
    # The heuristic is the truth on these rigid episodes: every point follows the tool.
    h = on_disk["methods"]["heuristic"]["rigid_np"]
    assert h["rmse"] < 1e-6 and h["rigidity"] < 1e-6
    assert on_disk["long"]["heuristic"]["rigid_np"]["rmse"] < 1e-5
    assert "heuristic" not in on_disk["gate_accuracy_by_method"]
    # The learned model's long-horizon RMSE, rolled out here in a plain loop (the first
    # `history` frames given, then its own predictions fed back; the tool's true frames),
    # against the table: feeding the true frames back instead passed every check above.
    model, mcfg, _ = load_model(run)
    h = mcfg.history
    test_eps = [e for e in _episodes() if e.info["object_split"] == "test"]
    for regime in ("rigid_np", "deform_np"):
        errs = []
        for e in (e for e in test_eps if e.regime == regime):
            obj, tool = torch.from_numpy(e.object_points), torch.from_numpy(e.tool_points)
            hist = obj[:h]
            for k in range(h, len(obj)):
                with torch.no_grad():
                    nxt = model(hist[None], tool[k - h : k + 1][None]).next[0]
                errs.append(float(((nxt.double() - obj[k].double()) ** 2).sum(-1).mean().sqrt()))
                hist = torch.cat([hist[1:], nxt[None]])
        got = on_disk["long"]["more"][regime]["rmse"]
        assert got == pytest.approx(float(np.mean(errs)), rel=1e-5), regime
    assert "## rigid_np" in md and out.with_suffix(".md").is_file()
    png = out.with_name("out_steps.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    curve = res["per_step"]["heuristic"]["deform_np"]["rmse"]
    assert len(curve) == 16 - 8  # frames - history
    # Three runs of one method, two in folders of one name: a row each, each its own
    # numbers (the two "run"s shared a row, their sums added).
    for k in (2, 3):
        shutil.copytree(run, tmp_path / f"copy{k}" / "run")
    three = [str(run), str(tmp_path / "copy2" / "run"), str(tmp_path / "copy3" / "run")]
    many, _ = run_eval(EvalConfig(ckpt=three, data=data, progress=False))
    assert list(many["methods"]) == ["more", "more@run", "more@run#2"]
    rows = list(many["methods"].values())
    assert rows[0] == rows[1] == rows[2] == on_disk["methods"]["more"]


def test_eval_reports_the_implicit_routers_mixture_weights(tmp_path: Path) -> None:
    data = _analytic_dataset(tmp_path / "data")
    run = tmp_path / "router"
    common = dict(object_points=N, tool_points=M, workers=0, progress=False, batch_size=4)
    train(TrainConfig(data=data, out=run, method="implicit-router", steps=2, **common))
    res, md = run_eval(EvalConfig(ckpt=[str(run)], data=data, progress=False, batch_episodes=2))
    mix = res["mixture_by_method"]["implicit-router"]
    assert set(mix) == {"rigid_np", "deform_np"} and res["gate_accuracy_by_method"] == {}
    # The same weights recomputed here, window by window, from the model's own logits.
    model, cfg, _ = load_model(run)
    for regime, got in mix.items():
        eps = [e for e in read_shard(data / shard_name(0)) if e.regime == regime]
        eps = [e for e in eps if e.info["object_split"] == "test"]
        w = [episode_windows(e, cfg, cfg.horizon) for e in eps]
        oh = torch.from_numpy(np.concatenate([x["obj_hist"] for x in w]))
        ts = torch.from_numpy(np.concatenate([x["tool_seq"] for x in w]))
        with torch.no_grad():
            p = model(oh, ts[:, : cfg.history + 1]).logits.double().softmax(-1)
        own = p[:, cfg.experts.index(regime)]
        assert math.isclose(got["largest"], float(p.max(-1).values.mean()), rel_tol=1e-6)
        assert math.isclose(got["own_regime"], float(own.mean()), rel_tol=1e-6)
        # The largest of three weights summing to 1 is at least 1/3 and at least the own.
        assert got["own_regime"] <= got["largest"] + 1e-12 and got["largest"] >= 1 / 3 - 1e-12
    assert "implicit-router mixes its experts by weights whose largest is" in md


def test_eval_bad_input(tmp_path: Path) -> None:
    data = _analytic_dataset(tmp_path / "data")
    with pytest.raises(MoreError, match="not a run folder"):
        run_eval(EvalConfig(ckpt=[str(tmp_path / "nope")], data=data, progress=False))
    with pytest.raises(MoreError, match="val split is empty"):
        run_eval(EvalConfig(ckpt=["heuristic"], data=data, split="val", progress=False))
