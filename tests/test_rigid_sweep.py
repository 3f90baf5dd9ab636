"""Sweeps on rigid platforms (issue 24): the RMS of a draw against a plain filter run reduced
in NumPy, the attachment and inertia perturbations' statistics, and the command line."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr as cd
from jaxcdpr import rigid_observer as ro
from jaxcdpr.cli import main
from jaxcdpr.motion import plan_motion
from jaxcdpr.options import options_for
from jaxcdpr.rms_runs import rms_names
from jaxcdpr.robot_files import load_robot
from jaxcdpr.simulation import simulate
from jaxcdpr.sweeps import draw_models, perturb_geometry, summarize, sweep

DT = 1e-3


def _simulated(name, end, duration, **rotation):
    robot = load_robot(name)
    plan = plan_motion(robot, None, jnp.asarray(end), duration, DT, **rotation)
    return robot, jax.jit(lambda r, p: simulate(r, p, DT))(robot, plan)


@pytest.fixture(scope="module")
def bar():
    """``planar_4cable_bar`` moving 0.3 s while turning 10 degrees."""
    return _simulated("planar_4cable_bar", [1.05, 1.02], 0.3, angle=np.radians(10.0))


def _numpy_rms(robot, pose_true, twist_true, means):
    """The RMS object's values from a filter run's means, in NumPy: ``[p; v; orientation;
    angular velocity]`` errors, the orientation error the rotation vector of ``R_true
    R_est^T`` (planar: the wrapped angle difference)."""
    means, pose_true, twist_true = (np.asarray(a) for a in (means, pose_true, twist_true))
    nv, k, t, d = robot.num_velocities, robot.pose_size, robot.twist_size, robot.d
    pose, twist = means[:, nv : nv + k], means[:, :t]
    if d == 2:
        dphi = np.angle(np.exp(1j * (pose_true[:, 2:3] - pose[:, 2:3])))
    else:
        pairs = zip(pose_true[:, 3:], pose[:, 3:], strict=True)
        dphi = np.stack([_rotvec(_qmul(a, _qconj(b))) for a, b in pairs])
    ev = twist_true - twist
    parts = (pose_true[:, :d] - pose[:, :d], ev[:, :d], dphi, ev[:, d:])
    return np.concatenate([np.sqrt(np.mean(e**2, axis=0)) for e in parts])


def _qmul(a, b):
    w1, v1, w2, v2 = a[0], a[1:], b[0], b[1:]
    return np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])


def _qconj(q):
    return np.concatenate([q[:1], -q[1:]])


def _rotvec(q):
    q = q if q[0] >= 0 else -q
    s = np.linalg.norm(q[1:])
    return 2.0 * np.arctan2(s, q[0]) * q[1:] / s if s > 0 else 2.0 * q[1:]


def _check_draw_equals_plain_run(robot, truth, name):
    k = robot.pose_size
    pose0 = truth.q[0, :k]
    models = draw_models(robot, jax.random.PRNGKey(3), 1, 0.0, perturb="attachments")
    opts = options_for(name, uk_method="cholesky")
    params = cd.default_params(robot, opts, DT)
    swept = sweep(models, truth, pose0, {name: (opts, params)})[name]
    assert swept.shape == (1, 2 * robot.twist_size)
    state = cd.filter_init(robot, opts, params, ro.rigid_state(robot, pose0))
    _, run = cd.filter_run(robot, opts, params, state, truth.theta_measured, truth.tau)
    expected = _numpy_rms(robot, truth.q[:, :k], truth.qd[:, : robot.twist_size], run.means)
    # a vmapped, sharded scan against a plain one (different op order): 9e-13 achieved
    np.testing.assert_allclose(swept[0], expected, rtol=1e-10)
    return expected


@pytest.mark.slow  # CI time (~11 s: a rigid simulation, sweep and filter run compile)
def test_rigid_draw_equals_a_plain_filter_run_reduced_in_numpy(bar):
    robot, truth = bar
    expected = _check_draw_equals_plain_run(robot, truth, "EKF-P")
    # and the run is a real estimate: sub-millimetre, below a degree
    assert np.all(expected[:2] < 5e-4) and expected[4] < 1e-2


@pytest.mark.slow  # CI time (~30 s: the 8-cable frame's compile); run with --slow
def test_spatial_rigid_draw_equals_a_plain_filter_run():
    robot, truth = _simulated(
        "spatial_8cable_rigid", [1.03, 0.98, 1.04], 0.2, axis=[1.0, 1.0, 2.0],
        angle=np.radians(5.0),
    )  # fmt: skip
    _check_draw_equals_plain_run(robot, truth, "EKF-P")


def test_attachment_draws_have_the_requested_spread():
    robot = load_robot("spatial_8cable_rigid")
    spread, draws = 0.01, 4000
    models = draw_models(robot, jax.random.PRNGKey(0), draws, spread, perturb="attachments")
    moved = np.asarray(models.attachments) - np.asarray(robot.attachments)[None]
    n = moved.size
    # U[-s, s] per axis, independent: mean 0 (sd s / sqrt(3 n)), variance s^2 / 3 (sd of the
    # sample variance s^2 sqrt(4 / 45 / n)), uncorrelated axes
    assert np.max(np.abs(moved)) <= spread and np.max(np.abs(moved)) > 0.999 * spread
    assert abs(moved.mean()) < 4 * spread / np.sqrt(3 * n)
    assert abs(moved.var() - spread**2 / 3) < 4 * spread**2 * np.sqrt(4 / 45 / n)
    flat = moved.reshape(draws, -1)
    corr = np.corrcoef(flat.T)
    assert np.max(np.abs(corr - np.eye(corr.shape[0]))) < 5 / np.sqrt(draws)
    # only the attachments and l0 change; l0 re-zeroed at the rest pose, in NumPy
    np.testing.assert_array_equal(models.exit_points[5], robot.exit_points)
    np.testing.assert_array_equal(models.inertia[5], robot.inertia)
    q = np.asarray(robot.home_orientation)
    w, v = q[0], q[1:]
    skew = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    rmat = np.eye(3) + 2 * w * skew + 2 * skew @ skew
    for i in (0, draws - 1):
        b = np.asarray(models.attachments[i])
        a = np.asarray(robot.exit_points)
        lengths = np.linalg.norm(a - np.asarray(robot.home) - b @ rmat.T, axis=1)
        # the robot file's l0 came from the same formula: the rounding of two norms
        np.testing.assert_allclose(models.l0[i], lengths, rtol=0, atol=1e-14)


def test_attachments_refused_on_a_point_mass(paper_robot):
    with pytest.raises(ValueError, match="attachments.*point-mass"):
        perturb_geometry(paper_robot, jax.random.PRNGKey(0), 0.01, perturb="attachments")


@pytest.mark.parametrize("perturb", ["inertia", "mass"])
def test_inertia_tensor_scales_with_the_mass_and_stays_spd(perturb):
    robot = load_robot("spatial_8cable_rigid")
    models = draw_models(robot, jax.random.PRNGKey(2), 64, 0.3, perturb=perturb, law="symmetric")
    scale = np.asarray(models.mass) / float(robot.mass)
    assert np.ptp(scale) > 0.2  # really drawn
    np.testing.assert_allclose(
        np.asarray(models.inertia), scale[:, None, None] * np.asarray(robot.inertia)[None],
        rtol=1e-15,  # same program: one multiply
    )  # fmt: skip
    inertia = np.asarray(models.inertia)
    np.testing.assert_array_equal(inertia, np.swapaxes(inertia, 1, 2))
    assert np.min(np.linalg.eigvalsh(inertia)) > 0
    np.testing.assert_array_equal(models.attachments[0], robot.attachments)


def test_rigid_rms_names_and_summary():
    spatial, planar = load_robot("spatial_8cable_rigid"), load_robot("planar_4cable_bar")
    assert rms_names(spatial) == ("x", "y", "z", "vx", "vy", "vz", "rx", "ry", "rz", "wx", "wy",
                                  "wz")  # fmt: skip
    assert rms_names(planar) == ("x", "y", "vx", "vy", "phi", "wz")
    table = summarize(np.arange(12.0).reshape(2, 6), names=rms_names(planar))
    assert table["max"] == {"x": 6.0, "y": 7.0, "vx": 8.0, "vy": 9.0, "phi": 10.0, "wz": 11.0}


@pytest.mark.slow  # CI time (~25 s: a rigid sweep's compile, two observers); run with --slow
def test_cli_rigid_sweep_writes_the_new_keys(tmp_path, capsys):
    out = tmp_path / "s.json"
    argv = ["sweep", "--robot", "planar_4cable_bar", "--to", "1.05", "1.02", "--rotate", "10",
            "--duration", "0.3", "--draws", "2", "--perturb", "attachments", "--spread", "0.002",
            "--json", str(out)]  # fmt: skip
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "phi [rad]" in printed and "wz [rad/s]" in printed
    res = json.loads(out.read_text())
    keys = ["x", "y", "vx", "vy", "phi", "wz"]
    assert res["perturb"] == "attachments" and res["draws"] == 2
    for name in ("EKF-P", "EKF-UK"):
        assert list(res["nominal"][name]) == keys
        assert all(list(res[name][s]) == keys for s in ("mean", "median", "p95", "max"))
    assert list(res["FK"]) == keys
    assert res["motion"]["rotation"]["angle"] == pytest.approx(np.radians(10.0))
    # the nominal observers beat the filtered forward kinematics on the rates (measured: wz
    # 0.017 against 0.082 rad/s, vx 1.3e-3 against 2.5e-2 m/s); 2 mm attachment errors
    # cost the angular velocity most (the draws' mean 0.32 rad/s)
    assert res["nominal"]["EKF-P"]["wz"] < 0.5 * res["FK"]["wz"]
    assert res["nominal"]["EKF-P"]["vx"] < 0.2 * res["FK"]["vx"]
    assert res["EKF-P"]["mean"]["wz"] > res["nominal"]["EKF-P"]["wz"]


@pytest.mark.slow  # CI time (~25 s: the plain and the augmented rigid sweeps compile)
def test_cli_rigid_sweep_with_payload_estimation(tmp_path, capsys):
    """``--estimate payload`` on a rigid robot: the augmented observers on the same draws
    (mass errors up to 10 %) under ``"augmented"``; measured on the planar bar (0.3 s, 2
    draws): EKF-UK ``vy`` mean 9.1e-3 -> 1.6e-3 m/s with the payload estimated."""
    out = tmp_path / "s.json"
    argv = ["sweep", "--robot", "planar_4cable_bar", "--to", "1.05", "1.02", "--rotate", "10",
            "--duration", "0.3", "--draws", "2", "--perturb", "mass", "--spread", "0.1",
            "--estimate", "payload", "--json", str(out)]  # fmt: skip
    assert main(argv) == 0
    res = json.loads(out.read_text())
    aug = res["augmented"]
    assert aug["estimate"] == "payload"
    assert list(aug["EKF-UK"]["mean"]) == ["x", "y", "vx", "vy", "phi", "wz"]
    assert aug["EKF-UK"]["mean"]["vy"] < 0.5 * res["EKF-UK"]["mean"]["vy"]  # 1.6e-3 / 9.1e-3


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--robot", "planar_3cable", "--to", "1.1", "0.6", "--perturb", "attachments"],
         "--perturb attachments"),
        (["--perturb", "attachments"], "--perturb attachments"),
        (["--robot", "planar_3cable", "--to", "1.1", "0.6", "--rotate", "10"], "--rotate"),
        (["--robot", "planar_4cable_bar", "--to", "1.1", "1.0", "--rotate", "1", "0", "0", "5"],
         "--rotate"),
        (["--robot", "planar_4cable_bar", "--to", "1.1", "1.0", "--encoders", "1", "2"],
         "--encoders"),
    ],
)  # fmt: skip
def test_cli_rigid_sweep_refuses_bad_flags(tmp_path, capsys, extra, needle):
    out = tmp_path / "s.json"
    assert main(["sweep", "--draws", "2", "--json", str(out), *extra]) == 2
    assert needle in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow  # CI time (~40 s: a rigid filter's gradient compiles); run with --slow
def test_rigid_rms_loss_against_numpy_and_tuning_lowers_it(bar):
    from jaxcdpr.sweeps import stack_robots
    from jaxcdpr.tuning import loss_scales, rigid_motion_data, rms_loss, tune

    robot, truth = bar
    truth = jax.tree.map(lambda x: x[:150], truth)
    data = rigid_motion_data(robot, truth)
    models = stack_robots([robot])
    opts = options_for("EKF-P")
    params = cd.default_params(robot, opts, DT)
    loss = float(rms_loss(params, opts, models, data))
    state = cd.filter_init(robot, opts, params, ro.rigid_state(robot, truth.q[0, :3]))
    _, run = cd.filter_run(robot, opts, params, state, truth.theta_measured, truth.tau)
    errors = _numpy_rms(robot, truth.q[:, :3], truth.qd[:, :3], run.means)
    pos, vel = (float(u) for u in loss_scales(models, DT))
    span = np.sqrt(np.mean(np.sum(np.asarray(robot.attachments) ** 2, axis=1)))  # 0.2 m
    units = np.array([pos, pos, vel, vel, pos / span, vel / span])
    # two programs (a checkpointed vmapped scan, a plain one; the sweep's same sum: 9e-13)
    np.testing.assert_allclose(loss, np.mean(errors / units), rtol=1e-10)
    result = tune(opts, params, models, data, steps=3, learning_rate=0.05)
    assert np.all(np.isfinite(result.losses)) and result.losses[0] == pytest.approx(loss)
    assert result.losses[-1] < result.losses[0]
