"""The encoders' dwell: how long a reading keeps its quantization error, and the update that
spreads a count's information over the readings that share it (``quantization="dwell"``)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr as cd
from jaxcdpr.encoders import dwell_samples
from jaxcdpr.options import ObserverOptions, encoder_noise, options_for, unmodelled_acceleration
from jaxcdpr.robot_files import load_robot

jax.config.update("jax_enable_x64", True)

DT = 1e-3


def _run_lengths(quantum, speed, samples, rng):
    """Mean number of samples between changes of the rounded angle of a winch turning at
    ``speed`` (rad/s) from a random phase, counted in NumPy."""
    theta = rng.uniform(0, quantum) + speed * DT * np.arange(samples)
    counts = np.round(theta / quantum)
    changes = np.flatnonzero(np.diff(counts) != 0)
    return np.mean(np.diff(changes))


def test_dwell_samples_are_the_run_length_of_quantized_readings_and_capped():
    """At a constant speed, the readings keep one count for ``Delta / (|thetad| dt)`` samples
    (counted on quantized NumPy angles); at rest the dwell is the cap ``sqrt(2 r Delta /
    sigma_a) / dt``; fast winches dwell one sample."""
    robot = load_robot("paper")
    quantum = 2 * np.pi / float(robot.counts_per_rev[0])
    accel = float(unmodelled_acceleration(robot, DT))
    rng = np.random.default_rng(0)
    speeds = np.array([0.6, 1.5, 4.0, 8.0])  # rad/s: 1.3 .. 17 samples a count at 1 kHz
    counted = np.array([_run_lengths(quantum, s, 20000, rng) for s in speeds])
    longest = np.sqrt(2 * float(robot.winch_radius[0]) * quantum / accel) / DT
    assert longest > counted.max()  # the speeds tested are below the cap
    for s, c in zip(speeds, counted, strict=True):
        n = np.asarray(dwell_samples(robot, jnp.full((robot.n,), -s), DT, accel))
        assert np.allclose(n, c, rtol=2e-3)  # achieved 3e-4 (the counted mean's rounding)
    rest = np.asarray(dwell_samples(robot, jnp.zeros((robot.n,)), DT, accel))
    assert np.allclose(rest, longest, rtol=1e-12)
    fast = np.asarray(dwell_samples(robot, jnp.full((robot.n,), 100.0), DT, accel))
    assert np.all(fast == 1.0)  # same program: the floor of 1


def test_encoder_noise_scales_a_full_R_and_resolves_the_default():
    """``"dwell"`` is ``D R D`` with ``D = diag(sqrt(N))`` for a full ``R`` of two encoders;
    ``"white"`` returns ``params.R``; ``None`` is white on a point mass, dwell on a platform."""
    robot = load_robot("paper")
    opts = ObserverOptions(encoders=(0, 2), quantization="dwell")
    params = cd.default_params(robot, opts, DT)
    R = jnp.asarray([[2.0, 0.5], [0.5, 1.0]]) * 1e-6
    params = dataclasses.replace(params, R=R)
    x = (
        jnp.zeros((2 * robot.num_coordinates,))
        .at[robot.d : robot.d + robot.n]
        .set(jnp.asarray([1.0, -3.0, 2.0, 0.5]))
    )
    got = np.asarray(encoder_noise(robot, opts, params, x))
    accel = unmodelled_acceleration(robot, DT)
    n = np.asarray(dwell_samples(robot, x[robot.d : robot.d + robot.n], DT, accel))[[0, 2]]
    assert np.allclose(got, np.asarray(R) * np.sqrt(np.outer(n, n)), rtol=1e-12)
    white = dataclasses.replace(opts, quantization="white")
    assert np.array_equal(np.asarray(encoder_noise(robot, white, params, x)), np.asarray(R))
    assert ObserverOptions().quantization_for(robot) == "white"
    assert ObserverOptions().quantization_for(load_robot("planar_4cable_bar")) == "dwell"
    with pytest.raises(ValueError, match="quantization"):
        ObserverOptions(quantization="colored")


def test_dwell_step_equals_white_step_with_the_dwell_noise():
    """A point-mass step with ``"dwell"`` equals the ``"white"`` step whose ``R`` is the dwell
    noise at the prior."""
    robot = load_robot("paper")
    dwell = options_for("EKF-P", quantization="dwell")
    white = options_for("EKF-P", quantization="white")
    params = cd.default_params(robot, dwell, DT)
    x0 = cd.rest_state(robot, robot.home)
    x0 = x0.at[robot.d : robot.d + robot.n].set(jnp.asarray([0.8, -2.0, 5.0, -0.3]))
    state = cd.filter_init(robot, dwell, params, x0)
    theta = x0[robot.num_coordinates + robot.d :] + 1e-3
    tau = jnp.zeros((robot.n,))
    step = jax.jit(cd.filter_step, static_argnums=(1,))
    got = step(robot, dwell, params, state, theta, tau)
    hand = dataclasses.replace(params, R=encoder_noise(robot, dwell, params, state.mean))
    ref = step(robot, white, hand, state, theta, tau)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref), strict=True):
        assert np.allclose(a, b, rtol=1e-10, atol=1e-15)  # two programs: achieved 0


@pytest.mark.slow  # 6 s CPU: compiles the gradient of a run
def test_dwell_gradient_from_rest_is_finite():
    """The gradient of a point-mass run from rest (every winch still: the dwell at its cap)
    with respect to ``R`` is finite."""
    robot = load_robot("paper")
    dwell = options_for("EKF-P", quantization="dwell")
    params = cd.default_params(robot, dwell, DT)
    x0 = cd.rest_state(robot, robot.home)
    thetas = jnp.tile(x0[robot.num_coordinates + robot.d :], (20, 1)) * 0.0
    taus = jnp.zeros((20, robot.n))

    def loss(scale):
        p = dataclasses.replace(params, R=params.R * scale)
        rest = cd.filter_init(robot, dwell, p, cd.rest_state(robot, robot.home))
        return jnp.sum(cd.filter_run(robot, dwell, p, rest, thetas, taus)[1].means ** 2)

    g = jax.jit(jax.grad(loss))(1.0)
    assert np.isfinite(float(g))


def test_cli_quantization_reaches_the_studies_observers():
    """``--quantization`` of ``sweep``, ``tune`` and ``reproduce`` sets the observers' option
    (``auto``: the robot's default), as ``estimate``'s does."""
    from jaxcdpr import cli
    from jaxcdpr.cli import common

    for command in ("sweep", "tune", "reproduce"):
        for flag, expected in (("dwell", "dwell"), ("white", "white"), ("auto", None)):
            args = cli.build_parser().parse_args([command, "--quantization", flag])
            assert common.quantization(args) == expected
            config = common.study_config(args)
            assert config.options("EKF-P").quantization == expected
    args = cli.build_parser().parse_args(["estimate", "--robot", "r", "--log", "l", "--out", "o"])
    assert common.quantization(args) is None
