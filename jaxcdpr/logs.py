"""Measurement logs and estimate files in CSV (SPEC section 3).

A log has a header row, then one row per sample: ``t`` (s, increasing), the encoder
readings of any subset of the motors as ``theta_i`` (rad) or ``count_i`` (integer counts), and
``tau_1 .. tau_n`` (N m), in any column order (``t`` usually first). Extra columns are ignored;
a UTF-8 byte-order mark (Excel's "CSV UTF-8") is accepted. An empty or non-finite reading means
"no measurement at that step"; an empty or non-finite torque is an error, and so is a finite
but absurd number (an angle or torque above :data:`MAX_MAGNITUDE` in size). Logs are read in chunks
(:func:`iter_log`), so a log of millions of rows is processed in bounded memory.

The steps of ``t`` may vary, as a real controller's logger writes them (jitter of a
non-real-time logger, dropped rows): the observer steps by each row's actual interval
(:meth:`Log.intervals`), with the log's median step as its nominal one (:attr:`Log.dt`). A time
that goes backwards or repeats, or a step more than :data:`MAX_STEP_FACTOR` times the median
(a gap, or two logs concatenated), is refused naming the line.

The other sensors have optional columns (:func:`sensor_columns`): ``tension_1 .. tension_n``
(N, load cells), ``acc_x, acc_y[, acc_z]`` (m/s^2, an accelerometer's specific force) and
``pos_x, pos_y[, pos_z]`` (m, a position tracker), all of a sensor's columns together; an empty
cell is a missing sample of that sensor alone (sensors run at their own rates).

A robot with a rigid platform (SPEC section 6) has two more (:data:`PLATFORM_SENSORS`): an
orientation tracker ``quat_w, quat_x, quat_y, quat_z`` (planar ``phi``) and a gyroscope
``gyro_x, gyro_y, gyro_z`` (planar ``gyro_z``), which ``jaxcdpr simulate`` writes; its truth
and estimate files carry the pose and twist (:func:`estimate_columns`, :func:`read_pose_truth`).
"""

from __future__ import annotations

import csv
import math
import re
import types
from collections.abc import Iterator, Mapping, Sequence
from typing import NamedTuple

import numpy as np

from jaxcdpr.robot import Robot
from jaxcdpr.robot_files import SensorNoise

__all__ = [
    "LogFileError",
    "Log",
    "MAX_STEP_FACTOR",
    "read_log",
    "estimate_columns",
    "iter_log",
    "log_columns",
    "LOG_SENSORS",
    "PLATFORM_SENSORS",
    "QUATERNION_NORM_TOLERANCE",
    "robot_sensors",
    "noise_key",
    "sensor_columns",
    "PoseTruth",
    "read_pose_truth",
    "read_truth_columns",
]

_SENSOR = re.compile(r"^(theta|count|tau)_(\d+)$")

#: The sensors besides the encoders a log may carry, in the order of
#: :data:`jaxcdpr.measurements.SENSORS`, each with its noise's field of
#: :class:`~jaxcdpr.robot_files.SensorNoise` (the key in the robot file's ``[sensors]``).
LOG_SENSORS = {
    "tension": "tension_sd",
    "acceleration": "acceleration_sd",
    "position": "position_sd",
}
#: The sensors only a rigid platform has (SPEC section 6), with their noise's field of
#: :class:`~jaxcdpr.robot_files.SensorNoise` (spatial; a planar platform's tracker: ``angle_sd``).
PLATFORM_SENSORS = {"orientation": "orientation_sd", "gyroscope": "gyro_sd"}
_WHAT = {
    "tension": "load cells",
    "acceleration": "accelerometer",
    "position": "position tracker",
    "orientation": "orientation tracker",
    "gyroscope": "gyroscope",
}
_UNIT = {
    "tension": " N",
    "acceleration": " m/s^2",
    "position": " m",
    "orientation": "",
    "gyroscope": " rad/s",
}
#: Largest deviation from 1 of the norm of an orientation tracker's quaternion (a row further
#: off is refused: columns in the wrong order or not a rotation).
QUATERNION_NORM_TOLERANCE = 1e-2
_NO_SENSORS = types.MappingProxyType({})
#: Every optional sensor of a log: the observer's (:data:`LOG_SENSORS`) and the platforms'.
ALL_SENSORS = (*LOG_SENSORS, *PLATFORM_SENSORS)

#: Largest angle (rad) or torque (N m) a log may hold: 1e6 rad is 160 000 winch turns and 1e6
#: N m no cable winch's torque; a larger number is a corrupted cell, not a measurement.
MAX_MAGNITUDE = 1e6

#: Largest step of ``t`` a log may have, in multiples of its median step: four dropped rows
#: in a row; a longer gap is a pause of the logger or two logs joined, which the observer's
#: prediction over one step (the torque held throughout) would not model.
MAX_STEP_FACTOR = 5.0
#: Steps within this relative distance of the median are the median itself: the rounding of
#: the times as a CSV writes them (``repr`` of ``k dt``), not jitter.
STEP_ROUNDING = 1e-6


class LogFileError(ValueError):
    """A log that cannot be used; the message names the file, the line or column, and why."""


class Log(NamedTuple):
    """A chunk of a measurement log.

    Attributes:
      t: ``(T,)`` sample times, s.
      thetas: ``(T, n_e)`` encoder angles of the motors in ``encoders``, rad (NaN: missing).
      taus: ``(T, n)`` motor torques, N m.
      encoders: 0-based indices of the motors whose readings the log carries.
      dt: the nominal sample time, s: the median step of the log (of its first chunk, for a
        log longer than one; the first step where every step is within
        :data:`STEP_ROUNDING` of it), the observer's ``params.dt``.
      first_line: file line number of the chunk's first row (for messages).
      sensors: the other sensors whose columns the log has, by name (:data:`LOG_SENSORS`):
        ``(T, n)`` tensions (N), ``(T, d)`` specific forces (m/s^2) or positions (m), NaN
        where that sensor gave no sample.
      t_next: the time of the row after the chunk, s (NaN: the log ends here, or unknown).
    """

    t: np.ndarray
    thetas: np.ndarray
    taus: np.ndarray
    encoders: tuple[int, ...]
    dt: float
    first_line: int
    sensors: Mapping[str, np.ndarray] = _NO_SENSORS
    t_next: float = math.nan

    def intervals(self) -> np.ndarray:
        """``(T,)`` each row's interval to the next, ``h_k = t_{k+1} - t_k``, s: the time its
        torques are held; the last row's to :attr:`t_next`, or :attr:`dt` where that is NaN.
        Steps within :data:`STEP_ROUNDING` of ``dt`` are ``dt`` exactly (CSV rounding)."""
        t = np.asarray(self.t, dtype=float)
        last = self.t_next if math.isfinite(self.t_next) else t[-1] + self.dt
        h = np.diff(np.append(t, last))
        return np.where(np.abs(h - self.dt) <= STEP_ROUNDING * self.dt, self.dt, h)


def robot_sensors(robot: Robot) -> tuple[str, ...]:
    """The sensors besides the encoders a log of ``robot`` may carry: :data:`LOG_SENSORS`, and
    on a rigid platform also :data:`PLATFORM_SENSORS`."""
    return (*LOG_SENSORS, *PLATFORM_SENSORS) if robot.rigid else tuple(LOG_SENSORS)


def noise_key(robot: Robot, sensor: str) -> str:
    """The :class:`~jaxcdpr.robot_files.SensorNoise` field (the robot file's key under
    ``[sensors]``) of a sensor's noise: ``angle_sd`` for a planar platform's orientation."""
    if sensor == "orientation" and robot.d == 2:
        return "angle_sd"
    return {**LOG_SENSORS, **PLATFORM_SENSORS}[sensor]


def sensor_columns(robot: Robot, sensor: str) -> list[str]:
    """Log columns of a sensor: ``tension_1 .. tension_n`` (``"tension"``), ``acc_x, acc_y[,
    acc_z]`` (``"acceleration"``) or ``pos_x, pos_y[, pos_z]`` (``"position"``); on a rigid
    platform also ``quat_w .. quat_z`` / planar ``phi`` (``"orientation"``) and ``gyro_x ..
    gyro_z`` / planar ``gyro_z`` (``"gyroscope"``)."""
    if sensor == "tension":
        return [f"tension_{i + 1}" for i in range(robot.n)]
    if sensor in PLATFORM_SENSORS:
        if not robot.rigid:
            raise ValueError(f"sensor {sensor!r}: only a robot with a rigid platform has one")
        if robot.d == 2:
            return ["phi"] if sensor == "orientation" else ["gyro_z"]
        prefix, axes = ("quat", "wxyz") if sensor == "orientation" else ("gyro", "xyz")
        return [f"{prefix}_{a}" for a in axes]
    if sensor not in LOG_SENSORS:
        raise ValueError(f"sensor: expected one of {', '.join(LOG_SENSORS)}, got {sensor!r}")
    prefix = "acc" if sensor == "acceleration" else "pos"
    return [f"{prefix}_{a}" for a in ("x", "y", "z")[: robot.d]]


def log_columns(
    robot: Robot, encoders: Sequence[int] | None = None, counts=False, sensors: Sequence[str] = ()
) -> list[str]:
    """Header of a log for ``robot``: ``t``, the readings of ``encoders``, ``tau_1 .. tau_n``,
    then the columns of ``sensors`` (:func:`sensor_columns`)."""
    enc = range(robot.n) if encoders is None else encoders
    kind = "count" if counts else "theta"
    names = ["t"] + [f"{kind}_{i + 1}" for i in enc] + [f"tau_{i + 1}" for i in range(robot.n)]
    return names + [c for s in ALL_SENSORS if s in sensors for c in sensor_columns(robot, s)]


def _sensor_header(src: str, seen: dict[str, int], robot: Robot) -> dict[str, list[int]]:
    """Columns of the other sensors in a header (``seen``: name -> column), by sensor."""
    pattern = re.compile(r"^(?:tension_(\d+)|(acc|pos)_([xyz]))$")
    for name in seen:
        match = pattern.match(name)
        if match and not any(name in sensor_columns(robot, s) for s in LOG_SENSORS):
            expected = (
                f"cables 1..{robot.n}"
                if match.group(1)
                else f"axes {', '.join(('x', 'y', 'z')[: robot.d])}"
            )
            raise LogFileError(
                f"{src}: line 1: column {name!r} does not match the robot, which has {expected}"
            )
    found = {}
    for sensor in robot_sensors(robot):
        names = sensor_columns(robot, sensor)
        have = [name for name in names if name in seen]
        if have and len(have) < len(names):
            lacking = [name for name in names if name not in seen]
            raise LogFileError(
                f"{src}: line 1: column(s) {', '.join(have)} without "
                f"{', '.join(lacking)}: the columns of the {_WHAT[sensor]} are "
                f"{', '.join(names)}, all of them or none"
            )
        if have:
            found[sensor] = [seen[name] for name in names]
    return found


def _parse_header(src: str, header: list[str], robot: Robot):
    if "t" not in [h.strip() for h in header]:
        shown = ", ".join(repr(h) for h in header[:4]) + (", ..." if len(header) > 4 else "")
        raise LogFileError(
            f"{src}: line 1: expected a header row with a time column 't' (s, "
            f"anywhere; usually the first column is 't'), got {shown}"
        )
    seen: dict[str, int] = {}
    readings: dict[int, tuple[str, int]] = {}
    torques: dict[int, int] = {}
    for col, raw in enumerate(header):
        name = raw.strip()
        if name in seen:
            raise LogFileError(f"{src}: line 1: column {name!r} appears twice")
        seen[name] = col
        match = _SENSOR.match(name)
        if not match:
            continue  # extra columns are ignored
        kind, index = match.group(1), int(match.group(2))
        if not 1 <= index <= robot.n:
            raise LogFileError(
                f"{src}: line 1: column {name!r} does not match the robot, "
                f"which has cables 1..{robot.n}"
            )
        if kind == "tau":
            torques[index - 1] = col
        else:
            readings[index - 1] = (kind, col)
    missing = [f"tau_{i + 1}" for i in range(robot.n) if i not in torques]
    if missing:
        raise LogFileError(
            f"{src}: line 1: missing torque column(s) {', '.join(missing)} "
            f"(the robot has {robot.n} cables)"
        )
    kinds = {kind for kind, _ in readings.values()}
    if len(kinds) > 1:
        raise LogFileError(f"{src}: line 1: mixes theta_i and count_i columns; use one kind")
    if len(readings) < robot.d:
        raise LogFileError(
            f"{src}: line 1: expected at least {robot.d} encoder columns "
            f"(theta_i or count_i), got {len(readings)}"
        )
    encoders = tuple(sorted(readings))
    return (
        seen["t"],
        [readings[i][1] for i in encoders],
        [torques[i] for i in range(robot.n)],
        encoders,
        kinds.pop() == "count",
        _sensor_header(src, seen, robot),
    )


def _number(
    src: str,
    line: int,
    column: str,
    text: str,
    *,
    required: bool,
    limit: float = math.inf,
    unit: str = "",
) -> float:
    text = text.strip()
    if text == "":
        if required:
            raise LogFileError(
                f"{src}: line {line}: column {column}: expected a number, got an empty cell"
            )
        return math.nan
    try:
        value = float(text)
    except ValueError:
        raise LogFileError(
            f"{src}: line {line}: column {column}: expected a number, got {text!r}"
        ) from None
    if required and not math.isfinite(value):
        raise LogFileError(
            f"{src}: line {line}: column {column}: expected a finite number, got {text!r}"
        )
    if abs(value) > limit:  # NaN passes: "no measurement" where allowed
        raise LogFileError(
            f"{src}: line {line}: column {column}: expected a magnitude up to "
            f"{limit:g}{unit}, got {text!r} (a corrupted cell?)"
        )
    return value


def iter_log(
    path,
    robot: Robot,
    chunk_rows: int = 100_000,
    *,
    noise: SensorNoise | None = None,
    robot_source: str = "the robot file",
) -> Iterator[Log]:
    """Read and validate a log in chunks of ``chunk_rows`` rows.

    Args:
      path: the CSV file.
      robot: the robot it belongs to (the columns must match its cables and axes).
      chunk_rows: rows per chunk (at least 2).
      noise: if given, the noise the robot file gives its other sensors: a sample (a
        non-empty cell) of a sensor it gives no noise for is an error, naming the column and
        the missing key (a column with every cell empty is then the same as none).
      robot_source: the robot file's name, for that message.

    The chunks' :attr:`Log.dt` is the median step of the first chunk, against which every
    step is checked (at most :data:`MAX_STEP_FACTOR` times it); each chunk knows the time of
    the row after it (:attr:`Log.t_next`), so its last row's interval is known.

    Raises:
      LogFileError: on the first problem, naming the file, the line and the column.
    """
    if chunk_rows < 2:
        raise ValueError(f"chunk_rows: expected at least 2, got {chunk_rows}")
    src = str(path)
    quantum = 2.0 * np.pi / np.asarray(robot.counts_per_rev, dtype=float)
    try:
        # utf-8-sig: a byte-order mark (spreadsheets' "CSV UTF-8") is dropped, not read as
        # part of the first column's name
        handle = open(path, newline="", encoding="utf-8-sig")  # noqa: SIM115 - closed below
    except (FileNotFoundError, IsADirectoryError):
        raise LogFileError(f"{src}: no such log file") from None
    try:
        reader = csv.reader(handle)
        line = 0
        header = next(reader, None)
        if header is None:
            raise LogFileError(f"{src}: the file is empty (expected a header row and samples)")
        t_col, enc_cols, tau_cols, encoders, counts, sensor_cols = _parse_header(src, header, robot)
        names = [h.strip() for h in header]
        scale = quantum[list(encoders)]
        t_prev, dt, line, rows, total = None, None, 1, [], 0
        row_lines = []  # the file line of each row in rows
        n_enc, n = len(encoders), robot.n
        # per sensor column: (column, sensor, a sample is an error: the robot file's key)
        sensor_cells = [
            (
                col,
                sensor,
                f"sensors.{noise_key(robot, sensor)}"
                if noise is not None and getattr(noise, noise_key(robot, sensor)) is None
                else None,
            )
            for sensor, cols in sensor_cols.items()
            for col in cols
        ]

        quat_at = quat_names = None  # a spatial platform's tracker quaternion in each row
        if "orientation" in sensor_cols and robot.d == 3:
            quat_at = 1 + n_enc + n
            for sensor, cols in sensor_cols.items():
                if sensor == "orientation":
                    break
                quat_at += len(cols)
            quat_names = [names[c] for c in sensor_cols["orientation"]]

        def chunk(first_line, t_next=math.nan):
            nonlocal dt
            data = np.asarray(rows, dtype=float).reshape(len(rows), -1)
            times = np.append(data[:, 0], t_next) if math.isfinite(t_next) else data[:, 0]
            steps = np.diff(times)
            if dt is None:
                # a uniform log (to the CSV's rounding) keeps its first step, exactly as
                # before jitter was accepted; otherwise the median step
                uniform = np.all(np.abs(steps - steps[0]) <= STEP_ROUNDING * steps[0])
                dt = float(steps[0] if uniform else np.median(steps))
            big = np.flatnonzero(steps > MAX_STEP_FACTOR * dt * (1 + STEP_ROUNDING))
            if big.size:
                k = int(big[0])
                raise LogFileError(
                    f"{src}: line {row_lines[k + 1]}: column t: a step of {steps[k]:.6g} s "
                    f"after {times[k]:.9g} s, more than {MAX_STEP_FACTOR:g} times the log's "
                    f"median step of {dt:.6g} s (a gap in the log, or two logs joined; split "
                    f"it there)"
                )
            thetas = data[:, 1 : 1 + n_enc]
            if counts:
                thetas = thetas * scale
            sensors, at = {}, 1 + n_enc + n
            for sensor, cols in sensor_cols.items():
                sensors[sensor] = data[:, at : at + len(cols)]
                at += len(cols)
            return Log(
                data[:, 0],
                thetas,
                data[:, 1 + n_enc : 1 + n_enc + n],
                encoders,
                dt,
                first_line,
                types.MappingProxyType(sensors),
                float(t_next),
            )

        first = 2
        for fields in reader:
            line += 1
            if not fields or all(f.strip() == "" for f in fields):
                continue
            if len(fields) != len(header):
                raise LogFileError(
                    f"{src}: line {line}: expected {len(header)} fields (as the "
                    f"header), got {len(fields)}"
                )
            t = _number(src, line, "t", fields[t_col], required=True)
            if t_prev is not None and not t > t_prev:
                what = "repeats" if t == t_prev else "goes backwards"
                raise LogFileError(
                    f"{src}: line {line}: column t: expected increasing times, "
                    f"got {t} after {t_prev} (time {what})"
                )
            t_prev = t
            row = [t]
            for col, q in zip(enc_cols, scale, strict=True):
                value = _number(
                    src,
                    line,
                    names[col],
                    fields[col],
                    required=False,
                    limit=MAX_MAGNITUDE / (q if counts else 1.0),
                    unit=" counts" if counts else " rad",
                )
                if counts and math.isfinite(value) and not float(value).is_integer():
                    raise LogFileError(
                        f"{src}: line {line}: column {names[col]}: expected an "
                        f"integer count, got {fields[col].strip()!r}"
                    )
                row.append(value if math.isfinite(value) else math.nan)
            row += [
                _number(
                    src, line, names[c], fields[c], required=True, limit=MAX_MAGNITUDE, unit=" N m"
                )
                for c in tau_cols
            ]
            for col, sensor, no_noise in sensor_cells:
                value = _number(
                    src,
                    line,
                    names[col],
                    fields[col],
                    required=False,
                    limit=MAX_MAGNITUDE,
                    unit=_UNIT[sensor],
                )
                if no_noise is not None and math.isfinite(value):
                    raise LogFileError(
                        f"{src}: line {line}: column {names[col]}: a sample of the "
                        f"{_WHAT[sensor]}, but {robot_source} gives no noise for it (key "
                        f"{no_noise}); add it to its [sensors] table, or drop the column"
                    )
                row.append(value if math.isfinite(value) else math.nan)
            if quat_at is not None:
                _check_quaternion(src, line, row[quat_at : quat_at + 4], quat_names)
            rows.append(row)
            row_lines.append(line)
            total += 1
            if len(rows) == chunk_rows + 1:  # one row ahead: the chunk's last interval
                last, last_line = rows.pop(), row_lines[-1]
                yield chunk(first, last[0])
                rows, row_lines, first = [last], [last_line], last_line
        if total < 2:
            raise LogFileError(f"{src}: expected at least 2 samples, got {total}")
        if rows:
            yield chunk(first)
    except UnicodeDecodeError as err:
        raise LogFileError(
            f"{src}: line {line + 1}: expected UTF-8 text (CSV), got byte "
            f"{err.object[err.start : err.start + 1]!r}"
        ) from None
    finally:
        handle.close()


def _check_quaternion(src: str, line: int, q: list[float], columns: list[str]) -> None:
    """A tracker's quaternion cells: all empty (no sample) or a unit quaternion."""
    finite = [math.isfinite(v) for v in q]
    if any(finite) and not all(finite):
        empty = [c for c, f in zip(columns, finite, strict=True) if not f]
        raise LogFileError(
            f"{src}: line {line}: column(s) {', '.join(empty)} empty beside the other cells "
            f"of the orientation tracker's quaternion ({', '.join(columns)}): all four cells "
            f"or none"
        )
    if all(finite):
        norm = math.sqrt(sum(v * v for v in q))
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            raise LogFileError(
                f"{src}: line {line}: columns {', '.join(columns)}: expected a unit "
                f"quaternion (scalar first), got norm {norm:.6g}"
            )


def read_log(path, robot: Robot) -> Log:
    """Read a whole log into memory (see :func:`iter_log` for long logs)."""
    chunks = list(iter_log(path, robot, chunk_rows=1_000_000_000))
    return chunks[0]


def estimate_columns(robot: Robot, extra: Sequence[str] = ()) -> list[str]:
    """Header of an estimate file (SPEC section 3), planar robots without ``z, vz``.

    A rigid platform (SPEC section 6): ``t, x, y, z, qw, qx, qy, qz, vx, vy, vz, wx, wy, wz``
    (planar ``t, x, y, phi, vx, vy, wz``), the motors, then ``sd_x .. sd_z, sd_rx .. sd_rz``
    and ``sd_vx .. sd_vz, sd_wx .. sd_wz`` (planar ``sd_phi``, ``sd_wz``)."""
    axes = ("x", "y", "z")[: robot.d]
    n = range(1, robot.n + 1)
    if robot.rigid:
        spatial = robot.d == 3
        pose = [*axes, *(("qw", "qx", "qy", "qz") if spatial else ("phi",))]
        turn = ("wx", "wy", "wz") if spatial else ("wz",)
        sd_turn = ("rx", "ry", "rz") if spatial else ("phi",)
        return (
            ["t", *pose, *("v" + a for a in axes), *turn]
            + [f"theta_{i}" for i in n]
            + [f"omega_{i}" for i in n]
            + [f"tension_{i}" for i in n]
            + [f"sd_{a}" for a in (*axes, *sd_turn)]
            + [f"sd_{a}" for a in (*("v" + a for a in axes), *turn)]
            + list(extra)
        )
    return (
        ["t", *axes, *("v" + a for a in axes)]
        + [f"theta_{i}" for i in n]
        + [f"omega_{i}" for i in n]
        + [f"tension_{i}" for i in n]
        + [f"sd_{a}" for a in axes]
        + [f"sd_v{a}" for a in axes]
        + list(extra)
    )


class PoseTruth(NamedTuple):
    """The true states of a rigid platform's run (a ``simulate --truth`` file), stacked over time.

    Attributes: ``t (T,)`` s; ``pose (T, 7)`` ``[p; quaternion]`` (planar ``(T, 3)`` ``[x, y,
    phi]``); ``twist (T, 6)`` ``[pd; w]`` (world frame; planar ``(T, 3)``); ``theta, omega,
    tension (T, n)`` in rad, rad/s and N.
    """

    t: np.ndarray
    pose: np.ndarray
    twist: np.ndarray
    theta: np.ndarray
    omega: np.ndarray
    tension: np.ndarray


def read_truth_columns(path, names: Sequence[str], missing_note: str = "") -> np.ndarray:
    """The columns ``names`` of a truth (or estimate) CSV as a ``(rows, len(names))`` array;
    other columns are ignored, blank rows skipped.

    Args:
      path: the file. names: the columns to read, in order.
      missing_note: appended to the message naming missing columns (e.g. the format expected).

    Raises:
      LogFileError: naming the file and the missing column or the line.
    """
    src = str(path)
    try:
        handle = open(path, newline="")  # noqa: SIM115 - closed below
    except (FileNotFoundError, IsADirectoryError):
        raise LogFileError(f"{src}: no such truth file") from None
    with handle:
        reader = csv.reader(handle)
        header = [h.strip() for h in next(reader, [])]
        missing = [c for c in names if c not in header]
        if missing:
            raise LogFileError(
                f"{src}: line 1: missing column(s) {', '.join(missing)}{missing_note}"
            )
        cols = [header.index(c) for c in names]
        rows = []
        for line, fields in enumerate(reader, start=2):
            if not fields or all(f.strip() == "" for f in fields):
                continue
            try:
                rows.append([float(fields[c]) for c in cols])
            except (ValueError, IndexError):
                raise LogFileError(
                    f"{src}: line {line}: expected numbers in columns {', '.join(names)}"
                ) from None
    return np.asarray(rows, dtype=float).reshape(-1, len(names))


def read_pose_truth(path, robot: Robot) -> PoseTruth:
    """Read a rigid platform's truth (or estimate) file in the SPEC section 6 columns.

    Raises:
      LogFileError: naming the file and the missing column or the line.
    """
    size = 1 + robot.pose_size + robot.twist_size + 3 * robot.n
    data = read_truth_columns(path, estimate_columns(robot)[:size])
    cuts = np.cumsum([1, robot.pose_size, robot.twist_size, robot.n, robot.n])
    t, pose, twist, theta, omega, tension = np.split(data, cuts, axis=1)
    return PoseTruth(t[:, 0], pose, twist, theta, omega, tension)
