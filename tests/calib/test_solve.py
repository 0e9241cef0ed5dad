"""calib/solve.py's robust solve: the kept mask it returns is the one its solution used."""

from __future__ import annotations

import numpy as np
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
