"""Identifying a rigid platform (issue 24): the inertia tensor's parametrisation against NumPy,
the parameters as a vector on a platform, the written robot file, the command line's refusals,
and (slow) a fit on a simulated log moving the inertia toward the truth."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tomllib

from jaxcdpr import inertia_tensor as it
from jaxcdpr.cli import main
from jaxcdpr.identification import identify, parameter_names
from jaxcdpr.log_writers import write_log
from jaxcdpr.platforms import cable_geometry, rest_pose
from jaxcdpr.robot import paper_robot
from jaxcdpr.robot_files import load_robot
from jaxcdpr.robot_parameters import (
    check_what,
    make_transform,
    natural_scales,
    parameter_values,
    with_values,
)
from jaxcdpr.robot_writer import robot_to_toml

DT = 1e-3


def _numpy_inertia(u, factor0):
    """``J = tr(S) I - S``, ``S = L0 E E^T L0^T``, in NumPy (the module's docstring)."""
    e = np.diag(np.exp(u[:3]))
    e[1, 0], e[2, 0], e[2, 1] = u[3], u[4], u[5]
    f = factor0 @ e
    s = f @ f.T
    return np.trace(s) * np.eye(3) - s


def test_inertia_parametrisation_round_trip_against_numpy():
    rng = np.random.default_rng(0)
    j0 = np.array([[0.05, 0.004, -0.002], [0.004, 0.03, 0.001], [-0.002, 0.001, 0.07]])
    s0 = 0.5 * np.trace(j0) * np.eye(3) - j0
    factor0 = np.linalg.cholesky(s0)
    # u = 0 gives the initial tensor back (one Cholesky and two products: ~1e-17 achieved)
    z0 = np.asarray(it.entries_from_factor(jnp.zeros(6), jnp.asarray(factor0)))
    np.testing.assert_allclose(z0, j0[[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]], atol=1e-15)
    for _ in range(20):
        u = rng.normal(scale=1.5, size=6)
        z = it.entries_from_factor(jnp.asarray(u), jnp.asarray(factor0))
        j = np.asarray(it.inertia_from_entries(z))
        np.testing.assert_allclose(j, _numpy_inertia(u, factor0), rtol=1e-12, atol=1e-18)
        np.testing.assert_array_equal(j, j.T)
        moments = np.linalg.eigvalsh(j)
        assert moments.min() > 0
        # the triangle inequality of the principal moments, strict
        assert moments[0] + moments[1] > moments[2]
        assert it.realisable(j)
        # entries <-> tensor and J <-> S are inverses (NumPy's S above)
        np.testing.assert_array_equal(np.asarray(it.inertia_entries(jnp.asarray(j))), z)
        s = np.asarray(it.second_moment(jnp.asarray(j)))
        np.testing.assert_allclose(np.trace(s) * np.eye(3) - s, j, rtol=1e-12, atol=1e-18)
    # a rod's tensor (J_zz = J_xx + J_yy, the inequality's edge) is not a start
    assert not it.realisable(np.diag([0.01, 0.02, 0.03]))
    assert not it.realisable(np.diag([0.01, 0.02, 0.04]))


def test_parameter_vector_on_a_spatial_platform():
    robot = load_robot("spatial_8cable_rigid")
    what = check_what(["attachments", "inertia-tensor", "mass"], robot)
    assert what == ("mass", "inertia-tensor", "attachments")
    names = parameter_names(robot, what)
    assert names[:7] == ("mass", "platform_inertia_xx", "platform_inertia_yy",
                         "platform_inertia_zz", "platform_inertia_xy", "platform_inertia_xz",
                         "platform_inertia_yz")  # fmt: skip
    assert names[7:10] == ("attachment_1_x", "attachment_1_y", "attachment_1_z")
    assert len(names) == 1 + 6 + 24
    z0 = parameter_values(robot, what)
    scales = natural_scales(robot, what, np.ones(8), np.ones(8))
    tr = make_transform(robot, what, z0, scales)
    assert not tr.elementwise
    # the transform at its start is the robot's values (u = 0 for the tensor: ~1e-18 achieved)
    np.testing.assert_allclose(tr.to_natural(tr.start()), z0, rtol=1e-12, atol=1e-17)
    u = jnp.asarray(np.random.default_rng(1).normal(size=len(names)))
    moved = with_values(robot, what, tr.to_natural(u))
    assert it.realisable(moved.inertia)
    # mass alone scales the tensor with it (a mass spread like the platform's)
    heavier = with_values(robot, ("mass",), robot.mass[None] * 1.2)
    np.testing.assert_allclose(heavier.inertia, 1.2 * np.asarray(robot.inertia), rtol=1e-12)
    # moved attachments keep the encoders' zero at the rest pose: l0 = the lengths there (NumPy)
    b = np.asarray(robot.attachments) + 0.01
    model = with_values(robot, ("attachments",), jnp.asarray(b.ravel()))
    pose = np.asarray(rest_pose(robot))
    w, x, y, z = pose[3:]
    rot = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip
    lengths = np.linalg.norm(np.asarray(robot.exit_points) - pose[:3] - b @ rot.T, axis=1)
    offset = np.asarray(robot.l0) - np.asarray(cable_geometry(robot, rest_pose(robot))[0])
    np.testing.assert_allclose(model.l0, lengths + offset, rtol=1e-12)  # achieved 1e-16


def test_rigid_only_entries_refused_on_a_point_mass(tmp_path, capsys):
    robot = paper_robot()
    with pytest.raises(ValueError, match="need a rigid platform"):
        parameter_names(robot, ["friction", "attachments"])
    log = tmp_path / "log.csv"
    write_log(log, robot, np.arange(20) * DT, np.zeros((20, 4)), np.ones((20, 4)))
    for what in ("inertia-tensor", "attachments", "mass,attachments"):
        out, report = tmp_path / "R.toml", tmp_path / "id.json"
        argv = ["identify", "--robot", "paper", "--log", str(log), "--what", what,
                "--save", str(out), "--json", str(report)]  # fmt: skip
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "--what" in err and "rigid platform" in err, err
        assert not out.exists() and not report.exists()


def test_identified_platform_written_and_read_back(tmp_path):
    robot = load_robot("spatial_8cable_rigid")
    what = ("inertia-tensor", "attachments")
    z = np.asarray(parameter_values(robot, what)).copy()
    z[:6] *= [1.1, 0.9, 1.05, 0, 0, 0]
    z[:6] += [0, 0, 0, 1e-3, -5e-4, 2e-4]
    z[6:] += 1e-3
    model = with_values(robot, what, jnp.asarray(z))
    text = robot_to_toml(model, comment="identified")
    assert "platform" in tomllib.loads(text)  # the [platform] table kept
    path = tmp_path / "R.toml"
    path.write_text(text)
    back = load_robot(path)
    assert back.rigid
    for key in ("inertia", "attachments", "l0", "exit_points", "home_orientation", "mass"):
        np.testing.assert_array_equal(getattr(back, key), getattr(model, key), err_msg=key)


@pytest.fixture(scope="module")
def bar_log():
    """``planar_4cable_bar`` moving 0.5 s while turning 20 degrees: the truth (the file's
    robot) and its simulated run."""
    from jaxcdpr.motion import plan_motion
    from jaxcdpr.simulation import simulate

    true = load_robot("planar_4cable_bar")
    plan = plan_motion(true, None, jnp.asarray([1.05, 1.02]), 0.5, DT, angle=np.radians(20.0))
    return true, jax.jit(lambda r, p: simulate(r, p, DT))(true, plan)


@pytest.mark.slow
def test_planar_inertia_identified_toward_the_truth(bar_log):
    """A file whose platform inertia is 1.5x the truth: the fit moves it toward the truth and
    lowers the held-out NLL."""
    true, sim = bar_log
    model = dataclasses.replace(true, inertia=1.5 * true.inertia)
    res = identify(model, sim.theta_measured, sim.tau, DT, what=["inertia-tensor"], steps=10)
    p = res.parameters["platform_inertia"]
    assert p.informed
    truth = float(true.inertia)
    # achieved: 0.0400 -> 0.02800 kg m^2 (truth 0.02667: 10x closer; sd 4.0e-4, 3.3 sd off)
    assert abs(p.after - truth) < 0.5 * abs(p.before - truth)
    # achieved: held-out NLL per row -15.75 -> -16.68 (60 s CPU, 2 shared cores)
    assert res.after["validation"]["nll"] < res.before["validation"]["nll"]
