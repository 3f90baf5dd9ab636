"""The "real system": the projection model under feed-forward + PD torques (SPEC section 2).

The minimal state ``[pd; p]`` is integrated by RK4 with substeps; at each sample the encoders
are read (quantized), a light PD on the measured angles corrects the feed-forward torques, and
the torque is held over the sample. The observers are given the torques actually applied.
The other sensors (load cells, an accelerometer, a position tracker) are read at each sample
together with the encoders, before the new torque acts (SPEC section 3):
:func:`measure_sensors` adds their noise.

A robot with a rigid platform (SPEC section 6) is simulated in its minimal coordinates, pose
and twist, by Newton-Euler with the winches' reflected inertia
(:func:`jaxcdpr.platforms.rigid_minimal_accel`): RK4 with substeps, the quaternion renormalised
after each; the same PD, encoders and sensors, plus an orientation tracker and a gyroscope
(:func:`simulate` picks the path statically from ``robot.rigid``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcdpr.encoders import encoder_quantize, lowpass_difference_step
from jaxcdpr.formulations.base import cable_tensions
from jaxcdpr.formulations.projection import projection_accel, projection_minimal_accel
from jaxcdpr.integrators import rk4
from jaxcdpr.kinematics import inverse_kinematics, lift
from jaxcdpr.motion import TorquePlan, pose_rate
from jaxcdpr.platforms import (
    pose_inverse_kinematics,
    pose_rotation,
    rigid_minimal_accel,
    rigid_winch_accel,
    rigid_winch_speeds,
)
from jaxcdpr.robot import Robot, winch_friction
from jaxcdpr.robot_files import SensorNoise
from jaxcdpr.rotations import quat_from_rotvec, quat_multiply

__all__ = [
    "Controller",
    "SimulationResult",
    "SlackCableError",
    "pd_gains",
    "simulate",
    "platform_tensions",
    "check_taut",
    "tracker_rows",
    "measure_sensors",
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
      sensed_tensions: ``(T, n)`` what ideal load cells read at ``t_k``: the true tensions
        under ``tau_{k-1}`` (on the first row under ``tau_0``), N.
      specific_force: ``(T, d)`` what an ideal world-aligned accelerometer reads at ``t_k``,
        ``pdd - g`` under ``tau_{k-1}`` (on the first row under ``tau_0``), m/s^2.
      position: ``(T, d)`` the true end-effector position at ``t_k`` (an ideal tracker), m.
      orientation: rigid platforms: ``(T, 4)`` the true quaternion (planar ``(T, 1)`` angle,
        rad) at ``t_k`` (an ideal orientation tracker); ``None`` for a point mass.
      angular_rate: rigid platforms: ``(T, 3)`` what an ideal gyroscope reads, ``R^T w`` in the
        body frame (planar ``(T, 1)``, ``wz``), rad/s; ``None`` for a point mass.

    On a rigid platform ``q, qd`` are ``[pose; theta]`` and ``[twist; thetad]`` (SPEC 6) and
    ``specific_force`` is in the body frame, ``R^T (pdd - g)``.
    """

    t: Array
    q: Array
    qd: Array
    tau: Array
    theta_measured: Array
    tensions: Array
    sensed_tensions: Array | None = None
    specific_force: Array | None = None
    position: Array | None = None
    orientation: Array | None = None
    angular_rate: Array | None = None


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

    A rigid platform (``robot.rigid``): ``p0, pd0`` are its initial pose and twist, default
    the plan's first sample (see :func:`_simulate_platform`).
    """
    controller = Controller() if controller is None else controller
    if robot.rigid:
        return _simulate_platform(robot, plan, dt, substeps, controller, p0, pd0)
    traj = plan.trajectory
    p0 = traj.p[0] if p0 is None else p0
    pd0 = traj.pd[0] if pd0 is None else pd0
    kp, kd = pd_gains(robot, controller)
    d = robot.d

    def field(s, tau):
        pd, p = s[:d], s[d:]
        return jnp.concatenate([projection_minimal_accel(robot, p, pd, tau), pd])

    step = rk4(field, dt, substeps)
    theta0 = encoder_quantize(robot, inverse_kinematics(robot, p0))

    def body(carry, ref):
        s, filt, tau_prev, first = carry
        tau_ff, theta_ref, thetad_ref = ref
        pd, p = s[:d], s[d:]
        theta_meas = encoder_quantize(robot, inverse_kinematics(robot, p))
        filt, rate = lowpass_difference_step(filt, theta_meas, dt, controller.derivative_cutoff_hz)
        tau = tau_ff + kp * (theta_ref - theta_meas) + kd * (thetad_ref - rate)
        q, qd = lift(robot, p, pd)
        qdd = projection_accel(robot, None, q, qd, tau)
        tensions = cable_tensions(robot, q, qd, qdd, tau)
        # the other sensors read before tau acts: under the torque held since t_{k-1}
        tau_read = jnp.where(first, tau, tau_prev)
        qdd_read = projection_accel(robot, None, q, qd, tau_read)
        sensed = cable_tensions(robot, q, qd, qdd_read, tau_read)
        force = qdd_read[:d] - robot.gravity
        out = (q, qd, tau, theta_meas, tensions, sensed, force)
        return (step(s, tau), filt, tau, jnp.zeros_like(first)), out

    s0 = jnp.concatenate([pd0, p0])
    init = (s0, (theta0, jnp.zeros_like(theta0)), jnp.zeros_like(theta0), jnp.asarray(True))
    _, (q, qd, tau, theta_meas, tensions, sensed, force) = jax.lax.scan(
        body, init, (plan.tau, plan.theta, plan.thetad)
    )
    return SimulationResult(traj.t, q, qd, tau, theta_meas, tensions, sensed, force, q[:, :d])


def platform_tensions(
    robot: Robot, pose: Array, twist: Array, twistdot: Array, tau: Array
) -> Array:
    """True cable tensions of a rigid platform from its motion and the torques, ``(n,)``, N.

    From each winch's equation ``Jm thetadd = tau + r T - tau_f(thetad)`` (SPEC sections 1, 6),
    with the winch rates of the platform's motion (:func:`jaxcdpr.platforms.rigid_winch_speeds`,
    :func:`~jaxcdpr.platforms.rigid_winch_accel`).
    """
    thetad = rigid_winch_speeds(robot, pose, twist)
    thetadd = rigid_winch_accel(robot, pose, twist, twistdot)
    jm, r = robot.motor_inertia, robot.winch_radius
    return (jm * thetadd - tau + winch_friction(robot, thetad)) / r


def _unit_quaternion(s: Array, at: int) -> Array:
    """``s`` with its quaternion ``s[at : at + 4]`` renormalised (RK4 keeps it unit to O(h^5))."""
    quat = s[at : at + 4]
    return s.at[at : at + 4].set(quat / jnp.linalg.norm(quat))


def _simulate_platform(robot, plan, dt, substeps, controller, pose0, twist0) -> SimulationResult:
    """:func:`simulate` for a rigid platform: state ``[twist; pose]``, the same PD and sensors.

    Newton-Euler in minimal coordinates (:func:`jaxcdpr.platforms.rigid_minimal_accel`), RK4
    with ``substeps`` per sample and the quaternion renormalised after each substep; the torque
    is held over the sample. Load cells and the accelerometer read under ``tau_{k-1}``.
    """
    traj = plan.trajectory
    pose0 = traj.pose[0] if pose0 is None else pose0
    twist0 = traj.twist[0] if twist0 is None else twist0
    kp, kd = pd_gains(robot, controller)
    k, d = robot.twist_size, robot.d
    spatial = d == 3

    def field(s, tau):
        twist, pose = s[:k], s[k:]
        return jnp.concatenate(
            [rigid_minimal_accel(robot, pose, twist, tau), pose_rate(robot, pose, twist)]
        )

    one = rk4(field, dt / substeps)

    def substep(_, s_tau):
        s, tau = s_tau
        s = one(s, tau)
        return (_unit_quaternion(s, k + 3) if spatial else s), tau

    def step(s, tau):
        return jax.lax.fori_loop(0, substeps, substep, (s, tau))[0]

    theta0 = encoder_quantize(robot, pose_inverse_kinematics(robot, pose0))

    def body(carry, ref):
        s, filt, tau_prev, first = carry
        tau_ff, theta_ref, thetad_ref = ref
        twist, pose = s[:k], s[k:]
        theta = pose_inverse_kinematics(robot, pose)
        theta_meas = encoder_quantize(robot, theta)
        filt, rate = lowpass_difference_step(filt, theta_meas, dt, controller.derivative_cutoff_hz)
        tau = tau_ff + kp * (theta_ref - theta_meas) + kd * (thetad_ref - rate)
        # the other sensors read before tau acts: under the torque held since t_{k-1}
        tau_read = jnp.where(first, tau, tau_prev)

        def under(u):
            accel = rigid_minimal_accel(robot, pose, twist, u)
            return accel, platform_tensions(robot, pose, twist, accel, u)

        # both torques in one traced call (half the program to compile)
        (_, twistdot_read), (tensions, sensed) = jax.vmap(under)(jnp.stack([tau, tau_read]))
        # the accelerometer and the gyroscope read in the platform (body) frame
        rot = pose_rotation(robot, pose)
        force = rot.T @ (twistdot_read[:d] - robot.gravity)
        gyro = rot.T @ twist[3:] if spatial else twist[2:]
        thetad = rigid_winch_speeds(robot, pose, twist)
        q, qd = jnp.concatenate([pose, theta]), jnp.concatenate([twist, thetad])
        out = (q, qd, tau, theta_meas, tensions, sensed, force, gyro)
        return (step(s, tau), filt, tau, jnp.zeros_like(first)), out

    s0 = jnp.concatenate([twist0, pose0])
    init = (s0, (theta0, jnp.zeros_like(theta0)), jnp.zeros_like(theta0), jnp.asarray(True))
    _, (q, qd, tau, theta_meas, tensions, sensed, force, gyro) = jax.lax.scan(
        body, init, (plan.tau, plan.theta, plan.thetad)
    )
    return SimulationResult(
        traj.t,
        q,
        qd,
        tau,
        theta_meas,
        tensions,
        sensed,
        force,
        q[:, :d],
        q[:, d : robot.pose_size],
        gyro,
    )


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


def tracker_rows(rows: int, dt: float, rate_hz: float) -> np.ndarray:
    """Rows of a ``dt`` grid on which a sensor sampling at ``rate_hz`` gives a sample.

    Row ``k`` has one when ``floor(k dt f)`` steps up (row 0 always): exactly ``f`` samples a
    second on average, each on the grid row at or just after its own sampling time.

    Args:
      rows: length ``T`` of the grid. dt: its step, s. rate_hz: the sampling rate, at most
        ``1 / dt``.

    Returns:
      ``(T,)`` booleans.
    """
    if not (math.isfinite(rate_hz) and 0 < rate_hz <= (1 + 1e-9) / dt):
        raise ValueError(
            f"rate_hz: expected a rate in (0, {1 / dt:g}] Hz (one sample per row "
            f"at most), got {rate_hz}"
        )
    ticks = np.floor(np.arange(rows) * (dt * rate_hz) + 1e-9)
    return np.concatenate([[True], ticks[1:] > ticks[:-1]])


def measure_sensors(
    key: Array,
    result: SimulationResult,
    noise: SensorNoise,
    dt: float,
    *,
    position_rate: float = 100.0,
) -> dict[str, Array]:
    """Noisy readings of the other sensors of a simulated run (SPEC section 3).

    Independent Gaussian noise of the robot file's standard deviations on
    :attr:`SimulationResult.sensed_tensions` (load cells), ``specific_force`` (accelerometer)
    and ``position`` (tracker); load cells and accelerometer sample every row, the tracker at
    ``position_rate`` (:func:`tracker_rows`), NaN on the rows between.

    Args:
      key: a ``jax.random`` key.
      result: the run, from :func:`simulate`.
      noise: the sensors' noise (:func:`jaxcdpr.robot_files.load_sensor_noise`); a sensor whose
        noise is ``None`` is not read.
      dt: the run's sample time, s.
      position_rate: the tracker's sampling rate, Hz (at most ``1 / dt``).

    Returns:
      ``{"tension": (T, n) N, "acceleration": (T, d) m/s^2, "position": (T, d) m}``, the
      sensors with noise only (the :attr:`jaxcdpr.logs.Log.sensors` of a log). A rigid
      platform's run adds ``"orientation"`` (``(T, 4)`` quaternions, planar ``(T, 1)`` rad,
      on the tracker's rows) and ``"gyroscope"`` (``(T, 3)`` / ``(T, 1)`` rad/s, body frame),
      and its accelerometer reads in the body frame (SPEC section 6).
    """
    signals = {
        "tension": (result.sensed_tensions, noise.tension_sd),
        "acceleration": (result.specific_force, noise.acceleration_sd),
        "position": (result.position, noise.position_sd),
    }
    keys = jax.random.split(key, len(signals))
    out = {}
    for k, (name, (truth, sd)) in zip(keys, signals.items(), strict=True):
        if sd is None:
            continue
        sd = jnp.asarray(sd, dtype=truth.dtype)
        out[name] = truth + sd * jax.random.normal(k, truth.shape, truth.dtype)

    def sampled():
        return jnp.asarray(tracker_rows(len(result.t), dt, position_rate))[:, None]

    if "position" in out:
        out["position"] = jnp.where(sampled(), out["position"], jnp.nan)
    if result.orientation is not None:
        # keys of their own: a point mass's noise stays what it was
        out.update(_platform_sensors(jax.random.fold_in(key, len(signals)), result, noise, sampled))
    return out


def _platform_sensors(key, result: SimulationResult, noise: SensorNoise, sampled) -> dict:
    """The orientation tracker (on the position tracker's rows, ``sampled()``) and the
    gyroscope, with noise.

    The tracker's error is a rotation vector ``delta`` in the world frame, ``R_meas = Rot(delta)
    R_true`` (SPEC 6: the orientation error is the rotation vector of ``R_true R_est^T``);
    planar ``phi + delta``.
    """
    out = {}
    k_orient, k_gyro = jax.random.split(key)
    orient, rate = result.orientation, result.angular_rate
    spatial = orient.shape[-1] == 4
    sd = noise.orientation_sd if spatial else noise.angle_sd
    if sd is not None:
        sd = jnp.asarray(sd, dtype=orient.dtype)
        delta = sd * jax.random.normal(k_orient, (orient.shape[0], sd.shape[-1]), orient.dtype)
        if spatial:
            turn = jax.vmap(quat_from_rotvec)(delta)
            measured = jax.vmap(quat_multiply)(turn, orient)
        else:
            measured = orient + delta
        out["orientation"] = jnp.where(sampled(), measured, jnp.nan)
    if noise.gyro_sd is not None:
        sd = jnp.asarray(noise.gyro_sd, dtype=rate.dtype)
        out["gyroscope"] = rate + sd * jax.random.normal(k_gyro, rate.shape, rate.dtype)
    return out
