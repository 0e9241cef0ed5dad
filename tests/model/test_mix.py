"""``more train --mix``: named datasets at a fixed ratio in every batch drawn."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from more.core.errors import MoreError
from more.model.data import batches, mix_sizes, parse_mix
from more.model.train import _mix_refs, _stream, train
from tests.model.conftest import small_config
from tests.model.test_train import _cfg


@pytest.mark.parametrize(
    ("text", "batch", "want"),
    [("rigid_np=1,deform_p=1", 8, [4, 4]), ("rigid_np=3,deform_p=1", 8, [6, 2]),
     ("rigid_np=1,deform_np=1,deform_p=1", 8, [3, 3, 2])],
)  # fmt: skip
def test_every_batch_drawn_holds_the_mix_ratio(
    synth_data: Path, text: str, batch: int, want: list[int]
) -> None:
    """Each window's source is counted from its regime label (one regime per dataset
    folder): every one of 30 batches holds exactly its share of each dataset."""
    cfg = _cfg(synth_data, synth_data / "unused", mix=text, batch_size=batch)
    mcfg = small_config()
    stream = _stream(cfg, mcfg, _mix_refs(cfg, mcfg), 0, 1)
    names = list(parse_mix(text))
    labels = [mcfg.experts.index(n) for n in names]
    drawn = batches(stream, workers=0)
    for _ in range(30):
        b = next(drawn)
        counts = [int((b.regime == k).sum()) for k in labels]
        assert counts == want and len(b.regime) == batch
        assert np.isfinite(b.target.numpy()).all()


def test_training_with_a_mix_runs_and_refuses_bad_mixes(synth_data: Path, tmp_path: Path) -> None:
    res = train(_cfg(synth_data, tmp_path / "run", mix="rigid_np=1,deform_p=1", steps=3))
    assert res.steps == 3
    with pytest.raises(MoreError, match="--mix nowhere"):
        train(_cfg(synth_data, tmp_path / "b", mix="rigid_np=1,nowhere=1"))
    assert not (tmp_path / "b").exists()  # refused before anything is written
    for bad in ("rigid_np", "rigid_np=1", "a=1,a=2", "a=0,b=1", "a=x,b=1"):
        with pytest.raises(MoreError, match="--mix"):
            parse_mix(bad)
    with pytest.raises(MoreError, match="raise --batch-size"):
        mix_sizes(2, [1, 1, 1])


def test_a_damaged_dataset_outside_the_mix_is_not_taken_for_no_validation(
    synth_data: Path, tmp_path: Path
) -> None:
    """Validation reads all of --data: a damaged shard outside the mix is an error, not
    "no val split" (every scan error was read as an empty split, and the run trained
    without validation)."""
    import shutil

    data = tmp_path / "data"
    shutil.copytree(synth_data, data)
    shard = sorted((data / "deform_np").glob("shard-*.h5"))[0]
    shard.write_bytes(shard.read_bytes()[:200])
    with pytest.raises(MoreError, match=shard.name):
        train(_cfg(data, tmp_path / "run", mix="rigid_np=1,deform_p=1", steps=1))
