"""Model sizes and methods: one dataclass that fully describes a network.

A checkpoint stores this config as JSON beside its weights, so a run can be
rebuilt without the command line that made it. The named sizes:

| config | width | static / motion / fusion blocks | patches (object / tool) | params |
|---|---|---|---|---|
| tiny | 64 | 1 / 1 / 1 | 32 / 8 | 0.23 M |
| small | 128 | 2 / 2 / 1 | 64 / 16 | 1.26 M |
| base | 256 | 4 / 4 / 2 | 64 / 16 | 8.5 M |
| paper-1b | 2048 | 8 / 8 / 4 | 128 / 32 | 1.09 B |

(``tests/model/test_param_count.py`` checks every size's exact count against one
written out from the architecture, and this table against those counts.)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from more.core.episode import REGIMES
from more.core.errors import MoreError

METHODS = (
    "more",
    "single-expert",
    "implicit-router",
    "implicit-moe",
    "no-self-rollout",
    "heuristic",
)
"""``--method`` choices; see docs/model.md for what each one is."""

GATED_METHODS = ("more", "no-self-rollout")
"""Methods whose gate is trained against the regime label (hard routing at inference)."""
SOFT_METHODS = ("implicit-router",)
"""Methods that mix their experts by the gate's softmax, at training and at inference."""


@dataclass(frozen=True)
class ModelConfig:
    """Architecture hyper-parameters. ``name`` is the size's name (tiny, small, ...)."""

    name: str = "tiny"
    method: str = "more"
    width: int = 64
    heads: int = 4
    static_blocks: int = 1
    motion_blocks: int = 1
    fusion_blocks: int = 1
    ffn_ratio: int = 4
    fusion_ffn_ratio: int = 1
    """Feed-forward ratio of the fusion blocks, which run on all N points (not on patches):
    at ratio 4 they would cost more than the rest of the network together."""
    object_patches: int = 32
    object_group: int = 16
    """kNN points per object patch."""
    tool_patches: int = 8
    tool_group: int = 8
    history: int = 8
    """H': object frames the motion encoder reads (the current one included)."""
    horizon: int = 3
    """H: self-rollout steps in training; the n-step prediction metrics use it too."""
    object_points: int = 512
    tool_points: int = 100
    experts: tuple[str, ...] = REGIMES
    """Expert per regime, in gate-logit order: rigid_np is rigid, the others per-point."""
    coord_scale: float = 10.0
    """Coordinates (metres, centred on the current object centroid) are multiplied by
    this before entering the network, so typical inputs are O(1)."""
    pe_frequencies: int = 6
    """Fourier frequencies of the coordinate positional encoding."""
    gate_motion_stats: bool = False
    """Give the gate per-step motion and rigid-fit residuals of the history (see
    ``experts.motion_statistics``). On in every named size; False is the layout of runs
    made before the option existed."""
    gate_tool_stats: bool = False
    """Also give the gate per-step lift and object-to-tool slip of the history (see
    ``experts.tool_statistics``): what tells a carried object from a pushed one. On in
    every named size; False is the layout of runs made before the option existed."""
    gate_grip_stats: bool = False
    """Also give the gate where the tool's centroid sits on the object and the lift as a
    signed log (see ``experts.grip_statistics``): what tells a grasp from a push while
    the fingers close and late in a slow lift. On in every named size; False is the
    layout of runs made before the option existed."""
    grasp_follows_tool: bool = False
    """The deform_p expert predicts displacements on top of the tool's translation this
    step (a grasped object is carried by the gripper) rather than from rest. On in every
    named size; False is the layout of runs made before the option existed."""
    tool_contact: bool = False
    """Give every object point where the tool is relative to it (the vector to the nearest
    tool point now and at the next frame, see ``experts.contact_features``), added to the
    fusion queries, and let every expert scale the tool's step (a point in contact moves
    with the tool). On in every named size; off is the layout of runs made before the
    option existed."""
    motion_prior: bool = False
    """Every expert starts from the constant-velocity guess (the last step's rigid motion,
    or each point's last step, scaled by the tool's speed ratio; see
    ``experts.motion_prior``) and learns how much of it to keep, instead of starting at
    "nothing moves". The grasp expert keeps following the tool. On in every named size;
    off is the layout of runs made before the option existed."""

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise MoreError(f"unknown method {self.method!r}; choose one of {', '.join(METHODS)}")
        for f in ("width", "heads", "object_patches", "object_group", "tool_patches"):
            if getattr(self, f) < 1:
                raise MoreError(f"model config: {f} must be >= 1, got {getattr(self, f)}")
        if self.width % self.heads:
            raise MoreError(
                f"model config: width {self.width} is not divisible by heads {self.heads}"
            )
        if self.history < 2 or self.horizon < 1:
            raise MoreError("model config: history must be >= 2 and horizon >= 1")
        if self.object_patches > self.object_points or self.object_group > self.object_points:
            raise MoreError("model config: more object patches/group points than object points")
        if self.tool_patches > self.tool_points or self.tool_group > self.tool_points:
            raise MoreError("model config: more tool patches/group points than tool points")

    @property
    def gated(self) -> bool:
        """True when the gate is trained on the regime label (MoRE and its teacher-forced twin)."""
        return self.method in GATED_METHODS

    @property
    def mixes_softly(self) -> bool:
        """True when the experts' outputs are mixed by the gate's softmax (no routing)."""
        return self.method in SOFT_METHODS

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["experts"] = list(self.experts)
        return d

    @staticmethod
    def from_json(d: dict[str, Any]) -> ModelConfig:
        known = {f.name for f in dataclasses.fields(ModelConfig)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise MoreError(f"model config has unknown field(s) {', '.join(unknown)}")
        d = dict(d)
        if "experts" in d:
            d["experts"] = tuple(d["experts"])
        return ModelConfig(**d)


SIZES: dict[str, dict[str, Any]] = {
    "tiny": {
        "gate_motion_stats": True,
        "gate_tool_stats": True,
        "gate_grip_stats": True,
        "grasp_follows_tool": True,
        "tool_contact": True,
        "motion_prior": True,
    },
    "small": {
        "gate_motion_stats": True,
        "gate_tool_stats": True,
        "gate_grip_stats": True,
        "grasp_follows_tool": True,
        "tool_contact": True,
        "motion_prior": True,
        "width": 128,
        "static_blocks": 2,
        "motion_blocks": 2,
        "object_patches": 64,
        "tool_patches": 16,
    },
    "base": {
        "gate_motion_stats": True,
        "gate_tool_stats": True,
        "gate_grip_stats": True,
        "grasp_follows_tool": True,
        "tool_contact": True,
        "motion_prior": True,
        "width": 256,
        "heads": 8,
        "static_blocks": 4,
        "motion_blocks": 4,
        "fusion_blocks": 2,
        "object_patches": 64,
        "object_group": 24,
        "tool_patches": 16,
    },
    "paper-1b": {
        "gate_motion_stats": True,
        "gate_tool_stats": True,
        "gate_grip_stats": True,
        "grasp_follows_tool": True,
        "tool_contact": True,
        "motion_prior": True,
        "width": 2048,
        "heads": 16,
        "static_blocks": 8,
        "motion_blocks": 8,
        "fusion_blocks": 4,
        "fusion_ffn_ratio": 4,
        "object_patches": 128,
        "object_group": 32,
        "tool_patches": 32,
    },
}


def model_config(size: str, method: str = "more", **overrides: Any) -> ModelConfig:
    """The named size with ``method`` and any field overrides (e.g. point counts)."""
    if size not in SIZES:
        raise MoreError(f"unknown config {size!r}; choose one of {', '.join(SIZES)}")
    return ModelConfig(name=size, method=method, **{**SIZES[size], **overrides})
