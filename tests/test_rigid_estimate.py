"""``jaxcdpr estimate`` on a rigid platform (SPEC section 6, issue 24): encoders, and the
platform's sensors (tracker, gyroscope, accelerometer, load cells) where the log has them.

The reference is the simulator's truth (:func:`jaxcdpr.simulation.simulate`: Newton-Euler on the
pose, RK4, what ``simulate --rotate --truth`` writes), independent of the observer; the log is
its quantized encoders and the torques.
"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from jaxcdpr import platforms as pf
from jaxcdpr.cli import main
from jaxcdpr.log_writers import write_log
from jaxcdpr.logs import estimate_columns, read_pose_truth
from jaxcdpr.motion import distribute_tensions, plan_motion, platform_wrench
from jaxcdpr.robot_files import load_robot
from jaxcdpr.simulation import simulate

ROBOT = "spatial_8cable_rigid"
DURATION, DT = 0.3, 2e-3


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A short simulated log of the shipped 8-cable platform moving and turning (encoders and
    torques, as ``simulate --rotate`` writes them), and its estimate through the CLI in chunks
    of 50 rows (the state carried across them)."""
    import math

    robot = load_robot(ROBOT)
    plan = plan_motion(robot, pf.rest_pose(robot), np.asarray(robot.home) + [0.05, -0.02, 0.04],
                       DURATION, DT, axis=(1.0, 1.0, 2.0), angle=math.radians(8.0))  # fmt: skip
    truth = jax.jit(simulate, static_argnames=("dt",))(robot, plan, dt=DT)
    tmp = tmp_path_factory.mktemp("rigid-estimate")
    log, out, report = tmp / "L.csv", tmp / "E.csv", tmp / "E.json"
    rows = 150  # three chunks of 50: one compiled length
    t, pose = np.asarray(truth.t)[:rows], np.asarray(truth.q)[:rows, : robot.pose_size]
    write_log(log, robot, t, np.asarray(truth.theta_measured)[:rows],
              np.asarray(truth.tau)[:rows])  # fmt: skip
    argv = ["estimate", "--robot", ROBOT, "--log", str(log), "--out", str(out), "--json",
            str(report), "--chunk-rows", "50"]  # fmt: skip
    status = main(argv)
    return {"status": status, "log": log, "t": t, "pose": pose, "out": out,
            "report": report}  # fmt: skip


@pytest.mark.slow  # ~20 s CPU: the simulator's and the rigid filter's compilations
def test_estimate_on_a_rigid_platform_follows_the_true_pose(run, capsys):
    """Section 6's columns; unit quaternions; the filtered pose within 1 mm and 3 mrad of the
    simulated truth at every row (150 rows, 0.3 s), from the forward-kinematics start."""
    assert run["status"] == 0
    robot = load_robot(ROBOT)
    header = run["out"].read_text().splitlines()[0].split(",")
    assert header == estimate_columns(robot, ("nis",))
    est = read_pose_truth(run["out"], robot)
    np.testing.assert_allclose(est.t, run["t"], atol=1e-9)
    norm = np.linalg.norm(est.pose[:, 3:], axis=1)
    assert np.abs(norm - 1).max() < 1e-12  # achieved 2e-16 (renormalised each update)
    error = np.array([np.asarray(pf.pose_error(robot, a, b))
                      for a, b in zip(run["pose"], est.pose, strict=True)])  # fmt: skip
    position, turn = np.abs(error[:, :3]).max(), np.linalg.norm(error[:, 3:], axis=1).max()
    assert position < 1e-3, position  # achieved 0.43 mm (max over the rows; RMS 0.074 mm)
    assert turn < 3e-3, turn  # achieved 1.75 mrad (RMS 0.53 mrad)
    sd = np.genfromtxt(run["out"], delimiter=",", names=True)
    assert np.all(np.isfinite([sd[f"sd_r{a}"] for a in "xyz"]))
    report = json.loads(run["report"].read_text())
    assert report["rows"] == len(run["t"]) and report["smoothed"] is False
    assert report["min_tension"] > 0 and np.isfinite(report["mean_nis"])


def _log_at_rest(path, robot, theta, sensors=None):
    # 10 rows at constant angles and zero torques
    t = np.arange(10) * DT
    write_log(path, robot, t, np.tile(theta, (10, 1)), np.zeros((10, robot.n)), sensors=sensors)


def test_estimate_refuses_a_rigid_start_it_cannot_locate(tmp_path, capsys):
    """Angles that fit no pose (cable 1 paid out by 0.2 m, the others at home): exit 2 naming
    the log's first data line, from the pose forward kinematics' residual (the platform's
    sensors in the log change nothing about that)."""
    robot = load_robot(ROBOT)
    log, out = tmp_path / "L.csv", tmp_path / "E.csv"
    theta = np.zeros(robot.n)
    theta[0] = 0.2 / float(robot.winch_radius[0])
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (10, 1))
    _log_at_rest(log, robot, theta, {"orientation": quat, "gyroscope": np.zeros((10, 3))})
    argv = ["estimate", "--robot", ROBOT, "--log", str(log), "--out", str(out),
            "--no-plausibility-check"]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "line 2" in err and "fit no platform pose" in err, err
    assert "ignoring" not in err, err  # the platform's sensors are read (issue 24)
    assert not out.exists()


def test_estimate_fuses_the_platforms_tracker_and_gyroscope(tmp_path, capsys):
    """A log of the platform held at home (the holding torques of Newton-Euler at rest) with
    the orientation tracker, its quaternion's sign flipping every other row, and the
    gyroscope (the shipped robot file gives their noise): the observer fuses both (the JSON's
    ``sensors``), raises no warning and stays at home (a sign flip taken for a turn would
    move it by radians)."""
    robot = load_robot(ROBOT)
    log, out, report = tmp_path / "L.csv", tmp_path / "E.csv", tmp_path / "E.json"
    home = np.asarray(pf.rest_pose(robot))
    theta = np.asarray(pf.pose_inverse_kinematics(robot, home))
    # the torques that hold it there (Newton-Euler at rest, tensions mid-range)
    zero = np.zeros(robot.twist_size)
    wrench = platform_wrench(robot, home, zero, zero)
    tensions = distribute_tensions(pf.wrench_matrix(robot, home), wrench, 5.0, 200.0)
    tau = np.tile(-np.asarray(robot.winch_radius * tensions), (10, 1))  # a torque pays out
    quat = np.tile(home[3:7], (10, 1))
    quat[::2] *= -1.0  # either sign of the quaternion is the same orientation
    t = np.arange(10) * DT
    write_log(log, robot, t, np.tile(theta, (10, 1)), tau,
              sensors={"orientation": quat, "gyroscope": np.zeros((10, 3))})  # fmt: skip
    argv = ["estimate", "--robot", ROBOT, "--log", str(log), "--out", str(out), "--json",
            str(report), "--no-plausibility-check"]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    summary = json.loads(report.read_text())
    assert summary["sensors"] == ["orientation", "gyroscope"]
    assert summary["warnings"] == []
    est = read_pose_truth(out, robot)
    error = np.array([np.asarray(pf.pose_error(robot, home, p)) for p in est.pose])
    assert np.abs(error[:, :3]).max() < 1e-6  # achieved 6.7e-9 m (the model's drift, 18 ms)
    assert np.linalg.norm(error[:, 3:], axis=1).max() < 1e-9  # achieved 2.5e-17 rad


@pytest.mark.parametrize(
    "change, needle",
    [
        (lambda q: q.__setitem__((3, 2), np.nan), "line 5: column(s) quat_y empty"),
        (lambda q: q.__setitem__((4, slice(None)), [0.0, 0.0, 0.0, 0.5]), "line 6: columns"),
    ],
    ids=["partly-empty", "not-unit"],
)
def test_estimate_refuses_a_broken_tracker_quaternion(tmp_path, capsys, change, needle):
    """A quaternion row with some cells empty, or far from unit norm (columns in the wrong
    order, or not a rotation): exit 2 naming the line and the columns, nothing written."""
    robot = load_robot(ROBOT)
    log, out = tmp_path / "L.csv", tmp_path / "E.csv"
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (10, 1))
    change(quat)
    _log_at_rest(log, robot, np.zeros(robot.n), {"orientation": quat})
    assert main(["estimate", "--robot", ROBOT, "--log", str(log), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert needle in err and "quat_w, quat_x, quat_y, quat_z" in err, err
    assert not out.exists()


def test_estimate_rows_map_the_rigid_mean_and_tangent_variances_to_section_6():
    """:func:`estimate_rows` on a rigid state (:func:`rigid_state` at a turned pose and a
    twist): the pose, twist, the winch angles of the inverse kinematics and the cable length
    rates over the radii; the ``sd_*`` of ``[dp; dphi]`` and of the twist from the tangent
    variances ``[twist; thetad; dp; dphi; theta]`` (docs/rigid-observers.md)."""
    from jaxcdpr import rotations as rot
    from jaxcdpr.estimation import estimate_rows
    from jaxcdpr.rigid_observer import rigid_state, tangent_size

    robot = load_robot(ROBOT)
    quat = np.asarray(rot.quat_from_rotvec(np.array([0.05, -0.02, 0.1])))
    pose = np.concatenate([np.asarray(robot.home) + [0.02, 0.01, -0.03], quat])
    twist = np.array([0.1, -0.2, 0.05, 0.3, -0.1, 0.2])
    mean = np.asarray(rigid_state(robot, pose, twist))[None]
    nv, n = robot.num_velocities, robot.n
    variances = np.arange(1.0, tangent_size(robot) + 1.0)[None]  # distinct entries
    p, v, theta, omega, sd_p, sd_v, extra, sd_extra = estimate_rows(robot, mean, variances)
    np.testing.assert_allclose(p[0], pose, rtol=0, atol=1e-15)  # a copy
    np.testing.assert_allclose(v[0], twist, rtol=0, atol=1e-15)
    ik = np.asarray(pf.pose_inverse_kinematics(robot, pose))
    np.testing.assert_allclose(theta[0], ik, rtol=1e-12, atol=1e-12)
    rates = np.asarray(pf.length_rates(robot, pose, twist)) / np.asarray(robot.winch_radius)
    np.testing.assert_allclose(omega[0], rates, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(sd_p[0], np.sqrt(variances[0, nv : nv + 6]))
    np.testing.assert_array_equal(sd_v[0], np.sqrt(variances[0, :6]))
    assert extra.shape == (1, 0) and sd_extra.shape == (1, 0)
    assert theta.shape == omega.shape == (1, n)
