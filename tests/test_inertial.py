"""Inertial prediction and the gate that never lets a model-derived sensor beat the encoders
(issue 28).

References: a textbook linear Kalman filter and RTS smoother written here (NumPy) on a
kinematic case; central differences for a gradient; the simulator's true states (the
projection model, with winch friction the observer's file does not know) for accuracy.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr as cd
from jaxcdpr.filtering import READMIT_TIME
from jaxcdpr.formulations import projection_accel
from jaxcdpr.inertial import accel_input
from jaxcdpr.measurements import SensorReadings

DT = 1e-3
NOISE = cd.SensorNoise(tension_sd=(0.2,) * 4, acceleration_sd=(0.05,) * 3, position_sd=(5e-4,) * 3)
COULOMB, VISCOUS = 0.12, 0.005  # N m, N m s/rad: ~15 % of the holding torque (benchmarks)


# -- the kinematic case: constant acceleration, accelerometer input, tracker updates ---------


def _kinematic_case(robot, T=60, seed=3):
    rng = np.random.default_rng(seed)
    t = np.arange(T) * DT
    acc = np.array([0.8, -0.5, 0.3])
    bias = np.array([0.02, -0.03, 0.01])
    p0 = np.asarray(cd.PAPER_START)
    p = p0 + 0.5 * acc * t[:, None] ** 2
    specific = acc - np.asarray(robot.gravity) + bias
    a_read = specific + 0.05 * rng.standard_normal((T, 3))
    a_read[7] = np.nan  # one row without a sample: the last one is held
    pos = p + 5e-4 * rng.standard_normal((T, 3))
    thetas = np.full((T, robot.n), np.nan)  # no encoders: the tracker updates
    return thetas, np.zeros((T, robot.n)), SensorReadings(acceleration=a_read, position=pos), p0


def _textbook(robot, params, readings, p0, x0_cov):
    """Linear KF and RTS on z = [pd, p, b] (per the docs' equations), NumPy."""
    dt, g = DT, np.asarray(robot.gravity)
    I3, Z3 = np.eye(3), np.zeros((3, 3))
    F = np.block([[I3, Z3, -dt * I3], [dt * I3, I3, -0.5 * dt * dt * I3], [Z3, Z3, I3]])
    B = np.vstack([dt * I3, 0.5 * dt * dt * I3, Z3])
    k = robot.num_coordinates
    sel = np.r_[0:3, k : k + 3, 2 * k : 2 * k + 3]
    Q = np.asarray(params.Q)[np.ix_(sel, sel)]
    R_p, R_a = np.asarray(params.R_position), np.asarray(params.R_acceleration)
    z = np.concatenate([np.zeros(3), p0, np.zeros(3)])
    P = x0_cov[np.ix_(sel, sel)]
    Hp = np.hstack([Z3, I3, Z3])
    Hb = np.hstack([Z3, Z3, I3])
    held = prev = np.full(3, np.nan)
    means, covs, pm, pc = [], [], [], []
    for a, y in zip(readings.acceleration, readings.position, strict=True):
        if np.isnan(held).all() and np.isfinite(a).all():  # at rest: a = b - g
            S = Hb @ P @ Hb.T + R_a
            K = P @ Hb.T @ np.linalg.inv(S)
            z, P = z + K @ (a + g - Hb @ z), (np.eye(9) - K @ Hb) @ P
        S = Hp @ P @ Hp.T + R_p
        K = P @ Hp.T @ np.linalg.inv(S)
        z, P = z + K @ (y - Hp @ z), (np.eye(9) - K @ Hp) @ P
        means.append(z)
        covs.append(P)
        if np.isfinite(a).all():
            u = a + 0.5 * (a - prev) if np.isfinite(prev).all() else a
            held, prev = a, a
        else:
            u, prev = held, np.full(3, np.nan)
        z, P = F @ z + B @ (u + g), F @ P @ F.T + Q
        pm.append(z)
        pc.append(P)
    # RTS
    sm, sc = [means[-1]], [covs[-1]]
    for i in range(len(means) - 2, -1, -1):
        G = covs[i] @ F.T @ np.linalg.inv(pc[i])
        sm.insert(0, means[i] + G @ (sm[0] - pm[i]))
        sc.insert(0, covs[i] + G @ (sc[0] - pc[i]) @ G.T)
    return sel, np.array(means), np.array(covs), np.array(sm)


def test_inertial_filter_and_smoother_equal_a_textbook_kalman_filter(paper_robot):
    robot = paper_robot
    thetas, taus, readings, p0 = _kinematic_case(robot)
    opts = cd.ObserverOptions(sensors=("acceleration", "position"), motion="inertial")
    params = cd.default_params(robot, opts, DT, sensor_noise=NOISE)
    state = cd.filter_init(robot, opts, params, cd.rest_state(robot, p0))
    smoother = jax.jit(cd.smoother_run, static_argnums=1)
    sm = smoother(robot, opts, params, state, thetas, taus, sensors=readings)
    run = sm.filtered
    sel, means, covs, smoothed = _textbook(robot, params, readings, p0, np.asarray(params.P0))
    got = np.asarray(run.means)[:, sel]
    # achieved: filtered means 2e-15 relative to their scale, variances 1e-13, smoothed 3e-14
    np.testing.assert_allclose(got, means, rtol=1e-10, atol=1e-10 * np.abs(means).max())
    var = np.diagonal(covs, axis1=1, axis2=2)
    np.testing.assert_allclose(np.asarray(run.variances)[:, sel], var, rtol=1e-10)
    np.testing.assert_allclose(np.asarray(sm.means)[:, sel], smoothed, rtol=1e-10,
                               atol=1e-10 * np.abs(smoothed).max())  # fmt: skip
    # the winch angles follow the kinematics of the position (no encoder here moves them)
    k = robot.num_coordinates
    means = np.asarray(run.means)
    ik = jax.vmap(lambda p: cd.inverse_kinematics(robot, p))(means[1:, k : k + 3])
    # achieved 1.5e-6 rad (a hundredth of a count): the tracker's update moves them through
    # the linearised covariance, and the angles carry the dynamic model's small process noise
    np.testing.assert_allclose(means[1:, k + 3 : 2 * k], ik, atol=1e-5)


def test_inertial_transition_jacobian_matches_jacfwd(paper_robot):
    from jaxcdpr.inertial import inertial_transition

    robot = paper_robot
    x = cd.rest_state(robot, jnp.asarray(cd.PAPER_START) + 0.05)
    x = jnp.concatenate([x.at[:3].set(jnp.array([0.3, -0.2, 0.1])), jnp.array([0.02, 0.0, -0.01])])
    u = jnp.array([0.5, -0.4, 10.3])

    @jax.jit
    def both(x, inp):
        ref = jax.jacfwd(lambda x_: inertial_transition(robot, x_, inp, DT)[0])(x)
        return inertial_transition(robot, x, inp, DT)[1], ref

    for inp in (u, jnp.full(3, jnp.nan)):
        F, ref = both(x, inp)
        np.testing.assert_allclose(F, ref, rtol=1e-12, atol=1e-15)  # achieved 2e-16


def test_accel_input_holds_and_carries_half_a_sample():
    carry = jnp.full((2, 3), jnp.nan)
    a0, a1 = jnp.array([1.0, 2.0, 3.0]), jnp.array([2.0, 2.0, 5.0])
    u, carry = accel_input(carry, a0)
    np.testing.assert_array_equal(u, a0)  # first sample: as read
    u, carry = accel_input(carry, a1)
    np.testing.assert_allclose(u, a1 + 0.5 * (a1 - a0), rtol=1e-12)
    u, carry = accel_input(carry, jnp.full(3, jnp.nan))
    np.testing.assert_array_equal(u, a1)  # no sample: the last one held
    u, carry = accel_input(carry, a0)
    np.testing.assert_array_equal(u, a0)  # after a gap: no extrapolation across it


def _contract_case(robot, T=30):
    thetas, taus, readings, p0 = _kinematic_case(robot, T=T)
    opts = cd.ObserverOptions(sensors=("acceleration", "position"), motion="inertial",
                              gate=5.0)  # fmt: skip
    base = cd.default_params(robot, opts, DT, sensor_noise=NOISE)
    x0 = cd.rest_state(robot, p0)

    def run(s):
        params = dataclasses.replace(base, R_position=jnp.exp(s) * base.R_position)
        state = cd.filter_init(robot, opts, params, x0)
        return cd.filter_run(robot, opts, params, state, thetas, taus, sensors=readings)[1]

    def loss(s):
        return jnp.sum(run(s).means[:, robot.num_coordinates : robot.num_coordinates + 3] ** 2)

    return run, loss


def test_inertial_grad_matches_central_differences(paper_robot):
    _, loss = _contract_case(paper_robot)
    g = jax.jit(jax.grad(loss))(0.3)
    h = 1e-4
    value = jax.jit(loss)
    fd = (value(0.3 + h) - value(0.3 - h)) / (2 * h)
    assert np.isfinite(g) and g != 0
    np.testing.assert_allclose(g, fd, rtol=1e-5)


@pytest.mark.slow  # CI time: grad above, filter and smoother in the textbook test
def test_inertial_contract_step_equals_run_vmap_and_grad(paper_robot):
    robot = paper_robot
    thetas, taus, readings, p0 = _kinematic_case(robot, T=30)
    opts = cd.ObserverOptions(sensors=("acceleration", "position"), motion="inertial",
                              gate=5.0)  # fmt: skip
    base = cd.default_params(robot, opts, DT, sensor_noise=NOISE)
    x0 = cd.rest_state(robot, p0)

    def run(s):
        params = dataclasses.replace(base, R_position=jnp.exp(s) * base.R_position)
        state = cd.filter_init(robot, opts, params, x0)
        return cd.filter_run(robot, opts, params, state, thetas, taus, sensors=readings)[1]

    ref = jax.jit(run)(0.0)
    live = cd.Estimator(robot, opts, base, x0)
    rows = [live.update(thetas[k], taus[k], SensorReadings(
        acceleration=readings.acceleration[k], position=readings.position[k])).mean
        for k in range(len(thetas))]  # fmt: skip
    # two compiled programs (the step and the scan): achieved 1e-16
    np.testing.assert_allclose(np.stack(rows), ref.means, rtol=1e-12, atol=1e-12)
    scales = jnp.array([-1.0, 0.0, 1.0])
    batch = jax.jit(jax.vmap(lambda s: run(s).means[-1]))(scales)
    one = np.stack([jax.jit(run)(s).means[-1] for s in (-1.0, 0.0, 1.0)])
    np.testing.assert_allclose(batch, one, rtol=1e-11, atol=1e-13)  # achieved 1e-15

    def loss(s):
        return jnp.sum(run(s).means[:, robot.num_coordinates : robot.num_coordinates + 3] ** 2)

    g = jax.jit(jax.grad(loss))(0.3)
    h = 1e-4
    fd = (jax.jit(loss)(0.3 + h) - jax.jit(loss)(0.3 - h)) / (2 * h)
    assert np.isfinite(g) and g != 0
    np.testing.assert_allclose(g, fd, rtol=1e-5)


# -- simulated logs: friction unknown to the model -------------------------------------------


@pytest.fixture(scope="module")
def friction_log(paper_robot):
    """0.6 s of a paper-like motion with winch friction the observer's file lacks, and its
    accelerometer readings (SPEC section 3: at t_k under tau_{k-1}, sd 0.05 m/s^2)."""
    robot = paper_robot
    real = dataclasses.replace(robot, friction_coulomb=jnp.full((robot.n,), COULOMB),
                               friction_viscous=jnp.full((robot.n,), VISCOUS))  # fmt: skip
    plan = cd.plan_motion(robot, cd.PAPER_START, (1.0, 0.95, 1.1), 0.6, DT)
    truth = jax.jit(cd.simulate, static_argnames=("dt", "substeps"))(real, plan, dt=DT)
    tau_prev = jnp.concatenate([truth.tau[:1], truth.tau[:-1]])
    qdd = jax.vmap(lambda q, qd, t: projection_accel(real, None, q, qd, t))(
        truth.q, truth.qd, tau_prev
    )
    rng = np.random.default_rng(0)
    acc = np.asarray(qdd[:, :3] - robot.gravity) + 0.05 * rng.standard_normal((len(truth.t), 3))
    return truth, acc


_run = jax.jit(cd.filter_run, static_argnums=1)


def _filter(robot, opts, truth, acc):
    params = cd.default_params(robot, opts, DT, sensor_noise=NOISE)
    state = cd.filter_init(robot, opts, params, cd.rest_state(robot, truth.q[0, :3]))
    sensors = SensorReadings(acceleration=acc) if opts.sensors else None
    return _run(robot, opts, params, state, truth.theta_measured, truth.tau, sensors=sensors)[1]


def _velocity_rms(run, truth):
    return float(np.sqrt(np.mean(np.sum((run.means[:, :3] - truth.qd[:, :3]) ** 2, axis=1))))


def test_accelerometer_never_hurts_nor_makes_the_gate_drop_encoders(paper_robot, friction_log):
    truth, acc = friction_log
    enc = _filter(paper_robot, cd.ObserverOptions(gate=5.0), truth, acc)
    both = _filter(paper_robot, cd.ObserverOptions(gate=5.0, sensors=("acceleration",)), truth,
                   acc)  # fmt: skip
    rejected = np.asarray(both.used[:, :4]) < 0.5
    longest = max(max((len(r) for r in "".join("1" if x else "0" for x in col).split("0")),
                      default=0) for col in rejected.T)  # fmt: skip
    assert longest * DT <= READMIT_TIME  # achieved: 0 rows rejected
    ratio = _velocity_rms(both, truth) / _velocity_rms(enc, truth)
    assert ratio <= 1.1  # achieved 1.0x


def test_inertial_recovers_a_constant_accelerometer_bias(paper_robot, friction_log):
    truth, acc = friction_log
    bias = np.array([0.15, -0.1, 0.12])  # inside the 0.2 m/s^2 prior
    opts = cd.ObserverOptions(sensors=("acceleration",), motion="inertial", gate=5.0)
    run = _filter(paper_robot, opts, truth, acc + bias)
    k = paper_robot.num_coordinates
    est, sd = np.asarray(run.means[-1, 2 * k :]), np.sqrt(np.asarray(run.variances[-1, 2 * k :]))
    assert np.all(np.abs(est - bias) < 3 * sd + 1e-3), (est, sd)  # achieved within ~1 sd
    assert np.all(sd < 0.02)  # from the 0.2 m/s^2 prior
    enc = _filter(paper_robot, cd.ObserverOptions(gate=5.0), truth, acc)
    # whatever the friction: achieved 0.1x the encoders-alone velocity RMS on this log
    assert _velocity_rms(run, truth) < 0.5 * _velocity_rms(enc, truth)


@pytest.mark.slow  # CI time (a simulate and two estimate runs)
def test_estimate_motion_inertial_from_the_command_line(tmp_path):
    """``jaxcdpr estimate --motion inertial``: the bias columns, a clean log's velocity close
    to the truth; without accelerometer columns exit 2, nothing written."""
    from pathlib import Path

    from jaxcdpr.cli import main

    text = (Path(cd.__file__).parent / "robots" / "paper_cspr.toml").read_text()
    robot = tmp_path / "robot.toml"
    robot.write_text(text + "\n[sensors]\nacceleration_sd = 0.05\n")
    log, truth, out = tmp_path / "log.csv", tmp_path / "truth.csv", tmp_path / "est.csv"
    assert main(["simulate", "--robot", str(robot), "--duration", "0.5", "--to", "0.9", "0.86",
                 "0.96", "--log", str(log), "--truth", str(truth)]) == 0  # fmt: skip
    assert main(["estimate", "--robot", str(robot), "--log", str(log), "--out", str(out),
                 "--motion", "inertial"]) == 0  # fmt: skip
    est = np.genfromtxt(out, delimiter=",", names=True)
    ref = np.genfromtxt(truth, delimiter=",", names=True)
    assert "accel_bias_x" in est.dtype.names and "sd_accel_bias_z" in est.dtype.names
    err = np.sqrt(np.mean([(est[a] - ref[a]) ** 2 for a in ("vx", "vy", "vz")]))
    assert err < 3e-3  # achieved ~1e-3 m/s per axis (the encoders alone: ~2e-3)
    plain = tmp_path / "plain.csv"
    plain.write_text("\n".join(",".join(line.split(",")[:9]) for line in
                                log.read_text().splitlines()) + "\n")  # fmt: skip
    bad = tmp_path / "bad.csv"
    assert main(["estimate", "--robot", str(robot), "--log", str(plain), "--out", str(bad),
                 "--motion", "inertial"]) == 2  # fmt: skip
    assert not bad.exists()


def test_estimate_log_warns_with_a_hint_and_stops_when_the_encoders_are_lost(
    paper_robot, friction_log
):
    """One encoder slipped for good (+40 counts from 0.05 s): rejected, re-admitted, warned
    about with a hint, the run goes on (three encoders locate the robot); two gone wild (50-100
    counts off at random): rejected in spite of the re-admissions, the others cannot locate the
    robot: exit (EstimationDivergedError) instead of a drifting estimate."""
    from jaxcdpr.estimation import EstimationDivergedError, estimate_log
    from jaxcdpr.logs import Log

    truth, _ = friction_log
    t = np.asarray(truth.t)
    quantum = 2 * np.pi / np.asarray(paper_robot.counts_per_rev)
    opts = cd.ObserverOptions(gate=5.0)

    def slipped(cols, noisy=False):
        thetas = np.array(truth.theta_measured)
        rng = np.random.default_rng(0)
        for j in cols:
            late = t >= 0.05
            counts = rng.choice([-1, 1], late.sum()) * rng.uniform(50, 100, late.sum())
            thetas[late, j] += (counts if noisy else 40) * quantum[j]
        return [Log(t, thetas, np.asarray(truth.tau), (0, 1, 2, 3), DT, 2, {})]

    report = estimate_log(paper_robot, slipped([1]), opts=opts)
    rejected = [w for w in report.warnings if w["kind"] == "rejected" and w["encoder"] == 2]
    assert rejected and "hint" in rejected[0] and "--estimate" in rejected[0]["hint"]
    try:
        report = estimate_log(paper_robot, slipped([1, 2], noisy=True), opts=opts,
                              lost_time=0.4)  # fmt: skip
    except EstimationDivergedError as err:
        assert "lost encoders [2, 3]" in str(err)
    else:
        raise AssertionError(report.warnings)
