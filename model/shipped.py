"""Shipped checkpoints: trained weights installed with the package, by name.

A shipped checkpoint is a folder of the package data ``more/model/shipped/NAME/``:

    config.json         the run's config (model + training), as a run folder holds it
    model.safetensors   the weights in float16 (loaded back to float32)
    provenance.json     what made it: the dataset's generator version and seeds, the
                        command, steps, wall time, the machine, its test-split table,
                        the weights' sha256 and the check table (:func:`verify`)

Anywhere a run folder is accepted (``more eval --ckpt``, ``more run --ckpt``,
``more train --init``) a shipped name may stand instead: a spec that is not an existing
folder and looks like a name (``more-small-v1``) is looked up here. A name that is not
shipped lists the ones that are; one of :data:`KNOWN` that is missing or corrupt gets
one line saying how to rebuild it. ``more ship RUN --name NAME`` makes one
(:mod:`more.model.ship`). ``MORE_SHIPPED_DIR`` points the lookup elsewhere (tests).
"""

from __future__ import annotations

import importlib.resources
import os
import re
from pathlib import Path
from typing import Any

import torch

from more.core.errors import MoreError
from more.core.io import file_sha256, read_json
from more.model.config import ModelConfig

WEIGHTS = "model.safetensors"
CONFIG = "config.json"
PROVENANCE = "provenance.json"
ENV_ROOT = "MORE_SHIPPED_DIR"

KNOWN: dict[str, tuple[str, str]] = {
    "more-small-v1": ("more", "small-v1"),
    "single-expert-small-v1": ("single-expert", "small-v1"),
}
"""The checkpoints this version of the toolkit ships: name -> (method, recipe)."""

_NAME = re.compile(r"^[a-z0-9][a-z0-9.-]*-v\d+$")


def valid_name(name: str) -> bool:
    """A shipped name: lower case letters, digits, dots and dashes, ending in -vN."""
    return _NAME.match(name) is not None


def root() -> Path:
    """Where shipped checkpoints live: ``$MORE_SHIPPED_DIR``, else the package's data."""
    env = os.environ.get(ENV_ROOT)
    if env:
        return Path(env)
    return Path(str(importlib.resources.files("more.model"))) / "shipped"


def looks_shipped(spec: str | Path) -> bool:
    """True when ``spec`` names a shipped checkpoint rather than a run folder: it is not
    an existing path and reads like a name (``more-small-v1``: no slash, ends in -vN)."""
    s = str(spec)
    return not Path(s).exists() and valid_name(s)


def installed() -> list[str]:
    """The names whose weights are installed, sorted."""
    base = root()
    if not base.is_dir():
        return []
    # (a name only: not a crash's temporary or a replaced copy left beside it)
    return sorted(p.name for p in base.iterdir() if valid_name(p.name) and (p / WEIGHTS).is_file())


def rebuild_hint(name: str) -> str:
    method, recipe = KNOWN.get(name, ("more", "small-v1"))
    return (
        f"rebuild it: more train --recipe {recipe} --method {method} --data DATA "
        f"--out runs/{name}, then more ship runs/{name} --name {name} --data DATA "
        "(docs/model.md, 'Shipped checkpoints')"
    )


def folder(name: str) -> Path:
    """The folder of shipped checkpoint ``name``, checked complete; else one MoreError line."""
    path = root() / name
    if name not in KNOWN and not (path / WEIGHTS).is_file():
        have = installed()
        listed = ", ".join(sorted(set(KNOWN) | set(have)))
        raise MoreError(
            f"no shipped checkpoint {name!r}; the shipped ones are {listed} "
            f"(installed here: {', '.join(have) or 'none'})"
        )
    missing = [f for f in (CONFIG, WEIGHTS, PROVENANCE) if not (path / f).is_file()]
    if missing:
        raise MoreError(
            f"shipped checkpoint {name} is not installed ({', '.join(missing)} missing in "
            f"{path}); {rebuild_hint(name)}"
        )
    return path


sha256 = file_sha256
"""A shipped file's digest (``more.core.io.file_sha256``)."""


def provenance(name: str) -> dict[str, Any]:
    info = read_json(folder(name) / PROVENANCE, "a shipped checkpoint's provenance")
    if not isinstance(info, dict):
        raise MoreError(f"shipped checkpoint {name}: provenance.json is not an object")
    return info


def read_weights(name: str) -> tuple[ModelConfig, dict[str, torch.Tensor]]:
    """The config and the float32 weights of shipped checkpoint ``name``.

    The file's sha256 must be the one its provenance records, and it must parse as
    safetensors; otherwise one line says the checkpoint is corrupt and how to rebuild it.
    """
    from safetensors.torch import load_file

    path = folder(name)
    info = provenance(name)
    corrupt = f"shipped checkpoint {name} is corrupt"
    if info.get("sha256") != sha256(path / WEIGHTS):
        raise MoreError(f"{corrupt} (its weights' sha256 is not its provenance's); "
                        f"{rebuild_hint(name)}")  # fmt: skip
    try:
        state = load_file(str(path / WEIGHTS))
        run_cfg = read_json(path / CONFIG, "a shipped checkpoint's config")
        cfg = ModelConfig.from_json(run_cfg["model"])
    except MoreError:
        raise
    except Exception as exc:  # safetensors and JSON raise their own types
        raise MoreError(f"{corrupt} ({exc}); {rebuild_hint(name)}") from None
    return cfg, {k: v.float() if v.is_floating_point() else v for k, v in state.items()}


def half_state(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The floating tensors of a state dict in float16 (others unchanged), contiguous, CPU.
    A finite value past float16's range (65504) would ship as inf: refused, naming it."""
    out = {
        k: (v.detach().half() if v.is_floating_point() else v.detach()).cpu().contiguous()
        for k, v in state.items()
    }
    for k, v in out.items():
        if v.is_floating_point() and bool((torch.isinf(v) & torch.isfinite(state[k].cpu())).any()):
            big = float(state[k].detach().abs().max())
            raise MoreError(f"weight {k} holds {big:.4g}, past float16's range: it would ship "
                            "as inf")  # fmt: skip
    return out
