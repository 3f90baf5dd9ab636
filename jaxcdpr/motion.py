"""Planned motions and the torques that realise them (paper Section 4.1, SPEC section 2).

A rest-to-rest straight line with a 5th-degree polynomial time law; inverse dynamics through
the projection model; a closed-form tension distribution keeping every tension in
``[T_min, T_max]``; the feed-forward motor torques ``tau = Jm thetadd - r T``.

The limits ``[T_min, T_max]`` come from the robot (its file's ``tension_min`` and
``tension_max``, SPEC section 3) or, where it gives none, from its weight and number of cables
(:func:`tension_limits`); a caller (the ``--t-min`` / ``--t-max`` flags) may override both.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcdpr.formulations.projection import winch_accel
from jaxcdpr.kinematics import inverse_kinematics, inverse_kinematics_velocity, unit_vectors
from jaxcdpr.robot import Robot

__all__ = [
    "Trajectory",
    "TorquePlan",
    "MotionInfeasibleError",
    "TensionLimits",
    "TENSION_MIN_SHARE",
    "TENSION_MAX_WEIGHTS",
    "STANDARD_GRAVITY",
    "tension_limits",
    "quintic_line",
    "tension_distribution",
    "inverse_dynamics",
    "plan_motion",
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
    robot: Robot, t_min: float | None = None, t_max: float | None = None, *,
    override: tuple[str, str] = ("t_min", "t_max"),
) -> TensionLimits:  # fmt: skip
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


class TorquePlan(NamedTuple):
    """Inverse dynamics of a trajectory: references and feed-forward torques, ``(T, ...)``.

    Attributes:
      trajectory: the planned :class:`Trajectory`.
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
) -> TorquePlan:
    """Plan a quintic line and its feed-forward torques; refuse an infeasible motion.

    Args:
      robot: one robot; start, end: ``(d,)`` m; duration, dt, hold: s (:func:`quintic_line`).
      t_min, t_max: tension limits overriding the robot's, N (``None``: the robot file's
        ``tension_min`` / ``tension_max``, else the defaults from its weight; see
        :func:`tension_limits`).
      override: the names of ``t_min`` / ``t_max`` in messages (the CLI: its flags).

    Raises:
      ValueError: limits not ``0 <= T_min < T_max``.
      MotionInfeasibleError: naming the first time at which a tension leaves
        ``[T_min, T_max]`` (N), the cable, where the limits came from and how to change them.
    """
    limits = tension_limits(robot, t_min, t_max, override=override)
    t_min, t_max = limits.low, limits.high
    plan = inverse_dynamics(robot, quintic_line(start, end, duration, dt, hold), t_min, t_max)
    tensions = np.asarray(plan.tensions)
    tol = 1e-6 * max(1.0, t_max)
    bad = ~np.isfinite(tensions) | (tensions < t_min - tol) | (tensions > t_max + tol)
    if bad.any():
        k, i = np.argwhere(bad)[0]
        # .tolist(): plain floats in the message (a list of NumPy scalars prints np.float64(..)).
        start_m = np.round(np.asarray(start, dtype=float), 4).tolist()
        end_m = np.round(np.asarray(end, dtype=float), 4).tolist()
        raise MotionInfeasibleError(
            f"motion from {start_m} to {end_m} in {duration} s is not feasible: at "
            f"t = {float(plan.trajectory.t[k]):.3f} s cable {i + 1} needs a tension of "
            f"{tensions[k, i]:.3g} N, outside [{t_min:.4g}, {t_max:.4g}] N (T_min from "
            f"{limits.low_origin}, T_max from {limits.high_origin}; try a slower motion or an "
            f"end point inside the workspace, or set the limits with tension_min / tension_max "
            f"in the robot file or {override[0]} / {override[1]})"
        )
    return plan
