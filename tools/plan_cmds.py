"""``more run`` and ``more report``: thin wrappers over more.plan.trials and more.plan.report.

more run --driver sim --task push-box --ckpt runs/small --trials 10 --out runs/mpc
more run --driver sim --task push-box --baseline oracle --trials 10 --out runs/mpc
more run --driver sim --task push-box --ckpt runs/small --trials 100 --out runs/mpc --ray auto
more run --driver sim --task push-box --baseline heuristic --goal cloud.ply --out runs/goal
more report runs/mpc
"""

from __future__ import annotations

import itertools

from more.core.errors import MoreError
from more.plan.report import ReportConfig, markdown, report
from more.plan.trials import Factories, RunConfig, run_trials
from more.tools.args import parse


def sim_factories(cfg: RunConfig) -> Factories:
    from more.sim.driver import SimDriver, SimDriverConfig, SimOracle, check_oracle_task
    from more.sim.tasks import get_task, make_goal

    task = get_task(cfg.task, cfg.object, cfg.tool)
    if cfg.baseline == "oracle":  # before anything is written
        check_oracle_task(task)

    def setup(seed: int) -> SimDriverConfig:
        return SimDriverConfig(task, seed, cfg.perception, cfg.rig, cfg.rig_capture,
                               cfg.object_points, cfg.tool_points)  # fmt: skip

    def driver(seed: int) -> SimDriver:
        return SimDriver(setup(seed))

    def oracle(d: object) -> SimOracle:
        assert isinstance(d, SimDriver)
        return SimOracle(d)

    # Check the perception inputs (rig against capture) before any trial starts.
    first = setup(cfg.seed)
    if cfg.perception == "rendered":
        from more.sim.driver import RigPerception

        RigPerception(first).close()
    return Factories(driver, lambda s: make_goal(setup(s)), oracle)


# The planner's flags before they were declared once in MPCConfig (--mpc.*): still read.
MPC_FLAGS = {f"--{name}": f"--mpc.{name}" for name in
             ("contacts", "directions", "grasp-samples", "refine")}  # fmt: skip


def _current_flag(arg: str) -> str:
    flag, eq, value = arg.partition("=")
    return MPC_FLAGS.get(flag, flag) + eq + value


def run_cmd(argv: list[str]) -> int:
    argv = [_current_flag(a) for a in argv]
    if "--driver=real" in argv or ("--driver", "real") in itertools.pairwise(argv):
        from more.tools.robot_cmds import run_real  # its own flags: --robot, --twin, ...

        return run_real(argv)
    cfg = parse(RunConfig, argv, "more run")
    if cfg.driver == "sim":
        fac = sim_factories(cfg)
    else:
        raise MoreError(f"unknown driver {cfg.driver!r}; choose sim or real")
    res = run_trials(cfg, fac, sim_factories)
    print(
        f"{cfg.task}: {res['trials']} trials, success {res['success_rate'] * 100:.0f} %, "
        f"final CD mean {res['final_cd_mean'] * 1e3:.1f} mm, "
        f"median {res['final_cd_median'] * 1e3:.1f} mm; logs in {cfg.out / cfg.task}"
    )
    return 0


def report_cmd(argv: list[str]) -> int:
    cfg = parse(ReportConfig, argv, "more report")
    res = report(cfg)
    print(markdown(res))
    out = cfg.out or cfg.dirs[0]
    print(f"wrote {out}/mpc.json, mpc.md and the per-task PNGs")
    return 0
