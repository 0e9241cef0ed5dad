"""``more report`` never mixes trials run with other settings, and says where each row came from."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from more.core.errors import MoreError
from more.plan.episode import EpisodeConfig
from more.plan.report import ReportConfig, markdown, report
from more.plan.trials import Factories, RunConfig, run_trials
from tests.plan.conftest import FakeDriver, box_cloud

GOAL = box_cloud(256) + np.array([0.03, 0.012, 0.0], np.float32)


def _run(out: Path, seed: int = 0, **kw: Any) -> None:
    episode = EpisodeConfig(seed=seed, max_steps=2)
    cfg = RunConfig(task="push-fake", out=out, baseline="heuristic", object_points=256,
                    tool_points=20, trials=1, progress=False, episode=episode, **kw)  # fmt: skip
    run_trials(cfg, Factories(lambda s: FakeDriver(), lambda s: GOAL, None))


def _finals(folder: Path) -> list[float]:
    return [json.loads(p.read_text())["final_cd"] for p in sorted(folder.glob("trial_*.json"))]


def test_trials_with_another_goal_get_their_own_row(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    _run(a)
    far = tmp_path / "far.npy"
    np.save(far, GOAL + np.float32(0.05))  # seed 0 again, against another goal
    _run(b, goal=far)
    res = report(ReportConfig([a, b], out=tmp_path / "rep"))
    rows = res["tasks"]["push-fake"]
    assert set(rows) == {f"heuristic@{a}", f"heuristic@{b}"}
    for d in (a, b):
        r = rows[f"heuristic@{d}"]
        assert r["trials"] == 1
        assert r["final_cd_mean"] == pytest.approx(np.mean(_finals(d / "push-fake" / "heuristic")))
        assert res["sources"]["push-fake"][f"heuristic@{d}"] == [str(d)]
    assert rows[f"heuristic@{b}"]["final_cd_mean"] > rows[f"heuristic@{a}"]["final_cd_mean"]
    note = "push-fake/heuristic: one row per folder; they differ in goal"  # (a has no sha)
    assert res["notes"] == [note]
    md = markdown(res)
    assert f"| {a} |" in md and f"| {b} |" in md and "differ in goal" in md
    # The same goal path with other contents is another goal: more trials there are refused.
    np.save(far, GOAL + np.float32(0.02))
    with pytest.raises(MoreError, match="goal_sha256"):
        _run(b, seed=1, goal=far)


def test_the_same_settings_in_two_folders_share_a_row(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    _run(a, seed=0)
    _run(b, seed=1)  # trial 1: the same experiment, continued elsewhere
    res = report(ReportConfig([a, b], out=tmp_path / "rep"))
    r = res["tasks"]["push-fake"]["heuristic"]
    finals = _finals(a / "push-fake" / "heuristic") + _finals(b / "push-fake" / "heuristic")
    assert r["trials"] == 2 and r["final_cd_mean"] == pytest.approx(np.mean(finals))
    assert res["sources"]["push-fake"]["heuristic"] == [str(a), str(b)]
    assert res["notes"] == []
    # A folder from before a setting was kept (no key) reads it as its default, as more
    # run's own check does; a key without a default (goal_sha256) counts where both have
    # it. They shared no row when one config lacked a key.
    from more.plan.trials import settings_differ as _differ

    assert _differ({"goal": "g.npy"}, {"goal": "g.npy", "goal_sha256": "ab"}) == []
    assert _differ({"probes": 2}, {}) == [] and _differ({"probes": 3}, {}) == ["probes"]
    assert _differ({"goal_sha256": "ab"}, {"goal_sha256": "cd"}) == ["goal_sha256"]


def test_one_trial_counted_twice_is_refused(tmp_path: Path) -> None:
    a = tmp_path / "a"
    _run(a)
    with pytest.raises(MoreError, match="seed 0 was run in more than one"):
        report(ReportConfig([a, a], out=tmp_path / "rep"))


def test_a_folder_of_another_kind_is_refused(tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    (data / "manifest.json").write_text("{}")
    with pytest.raises(MoreError, match="holds an episode dataset"):
        report(ReportConfig([data]))


def test_the_success_plot_labels_its_threshold_and_counts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import more.plan.report as R

    a = tmp_path / "a"
    _run(a)
    figures: dict[str, Any] = {}
    real = R.save_figure

    def keep(fig: Any, path: Path, **kw: Any) -> Path:
        figures[Path(path).name] = [
            (t.get_text(), ax) for ax in fig.axes for t in ax.get_legend().get_texts()
        ]
        return real(fig, path, **kw)

    monkeypatch.setattr(R, "save_figure", keep)
    report(ReportConfig([a], threshold=0.012))
    labels = [text for text, _ in figures["push-fake_success.png"]]
    n = len(list((a / "push-fake" / "heuristic").glob("trial_*.json")))
    assert labels == [f"heuristic ({n} trials)", "success threshold (12 mm)"]
    ax = figures["push-fake_success.png"][0][1]
    line = next(ln for ln in ax.get_lines() if ln.get_label().startswith("success threshold"))
    assert list(line.get_xdata()) == [12.0, 12.0]
    assert [t for t, _ in figures["push-fake_cd_steps.png"]] == [f"heuristic ({n} trials)"]


def test_a_fault_is_a_failure_at_any_threshold(tmp_path: Path) -> None:
    """A trial that faulted 12 mm from its goal fails at a 15 mm report threshold (it read
    as a success there: only its distance was compared), in the table and in the success
    curve; a row judged at a threshold its trials did not run at carries a note."""
    from more.plan.trials import success_finals, summarise

    trials = [{"status": "fault", "final_cd": 0.012, "threshold": 0.01},
              {"status": "failure", "final_cd": 0.013, "threshold": 0.01},
              {"status": "success", "final_cd": 0.008, "threshold": 0.01}]  # fmt: skip
    assert summarise(trials, 0.015)["success_rate"] == pytest.approx(2 / 3)
    assert summarise(trials, 0.01)["success_rate"] == pytest.approx(1 / 3)
    assert sorted(success_finals(trials)) == [0.008, 0.013]
    a = tmp_path / "a"
    _run(a)
    res = report(ReportConfig([a], threshold=0.015))
    assert any("judged at 15 mm" in n for n in res["notes"]), res["notes"]
    assert not report(ReportConfig([a]))["notes"]
