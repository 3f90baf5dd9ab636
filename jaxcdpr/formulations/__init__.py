"""DAE-to-ODE formulations, one shared signature ``accel(robot, params, q, qd, tau) -> qdd``."""

from jaxcdpr.formulations.base import (
    Accel,
    BaumgarteParams,
    PenaltyParams,
    cable_tensions,
    join_state,
    multipliers,
    split_state,
    vector_field,
)
from jaxcdpr.formulations.penalty import penalty_accel, penalty_multipliers
from jaxcdpr.formulations.projection import (
    projection_accel,
    projection_minimal_accel,
    winch_accel,
)
from jaxcdpr.formulations.udwadia_kalaba import (
    baumgarte_rhs,
    udwadia_kalaba_accel,
    udwadia_kalaba_phohomsiri_accel,
)

__all__ = [
    "Accel",
    "BaumgarteParams",
    "PenaltyParams",
    "baumgarte_rhs",
    "cable_tensions",
    "join_state",
    "multipliers",
    "penalty_accel",
    "penalty_multipliers",
    "projection_accel",
    "projection_minimal_accel",
    "split_state",
    "udwadia_kalaba_accel",
    "udwadia_kalaba_phohomsiri_accel",
    "vector_field",
    "winch_accel",
]
