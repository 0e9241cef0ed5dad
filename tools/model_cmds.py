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


def _option(argv: list[str], field: str) -> tuple[int, int] | None:
    """Where option ``field`` is last in ``argv`` (the parse keeps the last): ``(index,
    count)`` of ``--opt V`` or ``--opt=V`` (either spelling of its dashes), or None."""
    names = {"--" + field.replace("_", "-"), "--" + field}
    found = None
    for i, a in enumerate(argv):
        if a in names:
            found = (i, 2)
        elif a.split("=", 1)[0] in names and "=" in a:
            found = (i, 1)
    return found


def check_recipe_flags(argv: list[str]) -> None:
    """A flag that ``--recipe`` sets, given with another value than the recipe's, is
    refused. :func:`~more.model.recipes.apply_recipe` sees only the parsed values, so a
    flag at its default looked unset and was replaced without a word (``--recipe
    small-v1 --steps 2000`` trained 3000)."""
    from more.model.recipes import RECIPES, recipe_conflict

    at = _option(argv, "recipe")
    if at is None or at[0] + at[1] > len(argv):
        return  # no recipe (or no value: the parse says so)
    i, n = at
    name = argv[i + 1] if n == 2 else argv[i].split("=", 1)[1]
    if name not in RECIPES:
        return  # the parse refuses it, naming the recipes
    rest = list(argv)
    while (where := _option(rest, "recipe")) is not None:  # every --recipe out
        rest = rest[: where[0]] + rest[where[0] + where[1] :]
    given = [f for f in RECIPES[name] if _option(rest, f) is not None]
    if not given:
        return
    typed = parse(TrainConfig, rest, "more train")  # the values as given, no recipe
    for f in given:
        if getattr(typed, f) != RECIPES[name][f]:
            raise recipe_conflict(name, f, getattr(typed, f))


def train_cmd(argv: list[str]) -> int:
    check_recipe_flags(argv)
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
