"""The benchmark's peers compute the same filter as jaxcdpr (a speed ratio means nothing
otherwise). No timing here: speed is measured by ``benchmarks/run.py``, never by tests.

The benchmark modules set nothing at import (``benchmarks.run.main`` sets the device count and
float64), so importing them here leaks no configuration into later tests.
"""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
STEPS = 200


@pytest.fixture(scope="module")
def bench():
    """The benchmark package (``benchmarks/`` is not installed: imported from the checkout)."""
    sys.path.insert(0, str(ROOT))
    try:
        from benchmarks import flops, peers, scenario
    finally:
        sys.path.remove(str(ROOT))
    return scenario, peers, flops


@pytest.fixture(scope="module")
def tiny(paper_run, bench):
    """The paper scenario's first STEPS samples and jaxcdpr's EKF-P means on them."""
    scenario = bench[0]
    robot, _, result, dt = paper_run
    sc = scenario.scenario_from(robot, result, dt, STEPS)
    opts, params = scenario.observer(sc, "EKF-P")
    ours = jax.jit(scenario.fast_program(sc, opts))(sc.robot, params, sc.ys, sc.us)
    return sc, opts, params, np.asarray(ours)


def test_numpy_model_and_analytic_jacobian_equal_jaxcdpr(bench, tiny, paper_run):
    scenario, peers, _ = bench
    sc, opts, params, _ = tiny
    model = peers.NumpyPenaltyModel(sc.robot, params.formulation, sc.dt)
    f = scenario.euler_transition(sc.robot, opts, params)
    result = paper_run[2]
    for k in (0, 700, 1400):  # at rest and in motion, off the constraint manifold by noise
        x = np.concatenate([result.qd[k], result.q[k]]) + 1e-6 * np.sin(np.arange(14))
        u = np.asarray(result.tau[k])
        np.testing.assert_allclose(model.f(x, u), f(jnp.asarray(x), u), rtol=1e-12, atol=1e-15)
        want = np.asarray(jax.jacfwd(f)(jnp.asarray(x), u))
        np.testing.assert_allclose(model.jacobian_analytic(x, u), want, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(model.jacobian_fd(x, u), want, rtol=1e-4, atol=1e-4)
        # One model evaluation gives both (what the NumPy and filterpy peers run).
        fx, F = model.value_and_jacobian(x, u)
        np.testing.assert_array_equal(fx, model.f(x, u))
        np.testing.assert_array_equal(F, model.jacobian_analytic(x, u))


def test_dynamax_analytic_transition_gives_the_analytic_jacobian_to_jacfwd(bench, tiny, paper_run):
    scenario, peers, _ = bench
    sc, opts, params, _ = tiny
    f = peers.analytic_transition(sc, opts, params)
    plain = scenario.euler_transition(sc.robot, opts, params)
    result = paper_run[2]
    x = jnp.concatenate([result.qd[700], result.q[700]])
    u = result.tau[700]
    step = peers.transition(sc.robot, opts, params, x, u)
    np.testing.assert_array_equal(jax.jacfwd(f)(x, u), step.jacobian.dense())
    np.testing.assert_array_equal(f(x, u), step.mean)
    # the analytic Jacobian is jacfwd's of the plain transition to rounding
    np.testing.assert_allclose(jax.jacfwd(f)(x, u), jax.jacfwd(plain)(x, u), rtol=0, atol=1e-9)


# Largest |peer - jaxcdpr| over 200 steps: numpy ~2e-14, filterpy ~4e-13 and dynamax ~1e-11
# (full horizon, from results.json), numpy_fd ~5e-8 (forward differences, 1.5e-8 steps).
PEER_ATOL = {"numpy": 1e-11, "filterpy": 1e-11, "dynamax": 1e-9, "dynamax_analytic": 1e-9,
             "numpy_fd": 1e-6}  # fmt: skip


def test_peers_equal_the_library_filter(bench, tiny):
    _, peers, _ = bench
    sc, _, _, ours = tiny
    runs = peers.estimators(sc)
    assert callable(runs["numpy"]) and callable(runs["numpy_fd"])
    for name, run in runs.items():
        if isinstance(run, str):  # an optional peer not installed
            continue
        np.testing.assert_allclose(run(), ours, rtol=0, atol=PEER_ATOL[name], err_msg=name)


def test_step_flop_count_is_below_the_dense_step(bench):
    flops = bench[2]
    counts = flops.step_flops(3, 4)
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total")
    assert 0 < counts["total"] < flops.dense_step_flops(3, 4)
