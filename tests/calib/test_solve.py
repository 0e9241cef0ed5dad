"""calib/solve.py's robust solve: the kept mask it returns is the one its solution used."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse import lil_matrix

from more.calib.solve import robust_solve


def _problem(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Corners offset by a common (u, v) shift with 0.3 px noise, five of them 40 px off."""
    shift = np.array([3.0, -2.0])
    uv = shift + rng.normal(0.0, 0.3, (60, 2))
    uv[:5] += 40.0
    return uv, shift


def test_the_mask_returned_is_the_one_solved_with() -> None:
    rng = np.random.default_rng(0)
    uv, shift = _problem(rng)

    def residuals(x: np.ndarray, keep: np.ndarray) -> np.ndarray:
        return (uv[keep] - x).ravel()

    def sparsity(keep: np.ndarray) -> lil_matrix:
        m = lil_matrix((2 * int(keep.sum()), 2))
        m[0::2, 0] = 1
        m[1::2, 1] = 1
        return m

    # One round: one solve, over every corner; the outliers it would reject next are not
    # marked (they used to be, against a solution that still used them).
    x1, keep1 = robust_solve(residuals, sparsity, np.zeros(2), len(uv), rounds=1, loss="linear")
    assert keep1.all()
    assert np.allclose(x1, uv.mean(axis=0), atol=1e-6)
    # Enough rounds: the outliers out, and the solution is the least-squares fit of the kept.
    x, keep = robust_solve(residuals, sparsity, np.zeros(2), len(uv), rounds=5, loss="linear")
    assert not keep[:5].any() and keep[5:].all()
    assert np.allclose(x, uv[keep].mean(axis=0), atol=1e-6)
    assert np.abs(x - shift).max() < 0.2


def test_the_outlier_limit_is_not_raised_by_the_outliers() -> None:
    """Gaussian corner noise (0.2 px per axis: RMS 0.28 px) with 2 % of the corners 5-20 px
    off: the limit follows the inliers' RMS (3 x 0.28 px, floored at 1.5 px), so a corner
    5 px off is out. The plain RMS over all corners rose to ~1.7 px and let it in."""
    from more.calib.solve import outlier_limit

    rng = np.random.default_rng(0)
    inliers = np.linalg.norm(rng.normal(0.0, 0.2, (4900, 2)), axis=1)
    outliers = rng.uniform(5.0, 20.0, 100)
    err = np.concatenate([inliers, outliers])
    assert outlier_limit(err) == 1.5  # 3 x ~0.29 px, under the floor
    assert np.sqrt((err**2).mean()) * 3 > 5.0  # the plain RMS's limit, for the record
    wide = np.linalg.norm(rng.normal(0.0, 1.0, (4900, 2)), axis=1)  # 1 px per axis
    limit = outlier_limit(np.concatenate([wide, outliers]))
    assert limit == pytest.approx(3 * np.sqrt(2.0), rel=0.05)  # 3 x the inliers' RMS
    assert outlier_limit(np.zeros(0)) == 1.5
