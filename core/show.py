"""Look at one episode: a PNG strip of frames (matplotlib) or a rerun recording (.rrd).

Every rerun recording of the toolkit (``more data show``, and each MPC trial's
``.rrd``) is written through :func:`recording`, with one colour per role
(:data:`COLOURS`), the same ones the PNG strips use. Both write atomically
(:func:`more.core.io.atomic_path`); open a recording with ``rerun FILE.rrd``.
matplotlib and rerun are imported inside the functions so that importing this
module stays cheap.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from more.core.episode import Episode
from more.core.errors import MoreError
from more.core.figures import pyplot, save_figure
from more.core.io import atomic_path

COLOURS: dict[str, tuple[str, tuple[int, int, int]]] = {
    "object": ("tab:blue", (31, 119, 180)),
    "tool": ("tab:orange", (255, 127, 14)),
    "goal": ("tab:green", (44, 160, 44)),
    "prediction": ("tab:purple", (148, 103, 189)),
}
"""Each role's colour: its matplotlib name and its RGB, for plots and recordings alike."""
OBJECT_COLOUR = COLOURS["object"][0]
TOOL_COLOUR = COLOURS["tool"][0]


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


def axis_unit(extent_m: float) -> tuple[str, float]:
    """``("mm", 1000)`` for a scene under a metre across, else ``("m", 1)``."""
    return ("mm", 1e3) if extent_m < 1.0 else ("m", 1.0)


def plot_episode_strip(ep: Episode, path: Path | str, frames: int = 6) -> Path:
    """Write :func:`episode_strip_figure` of ``ep`` as a PNG at ``path``; returns ``path``."""
    return save_figure(episode_strip_figure(ep, frames), Path(path))


def episode_strip_figure(ep: Episode, frames: int = 6) -> Any:
    """A figure of ``frames`` evenly spaced 3D scatter panels of ``ep``.

    Object and tool points take :data:`COLOURS` (a legend names them); every panel
    shares the same axis limits, so motion between panels is motion in the world.
    Axes are in millimetres for a table-top scene (metres for one over a metre).
    """
    from matplotlib.lines import Line2D
    from matplotlib.ticker import MaxNLocator

    picks = strip_frames(ep.num_frames, frames)
    lo, hi = _cube_limits(ep)
    unit, scale = axis_unit(float((hi - lo).max()))
    fig = pyplot().figure(figsize=(3.2 * len(picks), 3.9), dpi=100)
    fig.suptitle(
        f"{ep.regime} · object {ep.object_id} · tool {ep.tool_id} · {ep.action_kind} "
        f"· {ep.num_frames} frames, dt {ep.dt:.4g} s"
    )
    for j, t in enumerate(picks):
        ax = fig.add_subplot(1, len(picks), j + 1, projection="3d")
        for role, pts in (("object", ep.object_points[t]), ("tool", ep.tool_points[t])):
            p = np.asarray(pts, np.float64) * scale
            ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=2, c=COLOURS[role][0], depthshade=False)
        ax.set_xlim(lo[0] * scale, hi[0] * scale)
        ax.set_ylim(lo[1] * scale, hi[1] * scale)
        ax.set_zlim(lo[2] * scale, hi[2] * scale)
        ax.set_box_aspect((1, 1, 1))
        ax.set_title(f"frame {t} (t = {t * ep.dt:.2f} s)", fontsize=9)
        for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
            axis.set_major_locator(MaxNLocator(4))  # a few round ticks, not a crowd
        ax.tick_params(labelsize=7, pad=0)
        ax.set_xlabel(f"x ({unit})", fontsize=8, labelpad=2)
        ax.set_ylabel(f"y ({unit})", fontsize=8, labelpad=2)
        ax.set_zlabel(f"z ({unit})", fontsize=8, labelpad=2)
    handles = [
        Line2D([], [], ls="", marker="o", ms=5, color=COLOURS[r][0], label=r)
        for r in ("object", "tool")
    ]
    fig.legend(handles=handles, loc="upper right", fontsize=9, frameon=False)
    fig.subplots_adjust(left=0.02, right=0.97, bottom=0.06, top=0.82, wspace=0.15)
    return fig


class Recording:
    """One open rerun recording (see :func:`recording`): what the toolkit logs, in its colours."""

    def __init__(self, rec: Any) -> None:
        self.rec = rec

    def text(self, entity: str, text: str) -> None:
        """A static text document (what the recording holds, its settings)."""
        import rerun as rr

        self.rec.log(entity, rr.TextDocument(text), static=True)

    def at(self, frame: int, seconds: float) -> None:
        """Log what follows at ``frame`` (a sequence timeline) and ``seconds`` (a duration)."""
        self.rec.set_time("frame", sequence=frame)
        self.rec.set_time("time", duration=seconds)

    def points(self, role: str, points: np.ndarray, static: bool = False) -> None:
        """``points (N, 3)`` metres on ``world/ROLE``, in the role's colour."""
        import rerun as rr

        cloud = rr.Points3D(np.asarray(points), colors=COLOURS[role][1])
        self.rec.log(f"world/{role}", cloud, static=static)

    def pose(self, entity: str, T: np.ndarray) -> None:
        import rerun as rr

        self.rec.log(entity, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))

    def event(self, entity: str, text: str) -> None:
        import rerun as rr

        self.rec.log(entity, rr.TextLog(text))

    def scalar(self, entity: str, value: float) -> None:
        import rerun as rr

        self.rec.log(entity, rr.Scalars(value))


@contextmanager
def recording(path: Path | str, app: str) -> Iterator[Recording]:
    """Write a rerun recording to ``path`` atomically: the file appears complete or not at all."""
    import rerun as rr

    path = Path(path)
    rec = rr.RecordingStream(app, recording_id=uuid.uuid4())
    with atomic_path(path) as tmp:
        rec.save(tmp)
        yield Recording(rec)
        rec.flush()
        rec.disconnect()
        if not tmp.is_file():
            raise MoreError(f"{path}: rerun wrote no recording (is logging disabled by RERUN=off?)")


def record_episode_rrd(ep: Episode, path: Path | str) -> Path:
    """Write a rerun recording of ``ep``: object/tool Points3D on a ``frame`` sequence timeline.

    Also sets a ``time`` duration timeline (frame * dt) and, where the episode
    has tool poses, logs them as a Transform3D on ``world/tool_pose``.
    """
    path = Path(path)
    with recording(path, "more") as r:
        r.text(
            "episode",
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
            ),
        )
        for t in range(ep.num_frames):
            r.at(t, t * ep.dt)
            r.points("object", ep.object_points[t])
            r.points("tool", ep.tool_points[t])
            if ep.tool_poses is not None:
                r.pose("world/tool_pose", ep.tool_poses[t])
    return path
