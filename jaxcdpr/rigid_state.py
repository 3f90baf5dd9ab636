"""The rigid observers' state (SPEC section 6): its sizes, the tangent space of its covariance,
the retraction ``x (+) delta`` and the difference ``x (-) y`` (:mod:`jaxcdpr.rigid_observer`
explains why the error-state form).

The mean is ``x = [twist; thetad; pose; theta; a]`` (``a``: an augmentation's entries or an
inertial observer's biases), the tangent ``delta = [twist; thetad; dp; dphi; theta; a]`` with
``dphi`` the rotation vector of a world-frame orientation error; on a planar platform the two
are the same space.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from jaxcdpr import platforms as pf
from jaxcdpr import rotations as rot
from jaxcdpr.augmentations import augmentation_size
from jaxcdpr.options import ObserverOptions
from jaxcdpr.robot import Robot

__all__ = [
    "mean_size",
    "tangent_size",
    "rigid_state",
    "retract",
    "state_difference",
    "split_rigid_state",
]


def mean_size(robot: Robot, opts: ObserverOptions | None = None) -> int:
    """Size of the mean ``[twist; thetad; pose; theta; a]``: ``num_velocities +
    num_coordinates``, plus ``opts``'s augmentation (``None``: none)."""
    return robot.num_velocities + robot.num_coordinates + _extra_size(robot, opts)


def tangent_size(robot: Robot, opts: ObserverOptions | None = None) -> int:
    """Size of the covariance's space ``[twist; thetad; dp; dphi; theta; a]``: ``2
    num_velocities``, plus ``opts``'s augmentation (``None``: none)."""
    return 2 * robot.num_velocities + _extra_size(robot, opts)


def _extra_size(robot: Robot, opts: ObserverOptions | None) -> int:
    # the augmented entries, or an inertial observer's biases (jaxcdpr.rigid_inertial)
    if opts is None:
        return 0
    inertial = robot.twist_size if opts.motion == "inertial" else 0  # d + rotational axes
    return augmentation_size(robot, opts.augment) + inertial


def rigid_state(robot: Robot, pose: Array, twist: Array | None = None) -> Array:
    """The consistent state ``[twist; thetad; pose; theta]`` at a pose and twist (default at
    rest), ``(nx,)``: the winch angles and speeds from the cables
    (:func:`jaxcdpr.platforms.rigid_lift`).

    Args:
      pose: ``(pose_size,)`` (a unit quaternion, e.g. from
        :func:`jaxcdpr.platforms.pose_forward_kinematics`); twist: ``(twist_size,)``.
    """
    pose = jnp.asarray(pose, robot.mass.dtype)
    twist = jnp.zeros((robot.twist_size,), pose.dtype) if twist is None else twist
    q, qd = pf.rigid_lift(robot, pose, jnp.asarray(twist, pose.dtype))
    return jnp.concatenate([qd, q])


def retract(robot: Robot, x: Array, delta: Array) -> Array:
    """``x (+) delta``: the state moved by a tangent vector, ``(nx,)``.

    Velocities, position and angles add; the quaternion becomes ``exp(dphi) (x) quaternion``
    (world-frame error), normalised. Planar: ``x + delta``.
    """
    if robot.d == 2:
        return x + delta
    nv = robot.num_velocities
    quat = x[nv + 3 : nv + 7]
    turned = rot.quat_normalize(
        rot.quat_multiply(rot.quat_from_rotvec(delta[nv + 3 : nv + 6]), quat)
    )
    return jnp.concatenate([
        x[: nv + 3] + delta[: nv + 3], turned, x[nv + 7 :] + delta[nv + 6 :]
    ])  # fmt: skip


def state_difference(robot: Robot, x: Array, y: Array) -> Array:
    """``x (-) y``, the tangent vector with ``y (+) (x (-) y) = x``, ``(nt,)``: differences of
    velocities, position and angles, and the rotation vector of ``R_x R_y^T`` (world frame,
    :func:`jaxcdpr.platforms.pose_error`). Planar: ``x - y`` (angles not wrapped)."""
    if robot.d == 2:
        return x - y
    nv, k = robot.num_velocities, robot.pose_size
    pose = pf.pose_error(robot, x[nv : nv + k], y[nv : nv + k])
    return jnp.concatenate([x[:nv] - y[:nv], pose, x[nv + k :] - y[nv + k :]])


def split_rigid_state(robot: Robot, x: Array) -> tuple[Array, Array, Array]:
    """``x = [qd; q; a]`` -> ``(qd (num_velocities,), q (num_coordinates,), a)``: the
    velocities ``[twist; thetad]``, the coordinates ``[pose; theta]`` and the augmented
    entries (empty without an augmentation)."""
    nv, nq = robot.num_velocities, robot.num_coordinates
    return x[..., :nv], x[..., nv : nv + nq], x[..., nv + nq :]
