"""edit_segment / segment_objective: hand-worked cases, optimality against scipy, properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from terdagger.editing import EditingError, edit_segment, segment_objective
from terdagger.editing.orientation import _field, _newton_system, solve_orientation_chain
from terdagger.geometry import quat_exp, quat_mul

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
PAPER = dict(lambda_s=1.0, lambda_e=1000.0, lambda_q=(0.5, 0.5, 0.5))


def pose(p, q=IDENTITY) -> np.ndarray:
    return np.concatenate([np.asarray(p, float), np.asarray(q, float)])


def rz(angle_rad: float) -> np.ndarray:
    return quat_exp(np.array([0.0, 0.0, angle_rad]))


def random_trajectory(rng, n: int, step_m: float = 0.01, step_rad: float = 0.1) -> np.ndarray:
    """A random walk ``(n, 7)``: Gaussian position steps, small random rotations, random quaternion signs."""
    p = np.cumsum(step_m * rng.standard_normal((n, 3)), axis=0)
    q = quat_exp(rng.standard_normal(3))
    qs = []
    for _ in range(n):
        q = quat_mul(quat_exp(step_rad * rng.standard_normal(3)), q)
        qs.append(q)
    q = np.array(qs) * rng.choice([-1.0, 1.0], size=(n, 1))
    return np.concatenate([p, q], axis=-1)


def reference_objective(seg, base_seg, target, lambda_s, lambda_e, lambda_q) -> float:
    """The paper's three terms, written out row by row (independent of the package)."""
    lqf, lqs, lqe = lambda_q
    fid = sum(np.sum((seg[i, :3] - base_seg[i, :3]) ** 2) + lqf * (1 - abs(seg[i, 3:] @ base_seg[i, 3:]))
              for i in range(len(seg)))
    smooth = sum(np.sum((seg[i, :3] - seg[i - 1, :3]) ** 2) + lqs * (1 - abs(seg[i, 3:] @ seg[i - 1, 3:]))
                 for i in range(1, len(seg)))
    end = np.sum((seg[-1, :3] - target[:3]) ** 2) + lqe * (1 - abs(seg[-1, 3:] @ target[3:]))
    return fid + lambda_s * smooth + lambda_e * end


def same_rotations(a, b, atol=1e-9) -> bool:
    """Equal positions and equal rotations (quaternions up to sign)."""
    dots = np.abs(np.sum(a[..., 3:] * b[..., 3:], axis=-1))
    return np.allclose(a[..., :3], b[..., :3], atol=atol) and np.allclose(dots, 1.0, atol=atol)


# ---------------------------------------------------------------------------------------------- hand-worked


def test_k0_hard_returns_the_target():
    base = np.array([pose([0, 0, 0.3]), pose([0, 0, 0.2])])
    target = pose([0.1, 0, 0.3], rz(0.4))
    seg = edit_segment(base, 0, target)
    assert seg.shape == (1, 7)
    np.testing.assert_array_equal(seg[0], target)


def test_k0_soft_is_the_weighted_mean():
    # min ||p - p_b||^2 + λe||p - p_h||^2  ->  p = (p_b + λe p_h) / (1 + λe)
    # min λqf(1 - <q, q_b>) + λe λqe (1 - <q, q_h>)  ->  q = normalize(λqf q_b + λe λqe q_h)
    base = np.array([pose([0, 0, 0.3])])
    target = pose([0.1, 0, 0.3], rz(0.4))
    seg = edit_segment(base, 0, target, lambda_e=3.0, lambda_q=(0.5, 0.5, 1.0), hard_endpoint=False)
    np.testing.assert_allclose(seg[0, :3], [0.1 * 3 / 4, 0, 0.3], atol=1e-12)
    q = 0.5 * IDENTITY + 3.0 * rz(0.4)
    np.testing.assert_allclose(seg[0, 3:], q / np.linalg.norm(q), atol=1e-12)


def test_two_rows_hard_is_the_midpoint():
    # free row 0: min ||p0 - p_b0||^2 + λs||p_h - p0||^2 -> p0 = (p_b0 + λs p_h)/(1 + λs) = midpoint (λs = 1);
    # orientation: λqf(1 - <q0, q_b0>) + λs λqs (1 - <q0, q_h>) with equal weights -> slerp midpoint rz(0.3)
    base = np.array([pose([0, 0, 0.2]), pose([0, 0, 0.1])])
    target = pose([0.2, 0, 0.1], rz(0.6))
    seg = edit_segment(base, 1, target, n_points=5, **PAPER)
    np.testing.assert_allclose(seg[0], pose([0.1, 0, 0.15], rz(0.3)), atol=1e-12)
    np.testing.assert_array_equal(seg[1], target)


def test_three_rows_position_part_by_hand():
    # 1-D in x, base at 0, target at 1, λs = 1:  2 p0 - p1 = 0,  -p0 + 3 p1 = 1  ->  p = (0.2, 0.4), then 1
    base = np.array([pose([0, 0, 0.0]), pose([0, 0, 0.0]), pose([0, 0, 0.0])])
    target = pose([1.0, 0, 0])
    seg = edit_segment(base, 2, target)
    np.testing.assert_allclose(seg[:, 0], [0.2, 0.4, 1.0], atol=1e-12)
    np.testing.assert_allclose(seg[:, 1:3], 0.0, atol=1e-15)
    np.testing.assert_allclose(seg[:, 3:], np.tile(IDENTITY, (3, 1)), atol=1e-12)


def test_window_start_and_length():
    base = np.array([pose([0, 0, 0.01 * i]) for i in range(50)])
    target = base[30] + np.array([0.01, 0, 0, 0, 0, 0, 0])
    assert edit_segment(base, 30, target, n_points=20).shape == (21, 7)  # s = 10
    assert edit_segment(base, 5, target, n_points=20).shape == (6, 7)  # k* < N: s = 0
    assert edit_segment(base, 49, target, n_points=20).shape == (21, 7)  # k* at the end
    seg = edit_segment(base, 30, target, n_points=1)
    assert seg.shape == (2, 7)


def test_unchanged_when_base_already_ends_at_target_and_is_constant():
    base = np.tile(pose([0.1, 0.2, 0.3], rz(0.2)), (8, 1))
    for hard in (True, False):
        seg = edit_segment(base, 7, base[7], n_points=5, hard_endpoint=hard)
        np.testing.assert_allclose(seg, base[2:], atol=1e-12)


def test_limiting_weights():
    rng = np.random.default_rng(1)
    base = random_trajectory(rng, 8)
    target = random_trajectory(rng, 1)[0]
    # λ_s = 0: nothing couples the rows, the free rows stay on the base
    seg = edit_segment(base, 7, target, n_points=5, lambda_s=0.0)
    assert same_rotations(seg[:-1], base[2:-1], atol=1e-12)
    # λ_q^f = 0 with the hard endpoint: nothing holds the orientations, they all become the target's
    seg = edit_segment(base, 7, target, n_points=5, lambda_q=(0.0, 0.5, 0.5))
    np.testing.assert_allclose(np.abs(seg[:, 3:] @ target[3:]), 1.0, atol=1e-10)
    # λ_s -> inf: the segment collapses onto the target
    seg = edit_segment(base, 7, target, n_points=5, lambda_s=1e9)
    assert same_rotations(seg, np.tile(target, (6, 1)), atol=1e-6)
    # soft endpoint, all weights zero: positions keep the base (fidelity weight 1); the orientation
    # objective is constant and the solver keeps the base rows rather than wandering
    seg = edit_segment(base, 7, target, n_points=5, lambda_s=0.0, lambda_e=0.0, lambda_q=(0, 0, 0), hard_endpoint=False)
    assert same_rotations(seg, base[2:], atol=1e-9)


def test_segment_objective_by_hand():
    base = np.array([pose([0, 0, 0]), pose([0.1, 0, 0])])
    target = pose([0.1, 0, 0], rz(np.pi / 2))  # <q_1, q_h> = cos(pi/4)
    value = segment_objective(base, base, target, lambda_s=2.0, lambda_e=10.0, lambda_q=(0.5, 0.5, 0.5))
    assert value == pytest.approx(2.0 * 0.01 + 10.0 * 0.5 * (1 - np.sqrt(0.5)), rel=1e-12)
    # sign of any quaternion does not matter
    flipped = base.copy()
    flipped[1, 3:] *= -1
    flipped_target = np.concatenate([target[:3], -target[3:]])
    assert segment_objective(flipped, base, flipped_target, 2.0, 10.0, (0.5, 0.5, 0.5)) == pytest.approx(value, rel=1e-12)


def test_segment_objective_matches_reference():
    rng = np.random.default_rng(3)
    base = random_trajectory(rng, 6)
    seg = random_trajectory(rng, 6)
    target = random_trajectory(rng, 1)[0]
    args = (0.7, 12.0, (0.3, 0.9, 0.4))
    assert segment_objective(seg, base, target, *args) == pytest.approx(reference_objective(seg, base, target, *args))


def test_inputs_not_mutated():
    rng = np.random.default_rng(0)
    base = random_trajectory(rng, 12)
    target = random_trajectory(rng, 1)[0]
    base0, target0 = base.copy(), target.copy()
    edit_segment(base, 10, target, n_points=5)
    np.testing.assert_array_equal(base, base0)
    np.testing.assert_array_equal(target, target0)


# ------------------------------------------------------------------------------------------------ optimality


def _scipy_multistart_orientation(qb, h, alpha, beta, gamma, rng, n_starts):
    """Best value of the paper's orientation terms that L-BFGS finds from random starts on (S^3)^n.

    Free rows ``q_0..q_{n-1}`` (parametrised as ``u_i / ||u_i||``), fidelity to ``qb``, smoothness along the
    chain and an end term ``γ (1 - |<q_{n-1}, h>|)``; the absolute values are kept (analytic gradient).
    """
    n = len(qb)

    def fun(z):
        u = z.reshape(n, 4)
        norm = np.linalg.norm(u, axis=-1, keepdims=True)
        q = u / norm
        d_fid = np.sum(q * qb, -1)
        d_s = np.sum(q[1:] * q[:-1], -1)
        d_e = q[-1] @ h
        value = alpha * np.sum(1 - np.abs(d_fid)) + beta * np.sum(1 - np.abs(d_s)) + gamma * (1 - abs(d_e))
        gq = -alpha * np.sign(d_fid)[:, None] * qb  # ∂/∂q_i
        gq[1:] -= beta * np.sign(d_s)[:, None] * q[:-1]
        gq[:-1] -= beta * np.sign(d_s)[:, None] * q[1:]
        gq[-1] -= gamma * np.sign(d_e) * h
        gu = (gq - np.sum(gq * q, -1, keepdims=True) * q) / norm  # through q = u / ||u||
        return value, gu.ravel()

    best = np.inf
    for _ in range(n_starts):
        res = minimize(fun, rng.standard_normal(4 * n), jac=True, method="BFGS", options=dict(gtol=1e-10))
        best = min(best, res.fun)
    return best


@pytest.mark.parametrize(
    "seed, m, step_rad, weights, hard",
    [
        (0, 3, 0.3, (1.0, 1000.0, (0.5, 0.5, 0.5)), True),
        (1, 4, 0.6, (1.0, 1000.0, (0.5, 0.5, 0.5)), True),
        (2, 6, 0.8, (3.0, 1000.0, (0.2, 1.5, 0.5)), True),
        (3, 4, 0.6, (1.0, 2.0, (0.5, 0.5, 0.5)), False),
        (4, 3, 1.0, (0.5, 5.0, (1.0, 2.0, 3.0)), False),
        (5, 5, 1.2, (1.0, 0.3, (0.5, 0.5, 0.5)), False),
        # rotation steps of ~2.5 rad: several local minima, found only by branching over ambiguous signs
        (16, 5, 1.5, (1.0, 1000.0, (0.5, 0.5, 0.5)), True),
        (19, 5, 1.5, (1.0, 1000.0, (0.5, 0.5, 0.5)), False),
    ],
)
def test_reaches_the_global_optimum_found_by_scipy(seed, m, step_rad, weights, hard):
    """Positions: equal to a dense least-squares solve. Orientations: no scipy start does better."""
    rng = np.random.default_rng(seed)
    base_seg = random_trajectory(rng, m, step_m=0.03, step_rad=step_rad)
    # target: rotated ~1 rad and 5 cm away from the last base row
    target = base_seg[-1] + np.concatenate([0.05 * rng.standard_normal(3), np.zeros(4)])
    target[3:] = quat_mul(quat_exp(rng.normal(0.0, 0.6, 3)), base_seg[-1, 3:])
    lambda_s, lambda_e, (lqf, lqs, lqe) = weights
    seg = edit_segment(base_seg, m - 1, target, n_points=m, lambda_s=lambda_s, lambda_e=lambda_e,
                       lambda_q=(lqf, lqs, lqe), hard_endpoint=hard)
    n = m - 1 if hard else m

    # positions: stack the residuals  [p_i - p^b_i ; √λs (p_i - p_{i-1}) ; √λe (p_k - p^h)]  and lstsq
    rows, rhs = [], []
    for i in range(m):
        rows.append(np.eye(m)[i]), rhs.append(base_seg[i, :3])
    for i in range(1, m):
        rows.append(np.sqrt(lambda_s) * (np.eye(m)[i] - np.eye(m)[i - 1])), rhs.append(np.zeros(3))
    rows.append(np.sqrt(lambda_e) * np.eye(m)[m - 1]), rhs.append(np.sqrt(lambda_e) * target[:3])
    A, B = np.array(rows), np.array(rhs)
    if hard:  # eliminate the fixed last row
        B = B - A[:, -1:] * target[:3]
        A = A[:, :-1]
    p_ref = np.linalg.lstsq(A, B, rcond=None)[0]
    np.testing.assert_allclose(seg[:n, :3], p_ref, atol=1e-12)

    # orientations
    alpha, beta = lqf, lambda_s * lqs
    gamma = beta if hard else lambda_e * lqe
    qb = base_seg[:n, 3:]
    q = seg[:n, 3:]
    ours = alpha * np.sum(1 - np.abs(np.sum(q * qb, -1))) + beta * np.sum(1 - np.abs(np.sum(q[1:] * q[:-1], -1))) \
        + gamma * (1 - abs(q[-1] @ target[3:]))
    best = _scipy_multistart_orientation(qb, target[3:], alpha, beta, gamma, rng, n_starts=25)
    assert ours <= best + 1e-10  # nothing scipy finds is better...
    assert ours == pytest.approx(best, abs=1e-9)  # ...and scipy does reach our value
    # and the whole objective agrees with the paper's terms written out
    assert segment_objective(seg, base_seg, target, *weights) == pytest.approx(
        reference_objective(seg, base_seg, target, *weights), rel=1e-12)


def test_riemannian_gradient_matches_finite_differences():
    """The tangent-space gradient used by Newton is the derivative of f along q_i ⊗ exp(2 t e_j)."""
    rng = np.random.default_rng(5)
    n, alpha, beta, gamma = 4, 0.7, 1.3, 2.0
    q = random_trajectory(rng, n, step_rad=0.4)[:, 3:]
    b = random_trajectory(rng, n, step_rad=0.4)[:, 3:]
    h = b[-1]

    def f(qq):
        return alpha * np.sum(1 - np.sum(qq * b, -1)) + beta * np.sum(1 - np.sum(qq[1:] * qq[:-1], -1)) \
            + gamma * (1 - qq[-1] @ h)

    a = alpha * b
    a[-1] = a[-1] + gamma * h
    g, ab = _newton_system(q, _field(q, a, beta), beta)  # g = -grad f in tangent coordinates
    eps = 1e-6
    for i in range(n):
        for j in range(3):
            e = np.zeros(3)
            e[j] = eps
            qp, qm = q.copy(), q.copy()
            qp[i] = quat_mul(q[i], quat_exp(2 * e))
            qm[i] = quat_mul(q[i], quat_exp(-2 * e))
            assert (f(qp) - f(qm)) / (2 * eps) == pytest.approx(-g[3 * i + j], abs=1e-7)


def test_newton_hessian_matches_finite_differences_at_a_critical_point():
    """At the optimum, the second derivative of f along any geodesic equals ξ^T H ξ."""
    rng = np.random.default_rng(6)
    base = random_trajectory(rng, 5, step_rad=0.3)
    target = base[-1].copy()
    target[3:] = quat_mul(quat_exp([0.3, -0.2, 0.5]), base[-1, 3:])
    seg = edit_segment(base, 4, target, n_points=4, lambda_q=(0.5, 0.5, 0.5), lambda_s=1.0)
    q = seg[:-1, 3:]
    b = np.where(np.sum(base[:-1, 3:] * q, -1, keepdims=True) < 0, -base[:-1, 3:], base[:-1, 3:])
    h = target[3:] * np.sign(q[-1] @ target[3:])
    alpha, beta = 0.5, 0.5
    a = alpha * b
    a[-1] = a[-1] + beta * h

    def f(qq):
        return alpha * np.sum(1 - np.sum(qq * b, -1)) + beta * np.sum(1 - np.sum(qq[1:] * qq[:-1], -1)) \
            + beta * (1 - qq[-1] @ h)

    g, ab = _newton_system(q, _field(q, a, beta), beta)
    np.testing.assert_allclose(g, 0.0, atol=1e-10)  # critical point
    H = np.zeros((12, 12))
    for d in range(6):  # unpack the upper banded form
        off = 5 - d
        idx = np.arange(12 - off)
        H[idx, idx + off] = ab[d, off:]
        H[idx + off, idx] = ab[d, off:]
    assert np.all(np.linalg.eigvalsh(H) > 0)  # strict local minimum
    xi = rng.standard_normal((4, 3))
    t = 1e-4

    def along(s):
        return f(quat_mul(q, quat_exp(2 * s * xi)))

    second = (along(t) - 2 * along(0) + along(-t)) / t**2
    assert second == pytest.approx(xi.ravel() @ H @ xi.ravel(), rel=1e-4)


# ------------------------------------------------------------------------------------------------ properties


@st.composite
def cases(draw):
    seed = draw(st.integers(0, 2**32 - 1))
    n_b = draw(st.integers(1, 30))
    k = draw(st.integers(0, n_b - 1))
    n_points = draw(st.integers(1, 12))
    step_rad = draw(st.sampled_from([0.02, 0.1, 0.3]))
    rng = np.random.default_rng(seed)
    base = random_trajectory(rng, n_b, step_rad=step_rad)
    target = base[k].copy()
    target[:3] += 0.03 * rng.standard_normal(3)
    target[3:] = quat_mul(quat_exp(rng.normal(0.0, draw(st.sampled_from([0.05, 0.3, 0.8])), 3)), base[k, 3:])
    return base, k, target, n_points, rng


@settings(max_examples=50, deadline=None)
@given(cases(), st.booleans())
def test_property_endpoint_optimality_hemisphere(case, hard):
    base, k, target, n_points, rng = case
    seg = edit_segment(base, k, target, n_points=n_points, hard_endpoint=hard, **PAPER)
    s = max(0, k - n_points)
    base_seg = base[s : k + 1]
    assert seg.shape == base_seg.shape
    np.testing.assert_allclose(np.linalg.norm(seg[:, 3:], axis=-1), 1.0, atol=1e-12)
    free = slice(0, len(seg) - 1) if hard else slice(0, len(seg))
    assert np.all(np.sum(seg[free, 3:] * base_seg[free, 3:], -1) >= 0.0)  # hemisphere of the base rows
    value = segment_objective(seg, base_seg, target, **PAPER)
    if hard:
        np.testing.assert_array_equal(seg[-1], target)
        unedited = base_seg.copy()
        unedited[-1] = target  # the unedited segment, made feasible
    else:
        unedited = base_seg
    assert value <= segment_objective(unedited, base_seg, target, **PAPER) + 1e-12
    for scale in (1e-4, 1e-3, 1e-2, 1e-1):  # random perturbations of the free rows
        pert = seg.copy()
        n = len(seg[free])
        pert[free, :3] += scale * rng.standard_normal((n, 3))
        pert[free, 3:] = quat_mul(quat_exp(scale * rng.standard_normal((n, 3))), seg[free, 3:])
        assert value <= segment_objective(pert, base_seg, target, **PAPER) + 1e-12


@settings(max_examples=50, deadline=None)
@given(cases(), st.booleans())
def test_property_quaternion_sign_flips_change_nothing(case, hard):
    base, k, target, n_points, rng = case
    seg = edit_segment(base, k, target, n_points=n_points, hard_endpoint=hard)
    flipped = base.copy()
    flipped[:, 3:] *= rng.choice([-1.0, 1.0], size=(len(base), 1))
    flipped_target = np.concatenate([target[:3], -target[3:]])
    seg_f = edit_segment(flipped, k, flipped_target, n_points=n_points, hard_endpoint=hard)
    assert same_rotations(seg, seg_f, atol=1e-9)


# ---------------------------------------------------------------------------------------------- bad input


BASE = np.array([pose([0, 0, 0.3]), pose([0, 0, 0.2]), pose([0, 0, 0.1])])
TARGET = pose([0.01, 0, 0.2])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(base=np.zeros((0, 7))), "empty"),
        (dict(base=BASE[:, :6]), r"\(N, 7\)"),
        (dict(base=BASE[0]), r"\(N, 7\)"),
        (dict(base=BASE * np.array([1, 1, 1, 2, 1, 1, 1])), "unit"),
        (dict(base=np.where(np.arange(7) == 4, np.nan, BASE)), "NaN"),
        (dict(target=TARGET[:6]), r"shape \(\.\.\., 7\)"),
        (dict(target=np.tile(TARGET, (2, 1))), r"\(7,\)"),
        (dict(target=pose([0, 0, 0], [0.9, 0, 0, 0])), "unit"),
        (dict(k=3), r"\[0, 2\]"),
        (dict(k=-1), r"\[0, 2\]"),
        (dict(k=1.0), "integer"),
        (dict(n_points=0), ">= 1"),
        (dict(lambda_s=-1.0), "lambda_s"),
        (dict(lambda_e=np.inf), "lambda_e"),
        (dict(lambda_q=(0.5, 0.5)), "3-tuple"),
        (dict(lambda_q=(0.5, -0.5, 0.5)), r"lambda_q\[1\]"),
    ],
)
def test_bad_input_raises(kwargs, match):
    args = dict(base=BASE, k=1, target=TARGET) | kwargs
    with pytest.raises(ValueError, match=match):
        edit_segment(**args)


def test_segment_objective_shape_mismatch():
    with pytest.raises(ValueError, match="same shape"):
        segment_objective(BASE[:2], BASE, TARGET)


CHAIN_B = quat_exp(np.array([[0.0, 0.0, 0.1], [0.0, 0.1, 0.2], [0.1, 0.2, 0.3]]))  # (3, 4) free rows


@pytest.mark.parametrize(
    "bad,value",
    [
        ("b", np.where(np.arange(12).reshape(3, 4) == 5, np.nan, CHAIN_B)),
        ("h", np.array([np.nan, 0.0, 0.0, 1.0])),
        ("alpha", np.nan),
        ("gamma", np.inf),
    ],
)
@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")
def test_orientation_chain_without_a_finite_objective_names_the_input(bad, value):
    """``solve_orientation_chain`` does not validate (``edit_segment`` does): a NaN / inf input, which makes every
    sign pattern's objective NaN, is an EditingError (a ValueError) that names it, not an assert or a None."""
    args = {"b": CHAIN_B, "h": CHAIN_B[-1], "alpha": 1.0, "beta": 10.0, "gamma": 1.0} | {bad: value}
    with pytest.raises(EditingError, match=rf"no finite objective .*\({bad} not finite\)") as raised:
        solve_orientation_chain(**args)
    assert isinstance(raised.value, ValueError)
