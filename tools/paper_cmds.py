"""``more paper``: a thin wrapper over more.plan.paper, with the simulator's drivers.

more paper --data data/ --out runs/paper                     # the documented recipe, 20 trials
more paper --data data/ --out runs/paper-tiny --budget tiny  # minutes, the whole chain
"""

from __future__ import annotations

from more.plan.paper import PaperConfig, run_paper
from more.tools.args import parse
from more.tools.plan_cmds import sim_factories


def check_tasks(cfg: PaperConfig) -> None:
    """The MPC stage's tasks, before the hours of training: each a task of the simulator,
    and the oracle's rigid (it replays rigid scenes only)."""
    from more.sim.driver import check_oracle_task
    from more.sim.tasks import get_task

    for name in cfg.tasks:
        get_task(name)
    for name in cfg.oracle_tasks:
        check_oracle_task(get_task(name))


def paper_cmd(argv: list[str]) -> int:
    cfg = parse(PaperConfig, argv, "more paper")
    check_tasks(cfg)
    res = run_paper(cfg, sim_factories)
    print(res["markdown"])
    wrote = ", mpc.json and the Fig. 4 plots" if cfg.tasks else " (no --tasks: no MPC trials)"
    print(f"wrote {cfg.out}/paper.md, paper.json, eval.json{wrote}")
    return 0
