"""The "real system": the projection model under feed-forward + PD torques (SPEC section 2).

The minimal state ``[pd; p]`` is integrated by RK4 with substeps; at each sample the encoders
are read (quantized), a light PD on the measured angles corrects the feed-forward torques, and
the torque is held over the sample. The observers are given the torques actually applied.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcdpr.formulations.base import cable_tensions
from jaxcdpr.formulations.projection import projection_accel, projection_minimal_accel
from jaxcdpr.integrators import rk4
from jaxcdpr.kinematics import inverse_kinematics, lift
from jaxcdpr.motion import TorquePlan
from jaxcdpr.robot import Robot
from jaxcdpr.sensors import encoder_quantize, lowpass_difference_step

__all__ = [
    "Controller",
    "SimulationResult",
    "SlackCableError",
    "pd_gains",
    "simulate",
    "check_taut",
]


class SlackCableError(RuntimeError):
    """A true cable tension went below zero during a simulation."""


class Controller(NamedTuple):
    """The PD on measured motor angles that makes the "real system" track the plan.

    Attributes:
      bandwidth_hz: closed-loop bandwidth of each axis, Hz (SPEC: 3 Hz).
      damping: damping ratio.
      derivative_cutoff_hz: low-pass on the differentiated encoder angles, Hz (SPEC: 20 Hz;
        a raw difference of quantized angles would kick the torque by ``Kd Delta / dt``).
      enabled: set false for open-loop feed-forward only.
    """

    bandwidth_hz: float = 3.0
    damping: float = 1.0
    derivative_cutoff_hz: float = 20.0
    enabled: bool = True


def pd_gains(robot: Robot, controller: Controller) -> tuple[Array, Array]:
    """Per-axis gains ``Kp = J_eff w^2``, ``Kd = 2 zeta J_eff w``, ``w = 2 pi bandwidth``.

    ``J_eff,i = Jm_i + 2 m r_i^2 / n`` is the inertia a winch sees, with the end-effector's mass
    shared by the cables (4.3e-3 kg m^2 on the paper robot, so ``Kd Delta / dt`` is 1.7 N m).
    """
    w = 2.0 * jnp.pi * controller.bandwidth_hz
    j_eff = robot.motor_inertia + 2.0 * robot.mass * robot.winch_radius**2 / robot.n
    # ``enabled`` may be a tracer when ``simulate`` is jitted with the controller as an argument.
    scale = jnp.where(jnp.asarray(controller.enabled), 1.0, 0.0)
    return scale * j_eff * w**2, scale * 2.0 * controller.damping * j_eff * w


class SimulationResult(NamedTuple):
    """A simulated run, every field stacked over the samples ``t_k = k dt``.

    Attributes:
      t: ``(T,)`` s.
      q, qd: ``(T, d + n)`` true coordinates ``[p; theta]`` and rates (lifted from ``p, pd``).
      tau: ``(T, n)`` torques applied over ``[t_k, t_k+1)``, N m.
      theta_measured: ``(T, n)`` quantized encoder angles at ``t_k``, rad.
      tensions: ``(T, n)`` true cable tensions at ``t_k`` under ``tau_k``, N.
    """

    t: Array
    q: Array
    qd: Array
    tau: Array
    theta_measured: Array
    tensions: Array


def simulate(
    robot: Robot,
    plan: TorquePlan,
    dt: float,
    *,
    substeps: int = 10,
    controller: Controller | None = None,
    p0: Array | None = None,
    pd0: Array | None = None,
) -> SimulationResult:
    """Simulate the "real system" along a torque plan (pure, jit-safe).

    Args:
      robot: the true robot.
      plan: references and feed-forward torques from :func:`jaxcdpr.motion.plan_motion`.
      dt: sample time of encoders and torques, s.
      substeps: RK4 substeps per sample (static).
      controller: the PD on the measured angles.
      p0, pd0: initial position and velocity; default the plan's first sample.

    Returns:
      :class:`SimulationResult`. Use :func:`check_taut` to refuse a run with a slack cable.
    """
    traj = plan.trajectory
    p0 = traj.p[0] if p0 is None else p0
    pd0 = traj.pd[0] if pd0 is None else pd0
    controller = Controller() if controller is None else controller
    kp, kd = pd_gains(robot, controller)
    d = robot.d

    def field(s, tau):
        pd, p = s[:d], s[d:]
        return jnp.concatenate([projection_minimal_accel(robot, p, pd, tau), pd])

    step = rk4(field, dt, substeps)
    theta0 = encoder_quantize(robot, inverse_kinematics(robot, p0))

    def body(carry, ref):
        s, filt = carry
        tau_ff, theta_ref, thetad_ref = ref
        pd, p = s[:d], s[d:]
        theta_meas = encoder_quantize(robot, inverse_kinematics(robot, p))
        filt, rate = lowpass_difference_step(filt, theta_meas, dt, controller.derivative_cutoff_hz)
        tau = tau_ff + kp * (theta_ref - theta_meas) + kd * (thetad_ref - rate)
        q, qd = lift(robot, p, pd)
        qdd = projection_accel(robot, None, q, qd, tau)
        tensions = cable_tensions(robot, q, qd, qdd, tau)
        return (step(s, tau), filt), (q, qd, tau, theta_meas, tensions)

    s0 = jnp.concatenate([pd0, p0])
    init = (s0, (theta0, jnp.zeros_like(theta0)))
    _, (q, qd, tau, theta_meas, tensions) = jax.lax.scan(
        body, init, (plan.tau, plan.theta, plan.thetad)
    )
    return SimulationResult(traj.t, q, qd, tau, theta_meas, tensions)


def check_taut(result: SimulationResult, min_tension: float = 0.0) -> float:
    """Return the minimum true tension (N); raise :class:`SlackCableError` below ``min_tension``."""
    tensions = np.asarray(result.tensions)
    k, i = np.unravel_index(np.argmin(tensions), tensions.shape)
    lowest = float(tensions[k, i])
    if not np.isfinite(tensions).all() or lowest < min_tension:
        raise SlackCableError(
            f"cable {i + 1} goes slack in the simulation: tension {lowest:.3g} N at "
            f"t = {float(result.t[k]):.3f} s (below {min_tension} N). Slow the motion, raise "
            f"T_min of the tension distribution, or allow slack explicitly."
        )
    return lowest
