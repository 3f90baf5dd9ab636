"""The library contract (SPEC section 5): options and parameters, init / step / run, Estimator.

Each promise of the SPEC is checked here on 0.3 s of the paper motion: the example as written,
step = run, chunked = one-shot for uneven chunks, grad with respect to the parameters and the
robot against central differences, vmap over parameters and over robots, no recompilation when
only values change, float32, and that the library leaves JAX's configuration alone.
"""

import dataclasses
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr as cd

SHORT = 300
_run = jax.jit(cd.filter_run, static_argnums=1)


@pytest.fixture(scope="module")
def data(paper_run):
    robot, _, result, dt = paper_run
    return robot, result.theta_measured[:SHORT], result.tau[:SHORT], result, dt


@pytest.fixture(
    scope="module",
    params=["penalty", pytest.param("udwadia_kalaba", marks=pytest.mark.slow)],  # CI time
)
def setup(request, data):
    robot, thetas, taus, _, dt = data
    opts = cd.ObserverOptions(formulation=request.param)
    params = cd.default_params(robot, opts, dt=dt)
    x0 = cd.rest_state(robot, jnp.asarray(cd.PAPER_START))
    return robot, opts, params, x0, thetas, taus


def test_the_spec_example_runs_as_written(data):
    robot, thetas, taus, _, _ = data
    theta_k, tau_k = thetas[0], taus[0]
    opts = cd.ObserverOptions(formulation="penalty")
    params = cd.default_params(robot, opts, dt=1e-3)
    state = cd.filter_init(robot, opts, params, cd.rest_state(robot, jnp.asarray(cd.PAPER_START)))
    state, est = cd.filter_step(robot, opts, params, state, theta_k, tau_k)
    state, res = cd.filter_run(robot, opts, params, state, thetas, taus)
    live = cd.Estimator(robot, opts, params, cd.rest_state(robot, jnp.asarray(cd.PAPER_START)))
    est2 = live.update(np.asarray(theta_k), np.asarray(tau_k))
    assert isinstance(est2.mean, np.ndarray)
    # Estimator's own compiled step vs filter_step: two programs, agreement to rounding.
    np.testing.assert_allclose(est2.mean, est.mean, rtol=0, atol=1e-12)
    assert res.means.shape == (SHORT, 14) and res.tensions.shape == (SHORT, 4)
    assert res.log_likelihood.shape == (SHORT,) and res.nis.shape == (SHORT,)
    assert est.variance.shape == (14,) and est.tensions.shape == (4,)
    # The tensions are those of the paper's robot holding 3 kg: between 5 and 60 N each.
    assert np.all((res.tensions > 5.0) & (res.tensions < 60.0))


def test_step_by_step_equals_the_scan(setup):
    robot, opts, params, x0, thetas, taus = setup
    state0 = cd.filter_init(robot, opts, params, x0)
    final, run = _run(robot, opts, params, state0, thetas, taus)
    step = jax.jit(cd.filter_step, static_argnums=1)
    state, means, tensions = state0, [], []
    for k in range(SHORT):
        state, est = step(robot, opts, params, state, thetas[k], taus[k])
        means.append(est.mean)
        tensions.append(est.tensions)
    # Same operations, compiled separately: observed 0 to 1e-15 on the means.
    np.testing.assert_allclose(np.stack(means), run.means, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.stack(tensions), run.tensions, rtol=1e-12)
    np.testing.assert_allclose(state.mean, final.mean, rtol=0, atol=1e-12)


def test_chunks_of_any_sizes_equal_one_shot(setup):
    robot, opts, params, x0, thetas, taus = setup
    state = cd.filter_init(robot, opts, params, x0)
    _, whole = _run(robot, opts, params, state, thetas, taus)
    parts = []
    for lo, hi in ((0, 70), (70, 100), (100, 231), (231, SHORT)):  # uneven, shorter and longer
        state, run = _run(robot, opts, params, state, thetas[lo:hi], taus[lo:hi])
        parts.append(run.means)
    np.testing.assert_allclose(np.concatenate(parts), whole.means, rtol=0, atol=1e-12)


def test_the_estimator_is_compiled_once_and_equals_filter_step(setup):
    robot, opts, params, x0, thetas, taus = setup
    live = cd.Estimator(robot, opts, params, x0)
    state = cd.filter_init(robot, opts, params, x0)
    before = None
    for k in range(20):
        est = live.update(np.asarray(thetas[k]), np.asarray(taus[k]))
        state, ref = cd.filter_step(robot, opts, params, state, thetas[k], taus[k])
        np.testing.assert_allclose(est.mean, ref.mean, rtol=0, atol=1e-12)
        if k == 0:
            before = live._step._cache_size()
    assert live._step._cache_size() == before == 1  # 19 more samples, no new compilation
    est = live.update(np.full(4, np.nan), np.asarray(taus[20]))  # a missing sample
    assert est.nis == 0.0 and np.all(np.isfinite(est.mean))


def _loss(robot, opts, params, x0, thetas, taus, v_true):
    state = cd.filter_init(robot, opts, params, x0)
    _, run = cd.filter_run(robot, opts, params, state, thetas, taus, checkpoint=True)
    return jnp.sqrt(jnp.mean((run.means[:, :3] - v_true) ** 2))


def test_grad_with_respect_to_params_and_robot_matches_central_differences(setup, data):
    robot, opts, params, x0, thetas, taus = setup
    v_true = data[3].qd[:SHORT, :3]
    loss = jax.jit(_loss, static_argnums=1)
    g_robot, g_params = jax.jit(jax.grad(_loss, argnums=(0, 2)), static_argnums=1)(
        robot, opts, params, x0, thetas, taus, v_true
    )
    for leaf in jax.tree.leaves((g_robot, g_params)):
        assert bool(jnp.all(jnp.isfinite(leaf)))

    def central(rel_step, value, make):
        h = rel_step * value
        up, dn = (loss(*make(value + h), x0, thetas, taus, v_true) for h in (h, -h))
        return float(up - dn) / (2 * h)

    def with_q(v):
        return robot, opts, dataclasses.replace(params, Q=params.Q.at[0, 0].set(v))

    def with_mass(v):
        return dataclasses.replace(robot, mass=jnp.asarray(v)), opts, params

    def with_radius(v):
        radii = robot.winch_radius.at[1].set(v)
        return dataclasses.replace(robot, winch_radius=radii), opts, params

    # Observed agreement 2e-10 to 8e-8 relative over both formulations (the difference
    # quotient's truncation and rounding); 1e-6 leaves room for the machine.
    fd = central(1e-4, float(params.Q[0, 0]), with_q)
    np.testing.assert_allclose(g_params.Q[0, 0], fd, rtol=1e-6)
    fd = central(1e-5, float(robot.mass), with_mass)
    np.testing.assert_allclose(g_robot.mass, fd, rtol=1e-6)
    fd = central(1e-5, float(robot.winch_radius[1]), with_radius)
    np.testing.assert_allclose(g_robot.winch_radius[1], fd, rtol=1e-6)


def test_vmap_over_params_and_over_robots(setup):
    robot, opts, params, x0, thetas, taus = setup
    scales = jnp.array([0.5, 1.0, 2.0])
    batch = jax.vmap(lambda s: dataclasses.replace(params, Q=s * params.Q))(scales)

    def final_velocity(robot, params):
        state = cd.filter_init(robot, opts, params, x0)
        return cd.filter_run(robot, opts, params, state, thetas, taus)[1].means[-1, :3]

    over_params = jax.jit(jax.vmap(final_velocity, in_axes=(None, 0)))(robot, batch)
    for i, s in enumerate(scales):
        one = final_velocity(robot, dataclasses.replace(params, Q=s * params.Q))
        np.testing.assert_allclose(over_params[i], one, rtol=1e-10, atol=1e-14)
    assert not np.allclose(over_params[0], over_params[2])
    robots = cd.draw_models(robot, jax.random.key(0), 3, 0.1)
    over_robots = jax.jit(jax.vmap(final_velocity, in_axes=(0, None)))(robots, params)
    for i in range(3):
        one = final_velocity(jax.tree.map(lambda x, i=i: x[i], robots), params)
        np.testing.assert_allclose(over_robots[i], one, rtol=1e-10, atol=1e-14)


def test_new_values_never_recompile(setup):
    robot, opts, params, x0, thetas, taus = setup
    traces = []

    def counted(robot, params, thetas, taus):
        traces.append(1)
        state = cd.filter_init(robot, opts, params, x0)
        return cd.filter_run(robot, opts, params, state, thetas, taus)[1].means

    run = jax.jit(counted)
    first = run(robot, params, thetas, taus)
    other = dataclasses.replace(
        params, Q=3.0 * params.Q, R=2.0 * params.R,
        formulation=jax.tree.map(lambda v: 0.9 * v, params.formulation),
    )  # fmt: skip
    heavier = dataclasses.replace(robot, mass=robot.mass * 1.1)
    second = run(heavier, other, thetas + 1e-3, taus * 1.01)
    assert len(traces) == 1
    assert not np.allclose(first, second)


def test_bad_parameters_are_refused_with_the_leaf_named(setup):
    robot, opts, params, x0, thetas, taus = setup
    with pytest.raises(ValueError, match="ObserverParams.Q"):
        cd.filter_init(robot, opts, dataclasses.replace(params, Q=params.Q[:5, :5]), x0)
    with pytest.raises(ValueError, match="theta"):
        cd.filter_step(robot, opts, params, cd.filter_init(robot, opts, params, x0),
                       thetas[0, :3], taus[0])  # fmt: skip
    with pytest.raises(ValueError, match="augment"):
        cd.ObserverOptions(augment="mass")


def test_the_library_never_changes_the_jax_configuration():
    script = textwrap.dedent("""
        import jax, jax.numpy as jnp
        import jaxcdpr as cd
        robot = cd.paper_robot()
        opts = cd.ObserverOptions(formulation="udwadia_kalaba")
        params = cd.default_params(robot, opts, dt=1e-3)
        x0 = cd.rest_state(robot, jnp.asarray(cd.PAPER_START))
        state = cd.filter_init(robot, opts, params, x0)
        state, est = cd.filter_step(robot, opts, params, state, jnp.zeros(4), -0.7 * jnp.ones(4))
        assert not jax.config.jax_enable_x64
        assert est.mean.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(est.mean)))
        print("ok")
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr


def test_every_name_in_the_readme_api_table_is_exported():
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    table = readme[readme.index("### Public API") : readme.index("## Performance")]
    rows = [line for line in table.splitlines() if line.startswith("| ") and "`" in line]
    names = [n for row in rows for n in row.split("|")[2].replace("`", "").split(",")]
    names = [n.strip() for n in names if n.strip()]
    assert len(names) >= 40
    missing = [n for n in names if not hasattr(cd, n)]
    assert not missing, missing
    assert sorted(names) == sorted(cd.__all__)
