"""Planned motions and the torques that realise them (paper Section 4.1, SPEC sections 2, 6).

A rest-to-rest straight line with a 5th-degree polynomial time law; inverse dynamics through
the projection model; a closed-form tension distribution keeping every tension in
``[T_min, T_max]``; the feed-forward motor torques ``tau = Jm thetadd - r T``.

Rigid platforms (SPEC section 6) get the same recipe on the pose: the quintic line for the
centre of mass plus a rotation about a fixed world axis with the same time law
(:func:`quintic_pose`), the wrench Newton-Euler requires (:func:`platform_wrench`), tensions
realising it within the limits for any redundancy (:func:`distribute_tensions`), winch
references from the pose's inverse kinematics. :func:`plan_motion` picks the path statically
from ``robot.rigid``.

The limits ``[T_min, T_max]`` come from the robot (its file's ``tension_min`` and
``tension_max``, SPEC section 3) or, where it gives none, from its weight and number of cables
(:func:`tension_limits`); a caller (the ``--t-min`` / ``--t-max`` flags) may override both.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcdpr.formulations.projection import winch_accel
from jaxcdpr.kinematics import inverse_kinematics, inverse_kinematics_velocity, unit_vectors
from jaxcdpr.platforms import (
    platform_bias,
    platform_mass_matrix,
    pose_inverse_kinematics,
    rest_pose,
    rigid_winch_accel,
    rigid_winch_speeds,
    weight_moment,
    wrench_matrix,
)
from jaxcdpr.robot import Robot, winch_friction
from jaxcdpr.rotations import quat_from_rotvec, quat_multiply, quat_rate

__all__ = [
    "Trajectory",
    "PoseTrajectory",
    "TorquePlan",
    "MotionInfeasibleError",
    "TensionLimits",
    "TENSION_MIN_SHARE",
    "TENSION_MAX_WEIGHTS",
    "STANDARD_GRAVITY",
    "tension_limits",
    "quintic_line",
    "quintic_pose",
    "tension_distribution",
    "distribute_tensions",
    "inverse_dynamics",
    "pose_rate",
    "platform_wrench",
    "pose_inverse_dynamics",
    "plan_motion",
    "plan_pose_motion",
]


#: Default lowest tension: this fraction of the share of the weight one cable carries when
#: all share it equally, ``T_min = 0.5 m |g| / n``. Large enough that every cable stays taut
#: with a margin of the size of the tension errors a model error of tens of percent on the mass
#: makes (they scale with the weight), small enough that it does not by itself shrink the
#: wrench-feasible workspace (a floor of the order of the static tensions would).
TENSION_MIN_SHARE = 0.5
#: Default highest tension: this many times the weight, ``T_max = 10 m |g|``. The static
#: tension of one cable reaches a few times the weight near the workspace's border and the
#: motion's accelerations (up to about ``g``) add as much again, so the default refuses only
#: what is near the border. With more than one redundant cable the closed form centres the
#: tensions on ``(T_min + T_max) / 2``, about 5 weights: a preload that keeps every cable taut
#: under the dynamic part. A real winch's rating belongs in the robot file (``tension_max``).
TENSION_MAX_WEIGHTS = 10.0
#: m/s^2: the weight of a robot without gravity in its plane (a horizontal planar robot) is
#: taken at standard gravity, so its default limits still scale with its mass.
STANDARD_GRAVITY = 9.80665


class MotionInfeasibleError(ValueError):
    """The planned motion needs a cable tension outside ``[T_min, T_max]``."""


class TensionLimits(NamedTuple):
    """The planner's tension limits and where each came from (for messages).

    Attributes:
      low, high: ``T_min``, ``T_max``, N (``0 <= low < high``).
      low_origin, high_origin: how each was set, in words (the robot file's key, the default
        derived from the weight, or the caller's override, e.g. a command-line flag).
    """

    low: float
    high: float
    low_origin: str
    high_origin: str


def _weight(robot: Robot) -> float:
    g = float(np.linalg.norm(np.asarray(robot.gravity, dtype=float)))
    return float(np.asarray(robot.mass, dtype=float)) * (g if g > 0 else STANDARD_GRAVITY)


def tension_limits(
    robot: Robot,
    t_min: float | None = None,
    t_max: float | None = None,
    *,
    override: tuple[str, str] = ("t_min", "t_max"),
) -> TensionLimits:
    """The planner's lowest and highest cable tension for ``robot``, N, with their origins.

    In order of precedence: ``t_min`` / ``t_max`` (a caller's override, e.g. ``--t-min``);
    the robot's ``tension_min`` / ``tension_max`` (its file's keys); the defaults derived from
    its weight ``W = m |g|`` and its ``n`` cables, ``T_min = TENSION_MIN_SHARE W / n`` and
    ``T_max = TENSION_MAX_WEIGHTS W`` (see those constants for why).

    Args:
      robot: one robot (not a batch).
      t_min, t_max: overrides, N, or ``None``.
      override: the names of the overrides in messages (e.g. ``("--t-min", "--t-max")``).

    Raises:
      ValueError: unless ``0 <= T_min < T_max``, both finite.
    """
    weight = _weight(robot)
    low, low_origin = t_min, override[0]
    if low is None:
        low, low_origin = robot.tension_min, "the robot file's tension_min"
    if low is None:
        low = TENSION_MIN_SHARE * weight / robot.n
        low_origin = f"the default {TENSION_MIN_SHARE:g} m g / n derived from the weight"
    high, high_origin = t_max, override[1]
    if high is None:
        high, high_origin = robot.tension_max, "the robot file's tension_max"
    if high is None:
        high = TENSION_MAX_WEIGHTS * weight
        high_origin = f"the default {TENSION_MAX_WEIGHTS:g} m g derived from the weight"
    low, high = float(low), float(high)
    if not (math.isfinite(low) and math.isfinite(high) and 0 <= low < high):
        raise ValueError(
            f"tension bounds: expected finite 0 <= T_min < T_max, got T_min = {low:g} N "
            f"({low_origin}) and T_max = {high:g} N ({high_origin})"
        )
    return TensionLimits(low, high, low_origin, high_origin)


class Trajectory(NamedTuple):
    """A sampled end-effector motion; every field is stacked over time ``(T, ...)``.

    Attributes: ``t (T,)`` s; ``p, pd, pdd (T, d)`` in m, m/s, m/s^2.
    """

    t: Array
    p: Array
    pd: Array
    pdd: Array


class PoseTrajectory(NamedTuple):
    """A sampled rigid-platform motion (SPEC section 6); every field stacked over time.

    Attributes:
      t: ``(T,)`` s.
      pose: ``(T, 7)`` ``[p; quaternion]`` (m; unit, scalar first), planar ``(T, 3)``
        ``[x, y, phi]`` (m, rad).
      twist: ``(T, 6)`` ``[pd; w]`` (m/s; rad/s, world frame), planar ``[vx, vy, wz]``.
      twistdot: its time derivative ``[pdd; wd]``, m/s^2 and rad/s^2.
    """

    t: Array
    pose: Array
    twist: Array
    twistdot: Array


class TorquePlan(NamedTuple):
    """Inverse dynamics of a trajectory: references and feed-forward torques, ``(T, ...)``.

    Attributes:
      trajectory: the planned :class:`Trajectory` (a rigid platform's: :class:`PoseTrajectory`).
      theta, thetad: ``(T, n)`` reference winch angles (rad) and speeds (rad/s).
      tensions: ``(T, n)`` planned cable tensions, N.
      tau: ``(T, n)`` feed-forward motor torques, N m.
    """

    trajectory: Trajectory
    theta: Array
    thetad: Array
    tensions: Array
    tau: Array


def quintic_line(start, end, duration: float, dt: float, hold: float = 0.0) -> Trajectory:
    """Rest-to-rest straight line with the 5th-degree law ``s = 10 u^3 - 15 u^4 + 6 u^5``.

    Args:
      start, end: ``(d,)`` end points, m.
      duration: motion time ``T``, s (positive).
      dt: sample time, s (positive).
      hold: extra time at rest at ``end``, s.

    Returns:
      A :class:`Trajectory` sampled at ``t_k = k dt``, ``k = 0 .. round((T + hold) / dt)``.
    """
    if not duration > 0 or not dt > 0 or hold < 0:
        raise ValueError(
            f"quintic_line: expected duration > 0, dt > 0, hold >= 0; got {duration}, {dt}, {hold}"
        )
    start = jnp.asarray(start, dtype=jnp.result_type(float))
    end = jnp.asarray(end, dtype=start.dtype)
    steps = int(round((duration + hold) / dt))
    t = jnp.arange(steps + 1, dtype=start.dtype) * dt
    u = jnp.clip(t / duration, 0.0, 1.0)
    s = u**3 * (10.0 - 15.0 * u + 6.0 * u**2)
    sd = 30.0 * u**2 * (1.0 - u) ** 2 / duration
    sdd = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u) / duration**2
    delta = end - start
    return Trajectory(t, start + s[:, None] * delta, sd[:, None] * delta, sdd[:, None] * delta)


def tension_distribution(robot: Robot, p: Array, wrench: Array, t_min, t_max) -> Array:
    """Cable tensions ``T`` with ``sum_i T_i u_i = wrench``, in closed form, ``(n,)``, N.

    ``wrench = m (g - pdd)`` is the force the cables must supply, with ``u_i`` pointing from exit
    point to mass. With one redundant cable (``n = d + 1``, as the paper's robot) the solutions
    form a line ``T_p + s N``; we take the midpoint of the feasible interval of ``s``, which lies
    in ``[T_min, T_max]`` whenever any solution does. Otherwise the improved closed form of Pott
    ``T = T_m + A^+ (w - A T_m)``, ``T_m = (T_min + T_max) / 2``; check the bounds afterwards.
    """
    a = unit_vectors(robot, p).T
    pinv = jnp.linalg.pinv(a)
    if robot.n - robot.d != 1:
        t_mid = jnp.full((robot.n,), 0.5 * (t_min + t_max), dtype=p.dtype)
        return t_mid + pinv @ (wrench - a @ t_mid)
    particular = pinv @ wrench
    null = jnp.linalg.svd(a)[2][-1]
    safe = jnp.where(jnp.abs(null) > 1e-12, null, 1.0)
    b1 = (t_min - particular) / safe
    b2 = (t_max - particular) / safe
    lo = jnp.max(jnp.where(jnp.abs(null) > 1e-12, jnp.minimum(b1, b2), -jnp.inf))
    hi = jnp.min(jnp.where(jnp.abs(null) > 1e-12, jnp.maximum(b1, b2), jnp.inf))
    return particular + 0.5 * (lo + hi) * null


def inverse_dynamics(robot: Robot, traj: Trajectory, t_min=None, t_max=None) -> TorquePlan:
    """Feed-forward torques for a trajectory through the projection model (jit-safe).

    ``Jm thetadd = tau + r T`` on each winch, so ``tau = Jm thetadd - r T`` with ``thetadd``
    from the kinematics of the planned motion and ``T`` from :func:`tension_distribution`
    within ``[t_min, t_max]`` (N; ``None``: the robot's, :func:`tension_limits`).
    """
    if t_min is None or t_max is None:
        limits = tension_limits(robot)
        t_min = limits.low if t_min is None else t_min
        t_max = limits.high if t_max is None else t_max

    def one(p, pd, pdd):
        wrench = robot.mass * (robot.gravity - pdd) + robot.external_force
        tensions = tension_distribution(robot, p, wrench, t_min, t_max)
        thetadd = winch_accel(robot, p, pd, pdd)
        tau = robot.motor_inertia * thetadd - robot.winch_radius * tensions
        return (
            inverse_kinematics(robot, p),
            inverse_kinematics_velocity(robot, p, pd),
            tensions,
            tau,
        )

    theta, thetad, tensions, tau = jax.vmap(one)(traj.p, traj.pd, traj.pdd)
    return TorquePlan(traj, theta, thetad, tensions, tau)


def quintic_pose(
    start_pose,
    end_position,
    duration: float,
    dt: float,
    *,
    axis=None,
    angle=0.0,
    hold: float = 0.0,
) -> PoseTrajectory:
    """Rest-to-rest pose motion: the quintic line for the centre of mass and a rotation about a
    fixed world axis through it by ``angle``, both with the law ``s(t)`` of :func:`quintic_line`.

    Spatial: ``R(t) = Rot(axis, s(t) angle) R_0``, so ``w = s' angle axis`` and ``wd = s''
    angle axis``; planar: ``phi(t) = phi_0 + s(t) angle``.

    Args:
      start_pose: ``(7,)`` ``[p; quaternion]`` or planar ``(3,)`` ``[x, y, phi]``.
      end_position: ``(3,)`` or ``(2,)`` end point of the centre of mass, m.
      duration, dt, hold: as :func:`quintic_line`, s.
      axis: ``(3,)`` rotation axis in the world frame (any non-zero length; spatial only).
      angle: rotation angle, rad.

    Returns:
      A :class:`PoseTrajectory` on ``t_k = k dt``.
    """
    if not duration > 0 or not dt > 0 or hold < 0:
        raise ValueError(
            f"quintic_pose: expected duration > 0, dt > 0, hold >= 0; got {duration}, {dt}, {hold}"
        )
    start_pose = jnp.asarray(start_pose, dtype=jnp.result_type(float))
    axis = jnp.asarray([1.0, 0.0, 0.0] if axis is None else axis, dtype=start_pose.dtype)
    return _quintic_pose(
        start_pose,
        jnp.asarray(end_position, dtype=start_pose.dtype),
        float(duration),
        float(dt),
        float(hold),
        axis,
        angle,
    )


@functools.partial(jax.jit, static_argnums=(2, 3, 4))
def _quintic_pose(start_pose, end_position, duration, dt, hold, axis, angle) -> PoseTrajectory:
    d = 3 if start_pose.shape[-1] == 7 else 2
    line = quintic_line(start_pose[:d], end_position, duration, dt, hold)
    law = quintic_line(
        jnp.zeros(1, start_pose.dtype), jnp.ones(1, start_pose.dtype), duration, dt, hold
    )
    angle = jnp.asarray(angle, dtype=start_pose.dtype)
    if d == 2:
        phi = start_pose[2] + law.p * angle
        return PoseTrajectory(
            line.t,
            jnp.concatenate([line.p, phi], axis=1),
            jnp.concatenate([line.pd, law.pd * angle], axis=1),
            jnp.concatenate([line.pdd, law.pdd * angle], axis=1),
        )
    spin = angle * axis / jnp.linalg.norm(axis)  # rotation vector of the whole turn, rad
    turns = jax.vmap(quat_from_rotvec)(law.p * spin)
    quat = jax.vmap(quat_multiply, in_axes=(0, None))(turns, start_pose[3:])
    return PoseTrajectory(
        line.t,
        jnp.concatenate([line.p, quat], axis=1),
        jnp.concatenate([line.pd, law.pd * spin], axis=1),
        jnp.concatenate([line.pdd, law.pdd * spin], axis=1),
    )


def distribute_tensions(a: Array, wrench: Array, t_min, t_max, iterations: int = 200) -> Array:
    """Tensions ``T`` with ``A T = wrench`` closest to ``T_m = (T_min + T_max) / 2`` within the
    limits, for any redundancy ``n - rows(A) >= 0``, ``(n,)``, N.

    The improved closed form of Pott, ``T = T_m + A^+ (w - A T_m)``, is the answer whenever it
    lies in ``[T_min, T_max]``; otherwise Dykstra's alternating projections between the
    solutions of ``A T = w`` and the box converge to the feasible tensions nearest ``T_m``
    (a fixed number of ``iterations``, static; jit-, vmap- and grad-safe), and a last step
    solves the closed form again with the cables Dykstra left at a limit held there (exact
    when that active set is the optimum's; kept only if it stays within the limits). The
    result always realises the wrench; its bounds are to be checked (infeasible wrenches
    leave them).

    Args:
      a: ``(k, n)`` wrench matrix (``k = 6`` spatial platform, ``3`` planar, ``d`` point mass).
      wrench: ``(k,)`` the wrench the cables must exert, N and N m.
      t_min, t_max: tension limits, N.
      iterations: Dykstra sweeps (each one projection on either set).
    """
    pinv = jnp.linalg.pinv(a)

    def onto_solutions(x):
        return x - pinv @ (a @ x - wrench)

    def sweep(_, carry):
        x, p, q, _y = carry
        y = onto_solutions(x + p)
        p = x + p - y
        x_new = jnp.clip(y + q, t_min, t_max)
        return x_new, p, y + q - x_new, y

    t_mid = jnp.full(a.shape[-1:], 0.5 * (t_min + t_max), dtype=wrench.dtype)
    zero = jnp.zeros_like(t_mid)
    x, _, _, y = jax.lax.fori_loop(0, iterations, sweep, (t_mid, zero, zero, t_mid))
    # polish: the box iterate sits exactly at the limits of the active cables
    held = (x <= t_min) | (x >= t_max)
    a_free = jnp.where(held[None, :], 0.0, a)
    fixed = jnp.where(held, x, t_mid)
    polished = fixed + jnp.linalg.pinv(a_free) @ (wrench - a @ fixed)
    span = t_max - t_min
    ok = (
        jnp.all(polished >= t_min - 1e-12 * span)
        & jnp.all(polished <= t_max + 1e-12 * span)
        & (
            jnp.max(jnp.abs(a @ polished - wrench))
            <= jnp.max(jnp.abs(a @ y - wrench)) + 1e-9 * (1.0 + jnp.max(jnp.abs(wrench)))
        )
    )
    return jnp.where(ok, polished, y)


def pose_rate(robot: Robot, pose: Array, twist: Array) -> Array:
    """Time derivative of a pose under a twist, ``(pose_size,)``: spatial ``[pd; 0.5 [0, w] (x)
    quat]`` (SPEC 6), planar ``[vx, vy, wz]`` (and a point mass's velocity)."""
    if robot.rigid and robot.d == 3:
        return jnp.concatenate([twist[:3], quat_rate(pose[3:7], twist[3:])])
    return twist


def platform_wrench(robot: Robot, pose: Array, twist: Array, twistdot: Array) -> Array:
    """The wrench the cables must exert for an acceleration, by Newton-Euler (SPEC 6).

    ``M twistdot + bias - [m g + f_ext; 0]`` (:func:`jaxcdpr.platforms.platform_mass_matrix`,
    :func:`~jaxcdpr.platforms.platform_bias`), i.e. ``[m (pdd - g) - f_ext; I_w wd + w x I_w w]``
    with ``I_w = R I_b R^T`` (planar ``[m (pdd - g) - f_ext; I wz']``): force in N, moment about
    the centre of mass in N m, world frame, ``(twist_size,)``. With ``robot.first_moment`` (an
    off-centre centre of mass) the mass matrix couples translation and rotation, the bias has
    the centripetal ``w x (w x r)`` and the weight's moment ``r x g`` is taken off too (moments
    about the frame's origin).
    """
    d = robot.d
    inertial = platform_mass_matrix(robot, pose) @ twistdot + platform_bias(robot, pose, twist)
    wrench = inertial.at[:d].add(-(robot.mass * robot.gravity + robot.external_force))
    if robot.first_moment is not None:  # the weight acts at the centre of mass
        wrench = wrench.at[d:].add(-weight_moment(robot, pose))
    return wrench


def pose_inverse_dynamics(robot: Robot, traj: PoseTrajectory, t_min=5.0, t_max=200.0) -> TorquePlan:
    """Feed-forward torques for a rigid platform's motion (jit-safe), SPEC sections 1 and 6.

    Tensions from :func:`distribute_tensions` of :func:`platform_wrench` on the wrench matrix,
    winch references from the pose's inverse kinematics and its rates
    (:func:`jaxcdpr.platforms.rigid_winch_speeds`, :func:`~jaxcdpr.platforms.rigid_winch_accel`),
    and
    ``tau = Jm thetadd - r T + tau_f(thetad)`` (``Jm thetadd = tau + r T - tau_f``).
    """

    def one(pose, twist, twistdot):
        a = wrench_matrix(robot, pose)
        tensions = distribute_tensions(
            a, platform_wrench(robot, pose, twist, twistdot), t_min, t_max
        )
        thetad = rigid_winch_speeds(robot, pose, twist)
        thetadd = rigid_winch_accel(robot, pose, twist, twistdot)
        tau = (
            robot.motor_inertia * thetadd
            - robot.winch_radius * tensions
            + winch_friction(robot, thetad)
        )
        return pose_inverse_kinematics(robot, pose), thetad, tensions, tau

    theta, thetad, tensions, tau = jax.vmap(one)(traj.pose, traj.twist, traj.twistdot)
    return TorquePlan(traj, theta, thetad, tensions, tau)


#: Compiled once per robot and trajectory shape (traced op by op, the tension distribution's
#: iterations would dispatch one by one).
_pose_inverse_dynamics = jax.jit(pose_inverse_dynamics)


def _refuse_infeasible(
    plan: TorquePlan, limits: TensionLimits, motion: str, override: tuple[str, str]
) -> TorquePlan:
    t_min, t_max = limits.low, limits.high
    tensions = np.asarray(plan.tensions)
    tol = 1e-6 * max(1.0, t_max)
    bad = ~np.isfinite(tensions) | (tensions < t_min - tol) | (tensions > t_max + tol)
    if bad.any():
        k, i = np.argwhere(bad)[0]
        raise MotionInfeasibleError(
            f"{motion} is not feasible: at "
            f"t = {float(plan.trajectory.t[k]):.3f} s cable {i + 1} needs a tension of "
            f"{tensions[k, i]:.3g} N, outside [{t_min:.4g}, {t_max:.4g}] N (T_min from "
            f"{limits.low_origin}, T_max from {limits.high_origin}; try a slower motion or an "
            f"end point inside the workspace, or set the limits with tension_min / tension_max "
            f"in the robot file or {override[0]} / {override[1]})"
        )
    return plan


def plan_pose_motion(
    robot: Robot,
    start_pose,
    end_position,
    duration: float,
    dt: float,
    *,
    axis=None,
    angle: float = 0.0,
    hold: float = 0.0,
    t_min: float | None = None,
    t_max: float | None = None,
    override: tuple[str, str] = ("t_min", "t_max"),
) -> TorquePlan:
    """Plan a rigid platform's pose motion (:func:`quintic_pose`) and its feed-forward torques.

    Args:
      robot: a robot with a platform (``robot.rigid``).
      start_pose: ``(7,)`` / planar ``(3,)`` start pose; ``None``: the robot's rest pose.
      end_position: ``(d,)`` end point of the centre of mass, m.
      duration, dt, hold: s. axis, angle: the rotation (world axis, rad; planar: ``angle``).
      t_min, t_max, override: tension limits overriding the robot's, N, and their names in
        messages, as :func:`plan_motion`.

    Raises:
      ValueError: limits not ``0 <= T_min < T_max``.
      MotionInfeasibleError: naming the first time at which a tension leaves
        ``[T_min, T_max]`` (N), the cable, where the limits came from and how to change them.
    """
    limits = tension_limits(robot, t_min, t_max, override=override)
    t_min, t_max = limits.low, limits.high
    start_pose = rest_pose(robot) if start_pose is None else jnp.asarray(start_pose)
    traj = quintic_pose(start_pose, end_position, duration, dt, axis=axis, angle=angle, hold=hold)
    plan = _pose_inverse_dynamics(robot, traj, t_min, t_max)
    start_m = np.round(np.asarray(start_pose, dtype=float)[: robot.d], 4).tolist()
    end_m = np.round(np.asarray(end_position, dtype=float), 4).tolist()
    turn = f" turning {np.degrees(float(angle)):.4g} deg" if float(angle) else ""
    motion = f"motion from {start_m} to {end_m}{turn} in {duration} s"
    return _refuse_infeasible(plan, limits, motion, override)


def plan_motion(
    robot: Robot,
    start,
    end,
    duration: float,
    dt: float,
    *,
    hold: float = 0.0,
    t_min: float | None = None,
    t_max: float | None = None,
    override: tuple[str, str] = ("t_min", "t_max"),
    axis=None,
    angle: float = 0.0,
) -> TorquePlan:
    """Plan a quintic line and its feed-forward torques; refuse an infeasible motion.

    A robot with a rigid platform (``robot.rigid``) gets :func:`plan_pose_motion`: ``start``
    is then its start pose (``None``: the rest pose), ``end`` the end of the centre of mass,
    and ``axis``, ``angle`` (rad) the rotation; a point mass cannot rotate.

    Args:
      robot: one robot; start, end: ``(d,)`` m; duration, dt, hold: s (:func:`quintic_line`).
      t_min, t_max: tension limits overriding the robot's, N (``None``: the robot file's
        ``tension_min`` / ``tension_max``, else the defaults from its weight; see
        :func:`tension_limits`).
      override: the names of ``t_min`` / ``t_max`` in messages (the CLI: its flags).
      axis, angle: a rigid platform's rotation (world axis; rad).

    Raises:
      ValueError: limits not ``0 <= T_min < T_max``.
      MotionInfeasibleError: naming the first time at which a tension leaves
        ``[T_min, T_max]`` (N), the cable, where the limits came from and how to change them.
    """
    if robot.rigid:
        return plan_pose_motion(
            robot,
            start,
            end,
            duration,
            dt,
            axis=axis,
            angle=angle,
            hold=hold,
            t_min=t_min,
            t_max=t_max,
            override=override,
        )
    if axis is not None or angle:
        raise ValueError(
            "plan_motion: a rotation needs a robot with a rigid platform; this "
            "one has a point-mass end-effector"
        )
    limits = tension_limits(robot, t_min, t_max, override=override)
    plan = inverse_dynamics(
        robot, quintic_line(start, end, duration, dt, hold), limits.low, limits.high
    )
    # .tolist(): plain floats in the message (a list of NumPy scalars prints np.float64(..)).
    start_m = np.round(np.asarray(start, dtype=float), 4).tolist()
    end_m = np.round(np.asarray(end, dtype=float), 4).tolist()
    return _refuse_infeasible(
        plan, limits, f"motion from {start_m} to {end_m} in {duration} s", override
    )
