"""Shipped checkpoints: shipping a run, loading it by name anywhere a run folder goes,
and reproducing its documented numbers on a dataset regenerated from its provenance.

``test_every_shipped_checkpoint_reproduces_its_numbers`` runs over whatever the package
ships; the other tests ship a tiny run they train in their own temporary folder (no
weights are committed for them).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from more.core.errors import MoreError
from more.model import shipped as S
from more.model.checkpoint import load_model
from more.model.recipes import init_weights
from more.model.ship import ShipConfig, ship, verify
from more.model.train import TrainConfig, train
from more.model.world_model import build_model
from more.sim import assets as A
from more.tools.cli import main
from tests.model.conftest import M, N, write_dataset

NAME = "tiny-test-v1"


@pytest.fixture(scope="module")
def shipped_tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """(data, run, shipped root): a tiny run trained on the analytic dataset, shipped."""
    base = tmp_path_factory.mktemp("ship")
    data = write_dataset(base / "data", per_regime=5)
    run = base / "run"
    train(TrainConfig(data=data, out=run, config="tiny", object_points=N, tool_points=M, steps=4,
                      batch_size=4, workers=0, lr_warmup=2, progress=False))  # fmt: skip
    root = base / "shipped"
    ship(ShipConfig(run=run, name=NAME, data=data, root=root, check_episodes=1, progress=False))
    return data, run, root


@pytest.fixture
def at_root(shipped_tiny: tuple[Path, Path, Path], monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv(S.ENV_ROOT, str(shipped_tiny[2]))
    return shipped_tiny[2]


def test_a_shipped_run_loads_by_name_in_float16_and_reproduces(
    shipped_tiny: tuple[Path, Path, Path], at_root: Path, tmp_path: Path
) -> None:
    data, run, root = shipped_tiny
    info = json.loads((root / NAME / S.PROVENANCE).read_text())
    # What docs/model.md says the provenance holds, and no path of this machine.
    for key in ("command", "steps", "train_seconds", "machine", "dataset", "test_table"):
        assert info[key] not in (None, ""), key
    assert info["steps"] == 4 and info["command"].startswith("more train --data DATA")
    assert str(tmp_path.parent) not in json.dumps(info) and str(root) not in json.dumps(info)
    shipped_cfg = json.loads((root / NAME / S.CONFIG).read_text())
    assert str(root.parent) not in json.dumps(shipped_cfg)  # the run's data and out: placeholders
    assert (shipped_cfg["train"]["data"], shipped_cfg["train"]["out"]) == ("DATA", "RUN")
    # The weights are the run's, rounded to float16 and back.
    model, cfg, step = load_model(NAME)
    original, _, _ = load_model(run)
    assert step == 4 and cfg == original.cfg
    for (k, a), b in zip(model.state_dict().items(), original.state_dict().values(), strict=True):
        assert a.dtype == torch.float32, k
        torch.testing.assert_close(a, b.half().float(), rtol=0, atol=0)
    # The test-split table: the float16 copy's RMSE within 1 % of the float32 run's, and
    # both rows as more eval gives them for the shipped name and the run, by regime.
    from more.model.metrics import EvalConfig, evaluate

    table = evaluate(EvalConfig(ckpt=[NAME, str(run)], data=data, split="test", progress=False))
    rows = list(table["methods"].values())
    recorded = info["test_table"]["methods"]
    for got, key in zip(rows, ("shipped", "float32"), strict=True):
        for regime, m in got.items():
            assert m["rmse"] == pytest.approx(recorded[key][regime]["rmse"], rel=1e-6), key
    change = max(abs(a["rmse"] - b["rmse"]) / b["rmse"]
                 for a, b in zip(rows[0].values(), rows[1].values(), strict=True))  # fmt: skip
    assert info["float16_rmse_change"] == pytest.approx(change, rel=1e-6, abs=1e-12)
    assert info["float16_rmse_change"] < 0.01
    # The check table reproduces on the dataset regenerated from the same seeds.
    again = write_dataset(tmp_path / "again", per_regime=5)
    assert verify(NAME, again) == []
    # A different dataset gives other numbers: the check can fail.
    other = write_dataset(tmp_path / "other", per_regime=5, splits=("train", "test"))
    assert verify(NAME, other) != []


def test_shipped_names_work_in_eval_and_as_a_fine_tuning_start(
    shipped_tiny: tuple[Path, Path, Path], at_root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data, _, _ = shipped_tiny
    assert main(["eval", "--ckpt", NAME, "heuristic", "--data", str(data), "--no-progress"]) == 0
    assert "| more |" in capsys.readouterr().out
    model, cfg, _ = load_model(NAME)
    fresh = build_model(cfg)
    init_weights(fresh, cfg, NAME)
    for a, b in zip(fresh.state_dict().values(), model.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    other = build_model(cfg.__class__(**{**cfg.to_json(), "experts": cfg.experts, "width": 32}))
    with pytest.raises(MoreError, match=r"width 64 \(asked 32\)"):
        init_weights(other, other.cfg, NAME)


def test_unknown_and_missing_shipped_names_get_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(S.ENV_ROOT, str(tmp_path))
    with pytest.raises(MoreError, match=r"no shipped checkpoint 'more-large-v9'.*more-small-v1"):
        load_model("more-large-v9")
    with pytest.raises(MoreError, match=r"more-small-v1 is not installed.*rebuild it: more train"):
        load_model("more-small-v1")
    assert main(["eval", "--ckpt", "more-small-v1", "--data", str(tmp_path)]) == 2


def test_a_corrupt_shipped_checkpoint_gets_one_line(
    shipped_tiny: tuple[Path, Path, Path], at_root: Path
) -> None:
    weights = at_root / NAME / S.WEIGHTS
    good = weights.read_bytes()
    try:
        weights.write_bytes(good[:-1] + bytes([good[-1] ^ 1]))
        with pytest.raises(MoreError, match=r"tiny-test-v1 is corrupt.*rebuild it"):
            load_model(NAME)
    finally:
        weights.write_bytes(good)


def test_the_recipe_sets_the_documented_options(tmp_path: Path) -> None:
    cfg = TrainConfig(data=tmp_path, out=tmp_path / "r", recipe="small-v1")
    assert (cfg.config, cfg.steps, cfg.batch_size) == ("small", 3000, 16)
    with pytest.raises(MoreError, match="--recipe small-v1 sets --steps 3000"):
        TrainConfig(data=tmp_path, out=tmp_path / "r", recipe="small-v1", steps=10)
    with pytest.raises(MoreError, match="unknown recipe"):
        TrainConfig(data=tmp_path, out=tmp_path / "r", recipe="huge-v1")


def _regenerate(info: dict[str, object], out: Path) -> Path:
    """The check datasets of a provenance, generated again with their recorded options
    (side by side: each is one shard, so one process)."""
    check = info["check"]
    assert isinstance(check, dict)
    procs = []
    for ds in check["datasets"]:
        cfg = dict(ds["config"])
        cfg.pop("generator_version", None)
        cfg.pop("format_version", None)
        library = cfg.pop("asset_library", None)  # recorded since generator version 3
        assert library in (None, A.library_digest()), f"checked on asset library {library}"
        argv = [sys.executable, "-m", "more.tools.cli", "sim", "generate", "--no-progress"]
        argv += ["--out", str(out / ds["folder"])]
        for k, v in cfg.items():
            argv += [f"--{k.replace('_', '-')}", str(v)]
        procs.append(subprocess.Popen(argv))
    codes = [p.wait() for p in procs]
    assert codes == [0] * len(procs), codes
    return out


_REGENERATED: dict[str, Path] = {}
"""Check datasets already made in this session, by their recorded configs: the shipped
checkpoints share theirs, and a deformable one takes tens of seconds to simulate."""


def _check_data(info: dict[str, object], tmp: pytest.TempPathFactory) -> Path:
    check = info["check"]
    assert isinstance(check, dict)
    key = json.dumps(check["datasets"], sort_keys=True)
    if key not in _REGENERATED:
        _REGENERATED[key] = _regenerate(info, tmp.mktemp("check"))
    return _REGENERATED[key]


@pytest.mark.slow
@pytest.mark.parametrize("name", S.installed() or [pytest.param("none", marks=pytest.mark.skip(
    reason="no shipped checkpoint is installed"))])  # fmt: skip
def test_every_shipped_checkpoint_reproduces_its_numbers(
    name: str, tmp_path_factory: pytest.TempPathFactory
) -> None:
    from more.sim.generate import GENERATOR_VERSION

    info = S.provenance(name)
    versions = {ds["config"].get("generator_version") for ds in info["check"]["datasets"]}
    assert versions == {GENERATOR_VERSION}, f"{name} was checked on generator {versions}"
    data = _check_data(info, tmp_path_factory)
    assert verify(name, data) == []  # within the recorded relative tolerance (2 %)


def test_the_provenance_command_holds_what_the_batches_depend_on() -> None:
    """The data order depends on --workers and on the number of ranks: a command without
    them "reproduced" a run with other batches."""
    from more.model.ship import _command
    from more.model.train import TrainConfig

    train = TrainConfig(data=Path("d"), out=Path("o"), workers=2, steps=7).to_json()
    line = _command(train, world=4)
    assert line.startswith("torchrun --nproc-per-node 4 -m more.tools.cli train --data DATA")
    assert "--workers 2" in line and "--steps 7" in line
    assert _command(TrainConfig(data=Path("d"), out=Path("o")).to_json()).startswith(
        "more train --data DATA --out RUN"
    )


def test_the_provenance_command_holds_no_path_of_the_training_machine(tmp_path: Path) -> None:
    from more.model.ship import _command
    from more.model.train import TrainConfig

    static = tmp_path / "static.safetensors"
    static.write_bytes(b"")
    (tmp_path / "runs" / "base").mkdir(parents=True)
    (tmp_path / "runs" / "base" / "config.json").write_text("{}")  # a run folder to name
    train = TrainConfig(data=Path("d"), out=Path("o"), init=str(tmp_path / "runs" / "base"),
                        pretrained_static=static).to_json()  # fmt: skip
    line = _command(train)
    assert str(tmp_path) not in line
    named = TrainConfig(data=Path("d"), out=Path("o"), init="more-small-v1").to_json()
    assert "--init more-small-v1" in _command(named)  # a shipped name is no machine's path
    assert "--init INIT" in line and "--pretrained-static PRETRAINED_STATIC" in line


def test_an_unfinished_or_extended_run_is_not_shipped(
    shipped_tiny: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    """The provenance's command must reproduce the weights: a run stopped before its
    --steps, or resumed past them, is refused before anything is written."""
    import shutil

    data, run, _ = shipped_tiny
    cut = tmp_path / "cut"
    shutil.copytree(run, cut)
    cfg = json.loads((cut / "config.json").read_text())
    cfg["train"]["steps"] = 8  # as if started for 8 steps and stopped at 4
    (cut / "config.json").write_text(json.dumps(cfg))
    root = tmp_path / "shipped"
    with pytest.raises(MoreError, match=r"newest checkpoint is step 4.*for 8 steps.*finish it"):
        ship(ShipConfig(run=cut, name=NAME, data=data, root=root, progress=False))
    cfg["train"]["steps"] = 2  # as if started for 2 and resumed to 4
    (cut / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(MoreError, match=r"would not\s+reproduce"):
        ship(ShipConfig(run=cut, name=NAME, data=data, root=root, progress=False))
    assert not root.exists() or not list(root.iterdir())


def test_force_replaces_a_shipped_checkpoint_without_a_gap(
    shipped_tiny: tuple[Path, Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """--force: a crash while the new copy takes the name leaves the old one complete
    beside it (it was deleted first, leaving nothing under the name)."""
    import shutil

    data, run, root = shipped_tiny
    mine = tmp_path / "shipped"
    shutil.copytree(root, mine)
    old_sha = S.sha256(mine / NAME / S.WEIGHTS)
    real_rename = Path.rename

    def crash(self: Path, target: object) -> Path:
        if Path(str(target)).name == NAME:
            raise KeyboardInterrupt  # the power goes as the new copy takes its name
        return real_rename(self, target)  # type: ignore[arg-type]

    monkeypatch.setattr(Path, "rename", crash)
    with pytest.raises(KeyboardInterrupt):
        ship(ShipConfig(run=run, name=NAME, data=data, root=mine, check_episodes=1,
                        progress=False, force=True))  # fmt: skip
    monkeypatch.undo()
    aside = [p for p in mine.iterdir() if p.name.startswith(NAME + ".replaced-")]
    assert len(aside) == 1 and S.sha256(aside[0] / S.WEIGHTS) == old_sha
    monkeypatch.setenv(S.ENV_ROOT, str(mine))
    assert S.installed() == []  # neither the copy aside nor the temporary reads as shipped
    ship(ShipConfig(run=run, name=NAME, data=data, root=mine, check_episodes=1, progress=False,
                    force=True))  # fmt: skip
    assert S.installed() == [NAME] and S.sha256(mine / NAME / S.WEIGHTS) == old_sha


def test_a_weight_past_float16s_range_is_not_shipped_as_inf() -> None:
    state = {"a.weight": torch.tensor([1.0, -70000.0]), "b.count": torch.tensor([3])}
    with pytest.raises(MoreError, match=r"a.weight holds 7e\+04, past float16"):
        S.half_state(state)
    half = S.half_state({"a.weight": torch.tensor([1.0, 65504.0]), "b.count": torch.tensor([3])})
    assert half["a.weight"].dtype == torch.float16 and torch.isfinite(half["a.weight"]).all()
