"""The ``exit-points`` and ``attachments`` augmentations: corrections to every exit point
(point masses and rigid platforms) and every attachment point (rigid platforms), ``l0``
following the moved points (the encoders were zeroed at home).

References: the model robot built here by hand with NumPy (moved points, ``l0`` from the
change of the home lengths, not :func:`jaxcdpr.platforms.rezeroed`); central differences of
the prediction; ``jax.jacfwd`` of the Gauss-Newton forward kinematics for the start's
sensitivity; the library simulator's truth on a robot whose geometry differs from the
observer's model.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr as cd
from jaxcdpr import platforms as pf
from jaxcdpr import rigid_observer as ro
from jaxcdpr.augmentations import (
    ATTACHMENT_PRIOR_RATIO,
    EXIT_POINT_PRIOR_RATIO,
    augmentation_names,
    augmentation_size,
    augmentation_variances,
    augmented_model,
)
from jaxcdpr.cli import main
from jaxcdpr.log_writers import write_log
from jaxcdpr.measurements import SensorReadings
from jaxcdpr.model import transition
from jaxcdpr.motion import plan_motion
from jaxcdpr.options import ObserverOptions, options_for
from jaxcdpr.plot_panels import extra_families
from jaxcdpr.robot_files import load_robot, load_sensor_noise
from jaxcdpr.simulation import measure_sensors, simulate

DT = 1e-3
BOTH = "cable-length,exit-points,attachments"


def _home_lengths(exit_points, attachments, home, angle):
    """Planar cable lengths at the home pose, NumPy: ``||a_i - p - R(phi) b_i||``."""
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    return np.linalg.norm(exit_points - home - attachments @ rot.T, axis=-1)


def _bar_by_hand(robot, a):
    """The planar bar's model robot for ``a = [dl0 (4); da (8); db (8)]``, written here."""
    n, d = robot.n, robot.d
    dl0, da, db = a[:n], a[n : n + n * d].reshape(n, d), a[n + n * d :].reshape(n, d)
    ex, at = np.asarray(robot.exit_points), np.asarray(robot.attachments)
    home, angle = np.asarray(robot.home), float(robot.home_orientation)
    old = _home_lengths(ex, at, home, angle)
    new = _home_lengths(ex + da, at + db, home, angle)
    return dataclasses.replace(
        robot,
        exit_points=jnp.asarray(ex + da),
        attachments=jnp.asarray(at + db),
        l0=jnp.asarray(np.asarray(robot.l0) + dl0 - old + new),
    )


def _bar_state(robot, opts):
    """A turned, moving bar and non-zero corrections: ``(x, a)``."""
    pose = pf.rest_pose(robot).at[1].add(0.05).at[2].add(0.1)
    base = ro.rigid_state(robot, pose, jnp.asarray([0.05, -0.1, 0.4]))
    rng = np.random.default_rng(0)
    a = np.concatenate([1e-3 * rng.standard_normal(4), 4e-3 * rng.standard_normal(16)])
    assert a.shape == (ro.mean_size(robot, opts) - ro.mean_size(robot),)
    return jnp.concatenate([base, jnp.asarray(a)]), a


def test_names_sizes_and_priors():
    """``n d`` entries each, named cable by cable, prior sd a fraction of the robot's size
    (exit points) and of the platform's span (attachments), random walk over 100 s."""
    robot = load_robot("planar_4cable_bar")
    assert augmentation_size(robot, "exit-points,attachments") == 16
    names = augmentation_names(robot, "attachments,exit-points")  # canonical order
    assert names[:3] == ("da_1_x", "da_1_y", "da_2_x") and names[8:10] == ("db_1_x", "db_1_y")
    q, p0 = augmentation_variances(robot, "exit-points,attachments", DT)
    size = np.sqrt(np.mean(np.sum((np.asarray(robot.exit_points) - [1.0, 1.0]) ** 2, -1)))
    span = np.sqrt(np.mean(np.sum(np.asarray(robot.attachments) ** 2, -1)))
    np.testing.assert_allclose(p0[:8], (EXIT_POINT_PRIOR_RATIO * size) ** 2, rtol=1e-12)
    np.testing.assert_allclose(p0[8:], (ATTACHMENT_PRIOR_RATIO * span) ** 2, rtol=1e-12)
    np.testing.assert_allclose(q, p0 * DT / 100.0, rtol=1e-12)
    # jaxcdpr plot draws each kind in one panel
    assert extra_families(["dl0_1", "da_1_x", "da_4_y", "db_2_x"]) == {
        "dl0": ["dl0_1"], "da": ["da_1_x", "da_4_y"], "db": ["db_2_x"]}  # fmt: skip


def test_rigid_prediction_is_the_model_with_the_points_moved():
    """Planar bar, ``cable-length,exit-points,attachments``: the augmented prediction equals
    the plain prediction of the model robot built here (points moved, ``l0`` following the
    home lengths plus the offsets), the entries carried unchanged."""
    robot = load_robot("planar_4cable_bar")
    opts, plain = options_for("EKF-P", augment=BOTH), options_for("EKF-P")
    params, base = cd.default_params(robot, opts, DT), cd.default_params(robot, plain, DT)
    x, a = _bar_state(robot, opts)
    tau = -robot.winch_radius * 20.0
    # the means and tensions only (F's jacfwd is dead code: compiled away)
    mean, tensions = jax.jit(lambda x: ro.rigid_transition(robot, opts, params, x, tau)[::2])(x)
    model = _bar_by_hand(robot, a)
    k = ro.mean_size(robot)
    ref, ref_t = jax.jit(lambda x: ro.rigid_transition(model, plain, base, x, tau)[::2])(x[:k])
    np.testing.assert_allclose(mean[:k], ref, rtol=1e-11, atol=1e-13)  # achieved 2e-16 rel
    np.testing.assert_allclose(tensions, ref_t, rtol=1e-9)  # achieved 1e-13
    np.testing.assert_array_equal(mean[k:], a)


def test_point_mass_prediction_is_the_model_with_the_exit_points_moved():
    """``planar_3cable`` (point mass), ``exit-points``: the augmented transition equals the
    plain one on the robot with moved exit points and ``l0 + ||home - a'|| - ||home - a||``;
    its Jacobian's correction columns match central differences."""
    robot = load_robot("planar_3cable")
    opts, plain = options_for("EKF-P", augment="exit-points"), options_for("EKF-P")
    params, base = cd.default_params(robot, opts, DT), cd.default_params(robot, plain, DT)
    da = 3e-3 * np.random.default_rng(1).standard_normal((robot.n, robot.d))
    ex, home = np.asarray(robot.exit_points), np.asarray(robot.home)
    l0 = np.asarray(robot.l0) - np.linalg.norm(home - ex, axis=-1)
    moved_l0 = l0 + np.linalg.norm(home - ex - da, axis=-1)
    model = dataclasses.replace(robot, exit_points=jnp.asarray(ex + da), l0=jnp.asarray(moved_l0))
    x0 = cd.rest_state(robot, robot.home + jnp.asarray([0.05, -0.03]))
    x0 = x0.at[: robot.d].set(jnp.asarray([0.1, -0.2]))
    x = jnp.concatenate([x0, jnp.asarray(da.reshape(-1))])
    tau = -robot.winch_radius * 15.0
    step = jax.jit(lambda x: transition(robot, opts, params, x, tau))
    out, ref = step(x), jax.jit(lambda x: transition(model, plain, base, x, tau))(x0)
    k = x0.shape[0]
    np.testing.assert_allclose(out.mean[:k], ref.mean, rtol=1e-11, atol=1e-13)  # 1e-16
    np.testing.assert_allclose(out.tensions, ref.tensions, rtol=1e-9)  # achieved 1e-13
    h = 1e-7
    cols = np.stack([(step(x.at[j].add(h)).mean - step(x.at[j].add(-h)).mean) / (2 * h)
                     for j in range(k, x.shape[0])], axis=1)  # fmt: skip
    np.testing.assert_allclose(cols[k:], np.eye(x.shape[0] - k), atol=1e-8)  # carried: 3e-12
    # the velocities' rows: dt dqdd/da, the Jacobian's constant columns
    ref_cols = DT * np.asarray(out.jacobian.accel_jacobian)[:, k:]
    assert np.max(np.abs(ref_cols)) > 1e-3 * DT  # the accelerations feel the exit points
    scale = np.max(np.abs(ref_cols), axis=0, keepdims=True)
    assert np.max(np.abs(cols[: k // 2] - ref_cols) / scale) < 1e-5  # achieved 1e-9
    assert np.all(cols[k // 2 : k] == 0.0)


@pytest.mark.slow  # ~6.5 s CPU: F's jacfwd and a vmapped prediction on the augmented bar
def test_rigid_jacobian_matches_central_differences_on_the_new_columns():
    """``F`` (jacfwd in tangent coordinates) against central differences through the
    retraction, on the planar bar with ``cable-length,exit-points,attachments``: every
    column, the corrections' included."""
    robot = load_robot("planar_4cable_bar")
    opts = options_for("EKF-P", augment=BOTH)
    params = cd.default_params(robot, opts, DT)
    x, _ = _bar_state(robot, opts)
    tau = -robot.winch_radius * 20.0
    mean, F, _ = jax.jit(lambda x: ro.rigid_transition(robot, opts, params, x, tau))(x)
    nt, base = ro.tangent_size(robot, opts), ro.tangent_size(robot)

    @jax.jit
    @jax.vmap
    def moved(delta):
        nxt = ro.rigid_transition(robot, opts, params, ro.retract(robot, x, delta), tau)[0]
        return ro.state_difference(robot, nxt, mean)

    h, eye = 1e-6, np.eye(nt)
    fd = np.asarray((moved(jnp.asarray(h * eye)) - moved(jnp.asarray(-h * eye))).T / (2 * h))
    F = np.asarray(F)
    scale = np.max(np.abs(F), axis=1, keepdims=True)
    assert np.max(np.abs(F - fd) / scale) < 1e-7  # achieved 5e-10
    assert np.max(np.abs(F[:3, base + 4 :])) > 1e-4  # the twist feels the moved points


def test_start_covariance_is_diagonal_and_forward_kinematics_ignores_the_corrections():
    """``P0``'s correction block is the prior's diagonal, uncorrelated with the pose: ``l0``
    follows the corrections, so the forward kinematics of the rest pose's readings on the
    corrected model locates the rest pose whatever the corrections (``jax.jacfwd`` of the
    Gauss-Newton solve: zero), unlike ``cable-length``'s."""
    robot = load_robot("spatial_8cable_rigid")
    opts = ObserverOptions(augment="exit-points,attachments")
    P0 = np.asarray(ro.rigid_initial_covariance(robot, opts))
    k = ro.tangent_size(robot)
    prior = np.asarray(augmentation_variances(robot, opts.augment, 1.0)[1])
    np.testing.assert_array_equal(P0[k:, k:], np.diag(prior))
    np.testing.assert_array_equal(P0[:k, k:], 0.0)
    home = pf.rest_pose(robot)
    theta = pf.pose_inverse_kinematics(robot, home)

    def located(e):
        model = augmented_model(robot, opts.augment, e, jnp.zeros(robot.n))[0]
        pose = pf.pose_forward_kinematics(model, theta, home, iterations=30).pose
        return pf.pose_error(robot, pose, home)

    J = np.asarray(jax.jit(jax.jacfwd(located))(jnp.zeros(2 * robot.n * robot.d)))
    assert np.max(np.abs(J)) < 1e-9  # achieved 2e-14 (rad or m per m)


def test_attachments_on_a_point_mass_is_refused():
    """A point-mass robot has no attachment points: ValueError naming the part."""
    robot = load_robot("planar_3cable")
    opts = options_for("EKF-P", augment="attachments")
    with pytest.raises(ValueError, match="'attachments' needs a rigid platform"):
        cd.default_params(robot, opts, DT)
    with pytest.raises(ValueError, match="'attachments' needs a rigid platform"):
        augmentation_names(robot, "attachments")


def _recovery(robot, truth, augment, seed):
    """EKF-P with the tracker and ``augment`` on the nominal ``robot`` over the truth's log:
    the final corrections and their sd."""
    noise = load_sensor_noise("planar_4cable_bar")
    plan = plan_motion(truth, None, jnp.asarray([1.12, 1.05]), 0.8, DT,
                       angle=np.radians(15.0), hold=0.1)  # fmt: skip
    res = jax.jit(lambda r, p: simulate(r, p, DT))(truth, plan)
    sens = measure_sensors(jax.random.PRNGKey(seed), res, noise, DT, position_rate=100.0)
    tracker = ("position", "orientation")
    opts = options_for("EKF-P", sensors=tracker, augment=augment)
    params = cd.default_params(robot, opts, DT, sensor_noise=noise)
    start = pf.pose_forward_kinematics(robot, res.theta_measured[0], pf.rest_pose(robot)).pose
    state = cd.filter_init(robot, opts, params, ro.rigid_state(robot, start))
    readings = SensorReadings(**{s: sens[s] for s in tracker})
    run = jax.jit(cd.filter_run, static_argnums=1)(
        robot, opts, params, state, res.theta_measured, res.tau, sensors=readings
    )[1]
    size = robot.n * robot.d
    return np.asarray(run.means[-1, -size:]), np.sqrt(np.asarray(run.variances[-1, -size:])), res


def _length_error(robot, truth, augment, e, poses):
    """RMS over ``poses`` of the cable-length error (m) the corrected model makes at them:
    ``r (theta_model(p) - theta_true(p))``, what the encoders see of the geometry."""
    model = augmented_model(robot, augment, jnp.asarray(e), jnp.zeros(robot.n))[0]

    def error(p):
        return pf.pose_inverse_kinematics(model, p) - pf.pose_inverse_kinematics(truth, p)

    return float(np.sqrt(np.mean(np.square(jax.vmap(error)(poses) * robot.winch_radius))))


@pytest.mark.slow  # ~50 s loaded: two simulated logs and two augmented filters on the bar
@pytest.mark.parametrize("field, augment", [("exit_points", "exit-points"),
                                            ("attachments", "attachments")])  # fmt: skip
def test_geometry_corrections_move_toward_the_truth(field, augment):
    """The planar bar whose exit points (attachments) are 4 mm off the observer's model per
    axis (``l0`` following, the encoders zeroed at home), 0.9 s moving and turning with the
    pose tracker: every estimated correction within 3 sd of the truth, their sd below the
    prior's, and the cable-length error the corrected model makes along the true motion 3
    times smaller than the uncorrected one's. (One 0.9 s motion does not identify each point:
    the distance to the true corrections stays near its start for the exit points, 0.7 of it
    for the attachments; what the lengths along it see is learnt.)"""
    robot = load_robot("planar_4cable_bar")
    true = 4e-3 * np.random.default_rng(7).choice([-1.0, 1.0], size=(robot.n, robot.d))
    moved = dataclasses.replace(robot, **{field: getattr(robot, field) + jnp.asarray(true)})
    truth = pf.rezeroed(robot, moved)
    final, sd, res = _recovery(robot, truth, augment, seed=3)
    true = true.reshape(-1)
    assert np.all(np.abs(final - true) < 3 * sd), (final - true) / sd  # achieved 1.5 sd
    prior = np.sqrt(augmentation_variances(robot, augment, DT)[1])
    assert np.all(sd < 0.9 * prior), sd / prior  # achieved 0.5-0.8 (exit), 0.2-0.6
    poses = res.q[:, : robot.pose_size]
    before = _length_error(robot, truth, augment, np.zeros_like(true), poses)
    after = _length_error(robot, truth, augment, final, poses)
    assert after < before / 3, (before, after)  # achieved 0.22 -> 0.034, 0.70 -> 0.13 mm


def test_estimate_cli_writes_the_exit_point_columns(tmp_path, capsys):
    """``estimate --estimate exit-points`` on a point mass (``planar_3cable``): the corrections
    ``da_i_x, da_i_y`` and their sd as the last columns, in state order, finite, sd > 0."""
    name = "planar_3cable"
    robot = load_robot(name)
    theta = np.asarray(cd.rest_state(robot, robot.home)[-robot.n :])
    log, out = tmp_path / "L.csv", tmp_path / "E.csv"
    write_log(log, robot, np.arange(10) * DT, np.tile(theta, (10, 1)), np.zeros((10, robot.n)))
    argv = ["estimate", "--robot", name, "--log", str(log), "--out", str(out),
            "--estimate", "exit-points", "--no-plausibility-check"]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    lines = out.read_text().splitlines()
    names = [f"da_{i}_{a}" for i in range(1, robot.n + 1) for a in "xy"]
    assert lines[0].split(",")[-2 * len(names) :] == [*names, *(f"sd_{n}" for n in names)]
    last = np.asarray(lines[-1].split(",")[-2 * len(names) :], float)
    assert np.all(np.isfinite(last)) and np.all(last[len(names) :] > 0)


@pytest.mark.slow  # ~6.5 s CPU: the rigid observer's compile with 16 corrections
def test_estimate_cli_writes_the_geometry_columns_on_a_platform(tmp_path, capsys):
    """``estimate --estimate exit-points,attachments`` on the planar bar: the corrections and
    their sd as the last columns, in state order."""
    name = "planar_4cable_bar"
    robot = load_robot(name)
    theta = np.asarray(pf.pose_inverse_kinematics(robot, pf.rest_pose(robot)))
    log, out = tmp_path / "L.csv", tmp_path / "E.csv"
    write_log(log, robot, np.arange(10) * DT, np.tile(theta, (10, 1)), np.zeros((10, robot.n)))
    argv = ["estimate", "--robot", name, "--log", str(log), "--out", str(out),
            "--estimate", "attachments,exit-points", "--no-plausibility-check"]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    header = out.read_text().splitlines()[0].split(",")
    names = [f"{p}_{i}_{a}" for p in ("da", "db") for i in range(1, 5) for a in "xy"]
    assert header[-2 * len(names) :] == [*names, *(f"sd_{n}" for n in names)]
    last = np.asarray(out.read_text().splitlines()[-1].split(",")[-2 * len(names) :], float)
    assert np.all(np.isfinite(last)) and np.all(last[len(names) :] > 0)


def test_estimate_cli_refuses_attachments_on_a_point_mass(tmp_path, capsys):
    """``--estimate attachments`` on a point-mass robot: exit 2 naming the flag and why,
    nothing written."""
    robot = load_robot("planar_3cable")
    log, out = tmp_path / "L.csv", tmp_path / "E.csv"
    theta = np.asarray(cd.rest_state(robot, robot.home)[-robot.n :])
    write_log(log, robot, np.arange(5) * DT, np.tile(theta, (5, 1)), np.zeros((5, robot.n)))
    argv = ["estimate", "--robot", "planar_3cable", "--log", str(log), "--out", str(out),
            "--estimate", "exit-points,attachments"]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "--estimate attachments" in err and "point-mass" in err and "planar_3cable" in err
    assert not out.exists()
