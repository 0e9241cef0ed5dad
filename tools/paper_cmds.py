"""``more paper``: a thin wrapper over more.plan.paper, with the simulator's drivers.

more paper --data data/ --out runs/paper                     # the documented recipe, 20 trials
more paper --data data/ --out runs/paper-tiny --budget tiny  # minutes, the whole chain
"""

from __future__ import annotations

from more.plan.paper import PaperConfig, run_paper
from more.tools.args import parse
from more.tools.plan_cmds import sim_factories


def paper_cmd(argv: list[str]) -> int:
    cfg = parse(PaperConfig, argv, "more paper")
    res = run_paper(cfg, sim_factories)
    print(res["markdown"])
    print(f"wrote {cfg.out}/paper.md, paper.json, eval.json, mpc.json and the Fig. 4 plots")
    return 0
