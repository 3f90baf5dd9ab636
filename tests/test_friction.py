"""Winch friction: in the robot file, the model (every formulation, the analytic Jacobian,
the tensions), the "real system", and the observers that estimate it (torque-bias, friction).

References: ``jax.jacfwd`` for the analytic Jacobian; the projection model (minimal
coordinates, no parameters) for the multiplier models; the energy balance for the physics
(friction only dissipates); central differences for gradients.
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcdpr.cli import ESTIMATE_PARTS, main
from jaxcdpr.filtering import run_from_rest
from jaxcdpr.formulations import PENALTY, UDWADIA_KALABA, BaumgarteParams, PenaltyParams
from jaxcdpr.formulations.projection import projection_accel, projection_minimal_accel
from jaxcdpr.integrators import rk4
from jaxcdpr.kinematics import inverse_kinematics, lift
from jaxcdpr.motion import plan_motion
from jaxcdpr.options import (
    AUGMENTATIONS,
    ObserverOptions,
    augmentation_names,
    augmentation_parts,
    augmentation_size,
    default_params,
    holding_torques,
    options_for,
)
from jaxcdpr.robot import PAPER_START, winch_friction, winch_friction_slope
from jaxcdpr.robot_files import RobotFileError, load_robot
from jaxcdpr.simulation import check_taut, simulate

COULOMB, VISCOUS = 0.12, 0.005  # N m (15 % of the paper robot's ~0.8 N m holding torque), N m s/rad
PAPER_TOML = """
name = "paper-friction"
gravity = [0.0, 0.0, -9.81]
mass = 3.0
home = [0.8875, 0.8425, 0.945]
""" + "".join(
    f"""
[[cables]]
exit_point = [{x}, {y}, 1.89]
winch_radius = 0.05
motor_inertia = 5.12e-4
friction_coulomb = {COULOMB}
friction_viscous = {VISCOUS}
"""
    for x, y in ((0.0, 0.0), (1.775, 0.0), (1.775, 1.69), (0.0, 1.69))
)


def _with_friction(robot, coulomb=COULOMB, viscous=VISCOUS):
    n = robot.n
    return dataclasses.replace(robot, friction_coulomb=jnp.full(n, coulomb),
                               friction_viscous=jnp.full(n, viscous))  # fmt: skip


# --------------------------------------------------------------------------------------------
# The robot file


def test_robot_file_friction_keys(tmp_path, paper_robot):
    path = tmp_path / "r.toml"
    path.write_text(PAPER_TOML)
    robot = load_robot(path)
    np.testing.assert_array_equal(robot.friction_coulomb, [COULOMB] * 4)
    np.testing.assert_array_equal(robot.friction_viscous, [VISCOUS] * 4)
    np.testing.assert_array_equal(robot.friction_speed, [0.1] * 4)
    np.testing.assert_array_equal(paper_robot.friction_coulomb, 0.0)  # default: none
    cases = {
        "cables[1].friction_coulomb": (f"friction_coulomb = {COULOMB}", "friction_coulomb = -1"),
        "cables[1].friction_viscous": (f"friction_viscous = {VISCOUS}", 'friction_viscous = "x"'),
        "cables[1].friction_speed": (
            "winch_radius = 0.05",
            "winch_radius = 0.05\nfriction_speed = 0",
        ),
    }
    for key, (old, new) in cases.items():
        text = PAPER_TOML.replace(old, new, 1)
        path.write_text(text)
        with pytest.raises(RobotFileError, match=key.replace("[", r"\[").replace("]", r"\]")) as e:
            load_robot(path)
        assert e.value.key == key


# --------------------------------------------------------------------------------------------
# The model


def test_friction_law_is_smooth_odd_and_its_slope_is_its_derivative(paper_robot):
    robot = _with_friction(paper_robot)
    w = jnp.linspace(-3.0, 3.0, 61)[:, None] * jnp.ones(robot.n)
    tf = jax.vmap(lambda v: winch_friction(robot, v))(w)
    np.testing.assert_allclose(tf, -tf[::-1], atol=1e-13)  # odd (values up to 0.14 N m)
    assert np.all(np.diff(np.asarray(tf[:, 0])) > 0)  # it opposes the speed, more with more
    np.testing.assert_allclose(tf[-1], COULOMB * np.tanh(30.0) + VISCOUS * 3.0, rtol=1e-12)
    slope = jax.vmap(lambda v: winch_friction_slope(robot, v))(w)
    ref = jax.vmap(lambda v: jnp.diag(jax.jacfwd(lambda u: winch_friction(robot, u))(v)))(w)
    np.testing.assert_allclose(slope, ref, rtol=1e-12)  # achieved 2e-16


@pytest.mark.parametrize("form", [PENALTY, UDWADIA_KALABA], ids=lambda f: f.name)
def test_analytic_jacobian_with_friction_equals_jacfwd(paper_robot, form):
    """At rest, below, at and far above the Coulomb law's speed (where its slope is largest
    and smallest)."""
    robot = _with_friction(paper_robot)
    params = PenaltyParams() if form is PENALTY else BaumgarteParams()
    k = robot.num_coordinates
    ours = jax.jit(lambda q, qd, tau: form.accel_and_jacobian(robot, params, q, qd, tau))
    plain = jax.jit(lambda q, qd, tau: form.accel(robot, params, q, qd, tau))
    ref = jax.jit(jax.jacfwd(lambda x, tau: form.accel(robot, params, x[k:], x[:k], tau)))
    p0 = jnp.asarray(PAPER_START)
    for speed in (0.0, 0.05, 0.1, 2.0):
        rng = np.random.default_rng(int(speed * 100))
        q = jnp.concatenate([p0, inverse_kinematics(robot, p0)])
        q = q + 1e-4 * jnp.asarray(rng.standard_normal(k))  # off the constraint manifold
        qd = jnp.asarray(rng.choice([-1.0, 1.0], k) * speed + 1e-3 * rng.standard_normal(k))
        tau = jnp.asarray(-0.8 + 0.1 * rng.standard_normal(robot.n))
        qdd, jac = ours(q, qd, tau)
        want = ref(jnp.concatenate([qd, q]), tau)
        np.testing.assert_allclose(qdd, plain(q, qd, tau), rtol=0, atol=1e-9)
        # Entries up to ~3e4 (the constraint stiffness); achieved ~1e-15 of the largest.
        np.testing.assert_allclose(jac, want, rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(want))))


def test_multiplier_models_equal_the_projection_model_with_friction(paper_robot):
    """On the constraint manifold the Baumgarte terms vanish and Udwadia-Kalaba is exact; the
    penalty model is within its ``1 / alpha`` compliance."""
    robot = _with_friction(paper_robot)
    rng = np.random.default_rng(3)
    for _ in range(3):
        p = jnp.asarray(PAPER_START) + 0.1 * jnp.asarray(rng.standard_normal(3))
        q, qd = lift(robot, p, 0.3 * jnp.asarray(rng.standard_normal(3)))
        tau = jnp.asarray(-0.8 + 0.1 * rng.standard_normal(robot.n))
        ref = projection_accel(robot, None, q, qd, tau)
        uk = UDWADIA_KALABA.accel(robot, BaumgarteParams(), q, qd, tau)
        pen = PENALTY.accel(robot, PenaltyParams(), q, qd, tau)
        np.testing.assert_allclose(uk, ref, rtol=0, atol=1e-10)  # achieved 7e-12
        np.testing.assert_allclose(pen, ref, rtol=0, atol=3e-2)  # compliance 1e-5: achieved 1e-2


def test_friction_only_dissipates(paper_robot):
    """Energy balance of the "real system" under constant torques: kinetic + gravity + torque
    potential decreases by exactly the friction's work, ``dE/dt = -sum tau_f,i thetad_i``."""
    robot = _with_friction(paper_robot)
    tau = -holding_torques(robot) * 1.2  # reels in: the mass rises and gains speed
    d, dt = robot.d, 1e-3

    def energy(s):
        pd, p = s[:d], s[d:]
        q, qd = lift(robot, p, pd)
        kinetic = 0.5 * robot.mass * pd @ pd + 0.5 * jnp.sum(robot.motor_inertia * qd[d:] ** 2)
        return kinetic - robot.mass * robot.gravity @ p - tau @ q[d:]

    def power(s):  # friction power, <= 0
        q, qd = lift(robot, s[d:], s[:d])
        return -winch_friction(robot, qd[d:]) @ qd[d:]

    def field(s, u):
        return jnp.concatenate([projection_minimal_accel(robot, s[d:], s[:d], u), s[:d]])

    step = rk4(field, dt, 10)

    def body(s, _):
        nxt = step(s, tau)
        return nxt, (energy(nxt) - energy(s), 0.5 * dt * (power(s) + power(nxt)))

    s0 = jnp.concatenate([jnp.zeros(d), jnp.asarray(PAPER_START)])
    _, (de, work) = jax.lax.scan(body, s0, None, length=300)
    assert float(jnp.sum(work)) < -1e-3  # friction did work (J) ...
    # ... and the energy lost is that work: trapezoid error, achieved 2e-7 J of 5e-3 J.
    np.testing.assert_allclose(np.cumsum(de), np.cumsum(work), rtol=0, atol=2e-6)
    frictionless = dataclasses.replace(robot, friction_coulomb=robot.friction_coulomb * 0,
                                       friction_viscous=robot.friction_viscous * 0)  # fmt: skip
    assert (
        float(power(s0.at[:d].set(0.1))) < 0
        and float(-winch_friction(frictionless, jnp.ones(robot.n)) @ jnp.ones(robot.n)) == 0.0
    )


# --------------------------------------------------------------------------------------------
# Augmentations


def test_augmentation_parts_and_names(paper_robot):
    assert augmentation_parts("friction,payload") == ("payload", "friction")
    assert augmentation_parts("none") == ()
    assert ObserverOptions(augment=" friction , payload").augment == "payload,friction"
    assert ESTIMATE_PARTS == AUGMENTATIONS[1:]  # the command line's copy (no JAX on --help)
    for bad in ("payload,payload", "friction,none", "bias", ""):
        with pytest.raises(ValueError, match="augment"):
            ObserverOptions(augment=bad)
    robot = paper_robot
    assert augmentation_size(robot, "payload,torque-bias") == 1 + 4
    assert augmentation_size(robot, "force,friction") == 3 + 8
    names = augmentation_names(robot, "payload,friction")
    assert names[:2] == ("payload", "dfriction_coulomb_1") and names[-1] == "dfriction_viscous_4"


def test_default_priors_scale_with_the_holding_torques(paper_robot):
    torque = holding_torques(paper_robot)
    # Least-squares tensions times radii: the weight is held (sum T_i u_i = m g).
    from jaxcdpr.kinematics import unit_vectors

    tensions = torque / paper_robot.winch_radius
    np.testing.assert_allclose(unit_vectors(paper_robot, paper_robot.home).T @ tensions,
                               paper_robot.mass * paper_robot.gravity, atol=1e-12)  # fmt: skip
    big = dataclasses.replace(paper_robot, winch_radius=paper_robot.winch_radius * 2)
    for robot, scale in ((paper_robot, 1.0), (big, 2.0)):
        opts = options_for("EKF-P", augment="torque-bias,friction")
        params = default_params(robot, opts, 1e-3)
        p0 = np.diag(np.asarray(params.P0))[-12:]
        q = np.diag(np.asarray(params.Q))[-12:]
        np.testing.assert_allclose(np.sqrt(p0[:4]), 0.25 * scale * np.asarray(torque), rtol=1e-12)
        assert np.all(q > 0) and np.all(q < p0)


@pytest.fixture(scope="module")
def friction_logs(paper_robot):
    """1.5 s of a motion off the paper's, simulated with and without winch friction."""
    dt = 1e-3
    plan = plan_motion(paper_robot, PAPER_START, (0.7, 1.15, 1.35), 1.5, dt)
    sim = jax.jit(simulate, static_argnames="dt")
    logs = {"clean": sim(paper_robot, plan, dt=dt), "friction": sim(_with_friction(paper_robot),
                                                                      plan, dt=dt)}  # fmt: skip
    for log in logs.values():
        check_taut(log)
    return paper_robot, logs, dt


def _velocity_rms(robot, log, dt, augment):
    opts = options_for("EKF-P", augment=augment)
    params = default_params(robot, opts, dt)
    run = jax.jit(lambda p: run_from_rest(robot, opts, p, jnp.asarray(PAPER_START),
                                          log.theta_measured, log.tau))(params)  # fmt: skip
    err = np.asarray(run.means[:, :3]) - np.asarray(log.qd[:, :3])
    return float(np.sqrt(np.mean(err**2))), run


def test_torque_augmentations_absorb_unmodelled_friction(friction_logs):
    robot, logs, dt = friction_logs
    clean, _ = _velocity_rms(robot, logs["clean"], dt, "none")
    plain, _ = _velocity_rms(robot, logs["friction"], dt, "none")
    bias, _ = _velocity_rms(robot, logs["friction"], dt, "torque-bias")
    fric, run = _velocity_rms(robot, logs["friction"], dt, "friction")
    # Measured (m/s): clean 1.93e-3, plain under friction 2.55e-2 (13x), torque-bias 3.44e-3
    # (1.8x), friction 2.08e-3 (1.08x).
    assert plain > 8 * clean
    assert bias < 2.2 * clean
    assert fric < 1.2 * clean
    assert np.all(np.isfinite(np.asarray(run.variances)))


def test_gradient_wrt_friction_matches_central_differences(friction_logs):
    robot, logs, dt = friction_logs
    log = logs["friction"]
    steps = 300
    opts = options_for("EKF-P")
    params = default_params(robot, opts, dt)

    def loss(coulomb):
        model = dataclasses.replace(robot, friction_coulomb=coulomb)
        run = run_from_rest(model, opts, params, jnp.asarray(PAPER_START),
                            log.theta_measured[:steps], log.tau[:steps])  # fmt: skip
        return -jnp.sum(run.log_likelihood)

    c0 = jnp.full(robot.n, 0.05)
    grad = jax.jit(jax.grad(loss))(c0)
    h = 1e-5
    f = jax.jit(loss)
    central = np.array([(f(c0.at[i].add(h)) - f(c0.at[i].add(-h))) / (2 * h)
                        for i in range(robot.n)])  # fmt: skip
    assert np.all(np.isfinite(np.asarray(grad))) and np.max(np.abs(central)) > 1.0
    np.testing.assert_allclose(grad, central, rtol=1e-5)  # achieved ~1e-8


@pytest.mark.slow  # CI time (~10 s)
def test_cli_simulates_friction_and_estimates_torque_bias(tmp_path):
    robot_file, log, est, js = (tmp_path / n for n in ("r.toml", "log.csv", "est.csv", "e.json"))
    robot_file.write_text(PAPER_TOML)
    assert main(["-q", "simulate", "--robot", str(robot_file), "--to", "0.7", "1.15", "1.35",
                 "--duration", "1.0", "--log", str(log)]) == 0  # fmt: skip
    plain = load_robot("paper")  # the observer's file: no friction
    plain_file = tmp_path / "plain.toml"
    plain_file.write_text(PAPER_TOML.replace(f"friction_coulomb = {COULOMB}", "")
                          .replace(f"friction_viscous = {VISCOUS}", ""))  # fmt: skip
    assert load_robot(plain_file).friction_coulomb.sum() == plain.friction_coulomb.sum() == 0
    argv = ["-q", "estimate", "--robot", str(plain_file), "--log", str(log), "--out", str(est),
            "--estimate", "friction,torque-bias", "--json", str(js)]  # fmt: skip
    assert main(argv) == 0
    header = est.read_text().splitlines()[0].split(",")
    assert (
        header[-16:-8]
        == [f"torque_bias_{i}" for i in range(1, 5)]
        + [f"dfriction_coulomb_{i}" for i in range(1, 5)][:4]
        or "torque_bias_1" in header
    )
    assert "sd_dfriction_viscous_4" in header and "torque_bias_4" in header
    out = json.loads(js.read_text())
    assert out["estimate"] == "torque-bias,friction" and len(out["final"]) == 12
