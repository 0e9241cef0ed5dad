"""``more ship RUN --name NAME --data DIR``: a finished run as a shipped checkpoint.

Data flow: the run's newest weights -> float16 (what ships) -> a temporary run folder
holding them back in float32 -> ``more eval`` of that copy beside the original run and
the heuristic on ``--split`` of ``--data`` (the test-split table, and the float16
round-trip error) -> the same on ``--check-data`` capped at ``--check-episodes`` per
regime (the table :func:`verify` reproduces) -> ``NAME/{config.json,
model.safetensors, provenance.json}`` under the shipped root, written to a temporary
folder and renamed, so a crash never leaves a half checkpoint under its name.

The provenance holds no path of the machine that made it: the run and the datasets
appear by folder name, the command with ``DATA`` and ``RUN`` in their places.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro
from safetensors.torch import save_file

from more.core.errors import MoreError
from more.core.folders import require_kind
from more.core.io import (
    fsync_dir,
    fsync_files,
    move_aside,
    read_json,
    temporary_sibling,
    write_json_atomic,
)
from more.model import checkpoint as C
from more.model import shipped as S
from more.model.metrics import EvalConfig, evaluate

FORMAT = 1
CHECK_METRICS = ("rmse", "cd")
CHECK_RTOL = 0.02
"""Relative tolerance of :func:`verify`: a float32 evaluation on another CPU, thread
count or torch build moves the means by far less (rounding in the last digits)."""


@dataclass
class ShipConfig:
    """``more ship``: turn a finished training run into a shipped checkpoint."""

    run: Annotated[Path, tyro.conf.Positional]
    """The run folder (``more train --out``)."""
    name: str
    """The shipped name, e.g. more-small-v1 (lower case, ends in -vN)."""
    data: Path
    """The dataset it was trained on: its --split gives the provenance's table."""
    check_data: Path | None = None
    """A small dataset, regenerable from its manifest, for the check table (default: --data)."""
    split: str = "test"
    check_episodes: int = 4
    """Episodes per regime of --check-data in the check table."""
    root: Path | None = None
    """Where to write NAME/ (default: the package's shipped folder)."""
    force: bool = False
    """Replace an existing shipped NAME."""
    progress: bool = True

    def __post_init__(self) -> None:
        self.run, self.data = Path(self.run), Path(self.data)
        if not S.valid_name(self.name):
            raise MoreError(
                f"--name {self.name!r}: a shipped name is lower case and ends in "
                "-vN (more-small-v1)"
            )
        if self.check_episodes < 1:
            raise MoreError("--check-episodes must be >= 1")
        require_kind(self.run, "run", "RUN")
        require_kind(self.data, "dataset", "--data")


def _datasets(data: Path) -> list[dict[str, Any]]:
    """The generator config of every dataset under ``data`` (its manifest's), by folder name."""
    out = []
    for manifest in sorted(Path(data).rglob("manifest.json")):
        info = read_json(manifest, "a dataset manifest")
        cfg = dict(info.get("config", {})) if isinstance(info, dict) else {}
        cfg.pop("out", None)
        rel = manifest.parent.relative_to(data).as_posix()
        out.append({"folder": rel or ".", "config": cfg})
    if not out:
        raise MoreError(f"{data}: no dataset manifest found")
    return out


def _command(train: dict[str, Any], world: int = 1) -> str:
    """The ``more train`` line that made the run (options that differ from the defaults;
    ``--workers`` among them, and torchrun's rank count: the batches depend on both)."""
    from more.model.train import TrainConfig

    base = TrainConfig(data=Path("DATA"), out=Path("RUN")).to_json()
    skip = {"data", "out", "progress", "resume", "threads"}
    parts = ["more train --data DATA --out RUN"]
    if world > 1:
        parts = [f"torchrun --nproc-per-node {world} -m more.tools.cli train --data DATA --out RUN"]
    for k, v in train.items():
        if k not in skip and base.get(k) != v and v is not None:
            # a path of the training machine ships as a placeholder (--init INIT); a
            # shipped checkpoint's name (--init more-small-v1) is kept
            path = k in PATH_FIELDS and not (k == "init" and S.valid_name(str(v)))
            shown = k.upper() if path else v
            parts.append(f"--{k.replace('_', '-')} {shown}")
    return " ".join(parts)


def _state(run: Path) -> dict[str, Any]:
    found = C.latest(run)
    if found is None:
        raise MoreError(f"{run}: no checkpoint yet (train it first)")
    state = read_json(found[1] / "state.json", "a checkpoint state")
    return dict(state) if isinstance(state, dict) else {}


def ship(cfg: ShipConfig) -> dict[str, Any]:
    """Write the shipped checkpoint ``cfg.name``; returns its provenance."""
    t0 = time.perf_counter()
    base = Path(cfg.root) if cfg.root is not None else S.root()
    final = base / cfg.name
    if final.exists() and not cfg.force:
        raise MoreError(f"{final} exists; pass --force to replace shipped {cfg.name}")
    model, mcfg, step = C.load_model(cfg.run)
    if mcfg.method == "heuristic":
        raise MoreError(f"{cfg.run}: the heuristic has no weights to ship")
    run_cfg = C.read_run_config(cfg.run)
    state = _state(cfg.run)
    planned = int(run_cfg["train"].get("steps", step))
    if step != planned:
        raise MoreError(
            f"{cfg.run}: its newest checkpoint is step {step}, the run was started for "
            f"{planned} steps; "
            + ("finish it (more train ... --resume) before shipping it" if step < planned
               else "a resume with more --steps trained it, and its command would not "
               "reproduce the weights; ship a run trained in one schedule")
        )  # fmt: skip
    half = S.half_state(model.state_dict())
    base.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="more-ship-") as tmp:
        # The float16 weights back in float32, as a run folder more eval reads.
        copy = Path(tmp) / cfg.name
        copy.mkdir()
        write_json_atomic(copy / C.CONFIG_NAME, run_cfg)
        model.load_state_dict(
            {k: v.float() if v.is_floating_point() else v for k, v in half.items()}
        )
        C.save_checkpoint(copy, step, model, None, {})
        table = evaluate(
            EvalConfig(
                ckpt=[str(copy), str(cfg.run), "heuristic"],
                data=cfg.data,
                split=cfg.split,
                progress=cfg.progress,
            )
        )
        check_data = cfg.check_data or cfg.data
        check = evaluate(
            EvalConfig(
                ckpt=[str(copy)],
                data=check_data,
                split=cfg.split,
                max_episodes=cfg.check_episodes,
                progress=cfg.progress,
            )
        )
    names = list(table["methods"])
    shipped_key, original_key = names[0], names[1]
    info: dict[str, Any] = {
        "name": cfg.name,
        "format": FORMAT,
        "dtype": "float16",
        "method": mcfg.method,
        "config": mcfg.name,
        "recipe": run_cfg["train"].get("recipe"),
        "command": _command(run_cfg["train"], int(state.get("world", 1))),
        "steps": step,
        "train_seconds": state.get("train_seconds"),
        "machine": state.get("machine", "not recorded (a run made before machines were)"),
        "run": cfg.run.name,
        "dataset": {"folder": cfg.data.name, "datasets": _datasets(cfg.data)},
        "test_table": {
            "split": cfg.split,
            "episodes": table["episodes"],
            "methods": {
                "shipped": table["methods"][shipped_key],
                "float32": table["methods"][original_key],
                "heuristic": table["methods"]["heuristic"],
            },
            "gate_accuracy": table["gate_accuracy_by_method"].get(shipped_key, {}),
            "long": {"shipped": table["long"][shipped_key]},
            "units": table["units"],
        },
        "float16_rmse_change": _largest_change(
            table["methods"][shipped_key], table["methods"][original_key]
        ),
        "check": {
            "datasets": _datasets(check_data),
            "split": cfg.split,
            "max_episodes": cfg.check_episodes,
            "rtol": CHECK_RTOL,
            "table": check["methods"][next(iter(check["methods"]))],
        },
        "ship_seconds": round(time.perf_counter() - t0, 1),
    }
    tmp_dir = temporary_sibling(final)
    shutil.rmtree(tmp_dir, ignore_errors=True)
    tmp_dir.mkdir()
    save_file(half, str(tmp_dir / S.WEIGHTS))
    info["sha256"] = S.sha256(tmp_dir / S.WEIGHTS)
    write_json_atomic(tmp_dir / S.CONFIG, portable_config(run_cfg))
    write_json_atomic(tmp_dir / S.PROVENANCE, info)
    fsync_files(tmp_dir)
    # --force: the old copy moves aside first and goes only once the new one has its
    # name, so a crash leaves a complete checkpoint under the name (or its old copy aside).
    old = move_aside(final)
    tmp_dir.rename(final)
    fsync_dir(base)
    if old is not None:
        shutil.rmtree(old)
    return info


PATH_FIELDS = ("init", "pretrained_static")
"""Training options that may hold a path of the training machine (besides data and out)."""


def portable_config(run_cfg: dict[str, Any]) -> dict[str, Any]:
    """The run's config as it ships: ``train.data`` and ``train.out`` become ``DATA`` and
    ``RUN`` (as in the provenance's command), and a path in ``init`` or
    ``pretrained_static`` keeps only its last part, so no path of the training machine
    ships (``mix`` holds folder names, not paths)."""
    train = dict(run_cfg.get("train", {}))
    train["data"], train["out"] = "DATA", "RUN"
    for key in PATH_FIELDS:
        if isinstance(train.get(key), str):
            train[key] = Path(train[key]).name
    return {**run_cfg, "train": train}


def _largest_change(a: dict[str, Any], b: dict[str, Any]) -> float:
    """The largest relative change of an RMSE between two per-regime tables."""
    worst = 0.0
    for regime, m in a.items():
        x, y = m.get("rmse"), b.get(regime, {}).get("rmse")
        if x is not None and y:
            worst = max(worst, abs(x - y) / y)
    return worst


def verify(name: str, data: Path, progress: bool = False) -> list[str]:
    """Evaluate shipped ``name`` on ``data`` (its check dataset, regenerated) as its
    provenance's check table was made; returns one line per number off by more than the
    recorded relative tolerance (empty: it reproduces)."""
    info = S.provenance(name)
    check = info["check"]
    res = evaluate(
        EvalConfig(
            ckpt=[name],
            data=Path(data),
            split=check["split"],
            max_episodes=int(check["max_episodes"]),
            progress=progress,
        )
    )
    got = res["methods"][next(iter(res["methods"]))]
    bad = []
    for regime, documented in check["table"].items():
        for metric in CHECK_METRICS:
            want, have = documented.get(metric), got.get(regime, {}).get(metric)
            if want is None:
                continue
            if have is None or not math.isclose(have, want, rel_tol=float(check["rtol"])):
                bad.append(f"{name} {regime} {metric}: documented {want:.6g}, measured {have}")
    return bad


def describe(info: dict[str, Any]) -> str:
    t = info["test_table"]["methods"]
    rows = {r: f"{m['rmse'] * 1e3:.2f} mm" for r, m in t["shipped"].items()}
    return json.dumps(
        {
            "name": info["name"],
            "steps": info["steps"],
            "test_rmse": rows,
            "float16_rmse_change": info["float16_rmse_change"],
        }
    )
