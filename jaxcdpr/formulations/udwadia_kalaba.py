"""Udwadia-Kalaba formulations with Baumgarte stabilisation (eqs. 10-14, and ref. [22]).

The constrained acceleration is the free acceleration ``qdd_f = M^-1 f`` (eq. 10) plus the
Gauss-least-constraint correction (eqs. 11-12)

    qdd_c = M^{-1/2} B^+ (b - J qdd_f),    B = J M^{-1/2},

where ``b`` is the right-hand side of the stabilised acceleration-level constraint. The paper's
eqs. (13)-(14) are misprinted (they apply the Baumgarte terms to ``Phi_ddot``); differentiating
``Phi(q) = 0`` twice and adding Baumgarte's terms on ``Phi_dot`` and ``Phi`` gives

    Phi_ddot + 2 chi Phi_dot + phi^2 Phi = 0   <=>   J qdd = b = -Jdot qd - 2 chi J qd - phi^2 Phi,

which is what we use. With ``chi = xi omega`` and ``phi = omega`` it is the ``alpha -> inf``
limit of the penalty formulation. For a singular ``M`` (massless winches) the
Udwadia-Phohomsiri form (ref. [22]) solves the stacked consistent system
``[(I - J^+ J) M; J] qdd = [(I - J^+ J) f; b]``, valid when ``[M; J]`` has full column rank.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from jaxcdpr.formulations import rigid
from jaxcdpr.formulations.base import (
    BaumgarteParams,
    multiplier_accel_and_jacobian,
)
from jaxcdpr.kinematics import constraint_jacobian, constraint_velocity_term, constraints
from jaxcdpr.linalg import spd_solve
from jaxcdpr.robot import Robot, generalized_force, mass_diagonal

__all__ = [
    "baumgarte_rhs",
    "udwadia_kalaba_accel",
    "udwadia_kalaba_accel_and_jacobian",
    "udwadia_kalaba_phohomsiri_accel",
]


def baumgarte_rhs(robot: Robot, params: BaumgarteParams, q: Array, qd: Array) -> Array:
    """Stabilised acceleration-level right-hand side ``b``, ``(n,)`` (eq. 13-14, corrected).

    ``b = -Jdot qd - 2 chi J qd - phi^2 Phi``, so that ``J qdd = b`` enforces
    ``Phi_ddot + 2 chi Phi_dot + phi^2 Phi = 0``.
    """
    chi, phi = params
    jac = constraint_jacobian(robot, q)
    return (
        -constraint_velocity_term(robot, q, qd)
        - 2.0 * chi * (jac @ qd)
        - phi**2 * constraints(robot, q)
    )


def udwadia_kalaba_accel(
    robot: Robot,
    params: BaumgarteParams,
    q: Array,
    qd: Array,
    tau: Array,
    *,
    method: str = "pinv",
) -> Array:
    """Accelerations of the Udwadia-Kalaba formulation with Baumgarte terms (eqs. 10-14).

    Args:
      params: :class:`BaumgarteParams` ``(chi, phi)``.
      q, qd: ``(d + n,)`` coordinates and rates.
      tau: ``(n,)`` motor torques, N m.
      method: ``"pinv"`` uses the Moore-Penrose pseudoinverse of ``B = J M^{-1/2}`` (the
        paper's eq. 11, via an SVD); ``"cholesky"`` uses ``B^+ = B^T (B B^T)^{-1}``, exact and
        cheaper when ``B`` has full row rank (always here while every cable has positive length).

    Returns:
      ``(d + n,)`` accelerations ``qdd``. Needs a positive-definite ``M``. A rigid platform
      goes to :func:`jaxcdpr.formulations.rigid.rigid_udwadia_kalaba_accel`.
    """
    if robot.rigid:
        return rigid.rigid_udwadia_kalaba_accel(robot, params, q, qd, tau, method=method)
    jac = constraint_jacobian(robot, q)
    mdiag = mass_diagonal(robot)
    free = generalized_force(robot, tau, qd[robot.d :]) / mdiag
    defect = baumgarte_rhs(robot, params, q, qd) - jac @ free
    inv_sqrt = 1.0 / jnp.sqrt(mdiag)
    if method == "pinv":
        correction = inv_sqrt * (jnp.linalg.pinv(jac * inv_sqrt) @ defect)
    elif method == "cholesky":
        weighted = jac / mdiag
        correction = weighted.T @ spd_solve(weighted @ jac.T, defect)
    else:
        raise ValueError(f"method: expected 'pinv' or 'cholesky', got {method!r}")
    return free + correction


def udwadia_kalaba_phohomsiri_accel(
    robot: Robot, params: BaumgarteParams, q: Array, qd: Array, tau: Array
) -> Array:
    """Accelerations for a possibly singular mass matrix (Udwadia-Phohomsiri, ref. [22]).

    Solves ``[(I - J^+ J) M; J] qdd = [(I - J^+ J) f; b]`` by pseudoinverse; equals
    :func:`udwadia_kalaba_accel` when ``M`` is positive definite, and handles ``Jm_i = 0``.
    Point mass only (not yet written for a rigid platform).
    """
    if robot.rigid:
        raise NotImplementedError("udwadia_kalaba_phohomsiri_accel: point-mass robots only")
    jac = constraint_jacobian(robot, q)
    size = robot.num_coordinates
    null_proj = jnp.eye(size, dtype=q.dtype) - jnp.linalg.pinv(jac) @ jac
    mdiag = mass_diagonal(robot)
    stacked = jnp.concatenate([null_proj * mdiag, jac], axis=0)
    rhs = jnp.concatenate(
        [
            null_proj @ generalized_force(robot, tau, qd[robot.d :]),
            baumgarte_rhs(robot, params, q, qd),
        ]
    )
    return jnp.linalg.pinv(stacked) @ rhs


def udwadia_kalaba_accel_and_jacobian(
    robot: Robot, params: BaumgarteParams, q: Array, qd: Array, tau: Array
) -> tuple[Array, Array]:
    """:func:`udwadia_kalaba_accel` and its analytic Jacobian ``d qdd / d [qd, q]``.

    ``qdd = M^-1 f + M^-1 J^T (J M^-1 J^T)^-1 (b - J M^-1 f)`` is the multiplier model with
    ``lambda = (J M^-1 J^T)^-1 (J M^-1 f - b)``, i.e. damping ``2 chi``, stiffness ``phi^2`` and
    no compliance (:func:`jaxcdpr.formulations.base.multiplier_accel_and_jacobian`). Equal to
    either ``method`` of :func:`udwadia_kalaba_accel` (and its ``jax.jacfwd``) to rounding while
    ``B = J M^-1/2`` has full row rank, which holds whenever every cable has a positive length.

    Returns:
      ``qdd (d + n,)`` and ``(d + n, 2 (d + n))``. A rigid platform: ``jax.jacfwd`` of its
      accelerations (:func:`jaxcdpr.formulations.rigid.rigid_linearize`).
    """
    if robot.rigid:
        accel = rigid.rigid_udwadia_kalaba_accel
        return rigid.rigid_linearize(accel, robot, params, q, qd, tau)
    chi, phi = params
    return multiplier_accel_and_jacobian(robot, q, qd, tau, 2.0 * chi, phi**2, 0.0)
