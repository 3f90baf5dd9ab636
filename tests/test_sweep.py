"""Monte-Carlo sweeps: vmapped equals one-by-one, chunking and sharding change nothing."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcdpr.formulations.base import split_state
from jaxcdpr.metrics import rms
from jaxcdpr.observers import ObserverConfig, estimate_states
from jaxcdpr.robot import PAPER_START
from jaxcdpr.sweep import draw_models, perturb_masses, stack_robots, summarize, sweep

STEPS = 300  # a short horizon: the start of the paper motion (0.3 s)
CONFIG = ObserverConfig(uk_method="cholesky")


@pytest.fixture(scope="module")
def short(paper_run):
    robot, _, result, dt = paper_run
    truth = jax.tree.map(lambda x: x[:STEPS], result)
    return robot, truth, dt


def run_sweep(models, truth, dt, **kw):
    return sweep(models, truth, dt, jnp.asarray(PAPER_START), CONFIG, **kw)


def test_vmapped_sweep_equals_each_draw_alone(short):
    robot, truth, dt = short
    models = draw_models(robot, jax.random.PRNGKey(1), 2, 0.1)
    swept = run_sweep(models, truth, dt, chunk_size=2)
    for name in ("EKF-P", "EKF-UK"):
        for i in range(2):
            model = jax.tree.map(lambda x, i=i: x[i], models)
            res = estimate_states(
                name, model, CONFIG, truth.theta_measured, truth.tau, dt, PAPER_START
            )
            qd, q = split_state(res.means)
            alone = np.concatenate(
                [rms(q[:, :3] - truth.q[:, :3]), rms(qd[:, :3] - truth.qd[:, :3])]
            )
            # float64 rounding of a batched vs an unbatched program (different op order)
            np.testing.assert_allclose(swept[name][i], alone, rtol=1e-9)


def test_chunking_and_padding_do_not_change_results(short):
    robot, truth, dt = short
    models = draw_models(robot, jax.random.PRNGKey(2), 5, 0.2)
    whole = run_sweep(models, truth, dt, observers=("EKF-P",), chunk_size=8)
    chunked = run_sweep(models, truth, dt, observers=("EKF-P",), chunk_size=2)
    assert chunked["EKF-P"].shape == (5, 6)
    np.testing.assert_allclose(chunked["EKF-P"], whole["EKF-P"], rtol=1e-12)


def test_zero_spread_reproduces_the_unperturbed_run_and_median_grows_with_spread(short):
    robot, truth, dt = short
    nominal = run_sweep(stack_robots([robot]), truth, dt, observers=("EKF-P",), chunk_size=4)
    medians = []
    for spread in (0.0, 0.1, 0.4):
        models = draw_models(robot, jax.random.PRNGKey(3), 4, spread)
        out = run_sweep(models, truth, dt, observers=("EKF-P",), chunk_size=4)["EKF-P"]
        if spread == 0.0:
            np.testing.assert_allclose(out, np.repeat(nominal["EKF-P"], 4, axis=0), rtol=1e-12)
        medians.append(summarize(out)["median"])
    for k in ("vx", "vy", "vz"):
        assert medians[0][k] < medians[1][k] < medians[2][k], (k, medians)


def test_same_seed_same_draws_different_seed_different_draws(paper_robot):
    a = draw_models(paper_robot, jax.random.PRNGKey(7), 6, 0.1)
    b = draw_models(paper_robot, jax.random.PRNGKey(7), 6, 0.1)
    c = draw_models(paper_robot, jax.random.PRNGKey(8), 6, 0.1)
    np.testing.assert_array_equal(a.mass, b.mass)
    np.testing.assert_array_equal(a.motor_inertia, b.motor_inertia)
    assert not np.allclose(a.mass, c.mass)
    scale = np.asarray(a.motor_inertia / paper_robot.motor_inertia)
    assert np.all((scale >= 1.0) & (scale <= 1.1))


def test_perturbation_laws(paper_robot):
    key = jax.random.PRNGKey(0)
    inertia = perturb_masses(paper_robot, key, 0.1)
    mass = perturb_masses(paper_robot, key, 0.1, perturb="mass")
    np.testing.assert_allclose(
        inertia.mass * inertia.gravity, paper_robot.mass * paper_robot.gravity
    )
    assert float(mass.mass * -mass.gravity[2]) > float(paper_robot.mass * 9.81)
    sym = draw_models(paper_robot, key, 200, 0.1, law="symmetric")
    scales = np.asarray(sym.mass / paper_robot.mass)
    assert scales.min() < 0.95 and scales.max() > 1.05 and np.all(np.abs(scales - 1) <= 0.1)
    with pytest.raises(ValueError, match="law"):
        perturb_masses(paper_robot, key, 0.1, law="gaussian")


def test_summary_statistics_order():
    data = np.abs(np.random.default_rng(0).normal(size=(50, 6)))
    s = summarize(data)
    for k in s["mean"]:
        assert s["median"][k] <= s["p95"][k] <= s["max"][k]
    assert s["max"]["x"] == pytest.approx(data[:, 0].max())


SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax, jax.numpy as jnp
    jax.config.update("jax_enable_x64", True)
    from jaxcdpr.observers import ObserverConfig
    from jaxcdpr.paper import StudyConfig, simulate_paper_motion
    from jaxcdpr.robot import PAPER_START, paper_robot
    from jaxcdpr.sweep import draw_models, sweep
    robot = paper_robot()
    truth = jax.tree.map(lambda x: x[:STEPS], simulate_paper_motion(robot, StudyConfig()))
    models = draw_models(robot, jax.random.PRNGKey(5), 6, 0.1)
    out = sweep(models, truth, 1e-3, jnp.asarray(PAPER_START),
                ObserverConfig(), observers=("EKF-P",), chunk_size=4)
    json.dump({"devices": len(jax.devices()), **{k: v.tolist() for k, v in out.items()}},
              sys.stdout)
    """
).replace("STEPS", str(STEPS))


def test_two_host_devices_equal_one_device():
    def run(count):
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={count}")
        out = subprocess.run(
            [sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, check=True
        )
        return json.loads(out.stdout)

    one, two = run(1), run(2)
    assert (one["devices"], two["devices"]) == (1, 2)
    np.testing.assert_allclose(two["EKF-P"], one["EKF-P"], rtol=1e-12)
