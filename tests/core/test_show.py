"""The episode strip and the rerun writer: what a person sees matches the episode."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from more.core.episode import Episode
from more.core.show import (
    COLOURS,
    axis_unit,
    episode_strip_figure,
    plot_episode_strip,
    record_episode_rrd,
    strip_frames,
)
from tests.core.test_episode import make_episode


def _table_top(scale: float) -> Episode:
    """An episode whose points span ``scale`` metres around a table-top spot."""
    ep = make_episode(3, T=9, N=32, M=6)
    obj = ep.object_points * np.float32(scale / 6) + np.array([0.5, 0.0, 0.05], np.float32)
    tool = ep.tool_points * np.float32(scale / 6) + np.array([0.4, 0.0, 0.05], np.float32)
    return dataclasses.replace(ep, object_points=obj, tool_points=tool)


def test_strip_panels_show_the_episode_points_in_millimetres() -> None:
    ep = _table_top(0.2)
    fig = episode_strip_figure(ep, frames=4)
    picks = strip_frames(ep.num_frames, 4)
    assert picks == [0, 3, 5, 8]
    axes = fig.axes
    assert len(axes) == 4
    for ax, t in zip(axes, picks, strict=True):
        assert (ax.get_xlabel(), ax.get_ylabel(), ax.get_zlabel()) == ("x (mm)", "y (mm)", "z (mm)")
        obj, tool = ax.collections[:2]
        # The scatter's points are the episode's frame t, in mm (x, y of the 3D offsets).
        xs, ys, zs = obj._offsets3d
        np.testing.assert_allclose(np.c_[xs, ys, zs], ep.object_points[t] * 1e3, rtol=1e-6)
        xs, ys, zs = tool._offsets3d
        np.testing.assert_allclose(np.c_[xs, ys, zs], ep.tool_points[t] * 1e3, rtol=1e-6)
        for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
            lo, hi = axis.get_view_interval()
            assert len([v for v in axis.get_majorticklocs() if lo <= v <= hi]) <= 5
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == ["object", "tool"]
    colours = [h.get_color() for h in legend.legend_handles]
    assert colours == [COLOURS["object"][0], COLOURS["tool"][0]]


def test_axis_unit_switches_to_metres_past_a_metre() -> None:
    assert axis_unit(0.3) == ("mm", 1e3)
    assert axis_unit(2.5) == ("m", 1.0)


def test_strip_and_recording_are_written_whole(tmp_path: Path) -> None:
    ep = _table_top(0.2)
    png = plot_episode_strip(ep, tmp_path / "ep.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rrd = record_episode_rrd(ep, tmp_path / "ep.rrd")
    # Read back with rerun's own reader: every frame's clouds and tool pose, where the
    # frame timeline puts them.
    from rerun.chunk import RrdReader

    logged: dict[str, dict[int, np.ndarray]] = {}
    for chunk in RrdReader(rrd).stream().to_chunks():
        rows = chunk.to_record_batch()
        if "frame" not in rows.schema.names:
            continue
        col = {"/world/tool_pose": "Transform3D:translation"}.get(
            str(chunk.entity_path), "Points3D:positions"
        )
        got = logged.setdefault(str(chunk.entity_path), {})
        values = rows.column(col).to_pylist()
        for t, v in zip(rows.column("frame").to_pylist(), values, strict=True):
            got[t] = np.asarray(v, dtype=np.float64)
    frames = list(range(ep.num_frames))
    assert sorted(logged) == ["/world/object", "/world/tool", "/world/tool_pose"]
    assert all(sorted(v) == frames for v in logged.values())
    for t in frames:
        np.testing.assert_allclose(logged["/world/object"][t], ep.object_points[t], atol=1e-7)
        np.testing.assert_allclose(logged["/world/tool"][t], ep.tool_points[t], atol=1e-7)
        assert ep.tool_poses is not None
        np.testing.assert_allclose(logged["/world/tool_pose"][t].ravel(), ep.tool_poses[t, :3, 3],
                                   atol=1e-7)  # fmt: skip
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep.png", "ep.rrd"]  # no temporaries


@pytest.mark.parametrize("role", ["object", "tool", "goal", "prediction"])
def test_every_role_has_one_colour(role: str) -> None:
    from matplotlib.colors import to_rgb

    name, rgb = COLOURS[role]
    assert tuple(round(255 * c) for c in to_rgb(name)) == rgb
