"""Robot description files (SPEC sections 3 and 6): the TOML format of a
:class:`~jaxcdpr.robot.Robot` and of its sensors' noise, read with every key checked
(:class:`RobotFileError` names the file and the key); written back by
:mod:`jaxcdpr.robot_writer`."""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import numbers
import os
import pathlib
import sys

import jax.numpy as jnp
import numpy as np

from jaxcdpr.robot import FRICTION_SPEED, PlatformError, Robot, make_robot

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "RobotFileError",
    "SensorNoise",
    "robot_from_dict",
    "sensor_noise_from_dict",
    "load_robot",
    "load_sensor_noise",
    "offset_centre_of_mass",
]


_TOP_KEYS = (
    "name",
    "gravity",
    "mass",
    "home",
    "tension_min",
    "tension_max",
    "cables",
    "sensors",
    "platform",
)
_CABLE_KEYS = (
    "exit_point",
    "winch_radius",
    "motor_inertia",
    "encoder_ppr",
    "encoder_mult",
    "l0",
    "friction_coulomb",
    "friction_viscous",
    "friction_speed",
    "attachment",
)
#: Keys of the ``[platform]`` table of a rigid platform (SPEC section 6), spatial and planar.
_PLATFORM_KEYS = {
    3: ("inertia", "home_orientation", "centre_of_mass"),
    2: ("inertia", "home_angle", "centre_of_mass"),
}
#: Keys of the ``[sensors]`` table: the noise of each sensor besides the encoders, with its unit
#: and what its list runs over (SPEC section 3).
SENSOR_KEYS = {
    "tension_sd": ("N", "cable"),
    "acceleration_sd": ("m/s^2", "axis"),
    "position_sd": ("m", "axis"),
    # rigid platforms only (SPEC section 6): "turn" runs over the 3 axes of rotation (planar: 1)
    "orientation_sd": ("rad", "turn"),
    "angle_sd": ("rad", "turn"),
    "gyro_sd": ("rad/s", "turn"),
}
#: Which platforms a rigid platform's sensor key belongs to: spatial (3) or planar (2) ones.
_PLATFORM_SENSOR_KEYS = {"orientation_sd": (3,), "angle_sd": (2,), "gyro_sd": (2, 3)}
#: Robots shipped in ``jaxcdpr/robots/``, loadable by name with :func:`load_robot`.
SHIPPED_ROBOTS = {
    "paper": "paper_cspr.toml",
    "paper_cspr": "paper_cspr.toml",
    "planar_3cable": "planar_3cable.toml",
    "spatial_8cable": "spatial_8cable.toml",
    "spatial_8cable_rigid": "spatial_8cable_rigid.toml",
    "spatial_8cable_suspended_rigid": "spatial_8cable_suspended_rigid.toml",
    "planar_4cable_bar": "planar_4cable_bar.toml",
}


@dataclasses.dataclass(frozen=True)
class SensorNoise:
    """Noise of the sensors besides the encoders (the robot file's ``[sensors]``, SPEC 3).

    Plain numbers (no JAX): what a file says. ``None`` where the file gives no noise for that
    sensor (its log columns can then not be used).

    Attributes:
      tension_sd: ``(n,)`` load-cell noise per cable, N.
      acceleration_sd: ``(d,)`` accelerometer noise per world axis (a rigid platform's: per
        body axis), m/s^2.
      position_sd: ``(d,)`` position-tracker noise per world axis, m.
      orientation_sd: ``(3,)`` a spatial platform's orientation tracker, rad per world axis
        (the rotation vector of its error, SPEC section 6).
      angle_sd: ``(1,)`` a planar platform's orientation tracker, rad.
      gyro_sd: ``(3,)`` (planar ``(1,)``) a platform's gyroscope, rad/s per body axis.
    """

    tension_sd: tuple[float, ...] | None = None
    acceleration_sd: tuple[float, ...] | None = None
    position_sd: tuple[float, ...] | None = None
    orientation_sd: tuple[float, ...] | None = None
    angle_sd: tuple[float, ...] | None = None
    gyro_sd: tuple[float, ...] | None = None


class RobotFileError(ValueError):
    """A robot description that cannot be used.

    The message is one line, ``"<file>: <key>: <what was expected>, got <value>"``, e.g.
    ``robot.toml: cables[2].winch_radius: expected a positive number (m), got -0.05``. Cables
    are numbered from 1 in the order of their ``[[cables]]`` tables, like ``theta_1 .. theta_n``.
    ``source`` and ``key`` hold the file and the key (``None`` where there is none).
    """

    def __init__(self, message: str, source: str | None = None, key: str | None = None):
        super().__init__(" ".join(str(message).splitlines()))
        self.source, self.key = source, key


def _is_number(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))


def robot_from_dict(data: dict, source: str = "<dict>") -> Robot:
    """Build a :class:`Robot` from a parsed robot description (the TOML of SPEC section 3).

    Args:
      data: the table: ``name`` (str, optional), ``gravity`` (optional, ``d`` numbers), ``mass``,
        ``home`` (``d`` numbers, ``d`` = 2 or 3), optionally ``tension_min`` and
        ``tension_max`` (N, the planner's limits: finite, ``0 <= tension_min < tension_max``)
        and ``cables``, a list of at least ``d`` tables
        with ``exit_point`` (``d`` numbers), ``winch_radius``, ``motor_inertia`` and optionally
        ``encoder_ppr``, ``encoder_mult`` (positive integers, default 150 and 4), ``l0``
        (a positive length overriding ``home`` for that cable), ``friction_coulomb`` (N m),
        ``friction_viscous`` (N m s/rad; both non-negative, default 0) and ``friction_speed``
        (rad/s, positive, default :data:`FRICTION_SPEED`); optionally ``sensors``, the noise of
        the other sensors (validated here, read by :func:`sensor_noise_from_dict`). A rigid
        platform (SPEC section 6) adds a ``platform`` table (``inertia``: a 3x3 list or 3
        principal moments, planar one number, kg m^2; optional ``home_orientation``, a unit
        quaternion ``[qw, qx, qy, qz]``, planar ``home_angle``, rad; optional
        ``centre_of_mass``, ``d`` numbers, m, platform frame: the frame's origin is then not
        the centre of mass, see :func:`offset_centre_of_mass`) and an ``attachment`` (``d``
        numbers, m, platform frame) in every cable; without ``platform`` no cable may give one.
        See :func:`make_robot` for what the values must satisfy.
      source: the file name used in error messages.

    Raises:
      RobotFileError: naming ``source``, the key and what was expected.
    """

    def fail(key, message):
        raise RobotFileError(f"{source}: {key}: {message}", source, key)

    def number(table, key, where, expected, check=lambda v: True, required=True):
        if key not in table:
            if required:
                fail(where, f"missing required key; expected {expected}")
            return None
        v = table[key]
        if not (_is_number(v) and math.isfinite(v) and check(v)):
            fail(where, f"expected {expected}, got {v!r}")
        return float(v)

    def integer(table, key, where, default):
        v = table.get(key, default)
        if not (isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_)) and v > 0):
            fail(where, f"expected a positive integer, got {v!r}")
        return int(v)

    def vector(v, where, d, unit="m"):
        if not (
            isinstance(v, (list, tuple))
            and len(v) == d
            and all(_is_number(x) and math.isfinite(x) for x in v)
        ):
            fail(where, f"expected a list of {d} finite numbers ({unit}), got {v!r}")
        return [float(x) for x in v]

    def check_keys(table, allowed, prefix, what):
        for key in table:
            if key not in allowed:
                fail(
                    f"{prefix}{key}",
                    f"unknown key; the keys allowed {what} are " + ", ".join(allowed),
                )

    if not isinstance(data, dict):
        raise RobotFileError(
            f"{source}: expected a table of keys, got {type(data).__name__}", source
        )
    if "centre_of_mass" in data:  # a [platform] key written at the top level
        fail(
            "centre_of_mass",
            "a key of the [platform] table (platform.centre_of_mass)"
            + (
                ": move it under [platform]"
                if "platform" in data
                else "; only a rigid platform has a centre of mass off its frame's origin, "
                "and this robot has no [platform] table (a point-mass end-effector)"
            ),
        )
    check_keys(data, _TOP_KEYS, "", "at the top level")
    for key in ("mass", "home", "cables"):
        if key not in data:
            fail(key, "missing required key")
    name = data.get("name", "robot")
    if not isinstance(name, str):
        fail("name", f"expected a string, got {name!r}")
    home = data["home"]
    if not (isinstance(home, (list, tuple)) and len(home) in (2, 3)):
        fail("home", f"expected a list of 2 (planar) or 3 (spatial) coordinates (m), got {home!r}")
    d = len(home)
    home = vector(home, "home", d)
    gravity = vector(data["gravity"], "gravity", d, "m/s^2") if "gravity" in data else None
    mass = number(data, "mass", "mass", "a positive number (kg)", lambda v: v > 0)
    t_low = number(
        data, "tension_min", "tension_min", "a finite tension >= 0 (N)", lambda v: v >= 0, False
    )
    t_high = number(
        data, "tension_max", "tension_max", "a finite tension > 0 (N)", lambda v: v > 0, False
    )
    if t_low is not None and t_high is not None and not t_low < t_high:
        fail("tension_max", f"expected more than tension_min = {t_low!r} N, got {t_high!r}")
    cables = data["cables"]
    if not (isinstance(cables, (list, tuple)) and all(isinstance(c, dict) for c in cables)):
        fail("cables", f"expected an array of [[cables]] tables, got {cables!r}")
    if len(cables) < d:
        fail(
            "cables",
            f"expected at least {d} [[cables]] tables for a {d}D robot "
            f"(d = len(home)), got {len(cables)}",
        )
    cols = {k: [] for k in _CABLE_KEYS}
    for i, cable in enumerate(cables, start=1):
        at = f"cables[{i}]."
        check_keys(cable, _CABLE_KEYS, at, "in a cable")
        if "exit_point" not in cable:
            fail(at + "exit_point", f"missing required key; expected a list of {d} numbers (m)")
        cols["exit_point"].append(vector(cable["exit_point"], at + "exit_point", d))
        cols["winch_radius"].append(
            number(
                cable, "winch_radius", at + "winch_radius", "a positive number (m)", lambda v: v > 0
            )
        )
        cols["motor_inertia"].append(
            number(
                cable,
                "motor_inertia",
                at + "motor_inertia",
                "a non-negative number (kg m^2)",
                lambda v: v >= 0,
            )
        )
        cols["encoder_ppr"].append(integer(cable, "encoder_ppr", at + "encoder_ppr", 150))
        cols["encoder_mult"].append(integer(cable, "encoder_mult", at + "encoder_mult", 4))
        l0 = number(cable, "l0", at + "l0", "a positive length (m)", lambda v: v > 0, False)
        cols["l0"].append(math.nan if l0 is None else l0)
        for key, unit in (("friction_coulomb", "N m"), ("friction_viscous", "N m s/rad")):
            value = number(
                cable, key, at + key, f"a non-negative number ({unit})", lambda v: v >= 0, False
            )
            cols[key].append(0.0 if value is None else value)
        speed = number(
            cable,
            "friction_speed",
            at + "friction_speed",
            "a positive number (rad/s)",
            lambda v: v > 0,
            False,
        )
        cols["friction_speed"].append(FRICTION_SPEED if speed is None else speed)
    a = np.asarray(cols["exit_point"])
    for i in range(len(a)):
        for j in range(i + 1, len(a)):
            if np.linalg.norm(a[i] - a[j]) < 1e-9:
                fail(
                    f"cables[{i + 1}].exit_point and cables[{j + 1}].exit_point",
                    f"expected distinct exit points, both are {a[i].tolist()}",
                )
        if np.linalg.norm(a[i] - np.asarray(home)) < 1e-9:
            fail(
                "home",
                f"expected a point off the exit points, coincides with "
                f"cables[{i + 1}].exit_point {a[i].tolist()}",
            )
    l0 = None if all(math.isnan(x) for x in cols["l0"]) else cols["l0"]
    _sensor_table(data.get("sensors", {}), len(cables), d, source, "platform" in data)
    platform = _platform_table(data, cables, d, fail, vector, check_keys)
    centre = platform.pop("centre_of_mass", None)
    try:
        robot = make_robot(
            a,
            cols["winch_radius"],
            cols["motor_inertia"],
            mass,
            home,
            gravity=gravity,
            l0=l0,
            encoder_ppr=cols["encoder_ppr"],
            encoder_mult=cols["encoder_mult"],
            friction_coulomb=cols["friction_coulomb"],
            friction_viscous=cols["friction_viscous"],
            friction_speed=cols["friction_speed"],
            name=name,
            tension_min=t_low,
            tension_max=t_high,
            **platform,
        )
    except PlatformError as e:
        key = {"attachments": "cables", "inertia": "platform.inertia"}.get(
            e.key, "platform." + ("home_orientation" if d == 3 else "home_angle")
        )
        raise RobotFileError(f"{source}: {key}: {e.detail}", source, key) from e
    except ValueError as e:
        raise RobotFileError(f"{source}: {e}", source) from e
    return robot if centre is None else offset_centre_of_mass(robot, centre)


def offset_centre_of_mass(robot: Robot, centre_of_mass) -> Robot:
    """``robot`` (a rigid platform whose ``inertia`` is about its centre of mass, ``first_moment
    = None``) with its centre of mass at ``c = centre_of_mass`` (``(d,)``, m, platform frame)
    instead of the frame's origin ``O``: what a robot file's ``platform.centre_of_mass`` means.

    The frame, its origin (the pose, ``home``) and the attachments stay; the returned robot has
    :attr:`~jaxcdpr.robot.Robot.first_moment` ``s = m c`` and, as that field requires, the
    inertia about ``O`` by the parallel-axis theorem, ``I_O = I_C + m (|c|^2 I - c c^T)``
    (planar ``I_C + m |c|^2``). :func:`jaxcdpr.platforms.centre_inertia` gives ``I_C`` back.
    Plain numbers (numpy, float64), for building a robot, not for tracing.
    """
    if not robot.rigid or robot.first_moment is not None:
        raise ValueError(
            "offset_centre_of_mass: expected a rigid platform whose inertia is about its "
            "centre of mass (first_moment None)"
        )
    c = np.asarray(centre_of_mass, dtype=float)
    m, inertia = float(robot.mass), np.asarray(robot.inertia, dtype=float)
    dtype = robot.inertia.dtype
    if robot.d == 3:
        about_origin = inertia + m * (np.dot(c, c) * np.eye(3) - np.outer(c, c))
    else:
        about_origin = inertia + m * np.dot(c, c)
    return dataclasses.replace(
        robot,
        inertia=jnp.asarray(about_origin, dtype),
        first_moment=jnp.asarray(m * c, dtype),
    )


def _platform_table(data: dict, cables: list, d: int, fail, vector, check_keys) -> dict:
    """``make_robot``'s platform arguments from ``[platform]`` and the cables' ``attachment``
    (empty for a point mass), the keys' presence and shapes checked (values by make_robot)."""
    has = ["attachment" in cable for cable in cables]
    if "platform" not in data:
        if any(has):
            i = has.index(True) + 1
            fail(
                f"cables[{i}].attachment",
                "only a rigid platform has attachments: add a [platform] table with its "
                "inertia, or remove the attachments",
            )
        return {}
    table = data["platform"]
    if not isinstance(table, dict):
        fail("platform", f"expected a table ([platform]), got {table!r}")
    check_keys(table, _PLATFORM_KEYS[d], "platform.", f"in [platform] of a {d}D robot")
    if not all(has):
        i = has.index(False) + 1
        fail(
            f"cables[{i}].attachment",
            f"missing required key (a [platform] robot gives every cable its attachment); "
            f"expected a list of {d} numbers (m, platform frame)",
        )
    attachments = [
        vector(cable["attachment"], f"cables[{i}].attachment", d)
        for i, cable in enumerate(cables, start=1)
    ]
    if "inertia" not in table:
        fail("platform.inertia", "missing required key; expected the inertia (kg m^2)")
    inertia = table["inertia"]
    if d == 3:
        ok = isinstance(inertia, list) and (
            (len(inertia) == 3 and all(_is_number(v) for v in inertia))
            or (
                len(inertia) == 3
                and all(
                    isinstance(row, list) and len(row) == 3 and all(_is_number(v) for v in row)
                    for row in inertia
                )
            )
        )
        expected = "a 3x3 list or 3 principal moments [Ixx, Iyy, Izz] (kg m^2)"
    else:
        ok = _is_number(inertia)
        expected = "one number (kg m^2, about the axis normal to the plane)"
    if not ok:
        fail("platform.inertia", f"expected {expected}, got {inertia!r}")
    key = "home_orientation" if d == 3 else "home_angle"
    orientation = table.get(key)
    if orientation is not None:
        if d == 3:
            orientation = vector(orientation, "platform.home_orientation", 4, "[qw, qx, qy, qz]")
        elif not (_is_number(orientation) and math.isfinite(orientation)):
            fail("platform.home_angle", f"expected one angle (rad), got {orientation!r}")
    out = {"attachments": attachments, "inertia": inertia, "home_orientation": orientation}
    if "centre_of_mass" in table:
        out["centre_of_mass"] = vector(
            table["centre_of_mass"], "platform.centre_of_mass", d, "m, platform frame"
        )
    return out


def _sensor_table(table, n: int, d: int, source: str, rigid: bool = False) -> SensorNoise:
    """The ``[sensors]`` table of a robot with ``n`` cables in ``d`` dimensions (``rigid``: with
    a platform), validated."""

    def fail(key, message):
        raise RobotFileError(f"{source}: {key}: {message}", source, key)

    if not isinstance(table, dict):
        fail("sensors", f"expected a table ([sensors]) of noise levels, got {table!r}")
    values = {}
    for key, value in table.items():
        if key not in SENSOR_KEYS:
            fail(
                f"sensors.{key}",
                "unknown key; the keys allowed in [sensors] are " + ", ".join(SENSOR_KEYS),
            )
        unit, per = SENSOR_KEYS[key]
        if key in _PLATFORM_SENSOR_KEYS and not (rigid and d in _PLATFORM_SENSOR_KEYS[key]):
            kind = (
                "spatial "
                if _PLATFORM_SENSOR_KEYS[key] == (3,)
                else ("planar " if _PLATFORM_SENSOR_KEYS[key] == (2,) else "")
            )
            have = f"a {d}D rigid platform" if rigid else "a point-mass end-effector"
            other = {
                "orientation_sd": "; a planar platform's tracker is angle_sd",
                "angle_sd": "; a spatial platform's tracker is orientation_sd",
            }
            fail(
                f"sensors.{key}",
                f"only a {kind}rigid platform ([platform] table) has this "
                f"sensor; this robot has {have}{other.get(key, '') if rigid else ''}",
            )
        size = n if per == "cable" else (d if per == "axis" else (3 if d == 3 else 1))
        per = "axis of rotation" if per == "turn" else per
        expected = f"a positive standard deviation ({unit}) or a list of {size} (one per {per})"
        items = value if isinstance(value, list) else [value] * size
        if not (
            len(items) == size and all(_is_number(v) and math.isfinite(v) and v > 0 for v in items)
        ):
            fail(f"sensors.{key}", f"expected {expected}, got {value!r}")
        values[key] = tuple(float(v) for v in items)
    return SensorNoise(**values)


def sensor_noise_from_dict(data: dict, source: str = "<dict>") -> SensorNoise:
    """The noise of the sensors besides the encoders, from a parsed robot description.

    Args:
      data: the robot's table (SPEC section 3), validated whole by :func:`robot_from_dict`;
        its optional ``[sensors]`` table holds ``tension_sd`` (N, per cable),
        ``acceleration_sd`` (m/s^2, per world axis) and ``position_sd`` (m, per world axis),
        each a positive number (every cable or axis alike) or a list of ``n`` or ``d``; a
        rigid platform's also ``orientation_sd`` (rad, 3 world axes; planar ``angle_sd``, one)
        and ``gyro_sd`` (rad/s, 3 body axes; planar one), SPEC section 6.
      source: the file name used in error messages.

    Returns:
      :class:`SensorNoise`, ``None`` for each sensor the table does not mention.

    Raises:
      RobotFileError: naming ``source`` and the key (e.g. ``sensors.tension_sd``).
    """
    robot = robot_from_dict(data, source)
    return _sensor_table(data.get("sensors", {}), robot.n, robot.d, source, robot.rigid)


def _read_robot_file(path) -> tuple[dict, str]:
    """The parsed TOML of a robot file or shipped robot, and the name used in messages."""
    if isinstance(path, str) and path in SHIPPED_ROBOTS:
        resource = importlib.resources.files("jaxcdpr.robots") / SHIPPED_ROBOTS[path]
        source, read = SHIPPED_ROBOTS[path], resource.read_bytes
    else:
        source = os.fspath(path)
        read = pathlib.Path(path).read_bytes
        if not os.path.isfile(path):
            raise RobotFileError(
                f"{source}: no such robot file (expected a TOML file, or "
                f"one of the shipped names {', '.join(SHIPPED_ROBOTS)})",
                source,
            )
    try:
        return tomllib.loads(read().decode("utf-8")), source
    except OSError as e:
        raise RobotFileError(
            f"{source}: cannot read the robot file: {e.strerror or e}", source
        ) from e
    except UnicodeDecodeError as e:
        raise RobotFileError(f"{source}: expected UTF-8 text (TOML): {e}", source) from e
    except tomllib.TOMLDecodeError as e:
        raise RobotFileError(f"{source}: TOML syntax error: {e}", source) from e


def load_robot(path: str | os.PathLike) -> Robot:
    """Load a robot description file (TOML, SPEC section 3).

    Args:
      path: the file, or the name of a shipped robot: ``"paper"`` (the robot of
        :func:`paper_robot`, ``jaxcdpr/robots/paper_cspr.toml``), ``"planar_3cable"`` or
        ``"spatial_8cable"``.

    Raises:
      RobotFileError: for a missing or unreadable file, a TOML syntax error (with the parser's
        line and column) or a bad description (see :func:`robot_from_dict`; a bad
        ``[sensors]`` table too, although the robot does not hold it: see
        :func:`load_sensor_noise`).
    """
    data, source = _read_robot_file(path)
    return robot_from_dict(data, source)


def load_sensor_noise(path: str | os.PathLike) -> SensorNoise:
    """The ``[sensors]`` table of a robot file: the noise of its load cells, accelerometer and
    position tracker (SPEC section 3; see :func:`sensor_noise_from_dict`).

    Args:
      path: as :func:`load_robot`.

    Raises:
      RobotFileError: as :func:`load_robot`.
    """
    data, source = _read_robot_file(path)
    return sensor_noise_from_dict(data, source)
