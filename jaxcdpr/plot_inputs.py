"""What a figure of an estimate file reads and writes: the file's columns (:func:`read_columns`),
an :class:`~jaxcdpr.estimation.EstimationReport` as columns, the orientation helpers of the
rigid platforms' panels, and :func:`save_figure`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = [
    "PLOT_WHAT",
    "FIGURE_SUFFIXES",
    "MAX_POINTS",
    "PlotInputError",
    "PlotWhatError",
    "read_columns",
    "save_figure",
]


# --- A figure of an estimate file (`jaxcdpr plot`) ------------------------------------------

#: What :func:`plot_estimate` can show, in the figure's order (``--what``).
PLOT_WHAT = ("pose", "velocity", "augmented", "tensions", "nis", "sensors")
#: Suffixes :func:`save_figure` writes (matplotlib's formats by the same names).
FIGURE_SUFFIXES = (".png", ".pdf", ".svg")
#: Lines are drawn with at most this many points (every k-th row of a longer file; the
#: windowed NIS and the warnings are computed from every row first).
MAX_POINTS = 20_000

XYZ = ("x", "y", "z")
# The augmented states of the estimate file (jaxcdpr.options.augmentation_names), by family:
# (what it is, unit). A family not listed is plotted with its name and "unit not known".
COLUMN_FAMILIES = {
    "payload": ("payload mass offset", "kg"),
    "payload_pos": ("payload position (platform frame)", "m"),
    "force": ("external force", "N"),
    "torque_bias": ("torque bias", "N m"),
    "dfriction_coulomb": ("Coulomb friction correction", "N m"),
    "dfriction_viscous": ("viscous friction correction", "N m s/rad"),
    "dl0": ("cable length offset", "m"),
    "da": ("exit point correction", "m"),
    "db": ("attachment correction", "m"),
}
WARNING_STYLE = {  # kind: (colour, what the legend says)
    "slack": ("tab:red", "slack risk"),
    "inconsistent": ("tab:orange", "NIS inconsistent"),
    "rejected": ("tab:purple", "readings rejected by the gate"),
    "stuck": ("tab:brown", "encoder stuck"),
}


class PlotInputError(ValueError):
    """A file :func:`plot_estimate` cannot use; the message names the file and why."""


class PlotWhatError(PlotInputError):
    """An unknown or empty ``what`` of :func:`plot_estimate` (its message starts ``what:``)."""


def read_columns(path, what: str = "estimate file") -> dict[str, np.ndarray]:
    """Read a CSV with a header row into ``{column name: (T,) float array}`` (NaN: empty).

    Args:
      path: the file (an estimate, a truth in the estimate format, or a measurement log).
      what: what the file is, for the messages.

    Raises:
      PlotInputError: naming the file (and the line and column) when it cannot be read.
    """
    import csv
    import math

    src = str(path)
    try:
        handle = open(path, newline="", encoding="utf-8-sig")  # noqa: SIM115 - closed below
    except (FileNotFoundError, IsADirectoryError):
        raise PlotInputError(f"{src}: no such {what}") from None
    except OSError as err:
        raise PlotInputError(f"{src}: cannot read the {what} ({err.strerror})") from None
    line = 1
    try:
        with handle:
            reader = csv.reader(handle)
            header = next(reader, None)
            if not header:
                raise PlotInputError(f"{src}: the {what} is empty (expected a header row)")
            names = [h.strip() for h in header]
            seen = set()
            for name in names:
                if name in seen:
                    raise PlotInputError(f"{src}: line 1: column {name!r} appears twice")
                seen.add(name)
            rows = []
            for fields in reader:
                line += 1
                if not fields or all(f.strip() == "" for f in fields):
                    continue
                if len(fields) != len(names):
                    raise PlotInputError(
                        f"{src}: line {line}: expected {len(names)} fields "
                        f"(as the header), got {len(fields)}"
                    )
                row = []
                for name, text in zip(names, fields, strict=True):
                    text = text.strip()
                    try:
                        row.append(float(text) if text else math.nan)
                    except ValueError:
                        raise PlotInputError(
                            f"{src}: line {line}: column {name}: expected a number, got {text!r}"
                        ) from None
                rows.append(row)
    except UnicodeDecodeError:
        raise PlotInputError(f"{src}: line {line}: expected UTF-8 text (CSV)") from None
    except csv.Error as err:
        raise PlotInputError(f"{src}: line {line}: not a CSV file ({err})") from None
    if not rows:
        raise PlotInputError(f"{src}: the {what} has a header but no rows")
    data = np.asarray(rows, dtype=float)
    return {name: data[:, i] for i, name in enumerate(names)}


def source_columns(source, what: str) -> tuple[str, dict[str, np.ndarray]]:
    """(name for messages, columns) of a path or a mapping of columns."""
    if source is None:
        return "", {}
    if isinstance(source, dict) or hasattr(source, "keys"):
        return f"the {what}", {k: np.asarray(source[k], dtype=float).reshape(-1) for k in source}
    return str(source), read_columns(source, what)


def report_columns(report) -> tuple[str, dict]:
    """(name, the estimate's JSON summary as a dict) of a path, a dict or an EstimationReport."""
    import json

    if report is None:
        return "", {}
    if hasattr(report, "_asdict"):  # jaxcdpr.estimation.EstimationReport
        return "the report", {
            "warnings": list(report.warnings),
            "dt": report.dt,
            "encoders": [i + 1 for i in report.encoders],
            "sensors": list(report.sensors),
            "observer": report.opts.name,
        }
    if isinstance(report, dict):
        src, data = "the report", report
    else:
        src = str(report)
        try:
            with open(report, encoding="utf-8") as handle:
                data = json.load(handle)
        except (FileNotFoundError, IsADirectoryError):
            raise PlotInputError(f"{src}: no such JSON file") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise PlotInputError(f"{src}: not a JSON file of estimate --json ({err})") from None
    if not isinstance(data, dict) or not isinstance(data.get("warnings", []), list):
        raise PlotInputError(
            f"{src}: expected the JSON object of estimate --json, with a list 'warnings'"
        )
    for i, event in enumerate(data.get("warnings", [])):
        if not (
            isinstance(event, dict)
            and all(isinstance(event.get(k), int | float) for k in ("t_start", "t_end"))
        ):
            raise PlotInputError(
                f"{src}: warnings[{i}]: expected an object with numbers "
                f"'t_start' and 't_end' (s), got {event!r}"
            )
    return src, data


def indexed_columns(cols, prefix: str) -> list[str]:
    """Columns ``prefix1, prefix2 ..`` present, in index order."""
    import re

    pattern = re.compile(rf"^{re.escape(prefix)}(\d+)$")
    found = [(int(m.group(1)), c) for c in cols if (m := pattern.match(c))]
    return [c for _, c in sorted(found)]


def quat_normalised(cols) -> np.ndarray:
    """The estimate file's quaternion columns ``qw, qx, qy, qz`` as unit quaternions ``(T, 4)``."""
    q = np.stack([cols[k] for k in ("qw", "qx", "qy", "qz")], axis=1)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def roll_pitch_yaw(q: np.ndarray) -> np.ndarray:
    """``(T, 3)`` roll, pitch, yaw (rad; z-y-x Tait-Bryan, roll and yaw unwrapped) of unit
    quaternions ``(T, 4)`` (scalar first)."""
    w, x, y, z = q.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([np.unwrap(roll), pitch, np.unwrap(yaw)], axis=1)


def rotation_error(q_true: np.ndarray, q_est: np.ndarray) -> np.ndarray:
    """``(T, 3)`` rotation vector (rad, world frame) of ``R_true R_est^T`` (SPEC section 6)."""
    w1, v1 = q_true[:, :1], q_true[:, 1:]
    w2, v2 = q_est[:, :1], -q_est[:, 1:]  # the conjugate: R_est^T
    w = w1 * w2 - np.sum(v1 * v2, axis=1, keepdims=True)
    v = w1 * v2 + w2 * v1 + np.cross(v1, v2)
    v = np.where(w < 0, -v, v)  # the shorter way round
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    angle = 2 * np.arctan2(norm[:, 0], np.abs(w[:, 0]))[:, None]
    return np.where(norm > 0, v / np.where(norm > 0, norm, 1.0) * angle, 2 * v)


def body_rates(q: np.ndarray, w_world: np.ndarray) -> np.ndarray:
    """``R^T w``: world-frame angular velocities ``(T, 3)`` in the platform frame."""
    qw, x, y, z = q.T
    R = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - qw * z), 2 * (x * z + qw * y)], -1),
            np.stack([2 * (x * y + qw * z), 1 - 2 * (x * x + z * z), 2 * (y * z - qw * x)], -1),
            np.stack([2 * (x * z - qw * y), 2 * (y * z + qw * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )
    return np.einsum("tji,tj->ti", R, w_world)


def wrap_deg(a: np.ndarray) -> np.ndarray:
    """Angles in degrees wrapped into ``[-180, 180)``."""
    return (a + 180.0) % 360.0 - 180.0


def save_figure(fig, path, dpi: float = 110) -> Path:
    """Write ``fig`` to ``path`` (``.png`` at ``dpi``, ``.pdf`` or ``.svg``, by its suffix),
    atomically (a temporary file moved into place); return the path.

    Raises:
      PlotInputError: an unsupported suffix.
    """
    out = Path(path)
    suffix = out.suffix.lower()
    if suffix not in FIGURE_SUFFIXES:
        got = suffix or "no suffix"
        raise PlotInputError(
            f"{out}: expected a figure file ending in {', '.join(FIGURE_SUFFIXES)}, got {got!r}"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial")
    try:
        fig.savefig(tmp, format=suffix[1:], dpi=dpi)
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return out
