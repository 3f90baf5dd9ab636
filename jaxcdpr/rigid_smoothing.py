"""Smoothing on a rigid platform (issue 24): the Rauch-Tung-Striebel and fixed-lag smoothers of
the error-state filter of :mod:`jaxcdpr.rigid_observer`.

**What lives on which space.** The means are on the manifold: ``x = [twist; thetad; pose;
theta]`` ``(nx,)`` (spatial ``pose = [p; unit quaternion]``; any Euclidean entries after
``theta``, e.g. augmentations, ride along). The covariances, the gains ``G_k`` and the
transition Jacobians ``F_k`` are on the tangent space ``[twist; thetad; dp; dphi; theta]``
``(nt,)`` at the mean they belong to, ``dphi`` a world-frame rotation vector. ``x (+) delta`` is
:func:`~jaxcdpr.rigid_state.retract`, ``x (-) y``
:func:`~jaxcdpr.rigid_state.state_difference`; nothing else here knows the manifold, and the
sizes are read off the arrays. On a planar platform the tangent space is the state and
``(+)``, ``(-)`` are ``+``, ``-``: both smoothers are then the textbook ones.

**Forward pass** (:func:`rigid_forward_pass`): the filter itself
(:func:`~jaxcdpr.rigid_observer.rigid_filter_run`, with its filtered covariances), then the
prediction each row made, recomputed from its filtered moments by
:func:`~jaxcdpr.rigid_observer.rigid_transition` (the filter's own prediction: ``x_{k+1|k} =
f(x_{k|k})``, its tangent Jacobian ``F_k``, ``P_{k+1|k} = F_k P_{k|k} F_k^T + Q``), batched over
the rows: one transition per row more than the filter. An inertial observer's
(``motion="inertial"``): the strapdown's from the moments after the gyroscope's reset
(:func:`jaxcdpr.rigid_inertial.rigid_inertial_predictions`).

**Fixed interval** (:func:`rigid_rts_backward`), the manifold RTS::

    G_k     = P_{k|k} F_k^T P_{k+1|k}^-1          (Cholesky solves, smoothing.smoother_gains)
    x_{k|T} = x_{k|k} (+) G_k (x_{k+1|T} (-) x_{k+1|k})
    P_{k|T} = P_{k|k} + G_k (P_{k+1|T} - P_{k+1|k}) G_k^T

``P_{k+1|T}`` (on the tangent space at ``x_{k+1|T}``) is not transported to the one at
``x_{k+1|k}``, as the filter drops its reset Jacobian: they differ by a rotation of the size of
the smoother's correction (an encoder count over the platform size).

**Fixed lag** (:func:`rigid_fixed_lag_backward`), with the block structure of
:func:`jaxcdpr.smoothing.fixed_lag_backward` (cost per row independent of the lag). In the chart
``e = x (-) x_{k|k}`` at each filtered mean one backward step is ``e_k = G_k g_k(e_{k+1})``,
``g_k(e) = (x_{k+1|k+1} (+) e) (-) x_{k+1|k}``, which is taken affine: ``g_k(e) ~ d_k + M_k e``,
``d_k = g_k(0)`` (the filter's correction at ``k + 1``) and ``M_k`` its ``jax.jacfwd`` at ``0``
(the identity on a planar platform and on every Euclidean entry). Row ``k``'s window, the
composition of the maps ``(e, P) -> (G_k (d_k + M_k e), D_k + G_k P G_k^T)`` (``D_k = P_{k|k} -
G_k P_{k+1|k} G_k^T``) of rows ``k .. k + L - 1``, takes the filtered moments of row ``k + L``
(``e = 0``) to ``x_{k|k+L} = x_{k|k} (+) e_k`` and ``P_{k|k+L}``. Exact on a planar platform; on
a spatial one the affine ``g_k`` leaves the BCH series' term of second order in ``e``
(``|e|^2 |d| / 12``, a fraction of a nanoradian at encoder-count corrections): a lag past the
log's end equals the fixed-interval smoother to 1e-11 rad on the orientation and 6e-10 rad/s
on the velocities, through the gains (``tests/test_rigid_smoother.py``, 150 rows of the
8-cable platform turning 8 degrees).

Everything is pure JAX (``lax.scan``; ``jit``, ``vmap``, ``grad``) and the means come out with
unit quaternions (:func:`~jaxcdpr.rigid_state.retract` normalises).
:func:`jaxcdpr.smoothing.smoother_run` and :func:`jaxcdpr.log_smoothing.smooth_log` (``jaxcdpr
estimate --smooth / --lag``) hand a rigid robot here.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr.ekf import symmetrize
from jaxcdpr.filtering import FilterState, Linearisation, process_noise
from jaxcdpr.linalg import small_matmul
from jaxcdpr.measurements import SensorReadings
from jaxcdpr.options import ObserverOptions, ObserverParams
from jaxcdpr.platform_sensors import stack_platform_readings
from jaxcdpr.rigid_observer import (
    retract,
    rigid_filter_run,
    rigid_transition,
    state_difference,
    with_carries,
)
from jaxcdpr.robot import Robot
from jaxcdpr.smoothing import SmootherRun, lag_windows, rts_backward, smoother_gains

__all__ = [
    "rigid_forward_pass",
    "rigid_rts_backward",
    "rigid_fixed_lag_backward",
    "rigid_smoothed_tensions",
    "rigid_smoother_run",
]


def rigid_forward_pass(
    robot: Robot,
    opts: ObserverOptions,
    params: ObserverParams,
    state: FilterState,
    thetas: Array,
    taus: Array,
    *,
    sensors: SensorReadings | None = None,
    checkpoint: bool = False,
    dts: Array | None = None,
):
    """The rigid filter over a run and what a smoother needs of each row:
    ``(state, run, linearisation)``.

    ``state`` and ``run`` are those of :func:`~jaxcdpr.rigid_observer.rigid_filter_run` (the
    run without covariances); ``linearisation`` a :class:`~jaxcdpr.filtering.Linearisation`
    with ``filtered_mean (T, nx)`` on the manifold, ``filtered_cov (T, nt, nt)``,
    ``predicted_mean (T, nx)`` (``x_{k+1|k}``), ``predicted_cov (T, nt, nt)`` and, as
    ``accel_jacobian``, the dense tangent Jacobians ``F_k (T, nt, nt)`` of the predictions.
    Arguments as :func:`~jaxcdpr.rigid_observer.rigid_filter_run`. With
    ``motion="inertial"`` the predictions are the strapdown's from the filtered moments after
    the gyroscope's reset (:func:`jaxcdpr.rigid_inertial.rigid_inertial_predictions`).
    """
    start = with_carries(robot, opts, state)
    state, run = rigid_filter_run(robot, opts, params, start, thetas, taus, checkpoint=checkpoint,
                                  covariances=True, dts=dts, sensors=sensors)  # fmt: skip
    dtype = params.R.dtype
    taus = jnp.asarray(taus, dtype)
    if opts.motion == "inertial":
        from jaxcdpr.rigid_inertial import rigid_inertial_predictions

        ys = stack_platform_readings(robot, opts, sensors, dtype, batch=taus.shape[:1])
        dts = None if dts is None else jnp.asarray(dts, dtype)
        mean, cov, F = rigid_inertial_predictions(
            robot, opts, params, start.accel, run.means, run.covariances, ys, dts
        )
        lin = Linearisation(run.means, run.covariances, mean, cov, F)
        return state, run._replace(covariances=None), lin

    def predict(x, cov, tau, dt):
        mean, F, _ = rigid_transition(robot, opts, params, x, tau, dt)
        cov = symmetrize(small_matmul(small_matmul(F, cov), F.T) + process_noise(params, dt))
        return mean, cov, F

    rows = (run.means, run.covariances, taus)
    if dts is None:
        mean, cov, F = jax.vmap(lambda x, c, tau: predict(x, c, tau, None))(*rows)
    else:
        mean, cov, F = jax.vmap(predict)(*rows, jnp.asarray(dts, dtype))
    lin = Linearisation(run.means, run.covariances, mean, cov, F)
    return state, run._replace(covariances=None), lin


def rigid_rts_backward(
    robot: Robot,
    filtered_mean: Array,
    filtered_cov: Array,
    predicted_mean: Array,
    predicted_cov: Array,
    F: Array,
    terminal: tuple[Array, Array] | None = None,
    *,
    covariances: bool = False,
) -> tuple[Array, Array, tuple[Array, Array]]:
    """The manifold Rauch-Tung-Striebel backward pass over stored filter moments (module
    docstring): ``x_{k|T} = x_{k|k} (+) G_k (x_{k+1|T} (-) x_{k+1|k})``.

    Args:
      filtered_mean, predicted_mean: ``(T, nx)`` on the manifold, ``x_{k|k}`` and ``x_{k+1|k}``.
      filtered_cov, predicted_cov, F: ``(T, nt, nt)`` on the tangent space, ``P_{k|k}``,
        ``P_{k+1|k}`` and the prediction's tangent Jacobian ``F_k``
        (:func:`rigid_forward_pass`).
      terminal: the smoothed ``(x (nx,), P (nt, nt))`` of the sample after the last (a chunk
        of a longer run); ``None``: the last row's own prediction (its smoothed moments are
        then its filtered ones, the quaternion renormalised).
      covariances: return the full ``(T, nt, nt)`` smoothed covariances instead of diagonals.

    Returns:
      ``(means (T, nx), variances (T, nt) or covariances, (x_{0|T}, P_{0|T}))``, the means with
      unit quaternions; the last item is the terminal of the chunk before this one.
    """
    return rts_backward(
        filtered_mean,
        filtered_cov,
        predicted_mean,
        predicted_cov,
        F,
        terminal,
        covariances=covariances,
        plus=lambda x, delta: retract(robot, x, delta),
        minus=lambda x, y: state_difference(robot, x, y),
    )


class _TangentMap(NamedTuple):
    # (e, P) -> (c + J e, D + G P G^T): a backward step in the chart at the filtered means,
    # stacked over leading axes.
    J: Array
    c: Array
    G: Array
    D: Array


def _compose(outer: _TangentMap, inner: _TangentMap) -> _TangentMap:
    """``outer o inner`` (``inner`` applied first)."""
    c = outer.c + jnp.einsum("...ij,...j->...i", outer.J, inner.c)
    D = outer.D + outer.G @ inner.D @ jnp.swapaxes(outer.G, -1, -2)
    return _TangentMap(outer.J @ inner.J, c, outer.G @ inner.G, D)


def _steps(robot, filtered_mean, filtered_cov, predicted_mean, predicted_cov, gains):
    """The backward steps of rows ``0 .. T-2`` as :class:`_TangentMap` (row ``T-1``: anything
    finite, replaced by the identity)."""
    nt = filtered_cov.shape[-1]
    zero = jnp.zeros((nt,), filtered_mean.dtype)
    after = jnp.concatenate([filtered_mean[1:], filtered_mean[-1:]])  # x_{k+1|k+1}

    def chart(x_next, x_pred):  # g(e) = (x_next (+) e) (-) x_pred: g(0) and dg/de at 0
        def g(e):
            return state_difference(robot, retract(robot, x_next, e), x_pred)

        return g(zero), jax.jacfwd(g)(zero)

    d, M = jax.vmap(chart)(after, predicted_mean)
    c = jnp.einsum("kij,kj->ki", gains, d)
    D = filtered_cov - gains @ predicted_cov @ jnp.swapaxes(gains, -1, -2)
    return _TangentMap(gains @ M, c, gains, D)


def rigid_fixed_lag_backward(
    robot: Robot,
    filtered_mean: Array,
    filtered_cov: Array,
    predicted_mean: Array,
    predicted_cov: Array,
    F: Array,
    lag: int,
) -> tuple[Array, Array]:
    """Fixed-lag smoothed means ``x_{k|k+L}`` ``(T, nx)`` (unit quaternions) and tangent
    variances ``diag P_{k|k+L}`` ``(T, nt)`` over stored filter moments.

    Row ``k`` uses the readings up to row ``min(k + L, T - 1)``: the composed backward steps of
    the module docstring from the filtered moments of that row (``L = 0``: the filter; ``L >=
    T - 1``: :func:`rigid_rts_backward`, exactly on a planar platform, to the second-order
    term of the chart on a spatial one). Blocks of ``L`` rows as
    :func:`jaxcdpr.smoothing.fixed_lag_backward`: cost per row independent of ``L``, memory
    ``O(T nt^2)``.

    Args: as :func:`rigid_rts_backward`; ``lag``: ``L`` in samples (static, ``>= 0``).
    """
    lag = int(lag)
    if lag < 0:
        raise ValueError(f"lag: expected a number of samples >= 0, got {lag}")
    T, nt = filtered_mean.shape[0], filtered_cov.shape[-1]
    if lag == 0:
        return filtered_mean, jnp.diagonal(filtered_cov, axis1=-2, axis2=-1)
    gains = smoother_gains(filtered_cov, predicted_cov, F)
    steps = _steps(robot, filtered_mean, filtered_cov, predicted_mean, predicted_cov, gains)
    eye = jnp.eye(nt, dtype=filtered_cov.dtype)
    zeros = jnp.zeros((nt, nt), filtered_cov.dtype)
    ident = _TangentMap(eye, jnp.zeros((nt,), eye.dtype), eye, zeros)
    window = lag_windows(steps, ident, _compose, lag)
    base = jnp.minimum(jnp.arange(T) + lag, T - 1)
    pb = filtered_cov[base]
    # the window's start is the filtered mean of its base row: e = 0 there, so e_k = c
    means = jax.vmap(lambda x, e: retract(robot, x, e))(filtered_mean, window.c)
    covs = window.D + window.G @ pb @ jnp.swapaxes(window.G, -1, -2)
    return means, jnp.diagonal(covs, axis1=-2, axis2=-1)


def rigid_smoothed_tensions(
    robot: Robot, opts: ObserverOptions, params: ObserverParams, means: Array, taus: Array
) -> Array:
    """The model's cable tensions ``(T, n)``, N, at the smoothed means ``(T, nx)`` under
    ``taus (T, n)`` (those of :func:`~jaxcdpr.rigid_observer.rigid_transition`; its Jacobian
    is not used, and under ``jit`` not computed); an inertial observer's
    (``opts.motion``) from the smoothed twists' differences
    (:func:`jaxcdpr.rigid_inertial.rigid_inertial_smoothed_tensions`, at ``params.dt``)."""
    if opts.motion == "inertial":
        from jaxcdpr.rigid_inertial import rigid_inertial_smoothed_tensions

        return rigid_inertial_smoothed_tensions(robot, means, taus, params.dt)

    def one(x, tau):
        return rigid_transition(robot, opts, params, x, tau)[2]

    return jax.vmap(one)(means, jnp.asarray(taus, means.dtype))


def rigid_smoother_run(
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
    """:func:`jaxcdpr.smoothing.smoother_run` on a rigid platform (it comes here): the
    fixed-interval smoother :func:`rigid_rts_backward` or, with ``lag``, the fixed-lag one
    :func:`rigid_fixed_lag_backward`, after :func:`rigid_forward_pass`.

    Arguments as :func:`jaxcdpr.smoothing.smoother_run` (``state`` from
    :func:`jaxcdpr.filter_init`, ``terminal`` ``(x (nx,), P (nt, nt))``). Returns a
    :class:`~jaxcdpr.smoothing.SmootherRun`: ``means (T, nx)`` on the manifold (unit
    quaternions), ``variances (T, nt)`` and ``covariances (T, nt, nt)`` on the tangent space,
    the tensions at the smoothed means, and the filter's run (``filtered``, without
    covariances).
    """
    taus = jnp.asarray(taus, params.R.dtype)
    _, run, lin = rigid_forward_pass(robot, opts, params, state, thetas, taus, sensors=sensors,
                                     dts=dts)  # fmt: skip
    full = None
    if lag is None:
        means, second, _ = rigid_rts_backward(robot, *lin, terminal, covariances=covariances)
        if covariances:
            full, variances = second, jnp.diagonal(second, axis1=-2, axis2=-1)
        else:
            variances = second
    else:
        if covariances or terminal is not None:
            raise ValueError("smoother_run: covariances and terminal are for lag=None only")
        means, variances = rigid_fixed_lag_backward(robot, *lin, lag)
    tensions = rigid_smoothed_tensions(robot, opts, params, means, taus)
    return SmootherRun(means, variances, tensions, run, full)
