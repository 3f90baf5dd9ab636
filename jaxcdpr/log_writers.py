"""Writing CSV files (SPEC section 3): measurement logs (:func:`write_log`, the format
:func:`jaxcdpr.logs.iter_log` reads) and estimate files (:class:`EstimateWriter`, row by row,
its columns :func:`jaxcdpr.logs.estimate_columns`)."""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from jaxcdpr.logs import ALL_SENSORS, estimate_columns, log_columns, sensor_columns
from jaxcdpr.robot import Robot

__all__ = [
    "write_log",
    "EstimateWriter",
]


def _fmt(value: float) -> str:
    return "" if not math.isfinite(value) else repr(float(value))


def write_log(
    path,
    robot: Robot,
    t,
    thetas,
    taus,
    *,
    encoders=None,
    counts=False,
    sensors: Mapping[str, np.ndarray] | None = None,
) -> None:
    """Write a measurement log (the format :func:`iter_log` reads).

    Args:
      t: ``(T,)`` times, s. thetas: ``(T, n_e)`` angles of ``encoders`` (rad; NaN: missing).
      taus: ``(T, n)`` torques, N m. counts: write integer counts instead of angles.
      sensors: the other sensors' samples by name (as :attr:`Log.sensors`; NaN: no sample,
        an empty cell), written after the torques.
    """
    enc = tuple(range(robot.n)) if encoders is None else tuple(encoders)
    thetas = np.asarray(thetas, dtype=float)
    if counts:
        quantum = 2.0 * np.pi / np.asarray(robot.counts_per_rev, dtype=float)[list(enc)]
        thetas = np.round(thetas / quantum)
    sensors = {} if sensors is None else sensors
    unknown = [s for s in sensors if s not in ALL_SENSORS]
    if unknown:
        raise ValueError(f"sensors: expected names among {', '.join(ALL_SENSORS)}, got {unknown}")
    other = []
    for sensor in (s for s in ALL_SENSORS if s in sensors):
        values = np.asarray(sensors[sensor], dtype=float)
        if values.shape != (len(t), len(sensor_columns(robot, sensor))):
            raise ValueError(
                f"sensors[{sensor!r}]: expected shape "
                f"({len(t)}, {len(sensor_columns(robot, sensor))}), got "
                f"{values.shape}"
            )
        other.append(values)
    other = np.concatenate(other, axis=1) if other else np.zeros((len(t), 0))
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(log_columns(robot, enc, counts, tuple(sensors)))
        for k in range(len(t)):
            cells = [_fmt(t[k])]
            cells += [
                ("" if not math.isfinite(v) else str(int(v))) if counts else _fmt(v)
                for v in thetas[k]
            ]
            cells += [_fmt(v) for v in np.asarray(taus[k], dtype=float)]
            cells += [_fmt(v) for v in other[k]]
            writer.writerow(cells)


class EstimateWriter:
    """Writes an estimate CSV chunk by chunk, atomically: nothing appears at ``path`` unless
    :meth:`commit` is called (a failed run leaves no partial file).

    Use as a context manager; ``write(t, p, pd, theta, omega, tension, sd_p, sd_pd, *extra)``
    takes arrays stacked over time.
    """

    def __init__(self, path, robot: Robot, extra: Sequence[str] = ()):
        self.path = Path(path)
        self.tmp = self.path.with_name(self.path.name + ".partial")
        self.columns = estimate_columns(robot, extra)
        self._handle = None

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._handle = open(self.tmp, "w", newline="")  # noqa: SIM115 - closed in __exit__
        self._writer = csv.writer(self._handle)
        self._writer.writerow(self.columns)
        return self

    def write(self, *columns) -> None:
        """Append rows; each argument is ``(T,)`` or ``(T, k)``, in the header's order."""
        block = np.column_stack(
            [np.asarray(c, dtype=float).reshape(len(columns[0]), -1) for c in columns]
        )
        if block.shape[1] != len(self.columns):
            raise ValueError(f"expected {len(self.columns)} columns, got {block.shape[1]}")
        self._writer.writerows([[_fmt(v) for v in row] for row in block])

    def commit(self) -> None:
        """Move the finished file into place."""
        self._handle.close()
        self.tmp.replace(self.path)

    def __exit__(self, exc_type, exc, tb):
        if not self._handle.closed:
            self._handle.close()
        if self.tmp.exists():
            self.tmp.unlink()
        return False
