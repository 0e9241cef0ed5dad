import numpy as np
import pytest

from more.core.errors import MoreError
from more.plan.driver import Driver, Limits, Trajectory, clip_waypoints
from tests.plan.conftest import FakeDriver


def _poses(points: list[list[float]]) -> np.ndarray:
    T = np.repeat(np.eye(4)[None], len(points), axis=0)
    T[:, :3, 3] = points
    return T


def test_waypoints_inside_the_limits_pass_unchanged() -> None:
    lim = Limits()
    start = _poses([[0.4, 0.0, 0.1]])[0]
    traj = Trajectory(_poses([[0.405, 0.0, 0.1], [0.41, 0.002, 0.1]]))
    ex = clip_waypoints(start, traj, lim, 0.05, 0.0)
    np.testing.assert_array_equal(ex.poses, traj.poses)
    assert ex.clipped == []


def test_a_waypoint_outside_the_workspace_is_moved_onto_it_and_logged() -> None:
    lim = Limits(workspace_min=(0.25, -0.35, 0.0), workspace_max=(0.75, 0.35, 0.45), max_speed=10)
    start = _poses([[0.7, 0.0, 0.1]])[0]
    ex = clip_waypoints(start, Trajectory(_poses([[0.9, 0.0, -0.2]])), lim, 0.05, 0.0)
    np.testing.assert_allclose(ex.poses[0, :3, 3], [0.75, 0.0, 0.0])
    assert len(ex.clipped) == 1 and "outside the workspace" in ex.clipped[0]


def test_a_fast_step_is_shortened_to_the_speed_limit_along_its_direction() -> None:
    lim = Limits(max_speed=0.2)  # 10 mm per 50 ms
    start = _poses([[0.4, 0.0, 0.1]])[0]
    ex = clip_waypoints(start, Trajectory(_poses([[0.43, 0.04, 0.1]])), lim, 0.05, 0.0)
    step = ex.poses[0, :3, 3] - start[:3, 3]
    assert np.linalg.norm(step) == pytest.approx(0.01)
    np.testing.assert_allclose(step / np.linalg.norm(step), [0.6, 0.8, 0.0])
    assert "over 10.0 mm" in ex.clipped[0]


def test_bad_trajectories_and_limits_are_refused() -> None:
    with pytest.raises(MoreError, match="finite"):
        clip_waypoints(np.eye(4), Trajectory(np.full((2, 4, 4), np.nan)), Limits(), 0.05, 0.0)
    with pytest.raises(MoreError, match="below max"):
        Limits(workspace_min=(1, 0, 0), workspace_max=(0, 1, 1))


@pytest.mark.parametrize("drv", ["fake", "sim", "real"])
def test_every_driver_satisfies_the_protocol(drv: str) -> None:
    """Each driver has every method of ``Driver`` with its parameters (names, kinds,
    defaults), not only the names a runtime-checkable Protocol looks at."""
    import inspect

    from more.real.driver import RealDriver
    from more.sim.driver import SimDriver

    cls = {"fake": FakeDriver, "sim": SimDriver, "real": RealDriver}[drv]
    if drv == "fake":
        assert isinstance(FakeDriver(), Driver)
    methods = [n for n, v in vars(Driver).items() if callable(v) and not n.startswith("_")]
    assert {"observe", "execute", "grasp", "release", "close"} <= set(methods)
    for name in methods:
        want = inspect.signature(getattr(Driver, name)).parameters
        got = inspect.signature(getattr(cls, name)).parameters
        shape = [(p.name, p.kind, p.default) for p in want.values()]
        assert [(p.name, p.kind, p.default) for p in got.values()] == shape, (drv, name)
