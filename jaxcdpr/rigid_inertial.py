"""Inertial prediction on a rigid platform: a strapdown from the accelerometer and gyroscope.

With ``ObserverOptions(motion="inertial")`` on a rigid robot the error-state filter of
:mod:`jaxcdpr.rigid_observer` predicts the pose and the twist from the platform's inertial
sensors instead of the formulation under the torques (``docs/rigid-observers.md``, "Inertial
motion"), as :mod:`jaxcdpr.inertial` does on a point mass. The mean gains the biases,
``x = [twist; thetad; pose; theta; b_a (d); b_g (3, planar 1)]`` (tangent ``[twist; thetad;
dp; dphi; theta; b_a; b_g]``, the biases Euclidean), and with ``f`` the accelerometer's
body-frame specific force and ``w_b`` the gyroscope's body rate, each carried to mid-interval
as the point mass's reading (:func:`jaxcdpr.inertial.accel_input`)::

    w       = R_k (w_b - b_g)                          (world frame)
    R_k+1   = exp(w dt) R_k                            (exact for a constant body rate)
    a       = R_k+1/2 (f - b_a) + g                    (R at mid-interval, exp(w dt / 2) R_k)
    pd_k+1  = pd_k + a dt,   p_k+1 = p_k + pd_k dt + a dt^2 / 2
    w_k+1   = R_k+1 (2 w_b,k - w_b,k-1 - b_g)          (the body rate extrapolated to t_k+1)
    theta, thetad = the cables of the predicted pose and twist (rigid_lift)
    b_k+1   = b_k                                       (random walks)

so velocity and angular velocity no longer depend on the mass, the inertia, friction or the
torques. The encoders (and a pose tracker) then correct it as in the dynamic observer.

**The angular velocity is what the gyroscope says.** Nothing in the prediction reads the
state's ``w``: it is an output. On a row with a gyroscope sample, after the encoders' update,
``w`` is set to ``R (w_b - b_g)`` of that very reading (and ``thetad`` to the cables' speeds
at the new twist), the covariance carried through that map by its tangent Jacobian and the
reading's noise (:func:`gyro_reset`): no lag and the gyroscope's own noise, where the
prediction's extrapolation (the value between samples of a slower gyroscope) has ``sqrt(5)``
times it.

**First samples.** Before a sensor's first sample the platform is taken at rest (no
acceleration, no rotation). Its first sample updates its bias as at rest (``pdd = 0, w =
0``: the accelerometer reads ``b_a - R^T g``, the gyroscope ``b_g``, with their noise): the
filter starts at rest, as :func:`jaxcdpr.estimation.estimate_log` assumes.

``F`` is one ``jax.jacfwd`` on the tangent (as
:func:`jaxcdpr.rigid_observer.rigid_transition` takes it for a formulation without an analytic
Jacobian); ``Q`` and ``P0`` come from the sensors' noises (:func:`rigid_inertial_params`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr import platform_sensors as ps
from jaxcdpr import platforms as pf
from jaxcdpr.ekf import symmetrize, update_linearized
from jaxcdpr.filtering import Estimate, FilterState, process_noise
from jaxcdpr.formulations import cable_tensions
from jaxcdpr.inertial import BIAS_DRIFT_TIME, BIAS_PRIOR_SD, accel_input
from jaxcdpr.linalg import small_matmul as _matmul
from jaxcdpr.measurements import sensor_variances
from jaxcdpr.options import ObserverOptions, ObserverParams, sensor_sizes
from jaxcdpr.rigid_defaults import rigid_default_params, rigid_process_noise
from jaxcdpr.rigid_state import retract, state_difference
from jaxcdpr.robot import Robot

__all__ = [
    "GYRO_BIAS_PRIOR_SD",
    "TRACKERS",
    "bias_size",
    "check_rigid_inertial",
    "inertial_inputs",
    "strapdown",
    "rigid_inertial_transition",
    "gyro_reset",
    "rigid_inertial_params",
    "rigid_inertial_tensions",
    "rigid_inertial_step",
    "rigid_inertial_predictions",
]

#: Prior sd of each axis's gyroscope bias, rad/s: 0.05 rad/s (about 3 deg/s), the zero-rate
#: offset a consumer MEMS gyroscope's datasheet gives (typically +-1 to +-5 deg/s). The first
#: sample, at rest, narrows it to the sensor's noise; it drifts by this over
#: :data:`jaxcdpr.inertial.BIAS_DRIFT_TIME`.
GYRO_BIAS_PRIOR_SD = 0.05
#: The platform sensors an inertial observer still fuses as measurements (model-free).
TRACKERS = ("position", "orientation")


def bias_size(robot: Robot) -> int:
    """Entries of the biases at the end of a rigid inertial mean: ``d`` accelerometer axes and
    the rotational ones of the gyroscope (3 spatial, 1 planar)."""
    return robot.d + robot.twist_size - robot.d


def check_rigid_inertial(robot: Robot, opts: ObserverOptions) -> None:
    """Raise ValueError unless ``opts`` has both inertial sensors (the strapdown needs the
    gyroscope as well as the accelerometer on a rigid platform)."""
    missing = [s for s in ("acceleration", "gyroscope") if s not in opts.sensors]
    if missing:
        raise ValueError(
            f"motion='inertial' on a rigid platform: needs the accelerometer and the gyroscope "
            f"in ObserverOptions.sensors (missing {missing}; got {opts.sensors}; "
            f"jaxcdpr.rigid_inertial)"
        )


def _split(robot: Robot, x: Array) -> tuple[Array, Array, Array, Array]:
    # (twist, pose, b_a, b_g) of a rigid inertial mean
    nv, nc, d = robot.num_velocities, robot.num_coordinates, robot.d
    return (
        x[: robot.twist_size],
        x[nv : nv + robot.pose_size],
        x[nv + nc : nv + nc + d],
        x[nv + nc + d :],
    )


def _rotate(robot: Robot, pose: Array, v: Array) -> Array:
    # a body-frame rate to the world frame (planar: the same scalar)
    return pf.pose_rotation(robot, pose) @ v if robot.d == 3 else v


def inertial_inputs(carry: Array, reading: Array) -> tuple[Array, Array, Array]:
    """The strapdown's inputs over ``[t_k, t_{k+1}]`` from the stacked reading ``[f; w_b]``.

    Args:
      carry: ``(2, d + nr)`` as :func:`jaxcdpr.inertial.accel_input`'s (the last samples held,
        the previous row's), NaN before the first; reading: ``(d + nr,)`` this row's.

    Returns:
      ``(u, end, carry)``: ``u`` the readings carried to mid-interval (``a + (a - a_prev) /
      2``), ``end`` carried to ``t_{k+1}`` (``2 a - a_prev``; ``u`` itself where this row or
      the previous one has no sample), the new carry.
    """
    u, new = accel_input(carry, reading)
    return u, 2.0 * u - jnp.where(jnp.isfinite(reading), reading, u), new


def strapdown(robot: Robot, x: Array, u: Array, end: Array, dt) -> Array:
    """The predicted mean ``x_{k+1}`` (the module's equations), ``(nx,)``.

    Args:
      x: ``(nx,)`` ``[twist; thetad; pose; theta; b_a; b_g]``; u, end: ``(d + nr,)`` from
        :func:`inertial_inputs` (NaN: no sample yet, at rest); dt: the interval, s.
    """
    d = robot.d
    twist, pose, b_a, b_g = _split(robot, x)
    f, wb = u[:d], u[d:]
    have_f, have_w = jnp.all(jnp.isfinite(f)), jnp.all(jnp.isfinite(wb))
    # where before arithmetic: no NaN reaches a product, or a gradient
    rate = jnp.where(have_w, jnp.where(have_w, wb, b_g) - b_g, 0.0)
    force = jnp.where(have_f, f, b_a) - b_a
    w = _rotate(robot, pose, rate)
    spin = jnp.concatenate([jnp.zeros((d,), x.dtype), w])
    half = pf.integrate_pose(robot, pose, spin, 0.5 * dt)
    turned = pf.integrate_pose(robot, pose, spin, dt)
    acc = jnp.where(have_f, pf.pose_rotation(robot, half) @ force + robot.gravity, 0.0)
    pd = twist[:d]
    p1 = pose[:d] + pd * dt + 0.5 * acc * dt * dt
    w_end = end[d:]
    have_e = jnp.all(jnp.isfinite(w_end))
    w1 = _rotate(robot, turned, jnp.where(have_e, jnp.where(have_e, w_end, b_g) - b_g, 0.0))
    pose1 = jnp.concatenate([p1, turned[d:]])
    q, qd = pf.rigid_lift(robot, pose1, jnp.concatenate([pd + acc * dt, w1]))
    return jnp.concatenate([qd, q, x[robot.num_velocities + robot.num_coordinates :]])


def _tangent_map(robot: Robot, fn, x: Array, extra: Array):
    # fn(x) and the tangent Jacobians of fn(x (+) delta, extra + e) (-) fn(x, extra)

    nt = ps.tangent_of(robot, x)
    value = fn(x, extra)
    fixed = jax.lax.stop_gradient(value)

    def moved(z):
        return state_difference(robot, fn(retract(robot, x, z[:nt]), extra + z[nt:]), fixed)

    J = jax.jacfwd(moved)(jnp.zeros((nt + extra.shape[-1],), x.dtype))
    return value, J[:, :nt], J[:, nt:]


def rigid_inertial_transition(robot: Robot, x: Array, u: Array, end: Array, dt):
    """``(x_{k+1}, F)``: :func:`strapdown` and its tangent Jacobian ``F = d (f(x (+) delta)
    (-) f(x)) / d delta`` at 0, ``(nt, nt)`` (one ``jax.jacfwd``)."""
    mean, F, _ = _tangent_map(robot, lambda z, _: strapdown(robot, z, u, end, dt), x, u[:0])
    return mean, F


def gyro_reset(robot: Robot, x: Array, cov: Array, reading: Array, R_gyro: Array):
    """The angular velocity set to what the gyroscope says, ``(x, cov)``.

    ``w = R (w_b - b_g)`` and ``thetad`` the cables' speeds at the new twist; ``cov`` carried
    as ``G P G^T + G_v R_gyro G_v^T`` with ``G`` the map's tangent Jacobian (zero on the old
    ``w``: it is forgotten) and ``G_v`` its derivative in the reading. A reading with a
    missing component changes nothing.
    """
    have = jnp.all(jnp.isfinite(reading))
    safe = jnp.where(have, reading, 0.0)

    def reset(z, wb):
        twist, pose, _, b_g = _split(robot, z)
        twist = twist.at[robot.d :].set(_rotate(robot, pose, wb - b_g))
        thetad = pf.rigid_winch_speeds(robot, pose, twist)
        return jnp.concatenate([twist, thetad, z[robot.num_velocities :]])

    value, G, Gv = _tangent_map(robot, reset, x, safe)
    moved = symmetrize(_matmul(_matmul(G, cov), G.T) + _matmul(_matmul(Gv, R_gyro), Gv.T))
    return jnp.where(have, value, x), jnp.where(have, moved, cov)


def rigid_inertial_tensions(robot: Robot, x: Array, twistdot: Array, tau: Array) -> Array:
    """The model's cable tensions at ``x`` with the platform's acceleration ``twistdot =
    [pdd; wdot]`` under ``tau``, ``(n,)``, N: the winch equation at the winch accelerations
    of the kinematics (:func:`jaxcdpr.platforms.rigid_winch_accel`), as
    :func:`jaxcdpr.inertial.inertial_tensions` on a point mass."""
    nv, nc, t = robot.num_velocities, robot.num_coordinates, robot.twist_size
    qd, q = x[:nv], x[nv : nv + nc]
    thetadd = pf.rigid_winch_accel(robot, q[: robot.pose_size], qd[:t], twistdot)
    return cable_tensions(robot, q, qd, jnp.concatenate([twistdot, thetadd]), tau)


def rigid_inertial_params(robot: Robot, opts: ObserverOptions, dt, **given) -> ObserverParams:
    """Parameters of a rigid inertial observer (:func:`jaxcdpr.default_params` comes here).

    ``R`` (encoders), the formulation's parameters and ``P0``'s base block as
    :func:`jaxcdpr.rigid_defaults.rigid_default_params` (``given``: its keywords), the
    sensors' noises without the model's error (they read no model). ``Q`` per step, with
    ``s_a^2`` the accelerometer's and ``s_g^2`` the gyroscope's variances per axis (world
    axes: exact for the equal sds of the shipped files): on ``(pd, p)`` the integrated white
    noise ``s_a^2 [[dt^2, dt^3 / 2], [dt^3 / 2, dt^4 / 4]]``; on ``dphi`` ``s_g^2 dt^2``; on
    the predicted ``w`` the extrapolated reading's ``5 s_g^2`` plus the dynamic default's
    angular random walk (a slower gyroscope's held rate); on ``thetad, theta`` the dynamic
    defaults (:func:`~jaxcdpr.rigid_defaults.rigid_process_noise`); on each bias its prior
    variance over :data:`~jaxcdpr.inertial.BIAS_DRIFT_TIME`. ``q_diag`` (on the base tangent)
    replaces the first block by its diagonal. ``P0``: the base one with the bias priors
    (``BIAS_PRIOR_SD``, :data:`GYRO_BIAS_PRIOR_SD`), or a whole one as given.
    """

    check_rigid_inertial(robot, opts)
    dtype = robot.mass.dtype
    d, nr, nv = robot.d, robot.twist_size - robot.d, robot.num_velocities
    base, nb = 2 * nv, bias_size(robot)
    P0 = given.pop("P0", None)
    whole = P0 is not None and jnp.shape(P0) == (base + nb,) * 2
    dynamic = dataclasses.replace(opts, motion="dynamic")
    params = rigid_default_params(robot, dynamic, dt, P0=None if whole else P0, **given)
    noise = sensor_variances(robot, opts, given.get("sensor_noise"), dtype)
    dt = jnp.asarray(dt, dtype)
    if given.get("q_diag") is None:
        s_a, s_g = jnp.diagonal(noise["R_acceleration"]), jnp.diagonal(noise["R_gyroscope"])
        q = jnp.diag(rigid_process_noise(robot, dt))
        v, w = jnp.arange(d), d + jnp.arange(nr)
        p, phi = nv + v, nv + w
        q = q.at[v, v].set(s_a * dt**2).at[p, p].set(s_a * dt**4 / 4.0)
        q = q.at[v, p].set(s_a * dt**3 / 2.0).at[p, v].set(s_a * dt**3 / 2.0)
        q = q.at[w, w].add(5.0 * s_g).at[phi, phi].set(s_g * dt**2)
    else:
        q = params.Q
    prior = jnp.concatenate(
        [jnp.full((d,), BIAS_PRIOR_SD**2), jnp.full((nr,), GYRO_BIAS_PRIOR_SD**2)]
    )
    prior = prior.astype(dtype)
    Q = jax.scipy.linalg.block_diag(q, jnp.diag(prior * dt / BIAS_DRIFT_TIME))
    P0 = (
        jnp.asarray(P0, dtype) if whole else jax.scipy.linalg.block_diag(params.P0, jnp.diag(prior))
    )
    return dataclasses.replace(params, Q=Q, P0=P0, **noise)


def _rest_update(robot: Robot, params: ObserverParams, x: Array, cov: Array, y: Array, first):
    """The biases' update on each inertial sensor's first sample, as at rest: the
    accelerometer reads ``b_a - R^T g``, the gyroscope ``b_g``."""

    nt = cov.shape[-1]

    def h(delta):
        _, pose, b_a, b_g = _split(robot, retract(robot, x, delta))
        return jnp.concatenate([b_a - pf.pose_rotation(robot, pose).T @ robot.gravity, b_g])

    zero = jnp.zeros((nt,), x.dtype)
    value, H = h(zero), jax.jacfwd(h)(zero)
    noise = jax.scipy.linalg.block_diag(params.R_acceleration, params.R_gyroscope)
    y = jnp.where(first, y, jnp.nan)
    up = update_linearized(zero, cov, y, value, H, noise)
    return retract(robot, x, up.mean), up


def _inertial_reading(robot: Robot, opts: ObserverOptions, y: Array):
    # ([f; w_b], the trackers' stacked readings, their options) from the stacked row
    sizes, parts, start = ps.reading_sizes(robot), {}, 0
    for name in opts.sensors:
        parts[name] = y[start : start + sizes[name]]
        start += sizes[name]
    trackers = tuple(s for s in opts.sensors if s in TRACKERS)
    sub = dataclasses.replace(opts, sensors=trackers, motion="dynamic")
    track = jnp.concatenate([parts[s] for s in trackers]) if trackers else None
    return jnp.concatenate([parts["acceleration"], parts["gyroscope"]]), track, sub, parts


def rigid_inertial_step(robot, opts, params, state: FilterState, theta, tau, y, dt=None):
    """One step of the rigid inertial observer on validated inputs, ``(state, estimate,
    covariance)`` as :func:`jaxcdpr.rigid_observer.rigid_step_with_covariance`.

    On each inertial sensor's first sample its bias's rest update; the encoders' update
    (:func:`~jaxcdpr.rigid_observer.rigid_update`) and a pose tracker's
    (:func:`~jaxcdpr.rigid_observer.rigid_sensor_update`); :func:`gyro_reset`; the estimate;
    then :func:`rigid_inertial_transition` over ``dt`` (``None``: ``params.dt``), ``Q`` scaled
    with it. ``Estimate.tensions``: :func:`rigid_inertial_tensions` with the coming interval's
    ``pdd`` and ``wdot = (w_{k+1} - w_k) / dt``. ``Estimate.used``: the encoders, then per
    sensor component in canonical order (the inertial ones: whether the row has the sample).
    """
    from jaxcdpr.rigid_observer import rigid_sensor_update, rigid_update

    reading, track, sub, parts = _inertial_reading(robot, opts, y)
    first = jnp.isnan(state.accel[0]) & jnp.isfinite(reading)
    x, rest = _rest_update(robot, params, state.mean, state.covariance, reading, first)
    x, up = rigid_update(robot, opts, params, x, rest.covariance, theta, dt)
    nis, ll, cov = up.nis + rest.nis, up.log_likelihood + rest.log_likelihood, up.covariance
    seen = {s: jnp.isfinite(parts[s]).astype(cov.dtype) for s in ("acceleration", "gyroscope")}
    if track is not None:
        u_prev = (
            tau if state.torque is None else jnp.where(jnp.isnan(state.torque), tau, state.torque)
        )
        x, ups = rigid_sensor_update(robot, sub, params, x, cov, track, u_prev)
        cov, nis, ll = ups.covariance, nis + ups.nis, ll + ups.log_likelihood
        start, sizes = 0, sensor_sizes(robot)
        for s in sub.sensors:
            seen[s] = ups.used[start : start + sizes[s]]
            start += sizes[s]
    x, cov = gyro_reset(robot, x, cov, parts["gyroscope"], params.R_gyroscope)
    u, end, carry = inertial_inputs(state.accel, reading)
    step = params.dt if dt is None else dt
    mean, F = rigid_inertial_transition(robot, x, u, end, step)
    t = robot.twist_size
    twistdot = (mean[:t] - x[:t]) / step  # pdd of the interval exactly: pd_k+1 = pd_k + a dt
    tensions = rigid_inertial_tensions(robot, x, twistdot, tau)
    nxt = symmetrize(_matmul(_matmul(F, cov), F.T) + process_noise(params, dt))
    used = jnp.concatenate([up.used, *(seen[s] for s in opts.sensors)])
    est = Estimate(x, jnp.diagonal(cov), nis, tensions, ll, used)
    torque = tau if state.torque is not None else None
    return FilterState(mean, nxt, torque, carry, state.rejected), est, cov


def rigid_inertial_predictions(
    robot: Robot,
    opts: ObserverOptions,
    params: ObserverParams,
    accel: Array,
    means: Array,
    covariances: Array,
    ys: Array,
    dts: Array | None = None,
) -> tuple[Array, Array, Array]:
    """Each row's prediction, recomputed from a run's filtered moments (what a smoother needs):
    ``(predicted_mean (T, nx), predicted_cov (T, nt, nt), F (T, nt, nt))``.

    The filtered moments of :func:`rigid_inertial_step` are those after :func:`gyro_reset`
    (the reset is part of the row's update), so ``x_{k+1|k} =`` :func:`strapdown` of them
    with the row's inertial inputs, which a scan of :func:`inertial_inputs` over the stacked
    readings ``ys (T, ...)`` rebuilds from the run's first carry ``accel`` (the
    ``FilterState.accel`` it started with); ``P_{k+1|k} = F P_{k|k} F^T + Q``. ``dts``: the
    rows' intervals (``None``: ``params.dt``).
    """
    readings = jax.vmap(lambda y: _inertial_reading(robot, opts, y)[0])(ys)

    def inputs(carry, reading):
        u, end, carry = inertial_inputs(carry, reading)
        return carry, (u, end)

    _, (us, ends) = jax.lax.scan(inputs, accel, readings)

    def predict(x, cov, u, end, dt):
        mean, F = rigid_inertial_transition(robot, x, u, end, params.dt if dt is None else dt)
        return mean, symmetrize(_matmul(_matmul(F, cov), F.T) + process_noise(params, dt)), F

    if dts is None:
        return jax.vmap(lambda *a: predict(*a, None))(means, covariances, us, ends)
    return jax.vmap(predict)(means, covariances, us, ends, dts)


def rigid_inertial_smoothed_tensions(
    robot: Robot, means: Array, taus: Array, dt, dts: Array | None = None
) -> Array:
    """The cable tensions ``(T, n)``, N, at smoothed means ``(T, nx)`` of an inertial run:
    :func:`rigid_inertial_tensions` with the twist's rate from the differences of the
    smoothed twists over the rows' intervals (``dts``, else ``dt``; the last row's that of
    the row before, as :func:`jaxcdpr.smoothing.smoothed_tensions` on a point mass)."""
    twist = means[:, : robot.twist_size]
    step = dt if dts is None else jnp.asarray(dts, means.dtype)[:, None]
    rate = jnp.diff(twist, axis=0, append=twist[-1:]) / step
    rate = rate.at[-1].set(rate[-2]) if twist.shape[0] > 1 else rate
    tensions = jax.vmap(lambda x, a, tau: rigid_inertial_tensions(robot, x, a, tau))
    return tensions(means, rate, jnp.asarray(taus, means.dtype))
