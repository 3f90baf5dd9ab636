"""Planned motions, inverse dynamics, the simulated "real system" and the encoder signals.

References: the analytic derivatives of the quintic law (with a derived finite-difference error
bound), Newton's law for the mass and for each winch checked in NumPy, the plan itself for the
open- and closed-loop simulations, and closed forms for the quantizer and the low-pass.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcdpr.encoders import (
    encoder_quantize,
    encoder_quantum,
    lowpass_coefficient,
    lowpass_difference,
)
from jaxcdpr.motion import MotionInfeasibleError, plan_motion, quintic_line
from jaxcdpr.robot import PAPER_END, PAPER_START
from jaxcdpr.simulation import Controller, SimulationResult, SlackCableError, check_taut, simulate

simulate_jit = jax.jit(simulate, static_argnames=("dt", "substeps"))


def _unit_vectors(robot, p):
    """``u_i`` from exit point to mass, ``(T, n, d)``, in NumPy."""
    v = np.asarray(p)[:, None, :] - np.asarray(robot.exit_points)[None]
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# --------------------------------------------------------------------------------------------
# The time law


def test_quintic_line_is_rest_to_rest_and_consistent():
    """Rest to rest (zero velocity and acceleration at both ends, exactly: the law's
    derivatives vanish there), on the straight line, reaching the end, and ``pd``, ``pdd`` are
    the derivatives of ``p``, ``pd`` (central differences).

    Finite-difference tolerance from the law itself: the central difference errs by
    ``dt^2 / 6 max|x'''|``; with ``s = 10u^3 - 15u^4 + 6u^5``, ``max|s'''| = 60 / T^3`` and
    ``max|s''''| = 360 / T^4`` (at the ends), times ``|P_f - P_i|``; plus 1e-12 for rounding.
    """
    duration, dt = 2.0, 1e-3
    start, end = np.asarray(PAPER_START), np.asarray(PAPER_END)
    traj = quintic_line(start, end, duration, dt, hold=0.25)
    t, p, pd, pdd = (np.asarray(x) for x in traj)
    k_end = int(round(duration / dt))
    assert t.shape == (k_end + 251,) and p.shape == (k_end + 251, 3)
    np.testing.assert_allclose(t, np.arange(t.size) * dt, rtol=0, atol=1e-12)
    np.testing.assert_allclose(p[0], start, rtol=0, atol=1e-15)
    np.testing.assert_allclose(p[k_end:], np.broadcast_to(end, p[k_end:].shape), atol=1e-15)
    for x in (pd, pdd):
        np.testing.assert_array_equal(x[0], 0.0)
        np.testing.assert_array_equal(x[k_end:], 0.0)
    delta = end - start
    off_line = np.cross(p - start, delta)
    np.testing.assert_allclose(off_line, 0.0, atol=1e-15)

    distance = np.linalg.norm(delta)
    tol_pd = dt**2 / 6 * 60 / duration**3 * distance + 1e-12
    tol_pdd = dt**2 / 6 * 360 / duration**4 * distance + 1e-12
    # Inside the motion only: s''' jumps from 60 / T^3 to 0 where the hold starts, so a central
    # difference straddling t = T is only first-order accurate there.
    p, pd, pdd = p[: k_end + 1], pd[: k_end + 1], pdd[: k_end + 1]
    np.testing.assert_allclose((p[2:] - p[:-2]) / (2 * dt), pd[1:-1], rtol=0, atol=tol_pd)
    np.testing.assert_allclose((pd[2:] - pd[:-2]) / (2 * dt), pdd[1:-1], rtol=0, atol=tol_pdd)
    assert np.abs(pd).max() > 0.4  # peak speed 15/8 |delta| / T = 0.55 m/s


def test_quintic_line_refuses_bad_times():
    with pytest.raises(ValueError, match="duration"):
        quintic_line(PAPER_START, PAPER_END, 0.0, 1e-3)


# --------------------------------------------------------------------------------------------
# Inverse dynamics


def test_inverse_dynamics_on_the_paper_motion(paper_run):
    """The planned tensions lie in ``[T_min, T_max] = [5, 200]`` N and balance the mass,
    ``sum_i T_i u_i = m (g - pdd)``; the torques balance each winch,
    ``tau_i + r_i T_i = Jm_i thetadd_i``; the angle references are the inverse kinematics.

    Tolerances: 1e-9 N and rad (rounding). For the winch, ``thetadd`` is a central difference
    of the planned speeds, which errs by ``dt^2 / 6 |theta''''|`` ~ 1e-6 * 300 / 6 = 5e-5
    rad/s^2, i.e. 3e-8 N m (observed 2e-8); allowed 1e-6 N m, while the inertial term itself
    reaches 7e-3 N m (checked, so that a missing ``Jm thetadd`` would fail).
    """
    robot, plan, _, dt = paper_run
    p, pdd = np.asarray(plan.trajectory.p), np.asarray(plan.trajectory.pdd)
    tensions = np.asarray(plan.tensions)
    assert tensions.min() >= 5.0 - 1e-9 and tensions.max() <= 200.0 + 1e-9
    u = _unit_vectors(robot, p)
    force = np.einsum("ki,kid->kd", tensions, u)
    expected = float(robot.mass) * (np.asarray(robot.gravity)[None] - pdd)
    np.testing.assert_allclose(force, expected, rtol=0, atol=1e-9)

    lengths = np.linalg.norm(p[:, None, :] - np.asarray(robot.exit_points)[None], axis=-1)
    r, jm, l0 = (np.asarray(x) for x in (robot.winch_radius, robot.motor_inertia, robot.l0))
    np.testing.assert_allclose(plan.theta, (lengths - l0) / r, rtol=0, atol=1e-9)
    thetad = np.asarray(plan.thetad)
    thetadd = (thetad[2:] - thetad[:-2]) / (2 * dt)
    tau = np.asarray(plan.tau)[1:-1]
    inertial = jm * thetadd
    np.testing.assert_allclose(tau + r * tensions[1:-1], inertial, rtol=0, atol=1e-6)
    assert np.abs(inertial).max() > 1e-3


def test_holding_torque_at_rest_is_minus_r_t(paper_run):
    """At rest (the first and last samples) ``tau = -r T`` exactly (SPEC section 1), so every
    holding torque is negative (it winds cable in against the tension)."""
    robot, plan, _, _ = paper_run
    for k in (0, -1):
        np.testing.assert_allclose(
            plan.tau[k], -robot.winch_radius * plan.tensions[k], rtol=1e-12, atol=0
        )
        assert bool(jnp.all(plan.tau[k] < 0))


@pytest.mark.parametrize(
    "end, duration, dt",
    [((1.0, 1.0, 2.0), 2.0, 1e-3), (PAPER_END, 0.2, 1e-4)],
    ids=["above-exit-points", "absurdly-fast"],
)
def test_plan_motion_refuses_infeasible_motion(paper_robot, end, duration, dt):
    """An end point above the exit points (z = 2 m > 1.89 m) or the paper's motion in 0.2 s
    (peak acceleration ~85 m/s^2 > g: a suspended robot cannot pull down) needs a tension
    outside [5, 200] N; the message names the motion, the time and the cable. (Both plans
    have 2001 samples, the paper plan's size, so the eager kernels are reused.)"""
    with pytest.raises(MotionInfeasibleError, match=r"at t = \d+\.\d{3} s cable [1-4] needs") as e:
        plan_motion(paper_robot, PAPER_START, end, duration, dt)
    message = str(e.value)
    assert "[0.8875, 0.8425, 0.945]" in message and "np.float64" not in message
    assert isinstance(e.value, ValueError)


# --------------------------------------------------------------------------------------------
# The simulated "real system"


def test_feedforward_open_loop_reproduces_the_plan(paper_run):
    """The plan's torques alone (``Controller(enabled=False)``, as an argument of the jitted
    simulator) reproduce the planned motion.

    The residual error is the zero-order hold of the torques over each 1 ms sample, first
    order in ``dt``: allowed 5e-4 m (observed 2.6e-4 m), below the encoder quantum
    ``r Delta`` = 5.2e-4 m, and 1e-3 m/s (observed 4e-4 m/s); every cable stays taut, within
    0.1 N of the planned tensions (observed 4e-4 N). The RK4 error itself is negligible:
    ``test_formulations.py::test_rk4_replay_matches_simulator`` finds one RK4 step per sample
    within 1e-12 m of the simulator's 10 substeps.
    """
    robot, plan, _, dt = paper_run
    result = simulate_jit(robot, plan, dt=dt, controller=Controller(enabled=False))
    traj = plan.trajectory
    assert float(jnp.max(jnp.abs(result.q[:, :3] - traj.p))) < 5e-4
    assert float(jnp.max(jnp.abs(result.qd[:, :3] - traj.pd))) < 1e-3
    np.testing.assert_allclose(result.tensions, plan.tensions, rtol=0, atol=0.1)
    np.testing.assert_allclose(result.tau, plan.tau, rtol=0, atol=0)  # no feedback at all
    assert check_taut(result) > 5.0 - 0.1


def test_pd_tracks_the_plan(paper_run):
    """With the default PD (3 Hz, on the quantized angles) the "real system" tracks the plan
    within 1 mm (observed 0.78 mm: the feedback acts on angles quantized to r Delta = 0.5 mm
    of cable), its tensions stay positive (observed minimum 8.7 N), ``check_taut`` reports
    their minimum, and the recorded measurements are the quantized true angles."""
    robot, plan, result, _ = paper_run
    error = float(jnp.max(jnp.linalg.norm(result.q[:, :3] - plan.trajectory.p, axis=1)))
    assert error < 1e-3
    lowest = check_taut(result)
    assert lowest == pytest.approx(float(jnp.min(result.tensions)))
    assert lowest > 0.0
    np.testing.assert_array_equal(result.theta_measured, encoder_quantize(robot, result.q[:, 3:]))


def _made_up_result(tensions):
    tensions = jnp.asarray(tensions, dtype=float)
    k, n = tensions.shape
    zeros = jnp.zeros((k, 3 + n))
    return SimulationResult(
        jnp.arange(k) * 1e-3, zeros, zeros, jnp.zeros((k, n)), jnp.zeros((k, n)), tensions
    )


def test_check_taut_refuses_a_slack_cable():
    """A negative (or non-finite) tension is refused, naming the cable and the time."""
    ok = [[10.0, 9.0, 8.0, 7.0]] * 4
    assert check_taut(_made_up_result(ok)) == 7.0
    slack = [row[:] for row in ok]
    slack[2][1] = -0.5
    with pytest.raises(SlackCableError, match=r"cable 2 .*t = 0\.002 s"):
        check_taut(_made_up_result(slack))
    with pytest.raises(SlackCableError):
        check_taut(_made_up_result(ok), min_tension=7.5)
    bad = [row[:] for row in ok]
    bad[1][3] = np.nan
    with pytest.raises(SlackCableError):
        check_taut(_made_up_result(bad))


# --------------------------------------------------------------------------------------------
# Sensors


def test_encoder_quantize_error_is_at_most_half_a_count(paper_robot):
    """The reading is the nearest count: ``|theta_q - theta| <= Delta / 2`` and ``theta_q`` is a
    whole number of counts (600 per revolution). Tolerance 1e-12 rad for rounding at angles of
    up to 60 rad."""
    theta = jnp.asarray(np.random.default_rng(0).uniform(-60.0, 60.0, size=(2000, 4)))
    quantum = encoder_quantum(paper_robot)
    np.testing.assert_allclose(quantum, 2 * np.pi / 600, rtol=1e-12)
    quantized = encoder_quantize(paper_robot, theta)
    assert float(jnp.max(jnp.abs(quantized - theta) - quantum / 2)) <= 1e-12
    counts = np.asarray(quantized / quantum)
    np.testing.assert_allclose(counts, np.round(counts), rtol=0, atol=1e-9)
    assert float(jnp.max(jnp.abs(quantized - theta))) > 0.45 * float(quantum[0])


def test_lowpass_difference_of_a_ramp_converges_to_its_slope():
    """Differentiating ``x = slope t`` gives ``slope`` at every step; the first-order low-pass
    starting from rest then follows ``rate_k = slope (1 - (1 - beta)^k)`` exactly (tolerance
    1e-9 relative: rounding of ``(x_k - x_{k-1}) / dt``), so it converges to the slope: within
    1e-9 relative after 0.5 s (47 time constants of the 15 Hz filter)."""
    dt, slope, cutoff = 1e-3, 2.5, 15.0
    t = np.arange(1001) * dt
    rates = np.asarray(lowpass_difference(jnp.asarray(slope * t), dt, cutoff))
    beta = lowpass_coefficient(dt, cutoff)
    np.testing.assert_allclose(beta, 1 - np.exp(-2 * np.pi * cutoff * dt), rtol=1e-12)
    expected = slope * (1.0 - (1.0 - beta) ** np.arange(t.size))
    np.testing.assert_allclose(rates, expected, rtol=0, atol=1e-9 * slope)
    np.testing.assert_allclose(rates[500:], slope, rtol=1e-9)
