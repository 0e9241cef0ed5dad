"""Every subcommand, given a bad command line, answers with one ``more: error:`` line.

The CLI is driven in process (``more.tools.cli.main``) through a table of bad
invocations: wrong types, negative or zero numbers, missing, wrong-kind or
truncated files, empty folders. Each must exit 2 with exactly one line starting
``more: error:`` on stderr and no traceback, and the line must say the case's phrase
(the fault it was written for, not an earlier one that its fixtures trip). tyro's
own parse errors (a wrong type, an unknown or missing option) come through
:func:`more.tools.args.parse` as one line of the shape
``more: error: <prog>: <what tyro said> (see <prog> --help)``.

The table is ``CASES`` (hand-written, ``{name}`` placeholders are the fixture
files below) plus ``parse_cases()`` (generated from each command's config: a
word for every number, an unknown option, a stray word). To cover a new
command, add its config to ``CONFIGS`` and its cases to ``CASES``; the ``more
real`` commands are covered by their own tests (``tests/real``).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import typing
from pathlib import Path

import numpy as np
import pytest

from more.tools.cli import COMMANDS, main
from tests.model.conftest import M, N, write_dataset

CONFIGS: dict[tuple[str, ...], str] = {
    ("sim", "generate"): "more.sim.generate:GenerateConfig",
    ("sim", "render-rig"): "more.sim.render_rig:RenderRigConfig",
    ("sim", "standard"): "more.sim.standard:StandardConfig",
    ("sim", "library"): "more.sim.library:LibraryConfig",
    ("data", "info"): "more.tools.data_cmds:InfoConfig",
    ("data", "check"): "more.tools.data_cmds:CheckConfig",
    ("data", "show"): "more.tools.data_cmds:ShowConfig",
    ("data", "import-runs"): "more.plan.import_runs:ImportConfig",
    ("calib", "board"): "more.tools.calib_cmds:BoardConfig",
    ("calib", "rig"): "more.calib.rig:RigConfig",
    ("calib", "check"): "more.calib.rig:CheckConfig",
    ("calib", "export"): "more.calib.export:ExportConfig",
    ("fuse",): "more.calib.fusion:FuseConfig",
    ("train",): "more.model.train:TrainConfig",
    ("eval",): "more.model.metrics:EvalConfig",
    ("ship",): "more.model.ship:ShipConfig",
    ("paper",): "more.plan.paper:PaperConfig",
    ("run",): "more.plan.trials:RunConfig",
    ("report",): "more.plan.report:ReportConfig",
}
"""Each command's config: the generated cases read its numeric fields."""

TESTED_ELSEWHERE = ("real",)
"""Command groups whose bad invocations live in their own test folder."""

# A base command line per command that is valid up to the part a generated case breaks.
BASE: dict[tuple[str, ...], str] = {
    ("sim", "generate"): "sim generate --regime rigid_np --episodes 1 --out {out}",
    ("sim", "render-rig"): "sim render-rig --scene board --out {out}",
    ("sim", "standard"): "sim standard --out {out}",
    ("sim", "library"): "sim library --out {out}.json",
    ("data", "info"): "data info {data}",
    ("data", "check"): "data check {data}",
    ("data", "show"): "data show {data} --out {out}.png",
    ("data", "import-runs"): "data import-runs {empty} --regime rigid_np --out {out}",
    ("calib", "board"): "calib board --out {out}.pdf",
    ("calib", "rig"): "calib rig {empty} --board {yaml} --out {out}",
    ("calib", "check"): "calib check {empty} --rig {json}",
    ("calib", "export"): "calib export {json} --out {out}",
    ("fuse",): "fuse {empty} --rig {json} --frame 0 --object toy --out {out}.ply",
    ("train",): f"train --data {{data}} --out {{out}} --object-points {N} --tool-points {M}",
    ("eval",): "eval --ckpt {run} --data {data}",
    ("ship",): "ship {run} --name tiny-x-v1 --data {data} --root {out}",
    ("paper",): "paper --data {data} --out {out} --budget tiny",
    ("run",): "run --task push-box --baseline heuristic --out {out}",
    ("report",): "report {empty}",
}

TRAIN = BASE[("train",)]
RUN = BASE[("run",)]
EVAL = BASE[("eval",)]

CASES: list[tuple[str, str]] = [
    # the dispatcher
    ("nosuch", "unknown command"),
    ("sim nosuch", "unknown command"),
    ("sim", "needs a command"),
    ("data", "needs a command"),
    ("calib", "needs a command"),
    # more sim library
    ("sim library --out {out}.json --workers 0", "--workers must be positive"),
    ("sim library --out {out}.json --limit -2", "--limit not negative"),
    ("sim library --out {empty}", "is a folder"),
    # a partial build never replaces the shipped library; --summary runs nothing else
    ("sim library --cached-only", "give --out FILE"),
    ("sim library --summary --check --limit 3", "give it alone"),
    # more sim standard
    ("sim standard --out {out} --recipe nope", "unknown recipe 'nope'"),
    ("sim standard --out {out} --workers -1", "workers"),
    ("sim standard --out {out} --ray nowhere", "nowhere"),
    ("sim standard --out {json}", "is a file"),
    ("sim standard --out {out} --recipe", "--recipe"),
    # more sim generate
    ("sim generate --regime rigid_np --episodes 0 --out {out}", "episodes"),
    ("sim generate --regime rigid_np --episodes -3 --out {out}", "episodes"),
    ("sim generate --regime jelly --episodes 1 --out {out}", "jelly"),
    ("sim generate --regime rigid_np --episodes 1 --backend mujoco --out {out}", "mujoco"),
    ("sim generate --regime rigid_np --episodes 1 --workers -1 --out {out}", "workers"),
    ("sim generate --regime rigid_np --episodes 1 --shard-size 0 --out {out}", "shard"),
    ("sim generate --regime rigid_np --episodes 1 --shard 3/2 --out {out}", "shard"),
    ("sim generate --regime rigid_np --episodes 1 --shard x --out {out}", "shard"),
    ("sim generate --regime rigid_np --episodes 1 --frames 0 --out {out}", "frames"),
    ("sim generate --regime rigid_np --episodes 1 --frames -2 --out {out}", "frames"),
    ("sim generate --regime rigid_np --episodes 1 --object-points 0 --out {out}", "points"),
    ("sim generate --regime rigid_np --episodes 1 --tool-points -1 --out {out}", "points"),
    ("sim generate --regime rigid_np --episodes 1 --control-hz 0 --out {out}", "hz"),
    ("sim generate --regime rigid_np --episodes 1 --control-hz 25 --out {out}", "must divide"),
    ("sim generate --regime rigid_np --episodes 1 --control-hz 0.000001 --out {out}", "divide"),
    ("sim generate --regime rigid_np --episodes 1 --seed -1 --out {out}", "--seed"),
    ("sim generate --regime rigid_np --episodes 1 --out {json}/sub", "cannot create it"),
    ("sim generate --regime rigid_np --episodes 1 --split sideways --out {out}", "sideways"),
    ("sim generate --regime rigid_np --episodes 1 --tool-split aside --out {out}", "aside"),
    ("sim generate --regime rigid_np --episodes 1 --out {run}", "training run"),
    ("sim generate --regime rigid_np --episodes 1 --out {json}", "not a folder"),
    ("sim generate --regime rigid_np --out {out}", "--episodes"),
    # more sim render-rig
    ("sim render-rig --scene moon --out {out}", "moon"),
    ("sim render-rig --scene board --cameras 0 --out {out}", "cameras"),
    ("sim render-rig --scene board --poses 0 --out {out}", "poses"),
    ("sim render-rig --scene board --poses -4 --out {out}", "poses"),
    ("sim render-rig --scene board --resolution big --out {out}", "resolution"),
    ("sim render-rig --scene board --resolution 0x0 --out {out}", "resolution"),
    ("sim render-rig --scene board --distortion wobbly --out {out}", "wobbly"),
    ("sim render-rig --scene board --supersample 0 --out {out}", "supersample"),
    ("sim render-rig --scene board --board {missing} --out {out}", "no such"),
    ("sim render-rig --scene board --board {pdf} --out {out}", "PDF"),
    ("sim render-rig --scene board --board {bad_yaml} --out {out}", "not YAML"),
    ("sim render-rig --scene board --out {dataset}", "dataset"),
    ("sim render-rig --scene board --out {run}", "training run"),
    # more data info / check / show
    ("data info {missing}", "not a folder"),
    ("data info {empty}", "no dataset here"),
    ("data info {json}", "not a folder"),
    ("data info {truncated_data}", "not a readable HDF5"),
    ("data check {missing}", "not a folder"),
    ("data check {empty}", "no dataset here"),
    ("data check {json}", "not a folder"),
    ("data check {pdf}", "not a folder"),
    ("data check", "DIR"),
    ("data show {data} --out {out}.png --frames 0", "--frames"),
    ("data show {data} --out {out}.png --frames -1", "--frames"),
    ("data show {data} --out {out}.png --episode -1", "--episode"),
    ("data show {data} --out {out}.png --episode 100000", "out of range"),
    ("data show {data} --out {out}.gif", "use .png or .rrd"),
    ("data show {data} --out {out}", "use .png or .rrd"),
    ("data show {missing} --out {out}.png", "not a folder"),
    ("data show {empty} --out {out}.png", "no dataset here"),
    ("data show {truncated_data} --out {out}.png", "not a readable HDF5"),
    ("data show {data}", "--out"),
    # more calib board
    ("calib board --out {out}.png", ".pdf"),
    ("calib board --out {out}.pdf --spec {missing}", "no such"),
    ("calib board --out {out}.pdf --spec {pdf}", "PDF"),
    ("calib board --out {out}.pdf --spec {bad_yaml}", "not YAML"),
    ("calib board --out {out}.pdf --spec {partial_yaml}", "missing board field"),
    ("calib board --out {out}.pdf --spec {json_list}", "mapping of fields"),
    ("calib board", "--out"),
    # more calib rig
    ("calib rig {empty} --board {pdf} --out {out}", "PDF"),
    ("calib rig {empty} --board {missing} --out {out}", "no such board spec"),
    ("calib rig {empty} --board {bad_yaml} --out {out}", "not YAML"),
    ("calib rig {empty} --board {partial_yaml} --out {out}", "missing board field"),
    ("calib rig {empty} --board {yaml} --out {out}", "not a capture folder"),
    ("calib rig {missing} --board {yaml} --out {out}", "not a folder"),
    ("calib rig {data} --board {yaml} --out {out}", "not a capture folder"),
    ("calib rig {json} --board {yaml} --out {out}", "not a folder"),
    ("calib rig {empty} --board {yaml} --out {out} --intrinsics guess", "--intrinsics"),
    ("calib rig {empty} --board {yaml} --out {out} --world moon", "--world"),
    ("calib rig {empty} --board {yaml} --out {out} --holdout-every -1", "--holdout-every"),
    ("calib rig {empty} --board {yaml} --out {out} --min-corners 0", "--min-corners"),
    ("calib rig {empty} --board {yaml} --out {out} --max-view-angle -5", "--max-view-angle"),
    ("calib rig {empty} --board {yaml}", "--out"),
    # more calib export
    ("calib export {missing} --out {out}", "no such rig file"),
    ("calib export {bad_json} --out {out}", "not valid JSON"),
    ("calib export {json} --out {out}", "no cameras"),
    ("calib export {json} --out {out} --format ply", "--format"),
    ("calib export {json}", "--out"),
    ("calib export {yaml} --out {out}", "not valid JSON"),
    # more calib check
    ("calib check {empty} --rig {json}", "names no board"),
    ("calib check {empty} --rig {missing}", "no such rig file"),
    ("calib check {empty} --rig {bad_json}", "not valid JSON"),
    ("calib check {empty} --rig {pdf}", "not a text file"),
    ("calib check {missing} --rig {whole_rig}", "not a folder"),
    ("calib check {data} --rig {whole_rig}", "not a capture folder"),
    ("calib check {empty} --rig {whole_rig} --board {pdf}", "PDF"),
    ("calib check {empty} --rig {json} --max-view-angle 0", "--max-view-angle"),
    ("calib check {empty}", "--rig"),
    # more fuse
    ("fuse {empty} --rig {json} --frame 0 --object toy --out {out}.ply", "not a capture folder"),
    ("fuse {missing} --rig {json} --frame 0 --object toy --out {out}.ply", "not a folder"),
    ("fuse {data} --rig {json} --frame 0 --object toy --out {out}.ply", "not a capture folder"),
    ("fuse {empty} --rig {bad_json} --frame 0 --object toy --out {out}.ply", "not valid JSON"),
    ("fuse {empty} --rig {missing} --frame 0 --object toy --out {out}.ply", "no such rig file"),
    ("fuse {empty} --rig {json} --frame -1 --object toy --out {out}.ply", "--frame"),
    ("fuse {empty} --rig {json} --frame 0 --object toy --out {out}.ply --points 0", "--points"),
    ("fuse {empty} --rig {json} --frame 0 --object 0 --out {out}.ply", "background"),
    ("fuse {empty} --rig {json} --frame 0 --object toy --out {out}.ply --points -5", "--points"),
    ("fuse {empty} --rig {json} --frame 0 --object toy --out {out}.txt", ".ply"),
    ("fuse {empty} --rig {json} --frame 0 --object toy", "--out"),
    # more train
    (f"{TRAIN} --mix rigid_np=1", "two datasets or more"),
    (f"{TRAIN} --mix rigid_np=1,deform_p=x", "--mix"),
    (f"{TRAIN} --mix rigid_np=1,nowhere=1", "--mix nowhere"),
    ("data import-runs {empty} --regime soft --out {out}", "--regime"),
    ("data import-runs {empty} --regime rigid_np --out {out}", "no trial log"),
    ("data import-runs {data} --regime rigid_np --out {out}", "no trial log"),
    (f"{TRAIN} --lr -1", "--lr"),
    (f"{TRAIN} --seed -1", "--seed"),
    (f"{TRAIN} --seed 99999999", "--seed"),
    (f"{TRAIN} --lr 0", "--lr"),
    (f"{TRAIN} --lr nan", "--lr"),
    (f"{TRAIN} --steps 0", "--steps"),
    (f"{TRAIN} --steps -5", "--steps"),
    (f"{TRAIN} --batch-size 0", "--batch-size"),
    (f"{TRAIN} --weight-decay -0.1", "--weight-decay"),
    (f"{TRAIN} --lr-warmup -1", "--lr-warmup"),
    (f"{TRAIN} --lr-final-ratio 2", "--lr-final-ratio"),
    (f"{TRAIN} --clip 0", "--clip"),
    (f"{TRAIN} --gate-weight -1", "--gate-weight"),
    (f"{TRAIN} --warmup-fraction 1.5", "--warmup-fraction"),
    (f"{TRAIN} --workers -1", "--workers"),
    (f"{TRAIN} --log-every 0", "--log-every"),
    (f"{TRAIN} --val-every 0", "--val-every"),
    (f"{TRAIN} --val-batches 0", "--val-batches"),
    (f"{TRAIN} --checkpoint-every 0", "--checkpoint-every"),
    (f"{TRAIN} --threads -2", "--threads"),
    (f"{TRAIN} --config huge", "huge"),
    (f"{TRAIN} --method magic", "magic"),
    (f"{TRAIN} --device tpu", "--device"),
    (f"{TRAIN} --amp maybe", "--amp"),
    (f"{TRAIN} --pretrained-static {{missing}}", "no such file"),
    (f"{TRAIN} --init {{missing}}", "not a run folder (no such folder"),  # wrote the run's config
    # refused inside the training loop, after --out was claimed and config.json written
    (f"{TRAIN} --amp on --device cpu", "--amp on needs a GPU with bfloat16"),
    # a recipe's flag at its default value looked unset, and the recipe replaced it
    (f"{TRAIN} --recipe small-v1 --steps 2000", "--recipe small-v1 sets --steps 3000"),
    (f"{TRAIN} --recipe=small-v1 --config tiny", "sets --config small"),
    (f"{TRAIN} --recipe nope --recipe small-v1 --steps 2000", "sets --steps 3000"),  # the last
    ("train --data {data} --out {out} --object-points 0", "--object-points"),
    ("train --data {data} --out {out}", "object / "),  # the data has 64/16, tiny wants 512/100
    (
        f"train --data {{missing}} --out {{out}} --object-points {N} --tool-points {M}",
        "not a folder",
    ),
    (
        f"train --data {{empty}} --out {{out}} --object-points {N} --tool-points {M}",
        "no dataset here",
    ),
    (f"train --data {{run}} --out {{out}} --object-points {N} --tool-points {M}", "training run"),
    (
        f"train --data {{truncated_data}} --out {{out}} --object-points {N} --tool-points {M}",
        "not a readable HDF5",
    ),
    (f"train --data {{data}} --out {{dataset}} --object-points {N} --tool-points {M}", "dataset"),
    (f"train --data {{data}} --out {{json}} --object-points {N} --tool-points {M}", "file"),
    (f"train --data {{data}} --out {{run}} --object-points {N} --tool-points {M}", "--resume"),
    (f"{TRAIN} --resume", "nothing to resume"),
    ("train --out {out}", "--data"),
    # more eval
    ("eval --data {data}", "--ckpt"),
    (f"{EVAL} --split holdout", "holdout"),
    (f"{EVAL} --batch-episodes 0", "--batch-episodes"),
    (f"{EVAL} --max-episodes -1", "--max-episodes"),
    (f"{EVAL} --threads -1", "--threads"),
    (f"{EVAL} --device tpu", "--device"),
    (f"{EVAL} --precision fp16", "--precision"),
    (f"{EVAL} --json {{out}}.txt", ".json"),
    ("eval --ckpt {missing} --data {data}", "not a run folder"),
    ("eval --ckpt {empty} --data {data}", "not a run folder"),
    ("eval --ckpt {dataset} --data {data}", "dataset"),
    ("eval --ckpt {bad_run} --data {data}", "not valid JSON"),
    ("eval --ckpt {run} --data {missing}", "not a folder"),
    ("eval --ckpt {run} --data {empty}", "no dataset here"),
    ("eval --ckpt {run} --data {run}", "training run"),
    ("eval --ckpt {run} --data {truncated_data}", "not a readable HDF5"),
    ("eval --ckpt heuristic --data {empty}", "no dataset here"),
    ("eval --ckpt more-large-v9 --data {data}", "the shipped ones are"),
    ("eval --ckpt more-small-v1 --data {data}", "regenerate the data"),
    (f"{EVAL} --device cuda:x", "--device"),
    # more ship
    ("ship {run} --name Bad_Name --data {data} --root {out}", "a shipped name"),
    ("ship {run} --name a-v1 --data {data} --root {out} --check-episodes 0", "--check-episodes"),
    ("ship {dataset} --name a-v1 --data {data} --root {out}", "dataset"),
    ("ship {run} --name a-v1 --data {run} --root {out}", "training run"),
    # more paper
    ("paper --data {data} --out {out} --budget huge", "unknown budget"),
    ("paper --data {data} --out {out} --methods magic", "--methods"),
    ("paper --data {data} --out {out} --steps 0", "--steps"),
    ("paper --data {data} --out {out} --trials 0", "--trials"),
    # the MPC stage's tasks, checked before the training (they were refused after it)
    ("paper --data {data} --out {out} --budget tiny --tasks foo", "unknown task 'foo'"),
    ("paper --data {data} --out {out} --budget tiny --oracle-tasks push-toy", "rigid scenes"),
    # more run
    (f"{RUN} --trials 0", "--trials"),
    (f"{RUN} --device cuda:99", "--device cuda:99"),  # a baseline's run asks for it too
    (f"{RUN} --trials -2", "--trials"),
    (f"{RUN} --max-steps 0", "max_steps"),
    (f"{RUN} --probes -1", "probes"),
    (f"{RUN} --threshold 0", "threshold"),
    (f"{RUN} --threshold -0.01", "threshold"),
    (f"{RUN} --threshold nan", "threshold"),
    ("run --task push-toy --baseline oracle --out {out}", "rigid scenes only"),
    (f"{RUN} --probe-m -0.01", "probe_m"),
    (f"{RUN} --mpc.refine-elites 0", "refine_elites"),
    (f"{RUN} --mpc.temperature 0", "temperature"),
    (f"{RUN} --mpc.push-m -0.03", "push_m"),
    (f"{RUN} --mpc.cube-m 0", "cube_m"),
    (f"{RUN} --mpc.contacts 0", "contacts"),
    (f"{RUN} --contacts 0", "contacts"),  # the flag's name before --mpc.contacts
    (f"{RUN} --mpc.directions 0", "directions"),
    (f"{RUN} --mpc.grasp-samples 0", "grasp_samples"),
    (f"{RUN} --mpc.refine annealing", "annealing"),
    (f"{RUN} --object-points 0", "--object-points"),
    (f"{RUN} --tool-points -1", "--tool-points"),
    (f"{RUN} --threads -1", "--threads"),
    (f"{RUN} --precision half", "--precision"),
    (f"{RUN} --perception telepathy", "telepathy"),
    (f"{RUN} --driver quantum", "quantum"),
    (f"{RUN} --object no-such-object", "unknown object id"),
    ("run --task push-cat --baseline heuristic --out {out}", "push-cat"),
    ("run --task push-box --baseline magic --out {out}", "magic"),
    ("run --task push-box --out {out}", "--ckpt"),
    ("run --task push-box --ckpt {missing} --out {out}", "not a run folder"),
    ("run --task push-box --ckpt {empty} --out {out}", "not a run folder"),
    ("run --task push-box --ckpt {dataset} --out {out}", "dataset"),
    ("run --task push-box --ckpt {bad_run} --out {out}", "not valid JSON"),
    (f"{RUN} --goal {{missing_npy}}", "no such goal"),
    (f"{RUN} --goal {{pickled_npy}}", "not a .npy point cloud"),
    (f"{RUN} --goal {{truncated_npy}}", "not a .npy point cloud"),
    (f"{RUN} --goal {{flat_npy}}", "(N, 3)"),
    (f"{RUN} --goal {{nan_npy}}", "non-finite"),
    (f"{RUN} --goal {{text_npy}}", "not a .npy point cloud"),
    (f"{RUN} --goal {{bad_ply}}", "no points"),
    (f"{RUN} --goal {{json}}", ".ply or a .npy"),
    (f"{RUN} --goal {{empty}}", ".ply or a .npy"),
    (f"{RUN} --perception rendered", "--rig"),
    ("run --task push-box --baseline heuristic --out {dataset}", "dataset"),
    ("run --task push-box --baseline heuristic --out {data}", "not empty"),
    ("run --task push-box --baseline heuristic --out {run}", "training run"),
    ("run --task push-box --baseline heuristic --out {json}", "file"),
    ("run --baseline heuristic --out {out}", "--task"),
    # more report
    ("report", "at least one"),
    ("report {empty}", "no trials"),
    ("report {empty} --out {dataset}", "holds an episode dataset"),
    ("report {missing}", "no such folder"),
    ("report {dataset}", "dataset"),
    ("report {data}", "no trials"),
    ("report {run}", "training run"),
    ("report {bad_trials}", "not a trial summary"),
    ("report {bad_json_trials}", "not valid JSON"),
    ("report {empty} --threshold 0", "--threshold"),
    ("report {empty} --threshold -1", "--threshold"),
]


def _resolve(target: str) -> type:
    import importlib

    module, name = target.split(":")
    cls: type = getattr(importlib.import_module(module), name)
    return cls


def _numeric_flags(cls: type, prefix: str = "") -> list[str]:
    """``--flag`` of every int or float field (nested configs included)."""
    hints = typing.get_type_hints(cls)
    flags = []
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        args = set(typing.get_args(hint)) or {hint}
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            # RunConfig's episode options take no prefix; those nested deeper take theirs.
            flags += _numeric_flags(hint, "" if f.name == "episode" else f"{prefix}{f.name}.")
        elif args & {int, float} and bool not in args:
            flags.append(f"--{prefix}{f.name.replace('_', '-')}")
    return flags


def parse_cases() -> list[tuple[str, str]]:
    """For every command: a word where a number goes, an unknown option, a stray word."""
    cases: list[tuple[str, str]] = []
    for words, target in CONFIGS.items():
        base = BASE[words]
        for flag in _numeric_flags(_resolve(target)):
            cases.append((f"{base} {flag} twelve", flag))
        cases.append((f"{base} --no-such-option 1", "--no-such-option"))
        if words not in (("report",), ("data", "info"), ("data", "check")):  # take several DIRs
            cases.append((f"{base} stray-word", "stray-word"))
    return cases


ALL_CASES = CASES + parse_cases()


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("bad")
    data = write_dataset(root / "data", per_regime=4)
    run = root / "run"
    argv = ["train", "--data", str(data), "--out", str(run), "--steps", "1", "--batch-size", "2"]
    argv += ["--object-points", str(N), "--tool-points", str(M), "--workers", "0", "--no-progress"]
    assert main(argv) == 0
    bad_run = root / "bad_run"
    bad_run.mkdir()
    (bad_run / "config.json").write_text('{"model": {"name": "ti')  # truncated
    truncated = root / "truncated_data"
    shutil.copytree(data / "rigid_np", truncated)
    for shard in sorted(truncated.glob("*.h5")):
        shard.write_bytes(shard.read_bytes()[:700])
    (root / "empty").mkdir()
    np.save(root / "pickled.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    np.save(root / "flat.npy", np.zeros((10, 2)))
    nan = np.zeros((10, 3))
    nan[2, 1] = np.nan
    np.save(root / "nan.npy", nan)
    np.save(root / "whole.npy", np.zeros((100, 3)))
    (root / "truncated.npy").write_bytes((root / "whole.npy").read_bytes()[:90])
    (root / "text.npy").write_text("0 0 0\n1 1 1\n")
    (root / "bad.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\n")
    (root / "board.pdf").write_bytes(b"%PDF-1.4\n\xe2\xe3\xcf\xd3\n1 0 obj\n")
    (root / "bad.yaml").write_text("squares_x: [1, 2\n")
    (root / "partial.yaml").write_text("squares_x: 8\n")
    (root / "list.yaml").write_text("- 1\n- 2\n")
    (root / "board.yaml").write_text(  # a whole board spec, so the case's own fault shows
        "squares_x: 8\nsquares_y: 6\nsquare_length: 0.045\nmarker_length: 0.034\n"
        "dictionary: DICT_5X5_100\nlegacy_pattern: false\n"
    )
    (root / "rig.json").write_text('{"cameras": {}}')
    board = {"squares_x": 8, "squares_y": 6, "square_length": 0.045, "marker_length": 0.034,
             "dictionary": "DICT_5X5_100", "legacy_pattern": False}  # fmt: skip
    (root / "whole_rig.json").write_text(  # passes the rig's own checks: the capture's show
        json.dumps({"cameras": {}, "board": board, "fit_frames": []})
    )
    (root / "bad.json").write_text('{"cameras": ')
    trials = root / "bad_trials" / "push-box" / "heuristic"
    trials.mkdir(parents=True)
    (trials / "trial_0000.json").write_text('{"seed": 0}')
    broken = root / "bad_json_trials" / "push-box" / "heuristic"
    broken.mkdir(parents=True)
    (broken / "trial_0000.json").write_text('{"task": "push-box", "meth')
    names = {
        "data": data, "dataset": data / "rigid_np", "run": run, "bad_run": bad_run,
        "truncated_data": truncated,
        "empty": root / "empty", "missing": root / "nothing-here",
        "missing_npy": root / "nothing.npy", "pickled_npy": root / "pickled.npy",
        "flat_npy": root / "flat.npy", "nan_npy": root / "nan.npy",
        "truncated_npy": root / "truncated.npy", "text_npy": root / "text.npy",
        "bad_ply": root / "bad.ply", "pdf": root / "board.pdf", "bad_yaml": root / "bad.yaml",
        "partial_yaml": root / "partial.yaml", "json_list": root / "list.yaml",
        "yaml": root / "board.yaml", "json": root / "rig.json", "bad_json": root / "bad.json",
        "whole_rig": root / "whole_rig.json",
        "bad_trials": root / "bad_trials", "bad_json_trials": root / "bad_json_trials",
    }  # fmt: skip
    return {k: str(v) for k, v in names.items()}


def test_the_table_covers_every_command() -> None:
    assert len(ALL_CASES) >= 200
    for words in COMMANDS:
        if words[0] in TESTED_ELSEWHERE:
            continue
        assert words in CONFIGS, f"more {' '.join(words)}: add its config and cases here"
        n = sum(c[0].startswith(" ".join(words) + " ") for c in ALL_CASES)
        assert n >= 5, f"more {' '.join(words)} has only {n} bad invocations"


@pytest.mark.parametrize(("template", "phrase"), ALL_CASES)
def test_a_bad_invocation_gives_one_error_line(
    template: str,
    phrase: str,
    files: dict[str, str],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    argv = template.format(out=tmp_path / "out", **files).split()
    code = main(argv)
    err = capsys.readouterr().err
    errors = [ln for ln in err.splitlines() if ln.startswith("more: error:")]
    assert code == 2 and len(errors) == 1 and "Traceback" not in err, (code, err)
    assert phrase in errors[0], errors[0]
    # A refused start leaves nothing behind.
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
