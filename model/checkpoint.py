"""Run folders and checkpoints: safetensors weights, JSON config and step, written atomically.

A run folder::

    RUN/
      config.json             model + training config (resolved), written at the start
      checkpoints/
        step-00000400/        model.safetensors, optim.safetensors, state.json
        latest.json           {"step": 400, "dir": "step-00000400"}  (renamed into place last)
      metrics.csv             one row per logged step
      tb/                     TensorBoard event files
      ranks/rank-N.json       per-rank weight digests (distributed runs)

A checkpoint folder is written under a temporary name and renamed, then
``latest.json`` is replaced, so a crash at any point leaves the previous
checkpoint intact and named. A step saved again (a resumed run re-saving its
last step) goes under the step's second name (``step-00000400-b``) until
``latest.json`` names it. Nothing is ever unpickled.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save_file
from torch import nn

from more.core.errors import MoreError
from more.core.folders import require_kind
from more.core.io import TMP_MARK, fsync_files, read_json, temporary_sibling, write_json_atomic
from more.model.config import ModelConfig
from more.model.weights import read_safetensors, state_mismatch
from more.model.world_model import Model, build_model

CONFIG_NAME = "config.json"
KEEP = 2
RESAVE_SUFFIX = "-b"
"""Second name of a step's checkpoint saved again while the first is still named."""


def ckpt_root(run: Path) -> Path:
    return Path(run) / "checkpoints"


def read_run_config(run: Path) -> dict[str, Any]:
    path = Path(run) / CONFIG_NAME
    if not path.is_file():
        raise MoreError(f"{run}: not a run folder (no {CONFIG_NAME})")
    cfg = read_json(path, "a run config")
    try:
        ModelConfig.from_json(cfg["model"])
    except (KeyError, TypeError) as exc:
        raise MoreError(f"{path}: not a run config (no valid 'model': {exc!r})") from None
    return dict(cfg)


def latest(run: Path) -> tuple[int, Path] | None:
    """``(step, folder)`` of the newest complete checkpoint, or None."""
    pointer = ckpt_root(run) / "latest.json"
    if not pointer.is_file():
        return None
    info = read_json(pointer, "a checkpoint pointer")
    try:
        folder, step = ckpt_root(run) / str(info["dir"]), int(info["step"])
    except (KeyError, TypeError, ValueError) as exc:
        raise MoreError(f"{pointer}: not a checkpoint pointer ({exc!r})") from None
    if not (folder / "model.safetensors").is_file():
        raise MoreError(f"{pointer} names {folder}, which holds no model.safetensors")
    return step, folder


def _flatten_optim(state: dict[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, Any] = {}
    for pid, st in state["state"].items():
        for key, value in st.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{pid}.{key}"] = value.detach().cpu().contiguous()
            else:
                scalars[f"{pid}.{key}"] = value
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def _unflatten_optim(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for name, value in [*tensors.items(), *meta["scalars"].items()]:
        pid, key = name.split(".", 1)
        state.setdefault(int(pid), {})[key] = value
    return {"state": state, "param_groups": meta["param_groups"]}


def save_checkpoint(
    run: Path,
    step: int,
    model: nn.Module,
    optimizer: torch.optim.Optimizer | None,
    extra: dict[str, Any],
) -> Path:
    root = ckpt_root(run)
    root.mkdir(parents=True, exist_ok=True)
    name = f"step-{step:08d}"
    tmp = temporary_sibling(root / name)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    weights = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(weights, str(tmp / "model.safetensors"))
    meta: dict[str, Any] = {}
    if optimizer is not None:
        tensors, meta = _flatten_optim(optimizer.state_dict())
        save_file(tensors, str(tmp / "optim.safetensors"))
    (tmp / "state.json").write_text(json.dumps({"step": step, **extra, "optim": meta}, indent=1))
    fsync_files(tmp)
    # The same step saved again (a resumed run) must not replace the copy latest.json
    # names: it goes under the step's other name, and the old copy is deleted only
    # after latest.json names the new one. A crash at any point leaves latest.json
    # naming a complete checkpoint.
    names = (name, name + RESAVE_SUFFIX)
    final = root / (names[1] if _named_by_latest(root) == names[0] else names[0])
    if final.exists():
        shutil.rmtree(final)  # not the one latest.json names
    os.replace(tmp, final)
    write_json_atomic(root / "latest.json", {"step": step, "dir": final.name})
    for other in names:
        if other != final.name:
            shutil.rmtree(root / other, ignore_errors=True)
    done = sorted(p for p in root.glob("step-*") if TMP_MARK not in p.name)
    for old in done[:-KEEP]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def _named_by_latest(root: Path) -> str | None:
    pointer = root / "latest.json"
    if not pointer.is_file():
        return None
    info = read_json(pointer, "a checkpoint pointer")
    return str(info.get("dir")) if isinstance(info, dict) else None


def load_weights(
    model: nn.Module,
    path: Path | dict[str, torch.Tensor],
    cfg_name: str,
    source: str | None = None,
) -> None:
    """Load ``model.safetensors`` (or a state dict read already, named by ``source``)
    into ``model``; a mismatch names the keys."""
    state = read_safetensors(path) if isinstance(path, Path) else path
    where = str(path) if isinstance(path, Path) else source
    mine = model.state_dict()
    missing, unexpected, shapes = state_mismatch(mine, state)
    if missing or unexpected or shapes:
        detail = []
        if missing:
            detail.append(f"{len(missing)} missing (e.g. {missing[0]})")
        if unexpected:
            detail.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]})")
        if shapes:
            k = shapes[0]
            detail.append(
                f"{len(shapes)} mis-shaped (e.g. {k}: {tuple(state[k].shape)} vs "
                f"{tuple(mine[k].shape)})"
            )
        raise MoreError(
            f"{where}: weights do not fit config {cfg_name} ({'; '.join(detail)}); "
            "the checkpoint comes from another config"
        )
    model.load_state_dict(state)


def load_optimizer(optimizer: torch.optim.Optimizer, folder: Path) -> dict[str, Any]:
    """The optimiser's state from checkpoint ``folder`` into ``optimizer``; returns the
    checkpoint's state.json. A checkpoint saved with an optimiser must still hold it: a
    resume without the moments would restart AdamW fresh, not continue the run."""
    state = read_json(folder / "state.json", "a checkpoint state")
    meta = state.get("optim") if isinstance(state, dict) else None
    if not isinstance(meta, dict):
        raise MoreError(f"{folder / 'state.json'}: no optimiser entry (a damaged checkpoint)")
    path = folder / "optim.safetensors"
    if not meta:
        return dict(state)  # saved without an optimiser (a shipped model's copy)
    if not path.is_file():
        raise MoreError(
            f"{path}: missing, but the checkpoint was saved with its optimiser state; "
            "a resume without it would not continue the run"
        )
    try:
        optimizer.load_state_dict(_unflatten_optim(read_safetensors(path), meta))
    except (KeyError, ValueError, TypeError) as exc:
        raise MoreError(f"{path}: does not fit this run's optimiser ({exc})") from None
    return dict(state)


def check_ckpt(spec: Path | str, flag: str = "--ckpt") -> None:
    """For a checkpoint input: a run folder (not a folder of another kind), or the name of
    a shipped checkpoint that is installed and complete (:mod:`more.model.shipped`)."""
    from more.model import shipped

    if shipped.looks_shipped(spec):
        shipped.folder(str(spec))
        return
    require_kind(Path(spec), "run", flag)
    if not (Path(spec) / CONFIG_NAME).is_file():  # before anything is written, not after
        what = "no such folder" if not Path(spec).exists() else f"no {CONFIG_NAME}"
        raise MoreError(f"{flag} {spec}: not a run folder ({what}; a more train --out folder)")


def load_model(run: Path | str, device: str = "cpu") -> tuple[Model, ModelConfig, int]:
    """Rebuild a run's model from its config and newest checkpoint: ``(model, cfg, step)``.

    ``run`` may also name a shipped checkpoint (``more-small-v1``): its float16 weights
    load as float32, and the step is the one its provenance records.
    """
    from more.model import shipped

    if shipped.looks_shipped(run):
        cfg, state = shipped.read_weights(str(run))
        model = build_model(cfg)
        load_weights(model, state, cfg.name, source=f"shipped checkpoint {run}")
        model.to(device).eval()
        return model, cfg, int(shipped.provenance(str(run)).get("steps", 0))
    run = Path(run)
    cfg = ModelConfig.from_json(read_run_config(run)["model"])
    model = build_model(cfg)
    found = latest(run)
    if cfg.method != "heuristic":
        if found is None:
            raise MoreError(f"{run}: no checkpoint yet (train it first, or --resume it)")
        load_weights(model, found[1] / "model.safetensors", cfg.name)
    model.to(device).eval()
    return model, cfg, 0 if found is None else found[0]


def weights_digest(model: nn.Module) -> str:
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()
