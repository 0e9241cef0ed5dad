"""Look at one episode: a PNG strip of frames (matplotlib) or a rerun recording (.rrd).

Both write atomically (:func:`more.core.io.atomic_path`). matplotlib and rerun
are imported inside the functions so that importing this module stays cheap.
"""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np

from more.core.episode import Episode
from more.core.errors import MoreError
from more.core.io import atomic_path

OBJECT_COLOUR = "tab:blue"
TOOL_COLOUR = "tab:orange"
_OBJECT_RGB = (31, 119, 180)  # tab:blue
_TOOL_RGB = (255, 127, 14)  # tab:orange


def strip_frames(num_frames: int, frames: int = 6) -> list[int]:
    """Up to ``frames`` frame indices evenly spaced over ``0 .. num_frames - 1``, ends included."""
    if num_frames < 1 or frames < 1:
        return []
    picks = np.linspace(0, num_frames - 1, min(frames, num_frames)).round().astype(int)
    return sorted({int(i) for i in picks})


def _cube_limits(ep: Episode) -> tuple[np.ndarray, np.ndarray]:
    """One cube (equal extent per axis) that holds every object and tool point of the episode."""
    pts = np.concatenate(
        [ep.object_points.reshape(-1, 3), ep.tool_points.reshape(-1, 3)], axis=0
    ).astype(np.float64)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = (lo + hi) / 2
    half = max(float((hi - lo).max()) / 2 * 1.05, 1e-3)
    return centre - half, centre + half


def plot_episode_strip(ep: Episode, path: Path | str, frames: int = 6) -> Path:
    """Write a PNG with ``frames`` evenly spaced 3D scatter panels of ``ep``; returns ``path``.

    Object points are tab:blue, tool points tab:orange; every panel shares the
    same axis limits, so motion between panels is motion in the world.
    """
    from matplotlib.figure import Figure

    path = Path(path)
    picks = strip_frames(ep.num_frames, frames)
    lo, hi = _cube_limits(ep)
    fig = Figure(figsize=(3.0 * len(picks), 3.6), dpi=100)
    fig.suptitle(
        f"{ep.regime} · object {ep.object_id} · tool {ep.tool_id} · {ep.action_kind} "
        f"· {ep.num_frames} frames, dt {ep.dt:.4g} s"
    )
    for j, t in enumerate(picks):
        ax = fig.add_subplot(1, len(picks), j + 1, projection="3d")
        obj, tool = ep.object_points[t], ep.tool_points[t]
        ax.scatter(obj[:, 0], obj[:, 1], obj[:, 2], s=2, c=OBJECT_COLOUR, depthshade=False)
        ax.scatter(tool[:, 0], tool[:, 1], tool[:, 2], s=2, c=TOOL_COLOUR, depthshade=False)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect((1, 1, 1))
        ax.set_title(f"frame {t} (t = {t * ep.dt:.2f} s)", fontsize=9)
        ax.tick_params(labelsize=6)
        ax.set_xlabel("x", fontsize=7)
        ax.set_ylabel("y", fontsize=7)
        ax.set_zlabel("z", fontsize=7)
    fig.subplots_adjust(left=0.02, right=0.98, bottom=0.04, top=0.84, wspace=0.1)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def record_episode_rrd(ep: Episode, path: Path | str) -> Path:
    """Write a rerun recording of ``ep``: object/tool Points3D on a ``frame`` sequence timeline.

    Also sets a ``time`` duration timeline (frame * dt) and, where the episode
    has tool poses, logs them as a Transform3D on ``world/tool_pose``.
    """
    import rerun as rr

    path = Path(path)
    rec = rr.RecordingStream("more", recording_id=uuid.uuid4())
    with atomic_path(path) as tmp:
        rec.save(tmp)
        rec.log(
            "episode",
            rr.TextDocument(
                "\n".join(
                    [
                        f"regime: {ep.regime}",
                        f"action: {ep.action_kind}",
                        f"object: {ep.object_id}",
                        f"tool: {ep.tool_id}",
                        f"simulator: {ep.simulator} {ep.simulator_version}",
                        f"seed: {ep.seed}",
                        f"dt: {ep.dt:g} s",
                        *(f"{k}: {v:g}" for k, v in ep.params.items()),
                    ]
                )
            ),
            static=True,
        )
        for t in range(ep.num_frames):
            rec.set_time("frame", sequence=t)
            rec.set_time("time", duration=t * ep.dt)
            rec.log("world/object", rr.Points3D(ep.object_points[t], colors=_OBJECT_RGB))
            rec.log("world/tool", rr.Points3D(ep.tool_points[t], colors=_TOOL_RGB))
            if ep.tool_poses is not None:
                pose = ep.tool_poses[t]
                rec.log(
                    "world/tool_pose", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3])
                )
        rec.flush()
        rec.disconnect()
        if not tmp.is_file():
            raise MoreError(f"{path}: rerun wrote no recording (is logging disabled by RERUN=off?)")
    return path
