"""A robot file's ``platform.centre_of_mass`` (an addition to SPEC section 6): the platform
frame's origin is not the centre of mass.

References: the parallel-axis theorem written here in numpy (``I_O = I_C - m [c]x [c]x``, the
skew form, not the library's ``|c|^2 I - c c^T``); the same body described by a second file
whose frame is at its centre of mass (the shipped robot), its accelerations carried to the
centre of mass by ``a_C = a_O + wd x r + w x (w x r)`` here.
"""

from __future__ import annotations

import importlib.resources
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcdpr import platforms as pf
from jaxcdpr import rotations as rot
from jaxcdpr.cli import main
from jaxcdpr.robot_files import RobotFileError, robot_from_dict
from jaxcdpr.robot_parameters import kind_values, with_values
from jaxcdpr.robot_writer import robot_to_toml
from jaxcdpr.sweeps import perturb_masses

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SPATIAL_C = [0.03, -0.02, 0.05]  # m, platform frame
PLANAR_C = [0.05, -0.01]


def _shipped(name: str) -> dict:
    """A shipped robot file, parsed (its ``[platform]`` has no ``centre_of_mass``)."""
    text = (importlib.resources.files("jaxcdpr.robots") / f"{name}.toml").read_text()
    return tomllib.loads(text)


def _with_centre(name: str, c) -> dict:
    data = _shipped(name)
    data["platform"]["centre_of_mass"] = list(c)
    return data


def _skew(c):
    return np.array([[0.0, -c[2], c[1]], [c[2], 0.0, -c[0]], [-c[1], c[0], 0.0]])


def _inertia_about_centre(data: dict) -> np.ndarray:
    """The file's ``inertia`` (about the centre of mass) as a matrix, or a number (planar)."""
    value = np.asarray(data["platform"]["inertia"], float)
    return np.diag(value) if value.shape == (3,) else value


@pytest.mark.parametrize(("name", "c"), [("spatial_8cable_rigid", SPATIAL_C),
                                         ("planar_4cable_bar", PLANAR_C)])  # fmt: skip
def test_centre_of_mass_loads_to_a_first_moment_and_the_origin_inertia(name, c):
    data = _with_centre(name, c)
    robot = robot_from_dict(data, "r.toml")
    m, c = float(data["mass"]), np.asarray(c)
    np.testing.assert_allclose(robot.first_moment, m * c, rtol=1e-12)  # achieved: equal
    i_c = _inertia_about_centre(data)
    if robot.d == 3:
        expected = i_c - m * _skew(c) @ _skew(c)
    else:
        expected = i_c + m * (c[0] ** 2 + c[1] ** 2)
    np.testing.assert_allclose(robot.inertia, expected, rtol=1e-12, atol=0)  # achieved 1e-17
    np.testing.assert_allclose(pf.centre_inertia(robot), i_c, rtol=1e-12, atol=1e-16)  # 9e-19
    # Without the key nothing changes: the centre-of-mass robot, no first moment.
    plain = robot_from_dict(_shipped(name), "r.toml")
    assert plain.first_moment is None
    np.testing.assert_array_equal(plain.inertia, np.asarray(i_c))  # the file's numbers as given
    np.testing.assert_array_equal(plain.attachments, robot.attachments)
    np.testing.assert_array_equal(plain.l0, robot.l0)


@pytest.mark.parametrize(("name", "c"), [("spatial_8cable_rigid", SPATIAL_C),
                                         ("planar_4cable_bar", PLANAR_C)])  # fmt: skip
def test_round_trip_writes_the_centre_and_its_inertia_back(name, c):
    data = _with_centre(name, c)
    robot = robot_from_dict(data, "r.toml")
    text = robot_to_toml(robot)
    written = tomllib.loads(text)["platform"]
    np.testing.assert_allclose(written["centre_of_mass"], c, rtol=1e-12, atol=0)  # achieved: equal
    np.testing.assert_allclose(np.asarray(written["inertia"]), _inertia_about_centre(data),
                               rtol=1e-12, atol=0)  # fmt: skip  # achieved 4e-18 absolute
    back = robot_from_dict(tomllib.loads(text), "back.toml")
    for key in ("inertia", "first_moment"):
        np.testing.assert_allclose(getattr(back, key), getattr(robot, key), rtol=1e-12,
                                   atol=0)  # fmt: skip  # achieved: equal
    for key in ("mass", "home", "attachments", "l0", "exit_points", "home_orientation"):
        np.testing.assert_array_equal(getattr(back, key), getattr(robot, key))
    # A robot without the key writes none (and reads back to the bit: test_rigid_model.py).
    assert "centre_of_mass" not in robot_to_toml(robot_from_dict(_shipped(name)))


def _offset_description(name: str, c, angle: float):
    """The shipped body twice: file A with its frame at the centre of mass, file B with the frame
    moved so that the centre of mass sits at ``c`` in it (the same axes): B's attachments are
    A's plus ``c``, B's home is A's minus ``R_home c``; both with the home orientation of a turn
    by ``angle`` (rad) about ``(1, 2, 2) / 3`` (planar: the angle)."""
    a, b = _shipped(name), _shipped(name)
    c = np.asarray(c, float)
    if len(c) == 3:
        axis = np.array([1.0, 2.0, 2.0]) / 3.0
        quat = [np.cos(angle / 2), *(np.sin(angle / 2) * axis)]
        a["platform"]["home_orientation"] = b["platform"]["home_orientation"] = quat
        k = _skew(axis)  # Rodrigues
        r_home = np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * k @ k
    else:
        a["platform"]["home_angle"] = b["platform"]["home_angle"] = angle
        r_home = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    b["platform"]["centre_of_mass"] = c.tolist()
    b["home"] = (np.asarray(a["home"]) - r_home @ c).tolist()
    for cable in b["cables"]:
        cable["attachment"] = (np.asarray(cable["attachment"]) + c).tolist()
    return robot_from_dict(a, "A.toml"), robot_from_dict(b, "B.toml"), r_home


@pytest.mark.parametrize(("name", "c"), [("spatial_8cable_rigid", SPATIAL_C),
                                         ("planar_4cable_bar", PLANAR_C)])  # fmt: skip
def test_the_same_body_two_ways_moves_the_same(name, c):
    """Same cable lengths at home, and the same acceleration of the centre of mass and angular
    acceleration (minimal coordinates) at a turned, moving pose under the same torques."""
    centred, offset, _ = _offset_description(name, c, 0.3)
    np.testing.assert_allclose(offset.l0, centred.l0, rtol=1e-12)  # achieved 1.3e-16
    rng = np.random.default_rng(7)
    d, c = centred.d, np.asarray(c)
    pose_c = np.array(pf.rest_pose(centred), float)
    pose_c[:d] += rng.uniform(-0.05, 0.05, d)
    if d == 3:
        quat = np.asarray(rot.quat_multiply(rot.quat_from_rotvec(jnp.asarray([0.05, -0.08, 0.1])),
                                       jnp.asarray(pose_c[3:])))  # fmt: skip
        pose_c[3:] = quat
    else:
        pose_c[2] += 0.08
    twist_c = rng.uniform(-0.3, 0.3, centred.twist_size)  # [v of the centre; w]
    r = np.asarray(pf.pose_rotation(centred, jnp.asarray(pose_c))) @ c  # world, centre - origin

    def cross(w, v):  # w x v: spatial, or a planar angular rate (one number) x a 2-vector
        return np.cross(w, v) if d == 3 else w[0] * np.array([-v[1], v[0]])

    w = twist_c[d:]
    pose_o = pose_c.copy()
    pose_o[:d] -= r
    twist_o = np.concatenate([twist_c[:d] - cross(w, r), w])  # v_O = v_C + w x (O - C)
    np.testing.assert_allclose(pf.cable_geometry(offset, jnp.asarray(pose_o))[0],
                               pf.cable_geometry(centred, jnp.asarray(pose_c))[0],
                               rtol=1e-12)  # fmt: skip  # achieved 4e-16 m absolute
    tau = np.asarray(-centred.winch_radius) * 20.0  # holding torques (pulling in), N m
    acc_c = np.asarray(pf.rigid_minimal_accel(centred, jnp.asarray(pose_c), jnp.asarray(twist_c),
                                              jnp.asarray(tau)))  # fmt: skip
    acc_o = np.asarray(pf.rigid_minimal_accel(offset, jnp.asarray(pose_o), jnp.asarray(twist_o),
                                              jnp.asarray(tau)))  # fmt: skip
    wd = acc_o[d:]
    centre_acc = acc_o[:d] + cross(wd, r) + cross(w, cross(w, r))
    scale = np.max(np.abs(acc_c))  # 20.5 spatial, 87 planar (rad/s^2 the largest)
    # achieved 1.8e-15 (m/s^2) and 2.0e-14, 1.4e-14 (rad/s^2): 1e-16 to 1e-15 of the scale
    np.testing.assert_allclose(centre_acc, acc_c[:d], rtol=0, atol=1e-13 * scale)
    np.testing.assert_allclose(wd, acc_c[d:], rtol=0, atol=1e-13 * scale)


@pytest.mark.parametrize(
    ("change", "key", "words"),
    [
        (lambda t: t["platform"].update(centre_of_mass=[0.1, 0.2]), "platform.centre_of_mass",
         "list of 3 finite numbers (m, platform frame)"),
        (lambda t: t["platform"].update(centre_of_mass=[0.1, float("nan"), 0.0]),
         "platform.centre_of_mass", "3 finite numbers"),
        (lambda t: t["platform"].update(centre_of_mass=[0.1, float("inf"), 0.0]),
         "platform.centre_of_mass", "3 finite numbers"),
        (lambda t: t["platform"].update(centre_of_mass=0.1), "platform.centre_of_mass",
         "3 finite numbers"),
        (lambda t: t["platform"].update(centre_of_mass=[0.1, True, 0.0]),
         "platform.centre_of_mass", "3 finite numbers"),
        (lambda t: t.update(centre_of_mass=[0.0, 0.0, 0.1]), "centre_of_mass",
         "move it under [platform]"),
    ],
)  # fmt: skip
def test_bad_centre_of_mass_is_refused_naming_the_file_and_key(change, key, words):
    data = _shipped("spatial_8cable_rigid")
    change(data)
    with pytest.raises(RobotFileError) as info:
        robot_from_dict(data, "r.toml")
    assert info.value.key == key and info.value.source == "r.toml", str(info.value)
    assert str(info.value).startswith(f"r.toml: {key}: ") and words in str(info.value)


def test_centre_of_mass_without_a_platform_and_planar_length_are_refused(tmp_path, capsys):
    bar = _shipped("planar_4cable_bar")
    bar["platform"]["centre_of_mass"] = [0.1, 0.0, 0.0]
    with pytest.raises(RobotFileError, match=r"platform.centre_of_mass: expected a list of 2 "):
        robot_from_dict(bar, "bar.toml")
    # A point mass (no [platform] table): library and command line (exit 2, nothing written).
    text = (importlib.resources.files("jaxcdpr.robots") / "paper_cspr.toml").read_text()
    path = tmp_path / "point.toml"
    path.write_text("centre_of_mass = [0.0, 0.0, 0.01]\n" + text)
    with pytest.raises(RobotFileError) as info:
        robot_from_dict(tomllib.loads(path.read_text()), str(path))
    assert info.value.key == "centre_of_mass" and "no [platform] table" in str(info.value)
    log = tmp_path / "L.csv"
    argv = ["simulate", "--robot", str(path), "--to", "0.1", "0.1", "0.1", "--log", str(log)]
    assert main([*argv, "-q"]) == 2
    err = capsys.readouterr().err
    assert f"{path}: centre_of_mass: " in err and not log.exists(), err


def test_identify_and_sweep_keep_the_centre_and_fit_the_files_inertia():
    """``identify``'s parameters of a robot with ``centre_of_mass``: ``inertia-tensor`` is the
    file's inertia (about the centre of mass), and a new mass (identify's ``mass``, a sweep's
    mass draw) scales the first moment with it, so the centre of mass stays and the centre's
    inertia scales like the mass; the file written after it says the same centre."""
    data = _with_centre("spatial_8cable_rigid", SPATIAL_C)
    robot = robot_from_dict(data, "r.toml")
    i_c = _inertia_about_centre(data)
    entries = np.asarray(kind_values(robot, "inertia-tensor"))  # xx, yy, zz, xy, xz, yz
    np.testing.assert_allclose(entries[:3], np.diag(i_c), rtol=1e-12)  # achieved: equal
    np.testing.assert_allclose(entries[3:], 0.0, atol=1e-17)  # achieved 9e-19
    moved = with_values(robot, ("inertia-tensor",), jnp.asarray(entries * 1.1))
    np.testing.assert_allclose(pf.centre_inertia(moved), 1.1 * i_c, rtol=1e-12, atol=1e-16)  # 7e-18
    np.testing.assert_array_equal(moved.first_moment, robot.first_moment)
    m = float(data["mass"])
    heavier = with_values(robot, ("mass",), jnp.asarray([1.2 * m]))
    # achieved 6e-17 (kg m) and 1e-17 (kg m^2)
    np.testing.assert_allclose(heavier.first_moment, 1.2 * m * np.asarray(SPATIAL_C), rtol=1e-12)
    np.testing.assert_allclose(pf.centre_inertia(heavier), 1.2 * i_c, rtol=1e-12, atol=1e-16)
    written = tomllib.loads(robot_to_toml(heavier))["platform"]
    np.testing.assert_allclose(written["centre_of_mass"], SPATIAL_C, rtol=1e-12)  # 7e-18
    drawn = perturb_masses(robot, jax.random.PRNGKey(3), 0.3, law="symmetric")
    k = float(drawn.mass) / m
    assert abs(k - 1.0) > 1e-3  # the draw does change the mass
    np.testing.assert_allclose(np.asarray(drawn.first_moment) / float(drawn.mass), SPATIAL_C,
                               rtol=1e-12)  # fmt: skip  # achieved 7e-18
    np.testing.assert_allclose(pf.centre_inertia(drawn), k * i_c, rtol=1e-12, atol=1e-16)  # 1e-17
