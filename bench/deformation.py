"""How much do generated episodes deform their object? The first library against the new one.

Generates deformable episodes through the generator (``simulate_with_retries``, the
same seeds for both) twice in one run:

- ``old``: the first 11 deformables (the 10 of their train split), Young's modulus
  15-120 kPa and the 7 first tools (generator version 2);
- ``new``: the whole deformable library (train split), 3-30 kPa and the train tools.

Deformation of an episode: over 64 of its material points, each point's largest change
of distance to any other point over the episode (``max_t max_j |d_ij(t) - d_ij(0)|``),
then the median over the points. A rigid motion gives 0. The table prints its median
and quartiles over the episodes, and the share of attempts discarded (by reason).

    .venv/bin/python bench/deformation.py --episodes 24 --regimes deform_np deform_p
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from more.sim import assets as A
from more.sim import generate as G
from more.sim import interactions as I

POINTS = 64


def deformation(points: np.ndarray) -> float:
    """Median over points of the largest change of pairwise distance, (T, N, 3) -> metres."""
    d = np.linalg.norm(points[:, :, None] - points[:, None], axis=-1)  # (T, N, N)
    return float(np.median(np.abs(d - d[:1]).max(axis=(0, 2))))


@contextmanager
def old_library() -> Iterator[None]:
    """The generator's draws as in version 2: first 11 objects (their train split), the
    stiffer range, the 7 first tools. The generator draws its tools through
    ``I.tools_for``, so that is what is swapped (swapping ``TOOLS_BY_ACTION`` alone left
    the new tools in)."""
    saved = (A.DEFORM_IDS, I.SOFT_YOUNGS_PA, I.TOOLS_BY_ACTION, I.tools_for)
    A.DEFORM_IDS, I.SOFT_YOUNGS_PA = A.BASE_DEFORM_IDS, (1.5e4, 1.2e5)
    I.TOOLS_BY_ACTION = dict(I.BASE_TOOLS_BY_ACTION)

    def first_tools(regime: str, action: str, split: str = "train") -> tuple[str, ...]:
        return I.BASE_TOOLS_BY_ACTION[(regime, action)]

    I.tools_for = first_tools
    A._splits.cache_clear()
    try:
        yield
    finally:
        A.DEFORM_IDS, I.SOFT_YOUNGS_PA, I.TOOLS_BY_ACTION, I.tools_for = saved
        A._splits.cache_clear()


@dataclass
class Row:
    episodes: int
    quartiles_mm: list[float]
    discarded: int
    attempts: int
    reasons: dict[str, int]
    seconds: float


def run(regime: str, episodes: int, seed: int) -> Row:
    spec = G.EpisodeSpec(regime, "pybullet", seed, 24, POINTS, 16, 20.0, "train")
    values: list[float] = []
    reasons: Counter[str] = Counter()
    attempts = 0
    t0 = time.perf_counter()
    for j in range(episodes):
        ep, discards = G.simulate_with_retries(spec, j)
        attempts += len(discards) + (ep is not None)
        reasons.update(d.reason for d in discards)
        if ep is not None:
            values.append(deformation(ep.object_points.astype(np.float64)))
    q = (np.percentile(values, [25, 50, 75]) * 1e3).tolist() if values else [np.nan] * 3
    return Row(len(values), q, sum(reasons.values()), attempts, dict(reasons),
               time.perf_counter() - t0)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--regimes", nargs="+", default=["deform_np", "deform_p"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--youngs", type=float, nargs=2, metavar=("LO", "HI"),
                    help="the new library's Young's modulus range, Pa")  # fmt: skip
    ap.add_argument("--new-only", action="store_true", help="skip the first library")
    args = ap.parse_args()
    rows = []
    if args.youngs:
        I.SOFT_YOUNGS_PA = tuple(args.youngs)
    new = f"new, E {I.SOFT_YOUNGS_PA[0] / 1e3:g}-{I.SOFT_YOUNGS_PA[1] / 1e3:g} kPa"
    for regime in args.regimes:
        if not args.new_only:
            with old_library():
                rows.append(("old, E 15-120 kPa", regime, run(regime, args.episodes, args.seed)))
        rows.append((new, regime, run(regime, args.episodes, args.seed)))
    print(f"{len(A.DEFORM_IDS)} deformables in the library ({len(A.BASE_DEFORM_IDS)} first ones)")
    print(
        "| library | regime | episodes | deformation q25 / median / q75 (mm) | discarded "
        "attempts | reasons | s |"
    )
    print("|---|---|---|---|---|---|---|")
    for lib, regime, r in rows:
        q = r.quartiles_mm
        share = f"{r.discarded}/{r.attempts} ({100 * r.discarded / max(r.attempts, 1):.0f} %)"
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(r.reasons.items())) or "-"
        print(f"| {lib} | {regime} | {r.episodes} | {q[0]:.2f} / {q[1]:.2f} / {q[2]:.2f} | "
              f"{share} | {reasons} | {r.seconds:.0f} |")  # fmt: skip


if __name__ == "__main__":
    main()
