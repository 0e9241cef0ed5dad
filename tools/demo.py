"""The main job on a small embedded default: what ``make demo`` runs.

    python -m more.tools.demo --out runs/demo

It runs every stage in order (each prints progress; a rerun resumes or skips what is done):

1. ``more sim render-rig`` a 4-camera capture of a ChArUco board held by the simulated
   Franka arm (848x480, distorted, 12 arm poses) into OUT/rig_capture;
2. ``more calib rig --world robot`` it into OUT/rig.json (+ OUT/rig_report/), and
   ``more calib check`` it on held-out frames against the rendered ground truth;
3. ``more sim generate`` a small dataset per regime into OUT/data/<regime>, and a few
   deformable episodes of held-out objects into OUT/data/<regime>-test-objects (for the
   eval's deformable rows), then ``more data info`` / ``check`` / ``show``
   (OUT/<regime>.png and .rrd);
4. ``more train`` the ``tiny`` MoRE model into OUT/model;
5. ``more eval`` it beside the ``heuristic`` baseline (and the shipped ``more-small-v1``
   and ``single-expert-small-v1`` when installed) on the test split (objects unseen in
   training) into OUT/eval.json, OUT/eval.md and OUT/eval_steps.png;
6. ``more run`` probe-then-MPC push-box trials in sim, perceiving through the rendered
   rig and the *calibrated* rig file, for MoRE and for the heuristic (OUT/mpc/), and
   ``more report`` them into OUT/mpc.json, OUT/mpc.md and OUT/push-box_*.png. With the
   shipped weights installed the planners are ``more-small-v1``, ``single-expert-small-v1``
   and the heuristic, 6 trials each; without them, the tiny model and the heuristic, 2
   trials each, and one line says why (:func:`mpc_methods`).

It ends by printing where each output is and the headline numbers.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from more.tools.cli import main as more

# (regime, episodes): small enough for a couple of minutes on 2 cores.
DEMO_DATASETS = (("rigid_np", 32), ("deform_np", 8), ("deform_p", 8))
# Held-out objects only, for the eval's deformable rows: eight episodes drawn from every
# split may hold none (seed 0 drew none of either regime), and the eval had no row.
DEMO_TEST_DATASETS = (("deform_np", 2), ("deform_p", 2))
DEMO_SEED = 0
DEMO_WORKERS = 2
DEMO_TRAIN_STEPS = 150
DEMO_BATCH = 8
DEMO_RIG_POSES = 12
DEMO_MPC_TASK = "push-box"
DEMO_MPC_TRIALS = 2
DEMO_MPC = ["--probes", "1", "--max-steps", "4"]


def _generate(regime: str, n: int, folder: Path, split: str = "all") -> list[str]:
    """``more sim generate`` of ``n`` episodes, one shard per worker (a shard is one task)."""
    cmd = ["sim", "generate", "--regime", regime, "--episodes", str(n), "--out", str(folder)]
    cmd += ["--seed", str(DEMO_SEED), "--workers", str(DEMO_WORKERS)]
    cmd += ["--shard-size", str(-(-n // DEMO_WORKERS))]
    return cmd if split == "all" else [*cmd, "--split", split]


def run(out: Path) -> int:
    t0 = time.perf_counter()
    steps: list[tuple[str, list[str]]] = []
    cap = out / "rig_capture"
    render = ["sim", "render-rig", "--scene", "board-on-robot", "--cameras", "4"]
    render += ["--poses", str(DEMO_RIG_POSES), "--resolution", "848x480", "--out", str(cap)]
    render += ["--seed", str(DEMO_SEED)]
    steps.append(("render a 4-camera rig watching a board on the robot's flange", render))
    rig = ["calib", "rig", str(cap), "--board", str(cap / "board.yaml"), "--world", "robot"]
    # The demo's own rig file, solved again from its own capture on a rerun (the same file).
    rig += ["--out", str(out / "rig.json"), "--overwrite"]
    steps.append(("calibrate the rig in the robot's frame (joint bundle adjustment)", rig))
    check = ["calib", "check", str(cap), "--rig", str(out / "rig.json")]
    steps.append(("check it on held-out views and against ground truth", check))
    for regime, n in DEMO_DATASETS:
        generate = _generate(regime, n, out / "data" / regime)
        steps.append((f"generate {n} {regime} episodes", generate))
    for regime, n in DEMO_TEST_DATASETS:
        generate = _generate(regime, n, out / "data" / f"{regime}-test-objects", "test")
        steps.append((f"generate {n} {regime} episodes of held-out objects", generate))
    steps.append(("summarise the dataset", ["data", "info", str(out / "data")]))
    steps.append(("validate every shard", ["data", "check", str(out / "data")]))
    for regime, _ in DEMO_DATASETS:
        for ext in ("png", "rrd"):
            steps.append(
                (
                    f"show a {regime} episode ({ext})",
                    [
                        "data",
                        "show",
                        str(out / "data" / regime),
                        "--episode",
                        "0",
                        "--out",
                        str(out / f"{regime}.{ext}"),
                    ],
                )
            )
    model = out / "model"
    train = ["train", "--data", str(out / "data"), "--out", str(model), "--config", "tiny"]
    train += ["--steps", str(DEMO_TRAIN_STEPS), "--batch-size", str(DEMO_BATCH)]
    train += ["--workers", "1", "--checkpoint-every", "50", "--val-every", "50"]
    if (model / "config.json").is_file():
        train.append("--resume")  # a rerun continues (or, when finished, skips) training
    steps.append((f"train the tiny MoRE model ({DEMO_TRAIN_STEPS} steps)", train))
    shipped_names = [] if missing_shipped() else [SHIPPED_MORE, SHIPPED_VANILLA]
    evaluate = ["eval", "--ckpt", str(model), *shipped_names, "heuristic"]
    evaluate += ["--data", str(out / "data"), "--split", "test", "--json", str(out / "eval.json")]
    beside = "the shipped models and the heuristic" if shipped_names else "the heuristic"
    steps.append((f"evaluate the tiny MoRE beside {beside} on unseen objects", evaluate))
    mpc = out / "mpc"
    planners, trials = mpc_methods(model)
    for title, method in planners:
        run = ["run", "--driver", "sim", "--task", DEMO_MPC_TASK, *method, "--out", str(mpc)]
        run += ["--trials", str(trials), "--perception", "rendered"]
        run += ["--rig", str(out / "rig.json"), "--rig-capture", str(cap), *DEMO_MPC]
        steps.append((f"probe-then-MPC {DEMO_MPC_TASK} with {title}, seen through the rig", run))
    steps.append(("plot and tabulate the MPC trials", ["report", str(mpc), "--out", str(out)]))
    for k, (title, argv) in enumerate(steps, 1):
        print(f"\n[{k}/{len(steps)}] {title}: more {' '.join(argv)}", flush=True)
        rc = more(argv)
        if rc != 0:
            print(f"demo: step {k} failed with exit status {rc}", file=sys.stderr)
            return rc
    print(f"\ndemo finished in {time.perf_counter() - t0:.0f} s")
    print(headline(out))
    return 0


SHIPPED_MORE, SHIPPED_VANILLA = "more-small-v1", "single-expert-small-v1"
DEMO_SHIPPED_TRIALS = 6


def missing_shipped() -> list[str]:
    """The shipped checkpoints the demo compares that are not installed."""
    from more.model import shipped

    return [n for n in (SHIPPED_MORE, SHIPPED_VANILLA) if n not in shipped.installed()]


def mpc_methods(model: Path) -> tuple[list[tuple[str, list[str]]], int]:
    """The planners the demo compares and the trials each gets.

    With the shipped ``small`` weights installed: MoRE (``more-small-v1``), the Vanilla
    single expert (``single-expert-small-v1``) and the heuristic, 6 trials each. Without
    them: the ``tiny`` model just trained and the heuristic, 2 trials each, as before,
    and one line saying why.
    """
    missing = missing_shipped()
    if not missing:
        return [
            ("the shipped MoRE (more-small-v1)", ["--ckpt", SHIPPED_MORE]),
            ("the shipped Vanilla (single-expert-small-v1)",
             ["--baseline", "single-expert", "--ckpt", SHIPPED_VANILLA]),
            ("the heuristic", ["--baseline", "heuristic", "--ckpt", SHIPPED_MORE]),
        ], DEMO_SHIPPED_TRIALS  # fmt: skip
    print(
        f"demo: {', '.join(missing)} not installed (docs/model.md, 'Shipped checkpoints'): "
        f"planning with the tiny model trained here, {DEMO_MPC_TRIALS} trials per method"
    )
    return [
        ("MoRE", ["--ckpt", str(model)]),
        ("the heuristic", ["--baseline", "heuristic", "--ckpt", str(model)]),
    ], DEMO_MPC_TRIALS


def headline(out: Path) -> str:
    """Where each output is, and the numbers that say how it went."""
    from more.core.io import read_json

    rig = read_json(out / "rig.json", "the rig file")
    ev = read_json(out / "eval.json", "the eval result")
    mpc = read_json(out / "mpc.json", "the MPC report")
    lines = ["", "outputs:"]
    for path, what in (
        ("rig.json, rig_report/", "calibrated rig (robot frame) and its report"),
        ("data/", "the generated datasets, one folder per regime (and test objects)"),
        ("<regime>.png, <regime>.rrd", "one episode per regime (plot, rerun recording)"),
        ("model/", "the tiny MoRE checkpoint, metrics.csv, TensorBoard events"),
        ("eval.json, eval.md, eval_steps.png", "the models and the heuristic, unseen objects"),
        ("mpc/", "MPC trial logs (.h5, .rrd) per task and method"),
        ("mpc.json, mpc.md, *_cd_steps.png, *_success.png", "MPC summary and Fig. 4 plots"),
    ):
        lines.append(f"  {out}/{path:<48} {what}")
    res = rig["residuals"]
    lines += ["", "headline numbers:"]
    lines.append(
        f"  rig: reprojection RMS {res['rms_px']:.3f} px over {res['observations']} corners"
    )
    for method, per in ev["methods"].items():
        rmse = ", ".join(f"{r} {v['rmse'] * 1e3:.2f}" for r, v in per.items())
        lines.append(f"  eval {method:<10} 3-step RMSE (mm): {rmse} "
                     f"(over {ev['episodes']} test episodes)")  # fmt: skip
    for task, methods in mpc["tasks"].items():
        for method, r in methods.items():
            lines.append(f"  mpc {task} {method:<10} success {r['success_rate'] * 100:.0f} %, "
                         f"final CD mean {r['final_cd_mean'] * 1e3:.1f} mm over {r['trials']} "
                         "trials")  # fmt: skip
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description="run the MoRE toolkit demo chain")
    ap.add_argument("--out", type=Path, default=Path("runs/demo"))
    return run(ap.parse_args().out)


if __name__ == "__main__":
    sys.exit(main())
