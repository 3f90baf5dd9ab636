"""Small dense linear algebra for the filter's hot path (imports nothing of ours).

A filter step on a 14-state model is a few dozen products of matrices with a few dozen entries
and two 4 x 4 inverses. On XLA:CPU every ``dot`` and every LAPACK call is its own kernel, with a
fixed cost larger than the arithmetic, so the best form depends on whether the code runs for one
trajectory or under ``vmap``:

- :func:`small_matmul`: one product with a short contraction and few multiply-adds is a
  broadcast product summed over the contraction (``sum(a[:, :, None] * b[None], 1)``): XLA
  fuses the product into the reduction and its neighbours' elementwise work into it, and
  materialises the result once. Past ``UNROLL_WORK`` multiply-adds a dot is faster (a rigid
  platform's 28 x 28 covariance: measured below).
  (Written as a sum of outer products it would be plain elementwise work, which XLA fuses into
  every consumer, recomputing each entry once per consumer element that reads it: on the EKF's
  update and predict about 1.5x slower.) Batched (``custom_vmap``), it is one batched dot of
  operands materialised behind an optimization barrier.
- :func:`spd_inverse`: up to ``UNROLL_COFACTOR`` rows the inverse is the adjugate over the
  determinant (one division), up to ``UNROLL_SOLVE`` the Cholesky factorisation is unrolled;
  both are scalar (or, under ``vmap``, vector) arithmetic that XLA fuses into a few kernels
  (the Cholesky form into about seven: each reciprocal square root is its own). One LAPACK
  factor and two triangular solves per matrix cost more (about 1.2 us of the 5 us EKF step).

Derivatives are defined with ordinary dots (``custom_jvp``): differentiating the unrolled forms
would give one small reduction per term in reverse mode.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jax import Array

__all__ = [
    "UNROLL",
    "UNROLL_WORK",
    "UNROLL_SOLVE",
    "UNROLL_COFACTOR",
    "small_matmul",
    "small_matvec",
    "spd_inverse",
    "spd_solve",
]

#: Longest contraction written as a fused broadcast product and reduction rather than a dot.
UNROLL = 32
#: Most multiply-adds ``m n p`` of one product written as a fused broadcast product (larger:
#: a dot). On a 2-core AMD EPYC the fused form was the faster up to about 22^3 and 2x slower
#: at 28^3 (``P P P^T``, 28 x 28, in isolation); 2^14 keeps every product of the point-mass
#: filters on the shipped robots fused (their programs unchanged; of the augmented ones,
#: only ``spatial_8cable`` with friction, 38 states, changes) and turns the rigid 8-cable
#: platform's covariance products into dots: its EKF step 1.2-1.3x faster (races of
#: ``jaxcdpr.filter_step``, docs/rigid-observers.md).
UNROLL_WORK = 16384
#: Largest symmetric positive-definite matrix inverted by unrolled Cholesky (else LAPACK).
UNROLL_SOLVE = 8
#: Largest one inverted by its cofactors (one division, fewer kernels than the Cholesky form).
UNROLL_COFACTOR = 4


@jax.custom_batching.custom_vmap
def _product_sum(a: Array, b: Array) -> Array:
    if a.shape[-1] > UNROLL or a.shape[0] * a.shape[1] * b.shape[-1] > UNROLL_WORK:
        return a @ b
    # A reduction, not a chain of outer-product additions: XLA:CPU keeps a reduction's result
    # in its own buffer, where a loop fusion would be duplicated into each consumer.
    return jnp.sum(a[:, :, None] * b[None, :, :], axis=1)


@_product_sum.def_vmap
def _product_sum_vmap(axis_size, in_batched, a, b):
    # Batched, a dot is the better kernel: one call for the whole batch (matmul broadcasts
    # whichever operand is not batched). Neither may be: JAX calls the rule so for the primal
    # of a forward-mode derivative under vmap (jax.hessian), whose output is then unbatched.
    # The operands pass an optimization barrier: XLA:CPU then materialises each in its own
    # (row-major) layout instead of folding a transpose (K^T, A^T) into the dot's dimension
    # numbers or fusing its producers into a YNNPACK dot fusion, both of which it runs far
    # slower on batches of tiny matrices (docs/performance.md: the paper's sweep 1.2-1.8x
    # faster, float32 too; the same numbers to rounding, 7e-15 relative).
    del axis_size
    a, b = jax.lax.optimization_barrier((a, b))
    return jnp.matmul(a, b), bool(any(in_batched))


@jax.custom_jvp
def small_matmul(a: Array, b: Array) -> Array:
    """``a @ b`` for ``(m, n) @ (n, p)``, as a fused product and reduction when ``n <= UNROLL``
    and ``m n p <= UNROLL_WORK``.

    Equal to ``a @ b`` to rounding. Under ``vmap`` it is a batched dot.
    """
    return _product_sum(a, b)


@small_matmul.defjvp
def _small_matmul_jvp(primals, tangents):
    a, b = primals
    da, db = tangents
    return small_matmul(a, b), da @ b + a @ db


def small_matvec(a: Array, v: Array) -> Array:
    """``a @ v`` for ``(m, n) @ (n,)``, unrolled like :func:`small_matmul`."""
    return small_matmul(a, v[:, None])[:, 0]


def _spd_inverse_unrolled(a: Array) -> tuple[Array, Array]:
    # Cholesky a = L L^T (row by row, with reciprocal square roots), W = L^-1, a^-1 = W^T W;
    # written for a leading batch of matrices, (..., n, n).
    n = a.shape[-1]
    low = [[None] * n for _ in range(n)]
    rdiag = [None] * n
    for j in range(n):
        s = a[..., j, j]
        for k in range(j):
            s = s - low[j][k] * low[j][k]
        rdiag[j] = jax.lax.rsqrt(s)
        for i in range(j + 1, n):
            t = a[..., i, j]
            for k in range(j):
                t = t - low[i][k] * low[j][k]
            low[i][j] = t * rdiag[j]
    w = [[None] * n for _ in range(n)]
    for i in range(n):
        w[i][i] = rdiag[i]
        for j in range(i):
            t = low[i][j] * w[j][j]
            for k in range(j + 1, i):
                t = t + low[i][k] * w[k][j]
            w[i][j] = -t * rdiag[i]
    inv = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            t = w[i][i] * w[i][j]
            for k in range(i + 1, n):
                t = t + w[k][i] * w[k][j]
            inv[i][j] = inv[j][i] = t
    logdet = -2.0 * sum(jnp.log(r) for r in rdiag)
    return jnp.stack([jnp.stack(row, axis=-1) for row in inv], axis=-2), logdet


def _spd_inverse_cofactor(a: Array) -> tuple[Array, Array]:
    # a^-1 = adj(a) / det(a) from the cofactors of the lower triangle (n <= 4), for a leading
    # batch of matrices (..., n, n). One division; positive definiteness by Sylvester's
    # criterion on the leading minors, which the cofactors already hold (NaN otherwise, as
    # the Cholesky form). Against the unrolled Cholesky: the same estimates to 3e-13 on the
    # paper's EKF-P and EKF-UK (2001 steps), 8 fewer kernels per EKF step, 0.2-0.3 us of 5.
    n = a.shape[-1]
    e = [[a[..., max(i, j), min(i, j)] for j in range(n)] for i in range(n)]
    if n == 1:
        det = e[0][0]
        low = {(0, 0): jnp.ones_like(det)}
        minors = [det]
    elif n == 2:
        det = e[0][0] * e[1][1] - e[1][0] * e[1][0]
        low = {(0, 0): e[1][1], (1, 0): -e[1][0], (1, 1): e[0][0]}
        minors = [e[0][0], det]
    elif n == 3:
        c00 = e[1][1] * e[2][2] - e[2][1] * e[2][1]
        c10 = e[2][1] * e[2][0] - e[1][0] * e[2][2]
        c20 = e[1][0] * e[2][1] - e[1][1] * e[2][0]
        c11 = e[0][0] * e[2][2] - e[2][0] * e[2][0]
        c21 = e[1][0] * e[2][0] - e[0][0] * e[2][1]
        m2 = e[0][0] * e[1][1] - e[1][0] * e[1][0]
        det = e[0][0] * c00 + e[1][0] * c10 + e[2][0] * c20
        low = {(0, 0): c00, (1, 0): c10, (2, 0): c20, (1, 1): c11, (2, 1): c21, (2, 2): m2}
        minors = [e[0][0], m2, det]
    else:
        s0 = e[0][0] * e[1][1] - e[1][0] * e[0][1]
        s1 = e[0][0] * e[1][2] - e[1][0] * e[0][2]
        s2 = e[0][0] * e[1][3] - e[1][0] * e[0][3]
        s3 = e[0][1] * e[1][2] - e[1][1] * e[0][2]
        s4 = e[0][1] * e[1][3] - e[1][1] * e[0][3]
        s5 = e[0][2] * e[1][3] - e[1][2] * e[0][3]
        c5 = e[2][2] * e[3][3] - e[3][2] * e[2][3]
        c4 = e[2][1] * e[3][3] - e[3][1] * e[2][3]
        c3 = e[2][1] * e[3][2] - e[3][1] * e[2][2]
        c2 = e[2][0] * e[3][3] - e[3][0] * e[2][3]
        c1 = e[2][0] * e[3][2] - e[3][0] * e[2][2]
        c0 = e[2][0] * e[3][1] - e[3][0] * e[2][1]
        det = s0 * c5 - s1 * c4 + s2 * c3 + s3 * c2 - s4 * c1 + s5 * c0
        m3 = e[2][0] * s3 - e[2][1] * s1 + e[2][2] * s0
        low = {
            (0, 0): e[1][1] * c5 - e[1][2] * c4 + e[1][3] * c3,
            (1, 0): -e[1][0] * c5 + e[1][2] * c2 - e[1][3] * c1,
            (1, 1): e[0][0] * c5 - e[0][2] * c2 + e[0][3] * c1,
            (2, 0): e[1][0] * c4 - e[1][1] * c2 + e[1][3] * c0,
            (2, 1): -e[0][0] * c4 + e[0][1] * c2 - e[0][3] * c0,
            (2, 2): e[3][0] * s4 - e[3][1] * s2 + e[3][3] * s0,
            (3, 0): -e[1][0] * c3 + e[1][1] * c1 - e[1][2] * c0,
            (3, 1): e[0][0] * c3 - e[0][1] * c1 + e[0][2] * c0,
            (3, 2): -e[3][0] * s3 + e[3][1] * s1 - e[3][2] * s0,
            (3, 3): m3,
        }
        minors = [e[0][0], s0, m3, det]
    pd = minors[0] > 0
    for m in minors[1:]:
        pd = pd & (m > 0)
    rdet = jnp.where(pd, 1.0 / det, jnp.nan)
    rows = [jnp.stack([low[max(i, j), min(i, j)] for j in range(n)], axis=-1) for i in range(n)]
    inv = jnp.stack(rows, axis=-2) * rdet[..., None, None]
    return inv, jnp.log(jnp.where(pd, det, jnp.nan))


@jax.custom_jvp
def _spd_inverse_small(a: Array) -> tuple[Array, Array]:
    # (An optimization barrier on the cofactor form's result, so that XLA writes it once rather
    # than fusing it into its consumers, measured 0.1 us slower per EKF step.)
    if a.shape[-1] <= UNROLL_COFACTOR:
        return _spd_inverse_cofactor(a)
    return _spd_inverse_unrolled(a)


@_spd_inverse_small.defjvp
def _spd_inverse_small_jvp(primals, tangents):
    # The same rule as spd_inverse's, for a leading batch. Needed as well: inside lax.scan, a
    # forward-mode derivative of a reverse-mode one (jax.hessian) differentiates the
    # custom_vmap below spd_inverse through its rule, i.e. this arithmetic, whose terms in
    # 1 / det^2 overflow float32 for a small matrix (an innovation covariance of ~1e-5 rad^2
    # has det ~1e-20): NaN Hessians in float32.
    (a,), (da,) = primals, tangents
    inv, logdet = _spd_inverse_small(a)
    da = 0.5 * (da + jnp.swapaxes(da, -1, -2))
    return (inv, logdet), (-(inv @ da @ inv), jnp.sum(inv * da, axis=(-2, -1)))


def _spd_inverse_lapack(a: Array) -> tuple[Array, Array]:
    chol = jsl.cho_factor(a, lower=True)
    inv = jsl.cho_solve(chol, jnp.eye(a.shape[-1], dtype=a.dtype))
    return inv, 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol[0])))


@jax.custom_batching.custom_vmap
def _spd_inverse(a: Array) -> tuple[Array, Array]:
    # One matrix: unrolled too, as LAPACK's factor and two solves are three kernels that the
    # rest of the step cannot fuse with (about 1.2 us of a 5 us EKF step here).
    if a.shape[-1] <= UNROLL_SOLVE:
        return _spd_inverse_small(a)
    return _spd_inverse_lapack(a)


@_spd_inverse.def_vmap
def _spd_inverse_vmap(axis_size, in_batched, a):
    # Batched, LAPACK factors one small matrix per call; unrolled, the factorisation is
    # vector arithmetic over the whole batch (about 3x faster at n = 4). The unrolled code is
    # applied to the batch directly (vmapping the one-matrix form measured ~10% slower).
    # (Unbatched too: see _product_sum_vmap.)
    del axis_size
    batched = bool(any(in_batched))
    if a.shape[-1] <= UNROLL_SOLVE:
        return _spd_inverse_small(a), (batched, batched)
    solve = jax.vmap(_spd_inverse_lapack) if batched else _spd_inverse_lapack
    return solve(a), (batched, batched)


@jax.custom_jvp
def spd_inverse(a: Array) -> tuple[Array, Array]:
    """``(a^-1, log det a)`` of a symmetric positive-definite ``(n, n)`` matrix, by Cholesky.

    Matrices of up to ``UNROLL_COFACTOR`` rows are inverted by their cofactors, up to
    ``UNROLL_SOLVE`` rows factored by unrolled Cholesky, both elementwise arithmetic (over the
    batch under ``vmap``), larger ones by LAPACK (a factor and two triangular
    solves). Equal to ``cho_solve(cho_factor(a), I)`` to rounding (for a well-conditioned
    ``a``: the cofactor form's error grows with the condition number like the others');
    NaN where ``a`` is not positive definite. Only the lower triangle of ``a`` is read.
    """
    return _spd_inverse(a)


@spd_inverse.defjvp
def _spd_inverse_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    inv, logdet = spd_inverse(a)
    da = 0.5 * (da + da.T)  # the primal reads a symmetric matrix
    return (inv, logdet), (-(inv @ da @ inv), jnp.sum(inv * da))


def spd_solve(a: Array, b: Array) -> Array:
    """``a^-1 b`` for a symmetric positive-definite ``(n, n)`` ``a`` and ``b`` of ``(n,)`` or
    ``(n, k)``, through :func:`spd_inverse`.

    Up to ``UNROLL_SOLVE`` rows no LAPACK kernel is called. That matters beyond speed: on
    XLA:CPU a LAPACK kernel waits for helper tasks on the same thread pool that runs the
    program's other kernels, so two of them running side by side can block every thread of a
    small pool for ever (see :mod:`jaxcdpr.estimation`).
    """
    return spd_inverse(a)[0] @ b
