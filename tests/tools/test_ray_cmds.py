"""`more run --ray local` and `more eval --ray local` give what the local commands give."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
import torch

from more.model.train import TrainConfig, train
from more.tools.cli import main
from tests.model.conftest import M, N, write_dataset
from tests.ray_local import ray_local

__all__ = ["ray_local"]

FAST = ["--task", "push-box", "--baseline", "oracle", "--trials", "4", "--max-steps", "1",
        "--probes", "1", "--mpc.contacts", "4", "--mpc.directions", "1",
        "--no-progress"]  # fmt: skip


def _trials(out: Path) -> dict[str, Any]:
    folder = out / "push-box" / "oracle"
    got: dict[str, Any] = {}
    for p in sorted(folder.glob("trial_*.json")):
        with h5py.File(p.with_suffix(".h5")) as f:
            frames = f["frames/object_points"][:]
        got[p.stem] = (json.loads(p.read_text()), frames)
    return got


@pytest.mark.slow
def test_run_on_ray_gives_the_local_trials(
    ray_local: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    assert main(["run", "--out", str(local), *FAST]) == 0
    assert main(["run", "--out", str(on_ray), *FAST, "--ray", "local", "--workers", "2"]) == 0
    a, b = _trials(local), _trials(on_ray)
    assert list(a) == [f"trial_{k:04d}" for k in range(4)] and a.keys() == b.keys()
    for k in a:
        ta, tb = (t[k][0] for t in (a, b))
        assert ta.pop("wall_s") > 0 and tb.pop("wall_s") > 0  # the only field that may differ
        assert ta == tb  # the same summary, step by step
        np.testing.assert_array_equal(a[k][1], b[k][1])  # the same observed clouds
    assert (on_ray / "push-box" / "oracle" / "trial_0003.rrd").is_file()
    capsys.readouterr()
    for out in (local, on_ray):
        assert main(["report", str(out)]) == 0
    reports = [json.loads((d / "mpc.json").read_text())["tasks"] for d in (local, on_ray)]
    assert reports[0] == reports[1] and reports[0]["push-box"]["oracle"]["trials"] == 4


def _close(a: Any, b: Any) -> None:
    """Equal structure; numbers equal to float32 tolerance: the tasks add their sums in
    another order, and run torch with one thread (float32 products reduce in another
    order: about 1e-7 relative)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _close(a[k], b[k])
    elif isinstance(a, list):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _close(x, y)
    elif isinstance(a, float):
        assert a == pytest.approx(b, rel=1e-5, abs=1e-12)
    else:
        assert a == b


@pytest.mark.slow
def test_eval_on_ray_gives_the_local_numbers(ray_local: Any, tmp_path: Path) -> None:
    data = write_dataset(tmp_path / "data", per_regime=10)
    run = tmp_path / "run"
    train(TrainConfig(data=data, out=run, steps=4, checkpoint_every=4, object_points=N,
                      tool_points=M, workers=0, progress=False, batch_size=4))  # fmt: skip
    base = ["eval", "--ckpt", str(run), "heuristic", "--data", str(data), "--split", "all",
            "--batch-episodes", "2", "--no-progress"]  # fmt: skip
    assert main([*base, "--json", str(tmp_path / "local.json")]) == 0
    # --device auto goes to the tasks as it is: each node resolves it. The driver here
    # resolves it to a GPU (as one with a GPU would), the Ray workers, other processes,
    # to this CPU; the driver's resolved device went to every task (cuda on CPU nodes).
    import more.model.metrics as metrics

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(metrics, "resolve_device", lambda spec: torch.device("cuda"))
        assert main([*base, "--json", str(tmp_path / "ray.json"), "--ray", "local",
                     "--device", "auto"]) == 0  # fmt: skip
    a, b = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("local", "ray"))
    assert a["episodes"] == 30 and set(a["methods"]) == {"more", "heuristic"}
    a.pop("runs"), b.pop("runs")
    _close(a, b)
