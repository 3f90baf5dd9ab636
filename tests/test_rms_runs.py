"""The RMS errors summed in the filter's scan equal the RMS of the stacked run's means."""

import jax
import numpy as np
import pytest

import jaxcdpr as cd
from jaxcdpr.filtering import run_from_rest
from jaxcdpr.rms_runs import rms_from_rest
from jaxcdpr.sweeps import draw_models

DT = 1e-3
NOISE = cd.SensorNoise(tension_sd=(0.2,) * 4, acceleration_sd=(0.05,) * 3, position_sd=(5e-4,) * 3)


@pytest.mark.slow  # CI time (~15 s CPU); by default the sweep's tests run this form without sensors
def test_summed_rms_equals_the_stacked_runs_rms_with_sensors_and_under_vmap(paper_robot):
    """Two perturbed models, encoders plus load cells and a tracker (NaN between its samples):
    the summed form against NumPy's RMS of ``run_from_rest``'s means, the other program."""
    robot = paper_robot
    plan = cd.plan_motion(robot, cd.PAPER_START, (1.0, 0.95, 1.1), 0.5, DT)
    truth = jax.jit(cd.simulate, static_argnames=("dt", "substeps"))(robot, plan, dt=DT)
    truth = jax.tree.map(lambda x: x[:150], truth)  # the first 0.15 s
    T, d = len(truth.t), robot.d
    rng = np.random.default_rng(0)
    position = np.asarray(truth.q[:, :d]) + 5e-4 * rng.standard_normal((T, d))
    position[np.arange(T) % 10 != 0] = np.nan
    tension = 20.0 + 0.2 * rng.standard_normal((T, robot.n))  # read, not true: fine here
    sensors = cd.SensorReadings(tension=tension, position=position)
    opts = cd.ObserverOptions(sensors=("tension", "position"))
    params = cd.default_params(robot, opts, DT, sensor_noise=NOISE)
    models = draw_models(robot, jax.random.PRNGKey(3), 2, 0.1)
    p_true, v_true = truth.q[:, :d], truth.qd[:, :d]
    args = (cd.PAPER_START, truth.theta_measured, truth.tau)

    def summed(model):
        return rms_from_rest(model, opts, params, *args, p_true, v_true, sensors=sensors)

    def stacked(model):
        return run_from_rest(model, opts, params, *args, sensors=sensors).means

    got = np.asarray(jax.jit(jax.vmap(summed))(models))
    means = np.asarray(jax.jit(jax.vmap(stacked))(models))
    k = robot.num_coordinates
    p_rms = np.sqrt(np.mean((means[:, :, k : k + d] - p_true) ** 2, axis=1))
    v_rms = np.sqrt(np.mean((means[:, :, :d] - v_true) ** 2, axis=1))
    want = np.concatenate([p_rms, v_rms], axis=1)
    assert got.shape == (2, 2 * d) and np.all(got > 0)
    np.testing.assert_allclose(got, want, rtol=1e-12)  # achieved ~1e-15 (summation order)
