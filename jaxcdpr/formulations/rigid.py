"""The three formulations on a rigid platform (SPEC section 6), in redundant coordinates.

Coordinates ``q = [pose; theta]`` and velocities ``qd = [twist; thetad]``: spatial ``pose = [p;
quaternion]`` (7) and ``twist = [v; w]`` (6, ``w`` in the world frame), so ``q`` has ``7 + n``
entries and ``qd`` ``6 + n``; planar ``[x, y, phi]`` and ``[vx, vy, wz]`` (3 each). The
coordinates move by ``qdot = N(q) qd`` (:func:`rigid_coordinate_rates`: ``quaternion' = 0.5 [0,
w] (x) quaternion``), not ``qdot = qd``.

The model is ``M(q) qdd + J^T lambda = f - bias`` with

- ``M = diag(m I, I_w, Jm)``, ``I_w = R I_b R^T`` (planar the moment), ``bias = [0; w x I_w w;
  0]`` (the gyroscopic term), ``f = [m g + f_ext; 0; tau - friction(thetad)]``; with
  ``robot.first_moment`` the platform block couples translation and rotation and ``f`` has the
  weight's moment (:func:`jaxcdpr.platforms.platform_mass_matrix`,
  :func:`~jaxcdpr.platforms.platform_bias`, :func:`~jaxcdpr.platforms.applied_wrench`);
- the cable constraints ``Phi_i = ||a_i - p - R b_i||^2 - (l0_i + r_i theta_i)^2`` with the
  velocity Jacobian ``J = [-2 l_i A_i^T, -2 diag(r (l0 + r theta))]`` (``Phi_dot = J qd``; ``A``
  the wrench matrix, ``l_i`` the geometric lengths) and ``Jdot qd = 2 ldot^2 - 2 l Adot^T twist
  - 2 r^2 thetad^2``;
- the projection model (:func:`rigid_projection_accel`, the "real system") eliminates the
  constraints exactly (:func:`jaxcdpr.platforms.rigid_minimal_accel`); the penalty and
  Udwadia-Kalaba (Baumgarte) models solve the ``n x n`` multiplier system of their point-mass
  versions (:mod:`jaxcdpr.formulations.base`), with the same parameters.

**The unit-quaternion norm.** It is one more constraint of the redundant coordinates, ``psi =
|quaternion|^2 - 1 = 0``, but in the velocities ``qd = [v; w; thetad]`` its velocity Jacobian is
zero: the kinematics ``0.5 [0, w] (x) quaternion`` are orthogonal to the quaternion, so they
keep its norm whatever the forces, and no force can (or needs to) enforce it. We hold it
kinematically, in two ways: the rotation matrix is the homogeneous one of ``quaternion /
|quaternion|`` (:func:`jaxcdpr.rotations.quat_to_matrix`), so the dynamics do not depend on the
norm at all; and the integrators advance the quaternion by the exponential map
(:func:`jaxcdpr.platforms.integrate_pose`, :func:`rigid_integrate_coordinates`), which keeps it
unit to rounding. For a general ODE integrator on ``x = [qd; q]``
(:func:`rigid_vector_field`), :func:`rigid_coordinate_rates` can add a Baumgarte-like term
``-0.5 k psi quaternion`` (``psi' = -k psi``); its default ``k = 0`` leaves the exact
kinematics (norm drift of the integrator's order only).

Dispatch: the point-mass functions (``projection_accel``, ``penalty_accel``,
``udwadia_kalaba_accel``, their ``*_and_jacobian``, ``multipliers``, ``cable_tensions``,
``vector_field``) hand a rigid robot to this module once, at their top (``robot.rigid`` is
static), so every path that takes a :class:`jaxcdpr.Formulation` takes a rigid robot too.
The Jacobians in the redundant coordinates (:func:`rigid_linearize`, what
``Formulation.linearize`` returns) are ``jax.jacfwd`` of the accelerations. The rigid
observers need them in tangent coordinates (``dphi`` for the quaternion): for the penalty and
Udwadia-Kalaba (Cholesky) models that Jacobian is analytic,
:func:`jaxcdpr.formulations.rigid_jacobian.rigid_multiplier_accel_and_jacobian` (the
multipliers differentiated through the same ``n x n`` solve, the winch columns in closed form,
one ``jax.jacfwd`` over the ``2 twist_size`` platform directions of the pose's geometry only).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array
from jax.scipy.linalg import solve_triangular

from jaxcdpr import platforms as pf
from jaxcdpr import rotations as rot
from jaxcdpr.robot import Robot, winch_friction

__all__ = [
    "split_rigid",
    "rigid_constraints",
    "rigid_constraint_jacobian",
    "rigid_constraint_velocity_term",
    "rigid_projection_accel",
    "rigid_penalty_accel",
    "rigid_udwadia_kalaba_accel",
    "rigid_multipliers",
    "rigid_cable_tensions",
    "rigid_linearize",
    "rigid_coordinate_rates",
    "rigid_vector_field",
    "rigid_integrate_coordinates",
    "quaternion_norm_error",
]


def split_rigid(robot: Robot, q: Array, qd: Array) -> tuple[Array, Array, Array, Array]:
    """``(pose, theta, twist, thetad)`` from ``q = [pose; theta]`` and ``qd = [twist; thetad]``."""
    k, t = robot.pose_size, robot.twist_size
    return q[:k], q[k:], qd[:t], qd[t:]


def _winch_lengths(robot: Robot, theta: Array) -> Array:
    return robot.l0 + robot.winch_radius * theta


def rigid_constraints(robot: Robot, q: Array) -> Array:
    """Cable constraints ``Phi_i = ||a_i - p - R b_i||^2 - (l0_i + r_i theta_i)^2``, ``(n,)``."""
    pose, theta = q[: robot.pose_size], q[robot.pose_size :]
    v = pf.platform_cable_vectors(robot, pose)
    return jnp.sum(v * v, axis=-1) - _winch_lengths(robot, theta) ** 2


def rigid_constraint_jacobian(robot: Robot, q: Array) -> Array:
    """Velocity Jacobian ``J`` with ``Phi_dot = J qd``, ``(n, twist_size + n)``:
    ``[-2 l_i A_i^T, -2 diag(r (l0 + r theta))]``."""
    pose, theta = q[: robot.pose_size], q[robot.pose_size :]
    lengths, _, _ = pf.cable_geometry(robot, pose)
    a = pf.wrench_matrix(robot, pose)
    jw = jnp.diag(-2.0 * robot.winch_radius * _winch_lengths(robot, theta))
    return jnp.concatenate([-2.0 * lengths[:, None] * a.T, jw], axis=1)


def rigid_constraint_velocity_term(robot: Robot, q: Array, qd: Array) -> Array:
    """``Jdot qd`` of ``Phi_ddot = J qdd + Jdot qd``, ``(n,)``: ``2 ldot^2 + 2 l (-Adot^T twist)
    - 2 r^2 thetad^2`` (``ldot = -A^T twist`` the geometric length rates)."""
    pose, _, twist, thetad = split_rigid(robot, q, qd)
    lengths, _, _ = pf.cable_geometry(robot, pose)
    ldot = pf.length_rates(robot, pose, twist)
    bias = pf.length_accel_bias(robot, pose, twist)
    return 2.0 * ldot**2 + 2.0 * lengths * bias - 2.0 * (robot.winch_radius * thetad) ** 2


def _free_accel(robot: Robot, q: Array, qd: Array, tau: Array):
    """``M^-1 (f - bias)`` and the blocks of ``M^-1`` (platform matrix, winch diagonal)."""
    pose, _, twist, thetad = split_rigid(robot, q, qd)
    minv = pf.platform_mass_inverse(robot, pose)
    wrench = pf.applied_wrench(robot, pose) - pf.platform_bias(robot, pose, twist)
    inv_jm = 1.0 / robot.motor_inertia
    winch = tau - winch_friction(robot, thetad)
    return jnp.concatenate([minv @ wrench, inv_jm * winch]), minv, inv_jm


def _multiplier_accel(robot, q, qd, tau, damping, stiffness, compliance):
    """``qdd = M^-1 (f - bias - J^T lambda)`` with ``(J M^-1 J^T + c I) lambda = J M^-1 (f -
    bias) + Jdot qd + b J qd + k Phi`` (penalty: ``(2 xi omega, omega^2, 1 / alpha)``;
    Udwadia-Kalaba: ``(2 chi, phi^2, 0)``)."""
    t = robot.twist_size
    free, minv, inv_jm = _free_accel(robot, q, qd, tau)
    jac = rigid_constraint_jacobian(robot, q)
    jp, jw = jac[:, :t], jac[:, t:]
    minv_jt = jnp.concatenate([minv @ jp.T, inv_jm[:, None] * jw.T], axis=0)  # M^-1 J^T
    lhs = jac @ minv_jt + compliance * jnp.eye(robot.n, dtype=q.dtype)
    rhs = (
        jac @ (free + damping * qd)
        + rigid_constraint_velocity_term(robot, q, qd)
        + stiffness * rigid_constraints(robot, q)
    )
    lam = jnp.linalg.solve(lhs, rhs)
    return free - minv_jt @ lam


def rigid_projection_accel(robot: Robot, params, q: Array, qd: Array, tau: Array) -> Array:
    """The projection model (the "real system") in the shared signature, ``(twist_size + n,)``.

    Only the pose and twist are read; ``twistdot`` from
    :func:`jaxcdpr.platforms.rigid_minimal_accel`, the winch accelerations that follow
    (:func:`jaxcdpr.platforms.rigid_winch_accel`). ``params`` is ignored.
    """
    del params
    pose, _, twist, _ = split_rigid(robot, q, qd)
    twistdot = pf.rigid_minimal_accel(robot, pose, twist, tau)
    return jnp.concatenate([twistdot, pf.rigid_winch_accel(robot, pose, twist, twistdot)])


def rigid_penalty_accel(robot: Robot, params, q: Array, qd: Array, tau: Array) -> Array:
    """The penalty formulation on a rigid platform, ``(twist_size + n,)``.

    Args:
      params: :class:`jaxcdpr.PenaltyParams` ``(alpha, xi, omega)``, as on a point mass.
      q: ``(pose_size + n,)``; qd: ``(twist_size + n,)``; tau: ``(n,)`` N m.
    """
    alpha, xi, omega = params
    return _multiplier_accel(robot, q, qd, tau, 2.0 * xi * omega, omega**2, 1.0 / alpha)


def rigid_udwadia_kalaba_accel(
    robot: Robot, params, q: Array, qd: Array, tau: Array, *, method: str = "cholesky"
) -> Array:
    """Udwadia-Kalaba with Baumgarte terms on a rigid platform, ``(twist_size + n,)``.

    ``J qdd = b = -Jdot qd - 2 chi J qd - phi^2 Phi`` by Gauss's principle: ``qdd = a + M^-1 J^T
    (J M^-1 J^T)^-1 (b - J a)`` (``method="cholesky"``), or with the Moore-Penrose pseudoinverse
    of ``J L^-T`` (``M = L L^T``; ``"pinv"``, the paper's eq. 11), ``a = M^-1 (f - bias)``.

    Args:
      params: :class:`jaxcdpr.BaumgarteParams` ``(chi, phi)``.
    """
    chi, phi = params
    if method == "cholesky":
        return _multiplier_accel(robot, q, qd, tau, 2.0 * chi, phi**2, 0.0)
    if method != "pinv":
        raise ValueError(f"method: expected 'pinv' or 'cholesky', got {method!r}")
    t = robot.twist_size
    free, _, _ = _free_accel(robot, q, qd, tau)
    jac = rigid_constraint_jacobian(robot, q)
    b = (
        -rigid_constraint_velocity_term(robot, q, qd)
        - 2.0 * chi * (jac @ qd)
        - phi**2 * rigid_constraints(robot, q)
    )
    pose = q[: robot.pose_size]
    chol = jnp.linalg.cholesky(pf.platform_mass_matrix(robot, pose))
    sqrt_jm = jnp.sqrt(robot.motor_inertia)
    # B = J L^-T, blockwise: the platform block by a triangular solve, the winches diagonal.
    bp = solve_triangular(chol, jac[:, :t].T, lower=True).T
    bmat = jnp.concatenate([bp, jac[:, t:] / sqrt_jm], axis=1)
    y = jnp.linalg.pinv(bmat) @ (b - jac @ free)
    correction_p = solve_triangular(chol.T, y[:t], lower=False)
    return free + jnp.concatenate([correction_p, y[t:] / sqrt_jm])


def rigid_multipliers(robot: Robot, q: Array, qd: Array, qdd: Array, tau: Array) -> Array:
    """Multipliers ``lambda`` read off the winch rows, ``(n,)``: ``(Jm thetadd - tau +
    friction(thetad)) / (2 r (l0 + r theta))`` (as on a point mass)."""
    _, theta, _, thetad = split_rigid(robot, q, qd)
    thetadd = qdd[robot.twist_size :]
    r = robot.winch_radius
    winch = tau - winch_friction(robot, thetad)
    return (robot.motor_inertia * thetadd - winch) / (2.0 * r * _winch_lengths(robot, theta))


def rigid_cable_tensions(robot: Robot, q: Array, qd: Array, qdd: Array, tau: Array) -> Array:
    """Cable tensions ``T_i = 2 lambda_i ||a_i - p - R b_i||``, ``(n,)``, N; positive when the
    cable pulls the attachment toward its exit point (equal to ``(Jm thetadd - tau +
    friction) / r`` where the constraints hold)."""
    lengths, _, _ = pf.cable_geometry(robot, q[: robot.pose_size])
    return 2.0 * rigid_multipliers(robot, q, qd, qdd, tau) * lengths


def rigid_linearize(accel, robot: Robot, params, q: Array, qd: Array, tau: Array):
    """``(qdd, d qdd / d [qd, q])`` by one ``jax.jacfwd``: ``(twist_size + n,)`` and
    ``(twist_size + n, twist_size + pose_size + 2 n)`` (columns in the order ``x = [qd; q]``)."""
    k = qd.shape[-1]

    def acc(x):
        value = accel(robot, params, x[k:], x[:k], tau)
        return value, value

    jac, value = jax.jacfwd(acc, has_aux=True)(jnp.concatenate([qd, q]))
    return value, jac


def rigid_coordinate_rates(robot: Robot, q: Array, qd: Array, *, norm_gain=0.0) -> Array:
    """``qdot = N(q) qd``, ``(pose_size + n,)``: ``[v; 0.5 [0, w] (x) quaternion - 0.5 k psi
    quaternion; thetad]`` with ``psi = |quaternion|^2 - 1`` and ``k = norm_gain`` (1/s; see the
    module's note on the norm); planar ``qdot = qd``."""
    if robot.d == 2:
        return qd
    pose, _, twist, thetad = split_rigid(robot, q, qd)
    quat = pose[3:7]
    rate = rot.quat_rate(quat, twist[3:]) - 0.5 * norm_gain * quaternion_norm_error(q) * quat
    return jnp.concatenate([twist[:3], rate, thetad])


def quaternion_norm_error(q: Array) -> Array:
    """``|quaternion|^2 - 1`` of spatial rigid coordinates ``q = [p; quaternion; theta]``."""
    quat = q[3:7]
    return jnp.sum(quat * quat) - 1.0


def rigid_vector_field(accel, robot: Robot, params, *, norm_gain=0.0):
    """First-order form ``xdot = [qdd; N(q) qd]`` on ``x = [qd; q]`` (sizes ``twist_size + n``
    then ``pose_size + n``).

    Returns:
      ``F(x, tau)``.
    """
    k = robot.num_velocities

    def field(x: Array, tau: Array) -> Array:
        qd, q = x[..., :k], x[..., k:]
        rates = rigid_coordinate_rates(robot, q, qd, norm_gain=norm_gain)
        return jnp.concatenate([accel(robot, params, q, qd, tau), rates], axis=-1)

    return field


def rigid_integrate_coordinates(robot: Robot, q: Array, qd: Array, dt) -> Array:
    """``q`` after ``dt`` s at constant ``qd``: the pose by the exponential map
    (:func:`jaxcdpr.platforms.integrate_pose`), ``theta + thetad dt``, ``(pose_size + n,)``."""
    pose, theta, twist, thetad = split_rigid(robot, q, qd)
    return jnp.concatenate([pf.integrate_pose(robot, pose, twist, dt), theta + thetad * dt])
