"""Augmentations on a rigid platform (issue 24): payload, force and moment, torque-bias,
friction and cable-length in the error-state observer of :mod:`jaxcdpr.rigid_observer`.

References: the model robot built here by hand from the augmented entries (not by
:func:`jaxcdpr.augmentations.augmented_model`); central differences of the prediction through
the retraction; ``jax.jacfwd`` of the pose forward kinematics (Gauss-Newton) for the start's
covariance; the library simulator's truth on a robot whose cables are longer than the
observer's model says.
"""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr as cd
from jaxcdpr import platform_sensors as ps
from jaxcdpr import platforms as pf
from jaxcdpr import rigid_observer as ro
from jaxcdpr.cli import main
from jaxcdpr.log_writers import write_log
from jaxcdpr.measurements import SensorReadings
from jaxcdpr.motion import distribute_tensions, plan_motion
from jaxcdpr.options import ObserverOptions, options_for
from jaxcdpr.robot_files import load_robot, load_sensor_noise
from jaxcdpr.simulation import measure_sensors, simulate

DT = 1e-3
EVERY = "payload,force,torque-bias,friction,cable-length"


def _moving_state(robot, opts):
    """A turned, moving platform with every augmented entry non-zero: ``(x, a)``."""
    pose = pf.rest_pose(robot).at[2].add(0.1)
    base = ro.rigid_state(robot, pose, jnp.asarray([0.05, -0.1, 0.4]))
    n = robot.n
    a = jnp.concatenate([
        jnp.asarray([0.3]),  # payload, kg
        jnp.asarray([1.5, -2.0, 0.4]),  # force x, y (N), moment z (N m)
        0.05 * jnp.arange(1.0, n + 1),  # torque bias, N m
        0.02 * jnp.ones(n), 0.01 * jnp.ones(n),  # Coulomb, viscous corrections
        1e-3 * jnp.asarray([1.0, -2.0, 0.5, 3.0]),  # cable-length offsets, m
    ])  # fmt: skip
    assert a.shape == (ro.mean_size(robot, opts) - ro.mean_size(robot),)
    return jnp.concatenate([base, a]), a


def _by_hand(robot, a, tau):
    """The model robot and torques of the augmented entries ``a`` (``EVERY``), written here."""
    n = robot.n
    model = dataclasses.replace(
        robot,
        mass=robot.mass + a[0],
        external_force=robot.external_force + a[1:3],
        external_moment=a[3:4],
        friction_coulomb=robot.friction_coulomb + a[4 + n : 4 + 2 * n],
        friction_viscous=robot.friction_viscous + a[4 + 2 * n : 4 + 3 * n],
        l0=robot.l0 + a[4 + 3 * n :],
    )
    return model, tau + a[4 : 4 + n]


def test_augmented_prediction_is_the_model_with_the_entries_applied():
    """On the planar bar: the augmented prediction equals the plain prediction of the model
    robot built here (mass, force, moment, friction and ``l0`` changed, torques offset), the
    augmented entries carried unchanged; a moment changes the angular acceleration."""
    robot = load_robot("planar_4cable_bar")
    opts = options_for("EKF-P", augment=EVERY)
    plain = options_for("EKF-P")
    params = cd.default_params(robot, opts, DT)
    base = cd.default_params(robot, plain, DT)
    x, a = _moving_state(robot, opts)
    tau = -robot.winch_radius * 20.0
    mean, F, tensions = jax.jit(lambda x: ro.rigid_transition(robot, opts, params, x, tau))(x)
    model, torque = _by_hand(robot, a, tau)
    k = ro.mean_size(robot)
    ref, _, ref_t = jax.jit(lambda x: ro.rigid_transition(model, plain, base, x, torque))(x[:k])
    np.testing.assert_allclose(mean[:k], ref, rtol=1e-12, atol=1e-15)  # achieved 0
    np.testing.assert_allclose(tensions, ref_t, rtol=1e-12)  # achieved 0
    np.testing.assert_array_equal(mean[k:], a)  # a random walk: carried as it is
    assert F.shape == (ro.tangent_size(robot, opts),) * 2
    # the moment's column moves the angular velocity (planar: twist index 2) by dt / I_eff
    moment_col = ro.tangent_size(robot) + 3
    assert F[2, moment_col] > 0.1 * DT / float(robot.inertia)  # achieved 0.25 dt / I


def test_augmented_jacobians_match_central_differences_and_jacfwd():
    """``F`` (jacfwd in tangent coordinates) against central differences of the prediction
    through the retraction, with every augmentation (planar bar); the model-derived sensors'
    ``H`` (load cells, accelerometer) against ``-jacfwd`` of their residual, including the
    augmented columns."""
    robot = load_robot("planar_4cable_bar")
    noise = load_sensor_noise("planar_4cable_bar")
    opts = options_for("EKF-P", augment=EVERY, sensors=("tension", "acceleration"))
    params = cd.default_params(robot, opts, DT, sensor_noise=noise)
    x, _ = _moving_state(robot, opts)
    tau = -robot.winch_radius * 20.0
    mean, F, _ = jax.jit(lambda x: ro.rigid_transition(robot, opts, params, x, tau))(x)
    nt = ro.tangent_size(robot, opts)

    @jax.jit
    @jax.vmap
    def moved(delta):
        nxt = ro.rigid_transition(robot, opts, params, ro.retract(robot, x, delta), tau)[0]
        return ro.state_difference(robot, nxt, mean)

    h, eye = 1e-6, np.eye(nt)
    fd = (moved(jnp.asarray(h * eye)) - moved(jnp.asarray(-h * eye))).T / (2 * h)
    scale = np.max(np.abs(np.asarray(F)), axis=1, keepdims=True)
    assert np.max(np.abs(np.asarray(F) - np.asarray(fd)) / scale) < 1e-7  # achieved 4e-10

    y = ps.platform_measurement(robot, opts, params, x, tau) + 0.01
    e, H = jax.jit(lambda x: ps.platform_residuals(robot, opts, params, x, y, tau))(x)

    def residual(delta):
        return ps.platform_residuals(robot, opts, params, ro.retract(robot, x, delta), y, tau)[0]

    ref = -jax.jit(jax.jacfwd(residual))(jnp.zeros((nt,)))
    scale = np.max(np.abs(np.asarray(ref)), axis=1, keepdims=True)
    assert np.max(np.abs(np.asarray(H - ref)) / scale) < 1e-10  # achieved 2e-16
    assert np.max(np.abs(np.asarray(H[:, ro.tangent_size(robot) :]))) > 1.0  # a's columns


def test_cable_length_start_covariance_is_the_forward_kinematics_sensitivity():
    """The start's pose / cable-length cross-covariance equals ``(d pose_FK / d l0) P_l0``
    with the derivative by ``jax.jacfwd`` of the Gauss-Newton forward kinematics (spatial
    crossed frame); the pose block grows by ``J P_l0 J^T``."""
    robot = load_robot("spatial_8cable_rigid")
    opts = ObserverOptions(augment="cable-length")
    P0 = np.asarray(ro.rigid_initial_covariance(robot, opts))
    nv, t, k = robot.num_velocities, robot.twist_size, ro.tangent_size(robot)
    prior = np.diagonal(P0)[k:]
    home = pf.rest_pose(robot)
    theta = pf.pose_inverse_kinematics(robot, home)

    def located(dl):
        model = dataclasses.replace(robot, l0=robot.l0 + dl)
        pose = pf.pose_forward_kinematics(model, theta, home, iterations=30).pose
        return pf.pose_error(robot, pose, home)

    J = np.asarray(jax.jit(jax.jacfwd(located))(jnp.zeros(robot.n)))  # (t, n), compiled once
    cross = P0[nv : nv + t, k:]
    np.testing.assert_allclose(cross, J * prior, rtol=1e-9, atol=1e-12 * np.abs(cross).max())
    fk = np.asarray(ro.forward_kinematics_covariance(robot))
    block = fk + (J * prior) @ J.T
    np.testing.assert_allclose(P0[nv : nv + t, nv : nv + t], block, rtol=1e-9,
                               atol=1e-12 * np.abs(block).max())  # fmt: skip
    assert np.all(np.linalg.eigvalsh(P0) > 0)  # a covariance


@pytest.fixture(scope="module")
def longer_cables():
    """The planar bar whose cables are 2 to 4 mm longer than the observer's model says
    (``l0`` off), moving and turning for 0.6 s, with a 100 Hz pose tracker."""
    robot = load_robot("planar_4cable_bar")
    noise = load_sensor_noise("planar_4cable_bar")
    offset = np.array([2e-3, -3e-3, 4e-3, -2.5e-3])
    truth_robot = dataclasses.replace(robot, l0=robot.l0 + offset)
    plan = plan_motion(truth_robot, None, jnp.asarray([1.08, 1.04]), 0.5, DT,
                       angle=np.radians(10.0), hold=0.1)  # fmt: skip
    res = jax.jit(lambda r, p: simulate(r, p, DT))(truth_robot, plan)
    sens = measure_sensors(jax.random.PRNGKey(3), res, noise, DT, position_rate=100.0)
    return robot, noise, offset, res, sens


def test_cable_length_offsets_are_recovered_with_a_pose_tracker(longer_cables):
    """EKF-P with ``augment="cable-length"`` and the tracker on the nominal model: the offsets
    within 0.5 mm of the truth's and within 3 sd; the position better than without it."""
    robot, noise, offset, res, sens = longer_cables
    tracker = ("position", "orientation")
    readings = SensorReadings(**{s: sens[s] for s in tracker})
    start = pf.pose_forward_kinematics(robot, res.theta_measured[0], pf.rest_pose(robot)).pose
    errors = {}
    for augment in ("none", "cable-length"):
        opts = options_for("EKF-P", sensors=tracker, augment=augment)
        params = cd.default_params(robot, opts, DT, sensor_noise=noise)
        state = cd.filter_init(robot, opts, params, ro.rigid_state(robot, start))
        run = jax.jit(cd.filter_run, static_argnums=1, static_argnames=())(
            robot, opts, params, state, res.theta_measured, res.tau, sensors=readings
        )[1]
        nv = robot.num_velocities
        e = np.asarray(res.q[:, :2]) - np.asarray(run.means[:, nv : nv + 2])
        errors[augment] = float(np.sqrt(np.mean(e**2)))
        if augment == "cable-length":
            final, sd = (
                np.asarray(run.means[-1, -robot.n :]),
                np.sqrt(run.variances[-1, -robot.n :]),
            )
    # the model's l0 + a matches the truth's l0: a = offset
    # achieved 0.04 mm (0.35 mm before the offsets' rigid walk, cable_length_walk)
    assert np.max(np.abs(final - offset)) < 5e-4, (final, offset)
    assert np.all(np.abs(final - offset) < 3 * sd), (final - offset, sd)
    assert errors["cable-length"] < 0.5 * errors["none"], errors  # achieved 0.17 / 0.67 mm


def test_estimate_cli_writes_the_augmented_columns_on_a_rigid_platform(tmp_path, capsys):
    """``estimate --estimate force,cable-length`` on a rigid robot: the force, the moment and
    the offsets with their sd as columns and in the JSON's ``final``."""
    name = "spatial_8cable_rigid"
    robot = load_robot(name)
    theta = np.asarray(pf.pose_inverse_kinematics(robot, pf.rest_pose(robot)))
    log, out, report = tmp_path / "L.csv", tmp_path / "E.csv", tmp_path / "E.json"
    write_log(log, robot, np.arange(10) * DT, np.tile(theta, (10, 1)), np.zeros((10, robot.n)))
    argv = ["estimate", "--robot", name, "--log", str(log), "--out", str(out), "--json",
            str(report), "--estimate", "force,cable-length", "--no-plausibility-check"]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    header = out.read_text().splitlines()[0].split(",")
    names = [*(f"force_{a}" for a in "xyz"), *(f"moment_{a}" for a in "xyz"),
             *(f"dl0_{i}" for i in range(1, robot.n + 1))]  # fmt: skip
    assert header[-2 * len(names) :] == [*names, *(f"sd_{n}" for n in names)]
    summary = json.loads(report.read_text())
    assert len(summary["final"]) == len(names) == len(summary["final_sd"])
    assert np.all(np.isfinite(summary["final"])) and np.all(np.asarray(summary["final_sd"]) > 0)


def test_estimator_on_a_rigid_platform_equals_filter_run(longer_cables):
    """:class:`jaxcdpr.Estimator` on the planar bar with the tracker (NaN between its 100 Hz
    samples) and ``cable-length``: sample by sample, the same estimates as the scan of
    :func:`jaxcdpr.filter_run` (two programs: to rounding), tangent-sized variances."""
    robot, noise, _, res, sens = longer_cables
    tracker = ("position", "orientation")
    opts = options_for("EKF-P", sensors=tracker, augment="cable-length")
    params = cd.default_params(robot, opts, DT, sensor_noise=noise)
    start = pf.pose_forward_kinematics(robot, res.theta_measured[0], pf.rest_pose(robot)).pose
    x0 = ro.rigid_state(robot, start)
    rows = 60
    readings = SensorReadings(**{s: sens[s][:rows] for s in tracker})
    state = cd.filter_init(robot, opts, params, x0)
    run = jax.jit(cd.filter_run, static_argnums=1)(
        robot, opts, params, state, res.theta_measured[:rows], res.tau[:rows], sensors=readings
    )[1]
    live = cd.Estimator(robot, opts, params, x0)
    for k in range(rows):
        row = SensorReadings(**{s: np.asarray(sens[s][k]) for s in tracker})
        est = live.update(np.asarray(res.theta_measured[k]), np.asarray(res.tau[k]), row)
        assert est.variance.shape == (ro.tangent_size(robot, opts),)
        np.testing.assert_allclose(est.mean, run.means[k], rtol=1e-10, atol=1e-13)  # 1e-15
        np.testing.assert_allclose(est.variance, run.variances[k], rtol=1e-9)  # achieved 1e-14
        np.testing.assert_allclose(est.tensions, run.tensions[k], rtol=1e-10)
    assert live._step._cache_size() == 1  # one compiled step for tracker rows and the others


def _direction_error_reference(robot):
    """numpy: the linear acceleration variance of the direction errors at rest (the planner's
    Dykstra tensions, ``(sigma_l / L_i)^2 (I - u u^T)`` per cable, ``diag(m, I_w)^-1``) and the
    offsets' per-step walk ``(sigma_l v dt / L_i)^2``, ``v = 0.1 sqrt(g L)``."""
    d, n = robot.d, robot.n
    if d == 3:
        w, x, y, z = np.asarray(robot.home_orientation, float)
        rot = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])  # fmt: skip
    else:
        c, s = np.cos(float(robot.home_orientation)), np.sin(float(robot.home_orientation))
        rot = np.array([[c, -s], [s, c]])
    arms = np.asarray(robot.attachments) @ rot.T
    vec = np.asarray(robot.exit_points) - np.asarray(robot.home) - arms
    lengths = np.linalg.norm(vec, axis=1)
    units = vec / lengths[:, None]
    if d == 3:
        moments = np.cross(arms, units)
        inertia = rot @ np.asarray(robot.inertia) @ rot.T
    else:
        moments = (arms[:, 0] * units[:, 1] - arms[:, 1] * units[:, 0])[:, None]
        inertia = np.asarray(robot.inertia).reshape(1, 1)
    a = np.concatenate([units, moments], axis=1).T
    g = np.linalg.norm(np.asarray(robot.gravity))
    weight = float(robot.mass) * g
    static = np.concatenate(
        [-float(robot.mass) * np.asarray(robot.gravity), np.zeros(a.shape[0] - d)]
    )
    tensions = np.asarray(distribute_tensions(jnp.asarray(a), jnp.asarray(static),
                                              0.5 * weight / n, 10.0 * weight))  # fmt: skip
    size = np.sqrt(
        np.mean(np.sum((np.asarray(robot.home) - np.asarray(robot.exit_points)) ** 2, 1))
    )
    sigma = 0.01 * size
    cov = np.zeros((a.shape[0],) * 2)
    for i in range(n):
        if d == 3:
            sx = np.array([[0, -arms[i, 2], arms[i, 1]], [arms[i, 2], 0, -arms[i, 0]],
                           [-arms[i, 1], arms[i, 0], 0]])  # fmt: skip
        else:
            sx = np.array([[-arms[i, 1], arms[i, 0]]])
        wrench = np.vstack([np.eye(d), sx])
        across = np.eye(d) - np.outer(units[i], units[i])
        cov += (tensions[i] * sigma / lengths[i]) ** 2 * wrench @ across @ wrench.T
    inv = np.linalg.inv(np.block([[float(robot.mass) * np.eye(d), np.zeros((d, len(inertia)))],
                                  [np.zeros((len(inertia), d)), inertia]]))  # fmt: skip
    var = np.diag(inv @ cov @ inv.T)[:d]
    walk = (sigma * 0.1 * np.sqrt(g * size) * DT / lengths) ** 2
    return var, walk


@pytest.mark.parametrize(
    "name", ["planar_4cable_bar", pytest.param("spatial_8cable_rigid", marks=pytest.mark.slow)]
)
def test_cable_length_default_q_is_the_direction_errors_wrench(name):
    """With ``"cable-length"`` on a rigid platform the default ``Q`` gains, on the velocity, the
    variance of the linear acceleration error that a geometry error of the offsets' prior sd
    makes through the cables' directions under the planner's tensions at rest (``2 dt^4`` times
    it on the position), and the offsets walk by ``(sigma_l v dt / L_i)^2`` (a numpy
    re-derivation with the planner's own tension distribution); nothing without it."""
    robot = load_robot(name)
    var, walk = _direction_error_reference(robot)
    nv, d, k = robot.num_velocities, robot.d, ro.tangent_size(robot)
    base = np.asarray(ro.rigid_process_noise(robot, DT))
    for augment in ("none", "force"):  # zero without cable-length: the default of before
        q = np.diagonal(cd.default_params(robot, ObserverOptions(augment=augment), DT).Q)[:k]
        np.testing.assert_array_equal(q, base)  # same program
    params = cd.default_params(robot, ObserverOptions(augment="force,cable-length"), DT)
    q = np.diagonal(np.asarray(params.Q))
    gain = np.zeros(k)
    gain[:d], gain[nv : nv + d] = var * DT**2, 2.0 * var * DT**4
    np.testing.assert_allclose(q[:k], base + gain, rtol=1e-12)  # achieved 4e-16
    np.testing.assert_allclose(q[-robot.n :], walk, rtol=1e-12)  # achieved 2e-16
    force = np.diagonal(cd.default_params(robot, ObserverOptions(augment="force"), DT).Q)[k:]
    np.testing.assert_array_equal(q[k : k + robot.twist_size], force)  # same program
    assert np.count_nonzero(np.asarray(params.Q) - np.diag(q)) == 0  # still diagonal
