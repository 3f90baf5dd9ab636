"""What every DAE-to-ODE formulation shares: the signature, the first-order form, tensions.

Every formulation is a pure function with the one signature

    accel(robot, params, q, qd, tau) -> qdd        # all (d + n,), tau (n,)

so the simulator, the observers and the tests can take any of them. ``params`` is the
formulation's own NamedTuple of array leaves (``None`` for the projection model).

A :class:`Formulation` value carries ``accel`` and, optionally, its analytic linearisation
``accel_and_jacobian(robot, params, q, qd, tau) -> (qdd, d qdd / d [qd, q])``;
:meth:`Formulation.linearize` uses it, or one ``jax.jacfwd`` of the accelerations. The
penalty and Udwadia-Kalaba models share one: both are
``M qdd + J^T lambda = f`` with ``lambda`` from an ``n x n`` system
(:func:`multiplier_accel_and_jacobian`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr.formulations import rigid
from jaxcdpr.kinematics import cable_lengths, split_coordinates
from jaxcdpr.linalg import small_matmul as _outer_sum
from jaxcdpr.linalg import spd_inverse
from jaxcdpr.robot import Robot, free_acceleration, winch_friction, winch_friction_slope

__all__ = [
    "Accel",
    "PenaltyParams",
    "BaumgarteParams",
    "split_state",
    "join_state",
    "vector_field",
    "multipliers",
    "cable_tensions",
    "AccelJacobian",
    "Formulation",
    "multiplier_accel_and_jacobian",
]

#: ``accel(robot, params, q, qd, tau) -> qdd``.
Accel = Callable[[Robot, Any, Array, Array, Array], Array]
#: ``accel_and_jacobian(robot, params, q, qd, tau) -> (qdd, [d qdd/d qd, d qdd/d q])``.
AccelJacobian = Callable[[Robot, Any, Array, Array, Array], tuple[Array, Array]]


class PenaltyParams(NamedTuple):
    """Penalty formulation parameters (eq. 6).

    Attributes:
      alpha: penalty factor, kg-free scaling of the multipliers (``lambda = alpha * (...)``).
      xi: damping ratio of the constraint-violation dynamics, dimensionless.
      omega: natural frequency of the constraint-violation dynamics, rad/s.
    """

    alpha: Array | float = 1e5
    xi: Array | float = 1.0
    omega: Array | float = 50.0


class BaumgarteParams(NamedTuple):
    """Baumgarte stabilisation parameters of the Udwadia-Kalaba formulations (eq. 14, corrected).

    The acceleration-level constraint is ``Phi_ddot + 2 chi Phi_dot + phi^2 Phi = 0``.

    Attributes:
      chi: damping rate, 1/s (``chi = xi * omega`` matches the penalty formulation).
      phi: natural frequency, rad/s (``phi = omega`` matches the penalty formulation).
    """

    chi: Array | float = 50.0
    phi: Array | float = 50.0


def split_state(x: Array) -> tuple[Array, Array]:
    """Split a filter state ``x = [qd; q]`` (velocities first, eq. 24) into ``(qd, q)``."""
    k = x.shape[-1] // 2
    return x[..., :k], x[..., k:]


def join_state(qd: Array, q: Array) -> Array:
    """Join ``(qd, q)`` into ``x = [qd; q]``."""
    return jnp.concatenate([qd, q], axis=-1)


def vector_field(accel: Accel, robot: Robot, params) -> Callable[[Array, Array], Array]:
    """First-order form ``xdot = F(x, tau) = [qdd; qd]`` of a formulation (eq. 19).

    Returns:
      ``F(x, tau)`` with ``x = [qd; q]`` of size ``2 (d + n)`` and ``tau (n,)``. A rigid
      platform: :func:`jaxcdpr.formulations.rigid.rigid_vector_field` (``qdot = N(q) qd``).
    """
    if robot.rigid:
        return rigid.rigid_vector_field(accel, robot, params)

    def field(x: Array, tau: Array) -> Array:
        qd, q = split_state(x)
        return join_state(accel(robot, params, q, qd, tau), qd)

    return field


def multipliers(robot: Robot, q: Array, qd: Array, qdd: Array, tau: Array) -> Array:
    """Lagrange multipliers ``lambda`` with ``M qdd + J^T lambda = f`` (eq. 1), ``(n,)``.

    Read off the winch rows of the DAE, where ``J^T`` is diagonal: ``Jm_i thetadd_i -
    2 r_i w_i lambda_i = tau_i - tau_f,i`` with ``w_i = l0_i + r_i theta_i`` and the winch
    friction ``tau_f`` at ``thetad`` (:func:`jaxcdpr.winch_friction`), so ``lambda_i = (Jm_i
    thetadd_i - tau_i + tau_f,i) / (2 r_i w_i)``. That is exact for every formulation here (their
    constraint forces are ``J^T lambda``), needs no linear solve, and holds for massless winches
    too; it needs every cable of positive length. A rigid platform:
    :func:`jaxcdpr.formulations.rigid.rigid_multipliers`.
    """
    if robot.rigid:
        return rigid.rigid_multipliers(robot, q, qd, qdd, tau)
    _, theta = split_coordinates(robot, q)
    _, thetad = split_coordinates(robot, qd)
    _, thetadd = split_coordinates(robot, qdd)
    r = robot.winch_radius
    winch = tau - winch_friction(robot, thetad)
    return (robot.motor_inertia * thetadd - winch) / (2.0 * r * (robot.l0 + r * theta))


def cable_tensions(robot: Robot, q: Array, qd: Array, qdd: Array, tau: Array) -> Array:
    """Cable tensions ``T_i = 2 lambda_i ||p - a_i||``, ``(n,)``, N (SPEC section 1).

    Positive when the cable pulls the mass toward its exit point. A rigid platform:
    :func:`jaxcdpr.formulations.rigid.rigid_cable_tensions` (``2 lambda_i ||a_i - p - R b_i||``).
    """
    if robot.rigid:
        return rigid.rigid_cable_tensions(robot, q, qd, qdd, tau)
    p, _ = split_coordinates(robot, q)
    return 2.0 * multipliers(robot, q, qd, qdd, tau) * cable_lengths(robot, p)


def multiplier_accel_and_jacobian(
    robot: Robot, q: Array, qd: Array, tau: Array, damping, stiffness, compliance
) -> tuple[Array, Array]:
    """Accelerations and their analytic Jacobian for the multiplier models (eqs. 6-14).

    ``qdd = M^-1 (f - J^T lambda)`` with ``lambda`` from the ``n x n`` system
    ``A lambda = J M^-1 f + Jdot qd + b J qd + k Phi``, ``A = J M^-1 J^T + c I``
    (``b = damping``, ``k = stiffness``, ``c = compliance``). The penalty formulation is
    ``(b, k, c) = (2 xi omega, omega^2, 1 / alpha)`` (its Woodbury form, eq. 8); Udwadia-Kalaba
    with Baumgarte terms is ``(2 chi, phi^2, 0)`` (eqs. 10-14 with ``B^+ = B^T (B B^T)^-1``).
    The winch torques are ``tau - tau_f(thetad)`` (:func:`jaxcdpr.winch_friction`): friction
    adds its diagonal slope ``s = d tau_f / d thetad`` to the ``thetad`` columns, as ``-s / Jm``
    in ``M^-1 f`` and ``+2 r w s / Jm`` in ``d rhs / d thetad``.

    The Jacobian uses that ``J`` is affine in ``q``: with ``D_x(v) = d(J v)/dq`` for a fixed
    ``v`` (rows ``[2 v_p^T, -2 r_i^2 v_theta_i e_i^T]``) and the diagonal
    ``D_lambda = d(J^T lambda)/dq`` for a fixed ``lambda``
    (``diag(2 sum(lambda) 1_d, -2 r^2 lambda)``), differentiating the system gives

        d lambda/d qd = A^-1 (d(Jdot qd)/d qd + b J),
        d lambda/d q  = A^-1 (D_x(qdd + b qd) + k J - J M^-1 D_lambda),
        d qdd/d qd = -M^-1 J^T d lambda/d qd,   d qdd/d q = -M^-1 (J^T d lambda/d q + D_lambda).

    ``J = [2 V, -2 diag(r w)]`` (``V`` the cable vectors ``p - a_i``, ``w`` the winch lengths)
    is never formed: every product with it is a ``d``-term sum and a diagonal scaling, and
    ``A^-1`` comes once from a Cholesky factor of the ``n x n`` matrix ``A``
    (:func:`jaxcdpr.linalg.spd_inverse`).

    Args:
      q, qd: ``(d + n,)`` coordinates ``[p; theta]`` (m, rad) and their rates.
      tau: ``(n,)`` motor torques, N m.
      damping, stiffness, compliance: ``b`` (1/s), ``k`` (1/s^2) and ``c`` as above.

    Returns:
      ``qdd (d + n,)`` and ``d qdd / d [qd, q]``, ``(d + n, 2 (d + n))`` (the state order
      ``x = [qd; q]`` of the observers). Needs positive inertias and, for ``c = 0``, a ``J``
      of full row rank (every cable of positive length).
    """
    d, n = robot.d, robot.n
    p, theta = split_coordinates(robot, q)
    pd, thetad = split_coordinates(robot, qd)
    r = robot.winch_radius
    # Reciprocals once: every division is its own kernel on XLA:CPU, a product fuses.
    inv_m, inv_jm = 1.0 / robot.mass, 1.0 / robot.motor_inertia
    v = p[None, :] - robot.exit_points  # (n, d): J = [2 v, -2 diag(r w)]
    w = robot.l0 + r * theta  # winch lengths l0 + r theta, (n,)
    rw = r * w
    slope = winch_friction_slope(robot, thetad) * inv_jm  # d(M^-1 f)_theta / d thetad = -slope
    tau = tau - winch_friction(robot, thetad)
    free_p, free_t = free_acceleration(robot), tau * inv_jm  # M^-1 f, f = [m g + F; tau - tau_f]

    def jx(xp, xt):  # J x
        return 2.0 * _outer_sum(v, xp[:, None])[:, 0] - 2.0 * rw * xt

    def jtx(y):  # J^T y for y (n, c): ([2 V^T y], [-2 r w y])
        return 2.0 * _outer_sum(v.T, y), -2.0 * rw[:, None] * y

    phi = jnp.sum(v * v, axis=-1) - w * w
    jdot_qd = 2.0 * jnp.sum(pd * pd) - 2.0 * (r * thetad) ** 2
    rhs = jx(free_p + damping * pd, free_t + damping * thetad) + jdot_qd + stiffness * phi
    lhs = (4.0 * inv_m) * _outer_sum(v, v.T) + jnp.diag(4.0 * rw * rw * inv_jm + compliance)
    a_inv, _ = spd_inverse(lhs)
    lam = _outer_sum(a_inv, rhs[:, None])[:, 0]
    jtl_p, jtl_t = jtx(lam[:, None])
    qdd_p = free_p - jtl_p[:, 0] * inv_m
    qdd_t = free_t - jtl_t[:, 0] * inv_jm

    # d rhs / d x and d(A lambda)/dq at fixed lambda, in the four column blocks of x = [qd; q]:
    # a dense n x d block for each p and a diagonal for each theta.
    eye = jnp.eye(n, dtype=lhs.dtype)
    sum_lam = jnp.sum(lam)
    rhs_vp = 4.0 * pd[None, :] + 2.0 * damping * v
    rhs_vt = eye * (-4.0 * r * r * thetad - 2.0 * damping * rw + 2.0 * rw * slope)
    rhs_qp = 2.0 * (qdd_p + damping * pd)[None, :] + 2.0 * (stiffness - 2.0 * sum_lam * inv_m) * v
    rhs_qt = eye * (
        -2.0 * r * r * (qdd_t + damping * thetad)
        - 2.0 * stiffness * rw
        - 4.0 * r**3 * w * lam * inv_jm
    )
    dlam = _outer_sum(a_inv, jnp.concatenate([rhs_vp, rhs_vt, rhs_qp, rhs_qt], axis=1))
    dj_p, dj_t = jtx(dlam)  # J^T d lambda: (d, 2k) and (n, 2k)
    k = d + n
    # -M^-1 D_lambda on the q columns: 2 sum(lam) / m on p, -2 r^2 lam / Jm on theta.
    d_lam = jnp.concatenate([jnp.full((d,), 2.0 * sum_lam * inv_m), -2.0 * r * r * lam * inv_jm])
    jac = jnp.concatenate([-inv_m * dj_p, -inv_jm[:, None] * dj_t], axis=0)
    jac = jac - jnp.concatenate([jnp.zeros((k, k), lhs.dtype), jnp.diag(d_lam)], axis=1)
    # The friction's own term in M^-1 f: -slope on the (theta, thetad) diagonal.
    jac = jac.at[d:, d:k].add(-jnp.diag(slope))
    return jnp.concatenate([qdd_p, qdd_t]), jac


class Formulation(NamedTuple):
    """A DAE-to-ODE formulation as a value (static and hashable: a pair of functions).

    Attributes:
      name: a label.
      accel: ``accel(robot, params, q, qd, tau) -> qdd``.
      accel_and_jacobian: optional analytic ``(robot, params, q, qd, tau) -> (qdd, d qdd /
        d [qd, q])``, equal to ``accel`` and its ``jax.jacfwd`` to rounding; ``None`` to
        differentiate ``accel`` with one ``jax.jacfwd``.

    Wrapping ``accel`` (``jax.jit``, a lambda, a ``functools.partial``) loses nothing: the
    analytic Jacobian travels with the value, not with the function's identity.
    """

    name: str
    accel: Accel
    accel_and_jacobian: AccelJacobian | None = None

    def linearize(
        self, robot: Robot, params, q: Array, qd: Array, tau: Array
    ) -> tuple[Array, Array]:
        """``(qdd, d qdd / d [qd, q])``: the analytic form if there is one, else one
        ``jax.jacfwd`` of the accelerations (``d + n`` outputs over ``2 (d + n)`` inputs; on a
        rigid platform ``twist_size + n`` over ``twist_size + pose_size + 2 n``)."""
        if self.accel_and_jacobian is not None:
            return self.accel_and_jacobian(robot, params, q, qd, tau)
        k = qd.shape[-1]

        def acc(x):
            value = self.accel(robot, params, x[k:], x[:k], tau)
            return value, value

        jac, value = jax.jacfwd(acc, has_aux=True)(jnp.concatenate([qd, q]))
        return value, jac
