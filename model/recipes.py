"""Named training recipes, fine-tuning starts and what a run records of its machine.

``more train --recipe small-v1`` is the documented recipe of docs/model.md ("Measured
here"): the ``small`` config, 3000 steps at batch 16, every other option at its
default. The shipped checkpoints (:mod:`more.model.shipped`) are trained with it, so
the same line reproduces them.
"""

from __future__ import annotations

import dataclasses
import os
import platform
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from more.core.errors import MoreError
from more.core.io import read_json
from more.model.config import ModelConfig

if TYPE_CHECKING:
    from more.model.train import TrainConfig
    from more.model.world_model import WorldModel

RECIPES: dict[str, dict[str, Any]] = {
    "small-v1": {"config": "small", "steps": 3000, "batch_size": 16},
}
"""recipe -> the TrainConfig fields it sets."""


def apply_recipe(cfg: TrainConfig, name: str) -> None:
    """Set ``cfg``'s fields from recipe ``name``. A field given another value than its
    default and the recipe's is refused (the recipe would silently win otherwise)."""
    if name not in RECIPES:
        raise MoreError(f"unknown recipe {name!r}; choose one of {', '.join(RECIPES)}")
    defaults = {f.name: f.default for f in dataclasses.fields(cfg)}
    for field, value in RECIPES[name].items():
        now = getattr(cfg, field)
        if now != value and now != defaults[field]:
            raise recipe_conflict(name, field, now)
        setattr(cfg, field, value)


def recipe_conflict(name: str, field: str, got: Any) -> MoreError:
    """The refusal of a ``field`` given as ``got`` where recipe ``name`` sets another."""
    flag = "--" + field.replace("_", "-")
    return MoreError(f"--recipe {name} sets {flag} {RECIPES[name][field]}; leave {flag} out "
                     f"(got {got})")  # fmt: skip


def init_weights(model: WorldModel, mcfg: ModelConfig, spec: str) -> None:
    """Load the weights of run folder or shipped checkpoint ``spec`` into ``model`` (the
    start of a fine-tuning); its model config must equal ``mcfg``."""
    from more.model.checkpoint import load_model

    source, scfg, _ = load_model(spec)
    if scfg != mcfg:
        diff = [f.name for f in dataclasses.fields(ModelConfig)
                if getattr(scfg, f.name) != getattr(mcfg, f.name)]  # fmt: skip
        shown = ", ".join(f"{k} {getattr(scfg, k)!r} (asked {getattr(mcfg, k)!r})" for k in diff)
        raise MoreError(f"--init {spec}: its model config differs: {shown}")
    model.load_state_dict(source.state_dict())


def machine() -> dict[str, Any]:
    """What the provenance of a checkpoint says about the machine (no host name)."""
    info: dict[str, Any] = {
        "platform": platform.platform(),
        "processor": _cpu_name(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
    }
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name()
    return info


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def trained_seconds(run: Path) -> float:
    """Wall time the run's newest checkpoint records (0 for runs made before it did)."""
    from more.model.checkpoint import latest

    found = latest(run)
    if found is None:
        return 0.0
    state = read_json(found[1] / "state.json", "a checkpoint state")
    return float(state.get("train_seconds", 0.0)) if isinstance(state, dict) else 0.0
