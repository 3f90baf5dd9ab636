"""The forward-kinematics baseline of the paper (Section 4.1).

Positions from the measured angles by forward kinematics (warm-started at the previous
estimate), velocities by numerical differentiation and a first-order low-pass (15 Hz), motor
speeds the same way.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
from jax import Array

from jaxcdpr.encoders import lowpass_difference
from jaxcdpr.kinematics import forward_kinematics
from jaxcdpr.robot import Robot

__all__ = ["KinematicEstimate", "forward_kinematics_baseline"]


class KinematicEstimate(NamedTuple):
    """Baseline estimates, stacked over time.

    Attributes: ``p, pd (T, d)`` in m and m/s; ``thetad (T, n_e)`` motor speeds, rad/s.
    """

    p: Array
    pd: Array
    thetad: Array


@functools.partial(jax.jit, static_argnames=("encoders", "iterations"))
def forward_kinematics_baseline(
    robot: Robot,
    thetas: Array,
    dt,
    cutoff_hz=15.0,
    p_init: Array | None = None,
    *,
    encoders: tuple[int, ...] | None = None,
    iterations: int = 4,
) -> KinematicEstimate:
    """Forward kinematics plus filtered numerical differentiation.

    Args:
      thetas: ``(T, n_e)`` measured angles of the motors in ``encoders``, rad.
      dt: sample time, s.
      cutoff_hz: bandwidth of the first-order low-pass after differentiation, Hz.
      p_init: starting guess of the first forward kinematics; default ``robot.home``.
      encoders: indices of the motors with an encoder (static), at least ``d`` of them.
      iterations: LM iterations per sample (warm-started, so a few suffice).
    """
    p0 = robot.home if p_init is None else p_init
    p0 = forward_kinematics(robot, thetas[0], p0, iterations=20, encoders=encoders)

    def step(p_prev, theta):
        p = forward_kinematics(robot, theta, p_prev, iterations=iterations, encoders=encoders)
        return p, p

    _, p = jax.lax.scan(step, p0, thetas)
    return KinematicEstimate(
        p, lowpass_difference(p, dt, cutoff_hz), lowpass_difference(thetas, dt, cutoff_hz)
    )
