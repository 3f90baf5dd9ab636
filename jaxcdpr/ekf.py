"""A generic extended Kalman filter in ``lax.scan`` (paper eqs. 15-17, 25-27); knows no robot.

Model: ``x_{k+1} = f(x_k, u_k) + w_k``, ``y_k = h(x_k) + v_k`` with ``w ~ N(0, Q)``,
``v ~ N(0, R)``. Jacobians come from ``jax.jacfwd`` unless given. At each step the filter
first updates with ``y_k`` (components that are NaN or inf are skipped: predict only) and then
predicts to ``k + 1`` with ``u_k``, so the mean of row ``k`` is the estimate after measurement
``k`` (as dynamax's ``extended_kalman_filter``). The covariance update is the Joseph form,
symmetrised, so ``P`` stays symmetric positive definite in float32 too.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jax import Array

__all__ = ["FilterResult", "extended_kalman_filter", "symmetrize"]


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
    f_jacobian: Callable[[Array, Array], Array] | None = None,
    return_covariances: bool = False,
    checkpoint: bool = False,
) -> FilterResult:
    """Run an EKF over a measurement sequence.

    Args:
      f: discrete transition ``f(x, u) -> x_next`` (eq. 16).
      h: measurement ``h(x) -> y`` (eq. 16).
      Q: ``(nx, nx)`` process noise covariance per step (eq. 25).
      R: ``(ny, ny)`` measurement noise covariance (eq. 26).
      x0, P0: prior mean ``(nx,)`` and covariance ``(nx, nx)`` of the state at step 0.
      ys: ``(T, ny)`` measurements; non-finite entries mean "not measured at that step".
      us: ``(T, nu)`` inputs; ``u_k`` drives the transition from ``k`` to ``k + 1``.
      f_jacobian: ``F(x, u) = df/dx``; default ``jax.jacfwd(f)``.
      return_covariances: also return the full covariance histories (memory ``T nx^2``).
      checkpoint: wrap the step in ``jax.checkpoint``: reverse-mode gradients then store only
        the carry ``(x, P)`` per step and recompute the step's internals on the way back
        (about one more forward pass of compute for a memory of ``T (nx + nx^2)`` numbers).

    Returns:
      :class:`FilterResult`.
    """
    jac_f = jax.jacfwd(f) if f_jacobian is None else f_jacobian
    jac_h = jax.jacfwd(h)
    ny = ys.shape[-1]
    log2pi = jnp.log(2.0 * jnp.pi)

    def update(mean, cov, y):
        observed = jnp.isfinite(y)
        y_hat = h(mean)
        H = jac_h(mean) * observed[:, None]
        innovation = jnp.where(observed, y - y_hat, 0.0)
        both = observed[:, None] & observed[None, :]
        R_eff = jnp.where(both | jnp.eye(ny, dtype=bool), R, 0.0)
        S = symmetrize(H @ cov @ H.T + R_eff)
        chol = jsl.cho_factor(S, lower=True)
        gain = jsl.cho_solve(chol, H @ cov).T
        eye_kh = jnp.eye(mean.shape[-1], dtype=mean.dtype) - gain @ H
        new_cov = symmetrize(eye_kh @ cov @ eye_kh.T + gain @ R_eff @ gain.T)
        new_mean = mean + gain @ innovation
        # Gaussian log-density of the observed components only: the unobserved rows of S
        # are the diagonal of R and their innovation is zero, so remove their share.
        logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol[0])))
        logdet_missing = jnp.sum(jnp.where(observed, 0.0, jnp.log(jnp.diagonal(R))))
        quad = innovation @ jsl.cho_solve(chol, innovation)
        ll = -0.5 * (quad + logdet - logdet_missing + jnp.sum(observed) * log2pi)
        return new_mean, new_cov, innovation, S, ll, quad

    def body(carry, inputs):
        mean, cov, ll = carry
        y, u = inputs
        mean, cov, innovation, S, ll_k, nis = update(mean, cov, y)
        F = jac_f(mean, u)
        pred_mean = f(mean, u)
        pred_cov = symmetrize(F @ cov @ F.T + Q)
        out = (mean, jnp.diagonal(cov), innovation, nis)
        if return_covariances:
            out = out + (cov, S)
        return (pred_mean, pred_cov, ll + ll_k), out

    init = (x0, P0, jnp.zeros((), dtype=x0.dtype))
    step = jax.checkpoint(body) if checkpoint else body
    (last_mean, last_cov, ll), out = jax.lax.scan(step, init, (ys, us))
    if return_covariances:
        means, variances, innovations, nis, covs, S = out
    else:
        (means, variances, innovations, nis), covs, S = out, None, None
    return FilterResult(means, variances, covs, innovations, S, ll, nis, last_mean, last_cov)
