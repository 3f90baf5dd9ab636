"""Kinematics in redundant coordinates ``q = [p; theta]`` (paper Section 2.1, SPEC section 1).

Cable ``i`` runs straight from its exit point ``a_i`` to the point mass ``p``; its length is
``||p - a_i|| = l0_i + r_i theta_i`` (theta grows as cable is paid out). All functions are pure,
written for one configuration, and safe under ``jit``, ``vmap`` and ``grad`` (the norm has a
NaN-free gradient at zero).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr.linalg import spd_solve
from jaxcdpr.robot import Robot

__all__ = [
    "split_coordinates",
    "safe_norm",
    "cable_vectors",
    "cable_lengths",
    "unit_vectors",
    "winch_lengths",
    "constraints",
    "constraint_jacobian",
    "constraint_velocity_term",
    "inverse_kinematics",
    "inverse_kinematics_velocity",
    "lift",
    "FKSolution",
    "forward_kinematics_solve",
    "forward_kinematics",
]


def split_coordinates(robot: Robot, q: Array) -> tuple[Array, Array]:
    """Split ``q = [p; theta]`` (or ``qd``) into ``p (d,)`` and ``theta (n,)``."""
    return q[..., : robot.d], q[..., robot.d :]


def safe_norm(x: Array, axis: int = -1) -> Array:
    """Euclidean norm whose gradient is zero (not NaN) at ``x = 0``."""
    sq = jnp.sum(x * x, axis=axis)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def cable_vectors(robot: Robot, p: Array) -> Array:
    """Vectors ``p - a_i`` from each exit point to the mass, ``(n, d)``, m."""
    return p[None, :] - robot.exit_points


def cable_lengths(robot: Robot, p: Array) -> Array:
    """Geometric cable lengths ``||p - a_i||``, ``(n,)``, m."""
    return safe_norm(cable_vectors(robot, p))


def unit_vectors(robot: Robot, p: Array) -> Array:
    """Unit vectors ``u_i = (p - a_i) / ||p - a_i||`` from exit point to mass, ``(n, d)``."""
    v = cable_vectors(robot, p)
    length = cable_lengths(robot, p)
    return v / jnp.where(length > 0, length, 1.0)[:, None]


def winch_lengths(robot: Robot, theta: Array) -> Array:
    """Cable lengths implied by the winch angles, ``l0_i + r_i theta_i``, ``(n,)``, m."""
    return robot.l0 + robot.winch_radius * theta


def constraints(robot: Robot, q: Array) -> Array:
    """Position constraints ``Phi_i = ||p - a_i||^2 - (l0_i + r_i theta_i)^2``, ``(n,)`` (eq. 2)."""
    p, theta = split_coordinates(robot, q)
    v = cable_vectors(robot, p)
    return jnp.sum(v * v, axis=-1) - winch_lengths(robot, theta) ** 2


def constraint_jacobian(robot: Robot, q: Array) -> Array:
    """Constraint Jacobian ``J = dPhi/dq``, ``(n, d + n)`` (eq. 1).

    Row ``i`` is ``[2 (p - a_i)^T, -2 r_i (l0_i + r_i theta_i) e_i^T]``.
    """
    p, theta = split_coordinates(robot, q)
    jp = 2.0 * cable_vectors(robot, p)
    jtheta = jnp.diag(-2.0 * robot.winch_radius * winch_lengths(robot, theta))
    return jnp.concatenate([jp, jtheta], axis=1)


def constraint_velocity_term(robot: Robot, q: Array, qd: Array) -> Array:
    """The velocity term ``Jdot qd`` of ``Phi_ddot = J qdd + Jdot qd``, ``(n,)`` (eq. 7).

    For these constraints ``(Jdot qd)_i = 2 ||pd||^2 - 2 r_i^2 thetad_i^2``; it does not depend
    on ``q`` (the paper's ``d(J qd)/dq qd`` in eq. 13).
    """
    del q
    pd, thetad = split_coordinates(robot, qd)
    return 2.0 * jnp.sum(pd * pd) - 2.0 * (robot.winch_radius * thetad) ** 2


def inverse_kinematics(robot: Robot, p: Array) -> Array:
    """Winch angles that satisfy the constraints at ``p``, ``(n,)``, rad."""
    return (cable_lengths(robot, p) - robot.l0) / robot.winch_radius


def inverse_kinematics_velocity(robot: Robot, p: Array, pd: Array) -> Array:
    """Winch speeds ``thetad_i = u_i . pd / r_i`` consistent with ``(p, pd)``, ``(n,)``, rad/s."""
    return unit_vectors(robot, p) @ pd / robot.winch_radius


def lift(robot: Robot, p: Array, pd: Array) -> tuple[Array, Array]:
    """Lift a minimal state ``(p, pd)`` to consistent redundant ``(q, qd)``, each ``(d + n,)``."""
    q = jnp.concatenate([p, inverse_kinematics(robot, p)])
    qd = jnp.concatenate([pd, inverse_kinematics_velocity(robot, p, pd)])
    return q, qd


class FKSolution(NamedTuple):
    """Result of :func:`forward_kinematics_solve`.

    Attributes:
      position: ``(d,)`` end-effector position, m.
      residual: ``()`` RMS cable-length residual at ``position``,
        ``sqrt(mean_i (||p - a_i|| - (l0_i + r_i theta_i))^2)``, m: about the quantization
        (a fraction of ``r_i Delta_i``) where the angles are those of a real position and
        the solver converged; large where it did not, or where no position fits the angles.
      iterations: ``()`` the number of Levenberg-Marquardt steps taken (fixed, int).
    """

    position: Array
    residual: Array
    iterations: Array


def forward_kinematics_solve(
    robot: Robot,
    theta: Array,
    p_init: Array | None = None,
    *,
    iterations: int = 30,
    damping: float = 1e-9,
    encoders: tuple[int, ...] | None = None,
) -> FKSolution:
    """End-effector position from winch angles by Levenberg-Marquardt, with its residual.

    Minimises ``sum_i (||p - a_i|| - (l0_i + r_i theta_i))^2`` with a fixed number of damped
    Gauss-Newton steps, so it is jit- and vmap-safe and works for any ``n >= d`` (least squares
    when the angles are inconsistent, e.g. quantized). The ``d x d`` normal equations are solved
    by :func:`jaxcdpr.linalg.spd_solve` (unrolled Cholesky, no LAPACK kernel). Suspended
    robots have a mirror solution above the exit points: start below them (the default start
    is ``robot.home``). The returned residual tells whether the angles were located: compare
    it with the encoder resolution ``r_i Delta_i``.

    Args:
      theta: ``(n_e,)`` angles of the cables listed in ``encoders`` (all cables by default), rad.
      p_init: ``(d,)`` starting guess; default ``robot.home``.
      iterations: number of LM steps (static).
      damping: LM damping, relative to the trace of ``J^T J``.
      encoders: indices of the cables whose angles are given (static); needs at least ``d``.

    Returns:
      :class:`FKSolution` ``(position, residual, iterations)``.
    """
    idx = jnp.arange(robot.n) if encoders is None else jnp.asarray(encoders)
    a = robot.exit_points[idx]
    target = robot.l0[idx] + robot.winch_radius[idx] * theta
    p0 = robot.home if p_init is None else p_init

    def residual_and_directions(p):
        v = p[None, :] - a
        length = safe_norm(v)
        return length - target, v / jnp.where(length > 0, length, 1.0)[:, None]

    def step(p, _):
        residual, jac = residual_and_directions(p)
        jtj = jac.T @ jac
        mu = damping * jnp.trace(jtj)
        delta = spd_solve(jtj + mu * jnp.eye(robot.d, dtype=p.dtype), jac.T @ residual)
        return p - delta, None

    p, _ = jax.lax.scan(step, p0.astype(jnp.result_type(theta, p0)), None, length=iterations)
    residual, _ = residual_and_directions(p)
    rms = jnp.sqrt(jnp.mean(residual * residual))
    return FKSolution(p, rms, jnp.asarray(iterations, jnp.int32))


def forward_kinematics(
    robot: Robot,
    theta: Array,
    p_init: Array | None = None,
    *,
    iterations: int = 12,
    damping: float = 1e-9,
    encoders: tuple[int, ...] | None = None,
) -> Array:
    """End-effector position from winch angles: :func:`forward_kinematics_solve`'s position.

    Args and method as :func:`forward_kinematics_solve` (here 12 steps by default).

    Returns:
      ``(d,)`` position, m.
    """
    return forward_kinematics_solve(
        robot, theta, p_init, iterations=iterations, damping=damping, encoders=encoders
    ).position
