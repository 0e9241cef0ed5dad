"""The standard dataset: one named recipe of three regime datasets, one command.

    more sim standard --out data/std --workers 2          # resumes where it stopped
    more sim standard --out data/std --ray auto           # the same shards on a cluster

A recipe fixes, per regime, the episode count, the seed and the backend; every
other setting is :class:`~more.sim.generate.GenerateConfig`'s default. The
folders are ``OUT/rigid_np``, ``OUT/deform_np`` and ``OUT/deform_p``, each an
ordinary dataset (``more train --data OUT`` reads all three). A recipe names the
generator version it was written for: a recipe for another version is refused,
since its seeds would no longer give the arrays its numbers were measured on.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from more.core.errors import MoreError
from more.sim.generate import GENERATOR_VERSION, GenerateConfig


@dataclass(frozen=True)
class Part:
    regime: str
    episodes: int
    seed: int
    backend: str = "pybullet"


RECIPES: dict[str, tuple[int, tuple[Part, ...]]] = {
    # name: (generator version, parts). The seeds are those of the earlier standard
    # datasets (rigid 1, deformable push 3, grasp 2).
    "standard-v3": (
        3,
        (Part("rigid_np", 1200, 1), Part("deform_np", 600, 3), Part("deform_p", 600, 2)),
    ),
}
"""Named recipes; docs/datasets.md lists what each holds."""


@dataclass
class StandardConfig:
    """``more sim standard``: generate (or resume) a named standard dataset."""

    out: Path
    """Parent folder; one dataset folder per regime is made under it."""
    recipe: str = "standard-v3"
    """Which recipe (see docs/datasets.md)."""
    workers: int = 0
    """Parallel workers, as for ``more sim generate``."""
    ray: str | None = None
    """Run the shards as Ray tasks, as for ``more sim generate`` (docs/scale.md)."""
    progress: bool = True

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if self.out.exists() and not self.out.is_dir():
            raise MoreError(f"--out {self.out} is a file; give a folder for the three datasets")
        if self.recipe not in RECIPES:
            raise MoreError(f"unknown recipe {self.recipe!r}; known: {', '.join(RECIPES)}")
        version = RECIPES[self.recipe][0]
        if version != GENERATOR_VERSION:
            raise MoreError(
                f"recipe {self.recipe} was written for generator version {version}, but this "
                f"code is version {GENERATOR_VERSION}: its seeds no longer give those arrays"
            )
        self.configs()  # every regime's settings checked before anything is written

    def configs(self) -> list[GenerateConfig]:
        """One generation config per regime, in the recipe's order (checked up front)."""
        return [
            GenerateConfig(
                regime=p.regime,
                episodes=p.episodes,
                out=self.out / p.regime,
                seed=p.seed,
                backend=p.backend,
                workers=self.workers,
                ray=self.ray,
                progress=self.progress,
            )
            for p in RECIPES[self.recipe][1]
        ]
