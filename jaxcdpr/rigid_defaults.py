"""The rigid observers' default parameters, derived from the robot (SPEC section 6;
``docs/rigid-observers.md``, "Defaults"): the process noise on the tangent space, the start's
covariance (what forward kinematics of the first reading knows, with cable-length offsets
correlated to it), the static checks of options and parameters, and
:func:`rigid_default_params`, where :func:`jaxcdpr.default_params` hands a rigid robot.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr import platforms as pf
from jaxcdpr import rotations as rot
from jaxcdpr.augmentations import (
    LENGTH_PRIOR_RATIO,
    VISCOUS_SPEED_RATIO,
    augmentation_parts,
    augmentation_variances,
    part_size,
)
from jaxcdpr.ekf import symmetrize
from jaxcdpr.encoders import encoder_quantum, quantization_variance
from jaxcdpr.formulations import BaumgarteParams, PenaltyParams
from jaxcdpr.linalg import small_matmul as _matmul
from jaxcdpr.measurements import sensor_variances
from jaxcdpr.motion import STANDARD_GRAVITY, TENSION_MAX_WEIGHTS, TENSION_MIN_SHARE, platform_wrench
from jaxcdpr.options import (
    ANGLE_RATIO,
    MOTOR_RATIO,
    ObserverOptions,
    ObserverParams,
    model_error_variance,
    sensor_sizes,
    unmodelled_acceleration,
    workspace_length,
)
from jaxcdpr.platforms import platform_span
from jaxcdpr.rigid_state import tangent_size
from jaxcdpr.robot import Robot
from jaxcdpr.robot_files import SensorNoise

__all__ = [
    "angular_acceleration_noise",
    "rigid_process_noise",
    "home_tensions",
    "direction_error_acceleration_variance",
    "cable_length_walk",
    "cable_length_process_noise",
    "forward_kinematics_covariance",
    "cable_length_start_covariance",
    "rigid_initial_covariance",
    "check_rigid",
    "rigid_default_params",
]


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


def home_tensions(robot: Robot) -> Array:
    """The cable tensions that hold the platform at rest at :func:`jaxcdpr.platforms.rest_pose`
    under the planner's distribution, ``(n,)``, N: ``T = T_m + A^+ (w - A T_m)``, the tensions
    closest to the middle ``T_m = (T_min + T_max) / 2`` of the planner's limits that balance the
    static wrench ``w`` (:func:`jaxcdpr.motion.platform_wrench` at rest; ``A`` the wrench
    matrix), clipped to the limits.

    The limits are the robot file's ``tension_min`` / ``tension_max``, else the planner's
    defaults from the weight (:func:`jaxcdpr.motion.tension_limits`: ``0.5 m g / n`` and ``10 m
    g``, standard gravity where ``g`` is 0), here with array arithmetic (jit-safe). Where that
    closest point is within the limits (the shipped robots at home) it is what
    :func:`jaxcdpr.motion.distribute_tensions` returns: the preload the planned motions hold,
    80-120 N (about 5 weights) on ``planar_4cable_bar``, 8.5 N on the suspended 8-cable frame.
    """
    pose = pf.rest_pose(robot)
    dtype = robot.mass.dtype
    g = jnp.linalg.norm(robot.gravity)
    weight = robot.mass * jnp.where(g > 0, g, STANDARD_GRAVITY)
    low = TENSION_MIN_SHARE * weight / robot.n if robot.tension_min is None else robot.tension_min
    high = TENSION_MAX_WEIGHTS * weight if robot.tension_max is None else robot.tension_max
    low, high = jnp.asarray(low, dtype), jnp.asarray(high, dtype)
    a = pf.wrench_matrix(robot, pose)
    zero = jnp.zeros((robot.twist_size,), dtype)
    middle = jnp.full((robot.n,), 0.5, dtype) * (low + high)
    residual = platform_wrench(robot, pose, zero, zero) - a @ middle
    tensions = middle + a.T @ jnp.linalg.solve(a @ a.T, residual)
    return jnp.clip(tensions, low, high)


def _moment_arms(robot: Robot, arms: Array) -> Array:
    """``(n, twist_size - d, d)``: the map of a force at each attachment ``s_i`` to its moment
    ``s_i x f`` (spatial ``[s_i]x``, planar the row ``[-s_y, s_x]``)."""
    if robot.d == 3:
        return jax.vmap(rot.skew)(arms)
    return jnp.stack([-arms[:, 1], arms[:, 0]], axis=-1)[:, None, :]


def direction_error_acceleration_variance(robot: Robot) -> Array:
    """The variance of the linear acceleration error that a geometry error of the size of the
    ``"cable-length"`` prior makes through the cables' directions, ``(d,)``, (m/s^2)^2.

    An error of ``sigma_l = LENGTH_PRIOR_RATIO * workspace_length`` (the offsets' own prior sd:
    what the user declares uncertain) in an exit point moves cable ``i``'s length by its part
    along the cable (what the offset estimates) and turns its direction by its part across,
    ``delta u_i`` with covariance ``(sigma_l / L_i)^2 (I - u_i u_i^T)``; under the tension
    ``T_i`` (:func:`home_tensions`) that is the wrench error ``T_i [I; [s_i]x] delta u_i``,
    which the offsets cannot represent. Summed over the cables (independent) and mapped through
    the inverse mass matrix at rest (:func:`jaxcdpr.platforms.platform_mass_inverse`), this is
    the diagonal of its linear block: 0.86^2 / 0.69^2 on ``planar_4cable_bar`` (``sigma_a``
    0.55), about 1.2^2 on the crossed 8-cable frame, 0.04^2 on the suspended one (its cables
    carry 8.5 N). The angular block (10 rad/s^2 on the bar against ``sigma_alpha`` 2.7) is not
    used: ``docs/rigid-observers.md``, "Why the bar missed", for what it cost."""
    pose = pf.rest_pose(robot)
    lengths, units, arms = pf.cable_geometry(robot, pose)
    d = robot.d
    force = home_tensions(robot) * LENGTH_PRIOR_RATIO * workspace_length(robot) / lengths
    across = jnp.eye(d, dtype=units.dtype) - units[:, :, None] * units[:, None, :]  # (n, d, d)
    eye = jnp.broadcast_to(jnp.eye(d, dtype=units.dtype), (robot.n, d, d))
    wrench = jnp.concatenate([eye, _moment_arms(robot, arms)], axis=1)  # (n, t, d)
    cov = jnp.einsum("i,iad,ide,ibe->ab", force**2, wrench, across, wrench)
    inv = pf.platform_mass_inverse(robot, pose)
    return jnp.diagonal(inv @ cov @ inv.T)[:d]


def cable_length_walk(robot: Robot, dt) -> Array:
    """Per-step random-walk variance of the cable-length offsets on a rigid platform, ``(n,)``,
    m^2: ``(sigma_l v dt / L_i)^2``, the step by which a geometry error of the offsets' prior
    sd ``sigma_l`` moves cable ``i``'s length error as the cable turns at ``v / L_i`` (``v =
    VISCOUS_SPEED_RATIO sqrt(g L)``, the robot's fast moves, as the friction prior's winch
    speed; ``L`` :func:`~jaxcdpr.augmentations.workspace_length`, ``L_i`` the cable at rest).
    The offsets' point-mass default (their prior over ``CALIBRATION_DRIFT_TIME = 100`` s) is
    ``sigma_l^2 dt / 100``; this one is ``sigma_l^2 dt / (L_i^2 / (v^2 dt))``: over 1.2e4 s on
    ``planar_4cable_bar`` at 1 kHz, 1.7e4 s on the crossed 8-cable frame."""
    dtype = robot.mass.dtype
    dt = jnp.asarray(dt, dtype)
    lengths = pf.cable_geometry(robot, pf.rest_pose(robot))[0]
    size = workspace_length(robot)
    g = jnp.linalg.norm(robot.gravity)
    speed = VISCOUS_SPEED_RATIO * jnp.sqrt(jnp.where(g > 0, g, STANDARD_GRAVITY) * size)
    return (LENGTH_PRIOR_RATIO * size * speed * dt / lengths) ** 2


def cable_length_process_noise(robot: Robot, dt) -> Array:
    """What ``"cable-length"`` adds to the diagonal of a rigid platform's ``Q`` on the tangent
    space (:func:`rigid_process_noise`), ``(nt,)``: the direction errors' acceleration variance
    (:func:`direction_error_acceleration_variance`) as ``sigma_a^2`` enters, ``var dt^2`` on
    the velocity and ``2 var dt^4`` on the position; zero elsewhere."""
    var = direction_error_acceleration_variance(robot)
    dt = jnp.asarray(dt, var.dtype)
    nv, d = robot.num_velocities, robot.d
    q = jnp.zeros((tangent_size(robot),), var.dtype)
    return q.at[:d].set(var * dt**2).at[nv : nv + d].set(2.0 * var * dt**4)


#: Both, compiled once per robot structure (op by op they cost seconds of dispatch).
_cable_length_noise = jax.jit(
    lambda robot, dt: (cable_length_process_noise(robot, dt), cable_length_walk(robot, dt))
)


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


def check_rigid(robot: Robot, opts: ObserverOptions, params: ObserverParams | None = None) -> None:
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

    ``Q`` from :func:`rigid_process_noise` (with ``"cable-length"`` in ``opts.augment`` plus
    :func:`cable_length_process_noise`, unless ``q_diag`` is given, and the offsets' walk
    :func:`cable_length_walk`), ``R = Delta_i^2 / 12`` per encoder read, ``P0`` from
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
    check_rigid(robot, opts)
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
    parts = augmentation_parts(opts.augment)
    if "cable-length" in parts:  # the geometry the user declares uncertain (its docstrings)
        k = sum(part_size(robot, p) for p in parts[: parts.index("cable-length")])
        gain, walk = _cable_length_noise(robot, dt)
        q_aug = q_aug.at[k : k + robot.n].set(walk)
        if q_diag is None:
            q = q + gain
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
