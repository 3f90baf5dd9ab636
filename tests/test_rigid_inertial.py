"""``motion="inertial"`` on a rigid platform (:mod:`jaxcdpr.rigid_inertial`): the strapdown
prediction from the accelerometer and the gyroscope.

References, independent of the library's code: a textbook strapdown in NumPy (the body rate
integrated on the quaternion by right multiplication, ``q (x) exp(w_b dt)``; the specific
force rotated at mid-interval; the cable lengths and rates from the geometry), central
differences for the Jacobian, and the simulator's truth (:func:`jaxcdpr.simulation.simulate`,
Newton-Euler with RK4) for a run whose observer model has the wrong mass and inertia.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr as cd
from jaxcdpr import platforms as pf
from jaxcdpr import rigid_inertial as ri
from jaxcdpr import rigid_observer as ro
from jaxcdpr.cli import main
from jaxcdpr.log_writers import write_log
from jaxcdpr.measurements import SensorReadings
from jaxcdpr.options import ObserverOptions
from jaxcdpr.robot_files import load_robot, load_sensor_noise

INERTIAL = ObserverOptions(sensors=("acceleration", "gyroscope"), motion="inertial")


def _quat_mul(a, b):
    aw, av, bw, bv = a[0], a[1:], b[0], b[1:]
    return np.concatenate([[aw * bw - av @ bv], aw * bv + bw * av + np.cross(av, bv)])


def _quat_exp(v):
    angle = np.linalg.norm(v)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * v / angle])


def _matrix(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def _textbook(robot, x, u, end, dt):
    """One strapdown step in NumPy: ``[twist; thetad; pose; theta; biases]`` after ``dt``."""
    x, u, end = (np.asarray(v, float) for v in (x, u, end))
    n = robot.n
    pd, p, q = x[0:3], x[6 + n : 9 + n], x[9 + n : 13 + n]
    b_a, b_g = x[13 + 2 * n : 16 + 2 * n], x[16 + 2 * n :]
    rate = u[3:] - b_g  # body frame
    q1 = _quat_mul(q, _quat_exp(rate * dt))  # body-frame rate: right multiplication
    r_mid = _matrix(_quat_mul(q, _quat_exp(rate * dt / 2)))
    acc = r_mid @ (u[:3] - b_a) + np.asarray(robot.gravity)
    pd1, p1 = pd + acc * dt, p + pd * dt + acc * dt**2 / 2
    w1 = _matrix(q1) @ (end[3:] - b_g)
    arms = np.asarray(robot.attachments) @ _matrix(q1).T
    c = np.asarray(robot.exit_points) - p1 - arms  # attachment to exit point
    lengths = np.linalg.norm(c, axis=1)
    r = np.asarray(robot.winch_radius)
    theta1 = (lengths - np.asarray(robot.l0)) / r
    # dl/dt = (c / l) . d(-p - R b)/dt = -(c / l) . (pd + w x R b)
    thetad1 = -np.sum(c / lengths[:, None] * (pd1 + np.cross(w1, arms)), axis=1) / r
    return np.concatenate([pd1, w1, thetad1, p1, q1, theta1, b_a, b_g])


def _state(robot, seed):
    """A moving, turned state with biases: ``[twist; thetad; pose; theta; b_a; b_g]``."""
    rng = np.random.default_rng(seed)
    offset = np.asarray(robot.home) + rng.uniform(-0.05, 0.05, robot.d)
    turn = _quat_exp(rng.normal(size=3) * 0.2) if robot.d == 3 else np.array([0.1])
    pose = np.concatenate([offset, turn])
    twist = rng.normal(size=robot.twist_size) * 0.3
    base = np.asarray(ro.rigid_state(robot, jnp.asarray(pose), jnp.asarray(twist)))
    biases = rng.normal(size=ri.bias_size(robot)) * 0.02
    return jnp.asarray(np.concatenate([base, biases])), rng


def test_prediction_is_the_textbook_strapdown():
    """Three steps of :func:`~jaxcdpr.rigid_inertial.strapdown` on the spatial platform
    (turned, moving, biased sensors, body rates of 1-2 rad/s) against the NumPy strapdown
    above: every entry within 1e-12 of it."""
    robot = load_robot("spatial_8cable_rigid")
    x, rng = _state(robot, 3)
    step = jax.jit(lambda x, u, e: ri.strapdown(robot, x, u, e, 2e-3))
    for _ in range(3):
        u = np.concatenate([rng.normal(size=3) * 2 - np.asarray(robot.gravity), rng.normal(size=3)])
        end = u + rng.normal(size=6) * 0.01
        ours, ref = (
            np.asarray(step(x, jnp.asarray(u), jnp.asarray(end))),
            _textbook(robot, x, u, end, 2e-3),
        )
        np.testing.assert_allclose(
            ours, ref, rtol=1e-12, atol=1e-12
        )  # achieved 7.1e-15 abs, 1.5e-14 rel
        x = jnp.asarray(ref)


def test_planar_prediction_and_the_first_samples():
    """Planar: ``phi += (w_b - b_g) dt``, ``a = R(phi + w dt / 2) (f - b_a) + g`` (NumPy);
    before any sample (NaN inputs) the platform coasts at its velocity without turning."""
    robot = load_robot("planar_4cable_bar")
    x, _ = _state(robot, 5)
    n, dt = robot.n, 2e-3
    u, end = np.array([0.4, 9.0, 1.5]), np.array([0.4, 9.0, 1.6])
    step = jax.jit(lambda x, u, e: ri.strapdown(robot, x, u, e, dt))
    ours = np.asarray(step(x, jnp.asarray(u), jnp.asarray(end)))
    xs = np.asarray(x)
    pd, phi, b = xs[0:2], xs[3 + n + 2], xs[6 + 2 * n :]
    rate = u[2] - b[2]
    mid = phi + rate * dt / 2
    rot = np.array([[np.cos(mid), -np.sin(mid)], [np.sin(mid), np.cos(mid)]])
    acc = rot @ (u[:2] - b[:2]) + np.asarray(robot.gravity)
    np.testing.assert_allclose(ours[:2], pd + acc * dt, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(ours[2], end[2] - b[2], rtol=1e-12)
    np.testing.assert_allclose(ours[3 + n + 2], phi + rate * dt, rtol=1e-12)
    nan = jnp.full((3,), jnp.nan)
    coast = np.asarray(step(x, nan, nan))
    np.testing.assert_allclose(coast[3 + n : 5 + n], xs[3 + n : 5 + n] + pd * dt, rtol=1e-12)
    assert coast[2] == 0.0 and coast[3 + n + 2] == phi


@pytest.mark.parametrize(
    "name",
    [
        pytest.param("spatial_8cable_rigid", marks=pytest.mark.slow),  # ~10 s CPU: compilation
        "planar_4cable_bar",
    ],
)
def test_transition_jacobian_matches_central_differences(name):
    """``F`` (one ``jax.jacfwd`` on the tangent) against central differences of
    ``f(x (+) delta) (-) f(x)``, step 1e-6: within 1e-8 of ``max |F|``."""
    robot = load_robot(name)
    x, rng = _state(robot, 7)
    k = robot.twist_size
    u = jnp.asarray(np.concatenate([rng.normal(size=robot.d), rng.normal(size=k - robot.d)]))
    dt = 2e-3
    mean, F = jax.jit(lambda x: ri.rigid_inertial_transition(robot, x, u, u, dt))(x)

    @jax.jit
    def moved(delta):
        return ro.state_difference(
            robot, ri.strapdown(robot, ro.retract(robot, x, delta), u, u, dt), mean
        )

    nt = F.shape[0]
    h = 1e-6
    eye = np.eye(nt) * h
    numeric = np.stack([(moved(eye[i]) - moved(-eye[i])) / (2 * h) for i in range(nt)], axis=1)
    scale = np.abs(np.asarray(F)).max()
    assert np.abs(np.asarray(F) - numeric).max() < 1e-8 * scale  # achieved 2.6e-10 (both robots)


def test_gyro_reset_sets_the_angular_velocity_and_carries_the_covariance():
    """After :func:`~jaxcdpr.rigid_inertial.gyro_reset` the angular velocity is ``R (w_b -
    b_g)`` (NumPy), the winch speeds follow it, the covariance of ``w`` is ``R R_gyro R^T``
    plus the bias's and orientation's through the map; a missing reading changes nothing."""
    robot = load_robot("spatial_8cable_rigid")
    x, rng = _state(robot, 11)
    nt = 2 * robot.num_velocities + ri.bias_size(robot)
    a = rng.normal(size=(nt, nt)) * 1e-3
    cov = jnp.asarray(a @ a.T + np.eye(nt) * 1e-6)
    reading = jnp.asarray([0.3, -0.2, 0.5])
    noise = jnp.eye(3) * 2.5e-5
    reset = jax.jit(lambda x, c, g: ri.gyro_reset(robot, x, c, g, noise))
    new, newcov = reset(x, cov, reading)
    xs, n = np.asarray(x), robot.n
    quat, b_g = xs[6 + n + 3 : 6 + n + 7], xs[13 + 2 * n + 3 :]
    rot = _matrix(quat)
    np.testing.assert_allclose(np.asarray(new)[3:6], rot @ (np.asarray(reading) - b_g), rtol=1e-12)
    thetad = pf.rigid_winch_speeds(robot, jnp.asarray(xs[6 + n : 13 + n]), new[:6])
    np.testing.assert_allclose(np.asarray(new)[6 : 6 + n], np.asarray(thetad), rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(new)[6 + n :], xs[6 + n :])  # the rest untouched
    # w's covariance: J P J^T + R noise R^T, J = d w / d [dphi, b_g] = [-[w]x, -R]
    w = rot @ (np.asarray(reading) - b_g)
    c = np.asarray(cov)
    j = np.zeros((3, nt))
    j[:, 6 + n + 3 : 6 + n + 6] = -np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    j[:, 2 * robot.num_velocities + 3 :] = -rot
    expected = j @ c @ j.T + rot @ np.asarray(noise) @ rot.T
    np.testing.assert_allclose(
        np.asarray(newcov)[3:6, 3:6], expected, rtol=1e-12, atol=1e-18
    )  # achieved 1.8e-16 rel
    same = reset(x, cov, jnp.asarray([0.3, jnp.nan, 0.5]))
    np.testing.assert_array_equal(np.asarray(same[0]), xs)
    np.testing.assert_array_equal(np.asarray(same[1]), c)


def test_options_and_params():
    """Both inertial sensors are required (ValueError naming the gyroscope); ``Q`` and ``P0``
    grow by the biases (accelerometer ``d``, gyroscope 1 on the planar bar), with the bias
    priors; the accelerometer's noise without the model's error."""
    robot = load_robot("planar_4cable_bar")
    noise = load_sensor_noise("planar_4cable_bar")
    with pytest.raises(ValueError, match="gyroscope"):
        cd.default_params(robot, ObserverOptions(sensors=("acceleration",), motion="inertial"),
                          1e-3, sensor_noise=noise)  # fmt: skip
    params = cd.default_params(robot, INERTIAL, 1e-3, sensor_noise=noise)
    nt = 2 * robot.num_velocities + 3
    assert params.Q.shape == params.P0.shape == (nt, nt)
    np.testing.assert_allclose(np.diagonal(params.P0)[-3:], [0.04] * 2 + [0.0025])
    # the accelerometer's noise integrated on (pd, p): s^2 dt^2 and s^2 dt^4 / 4
    s2 = 0.05**2
    np.testing.assert_allclose(params.Q[0, 0], s2 * 1e-6, rtol=1e-12)
    k = robot.num_velocities
    np.testing.assert_allclose(params.Q[k, k], s2 * 1e-12 / 4, rtol=1e-12)
    np.testing.assert_allclose(params.Q[k + 2, k + 2], 5e-3**2 * 1e-6, rtol=1e-12)  # dphi
    np.testing.assert_allclose(params.R_acceleration, np.eye(2) * s2, rtol=1e-12)  # no model error
    spatial = load_robot("spatial_8cable_rigid")
    from jaxcdpr.inertial import bias_names

    assert bias_names(spatial)[3:] == ("gyro_bias_x", "gyro_bias_y", "gyro_bias_z")
    assert bias_names(robot) == ("accel_bias_x", "accel_bias_y", "gyro_bias_z")


@pytest.mark.slow  # ~15 s CPU: the filter's compilation
def test_a_run_keeps_the_quaternion_unit_and_learns_the_biases():
    """300 rows at rest (the platform held at home, encoders constant) with biased, noisy
    inertial sensors and the gyroscope at a third of the rate: the quaternion stays unit to
    1e-12 at every row; the biases are learned (within 3 sd of the truth); float32 runs (unit
    to 1e-6, the same biases within 5e-4); the gradient through a run is finite."""
    robot = load_robot("spatial_8cable_rigid")
    noise = load_sensor_noise("spatial_8cable_rigid")
    params = cd.default_params(robot, INERTIAL, 1e-3, sensor_noise=noise)
    home = pf.rest_pose(robot)
    rng = np.random.default_rng(2)
    T = 300
    theta = np.tile(np.asarray(pf.pose_inverse_kinematics(robot, home)), (T, 1))
    rot = np.asarray(pf.pose_rotation(robot, home))
    b_a, b_g = np.array([0.05, -0.03, 0.02]), np.array([0.01, -0.02, 0.015])
    acc = -rot.T @ np.asarray(robot.gravity) + b_a + 0.05 * rng.normal(size=(T, 3))
    gyro = b_g + 5e-3 * rng.normal(size=(T, 3))
    gyro[1::3] = gyro[2::3] = np.nan
    state = cd.filter_init(robot, INERTIAL, params, ro.rigid_state(robot, home))
    run_any = jax.jit(
        lambda r, p, s, th, ta, y: cd.filter_run(r, INERTIAL, p, s, th, ta, sensors=y)
    )
    readings = SensorReadings(acceleration=jnp.asarray(acc), gyroscope=jnp.asarray(gyro))
    _, out = run_any(robot, params, state, theta, np.zeros((T, robot.n)), readings)
    nv, nc = robot.num_velocities, robot.num_coordinates
    means = np.asarray(out.means)
    norm = np.linalg.norm(means[:, nv + 3 : nv + 7], axis=1)
    assert np.abs(norm - 1).max() < 1e-12  # achieved 2.2e-16
    sd = np.sqrt(np.asarray(out.variances)[-1, -6:])
    assert np.all(
        np.abs(means[-1, nv + nc :] - np.concatenate([b_a, b_g])) < 3 * sd
    )  # achieved 1.9 sd
    assert out.used.shape == (T, robot.n + 6)
    # float32: finite, unit quaternion, the same biases within 5e-4
    inputs = (robot, params, state, jnp.asarray(theta), jnp.zeros((T, robot.n)), readings)
    f32 = jax.tree.map(lambda a: a.astype(jnp.float32) if a.dtype == jnp.float64 else a, inputs)
    low = run_any(*f32)[1]
    assert low.means.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(low.means)))
    norm32 = np.linalg.norm(np.asarray(low.means, float)[:, nv + 3 : nv + 7], axis=1)
    assert np.abs(norm32 - 1).max() < 1e-6  # achieved 5.4e-9
    biases32 = np.asarray(low.means[-1, nv + nc :], float)
    np.testing.assert_allclose(biases32, means[-1, nv + nc :], atol=5e-4)  # achieved 4.6e-5
    # grad-safe: d (final twist) / d (a scale of the accelerometer's noise), 20 rows, finite
    short = SensorReadings(
        acceleration=readings.acceleration[:20], gyroscope=readings.gyroscope[:20]
    )

    def loss(scale):
        p = dataclasses.replace(params, R_acceleration=params.R_acceleration * scale)
        out = cd.filter_run(
            robot, INERTIAL, p, state, theta[:20], np.zeros((20, robot.n)), sensors=short
        )
        return jnp.sum(out[1].means[-1, :6])

    assert np.isfinite(float(jax.jit(jax.grad(loss))(1.0)))


@pytest.mark.slow  # ~60 s CPU: the simulation and three observers' compilations
def test_inertial_motion_beats_a_wrong_model():
    """``planar_4cable_bar`` moving and turning (1.1 s at 1 ms, the robot file's sensor noise);
    the observers' model has the mass and the inertia 20 % high. The inertial motion's
    velocity RMS beats both dynamic observers' (encoders only; encoders with the accelerometer
    and gyroscope fused as measurements) by a factor 10; its angular velocity RMS (the
    gyroscope's own noise, 5 mrad/s) beats the encoders-only one's by 1.5."""
    from jaxcdpr.motion import plan_motion
    from jaxcdpr.simulation import measure_sensors, simulate

    robot, noise, dt = load_robot("planar_4cable_bar"), load_sensor_noise("planar_4cable_bar"), 1e-3
    plan = plan_motion(
        robot, None, jnp.asarray([1.1, 1.05]), 1.0, dt, angle=np.radians(15.0), hold=0.1
    )
    res = jax.jit(lambda r, p: simulate(r, p, dt))(robot, plan)
    sens = measure_sensors(jax.random.PRNGKey(11), res, noise, dt, position_rate=100.0)
    model = dataclasses.replace(robot, mass=robot.mass * 1.2, inertia=robot.inertia * 1.2)
    thetas, taus = res.theta_measured, res.tau
    run = jax.jit(lambda o, p, s, y: cd.filter_run(model, o, p, s, thetas, taus, sensors=y),
                  static_argnums=0)  # fmt: skip
    start = pf.pose_forward_kinematics(model, res.theta_measured[0], pf.rest_pose(model)).pose
    both = ("acceleration", "gyroscope")
    out = {}
    for label, opts in (("encoders", ObserverOptions()), ("fused", ObserverOptions(sensors=both)),
                        ("inertial", INERTIAL)):  # fmt: skip
        params = cd.default_params(model, opts, dt, sensor_noise=noise)
        state = cd.filter_init(model, opts, params, ro.rigid_state(model, start))
        y = SensorReadings(**{s: sens[s] for s in opts.sensors}) if opts.sensors else None
        means = np.asarray(run(opts, params, state, y)[1].means)
        error = means[:, :3] - np.asarray(res.qd)[:, :3]
        out[label] = np.sqrt(np.mean(error[:, :2] ** 2)), np.sqrt(np.mean(error[:, 2] ** 2))
    # achieved (m/s, rad/s): encoders 2.38e-2, 1.26e-2; fused 2.65e-2, 2.7e-3;
    # inertial 8.3e-4, 5.4e-3
    assert out["inertial"][0] * 10 < min(out["encoders"][0], out["fused"][0]), out
    assert out["inertial"][1] * 1.5 < out["encoders"][1], out
    assert out["inertial"][1] < 1.3 * 5e-3, out


def _rest_log(path, robot, rows, gyro=True):
    home = np.asarray(pf.rest_pose(robot))
    theta = np.tile(np.asarray(pf.pose_inverse_kinematics(robot, home)), (rows, 1))
    rot = np.asarray(pf.pose_rotation(robot, home))
    rng = np.random.default_rng(0)
    sensors = {
        "acceleration": -rot.T @ np.asarray(robot.gravity) + 0.05 * rng.normal(size=(rows, robot.d))
    }
    if gyro:
        sensors["gyroscope"] = 5e-3 * rng.normal(size=(rows, robot.twist_size - robot.d))
    write_log(
        path, robot, np.arange(rows) * 1e-3, theta, np.zeros((rows, robot.n)), sensors=sensors
    )


def _inertial_argv(name, log, out):
    # estimate --motion inertial of a planar log at rest (no plausibility check: no torques)
    return ["estimate", "--robot", name, "--log", str(log), "--out", str(out), "--motion",
            "inertial", "--no-plausibility-check"]  # fmt: skip


def _assert_at_home(out, robot):
    # every estimated pose of the file within 1 mm and 5 mrad of home
    from jaxcdpr.logs import read_pose_truth

    est = read_pose_truth(out, robot)
    home = np.asarray(pf.rest_pose(robot))
    error = np.array([np.asarray(pf.pose_error(robot, home, p)) for p in est.pose])
    assert np.abs(error[:, :2]).max() < 1e-3 and np.abs(error[:, 2]).max() < 5e-3


def test_cli_refuses_an_inertial_rigid_log_without_gyroscope(tmp_path, capsys):
    """``estimate --motion inertial`` on a rigid log with ``acc_*`` but no ``gyro_*``: exit 2
    naming the gyroscope's columns and key, nothing written; with ``--smooth``: exit 2."""
    name = "planar_4cable_bar"
    robot = load_robot(name)
    log, out = tmp_path / "L.csv", tmp_path / "E.csv"
    _rest_log(log, robot, 10, gyro=False)
    base = _inertial_argv(name, log, out)
    assert main(base) == 2
    err = capsys.readouterr().err
    assert "gyro_z" in err and "sensors.gyro_sd" in err and "--motion inertial" in err, err
    assert main([*base, "--smooth"]) == 2
    assert "--motion inertial" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["L.csv"]


@pytest.mark.slow  # ~15 s CPU: the filter's compilation
def test_cli_estimate_writes_the_bias_columns(tmp_path, capsys):
    """``estimate --motion inertial`` on a planar rigid log at rest with ``acc_*`` and
    ``gyro_*``: exit 0, section 6's columns then ``nis`` and the biases with their sds, the
    platform at home within 1 mm and 5 mrad, the summary naming the biases in their units."""
    from jaxcdpr.logs import estimate_columns

    name = "planar_4cable_bar"
    robot = load_robot(name)
    log, out = tmp_path / "L.csv", tmp_path / "E.csv"
    _rest_log(log, robot, 60)
    argv = _inertial_argv(name, log, out)
    assert main(argv) == 0, capsys.readouterr().err
    printed = capsys.readouterr().out
    assert "gyro_bias_z" in printed and "rad/s" in printed, printed
    names = ("accel_bias_x", "accel_bias_y", "gyro_bias_z")
    header = out.read_text().splitlines()[0].split(",")
    assert header == estimate_columns(robot, ("nis", *names, *(f"sd_{n}" for n in names)))
    _assert_at_home(out, robot)
    table = np.genfromtxt(out, delimiter=",", names=True)
    assert np.all(np.isfinite(table["sd_gyro_bias_z"]))


@pytest.mark.slow  # ~30 s CPU: two smoothers' compilations
@pytest.mark.parametrize("smoother", [["--smooth"], ["--lag", "0.02"]])
def test_cli_estimate_smooths_an_inertial_rigid_log(tmp_path, capsys, smoother):
    """``estimate --motion inertial --smooth`` (and ``--lag``) on the planar bar's log at
    rest: exit 0, the same columns as the filter's, the platform at home within 1 mm and 5
    mrad."""
    from jaxcdpr.logs import estimate_columns

    name = "planar_4cable_bar"
    robot = load_robot(name)
    log, out = tmp_path / "L.csv", tmp_path / "E.csv"
    _rest_log(log, robot, 60)
    argv = [*_inertial_argv(name, log, out), *smoother]
    assert main(argv) == 0, capsys.readouterr().err
    names = ("accel_bias_x", "accel_bias_y", "gyro_bias_z")
    header = out.read_text().splitlines()[0].split(",")
    assert header[: len(estimate_columns(robot, ()))] == estimate_columns(robot, ())
    assert all(n in header for n in names), header
    _assert_at_home(out, robot)


@pytest.mark.slow  # ~40 s CPU: four compilations (step, run, Estimator, vmap)
def test_contract_step_equals_run_estimator_and_vmap():
    """SPEC section 5 on the planar bar's inertial observer (40 rows at rest, the gyroscope at
    half the rate): stepping ``filter_step`` and :class:`jaxcdpr.Estimator` equal the scan of
    ``filter_run``; ``jax.vmap`` over two ``Q`` scales equals the two runs."""
    name = "planar_4cable_bar"
    robot, noise = load_robot(name), load_sensor_noise(name)
    params = cd.default_params(robot, INERTIAL, 1e-3, sensor_noise=noise)
    home = pf.rest_pose(robot)
    T, rng = 40, np.random.default_rng(4)
    thetas = np.tile(np.asarray(pf.pose_inverse_kinematics(robot, home)), (T, 1))
    taus = np.zeros((T, robot.n))
    rot = np.asarray(pf.pose_rotation(robot, home))
    acc = -rot.T @ np.asarray(robot.gravity) + 0.05 * rng.normal(size=(T, 2))
    gyro = 0.01 + 5e-3 * rng.normal(size=(T, 1))
    gyro[1::2] = np.nan
    readings = SensorReadings(acceleration=jnp.asarray(acc), gyroscope=jnp.asarray(gyro))
    x0 = ro.rigid_state(robot, home)
    state = cd.filter_init(robot, INERTIAL, params, x0)

    def run(p):
        return cd.filter_run(robot, INERTIAL, p, state, thetas, taus, sensors=readings)[1]

    ref = jax.jit(run)(params)
    step = jax.jit(
        lambda s, th, ta, y: cd.filter_step(robot, INERTIAL, params, s, th, ta, sensors=y)
    )
    est = cd.Estimator(robot, INERTIAL, params, x0)
    s, stepped, online = state, [], []
    for k in range(T):
        row = SensorReadings(acceleration=readings.acceleration[k], gyroscope=readings.gyroscope[k])
        s, e = step(s, thetas[k], taus[k], row)
        stepped.append(np.asarray(e.mean))
        online.append(est.update(thetas[k], taus[k], row).mean)
    scale = np.abs(np.asarray(ref.means)) + 1e-3
    assert np.max(np.abs(np.asarray(stepped) - ref.means) / scale) < 1e-12  # achieved 1.1e-15
    assert np.max(np.abs(np.asarray(online) - ref.means) / scale) < 1e-12  # achieved 1.1e-15
    scales = jnp.asarray([1.0, 4.0])
    batch = jax.jit(jax.vmap(lambda c: run(dataclasses.replace(params, Q=params.Q * c))))(scales)
    other = jax.jit(run)(dataclasses.replace(params, Q=params.Q * 4.0))
    np.testing.assert_allclose(
        batch.means[0], ref.means, rtol=1e-12, atol=1e-12
    )  # achieved 1.4e-15
    np.testing.assert_allclose(
        batch.means[1], other.means, rtol=1e-12, atol=1e-12
    )  # achieved 8.9e-16


def _rest_run(robot, rows, rng):
    # encoders at home, a noisy accelerometer at rest, the gyroscope at half the rate
    home = pf.rest_pose(robot)
    theta = np.tile(np.asarray(pf.pose_inverse_kinematics(robot, home)), (rows, 1))
    rot = np.asarray(pf.pose_rotation(robot, home))
    acc = -rot.T @ np.asarray(robot.gravity) + 0.05 * rng.normal(size=(rows, robot.d))
    gyro = 5e-3 * rng.normal(size=(rows, robot.twist_size - robot.d))
    gyro[1::2] = np.nan
    readings = SensorReadings(acceleration=jnp.asarray(acc), gyroscope=jnp.asarray(gyro))
    return home, jnp.asarray(theta), readings


def test_the_rigid_smoothers_take_the_inertial_motion():
    """The smoothers on the planar bar's inertial observer (80 rows at rest, noisy sensors,
    the gyroscope at half the rate). The forward pass's predictions, recomputed from the
    filtered moments (after the gyroscope's reset), equal the filter's own priors of the next
    row (``filter_step`` stepped); at rest the fixed-interval and fixed-lag smoothers'
    velocity and angular-velocity errors are below the filter's; the tensions are finite."""
    from jaxcdpr.rigid_smoothing import rigid_forward_pass

    robot = load_robot("planar_4cable_bar")
    noise = load_sensor_noise("planar_4cable_bar")
    params = cd.default_params(robot, INERTIAL, 1e-3, sensor_noise=noise)
    rows = 80
    home, theta, readings = _rest_run(robot, rows, np.random.default_rng(5))
    taus = jnp.zeros((rows, robot.n))
    state = cd.filter_init(robot, INERTIAL, params, ro.rigid_state(robot, home))
    _, _, lin = jax.jit(
        lambda s, y: rigid_forward_pass(robot, INERTIAL, params, s, theta, taus, sensors=y)
    )(state, readings)
    step = jax.jit(lambda s, th, y: cd.filter_step(robot, INERTIAL, params, s, th, taus[0], y))
    priors, s = [], state
    for k in range(rows):
        row = SensorReadings(acceleration=readings.acceleration[k], gyroscope=readings.gyroscope[k])
        s = step(s, theta[k], row)[0]
        priors.append((s.mean, s.covariance))
    means = np.stack([np.asarray(m) for m, _ in priors])
    covs = np.stack([np.asarray(c) for _, c in priors])
    # two programs (vmapped recomputation, stepped filter): achieved 3.3e-16 / 2.4e-16 relative
    scale = np.abs(means).max()
    np.testing.assert_allclose(lin.predicted_mean, means, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(lin.predicted_cov, covs, rtol=0, atol=1e-12 * np.abs(covs).max())
    smooth = jax.jit(
        lambda s, y, lag: cd.smoother_run(robot, INERTIAL, params, s, theta, taus, sensors=y,
                                          lag=lag),
        static_argnums=2,
    )  # fmt: skip
    fixed, lagged = smooth(state, readings, None), smooth(state, readings, 20)
    filtered = np.asarray(fixed.filtered.means)

    def rms(m):  # velocity (vx, vy) and wz at rest: the errors themselves
        m = np.asarray(m)
        return np.sqrt(np.mean(m[:, :2] ** 2)), np.sqrt(np.mean(m[:, 2] ** 2))

    f, i, l = rms(filtered), rms(fixed.means), rms(lagged.means)
    # achieved (m/s, rad/s): filter 1.31e-3, 5.5e-3; fixed interval 0.80e-3, 2.0e-3 (0.61x,
    # 0.36x); lag 20 rows 0.95e-3, 4.6e-3 (0.73x, 0.83x)
    assert i[0] < 0.7 * f[0] and i[1] < 0.45 * f[1], (f, i)
    assert l[0] < 0.85 * f[0] and l[1] < 0.93 * f[1], (f, l)
    assert bool(jnp.all(jnp.isfinite(fixed.tensions))) and fixed.tensions.shape == (rows, robot.n)
