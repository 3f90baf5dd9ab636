"""Augmented observers: a payload or an external force learnt along with the state."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcdpr.cli import main
from jaxcdpr.filtering import filter_init, filter_run
from jaxcdpr.metrics import rms
from jaxcdpr.model import rest_state, split_estimate
from jaxcdpr.options import default_params, options_for, state_size
from jaxcdpr.robot import PAPER_START
from jaxcdpr.simulation import check_taut, simulate
from jaxcdpr.sweeps import draw_models, sweep

PAYLOAD = 0.3  # kg: +10 % of the paper robot's 3 kg


@pytest.fixture(scope="module")
def loaded_run(paper_run):
    """The paper motion with a 0.3 kg payload the planner and the observers do not know."""
    robot, plan, _, dt = paper_run
    true = dataclasses.replace(robot, mass=robot.mass + PAYLOAD)
    truth = jax.jit(simulate, static_argnames="dt")(true, plan, dt=dt)
    check_taut(truth)
    return robot, truth, dt


def _params(name, robot, dt, augment="none", **replace):
    opts = options_for(name, augment=augment)
    p0 = 1e-12 * jnp.eye(2 * robot.num_coordinates)  # the SPEC's start: exactly at rest
    return opts, default_params(robot, opts, dt, P0=p0, **replace)


def run(name, robot, truth, dt, augment="none", params=None):
    opts, default = _params(name, robot, dt, augment)
    params = default if params is None else params
    state = filter_init(robot, opts, params, rest_state(robot, PAPER_START))
    res = jax.jit(filter_run, static_argnums=1)(robot, opts, params, state, truth.theta_measured,
                                                truth.tau)[1]  # fmt: skip
    assert res.means.shape[1] == state_size(robot, opts)
    return split_estimate(robot, res.means), split_estimate(robot, res.variances)


@pytest.mark.parametrize("name", ["EKF-P", "EKF-UK"])
def test_payload_estimate_converges_to_the_truth(loaded_run, name):
    robot, truth, dt = loaded_run
    (qd, q, dm), (_, _, var) = run(name, robot, truth, dt, "payload")
    after = int(0.3 / dt)  # observable at once (weight vs cable tensions): 0.3 s suffices
    assert np.all(np.abs(np.asarray(dm[after:, 0]) - PAYLOAD) < 0.02)  # 2 % of the mass
    assert float(np.sqrt(var[-1, 0])) < 0.02  # and the filter knows it
    plain_qd = run(name, robot, truth, dt)[0][0]
    aug = float(rms(qd[:, 2] - truth.qd[:, 2]))
    assert aug < float(rms(plain_qd[:, 2] - truth.qd[:, 2])) / 4


def test_payload_stays_near_zero_without_payload_error(paper_run):
    robot, _, truth, dt = paper_run
    (_, _, dm), _ = run("EKF-P", robot, truth, dt, "payload")
    assert np.max(np.abs(np.asarray(dm[int(0.3 / dt) :, 0]))) < 0.02


def test_external_force_estimate_matches_the_unmodelled_weight(loaded_run):
    robot, truth, dt = loaded_run
    (_, _, force), _ = run("EKF-P", robot, truth, dt, "force")
    late = np.asarray(force[int(0.5 / dt) :])
    expected = np.array([0.0, 0.0, PAYLOAD * -9.81])
    # 0.3 N: a tenth of the 2.9 N unmodelled weight (the payload's inertia also acts during
    # the motion, which a constant force cannot capture exactly)
    assert np.max(np.abs(late - expected)) < 0.3


@pytest.mark.parametrize("name", ["EKF-P", "EKF-UK"])
def test_switched_off_augmentation_equals_the_plain_observer(paper_run, name):
    robot, _, truth, dt = paper_run
    plain = run(name, robot, truth, dt)
    opts, params = _params(name, robot, dt, "payload")
    zero = params.Q.at[-1, -1].set(0.0), params.P0.at[-1, -1].set(0.0)
    frozen_params = dataclasses.replace(params, Q=zero[0], P0=zero[1])
    frozen = run(name, robot, truth, dt, "payload", frozen_params)
    for a, b in zip(plain[0][:2], frozen[0][:2], strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12)  # float64 rounding
    np.testing.assert_array_equal(frozen[0][2], 0.0)


def test_augmented_observer_survives_a_payload_mismatch_sweep(paper_run):
    """--perturb mass: the plain z-velocity RMS is several times nominal, the augmented ~1x."""
    robot, _, truth, dt = paper_run
    models = draw_models(robot, jax.random.PRNGKey(4), 6, 0.1, perturb="mass")
    nominal = jax.tree.map(lambda x: x[None], robot)
    p = jnp.asarray(PAPER_START)
    plain = {"EKF-P": _params("EKF-P", robot, dt)}
    aug = {"EKF-P": _params("EKF-P", robot, dt, "payload")}
    plain_vz = sweep(models, truth, p, plain)["EKF-P"][:, 5]
    aug_vz = sweep(models, truth, p, aug)["EKF-P"][:, 5]
    ref = sweep(nominal, truth, p, plain)["EKF-P"][0, 5]
    # observed: plain median 6x the nominal, augmented at most 1.15x
    assert np.median(plain_vz) > 3 * ref
    assert np.median(aug_vz) < 1.5 * ref and np.max(aug_vz) < 1.5 * ref


def test_estimate_cli_writes_payload_columns(tmp_path):
    log, est, summary = tmp_path / "log.csv", tmp_path / "est.csv", tmp_path / "s.json"
    assert main(["simulate", "--robot", "paper", "--duration", "1.0", "--log", str(log)]) == 0
    assert main(["estimate", "--robot", "paper", "--log", str(log), "--out", str(est),
                 "--estimate", "payload", "--json", str(summary)]) == 0  # fmt: skip
    data = np.genfromtxt(est, delimiter=",", names=True)
    assert {"payload", "sd_payload", "nis"} <= set(data.dtype.names)
    assert abs(json.loads(summary.read_text())["final"][0]) < 0.02
    assert data["sd_payload"][-1] < 0.1 * data["sd_payload"][0]  # the payload is learnt


@pytest.mark.slow  # CI time (~11 s)
def test_tuning_reaches_the_random_walk_intensity(paper_run):
    from jaxcdpr.tuning import motion_data, natural_params, to_unconstrained, tune

    robot, _, truth, dt = paper_run
    short = jax.tree.map(lambda x: x[:200], truth)
    opts, params = _params("EKF-P", robot, dt, "payload")
    models = draw_models(robot, jax.random.PRNGKey(0), 2, 0.1, perturb="mass")
    init = to_unconstrained(params)
    assert init.log_q.shape == (2 * robot.num_coordinates + 1,)
    result = tune(opts, params, models, motion_data(short, 3, PAPER_START), steps=2)
    assert np.all(np.isfinite(result.losses))
    tuned_q = float(result.params.Q[-1, -1])
    assert tuned_q != float(params.Q[-1, -1])  # the payload's random walk is tuned
    assert natural_params(opts, result.params, robot=robot)["q_aug"] == pytest.approx([tuned_q])
