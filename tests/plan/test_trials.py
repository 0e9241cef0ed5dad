"""A seed without a goal is replaced by the next one, on resume too, within a bound."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from more.plan.driver import PerceptionLost, SceneFault
from more.plan.episode import EpisodeConfig
from more.plan.trials import MAX_SEEDS_PER_TRIAL, NO_GOAL, Factories, RunConfig, run_trials
from tests.plan.conftest import FakeDriver, box_cloud

GOAL = box_cloud(256) + np.array([0.03, 0.012, 0.0], np.float32)


def _factories(blown_up: set[int], unseen: frozenset[int] = frozenset()) -> Factories:
    def goal(seed: int) -> np.ndarray:
        if seed in blown_up:  # what SimDriver raises when the hidden actions blow up
            raise SceneFault(f"simulation unstable (collapsed) in the hidden actions of {seed}")
        if seed in unseen:  # the rendered goal: the rig does not see where the object went
            raise PerceptionLost("perception lost: no object in any view")
        return GOAL

    return Factories(lambda s: FakeDriver(), goal, None)


def _run(out: Path, trials: int, blown_up: set[int], unseen: frozenset[int] = frozenset()) -> dict:
    cfg = RunConfig(task="push-fake", out=out, baseline="heuristic", object_points=256,
                    tool_points=20, trials=trials, progress=False,
                    episode=EpisodeConfig(max_steps=1))  # fmt: skip
    return run_trials(cfg, _factories(blown_up, unseen))


def _statuses(out: Path) -> dict[int, str]:
    folder = out / "push-fake" / "heuristic"
    return {int(p.stem.split("_")[1]): json.loads(p.read_text()).get("status", "")
            for p in sorted(folder.glob("trial_*.json"))}  # fmt: skip


def test_seeds_without_a_goal_are_replaced_by_the_next_ones(tmp_path: Path) -> None:
    out = tmp_path / "runs"
    res = _run(out, 3, blown_up={1, 3})
    st = _statuses(out)
    assert sorted(st) == [0, 1, 2, 3, 4]
    assert [s for s, v in st.items() if v == NO_GOAL] == [1, 3]
    assert res["trials"] == 3
    # A rerun runs nothing again; one more trial draws one more seed.
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("trial_*.json")}
    assert _run(out, 3, blown_up={1, 3})["trials"] == 3
    assert {p: p.stat().st_mtime_ns for p in out.rglob("trial_*.json")} == stamps
    assert _run(out, 4, blown_up={1, 3})["trials"] == 4
    assert sorted(_statuses(out)) == [0, 1, 2, 3, 4, 5]


def test_a_goal_the_rig_cannot_see_is_no_goal(tmp_path: Path) -> None:
    """A rendered goal whose end state no camera sees: that seed has no goal (replaced by
    the next), as a blown-up one; it stopped the run, and every rerun again."""
    out = tmp_path / "runs"
    assert _run(out, 2, blown_up=set(), unseen=frozenset({0}))["trials"] == 2
    st = _statuses(out)
    assert st[0] == NO_GOAL and sorted(st) == [0, 1, 2] and NO_GOAL not in (st[1], st[2])


@pytest.mark.parametrize(
    ("trials", "blown_up", "ran"), [(2, set(range(100)), 0), (3, {0, 1, 3, 4}, 2)]
)
def test_seed_replacement_stops_at_its_bound(
    tmp_path: Path, capsys: pytest.CaptureFixture, trials: int, blown_up: set[int], ran: int
) -> None:
    # The bound holds inside a round too: 3 trials with seeds 0, 1, 3 and 4 blown up
    # draw seeds 0-5 (the second round asks for 2 more but only 1 fits), not 0-6.
    out = tmp_path / "runs"
    res = _run(out, trials, blown_up=blown_up)
    assert res["trials"] == ran
    assert sorted(_statuses(out)) == list(range(MAX_SEEDS_PER_TRIAL * trials))
    seen = capsys.readouterr()
    assert f"only {ran} of the first {2 * trials} seeds have a goal" in seen.out + seen.err
