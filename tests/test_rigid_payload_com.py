"""An off-centre centre of mass on a rigid platform (``Robot.first_moment``) and the
``"payload-com"`` augmentation (a point payload: mass and position on the platform).

References: the existing centre-of-mass-referenced code path on a robot whose frame is moved
to the true centre of mass (attachments shifted by ``-c``, the inertia by the parallel-axis
theorem, the pose and twist moved), its accelerations mapped back to the frame's origin with
``a_O = a_C - alpha x r - w x (w x r)``; the loaded model robot built here by hand; central
differences of the prediction through the retraction; the simulator's truth.
"""

from __future__ import annotations

import dataclasses
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr as cd
from jaxcdpr import formulations as fm
from jaxcdpr import platforms as pf
from jaxcdpr import rigid_observer as ro
from jaxcdpr import rotations as rot
from jaxcdpr.augmentations import augmentation_names, augmentation_parts, augmentation_size
from jaxcdpr.cli import main
from jaxcdpr.formulations import rigid as rf
from jaxcdpr.log_writers import write_log
from jaxcdpr.measurements import SensorReadings
from jaxcdpr.motion import plan_motion, platform_wrench
from jaxcdpr.options import ObserverOptions, options_for
from jaxcdpr.robot_files import load_robot, load_sensor_noise, robot_from_dict
from jaxcdpr.robot_writer import robot_to_toml
from jaxcdpr.simulation import measure_sensors, simulate

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

DT = 1e-3


def _cross(a, b):
    """``a x b`` in numpy: 3-vectors; planar: a scalar ``a`` about the normal and a 2-vector
    ``b`` (a 2-vector), or two 2-vectors (the scalar moment, ``(1,)``)."""
    if np.ndim(a) == 1 and len(a) == 3:
        return np.cross(a, b)
    if np.size(a) == 2:
        return np.array([a[0] * b[1] - a[1] * b[0]])
    a = float(np.reshape(a, ()))
    return a * np.array([-b[1], b[0]])


def _loaded(name, offset, extra=0.6):
    """The shipped robot whose body has an off-centre centre of mass ``c = offset`` (platform
    frame, from the frame's origin) and ``extra`` kg more: numbers written here (not through
    :func:`jaxcdpr.platforms.point_payload`), an inertia about the centre ``I_C`` that is the
    shipped one plus a little, and its inertia about the origin by the parallel-axis theorem."""
    robot = load_robot(name)
    c = np.asarray(offset, float)
    m = float(robot.mass) + extra
    if robot.d == 3:
        i_c = np.asarray(robot.inertia) + np.array([[0.01, 0.002, 0], [0.002, 0.02, 0.001],
                                                     [0, 0.001, 0.015]])  # fmt: skip
        i_o = i_c + m * (c @ c * np.eye(3) - np.outer(c, c))
    else:
        i_c = float(robot.inertia) + 0.01
        i_o = i_c + m * c @ c
    loaded = dataclasses.replace(robot, mass=jnp.asarray(m), inertia=jnp.asarray(i_o),
                                 first_moment=jnp.asarray(m * c))  # fmt: skip
    centred = dataclasses.replace(robot, mass=jnp.asarray(m), inertia=jnp.asarray(i_c),
                                  attachments=robot.attachments - jnp.asarray(c))  # fmt: skip
    return loaded, centred, c


def _random_state(robot, rng):
    """A pose near the rest pose, a twist and torques around the holding ones."""
    pose = np.asarray(pf.rest_pose(robot), float).copy()
    d = robot.d
    pose[:d] += rng.uniform(-0.08, 0.08, d)
    if d == 3:
        delta = rng.uniform(-0.2, 0.2, 3)
        pose[3:7] = np.asarray(rot.quat_integrate(jnp.asarray(pose[3:7]), jnp.asarray(delta), 1.0))
    else:
        pose[2] += rng.uniform(-0.2, 0.2)
    twist = rng.uniform(-0.5, 0.5, robot.twist_size)
    twist[d:] *= 4.0  # rad/s
    tau = -np.asarray(robot.winch_radius) * rng.uniform(10.0, 30.0, robot.n)
    return pose, twist, tau


def _centred_state(robot, c, pose, twist):
    """The centred robot's pose and twist: ``p_C = p + R c``, ``v_C = v + w x R c``."""
    d = robot.d
    r = np.asarray(pf.pose_rotation(robot, jnp.asarray(pose))) @ c
    pose_c, twist_c = pose.copy(), twist.copy()
    pose_c[:d] += r
    twist_c[:d] += _cross(twist[d:], r)
    return pose_c, twist_c, r


def _to_origin(d, accel_c, w, r):
    """``[a_O; alpha]`` from the centre's ``[a_C; alpha]``: ``a_O = a_C - alpha x r - w x (w x
    r)``."""
    a_c, alpha = accel_c[:d], accel_c[d:]
    a_o = a_c - _cross(alpha, r) - _cross(w, _cross(w, r))
    return np.concatenate([a_o, alpha])


CASES = [("planar_4cable_bar", [0.12, -0.05]), ("spatial_8cable_rigid", [0.06, -0.04, 0.05])]
SPATIAL_SLOW = [CASES[0], pytest.param(*CASES[1], marks=pytest.mark.slow)]  # 5 s CPU spatial


@pytest.mark.parametrize(("name", "offset"), SPATIAL_SLOW)
def test_off_centre_accelerations_match_the_centred_robot(name, offset):
    """``rigid_minimal_accel`` and the Udwadia-Kalaba formulation (Cholesky and pinv paths:
    ``platform_mass_inverse``, ``platform_mass_matrix``) of the loaded robot at random states
    equal the centred robot's accelerations mapped back to the origin; the winch
    accelerations equal; the inverse dynamics' wrench is the centred one's moved to ``O``."""
    loaded, centred, c = _loaded(name, offset)
    d, t = loaded.d, loaded.twist_size
    rng = np.random.default_rng(7)
    states = [_random_state(loaded, rng) for _ in range(4)]
    poses, twists, taus = (jnp.asarray(np.stack(s)) for s in zip(*states, strict=True))
    minimal = jax.jit(jax.vmap(lambda r, p, w, u: pf.rigid_minimal_accel(r, p, w, u),
                               in_axes=(None, 0, 0, 0)))  # fmt: skip
    chi_phi = fm.BaumgarteParams(50.0, 50.0)

    def uk(robot, pose, twist, tau, method):
        q, qd = pf.rigid_lift(robot, pose, twist)
        return rf.rigid_udwadia_kalaba_accel(robot, chi_phi, q, qd, tau, method=method)

    uk_all = jax.jit(jax.vmap(uk, in_axes=(None, 0, 0, 0, None)), static_argnums=4)
    wrench = jax.jit(jax.vmap(platform_wrench, in_axes=(None, 0, 0, 0)))
    ours = np.asarray(minimal(loaded, poses, twists, taus))
    ours_uk = {m: np.asarray(uk_all(loaded, poses, twists, taus, m)) for m in ("cholesky", "pinv")}
    ours_w = np.asarray(wrench(loaded, poses, twists, jnp.asarray(ours)))
    moved = [_centred_state(loaded, c, pose, twist) for pose, twist, _ in states]
    poses_c, twists_c, arms = (np.stack(v) for v in zip(*moved, strict=True))
    args = (jnp.asarray(poses_c), jnp.asarray(twists_c), taus)
    ref_c = np.asarray(minimal(centred, *args))
    ref_uk = np.asarray(uk_all(centred, *args, "cholesky"))
    ref_w = np.asarray(wrench(centred, *args[:2], jnp.asarray(ref_c)))
    worst = {"minimal": 0.0, "cholesky": 0.0, "pinv": 0.0, "wrench": 0.0}
    for k, (_, twist, _) in enumerate(states):
        r, w = arms[k], twist[d:]
        ref = _to_origin(d, ref_c[k], w, r)
        worst["minimal"] = max(worst["minimal"], np.max(np.abs(ours[k] - ref)) / np.abs(ref).max())
        full = np.concatenate([_to_origin(d, ref_uk[k, :t], w, r), ref_uk[k, t:]])
        for method, value in ours_uk.items():
            err = np.max(np.abs(value[k] - full)) / np.max(np.abs(full))
            worst[method] = max(worst[method], err)
        # the cables' wrench about C moved to O: [F; M_C + r x F]
        w_c = ref_w[k]
        w_o = np.concatenate([w_c[:d], w_c[d:] + np.reshape(_cross(r, w_c[:d]), -1)])
        err = np.max(np.abs(ours_w[k] - w_o)) / np.max(np.abs(w_o))
        worst["wrench"] = max(worst["wrench"], err)
    # achieved (planar / spatial): minimal 1.2e-15 / 2.4e-15, UK cholesky 1.5e-14 / 4.0e-14,
    # pinv 1.9e-14 / 6.2e-14, wrench 1.3e-15 / 8.4e-16
    assert max(worst.values()) < 1e-12, worst
    # the offset matters: the centred robot's own twistdot (not mapped) differs by far more
    assert np.max(np.abs(ours[0][:d] - ref_c[0, :d])) > 1e-3


@pytest.mark.parametrize(("name", "offset"), CASES)
def test_mass_matrix_is_symmetric_positive_definite_and_inverted(name, offset):
    """``platform_mass_matrix`` of the loaded robot is symmetric positive definite (its
    coupling block not zero) and ``platform_mass_inverse`` times it is the identity."""
    loaded, _, _ = _loaded(name, offset)
    pose = jnp.asarray(_random_state(loaded, np.random.default_rng(3))[0])
    m = np.asarray(pf.platform_mass_matrix(loaded, pose))
    inv = np.asarray(pf.platform_mass_inverse(loaded, pose))
    np.testing.assert_allclose(m, m.T, rtol=0, atol=1e-15 * np.abs(m).max())  # 6e-19 (R I R^T)
    assert np.all(np.linalg.eigvalsh(m) > 0)
    d = loaded.d
    assert np.max(np.abs(m[d:, :d])) > 0.01  # the coupling, kg m
    np.testing.assert_allclose(inv @ m, np.eye(len(m)), atol=1e-13)  # achieved 2e-16
    # the moment rows' weight term: r x g
    r = np.asarray(pf.pose_rotation(loaded, pose)) @ np.asarray(loaded.first_moment)
    expected = np.reshape(_cross(r, np.asarray(loaded.gravity)), -1)
    np.testing.assert_allclose(pf.applied_wrench(loaded, pose)[d:], expected, rtol=1e-12)


def test_robots_without_a_first_moment_are_unchanged():
    """``first_moment=None`` keeps the centre-of-mass paths (the leaf is decided statically):
    a loaded robot with a zero first moment gives the same accelerations to rounding, and
    ``point_payload`` of a zero payload at the origin the same to the bit."""
    robot = load_robot("spatial_8cable_rigid")
    pose, twist, tau = (jnp.asarray(v) for v in _random_state(robot, np.random.default_rng(1)))
    base = pf.rigid_minimal_accel(robot, pose, twist, tau)
    zero = dataclasses.replace(robot, first_moment=jnp.zeros(3))
    np.testing.assert_allclose(pf.rigid_minimal_accel(zero, pose, twist, tau), base,
                               rtol=1e-12, atol=1e-12)  # fmt: skip  # achieved 1e-15
    assert robot.first_moment is None
    assert len(jax.tree_util.tree_leaves(robot)) == len(jax.tree_util.tree_leaves(zero)) - 1
    with pytest.raises(ValueError, match="first_moment needs the pose"):
        pf.applied_wrench(zero)


def test_point_payload_is_the_parallel_axis_theorem():
    """``point_payload``: mass, first moment and inertia about the origin, against numbers
    written here (spatial and planar); refused on a point mass."""
    robot = load_robot("spatial_8cable_rigid")
    c = np.array([0.1, -0.2, 0.05])
    out = pf.point_payload(robot, 0.5, c)
    np.testing.assert_allclose(out.mass, float(robot.mass) + 0.5, rtol=1e-12)
    np.testing.assert_allclose(out.first_moment, 0.5 * c, rtol=1e-12)
    shift = 0.5 * np.array([[0.0425, 0.02, -0.005], [0.02, 0.0125, 0.01], [-0.005, 0.01, 0.05]])
    np.testing.assert_allclose(out.inertia, np.asarray(robot.inertia) + shift, rtol=1e-12)
    # A robot file says it as platform.centre_of_mass (c = s / m) and the centre's inertia.
    data = tomllib.loads(robot_to_toml(out))
    np.testing.assert_allclose(data["platform"]["centre_of_mass"], 0.5 * c / data["mass"],
                               rtol=1e-12)  # fmt: skip  # achieved: equal
    back = robot_from_dict(data)
    for key in ("mass", "first_moment", "inertia"):
        np.testing.assert_allclose(getattr(back, key), getattr(out, key), rtol=1e-12,
                                   atol=0)  # fmt: skip  # achieved 1.4e-17 (first moment, kg m)
    bar = load_robot("planar_4cable_bar")
    out = pf.point_payload(bar, 0.3, [0.1, 0.02])
    np.testing.assert_allclose(out.inertia, float(bar.inertia) + 0.3 * 0.0104, rtol=1e-12)
    with pytest.raises(ValueError, match="rigid platform"):
        pf.point_payload(cd.paper_robot(), 0.3, [0.0, 0.0, 0.1])


def test_payload_com_options_names_and_refusals():
    """The part's size and columns; exclusive with ``payload``; refused on a point mass (the
    library: ValueError; the CLI: exit 2, nothing written)."""
    bar, spatial = load_robot("planar_4cable_bar"), load_robot("spatial_8cable_rigid")
    assert augmentation_names(bar, "payload-com") == ("payload", "payload_pos_x", "payload_pos_y")
    assert augmentation_size(spatial, "payload-com,force") == 4 + 6
    assert augmentation_parts("force,payload-com") == ("payload-com", "force")
    with pytest.raises(ValueError, match="'payload' and 'payload-com' are exclusive"):
        ObserverOptions(augment="payload,payload-com")
    with pytest.raises(ValueError, match="needs a rigid platform"):
        augmentation_size(cd.paper_robot(), "payload-com")
    p0 = ro.rigid_initial_covariance(bar, ObserverOptions(augment="payload-com"))
    span = float(pf.platform_span(bar))  # 0.2 m: the bar's half length
    np.testing.assert_allclose(np.diagonal(p0)[-3:], [0.25, span**2, span**2], rtol=1e-12)


def test_payload_com_cli_refusals(tmp_path, capsys):
    """``--estimate payload,payload-com`` and ``payload-com`` on a point mass: exit 2."""
    argv = ["estimate", "--robot", "paper_cspr", "--log", str(tmp_path / "L.csv"), "--out",
            str(tmp_path / "E.csv")]  # fmt: skip
    with pytest.raises(SystemExit) as err:
        main([*argv, "--estimate", "payload,payload-com"])
    assert err.value.code == 2 and "exclusive" in capsys.readouterr().err
    robot = cd.paper_robot()
    theta = np.zeros((5, robot.n))
    write_log(tmp_path / "L.csv", robot, np.arange(5) * DT, theta, np.zeros((5, robot.n)))
    assert main([*argv, "--estimate", "payload-com"]) == 2
    assert "point mass" in capsys.readouterr().err
    assert not (tmp_path / "E.csv").exists()


def _moving_state(robot, opts, payload):
    pose = pf.rest_pose(robot).at[2].add(0.1)
    base = ro.rigid_state(robot, pose, jnp.asarray([0.05, -0.1, 0.4]))
    a = jnp.asarray(payload)
    assert a.shape == (ro.mean_size(robot, opts) - ro.mean_size(robot),)
    return jnp.concatenate([base, a]), a


def test_payload_com_model_and_jacobian():
    """On the planar bar: the model robot of the augmented entries is the loaded robot built
    here by hand (mass, first moment, inertia about the origin); ``F`` (jacfwd in tangent
    coordinates) against central differences through the retraction, at a payload and at a
    zero payload (whose position columns are zero: unobservable, and finite)."""
    robot = load_robot("planar_4cable_bar")
    opts = options_for("EKF-P", augment="payload-com")
    params = cd.default_params(robot, opts, DT)
    tau = -robot.winch_radius * 20.0
    nt = ro.tangent_size(robot, opts)
    step = jax.jit(lambda x: ro.rigid_transition(robot, opts, params, x, tau))

    @jax.jit
    @jax.vmap
    def moved(x, delta):
        return ro.rigid_transition(robot, opts, params, ro.retract(robot, x, delta), tau)[0]

    for payload in ([0.4, 0.1, -0.03], [0.0, 0.0, 0.0]):
        x, _ = _moving_state(robot, opts, payload)
        m_p, c = payload[0], np.asarray(payload[1:])
        model, torque = ro.augmented_platform(robot, opts, x, tau)
        np.testing.assert_allclose(model.mass, float(robot.mass) + m_p, rtol=1e-12)
        np.testing.assert_allclose(model.first_moment, m_p * c, rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(model.inertia, float(robot.inertia) + m_p * (c @ c),
                                   rtol=1e-12)  # fmt: skip
        np.testing.assert_array_equal(torque, tau)
        mean, F, _ = step(x)
        h, eye = 1e-6, np.eye(nt)
        xs = jnp.broadcast_to(x, (nt, len(x)))
        diff = jax.vmap(ro.state_difference, in_axes=(None, 0, None))
        fd = diff(robot, moved(xs, jnp.asarray(h * eye)), mean) - diff(
            robot, moved(xs, jnp.asarray(-h * eye)), mean
        )
        fd = np.asarray(fd).T / (2 * h)
        F = np.asarray(F)
        assert np.all(np.isfinite(F))
        scale = np.max(np.abs(F), axis=1, keepdims=True)
        err = np.max(np.abs(F - fd) / scale)
        assert err < 1e-7, err  # achieved 1.4e-10 (payload), 1.2e-10 (zero)
        position_cols = F[: robot.twist_size, -2:]
        if m_p == 0.0:
            assert np.all(position_cols == 0.0)  # exactly: m_p multiplies every term
        else:  # the position moves the twist
            assert np.max(np.abs(position_cols)) > 1e-3, position_cols


@pytest.fixture(scope="module")
def off_centre_log():
    """The planar bar carrying 0.4 kg at (0.1, -0.03) m on the bar (the truth through
    ``point_payload``: mass, first moment, inertia), moving and turning by 25 deg for 1 s,
    with load cells and a 100 Hz pose tracker."""
    robot = load_robot("planar_4cable_bar")
    noise = load_sensor_noise("planar_4cable_bar")
    payload = np.array([0.4, 0.1, -0.03])
    truth = pf.point_payload(robot, payload[0], payload[1:])
    plan = plan_motion(truth, None, jnp.asarray([1.1, 1.05]), 0.8, DT,
                       angle=np.radians(25.0), hold=0.2)  # fmt: skip
    res = jax.jit(lambda r, p: simulate(r, p, DT))(truth, plan)
    sens = measure_sensors(jax.random.PRNGKey(5), res, noise, DT, position_rate=100.0)
    return robot, noise, payload, res, sens


def _run(robot, noise, res, sens, sensors, augment):
    opts = options_for("EKF-P", sensors=sensors, augment=augment)
    params = cd.default_params(robot, opts, DT, sensor_noise=noise)
    readings = SensorReadings(**{s: sens[s] for s in sensors})
    start = pf.pose_forward_kinematics(robot, res.theta_measured[0], pf.rest_pose(robot)).pose
    state = cd.filter_init(robot, opts, params, ro.rigid_state(robot, start))
    return jax.jit(cd.filter_run, static_argnums=1)(
        robot, opts, params, state, res.theta_measured, res.tau, sensors=readings
    )[1]


@pytest.mark.slow
def test_payload_com_is_recovered_on_a_simulated_log(off_centre_log):
    """EKF-P with ``payload-com``, load cells and the tracker on the unloaded model: the
    payload's mass and position within 3 sd of the truth at the log's end."""
    robot, noise, payload, res, sens = off_centre_log
    run = _run(robot, noise, res, sens, ("tension", "position", "orientation"), "payload-com")
    final = np.asarray(run.means[-1, -3:])
    sd = np.sqrt(np.asarray(run.variances[-1, -3:]))
    z = (final - payload) / sd
    assert np.all(np.isfinite(run.means)) and np.all(np.isfinite(run.variances))
    # achieved: 0.3998 kg (0.04 sd), 86 mm (1.9 sd), -50 mm (1.4 sd)
    assert np.all(np.abs(z) < 3.0), (final, payload, sd, z)
    assert np.all(sd < [0.01, 0.015, 0.03]), sd  # informative: achieved 4 g, 7 mm, 14 mm


@pytest.mark.slow
def test_zero_payload_keeps_the_filter_finite():
    """No payload (the unloaded bar's planned motion, 0.2 s, as its log: reference angles and
    planned tensions with load-cell noise): the filter with ``payload-com`` starts at a zero
    payload, whose position is unobservable, and stays finite; the mass stays within 3 sd of
    zero, the position's variance within its prior plus its random walk."""
    robot = load_robot("planar_4cable_bar")
    noise = load_sensor_noise("planar_4cable_bar")
    plan = plan_motion(robot, None, jnp.asarray([1.02, 1.01]), 0.15, DT, hold=0.05)
    rng = np.random.default_rng(2)
    tensions = np.asarray(plan.tensions) + noise.tension_sd * rng.standard_normal(plan.tau.shape)
    opts = options_for("EKF-P", sensors=("tension",), augment="payload-com")
    params = cd.default_params(robot, opts, DT, sensor_noise=noise)
    state = cd.filter_init(robot, opts, params, ro.rigid_state(robot, pf.rest_pose(robot)))
    run = jax.jit(cd.filter_run, static_argnums=1)(
        robot, opts, params, state, plan.theta, plan.tau,
        sensors=SensorReadings(tension=jnp.asarray(tensions)),
    )[1]  # fmt: skip
    assert np.all(np.isfinite(run.means)) and np.all(np.isfinite(run.variances))
    var = np.asarray(run.variances[:, -3:])
    assert np.all(var > 0)
    span2 = float(pf.platform_span(robot)) ** 2
    rows = len(var)
    assert np.all(var[:, 1:] <= span2 * (1.0 + rows * DT / 100.0) * (1 + 1e-12))
    assert abs(float(run.means[-1, -3])) < 3 * np.sqrt(var[-1, 0]), run.means[-1, -3:]


@pytest.mark.slow
def test_estimate_cli_writes_the_payload_columns(tmp_path, capsys):
    """``estimate --estimate payload-com`` on the planar bar: the payload's mass and position
    with their sd as columns and in the JSON's ``final``; the progress line names them."""
    name = "planar_4cable_bar"
    robot = load_robot(name)
    theta = np.asarray(pf.pose_inverse_kinematics(robot, pf.rest_pose(robot)))
    log, out, report = tmp_path / "L.csv", tmp_path / "E.csv", tmp_path / "E.json"
    write_log(log, robot, np.arange(10) * DT, np.tile(theta, (10, 1)), np.zeros((10, robot.n)))
    argv = ["estimate", "--robot", name, "--log", str(log), "--out", str(out), "--json",
            str(report), "--estimate", "payload-com", "--no-plausibility-check"]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    header = out.read_text().splitlines()[0].split(",")
    names = ["payload", "payload_pos_x", "payload_pos_y"]
    assert header[-2 * len(names) :] == [*names, *(f"sd_{n}" for n in names)]
    summary = json.loads(report.read_text())
    assert len(summary["final"]) == 3 and np.all(np.asarray(summary["final_sd"]) > 0)
    assert "payload_pos_x" in capsys.readouterr().out
