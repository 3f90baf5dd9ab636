"""Tests of the robot description: the TOML loader, the pytree, and mass scaling."""

import importlib.resources
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcdpr.robot import Robot, generalized_force, paper_robot, scale_masses
from jaxcdpr.robot_files import RobotFileError, load_robot, robot_from_dict

SHIPPED = importlib.resources.files("jaxcdpr.robots")
FIELDS = (
    "exit_points",
    "winch_radius",
    "l0",
    "motor_inertia",
    "mass",
    "gravity",
    "home",
    "counts_per_rev",
)


def _value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return repr(v)  # int, float (inf and nan are TOML too)


def to_toml(data: dict) -> str:
    """A tiny TOML writer for robot descriptions (top-level values and [[cables]])."""
    lines = [f"{k} = {_value(v)}" for k, v in data.items() if k != "cables"]
    cables = data.get("cables", [])
    if not isinstance(cables, list) or not all(isinstance(c, dict) for c in cables):
        return "\n".join(lines + [f"cables = {_value(cables)}"]) + "\n"
    for cable in cables:
        lines += ["", "[[cables]]"] + [f"{k} = {_value(v)}" for k, v in cable.items()]
    return "\n".join(lines) + "\n"


def paper_dict() -> dict:
    corners = [[0.0, 0.0, 1.89], [1.775, 0.0, 1.89], [1.775, 1.69, 1.89], [0.0, 1.69, 1.89]]
    return {
        "name": "paper-cspr",
        "gravity": [0.0, 0.0, -9.81],
        "mass": 3.0,
        "home": [0.8875, 0.8425, 0.945],
        "cables": [
            {
                "exit_point": a,
                "winch_radius": 0.05,
                "motor_inertia": 5.12e-4,
                "encoder_ppr": 150,
                "encoder_mult": 4,
            }
            for a in corners
        ],
    }


def assert_robots_equal(r1: Robot, r2: Robot):
    assert r1.name == r2.name
    for field in FIELDS:
        # both robots come out of make_robot (the same program) from the same decimal numbers
        np.testing.assert_allclose(
            getattr(r1, field), getattr(r2, field), rtol=0, atol=1e-15, err_msg=field
        )


# ---------------------------------------------------------------------------- shipped files


def test_paper_file_equals_paper_robot():
    expected = paper_robot()
    by_name = load_robot("paper")
    with importlib.resources.as_file(SHIPPED / "paper_cspr.toml") as path:
        by_path = load_robot(path)
        by_str = load_robot(str(path))
    for robot in (by_name, by_path, by_str):
        assert_robots_equal(robot, expected)
        assert (robot.n, robot.d) == (4, 3)
        np.testing.assert_allclose(
            robot.l0,
            np.linalg.norm(np.asarray(robot.home) - np.asarray(robot.exit_points), axis=-1),
            rtol=1e-12,
        )
    np.testing.assert_array_equal(by_name.counts_per_rev, 600.0)


@pytest.mark.parametrize(
    "file, n, d",
    [("planar_3cable.toml", 3, 2), ("spatial_8cable.toml", 8, 3),
     ("spatial_8cable_rigid.toml", 8, 3), ("spatial_8cable_suspended_rigid.toml", 8, 3),
     ("planar_4cable_bar.toml", 4, 2)],
)  # fmt: skip
def test_example_files_load(file, n, d):
    with importlib.resources.as_file(SHIPPED / file) as path:
        robot = load_robot(path)
    assert (robot.n, robot.d) == (n, d)
    assert robot.gravity.shape == (d,) and float(robot.gravity[-1]) == -9.81
    a, home = np.asarray(robot.exit_points), np.asarray(robot.home)
    # home inside the frame (a suspended robot's exit points are all above it)
    assert np.all(home[:-1] > a.min(0)[:-1]) and np.all(home < a.max(0))
    assert home[-1] > a.min(0)[-1] or np.ptp(a[:, -1]) == 0
    b = 0.0  # a platform's attachments; the shipped ones are at rest unturned at home
    if robot.rigid:
        b = np.asarray(robot.attachments)
        assert np.allclose(np.ravel(robot.home_orientation), [1.0, 0, 0, 0] if d == 3 else [0])
    np.testing.assert_allclose(robot.l0, np.linalg.norm(a - home - b, axis=-1))


# ---------------------------------------------------------------------------- bad files


def _set(path, value):
    """A mutator setting ``data[path[0]][path[1]]...`` (``value=KeyError`` deletes it)."""

    def mutate(data):
        target = data
        for k in path[:-1]:
            target = target[k]
        if value is KeyError:
            del target[path[-1]]
        else:
            target[path[-1]] = value

    return mutate


BAD = [
    # (id, mutator or raw TOML text, strings the message must contain)
    ("unknown-top-key", _set(["colour"], "red"), ["colour", "allowed", "mass"]),
    (
        "unknown-cable-key",
        _set(["cables", 1, "radius"], 0.05),
        ["cables[2].radius", "allowed", "winch_radius"],
    ),
    ("missing-mass", _set(["mass"], KeyError), ["mass", "missing"]),
    ("missing-home", _set(["home"], KeyError), ["home", "missing"]),
    (
        "missing-radius",
        _set(["cables", 2, "winch_radius"], KeyError),
        ["cables[3].winch_radius", "missing"],
    ),
    (
        "missing-exit-point",
        _set(["cables", 0, "exit_point"], KeyError),
        ["cables[1].exit_point", "missing"],
    ),
    ("string-mass", _set(["mass"], "3.0"), ["mass", "positive number", "'3.0'"]),
    (
        "bool-inertia",
        _set(["cables", 0, "motor_inertia"], True),
        ["cables[1].motor_inertia", "non-negative number", "True"],
    ),
    ("string-name", _set(["name"], 3), ["name", "string"]),
    (
        "short-exit-point",
        _set(["cables", 1, "exit_point"], [1.0, 2.0]),
        ["cables[2].exit_point", "3 finite numbers"],
    ),
    (
        "string-in-exit-point",
        _set(["cables", 1, "exit_point"], [1.0, "x", 2.0]),
        ["cables[2].exit_point", "3 finite numbers"],
    ),
    ("gravity-length", _set(["gravity"], [0.0, -9.81]), ["gravity", "3 finite numbers"]),
    ("zero-mass", _set(["mass"], 0.0), ["mass", "positive number (kg)", "0.0"]),
    (
        "negative-radius",
        _set(["cables", 1, "winch_radius"], -0.05),
        ["cables[2].winch_radius: expected a positive number (m), got -0.05"],
    ),
    (
        "negative-inertia",
        _set(["cables", 3, "motor_inertia"], -1e-4),
        ["cables[4].motor_inertia", "non-negative"],
    ),
    ("infinite-mass", _set(["mass"], math.inf), ["mass", "inf"]),
    ("nan-home", _set(["home"], [0.8875, math.nan, 0.945]), ["home", "finite"]),
    (
        "coincident-exit-points",
        _set(["cables", 2, "exit_point"], [0.0, 0.0, 1.89]),
        ["cables[1].exit_point", "cables[3].exit_point", "distinct"],
    ),
    ("home-on-exit-point", _set(["home"], [0.0, 1.69, 1.89]), ["home", "cables[4].exit_point"]),
    (
        "too-few-cables",
        lambda data: data.update(cables=data["cables"][:2]),
        ["cables", "at least 3", "got 2"],
    ),
    (
        "planar-too-few-cables",
        lambda data: data.update(
            home=[1.0, 0.5],
            gravity=[0.0, -9.81],
            cables=[{"exit_point": [0.0, 0.0], "winch_radius": 0.03, "motor_inertia": 2e-4}],
        ),
        ["cables", "at least 2", "got 1"],
    ),
    ("4d-home", _set(["home"], [1.0, 1.0, 1.0, 1.0]), ["home", "2 (planar) or 3 (spatial)"]),
    ("1d-home", _set(["home"], [1.0]), ["home", "2 (planar) or 3 (spatial)"]),
    ("zero-ppr", _set(["cables", 0, "encoder_ppr"], 0), ["cables[1].encoder_ppr", "integer"]),
    (
        "float-mult",
        _set(["cables", 1, "encoder_mult"], 4.5),
        ["cables[2].encoder_mult", "positive integer"],
    ),
    ("negative-l0", _set(["cables", 0, "l0"], -1.0), ["cables[1].l0", "positive length"]),
    ("cables-not-tables", _set(["cables"], [1, 2, 3]), ["cables", "[[cables]] tables"]),
    ("syntax-error", 'name = "paper-cspr"\nmass = 3.0 kg\n', ["TOML syntax error", "line 2"]),
]


@pytest.mark.parametrize("bad, expected", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_file_is_refused(tmp_path, monkeypatch, bad, expected):
    if callable(bad):
        data = paper_dict()
        bad(data)
        bad = to_toml(data)
    (tmp_path / "robot.toml").write_text(bad)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(RobotFileError) as info:
        load_robot("robot.toml")
    message = str(info.value)
    assert message.startswith("robot.toml: ")
    assert "\n" not in message
    for text in expected:
        assert text in message
    assert isinstance(info.value, ValueError)


def test_missing_file(tmp_path):
    path = tmp_path / "absent.toml"
    with pytest.raises(RobotFileError, match="absent.toml: no such robot file"):
        load_robot(path)
    with pytest.raises(RobotFileError, match="no such robot file"):
        load_robot(tmp_path)  # a directory is not a robot file


def test_good_dict_round_trips(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text(to_toml(paper_dict()))
    assert_robots_equal(load_robot(path), paper_robot())
    assert_robots_equal(robot_from_dict(paper_dict()), paper_robot())
    with pytest.raises(RobotFileError, match="^<dict>: mass: "):
        data = paper_dict()
        data["mass"] = -1.0
        robot_from_dict(data)


def test_defaults():
    data = paper_dict()
    del data["name"], data["gravity"]
    for cable in data["cables"]:
        del cable["encoder_ppr"], cable["encoder_mult"]
    robot = robot_from_dict(data)
    assert robot.name == "robot"
    np.testing.assert_array_equal(robot.gravity, [0.0, 0.0, -9.81])
    np.testing.assert_array_equal(robot.counts_per_rev, 600.0)
    with importlib.resources.as_file(SHIPPED / "planar_3cable.toml") as path:
        planar = load_robot(path)
    np.testing.assert_array_equal(planar.gravity, [0.0, -9.81])


def test_l0_override():
    data = paper_dict()
    data["cables"][1]["l0"] = 1.52
    data["cables"][2]["encoder_ppr"] = 500
    robot = robot_from_dict(data)
    nominal = paper_robot()
    np.testing.assert_allclose(robot.l0, [nominal.l0[0], 1.52, nominal.l0[2], nominal.l0[3]])
    np.testing.assert_array_equal(robot.counts_per_rev, [600.0, 600.0, 2000.0, 600.0])


# ---------------------------------------------------------------------------- pytree


def test_robot_is_a_pytree():
    robot = paper_robot()
    leaves = jax.tree_util.tree_leaves(robot)
    assert len(leaves) == 12 and all(isinstance(x, jax.Array) for x in leaves)
    r2 = scale_masses(robot, 1.5, 1.0, keep_weight=False)
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), robot, r2)
    assert batch.name == robot.name and batch.exit_points.shape == (2, 4, 3)
    np.testing.assert_allclose(jax.vmap(lambda r: r.mass * 2)(batch), [6.0, 9.0])
    weights = jax.vmap(lambda r: generalized_force(r, jnp.zeros(r.n), jnp.zeros(r.n))[:3])(batch)
    np.testing.assert_allclose(weights[:, 2], [-3.0 * 9.81, -4.5 * 9.81])
    grad = jax.grad(lambda r: jnp.sum(r.mass * r.gravity))(robot)
    assert isinstance(grad, Robot)
    np.testing.assert_allclose(grad.mass, -9.81)


def test_scale_masses():
    robot = paper_robot()
    kept = scale_masses(robot, 1.2, 1.1, keep_weight=True)
    np.testing.assert_allclose(kept.mass, 3.6)
    # The weight stays nominal through an explicit force; gravity keeps its meaning.
    np.testing.assert_allclose(kept.gravity, robot.gravity)
    load = generalized_force(kept, jnp.zeros(4), jnp.zeros(4))[:3]
    np.testing.assert_allclose(load, robot.mass * robot.gravity, rtol=1e-12)
    np.testing.assert_allclose(kept.external_force, (3.0 - 3.6) * robot.gravity, rtol=1e-12)
    np.testing.assert_allclose(kept.motor_inertia, 1.1 * 5.12e-4)
    scaled = scale_masses(robot, 1.2, 1.0, keep_weight=False)
    np.testing.assert_allclose(scaled.mass, 3.6)
    np.testing.assert_allclose(scaled.gravity, robot.gravity)
    np.testing.assert_allclose(scaled.mass * scaled.gravity, 1.2 * robot.mass * robot.gravity)
    np.testing.assert_allclose(scaled.external_force, 0.0)
    np.testing.assert_allclose(scaled.motor_inertia, robot.motor_inertia)
