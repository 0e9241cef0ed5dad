"""``more sim generate``: a thin wrapper over :func:`more.sim.generate.generate`.

more sim generate --regime rigid_np --episodes 256 --out data/rigid --seed 0 --workers 2
more sim generate --regime deform_p --episodes 64 --out data/grasp --shard 3/8   # one slice
more sim generate --regime deform_p --episodes 5000 --out /shared/grasp --ray auto  # a Ray cluster
more sim standard --out data/std --workers 2           # the standard dataset, all three regimes
"""

from __future__ import annotations

from more.sim.generate import GenerateConfig, GenerateResult, generate
from more.tools.args import parse


def render_rig_cmd(argv: list[str]) -> int:
    from more.sim.render_rig import RenderRigConfig, render_rig

    cfg = parse(RenderRigConfig, argv, "more sim render-rig")
    out = render_rig(cfg)
    print(f"{out}: {cfg.poses} frame(s) of {cfg.cameras} camera(s); ground truth in "
          f"{out / 'ground_truth.json'}")  # fmt: skip
    return 0


def _summary(result: GenerateResult) -> str:
    discarded = ", ".join(f"{k} {v}" for k, v in sorted(result.discarded.items())) or "none"
    return (
        f"{result.out}: wrote {len(result.shards_written)} shard(s) with "
        f"{result.episodes_written} episodes in {result.seconds:.1f} s; "
        f"{result.shards_skipped} shard(s) already complete; discarded attempts: {discarded}"
    )


def generate_cmd(argv: list[str]) -> int:
    cfg = parse(GenerateConfig, argv, "more sim generate")
    print(_summary(generate(cfg)))
    return 0


def standard_cmd(argv: list[str]) -> int:
    from more.sim.standard import StandardConfig

    cfg = parse(StandardConfig, argv, "more sim standard")
    for part in cfg.configs():  # one regime after the other; each resumes on its own
        print(_summary(generate(part)))
    return 0


def library_cmd(argv: list[str]) -> int:
    from more.sim.library import LibraryConfig, run_library

    cfg = parse(LibraryConfig, argv, "more sim library")
    lines, _, _ = run_library(cfg)
    print("\n".join(lines))
    differ = cfg.check and not lines[0].endswith("all as shipped")
    return 1 if differ else 0
