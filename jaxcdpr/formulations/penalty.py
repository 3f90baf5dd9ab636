"""Penalty formulation (eqs. 6-9).

The multipliers are made proportional to the constraint violation,
``lambda = alpha (Phi_ddot + 2 xi omega Phi_dot + omega^2 Phi)`` (eq. 6), which with
``Phi_ddot = J qdd + Jdot qd`` (eq. 7) gives the ``p = d + n`` ODEs of eq. (8):

    (M + alpha J^T J) qdd = f - alpha J^T (Jdot qd + 2 xi omega J qd + omega^2 Phi).

Because ``M`` is diagonal we solve the equivalent ``n x n`` system for the multipliers
(Woodbury), ``(I / alpha + J M^-1 J^T) lambda = J M^-1 f + Jdot qd + 2 xi omega J qd +
omega^2 Phi``, then ``qdd = M^-1 (f - J^T lambda)``. This avoids the ill-conditioned
``M + alpha J^T J`` (condition ~1e9 on the paper robot), so the formulation also runs in float32.
It needs positive inertias; for massless winches use the Udwadia-Kalaba-Phohomsiri formulation.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from jaxcdpr.formulations import rigid
from jaxcdpr.formulations.base import (
    PenaltyParams,
    multiplier_accel_and_jacobian,
)
from jaxcdpr.kinematics import constraint_jacobian, constraint_velocity_term, constraints
from jaxcdpr.linalg import spd_solve
from jaxcdpr.robot import Robot, generalized_force, mass_diagonal

__all__ = ["penalty_multipliers", "penalty_accel", "penalty_accel_and_jacobian"]


def penalty_multipliers(
    robot: Robot, params: PenaltyParams, q: Array, qd: Array, tau: Array
) -> Array:
    """Multipliers ``lambda`` of the penalty formulation (eq. 6 solved with eq. 8), ``(n,)``."""
    if robot.rigid:
        qdd = rigid.rigid_penalty_accel(robot, params, q, qd, tau)
        return rigid.rigid_multipliers(robot, q, qd, qdd, tau)
    alpha, xi, omega = params
    jac = constraint_jacobian(robot, q)
    minv = 1.0 / mass_diagonal(robot)
    free = minv * generalized_force(robot, tau, qd[robot.d :])
    rhs = (
        jac @ free
        + constraint_velocity_term(robot, q, qd)
        + 2.0 * xi * omega * (jac @ qd)
        + omega**2 * constraints(robot, q)
    )
    lhs = (jac * minv) @ jac.T + jnp.eye(robot.n, dtype=q.dtype) / alpha
    return spd_solve(lhs, rhs)


def penalty_accel(robot: Robot, params: PenaltyParams, q: Array, qd: Array, tau: Array) -> Array:
    """Accelerations ``qdd`` of the penalty formulation (eq. 8), ``(d + n,)``.

    Args:
      params: :class:`PenaltyParams` ``(alpha, xi, omega)``.
      q, qd: ``(d + n,)`` coordinates ``[p; theta]`` (m, rad) and their rates.
      tau: ``(n,)`` motor torques, N m.

    A rigid platform goes to :func:`jaxcdpr.formulations.rigid.rigid_penalty_accel`.
    """
    if robot.rigid:
        return rigid.rigid_penalty_accel(robot, params, q, qd, tau)
    lam = penalty_multipliers(robot, params, q, qd, tau)
    jac = constraint_jacobian(robot, q)
    return (generalized_force(robot, tau, qd[robot.d :]) - jac.T @ lam) / mass_diagonal(robot)


def penalty_accel_and_jacobian(
    robot: Robot, params: PenaltyParams, q: Array, qd: Array, tau: Array
) -> tuple[Array, Array]:
    """:func:`penalty_accel` and its analytic Jacobian ``d qdd / d [qd, q]``, ``(d+n, 2(d+n))``.

    Equal to ``penalty_accel`` and its ``jax.jacfwd`` to rounding, at about a tenth of the
    work (one Cholesky factor of the ``n x n`` multiplier system serves the value and all
    ``2 (d + n)`` columns); see :func:`jaxcdpr.formulations.base.multiplier_accel_and_jacobian`.
    A rigid platform: ``jax.jacfwd`` of its accelerations (:func:`rigid.rigid_linearize`).
    """
    if robot.rigid:
        return rigid.rigid_linearize(rigid.rigid_penalty_accel, robot, params, q, qd, tau)
    alpha, xi, omega = params
    return multiplier_accel_and_jacobian(robot, q, qd, tau, 2.0 * xi * omega, omega**2, 1.0 / alpha)
