"""``more paper``: a thin wrapper over more.plan.paper, with the simulator's drivers.

more paper --data data/ --out runs/paper                     # the documented recipe, 20 trials
more paper --data data/ --out runs/paper-tiny --budget tiny  # minutes, the whole chain
"""

from __future__ import annotations

from more.core.errors import MoreError
from more.plan.paper import PaperConfig, run_paper
from more.tools.args import parse
from more.tools.plan_cmds import sim_factories


def check_tasks(cfg: PaperConfig) -> None:
    """The MPC stage's tasks, before the hours of training: each a task of the simulator,
    and the oracle's rigid (it replays rigid scenes only)."""
    from more.sim.tasks import get_task

    for name in cfg.tasks:
        get_task(name)
    for name in cfg.oracle_tasks:
        if get_task(name).regime != "rigid_np":
            raise MoreError(f"--oracle-tasks {name}: the oracle replays rigid scenes only")


def paper_cmd(argv: list[str]) -> int:
    cfg = parse(PaperConfig, argv, "more paper")
    check_tasks(cfg)
    res = run_paper(cfg, sim_factories)
    print(res["markdown"])
    wrote = ", mpc.json and the Fig. 4 plots" if cfg.tasks else " (no --tasks: no MPC trials)"
    print(f"wrote {cfg.out}/paper.md, paper.json, eval.json{wrote}")
    return 0
