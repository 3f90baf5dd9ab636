"""Property tests on random robots (hypothesis): not only the three shipped ones.

Robots are drawn planar and spatial, suspended (every exit point above the workspace) and fully
constrained (exit points around it), with 3 to 8 cables, frames of 0.5 to 5 m, masses of 0.5
to 40 kg, winch radii of 1 to 10 cm, motor inertias over two decades, encoders of 100 to 4096
pulses per revolution and sample times of 0.25 to 2 ms. For each, on a short feasible motion:
the formulations agree with the projection model, forward kinematics inverts inverse
kinematics, and the default observer (parameters derived from the robot) stays finite with a
symmetric positive-definite covariance, beats filtered forward kinematics in velocity and
reports tensions close to the simulator's.

A few examples run by default (each compiles its own programs); set
``JAXCDPR_PROPERTY_EXAMPLES=50`` for a longer search.
"""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from jaxcdpr.baselines import forward_kinematics_baseline
from jaxcdpr.filtering import filter_init, filter_run
from jaxcdpr.formulations import (
    BaumgarteParams,
    PenaltyParams,
    penalty_accel,
    projection_accel,
    udwadia_kalaba_accel,
)
from jaxcdpr.kinematics import forward_kinematics_solve, inverse_kinematics, lift
from jaxcdpr.metrics import rms
from jaxcdpr.model import rest_state, split_estimate
from jaxcdpr.motion import MotionInfeasibleError, plan_motion
from jaxcdpr.options import ObserverOptions, default_params
from jaxcdpr.robot import make_robot
from jaxcdpr.simulation import simulate

EXAMPLES = int(os.environ.get("JAXCDPR_PROPERTY_EXAMPLES", "2"))
SETTINGS = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=EXAMPLES <= 4,  # the default suite is reproducible; a long search is not
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)


@st.composite
def robots(draw):
    """A random robot, its home and a feasible motion's end point."""
    d = draw(st.sampled_from([2, 3]))
    suspended = draw(st.booleans())
    n = draw(st.integers(min_value=3 if d == 2 else 4, max_value=8))
    size = draw(st.floats(0.5, 5.0))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    angles = np.sort(rng.uniform(0.0, 2 * np.pi, n)) + np.linspace(0, 0.3, n)
    if d == 2:
        if suspended:  # anchors along the top edge
            xs = np.sort(rng.uniform(0.0, size, n)) + np.arange(n) * 1e-2 * size
            exits = np.stack([xs, np.full(n, size)], axis=1)
        else:  # anchors around a circle
            exits = 0.5 * size * np.stack([np.cos(angles), np.sin(angles)], axis=1) + 0.5 * size
    else:
        ring = 0.5 * size * np.stack([np.cos(angles), np.sin(angles)], axis=1) + 0.5 * size
        heights = np.full(n, size) if suspended else np.where(np.arange(n) % 2 == 0, size, 0.0)
        exits = np.concatenate([ring, heights[:, None]], axis=1)
    home = exits.mean(axis=0)
    home[-1] = 0.55 * size if suspended else 0.5 * size
    mass = draw(st.floats(0.5, 40.0))
    radius = draw(st.floats(0.01, 0.1))
    inertia = draw(st.floats(1e-4, 1e-2))
    ppr = draw(st.sampled_from([100, 150, 500, 1024, 4096]))
    robot = make_robot(exits, radius, inertia, mass, home, encoder_ppr=ppr)
    step = rng.normal(size=d)
    end = home + 0.05 * size * step / np.linalg.norm(step)
    dt = draw(st.sampled_from([2.5e-4, 5e-4, 1e-3, 2e-3]))
    return robot, end, dt


def _plan_and_simulate(robot, end, dt, duration=0.6):
    weight = float(robot.mass) * 9.81
    try:
        plan = plan_motion(robot, robot.home, end, duration, dt, hold=0.2,
                           t_min=0.05 * weight, t_max=50.0 * weight)  # fmt: skip
    except MotionInfeasibleError:
        assume(False)
    truth = jax.jit(simulate, static_argnames="dt")(robot, plan, dt=dt)
    assume(bool(np.all(np.asarray(truth.tensions) > 0.0)))
    return truth


@SETTINGS
@given(robots())
def test_formulations_agree_with_the_projection_model_and_fk_inverts_ik(sample):
    robot, end, _ = sample
    p = jnp.asarray(end)
    pd = jnp.asarray(0.3 * (end - np.asarray(robot.home)))
    q, qd = lift(robot, p, pd)
    weight = float(robot.mass) * 9.81
    tau = -robot.winch_radius * weight / robot.n * jnp.ones(robot.n)
    ref = projection_accel(robot, None, q, qd, tau)
    uk = udwadia_kalaba_accel(robot, BaumgarteParams(), q, qd, tau)
    pen = penalty_accel(robot, PenaltyParams(1e8, 1.0, 50.0), q, qd, tau)
    scale = float(jnp.max(jnp.abs(ref))) + 9.81
    # On the constraint manifold UK is exact (observed <= 1e-12 relative); the penalty tends to
    # it as alpha -> inf (alpha = 1e8: observed <= 1e-5 relative).
    np.testing.assert_allclose(uk, ref, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(pen, ref, rtol=0, atol=1e-3 * scale)
    fk = forward_kinematics_solve(robot, inverse_kinematics(robot, p))
    size = float(np.ptp(np.asarray(robot.exit_points)))
    assert float(fk.residual) < 1e-9 * size  # observed ~1e-16 m
    np.testing.assert_allclose(fk.position, p, rtol=0, atol=1e-7 * size)


@pytest.mark.slow  # CI time (~20 s: a filter compiled per drawn robot); run with --slow
@SETTINGS
@given(robots(), st.sampled_from(["penalty", "udwadia_kalaba"]))
def test_default_observer_on_a_random_robot(sample, formulation):
    robot, end, dt = sample
    truth = _plan_and_simulate(robot, end, dt)
    opts = ObserverOptions(formulation=formulation)
    params = default_params(robot, opts, dt)
    nx = params.P0.shape[0]
    params = dataclasses.replace(params, P0=1e-12 * jnp.eye(nx))  # started at the exact rest
    state = filter_init(robot, opts, params, rest_state(robot, robot.home))
    _, run = jax.jit(filter_run, static_argnums=1, static_argnames="covariances")(
        robot, opts, params, state, truth.theta_measured, truth.tau, covariances=True
    )
    covs = np.asarray(run.covariances)
    assert np.all(np.isfinite(np.asarray(run.means))) and np.all(np.isfinite(covs))
    np.testing.assert_array_equal(covs, np.swapaxes(covs, 1, 2))  # symmetrised every step
    assert np.linalg.eigvalsh(covs[::25]).min() > 0.0
    d = robot.d
    qd, q, _ = split_estimate(robot, run.means)
    ekf_v = rms(qd[:, :d] - truth.qd[:, :d])
    fk = forward_kinematics_baseline(robot, truth.theta_measured, dt)
    fk_v = rms(fk.pd - truth.qd[:, :d])
    # The model-based observer beats differentiated kinematics on every robot drawn: the
    # shipped robots give 5-8x; a 25-example search found 1.43x at worst (a planar 1 kg robot
    # whose winches carry most of the inertia, 100 ppr, 0.25 ms), most draws 3-13x.
    assert float(jnp.linalg.norm(ekf_v)) * 1.2 < float(jnp.linalg.norm(fk_v)), (ekf_v, fk_v)
    # Tensions: within 5 % of the largest true tension (observed <= 1 % on the shipped robots;
    # the model's tensions are those of the estimated state).
    err = np.abs(np.asarray(run.tensions) - np.asarray(truth.tensions))
    assert err.max() < 0.05 * float(np.max(truth.tensions)), err.max()


@pytest.mark.parametrize("d", [2, 3])
def test_the_generator_draws_what_it_says(d):
    # The strategy itself: planar and spatial robots of 3..8 cables with the stated ranges.
    @settings(max_examples=10, deadline=None, derandomize=True)
    @given(robots())
    def check(sample):
        robot, end, dt = sample
        assert robot.d in (2, 3) and 3 <= robot.n <= 8
        assert 0.5 <= float(robot.mass) <= 40.0 and 2.5e-4 <= dt <= 2e-3
        assert np.all(np.isfinite(np.asarray(end)))

    check()
