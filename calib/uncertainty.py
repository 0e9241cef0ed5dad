"""How sure the rig's poses are: 1σ per camera from the Gauss-Newton normal equations.

At the solution ``x`` of a bundle adjustment (either solver), the Jacobian ``J`` of the
kept corners' residuals (pixels, the scipy core's model) gives the parameters'
covariance ``s² (JᵀJ)⁻¹``, ``s²`` the residuals' variance (sum of squares over the
degrees of freedom). It is propagated to each camera's pose in the world and relative
to a reference camera; the 1σ reported is the square root of the covariance's trace
(position, mm; rotation, degrees): the RMS length of the error it predicts. pycolmap's
own covariance estimation covers images' ``cam_from_world``, not rig sensors, so the
normal equations are formed here.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from more.calib.poses import invert
from more.calib.solve import Problem, model, pack

STEP = 1e-6
"""Central-difference step (radians, metres)."""


def _jacobian(f: Callable[[np.ndarray], np.ndarray], x: np.ndarray) -> np.ndarray:
    cols = []
    for k in range(x.size):
        d = np.zeros_like(x)
        d[k] = STEP
        cols.append((f(x + d) - f(x - d)) / (2 * STEP))
    return np.stack(cols, axis=1)


def _pose_vector(T: np.ndarray, T0: np.ndarray) -> np.ndarray:
    """``T`` as (position, rotation vector of ``R0ᵀ R``): zero rotation at ``T0``. The
    rotation vector is the skew part's (first order, what the differences need: OpenCV's
    Rodrigues rounds rotations under 1e-5 rad to zero)."""
    D = T0[:3, :3].T @ T[:3, :3]
    r = 0.5 * np.array([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]])
    return np.concatenate([T[:3, 3], r])


def pose_sigmas(
    p: Problem,
    T_cam_world: list[np.ndarray],
    blocks: list[np.ndarray],
    keep: np.ndarray,
    ref: str,
) -> dict[str, dict[str, float]]:
    """Per camera: 1σ of ``T_world_cam`` (``position_mm``, ``rotation_deg``) and of its pose
    relative to camera ``ref`` (``relative_position_mm``, ``relative_rotation_deg``)."""
    unpack, _, residuals = model(p, len(blocks))
    x = pack(T_cam_world, blocks)
    J = _jacobian(lambda y: residuals(y, keep), x)
    r = residuals(x, keep)
    dof = max(r.size - x.size, 1)
    cov = float(r @ r) / dof * np.linalg.pinv(J.T @ J)
    serials = p.serials
    i_ref = serials.index(ref)
    world0 = [invert(T) for T in T_cam_world]

    def poses(y: np.ndarray) -> np.ndarray:
        world = [invert(T) for T in unpack(y)[0]]
        rel = [invert(world[i_ref]) @ T for T in world]
        rel0 = [invert(world0[i_ref]) @ T for T in world0]
        return np.concatenate(
            [_pose_vector(T, T0) for T, T0 in zip(world, world0, strict=True)]
            + [_pose_vector(T, T0) for T, T0 in zip(rel, rel0, strict=True)]
        )

    G = _jacobian(poses, x)
    C = G @ cov @ G.T
    n = len(serials)
    out = {}
    for i, s in enumerate(serials):
        a, b = 6 * i, 6 * (n + i)
        out[s] = {
            "position_mm": 1e3 * float(np.sqrt(np.trace(C[a : a + 3, a : a + 3]))),
            "rotation_deg": float(np.degrees(np.sqrt(np.trace(C[a + 3 : a + 6, a + 3 : a + 6])))),
            "relative_position_mm": 1e3 * float(np.sqrt(max(np.trace(C[b : b + 3, b : b + 3]), 0))),
            "relative_rotation_deg": float(
                np.degrees(np.sqrt(max(np.trace(C[b + 3 : b + 6, b + 3 : b + 6]), 0)))
            ),
        }
    return out
