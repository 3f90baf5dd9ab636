"""Writing a robot description file (SPEC section 3): :func:`robot_to_toml` (the TOML text,
which :func:`jaxcdpr.robot_files.load_robot` reads back to the same robot) and
:func:`save_robot`."""

from __future__ import annotations

import json
import math
import os
import pathlib
import sys

import numpy as np

from jaxcdpr.robot import Robot
from jaxcdpr.robot_files import SENSOR_KEYS, SensorNoise

if sys.version_info >= (3, 11):
    pass
else:  # pragma: no cover
    pass

__all__ = [
    "centre_inertia_numbers",
    "robot_to_toml",
    "save_robot",
]


def _toml_float(value: float, key: str) -> str:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{key}: expected a finite number to write, got {v}")
    return repr(v)  # the shortest text that reads back to the same double


def _toml_list(values, key: str) -> str:
    return "[" + ", ".join(_toml_float(v, key) for v in np.asarray(values).ravel()) + "]"


def centre_inertia_numbers(robot: Robot) -> tuple[np.ndarray, np.ndarray | None]:
    """A rigid platform's inertia about its centre of mass (platform frame, float64) and that
    centre ``c = s / m`` (``None`` where ``robot.first_moment`` is: the frame's origin), as a
    robot file gives them: the inverse of
    :func:`jaxcdpr.robot_files.offset_centre_of_mass`, ``I_C = I_O - m (|c|^2 I - c c^T)``
    (planar ``I_O - m |c|^2``)."""
    inertia = np.asarray(robot.inertia, dtype=float)
    if robot.first_moment is None:
        return inertia, None
    m = float(robot.mass)
    c = np.asarray(robot.first_moment, dtype=float) / m
    if robot.d == 3:
        return inertia - m * (np.dot(c, c) * np.eye(3) - np.outer(c, c)), c
    return inertia - m * np.dot(c, c), c


def robot_to_toml(
    robot: Robot, *, comment: str | None = None, sensors: SensorNoise | None = None
) -> str:
    """A robot description file (TOML, SPEC section 3) that :func:`load_robot` reads back as
    ``robot``, every number to the last bit.

    Every cable gets its ``l0`` (so the lengths at zero reading survive a change of exit
    points or radii) and its ``friction_coulomb``, ``friction_viscous`` and
    ``friction_speed``; a rigid platform its ``[platform]`` table (the inertia as a 3x3 list,
    ``home_orientation`` or planar ``home_angle``) and every cable's ``attachment``; the
    planner's ``tension_min`` / ``tension_max`` where the robot has them. A platform with a
    ``first_moment`` ``s`` (its centre of mass off the frame's origin, e.g. a file's
    ``centre_of_mass``, or :func:`jaxcdpr.platforms.point_payload`) gets ``centre_of_mass = s /
    m`` and the inertia about that centre (:func:`jaxcdpr.platforms.centre_inertia`), as the
    file means them; those read back equal to rounding (a few ulp), not bit for bit. Encoder
    counts per revolution ``N`` are written as ``encoder_ppr = N / 4`` in 4x mode where ``N``
    is a multiple of 4, else as ``encoder_ppr = N`` and ``encoder_mult = 1``.

    Args:
      robot: one robot (not a batch), with no ``external_force`` (a robot file cannot hold
        one: it comes from an observer or :func:`scale_masses`).
      comment: lines written as ``#`` comments at the top.
      sensors: the ``[sensors]`` table to write (e.g. :func:`load_sensor_noise` of the file
        ``robot`` came from; a robot does not hold it); none if ``None`` or empty.

    Raises:
      ValueError: for a batched robot, an external force, non-integer counts per revolution
        or a non-finite number.
    """
    if np.ndim(robot.mass) != 0:
        raise ValueError(f"robot: expected one robot, got a batch of shape {np.shape(robot.mass)}")
    if np.any(np.asarray(robot.external_force) != 0):
        raise ValueError(
            "external_force: a robot file has no external force (expected zero, got "
            f"{np.asarray(robot.external_force).tolist()})"
        )
    lines = [f"# {line}".rstrip() for line in (comment or "").splitlines()]
    lines += [
        f"name = {json.dumps(robot.name)}",
        f"gravity = {_toml_list(robot.gravity, 'gravity')}  # m/s^2",
        f"mass = {_toml_float(robot.mass, 'mass')}  # kg",
        f"home = {_toml_list(robot.home, 'home')}  # m",
    ]
    for key in ("tension_min", "tension_max"):
        value = getattr(robot, key)
        if value is not None:
            lines.append(f"{key} = {_toml_float(value, key)}  # N, the planner's limit")
    counts = np.asarray(robot.counts_per_rev, dtype=float)
    for i in range(robot.n):
        key = f"cables[{i + 1}]"
        n_counts = counts[i]
        if not (n_counts > 0 and float(n_counts).is_integer()):
            raise ValueError(f"{key}: expected whole encoder counts per revolution, got {n_counts}")
        ppr, mult = (int(n_counts) // 4, 4) if int(n_counts) % 4 == 0 else (int(n_counts), 1)
        cable = [
            ("exit_point", _toml_list(robot.exit_points[i], key), "m"),
            ("winch_radius", _toml_float(robot.winch_radius[i], key), "m"),
            ("motor_inertia", _toml_float(robot.motor_inertia[i], key), "kg m^2"),
            ("encoder_ppr", str(ppr), ""),
            ("encoder_mult", str(mult), ""),
            ("l0", _toml_float(robot.l0[i], key), "m, length at zero reading"),
            ("friction_coulomb", _toml_float(robot.friction_coulomb[i], key), "N m"),
            ("friction_viscous", _toml_float(robot.friction_viscous[i], key), "N m s/rad"),
            ("friction_speed", _toml_float(robot.friction_speed[i], key), "rad/s"),
        ]
        if robot.rigid:
            cable.append(("attachment", _toml_list(robot.attachments[i], key), "m, platform frame"))
        lines += ["", "[[cables]]"]
        lines += [f"{k} = {v}" + (f"  # {unit}" if unit else "") for k, v, unit in cable]
    if robot.rigid:
        inertia, centre = centre_inertia_numbers(robot)
        lines += ["", "[platform]"]
        if centre is not None:
            com = _toml_list(centre, "platform.centre_of_mass")
            lines.append(f"centre_of_mass = {com}  # m, platform frame (not the frame's origin)")
        if robot.d == 3:
            rows = ", ".join(_toml_list(row, "platform.inertia") for row in inertia)
            lines.append(f"inertia = [{rows}]  # kg m^2, about the centre of mass")
            orientation = _toml_list(robot.home_orientation, "platform.home_orientation")
            lines.append(f"home_orientation = {orientation}  # [qw, qx, qy, qz]")
        else:
            lines.append(f"inertia = {_toml_float(inertia, 'platform.inertia')}  # kg m^2")
            angle = _toml_float(robot.home_orientation, "platform.home_angle")
            lines.append(f"home_angle = {angle}  # rad")
    noise = {} if sensors is None else {k: getattr(sensors, k) for k in SENSOR_KEYS}
    noise = {k: v for k, v in noise.items() if v is not None}
    if noise:
        lines += ["", "[sensors]"]
        lines += [
            f"{k} = {_toml_list(v, 'sensors.' + k)}  # {SENSOR_KEYS[k][0]}"
            for k, v in noise.items()
        ]
    return "\n".join(lines) + "\n"


def save_robot(
    robot: Robot,
    path: str | os.PathLike,
    *,
    comment: str | None = None,
    sensors: SensorNoise | None = None,
) -> None:
    """Write ``robot`` as a robot description file (:func:`robot_to_toml`; the whole text is
    made before anything is written)."""
    text = robot_to_toml(robot, comment=comment, sensors=sensors)
    pathlib.Path(path).write_text(text, encoding="utf-8")
