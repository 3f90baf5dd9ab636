"""Tuning by gradient: exact gradients, no NaN from good or bad starts, validation improves."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxcdpr.cli import main
from jaxcdpr.motion import plan_motion
from jaxcdpr.options import default_params, options_for, state_size
from jaxcdpr.robot import PAPER_START
from jaxcdpr.simulation import simulate
from jaxcdpr.sweeps import draw_models
from jaxcdpr.tuning import (
    TRAINABLE,
    ParamsFileError,
    from_unconstrained,
    load_params,
    motion_data,
    natural_history,
    natural_params,
    rms_loss,
    save_params,
    to_unconstrained,
    tune,
)

STEPS = 250  # a short horizon: 0.25 s of the motion
OPTS = {name: options_for(name, uk_method="cholesky") for name in ("EKF-P", "EKF-UK")}


def scenario_params(robot, opts, dt=1e-3):
    """The paper scenario's parameters (SPEC section 2: P0 = 1e-12 I)."""
    return default_params(robot, opts, dt, P0=1e-12 * jnp.eye(state_size(robot, opts)))


@pytest.fixture(scope="module")
def setup(paper_run):
    robot, _, result, dt = paper_run
    short = jax.tree.map(lambda x: x[:STEPS], result)
    models = draw_models(robot, jax.random.PRNGKey(0), 2, 0.1)
    return robot, motion_data(short, robot.d, PAPER_START), models, dt


def u_loss(name, like, data, models):
    """The loss on the unconstrained parameters, as :func:`tune` differentiates it."""
    return lambda u: rms_loss(from_unconstrained(u, like), OPTS[name], models, data)


def shift(u, **deltas):
    """``u`` with the formulation's fields named in ``deltas`` shifted (others ignored)."""
    form = u.formulation
    moved = {k: getattr(form, k) + v for k, v in deltas.items() if k in form._fields}
    return u._replace(formulation=form._replace(**moved))


def test_values_round_trip_and_old_losses_are_kept(setup):
    robot, data, models, dt = setup
    for name, opts in OPTS.items():
        params = scenario_params(robot, opts, dt)
        back = from_unconstrained(to_unconstrained(params), params)
        for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(params), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12)  # exp(log x): achieved 1.4e-15
        # The loss of the old ObserverConfig(uk_method="cholesky") code on this setup.
        old = {"EKF-P": 1.9069107056922139, "EKF-UK": 1.9069082333659744}[name]
        loss = float(jax.jit(rms_loss, static_argnames="opts")(params, opts, models, data))
        assert loss == pytest.approx(old, rel=1e-12)  # achieved 0 and 1e-15


@pytest.mark.parametrize("name", ["EKF-P", "EKF-UK"])
def test_gradient_matches_central_differences(setup, name):
    robot, data, models, dt = setup
    like = scenario_params(robot, OPTS[name], dt)
    f = jax.jit(u_loss(name, like, data, models))
    grad = jax.jit(jax.grad(u_loss(name, like, data, models)))
    base = to_unconstrained(like)
    shifted = shift(base._replace(log_q=base.log_q + 0.7), omega=-0.3, phi=0.2)
    rng = np.random.default_rng(0)
    for point in (base, shifted):
        g = grad(point)
        h = 1e-4  # in log units; the loss is smooth, so central differences are O(h^2)
        fields = [("formulation", k) for k in point.formulation._fields]
        for field, sub in fields + [("log_q", None), ("log_r", None)]:
            value = getattr(point.formulation, sub) if sub else getattr(point, field)
            v = rng.normal(size=value.shape) if value.ndim else np.array(1.0)

            def bump(s, f=field, k=sub, v=v, p=point):
                if k is not None:
                    return shift(p, **{k: s * v})
                return p._replace(**{f: getattr(p, f) + s * v})

            fd = (f(bump(h)) - f(bump(-h))) / (2 * h)
            gv = getattr(g.formulation, sub) if sub else getattr(g, field)
            analytic = float(np.sum(np.asarray(gv) * v))
            # Relative error <= 1e-4, with a floor for the near-zero d/d(log alpha) (~1e-7 when
            # the penalty is saturated): compared with the largest component of the gradient.
            scale = max(abs(analytic), 1e-3 * float(np.abs(np.asarray(g.log_q)).max()))
            assert abs(analytic - float(fd)) <= 1e-4 * scale, (name, field, sub, analytic, fd)


# One combination by default, the other three with ``--slow`` (CI time).
@pytest.mark.parametrize(
    ("name", "start"),
    [("EKF-P", "default"), pytest.param("EKF-UK", "bad", marks=pytest.mark.slow),
     pytest.param("EKF-P", "bad", marks=pytest.mark.slow),
     pytest.param("EKF-UK", "default", marks=pytest.mark.slow)],
)  # fmt: skip
def test_no_nan_gradient_along_a_tuning_run(setup, name, start):
    robot, data, models, dt = setup
    params = scenario_params(robot, OPTS[name], dt)
    if start == "bad":  # Q 100x too small, alpha 100x too large (EKF-P)
        u = to_unconstrained(params)
        u = shift(u._replace(log_q=u.log_q - np.log(100.0)), alpha=np.log(100.0))
        params = from_unconstrained(u, params)
    result = tune(OPTS[name], params, models, data, steps=5, learning_rate=0.1)
    grad = jax.jit(jax.grad(u_loss(name, params, data, models)))
    assert np.all(np.isfinite(result.losses))
    for k in range(result.losses.shape[0]):
        point = to_unconstrained(jax.tree.map(lambda x, k=k: x[k], result.history))
        leaves = jax.tree.leaves(grad(point))
        assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in leaves), k


@pytest.mark.slow  # CI time
def test_tune_matches_the_old_code(setup):
    robot, data, models, dt = setup
    opts = OPTS["EKF-UK"]
    result = tune(opts, scenario_params(robot, opts, dt), models, data, steps=5,
                  learning_rate=0.1, trainable=TRAINABLE["EKF-UK"])  # fmt: skip
    # The losses and tuned chi, phi of the old code (ObserverConfig, p0 = 1e-12) on this setup,
    # which tuned R too (now frozen by default under the RMS loss, see the next test).
    old = [1.9069082333659737, 1.770112416787728, 1.6437791817636076, 1.522454444342068,
           1.4092272444207228, 1.3089657886381667]  # fmt: skip
    # Numbers of another program (and machine): five optimizer steps through a 2 s filter carry
    # the kernels' rounding along, so 1e-11 rather than the 1e-12 of a single evaluation.
    np.testing.assert_allclose(result.losses, old, rtol=1e-11)  # achieved 2e-14
    nat = natural_params(opts, result.params)
    assert nat["chi"] == pytest.approx(44.156627715313206, rel=1e-11)  # achieved 3e-16
    assert nat["phi"] == pytest.approx(82.08358508610704, rel=1e-11)  # achieved 9e-16
    assert len(nat["q_diag"]) == 14 and len(nat["r_diag"]) == 4
    history = natural_history(opts, result.history)
    assert history["chi"].shape == (6,) and history["q_diag"].shape == (6, 14)
    assert history["chi"][-1] == nat["chi"]


@pytest.mark.slow  # CI time (~25 s; float32 sweeps by default: tests/test_sweep.py)
def test_float32_tuning_runs_in_float32_and_agrees_with_float64(setup):
    """``tune(..., dtype="float32")``: the tuned parameters are float32 (JAX's x64 still on),
    and the losses and tuned values agree with float64's to float32 rounding carried through
    the filter, its gradient and Adam's normalised steps."""
    robot, data, models, dt = setup
    opts = OPTS["EKF-P"]
    start = scenario_params(robot, opts, dt)
    r64 = tune(opts, start, models, data, steps=3, learning_rate=0.1)
    r32 = tune(opts, start, models, data, steps=3, learning_rate=0.1, dtype="float32")
    assert jax.config.jax_enable_x64
    assert {x.dtype for x in jax.tree.leaves(r32.params)} == {np.dtype("float32")}
    assert {x.dtype for x in jax.tree.leaves(r64.params)} == {np.dtype("float64")}
    # achieved 9.1e-5 (EKF-UK 6.2e-5) of losses about 1.7-1.9: far below what they measure
    np.testing.assert_allclose(r32.losses, r64.losses, rtol=3e-4)
    n32, n64 = natural_params(opts, r32.params), natural_params(opts, r64.params)
    for key in ("alpha", "xi", "omega"):  # achieved 1.2e-5, 3.2e-4, 1.7e-5
        assert n32[key] == pytest.approx(n64[key], rel=1e-3)
    # achieved 1.9e-3 (EKF-UK 2.7e-3): Adam's first steps normalise tiny gradients
    np.testing.assert_allclose(n32["q_diag"], n64["q_diag"], rtol=1e-2)


@pytest.mark.slow  # CI time: the frozen-leaf mechanism is test_trainable_mask_freezes_...
def test_rms_tuning_keeps_r_at_the_quantization_variance(setup):
    """The RMS loss cannot see the common scale of Q and R: R stays fixed by default."""
    robot, data, models, dt = setup
    opts = OPTS["EKF-P"]
    start = scenario_params(robot, opts, dt)
    result = tune(opts, start, models, data, steps=2, learning_rate=0.1)
    np.testing.assert_allclose(result.params.R, start.R, rtol=1e-12)  # exp(log R): 1 ulp
    assert not np.allclose(np.diagonal(result.params.Q), np.diagonal(start.Q))
    nll = tune(opts, start, models, data, steps=1, learning_rate=0.1, loss="nll")
    assert not np.allclose(np.diagonal(nll.params.R), np.diagonal(start.R))


@pytest.mark.slow  # CI time (~15 s; a tuning run: test_no_nan_gradient_along_a_tuning_run)
def test_short_tuning_run_lowers_the_validation_loss(setup, paper_robot):
    robot, train, models, dt = setup
    opts = OPTS["EKF-P"]
    plan = plan_motion(robot, PAPER_START, (0.7, 1.05, 1.3), 2.0, dt)
    val_truth = jax.tree.map(lambda x: x[: 2 * STEPS], simulate(robot, plan, dt=dt))
    val = motion_data(val_truth, robot.d, PAPER_START)
    val_models = draw_models(robot, jax.random.PRNGKey(99), 2, 0.1)
    val_loss = jax.jit(lambda p: rms_loss(p, opts, val_models, val))
    init = scenario_params(robot, opts, dt)
    result = tune(opts, init, models, train, steps=20, learning_rate=0.1)
    assert result.losses[-1] < result.losses[0]
    assert float(val_loss(result.params)) < float(val_loss(init))


def assert_frozen(result, params, keys):
    """The leaves of ``keys`` (formulation fields, "R") do not move along ``result``."""
    start = from_unconstrained(to_unconstrained(params), params)  # exp(log x)
    for key in keys:
        path = result.history.R if key == "R" else getattr(result.history.formulation, key)
        first = start.R if key == "R" else getattr(start.formulation, key)
        for value in path:  # bit for bit the same value at every step
            np.testing.assert_array_equal(value, first)


@pytest.mark.slow  # CI time (~12 s)
def test_trainable_mask_freezes_the_other_parameters(setup):
    robot, data, models, dt = setup
    opts = OPTS["EKF-P"]
    params = scenario_params(robot, opts, dt)
    result = tune(opts, params, models, data, steps=3, trainable=("Q",))
    assert_frozen(result, params, ("alpha", "xi", "omega", "R"))
    assert not np.allclose(jnp.diagonal(result.params.Q), jnp.diagonal(params.Q))
    np.testing.assert_array_equal(result.params.P0, params.P0)
    assert TRAINABLE["EKF-UK"] == ("chi", "phi", "Q", "R")
    with pytest.raises(ValueError, match="trainable"):
        uk = OPTS["EKF-UK"]
        tune(uk, scenario_params(robot, uk, dt), models, data, steps=1, trainable=("alpha",))


@pytest.mark.slow  # CI time (freezing: test_trainable_mask_freezes_the_other_parameters)
def test_frozen_parameters_do_not_move_under_weight_decay(setup):
    robot, data, models, dt = setup
    opts = OPTS["EKF-UK"]
    params = scenario_params(robot, opts, dt)
    adamw = optax.adamw(0.1, weight_decay=0.5)
    # The premise: a zeroed gradient still moves a parameter under weight decay.
    u = to_unconstrained(params)
    zeros = jax.tree.map(jnp.zeros_like, u)
    moved, _ = adamw.update(zeros, adamw.init(u), u)
    assert float(moved.formulation.chi) != 0.0
    result = tune(opts, params, models, data, steps=2, trainable=("Q",), optimizer=adamw)
    assert_frozen(result, params, ("chi", "phi", "R"))
    assert not np.allclose(jnp.diagonal(result.params.Q), jnp.diagonal(params.Q))


def test_new_parameter_values_do_not_recompile_the_loss(setup):
    robot, data, models, dt = setup
    opts = OPTS["EKF-P"]
    params = scenario_params(robot, opts, dt)
    other = from_unconstrained(shift(to_unconstrained(params), omega=0.5), params)
    other = type(other)(other.formulation, other.Q * 2.0, other.R, other.P0 * 3.0, other.dt)
    traces = []

    @jax.jit
    def loss(p):
        traces.append(1)  # runs at trace time only: one entry per (re)compilation
        return rms_loss(p, opts, models, data)

    values = [float(loss(params)), float(loss(other)), float(loss(params))]
    assert len(traces) == 1
    assert values[0] != values[1] and values[0] == values[2]
    # With the options static: new values reuse the program, new options make a new one.
    counted = jax.jit(lambda p, o: (traces.append(o.name), rms_loss(p, o, models, data))[1],
                      static_argnums=1)  # fmt: skip
    approx = options_for("EKF-P", linearization="approximate")
    for p, o in ((params, opts), (other, opts), (params, approx), (other, approx)):
        counted(p, o)
    assert traces[1:] == ["EKF-P", "EKF-P"]


def test_save_and_load_round_trip_exactly(tmp_path, paper_robot):
    saved = {}
    for name, opts in OPTS.items():
        params = scenario_params(paper_robot, opts)
        u = to_unconstrained(params)
        u = u._replace(log_q=u.log_q + jnp.linspace(-1, 1, 14))
        form = u.formulation
        u = u._replace(formulation=form._replace(**{form._fields[-1]: jnp.log(77.7)}))
        saved[name] = from_unconstrained(u, params)
    path = tmp_path / "p.json"
    save_params(path, saved, paper_robot)
    defaults = {name: default_params(paper_robot, opts, 1e-3) for name, opts in OPTS.items()}
    loaded = load_params(path, paper_robot, defaults)
    assert set(loaded) == set(OPTS)
    for name in OPTS:
        for a, b in zip(loaded[name].formulation, saved[name].formulation, strict=True):
            assert float(a) == float(b)
        np.testing.assert_array_equal(loaded[name].Q, saved[name].Q)
        np.testing.assert_array_equal(loaded[name].R, saved[name].R)
        np.testing.assert_array_equal(loaded[name].P0, defaults[name].P0)  # P0, dt: defaults
        assert float(loaded[name].dt) == float(defaults[name].dt)
    assert natural_params(OPTS["EKF-P"], saved["EKF-P"])["omega"] == pytest.approx(77.7)
    assert natural_params(OPTS["EKF-UK"], saved["EKF-UK"])["phi"] == pytest.approx(77.7)
    # Only the observers asked for; an augmented default keeps its augmented block.
    opts = options_for("EKF-P", augment="payload")
    aug = default_params(paper_robot, opts, 1e-3)
    loaded = load_params(path, paper_robot, {"EKF-P": aug})
    assert set(loaded) == {"EKF-P"}
    np.testing.assert_array_equal(loaded["EKF-P"].Q[:14, :14], saved["EKF-P"].Q)
    assert float(loaded["EKF-P"].Q[14, 14]) == float(aug.Q[14, 14])
    assert natural_params(opts, loaded["EKF-P"])["q_aug"] == [float(aug.Q[14, 14])]
    save_params(tmp_path / "aug.json", loaded, paper_robot)  # the [qd; q] part is written
    again = load_params(tmp_path / "aug.json", paper_robot, {"EKF-P": aug})
    np.testing.assert_array_equal(again["EKF-P"].Q, loaded["EKF-P"].Q)


@pytest.mark.parametrize(
    "content, needle",
    [
        ("{", "not valid JSON"),
        ('{"format": "other"}', "format"),
        ('{"format": "jaxcdpr-params/1", "EKF-X": {}}', "unknown keys"),
        ('{"format": "jaxcdpr-params/1", "EKF-UK": {"chi": 1, "phi": 1}}', "expected keys"),
        (
            '{"format": "jaxcdpr-params/1", "EKF-UK": {"chi": -1, "phi": 1, "q_diag": [1],'
            ' "r_diag": [1]}}',
            "EKF-UK.chi",
        ),
        (
            '{"format": "jaxcdpr-params/1", "EKF-UK": {"chi": 1, "phi": 1, "q_diag": [1],'
            ' "r_diag": [1, 1, 1, 1]}}',
            "q_diag: expected 14",
        ),
        (
            '{"format": "jaxcdpr-params/1", "EKF-UK": {"chi": 1, "phi": 1, "q_diag": '
            + str([1] * 14)
            + ', "r_diag": [1]}}',
            "EKF-UK.r_diag: expected 4",
        ),
    ],
)
def test_bad_parameter_files_are_refused(tmp_path, paper_robot, content, needle):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(ParamsFileError, match=needle) as err:
        defaults = {name: default_params(paper_robot, opts, 1e-3) for name, opts in OPTS.items()}
        load_params(path, paper_robot, defaults)
    assert str(path) in str(err.value)


# CI time: reproduce --params in test_paper and test_cli; the study's SPEC keys in test_paper.
@pytest.mark.slow
def test_tune_cli_json_save_and_params_round_trip(tmp_path):
    save, out = tmp_path / "p.json", tmp_path / "t.json"
    args = ["tune", "--steps", "1", "--draws", "1", "--no-figures"]
    assert main([*args, "--save", str(save), "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    for name in ("EKF-P", "EKF-UK"):
        entry = data[name]
        for when in ("before", "after"):
            assert set(entry[when]) == {"train", "validation"}
            assert all(np.isfinite(v) for v in entry[when]["validation"].values())
        assert set(entry["paper_motion_after"]) == {"x", "y", "z", "vx", "vy", "vz"}
        assert "q_diag" in entry["params"]
    assert data["seconds"] > 0
    report = tmp_path / "r.json"
    assert main(["reproduce", "--params", str(save), "--no-figures", "--json", str(report)]) == 0
    table2 = json.loads(report.read_text())["table2"]
    for name in ("EKF-P", "EKF-UK"):  # reproduce --params runs exactly the tuned observers
        for k, v in data[name]["paper_motion_after"].items():
            assert table2[name][k] == pytest.approx(v, rel=1e-9)


def test_tune_cli_float32_refuses_a_log(tmp_path, capsys):
    """``tune --dtype float32`` is for the simulated study: with ``--log`` it exits 2 and
    writes nothing."""
    save = tmp_path / "p.json"
    args = ["tune", "--log", str(tmp_path / "L.csv"), "--robot", str(tmp_path / "r.toml"),
            "--dtype", "float32", "--save", str(save), "--no-figures"]  # fmt: skip
    assert main(args) == 2
    assert "--dtype" in capsys.readouterr().err
    assert not save.exists()


@pytest.mark.slow  # CI time: float32 tuning itself is test_float32_tuning_runs_in_float32_...
def test_tune_cli_float32_reports_float64_tables(tmp_path):
    out = tmp_path / "t.json"
    args = ["tune", "--steps", "1", "--draws", "1", "--no-figures", "--filter", "ekf-p"]
    assert main([*args, "--dtype", "float32", "--json", str(out)]) == 0
    entry = json.loads(out.read_text())["EKF-P"]
    assert all(np.isfinite(v) for v in entry["after"]["validation"].values())
    assert np.isfinite(entry["losses"]).all() and "q_diag" in entry["params"]
