"""The analytic linearisation of the rigid multiplier models (penalty, Udwadia-Kalaba Cholesky).

The rigid observers' prediction needs ``qdd`` and its Jacobian in TANGENT coordinates, ``d qdd
/ d [twist; thetad; dp; dphi; theta]`` (``dphi`` the world-frame rotation vector of
``exp(dphi) (x) quaternion``, as :func:`jaxcdpr.rigid_state.retract`; planar the angle itself).
The models are ``qdd = free - G lambda`` (:mod:`jaxcdpr.formulations.rigid`), ``G = M^-1 J^T``,
``S lambda = rhs`` with ``S = J G + c I`` and ``rhs = J (free + b qd) + Jdot qd + k Phi``.
Differentiating the system at a fixed factor of ``S``,

    d lambda = S^-1 (d rhs - dS lambda),      d qdd = d free - dG lambda - G d lambda,

one ``n x n`` inverse (:func:`jaxcdpr.linalg.spd_inverse`) for the value and all ``2 (t + n)``
columns (``t`` the twist size). The columns split in two kinds:

- the winch directions ``theta`` and ``thetad`` (``2 n`` columns) are diagonal and in closed
  form: ``J``'s winch block is ``-2 diag(r w)`` (``w = l0 + r theta``), ``Jdot qd`` has ``-2 r^2
  thetad^2``, ``Phi`` has ``-w^2`` and the winch accelerations ``(tau - friction(thetad)) /
  Jm``;
- the platform directions (the twist and the pose tangent, ``2 t`` columns) go through the
  pose's geometry (``J_p = -2 [V, S x V]`` with ``V`` the cable vectors, ``M^-1(pose)``, the
  gyroscopic term, ``Jdot qd``) of the two platform-dependent pieces at a fixed ``lambda``,
  ``accel = M^-1 (f - bias - J_p^T lambda)`` and ``res = rhs - S lambda``. Without a
  ``first_moment`` (a static check) they are in closed form, batched over the cables: with
  ``d s_i = dphi x s_i``, ``d v_i = -dp - dphi x s_i``, ``d R = [dphi]x R`` (so ``d I_w =
  [dphi]x I_w - I_w [dphi]x`` and the same for ``M^-1``'s block), ``f`` constant and the bias
  ``[0; w x I_w w]`` (planar zero, ``M^-1`` constant); ``d res = J_p (d accel + b d twist) +
  dJ_p (accel + b twist) + d Jdot qd + k d Phi``, whose pose columns are
  ``2 (y_l + y_a x s_i + w x (w x s_i) - k v_i)`` (``dp``; ``y = accel + b twist``, ``u`` and
  ``w`` the linear and angular velocity) and ``s_i x (2 (y_l + y_a x e_i + w x (w x s_i) -
  k v_i) + 4 c_i x w - 2 (v_i x w) x w)`` (``dphi``; ``e_i = a_i - p``, ``c_i = u + w x
  s_i``).
  With a ``first_moment`` (the coupled mass matrix, the weight's moment, the centripetal
  force) one ``jax.jacfwd`` over those ``2 t`` directions. (``d Phi / d pose`` along the
  tangent is ``J_p`` itself, as ``Phi_dot = J qd`` with the world-frame ``dphi`` matching
  ``w``.)

(``rhs - S lambda`` is ``J_p (qdd_p + b twist) + Jdot qd + k Phi`` there, ``qdd_p`` the
first piece.) ``M^-1`` takes the body's inverse inertia from the unrolled
:func:`~jaxcdpr.linalg.spd_inverse` (no LAPACK call). Against one ``jax.jacfwd`` of the whole
prediction, the rigid EKF-P step on the 8-cable platform is 1.1x-1.55x faster
(``benchmarks/rigid.py --only step-cost``, interleaved, on a loaded machine); the closed-form
platform columns take that step from 225 kernels to 194 and the jitted linearisation alone 2x
faster; the step's cost moves within the shared machine's noise (``docs/rigid-observers.md``).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr import platforms as pf
from jaxcdpr import rotations as rot
from jaxcdpr.formulations.base import Formulation
from jaxcdpr.formulations.penalty import penalty_accel_and_jacobian
from jaxcdpr.formulations.udwadia_kalaba import udwadia_kalaba_accel_and_jacobian
from jaxcdpr.linalg import spd_inverse
from jaxcdpr.robot import Robot, winch_friction, winch_friction_slope

__all__ = [
    "moved_pose",
    "rigid_multiplier_accel_and_jacobian",
    "rigid_penalty_tangent_jacobian",
    "rigid_udwadia_kalaba_tangent_jacobian",
    "rigid_tangent_linearizer",
]


def moved_pose(robot: Robot, pose: Array, delta: Array) -> Array:
    """The pose moved by a tangent ``delta = [dp; dphi]`` (``(twist_size,)``): ``p + dp`` and
    ``exp(dphi) (x) quaternion`` (world frame, not normalised: the rotation matrix is
    homogeneous in the quaternion); planar ``pose + delta``."""
    if robot.d == 3:
        quat = rot.quat_multiply(rot.quat_from_rotvec(delta[3:]), pose[3:7])
        return jnp.concatenate([pose[:3] + delta[:3], quat])
    return pose + delta


def _spin(robot: Robot, w: Array, s: Array) -> Array:
    """``w x s_i`` for the rows ``s_i`` of ``s`` (``(n, d)``); planar ``w`` is ``(1,)``."""
    if robot.d == 3:
        return jnp.cross(w[None, :], s)
    return w[0] * jnp.stack([-s[:, 1], s[:, 0]], axis=-1)


def _platform_geometry(robot: Robot, pose: Array, twist: Array, body_inverse: Array):
    """``(M^-1, f - bias, J_p, Jdot qd's platform part, Phi's platform part)`` at a pose and
    twist: ``J_p = -2 [V, S x V]`` (``V`` rows ``v_i = a_i - p - s_i``, ``s_i = R b_i``), ``2
    |c_i|^2 - 2 v_i . (w x (w x s_i))`` with ``c_i = v + w x s_i``, and ``|v_i|^2``. All
    polynomial in the pose but ``M^-1``."""
    d = robot.d
    vec = pf.platform_cable_vectors(robot, pose)
    s = robot.attachments @ pf.pose_rotation(robot, pose).T
    moments = rot.cross(s, vec)
    jp = -2.0 * jnp.concatenate([vec, moments if d == 3 else moments[:, None]], axis=1)
    v, w = twist[:d], twist[d:]
    c = v[None, :] + _spin(robot, w, s)
    centripetal = jnp.sum(vec * _spin(robot, w, _spin(robot, w, s)), axis=-1)
    jd = 2.0 * jnp.sum(c * c, axis=-1) - 2.0 * centripetal
    minv = pf.platform_mass_inverse(robot, pose, body_inverse=body_inverse)
    force = pf.applied_wrench(robot, pose) - pf.platform_bias(robot, pose, twist)
    return minv, force, jp, jd, jnp.sum(vec * vec, axis=-1)


def _spatial_platform_jacobian(robot, pose, twist, lam, pieces, damping, stiffness):
    """The closed-form ``(d accel, d res)`` (``(6, 12)``, ``(n, 12)``, columns ``[du; dw; dp;
    dphi]``) of :func:`rigid_multiplier_accel_and_jacobian`'s platform pieces at a fixed
    ``lambda`` on a spatial platform without a ``first_moment`` (``pieces`` its ``(M^-1, f -
    bias, J_p, accel)``), batched over the cables as the module explains."""
    minv, force, jp, accel = pieces
    rmat = pf.pose_rotation(robot, pose)
    s = robot.attachments @ rmat.T
    e = robot.exit_points - pose[None, :3]  # a_i - p; s_i x v_i = s_i x e_i
    vec = e - s
    u, w = twist[:3], twist[3:]
    y = accel + damping * twist
    eye = jnp.eye(3, dtype=pose.dtype)
    inertia = rmat @ robot.inertia @ rmat.T  # I_w
    inv_i, h = minv[3:, 3:], inertia @ w
    sigma = lam @ s
    g_m = (force - jp.T @ lam)[3:]
    # one batch of skew matrices: [w]x, [y_a]x, [u]x, [h]x, [sigma]x, [g_m]x, [accel_a]x
    sk = rot.skew(jnp.stack([w, y[3:], u, h, sigma, g_m, accel[3:]]))
    # the crosses with one vector as products: [w x s_i, y_a x s_i, u x s_i], [.. e_i ..]
    spins = jnp.einsum("nk,mjk->nmj", jnp.concatenate([s, e]), sk[:3])
    ws, ys, us, ye = (
        spins[: robot.n, 0],
        spins[: robot.n, 1],
        spins[: robot.n, 2],
        spins[robot.n :, 1],
    )
    iw = inertia @ sk[0]  # I_w [w]x; [w]x I_w = -iw^T
    lam_es = (s * lam[:, None]).T @ e - jnp.dot(lam, jnp.sum(s * e, -1)) * eye
    # [w]x [h]x = h w^T - (w . h) I
    gyro = jnp.outer(h, w) - jnp.dot(w, h) * eye - sk[0] @ iw
    ang = inv_i @ jnp.concatenate([sk[3] + iw.T, -2.0 * sk[4], sk[5] + 2.0 * lam_es + gyro], axis=1)
    lin = jnp.concatenate([(-2.0 * jnp.sum(lam)) * eye, 2.0 * sk[4]], axis=1) / robot.mass
    zero = jnp.zeros((3, 3), pose.dtype)
    dq_p = jnp.block([[zero, zero, lin], [zero, ang[:, :6], ang[:, 6:] - sk[6]]])
    c = u[None, :] + ws
    w2, ds, dv, sv = jnp.dot(w, w), s @ w, vec @ w, jnp.sum(s * vec, -1)
    q = w[None, :] * ds[:, None] - w2 * s  # w x (w x s_i)
    # s_i x c_i = -u x s_i + |s_i|^2 w - (s_i . w) s_i
    s_c = -us + jnp.sum(s * s, -1)[:, None] * w - ds[:, None] * s
    jd_w = 4.0 * s_c - 2.0 * (vec * ds[:, None] + s * dv[:, None] - 2.0 * sv[:, None] * w)
    grad_p = 2.0 * (y[:3] + ys + q - stiffness * vec)
    # c_i x w = u x w + |w|^2 s_i - (s_i . w) w;  (v_i x w) x w = (v_i . w) w - |w|^2 v_i
    c_w = jnp.cross(u, w) + w2 * s - ds[:, None] * w
    v_w_w = dv[:, None] * w - w2 * vec
    arm = 2.0 * (y[:3] + ye + q - stiffness * vec) + 4.0 * c_w - 2.0 * v_w_w
    extra = jnp.concatenate([4.0 * c, jd_w, grad_p, jnp.cross(s, arm)], axis=1)
    twist_cols = damping * jnp.eye(6, 12, dtype=pose.dtype)  # d (b twist)
    return dq_p, jp @ (dq_p + twist_cols) + extra


def _planar_platform_jacobian(robot, pose, twist, lam, pieces, damping, stiffness):
    """:func:`_spatial_platform_jacobian` on a planar platform (``(3, 6)``, ``(n, 6)``): ``M^-1``
    constant, no bias; ``perp(x) = [-x_y, x_x]`` (``d s_i = perp(s_i) dphi``)."""
    minv, _, jp, accel = pieces
    s = robot.attachments @ pf.pose_rotation(robot, pose).T
    e = robot.exit_points - pose[None, :2]
    vec = e - s
    u, w = twist[:2], twist[2]

    def perp(x):
        return jnp.stack([-x[..., 1], x[..., 0]], axis=-1)

    sigma, se = lam @ s, jnp.sum(s * e, -1)
    lin = jnp.concatenate([-jnp.sum(lam) * jnp.eye(2, dtype=pose.dtype), -perp(sigma)[:, None]], 1)
    ang = jnp.concatenate([-perp(sigma), jnp.dot(-lam, se)[None]])[None, :]
    dq_p = jnp.concatenate(
        [jnp.zeros((3, 3), pose.dtype), 2.0 * minv @ jnp.concatenate([lin, ang])], 1
    )
    y = accel + damping * twist
    ps = perp(s)
    c = u[None, :] + w * ps
    sv, cs = jnp.sum(s * vec, -1), jnp.sum(c * s, -1)
    jd_w = 4.0 * jnp.sum(c * ps, -1) + 4.0 * w * sv
    grad_p = 2.0 * (y[:2] + y[2] * ps - w * w * s - stiffness * vec)
    grad_phi = 2.0 * (ps @ y[:2] + y[2] * se) - 4.0 * w * cs
    grad_phi = grad_phi + 2.0 * (w * w - stiffness) * jnp.sum(vec * ps, -1)
    extra = jnp.concatenate([4.0 * c, jd_w[:, None], grad_p, grad_phi[:, None]], axis=1)
    twist_cols = damping * jnp.eye(3, 6, dtype=pose.dtype)  # d (b twist)
    return dq_p, jp @ (dq_p + twist_cols) + extra


def rigid_multiplier_accel_and_jacobian(
    robot: Robot, q: Array, qd: Array, tau: Array, damping, stiffness, compliance
) -> tuple[Array, Array]:
    """The rigid multiplier model's accelerations and their tangent Jacobian.

    ``qdd = M^-1 (f - bias - J^T lambda)``, ``(J M^-1 J^T + c I) lambda = J (M^-1 (f - bias) +
    b qd) + Jdot qd + k Phi`` (as :mod:`jaxcdpr.formulations.rigid`; penalty ``(b, k, c) = (2
    xi omega, omega^2, 1 / alpha)``, Udwadia-Kalaba ``(2 chi, phi^2, 0)``), differentiated as
    the module explains.

    Args:
      q: ``(pose_size + n,)`` ``[pose; theta]``; qd: ``(twist_size + n,)`` ``[twist; thetad]``;
      tau: ``(n,)`` N m.

    Returns:
      ``qdd (t + n,)`` and ``d qdd / d [twist; thetad; dp; dphi; theta]``, ``(t + n, 2 (t +
      n))`` (``t = twist_size``; the tangent of :func:`jaxcdpr.rigid_state.retract`). Needs
      positive inertias and, for ``c = 0``, every cable of positive length.
    """
    t, n, k = robot.twist_size, robot.n, robot.pose_size
    pose, theta, twist, thetad = q[:k], q[k:], qd[:t], qd[t:]
    r = robot.winch_radius
    inv_jm = 1.0 / robot.motor_inertia
    w = robot.l0 + r * theta
    jw = -2.0 * r * w  # J's winch block, diagonal
    slope = winch_friction_slope(robot, thetad) * inv_jm
    free_w = (tau - winch_friction(robot, thetad)) * inv_jm
    body_inverse = spd_inverse(pf.centre_inertia(robot))[0] if robot.d == 3 else None
    minv, force, jp, jd, phi_p = _platform_geometry(robot, pose, twist, body_inverse)
    free_p = minv @ force
    lhs = jp @ minv @ jp.T + jnp.diag(jw * jw * inv_jm + compliance)
    rhs = (
        jp @ (free_p + damping * twist)
        + jw * (free_w + damping * thetad)
        + jd
        - 2.0 * (r * thetad) ** 2
        + stiffness * (phi_p - w * w)
    )
    s_inv, _ = spd_inverse(lhs)
    lam = s_inv @ rhs
    qdd_p = minv @ (force - jp.T @ lam)
    qdd_w = free_w - jw * lam * inv_jm

    if robot.first_moment is None:  # closed form (static check)
        closed = _spatial_platform_jacobian if robot.d == 3 else _planar_platform_jacobian
        pieces = (minv, force, jp, qdd_p)
        dq_p, dres = closed(robot, pose, twist, lam, pieces, damping, stiffness)
    else:

        def platform(z):  # the platform-dependent pieces at a fixed lambda
            moved = moved_pose(robot, pose, z[t:])
            mi, f, j, jdq, ph = _platform_geometry(robot, moved, twist + z[:t], body_inverse)
            accel = mi @ (f - j.T @ lam)  # rhs - S lambda = J (qdd + b qd) + Jdot qd + k Phi
            return accel, j @ (accel + damping * (twist + z[:t])) + jdq + stiffness * ph

        dq_p, dres = jax.jacfwd(platform)(jnp.zeros((2 * t,), q.dtype))  # (t, 2t), (n, 2t)
    eye = jnp.eye(n, dtype=q.dtype)
    res_thetad = eye * (jw * (damping - slope) - 4.0 * r * r * thetad)
    res_theta = eye * (
        -2.0 * r * r * (free_w + damping * thetad)
        - 2.0 * stiffness * r * w
        - 8.0 * r**3 * w * lam * inv_jm
    )
    columns = jnp.concatenate([dres[:, :t], res_thetad, dres[:, t:], res_theta], axis=1)
    dlam = s_inv @ columns  # (n, 2 (t + n))
    zeros = jnp.zeros((t, n), q.dtype)
    jac_p = jnp.concatenate([dq_p[:, :t], zeros, dq_p[:, t:], zeros], axis=1)
    jac_p = jac_p - minv @ (jp.T @ dlam)
    zeros = jnp.zeros((n, t), q.dtype)
    jac_w = jnp.concatenate(
        [zeros, -eye * slope, zeros, eye * (2.0 * r * r * lam * inv_jm)], axis=1
    )
    jac_w = jac_w - (jw * inv_jm)[:, None] * dlam
    return jnp.concatenate([qdd_p, qdd_w]), jnp.concatenate([jac_p, jac_w], axis=0)


def rigid_penalty_tangent_jacobian(robot: Robot, params, q: Array, qd: Array, tau: Array):
    """:func:`jaxcdpr.formulations.rigid.rigid_penalty_accel` and its tangent Jacobian
    (:func:`rigid_multiplier_accel_and_jacobian`), ``params`` a
    :class:`~jaxcdpr.formulations.PenaltyParams`."""
    alpha, xi, omega = params
    return rigid_multiplier_accel_and_jacobian(
        robot, q, qd, tau, 2.0 * xi * omega, omega**2, 1.0 / alpha
    )


def rigid_udwadia_kalaba_tangent_jacobian(robot: Robot, params, q: Array, qd: Array, tau: Array):
    """:func:`jaxcdpr.formulations.rigid.rigid_udwadia_kalaba_accel` (``method="cholesky"``)
    and its tangent Jacobian, ``params`` a :class:`~jaxcdpr.formulations.BaumgarteParams`."""
    chi, phi = params
    return rigid_multiplier_accel_and_jacobian(robot, q, qd, tau, 2.0 * chi, phi**2, 0.0)


def rigid_tangent_linearizer(formulation: Formulation) -> Callable | None:
    """The analytic tangent linearisation ``(robot, params, q, qd, tau) -> (qdd, d qdd / d
    [qd; tangent of q])`` of a formulation on a rigid platform, or ``None`` where there is none
    (the projection model, Udwadia-Kalaba with the pseudoinverse, one of your own: the
    observers then take one ``jax.jacfwd``). Recognised by the formulation's
    ``accel_and_jacobian``: :data:`jaxcdpr.formulations.PENALTY`'s and
    :data:`~jaxcdpr.formulations.UDWADIA_KALABA`'s."""
    if formulation.accel_and_jacobian is penalty_accel_and_jacobian:
        return rigid_penalty_tangent_jacobian
    if formulation.accel_and_jacobian is udwadia_kalaba_accel_and_jacobian:
        return rigid_udwadia_kalaba_tangent_jacobian
    return None
