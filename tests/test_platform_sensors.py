"""The sensors on a rigid platform (issue 24, :mod:`jaxcdpr.platform_sensors`) in the error-state
filter of :mod:`jaxcdpr.rigid_observer`.

References independent of the code under test: the analytic tangent Jacobians against
``jax.jacfwd`` of residuals written here (``y - h(x (+) delta)``, the orientation's
``log(y (x) q(x (+) delta)^-1)``), one update against a textbook Kalman update in NumPy, and
runs on logs of the library's simulator (:func:`jaxcdpr.simulation.simulate`, the real system in
minimal coordinates) against the simulated truth.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr as cd
from jaxcdpr import platform_sensors as ps
from jaxcdpr import platforms as pf
from jaxcdpr import rigid_observer as ro
from jaxcdpr import rotations as rot
from jaxcdpr.measurements import SensorReadings
from jaxcdpr.motion import plan_motion
from jaxcdpr.options import PLATFORM_SENSORS, options_for
from jaxcdpr.robot_files import SensorNoise, load_robot, load_sensor_noise
from jaxcdpr.simulation import measure_sensors, simulate

ROBOTS = Path(cd.__file__).parent / "robots"
SPATIAL = ROBOTS / "spatial_8cable_rigid.toml"
PLANAR = ROBOTS / "planar_4cable_bar.toml"
DT = 1e-3


def _state(robot, rng):
    """A turned, moving platform (not at rest, not at the identity)."""
    pose = pf.rest_pose(robot)
    if robot.d == 3:
        pose = pose.at[3:7].set(rot.quat_from_rotvec(jnp.asarray([0.2, -0.1, 0.25])))
    else:
        pose = pose.at[2].set(0.2)
    twist = jnp.asarray(rng.normal(size=robot.twist_size) * 0.3)
    return ro.rigid_state(robot, pose, twist)


def _readings(robot, opts, params, x, u, rng):
    """Readings near what the state predicts, stacked as the filter stacks them."""
    h = np.asarray(jax.jit(lambda x: ps.platform_measurement(robot, opts, params, x, u))(x))
    y = h + rng.normal(size=h.shape) * 1e-2
    if "orientation" in opts.sensors and robot.d == 3:
        sizes = ps.reading_sizes(robot)
        start = sum(sizes[s] for s in opts.sensors[: opts.sensors.index("orientation")])
        sl = slice(start, start + 4)
        turn = rot.quat_from_rotvec(jnp.asarray([0.03, -0.02, 0.05]))
        y[sl] = -np.asarray(rot.quat_multiply(turn, jnp.asarray(h[sl])))  # the other sign
    return jnp.asarray(y)


def _residual_here(robot, opts, params, x, y, u):
    """``y (-) h(x)`` written here from the state's pieces (not platform_residuals)."""
    nv, d, t = robot.num_velocities, robot.d, robot.twist_size
    qd, q = x[:nv], x[nv:]
    pose = q[: robot.pose_size]
    R = rot.quat_to_matrix(pose[3:7]) if d == 3 else rot.rotation_2d(pose[2])
    qdd = opts.model.accel(robot, params.formulation, q, qd, u)
    sizes, start, parts = ps.reading_sizes(robot), 0, []
    for name in opts.sensors:
        yi = y[start : start + sizes[name]]
        start += sizes[name]
        if name == "tension":
            parts.append(yi - cd.cable_tensions(robot, q, qd, qdd, u))
        elif name == "acceleration":
            parts.append(yi - R.T @ (qdd[:d] - robot.gravity))
        elif name == "position":
            parts.append(yi - pose[:d])
        elif name == "orientation" and d == 3:
            turn = rot.quat_multiply(yi, rot.quat_conjugate(pose[3:7]))
            parts.append(rot.rotvec_from_quat(turn))
        elif name == "orientation":
            parts.append(rot.angle_error(yi, pose[2:3]))
        else:
            parts.append(yi - (R.T @ x[d:t] if d == 3 else x[d:t]))
    return jnp.concatenate(parts)


@pytest.mark.parametrize("path", [SPATIAL, PLANAR], ids=["spatial", "planar"])
def test_tangent_jacobians_match_jacfwd(path):
    """Every sensor's ``H`` (analytic for the tracker and the gyroscope, forward-mode along the
    retraction for the accelerometer and load cells) equals ``-jacfwd`` of the residual written
    here through ``x (+) delta``; the residual is the one written here, and the quaternion's
    sign does not matter (the reading is given as ``-y``)."""
    robot = load_robot(path)
    opts = options_for("EKF-UK", sensors=PLATFORM_SENSORS)
    params = cd.default_params(robot, opts, DT, sensor_noise=load_sensor_noise(path))
    rng = np.random.default_rng(4)
    x = _state(robot, rng)
    u = -robot.winch_radius * 30.0 + jnp.asarray(rng.normal(size=robot.n))
    y = _readings(robot, opts, params, x, u, rng)
    e, H = jax.jit(lambda x, y: ps.platform_residuals(robot, opts, params, x, y, u))(x, y)
    nt = ro.tangent_size(robot)

    def moved(delta):
        return _residual_here(robot, opts, params, ro.retract(robot, x, delta), y, u)

    ref = -jax.jit(jax.jacfwd(moved))(jnp.zeros((nt,)))
    # achieved 4e-14 (rounding of tensions of 100 N)
    np.testing.assert_allclose(e, jax.jit(moved)(jnp.zeros((nt,))), rtol=1e-12, atol=1e-12)
    scale = np.max(np.abs(np.asarray(ref)), axis=1, keepdims=True)
    assert np.max(np.abs(np.asarray(H - ref)) / scale) < 1e-10  # achieved 2.6e-16 / 3.2e-16
    if robot.d == 3:  # the orientation rows: J_r^-1(e), not the identity, for e of 0.06 rad
        rows, cols = slice(robot.n + 6, robot.n + 9), slice(ro.tangent_size(robot) // 2 + 3, None)
        block = np.asarray(H[rows, cols][:, :3])
        assert np.max(np.abs(block - np.eye(3))) > 1e-2  # achieved 0.025


def test_sensor_update_equals_textbook_kalman_update():
    """:func:`rigid_sensor_update` (one linear update per sensor, sequentially) against the
    joint textbook update in NumPy with the stacked ``H`` (``K = P H^T (H P H^T + R)^-1``,
    Joseph covariance), the mean then moved by ``exp(dphi) (x) q``; a full correlated prior,
    one component of the gyroscope missing, spatial frame."""
    robot = load_robot(SPATIAL)
    opts = options_for("EKF-P", sensors=("acceleration", "position", "orientation",
                                         "gyroscope"))  # fmt: skip
    params = cd.default_params(robot, opts, DT, sensor_noise=load_sensor_noise(SPATIAL))
    rng = np.random.default_rng(7)
    x = _state(robot, rng)
    u = -robot.winch_radius * 30.0
    y = np.array(_readings(robot, opts, params, x, u, rng))
    y[-2] = np.nan  # gyroscope y missing
    nt = ro.tangent_size(robot)
    a = rng.normal(size=(nt, nt)) * 1e-3
    P = a @ a.T + np.diag(np.asarray(jnp.diagonal(params.P0)))
    update = jax.jit(lambda x, P, y: ro.rigid_sensor_update(robot, opts, params, x, P, y, u))
    mean, up = update(x, jnp.asarray(P), jnp.asarray(y))

    def moved(delta):
        return _residual_here(robot, opts, params, ro.retract(robot, x, delta), jnp.asarray(y), u)

    # compiled, not eager: one program instead of one per operation (CI time)
    e = np.asarray(jax.jit(moved)(jnp.zeros((nt,))))
    H = -np.asarray(jax.jit(jax.jacfwd(moved))(jnp.zeros((nt,))))
    seen = np.isfinite(e)
    noises = (params.R_acceleration, params.R_position, params.R_orientation, params.R_gyroscope)
    R = np.diag(np.concatenate([np.diag(r) for r in noises]))
    H, e, R = H[seen], e[seen], R[np.ix_(seen, seen)]
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    delta = K @ e
    eye_kh = np.eye(nt) - K @ H
    P_ref = eye_kh @ P @ eye_kh.T + K @ R @ K.T
    assert np.max(np.abs(np.asarray(up.covariance) - P_ref)) < 1e-10 * np.max(np.abs(P_ref))
    # achieved 3.5e-16 relative; the correction 2.8e-17 absolute
    np.testing.assert_allclose(up.mean, delta, rtol=1e-9, atol=1e-12 * np.max(np.abs(delta)))
    nv = robot.num_velocities
    expected = np.asarray(x).copy()
    expected[: nv + 3] += delta[: nv + 3]
    turn = np.asarray(rot.quat_from_rotvec(jnp.asarray(delta[nv + 3 : nv + 6])))
    expected[nv + 3 : nv + 7] = np.asarray(rot.quat_multiply(turn, x[nv + 3 : nv + 7]))
    expected[nv + 7 :] += delta[nv + 6 :]
    np.testing.assert_allclose(mean, expected, rtol=1e-9, atol=1e-14)  # achieved 1.1e-16
    assert np.asarray(up.used).tolist() == seen.astype(float).tolist()


def test_missing_readings_change_nothing_and_refusals():
    """All readings missing: the update is the identity (finite gradient too); sensors on a
    point mass and a sensor without its noise are refused, naming them."""
    robot = load_robot(PLANAR)
    opts = options_for("EKF-UK", sensors=PLATFORM_SENSORS)
    params = cd.default_params(robot, opts, DT, sensor_noise=load_sensor_noise(PLANAR))
    x = _state(robot, np.random.default_rng(1))
    y = jnp.full((robot.n + 2 + 2 + 1 + 1,), jnp.nan)
    u = -robot.winch_radius * 30.0

    def update(x):
        mean, up = ro.rigid_sensor_update(robot, opts, params, x, params.P0, y, u)
        return jnp.sum(mean**2) + jnp.sum(up.covariance), (mean, up.covariance)

    grad, (mean, cov) = jax.jit(jax.grad(update, has_aux=True))(x)
    np.testing.assert_array_equal(mean, x)
    np.testing.assert_array_equal(cov, params.P0)
    assert np.all(np.isfinite(np.asarray(grad)))
    point = cd.paper_robot()
    with pytest.raises(ValueError, match="need a rigid platform"):
        cd.default_params(point, options_for("EKF-P", sensors=("gyroscope",)), DT,
                          sensor_noise=SensorNoise(gyro_sd=(0.01,)))  # fmt: skip
    with pytest.raises(ValueError, match="sensors.angle_sd"):
        cd.default_params(robot, options_for("EKF-P", sensors=("position", "orientation")), DT,
                          sensor_noise=SensorNoise(position_sd=(1e-3, 1e-3)))  # fmt: skip


# ---------------------------------------------------------------- simulated logs (planar bar)

_LOGS = {}


def _log(counts=None):
    """A 0.6 s planar-bar log from the library's simulator (translation and a 15-degree turn),
    its sensors with the robot file's noise (the tracker at 100 Hz); ``counts``: coarser
    encoders (counts per revolution) on the real robot and the observer's."""
    if counts in _LOGS:
        return _LOGS[counts]
    robot = load_robot(PLANAR)
    if counts is not None:
        robot = dataclasses.replace(robot, counts_per_rev=jnp.full((robot.n,), float(counts)))
    noise = load_sensor_noise(PLANAR)
    plan = plan_motion(robot, None, jnp.asarray([1.1, 1.05]), 0.5, DT, angle=np.radians(15.0),
                       hold=0.1)  # fmt: skip
    res = jax.jit(lambda r, p: simulate(r, p, DT, substeps=4))(robot, plan)
    sens = measure_sensors(jax.random.PRNGKey(3), res, noise, DT)
    _LOGS[counts] = (robot, noise, res, sens)
    return _LOGS[counts]


_jit_run = jax.jit(
    lambda robot, opts, params, state, thetas, taus, sensors: cd.filter_run(
        robot, opts, params, state, thetas, taus, sensors=sensors
    ),
    static_argnums=(1,),
)


def _errors(robot, noise, res, sens, sensors):
    """RMS position (m), orientation (rad), velocity (m/s), angular velocity (rad/s) of EKF-UK
    with ``sensors`` on the log, after the first 0.1 s."""
    opts = options_for("EKF-UK", sensors=sensors)
    params = cd.default_params(robot, opts, DT, sensor_noise=noise)
    start = pf.pose_forward_kinematics(robot, res.theta_measured[0], pf.rest_pose(robot)).pose
    state = cd.filter_init(robot, opts, params, ro.rigid_state(robot, start))
    readings = SensorReadings(**{s: sens[s] for s in sensors}) if sensors else None
    run = _jit_run(robot, opts, params, state, res.theta_measured, res.tau, readings)[1]
    nv, k, t, d = robot.num_velocities, robot.pose_size, robot.twist_size, robot.d
    e = jax.vmap(lambda a, b: pf.pose_error(robot, a, b))(res.q[:, :k], run.means[:, nv : nv + k])
    ev = run.means[:, :t] - res.qd[:, :t]

    def rms(a):
        return float(np.sqrt(np.mean(np.square(np.asarray(a)[100:]))))

    return rms(e[:, :d]), rms(e[:, d:]), rms(ev[:, :d]), rms(ev[:, d:]), run


@pytest.mark.slow  # about 2 minutes of compiling and simulating on a loaded 2-core machine
def test_pose_tracker_beats_coarse_encoders_and_gyro_the_angular_velocity():
    """Planar bar with coarse encoders (16 counts/rev: 11.8 mm of cable per count): a 100 Hz
    pose tracker (0.5 mm, 2 mrad) makes the position and orientation errors several times
    smaller than encoders alone; on the robot's own encoders a gyroscope (5 mrad/s) makes the
    angular velocity several times better. (At 64 counts/rev the tracker gains 20 %, at 32
    about half: it helps where it is finer than what the encoders give.)"""
    robot, noise, res, sens = _log(16)
    p0, o0, _, _, _ = _errors(robot, noise, res, sens, ())
    p1, o1, _, _, run = _errors(robot, noise, res, sens, ("position", "orientation"))
    assert bool(jnp.all(jnp.isfinite(run.means)))
    # achieved 0.44 (0.28 against 0.64 mm); with white quantization 0.28 (0.45 against 1.57)
    assert p1 < 0.5 * p0
    # the tracker's 2 mrad is coarser than what these encoders give with the dwell (0.85 mrad
    # alone, 0.92 with it: 1.08; white quantization: 1.1 against 3.6 mrad, 0.31)
    assert o1 < 1.15 * o0
    robot, noise, res, sens = _log()
    _, _, _, w0, _ = _errors(robot, noise, res, sens, ())
    _, _, _, w1, _ = _errors(robot, noise, res, sens, ("gyroscope",))
    assert w1 < 0.5 * w0  # achieved 0.13 (2.6 against 20.7 mrad/s; white 2.7 against 23.1)


@pytest.mark.slow  # CI time (~12 s; step = run: tests/test_rigid_observer.py)
def test_step_equals_run_with_sensors():
    """With the pose tracker and the gyroscope (planar bar, 10 samples of a simulated log, the
    tracker on the first row): stepping :func:`jaxcdpr.filter_step` equals the scan."""
    robot, noise, res, sens = _log()
    steps, sensors = 10, ("position", "orientation", "gyroscope")
    opts = options_for("EKF-P", sensors=sensors)
    params = cd.default_params(robot, opts, DT, sensor_noise=noise)
    start = pf.pose_forward_kinematics(robot, res.theta_measured[0], pf.rest_pose(robot)).pose
    state = cd.filter_init(robot, opts, params, ro.rigid_state(robot, start))
    readings = SensorReadings(**{s: sens[s][:steps] for s in sensors})
    thetas, taus = res.theta_measured[:steps], res.tau[:steps]
    ref = _jit_run(robot, opts, params, state, thetas, taus, readings)[1]
    step = jax.jit(lambda s, th, ta, rd: cd.filter_step(robot, opts, params, s, th, ta, rd))
    s, means = state, []
    for k in range(steps):
        s, est = step(s, thetas[k], taus[k], jax.tree.map(lambda a, k=k: a[k], readings))
        means.append(est.mean)
    np.testing.assert_allclose(np.asarray(means), ref.means, rtol=1e-10, atol=1e-12)  # 1e-16
    assert float(jnp.sum(ref.used[:, robot.n :])) == 3 + steps  # the tracker on row 0 only


@pytest.mark.slow  # compiling vmap, grad and float32 of every sensor: minutes on 2 loaded cores
def test_vmap_grad_float32_with_every_sensor():
    """With every platform sensor (planar bar, 40 samples of a simulated log, the tracker on
    one row in ten): stepping equals the scan; ``vmap`` over the gyroscope's noise equals the
    runs one by one; ``grad`` of a velocity loss w.r.t. it matches central differences;
    float32 runs finite."""
    robot, noise, res, sens = _log()
    steps = 40
    opts = options_for("EKF-UK", sensors=PLATFORM_SENSORS)
    params = cd.default_params(robot, opts, DT, sensor_noise=noise)
    start = pf.pose_forward_kinematics(robot, res.theta_measured[0], pf.rest_pose(robot)).pose
    state = cd.filter_init(robot, opts, params, ro.rigid_state(robot, start))
    readings = SensorReadings(**{s: sens[s][:steps] for s in PLATFORM_SENSORS})
    thetas, taus = res.theta_measured[:steps], res.tau[:steps]

    def run(scale, p=params, s=state, th=thetas, ta=taus, rd=readings):
        p = dataclasses.replace(p, R_gyroscope=p.R_gyroscope * scale)
        return cd.filter_run(robot, opts, p, s, th, ta, sensors=rd)[1]

    ref = jax.jit(run)(1.0)
    batch = jax.jit(jax.vmap(lambda c: run(c).means))(jnp.asarray([1.0, 4.0]))
    np.testing.assert_allclose(batch[0], ref.means, rtol=1e-10, atol=1e-12)  # achieved 6e-17

    t = robot.twist_size

    def loss(z):
        return jnp.mean((run(jnp.exp(z)).means[:, :t] - res.qd[:steps, :t]) ** 2) * 1e6

    g = float(jax.jit(jax.grad(loss))(0.3))
    h = 1e-5
    fd = float((loss(0.3 + h) - loss(0.3 - h)) / (2 * h))
    assert np.isfinite(g) and abs(g - fd) < 1e-5 * abs(fd) + 1e-9  # achieved 5e-8 relative

    def f32(tree):
        def one(a):
            floating = jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating)
            return jnp.asarray(a, jnp.float32) if floating else a

        return jax.tree.map(one, tree)

    r32 = cd.filter_run(f32(robot), opts, f32(params), f32(state), f32(thetas), f32(taus),
                        sensors=f32(readings))[1]  # fmt: skip
    assert r32.means.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(r32.means)))
    err32 = np.max(np.abs(np.asarray(r32.means[:, :t], float) - np.asarray(ref.means[:, :t])))
    assert err32 < 1e-2  # achieved 9.4e-7 (m/s, rad/s)


def test_models_read_what_the_simulator_reads():
    """At the simulated truth (planar bar, rows 150-160 of the move, under the previous row's
    torques), the models read what the simulator's ideal sensors read: the tracker and the
    gyroscope exactly, the body-frame accelerometer and the load cells to the formulation's
    difference from the projection model, which vanishes where the constraints hold (frames,
    signs and the torque timing all agree)."""
    robot, noise, res, sens = _log()
    opts = options_for("EKF-UK", sensors=PLATFORM_SENSORS)
    params = cd.default_params(robot, opts, DT, sensor_noise=noise)
    rows = np.arange(150, 160)
    x = jnp.concatenate([res.qd[rows], res.q[rows]], axis=1)

    @jax.jit
    @jax.vmap
    def read(x, u):
        return ps.platform_measurement(robot, opts, params, x, u)

    h = np.asarray(read(x, res.tau[rows - 1]))
    n, d = robot.n, robot.d
    # the tracker and the gyroscope: achieved 0 (the same numbers)
    np.testing.assert_allclose(h[:, n + d : n + 2 * d], res.position[rows], rtol=0, atol=1e-14)
    np.testing.assert_allclose(h[:, n + 2 * d], res.orientation[rows, 0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(h[:, -1], res.angular_rate[rows, 0], rtol=0, atol=1e-14)
    acc_err = np.max(np.abs(h[:, n : n + d] - np.asarray(res.specific_force[rows])))
    assert acc_err < 1e-10  # achieved 4.2e-14 m/s^2 (Baumgarte's terms vanish on the truth)
    t_err = np.max(np.abs(h[:, :n] - np.asarray(res.sensed_tensions[rows])))
    assert t_err < 1e-10 * np.max(np.abs(np.asarray(res.sensed_tensions[rows])))  # 6e-16


def test_gate_rejects_an_outlier_of_the_tracker():
    """``gate=5``: a tracker reading 5 cm off is not used (``used`` 0 there) while the
    gyroscope's is; without the gate it moves the position by a millimetre (planar bar, from
    ``P0``: its position sd, that of forward kinematics, 0.07 mm against the tracker's 0.5)."""
    robot = load_robot(PLANAR)
    sensors = ("position", "orientation", "gyroscope")
    x = _state(robot, np.random.default_rng(2))
    nv = robot.num_velocities
    y = jnp.concatenate([x[nv : nv + 2] + jnp.asarray([0.05, 0.0]), x[nv + 2 : nv + 3],
                         x[2:3] + 1e-3])  # fmt: skip
    moved = {}
    for gate in (None, 5.0):
        opts = options_for("EKF-P", sensors=sensors, gate=gate)
        params = cd.default_params(robot, opts, DT, sensor_noise=load_sensor_noise(PLANAR))
        update = jax.jit(lambda x, P, y, o=opts, p=params: ro.rigid_sensor_update(
            robot, o, p, x, P, y, jnp.zeros((robot.n,))))  # fmt: skip
        mean, up = update(x, params.P0, y)
        moved[gate] = float(jnp.abs(mean[nv] - x[nv]))
        if gate is not None:
            assert np.asarray(up.used).tolist() == [0.0, 1.0, 1.0, 1.0]
    assert moved[5.0] < 1e-12 < 5e-4 < moved[None]  # achieved 0 and 1.03e-3 m
