"""Residual blocks of eq. J: Jacobians against finite differences, and the batched robust solver."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmd.estimation.residuals import (
    BlockStack,
    _evaluate_row,
    _Evaluator,
    huber_rho,
    huber_weight,
    linear_jacobians,
    linear_residuals,
    range_jacobians,
    range_residuals,
    robust_cost,
    solve,
)

H = 1e-6


def numeric_jacobian(f, x: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Central differences of ``f(x)`` with respect to one 3-vector row: (..., 3)."""
    cols = []
    for a in range(3):
        dx = np.zeros_like(x)
        dx[..., a] = H
        cols.append((f(x + dx) - f(x - dx)) / (2 * H))
    return np.stack(cols, axis=-1)


def test_linear_block_signs_follow_the_paper() -> None:
    x = np.array([[1.0, 2.0, -0.5]])
    p_ij = np.array([1.1, 2.0, -0.5])
    p_ji = np.array([-1.0, -2.1, 0.5])
    sign = np.array([-1.0, 1.0])
    r = linear_residuals(x, sign, np.array([[p_ij, p_ji]]))
    np.testing.assert_allclose(r[0, 0], p_ij - x[0])  # own detection  p_ij - x
    np.testing.assert_allclose(r[0, 1], p_ji + x[0])  # peer detection p_ji + x


def test_linear_jacobians_match_finite_differences() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, 3))
    sign = np.array([-1.0, 1.0, -1.0, -1.0])
    offset = rng.normal(size=(5, 4, 3))
    jac = linear_jacobians(sign)
    for m in range(5):
        num = numeric_jacobian(
            lambda v, m=m: linear_residuals(v[None], sign, offset[m : m + 1])[0], x[m]
        )
        for lb in range(4):
            np.testing.assert_allclose(num[lb], jac[lb], atol=1e-8)


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.floats(-6.0, 6.0), min_size=3, max_size=3).filter(
        lambda v: np.linalg.norm(v) > 0.05
    ),
    st.floats(0.0, 8.0),
)
def test_range_jacobian_matches_finite_differences(xyz: list[float], d: float) -> None:
    x = np.array([xyz])
    num = numeric_jacobian(lambda v: range_residuals(v, np.array([[d]]))[:, 0], x)
    np.testing.assert_allclose(range_jacobians(x), num, atol=1e-6)
    assert range_residuals(x, np.array([[d]]))[0, 0] == pytest.approx(np.linalg.norm(xyz) - d)


def test_range_jacobian_at_the_origin_is_zero_not_nan() -> None:
    assert np.array_equal(range_jacobians(np.zeros((1, 3))), np.zeros((1, 3)))


def test_huber_weight_is_the_derivative_of_rho() -> None:
    e2 = np.linspace(0.01, 25.0, 200)
    robust = np.ones_like(e2, dtype=bool)
    k = 1.5
    num = (huber_rho(e2 + 1e-7, robust, k) - huber_rho(e2 - 1e-7, robust, k)) / 2e-7
    np.testing.assert_allclose(huber_weight(e2, robust, k), num, rtol=1e-5)
    plain = np.zeros_like(robust)
    assert np.array_equal(huber_rho(e2, plain, k), e2)
    assert np.array_equal(huber_weight(e2, plain, k), np.ones_like(e2))


def random_stack(rng: np.random.Generator, m: int) -> BlockStack:
    truth = rng.uniform(-3.0, 3.0, (m, 3))
    sign = np.array([-1.0, 1.0, -1.0, -1.0])
    targets = truth[:, None, :] + rng.normal(0.0, 0.05, (m, 4, 3))
    offset = np.where(sign[None, :, None] < 0, targets, -targets)
    offset[:, 0] += np.where(rng.random((m, 1)) < 0.3, 2.0, 0.0)  # gross detection outliers
    inv_var = 1.0 / rng.uniform(0.02, 0.2, (m, 4)) ** 2
    inv_var[:, :2] *= rng.random((m, 2)) < 0.7  # some blocks absent
    ranges = np.linalg.norm(truth, axis=1)[:, None] + rng.normal(0.0, 0.1, (m, 2))
    range_iv = np.full((m, 2), 100.0) * (rng.random((m, 2)) < 0.8)
    return BlockStack(
        lin_sign=sign,
        lin_offset=offset,
        lin_inv_var=inv_var,
        lin_robust=np.array([True, True, False, False]),
        range_m=ranges,
        range_inv_var=range_iv,
    )


def test_gradient_of_the_robust_cost_matches_finite_differences() -> None:
    rng = np.random.default_rng(1)
    blocks = random_stack(rng, 6)
    x = rng.uniform(-3.0, 3.0, (6, 3))
    _, _, grad = _Evaluator(blocks, 1.5).evaluate(x)
    num = numeric_jacobian(lambda v: robust_cost(v, blocks, 1.5), x)
    np.testing.assert_allclose(grad, num, rtol=1e-5, atol=1e-4)


def test_compiled_row_evaluation_matches_the_numpy_evaluator() -> None:
    """The solver's kernel computes J, H and g term for term like :class:`_Evaluator`, also for
    non-unit signs, absent blocks and points inside and beyond the Huber knee."""
    rng = np.random.default_rng(4)
    for m_rows, sign in (
        (7, np.array([-1.0, 1.0, -1.0, -1.0])),
        (5, np.array([-2.0, 0.5, 1.0, -1.0])),
    ):
        blocks = random_stack(rng, m_rows)
        blocks = BlockStack(sign, *(getattr(blocks, f) for f in BlockStack.__slots__[1:]))
        x = rng.uniform(-3.0, 3.0, (m_rows, 3))
        x[0] = 0.0  # the range Jacobian's zero-norm branch
        want = _Evaluator(blocks, 1.5).evaluate(x)
        cost, hess, grad = np.empty(m_rows), np.empty((m_rows, 3, 3)), np.empty((m_rows, 3))
        for m in range(m_rows):
            _evaluate_row(
                m,
                x[m],
                blocks.lin_sign,
                blocks.lin_offset,
                blocks.lin_inv_var,
                blocks.lin_robust,
                blocks.range_m,
                blocks.range_inv_var,
                1.5,
                cost,
                hess,
                grad,
            )
        for got, ref in zip((cost, hess, grad), want, strict=True):
            np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-9)


def test_the_cost_never_rises_from_the_warm_start() -> None:
    """Step halving: from any warm start every row ends at or below its starting cost, even with
    gross outliers and a single iteration."""
    rng = np.random.default_rng(5)
    for _ in range(50):
        blocks = random_stack(rng, 6)
        x0 = rng.uniform(-10.0, 10.0, (6, 3))
        for iterations in (1, 3, 20):
            sol = solve(x0, blocks, huber_k=1.5, max_iterations=iterations, tolerance_m=1e-9)
            assert np.all(sol.cost <= robust_cost(x0, blocks, 1.5) * (1 + 1e-12) + 1e-15)
            np.testing.assert_allclose(sol.cost, robust_cost(sol.x, blocks, 1.5), rtol=1e-12)


def test_converges_from_a_bad_warm_start_to_the_minimiser() -> None:
    rng = np.random.default_rng(2)
    blocks = random_stack(rng, 8)
    reference = []
    for m in range(8):
        row = BlockStack(
            blocks.lin_sign,
            blocks.lin_offset[m : m + 1],
            blocks.lin_inv_var[m : m + 1],
            blocks.lin_robust,
            blocks.range_m[m : m + 1],
            blocks.range_inv_var[m : m + 1],
        )
        res = scipy.optimize.minimize(
            lambda v, row=row: float(robust_cost(v[None], row, 1.5)[0]),
            np.zeros(3),
            method="BFGS",
            options={"gtol": 1e-10},
        )
        reference.append(res.x)
    truth_like = np.array(reference)
    bad_start = -truth_like + rng.normal(0.0, 1.0, (8, 3))  # wrong side, far away
    sol = solve(bad_start, blocks, huber_k=1.5, max_iterations=60, tolerance_m=1e-9)
    np.testing.assert_allclose(sol.x, truth_like, atol=1e-5)
    assert np.all(sol.cost <= robust_cost(truth_like, blocks, 1.5) + 1e-9)


def test_covariance_is_the_inverse_gauss_newton_hessian() -> None:
    sign = np.array([-1.0])
    blocks = BlockStack(
        lin_sign=sign,
        lin_offset=np.array([[[1.0, 0.0, 0.0]]]),
        lin_inv_var=np.array([[1.0 / 0.04**2]]),
        lin_robust=np.array([False]),
        range_m=np.array([[1.0]]),
        range_inv_var=np.array([[1.0 / 0.1**2]]),
    )
    sol = solve(
        np.array([[0.9, 0.1, 0.0]]), blocks, huber_k=1.5, max_iterations=20, tolerance_m=1e-10
    )
    np.testing.assert_allclose(sol.x, [[1.0, 0.0, 0.0]], atol=1e-9)
    # along x both blocks inform (1/0.04^2 + 1/0.1^2), across only the detection
    expected = np.diag([1.0 / (1 / 0.04**2 + 1 / 0.1**2), 0.04**2, 0.04**2])
    np.testing.assert_allclose(sol.cov[0], expected, rtol=1e-9)


def test_rows_without_a_linear_block_are_refused() -> None:
    blocks = BlockStack(
        lin_sign=np.array([-1.0]),
        lin_offset=np.zeros((1, 1, 3)),
        lin_inv_var=np.zeros((1, 1)),
        lin_robust=np.array([True]),
        range_m=np.array([[1.0]]),
        range_inv_var=np.array([[100.0]]),
    )
    with pytest.raises(ValueError, match="linear block"):
        solve(np.ones((1, 3)), blocks, huber_k=1.5, max_iterations=5, tolerance_m=1e-6)
