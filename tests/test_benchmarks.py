"""The benchmark's peers compute the same filter (a speed ratio means nothing otherwise).

No timing here: speed is measured by ``benchmarks/run.py``, never by tests.
"""

import importlib.util
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcdpr.formulations.penalty import penalty_accel
from jaxcdpr.observers import default_noise, observer_transition, rest_state, run_observer
from jaxcdpr.robot import PAPER_START

RUN_PY = Path(__file__).resolve().parents[1] / "benchmarks" / "run.py"
STEPS = 200


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("benchmarks_run", RUN_PY)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def setup(paper_run, bench):
    robot, _, result, dt = paper_run
    model = bench.NumpyPenaltyModel(robot, bench.PENALTY, dt)
    return robot, result, dt, model


def test_numpy_model_and_analytic_jacobian_equal_jaxcdpr(setup, bench):
    robot, result, dt, model = setup
    f = observer_transition(penalty_accel, robot, bench.PENALTY, dt)
    for k in (0, 700, 1400):  # at rest and in motion, off the constraint manifold by noise
        x = np.concatenate([result.qd[k], result.q[k]]) + 1e-6 * np.sin(np.arange(14))
        u = np.asarray(result.tau[k])
        np.testing.assert_allclose(model.f(x, u), f(jnp.asarray(x), u), rtol=1e-12, atol=1e-15)
        want = np.asarray(jax.jacfwd(f)(jnp.asarray(x), u))
        np.testing.assert_allclose(model.jacobian_analytic(x, u), want, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(model.jacobian_fd(x, u), want, rtol=1e-4, atol=1e-4)


@pytest.fixture(scope="module")
def filtered(setup, bench):
    """jaxcdpr's EKF-P over the first steps, and the arguments the NumPy peers take."""
    robot, result, dt, model = setup
    Q, R = default_noise(robot)
    x0 = rest_state(robot, jnp.asarray(PAPER_START))
    P0 = 1e-12 * jnp.eye(14)
    ys, us = result.theta_measured[:STEPS], result.tau[:STEPS]
    ours = run_observer(penalty_accel, robot, bench.PENALTY, Q, R, ys, us, dt, x0, P0).means
    args = [np.asarray(a) for a in (Q, R, x0, P0, ys, us)]
    idx = np.arange(robot.num_coordinates + robot.d, 2 * robot.num_coordinates)  # theta in x
    return np.asarray(ours), args, idx


def test_numpy_loop_equals_the_library_filter(setup, bench, filtered):
    model = setup[-1]
    ours, args, idx = filtered
    theirs = bench.numpy_ekf(model, *args, model.jacobian_analytic, idx)
    np.testing.assert_allclose(theirs, ours, rtol=0, atol=1e-11)


def test_filterpy_equals_the_library_filter(setup, bench, filtered):
    pytest.importorskip("filterpy")  # an optional benchmark extra
    model = setup[-1]
    ours, args, idx = filtered
    np.testing.assert_allclose(bench.filterpy_ekf(model, *args, idx), ours, rtol=0, atol=1e-11)


def test_step_flop_count_is_below_the_dense_step(bench):
    counts = bench.step_flops(3, 4)
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total")
    assert 0 < counts["total"] < bench.dense_step_flops(3, 4)
