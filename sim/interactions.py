"""Interaction synthesis: push, reach (pull) and grasp tool paths, plus domain randomisation.

A plan is a dense list of tool states, one per recorded frame: the tool pose
``T_world_tool`` (4x4, metres) and, for the gripper, the finger opening (metres).
Frame 0 is the state before any motion. Plans are built from the object's
settled state, so they adapt to where the object came to rest.

Conventions (see :mod:`more.sim.assets`): a pusher's working face points along
the tool's +x, a flattening tool's face points down (-z), and the gripper's
fingers close along the tool's y axis. The robot base is the world origin; the
object rests in front of it (+x), on the table plane z = 0.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from more.sim.assets import TOOL_IDS, TOOLS, SurfaceSamples, ToolAsset, ToolPart, sample_surface
from more.sim.tool_library import (  # noqa: F401 - re-exported: which tools each action uses
    BASE_TOOLS_BY_ACTION,
    TOOLS_BY_ACTION,
    tools_for,
)

Regime = Literal["rigid_np", "deform_np", "deform_p"]

# Limits and magnitudes of the synthesised motions (SI units).
TOOL_CLEARANCE_M = 0.004
"""Lowest gap between a tool and the table."""
STANDOFF_M = 0.012
"""Gap between the tool's working face and the object before an approach."""
MAX_STANDOFF_M = 0.06
PUSH_DISTANCE_M = (0.03, 0.09)
"""How far past first contact a push or pull drives, metres."""
PRESS_DEPTH_FRACTION = (0.15, 0.35)
"""A flattening press squeezes the object's height by this fraction."""
GRASP_SQUEEZE_FRACTION = (0.12, 0.3)
LIFT_M = (0.03, 0.07)
TRANSLATE_M = (0.02, 0.06)
HOLD_FRAMES = (1, 4)
"""Frames at the end of a plan where the tool holds still and the object settles."""
NOISE_STD_M = 0.0005
"""Std of the Gaussian noise added to every commanded tool step (position), metres."""
CONTACT_CANDIDATES = 256
"""Uniform surface samples drawn to pick a contact point from."""
OBJECT_RANGE_X = (0.40, 0.50)
OBJECT_RANGE_Y = (-0.08, 0.08)

# Domain randomisation ranges, recorded per episode.
RIGID_MASS_KG = (0.05, 0.5)
RIGID_FRICTION = (0.3, 0.9)
TABLE_FRICTION = (0.3, 0.9)
SOFT_YOUNGS_PA = (3.0e3, 3.0e4)
"""Young's modulus range, Pa (log-uniform), jelly to soft foam: pushes change the shape by
6.7 mm (median, bench/deformation.py) where 15-120 kPa changed it by 1.4 mm."""
SOFT_POISSON = (0.25, 0.42)
SOFT_DAMPING = (0.005, 0.04)
SOFT_MASS_KG = (0.05, 0.2)
SOFT_FRICTION = (0.6, 1.0)

ACTIONS_BY_REGIME: dict[str, tuple[str, ...]] = {
    "rigid_np": ("push", "reach"),
    "deform_np": ("push", "reach"),
    "deform_p": ("grasp",),
}
PRESSING_TOOLS = tuple(t for t in TOOL_IDS if TOOLS[t].presses)
"""Tools that press down on the object instead of pushing sideways."""


@dataclass
class Plan:
    """A tool path: one commanded tool state per recorded frame."""

    tool_poses: np.ndarray  # float64 (T, 4, 4) T_world_tool
    widths: np.ndarray  # float64 (T,) gripper opening, metres (0 for other tools)
    info: dict[str, object] = field(default_factory=dict)


def sample_physics(regime: str, rng: np.random.Generator) -> dict[str, float]:
    """Per-episode physical parameters (the domain randomisation), SI units."""
    if regime == "rigid_np":
        return {
            "mass": float(rng.uniform(*RIGID_MASS_KG)),
            "friction": float(rng.uniform(*RIGID_FRICTION)),
            "table_friction": float(rng.uniform(*TABLE_FRICTION)),
        }
    # math, not numpy: numpy's AVX512 exp and log differ from the C library's in the
    # last bit, and the FEM turns that into another episode (docs/datasets.md).
    e_lo, e_hi = SOFT_YOUNGS_PA
    return {
        "youngs_modulus": math.exp(rng.uniform(math.log(e_lo), math.log(e_hi))),
        "poisson_ratio": float(rng.uniform(*SOFT_POISSON)),
        "damping": float(rng.uniform(*SOFT_DAMPING)),
        "mass": float(rng.uniform(*SOFT_MASS_KG)),
        "friction": float(rng.uniform(*SOFT_FRICTION)),
        "table_friction": float(rng.uniform(*TABLE_FRICTION)),
    }


def sample_placement(rng: np.random.Generator) -> tuple[float, float, float]:
    """(x, y, yaw) of the object on the table, in front of the robot base."""
    return (
        float(rng.uniform(*OBJECT_RANGE_X)),
        float(rng.uniform(*OBJECT_RANGE_Y)),
        float(rng.uniform(-np.pi, np.pi)),
    )


def _part_half_height(tool: ToolAsset) -> float:
    """Half the vertical extent of a tool standing in its default orientation."""
    return _parts_half_height(tool.parts)


@functools.cache
def _parts_half_height(parts: tuple[ToolPart, ...]) -> float:
    # Cached per process: building each part's mesh was a tenth of a rigid
    # episode's pipeline time, for a number that depends on the parts alone.
    lo, hi = np.inf, -np.inf
    for part in parts:
        z = np.asarray(part.mesh().vertices)[:, 2]
        lo, hi = min(lo, z.min()), max(hi, z.max())
    return float(max(-lo, hi))


def _penetrates(
    tool: ToolAsset,
    T_world_tool: np.ndarray,
    width: float,
    points: np.ndarray,
    margin: float = 0.002,
) -> bool:
    """True when any object point lies inside a tool part (inflated by ``margin``)."""
    for part, T in zip(tool.parts, tool.part_poses(T_world_tool, width), strict=True):
        local = (points - T[:3, 3]) @ T[:3, :3]
        if _inside(part, local, margin).any():
            return True
    return False


def _inside(part: ToolPart, local: np.ndarray, margin: float) -> np.ndarray:
    if part.shape == "box":
        return np.all(np.abs(local) <= np.asarray(part.size) + margin, axis=1)
    radial = np.linalg.norm(local[:, :2], axis=1)
    return (radial <= part.size[0] + margin) & (np.abs(local[:, 2]) <= part.size[1] + margin)


def _pick_contact(
    surface: SurfaceSamples,
    rng: np.random.Generator,
    want: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """A contact point with a mostly horizontal outward normal (pushes act sideways).

    ``want`` optionally restricts the horizontal normal to within 70 degrees of a
    direction (the reach action engages the object's far side). Returns the point
    and its horizontal unit normal.
    """
    n = surface.normals
    horiz = n[:, :2]
    norm = np.linalg.norm(horiz, axis=1)
    ok = norm > 0.6
    if want is not None:
        ok &= (horiz @ want[:2]) > 0.35 * np.maximum(norm, 1e-9)
    idx = np.flatnonzero(ok)
    if len(idx) == 0:  # e.g. a sphere sampled only near its poles: push at the widest point
        k = int(np.argmax(norm))
        idx = np.array([k])
    k = int(rng.choice(idx))
    nh = np.zeros(3)
    nh[:2] = horiz[k] / max(norm[k], 1e-9)
    return surface.points[k], nh


def _linear_path(start: np.ndarray, end: np.ndarray, frames: int) -> np.ndarray:
    """``frames`` positions from start to end inclusive, constant speed."""
    s = np.linspace(0.0, 1.0, frames)[:, None]
    return start[None] + s * (end - start)[None]


def _with_noise(positions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Add Gaussian noise to every commanded step (a random walk on the steps)."""
    steps = np.diff(positions, axis=0)
    steps = steps + rng.normal(0.0, NOISE_STD_M, size=steps.shape)
    return np.concatenate([positions[:1], positions[:1] + np.cumsum(steps, axis=0)])


def _poses(R: np.ndarray, positions: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(positions), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = positions
    return T


def _segments(frames: int, fractions: list[float]) -> list[int]:
    """Split ``frames`` motion steps into segments of at least one step each."""
    counts = np.maximum(1, np.floor(np.asarray(fractions) * frames).astype(int))
    counts[-1] = max(1, frames - counts[:-1].sum())
    return [int(c) for c in counts]


def plan_push(
    tool: ToolAsset,
    points: np.ndarray,
    surface_mesh: tuple[np.ndarray, np.ndarray],
    frames: int,
    rng: np.random.Generator,
    reach: bool = False,
) -> Plan:
    """A push (or, with ``reach``, a pull from the object's far side).

    Args:
        points: (N, 3) the object's current surface points, world frame.
        surface_mesh: (vertices, faces) of the object's current surface, world frame.
        frames: number of recorded frames (>= 6).
    """
    verts, faces = surface_mesh
    surface = sample_surface(verts, faces, CONTACT_CANDIDATES, rng)
    centre = points.mean(axis=0)
    top = float(points[:, 2].max())
    hold = int(rng.integers(HOLD_FRAMES[0], HOLD_FRAMES[1] + 1))
    distance = float(rng.uniform(*PUSH_DISTANCE_M))

    if tool.id in PRESSING_TOOLS:
        return _plan_press(tool, points, frames, hold, rng)

    outward = np.array([centre[0], centre[1], 0.0])
    outward /= max(np.linalg.norm(outward), 1e-9)  # away from the robot base
    contact, normal = _pick_contact(surface, rng, outward if reach else None)
    direction = -normal  # into the object: pushes drive it away from the tool
    yaw = math.atan2(direction[1], direction[0])  # the C library's on every CPU (not numpy's)
    R = Rotation.from_euler("z", yaw).as_matrix()
    half_h = _part_half_height(tool)
    z = float(np.clip(contact[2], half_h + TOOL_CLEARANCE_M, max(top, half_h + TOOL_CLEARANCE_M)))
    base = np.array([contact[0], contact[1], z])

    standoff = STANDOFF_M
    T_start = np.eye(4)
    T_start[:3, :3] = R  # the same yaw at every standoff: only the position changes
    while True:  # back off until the start pose is clear of the object
        start = base + normal * (standoff + tool.contact_offset)
        T_start[:3, 3] = start
        if not _penetrates(tool, T_start, 0.0, points) or standoff > MAX_STANDOFF_M:
            break
        standoff += 0.005
    end = start + direction * (standoff + distance)

    moving = frames - 1 - hold
    if reach:
        # Come down behind the far side from above the object, then pull it in.
        above = start.copy()
        above[2] = top + half_h + 0.02
        n_down, n_pull = _segments(moving, [0.25, 0.75])
        path = np.concatenate(
            [
                above[None],
                _linear_path(above, start, n_down + 1)[1:],
                _linear_path(start, end, n_pull + 1)[1:],
            ]
        )
    else:
        path = _linear_path(start, end, moving + 1)
    path = np.concatenate([path, np.repeat(path[-1:], hold, axis=0)])
    path = _with_noise(path, rng)
    path[:, 2] = np.maximum(path[:, 2], half_h + TOOL_CLEARANCE_M)
    return Plan(
        _poses(R, path),
        np.zeros(frames),
        {
            "direction": direction.tolist(),
            "contact": contact.tolist(),
            "distance": distance,
            "hold_frames": hold,
        },
    )


def _plan_press(
    tool: ToolAsset, points: np.ndarray, frames: int, hold: int, rng: np.random.Generator
) -> Plan:
    """A flattening press straight down on the object's top."""
    centre = points.mean(axis=0)
    top = float(points[:, 2].max())
    height = top - float(points[:, 2].min())
    half_h = _part_half_height(tool)
    depth = float(rng.uniform(*PRESS_DEPTH_FRACTION)) * height
    xy = centre[:2] + rng.normal(0.0, 0.005, 2)
    start = np.array([xy[0], xy[1], top + half_h + STANDOFF_M])
    end = np.array([xy[0], xy[1], top + half_h - depth])
    yaw = float(rng.uniform(-np.pi, np.pi))
    path = _linear_path(start, end, frames - hold)
    path = np.concatenate([path, np.repeat(path[-1:], hold, axis=0)])
    path = _with_noise(path, rng)
    return Plan(
        _poses(Rotation.from_euler("z", yaw).as_matrix(), path),
        np.zeros(frames),
        {
            "direction": [0.0, 0.0, -1.0],
            "contact": [xy[0], xy[1], top],
            "distance": depth,
            "hold_frames": hold,
        },
    )


GRASP_MOTIONS = ("lift", "lift_translate", "lift_squeeze")


def plan_grasp(tool: ToolAsset, points: np.ndarray, frames: int, rng: np.random.Generator) -> Plan:
    """Close two fingers across the object, then lift (and translate or squeeze) it."""
    centre = points.mean(axis=0)
    yaw = float(rng.uniform(-np.pi, np.pi))
    R = Rotation.from_euler("z", yaw).as_matrix()
    across = R[:, 1]  # fingers close along the tool's y axis
    half_w = float(np.abs((points - centre) @ across).max())
    finger = tool.finger_half
    finger_y = finger[1]
    open_w = 2.0 * (half_w + finger_y) + 0.02
    squeeze = float(rng.uniform(*GRASP_SQUEEZE_FRACTION))
    closed_w = 2.0 * (half_w * (1.0 - squeeze) + finger_y)
    z = max(float(centre[2]), finger[2] + TOOL_CLEARANCE_M)
    motion = str(rng.choice(GRASP_MOTIONS))
    lift = float(rng.uniform(*LIFT_M))
    hold = int(rng.integers(HOLD_FRAMES[0], HOLD_FRAMES[1] + 1))
    moving = frames - 1 - hold
    n_close, n_move = _segments(moving, [0.3, 0.7])

    start = np.array([centre[0], centre[1], z])
    widths = [np.linspace(open_w, closed_w, n_close + 1)]
    path = [np.repeat(start[None], n_close + 1, axis=0)]
    lifted = start + np.array([0.0, 0.0, lift])
    if motion == "lift":
        path.append(_linear_path(start, lifted, n_move + 1)[1:])
        widths.append(np.full(n_move, closed_w))
    elif motion == "lift_translate":
        n_lift, n_side = _segments(n_move, [0.5, 0.5])
        theta = rng.uniform(-np.pi, np.pi)
        side = lifted + float(rng.uniform(*TRANSLATE_M)) * np.array(
            [np.cos(theta), np.sin(theta), 0]
        )
        path += [
            _linear_path(start, lifted, n_lift + 1)[1:],
            _linear_path(lifted, side, n_side + 1)[1:],
        ]
        widths.append(np.full(n_move, closed_w))
    else:  # squeeze further while lifting
        path.append(_linear_path(start, lifted, n_move + 1)[1:])
        extra = float(rng.uniform(0.05, 0.15)) * half_w * 2.0
        widths.append(
            np.linspace(closed_w, max(closed_w - extra, 2 * finger_y + 0.004), n_move + 1)[1:]
        )
    pos = np.concatenate(path)
    w = np.concatenate(widths)
    pos = np.concatenate([pos, np.repeat(pos[-1:], hold, axis=0)])
    w = np.concatenate([w, np.repeat(w[-1:], hold)])
    pos = _with_noise(pos, rng)
    pos[:, 2] = np.maximum(pos[:, 2], finger[2] + TOOL_CLEARANCE_M)
    return Plan(
        _poses(R, pos),
        w,
        {
            "motion": motion,
            "lift": lift,
            "squeeze": squeeze,
            "hold_frames": hold,
            "close_frames": n_close,
            "direction": [0.0, 0.0, 1.0],
        },
    )
