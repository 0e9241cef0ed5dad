"""The tool library: rigid tools in the paper's four functional kinds, and their split.

Frame conventions (what :mod:`more.sim.interactions` plans with, and what
``tests/sim/test_tools.py`` sweeps in pybullet against a wall and the table):

- pushing tools (pushers, hooks): the working face points along +x of the tool frame;
  ``contact_offset`` is the distance from the origin to that face;
- holding tools (grippers): two box fingers slide along y, ``width`` apart centre to
  centre; ``contact_offset`` is 0 (the inner faces are ``width / 2 - finger half y``
  from the origin);
- lifting tools (spatulas): a thin horizontal blade, its edge ``contact_offset`` ahead
  of the origin along +x;
- flattening tools: plates press their face down along -z, rollers roll with their
  axis along y; ``contact_offset`` is the distance from the origin down to the face.

Parametric families beside the first seven tools (the ``BASE_TOOL_IDS``): flat
pushers of several widths, round pushers of several radii, wide blades, L-hooks for
reaching behind an object and pulling (the bar across, the handle trailing), grippers
with narrow, wide, long and short fingers, spatulas of several blade lengths and
widths, plates of several sizes and rollers of several radii and lengths.
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import trimesh

from more.core.errors import MoreError

Split = Literal["train", "val", "test"]
ToolKind = Literal["pushing", "holding", "lifting", "flattening"]
KINDS: tuple[ToolKind, ...] = ("pushing", "holding", "lifting", "flattening")

_EYE = ((1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0))


@dataclass(frozen=True)
class ToolPart:
    """A primitive of a tool, in the tool frame.

    ``shape`` is ``box`` (``size`` = half extents), ``cylinder`` (``size`` =
    (radius, half length, unused), axis along the part's local z) or ``mesh`` (a
    tool from a file; ``size`` = its bounding box's half extents, collision = its
    hull). ``finger`` is +1/-1 for the two gripper fingers, which slide along the
    tool's y axis by half the opening width; 0 for fixed parts.
    """

    shape: Literal["box", "cylinder", "mesh"]
    size: tuple[float, float, float]
    T_tool_part: tuple[tuple[float, ...], ...] = _EYE
    finger: int = 0
    mesh_file: str = ""
    """``mesh`` parts (a tool from a file): the mesh, in the part frame, metres."""
    hull_file: str = ""
    """``mesh`` parts: the mesh's convex hull as ``.obj``, what both backends collide with."""

    def mesh(self) -> trimesh.Trimesh:
        if self.shape == "mesh":
            from more.sim.user_meshes import read_mesh  # lazy: it imports this module

            m = read_mesh(Path(self.mesh_file), "tool")
        elif self.shape == "box":
            m = trimesh.creation.box(2.0 * np.asarray(self.size))
        else:
            m = trimesh.creation.cylinder(
                radius=self.size[0], height=2.0 * self.size[1], sections=24
            )
        m.apply_transform(np.asarray(self.T_tool_part))
        return m


@dataclass(frozen=True)
class ToolAsset:
    """A tool: rigid parts in the tool frame (conventions in the module docstring)."""

    id: str
    kind: ToolKind
    parts: tuple[ToolPart, ...]
    description: str
    contact_offset: float = field(default=0.0)
    """Distance from the tool origin to its working face along the push axis, metres."""
    presses: bool = False
    """A flattening tool that presses straight down (a plate) rather than rolling."""

    def part_poses(self, T_world_tool: np.ndarray, width: float = 0.0) -> list[np.ndarray]:
        """World pose (4x4) of each part; ``width`` is the gripper opening, metres."""
        poses = []
        for part in self.parts:
            T = np.asarray(part.T_tool_part, dtype=np.float64).copy()
            if part.finger:
                T[1, 3] += part.finger * width / 2.0
            poses.append(T_world_tool @ T)
        return poses

    def vertices(self, width: float = 0.0) -> np.ndarray:
        """``(V, 3)`` every vertex of the parts' meshes in the tool frame, the fingers at
        opening ``width``: the tool's extreme points (a cylinder's as its 24-gon's)."""
        out = []
        for part, T in zip(self.parts, self.part_poses(np.eye(4), width), strict=True):
            at_rest = np.asarray(part.mesh().vertices)  # placed by T_tool_part, width 0
            move = T @ np.linalg.inv(np.asarray(part.T_tool_part, dtype=np.float64))
            out.append(at_rest @ move[:3, :3].T + move[:3, 3])
        return np.concatenate(out)

    @property
    def finger_half(self) -> tuple[float, float, float]:
        """Half extents of a holding tool's fingers (x, y, z)."""
        return next(p.size for p in self.parts if p.finger)


def _rot_x(angle: float) -> tuple[tuple[float, ...], ...]:
    c, s = np.cos(angle), np.sin(angle)
    return ((1.0, 0.0, 0.0, 0.0), (0.0, c, -s, 0.0), (0.0, s, c, 0.0), (0.0, 0.0, 0.0, 1.0))


def _at(x: float) -> tuple[tuple[float, ...], ...]:
    return ((1.0, 0.0, 0.0, x), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0))


FINGER_HALF = (0.008, 0.006, 0.025)
"""Half extents of the base gripper's fingers (x, y, z), metres; fingers close along y."""


def _box(half: tuple[float, float, float]) -> tuple[ToolPart, ...]:
    return (ToolPart("box", half),)


def _gripper(half: tuple[float, float, float]) -> tuple[ToolPart, ...]:
    return (ToolPart("box", half, finger=+1), ToolPart("box", half, finger=-1))


def _roller(radius: float, half_length: float) -> tuple[ToolPart, ...]:
    return (ToolPart("cylinder", (radius, half_length, 0.0), _rot_x(np.pi / 2)),)


def _hook(bar_half_width: float, handle: float) -> tuple[ToolPart, ...]:
    """An L-hook: a bar across (along y, its face at x = +4 mm) and a handle trailing
    behind it along -x from one end of the bar."""
    bar = ToolPart("box", (0.004, bar_half_width, 0.012))
    arm = ToolPart(
        "box",
        (handle / 2, 0.004, 0.006),
        (
            (1.0, 0.0, 0.0, -0.004 - handle / 2),
            (0.0, 1.0, 0.0, bar_half_width - 0.004),
            (0.0, 0.0, 1.0, 0.0),
            (0.0, 0.0, 0.0, 1.0),
        ),
    )
    return (bar, arm)


def _library() -> list[ToolAsset]:
    base = [
        ToolAsset(
            "tool/flat_pusher",
            "pushing",
            _box((0.006, 0.035, 0.02)),
            "flat plate pusher, face along +x",
            0.006,
        ),
        ToolAsset(
            "tool/cylinder_pusher",
            "pushing",
            (ToolPart("cylinder", (0.01, 0.025, 0.0)),),
            "vertical round pusher",
            0.01,
        ),
        ToolAsset(
            "tool/two_finger_gripper",
            "holding",
            _gripper(FINGER_HALF),
            "parallel two-finger gripper, fingers close along y",
        ),
        ToolAsset(
            "tool/spatula",
            "lifting",
            _box((0.04, 0.03, 0.002)),
            "thin horizontal blade, edge along +x",
            0.04,
        ),
        ToolAsset(
            "tool/plate",
            "flattening",
            _box((0.05, 0.05, 0.005)),
            "flat square plate, presses down along -z",
            0.005,
            presses=True,
        ),
        ToolAsset(
            "tool/roller",
            "flattening",
            _roller(0.015, 0.05),
            "horizontal roller, axis along y",
            0.015,
        ),
        ToolAsset(
            "tool/blade_pusher",
            "pushing",
            _box((0.003, 0.05, 0.015)),
            "thin wide blade pusher, face along +x",
            0.003,
        ),
    ]
    out = list(base)
    for w in (20, 40, 55, 80, 100):
        out.append(
            ToolAsset(
                f"tool/flat_pusher_w{w}",
                "pushing",
                _box((0.006, w / 2000, 0.02)),
                f"flat pusher {w} mm wide, face along +x",
                0.006,
            )
        )
    for r in (5, 15, 22):
        out.append(
            ToolAsset(
                f"tool/cylinder_pusher_r{r}",
                "pushing",
                (ToolPart("cylinder", (r / 1000, 0.025, 0.0)),),
                f"vertical round pusher, radius {r} mm",
                r / 1000,
            )
        )
    for w in (70, 130):
        out.append(
            ToolAsset(
                f"tool/blade_pusher_w{w}",
                "pushing",
                _box((0.002, w / 2000, 0.015)),
                f"thin blade {w} mm wide, face along +x",
                0.002,
            )
        )
    for w, handle in ((40, 0.06), (60, 0.06), (60, 0.1), (90, 0.08)):
        out.append(
            ToolAsset(
                f"tool/hook_w{w}_l{round(handle * 1000)}",
                "pushing",
                _hook(w / 2000, handle),
                f"L-hook, bar {w} mm across, handle {round(handle * 1000)} mm, "
                "for reaching behind and pulling",
                0.004,
            )
        )
    for name, half in (
        ("narrow", (0.004, 0.005, 0.025)),
        ("wide", (0.018, 0.006, 0.025)),
        ("long", (0.008, 0.006, 0.04)),
        ("short", (0.008, 0.006, 0.015)),
        ("pad", (0.015, 0.01, 0.02)),
        ("thin", (0.01, 0.003, 0.03)),
    ):
        out.append(
            ToolAsset(
                f"tool/gripper_{name}",
                "holding",
                _gripper(half),
                f"two-finger gripper, {name} fingers {half} m half extents",
            )
        )
    for length, w in ((30, 50), (50, 60), (60, 40), (45, 80), (80, 60)):
        out.append(
            ToolAsset(
                f"tool/spatula_l{length}_w{w}",
                "lifting",
                _box((length / 2000, w / 2000, 0.0015)),
                f"spatula, blade {length} x {w} mm, edge along +x",
                length / 2000,
            )
        )
    for side, depth in ((60, 60), (80, 80), (120, 120), (120, 60)):
        out.append(
            ToolAsset(
                f"tool/plate_{side}x{depth}",
                "flattening",
                _box((side / 2000, depth / 2000, 0.005)),
                f"flat plate {side} x {depth} mm, presses down along -z",
                0.005,
                presses=True,
            )
        )
    for r, length in ((10, 80), (20, 100), (25, 140)):
        out.append(
            ToolAsset(
                f"tool/roller_r{r}_l{length}",
                "flattening",
                _roller(r / 1000, length / 2000),
                f"roller, radius {r} mm, {length} mm long, axis along y",
                r / 1000,
            )
        )
    return out


TOOLS: dict[str, ToolAsset] = {t.id: t for t in _library()}
TOOL_IDS: tuple[str, ...] = tuple(TOOLS)
BASE_TOOL_IDS: tuple[str, ...] = TOOL_IDS[:7]
"""The tools of generator versions 1-2 and of the tasks: always in the train split, so
every (regime, action) keeps a training tool and older datasets' tools stay seen."""
TOOL_HELD_OUT_PER_KIND = 6
"""A functional kind holds out one tool for test and one for val per this many tools."""


def tool_split_of(tool_id: str) -> Split:
    """The held-out split of a library tool: a fixed property of the library.

    Rule: within each functional kind, the tools other than :data:`BASE_TOOL_IDS` are
    ranked by a hash of their id; the first ``n // TOOL_HELD_OUT_PER_KIND`` (``n`` the
    kind's tool count) are test, the next as many val, the rest train. A tool's split
    depends only on the ids of its kind, never on list order.
    """
    if tool_id not in TOOLS:
        raise unknown_tool(tool_id)
    return _tool_splits()[tool_id]


def unknown_tool(tool_id: str) -> MoreError:
    """The error for a tool id not in the library, naming the nearest ids."""
    import difflib

    near = difflib.get_close_matches(tool_id, TOOL_IDS, n=4, cutoff=0.4)
    hint = f"nearest: {', '.join(near)}" if near else f"{len(TOOL_IDS)} tools in TOOL_IDS"
    return MoreError(f"unknown tool id {tool_id!r} ({hint}), or a mesh file (tool/file:PATH)")


@functools.cache
def _tool_splits() -> dict[str, Split]:
    out: dict[str, Split] = {}
    for kind in KINDS:
        ids = [t for t in TOOL_IDS if TOOLS[t].kind == kind]
        k = len(ids) // TOOL_HELD_OUT_PER_KIND
        held = sorted(
            (t for t in ids if t not in BASE_TOOL_IDS),
            key=lambda t: hashlib.sha1(f"tool-split:{t}".encode()).hexdigest(),
        )
        out.update(dict.fromkeys(ids, "train"))
        out.update(dict.fromkeys(held[:k], "test"))
        out.update(dict.fromkeys(held[k : 2 * k], "val"))
    return out


def tool_ids(split: str = "all") -> list[str]:
    """Library tool ids, optionally restricted to one split (``train|val|test|all``)."""
    if split == "all":
        return list(TOOL_IDS)
    if split not in ("train", "val", "test"):
        raise MoreError(f"unknown split {split!r}; choose train, val, test or all")
    return [t for t in TOOL_IDS if tool_split_of(t) == split]


# --------------------------------------------------------------------------- actions

BASE_TOOLS_BY_ACTION: dict[tuple[str, str], tuple[str, ...]] = {
    ("rigid_np", "push"): (
        "tool/flat_pusher",
        "tool/cylinder_pusher",
        "tool/blade_pusher",
        "tool/spatula",
        "tool/roller",
    ),
    ("rigid_np", "reach"): ("tool/flat_pusher", "tool/cylinder_pusher", "tool/blade_pusher"),
    ("deform_np", "push"): (
        "tool/flat_pusher",
        "tool/cylinder_pusher",
        "tool/blade_pusher",
        "tool/plate",
        "tool/roller",
    ),
    ("deform_np", "reach"): ("tool/flat_pusher", "tool/cylinder_pusher"),
    ("deform_p", "grasp"): ("tool/two_finger_gripper",),
}
"""The tools of generator versions 1-2, per (regime, action)."""
_FAMILIES_BY_ACTION: dict[tuple[str, str], tuple[str, ...]] = {
    ("rigid_np", "push"): ("flat_pusher", "cylinder_pusher", "blade_pusher", "spatula", "roller"),
    ("rigid_np", "reach"): ("flat_pusher", "cylinder_pusher", "blade_pusher", "hook"),
    ("deform_np", "push"): ("flat_pusher", "cylinder_pusher", "blade_pusher", "plate", "roller"),
    ("deform_np", "reach"): ("flat_pusher", "cylinder_pusher", "hook"),
    ("deform_p", "grasp"): ("two_finger_gripper", "gripper"),
}
"""Which tool families suit each (regime, action): a family is an id's name up to its
parameters (``tool/flat_pusher_w40`` is a ``flat_pusher``). Hooks reach behind and
pull; plates press deformables flat; spatulas and rollers slide rigid objects."""


def _tool_family(tool_id: str) -> str:
    name = tool_id.removeprefix("tool/")
    parts = name.split("_")
    while len(parts) > 1 and parts[-1][:1] in "wlr" and parts[-1][1:].isdigit():
        parts.pop()
    base = "_".join(parts)
    if base.startswith("gripper_"):
        return "gripper"
    return "plate" if base.startswith("plate_") else base


def tools_for(regime: str, action: str, split: str = "train") -> tuple[str, ...]:
    """The library tools an action of a regime uses, in one tool split (or ``all``).

    Generation draws from the ``train`` split (:data:`TOOLS_BY_ACTION`); the held-out
    tools (``val``, ``test``) are for evaluating on tools never seen in training.
    """
    families = _FAMILIES_BY_ACTION[(regime, action)]
    ids = [t for t in tool_ids(split) if _tool_family(t) in families]
    return tuple(ids)


TOOLS_BY_ACTION: dict[tuple[str, str], tuple[str, ...]] = {
    key: tools_for(*key, "train") for key in _FAMILIES_BY_ACTION
}
"""The tools generation draws per (regime, action): the train split only, so that no
held-out tool can appear in training data."""
