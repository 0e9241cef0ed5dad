"""The standard dataset: one named recipe of regime datasets, one command.

    more sim standard --out data/std --workers 2          # resumes where it stopped
    more sim standard --out data/std --ray auto           # the same shards on a cluster

A recipe fixes, per part, the regime, the episode count, the seed, the tool split
and the backend; every other setting is
:class:`~more.sim.generate.GenerateConfig`'s default. Each part is an ordinary
dataset folder under ``OUT`` (``OUT/rigid_np``, ..., ``OUT/rigid_np-test-tools``,
...); ``more train --data OUT`` reads them all and trains only on episodes whose
object and tool are both in the train split. A recipe names the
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
    tool_split: str = "train"
    """The tools it draws: train, or test for the held-out-tool datasets."""
    backend: str = "pybullet"

    @property
    def folder(self) -> str:
        if self.tool_split == "train":
            return self.regime
        return f"{self.regime}-{self.tool_split}-tools"


RECIPES: dict[str, tuple[int, tuple[Part, ...]]] = {
    # name: (generator version, parts). The seeds of the main parts are those of the
    # earlier standard datasets (rigid 1, deformable push 3, grasp 2). The main parts
    # draw objects from every split (held-out objects make the val and test splits) and
    # tools from the train split; the -test-tools parts draw train objects and held-out
    # tools only, for ``more eval --split test-tools``.
    "standard-v3": (
        3,
        (
            Part("rigid_np", 1200, 1),
            Part("deform_np", 600, 3),
            Part("deform_p", 600, 2),
            Part("rigid_np", 120, 11, "test"),
            Part("deform_np", 60, 13, "test"),
            Part("deform_p", 60, 12, "test"),
        ),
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
                out=self.out / p.folder,
                seed=p.seed,
                backend=p.backend,
                split="all" if p.tool_split == "train" else "train",
                tool_split=p.tool_split,
                workers=self.workers,
                ray=self.ray,
                progress=self.progress,
            )
            for p in RECIPES[self.recipe][1]
        ]
