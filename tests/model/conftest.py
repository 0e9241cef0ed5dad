"""Small analytic datasets for the model tests.

Episodes whose motion is known in closed form, so that a metric or a baseline
can be checked against the truth, and small enough that training steps take
milliseconds: 64 object points, 16 tool points, 16 frames.

- ``rigid_np``: the object is a blob that moves with the tool's translation
  after contact (so the heuristic baseline is exact on it) and turns about z;
- ``deform_np``: points near the tool are pushed along with a Gaussian falloff;
- ``deform_p``: points near the two "fingers" follow them up.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from more.core.episode import Episode, rebuild_manifest, shard_name, write_shard
from more.model.config import ModelConfig, model_config

N, M, T = 64, 16, 16


def small_config(method: str = "more", **over: object) -> ModelConfig:
    return model_config("tiny", method, object_points=N, tool_points=M, **over)


def synth_episode(
    regime: str,
    seed: int,
    split: str = "train",
    turn: float = 0.0,
    frames: int = T,
    contact: int | None = None,
) -> Episode:
    rng = np.random.default_rng(seed)
    obj0 = rng.normal(size=(N, 3)) * np.array([0.03, 0.03, 0.02]) + np.array([0.5, 0.0, 0.03])
    tool0 = rng.normal(size=(M, 3)) * 0.005 + np.array([0.43, 0.0, 0.03])
    speed = rng.uniform(0.004, 0.008)
    contact = int(rng.integers(3, 8)) if contact is None else contact
    obj = np.empty((frames, N, 3))
    tool = np.empty((frames, M, 3))
    for t in range(frames):
        push = speed * max(0, t - contact)
        tool[t] = tool0 + np.array([speed * t, 0.0, 0.0])
        if regime == "rigid_np":
            a = turn * max(0, t - contact)
            c, s = np.cos(a), np.sin(a)
            rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
            centre = obj0.mean(axis=0)
            obj[t] = (obj0 - centre) @ rot.T + centre + np.array([push, 0.0, 0.0])
        elif regime == "deform_np":
            near = np.exp(-((obj0[:, 0] - obj0[:, 0].min()) ** 2) / (2 * 0.02**2))
            obj[t] = obj0 + np.outer(near, [push, 0.0, 0.0])
        else:
            lift = speed * max(0, t - contact)
            tool[t] = tool0 + np.array([0.0, 0.0, lift])
            near = np.exp(-(np.linalg.norm(obj0 - obj0.mean(0), axis=1) ** 2) / (2 * 0.03**2))
            obj[t] = obj0 + np.outer(near, [0.0, 0.0, lift])
    return Episode(
        object_points=obj.astype(np.float32),
        tool_points=tool.astype(np.float32),
        regime=regime,
        action_kind="grasp" if regime == "deform_p" else "push",
        object_id=f"synth/{regime}/{seed}",
        tool_id="synth/tool",
        params={"mass": 0.1},
        seed=seed,
        simulator="analytic",
        simulator_version="1",
        dt=0.05,
        info={"object_split": split},
    )


def write_dataset(
    root: Path,
    per_regime: int = 12,
    shard_size: int = 4,
    splits: tuple[str, ...] = ("train", "train", "train", "val", "test"),
) -> Path:
    """One folder per regime under ``root``; episode k's split cycles through ``splits``."""
    for r_i, regime in enumerate(("rigid_np", "deform_np", "deform_p")):
        folder = root / regime
        eps = [
            synth_episode(regime, 1000 * r_i + k, splits[k % len(splits)], turn=0.02)
            for k in range(per_regime)
        ]
        for s in range(0, per_regime, shard_size):
            write_shard(folder / shard_name(s // shard_size), eps[s : s + shard_size])
        rebuild_manifest(folder, {"regime": regime, "synthetic": True})
    return root


@pytest.fixture(scope="session")
def synth_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("synth"))
