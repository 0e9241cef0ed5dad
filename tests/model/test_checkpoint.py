"""Checkpoints: saving a step again never leaves latest.json naming a missing folder."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from more.model import checkpoint as C
from more.model.weights import read_safetensors


class Crash(Exception):
    pass


def _model(value: float) -> torch.nn.Module:
    m = torch.nn.Linear(3, 2)
    with torch.no_grad():
        for p in m.parameters():
            p.fill_(value)
    return m


def _named_weights(run: Path) -> float:
    found = C.latest(run)
    assert found is not None
    return float(read_safetensors(found[1] / "model.safetensors")["weight"][0, 0])


@pytest.mark.parametrize("crash_at", ["pointer", "cleanup"])
def test_a_crash_while_saving_a_step_again_keeps_a_named_checkpoint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, crash_at: str
) -> None:
    C.save_checkpoint(tmp_path, 4, _model(1.0), None, {})
    assert _named_weights(tmp_path) == 1.0

    def crash(*args: object, **kw: object) -> None:
        raise Crash

    old = C.ckpt_root(tmp_path) / "step-00000004"
    real_rmtree = C.shutil.rmtree

    def rmtree_but_not_old(path: Path, *args: object, **kw: object) -> None:
        if Path(path) == old:
            raise Crash
        real_rmtree(path, ignore_errors=True)

    # The resumed run saves step 4 again and dies: before latest.json names the new
    # copy, or after, while it deletes the old one.
    if crash_at == "pointer":
        monkeypatch.setattr(C, "write_json_atomic", crash)
    else:
        monkeypatch.setattr(C.shutil, "rmtree", rmtree_but_not_old)
    with pytest.raises(Crash):
        C.save_checkpoint(tmp_path, 4, _model(2.0), None, {})
    monkeypatch.undo()
    assert _named_weights(tmp_path) == (1.0 if crash_at == "pointer" else 2.0)
    # And the next save of that step goes on from there.
    C.save_checkpoint(tmp_path, 4, _model(3.0), None, {})
    assert _named_weights(tmp_path) == 3.0
    assert len([p for p in C.ckpt_root(tmp_path).glob("step-*") if "tmp" not in p.name]) == 1


def test_old_steps_are_pruned_to_the_last_two(tmp_path: Path) -> None:
    for step in (2, 4, 4, 6):
        C.save_checkpoint(tmp_path, step, _model(float(step)), None, {})
    names = sorted(p.name for p in C.ckpt_root(tmp_path).glob("step-*"))
    assert [n[:13] for n in names] == ["step-00000004", "step-00000006"]
    assert _named_weights(tmp_path) == 6.0
