"""Augmented observers: a payload or an external force learnt along with the state."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcdpr.cli import main
from jaxcdpr.metrics import rms
from jaxcdpr.observers import ObserverConfig, estimate_states, split_estimate
from jaxcdpr.robot import PAPER_START
from jaxcdpr.simulate import check_taut, simulate
from jaxcdpr.sweep import draw_models, sweep

CONFIG = ObserverConfig(uk_method="cholesky")
PAYLOAD = 0.3  # kg: +10 % of the paper robot's 3 kg


@pytest.fixture(scope="module")
def loaded_run(paper_run):
    """The paper motion with a 0.3 kg payload the planner and the observers do not know."""
    robot, plan, _, dt = paper_run
    true = dataclasses.replace(robot, mass=robot.mass + PAYLOAD)
    truth = jax.jit(simulate, static_argnames="dt")(true, plan, dt=dt)
    check_taut(truth)
    return robot, truth, dt


def run(name, robot, truth, dt, **kw):
    cfg = dataclasses.replace(CONFIG, **kw)
    res = estimate_states(name, robot, cfg, truth.theta_measured, truth.tau, dt, PAPER_START)
    return split_estimate(robot, res.means), split_estimate(robot, res.variances)


@pytest.mark.parametrize("name", ["EKF-P", "EKF-UK"])
def test_payload_estimate_converges_to_the_truth(loaded_run, name):
    robot, truth, dt = loaded_run
    (qd, q, dm), (_, _, var) = run(name, robot, truth, dt, estimate="payload")
    after = int(0.3 / dt)  # observable at once (weight vs cable tensions): 0.3 s suffices
    assert np.all(np.abs(np.asarray(dm[after:, 0]) - PAYLOAD) < 0.02)  # 2 % of the mass
    assert float(np.sqrt(var[-1, 0])) < 0.02  # and the filter knows it
    plain_qd = run(name, robot, truth, dt)[0][0]
    aug = float(rms(qd[:, 2] - truth.qd[:, 2]))
    assert aug < float(rms(plain_qd[:, 2] - truth.qd[:, 2])) / 4


def test_payload_stays_near_zero_without_payload_error(paper_run):
    robot, _, truth, dt = paper_run
    (_, _, dm), _ = run("EKF-P", robot, truth, dt, estimate="payload")
    assert np.max(np.abs(np.asarray(dm[int(0.3 / dt) :, 0]))) < 0.02


def test_external_force_estimate_matches_the_unmodelled_weight(loaded_run):
    robot, truth, dt = loaded_run
    (_, _, force), _ = run("EKF-P", robot, truth, dt, estimate="force")
    late = np.asarray(force[int(0.5 / dt) :])
    expected = np.array([0.0, 0.0, PAYLOAD * -9.81])
    # 0.3 N: a tenth of the 2.9 N unmodelled weight (the payload's inertia also acts during
    # the motion, which a constant force cannot capture exactly)
    assert np.max(np.abs(late - expected)) < 0.3


@pytest.mark.parametrize("name", ["EKF-P", "EKF-UK"])
def test_switched_off_augmentation_equals_the_plain_observer(paper_run, name):
    robot, _, truth, dt = paper_run
    plain = run(name, robot, truth, dt)
    frozen = run(name, robot, truth, dt, estimate="payload", q_payload=0.0, p0_payload=0.0)
    for a, b in zip(plain[0][:2], frozen[0][:2], strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12)  # float64 rounding
    np.testing.assert_array_equal(frozen[0][2], 0.0)


def test_augmented_observer_survives_a_payload_mismatch_sweep(paper_run):
    """--perturb mass: the plain z-velocity RMS is several times nominal, the augmented ~1x."""
    robot, _, truth, dt = paper_run
    models = draw_models(robot, jax.random.PRNGKey(4), 6, 0.1, perturb="mass")
    nominal = jax.tree.map(lambda x: x[None], robot)
    p = jnp.asarray(PAPER_START)
    plain = sweep(models, truth, dt, p, CONFIG, observers=("EKF-P",))["EKF-P"][:, 5]
    aug_cfg = dataclasses.replace(CONFIG, estimate="payload")
    aug = sweep(models, truth, dt, p, aug_cfg, observers=("EKF-P",))["EKF-P"][:, 5]
    ref = sweep(nominal, truth, dt, p, CONFIG, observers=("EKF-P",))["EKF-P"][0, 5]
    assert np.median(plain) > 3 * ref
    assert np.median(aug) < 2 * ref and np.max(aug) < 2 * ref


def test_estimate_cli_writes_payload_columns(tmp_path):
    log, est, summary = tmp_path / "log.csv", tmp_path / "est.csv", tmp_path / "s.json"
    assert main(["simulate", "--robot", "paper", "--duration", "1.0", "--log", str(log)]) == 0
    assert main(["estimate", "--robot", "paper", "--log", str(log), "--out", str(est),
                 "--estimate", "payload", "--json", str(summary)]) == 0  # fmt: skip
    data = np.genfromtxt(est, delimiter=",", names=True)
    assert {"payload", "sd_payload", "nis"} <= set(data.dtype.names)
    assert abs(json.loads(summary.read_text())["final"][0]) < 0.02
    assert data["sd_payload"][-1] < 0.1 * data["sd_payload"][0]  # the payload is learnt


def test_tuning_reaches_the_random_walk_intensity(paper_run):
    from jaxcdpr.tuning import init_params, motion_data, tune, tuned_config

    robot, _, truth, dt = paper_run
    short = jax.tree.map(lambda x: x[:200], truth)
    cfg = dataclasses.replace(CONFIG, estimate="payload")
    models = draw_models(robot, jax.random.PRNGKey(0), 2, 0.1, perturb="mass")
    init = init_params(robot, cfg)
    assert init.log_q.shape == (2 * robot.num_coordinates + 1,)
    result = tune("EKF-P", models, motion_data(short, 3, PAPER_START), cfg, dt, steps=2)
    assert np.all(np.isfinite(result.losses))
    assert result.params.log_q[-1] != init.log_q[-1]  # the payload's random walk is tuned
    tuned = tuned_config(result.params, cfg, robot)
    assert tuned.q_payload == pytest.approx(float(np.exp(result.params.log_q[-1])))
