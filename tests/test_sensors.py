"""The other sensors (load cells, accelerometer, tracker): models, update, multi-rate, promises.

References: ``jax.jacfwd`` of the plain measurement model for the analytic Jacobians; the
generic :func:`jaxcdpr.ekf.update` (one joint update, ``H`` by ``jax.jacfwd`` of the stacked
``h``) for the filter's sequential updates; central differences for a gradient; the
simulator's true states (the projection model) for the readings and for accuracy.
"""

import dataclasses
import functools
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr as cd
from jaxcdpr.ekf import update
from jaxcdpr.formulations import cable_tensions, projection_accel
from jaxcdpr.measurements import (
    SENSORS,
    SensorReadings,
    sensor_measurement,
    sensor_model,
    stack_readings,
)
from jaxcdpr.options import AUGMENTATIONS, model_error_variance
from jaxcdpr.sweeps import perturb_geometry

DT = 1e-3
NOISE = cd.SensorNoise(tension_sd=(0.2,) * 4, acceleration_sd=(0.05,) * 3, position_sd=(5e-4,) * 3)
ALL = ("tension", "acceleration", "position")


def true_readings(robot, truth, seed=0, position_every=10, noise=NOISE):
    """What the sensors read on a simulated run (SPEC section 3): at ``t_k`` under
    ``tau_{k-1}`` (``tau_0`` on the first row), seeded Gaussian noise, the tracker every
    ``position_every`` rows (NaN between)."""
    d = robot.d
    tau_prev = jnp.concatenate([truth.tau[:1], truth.tau[:-1]])
    qdd = jax.vmap(lambda q, qd, t: projection_accel(robot, None, q, qd, t))(
        truth.q, truth.qd, tau_prev
    )
    tensions = jax.vmap(lambda q, qd, a, t: cable_tensions(robot, q, qd, a, t))(
        truth.q, truth.qd, qdd, tau_prev
    )
    rng = np.random.default_rng(seed)
    T = len(truth.t)
    position = np.asarray(truth.q[:, :d]) + np.asarray(noise.position_sd) * rng.standard_normal(
        (T, d)
    )
    position[np.arange(T) % position_every != 0] = np.nan
    return SensorReadings(
        np.asarray(tensions) + np.asarray(noise.tension_sd) * rng.standard_normal((T, robot.n)),
        np.asarray(qdd[:, :d] - robot.gravity)
        + np.asarray(noise.acceleration_sd) * rng.standard_normal((T, d)),
        position,
    )


def only(readings, sensors):
    return SensorReadings(*(getattr(readings, s) if s in sensors else None for s in SENSORS))


@pytest.fixture(scope="session")
def short_run(paper_robot):
    """A 0.5 s paper-like motion at 1 kHz and its sensor readings."""
    plan = cd.plan_motion(paper_robot, cd.PAPER_START, (1.0, 0.95, 1.1), 0.5, DT)
    truth = jax.jit(cd.simulate, static_argnames=("dt", "substeps"))(paper_robot, plan, dt=DT)
    return truth, true_readings(paper_robot, truth)


_run = jax.jit(cd.filter_run, static_argnums=1, static_argnames=("checkpoint", "covariances"))


def run(model, opts, truth, readings, params=None):
    params = cd.default_params(model, opts, DT, sensor_noise=NOISE) if params is None else params
    state = cd.filter_init(model, opts, params, cd.rest_state(model, truth.q[0, : model.d]))
    return _run(model, opts, params, state, truth.theta_measured, truth.tau,
                sensors=only(readings, opts.sensors))[1]  # fmt: skip


def errors(robot, run_, truth):
    """Position, velocity (3D RMS, m and m/s) and tension (RMS, N) errors."""
    qd, q, _ = cd.split_estimate(robot, run_.means)
    d = robot.d
    pos = np.sqrt(np.mean(np.sum((q[:, :d] - truth.q[:, :d]) ** 2, axis=-1)))
    vel = np.sqrt(np.mean(np.sum((qd[:, :d] - truth.qd[:, :d]) ** 2, axis=-1)))
    return float(pos), float(vel), float(np.sqrt(np.mean((run_.tensions - truth.tensions) ** 2)))


# -- the models -----------------------------------------------------------------------------


def _augmentations():
    return [a for a in ("none", "payload", "force", "torque-bias") if a in AUGMENTATIONS]


@functools.partial(jax.jit, static_argnums=1)
def _model_and_reference(robot, opts, params, x, u):
    # the analytic model, and the plain one with its jax.jacfwd (one compilation per case)
    ref = jax.jacfwd(sensor_measurement, argnums=3)(robot, opts, params, x, u)
    return (
        sensor_model(robot, opts, params, x, u),
        sensor_measurement(robot, opts, params, x, u),
        ref,
    )


@pytest.mark.parametrize("formulation", ["penalty", "udwadia_kalaba"])
@pytest.mark.parametrize("augment", _augmentations())
def test_each_model_jacobian_matches_jacfwd(paper_robot, formulation, augment):
    # with winch friction in the model, so the friction's slope enters the load cells' rows
    robot = dataclasses.replace(paper_robot, friction_coulomb=jnp.full(4, 0.12),
                                friction_viscous=jnp.full(4, 0.01))  # fmt: skip
    x_rest = cd.rest_state(robot, jnp.asarray(cd.PAPER_START))
    key = jax.random.PRNGKey(3)
    # every model at once: rows 0-3 the load cells, 4-6 the accelerometer, 7-9 the tracker
    opts = cd.ObserverOptions(formulation=formulation, augment=augment, sensors=ALL)
    params = cd.default_params(robot, opts, DT, sensor_noise=NOISE)
    nx = params.P0.shape[0]
    x = jnp.concatenate([x_rest, jnp.zeros(nx - x_rest.shape[0])])
    x = x + 1e-3 * jax.random.normal(key, (nx,)) + jnp.zeros(nx).at[:7].set(0.3)
    u = -0.8 + 0.1 * jax.random.normal(key, (4,))
    model, value, ref = _model_and_reference(robot, opts, params, x, u)
    np.testing.assert_allclose(model.value, value, rtol=1e-12, atol=1e-12)
    for rows in (slice(0, 4), slice(4, 7), slice(7, 10)):
        scale = float(jnp.max(jnp.abs(ref[rows])))  # up to ~290 (the penalty's stiffness)
        # achieved: 6e-16 of the largest entry of each model's rows (worst over the cases);
        # analytic vs jacfwd are two computations, so 1e-12 of that entry
        np.testing.assert_allclose(model.jacobian[rows], ref[rows], rtol=0, atol=1e-12 * scale)


def test_models_read_physics_at_rest(paper_robot):
    """At rest and in equilibrium the accelerometer reads -g, the load cells the static
    tensions (``tau = -r T``), the tracker the position."""
    robot = paper_robot
    opts = cd.ObserverOptions(sensors=ALL)
    params = cd.default_params(robot, opts, DT, sensor_noise=NOISE)
    x = cd.rest_state(robot, jnp.asarray(cd.PAPER_START))
    # holding torques: tensions that balance the weight (least-squares), tau = -r T
    p = jnp.asarray(cd.PAPER_START)
    u_vec = (p - robot.exit_points) / jnp.linalg.norm(p - robot.exit_points, axis=-1)[:, None]
    tens = u_vec @ jnp.linalg.solve(u_vec.T @ u_vec, robot.mass * robot.gravity)
    tau = -robot.winch_radius * tens
    y = sensor_measurement(robot, opts, params, x, tau)
    # achieved 1.9e-7 relative and 1.9e-6 m/s^2 (the penalty's compliance 1 / alpha)
    np.testing.assert_allclose(y[:4], tens, rtol=5e-7)
    np.testing.assert_allclose(y[4:7], -robot.gravity, atol=5e-6)
    np.testing.assert_array_equal(y[7:], p)  # a selection of the state: exact by construction


# -- the update -----------------------------------------------------------------------------


@pytest.mark.parametrize("augment", ["none", "payload"])
def test_sequential_updates_equal_one_joint_generic_update(paper_robot, short_run, augment):
    """Each step's estimate equals ekf.update with jax.jacfwd of the stacked h(x, u) (encoders
    and every sensor, linearised at the prior, u the previous torque), missing components
    included."""
    robot = paper_robot
    truth, readings = short_run
    opts = cd.ObserverOptions(augment=augment, sensors=ALL)
    params = cd.default_params(robot, opts, DT, sensor_noise=NOISE)
    state = cd.filter_init(robot, opts, params, cd.rest_state(robot, truth.q[0, :3]))
    step = jax.jit(cd.filter_step, static_argnums=1)
    enc = np.asarray(cd.model.measurement_indices(robot, opts))
    R = jax.scipy.linalg.block_diag(params.R, params.R_tension, params.R_acceleration,
                                    params.R_position)  # fmt: skip

    @jax.jit
    def reference(mean, cov, y, u):
        def h(x):
            return jnp.concatenate([x[enc], sensor_measurement(robot, opts, params, x, u)])

        return update(mean, cov, y, h, R)

    rows = [0, 1, 2, 150, 151, 160]  # the tracker reads on rows 0, 150 and 160
    for k in range(rows[-1] + 1):
        sensors = jax.tree.map(lambda v, k=k: np.asarray(v[k]), readings)
        if k == 151:  # two load cells missing
            sensors = sensors._replace(tension=np.where([1, 0, 1, 0], np.nan, sensors.tension))
        prior = state
        state, est = step(robot, opts, params, state, truth.theta_measured[k], truth.tau[k],
                          sensors)  # fmt: skip
        if k not in rows:
            continue
        # the sensors read under the previous torques; the first row under its own
        u = truth.tau[0] if k == 0 else truth.tau[k - 1]
        if k == 0:
            assert np.all(np.isnan(prior.torque))
        else:
            np.testing.assert_array_equal(prior.torque, u)

        y = jnp.concatenate([truth.theta_measured[k], *(s for s in sensors if s is not None)])
        ref = reference(prior.mean, prior.covariance, y, u)
        # Two different algorithms (sequential updates vs one joint one), so only as close as
        # the kernels' rounding: P+ = P - K S K^T cancels several digits on the well-measured
        # entries. Achieved on an Intel Xeon (AVX-512, and with XLA's ISA capped at AVX2 or
        # SSE4.2): means 3e-12 relative (the smallest entries; most ~1e-15), variances 1.4e-14
        # relative (6.6e-14 on an AMD EPYC, issue 27), NIS 4e-12 absolute, log-likelihood
        # 5e-14 relative.
        np.testing.assert_allclose(est.mean, ref.mean, rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(est.variance, jnp.diagonal(ref.covariance), rtol=1e-11,
                                   atol=0)  # fmt: skip
        np.testing.assert_allclose(est.nis, ref.nis, rtol=0, atol=1e-10)
        np.testing.assert_allclose(est.log_likelihood, ref.log_likelihood, rtol=1e-12)
        np.testing.assert_array_equal(est.used, np.isfinite(y))
    np.testing.assert_array_equal(state.torque, truth.tau[rows[-1]])


# -- what the sensors bring -----------------------------------------------------------------


def test_load_cells_bring_tensions_closer_under_a_mass_error(paper_robot, short_run):
    """The observer's model 10 % heavier, estimating the payload: load cells (0.2 N) make
    its tensions closer to the truth than the encoders alone."""
    truth, readings = short_run
    heavy = dataclasses.replace(paper_robot, mass=paper_robot.mass * 1.1)
    enc = errors(heavy, run(heavy, cd.ObserverOptions(augment="payload"), truth, readings), truth)
    opts = cd.ObserverOptions(augment="payload", sensors=("tension",))
    cells = errors(heavy, run(heavy, opts, truth, readings), truth)
    # achieved (0.5 s): tension RMS 0.038 N encoders alone, 0.019 N with load cells (0.50x)
    assert cells[2] < 0.6 * enc[2], (enc, cells)


def test_tracker_reduces_the_position_error_of_a_miscalibrated_model(paper_robot, short_run):
    truth, readings = short_run
    bad = perturb_geometry(paper_robot, jax.random.PRNGKey(0), 5e-3, perturb="exit-points")
    enc = errors(bad, run(bad, cd.ObserverOptions(), truth, readings), truth)
    tracked = errors(bad, run(bad, cd.ObserverOptions(sensors=("position",)), truth, readings),
                     truth)  # fmt: skip
    # achieved: 0.2564 -> 0.2531 mm. Only a little: the filter trusts its encoders and
    # geometry far more than a 0.5 mm tracker at 100 Hz; with a state for the calibration
    # error (augment="cable-length": each cable's l0 offset) the tracker removes the drift.
    assert tracked[0] < 0.995 * enc[0], (enc, tracked)


def test_tracker_with_cable_length_states_removes_a_calibration_error(paper_robot):
    """A state for each cable's length offset gives the tracker the calibration error to
    estimate: the 2 s validation motion at 1 kHz, the tracker at 100 Hz, exit points off by up
    to 5 mm per axis."""
    dt = 1e-3
    plan = cd.plan_motion(paper_robot, cd.PAPER_START, (0.7, 1.05, 1.3), 2.0, dt)
    truth = jax.jit(cd.simulate, static_argnames=("dt", "substeps"))(paper_robot, plan, dt=dt)
    readings = only(true_readings(paper_robot, truth, position_every=10), ("position",))
    bad = perturb_geometry(paper_robot, jax.random.PRNGKey(0), 5e-3, perturb="exit-points")

    def late_position_error(augment):  # RMS over the last second
        opts = cd.ObserverOptions(sensors=("position",), augment=augment)
        params = cd.default_params(bad, opts, dt, sensor_noise=NOISE)
        state = cd.filter_init(bad, opts, params, cd.rest_state(bad, truth.q[0, :3]))
        means = _run(bad, opts, params, state, truth.theta_measured, truth.tau,
                     sensors=readings)[1].means  # fmt: skip
        err = np.asarray(means[-500:, 7:10]) - np.asarray(truth.q[-500:, :3])
        return float(np.sqrt(np.mean(np.sum(err**2, axis=-1))))

    plain, calibrated = late_position_error("none"), late_position_error("cable-length")
    # achieved: 0.90 -> 0.31 mm (3D; 0.18 mm per axis, as benchmarks/sensors.py reports)
    assert calibrated < 0.6 * plain and calibrated < 4e-4, (plain, calibrated)


# -- multi-rate and missing ---------------------------------------------------------------


@pytest.mark.slow  # CI time (~13 s)
def test_an_empty_sensor_column_equals_not_having_it(paper_robot, short_run):
    robot = paper_robot
    truth, readings = short_run
    # (with the innovation gate of `jaxcdpr estimate`, which tests each sensor on its own)
    empty = readings._replace(acceleration=np.full_like(readings.acceleration, np.nan))
    opts = cd.ObserverOptions(sensors=("tension", "acceleration"), gate=5.0)
    with_empty = run(robot, opts, truth, empty)
    without = run(robot, cd.ObserverOptions(sensors=("tension",), gate=5.0), truth, readings)
    # Two different compiled programs (one has an extra, empty sensor), so no bit-equality is
    # asserted; achieved: means and NIS bit-equal, log-likelihood 3e-16 relative.
    np.testing.assert_allclose(with_empty.means, without.means, rtol=0, atol=1e-12)
    np.testing.assert_allclose(with_empty.nis, without.nis, rtol=0, atol=1e-12)
    np.testing.assert_allclose(with_empty.log_likelihood, without.log_likelihood, rtol=1e-12)
    assert not np.any(with_empty.used[:, -3:])
    # and a sensor with no readings at all is the encoders alone
    none = run(robot, cd.ObserverOptions(sensors=("tension",)), truth, SensorReadings())
    enc = run(robot, cd.ObserverOptions(), truth, readings)
    np.testing.assert_allclose(none.means, enc.means, rtol=0, atol=1e-12)  # achieved: equal
    np.testing.assert_allclose(none.log_likelihood, enc.log_likelihood, rtol=1e-12)


def test_estimator_and_smoother_take_the_sensors(paper_robot, short_run):
    robot = paper_robot
    truth, readings = short_run
    opts = cd.ObserverOptions(sensors=ALL)
    params = cd.default_params(robot, opts, DT, sensor_noise=NOISE)
    x0 = cd.rest_state(robot, truth.q[0, :3])
    T = 40
    live = cd.Estimator(robot, opts, params, x0)
    rows = [
        live.update(
            truth.theta_measured[k], truth.tau[k], jax.tree.map(lambda v, k=k: v[k], readings)
        ).mean
        for k in range(T)
    ]
    state = cd.filter_init(robot, opts, params, x0)
    cut = jax.tree.map(lambda v: v[:T], readings)
    _, ref = cd.filter_run(robot, opts, params, state, truth.theta_measured[:T], truth.tau[:T],
                           sensors=cut)  # fmt: skip
    np.testing.assert_allclose(np.stack(rows), ref.means, rtol=1e-12, atol=1e-12)
    smoothed = cd.smoother_run(robot, opts, params, state, truth.theta_measured[:T],
                               truth.tau[:T], sensors=cut)  # fmt: skip
    np.testing.assert_allclose(smoothed.filtered.means, ref.means, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(smoothed.means[-1], ref.means[-1], rtol=1e-12, atol=1e-12)


# -- promises -------------------------------------------------------------------------------


@pytest.mark.slow  # CI time (~17 s); gradients vs central differences: tests/test_filtering.py
def test_grad_wrt_tension_noise_is_finite_and_matches_central_differences(paper_robot, short_run):
    robot = paper_robot
    truth, readings = short_run
    T = 120
    opts = cd.ObserverOptions(sensors=("tension", "position"))
    base = cd.default_params(robot, opts, DT, sensor_noise=NOISE)
    # the load cells' own noise (without default_params' model-error floor they matter more)
    base = dataclasses.replace(base, R_tension=jnp.diag(jnp.asarray(NOISE.tension_sd) ** 2))
    cut = only(jax.tree.map(lambda v: v[:T], readings), opts.sensors)
    x0 = cd.rest_state(robot, truth.q[0, :3])

    def loss(s):
        params = dataclasses.replace(base, R_tension=jnp.exp(s) * base.R_tension)
        state = cd.filter_init(robot, opts, params, x0)
        _, r = cd.filter_run(robot, opts, params, state, truth.theta_measured[:T],
                             truth.tau[:T], sensors=cut)  # fmt: skip
        qd, _, _ = cd.split_estimate(robot, r.means)
        return jnp.sum((qd[:, :3] - truth.qd[:T, :3]) ** 2) * 1e4

    g = jax.jit(jax.grad(loss))(0.3)
    h = 1e-4
    fd = (jax.jit(loss)(0.3 + h) - jax.jit(loss)(0.3 - h)) / (2 * h)
    assert np.isfinite(g) and g != 0
    np.testing.assert_allclose(g, fd, rtol=3e-8)  # achieved 7e-9 (the differences' own error)


@pytest.mark.slow  # CI time (vmap over params of the encoder-only filter: test_filtering)
def test_vmap_over_params_equals_one_by_one(paper_robot, short_run):
    robot = paper_robot
    truth, readings = short_run
    T = 60
    opts = cd.ObserverOptions(sensors=ALL)
    base = cd.default_params(robot, opts, DT, sensor_noise=NOISE)
    cut = jax.tree.map(lambda v: v[:T], readings)
    x0 = cd.rest_state(robot, truth.q[0, :3])
    scales = jnp.array([0.25, 1.0, 4.0])

    def final(s):
        params = dataclasses.replace(base, R_tension=s * base.R_tension,
                                     R_acceleration=s * base.R_acceleration)  # fmt: skip
        state = cd.filter_init(robot, opts, params, x0)
        return cd.filter_run(robot, opts, params, state, truth.theta_measured[:T],
                             truth.tau[:T], sensors=cut)[1].means[-1]  # fmt: skip

    batch = jax.jit(jax.vmap(final))(scales)
    one = jnp.stack([jax.jit(final)(s) for s in scales])
    np.testing.assert_allclose(batch, one, rtol=1e-11, atol=1e-13)
    assert float(jnp.max(jnp.abs(batch[0] - batch[2]))) > 1e-9  # the noise matters


@pytest.mark.slow  # float32 of the encoder-only filter runs in the default suite
def test_float32_runs_with_every_sensor():
    script = textwrap.dedent("""
        import jax, jax.numpy as jnp, numpy as np
        import jaxcdpr as cd
        robot = cd.paper_robot()
        opts = cd.ObserverOptions(sensors=("tension", "acceleration", "position"),
                                  augment="payload")
        noise = cd.SensorNoise((0.2,) * 4, (0.05,) * 3, (5e-4,) * 3)
        params = cd.default_params(robot, opts, 1e-3, sensor_noise=noise)
        state = cd.filter_init(robot, opts, params, cd.rest_state(robot, jnp.asarray(
            cd.PAPER_START)))
        x = cd.rest_state(robot, jnp.asarray(cd.PAPER_START))
        from jaxcdpr.measurements import sensor_measurement
        tau = -0.7 * jnp.ones(4)
        y = sensor_measurement(robot, opts, params, state.mean, tau)
        T = 50
        sensors = cd.SensorReadings(*(jnp.tile(v, (T, 1)) for v in (y[:4], y[4:7], y[7:])))
        thetas = jnp.tile(x[10:], (T, 1))
        state, r = cd.filter_run(robot, opts, params, state, thetas, jnp.tile(tau, (T, 1)),
                                 sensors=sensors)
        assert not jax.config.jax_enable_x64
        assert r.means.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(r.means)))
        assert bool(jnp.all(jnp.isfinite(r.log_likelihood)))
        print("ok")
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr


# -- options, parameters and bad input ------------------------------------------------------


def test_options_and_params_validate_the_sensors(paper_robot):
    robot = paper_robot
    opts = cd.ObserverOptions(sensors=("position", "tension"))
    assert opts.sensors == ("tension", "position")  # canonical order
    assert cd.ObserverOptions(sensors="position,acceleration").sensors == (
        "acceleration", "position")  # fmt: skip
    assert hash(opts) == hash(cd.ObserverOptions(sensors=("tension", "position")))
    for bad in [("camera",), ("tension", "tension"), 3]:
        with pytest.raises(ValueError, match="sensors"):
            cd.ObserverOptions(sensors=bad)
    with pytest.raises(ValueError, match=r"sensors\.tension_sd"):
        cd.default_params(robot, opts, DT)
    with pytest.raises(ValueError, match=r"sensors\.position_sd"):
        cd.default_params(robot, opts, DT, sensor_noise=cd.SensorNoise(tension_sd=(0.2,) * 4))
    with pytest.raises(ValueError, match=r"sensors\.tension_sd: expected 4"):
        short = dataclasses.replace(NOISE, tension_sd=(0.2,) * 3)
        cd.default_params(robot, opts, DT, sensor_noise=short)
    params = cd.default_params(robot, opts, DT, sensor_noise=NOISE)
    floor = model_error_variance(robot, DT)["tension"]  # no augmentation
    np.testing.assert_allclose(params.R_tension, np.diag(0.04 + floor), rtol=1e-12)
    np.testing.assert_allclose(params.R_position, 2.5e-7 * np.eye(3))
    assert params.R_acceleration is None  # not in opts.sensors
    plain = cd.default_params(robot, cd.ObserverOptions(), DT, sensor_noise=NOISE)
    assert plain.R_tension is None and plain.R_position is None
    x0 = cd.rest_state(robot, jnp.asarray(cd.PAPER_START))
    with pytest.raises(ValueError, match="R_tension"):
        cd.filter_init(robot, opts, plain, x0)
    assert cd.filter_init(robot, cd.ObserverOptions(), plain, x0).torque is None
    assert bool(jnp.all(jnp.isnan(cd.filter_init(robot, opts, params, x0).torque)))
    # readings of a sensor the observer does not fuse are refused
    with pytest.raises(ValueError, match="acceleration"):
        stack_readings(robot, opts, SensorReadings(acceleration=np.zeros(3)), jnp.float64)
    state = cd.filter_init(robot, opts, params, x0)
    with pytest.raises(ValueError, match="acceleration"):
        cd.filter_step(robot, opts, params, state, x0[10:], -0.7 * jnp.ones(4),
                       SensorReadings(acceleration=np.zeros(3)))  # fmt: skip
    with pytest.raises(ValueError, match=r"sensors\.tension"):
        cd.filter_step(robot, opts, params, state, x0[10:], -0.7 * jnp.ones(4),
                       SensorReadings(tension=np.zeros(3)))  # fmt: skip
    live = cd.Estimator(robot, opts, params, x0)
    with pytest.raises(ValueError, match="acceleration"):
        live.update(x0[10:], -0.7 * np.ones(4), SensorReadings(acceleration=np.zeros(3)))


def test_tuning_sees_the_sensor_noise_leaves(paper_robot):
    from jaxcdpr.tuning import from_unconstrained, to_unconstrained, trainable_labels

    opts = cd.ObserverOptions(sensors=("tension", "position"))
    params = cd.default_params(paper_robot, opts, DT, sensor_noise=NOISE)
    u = to_unconstrained(params)
    assert u.log_r_acceleration is None
    floor = model_error_variance(paper_robot, DT)["tension"]  # no augmentation
    np.testing.assert_allclose(u.log_r_tension, np.log(0.04 + floor), rtol=1e-12)
    back = from_unconstrained(u._replace(log_r_tension=u.log_r_tension + 1.0), params)
    np.testing.assert_allclose(back.R_tension, np.e * params.R_tension, rtol=1e-12)
    np.testing.assert_allclose(back.R_position, params.R_position, rtol=1e-12)
    labels = trainable_labels(opts, u, ("Q", "R_tension"))
    assert (labels.log_q, labels.log_r, labels.log_r_tension) == ("tune", "freeze", "tune")
    assert labels.log_r_position == "freeze" and labels.log_r_acceleration is None
    with pytest.raises(ValueError, match="R_acceleration"):
        trainable_labels(opts, u, ("R_acceleration",))
