"""DAE-to-ODE formulations, one shared signature ``accel(robot, params, q, qd, tau) -> qdd``.

The observers' formulations as :class:`Formulation` values (accelerations with their analytic
Jacobians): :data:`PENALTY` (EKF-P), :data:`UDWADIA_KALABA` (EKF-UK, Cholesky form) and
:data:`UDWADIA_KALABA_PINV` (EKF-UK with the paper's SVD pseudoinverse, linearised by
``jax.jacfwd``). Each takes a point-mass robot or a rigid platform (SPEC section 6): the
latter is handed once, at the top of each function, to :mod:`jaxcdpr.formulations.rigid`;
the rigid observers linearise the penalty and Udwadia-Kalaba (Cholesky) models there by
:mod:`jaxcdpr.formulations.rigid_jacobian` (analytic, in tangent coordinates).
"""

import functools

from jaxcdpr.formulations.base import (
    Accel,
    BaumgarteParams,
    Formulation,
    PenaltyParams,
    cable_tensions,
    join_state,
    multipliers,
    split_state,
    vector_field,
)
from jaxcdpr.formulations.penalty import (
    penalty_accel,
    penalty_accel_and_jacobian,
    penalty_multipliers,
)
from jaxcdpr.formulations.projection import (
    projection_accel,
    projection_minimal_accel,
    winch_accel,
)
from jaxcdpr.formulations.rigid import (
    quaternion_norm_error,
    rigid_cable_tensions,
    rigid_constraint_jacobian,
    rigid_constraint_velocity_term,
    rigid_constraints,
    rigid_coordinate_rates,
    rigid_integrate_coordinates,
    rigid_linearize,
    rigid_multipliers,
    rigid_penalty_accel,
    rigid_projection_accel,
    rigid_udwadia_kalaba_accel,
    rigid_vector_field,
    split_rigid,
)
from jaxcdpr.formulations.rigid_jacobian import (
    rigid_multiplier_accel_and_jacobian,
    rigid_penalty_tangent_jacobian,
    rigid_tangent_linearizer,
    rigid_udwadia_kalaba_tangent_jacobian,
)
from jaxcdpr.formulations.udwadia_kalaba import (
    baumgarte_rhs,
    udwadia_kalaba_accel,
    udwadia_kalaba_accel_and_jacobian,
    udwadia_kalaba_phohomsiri_accel,
)

#: EKF-P's model: the penalty formulation (eqs. 6-9) with its analytic Jacobian.
PENALTY = Formulation("penalty", penalty_accel, penalty_accel_and_jacobian)
#: EKF-UK's model: Udwadia-Kalaba with Baumgarte terms, ``B^+ = B^T (B B^T)^-1`` (equal to the
#: pseudoinverse while every cable is taut), with its analytic Jacobian.
UDWADIA_KALABA = Formulation(
    "udwadia_kalaba",
    functools.partial(udwadia_kalaba_accel, method="cholesky"),
    udwadia_kalaba_accel_and_jacobian,
)
#: The paper's EKF-UK model: Udwadia-Kalaba with the SVD pseudoinverse (eq. 11).
UDWADIA_KALABA_PINV = Formulation("udwadia_kalaba_pinv", udwadia_kalaba_accel)

__all__ = [
    "PENALTY",
    "UDWADIA_KALABA",
    "UDWADIA_KALABA_PINV",
    "Accel",
    "BaumgarteParams",
    "Formulation",
    "PenaltyParams",
    "baumgarte_rhs",
    "cable_tensions",
    "join_state",
    "multipliers",
    "penalty_accel",
    "penalty_accel_and_jacobian",
    "penalty_multipliers",
    "projection_accel",
    "projection_minimal_accel",
    "quaternion_norm_error",
    "rigid_cable_tensions",
    "rigid_constraint_jacobian",
    "rigid_constraint_velocity_term",
    "rigid_constraints",
    "rigid_coordinate_rates",
    "rigid_integrate_coordinates",
    "rigid_linearize",
    "rigid_multiplier_accel_and_jacobian",
    "rigid_multipliers",
    "rigid_penalty_accel",
    "rigid_penalty_tangent_jacobian",
    "rigid_projection_accel",
    "rigid_tangent_linearizer",
    "rigid_udwadia_kalaba_accel",
    "rigid_udwadia_kalaba_tangent_jacobian",
    "rigid_vector_field",
    "split_rigid",
    "split_state",
    "udwadia_kalaba_accel",
    "udwadia_kalaba_accel_and_jacobian",
    "udwadia_kalaba_phohomsiri_accel",
    "vector_field",
    "winch_accel",
]
