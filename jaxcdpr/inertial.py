"""Inertial prediction: the accelerometer drives the motion model (point-mass robots).

With ``ObserverOptions(motion="inertial")`` the observer predicts position and velocity from the
accelerometer's specific force instead of the formulation under the torques, as inertial
navigation does (``docs/inertial.md``)::

    u_k     = a_k + (a_k - a_{k-1}) / 2          (the reading carried to mid-interval)
    pd_k+1  = pd_k + (u_k - b_k + g) dt
    p_k+1   = p_k + pd_k dt + (u_k - b_k + g) dt^2 / 2
    b_k+1   = b_k                                 (a random walk per axis)
    theta_k+1, thetad_k+1 = the inverse kinematics of p_k+1, pd_k+1

so velocity no longer depends on the masses, friction or torques. The state keeps the
observer's layout ``x = [pd; thetad; p; theta; b]`` (the redundant coordinates, then ``d``
accelerometer biases): the winch angles and speeds follow the kinematics of the predicted
``p, pd`` (plus the small process noise of ``default_process_noise`` on them, which keeps the
covariance regular), so the encoders, a selection of the state as in the dynamic observer,
measure ``theta(p)`` and correct position, velocity and bias through the covariance.

The accelerometer is the model's input, not a measurement: ``a_k`` is the row's sample (read
at ``t_k``); a row without one predicts with the last sample held (no extrapolation across a
gap); before the first sample the robot is taken at rest. The first sample also updates the
bias as at rest (``pdd = 0``: the reading is ``b - g``, with the sensor's noise): the filter
starts at rest, as :func:`jaxcdpr.estimation.estimate_log` assumes.

The transition takes the interval ``dt`` as an explicit argument (:func:`inertial_transition`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr.ekf import predict_covariance, update_selection
from jaxcdpr.formulations import cable_tensions
from jaxcdpr.kinematics import inverse_kinematics
from jaxcdpr.options import ObserverOptions, ObserverParams, default_process_noise
from jaxcdpr.robot import Robot

__all__ = [
    "BIAS_PRIOR_SD",
    "BIAS_DRIFT_TIME",
    "bias_names",
    "accel_input",
    "inertial_transition",
    "inertial_noise",
    "inertial_tensions",
    "inertial_step",
]

#: Prior sd of each axis's accelerometer bias, m/s^2: 0.2 m/s^2 (about 20 mg), the zero-g
#: offset a consumer MEMS accelerometer's datasheet gives (typically +-20 to +-60 mg over
#: temperature and mounting). The first sample, at rest, narrows it to the sensor's noise.
BIAS_PRIOR_SD = 0.2
#: The time over which the bias may drift by its prior sd (a random walk), s: 1000 s, a
#: datasheet's bias instability of a few mg over a run.
BIAS_DRIFT_TIME = 1000.0


def bias_names(robot: Robot) -> tuple[str, ...]:
    """Names of the bias entries at the end of an inertial state: ``accel_bias_x ..``
    (m/s^2); a rigid platform's then ``gyro_bias_x ..`` (rad/s; planar ``gyro_bias_z``,
    :mod:`jaxcdpr.rigid_inertial`)."""
    names = tuple(f"accel_bias_{a}" for a in "xyz"[: robot.d])
    if robot.rigid:
        names += tuple(f"gyro_bias_{a}" for a in ("xyz" if robot.d == 3 else "z"))
    return names


def accel_input(carry: Array, a: Array) -> tuple[Array, Array]:
    """The accelerometer input over ``[t_k, t_{k+1}]`` and the new carry.

    Args:
      carry: ``(2, d)`` the last sample (held) and the previous row's sample (NaN if none),
        m/s^2; NaN rows before the first sample.
      a: ``(d,)`` this row's reading (NaN components: no sample), m/s^2.

    Returns:
      ``(u, carry)``: ``u = a + (a - a_prev) / 2`` (the reading carried half a sample on:
      the mean acceleration of the interval, as the reading at ``t_k`` closes the previous
      interval) when both rows have a sample, ``a`` when only this one has, the held sample
      when this row has none; NaN where there was no sample yet.
    """
    held, prev = carry[0], carry[1]
    have = jnp.isfinite(a)
    both = have & jnp.isfinite(prev)
    u = jnp.where(both, a + 0.5 * (a - jnp.where(both, prev, 0.0)), jnp.where(have, a, held))
    new = jnp.stack([jnp.where(have, a, held), jnp.where(have, a, jnp.nan)])
    return u, new


def _kinematic_rates(robot: Robot, p: Array, pd: Array) -> tuple[Array, Array]:
    # theta(p) and thetad = (d theta / dp) pd
    return jax.jvp(lambda p_: inverse_kinematics(robot, p_), (p,), (pd,))


def inertial_transition(robot: Robot, x: Array, u: Array, dt) -> tuple[Array, Array]:
    """One inertial step from ``x = [pd; thetad; p; theta; b]`` and its Jacobian.

    Args:
      x: ``(2 (d + n) + d,)`` the state (m/s, rad/s, m, rad, m/s^2).
      u: ``(d,)`` the accelerometer input (specific force, :func:`accel_input`), m/s^2; NaN:
        no sample yet (the robot is taken at rest over the step).
      dt: the interval to the next row, s (explicit: per-row intervals need no change).

    Returns:
      ``(x_next, F)``: ``F = d x_next / d x``, ``(nx, nx)``, analytic (equal to
      ``jax.jacfwd`` to rounding, ``tests/test_inertial.py``): with ``u_i`` the unit vector
      from exit point ``i`` to the mass, ``L_i`` the cable length, ``d theta_i / dp =
      u_i^T / r_i`` and ``d thetad_i / dp = (pd - u_i (u_i . pd))^T / (L_i r_i)``.
    """
    d, k = robot.d, robot.num_coordinates
    nx = x.shape[-1]
    dtype = x.dtype
    pd, p, b = x[:d], x[k : k + d], x[2 * k :]
    have = jnp.isfinite(u)
    acc = jnp.where(have, u - b + robot.gravity, 0.0)
    pd1 = pd + acc * dt
    p1 = p + pd * dt + 0.5 * acc * dt * dt
    theta1, thetad1 = _kinematic_rates(robot, p1, pd1)
    mean = jnp.concatenate([pd1, thetad1, p1, theta1, b])
    # rows of d pd1 / dx and d p1 / dx, (d, nx)
    eye = jnp.eye(d, dtype=dtype)
    zeros_n = jnp.zeros((d, robot.n), dtype)
    db = -jnp.where(have, 1.0, 0.0)[:, None] * eye
    dpd1 = jnp.concatenate([eye, zeros_n, jnp.zeros((d, d), dtype), zeros_n, db * dt], axis=1)
    dp1 = jnp.concatenate([eye * dt, zeros_n, eye, zeros_n, db * (0.5 * dt * dt)], axis=1)
    v = p1[None, :] - robot.exit_points  # (n, d)
    length = jnp.linalg.norm(v, axis=-1)
    unit = v / length[:, None]
    r = robot.winch_radius[:, None]
    j_p = unit / r  # d theta / dp, (n, d)
    j_v = (pd1[None, :] - unit * (unit @ pd1)[:, None]) / (length[:, None] * r)
    dtheta1 = j_p @ dp1
    dthetad1 = j_p @ dpd1 + j_v @ dp1
    m = nx - 2 * k
    rest = jnp.concatenate([jnp.zeros((m, 2 * k), dtype), jnp.eye(m, dtype=dtype)], axis=1)
    F = jnp.concatenate([dpd1, dthetad1, dp1, dtheta1, rest], axis=0)
    return mean, F


def inertial_noise(robot: Robot, dt, R_acceleration: Array, q_diag=None, P0=None):
    """``Q`` and ``P0`` of an inertial observer, ``(nx, nx)`` each.

    ``Q``: per axis the accelerometer's white noise ``s^2`` (``R_acceleration``'s diagonal)
    integrated over the step, ``s^2 [[dt^2, dt^3 / 2], [dt^3 / 2, dt^4 / 4]]`` on ``(pd, p)``
    (the textbook discrete white-noise-acceleration model); on ``thetad, theta`` the small
    entries of :func:`~jaxcdpr.options.default_process_noise` (the kinematics hold to them);
    on each bias ``BIAS_PRIOR_SD^2 dt / BIAS_DRIFT_TIME``. ``q_diag`` (on ``[qd; q]``) replaces
    the first block by its diagonal.

    ``P0``: the given ``(2 (d + n),)``-square one (default
    :func:`~jaxcdpr.options.initial_covariance`) with ``BIAS_PRIOR_SD^2`` per bias, or a
    whole ``(nx, nx)`` one as given.
    """
    from jaxcdpr.options import initial_covariance

    dtype = robot.mass.dtype
    dt = jnp.asarray(dt, dtype)
    d, k = robot.d, robot.num_coordinates
    base = 2 * k
    if q_diag is None:
        s2 = jnp.diagonal(R_acceleration)
        q = jnp.diag(default_process_noise(robot, dt))
        i, j = jnp.arange(d), k + jnp.arange(d)
        q = q.at[i, i].set(s2 * dt**2).at[j, j].set(s2 * dt**4 / 4.0)
        q = q.at[i, j].set(s2 * dt**3 / 2.0).at[j, i].set(s2 * dt**3 / 2.0)
    else:
        q = jnp.diag(jnp.asarray(q_diag, dtype))
    bias_q = jnp.full((d,), BIAS_PRIOR_SD**2, dtype) * dt / BIAS_DRIFT_TIME
    Q = jax.scipy.linalg.block_diag(q, jnp.diag(bias_q))
    P0 = initial_covariance(robot) if P0 is None else jnp.asarray(P0, dtype)
    if P0.shape == (base, base):
        P0 = jax.scipy.linalg.block_diag(P0, jnp.eye(d, dtype=dtype) * BIAS_PRIOR_SD**2)
    return Q, P0


def inertial_tensions(robot: Robot, x: Array, pdd: Array, tau: Array) -> Array:
    """The robot model's cable tensions at the inertial state ``x`` with the estimated
    end-effector acceleration ``pdd`` (m/s^2) under the torques ``tau`` (N m), ``(n,)``, N.

    The winch equation (:func:`jaxcdpr.formulations.cable_tensions`) with the winch
    accelerations of the kinematics, ``thetadd = (d theta/dp) pdd + (d^2 theta/dp^2)[pd, pd]``:
    ``T_i`` from ``tau_i``, the motor inertia and the model's friction at the winch speed.
    """
    d, k = robot.d, robot.num_coordinates
    pd, p = x[:d], x[k : k + d]

    _, thetadd = jax.jvp(lambda p_, pd_: _kinematic_rates(robot, p_, pd_)[1], (p, pd), (pd, pdd))
    q = x[k : 2 * k]
    qd = x[:k]
    return cable_tensions(robot, q, qd, jnp.concatenate([pdd, thetadd]), tau)


def inertial_step(
    robot: Robot, opts: ObserverOptions, params: ObserverParams, state, theta, tau, y, dt=None
):
    """The filter step of ``motion="inertial"`` (called by :func:`jaxcdpr.filtering.filter_step`
    and the runs; same inputs and outputs as the dynamic step).

    Update with the encoders (and the tracker), gated as the dynamic observer's
    (:func:`jaxcdpr.updates.encoder_update`: the prior here comes from the accelerometer,
    not from the model); on the first accelerometer sample the rest update of the bias; then
    predict with :func:`inertial_transition` over ``dt`` (this row's interval to the next, s;
    ``None``: ``params.dt``), ``Q`` scaled with it as the dynamic step's
    (:func:`jaxcdpr.filtering.process_noise`). ``Estimate.tensions``: :func:`inertial_tensions`
    with the acceleration of the coming interval, ``u - b + g``, under ``tau_k``.
    """
    from jaxcdpr.filtering import Estimate, FilterState, process_noise
    from jaxcdpr.measurements import sensor_slices
    from jaxcdpr.updates import encoder_update, update_plan

    d, k = robot.d, robot.num_coordinates
    slices = sensor_slices(robot, opts)
    a = y[slices["acceleration"]]
    if opts.gate is not None and "position" in opts.sensors:
        from jaxcdpr.updates import gate_readings

        sl = slices["position"]
        pos = gate_readings(
            y[sl],
            state.mean,
            state.covariance,
            tuple(range(k, k + d)),
            params.R_position,
            opts.gate,
        )
        y = y.at[sl].set(pos)
    # the rest update of the bias on the first accelerometer sample: pdd = 0, a = b - g
    first = jnp.isnan(state.accel[0]) & jnp.isfinite(a)
    rest = jnp.where(first, a + robot.gravity, jnp.nan)
    bias = tuple(range(2 * k, 2 * k + d))
    start = update_selection(state.mean, state.covariance, rest, bias, params.R_acceleration)
    prior = state._replace(mean=start.mean, covariance=start.covariance)
    up, theta, rejected = encoder_update(robot, opts, params, prior, theta, y)
    if "position" in opts.sensors and not update_plan(robot, opts)[0]:
        # the tracker did not join the encoders' update (too many rows): one of its own
        track = update_selection(
            up.mean, up.covariance, y[slices["position"]], tuple(range(k, k + d)), params.R_position
        )
        up = track._replace(
            nis=up.nis + track.nis, log_likelihood=up.log_likelihood + track.log_likelihood
        )
    up = up._replace(
        nis=up.nis + start.nis, log_likelihood=up.log_likelihood + start.log_likelihood
    )
    u, accel = accel_input(state.accel, a)
    mean, F = inertial_transition(robot, up.mean, u, params.dt if dt is None else dt)
    cov = predict_covariance(F, up.covariance, process_noise(params, dt))
    b = up.mean[2 * k :]
    pdd = jnp.where(jnp.isfinite(u), u - b + robot.gravity, 0.0)
    tensions = inertial_tensions(robot, up.mean, pdd, tau)
    used = jnp.concatenate([jnp.isfinite(theta), jnp.isfinite(y)]).astype(cov.dtype)
    est = Estimate(up.mean, jnp.diagonal(up.covariance), up.nis, tensions, up.log_likelihood, used)
    new = FilterState(mean, cov, tau if state.torque is not None else None, accel, rejected)
    return new, est, up.covariance, F
