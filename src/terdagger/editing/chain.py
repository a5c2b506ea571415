"""The position part of the segment edit: a tridiagonal least-squares problem with a closed form.

For the free rows ``x_0 .. x_{n-1}`` (each a vector in R^d) of a chain,

    J(x) = w_fid Σ_i ||x_i - b_i||^2  +  w_smooth Σ_{i=1}^{n-1} ||x_i - x_{i-1}||^2  +  w_end ||x_{n-1} - h||^2

is a convex quadratic; setting ∇J = 0 gives the normal equations

    (w_fid I + w_smooth L + w_end e_{n-1} e_{n-1}^T) x = w_fid b + w_end e_{n-1} h^T,

with ``L`` the path-graph Laplacian (tridiagonal: degree on the diagonal, -1 off it). The matrix is
symmetric positive definite whenever ``w_fid > 0``, so one banded Cholesky solve
(``scipy.linalg.solveh_banded``, O(n d)) gives the unique minimiser for all ``d`` columns at once.

The paper's segment maps onto it as follows (``p`` positions, ``p^h_0`` the human pose):
  * soft endpoint: the free rows are the whole segment, ``w_end = lambda_e`` (``L_end``);
  * hard endpoint ``p_{k*} = p^h_0``: the free rows are all but the last, and the last smoothness
    edge ``lambda_s ||p^h_0 - p_{k*-1}||^2`` becomes the anchor, ``w_end = lambda_s``.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solveh_banded


def chain_least_squares(b: np.ndarray, h: np.ndarray, w_fid: float, w_smooth: float, w_end: float) -> np.ndarray:
    """Minimiser of ``J`` above.

    Args:
        b: ``(n, d)`` fidelity targets, n >= 1.
        h: ``(d,)`` end anchor tied to the last row.
        w_fid, w_smooth, w_end: non-negative weights; the system must be non-singular (w_fid > 0 suffices).

    Returns:
        ``(n, d)`` the solution (a new array).
    """
    n = b.shape[0]
    if n == 1:  # (w_fid + w_end) x = w_fid b + w_end h  (LAPACK's ptsv rejects 1x1 systems)
        return (w_fid * b + w_end * h) / (w_fid + w_end)
    degree = np.zeros(n)  # number of smoothness edges touching each row
    degree[1:] += 1.0
    degree[:-1] += 1.0
    ab = np.empty((2, n))  # upper banded form: ab[0, 1:] super-diagonal, ab[1] diagonal
    ab[0, 0] = 0.0
    ab[0, 1:] = -w_smooth
    ab[1] = w_fid + w_smooth * degree
    ab[1, -1] += w_end
    rhs = w_fid * b  # (n, d)
    rhs[-1] = rhs[-1] + w_end * h
    return solveh_banded(ab, rhs, lower=False, check_finite=False)
