"""The forward-kinematics baseline of a rigid platform (:func:`jaxcdpr.baselines.
pose_kinematics_baseline`) on a motion known in closed form: a screw at constant twist."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr as cd
from jaxcdpr import platforms as pf
from jaxcdpr.baselines import forward_kinematics_baseline, pose_kinematics_baseline
from jaxcdpr.robot_files import load_robot

ROBOTS = Path(cd.__file__).parent / "robots"
DT, CUTOFF, STEPS = 1e-3, 15.0, 150


def _screw(robot, twist, k):
    """The pose after ``k`` steps at constant ``twist`` from rest, written here: ``p0 + v t``
    and ``exp(w t) q0`` (scalar-first quaternion by its axis and angle), planar ``phi0 + w t``."""
    home = np.asarray(pf.rest_pose(robot))
    t = k * DT
    d = robot.d
    p = home[:d] + twist[:d] * t
    if d == 2:
        return np.concatenate([p, home[2:] + twist[2:] * t])
    rotvec = twist[3:] * t
    angle = np.linalg.norm(rotvec)
    axis = rotvec / angle if angle > 0 else np.zeros(3)
    turn = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])
    w1, v1, w2, v2 = turn[0], turn[1:], home[3], home[4:7]
    quat = np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])
    return np.concatenate([p, quat])


@pytest.mark.parametrize("name", ["spatial_8cable_rigid", "planar_4cable_bar"])
def test_pose_baseline_on_a_constant_screw(name):
    """Exact (unquantized) angles of a constant-twist screw: the poses are the screw's, the
    twist the first-order low-pass of the constant twist from zero, ``(1 - (1 - beta)^k) [v;
    w]`` with ``beta = 1 - exp(-2 pi f_c dt)``; ``forward_kinematics_baseline`` dispatches to it."""
    robot = load_robot(ROBOTS / f"{name}.toml")
    twist = np.array([0.05, -0.03, 0.02, 0.3, -0.2, 0.4][: robot.twist_size])
    if robot.d == 2:
        twist = np.array([0.05, -0.03, 0.4])
    poses = np.stack([_screw(robot, twist, k) for k in range(STEPS)])
    thetas = jax.vmap(lambda p: pf.pose_inverse_kinematics(robot, p))(jnp.asarray(poses))
    out = pose_kinematics_baseline(robot, thetas, DT, CUTOFF)
    err = jax.vmap(lambda a, b: pf.pose_error(robot, a, b))(jnp.asarray(poses), out.pose)
    assert float(jnp.max(jnp.abs(err))) < 1e-10  # achieved 3.1e-15 / 8.6e-16
    beta = 1.0 - np.exp(-2.0 * np.pi * CUTOFF * DT)
    expected = (1.0 - (1.0 - beta) ** np.arange(STEPS))[:, None] * twist[None, :]
    np.testing.assert_allclose(out.twist, expected, rtol=0, atol=1e-9)  # achieved 3e-13 / 8e-14
    assert float(jnp.max(out.residual)) < 1e-10  # achieved 2.5e-16 m
    same = forward_kinematics_baseline(robot, thetas, DT, CUTOFF)
    np.testing.assert_allclose(same.twist, out.twist, rtol=0, atol=1e-12)  # same program: 0
