"""Residual blocks of the fusion cost J and a batched robust Gauss-Newton solver over them.

All vectors are in drone i's local NED frame (metres). The unknown of one row is ``x = x_ij``, the
position of neighbour j relative to drone i. Given the frame's measurements the rows are
independent, so the solver works on a stack of ``M`` rows at once. The blocks and their cost are
written in numpy (:class:`_Evaluator`, the reference the tests check everything against); the
iteration itself is a compiled kernel doing the same sums row by row (a numpy solve spent ~0.5 ms
per frame on array overhead for 3x3 systems, the kernel ~10 us).

Block kinds (the paper's eq. J; ``s`` is the block's sign):

* linear blocks ``r = s x + c`` with Jacobian ``dr/dx = s I``:

  - own detection     ``r = p_ij - x``                  (``s = -1``, ``c = p_ij``)
  - peer detection    ``r = p_ji + x``                  (``s = +1``, ``c = p_ji``)
  - VIO               ``r = (X_j - X_i) - x``           (``s = -1``)
  - motion prior      ``r = x(k-1) + dv dt - x``        (``s = -1``)

* range blocks ``r = |x| - d`` with Jacobian ``dr/dx = x^T / |x|``.

Each block ``b`` has a 1-sigma ``sigma_b``; its whitened squared norm is ``e_b^2 = |r_b|^2 /
sigma_b^2`` and the cost is ``J = 1/2 sum_b rho_b(e_b^2)``, with ``rho(s) = s`` for plain blocks
and the Huber loss ``rho(s) = s`` (``s <= k^2``), ``2 k sqrt(s) - k^2`` (beyond) for robust ones.
The solver is iteratively reweighted Gauss-Newton: weights ``w_b = rho'(e_b^2) / sigma_b^2``,
normal equations ``H dx = -g`` with ``H = sum w_b J_b^T J_b`` and ``g = sum w_b J_b^T r_b``, a
3x3 Cholesky solve per row and iteration, step halving where the cost would rise, and ``H^-1`` (the
Gauss-Newton covariance, m^2) at the solution.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from swarmd.jit import jit

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_EYE3 = np.eye(3)
_MIN_NORM_M = 1e-9
_MAX_HALVINGS = 6
_add = np.add.reduce  # ndarray.sum / .all / .any without their Python wrappers (same reduction)
_all = np.logical_and.reduce
_any = np.logical_or.reduce


def linear_residuals(x: FloatArray, sign: FloatArray, offset: FloatArray) -> FloatArray:
    """Residuals ``r[m, l] = sign[l] * x[m] + offset[m, l]`` of the linear blocks.

    ``x`` is ``(M, 3)``, ``sign`` ``(L,)`` (each +1 or -1) and ``offset`` ``(M, L, 3)``; returns
    ``(M, L, 3)``.
    """
    return sign[None, :, None] * x[:, None, :] + offset


def linear_jacobians(sign: FloatArray) -> FloatArray:
    """Jacobians ``dr_l/dx = sign[l] * I`` of the linear blocks, ``(L, 3, 3)``."""
    return sign[:, None, None] * _EYE3[None, :, :]


def range_residuals(x: FloatArray, ranges_m: FloatArray) -> FloatArray:
    """Residuals ``r[m, q] = |x[m]| - d[m, q]`` of the range blocks; ``ranges_m`` is ``(M, Q)``."""
    r: FloatArray = np.sqrt(np.einsum("mi,mi->m", x, x))[:, None] - ranges_m
    return r


def range_jacobians(x: FloatArray) -> FloatArray:
    """Jacobian ``d|x|/dx = x^T / |x|`` per row, ``(M, 3)`` (zero where ``|x| = 0``)."""
    norm = np.sqrt(np.einsum("mi,mi->m", x, x))
    safe = np.where(norm > _MIN_NORM_M, norm, 1.0)
    return np.where((norm > _MIN_NORM_M)[:, None], x / safe[:, None], 0.0)


def huber(e2: FloatArray, robust: BoolArray, k: float) -> tuple[FloatArray, FloatArray]:
    """``(rho(e^2), rho'(e^2))`` of the Huber loss with knee ``k`` (identity where not robust).

    ``rho(s) = s`` for ``sqrt(s) <= k``, else ``2 k sqrt(s) - k^2``; the IRLS weight ``rho'`` is 1
    inside the knee and ``k / e`` beyond it.
    """
    e = np.sqrt(e2)
    outside = robust & (e > k)
    rho = np.where(outside, 2.0 * k * e - k * k, e2)
    weight = np.where(outside, k / np.where(outside, e, 1.0), 1.0)
    return rho, weight


def huber_rho(e2: FloatArray, robust: BoolArray, k: float) -> FloatArray:
    """``rho(e^2)`` of :func:`huber`."""
    return huber(e2, robust, k)[0]


def huber_weight(e2: FloatArray, robust: BoolArray, k: float) -> FloatArray:
    """IRLS weight ``rho'(e^2)`` of :func:`huber`."""
    return huber(e2, robust, k)[1]


@dataclass(frozen=True, slots=True)
class BlockStack:
    """The blocks of ``M`` independent rows, padded to ``L`` linear and ``Q`` range slots.

    A slot whose ``*_inv_var`` is 0 is absent. ``lin_robust`` marks the Huber blocks.
    """

    lin_sign: FloatArray  # (L,)
    lin_offset: FloatArray  # (M, L, 3) metres
    lin_inv_var: FloatArray  # (M, L) 1 / sigma^2, 1/m^2
    lin_robust: BoolArray  # (L,)
    range_m: FloatArray  # (M, Q) metres
    range_inv_var: FloatArray  # (M, Q) 1/m^2


@dataclass(frozen=True, slots=True)
class Solution:
    """Per-row result: estimate, covariance ``H^-1`` (m^2), final cost, iterations used."""

    x: FloatArray  # (M, 3)
    cov: FloatArray  # (M, 3, 3)
    cost: FloatArray  # (M,)
    iterations: int


def robust_cost(x: FloatArray, blocks: BlockStack, huber_k: float) -> FloatArray:
    """``J = 1/2 sum_b rho(e_b^2)`` per row, ``(M,)``."""
    return _Evaluator(blocks, huber_k).evaluate(x)[0]


class _Evaluator:
    """Cost, IRLS-weighted ``H = sum w J^T J`` and ``g = sum w J^T r`` of a block stack at x."""

    def __init__(self, blocks: BlockStack, huber_k: float) -> None:
        self.b = blocks
        self.k = huber_k
        n_lin = blocks.lin_sign.size
        self.n_lin = n_lin
        self.sign_col = blocks.lin_sign[None, :, None]
        self.unit_jacobians = bool((np.abs(blocks.lin_sign) == 1.0).all())
        if not self.unit_jacobians:  # general signs: J_l = s_l I, constant
            self.jac_lin = linear_jacobians(blocks.lin_sign)  # (L, 3, 3)
            self.jtj_lin = np.einsum("lji,ljk->lik", self.jac_lin, self.jac_lin).reshape(n_lin, 9)
        rows, n_rng = blocks.range_m.shape
        self.robust = np.ones((rows, n_lin + n_rng), dtype=bool)  # range blocks are all robust
        self.robust[:, :n_lin] = blocks.lin_robust
        self.inv_var = np.concatenate([blocks.lin_inv_var, blocks.range_inv_var], axis=1)

    def evaluate(self, x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(J, H, g)`` at ``x``: ``(M,)``, ``(M, 3, 3)``, ``(M, 3)``."""
        b, n_lin = self.b, self.n_lin
        r_lin = self.sign_col * x[:, None, :] + b.lin_offset
        norm = np.sqrt(np.einsum("mi,mi->m", x, x))
        r_rng = norm[:, None] - b.range_m
        far = norm > _MIN_NORM_M
        jac_rng = np.where(far[:, None], x / np.where(far, norm, 1.0)[:, None], 0.0)
        e2 = np.empty(self.inv_var.shape)
        np.einsum("mli,mli->ml", r_lin, r_lin, out=e2[:, :n_lin])
        np.multiply(r_rng, r_rng, out=e2[:, n_lin:])
        s = e2 * self.inv_var
        e = np.sqrt(s)  # Huber (see huber()): rho = s inside the knee, 2 k e - k^2 beyond
        k = self.k
        outside = self.robust & (e > k)
        rho = np.where(outside, 2.0 * k * e - k * k, s)
        w = np.where(outside, k / np.where(outside, e, 1.0), 1.0) * self.inv_var
        w_lin, w_rng = w[:, :n_lin], w[:, n_lin:]
        cost: FloatArray = 0.5 * _add(rho, axis=1)
        outer = _add(w_rng, axis=1)[:, None, None] * (jac_rng[:, :, None] * jac_rng[:, None, :])
        g_rng = _add(w_rng * r_rng, axis=1)[:, None] * jac_rng
        if self.unit_jacobians:  # J_l = +-I: H_lin = (sum_l w_l) I, g_lin = sum_l w_l s_l r_l
            hess = _add(w_lin, axis=1)[:, None, None] * _EYE3 + outer
            grad = _add((w_lin * self.b.lin_sign)[:, :, None] * r_lin, axis=1) + g_rng
            return cost, hess, grad
        hess = (w_lin @ self.jtj_lin).reshape(-1, 3, 3) + outer
        grad = np.einsum("mlj,lji->mi", w_lin[:, :, None] * r_lin, self.jac_lin) + g_rng
        return cost, hess, grad


def solve(
    x0: FloatArray,
    blocks: BlockStack,
    *,
    huber_k: float,
    max_iterations: int,
    tolerance_m: float,
) -> Solution:
    """Minimise ``J`` for every row from the warm start ``x0`` ``(M, 3)``.

    Every row needs at least one linear block (range blocks alone leave ``H`` singular); callers
    guarantee it with the motion prior, or by requiring a vision block. Rows whose step would raise
    the cost take halved steps (at most a few times; a row that still cannot improve stays put).
    Stops after taking a Gauss-Newton step below ``tolerance_m`` in every row (without another
    evaluation: the covariance ``H^-1`` is the one from just before that last step). The loop is
    a compiled kernel (:func:`_gauss_newton`); :class:`_Evaluator` is the same cost in numpy.

    Raises:
        ValueError: a row has no linear block.
    """
    # == (lin_inv_var.sum(axis=1) > 0.0).all() (a NaN sum fails too), with one numpy call
    if not all(s > 0.0 for s in _add(blocks.lin_inv_var, axis=1).tolist()):
        raise ValueError("every row needs at least one linear block (H would be singular)")
    f64 = np.float64
    x = np.array(x0, dtype=f64, order="C", copy=True)
    rows = x.shape[0]
    cost, cov = np.empty(rows), np.empty((rows, 3, 3))
    iterations = _gauss_newton(
        x,
        np.ascontiguousarray(blocks.lin_sign, f64),
        np.ascontiguousarray(blocks.lin_offset, f64),
        np.ascontiguousarray(blocks.lin_inv_var, f64),
        np.ascontiguousarray(blocks.lin_robust, np.bool_),
        np.ascontiguousarray(blocks.range_m, f64),
        np.ascontiguousarray(blocks.range_inv_var, f64),
        float(huber_k),
        int(max_iterations),
        float(tolerance_m),
        cost,
        cov,
    )
    return Solution(x=x, cov=cov, cost=cost, iterations=int(iterations))


def prepare() -> None:
    """Compile the solver kernel now (or load it from the disk cache): seconds when cold."""
    blocks = BlockStack(
        lin_sign=np.array([-1.0, 1.0]),
        lin_offset=np.array([[[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]]),
        lin_inv_var=np.ones((1, 2)),
        lin_robust=np.array([True, False]),
        range_m=np.ones((1, 1)),
        range_inv_var=np.ones((1, 1)),
    )
    solve(np.zeros((1, 3)), blocks, huber_k=1.0, max_iterations=3, tolerance_m=1e-6)


# -- compiled kernel -------------------------------------------------------------------------
# Scalar loops over the rows of the stack; the math is _Evaluator's, term for term.


@jit
def _evaluate_row(
    m: int,
    x: FloatArray,
    sign: FloatArray,
    offset: FloatArray,
    iv_lin: FloatArray,
    robust_lin: BoolArray,
    range_m: FloatArray,
    iv_rng: FloatArray,
    k: float,
    cost: FloatArray,
    hess: FloatArray,
    grad: FloatArray,
) -> None:
    """``J``, ``H`` and ``g`` of row ``m`` at ``x`` (a 3-vector) into ``cost[m]``, ``hess[m]``,
    ``grad[m]``."""
    x0, x1, x2 = x[0], x[1], x[2]
    rho_sum = 0.0
    h_lin = 0.0  # H_lin = sum_l w_l s_l^2 I
    g0 = g1 = g2 = 0.0  # g_lin = sum_l w_l s_l r_l
    for ell in range(sign.shape[0]):
        iv = iv_lin[m, ell]
        if iv == 0.0:
            continue
        s = sign[ell]
        r0 = s * x0 + offset[m, ell, 0]
        r1 = s * x1 + offset[m, ell, 1]
        r2 = s * x2 + offset[m, ell, 2]
        e2 = (r0 * r0 + r1 * r1 + r2 * r2) * iv
        e = np.sqrt(e2)
        if robust_lin[ell] and e > k:
            rho_sum += 2.0 * k * e - k * k
            w = (k / e) * iv
        else:
            rho_sum += e2
            w = iv
        h_lin += w * s * s
        ws = w * s
        g0 += ws * r0
        g1 += ws * r1
        g2 += ws * r2
    norm = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    if norm > _MIN_NORM_M:
        j0, j1, j2 = x0 / norm, x1 / norm, x2 / norm
    else:
        j0 = j1 = j2 = 0.0
    w_rng = 0.0
    wr_rng = 0.0
    for q in range(range_m.shape[1]):
        iv = iv_rng[m, q]
        if iv == 0.0:
            continue
        r = norm - range_m[m, q]
        e2 = r * r * iv
        e = np.sqrt(e2)
        if e > k:  # range blocks are all robust
            rho_sum += 2.0 * k * e - k * k
            w = (k / e) * iv
        else:
            rho_sum += e2
            w = iv
        w_rng += w
        wr_rng += w * r
    cost[m] = 0.5 * rho_sum
    jac = (j0, j1, j2)
    for a in range(3):
        for b in range(3):
            hess[m, a, b] = w_rng * jac[a] * jac[b]
        hess[m, a, a] += h_lin
    grad[m, 0] = g0 + wr_rng * j0
    grad[m, 1] = g1 + wr_rng * j1
    grad[m, 2] = g2 + wr_rng * j2


@jit
def _cholesky3(a: FloatArray, out: FloatArray) -> None:
    """Lower Cholesky factor of the symmetric positive definite 3x3 ``a`` into ``out``."""
    l00 = np.sqrt(a[0, 0])
    l10 = a[1, 0] / l00
    l20 = a[2, 0] / l00
    l11 = np.sqrt(a[1, 1] - l10 * l10)
    l21 = (a[2, 1] - l20 * l10) / l11
    l22 = np.sqrt(a[2, 2] - l20 * l20 - l21 * l21)
    out[:] = 0.0
    out[0, 0], out[1, 0], out[2, 0] = l00, l10, l20
    out[1, 1], out[2, 1], out[2, 2] = l11, l21, l22


@jit
def _cholesky_solve3(c: FloatArray, b0: float, b1: float, b2: float) -> tuple[float, float, float]:
    """``A^-1 b`` from the Cholesky factor ``c`` of ``A`` (forward, then back substitution)."""
    y0 = b0 / c[0, 0]
    y1 = (b1 - c[1, 0] * y0) / c[1, 1]
    y2 = (b2 - c[2, 0] * y0 - c[2, 1] * y1) / c[2, 2]
    z2 = y2 / c[2, 2]
    z1 = (y1 - c[2, 1] * z2) / c[1, 1]
    z0 = (y0 - c[1, 0] * z1 - c[2, 0] * z2) / c[0, 0]
    return z0, z1, z2


@jit
def _gauss_newton(
    x: FloatArray,
    sign: FloatArray,
    offset: FloatArray,
    iv_lin: FloatArray,
    robust_lin: BoolArray,
    range_m: FloatArray,
    iv_rng: FloatArray,
    k: float,
    max_iterations: int,
    tolerance_m: float,
    cost: FloatArray,
    cov: FloatArray,
) -> int:
    """The iteration of :func:`solve`, in place on ``x``; fills ``cost`` and ``cov``, returns
    the iterations used. All rows step together (one shared stopping test); each row halves its
    own step while its cost would rise."""
    rows = x.shape[0]
    hess = np.empty((rows, 3, 3))
    grad = np.empty((rows, 3))
    new_cost = np.empty(rows)
    new_hess = np.empty((rows, 3, 3))
    new_grad = np.empty((rows, 3))
    step = np.empty((rows, 3))
    trial = np.empty(3)
    chol = np.empty((3, 3))
    for m in range(rows):
        _evaluate_row(
            m, x[m], sign, offset, iv_lin, robust_lin, range_m, iv_rng, k, cost, hess, grad
        )
    iterations = 0
    for it in range(1, max_iterations + 1):
        iterations = it
        largest = 0.0
        for m in range(rows):
            _cholesky3(hess[m], chol)
            s0, s1, s2 = _cholesky_solve3(chol, -grad[m, 0], -grad[m, 1], -grad[m, 2])
            step[m, 0], step[m, 1], step[m, 2] = s0, s1, s2
            largest = max(largest, abs(s0), abs(s1), abs(s2))
        if largest < tolerance_m:
            for m in range(rows):
                for a in range(3):
                    x[m, a] += step[m, a]
            break
        for m in range(rows):
            halvings = 0
            while True:
                for a in range(3):
                    trial[a] = x[m, a] + step[m, a]
                _evaluate_row(
                    m,
                    trial,
                    sign,
                    offset,
                    iv_lin,
                    robust_lin,
                    range_m,
                    iv_rng,
                    k,
                    new_cost,
                    new_hess,
                    new_grad,
                )
                if not new_cost[m] > cost[m] * (1.0 + 1e-12) + 1e-15:
                    break
                # halve; after _MAX_HALVINGS, stay put (x itself is never worse: the loop ends)
                scale = 0.0 if halvings == _MAX_HALVINGS else 0.5
                for a in range(3):
                    step[m, a] *= scale
                halvings += 1
            for a in range(3):
                x[m, a] += step[m, a]
            cost[m] = new_cost[m]
            hess[m] = new_hess[m]
            grad[m] = new_grad[m]
    eye = np.eye(3)
    for m in range(rows):
        _cholesky3(hess[m], chol)
        for b in range(3):
            cov[m, 0, b], cov[m, 1, b], cov[m, 2, b] = _cholesky_solve3(
                chol, eye[0, b], eye[1, b], eye[2, b]
            )
    return iterations
