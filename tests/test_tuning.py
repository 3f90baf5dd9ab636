"""Tuning by gradient: exact gradients, no NaN from good or bad starts, validation improves."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcdpr.cli import main
from jaxcdpr.motion import plan_motion
from jaxcdpr.observers import ObserverConfig
from jaxcdpr.robot import PAPER_START
from jaxcdpr.simulate import simulate
from jaxcdpr.sweep import draw_models
from jaxcdpr.tuning import (
    ParamsFileError,
    init_params,
    load_params,
    motion_data,
    natural_params,
    rms_loss,
    save_params,
    tune,
    tuned_config,
)

STEPS = 250  # a short horizon: 0.25 s of the motion
CONFIG = ObserverConfig(uk_method="cholesky")
SCALARS = {"EKF-P": ("log_alpha", "log_xi", "log_omega"), "EKF-UK": ("log_chi", "log_phi")}


@pytest.fixture(scope="module")
def setup(paper_run):
    robot, _, result, dt = paper_run
    short = jax.tree.map(lambda x: x[:STEPS], result)
    models = draw_models(robot, jax.random.PRNGKey(0), 2, 0.1)
    return robot, motion_data(short, robot.d, PAPER_START), models, dt


def loss_fn(name, data, models, dt):
    return jax.jit(lambda p: rms_loss(p, name, models, data, CONFIG, dt))


@pytest.mark.parametrize("name", ["EKF-P", "EKF-UK"])
def test_gradient_matches_central_differences(setup, name):
    robot, data, models, dt = setup
    f = loss_fn(name, data, models, dt)
    grad = jax.jit(jax.grad(lambda p: rms_loss(p, name, models, data, CONFIG, dt)))
    base = init_params(robot, CONFIG)
    shifted = base._replace(log_q=base.log_q + 0.7, log_omega=base.log_omega - 0.3,
                            log_phi=base.log_phi + 0.2)  # fmt: skip
    rng = np.random.default_rng(0)
    for point in (base, shifted):
        g = grad(point)
        h = 1e-4  # in log units; the loss is smooth, so central differences are O(h^2)
        directions = [(k, None) for k in SCALARS[name]] + [("log_q", None), ("log_r", None)]
        for field, _ in directions:
            value = getattr(point, field)
            v = rng.normal(size=value.shape) if value.ndim else np.array(1.0)

            def bump(s, f=field, v=v, p=point):
                return p._replace(**{f: getattr(p, f) + s * v})

            fd = (f(bump(h)) - f(bump(-h))) / (2 * h)
            analytic = float(np.sum(np.asarray(getattr(g, field)) * v))
            # Relative error <= 1e-4, with a floor for the near-zero d/d(log alpha) (~1e-7 when
            # the penalty is saturated): compared with the largest component of the gradient.
            scale = max(abs(analytic), 1e-3 * float(np.abs(np.asarray(g.log_q)).max()))
            assert abs(analytic - float(fd)) <= 1e-4 * scale, (name, field, analytic, fd)


@pytest.mark.parametrize("name", ["EKF-P", "EKF-UK"])
@pytest.mark.parametrize("start", ["default", "bad"])
def test_no_nan_gradient_along_a_tuning_run(setup, name, start):
    robot, data, models, dt = setup
    init = init_params(robot, CONFIG)
    if start == "bad":  # Q 100x too small, alpha 100x too large
        init = init._replace(log_q=init.log_q - np.log(100.0),
                             log_alpha=init.log_alpha + np.log(100.0))  # fmt: skip
    result = tune(name, models, data, CONFIG, dt, init=init, steps=5, learning_rate=0.1)
    grad = jax.jit(jax.grad(lambda p: rms_loss(p, name, models, data, CONFIG, dt)))
    assert np.all(np.isfinite(result.losses))
    for k in range(result.losses.shape[0]):
        params = jax.tree.map(lambda x, k=k: x[k], result.history)
        leaves = jax.tree.leaves(grad(params))
        assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in leaves), k


def test_short_tuning_run_lowers_the_validation_loss(setup, paper_robot):
    robot, train, models, dt = setup
    plan = plan_motion(robot, PAPER_START, (0.7, 1.05, 1.3), 2.0, dt)
    val_truth = jax.tree.map(lambda x: x[: 2 * STEPS], simulate(robot, plan, dt=dt))
    val = motion_data(val_truth, robot.d, PAPER_START)
    val_models = draw_models(robot, jax.random.PRNGKey(99), 2, 0.1)
    val_loss = loss_fn("EKF-P", val, val_models, dt)
    init = init_params(robot, CONFIG)
    result = tune("EKF-P", models, train, CONFIG, dt, init=init, steps=20, learning_rate=0.1)
    assert result.losses[-1] < result.losses[0]
    assert float(val_loss(result.params)) < float(val_loss(init))


def test_trainable_mask_freezes_the_other_parameters(setup):
    robot, data, models, dt = setup
    result = tune("EKF-P", models, data, CONFIG, dt, steps=3, trainable=("Q",))
    init = init_params(robot, CONFIG)
    assert float(result.params.log_omega) == float(init.log_omega)
    np.testing.assert_array_equal(result.params.log_r, init.log_r)
    assert not np.allclose(result.params.log_q, init.log_q)
    with pytest.raises(ValueError, match="trainable"):
        tune("EKF-UK", models, data, CONFIG, dt, steps=1, trainable=("alpha",))


def test_save_and_load_round_trip_exactly(tmp_path, paper_robot):
    params = init_params(paper_robot, CONFIG)
    params = params._replace(log_q=params.log_q + jnp.linspace(-1, 1, 14), log_omega=jnp.log(77.7))
    configs = {name: tuned_config(params, CONFIG, paper_robot) for name in ("EKF-P", "EKF-UK")}
    path = tmp_path / "p.json"
    save_params(path, configs)
    loaded = load_params(path, CONFIG, robot=paper_robot)
    for name, form in (("EKF-P", "penalty"), ("EKF-UK", "baumgarte")):
        assert getattr(loaded[name], form) == getattr(configs[name], form)
        assert loaded[name].q_diag == configs[name].q_diag
        assert loaded[name].r_diag == configs[name].r_diag
        Q1, R1 = loaded[name].noise(paper_robot)
        Q0, R0 = configs[name].noise(paper_robot)
        np.testing.assert_array_equal(Q1, Q0)
        np.testing.assert_array_equal(R1, R0)
    assert natural_params("EKF-P", params)["omega"] == pytest.approx(77.7)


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
    ],
)
def test_bad_parameter_files_are_refused(tmp_path, paper_robot, content, needle):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(ParamsFileError, match=needle) as err:
        load_params(path, robot=paper_robot)
    assert str(path) in str(err.value)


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
