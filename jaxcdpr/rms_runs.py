"""RMS errors of an observer run, accumulated inside the filter's scan (sweeps and tuning).

A sweep (:mod:`jaxcdpr.sweeps`) and the RMS tuning loss (:mod:`jaxcdpr.tuning`) keep nothing of a
run but its RMS errors of position and velocity against the truth. Computing them from
:func:`jaxcdpr.filtering.run_from_rest` stacks a row of every output per step (means,
variances, NIS, log-likelihood, tensions, readings used: one packed array, so XLA cannot drop
the unused columns) and reduces the means afterwards. Here the squared errors are summed in the
scan's carry instead: no stacked output at all, and XLA removes the outputs no one reads (the
NIS, the log-likelihood, the variances and their kernels). On the paper's sweep (256 draws,
2 host devices, 2-core CPU) that is 12 fewer kernels per step and 1.3x the filter-steps per
second in float64 and float32 (``docs/performance.md``); the RMS errors equal the stacked
form's to rounding (1.6e-15 relative in float64: the sum is sequential instead of pairwise).

A rigid platform (SPEC section 6) has :func:`rigid_rms_from_start`: the error-state filter of
:mod:`jaxcdpr.rigid_observer` from rest at a pose, its position, velocity, orientation (the
rotation vector of ``R_true R_est^T``, rad) and angular-velocity RMS errors summed the same
way; :func:`rms_names` gives the RMS object's keys of either.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr.filtering import filter_init, filter_step
from jaxcdpr.measurements import SensorReadings
from jaxcdpr.metrics import coordinate_names
from jaxcdpr.model import rest_state, split_estimate
from jaxcdpr.options import ObserverOptions, ObserverParams
from jaxcdpr.platforms import pose_error
from jaxcdpr.rigid_observer import rigid_filter_init, rigid_filter_step, rigid_state
from jaxcdpr.robot import Robot

__all__ = ["rms_from_rest", "rigid_rms_from_start", "rms_names"]


def rms_names(robot: Robot) -> tuple[str, ...]:
    """Keys of the RMS object of ``robot`` (SPEC sections 4 and 6), in the order of the RMS
    arrays of :func:`rms_from_rest` and :func:`rigid_rms_from_start`: ``x, y, z, vx, vy, vz``
    (planar ``x, y, vx, vy``); a rigid platform adds ``rx, ry, rz`` (rad) and ``wx, wy, wz``
    (rad/s), planar ``phi, wz``."""
    names = coordinate_names(robot.d)
    if not robot.rigid:
        return names
    return names + (("rx", "ry", "rz", "wx", "wy", "wz") if robot.d == 3 else ("phi", "wz"))


def rms_from_rest(
    model: Robot,
    opts: ObserverOptions,
    params: ObserverParams,
    p_start: Array,
    thetas: Array,
    taus: Array,
    p_true: Array,
    v_true: Array,
    *,
    sensors: SensorReadings | None = None,
    checkpoint: bool = False,
) -> Array:
    """RMS errors ``[x, y, z, vx, vy, vz]`` (``2 d``) of an observer run that starts at rest.

    The same run as :func:`jaxcdpr.filtering.run_from_rest` (``filter_init`` at
    :func:`jaxcdpr.model.rest_state`, then :func:`jaxcdpr.filtering.filter_step` per
    sample), reduced to ``sqrt(mean_t (estimate_t - truth_t)^2)`` per coordinate of the
    position and the velocity. Traceable, ``vmap``- and ``grad``-safe.

    Args:
      p_start: ``(d,)`` where the run starts at rest.
      thetas, taus: ``(T, ...)`` readings and torques, as :func:`jaxcdpr.filtering.filter_run`.
      p_true, v_true: ``(T, d)`` the true positions (m) and velocities (m/s).
      sensors: the other sensors' readings stacked over the run, as ``filter_run``'s.
      checkpoint: ``jax.checkpoint`` each step (reverse mode then stores the carry per step).
    """
    state = filter_init(model, opts, params, rest_state(model, p_start))
    d = p_true.shape[-1]

    def body(carry, xs):
        state, total = carry
        theta, tau, p, v, y = xs
        state, est = filter_step(model, opts, params, state, theta, tau, y)
        qd, q, _ = split_estimate(model, est.mean)
        err = jnp.concatenate([q[:d] - p, qd[:d] - v])
        return (state, total + err * err), None

    body = jax.checkpoint(body) if checkpoint else body
    total = jnp.zeros((2 * d,), state.mean.dtype)
    xs = (thetas, taus, p_true, v_true, sensors)
    (_, total), _ = jax.lax.scan(body, (state, total), xs)
    return jnp.sqrt(total / thetas.shape[0])


def rigid_rms_from_start(
    model: Robot,
    opts: ObserverOptions,
    params: ObserverParams,
    pose_start: Array,
    thetas: Array,
    taus: Array,
    pose_true: Array,
    twist_true: Array,
    *,
    sensors: SensorReadings | None = None,
    checkpoint: bool = False,
) -> Array:
    """RMS errors of a rigid platform's observer run that starts at rest at ``pose_start``:
    ``[position (d); velocity (d); orientation; angular velocity]``, ``(2 twist_size,)`` (the
    keys of :func:`rms_names`).

    The same run as :func:`jaxcdpr.filter_run` from :func:`jaxcdpr.filter_init` at
    :func:`jaxcdpr.rigid_state.rigid_state` of ``pose_start`` (consistent winch angles of
    ``model``, at rest), reduced per coordinate to ``sqrt(mean_t e_t^2)``, ``e`` the pose error
    :func:`jaxcdpr.platforms.pose_error` (``p_true - p_est``; the rotation vector of ``R_true
    R_est^T``, world frame, planar the wrapped angle difference) and the twist error (world
    frame). Traceable, ``vmap``- and ``grad``-safe.

    Args:
      pose_start: ``(pose_size,)`` (a unit quaternion; planar ``[x, y, phi]``).
      thetas, taus: ``(T, ...)`` readings and torques, as :func:`jaxcdpr.filter_run`.
      pose_true, twist_true: ``(T, pose_size)``, ``(T, twist_size)`` the true poses and twists.
      sensors: the platform sensors' readings stacked over the run, as ``filter_run``'s.
      checkpoint: ``jax.checkpoint`` each step.
    """
    dtype = params.R.dtype
    state = rigid_filter_init(model, opts, params, rigid_state(model, pose_start))
    nv, k, t, d = model.num_velocities, model.pose_size, model.twist_size, model.d

    def body(carry, xs):
        state, total = carry
        theta, tau, pose, twist, y = xs
        state, est = rigid_filter_step(model, opts, params, state, theta, tau, sensors=y)
        e_pose = pose_error(model, pose, est.mean[nv : nv + k])
        e_twist = twist - est.mean[:t]
        err = jnp.concatenate([e_pose[:d], e_twist[:d], e_pose[d:], e_twist[d:]])
        return (state, total + err * err), None

    body = jax.checkpoint(body) if checkpoint else body
    total = jnp.zeros((2 * t,), dtype)
    xs = (thetas, taus, pose_true, twist_true, sensors)
    (_, total), _ = jax.lax.scan(body, (state, total), xs)
    return jnp.sqrt(total / thetas.shape[0])
