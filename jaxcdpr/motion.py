"""Planned motions and the torques that realise them (paper Section 4.1, SPEC section 2).

A rest-to-rest straight line with a 5th-degree polynomial time law; inverse dynamics through
the projection model; a closed-form tension distribution keeping every tension in
``[T_min, T_max]``; the feed-forward motor torques ``tau = Jm thetadd - r T``.
"""

from __future__ import annotations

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
    "quintic_line",
    "tension_distribution",
    "inverse_dynamics",
    "plan_motion",
]


class MotionInfeasibleError(ValueError):
    """The planned motion needs a cable tension outside ``[T_min, T_max]``."""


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


def inverse_dynamics(robot: Robot, traj: Trajectory, t_min=5.0, t_max=200.0) -> TorquePlan:
    """Feed-forward torques for a trajectory through the projection model (jit-safe).

    ``Jm thetadd = tau + r T`` on each winch, so ``tau = Jm thetadd - r T`` with ``thetadd``
    from the kinematics of the planned motion and ``T`` from :func:`tension_distribution`.
    """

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
    t_min: float = 5.0,
    t_max: float = 200.0,
) -> TorquePlan:
    """Plan a quintic line and its feed-forward torques; refuse an infeasible motion.

    Raises:
      MotionInfeasibleError: naming the first time at which a tension leaves
        ``[t_min, t_max]`` (N), and the cable.
    """
    if not 0 <= t_min < t_max:
        raise ValueError(f"tension bounds: expected 0 <= t_min < t_max, got {t_min}, {t_max}")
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
            f"{tensions[k, i]:.3g} N, outside [{t_min}, {t_max}] N (try a slower motion or "
            f"an end point inside the workspace)"
        )
    return plan
