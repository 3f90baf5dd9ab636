"""The forward-kinematics baseline of the paper (Section 4.1).

Positions from the measured angles by forward kinematics (warm-started at the previous
estimate), velocities by numerical differentiation and a first-order low-pass (15 Hz), motor
speeds the same way. A rigid platform (SPEC section 6, :func:`pose_kinematics_baseline`): the
pose by :func:`jaxcdpr.platforms.pose_forward_kinematics`, the angular velocity from the
rotation between consecutive quaternions, low-passed the same way.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr import rotations as rot
from jaxcdpr.encoders import lowpass_coefficient, lowpass_difference
from jaxcdpr.kinematics import forward_kinematics
from jaxcdpr.platforms import pose_forward_kinematics, rest_pose
from jaxcdpr.robot import Robot

__all__ = [
    "KinematicEstimate",
    "PoseKinematicEstimate",
    "forward_kinematics_baseline",
    "pose_kinematics_baseline",
]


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

    A rigid platform (``robot.rigid``, static): :func:`pose_kinematics_baseline` (``p_init``
    its starting pose), a :class:`PoseKinematicEstimate`.
    """
    if robot.rigid:
        return _pose_baseline(robot, thetas, dt, cutoff_hz, p_init, encoders, iterations)
    p0 = robot.home if p_init is None else p_init
    p0 = forward_kinematics(robot, thetas[0], p0, iterations=20, encoders=encoders)

    def step(p_prev, theta):
        p = forward_kinematics(robot, theta, p_prev, iterations=iterations, encoders=encoders)
        return p, p

    _, p = jax.lax.scan(step, p0, thetas)
    return KinematicEstimate(
        p, lowpass_difference(p, dt, cutoff_hz), lowpass_difference(thetas, dt, cutoff_hz)
    )


class PoseKinematicEstimate(NamedTuple):
    """A rigid platform's baseline estimates, stacked over time.

    Attributes: ``pose (T, pose_size)`` ``[p; unit quaternion]`` (planar ``[x, y, phi]``);
    ``twist (T, twist_size)`` ``[v; w]`` (m/s; rad/s, world frame); ``thetad (T, n_e)`` motor
    speeds, rad/s; ``residual (T,)`` the forward kinematics' RMS length residual, m.
    """

    pose: Array
    twist: Array
    thetad: Array
    residual: Array


def _pose_increment(robot: Robot, pose: Array, prev: Array) -> Array:
    """``[p - p_prev; log(q q_prev^-1)]`` (planar: the wrapped angle step), ``(twist_size,)``."""
    d = robot.d
    dp = pose[:d] - prev[:d]
    if d == 3:
        turn = rot.rotvec_from_quat(rot.quat_multiply(pose[3:7], rot.quat_conjugate(prev[3:7])))
        return jnp.concatenate([dp, turn])
    return jnp.concatenate([dp, rot.angle_error(pose[2:3], prev[2:3])])


def _pose_baseline(robot, thetas, dt, cutoff_hz, pose_init, encoders, iterations):
    thetas = jnp.asarray(thetas)
    if encoders is not None:  # every motor, NaN where it has no encoder
        full = jnp.full(thetas.shape[:1] + (robot.n,), jnp.nan, thetas.dtype)
        angles = full.at[:, jnp.asarray(encoders)].set(thetas)
    else:
        angles = thetas
    guess = rest_pose(robot) if pose_init is None else jnp.asarray(pose_init)
    first = pose_forward_kinematics(robot, angles[0], guess, iterations=20).pose
    beta = lowpass_coefficient(dt, cutoff_hz)

    def step(carry, theta):
        prev, rate = carry
        pose, residual = pose_forward_kinematics(robot, theta, prev, iterations=iterations)
        rate = rate + beta * (_pose_increment(robot, pose, prev) / dt - rate)
        return (pose, rate), (pose, rate, residual)

    zero = jnp.zeros((robot.twist_size,), first.dtype)
    (_, _), (pose, twist, residual) = jax.lax.scan(step, (first, zero), angles)
    # the first sample starts the differences (rate zero: a robot at rest), as the point mass
    twist = twist.at[0].set(zero)
    return PoseKinematicEstimate(pose, twist, lowpass_difference(thetas, dt, cutoff_hz), residual)


def pose_kinematics_baseline(
    robot: Robot,
    thetas: Array,
    dt,
    cutoff_hz=15.0,
    pose_init: Array | None = None,
    *,
    encoders: tuple[int, ...] | None = None,
    iterations: int = 4,
) -> PoseKinematicEstimate:
    """The forward-kinematics baseline of a rigid platform, as the paper's for a point mass.

    Poses by Gauss-Newton (:func:`jaxcdpr.platforms.pose_forward_kinematics`, 20 steps from
    ``pose_init`` on the first sample, then ``iterations`` warm-started at the previous pose);
    the twist from backward differences, ``(p_k - p_{k-1}) / dt`` and the world-frame
    ``log(q_k q_{k-1}^-1) / dt`` (planar: the wrapped angle step), through the first-order
    low-pass of ``cutoff_hz`` (:func:`jaxcdpr.encoders.lowpass_difference`: zero on the first
    sample, a robot at rest); motor speeds the same way from the angles.

    Args:
      robot: a rigid platform (``robot.rigid``).
      thetas: ``(T, n_e)`` measured angles of the motors in ``encoders`` (static; ``None``:
        every motor, NaN entries missing), rad; at least 6 (planar 3) per row.
      dt: sample time, s. cutoff_hz: the low-pass's bandwidth, Hz.
      pose_init: the first forward kinematics' starting pose (default the rest pose).
    """
    if not robot.rigid:
        raise ValueError("robot: pose_kinematics_baseline needs a rigid platform; a point mass "
                         "has forward_kinematics_baseline")  # fmt: skip
    return _pose_jit(robot, thetas, dt, cutoff_hz, pose_init, encoders, iterations)


_pose_jit = jax.jit(_pose_baseline, static_argnums=(5, 6))
