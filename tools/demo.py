"""The main job on a small embedded default: what ``make demo`` runs.

    python -m more.tools.demo --out runs/demo

It runs, in order (each step prints progress; a rerun resumes or skips what is done):

0. ``more sim render-rig`` a 4-camera ChArUco capture (848x480, 12 board poses) into
   OUT/rig_capture, ``more calib rig`` it into OUT/rig.json (+ OUT/rig_report/) and
   ``more calib check`` it on held-out frames against the rendered ground truth;
1. ``more sim generate`` a small dataset per regime into OUT/data/<regime>;
2. ``more data info`` and ``more data check`` on OUT/data;
3. ``more data show`` one episode per regime as OUT/<regime>.png and .rrd;
4. ``more train`` the ``tiny`` MoRE model on OUT/data into OUT/model;
5. ``more eval`` it beside the ``heuristic`` baseline on the test split (objects unseen
   in training) into OUT/eval.json, OUT/eval.md and OUT/eval_steps.png.

Planning (probe-then-MPC) joins the chain when its stage lands.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from more.tools.cli import main as more

# (regime, episodes): small enough for a couple of minutes on 2 cores.
DEMO_DATASETS = (("rigid_np", 32), ("deform_np", 8), ("deform_p", 8))
DEMO_SEED = 0
DEMO_WORKERS = 2
DEMO_TRAIN_STEPS = 150
DEMO_BATCH = 8


def run(out: Path) -> int:
    t0 = time.perf_counter()
    steps: list[tuple[str, list[str]]] = []
    cap = out / "rig_capture"
    render = ["sim", "render-rig", "--scene", "board", "--cameras", "4", "--poses", "12"]
    render += ["--resolution", "848x480", "--out", str(cap), "--seed", str(DEMO_SEED)]
    steps.append(("render a 4-camera board rig", render))
    rig = ["calib", "rig", str(cap), "--board", str(cap / "board.yaml")]
    rig += ["--out", str(out / "rig.json")]
    steps.append(("calibrate the rig (joint bundle adjustment)", rig))
    check = ["calib", "check", str(cap), "--rig", str(out / "rig.json")]
    steps.append(("check it on held-out views and against ground truth", check))
    for regime, n in DEMO_DATASETS:
        steps.append(
            (
                f"generate {n} {regime} episodes",
                [
                    "sim",
                    "generate",
                    "--regime",
                    regime,
                    "--episodes",
                    str(n),
                    "--out",
                    str(out / "data" / regime),
                    "--seed",
                    str(DEMO_SEED),
                    "--workers",
                    str(DEMO_WORKERS),
                    "--shard-size",
                    "8",
                ],
            )
        )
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
    evaluate = ["eval", "--ckpt", str(model), "heuristic", "--data", str(out / "data")]
    evaluate += ["--split", "test", "--json", str(out / "eval.json")]
    steps.append(("evaluate MoRE beside the heuristic on unseen objects", evaluate))
    for k, (title, argv) in enumerate(steps, 1):
        print(f"\n[{k}/{len(steps)}] {title}: more {' '.join(argv)}", flush=True)
        rc = more(argv)
        if rc != 0:
            print(f"demo: step {k} failed with exit status {rc}", file=sys.stderr)
            return rc
    print(f"\ndemo finished in {time.perf_counter() - t0:.0f} s; outputs in {out}/")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description="run the MoRE toolkit demo chain")
    ap.add_argument("--out", type=Path, default=Path("runs/demo"))
    return run(ap.parse_args().out)


if __name__ == "__main__":
    sys.exit(main())
