"""EKF-P and EKF-UK on a rigid platform (SPEC section 6, issue 24): an error-state filter.

**Mean and covariance live in different spaces.** The mean is the redundant state of
:mod:`jaxcdpr.formulations.rigid`, ``x = [qd; q] = [twist; thetad; pose; theta]`` (spatial
``pose = [p; quaternion]``, ``7 + n`` coordinates against ``6 + n`` velocities), so the
formulations run on it unchanged. The covariance is on the tangent space at the mean,
``delta = [twist; thetad; dp; dphi; theta]`` (``2 (twist_size + n)`` entries), with ``dphi``
the rotation vector of a WORLD-frame orientation error: the state ``x (+) delta`` has the
quaternion ``exp(dphi) (x) quaternion`` (:func:`retract`), and ``x (-) y`` is
:func:`jaxcdpr.platforms.pose_error` on the pose (:func:`state_difference`). On a planar
platform the angle is already a vector space: the tangent space is the state and ``(+)`` is
``+`` (the angle is not wrapped).

**Why the multiplicative (error-state) form**, not the redundant quaternion with its
constraint: the quaternion has 3 degrees of freedom, a 4-dimensional covariance on it is
singular along the quaternion itself (or, if not, describes norm changes that mean nothing,
and a linear update moves the mean off the unit sphere, to be renormalised by hand with a
covariance projection to match). The error state has no such direction: its covariance is
full rank, the update is the textbook one on ``delta``, and the mean is put back on the
manifold by the exponential map, a unit quaternion after every update (then normalised, so it
stays unit to one rounding whatever the number of steps, in float32 too). The world-frame
error matches the library's convention (``w`` in the world frame, ``orientation_error`` of
SPEC section 6), so the ``sd_rx..`` of a log are the errors users compare.

**Prediction** (``x_{k+1} = f(x_k, tau_k)``): the formulation's accelerations
(``opts.model``: penalty or Udwadia-Kalaba, :mod:`jaxcdpr.formulations.rigid`), forward Euler
on the twist and the winch speeds, the pose by the exponential map at the sample time with the
twist of the sample (:func:`jaxcdpr.formulations.rigid.rigid_integrate_coordinates`; as the
point-mass model's ``q + dt qd``). Its Jacobian is taken in tangent coordinates, ``F = d
(f(x (+) delta) (-) f(x)) / d delta`` at ``delta = 0``: for the penalty and Udwadia-Kalaba
(Cholesky) models with the accelerations' analytic tangent Jacobian
(:mod:`jaxcdpr.formulations.rigid_jacobian`), for the others by one ``jax.jacfwd``
(:func:`rigid_transition`); the covariance ``F P F^T + Q``.
``opts.linearization="approximate"`` drops the accelerations' dependence on the coordinates
(the paper's eq. 21), as on a point mass.

**Update**: the encoders select ``theta`` (linear, Euclidean: ``H`` is a selection of the
tangent space, :func:`jaxcdpr.ekf.update_selection` on ``delta`` with the prior's error
``0``), then ``x (+) delta``. The covariance is not transported by the reset (the Jacobian of
``exp(dphi) (x) exp(-dphi_hat)`` is ``I - [dphi_hat]x / 2``, ``dphi_hat`` of the size of one
encoder count over the platform size: a relative change below 1e-3 per step, dropped as most
multiplicative EKFs do).

Crossed-cable platforms are unstable in rotation under the logged torques (disturbances grow
e-fold in 0.1-0.4 s): the prediction carries those modes, the encoders hold them (8 cable
lengths observe the 6 degrees of freedom of the pose), and the default process noise on the
angular rates (:func:`rigid_process_noise`) lets the updates do so.

``FilterState``, ``Estimate`` and ``FilterRun`` are those of :mod:`jaxcdpr.filtering`, with the
sizes above: ``mean (nx,)`` with ``nx = num_velocities + num_coordinates``, ``covariance
(nt, nt)`` and ``variance (nt,)`` with ``nt = 2 num_velocities`` (equal on a planar platform).
:func:`jaxcdpr.filter_init`, :func:`jaxcdpr.filter_step`, :func:`jaxcdpr.filter_run` and
:func:`jaxcdpr.default_params` hand a rigid robot here, and :class:`jaxcdpr.Estimator` steps
it (:func:`rigid_step_with_covariance`).

**Augmentations** (``ObserverOptions.augment``, :mod:`jaxcdpr.augmentations`: payload, force
and moment, torque-bias, friction, cable-length, exit-points, attachments) append their
entries ``a`` to both the mean and the tangent (Euclidean: ``(+)`` adds them), after
``theta``; the prediction runs the formulation on the model robot with ``a`` applied and keeps
``a`` (a random walk through ``Q``), and ``F``'s columns for ``a`` come from one
``jax.jacfwd`` of the accelerations over ``a``.

**The platform's sensors** (``ObserverOptions.sensors``: pose tracker ``"position"`` and
``"orientation"``, ``"gyroscope"``, body-frame ``"acceleration"``, ``"tension"``; the models and
Jacobians in :mod:`jaxcdpr.platform_sensors`) update after the encoders, linearised at the
encoders' posterior (:func:`rigid_sensor_update`), read under the previous sample's torques
(``FilterState.torque``).

**Inertial motion** (``ObserverOptions(motion="inertial")``): the accelerometer and the
gyroscope drive the prediction instead of the formulation, a strapdown with their biases after
``theta`` (:mod:`jaxcdpr.rigid_inertial`, which ``_step`` and ``rigid_default_params`` hand it
to).

The state's sizes, retraction and difference live in :mod:`jaxcdpr.rigid_state`, the defaults
in :mod:`jaxcdpr.rigid_defaults`; their names are this module's too.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr import platform_sensors as ps
from jaxcdpr.augmentations import augmented_model
from jaxcdpr.ekf import symmetrize, update_linearized, update_selection
from jaxcdpr.filtering import (
    Estimate,
    FilterRun,
    FilterState,
    encoder_readings,
    process_noise,
    row_intervals,
)
from jaxcdpr.formulations import cable_tensions
from jaxcdpr.formulations.rigid import rigid_integrate_coordinates
from jaxcdpr.formulations.rigid_jacobian import rigid_tangent_linearizer
from jaxcdpr.linalg import small_matmul as _matmul
from jaxcdpr.linalg import small_matvec as _matvec
from jaxcdpr.measurements import SensorReadings
from jaxcdpr.options import ObserverOptions, ObserverParams, encoder_noise
from jaxcdpr.platforms import platform_span
from jaxcdpr.rigid_defaults import (
    angular_acceleration_noise,
    cable_length_process_noise,
    cable_length_start_covariance,
    cable_length_walk,
    check_rigid,
    direction_error_acceleration_variance,
    forward_kinematics_covariance,
    home_tensions,
    rigid_default_params,
    rigid_initial_covariance,
    rigid_process_noise,
)
from jaxcdpr.rigid_state import (
    mean_size,
    retract,
    rigid_state,
    split_rigid_state,
    state_difference,
    tangent_size,
)
from jaxcdpr.robot import Robot

__all__ = [
    "mean_size",
    "tangent_size",
    "rigid_state",
    "retract",
    "state_difference",
    "platform_span",
    "angular_acceleration_noise",
    "rigid_process_noise",
    "home_tensions",
    "direction_error_acceleration_variance",
    "cable_length_walk",
    "cable_length_process_noise",
    "forward_kinematics_covariance",
    "cable_length_start_covariance",
    "rigid_initial_covariance",
    "rigid_default_params",
    "split_rigid_state",
    "augmented_platform",
    "rigid_transition",
    "RigidUpdate",
    "rigid_update",
    "rigid_sensor_update",
    "rigid_filter_init",
    "rigid_step_with_covariance",
    "rigid_filter_step",
    "rigid_filter_run",
    "with_carries",
]


def _theta_tangent(robot: Robot, enc) -> tuple[int, ...]:
    # tangent indices of the encoder angles read
    k = robot.num_velocities + robot.twist_size
    return tuple(k + i for i in enc)


def _theta_mean(robot: Robot, enc) -> tuple[int, ...]:
    k = robot.num_velocities + robot.pose_size
    return tuple(k + i for i in enc)


def augmented_platform(robot: Robot, opts: ObserverOptions, x: Array, tau: Array):
    """The model robot and torques at the state ``x`` (its augmented entries applied:
    :func:`jaxcdpr.augmentations.augmented_model`)."""
    return augmented_model(robot, opts.augment, split_rigid_state(robot, x)[2], tau)


def _predict(robot, opts, params, x, tau, dt=None):
    """``f(x, tau)`` over ``dt`` (s; ``None``: ``params.dt``) and the tensions at ``x``; the
    augmented entries are constants of the prediction (a random walk through ``Q``)."""
    dt = params.dt if dt is None else dt
    qd, q, a = split_rigid_state(robot, x)
    model, torque = augmented_platform(robot, opts, x, tau)
    qdd = opts.model.accel(model, params.formulation, q, qd, torque)
    coordinates = rigid_integrate_coordinates(model, q, qd, dt)
    mean = jnp.concatenate([qd + dt * qdd, coordinates, a])
    return mean, cable_tensions(model, q, qd, qdd, torque)


def rigid_transition(
    robot: Robot, opts: ObserverOptions, params: ObserverParams, x: Array, tau: Array, dt=None
) -> tuple[Array, Array, Array]:
    """One prediction step from ``x`` under ``tau``, of ``dt`` s (``None``: ``params.dt``).

    ``F``'s velocity rows are ``[I, 0] + dt d qdd / d delta``: for the penalty and
    Udwadia-Kalaba (Cholesky) models their analytic tangent Jacobian
    (:func:`jaxcdpr.formulations.rigid_jacobian.rigid_multiplier_accel_and_jacobian`), the
    augmented entries' columns by one ``jax.jacfwd`` of the accelerations over them, the
    kinematic rows (the exponential map) by one ``jax.jacfwd`` at frozen accelerations; other
    formulations (the pseudoinverse, the projection model, your own) one ``jax.jacfwd`` of the
    whole prediction.

    Returns:
      ``(mean, F, tensions)``: ``f(x, tau) (nx,)``, the tangent Jacobian ``F = d (f(x (+)
      delta) (-) f(x)) / d delta`` at ``delta = 0`` ``(nt, nt)``, and the model's cable
      tensions at ``x`` under ``tau`` ``(n,)``, N.
    """
    linearize = rigid_tangent_linearizer(opts.model)
    if linearize is None:
        mean, F, tensions = _transition_jacfwd(robot, opts, params, x, tau, dt)
    else:
        mean, F, tensions = _transition_analytic(linearize, robot, opts, params, x, tau, dt)
    if opts.linearization == "approximate":  # eq. 21: the accelerations' q columns dropped
        nv = robot.num_velocities
        F = F.at[:nv, nv : tangent_size(robot)].set(0.0)
    return mean, F, tensions


def _transition_jacfwd(robot, opts, params, x, tau, dt):
    # F by one jax.jacfwd of the whole prediction over the tangent
    nt = tangent_size(robot, opts)
    mean, tensions = _predict(robot, opts, params, x, tau, dt)
    fixed = jax.lax.stop_gradient(mean)

    def moved(delta):
        return state_difference(
            robot, _predict(robot, opts, params, retract(robot, x, delta), tau, dt)[0], fixed
        )

    return mean, jax.jacfwd(moved)(jnp.zeros((nt,), x.dtype)), tensions


def _transition_analytic(linearize, robot, opts, params, x, tau, dt):
    # the accelerations' tangent Jacobian analytic, the rest by small jacfwds
    dt = params.dt if dt is None else dt
    nt, nv = tangent_size(robot, opts), robot.num_velocities
    qd, q, a = split_rigid_state(robot, x)
    model, torque = augmented_platform(robot, opts, x, tau)
    qdd, jac = linearize(model, params.formulation, q, qd, torque)
    mean = jnp.concatenate([qd + dt * qdd, rigid_integrate_coordinates(model, q, qd, dt), a])
    fixed = jax.lax.stop_gradient(mean)
    frozen = jax.lax.stop_gradient(qdd)

    def kinematic(delta):  # f(x (+) delta) (-) f(x) with the accelerations frozen
        qd_, q_, a_ = split_rigid_state(robot, retract(robot, x, delta))
        step = jnp.concatenate([qd_ + dt * frozen, rigid_integrate_coordinates(model, q_, qd_, dt)])
        return state_difference(robot, jnp.concatenate([step, a_]), fixed)

    F = jax.jacfwd(kinematic)(jnp.zeros((nt,), x.dtype))
    if a.shape[-1]:  # the augmented entries' columns of the accelerations

        def accel(entries):
            m, u = augmented_model(robot, opts.augment, entries, tau)
            return opts.model.accel(m, params.formulation, q, qd, u)

        jac = jnp.concatenate([jac, jax.jacfwd(accel)(a)], axis=1)
    F = F.at[:nv].add(dt * jac)
    return mean, F, cable_tensions(model, q, qd, qdd, torque)


class RigidUpdate(NamedTuple):
    """:class:`jaxcdpr.ekf.Update` on the tangent space (``mean`` is the correction
    ``delta``) and ``used (ne,)``: 1 for each reading given and within the gate."""

    mean: Array
    covariance: Array
    innovation: Array
    innovation_covariance: Array
    log_likelihood: Array
    nis: Array
    used: Array


def rigid_update(
    robot: Robot,
    opts: ObserverOptions,
    params: ObserverParams,
    x: Array,
    cov: Array,
    theta: Array,
    dt=None,
):
    """The encoders' update of a prior ``(x (nx,), cov (nt, nt))``: ``theta (ne,)`` (rad, NaN:
    missing, gated by ``opts.gate`` as :func:`jaxcdpr.filtering.gate_readings`), with the
    noise of :func:`jaxcdpr.options.encoder_noise` (``dt``: the sample time, ``None``:
    ``params.dt``).

    Returns:
      ``(mean, update)``: the filtered mean ``x (+) delta`` and the :class:`RigidUpdate` of
      the tangent error (``update.mean = delta``, ``update.covariance`` the filtered
      covariance, NIS, log-likelihood, ``used``).
    """
    enc = opts.encoder_indices(robot)
    idx_t, idx_m = _theta_tangent(robot, enc), _theta_mean(robot, enc)
    residual = theta - x[jnp.asarray(idx_m)]
    if opts.gate is not None:
        variance = jnp.diagonal(cov)[jnp.asarray(idx_t)] + jnp.diagonal(params.R)
        residual = jnp.where(residual**2 <= opts.gate**2 * variance, residual, jnp.nan)
    R = encoder_noise(robot, opts, params, x, dt)
    up = update_selection(jnp.zeros((cov.shape[-1],), x.dtype), cov, residual, idx_t, R)
    return retract(robot, x, up.mean), RigidUpdate(*up, jnp.isfinite(residual).astype(cov.dtype))


def rigid_sensor_update(
    robot: Robot,
    opts: ObserverOptions,
    params: ObserverParams,
    x: Array,
    cov: Array,
    y: Array,
    u: Array,
):
    """The platform sensors' update of ``(x (nx,), cov (nt, nt))`` (after the encoders'):
    ``y`` the stacked readings of ``opts.sensors``
    (:func:`jaxcdpr.platform_sensors.stack_platform_readings`, NaN: missing), read under the
    torques ``u (n,)``.

    The residuals and their tangent Jacobian at ``x``
    (:func:`jaxcdpr.platform_sensors.platform_residuals`), each component gated by
    ``opts.gate`` against ``(H P H^T)_ii + R_ii`` (as
    :func:`jaxcdpr.filtering.gate_sensors`), then one linear update per sensor on the tangent
    correction (together: the joint update of the stacked ``H``, to rounding) and ``x (+)
    delta``.

    Returns:
      ``(mean, update)`` as :func:`rigid_update`, ``update.used (ns,)`` per residual component.
    """
    e, H = ps.platform_residuals(robot, opts, params, x, y, u)
    noise = ps.platform_noise(params, opts)
    if opts.gate is not None:
        variance = jnp.sum(H * _matmul(H, cov), axis=-1)
        variance = variance + jnp.concatenate([jnp.diagonal(R) for R in noise])
        e = jnp.where(e**2 <= opts.gate**2 * variance, e, jnp.nan)
    delta = jnp.zeros((cov.shape[-1],), x.dtype)
    nis = ll = jnp.zeros((), x.dtype)
    start = 0
    for R in noise:
        rows = slice(start, start + R.shape[-1])
        start = rows.stop
        up = update_linearized(delta, cov, e[rows], _matvec(H[rows], delta), H[rows], R)
        delta, cov = up.mean, up.covariance
        nis, ll = nis + up.nis, ll + up.log_likelihood
    up = up._replace(nis=nis, log_likelihood=ll)
    return retract(robot, x, delta), RigidUpdate(*up, jnp.isfinite(e).astype(cov.dtype))


def rigid_filter_init(
    robot: Robot, opts: ObserverOptions, params: ObserverParams, x0: Array
) -> FilterState:
    """The filter's state before the first sample: mean ``x0`` (``(nx,)``, e.g.
    :func:`rigid_state` at the forward kinematics of the first reading; the augmented entries
    then start at zero; or the whole state with them), covariance ``params.P0``."""
    check_rigid(robot, opts, params)
    x0 = jnp.asarray(x0, params.P0.dtype)
    base, nx = mean_size(robot), mean_size(robot, opts)
    if x0.shape[-1] not in (base, nx):
        raise ValueError(
            f"x0: expected {base} entries [twist; thetad; pose; theta] (rigid_state) or {nx} "
            f"with the augmented ones, got {x0.shape}"
        )
    x0 = jnp.concatenate([x0, jnp.zeros((nx - x0.shape[-1],), x0.dtype)])
    return with_carries(robot, opts, FilterState(x0, params.P0))


def _step(robot, opts, params, state: FilterState, theta, tau, y=None, dt=None):
    if opts.motion == "inertial":  # the strapdown (jaxcdpr.rigid_inertial)
        from jaxcdpr.rigid_inertial import rigid_inertial_step

        return rigid_inertial_step(robot, opts, params, state, theta, tau, y, dt)
    mean, up = rigid_update(robot, opts, params, state.mean, state.covariance, theta, dt)
    used, torque = up.used, state.torque
    if opts.sensors:
        # the sensors read under the previous sample's torques (the first sample: its own)
        u = tau if torque is None else jnp.where(jnp.isnan(torque), tau, torque)
        mean, ups = rigid_sensor_update(robot, opts, params, mean, up.covariance, y, u)
        used, torque = jnp.concatenate([used, ups.used]), tau
        up = ups._replace(nis=up.nis + ups.nis, log_likelihood=up.log_likelihood
                          + ups.log_likelihood)  # fmt: skip
    nxt, F, tensions = rigid_transition(robot, opts, params, mean, tau, dt)
    cov = symmetrize(_matmul(_matmul(F, up.covariance), F.T) + process_noise(params, dt))
    est = Estimate(mean, jnp.diagonal(up.covariance), up.nis, tensions, up.log_likelihood, used)
    return FilterState(nxt, cov, torque), est, up.covariance


def rigid_step_with_covariance(robot, opts, params, state, theta, tau, y=None, dt=None):
    """One step on validated inputs, ``(state, estimate, covariance)`` (as
    :func:`jaxcdpr.filtering.step_with_covariance` on a point mass): ``theta (ne,)`` the
    encoders read, ``y`` the stacked platform readings
    (:func:`jaxcdpr.platform_sensors.stack_platform_readings`; ``None`` without sensors),
    ``dt`` this row's interval (``None``: ``params.dt``); the covariance after the update
    ``(nt, nt)``."""
    return _step(robot, opts, params, with_carries(robot, opts, state), theta, tau, y, dt)


def rigid_filter_step(
    robot: Robot,
    opts: ObserverOptions,
    params: ObserverParams,
    state: FilterState,
    theta: Array,
    tau: Array,
    dt=None,
    sensors: SensorReadings | None = None,
) -> tuple[FilterState, Estimate]:
    """One sample on a rigid platform: update with ``theta`` (and ``sensors``), estimate,
    predict under ``tau``.

    Args:
      theta: encoder angles, rad, one per encoder read or one per motor; NaN: missing.
      tau: ``(n,)`` motor torques, N m, acting until the next sample.
      dt: this sample's interval to the next, s (``None``: ``params.dt``), ``Q`` scaled with it
        (:func:`jaxcdpr.filtering.process_noise`).
      sensors: the platform sensors' readings of this sample (a
        :class:`~jaxcdpr.measurements.SensorReadings` of ``opts.sensors``; NaN: missing), read
        under the previous sample's torques (:mod:`jaxcdpr.platform_sensors`).

    Returns:
      ``(state, estimate)`` as :func:`jaxcdpr.filter_step`; ``estimate.mean (nx,)`` the
      filtered ``[twist; thetad; pose; theta]`` (unit quaternion), ``estimate.variance (nt,)``
      on the tangent space, ``estimate.used (ne + ns,)`` the encoders then the sensors'
      residual components.
    """
    dtype = params.R.dtype
    theta = encoder_readings(robot, opts, jnp.asarray(theta, dtype))
    y = ps.stack_platform_readings(robot, opts, sensors, dtype)
    state = with_carries(robot, opts, state)
    dt = None if dt is None else jnp.asarray(dt, dtype)
    return _step(robot, opts, params, state, theta, jnp.asarray(tau, dtype), y, dt)[:2]


def with_carries(robot: Robot, opts: ObserverOptions, state: FilterState) -> FilterState:
    """``state`` with what the step carries from row to row filled in where a state built by
    hand lacks it: the previous torques for an observer with sensors, an inertial one's last
    inertial samples (NaN: none yet)."""
    if opts.sensors and state.torque is None:
        state = state._replace(torque=jnp.full((robot.n,), jnp.nan, state.mean.dtype))
    if opts.motion == "inertial" and state.accel is None:
        size = robot.twist_size  # d accelerometer axes, then the gyroscope's
        state = state._replace(accel=jnp.full((2, size), jnp.nan, state.mean.dtype))
    return state


def rigid_filter_run(
    robot: Robot,
    opts: ObserverOptions,
    params: ObserverParams,
    state: FilterState,
    thetas: Array,
    taus: Array,
    *,
    checkpoint: bool = False,
    covariances: bool = False,
    dts: Array | None = None,
    sensors: SensorReadings | None = None,
) -> tuple[FilterState, FilterRun]:
    """:func:`rigid_filter_step` over ``T`` samples, as a ``lax.scan``.

    Args:
      thetas: ``(T, ne)`` or ``(T, n)`` encoder angles, rad; taus: ``(T, n)`` N m.
      checkpoint: ``jax.checkpoint`` each step (static); covariances: also return the filtered
        covariances ``(T, nt, nt)`` (static); dts: ``(T,)`` each sample's interval to the
        next, s (``None``: ``params.dt``); sensors: the platform sensors' readings stacked
        over the run (``(T, 4)`` quaternions, ``(T, 3)`` ...; NaN: missing).

    Returns:
      ``(state, run)``: the prior of the sample after the last, the stacked
      :class:`~jaxcdpr.filtering.FilterRun`.
    """
    check_rigid(robot, opts, params)
    dtype = params.R.dtype
    thetas = encoder_readings(robot, opts, jnp.asarray(thetas, dtype))
    taus = jnp.asarray(taus, dtype)
    dts = row_intervals(dts, thetas, params)
    ys = ps.stack_platform_readings(robot, opts, sensors, dtype, batch=thetas.shape[:1])
    state = with_carries(robot, opts, state)

    def body(carry, inputs):
        theta, tau, y, dt = inputs
        new, est, cov = _step(robot, opts, params, carry, theta, tau, y, dt)
        return new, (est, cov) if covariances else (est,)

    body = jax.checkpoint(body) if checkpoint else body
    state, out = jax.lax.scan(body, state, (thetas, taus, ys, dts))
    return state, FilterRun(*out[0], covariances=out[1] if covariances else None)
