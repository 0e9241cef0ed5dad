"""``more paper`` end to end on tiny settings: every method trained alike and resumable,
the tables in the paper's layout, Fig. 4's trials on the same seeds, Wilson intervals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binomtest

from more.model.checkpoint import latest
from more.plan import paper as P
from more.plan.trials import Factories, RunConfig
from tests.model.conftest import M, N, write_dataset
from tests.plan.conftest import FakeDriver, box_cloud


class SmallFakeDriver(FakeDriver):
    """The fake push world with the analytic dataset's point counts."""

    object_points = N
    tool_points = M


def _factories(cfg: RunConfig) -> Factories:
    goal = box_cloud(N) + np.array([0.02, 0.0, 0.0], np.float32)
    return Factories(lambda seed: SmallFakeDriver(), lambda seed: goal, None)


@pytest.mark.parametrize(("wins", "n"), [(0, 10), (5, 10), (19, 20), (20, 20), (3, 7)])
def test_wilson_interval_matches_scipy(wins: int, n: int) -> None:
    ci = binomtest(wins, n).proportion_ci(confidence_level=0.95, method="wilson")
    np.testing.assert_allclose(P.wilson(wins, n), (ci.low, ci.high), atol=1e-9)


def _ev(cd: dict[str, list[float]], gate: list[float]) -> dict[str, object]:
    """An evaluation of the methods ``cd`` names: CD per regime in mm², RMSE its square root."""
    rows = {
        m: {r: {"rmse": 1e-3 * np.sqrt(c), "cd": 1e-6 * c, "rigidity": 1e-9, "laplacian": None}
            for r, c in zip(P.REGIMES, v, strict=True)}
        for m, v in cd.items()
    }  # fmt: skip
    gates = {"more": dict(zip(P.REGIMES, gate, strict=True))}
    return {"methods": rows, "long": rows, "split": "test", "episodes": 3,
            "gate_accuracy_by_method": gates}  # fmt: skip


def test_claims_are_computed_from_the_numbers() -> None:
    met = _ev({"more": [1, 1, 1], "single-expert": [2, 0.5, 2], "heuristic": [3, 3, 3],
               "implicit-moe": [2, 2, 0.5]}, [1.0, 0.98, 0.99])  # fmt: skip
    lines = P.claims(met)
    assert [ln.split(":")[0] for ln in lines if ln.startswith("- ")] == ["- met"] * 5
    assert any("implicit-moe worse than MoRE" in ln and "CD on 2 of 3" in ln
               and "rigidity on rigid_np 1e-06 vs 1e-06 mm" in ln for ln in lines)  # fmt: skip
    # Each claim misses on its own numbers: a regime where MoRE is not below the
    # heuristic, single-expert ahead on 2 regimes, an ablation ahead on 2, a low gate,
    # a rigid expert that bends.
    missed = _ev({"more": [1, 1, 1], "single-expert": [2, 0.5, 0.5], "heuristic": [3, 3, 0.9],
                  "implicit-moe": [2, 0.5, 0.5]}, [1.0, 0.96, 0.99])  # fmt: skip
    missed["methods"]["more"]["rigid_np"]["rigidity"] = 2e-6  # type: ignore[index]
    lines = P.claims(missed)
    flagged = [ln for ln in lines if ln.startswith("- **missed**")]
    assert len(flagged) == 5, lines
    assert any("deform_np 96.0 %" in ln for ln in flagged)
    assert any("rigid_np 2e-06 m" in ln for ln in flagged)
    md, _ = P.tables(missed, {"tasks": {}, "threshold": 0.01})
    assert "## Checks on these numbers" in md and "| deform_p | implicit-moe |" in md


def test_claims_count_a_missing_regime_or_nan_as_not_below() -> None:
    ev = _ev({"more": [1, 1, 1], "heuristic": [3, 3, 3]}, [1.0, 1.0, 1.0])
    del ev["methods"]["heuristic"]["deform_p"]  # type: ignore[index]
    assert P.claims(ev)[3].startswith("- **missed**: MoRE below the heuristic")
    ev = _ev({"more": [1, float("nan"), 1], "heuristic": [3, 3, 3]}, [1.0, 1.0, 1.0])
    assert "CD on 2 of 3" in P.claims(ev)[3] and "**missed**" in P.claims(ev)[3]
    # A gate figure missing for a regime is not a pass; no MoRE row, no checks.
    ev = _ev({"more": [1, 1, 1]}, [1.0, 1.0, 1.0])
    del ev["gate_accuracy_by_method"]["more"]["deform_p"]  # type: ignore[index]
    assert "**missed**" in P.claims(ev)[-1] and "deform_p —" in P.claims(ev)[-1]
    assert P.claims(_ev({"heuristic": [3, 3, 3]}, [1.0, 1.0, 1.0])) == []


def _fake_run(run: Path, step: int, weights: bytes) -> None:
    folder = run / "checkpoints" / f"step-{step:08d}"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "model.safetensors").write_bytes(weights)
    (run / "checkpoints" / "latest.json").write_text(json.dumps({"step": step, "dir": folder.name}))


def test_evaluation_is_reused_only_for_the_same_checkpoints(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    data, out = tmp_path / "data", tmp_path / "paper"
    (data / "rigid").mkdir(parents=True)
    (data / "rigid" / "manifest.json").write_text("{}")
    out.mkdir()
    runs = {"more": out / "runs" / "more"}
    _fake_run(runs["more"], 2, b"a")
    calls: list[int] = []

    def fake_eval(ev: object) -> tuple[dict[str, object], None]:
        calls.append(1)
        (out / "eval.json").write_text(json.dumps({"methods": {"n": len(calls)}}))
        return {"methods": {"n": len(calls)}}, None

    monkeypatch.setattr(P, "run_eval", fake_eval)
    cfg = P.PaperConfig(data=data, out=out, budget="tiny", progress=False)
    assert P.evaluate_all(cfg, runs)["methods"] == {"n": 1}
    assert P.evaluate_all(cfg, runs)["methods"] == {"n": 1}  # reused
    _fake_run(runs["more"], 2, b"bb")  # trained again to the same step
    assert P.evaluate_all(cfg, runs)["methods"] == {"n": 2}
    (data / "rigid" / "manifest.json").write_text('{"episodes": 1}')  # the data changed
    assert P.evaluate_all(cfg, runs)["methods"] == {"n": 3}
    (out / "eval.json").write_text(json.dumps({"methods": {"by": "hand"}}))  # replaced
    assert P.evaluate_all(cfg, runs)["methods"] == {"n": 4}
    (out / "eval_inputs.json").write_text("{not json")
    assert P.evaluate_all(cfg, runs)["methods"] == {"n": 5}
    assert P.evaluate_all(cfg, runs)["methods"] == {"n": 5}


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_paper_runs_end_to_end_and_resumes(tmp_path: Path) -> None:
    data = write_dataset(tmp_path / "data", per_regime=5)
    out = tmp_path / "paper"
    cfg = P.PaperConfig(data=data, out=out, budget="tiny", steps=2, trials=2, tasks=("fake",),
                        oracle_tasks=(), progress=False)  # fmt: skip
    res = P.run_paper(cfg, _factories)
    # Every learned method trained with the same budget; the heuristic is a row.
    for method in P.LEARNED:
        found = latest(out / "runs" / method)
        assert found is not None and found[0] == 2, method
    ev = json.loads((out / "eval.json").read_text())
    assert set(ev["methods"]) == {*P.LEARNED, "heuristic"}
    md = (out / "paper.md").read_text()
    assert "## Table II" in md and "## Table III" in md and "## Fig. 4" in md
    for method in (*P.LEARNED, "heuristic"):
        assert f"| rigid_np | {method} |" in md
    # Fig. 4: MoRE, Vanilla and the heuristic on the same seeds, each with its interval.
    fig = res["fig4"]["fake"]
    assert set(fig) == {"more", "single-expert", "heuristic"}
    seeds = {
        m: sorted(p.name for p in (out / "mpc" / "fake" / m).glob("trial_*.json")) for m in fig
    }
    assert len({tuple(s) for s in seeds.values()}) == 1 and len(seeds["more"]) == 2
    for r in fig.values():  # the interval of the trials' own counts (scipy checks wilson)
        assert r["trials"] == 2 and r["successes"] == round(r["success_rate"] * 2)
        assert r["wilson95"] == list(P.wilson(r["successes"], 2))
    # A rerun skips what is done: the same runs, trials and tables.
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*.safetensors")}
    evaluated = (out / "eval.json").stat().st_mtime_ns
    P.run_paper(cfg, _factories)
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.safetensors")} == stamps
    assert (out / "eval.json").stat().st_mtime_ns == evaluated
    # More steps resume every run from its checkpoint rather than starting again (the
    # trials of the 2-step models stay theirs: more run refuses to mix checkpoints).
    more_steps = P.PaperConfig(**{**cfg.__dict__, "steps": 3})
    runs = P.train_all(more_steps)
    for method in P.LEARNED:
        found = latest(out / "runs" / method)
        assert found is not None and found[0] == 3
    # ... and the evaluation of the 2-step checkpoints is not reused for them.
    P.evaluate_all(more_steps, runs)
    assert (out / "eval.json").stat().st_mtime_ns > evaluated
    saved = json.loads((out / "eval_inputs.json").read_text())
    assert saved["inputs"]["checkpoints"]["more"]["step"] == 3
