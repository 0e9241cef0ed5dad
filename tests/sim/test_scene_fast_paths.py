"""The rigid regime's per-frame shortcuts give the same bits as the library calls they replace."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from more.sim.bodies import instability
from more.sim.scene import pos_quat_to_pose


def test_pose_from_quaternion_is_scipys_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    quats = rng.normal(size=(4000, 4)) * rng.uniform(0.2, 3.0, size=(4000, 1))
    quats[:2000] /= np.linalg.norm(quats[:2000], axis=1, keepdims=True)  # pybullet's are unit
    for q in quats:
        pos = rng.normal(size=3)
        T = pos_quat_to_pose(pos.tolist(), q.tolist())
        assert np.array_equal(T[:3, :3], Rotation.from_quat(q).as_matrix())
        assert np.array_equal(T[:3, 3], pos) and np.array_equal(T[3], [0, 0, 0, 1])


def test_a_rigid_body_skips_only_the_fold_in_check() -> None:
    rng = np.random.default_rng(1)
    first = rng.normal(size=(64, 3)) * 0.03 + [0.5, 0.0, 0.05]
    folded = (first - first.mean(0)) * 0.4 + first.mean(0)  # an FEM body folding in
    extent0 = float(np.ptp(first, axis=0).max())
    assert instability(folded, first, first, extent0, 1.0) == "collapsed"
    assert instability(folded, first, first, extent0, 1.0, rigid=True) == ""
    fast = first + np.array([1.0, 0.0, 0.0])  # the other limits still hold for a rigid body
    assert instability(fast, first, first, extent0, 0.05, rigid=True) == "velocity"
