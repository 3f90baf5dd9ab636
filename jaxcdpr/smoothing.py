"""Smoothing a run: the extended Rauch-Tung-Striebel smoother and a fixed-lag smoother.

Offline (a recorded log) the readings after ``t_k`` are known too, and a two-sided estimate
beats the filter's one-sided one. Both smoothers reuse the filter's own linearisation: the
forward pass is :func:`jaxcdpr.filtering.filter_run`'s step, which also keeps per step the
filtered ``x_{k|k}, P_{k|k}``, the prediction ``x_{k+1|k}, P_{k+1|k}`` and the transition
Jacobian ``F_k`` at ``x_{k|k}``. The backward pass is then linear-Gaussian (eqs. of Rauch, Tung
and Striebel 1965; Särkkä, *Bayesian Filtering and Smoothing*, eq. 9.4 / 13.4):

    G_k = P_{k|k} F_k^T P_{k+1|k}^-1
    x_{k|T} = x_{k|k} + G_k (x_{k+1|T} - x_{k+1|k})
    P_{k|T} = P_{k|k} + G_k (P_{k+1|T} - P_{k+1|k}) G_k^T

One backward step is an affine map ``(x, P) -> (c_k + G_k x, D_k + G_k P G_k^T)`` of the
smoothed moments of ``k + 1`` (``c_k = x_{k|k} - G_k x_{k+1|k}``, ``D_k = P_{k|k} - G_k
P_{k+1|k} G_k^T``), and such maps compose associatively. The fixed-lag smoother (the estimate at
``t_k`` from the readings up to ``t_{k+L}``) applies the composition of the ``L`` maps
``k .. k+L-1`` to the filtered moments of ``k + L``; each window is the composition of a
block suffix and the next block's prefix (blocks of ``L`` rows), so its cost per step does not
grow with the lag: about three compositions (a few ``nx x nx`` products) per step.

The gains ``G_k`` depend on the forward pass only, so they are computed for the whole run at
once (one batched Cholesky factorisation and solve of the ``nx x nx`` predicted covariances,
LAPACK); the sequential recursion is then two small products per step. Measured on the paper
run (one core, float64, ``benchmarks/smoothing.py``): the filter 5.4 us per step, the
fixed-interval smoother 13.0 us, the fixed-lag smoother 24 us at any lag. The batched LAPACK
call runs after the forward pass it depends on and before the recursion that depends on it,
never beside another one (see the note on LAPACK in :mod:`jaxcdpr.estimation`).

Everything here is pure JAX (``jit``, ``vmap``, ``grad``). An iterated (Gauss-Newton)
smoother, re-linearised about the smoothed trajectory, was measured and is not here: on the
paper scenario and the shipped robots it changes the velocity RMS by less than 0.1 %
(``benchmarks/smoothing.py``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jax import Array

from jaxcdpr.ekf import EulerJacobian, symmetrize
from jaxcdpr.filtering import FilterRun, FilterState, Linearisation, forward_pass
from jaxcdpr.linalg import small_matmul, small_matvec
from jaxcdpr.measurements import SensorReadings
from jaxcdpr.model import transition
from jaxcdpr.options import ObserverOptions, ObserverParams
from jaxcdpr.robot import Robot

__all__ = [
    "SmootherRun",
    "rts_backward",
    "fixed_lag_backward",
    "lag_windows",
    "smoother_run",
]


class SmootherRun(NamedTuple):
    """A smoothed run, stacked over its ``T`` samples.

    Attributes:
      means: ``(T, nx)`` smoothed ``x_{k|T}`` (fixed-lag: ``x_{k|k+L}``), ``[qd; q; a]``.
      variances: ``(T, nx)`` diagonals of the smoothed covariances (a rigid platform: ``(T,
        nt)``, on the tangent space of :mod:`jaxcdpr.rigid_observer`).
      tensions: ``(T, n)`` the model's cable tensions at the smoothed states under ``tau_k``, N.
      filtered: the forward pass, a :class:`~jaxcdpr.filtering.FilterRun` (its ``nis`` and
        ``log_likelihood`` are those of the innovations).
      covariances: ``(T, nx, nx)`` smoothed covariances if asked for, else ``None`` (rigid:
        ``(T, nt, nt)``).
    """

    means: Array
    variances: Array
    tensions: Array
    filtered: FilterRun
    covariances: Array | None = None


def _times_f(F: Array | EulerJacobian, P: Array) -> Array:
    """``F_k P_k`` over a stack: ``F`` dense ``(T, nx, nx)`` or an :class:`EulerJacobian` with
    stacked ``accel_jacobian`` ``(T, k, nx)`` (``F P = P + dt [[A P], [P_v], [0]]``)."""
    if not isinstance(F, EulerJacobian):
        return F @ P
    a = F.accel_jacobian
    k, nx = a.shape[-2], P.shape[-1]
    rest = jnp.zeros(P.shape[:-2] + (nx - 2 * k, nx), P.dtype)
    return P + F.dt * jnp.concatenate([a @ P, P[..., :k, :], rest], axis=-2)


def smoother_gains(filtered_cov: Array, predicted_cov: Array, F) -> Array:
    """``G_k = P_{k|k} F_k^T P_{k+1|k}^-1`` for every ``k`` at once, by Cholesky solves:
    ``G^T = P_{k+1|k}^-1 (F P_{k|k})``. The gains do not depend on the backward recursion, so
    they are one batched LAPACK factorisation and solve over the run (a third of the cost of
    one factorisation per step inside the recursion), which runs after the forward pass it
    depends on and before the recursion that depends on it: never beside another LAPACK call."""

    def one(pp, fp):
        return jsl.cho_solve(jsl.cho_factor(symmetrize(pp), lower=True), fp)

    return jnp.swapaxes(jax.vmap(one)(predicted_cov, _times_f(F, filtered_cov)), -1, -2)


def rts_backward(
    filtered_mean: Array,
    filtered_cov: Array,
    predicted_mean: Array,
    predicted_cov: Array,
    F: Array,
    terminal: tuple[Array, Array] | None = None,
    *,
    covariances: bool = False,
    plus: Callable | None = None,
    minus: Callable | None = None,
) -> tuple[Array, Array, tuple[Array, Array]]:
    """The Rauch-Tung-Striebel backward pass over stored filter moments (any linear(ised) model).

    ``x_{k|T} = x_{k|k} (+) G_k (x_{k+1|T} (-) x_{k+1|k})`` with ``G_k = P_{k|k} F_k^T
    P_{k+1|k}^-1``: ``+`` and ``-``, or on a manifold its retraction ``plus(x, delta)`` and
    difference ``minus(x, y)`` (the covariances on its tangent space, e.g.
    :func:`jaxcdpr.rigid_smoothing.rigid_rts_backward`).

    Args:
      filtered_mean, filtered_cov: ``(T, nx)``, ``(T, nx, nx)`` ``x_{k|k}``, ``P_{k|k}``.
      predicted_mean, predicted_cov: ``x_{k+1|k}``, ``P_{k+1|k}`` (the prediction from ``k``).
      F: the transition Jacobians ``F_k`` used for that prediction: ``(T, nx, nx)``, or an
        :class:`~jaxcdpr.ekf.EulerJacobian` with stacked ``accel_jacobian`` ``(T, k, nx)``.
      terminal: the smoothed ``(x, P)`` of the sample after the last (when the run is a chunk of
        a longer one); ``None``: the last sample's own prediction, so its smoothed moments are
        its filtered ones (exactly).
      covariances: return the full ``(T, nx, nx)`` smoothed covariances instead of diagonals.

    Returns:
      ``(means, variances or covariances, (x_{0|T}, P_{0|T}))``: the last item is the terminal
      of the chunk before this one.
    """
    if terminal is None:
        terminal = (predicted_mean[-1], predicted_cov[-1])
    gains = smoother_gains(filtered_cov, predicted_cov, F)
    plus = jnp.add if plus is None else plus
    minus = jnp.subtract if minus is None else minus

    def body(carry, row):
        mean_next, cov_next = carry
        xf, pf, xp, pp, gain = row
        mean = plus(xf, small_matvec(gain, minus(mean_next, xp)))
        cov = symmetrize(pf + small_matmul(small_matmul(gain, cov_next - pp), gain.T))
        return (mean, cov), (mean, cov if covariances else jnp.diagonal(cov))

    rows = (filtered_mean, filtered_cov, predicted_mean, predicted_cov, gains)
    first, (means, second) = jax.lax.scan(body, tuple(terminal), rows, reverse=True)
    return means, second, first


class _Affine(NamedTuple):
    # (x, P) -> (c + G x, D + G P G^T), stacked over leading axes.
    G: Array
    c: Array
    D: Array


def _compose(outer: _Affine, inner: _Affine) -> _Affine:
    """``outer o inner`` (``inner`` applied first)."""
    g = outer.G @ inner.G
    c = outer.c + jnp.einsum("...ij,...j->...i", outer.G, inner.c)
    d = outer.D + outer.G @ inner.D @ jnp.swapaxes(outer.G, -1, -2)
    return _Affine(g, c, d)


def lag_windows(steps, ident, compose: Callable, lag: int):
    """Every fixed-lag window's composed backward map, stacked over the ``T`` rows: row ``k``'s
    ``e_k o e_{k+1} o ... o e_{b-1}`` with ``b = min(k + L, T - 1)`` (the identity at ``b = k``).

    In blocks of ``L = lag`` rows, each window is a suffix of its block composed with a prefix
    of the next (both by one ``lax.scan`` per block, the blocks ``vmap``-ed): the cost per row is
    independent of ``L``. Row ``T - 1`` and the padding are identities.

    Args:
      steps: the per-row maps ``e_k``, a NamedTuple of arrays stacked over ``T`` (row ``T - 1``
        not used).
      ident: the identity map, the same NamedTuple unstacked (also the padding's fill).
      compose: ``compose(outer, inner)``, the map ``outer o inner`` (``inner`` first), on
        stacked maps too.
      lag: ``L >= 1`` (static).
    """
    T = jax.tree.leaves(steps)[0].shape[0]
    nb = -(-T // lag)
    size = (nb + 1) * lag
    valid = jnp.arange(size) < T - 1

    def pad(a, fill):
        a = jnp.concatenate([a, jnp.zeros((size - T,) + a.shape[1:], a.dtype)])
        return jnp.where(valid.reshape((size,) + (1,) * (a.ndim - 1)), a, fill)

    padded = jax.tree.map(pad, steps, ident)
    blocks = jax.tree.map(lambda a: a.reshape((nb + 1, lag) + a.shape[1:]), padded)

    def suffix(block):  # S_j = e_j o ... o e_{L-1}
        def body(acc, e):
            out = compose(e, acc)
            return out, out

        return jax.lax.scan(body, ident, block, reverse=True)[1]

    def prefix(block):  # P_j = e_0 o ... o e_{j-1} (P_0 = identity)
        def body(acc, e):
            return compose(acc, e), acc

        return jax.lax.scan(body, ident, block)[1]

    suffixes = jax.vmap(suffix)(blocks)
    prefixes = jax.vmap(prefix)(blocks)
    shift = jax.tree.map(lambda a: a[1:], prefixes)
    window = compose(jax.tree.map(lambda a: a[:-1], suffixes), shift)
    return jax.tree.map(lambda a: a.reshape((nb * lag,) + a.shape[2:])[:T], window)


def fixed_lag_backward(
    filtered_mean: Array,
    filtered_cov: Array,
    predicted_mean: Array,
    predicted_cov: Array,
    F: Array,
    lag: int,
) -> tuple[Array, Array]:
    """Fixed-lag smoothed moments ``x_{k|k+L}``, ``diag P_{k|k+L}`` over stored filter moments.

    Row ``k`` uses the readings up to row ``min(k + L, T - 1)``: it equals the RTS backward pass
    run from the filtered moments of that row down to ``k`` (so ``L = 0`` is the filter and
    ``L >= T - 1`` the fixed-interval smoother). Cost per row independent of ``L`` (see the
    module docstring); memory ``O(T nx^2)``.

    Args: as :func:`rts_backward`; ``lag``: ``L`` in samples (static, ``>= 0``).
    """
    lag = int(lag)
    if lag < 0:
        raise ValueError(f"lag: expected a number of samples >= 0, got {lag}")
    T, nx = filtered_mean.shape
    if lag == 0:
        return filtered_mean, jnp.diagonal(filtered_cov, axis1=-2, axis2=-1)
    gains = smoother_gains(filtered_cov, predicted_cov, F)
    c = filtered_mean - jnp.einsum("kij,kj->ki", gains, predicted_mean)
    D = filtered_cov - gains @ predicted_cov @ jnp.swapaxes(gains, -1, -2)
    eye = jnp.eye(nx, dtype=c.dtype)
    ident = _Affine(eye, jnp.zeros((nx,), c.dtype), jnp.zeros((nx, nx), c.dtype))
    window = lag_windows(_Affine(gains, c, D), ident, _compose, lag)
    base = jnp.minimum(jnp.arange(T) + lag, T - 1)
    xb, pb = filtered_mean[base], filtered_cov[base]
    means = window.c + jnp.einsum("kij,kj->ki", window.G, xb)
    covs = window.D + window.G @ pb @ jnp.swapaxes(window.G, -1, -2)
    return means, jnp.diagonal(covs, axis1=-2, axis2=-1)


def dense_jacobians(lin: Linearisation, dt, dts=None) -> EulerJacobian | Array:
    """The transition Jacobians of a forward pass's :class:`~jaxcdpr.filtering.Linearisation`, as
    a smoother multiplies them: stacked :class:`~jaxcdpr.ekf.EulerJacobian` (structured, never
    dense; with per-row intervals ``dts (T,)`` each its own step), or the dense ``(T, nx, nx)``
    of an inertial observer (:mod:`jaxcdpr.inertial`)."""
    a = lin.accel_jacobian
    if a.shape[-2] == a.shape[-1]:
        return a
    if dts is not None:
        dt = jnp.asarray(dts, a.dtype)[:, None, None]
    return EulerJacobian(a, dt)


def smoothed_tensions(robot, opts, params, means, taus):
    """The cable tensions ``(T, m)`` at the smoothed ``means`` under ``taus``; an inertial
    observer's from the differences of the smoothed velocities; a rigid platform's
    :func:`jaxcdpr.rigid_smoothing.rigid_smoothed_tensions`."""
    if robot.rigid:  # static
        from jaxcdpr.rigid_smoothing import rigid_smoothed_tensions

        return rigid_smoothed_tensions(robot, opts, params, means, taus)
    if opts.motion == "inertial":  # the acceleration: differences of the smoothed velocities
        from jaxcdpr.inertial import inertial_tensions

        pd = means[:, : robot.d]
        pdd = jnp.diff(pd, axis=0, append=pd[-1:]) / params.dt
        pdd = pdd.at[-1].set(pdd[-2]) if pd.shape[0] > 1 else pdd
        return jax.vmap(lambda x, a, tau: inertial_tensions(robot, x, a, tau))(means, pdd, taus)
    return jax.vmap(lambda x, tau: transition(robot, opts, params, x, tau).tensions)(means, taus)


def smoother_run(
    robot: Robot,
    opts: ObserverOptions,
    params: ObserverParams,
    state: FilterState,
    thetas: Array,
    taus: Array,
    *,
    sensors: SensorReadings | None = None,
    dts: Array | None = None,
    lag: int | None = None,
    covariances: bool = False,
    terminal: tuple[Array, Array] | None = None,
) -> SmootherRun:
    """The extended RTS smoother (or, with ``lag``, the fixed-lag one) over ``T`` samples.

    The forward pass is the filter (:func:`jaxcdpr.filtering.filter_run`, the same step, NaN
    readings missing); the backward pass uses its linearisation. Differentiable in ``params``
    and the robot.

    Args:
      state: the filter's prior of the first sample (:func:`jaxcdpr.filtering.filter_init`).
      thetas, taus: as :func:`jaxcdpr.filtering.filter_run` (rad, N m).
      sensors: the other sensors' readings over the run (as
        :func:`jaxcdpr.filtering.filter_run`): they enter the forward pass; the backward pass
        needs only its moments and transition Jacobians.
      dts: ``(T,)`` each sample's interval to the next, s (as
        :func:`jaxcdpr.filtering.filter_run`); ``None``: ``params.dt``. The backward pass
        uses each step's own transition.
      lag: ``None``: fixed-interval (row ``k`` from every reading of the run); an ``int`` ``L``
        (static, samples): fixed-lag, row ``k`` from the readings up to row ``k + L``.
      covariances: also return the full smoothed covariances (fixed-interval only; static).
      terminal: the smoothed ``(x, P)`` of the sample after the run (fixed-interval over a
        chunk of a longer log, see :func:`rts_backward`).

    Returns:
      :class:`SmootherRun`. A rigid platform (``robot.rigid``, static): the error-state
      smoothers of :func:`jaxcdpr.rigid_smoothing.rigid_smoother_run`, means ``(T, nx)`` and
      variances ``(T, nt)`` on the tangent space.
    """
    if robot.rigid:
        from jaxcdpr.rigid_smoothing import rigid_smoother_run

        return rigid_smoother_run(
            robot, opts, params, state, thetas, taus, sensors=sensors, dts=dts, lag=lag,
            covariances=covariances, terminal=terminal,
        )  # fmt: skip
    taus = jnp.asarray(taus, params.R.dtype)
    _, run, lin = forward_pass(robot, opts, params, state, thetas, taus, sensors=sensors, dts=dts)
    F = dense_jacobians(lin, params.dt, dts)
    moments = (lin.filtered_mean, lin.filtered_cov, lin.predicted_mean, lin.predicted_cov, F)
    full = None
    if lag is None:
        means, second, _ = rts_backward(*moments, terminal, covariances=covariances)
        if covariances:
            full, variances = second, jnp.diagonal(second, axis1=-2, axis2=-1)
        else:
            variances = second
    else:
        if covariances or terminal is not None:
            raise ValueError("smoother_run: covariances and terminal are for lag=None only")
        means, variances = fixed_lag_backward(*moments, lag)
    tensions = smoothed_tensions(robot, opts, params, means, taus)
    return SmootherRun(means, variances, tensions, run, full)
