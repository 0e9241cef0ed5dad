"""The rig's bundle adjustment: one solver core shared by the board-world and robot-world solves.

Both solves fit every camera's ``T_cam_world`` and a few more rigid "blocks" (the board
world: one ``T_world_board`` per free board pose; the robot world: the one
``T_flange_board``), to the board corners, which are known in the board's frame. What
differs is only how a corner reaches the world (``place``). Residuals are reprojection
errors; the loss is robust (soft-L1 by default, its scale in pixels), followed by
outlier rejection (residuals over ``max(3 RMS, 1.5 px)``, the RMS that the median residual
implies: :func:`outlier_limit`) and another solve.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from more.calib.board import BoardSpec
from more.calib.poses import T_to_rt, invert, rt_to_T
from more.calib.views import Observations
from more.core.camera import pixel_rays, project
from more.core.capture import CameraInfo
from more.core.geometry import transform_points_np

Row = tuple[int, str, int]
"""One observed corner: (frame, camera serial, corner id)."""


MEAN_PER_MEDIAN_CHI2_2 = 1.0 / np.log(2.0)
"""Mean over median of a 2-D Gaussian's squared residual (chi-squared, 2 dof: 2 / 2 ln 2)."""


def outlier_limit(err: np.ndarray) -> float:
    """Corners whose residual (px) reaches this are outliers: max(3 RMS, 1.5 px), the RMS
    the median residual implies for Gaussian corner noise. The plain RMS took the
    outliers in with it: 2 % of the corners 5-20 px off raised it from 0.4 to about
    1.7 px, and corners 5 px off stayed in the fit."""
    err = np.asarray(err, dtype=np.float64)
    if not err.size:
        return 1.5
    rms = float(np.sqrt(MEAN_PER_MEDIAN_CHI2_2 * np.median(err**2)))
    return max(3.0 * rms, 1.5)


def robust_solve(
    residuals: Callable[[np.ndarray, np.ndarray], np.ndarray],
    sparsity: Callable[[np.ndarray], lil_matrix],
    x0: np.ndarray,
    n: int,
    rounds: int,
    loss: str = "soft_l1",
    scale: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Robust least squares (``loss``, scale in pixels) over the kept corners, then outlier
    rejection, up to ``rounds`` solves or until the kept set stops changing.
    ``residuals(x, keep)`` gives the kept corners' (u, v) residuals; returns the solution
    and the boolean kept mask of n corners."""
    keep = np.ones(n, bool)
    x = x0
    for r in range(rounds):
        sol = least_squares(
            residuals, x, jac_sparsity=sparsity(keep), loss=loss, f_scale=scale,
            x_scale="jac", args=(keep,), method="trf", xtol=1e-10, ftol=1e-10, gtol=1e-10,
        )  # fmt: skip
        x = sol.x
        err = np.linalg.norm(residuals(x, np.ones(n, bool)).reshape(-1, 2), axis=1)
        new_keep = err < outlier_limit(err[keep])
        if np.array_equal(new_keep, keep) or r == rounds - 1:
            break  # the last solve's mask is the one returned: the one x was solved with
        keep = new_keep
    return x, keep


@dataclass
class Problem:
    """The corners a bundle adjustment fits, and how they reach the world."""

    cams: dict[str, CameraInfo]
    rows: list[Row]
    uv: np.ndarray
    """(n, 2) detected corner pixels."""
    X: np.ndarray
    """(n, 3) the corners in the board's frame."""
    block_of: np.ndarray
    """(n,) the block each corner moves with (-1: none, fixed)."""
    place: Callable[[list[np.ndarray]], np.ndarray]
    """The blocks' poses -> the corners in the world, (n, 3)."""

    @property
    def serials(self) -> list[str]:
        return list(self.cams)

    @property
    def cam_idx(self) -> np.ndarray:
        return np.array([self.serials.index(s) for _, s, _ in self.rows])


Unpack = Callable[[np.ndarray], tuple[list[np.ndarray], list[np.ndarray]]]


def model(
    p: Problem, nb: int
) -> tuple[
    Unpack, Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray, np.ndarray], np.ndarray]
]:
    """The parameters ``x`` (``(rvec, t)`` of every ``T_cam_world``, then of the ``nb``
    blocks) -> (poses, the corners in the cameras, the kept corners' residuals in pixels)."""
    serials, X, uv, cam_idx = p.serials, p.X, p.uv, p.cam_idx
    nc = len(serials)

    def unpack(x: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
        cw = [rt_to_T(x[6 * i : 6 * i + 3], x[6 * i + 3 : 6 * i + 6]) for i in range(nc)]
        off = 6 * nc
        wb = [rt_to_T(x[off + 6 * i : off + 6 * i + 3], x[off + 6 * i + 3 : off + 6 * i + 6])
              for i in range(nb)]  # fmt: skip
        return cw, wb

    # The intrinsics are fixed, so the observations are undistorted once and the solver
    # works on the ideal image plane, in pixels (focal lengths times normalised
    # coordinates): no distortion model inside the loop. Distortion changes the local
    # pixel scale by a few per cent at most, so the weighting barely moves; the
    # reported residuals are recomputed in distorted pixels through the full model.
    focal = np.stack([np.array([p.cams[s].K[0, 0], p.cams[s].K[1, 1]]) for s in serials])[cam_idx]
    ideal = np.empty_like(uv)
    for i, s in enumerate(serials):
        sel = cam_idx == i
        ideal[sel] = pixel_rays(p.cams[s], uv[sel])[:, :2]

    def camera_points(x: np.ndarray) -> np.ndarray:
        cw, wb = unpack(x)
        pw = p.place(wb)
        pc = np.empty_like(X)
        for i in range(nc):
            sel = cam_idx == i
            pc[sel] = transform_points_np(cw[i], pw[sel])
        return pc

    def residuals(x: np.ndarray, keep: np.ndarray) -> np.ndarray:
        pc = camera_points(x)
        return ((pc[:, :2] / pc[:, 2:3] - ideal) * focal)[keep].reshape(-1)

    return unpack, camera_points, residuals


def pack(T_cam_world: list[np.ndarray], blocks: list[np.ndarray]) -> np.ndarray:
    return np.concatenate([*(T_to_rt(T) for T in T_cam_world), *(T_to_rt(T) for T in blocks)])


def bundle_adjust(
    p: Problem,
    T_cam_world: list[np.ndarray],
    blocks: list[np.ndarray],
    rounds: int,
    loss: str = "soft_l1",
    scale: float = 1.0,
) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """Refine the cameras' ``T_cam_world`` and the blocks; returns them and the corners'
    residuals in distorted pixels (NaN for the outliers left out)."""
    serials, X, uv, cam_idx = p.serials, p.X, p.uv, p.cam_idx
    nc = len(serials)
    x0 = pack(T_cam_world, blocks)
    unpack, camera_points, residuals = model(p, len(blocks))

    def sparsity(keep: np.ndarray) -> lil_matrix:
        idx = np.nonzero(keep)[0]
        A = lil_matrix((2 * len(idx), len(x0)), dtype=int)
        for r, k in enumerate(idx):
            c = 6 * cam_idx[k]
            A[2 * r : 2 * r + 2, c : c + 6] = 1
            if p.block_of[k] >= 0:
                b = 6 * nc + 6 * p.block_of[k]
                A[2 * r : 2 * r + 2, b : b + 6] = 1
        return A

    x, keep = robust_solve(residuals, sparsity, x0, len(X), rounds, loss, scale)
    cw, wb = unpack(x)
    pc = camera_points(x)
    res = np.empty_like(uv)
    for i, s in enumerate(serials):
        sel = cam_idx == i
        res[sel] = project(p.cams[s], pc[sel]) - uv[sel]
    return cw, wb, np.where(keep[:, None], res, np.nan)


def _rows(
    spec: BoardSpec, views: list[tuple[tuple[int, str], Any]]
) -> tuple[list[Row], np.ndarray, np.ndarray]:
    rows = [(f, s, int(j)) for (f, s), d in views for j in d.ids]
    uv = np.concatenate([d.corners for _, d in views]) if views else np.zeros((0, 2))
    return rows, uv, spec.corner_points()[[j for _, _, j in rows]]


def board_world_problem(
    cams: dict[str, CameraInfo],
    spec: BoardSpec,
    views: list[tuple[tuple[int, str], Any]],
    fixed_board: int,
    T_fixed: np.ndarray,
) -> tuple[Problem, list[int]]:
    """The board world's problem: one block per board pose but ``fixed_board`` (held at
    ``T_fixed``: it is the world); returns it and the blocks' frames."""
    boards = sorted({f for (f, _), _ in views} - {fixed_board})
    rows, uv, X = _rows(spec, views)
    board_idx = np.array([boards.index(f) if f != fixed_board else -1 for f, _, _ in rows])

    def place(wb: list[np.ndarray]) -> np.ndarray:
        pw = np.empty_like(X)
        for i in range(-1, len(boards)):
            sel = board_idx == i
            pw[sel] = transform_points_np(T_fixed if i < 0 else wb[i], X[sel])
        return pw

    return Problem(cams, rows, uv, X, board_idx, place), boards


def solve_board_world(
    cams: dict[str, CameraInfo],
    spec: BoardSpec,
    obs: Observations,
    T_cam: dict[str, np.ndarray],
    T_board: dict[int, np.ndarray],
    fixed_board: int,
    loss: str = "soft_l1",
    scale: float = 1.0,
) -> tuple[dict[str, np.ndarray], dict[int, np.ndarray], np.ndarray, list[Row]]:
    """``T_world_cam`` and ``T_world_board`` refined from the initial guess, the board of
    ``fixed_board`` held (it is the world); and the corners' residuals and rows."""
    serials = list(T_cam)
    views = [(k, d) for k, d in sorted(obs.detections.items())
             if k[0] in T_board and k[1] in T_cam]  # fmt: skip
    problem, boards = board_world_problem(
        {s: cams[s] for s in serials}, spec, views, fixed_board, T_board[fixed_board]
    )
    T_fixed = T_board[fixed_board]
    cw, wb, res = bundle_adjust(
        problem, [invert(T_cam[s]) for s in serials], [T_board[f] for f in boards], 2, loss, scale
    )
    T_world_cam = {s: invert(cw[i]) for i, s in enumerate(serials)}
    T_world_board = {fixed_board: T_fixed, **{f: wb[i] for i, f in enumerate(boards)}}
    return T_world_cam, T_world_board, res, problem.rows


def robot_world_problem(
    cams: dict[str, CameraInfo],
    spec: BoardSpec,
    views: dict[tuple[int, str], Any],
    flange: dict[int, np.ndarray],
) -> Problem:
    """The robot world's problem: one block, ``T_flange_board``; the flange poses held."""
    rows, uv, X = _rows(spec, sorted(views.items()))
    base_flange = np.stack([flange[f] for f, _, _ in rows])

    def place(blocks: list[np.ndarray]) -> np.ndarray:
        pf = transform_points_np(blocks[0], X)
        return np.einsum("nij,nj->ni", base_flange[:, :3, :3], pf) + base_flange[:, :3, 3]

    return Problem(cams, rows, uv, X, np.zeros(len(rows), int), place)


def solve_robot_world(
    cams: dict[str, CameraInfo],
    spec: BoardSpec,
    views: dict[tuple[int, str], Any],
    flange: dict[int, np.ndarray],
    T_cam_base: dict[str, np.ndarray],
    T_flange_board: np.ndarray,
    loss: str = "soft_l1",
    scale: float = 1.0,
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, list[Row]]:
    """``T_base_cam`` per camera and ``T_flange_board`` refined from the initial guess, the
    flange poses held (the robot measured them); and the corners' residuals and rows."""
    serials = list(cams)
    problem = robot_world_problem(cams, spec, views, flange)
    cw, blocks, res = bundle_adjust(
        problem, [T_cam_base[s] for s in serials], [T_flange_board], 3, loss, scale
    )
    return {s: invert(cw[i]) for i, s in enumerate(serials)}, blocks[0], res, problem.rows


def summarise(res: np.ndarray, rows: list[Row], serials: list[str]) -> dict[str, Any]:
    err = np.linalg.norm(res, axis=1)
    used = np.isfinite(err)
    per_cam = {}
    for s in serials:
        sel = np.array([r[1] == s for r in rows]) & used
        per_cam[s] = {
            "rms_px": float(np.sqrt((err[sel] ** 2).mean())) if sel.any() else None,
            "observations": int(sel.sum()),
        }
    per_view: dict[str, float] = {}
    for f, s in sorted({(r[0], r[1]) for r in rows}):
        sel = np.array([(r[0], r[1]) == (f, s) for r in rows]) & used
        if sel.any():
            per_view[f"{f}:{s}"] = float(np.sqrt((err[sel] ** 2).mean()))
    return {
        "rms_px": float(np.sqrt((err[used] ** 2).mean())),
        "observations": int(used.sum()),
        "outliers": int((~used).sum()),
        "per_camera": per_cam,
        "per_view_rms_px": per_view,
    }
