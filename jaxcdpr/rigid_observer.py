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
(f(x (+) delta) (-) f(x)) / d delta`` at ``delta = 0``, by one ``jax.jacfwd``; the covariance
``F P F^T + Q``. ``opts.linearization="approximate"`` drops the accelerations' dependence on
the coordinates (the paper's eq. 21), as on a point mass.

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
``a`` (a random walk through ``Q``), and ``F``'s columns for ``a`` come with the same
``jax.jacfwd``.

**The platform's sensors** (``ObserverOptions.sensors``: pose tracker ``"position"`` and
``"orientation"``, ``"gyroscope"``, body-frame ``"acceleration"``, ``"tension"``; the models and
Jacobians in :mod:`jaxcdpr.platform_sensors`) update after the encoders, linearised at the
encoders' posterior (:func:`rigid_sensor_update`), read under the previous sample's torques
(``FilterState.torque``).

**Inertial motion** (``ObserverOptions(motion="inertial")``): the accelerometer and the
gyroscope drive the prediction instead of the formulation, a strapdown with their biases after
``theta`` (:mod:`jaxcdpr.rigid_inertial`, which ``_step`` and ``rigid_default_params`` hand it
to).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr import platform_sensors as ps
from jaxcdpr import platforms as pf
from jaxcdpr import rotations as rot
from jaxcdpr.augmentations import (
    augmentation_parts,
    augmentation_size,
    augmentation_variances,
    augmented_model,
    part_size,
)
from jaxcdpr.ekf import symmetrize, update_linearized, update_selection
from jaxcdpr.encoders import encoder_quantum, quantization_variance
from jaxcdpr.filtering import (
    Estimate,
    FilterRun,
    FilterState,
    encoder_readings,
    process_noise,
    row_intervals,
)
from jaxcdpr.formulations import BaumgarteParams, PenaltyParams, cable_tensions
from jaxcdpr.formulations.rigid import rigid_integrate_coordinates
from jaxcdpr.linalg import small_matmul as _matmul
from jaxcdpr.linalg import small_matvec as _matvec
from jaxcdpr.measurements import SensorReadings, sensor_variances
from jaxcdpr.options import (
    ANGLE_RATIO,
    MOTOR_RATIO,
    ObserverOptions,
    ObserverParams,
    encoder_noise,
    model_error_variance,
    sensor_sizes,
    unmodelled_acceleration,
    workspace_length,
)
from jaxcdpr.platforms import platform_span
from jaxcdpr.robot import Robot
from jaxcdpr.robot_files import SensorNoise

__all__ = [
    "mean_size",
    "tangent_size",
    "rigid_state",
    "retract",
    "state_difference",
    "platform_span",
    "angular_acceleration_noise",
    "rigid_process_noise",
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
]


def mean_size(robot: Robot, opts: ObserverOptions | None = None) -> int:
    """Size of the mean ``[twist; thetad; pose; theta; a]``: ``num_velocities +
    num_coordinates``, plus ``opts``'s augmentation (``None``: none)."""
    return robot.num_velocities + robot.num_coordinates + _extra_size(robot, opts)


def tangent_size(robot: Robot, opts: ObserverOptions | None = None) -> int:
    """Size of the covariance's space ``[twist; thetad; dp; dphi; theta; a]``: ``2
    num_velocities``, plus ``opts``'s augmentation (``None``: none)."""
    return 2 * robot.num_velocities + _extra_size(robot, opts)


def _extra_size(robot: Robot, opts: ObserverOptions | None) -> int:
    # the augmented entries, or an inertial observer's biases (jaxcdpr.rigid_inertial)
    if opts is None:
        return 0
    inertial = robot.twist_size if opts.motion == "inertial" else 0  # d + rotational axes
    return augmentation_size(robot, opts.augment) + inertial


def _theta_tangent(robot: Robot, enc) -> tuple[int, ...]:
    # tangent indices of the encoder angles read
    k = robot.num_velocities + robot.twist_size
    return tuple(k + i for i in enc)


def _theta_mean(robot: Robot, enc) -> tuple[int, ...]:
    k = robot.num_velocities + robot.pose_size
    return tuple(k + i for i in enc)


def rigid_state(robot: Robot, pose: Array, twist: Array | None = None) -> Array:
    """The consistent state ``[twist; thetad; pose; theta]`` at a pose and twist (default at
    rest), ``(nx,)``: the winch angles and speeds from the cables
    (:func:`jaxcdpr.platforms.rigid_lift`).

    Args:
      pose: ``(pose_size,)`` (a unit quaternion, e.g. from
        :func:`jaxcdpr.platforms.pose_forward_kinematics`); twist: ``(twist_size,)``.
    """
    pose = jnp.asarray(pose, robot.mass.dtype)
    twist = jnp.zeros((robot.twist_size,), pose.dtype) if twist is None else twist
    q, qd = pf.rigid_lift(robot, pose, jnp.asarray(twist, pose.dtype))
    return jnp.concatenate([qd, q])


def retract(robot: Robot, x: Array, delta: Array) -> Array:
    """``x (+) delta``: the state moved by a tangent vector, ``(nx,)``.

    Velocities, position and angles add; the quaternion becomes ``exp(dphi) (x) quaternion``
    (world-frame error), normalised. Planar: ``x + delta``.
    """
    if robot.d == 2:
        return x + delta
    nv = robot.num_velocities
    quat = x[nv + 3 : nv + 7]
    turned = rot.quat_normalize(
        rot.quat_multiply(rot.quat_from_rotvec(delta[nv + 3 : nv + 6]), quat)
    )
    return jnp.concatenate([
        x[: nv + 3] + delta[: nv + 3], turned, x[nv + 7 :] + delta[nv + 6 :]
    ])  # fmt: skip


def state_difference(robot: Robot, x: Array, y: Array) -> Array:
    """``x (-) y``, the tangent vector with ``y (+) (x (-) y) = x``, ``(nt,)``: differences of
    velocities, position and angles, and the rotation vector of ``R_x R_y^T`` (world frame,
    :func:`jaxcdpr.platforms.pose_error`). Planar: ``x - y`` (angles not wrapped)."""
    if robot.d == 2:
        return x - y
    nv, k = robot.num_velocities, robot.pose_size
    pose = pf.pose_error(robot, x[nv : nv + k], y[nv : nv + k])
    return jnp.concatenate([x[:nv] - y[:nv], pose, x[nv + k :] - y[nv + k :]])


def angular_acceleration_noise(robot: Robot, dt) -> Array:
    """The default angular acceleration noise ``sigma_alpha = sigma_a / b``, rad/s^2: the
    linear one (:func:`jaxcdpr.options.unmodelled_acceleration`) over the cables' lever arm
    ``b`` (:func:`platform_span`).

    The encoders see the platform through its attachments: an angular acceleration ``alpha``
    moves them by ``alpha b``, so this is the same unmodelled acceleration at the attachments
    as ``sigma_a`` at the centre of mass (the tracking-index balance of the linear default,
    carried to the rotation). The alternative ``sigma_a b / rho^2`` (an unmodelled force
    ``m sigma_a`` at the lever arm ``b`` on the inertia ``m rho^2``) is ``(b / rho)^2``
    larger, 4.5 on the box platform of the tests: measured there (1 s, EKF-P, after 0.2 s), its
    angular-velocity RMS was 2.9 times this one's (19 against 6.5 mrad/s). A third of this
    one did better on the shipped robots' perfect-model logs (angular-velocity gain over forward
    kinematics 2.7 -> 3.3x on ``planar_4cable_bar``), as any smaller ``Q`` does there: it is
    not taken (``docs/rigid-observers.md``, "Measured").
    """
    return unmodelled_acceleration(robot, dt) / platform_span(robot)


def rigid_process_noise(robot: Robot, dt) -> Array:
    """Diagonal of ``Q`` per step on the tangent space ``[twist; thetad; dp; dphi; theta]``,
    ``(nt,)``, as :func:`jaxcdpr.options.default_process_noise` does on a point mass:

    ``(sigma_a dt)^2`` on the velocity, ``(sigma_alpha dt)^2`` on the angular velocity
    (:func:`angular_acceleration_noise`), ``(MOTOR_RATIO sigma_a dt / r_i)^2`` on the motor
    speeds; ``2 (sigma_a dt^2)^2`` on the position, ``2 (sigma_alpha dt^2)^2`` on the
    orientation (rad^2) and ``2 (ANGLE_RATIO sigma_a dt^2 / r_i)^2`` on the angles.
    """
    r = robot.winch_radius
    dt = jnp.asarray(dt, r.dtype)
    sigma_a = unmodelled_acceleration(robot, dt)
    sigma_w = angular_acceleration_noise(robot, dt)
    d, nr = robot.d, robot.twist_size - robot.d
    lin, ang = jnp.ones((d,), r.dtype), jnp.ones((nr,), r.dtype)
    return jnp.concatenate([
        lin * (sigma_a * dt) ** 2, ang * (sigma_w * dt) ** 2, (MOTOR_RATIO * sigma_a * dt / r) ** 2,
        lin * 2.0 * (sigma_a * dt**2) ** 2, ang * 2.0 * (sigma_w * dt**2) ** 2,
        2.0 * (ANGLE_RATIO * sigma_a * dt**2 / r) ** 2,
    ])  # fmt: skip


def forward_kinematics_covariance(robot: Robot) -> Array:
    """Covariance of the pose that least-squares forward kinematics gives from the quantized
    readings, ``(A W A^T)^-1`` at :func:`jaxcdpr.platforms.rest_pose` (``A`` the wrench matrix,
    whose transpose is minus the Jacobian of the lengths on the pose tangent; ``W = diag(12 /
    (r_i Delta_i)^2)``), ``(twist_size, twist_size)`` on ``[dp; dphi]`` (m^2, m rad, rad^2).

    This is what the start at the forward kinematics of the first reading knows: ``n`` cables,
    each quantized to ``r_i Delta_i``, locate a pose better than one cable does (and correlate
    its position and orientation errors through the geometry)."""
    a = pf.wrench_matrix(robot, pf.rest_pose(robot))
    weight = 12.0 / (robot.winch_radius * encoder_quantum(robot)) ** 2
    info = _matmul(a * weight, a.T)
    return symmetrize(jnp.linalg.inv(info))


def cable_length_start_covariance(robot: Robot, prior: Array) -> tuple[Array, Array]:
    """What a start at forward kinematics knows under uncertain cable lengths: the pose
    block and its cross-covariance with the cable-length offsets ``a`` (``"cable-length"``
    augmentation, prior variances ``prior (n,)``, m^2), ``((twist_size, twist_size),
    (twist_size, n))``.

    The forward kinematics of the readings on the model's ``l0`` leaves the pose error ``e =
    G (a + eps)`` with ``G = (A W A^T)^-1 A W`` (``A`` the wrench matrix at
    :func:`jaxcdpr.platforms.rest_pose`, ``W`` the quantization weights of
    :func:`forward_kinematics_covariance`, ``eps`` the quantization), first order: cables
    longer by ``a`` than the model says move the located pose along ``-A^T e = -a``. So the
    pose block is ``(A W A^T)^-1 + G diag(prior) G^T`` and the cross-covariance with the
    offsets' error ``-a`` is ``-G diag(prior)``: the first pose-tracker reading then corrects
    the pose and the offsets together instead of trusting a start the cables placed wrong."""
    a = pf.wrench_matrix(robot, pf.rest_pose(robot))
    weight = 12.0 / (robot.winch_radius * encoder_quantum(robot)) ** 2
    info = _matmul(a * weight, a.T)
    gain = jnp.linalg.solve(info, a * weight)  # (t, n)
    cross = -gain * prior
    pose = jnp.linalg.inv(info) + _matmul(gain * prior, gain.T)
    return symmetrize(pose), cross


def rigid_initial_covariance(robot: Robot, opts: ObserverOptions | None = None) -> Array:
    """``P0`` on the tangent space for a platform at rest located by quantized forward
    kinematics, ``(nt, nt)``: the pose block is :func:`forward_kinematics_covariance` (what
    the start knows); velocity ``s_v = s_p sqrt(|g| / L)`` with ``s_p = 2 max_i r_i Delta_i``,
    as :func:`jaxcdpr.options.initial_covariance` (a pendulum of the robot's size swinging by
    ``s_p``), angular velocity ``s_v / b`` (:func:`platform_span`), motor speeds ``s_v / r_i``,
    angles ``Delta_i``.

    The pose block was ``s_p^2`` on the position and ``(s_p / b)^2`` on the orientation (the
    point mass's rule, one cable's worst case): 4 to 15 times the forward kinematics' sd on the
    shipped robots. A platform tracker (0.5 mm, 2 mrad) read at the first sample then pulled
    the start by most of its own noise and the encoders took some 200 ms to undo it: position
    RMS with the tracker worse than without (``benchmarks/rigid.py``, seed 11, crossed
    ``spatial_8cable_rigid``: 0.063 mm without, 0.070 with). With this block: 0.062 mm with
    it; on a motion not used to choose (seed 5), tracker runs 0.076 / 0.071 / 0.057 -> 0.071 /
    0.064 / 0.048 mm (crossed / suspended / ``planar_4cable_bar``), encoders-only runs within
    1 % (``docs/rigid-observers.md``).

    Augmented entries: their priors (diagonal), the cable-length offsets' correlation with the
    pose (:func:`cable_length_start_covariance`); exit-point and attachment corrections none
    (``l0`` follows them: the rest pose's readings locate it on any corrected model)."""
    quantum = encoder_quantum(robot)
    r = robot.winch_radius
    s_p = 2.0 * jnp.max(r * quantum)
    g = jnp.linalg.norm(robot.gravity)
    s_v = s_p * jnp.sqrt(jnp.maximum(g, 1e-12) / workspace_length(robot))
    span = platform_span(robot)
    d, nr, nv, t = robot.d, robot.twist_size - robot.d, robot.num_velocities, robot.twist_size
    lin, ang = jnp.ones((d,), r.dtype), jnp.ones((nr,), r.dtype)
    diag = jnp.concatenate([
        lin * s_v**2, ang * (s_v / span) ** 2, (s_v / r) ** 2,
        jnp.zeros((t,), r.dtype), quantum**2,
    ])  # fmt: skip
    P0 = jnp.diag(diag)
    P0 = P0.at[nv : nv + t, nv : nv + t].set(forward_kinematics_covariance(robot))
    if opts is None or opts.augment == "none":
        return P0
    P0 = jax.scipy.linalg.block_diag(
        P0, jnp.diag(augmentation_variances(robot, opts.augment, 1.0)[1])
    )
    parts = augmentation_parts(opts.augment)
    if "cable-length" not in parts:
        return P0
    # the cable-length offsets' entries, and the pose block they correlate with
    k = tangent_size(robot) + sum(part_size(robot, p) for p in parts[: parts.index("cable-length")])
    prior = jnp.diagonal(P0)[k : k + robot.n]
    pose, cross = cable_length_start_covariance(robot, prior)
    P0 = P0.at[nv : nv + t, nv : nv + t].set(pose)
    return (
        P0.at[nv : nv + t, k : k + robot.n].set(cross).at[k : k + robot.n, nv : nv + t].set(cross.T)
    )


def _check(robot: Robot, opts: ObserverOptions, params: ObserverParams | None = None) -> None:
    """Static checks: a rigid robot, options this observer has, shapes of ``params``."""
    if not robot.rigid:
        raise ValueError("robot: the rigid observer needs a rigid platform (attachments, inertia)")
    if opts.motion == "inertial":  # the strapdown needs both inertial sensors
        from jaxcdpr.rigid_inertial import check_rigid_inertial

        check_rigid_inertial(robot, opts)
    if params is None:
        return
    nt, ne = tangent_size(robot, opts), len(opts.encoder_indices(robot))
    sizes = sensor_sizes(robot)
    noises = tuple((f"R_{s}", getattr(params, f"R_{s}"), (sizes[s],) * 2) for s in opts.sensors)
    for key, value, shape in (("Q", params.Q, (nt, nt)), ("R", params.R, (ne, ne)),
                              ("P0", params.P0, (nt, nt)), *noises):  # fmt: skip
        if value is None:
            raise ValueError(f"ObserverParams.{key}: expected shape {shape} (ObserverOptions."
                             f"sensors has {key[2:]!r}), got None")  # fmt: skip
        if tuple(jnp.shape(value))[-2:] != shape:
            raise ValueError(
                f"ObserverParams.{key}: expected shape {shape} on the tangent space of this rigid "
                f"robot, got {tuple(jnp.shape(value))}"
            )


def rigid_default_params(
    robot: Robot,
    opts: ObserverOptions,
    dt,
    *,
    formulation: PenaltyParams | BaumgarteParams | None = None,
    q_diag=None,
    r_diag=None,
    P0=None,
    sensor_noise: SensorNoise | None = None,
) -> ObserverParams:
    """Parameters of a rigid-platform observer at sample time ``dt``, derived from the robot
    (:func:`jaxcdpr.default_params` on a rigid robot comes here).

    ``Q`` from :func:`rigid_process_noise`, ``R = Delta_i^2 / 12`` per encoder read, ``P0`` from
    :func:`rigid_initial_covariance`, the formulation's defaults (``alpha = 1e5, xi = 1, omega =
    50``; ``chi = phi = 50``). The platform's sensors (``opts.sensors``,
    :mod:`jaxcdpr.platform_sensors`) get the squares of ``sensor_noise``'s standard deviations
    (``tension_sd``, ``acceleration_sd``, ``position_sd``, ``orientation_sd`` or planar
    ``angle_sd``, ``gyro_sd``), the model-derived ones (load cells, accelerometer) plus
    :func:`jaxcdpr.options.model_error_variance` (as on a point mass without an augmentation).

    Args:
      q_diag: ``(nt,)`` instead of the default ``Q`` diagonal; r_diag: ``(ne,)``; P0: ``(nt,
        nt)``; formulation: the formulation's parameters; sensor_noise: a
        :class:`~jaxcdpr.robot.SensorNoise` (e.g. :func:`jaxcdpr.robot.load_sensor_noise`).

    Raises:
      ValueError: a sensor of ``opts.sensors`` without its noise, naming the key.
    """
    _check(robot, opts)
    if opts.motion == "inertial":  # Q and P0 from the inertial sensors' noise
        from jaxcdpr.rigid_inertial import rigid_inertial_params

        return rigid_inertial_params(robot, opts, dt, formulation=formulation, q_diag=q_diag,
                                     r_diag=r_diag, P0=P0, sensor_noise=sensor_noise)  # fmt: skip
    dtype = robot.mass.dtype
    dt = jnp.asarray(dt, dtype)
    if formulation is None:
        default_penalty = isinstance(opts.formulation, str) and opts.formulation == "penalty"
        formulation = PenaltyParams() if default_penalty else BaumgarteParams()
    formulation = jax.tree.map(lambda v: jnp.asarray(v, dtype), formulation)
    base, nt = tangent_size(robot), tangent_size(robot, opts)
    q = rigid_process_noise(robot, dt) if q_diag is None else jnp.asarray(q_diag, dtype)
    enc = opts.encoder_indices(robot)
    r = quantization_variance(robot)[jnp.asarray(enc)] if r_diag is None else r_diag
    r = jnp.asarray(r, dtype)
    if q.shape != (base,):
        raise ValueError(f"q_diag: expected {base} values (the tangent space), got {q.shape}")
    if r.shape != (len(enc),):
        raise ValueError(f"r_diag: expected {len(enc)} values (one per encoder), got {r.shape}")
    q_aug, p_aug = augmentation_variances(robot, opts.augment, dt)
    P0 = rigid_initial_covariance(robot, opts) if P0 is None else jnp.asarray(P0, dtype)
    if P0.shape == (base, base) and nt > base:
        P0 = jax.scipy.linalg.block_diag(P0, jnp.diag(p_aug))
    if P0.shape != (nt, nt):
        raise ValueError(f"P0: expected ({base}, {base}) or ({nt}, {nt}), got {P0.shape}")
    noise = sensor_variances(robot, opts, sensor_noise, dtype)
    if opts.augment == "none":  # as on a point mass: an augmented observer models the error
        for name, var in model_error_variance(robot, dt).items():
            if f"R_{name}" in noise:  # the model's own error in what it predicts these read
                noise[f"R_{name}"] = noise[f"R_{name}"] + jnp.diag(var.astype(dtype))
    Q = jnp.diag(jnp.concatenate([q, q_aug]))
    return ObserverParams(formulation, Q, jnp.diag(r), P0, dt, **noise)


def split_rigid_state(robot: Robot, x: Array) -> tuple[Array, Array, Array]:
    """``x = [qd; q; a]`` -> ``(qd (num_velocities,), q (num_coordinates,), a)``: the
    velocities ``[twist; thetad]``, the coordinates ``[pose; theta]`` and the augmented
    entries (empty without an augmentation)."""
    nv, nq = robot.num_velocities, robot.num_coordinates
    return x[..., :nv], x[..., nv : nv + nq], x[..., nv + nq :]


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

    Returns:
      ``(mean, F, tensions)``: ``f(x, tau) (nx,)``, the tangent Jacobian ``F = d (f(x (+)
      delta) (-) f(x)) / d delta`` at ``delta = 0`` ``(nt, nt)`` (one ``jax.jacfwd``), and the
      model's cable tensions at ``x`` under ``tau`` ``(n,)``, N.
    """
    nt, nv = tangent_size(robot, opts), robot.num_velocities
    mean, tensions = _predict(robot, opts, params, x, tau, dt)
    fixed = jax.lax.stop_gradient(mean)

    def moved(delta):
        return state_difference(
            robot, _predict(robot, opts, params, retract(robot, x, delta), tau, dt)[0], fixed
        )

    F = jax.jacfwd(moved)(jnp.zeros((nt,), x.dtype))
    if opts.linearization == "approximate":  # eq. 21: the accelerations' q columns dropped
        F = F.at[:nv, nv : tangent_size(robot)].set(0.0)
    return mean, F, tensions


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
    _check(robot, opts, params)
    x0 = jnp.asarray(x0, params.P0.dtype)
    base, nx = mean_size(robot), mean_size(robot, opts)
    if x0.shape[-1] not in (base, nx):
        raise ValueError(
            f"x0: expected {base} entries [twist; thetad; pose; theta] (rigid_state) or {nx} "
            f"with the augmented ones, got {x0.shape}"
        )
    x0 = jnp.concatenate([x0, jnp.zeros((nx - x0.shape[-1],), x0.dtype)])
    return _with_torque(robot, opts, FilterState(x0, params.P0))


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
    return _step(robot, opts, params, _with_torque(robot, opts, state), theta, tau, y, dt)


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
    state = _with_torque(robot, opts, state)
    dt = None if dt is None else jnp.asarray(dt, dtype)
    return _step(robot, opts, params, state, theta, jnp.asarray(tau, dtype), y, dt)[:2]


def _with_torque(robot: Robot, opts: ObserverOptions, state: FilterState) -> FilterState:
    # a state built by hand (no torque) for an observer with sensors: none yet (NaN); an
    # inertial one's last inertial samples (none yet)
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
    _check(robot, opts, params)
    dtype = params.R.dtype
    thetas = encoder_readings(robot, opts, jnp.asarray(thetas, dtype))
    taus = jnp.asarray(taus, dtype)
    dts = row_intervals(dts, thetas, params)
    ys = ps.stack_platform_readings(robot, opts, sensors, dtype, batch=thetas.shape[:1])
    state = _with_torque(robot, opts, state)

    def body(carry, inputs):
        theta, tau, y, dt = inputs
        new, est, cov = _step(robot, opts, params, carry, theta, tau, y, dt)
        return new, (est, cov) if covariances else (est,)

    body = jax.checkpoint(body) if checkpoint else body
    state, out = jax.lax.scan(body, state, (thetas, taus, ys, dts))
    return state, FilterRun(*out[0], covariances=out[1] if covariances else None)
