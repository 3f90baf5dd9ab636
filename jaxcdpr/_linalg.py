"""Small dense products that fuse on XLA:CPU (private; imports nothing of ours).

A filter step on a 14-state model is a few dozen products of matrices with a few dozen
entries. XLA:CPU runs every ``dot`` as its own kernel, with a dispatch cost (about 0.2 us) larger
than the arithmetic; a product with a short contraction written as a sum of outer products is
elementwise work that XLA fuses with its neighbours (and, under ``vmap``, plain vector arithmetic
over the batch). Differentiating that sum, though, gives one reduction per term in reverse mode,
so the derivative is defined with ordinary dots (a ``custom_jvp``): JAX transposes those into
dots again.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jax import Array

__all__ = ["UNROLL", "UNROLL_SOLVE", "small_matmul", "small_matvec", "spd_inverse"]

#: Longest contraction written as a sum of outer products rather than a dot.
UNROLL = 32
#: Largest symmetric positive-definite matrix inverted by unrolled Cholesky under ``vmap``.
UNROLL_SOLVE = 8


@jax.custom_batching.custom_vmap
def _outer_products(a: Array, b: Array) -> Array:
    n = a.shape[-1]
    if n > UNROLL:
        return a @ b
    out = a[:, 0, None] * b[None, 0, :]
    for i in range(1, n):
        out = out + a[:, i, None] * b[None, i, :]
    return out


@_outer_products.def_vmap
def _outer_products_vmap(axis_size, in_batched, a, b):
    # Batched, a dot is the better kernel: one call for the whole batch.
    a_batched, b_batched = in_batched
    if a_batched and b_batched:
        return jnp.matmul(a, b), True
    if a_batched:
        return jnp.matmul(a, b), True
    return jnp.einsum("ij,bjk->bik", a, b), True


@jax.custom_jvp
def small_matmul(a: Array, b: Array) -> Array:
    """``a @ b`` for ``(m, n) @ (n, p)``, as ``n`` outer products when ``n <= UNROLL``.

    Equal to ``a @ b`` to rounding (the terms are added in order). Under ``vmap`` it is a
    batched dot.
    """
    return _outer_products(a, b)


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


def _spd_inverse_lapack(a: Array) -> tuple[Array, Array]:
    chol = jsl.cho_factor(a, lower=True)
    inv = jsl.cho_solve(chol, jnp.eye(a.shape[-1], dtype=a.dtype))
    return inv, 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol[0])))


_spd_inverse = jax.custom_batching.custom_vmap(_spd_inverse_lapack)


@_spd_inverse.def_vmap
def _spd_inverse_vmap(axis_size, in_batched, a):
    # Batched, LAPACK factors one small matrix per call; unrolled, the factorisation is
    # vector arithmetic over the whole batch (about 3x faster at n = 4).
    if a.shape[-1] <= UNROLL_SOLVE:
        return _spd_inverse_unrolled(a), (True, True)
    return jax.vmap(_spd_inverse_lapack)(a), (True, True)


@jax.custom_jvp
def spd_inverse(a: Array) -> tuple[Array, Array]:
    """``(a^-1, log det a)`` of a symmetric positive-definite ``(n, n)`` matrix, by Cholesky.

    One matrix goes to LAPACK (a factor and two triangular solves); under ``vmap`` matrices of
    up to ``UNROLL_SOLVE`` rows are factored by unrolled elementwise arithmetic over the batch,
    where a LAPACK call per matrix would cost more than the arithmetic. Equal to
    ``cho_solve(cho_factor(a), I)`` to rounding; NaN where ``a`` is not positive definite.
    Only the lower triangle of ``a`` is read.
    """
    return _spd_inverse(a)


@spd_inverse.defjvp
def _spd_inverse_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    inv, logdet = spd_inverse(a)
    da = 0.5 * (da + da.T)  # the primal reads a symmetric matrix
    return (inv, logdet), (-(inv @ da @ inv), jnp.sum(inv * da))
