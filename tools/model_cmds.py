"""``more train`` and ``more eval``: thin wrappers over more.model.train and more.model.metrics.

more train --data data/ --config small --out runs/small
torchrun --nproc-per-node 2 -m more.tools.cli train --data data/ --config small --out runs/ddp
more eval --ckpt runs/small runs/single heuristic --data data/ --split test --json eval.json
more eval --ckpt runs/small heuristic --data /shared/data --split test --ray auto  # Ray tasks
more eval --ckpt more-small-v1 single-expert-small-v1 heuristic --data data/   # shipped weights
more train --recipe small-v1 --data data/ --out runs/more-small-v1
more ship runs/more-small-v1 --name more-small-v1 --data data/
"""

from __future__ import annotations

from more.model.metrics import EvalConfig, gap_notes, run_eval
from more.model.train import TrainConfig, describe, train
from more.tools.args import parse


def train_cmd(argv: list[str]) -> int:
    cfg = parse(TrainConfig, argv, "more train")
    result = train(cfg)
    print(describe(result))
    return 0


def eval_cmd(argv: list[str]) -> int:
    cfg = parse(EvalConfig, argv, "more eval")
    res, md = run_eval(cfg)
    print(md)
    for line in gap_notes(res):
        print(line)
    if cfg.json is not None:
        print(f"wrote {cfg.json}, {cfg.json.with_suffix('.md')} and the per-step plot")
    return 0


def ship_cmd(argv: list[str]) -> int:
    from more.model.ship import ShipConfig, describe, ship

    cfg = parse(ShipConfig, argv, "more ship")
    print(describe(ship(cfg)))
    return 0
