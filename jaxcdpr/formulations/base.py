"""What every DAE-to-ODE formulation shares: the signature, the first-order form, tensions.

Every formulation is a pure function with the one signature

    accel(robot, params, q, qd, tau) -> qdd        # all (d + n,), tau (n,)

so the simulator, the observers and the tests can take any of them. ``params`` is the
formulation's own NamedTuple of array leaves (``None`` for the projection model).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax.numpy as jnp
from jax import Array

from jaxcdpr.kinematics import cable_lengths, constraint_jacobian, split_coordinates
from jaxcdpr.robot import Robot, generalized_force, mass_diagonal

__all__ = [
    "Accel",
    "PenaltyParams",
    "BaumgarteParams",
    "split_state",
    "join_state",
    "vector_field",
    "multipliers",
    "cable_tensions",
]

#: ``accel(robot, params, q, qd, tau) -> qdd``.
Accel = Callable[[Robot, Any, Array, Array, Array], Array]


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
      ``F(x, tau)`` with ``x = [qd; q]`` of size ``2 (d + n)`` and ``tau (n,)``.
    """

    def field(x: Array, tau: Array) -> Array:
        qd, q = split_state(x)
        return join_state(accel(robot, params, q, qd, tau), qd)

    return field


def multipliers(robot: Robot, q: Array, qd: Array, qdd: Array, tau: Array) -> Array:
    """Lagrange multipliers ``lambda`` with ``M qdd + J^T lambda = f`` (eq. 1), ``(n,)``.

    Solved in least squares, ``lambda = (J J^T)^{-1} J (f - M qdd)``, which is exact for every
    formulation here (their constraint forces lie in the range of ``J^T``). ``J`` has full row
    rank whenever every cable has a positive length.
    """
    del qd
    jac = constraint_jacobian(robot, q)
    residual = generalized_force(robot, tau) - mass_diagonal(robot) * qdd
    return jnp.linalg.solve(jac @ jac.T, jac @ residual)


def cable_tensions(robot: Robot, q: Array, qd: Array, qdd: Array, tau: Array) -> Array:
    """Cable tensions ``T_i = 2 lambda_i ||p - a_i||``, ``(n,)``, N (SPEC section 1).

    Positive when the cable pulls the mass toward its exit point.
    """
    p, _ = split_coordinates(robot, q)
    return 2.0 * multipliers(robot, q, qd, qdd, tau) * cable_lengths(robot, p)
