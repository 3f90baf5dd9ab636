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

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jax import Array

from jaxcdpr.linalg import small_matmul as _matmul
from jaxcdpr.linalg import small_matvec as _matvec
from jaxcdpr.linalg import spd_inverse

__all__ = [
    "EulerJacobian",
    "FilterResult",
    "Update",
    "extended_kalman_filter",
    "update",
    "update_selection",
    "update_linearized",
    "predict_covariance",
    "symmetrize",
]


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
    is stored. A state may end in ``m`` constant entries ``c`` (``x = [v; q; c]``, ``c_next =
    c``, e.g. an augmented observer's payload): ``A`` then has ``2k + m`` columns.
    :func:`extended_kalman_filter` then propagates the covariance as
    ``F P F^T = P + dt (G P + P G^T) + dt^2 G P G^T`` from ``B = A P`` and ``B A^T`` alone.

    Attributes:
      accel_jacobian: ``(k, 2k)`` ``A = [da/dv, da/dq]`` (``(k, 2k + m)`` with constants).
      dt: step, the same units as the time in ``a``.
    """

    accel_jacobian: Array
    dt: Array | float

    def dense(self) -> Array:
        """The ``(2k, 2k)`` matrix ``F = I + dt [[A], [I, 0]]``."""
        a = self.accel_jacobian
        k, size = a.shape[-2], a.shape[-1]
        lower = jnp.concatenate(
            [jnp.eye(k, dtype=a.dtype), jnp.zeros((k, size - k), dtype=a.dtype)], axis=-1
        )
        rest = jnp.zeros((size - 2 * k, size), dtype=a.dtype)
        g = jnp.concatenate([a, lower, rest], axis=-2)
        return jnp.eye(size, dtype=a.dtype) + self.dt * g


def _predict_covariance(F: Array | EulerJacobian, cov: Array, Q: Array) -> Array:
    """``F P F^T + Q``, symmetrised; with the structure of an :class:`EulerJacobian`."""
    if not isinstance(F, EulerJacobian):
        return symmetrize(F @ cov @ F.T + Q)
    # F P F^T = P + dt (G P + (G P)^T) + dt^2 G P G^T with G P = [[B], [P_v]] and
    # G P G^T = [[B A^T, B_v], [B_v^T, P_vv]], B = A P = [B_v, B_q]: block by block below.
    a, dt = F.accel_jacobian, F.dt
    k = a.shape[-2]
    if a.shape[-1] != 2 * k:
        return _predict_covariance_augmented(a, dt, cov, Q)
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


def _predict_covariance_augmented(a: Array, dt, cov: Array, Q: Array) -> Array:
    # x = [v; q; c] with c constant: G = [[A_v, A_q, A_c], [I, 0, 0], [0, 0, 0]], so G P stacks
    # B = A P, the v rows of P and zeros, and G P G^T = [[B A^T, B_v, 0], [B_v^T, P_vv, 0], 0].
    k, size = a.shape[-2], cov.shape[-1]
    b = _matmul(a, cov)  # (k, N)
    c = _matmul(b, a.T)  # (k, k)
    gp = jnp.concatenate([b, cov[:k], jnp.zeros((size - 2 * k, size), cov.dtype)], axis=0)
    bv = b[:, :k]
    gpg = jnp.zeros_like(cov)
    gpg = gpg.at[:k, :k].set(c).at[:k, k : 2 * k].set(bv).at[k : 2 * k, :k].set(bv.T)
    gpg = gpg.at[k : 2 * k, k : 2 * k].set(cov[:k, :k])
    return symmetrize(cov + dt * (gp + gp.T) + (dt * dt) * gpg + Q)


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


class Update(NamedTuple):
    """One measurement update (eqs. 26-27).

    Attributes:
      mean, covariance: the filtered ``x_{k|k}`` and ``P_{k|k}``.
      innovation: ``(ny,)`` ``y - h(x_{k|k-1})``, zero where ``y`` is missing.
      innovation_covariance: ``(ny, ny)`` ``S = H P H^T + R`` (``R``'s diagonal where missing).
      log_likelihood: ``()`` Gaussian log-density of the observed innovation components.
      nis: ``()`` normalised innovation squared ``v^T S^-1 v`` (zero if nothing observed).
    """

    mean: Array
    covariance: Array
    innovation: Array
    innovation_covariance: Array
    log_likelihood: Array
    nis: Array


def _log_likelihood(R: Array, logdet, quad, observed):
    # Gaussian log-density of the observed components only: the unobserved rows of S are the
    # diagonal of R and their innovation is zero, so remove their share.
    logdet_missing = jnp.sum(jnp.where(observed, 0.0, jnp.log(jnp.diagonal(R))))
    # (The count in R's dtype and log 2 pi a Python float: a float32 filter stays float32.)
    log2pi = math.log(2.0 * math.pi)
    return -0.5 * (quad + logdet - logdet_missing + jnp.sum(observed, dtype=R.dtype) * log2pi)


def _effective_r(R: Array, observed: Array) -> Array:
    both = observed[:, None] & observed[None, :]
    return jnp.where(both | jnp.eye(R.shape[0], dtype=bool), R, 0.0)


def update(mean: Array, cov: Array, y: Array, h: Callable[[Array], Array], R: Array) -> Update:
    """EKF measurement update with ``H = jax.jacfwd(h)``, Joseph form, symmetrised.

    Non-finite components of ``y`` are missing: their rows of ``H`` are zeroed.
    """
    observed = jnp.isfinite(y)
    nx = mean.shape[-1]
    y_hat = h(mean)
    H = jax.jacfwd(h)(mean) * observed[:, None]
    innovation = jnp.where(observed, y - y_hat, 0.0)
    R_eff = _effective_r(R, observed)
    S = symmetrize(H @ cov @ H.T + R_eff)
    chol = jsl.cho_factor(S, lower=True)
    gain = jsl.cho_solve(chol, H @ cov).T
    eye_kh = jnp.eye(nx, dtype=mean.dtype) - gain @ H
    new_cov = symmetrize(eye_kh @ cov @ eye_kh.T + gain @ R_eff @ gain.T)
    new_mean = mean + gain @ innovation
    quad = innovation @ jsl.cho_solve(chol, innovation)
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol[0])))
    ll = _log_likelihood(R, logdet, quad, observed)
    return Update(new_mean, new_cov, innovation, S, ll, quad)


def update_selection(mean: Array, cov: Array, y: Array, idx: tuple[int, ...], R: Array) -> Update:
    """:func:`update` for ``h(x) = x[idx]`` with static ``idx``: blocks of ``P``, no ``H``.

    Equal to :func:`update` to rounding. ``H P`` is rows of ``P``, ``H P H^T`` a block, and the
    Joseph form ``(I - K H) P (I - K H)^T + K R K^T = EP + (K R - EP H^T) K^T`` with
    ``EP = P - K H P`` and ``K R - EP H^T = K S - P H^T``, one product in all.
    """
    observed = jnp.isfinite(y)
    weight = observed.astype(cov.dtype)
    innovation = jnp.where(observed, y - _take(mean, idx, 0), 0.0)
    R_eff = _effective_r(R, observed)
    hp = _take(cov, idx, 0) * weight[:, None]  # (ny, nx) = H P
    S = symmetrize(_take(hp, idx, 1) * weight[None, :] + R_eff)
    # S^-1 once (ny x ny, unrolled Cholesky): the gain and the normalised innovation are
    # then short sums that fuse with the rest of the update.
    s_inv, logdet = spd_inverse(S)
    gain_t = _matmul(s_inv, hp)  # K^T, (ny, nx)
    # K R - EP H^T = K (R + H P H^T) - P H^T = K S - P H^T (zero but for rounding: the part
    # of the Joseph form that keeps P symmetric positive definite); an unobserved column of K
    # is zero, so the weights apply to the columns. Both corrections in one product:
    # P - K H P + (K S - P H^T) K^T = P + [-K, K S - P H^T] [H P; K^T].
    corr = (_matmul(gain_t.T, S) - _take(cov, idx, 1)) * weight[None, :]
    left = jnp.concatenate([-gain_t.T, corr], axis=1)  # (nx, 2 ny)
    new_cov = symmetrize(cov + _matmul(left, jnp.concatenate([hp, gain_t], axis=0)))
    new_mean = mean + _matvec(gain_t.T, innovation)
    quad = innovation @ _matvec(s_inv, innovation)
    ll = _log_likelihood(R, logdet, quad, observed)
    return Update(new_mean, new_cov, innovation, S, ll, quad)


def update_linearized(
    mean: Array, cov: Array, y: Array, y_hat: Array, H: Array, R: Array
) -> Update:
    """:func:`update` for a measurement linearised elsewhere: ``h(mean) ~ y_hat`` and
    ``dh/dx = H`` given (e.g. analytic), Joseph form as :func:`update_selection`.

    Non-finite components of ``y`` are missing (their rows of ``H`` count as zero). For a
    measurement linearised at a point ``x0`` other than ``mean`` (a sequential update after
    another sensor's), pass ``y_hat = h(x0) + H (mean - x0)``: two such updates in a row
    equal one joint update with the stacked ``H`` (independent noises), to rounding.

    Args:
      mean, cov: ``(nx,)``, ``(nx, nx)`` the prior.
      y, y_hat: ``(ny,)`` the measurement and its prediction.
      H: ``(ny, nx)``; R: ``(ny, ny)`` its noise covariance.
    """
    observed = jnp.isfinite(y)
    weight = observed.astype(cov.dtype)
    innovation = jnp.where(observed, y - y_hat, 0.0)
    R_eff = _effective_r(R, observed)
    H = H * weight[:, None]
    hp = _matmul(H, cov)  # (ny, nx) = H P
    S = symmetrize(_matmul(hp, H.T) + R_eff)
    s_inv, logdet = spd_inverse(S)
    gain_t = _matmul(s_inv, hp)  # K^T
    # Joseph form as update_selection: P + [-K, K S - P H^T] [H P; K^T].
    corr = (_matmul(gain_t.T, S) - hp.T) * weight[None, :]
    left = jnp.concatenate([-gain_t.T, corr], axis=1)
    new_cov = symmetrize(cov + _matmul(left, jnp.concatenate([hp, gain_t], axis=0)))
    new_mean = mean + _matvec(gain_t.T, innovation)
    quad = innovation @ _matvec(s_inv, innovation)
    ll = _log_likelihood(R, logdet, quad, observed)
    return Update(new_mean, new_cov, innovation, S, ll, quad)


def predict_covariance(F: Array | EulerJacobian, cov: Array, Q: Array) -> Array:
    """``F P F^T + Q``, symmetrised (eq. 25); ``F`` dense or an :class:`EulerJacobian`."""
    return _predict_covariance(F, cov, Q)


def check_measurement_indices(idx, ny: int, nx: int) -> tuple[int, ...]:
    """``idx`` as a tuple of ints, checked to be ``ny`` state indices in ``[0, nx)``."""
    idx = tuple(int(i) for i in idx)
    if len(idx) != ny or not all(0 <= i < nx for i in idx):
        raise ValueError(
            f"measurement_indices: expected {ny} state indices in [0, {nx}) (one per "
            f"measurement), got {idx}"
        )
    return idx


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
        idx = check_measurement_indices(measurement_indices, ny, nx)

        def measure(mean, cov, y):
            return update_selection(mean, cov, y, idx, R)
    else:

        def measure(mean, cov, y):
            return update(mean, cov, y, h, R)

    def body(carry, inputs):
        mean, cov, ll = carry
        y, u = inputs
        up = measure(mean, cov, y)
        pred_mean, F = transition(up.mean, u)
        pred_cov = _predict_covariance(F, up.covariance, Q)
        # One row per step (one write into the stacked outputs, not four), split after.
        row = jnp.concatenate([up.mean, jnp.diagonal(up.covariance), up.innovation, up.nis[None]])
        out = (row, up.covariance, up.innovation_covariance) if return_covariances else (row,)
        return (pred_mean, pred_cov, ll + up.log_likelihood), out

    init = (x0, P0, jnp.zeros((), dtype=x0.dtype))
    step = jax.checkpoint(body) if checkpoint else body
    (last_mean, last_cov, ll), out = jax.lax.scan(step, init, (ys, us))
    rows = out[0]
    means, variances = rows[:, :nx], rows[:, nx : 2 * nx]
    innovations, nis = rows[:, 2 * nx : 2 * nx + ny], rows[:, -1]
    covs, S = out[1:] if return_covariances else (None, None)
    return FilterResult(means, variances, covs, innovations, S, ll, nis, last_mean, last_cov)
