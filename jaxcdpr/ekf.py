"""A generic extended Kalman filter in ``lax.scan`` (paper eqs. 15-17, 25-27); knows no robot.

Model: ``x_{k+1} = f(x_k, u_k) + w_k``, ``y_k = h(x_k) + v_k`` with ``w ~ N(0, Q)``,
``v ~ N(0, R)``. Jacobians come from ``jax.jacfwd`` unless given. At each step the filter
first updates with ``y_k`` (components that are NaN or inf are skipped: predict only) and then
predicts to ``k + 1`` with ``u_k``, so the mean of row ``k`` is the estimate after measurement
``k`` (as dynamax's ``extended_kalman_filter``). The covariance update is the Joseph form,
symmetrised, so ``P`` stays symmetric positive definite in float32 too.

Two optional fast paths use structure a model often has, and equal the generic path to
rounding (``tests/test_fast_paths.py``):

- ``measurement_indices``: ``h(x) = x[idx]`` is a constant selection, so ``H P H^T`` is a block
  of ``P``, ``P H^T`` a slice of its columns, and the Joseph form needs two rank-``ny``
  corrections instead of two ``nx x nx`` products;
- an :class:`EulerJacobian` from ``f_jacobian`` or ``f_value_and_jacobian``: the transition is
  a forward-Euler step of a second-order system, ``F = I + dt [[A], [I, 0]]``, so
  ``F P F^T`` costs two ``k x 2k`` products instead of two ``2k x 2k`` ones.

Without ``f_jacobian`` the transition and its Jacobian come from one ``jax.jacfwd`` (the
value is its auxiliary output), not from a Jacobian and a second call of ``f``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jax import Array

from jaxcdpr._linalg import small_matmul as _matmul
from jaxcdpr._linalg import small_matvec as _matvec
from jaxcdpr._linalg import spd_inverse

__all__ = ["EulerJacobian", "FilterResult", "extended_kalman_filter", "symmetrize"]


class FilterResult(NamedTuple):
    """What a filter run returns, stacked over the ``T`` steps.

    Attributes:
      means: ``(T, nx)`` filtered means ``x_{k|k}``.
      variances: ``(T, nx)`` diagonals of the filtered covariances.
      covariances: ``(T, nx, nx)`` filtered covariances ``P_{k|k}``, or ``None`` if not asked for.
      innovations: ``(T, ny)`` ``y_k - h(x_{k|k-1})`` (zero where a measurement is missing).
      innovation_covariances: ``(T, ny, ny)`` ``S_k = H P_{k|k-1} H^T + R``, or ``None``.
      log_likelihood: ``()`` sum of the Gaussian log-densities of the observed innovations.
      nis: ``(T,)`` normalised innovation squared ``v^T S^-1 v`` over the observed components
        (zero at a step without measurement).
      final_mean, final_covariance: the prediction for the step after the last, i.e. the
        prior to continue filtering the next chunk of a long log.
    """

    means: Array
    variances: Array
    covariances: Array | None
    innovations: Array
    innovation_covariances: Array | None
    log_likelihood: Array
    nis: Array
    final_mean: Array
    final_covariance: Array


def symmetrize(a: Array) -> Array:
    """``(A + A^T) / 2``."""
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


class EulerJacobian(NamedTuple):
    """The Jacobian of a forward-Euler step of a second-order system, in structured form.

    For ``x = [v; q]`` (``k`` each) and ``x_next = x + dt [a(x, u); v]`` the Jacobian is
    ``F = I + dt G`` with ``G = [[A], [I, 0]]`` and ``A = da/dx = [da/dv, da/dq]``; only ``A``
    is stored. :func:`extended_kalman_filter` then propagates the covariance as
    ``F P F^T = P + dt (G P + P G^T) + dt^2 G P G^T`` from ``B = A P`` and ``B A^T`` alone.

    Attributes:
      accel_jacobian: ``(k, 2k)`` ``A = [da/dv, da/dq]``.
      dt: step, the same units as the time in ``a``.
    """

    accel_jacobian: Array
    dt: Array | float

    def dense(self) -> Array:
        """The ``(2k, 2k)`` matrix ``F = I + dt [[A], [I, 0]]``."""
        a = self.accel_jacobian
        k = a.shape[-2]
        lower = jnp.concatenate(
            [jnp.eye(k, dtype=a.dtype), jnp.zeros((k, k), dtype=a.dtype)], axis=-1
        )
        return jnp.eye(2 * k, dtype=a.dtype) + self.dt * jnp.concatenate([a, lower], axis=-2)


def _predict_covariance(F: Array | EulerJacobian, cov: Array, Q: Array) -> Array:
    """``F P F^T + Q``, symmetrised; with the structure of an :class:`EulerJacobian`."""
    if not isinstance(F, EulerJacobian):
        return symmetrize(F @ cov @ F.T + Q)
    # F P F^T = P + dt (G P + (G P)^T) + dt^2 G P G^T with G P = [[B], [P_v]] and
    # G P G^T = [[B A^T, B_v], [B_v^T, P_vv]], B = A P = [B_v, B_q]: block by block below.
    a, dt = F.accel_jacobian, F.dt
    k = a.shape[-2]
    b = _matmul(a, cov)
    c = _matmul(b, a.T)
    pvv, pvq, pqv, pqq = cov[:k, :k], cov[:k, k:], cov[k:, :k], cov[k:, k:]
    bv, bq = b[:, :k], b[:, k:]
    dt2 = dt * dt
    top = jnp.concatenate(
        [pvv + dt * (bv + bv.T) + dt2 * c, pvq + dt * (bq + pvv) + dt2 * bv], axis=1
    )
    bottom = jnp.concatenate(
        [pqv + dt * (pvv + bq.T) + dt2 * bv.T, pqq + dt * (pvq + pqv) + dt2 * pvv], axis=1
    )
    return symmetrize(jnp.concatenate([top, bottom], axis=0) + Q)


def _take(a: Array, idx: tuple[int, ...], axis: int) -> Array:
    """``a`` at the static indices ``idx`` along ``axis``: a slice when they are a range."""
    start = idx[0]
    if idx == tuple(range(start, start + len(idx))):
        return jax.lax.slice_in_dim(a, start, start + len(idx), axis=axis)
    return jnp.take(a, jnp.asarray(idx), axis=axis)


def _value_and_jacfwd(f: Callable[[Array, Array], Array]):
    """``(x, u) -> (f(x, u), df/dx)`` from one ``jax.jacfwd`` (the value is its aux output)."""

    def both(x, u):
        value = f(x, u)
        return value, value

    jac_and_value = jax.jacfwd(both, has_aux=True)

    def value_and_jacobian(x, u):
        jac, value = jac_and_value(x, u)
        return value, jac

    return value_and_jacobian


def extended_kalman_filter(
    f: Callable[[Array, Array], Array],
    h: Callable[[Array], Array],
    Q: Array,
    R: Array,
    x0: Array,
    P0: Array,
    ys: Array,
    us: Array,
    *,
    f_jacobian: Callable[[Array, Array], Array | EulerJacobian] | None = None,
    return_covariances: bool = False,
    checkpoint: bool = False,
    measurement_indices: Sequence[int] | None = None,
    f_value_and_jacobian: Callable[[Array, Array], tuple[Array, Array | EulerJacobian]]
    | None = None,
) -> FilterResult:
    """Run an EKF over a measurement sequence.

    Args:
      f: discrete transition ``f(x, u) -> x_next`` (eq. 16).
      h: measurement ``h(x) -> y`` (eq. 16); not called when ``measurement_indices`` is given
        (may then be ``None``).
      Q: ``(nx, nx)`` process noise covariance per step (eq. 25).
      R: ``(ny, ny)`` measurement noise covariance (eq. 26).
      x0, P0: prior mean ``(nx,)`` and covariance ``(nx, nx)`` of the state at step 0.
      ys: ``(T, ny)`` measurements; non-finite entries mean "not measured at that step".
      us: ``(T, nu)`` inputs; ``u_k`` drives the transition from ``k`` to ``k + 1``.
      f_jacobian: ``F(x, u) = df/dx``, a ``(nx, nx)`` array or an :class:`EulerJacobian`;
        default: from the same ``jax.jacfwd`` that evaluates ``f``.
      return_covariances: also return the full covariance histories (memory ``T nx^2``).
      checkpoint: wrap the step in ``jax.checkpoint``: reverse-mode gradients then store only
        the carry ``(x, P)`` per step and recompute the step's internals on the way back
        (about one more forward pass of compute for a memory of ``T (nx + nx^2)`` numbers).
      measurement_indices: static indices with ``h(x) = x[measurement_indices]`` (``ny`` of
        them): the measurement is a constant selection and the update uses blocks of ``P``
        instead of products with ``H`` (equal to the generic update to rounding).
      f_value_and_jacobian: ``(x, u) -> (f(x, u), F)`` with ``F`` as in ``f_jacobian``, for a
        model that computes both together (e.g. an analytic Jacobian); overrides ``f`` and
        ``f_jacobian`` in the filter.

    Returns:
      :class:`FilterResult`.
    """
    if f_value_and_jacobian is not None:
        transition = f_value_and_jacobian
    elif f_jacobian is None:
        transition = _value_and_jacfwd(f)
    else:

        def transition(x, u):
            return f(x, u), f_jacobian(x, u)

    ny, nx = ys.shape[-1], x0.shape[-1]
    if measurement_indices is not None:
        idx = tuple(int(i) for i in measurement_indices)
        if len(idx) != ny or not all(0 <= i < nx for i in idx):
            raise ValueError(
                f"measurement_indices: expected {ny} state indices in [0, {nx}) (one per "
                f"measurement), got {idx}"
            )
    log2pi = jnp.log(2.0 * jnp.pi)

    def log_likelihood(logdet, quad, observed):
        # Gaussian log-density of the observed components only: the unobserved rows of S
        # are the diagonal of R and their innovation is zero, so remove their share.
        logdet_missing = jnp.sum(jnp.where(observed, 0.0, jnp.log(jnp.diagonal(R))))
        return -0.5 * (quad + logdet - logdet_missing + jnp.sum(observed) * log2pi)

    def effective_r(observed):
        both = observed[:, None] & observed[None, :]
        return jnp.where(both | jnp.eye(ny, dtype=bool), R, 0.0)

    def update_generic(mean, cov, y):
        observed = jnp.isfinite(y)
        y_hat = h(mean)
        H = jac_h(mean) * observed[:, None]
        innovation = jnp.where(observed, y - y_hat, 0.0)
        R_eff = effective_r(observed)
        S = symmetrize(H @ cov @ H.T + R_eff)
        chol = jsl.cho_factor(S, lower=True)
        gain = jsl.cho_solve(chol, H @ cov).T
        eye_kh = jnp.eye(nx, dtype=mean.dtype) - gain @ H
        new_cov = symmetrize(eye_kh @ cov @ eye_kh.T + gain @ R_eff @ gain.T)
        new_mean = mean + gain @ innovation
        quad = innovation @ jsl.cho_solve(chol, innovation)
        logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol[0])))
        return new_mean, new_cov, innovation, S, log_likelihood(logdet, quad, observed), quad

    def update_selection(mean, cov, y):
        # H = E[idx] * observed: H P is rows of P, H P H^T a block, and the Joseph form
        # (I - K H) P (I - K H)^T + K R K^T = EP + (K R - EP H^T) K^T with EP = P - K H P.
        observed = jnp.isfinite(y)
        weight = observed.astype(cov.dtype)
        innovation = jnp.where(observed, y - _take(mean, idx, 0), 0.0)
        R_eff = effective_r(observed)
        hp = _take(cov, idx, 0) * weight[:, None]  # (ny, nx) = H P
        S = symmetrize(_take(hp, idx, 1) * weight[None, :] + R_eff)
        # S^-1 once (ny x ny, unrolled Cholesky): the gain and the normalised innovation are
        # then short sums that fuse with the rest of the update.
        s_inv, logdet = spd_inverse(S)
        gain_t = _matmul(s_inv, hp)  # K^T, (ny, nx)
        ep_ht = (_take(cov, idx, 1) - _matmul(gain_t.T, _take(hp, idx, 1))) * weight[None, :]
        corr = _matmul(gain_t.T, R_eff) - ep_ht
        new_cov = symmetrize(cov - _matmul(gain_t.T, hp) + _matmul(corr, gain_t))
        new_mean = mean + _matvec(gain_t.T, innovation)
        quad = innovation @ _matvec(s_inv, innovation)
        return new_mean, new_cov, innovation, S, log_likelihood(logdet, quad, observed), quad

    if measurement_indices is None:
        jac_h = jax.jacfwd(h)
        update = update_generic
    else:
        update = update_selection

    def body(carry, inputs):
        mean, cov, ll = carry
        y, u = inputs
        mean, cov, innovation, S, ll_k, nis = update(mean, cov, y)
        pred_mean, F = transition(mean, u)
        pred_cov = _predict_covariance(F, cov, Q)
        # One row per step (one write into the stacked outputs, not four), split after.
        row = jnp.concatenate([mean, jnp.diagonal(cov), innovation, nis[None]])
        out = (row, cov, S) if return_covariances else (row,)
        return (pred_mean, pred_cov, ll + ll_k), out

    init = (x0, P0, jnp.zeros((), dtype=x0.dtype))
    step = jax.checkpoint(body) if checkpoint else body
    (last_mean, last_cov, ll), out = jax.lax.scan(step, init, (ys, us))
    rows = out[0]
    means, variances = rows[:, :nx], rows[:, nx : 2 * nx]
    innovations, nis = rows[:, 2 * nx : 2 * nx + ny], rows[:, -1]
    covs, S = out[1:] if return_covariances else (None, None)
    return FilterResult(means, variances, covs, innovations, S, ll, nis, last_mean, last_cov)
