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

from jaxcdpr import sweeps
from jaxcdpr.filtering import filter_init, filter_run
from jaxcdpr.metrics import rms
from jaxcdpr.model import rest_state, split_estimate
from jaxcdpr.options import ObserverParams, default_params, options_for
from jaxcdpr.robot import PAPER_START
from jaxcdpr.sweeps import (
    _program,
    cast_floating,
    draw_models,
    perturb_masses,
    stack_robots,
    summarize,
    sweep,
)

STEPS = 300  # a short horizon: the start of the paper motion (0.3 s)


def observers(robot, dt, names=("EKF-P", "EKF-UK"), **fields):
    """``{name: (options, params)}`` of the paper scenario (P0 = 1e-12 I, SPEC section 2)."""
    out = {}
    for name in names:
        opts = options_for(name, uk_method="cholesky", **fields)
        P0 = 1e-12 * jnp.eye(2 * robot.num_coordinates)
        out[name] = (opts, default_params(robot, opts, dt, P0=P0))
    return out


@pytest.fixture(scope="module")
def short(paper_run):
    robot, _, result, dt = paper_run
    truth = jax.tree.map(lambda x: x[:STEPS], result)
    return robot, truth, dt


def run_sweep(models, truth, obs, **kw):
    return sweep(models, truth, jnp.asarray(PAPER_START), obs, **kw)


def test_vmapped_sweep_equals_each_draw_alone(short):
    robot, truth, dt = short
    models = draw_models(robot, jax.random.PRNGKey(1), 2, 0.1)
    obs = observers(robot, dt)
    swept = run_sweep(models, truth, obs, chunk_size=2)
    for name, (opts, params) in obs.items():
        for i in range(2):
            model = jax.tree.map(lambda x, i=i: x[i], models)
            state = filter_init(model, opts, params, rest_state(model, jnp.asarray(PAPER_START)))
            _, run = filter_run(model, opts, params, state, truth.theta_measured, truth.tau)
            qd, q, _ = split_estimate(model, run.means)
            alone = np.concatenate(
                [rms(q[:, :3] - truth.q[:, :3]), rms(qd[:, :3] - truth.qd[:, :3])]
            )
            # float64 rounding of a batched vs an unbatched program (different op order)
            np.testing.assert_allclose(swept[name][i], alone, rtol=1e-9)


def test_chunking_and_padding_do_not_change_results(short):
    robot, truth, dt = short
    models = draw_models(robot, jax.random.PRNGKey(2), 5, 0.2)
    obs = observers(robot, dt, ("EKF-P",))
    whole = run_sweep(models, truth, obs, chunk_size=8)
    chunked = run_sweep(models, truth, obs, chunk_size=2)
    assert chunked["EKF-P"].shape == (5, 6)
    np.testing.assert_allclose(chunked["EKF-P"], whole["EKF-P"], rtol=1e-12)


def test_chunks_in_flight_and_a_padded_last_chunk_change_nothing(short, monkeypatch):
    """Chunks dispatched ahead of the one read (``sweeps.IN_FLIGHT``) give the numbers of
    reading each chunk at once, the progress counts every chunk of every observer in order,
    and a draw in the padded last chunk (padded with copies of the last draw) gives what it
    gives in a full chunk of other draws."""
    robot, truth, dt = short
    models = draw_models(robot, jax.random.PRNGKey(6), 5, 0.2)
    obs = observers(robot, dt)
    runs = {}
    for ahead in (0, 1, 3):
        monkeypatch.setattr(sweeps, "IN_FLIGHT", ahead)
        calls = []
        runs[ahead] = run_sweep(
            models, truth, obs, chunk_size=2, progress=lambda *a, calls=calls: calls.append(a)
        )
        assert calls == [(k, 6) for k in range(1, 7)]  # 3 chunks x 2 observers
    for name in obs:
        assert runs[0][name].shape == (5, 6)
        for ahead in (1, 3):  # the same program on the same inputs: bit-for-bit
            np.testing.assert_array_equal(runs[ahead][name], runs[0][name])
    # draw 4 alone in the last chunk (padded) against draw 4 beside draw 3 (no padding)
    tail = run_sweep(jax.tree.map(lambda x: x[3:], models), truth, obs, chunk_size=2)
    for name in obs:  # the same compiled chunk (2 draws): bit-for-bit
        np.testing.assert_array_equal(tail[name], runs[0][name][3:])


def _dtypes(jaxpr, out=None) -> set[str]:
    """The dtypes of every value a jaxpr (and the jaxprs inside it) computes or reads, but the
    weakly typed Python scalars (``jnp.where(c, x, 0.0)``'s 0.0, cast to ``x``'s dtype)."""
    out = set() if out is None else out
    for eqn in jaxpr.eqns:
        for v in (*eqn.invars, *eqn.outvars):
            if hasattr(v.aval, "dtype") and not getattr(v.aval, "weak_type", False):
                out.add(str(v.aval.dtype))
        for param in eqn.params.values():
            for inner in param if isinstance(param, (tuple, list)) else (param,):
                inner = getattr(inner, "jaxpr", inner)
                if hasattr(inner, "eqns"):
                    _dtypes(inner, out)
    return out


def test_float32_sweep_is_float32_end_to_end_and_agrees_with_float64(short):
    """``dtype="float32"`` with x64 enabled: every array of the sweep's program is float32
    (no float64 value or operation in its jaxpr, scan body included), and its RMS errors
    agree with the float64 sweep's to float32 rounding accumulated over the run."""
    robot, truth, dt = short
    models = draw_models(robot, jax.random.PRNGKey(1), 2, 0.1)  # test 1's draws and shapes
    obs = observers(robot, dt, ("EKF-P",))
    f64 = run_sweep(models, truth, obs, chunk_size=2)
    f32 = run_sweep(models, truth, obs, chunk_size=2, dtype="float32")
    ((opts, params),) = obs.values()
    assert f32["EKF-P"].dtype == np.float32 and f64["EKF-P"].dtype == np.float64
    data = (truth.theta_measured, truth.tau, truth.q[:, :3], truth.qd[:, :3],
            jnp.asarray(PAPER_START))  # fmt: skip
    args = cast_floating((models, params, *data), "float32")
    assert {str(x.dtype) for x in jax.tree.leaves(args) if x.dtype.kind == "f"} == {"float32"}
    dtypes = _dtypes(jax.make_jaxpr(_program(opts, tuple(jax.devices())))(*args).jaxpr)
    assert "float32" in dtypes and "float64" not in dtypes, dtypes
    # 300 steps: achieved max relative difference 4.7e-4 (EKF-UK too; 5.1e-4 over 2001
    # steps), of RMS errors of 6e-5 m and more: float32's 6e-8 rounding over the run.
    np.testing.assert_allclose(f32["EKF-P"], f64["EKF-P"], rtol=2e-3)


def test_sweep_dtype_must_be_floating(short):
    robot, truth, _ = short
    with pytest.raises(ValueError, match="dtype: expected a floating-point type"):
        cast_floating(robot, "int32")
    with pytest.raises(ValueError, match="dtype: expected a floating-point type"):
        run_sweep(stack_robots([robot]), truth, {}, dtype="int32")


def test_new_parameters_reuse_the_compiled_program(short):
    """The program is cached on the options and devices; Q, R, P0 are traced arguments."""
    robot, truth, dt = short
    models = draw_models(robot, jax.random.PRNGKey(4), 2, 0.1)
    ((opts, params),) = observers(robot, dt, ("EKF-P",)).values()
    first = run_sweep(models, truth, {"a": (opts, params)}, chunk_size=2)["a"]
    program = _program(opts, tuple(jax.devices()))
    compiled = program._cache_size()
    misses = _program.cache_info().misses
    louder = ObserverParams(params.formulation, 100.0 * params.Q, 4.0 * params.R,
                            params.P0, params.dt)  # fmt: skip
    second = run_sweep(models, truth, {"b": (opts, louder)}, chunk_size=2)["b"]
    assert _program.cache_info().misses == misses
    assert program._cache_size() == compiled  # no new executable for the new parameters
    # the new Q and R are used: 100x Q trusts the model less (velocity RMS +148 % or more)
    assert np.all(np.abs(second[:, 3:] / first[:, 3:] - 1) > 0.5)


def test_zero_spread_reproduces_the_unperturbed_run_and_median_grows_with_spread(short):
    robot, truth, dt = short
    obs = observers(robot, dt, ("EKF-P",))
    nominal = run_sweep(stack_robots([robot]), truth, obs, chunk_size=4)
    medians = []
    for spread in (0.0, 0.1, 0.4):
        models = draw_models(robot, jax.random.PRNGKey(3), 4, spread)
        out = run_sweep(models, truth, obs, chunk_size=4)["EKF-P"]
        if spread == 0.0:
            np.testing.assert_allclose(out, np.repeat(nominal["EKF-P"], 4, axis=0), rtol=1e-12)
        medians.append(summarize(out)["median"])
    for k in ("vx", "vy", "vz"):
        assert medians[0][k] < medians[1][k] < medians[2][k], (k, medians)


def test_observers_must_be_options_and_params(short):
    robot, truth, dt = short
    ((opts, params),) = observers(robot, dt, ("EKF-P",)).values()
    with pytest.raises(TypeError, match="ObserverOptions, ObserverParams"):
        run_sweep(stack_robots([robot]), truth, {"EKF-P": opts})
    with pytest.raises(ValueError, match="ObserverParams.Q"):
        bad = ObserverParams(params.formulation, params.Q[:-1, :-1], params.R, params.P0,
                             params.dt)  # fmt: skip
        run_sweep(stack_robots([robot]), truth, {"EKF-P": (opts, bad)})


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
    # the weight m g + F stays nominal (the change is cancelled by an explicit force)
    np.testing.assert_allclose(
        inertia.mass * inertia.gravity + inertia.external_force,
        paper_robot.mass * paper_robot.gravity,
        rtol=1e-12,
    )
    np.testing.assert_array_equal(mass.external_force, paper_robot.external_force)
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
    from jaxcdpr.paper import StudyConfig, simulate_paper_motion
    from jaxcdpr.robot import PAPER_START, paper_robot
    from jaxcdpr.sweeps import draw_models, sweep
    robot = paper_robot()
    config = StudyConfig()
    truth = jax.tree.map(lambda x: x[:STEPS], simulate_paper_motion(robot, config))
    models = draw_models(robot, jax.random.PRNGKey(5), 6, 0.1)
    out = sweep(models, truth, jnp.asarray(PAPER_START), config.observers(robot, ("EKF-P",)),
                chunk_size=4)
    json.dump({"devices": len(jax.devices()), **{k: v.tolist() for k, v in out.items()}},
              sys.stdout)
    """
).replace("STEPS", str(STEPS))


@pytest.mark.slow  # CI time (~25 s: a subprocess with two host devices); run with --slow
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
