"""Projection-matrix formulation in minimal coordinates: the "real system" (eqs. 3-5).

The independent coordinates are the end-effector position ``z = p``; the winch angles follow
from inverse kinematics, ``theta_i = (||p - a_i|| - l0_i) / r_i``, so ``qd = R(q) pd`` with
``R = [I_d; U / r]`` (rows ``u_i^T / r_i``). Projecting the DAE (eq. 1) onto ``R`` gives eq. (4):

    R^T M R pdd = R^T (f - M Rdot pd),

which for a point mass is ``(m I + sum_i Jm_i / r_i^2 u_i u_i^T) pdd =
m g + sum_i u_i (tau_i - Jm_i c_i) / r_i`` with ``c_i = (||pd||^2 - (u_i . pd)^2) /
(r_i ||p - a_i||)`` the centripetal part of ``thetadd_i``. No tuning parameter is involved.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from jaxcdpr.formulations import rigid
from jaxcdpr.kinematics import cable_lengths, split_coordinates, unit_vectors
from jaxcdpr.robot import Robot, winch_friction

__all__ = ["projection_minimal_accel", "projection_accel", "winch_accel"]


def _centripetal(robot: Robot, p: Array, pd: Array) -> tuple[Array, Array]:
    u = unit_vectors(robot, p)
    along = u @ pd
    c = (jnp.sum(pd * pd) - along**2) / (robot.winch_radius * cable_lengths(robot, p))
    return u, c


def winch_accel(robot: Robot, p: Array, pd: Array, pdd: Array) -> Array:
    """Winch accelerations ``thetadd = R_theta pdd + (Rdot pd)_theta`` at ``p``, ``(n,)``."""
    u, c = _centripetal(robot, p, pd)
    return u @ pdd / robot.winch_radius + c


def projection_minimal_accel(robot: Robot, p: Array, pd: Array, tau: Array) -> Array:
    """End-effector acceleration of the minimal model ``Mbar pdd = fbar`` (eqs. 4-5), ``(d,)``.

    Args:
      p, pd: ``(d,)`` position (m) and velocity (m/s).
      tau: ``(n,)`` motor torques, N m (positive in pay-out direction); the winch friction at
        the winch speeds ``thetad = U pd / r`` is subtracted (:func:`jaxcdpr.winch_friction`).
    """
    u, c = _centripetal(robot, p, pd)
    r = robot.winch_radius
    jm = robot.motor_inertia
    tau = tau - winch_friction(robot, u @ pd / r)
    mbar = robot.mass * jnp.eye(robot.d, dtype=p.dtype) + (u.T * (jm / r**2)) @ u
    fbar = robot.mass * robot.gravity + robot.external_force + u.T @ ((tau - jm * c) / r)
    return jnp.linalg.solve(mbar, fbar)


def projection_accel(robot: Robot, params, q: Array, qd: Array, tau: Array) -> Array:
    """The projection model in the shared signature: ``qdd`` lifted to ``(d + n,)`` coordinates.

    Only ``p`` and ``pd`` are read (the angles are dependent coordinates here), so the result
    satisfies the acceleration-level constraints exactly. ``params`` is ignored. A rigid
    platform goes to :func:`jaxcdpr.formulations.rigid.rigid_projection_accel`.
    """
    if robot.rigid:
        return rigid.rigid_projection_accel(robot, params, q, qd, tau)
    del params
    p, _ = split_coordinates(robot, q)
    pd, _ = split_coordinates(robot, qd)
    pdd = projection_minimal_accel(robot, p, pd, tau)
    return jnp.concatenate([pdd, winch_accel(robot, p, pd, pdd)])
