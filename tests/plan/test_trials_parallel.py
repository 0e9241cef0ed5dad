"""The method a trial task rebuilds from shipped weights predicts what the loaded one does."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from more.core.errors import MoreError
from more.model.world_model import build_model, rollout
from more.plan import mpc as M
from more.plan.trials import Factories, Loaded, RunConfig, ship, unship
from tests.model.conftest import M as TOOL_POINTS
from tests.model.conftest import N, T, small_config
from tests.model.test_world_model import _perturbed


def test_shipped_weights_rebuild_the_same_model() -> None:
    cfg = small_config("more")
    # Random weights: a new model's heads are their priors, so only its gate would tell
    # a rebuilt model that loaded no weights from this one.
    model = _perturbed(build_model(cfg), 0.1)
    loaded = Loaded("more", lambda d: M.ModelPredictor(model, cfg.history), cfg.history,
                    {"ckpt": "runs/x", "step": 4}, model)  # fmt: skip
    shipped = pickle.loads(pickle.dumps(ship(loaded)))  # what crosses to a task
    again = unship(shipped, Factories(lambda s: None, lambda s: None, None))
    assert again.method == "more" and again.history == cfg.history and again.info == loaded.info
    rng = np.random.default_rng(1)
    obj = torch.from_numpy(rng.normal(size=(2, T, N, 3)).astype(np.float32) * 0.03)
    tool = torch.from_numpy(rng.normal(size=(2, T, TOOL_POINTS, 3)).astype(np.float32) * 0.03)
    h = cfg.history
    with torch.no_grad():
        want = rollout(model, obj[:, :h], tool, T - h).preds
        got = rollout(again.model, obj[:, :h], tool, T - h).preds
    assert got.abs().max() > 0 and torch.equal(want, got)
    # It is rebuilt on the run's --device (it stayed on the CPU): one that is not there
    # is refused in one line, where the task runs.
    with pytest.raises(MoreError, match="--device cuda:99"):
        unship(shipped, Factories(lambda s: None, lambda s: None, None), "cuda:99")
    # The oracle has no weights: it needs a driver that offers one.
    oracle = ship(Loaded("oracle", lambda d: None, 8))
    with pytest.raises(MoreError, match="no oracle"):
        unship(oracle, Factories(lambda s: None, lambda s: None, None))


def test_parallel_options_are_checked() -> None:
    base = dict(task="push-box", out="runs/x", baseline="oracle")
    with pytest.raises(MoreError, match="--workers must be >= 0"):
        RunConfig(**base, workers=-1)
    with pytest.raises(MoreError, match="--ray needs local, auto or HOST:PORT"):
        RunConfig(**base, ray=" ")
