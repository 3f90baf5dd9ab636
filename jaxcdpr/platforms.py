"""The platform interface: poses, twists, cable geometry and the platform's dynamics (SPEC 6).

One interface for both kinds of end-effector, chosen statically by the robot
(:attr:`jaxcdpr.Robot.rigid`):

- a **point mass** (SPEC section 1): the pose is the position ``p (d,)``, the twist its velocity;
- a **rigid platform**: spatial ``pose = [p (3); quaternion (4, scalar first, unit)]``, ``twist =
  [v (3); w (3)]`` with ``w`` the angular velocity in the WORLD frame; planar ``pose = [x, y,
  phi]``, ``twist = [vx, vy, wz]``.

Cable ``i`` runs from its exit point ``a_i`` to its attachment ``p + s_i``, ``s_i = R b_i`` (zero
on a point mass). With ``u_i`` the unit vector from the attachment toward ``a_i``, the cables'
wrench on the platform is ``A T``, column ``i`` of ``A`` being ``[u_i; s_i x u_i]`` (force;
moment about the centre of mass, world frame; planar: the scalar moment), and the cables' length
rates are ``ldot = -A^T twist``. The platform's Newton-Euler equations are

    M(pose) twistdot + bias(pose, twist) = [m g + f_ext; 0] + A T,
    M = diag(m I, I_w),  I_w = R I_b R^T,  bias = [0; w x I_w w]   (planar: no gyroscopic term),

and each winch ``Jm_i thetadd_i = tau_i + r_i T_i - friction_i(thetad_i)`` (SPEC section 1).
A body whose centre of mass is off the frame's origin (``robot.first_moment`` ``s``, world ``r =
R s``: an off-centre payload, :func:`point_payload`) has, about the origin, ``M = [[m I,
-[r]x], [[r]x, I_w]]`` (``I_w`` about the origin), ``bias = [w x (w x r); w x I_w w]`` and the
weight's moment ``r x g`` (:func:`weight_moment`); ``robot.first_moment = None`` is the
centre-of-mass form above, decided statically.
:func:`rigid_minimal_accel` eliminates the tensions: the "real system" in minimal coordinates.

All functions are pure, for one configuration, and safe under ``jit``, ``vmap`` and ``grad``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr import rotations as rot
from jaxcdpr.kinematics import safe_norm
from jaxcdpr.robot import Robot, winch_friction

__all__ = [
    "pose_position",
    "pose_rotation",
    "rest_pose",
    "integrate_pose",
    "pose_error",
    "platform_cable_vectors",
    "cable_geometry",
    "wrench_matrix",
    "pose_inverse_kinematics",
    "length_rates",
    "length_accel_bias",
    "PoseFKSolution",
    "pose_forward_kinematics",
    "platform_mass_matrix",
    "centre_inertia",
    "origin_inertia",
    "platform_mass_inverse",
    "platform_bias",
    "platform_span",
    "rezeroed",
    "applied_wrench",
    "weight_moment",
    "point_payload",
    "rigid_minimal_accel",
    "rigid_winch_speeds",
    "rigid_winch_accel",
    "rigid_lift",
]


def pose_position(robot: Robot, pose: Array) -> Array:
    """The centre of mass ``p (d,)`` of a pose, m."""
    return pose[..., : robot.d]


def pose_rotation(robot: Robot, pose: Array) -> Array:
    """The platform's rotation matrix ``R (d, d)`` (platform to world); the identity on a point
    mass."""
    if not robot.rigid:
        return jnp.eye(robot.d, dtype=pose.dtype)
    if robot.d == 3:
        return rot.quat_to_matrix(pose[3:7])
    return rot.rotation_2d(pose[2])


def rest_pose(robot: Robot) -> Array:
    """The home pose, ``(pose_size,)``: ``home`` with ``home_orientation`` (planar ``home_angle``);
    ``home`` on a point mass."""
    if not robot.rigid:
        return robot.home
    orientation = jnp.reshape(robot.home_orientation, (-1,)).astype(robot.home.dtype)
    return jnp.concatenate([robot.home, orientation])


def integrate_pose(robot: Robot, pose: Array, twist: Array, dt) -> Array:
    """The pose after ``dt`` s at a constant ``twist``, ``(pose_size,)``.

    Spatial: ``p + v dt`` and ``exp(w dt) (x) quaternion`` (the exponential map: the quaternion
    stays unit to rounding, whatever ``dt``); planar and point mass: ``pose + twist dt``.
    """
    if robot.rigid and robot.d == 3:
        quat = rot.quat_integrate(pose[3:7], twist[3:6], dt)
        return jnp.concatenate([pose[:3] + twist[:3] * dt, quat])
    return pose + twist * dt


def pose_error(robot: Robot, pose_true: Array, pose_est: Array) -> Array:
    """Pose error in the tangent space, ``(twist_size,)``: ``[p_true - p_est; orientation
    error]`` with the rotation vector of ``R_true R_est^T`` (world frame, rad; planar the wrapped
    angle difference)."""
    dp = pose_position(robot, pose_true) - pose_position(robot, pose_est)
    if not robot.rigid:
        return dp
    if robot.d == 3:
        return jnp.concatenate([dp, rot.orientation_error(pose_true[3:7], pose_est[3:7])])
    return jnp.concatenate([dp, rot.angle_error(pose_true[2:3], pose_est[2:3])])


def _arms(robot: Robot, pose: Array) -> Array:
    """``s_i = R b_i``, ``(n, d)``, world frame (zeros on a point mass)."""
    if not robot.rigid:
        return jnp.zeros_like(robot.exit_points)
    return robot.attachments @ pose_rotation(robot, pose).T


def platform_cable_vectors(robot: Robot, pose: Array) -> Array:
    """Vectors ``a_i - p - R b_i`` from each attachment point to its exit point, ``(n, d)``, m."""
    return robot.exit_points - pose_position(robot, pose)[None, :] - _arms(robot, pose)


def cable_geometry(robot: Robot, pose: Array) -> tuple[Array, Array, Array]:
    """Cable lengths, directions and arms at a pose.

    Returns:
      ``lengths (n,)`` (m), ``units (n, d)`` unit vectors from each attachment toward its exit
      point, ``arms (n, d)`` the attachments ``s_i = R b_i`` relative to the centre of mass in
      the world frame (m; zeros on a point mass).
    """
    arms = _arms(robot, pose)
    vectors = robot.exit_points - pose_position(robot, pose)[None, :] - arms
    lengths = safe_norm(vectors)
    units = vectors / jnp.where(lengths > 0, lengths, 1.0)[:, None]
    return lengths, units, arms


def wrench_matrix(robot: Robot, pose: Array) -> Array:
    """The wrench matrix ``A``, ``(twist_size, n)``: the cables' wrench on the platform is ``A T``.

    Column ``i`` is ``[u_i; s_i x u_i]`` (spatial, 6 rows), ``[u_i; s_i x u_i]`` with the scalar
    planar moment (3 rows), or ``u_i`` on a point mass (``d`` rows).
    """
    _, units, arms = cable_geometry(robot, pose)
    if not robot.rigid:
        return units.T
    moments = rot.cross(arms, units)
    moments = moments if robot.d == 3 else moments[:, None]
    return jnp.concatenate([units, moments], axis=1).T


def pose_inverse_kinematics(robot: Robot, pose: Array) -> Array:
    """Winch angles ``theta_i = (||a_i - p - R b_i|| - l0_i) / r_i`` at a pose, ``(n,)``, rad."""
    lengths, _, _ = cable_geometry(robot, pose)
    return (lengths - robot.l0) / robot.winch_radius


def length_rates(robot: Robot, pose: Array, twist: Array) -> Array:
    """Cable length rates ``ldot = -A^T twist``, ``(n,)``, m/s."""
    return -(wrench_matrix(robot, pose).T @ twist)


def _angular_cross(robot: Robot, w: Array, s: Array) -> Array:
    """``w x s`` for an angular velocity ``w`` (``(3,)`` or planar ``(1,)``) and arms ``s``."""
    if robot.d == 3:
        return jnp.cross(w, s)
    return w[0] * jnp.stack([-s[..., 1], s[..., 0]], axis=-1)


def length_accel_bias(robot: Robot, pose: Array, twist: Array) -> Array:
    """The velocity part of the cable length accelerations, ``(n,)``, m/s^2.

    ``lddot = -A^T twistdot - Adot^T twist``; this is ``-Adot^T twist`` (``lddot`` at zero
    ``twistdot``): with ``c_i = v + w x s_i`` the attachment's velocity,
    ``(|c_i|^2 - (u_i . c_i)^2) / l_i - u_i . (w x (w x s_i))``.
    """
    lengths, units, arms = cable_geometry(robot, pose)
    d = robot.d
    v = twist[:d]
    if robot.rigid:
        w = twist[d:]
        c = v[None, :] + _angular_cross(robot, w, arms)
        centripetal = -jnp.sum(units * _angular_cross(robot, w, _angular_cross(robot, w, arms)), -1)
    else:
        c = jnp.broadcast_to(v, units.shape)
        centripetal = 0.0
    along = jnp.sum(units * c, axis=-1)
    return (jnp.sum(c * c, axis=-1) - along**2) / lengths + centripetal


class PoseFKSolution(NamedTuple):
    """Result of :func:`pose_forward_kinematics` (unpacks as ``pose, residual``).

    Attributes:
      pose: ``(pose_size,)`` the pose that best explains the cable lengths (unit quaternion).
      residual: ``()`` RMS cable-length residual over the encoders given, m; ``inf`` when fewer
        encoders than the pose's degrees of freedom (6 spatial, 3 planar) were given. Compare it
        with the encoder resolution ``r_i Delta_i``: far above it, the angles were not located.
    """

    pose: Array
    residual: Array


def pose_forward_kinematics(
    robot: Robot,
    theta: Array,
    guess: Array | None = None,
    *,
    iterations: int = 20,
    damping: float = 1e-9,
) -> PoseFKSolution:
    """The pose from the winch angles by Gauss-Newton on the pose, in the tangent space.

    Minimises ``sum_i (||a_i - p - R b_i|| - (l0_i + r_i theta_i))^2`` over the encoders given,
    with a fixed number of damped Gauss-Newton steps (jit- and vmap-safe): the Jacobian of the
    lengths with respect to a twist-like increment ``delta = [dp; dphi]`` (world frame) is
    ``-A^T``, and each step moves the pose by ``delta`` with the exponential map
    (:func:`integrate_pose` with ``dt = 1``), so the quaternion stays unit.

    Args:
      theta: ``(n,)`` winch angles, rad; ``nan`` entries are missing encoders (left out of the
        fit). At least 6 (planar 3; point mass ``d``) must be given.
      guess: ``(pose_size,)`` starting pose (e.g. the last one); default :func:`rest_pose`.
      iterations: number of Gauss-Newton steps (static).
      damping: Levenberg-Marquardt damping relative to the trace of the normal matrix.

    Returns:
      :class:`PoseFKSolution` ``(pose, residual)``.
    """
    given = ~jnp.isnan(theta)
    target = robot.l0 + robot.winch_radius * jnp.where(given, theta, 0.0)
    weight = given.astype(target.dtype)
    start = rest_pose(robot) if guess is None else guess
    start = start.astype(jnp.result_type(target, start))
    size = robot.twist_size

    def residual(pose):
        lengths, _, _ = cable_geometry(robot, pose)
        return weight * (lengths - target)

    def step(pose, _):
        a = wrench_matrix(robot, pose) * weight[None, :]
        normal = a @ a.T
        mu = damping * jnp.trace(normal)
        delta = jnp.linalg.solve(normal + mu * jnp.eye(size, dtype=pose.dtype), a @ residual(pose))
        return integrate_pose(robot, pose, delta, 1.0), None

    pose, _ = jax.lax.scan(step, start, None, length=iterations)
    res = residual(pose)
    count = jnp.sum(weight)
    rms = jnp.sqrt(jnp.sum(res * res) / jnp.maximum(count, 1.0))
    return PoseFKSolution(pose, jnp.where(count >= size, rms, jnp.inf))


# --------------------------------------------------------------------------------------------
# Dynamics of the platform


def _world_inertia(robot: Robot, pose: Array) -> Array:
    """``I_w = R I_b R^T`` (spatial ``(3, 3)``), the planar moment ``(1, 1)``."""
    if robot.d == 3:
        r = pose_rotation(robot, pose)
        return r @ robot.inertia @ r.T
    return jnp.reshape(robot.inertia, (1, 1))


def _moment_map(robot: Robot, pose: Array) -> Array:
    """``C`` with ``C f = r x f`` for the world first moment ``r = R s`` (kg m) and a force or
    acceleration ``f``: ``[r]x (3, 3)`` spatial, ``[[-r_y, r_x]] (1, 2)`` planar."""
    r = pose_rotation(robot, pose) @ robot.first_moment
    if robot.d == 3:
        return rot.skew(r)
    return jnp.stack([-r[1], r[0]])[None, :]


def _body_inertia_about_centre(robot: Robot) -> Array:
    """The body's inertia about its centre of mass, platform frame, by the parallel-axis
    theorem: ``I_O - (|s|^2 I - s s^T) / m`` (planar ``I_O - |s|^2 / m``)."""
    s = robot.first_moment
    if robot.d == 3:
        shift = (jnp.dot(s, s) * jnp.eye(3, dtype=s.dtype) - jnp.outer(s, s)) / robot.mass
        return robot.inertia - shift
    return robot.inertia - jnp.dot(s, s) / robot.mass


def platform_mass_matrix(robot: Robot, pose: Array) -> Array:
    """The platform's mass matrix ``diag(m I_d, I_w)``, ``(twist_size, twist_size)``, with
    ``I_w = R I_b R^T`` (planar the moment about the normal axis); ``m I_d`` on a point mass.

    With ``robot.first_moment`` ``s`` (an off-centre centre of mass, world ``r = R s``) it is
    ``[[m I, -[r]x], [[r]x, I_w]]`` (Newton-Euler about the frame's origin ``O``: ``m pdd -
    r x wd ... = F``, ``r x pdd + I_w wd ... = M_O``; ``I_w`` about ``O``), symmetric; planar
    the off-diagonal column ``[-r_y, r_x]``.
    """
    d = robot.d
    mass = robot.mass * jnp.eye(d, dtype=pose.dtype)
    if not robot.rigid:
        return mass
    inertia = _world_inertia(robot, pose)
    k = inertia.shape[0]
    if robot.first_moment is None:
        coupling = jnp.zeros((k, d), pose.dtype)
    else:
        coupling = _moment_map(robot, pose)
    top = jnp.concatenate([mass, coupling.T], axis=1)
    bottom = jnp.concatenate([coupling, inertia], axis=1)
    return jnp.concatenate([top, bottom], axis=0)


def centre_inertia(robot: Robot) -> Array:
    """The body's inertia about its centre of mass, platform frame: ``robot.inertia``, or with
    ``robot.first_moment`` that about the origin moved by the parallel-axis theorem (``(3,
    3)``; planar ``()``)."""
    return robot.inertia if robot.first_moment is None else _body_inertia_about_centre(robot)


def origin_inertia(robot: Robot, centre: Array) -> Array:
    """The inverse of :func:`centre_inertia`: ``robot.inertia`` for a body whose inertia about
    its centre of mass is ``centre`` (platform frame), ``centre`` itself without a
    ``robot.first_moment``, else ``centre + (|s|^2 I - s s^T) / m`` (planar ``+ |s|^2 / m``)."""
    s = robot.first_moment
    if s is None:
        return centre
    if robot.d == 3:
        return centre + (jnp.dot(s, s) * jnp.eye(3, dtype=s.dtype) - jnp.outer(s, s)) / robot.mass
    return centre + jnp.dot(s, s) / robot.mass


def platform_mass_inverse(robot: Robot, pose: Array, *, body_inverse: Array | None = None) -> Array:
    """The inverse mass matrix ``diag(I_d / m, R I_b^-1 R^T)``, ``(twist_size, twist_size)``.

    With ``robot.first_moment`` the block inverse of ``[[m I, C^T], [C, I_w]]`` (``C f = r x
    f``) through its Schur complement ``S = I_w - C C^T / m = R I_C R^T``, ``I_C`` the body's
    inertia about its centre of mass (parallel-axis theorem): ``[[I / m + C^T S^-1 C / m^2,
    -C^T S^-1 / m], [-S^-1 C / m, S^-1]]``.

    Args:
      body_inverse: the inverse of :func:`centre_inertia` (spatial ``(3, 3)``) if the caller
        has it (e.g. from :func:`jaxcdpr.linalg.spd_inverse`, no LAPACK call); ``None``:
        ``jnp.linalg.inv`` of it here.
    """
    d = robot.d
    inv_m = jnp.eye(d, dtype=pose.dtype) / robot.mass
    if not robot.rigid:
        return inv_m
    centre = centre_inertia(robot)
    if d == 3:
        r = pose_rotation(robot, pose)
        body = jnp.linalg.inv(centre) if body_inverse is None else body_inverse
        inv_i = r @ body @ r.T
    else:
        inv_i = jnp.reshape(1.0 / centre, (1, 1))
    k = inv_i.shape[0]
    if robot.first_moment is None:
        top = jnp.concatenate([inv_m, jnp.zeros((d, k), pose.dtype)], axis=1)
        bottom = jnp.concatenate([jnp.zeros((k, d), pose.dtype), inv_i], axis=1)
        return jnp.concatenate([top, bottom], axis=0)
    c = _moment_map(robot, pose)
    lower = -(inv_i @ c) / robot.mass  # -S^-1 C / m, (k, d)
    upper = inv_m + c.T @ inv_i @ c / robot.mass**2
    top = jnp.concatenate([upper, lower.T], axis=1)
    bottom = jnp.concatenate([lower, inv_i], axis=1)
    return jnp.concatenate([top, bottom], axis=0)


def platform_bias(robot: Robot, pose: Array, twist: Array) -> Array:
    """The velocity terms of the Newton-Euler equations, ``(twist_size,)``: the gyroscopic
    ``[0; w x I_w w]`` (zero on a planar platform and a point mass).

    With ``robot.first_moment`` (world ``r = R s``) also the centripetal force ``w x (w x r)``
    (planar ``-w^2 r``): ``[w x (w x r); w x I_w w]``, ``I_w`` about the frame's origin.
    """
    if not robot.rigid:
        return jnp.zeros_like(twist)
    d = robot.d
    w = twist[d:]
    if robot.first_moment is None:
        if d != 3:
            return jnp.zeros_like(twist)
        force = jnp.zeros_like(w)
    else:
        r = pose_rotation(robot, pose) @ robot.first_moment
        force = _angular_cross(robot, w, _angular_cross(robot, w, r))
    gyro = jnp.cross(w, _world_inertia(robot, pose) @ w) if d == 3 else jnp.zeros_like(w)
    return jnp.concatenate([force, gyro])


def platform_span(robot: Robot) -> Array:
    """RMS distance of the attachments from the centre of mass, ``sqrt(mean |b_i|^2)``, m: the
    lever arm of the cables on the platform (the scale of the rigid observers' angular
    defaults and of a moment's)."""
    return jnp.sqrt(jnp.mean(jnp.sum(robot.attachments**2, axis=-1)))


def rezeroed(robot: Robot, moved: Robot) -> Robot:
    """``moved`` (``robot`` with its exit or attachment points moved) with ``l0`` changed by
    its change of the cable lengths at the rest pose: the encoders were zeroed there, so the
    zero-reading length follows the geometry (a robot file's default ``l0_i = ||a_i - home -
    R_home b_i||``), each cable's offset from it (an ``l0`` given per cable) kept."""
    old = cable_geometry(robot, rest_pose(robot))[0]
    new = cable_geometry(moved, rest_pose(moved))[0]
    return dataclasses.replace(moved, l0=robot.l0 - old + new)


def applied_wrench(robot: Robot, pose: Array | None = None) -> Array:
    """The wrench on a platform besides the cables', ``[m g + f_ext; m_ext]``
    (``(twist_size,)``, N and N m, world frame, about the frame's origin): weight, external
    force and ``robot.external_moment`` (zero where ``None``).

    With ``robot.first_moment`` the weight acts at the centre of mass: its moment ``r x g``
    (world ``r = R s``) is added, which needs the ``pose`` (not read otherwise).
    """
    force = robot.mass * robot.gravity + robot.external_force
    nr = robot.twist_size - robot.d
    moment = jnp.zeros((nr,), force.dtype)
    if robot.external_moment is not None:
        moment = moment + robot.external_moment
    if robot.rigid and robot.first_moment is not None:
        if pose is None:
            raise ValueError("applied_wrench: a robot with a first_moment needs the pose")
        moment = moment + weight_moment(robot, pose)
    return jnp.concatenate([force, moment])


def weight_moment(robot: Robot, pose: Array) -> Array:
    """The weight's moment about the frame's origin, ``r x g`` with ``r = R s`` the world first
    moment (``robot.first_moment``; zero where ``None``), N m, ``(3,)`` spatial, ``(1,)``
    planar."""
    if robot.first_moment is None:
        return jnp.zeros((robot.twist_size - robot.d,), pose.dtype)
    return _moment_map(robot, pose) @ robot.gravity


def point_payload(robot: Robot, mass, position) -> Robot:
    """A rigid platform carrying a point payload of ``mass`` (kg) at ``position`` (``(d,)``, m,
    platform frame, from the frame's origin): the mass ``m + m_p``, the first moment ``s +
    m_p c_p`` (:attr:`jaxcdpr.Robot.first_moment`) and the inertia about the origin ``I_O +
    m_p (|c_p|^2 I - c_p c_p^T)`` (planar ``I_O + m_p |c_p|^2``). The frame, its origin (the
    pose) and the attachments stay; jit-, vmap- and grad-safe in ``mass`` and ``position``."""
    if not robot.rigid:
        raise ValueError("point_payload: a payload's position needs a rigid platform")
    position = jnp.asarray(position, robot.inertia.dtype)
    dist2 = jnp.dot(position, position)
    if robot.d == 3:
        shift = dist2 * jnp.eye(3, dtype=position.dtype) - jnp.outer(position, position)
    else:
        shift = dist2
    moment = mass * position
    first = moment if robot.first_moment is None else robot.first_moment + moment
    return dataclasses.replace(
        robot, mass=robot.mass + mass, first_moment=first, inertia=robot.inertia + mass * shift
    )


def rigid_winch_speeds(robot: Robot, pose: Array, twist: Array) -> Array:
    """Winch speeds consistent with a twist, ``thetad = -A^T twist / r``, ``(n,)``, rad/s."""
    return length_rates(robot, pose, twist) / robot.winch_radius


def rigid_winch_accel(robot: Robot, pose: Array, twist: Array, twistdot: Array) -> Array:
    """Winch accelerations ``thetadd = -(A^T twistdot + Adot^T twist) / r``, ``(n,)``, rad/s^2."""
    a = wrench_matrix(robot, pose)
    return (length_accel_bias(robot, pose, twist) - a.T @ twistdot) / robot.winch_radius


def rigid_minimal_accel(robot: Robot, pose: Array, twist: Array, tau: Array) -> Array:
    """The platform's acceleration in minimal coordinates (the "real system"), ``(twist_size,)``.

    Newton-Euler with the winches' reflected inertia: the winch speeds and accelerations follow
    the twist (:func:`rigid_winch_speeds`, :func:`rigid_winch_accel`), the tensions are read off
    the winches, ``T = (Jm thetadd - tau + friction(thetad)) / r``, and substituting them in
    ``M twistdot + bias = [m g + f_ext; 0] + A T`` gives

        (M + A diag(Jm / r^2) A^T) twistdot
            = [m g + f_ext; 0] - bias + A ((friction - tau) / r + Jm (-Adot^T twist) / r^2).

    Args:
      pose: ``(pose_size,)`` pose; twist: ``(twist_size,)`` twist (world-frame ``w``).
      tau: ``(n,)`` motor torques, N m, positive in the pay-out direction.
    """
    r, jm = robot.winch_radius, robot.motor_inertia
    a = wrench_matrix(robot, pose)
    thetad = rigid_winch_speeds(robot, pose, twist)
    bias_l = length_accel_bias(robot, pose, twist)  # -Adot^T twist
    reflected = (a * (jm / r**2)) @ a.T
    lhs = platform_mass_matrix(robot, pose) + reflected
    winch = (winch_friction(robot, thetad) - tau) / r + jm * bias_l / r**2
    rhs = applied_wrench(robot, pose) - platform_bias(robot, pose, twist) + a @ winch
    return jnp.linalg.solve(lhs, rhs)


def rigid_lift(robot: Robot, pose: Array, twist: Array) -> tuple[Array, Array]:
    """Lift a minimal state to consistent redundant coordinates ``q = [pose; theta]``
    (``(pose_size + n,)``) and ``qd = [twist; thetad]`` (``(twist_size + n,)``)."""
    q = jnp.concatenate([pose, pose_inverse_kinematics(robot, pose)])
    qd = jnp.concatenate([twist, rigid_winch_speeds(robot, pose, twist)])
    return q, qd
