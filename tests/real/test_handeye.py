"""Hand-eye sessions' pairing of frames and flange poses, against the twin."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from more.core.capture import open_capture
from more.core.errors import MoreError
from more.real import arm as A
from more.real.handeye import STILL_M, BoardPoses, record_hand_eye
from more.real.realsense import VirtualSource
from more.real.record import RecordConfig
from more.sim.twin import TwinArm
from tests.real.test_realsense import CAM, _images


class _Lagging:
    """The arm's measured flange trails its last command, as a real servo's does: after
    each stream it reads ``lags[0]``, ``lags[1]``, ... metres off along x, then true."""

    def __init__(self, arm: A.XArm, lags: list[float]) -> None:
        self.arm, self.lags, self.left = arm, lags, 0
        self.stream_calls, self.read_calls = arm.stream, arm.read
        arm.stream = self.stream
        arm.read = self.read

    def stream(self, *args: object, **kwargs: object) -> A.Streamed:
        self.left = len(self.lags)
        return self.stream_calls(*args, **kwargs)

    def read(self) -> A.ArmState:
        state = self.read_calls()
        if self.left:
            T = state.T_base_flange.copy()
            T[0, 3] += self.lags[len(self.lags) - self.left]
            self.left -= 1
            return state._replace(T_base_flange=T)
        return state


def _session(tmp_path: Path, lags: list[float]) -> list[np.ndarray]:
    """Three poses with a lagging arm: the flange poses written."""
    cfg = A.XArmConfig(realtime=False, watchdog_periods=40)

    def render(i: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        return {"c0": _images(i, 0)}

    with TwinArm(T_flange_tool=cfg.T_flange_tool) as twin, A.XArm(twin, cfg) as arm:
        _Lagging(arm, lags)
        with VirtualSource({"c0": CAM}, render) as src:
            out = tmp_path / "cap"
            rec = RecordConfig(out=out, serials=("c0",), progress=False)
            record_hand_eye(src, arm, rec, BoardPoses(n=3))
            truth = BoardPoses(n=3).poses()
    cap = open_capture(out)
    written = [np.asarray(f.T_base_flange) for f in cap.frames]
    assert len(written) == 3
    for T, want in zip(written, truth, strict=True):  # the pose at rest, not mid-lag
        assert np.abs(T[:3, 3] - want[:3, 3]).max() < STILL_M
    return written


def test_a_lagging_arm_is_written_where_it_came_to_rest(tmp_path: Path) -> None:
    """Each frame set gets the flange pose measured once the arm is at rest (it read the
    first pose after the stream, 4 mm short, and after the frames)."""
    _session(tmp_path, [0.004, 0.002, 0.001, 0.0001])


def test_an_arm_that_never_settles_is_refused_in_one_line(tmp_path: Path) -> None:
    from more.real import handeye as H

    with pytest.raises(MoreError, match="did not come to rest") as err:
        old = H.STILL_TIMEOUT_S
        H.STILL_TIMEOUT_S = 0.5
        try:
            _session(tmp_path, [0.003 * (k % 2) for k in range(400)])
        finally:
            H.STILL_TIMEOUT_S = old
    assert "\n" not in str(err.value)


def test_the_board_is_the_safety_layers_tool_in_a_session() -> None:
    """Its four corners sit where the board's size and standoff put them: the flange's
    axis BOARD_STANDOFF_M out, half the diagonal off it (analytic); a session's layer then
    turns slower, so that the corners keep the speed limit."""
    from more.calib.board import BOARD_STANDOFF_M, BoardSpec
    from more.real.handeye import board_tool_points
    from more.real.safety import ROTATION_SPEED_SHARE, SafetyLayer, SafetyLimits

    T_ft = A.mount()
    pts = board_tool_points(T_ft)
    in_flange = pts @ T_ft[:3, :3].T + T_ft[:3, 3]
    w, h = BoardSpec().size_m
    assert np.allclose(in_flange[:, 2], BOARD_STANDOFF_M)
    assert np.allclose(np.hypot(in_flange[:, 0], in_flange[:, 1]), np.hypot(w, h) / 2)
    lim = SafetyLimits()
    layer = SafetyLayer(lim, 0.05, pts, np.linalg.inv(T_ft)[:3, 3])
    reach = np.hypot(np.hypot(w, h) / 2, BOARD_STANDOFF_M - T_ft[2, 3])
    assert layer.reach == pytest.approx(reach)
    assert layer.rot_speed == pytest.approx(ROTATION_SPEED_SHARE * lim.max_speed / reach)
