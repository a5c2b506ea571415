"""The orientation part of the segment edit: a chain of unit quaternions, solved on the sphere product.

Once every quaternion is put on a consistent hemisphere (all the dot products below >= 0), the
orientation terms of ``L_fid + lambda_s L_smooth + lambda_e L_end`` for the free rows ``q_0..q_{n-1}``
are

    f(q) = α Σ_i (1 - <q_i, b_i>) + β Σ_{i=1}^{n-1} (1 - <q_i, q_{i-1}>) + γ (1 - <q_{n-1}, h>),

    α = lambda_q^f,  β = lambda_s lambda_q^s,
    γ = lambda_e lambda_q^e (soft endpoint)  or  γ = β (hard endpoint: the edge to the fixed q_{k*} = q^h_0).

``f`` is linear in each ``q_i`` but the constraint ``||q_i|| = 1`` makes the problem non-convex.
We solve it in three steps:

1. **Initialisation (chordal relaxation).** For unit vectors ``1 - <a, b> = ||a - b||^2 / 2``, so
   ``f`` equals the chain least-squares problem of :mod:`terdagger.editing.chain` restricted to the
   spheres. Dropping the constraint gives a tridiagonal solve; normalising each row gives the start.
   (This is the quaternion analogue of blending the base rows towards ``h``.)
2. **Riemannian Newton on (S^3)^n.** With the field ``c_i = ∂(-f)/∂q_i = α b_i + β (q_{i-1} + q_{i+1})
   [+ γ h for the last row]`` and ``λ_i = <q_i, c_i>``, in the tangent basis
   ``E_i = [q_i⊗x, q_i⊗y, q_i⊗z]`` (columns of the left-multiplication matrix of ``q_i``):

       grad f_i  = -E_i^T c_i                              (3,)
       Hess f_ii =  λ_i I_3                                (3, 3)
       Hess f_{i,i+1} = -β E_i^T E_{i+1} = -β (w I + [v]_x),  (w, v) = conj(q_i) ⊗ q_{i+1}

   The Hessian is block-tridiagonal (a banded system of half-bandwidth 5, ``solveh_banded``). The
   step ``ξ`` moves each row along the sphere's geodesic, ``q_i <- q_i ⊗ exp(2 ξ_i)``, with an
   Armijo backtracking line search and a Levenberg shift if the Hessian is not positive definite.
   At the solution ``λ_i ≈ α + 2β > 2β``, so the Hessian is diagonally dominant (positive definite
   whenever ``α > 0``) and Newton converges quadratically: 2-4 iterations in practice.
3. **Sign pattern.** The paper's terms use ``|<., .>|``; ``1 - |d| = min(1 - d, 1 + d)``, so the true
   objective is the minimum of the signed one over the sign of each term. After solving we re-align
   (chain the solution, flip each ``b_i`` and ``h`` onto it); if any sign changed, the true objective
   went strictly down and we solve again. At termination the result is a stationary point, and a
   local minimum, of the paper's objective.

Why this is the global minimum in practice: on the open hemisphere ``<q, b> > 0`` the fidelity term
``1 - <q, b>`` is geodesically convex (its second derivative along a unit-speed geodesic is ``<q, b>``),
and the coupling terms are nearly so when neighbours are close, so for smooth trajectories the
objective is convex around the base and the local minimum is unique. Where consecutive rows are more
than 60° apart the sign of a term is genuinely ambiguous and several minima exist; there
:func:`solve_orientation_chain` branches over those signs (see its docstring).

Tests compare the result with ``scipy.optimize.minimize`` from many random starts.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import LinAlgError, solveh_banded

from terdagger.editing.chain import chain_least_squares
from terdagger.editing.errors import EditingError
from terdagger.geometry import quat_align, quat_conj, quat_exp, quat_mul

_GRAD_TOL = 1e-13  # stop when the largest Riemannian gradient coordinate falls below this (times scale)
_MAX_NEWTON = 60
_MAX_SIGN_PASSES = 8
_INIT_EPS = 1e-12  # tiny pull towards the base rows: keeps the relaxation non-singular when α = γ = 0
_AMBIGUOUS_DOT = float(np.cos(np.pi / 6))  # |<q_a, q_b>| below this: rotations more than 60° apart
_MAX_BRANCH_EDGES = 6  # at most 2^6 sign patterns are tried


def chain_align(q: np.ndarray) -> np.ndarray:
    """Flip rows of ``q (n, 4)`` so consecutive rows have non-negative dot products (a new array)."""
    out = q.copy()
    for i in range(1, out.shape[0]):
        if np.dot(out[i], out[i - 1]) < 0.0:
            out[i] = -out[i]
    return out


def signed_objective(q: np.ndarray, b: np.ndarray, h: np.ndarray, alpha: float, beta: float, gamma: float) -> float:
    """``f(q)`` above with signed dot products; ``q, b (n, 4)``, ``h (4,)``."""
    fid = alpha * np.sum(1.0 - np.sum(q * b, axis=-1))
    smooth = beta * np.sum(1.0 - np.sum(q[1:] * q[:-1], axis=-1))
    end = gamma * (1.0 - np.dot(q[-1], h))
    return float(fid + smooth + end)


def _field(q: np.ndarray, a: np.ndarray, beta: float) -> np.ndarray:
    """``c_i = a_i + β (q_{i-1} + q_{i+1})`` -> ``(n, 4)``; ``a`` holds ``α b_i`` plus ``γ h`` on the last row."""
    c = a.copy()
    c[1:] += beta * q[:-1]
    c[:-1] += beta * q[1:]
    return c


def _newton_system(q: np.ndarray, c: np.ndarray, beta: float) -> tuple[np.ndarray, np.ndarray]:
    """Tangent-coordinate gradient of ``-f`` ``g (3n,)`` and the Hessian of ``f`` in upper banded form ``(6, 3n)``."""
    n = q.shape[0]
    qc = quat_conj(q)
    g = quat_mul(qc, c)[:, 1:]  # E_i^T c_i = vec(conj(q_i) ⊗ c_i)         (n, 3)
    lam = np.sum(q * c, axis=-1)  # λ_i = <q_i, c_i>                          (n,)
    ab = np.zeros((6, 3 * n))
    ab[5] = np.repeat(lam, 3)  # diagonal blocks λ_i I_3
    if n > 1:
        r = quat_mul(qc[:-1], q[1:])  # conj(q_i) ⊗ q_{i+1}                  (n-1, 4)
        w, vx, vy, vz = r[:, 0], r[:, 1], r[:, 2], r[:, 3]
        # E_i^T E_{i+1} = w I + [v]_x, row-major 3x3 entries
        m = np.stack([w, -vz, vy, vz, w, -vx, -vy, vx, w], axis=-1).reshape(-1, 3, 3)  # (n-1, 3, 3)
        block = -beta * m
        cols = 3 * np.arange(1, n)  # first column of block (i, i+1)
        for row in range(3):
            for col in range(3):
                # entry (3i+row, 3(i+1)+col) lives at ab[5 - (3 + col - row), 3(i+1)+col]
                ab[2 + row - col, cols + col] = block[:, row, col]
    return g.reshape(-1), ab


def _solve_spd(ab: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve the banded system, adding a Levenberg shift ``μ I`` until it is positive definite."""
    mu = 0.0
    scale = max(float(np.max(np.abs(ab))), 1e-12)
    for _ in range(60):
        shifted = ab.copy()
        shifted[-1] += mu
        try:
            return solveh_banded(shifted, rhs, lower=False, check_finite=False)
        except LinAlgError:
            mu = scale * 1e-6 if mu == 0.0 else 4.0 * mu
    raise RuntimeError("orientation Newton system could not be regularised")  # pragma: no cover


def newton_sphere_chain(
    q0: np.ndarray, b: np.ndarray, h: np.ndarray, alpha: float, beta: float, gamma: float
) -> np.ndarray:
    """Minimise the signed ``f`` over ``(S^3)^n`` from ``q0 (n, 4)`` by Riemannian Newton; returns ``(n, 4)``."""
    a = alpha * b  # (n, 4)
    a[-1] = a[-1] + gamma * h
    q = q0 / np.linalg.norm(q0, axis=-1, keepdims=True)
    scale = alpha + 2.0 * beta + gamma + 1e-300
    f = signed_objective(q, b, h, alpha, beta, gamma)
    f_tol = 1e-14 * scale * q.shape[0]  # round-off level of f: changes below it are noise
    for _ in range(_MAX_NEWTON):
        c = _field(q, a, beta)
        g, ab = _newton_system(q, c, beta)
        if np.max(np.abs(g)) <= _GRAD_TOL * scale:
            break
        xi = _solve_spd(ab, g)  # Newton step in tangent coordinates, descent: <g, ξ> > 0
        slope = float(np.dot(g, xi))
        if slope <= 0.0:  # not a descent direction (should not happen with an SPD system): use the gradient
            xi, slope = g.copy(), float(np.dot(g, g))
        xi = xi.reshape(-1, 3)
        t = 1.0
        while True:
            q_new = quat_mul(q, quat_exp(2.0 * t * xi))  # geodesic step q ⊗ exp(2 t ξ)
            q_new /= np.linalg.norm(q_new, axis=-1, keepdims=True)
            f_new = signed_objective(q_new, b, h, alpha, beta, gamma)
            if f_new <= f - 1e-4 * t * slope + f_tol or t < 1e-10:  # Armijo, up to round-off
                break
            t *= 0.5
        if f_new > f + f_tol:  # no progress possible at machine precision
            break
        q, f = q_new, f_new
    return q


def _solve_pattern(b_used: np.ndarray, h_used: np.ndarray, alpha: float, beta: float, gamma: float) -> np.ndarray:
    """Steps 1-3 of the module docstring for one initial sign pattern (``b_used``, ``h_used``)."""
    # 1. chordal relaxation: min α Σ||q_i-b_i||² + β Σ||q_i-q_{i-1}||² + γ||q_{n-1}-h||², then normalise
    eps = _INIT_EPS * (1.0 + alpha + beta + gamma)
    q = chain_least_squares(b_used, h_used, alpha + eps, beta, gamma)
    norms = np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(norms > 1e-9, q / np.where(norms > 1e-9, norms, 1.0), b_used)
    for _ in range(_MAX_SIGN_PASSES):
        # 2. Riemannian Newton on the signed problem
        q = newton_sphere_chain(q, b_used, h_used, alpha, beta, gamma)
        # 3. re-derive the sign of every |<., .>| term from the solution
        q = chain_align(q)
        b_new = quat_align(b_used, q)
        h_new = quat_align(h_used, q[-1])
        if np.array_equal(b_new, b_used) and np.array_equal(h_new, h_used):
            break
        b_used, h_used = b_new, h_new
    return q


def abs_objective(q: np.ndarray, b: np.ndarray, h: np.ndarray, alpha: float, beta: float, gamma: float) -> float:
    """The paper's orientation terms (absolute values) for free rows ``q, b (n, 4)`` and anchor ``h (4,)``."""
    fid = alpha * np.sum(1.0 - np.abs(np.sum(q * b, axis=-1)))
    smooth = beta * np.sum(1.0 - np.abs(np.sum(q[1:] * q[:-1], axis=-1)))
    return float(fid + smooth + gamma * (1.0 - abs(float(np.dot(q[-1], h)))))


def solve_orientation_chain(b: np.ndarray, h: np.ndarray, alpha: float, beta: float, gamma: float) -> np.ndarray:
    """Minimise the paper's (absolute-value) orientation terms over the free rows.

    The initial sign pattern chains ``b_0, ..., b_{n-1}, h`` (consecutive dots >= 0). Where two
    consecutive rows of that chain are more than 60° apart (``|<., .>| < cos(π/6)``) the relative sign
    is ambiguous — the optimum may route the transition either way round — so every combination of
    those signs (the ``_MAX_BRANCH_EDGES`` most ambiguous) is solved and the best result kept. Smooth
    robot trajectories have no such edge: one solve.

    Args:
        b: ``(n, 4)`` base quaternions of the free rows, n >= 1 (any signs).
        h: ``(4,)`` end anchor (the human quaternion), tied to the last free row with weight ``γ``.
        alpha, beta, gamma: the weights ``α, β, γ`` of the module docstring.

    Returns:
        ``(n, 4)`` unit quaternions on a consistent (chained) hemisphere; the caller re-signs them.

    Raises:
        EditingError: no sign pattern has a finite objective (the message says which inputs are not finite).
    """
    chain = chain_align(np.concatenate([b, h[None]], axis=0))  # (n+1, 4)
    dots = np.abs(np.sum(chain[1:] * chain[:-1], axis=-1))  # (n,)  edge j joins rows j-1 and j (j = 1..n)
    ambiguous = np.nonzero(dots < _AMBIGUOUS_DOT)[0] + 1
    if ambiguous.size > _MAX_BRANCH_EDGES:
        ambiguous = np.sort(ambiguous[np.argsort(dots[ambiguous - 1])[:_MAX_BRANCH_EDGES]])
    best_q, best_value = None, np.inf
    for bits in range(2**ambiguous.size):
        pattern = chain.copy()
        for bit, j in enumerate(ambiguous):
            if bits >> bit & 1:
                pattern[j:] = -pattern[j:]  # flip the relative sign across edge j
        q = _solve_pattern(pattern[:-1], pattern[-1], alpha, beta, gamma)
        value = abs_objective(q, b, h, alpha, beta, gamma)
        if value < best_value:
            best_q, best_value = q, value
    if best_q is None:  # (validated, finite inputs give a finite objective: the first pattern sets best_q)
        inputs = {"b": b, "h": h, "alpha": alpha, "beta": beta, "gamma": gamma}
        bad = [name for name, x in inputs.items() if not np.all(np.isfinite(np.asarray(x, dtype=np.float64)))]
        reason = f"{', '.join(bad)} not finite" if bad else "with finite inputs: a numerical failure"
        raise EditingError(
            f"solve_orientation_chain: no finite objective in any of its {2**ambiguous.size} sign pattern(s) ({reason})"
        )
    return best_q
