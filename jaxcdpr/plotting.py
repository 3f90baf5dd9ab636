"""Figures: the paper's Figures 3-9 from a :class:`jaxcdpr.paper.StudyResult` and a figure of
any estimate file (:func:`plot_estimate`, `jaxcdpr plot`); matplotlib, headless."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = [
    "plot_study",
    "plot_tuning",
    "plot_estimate",
    "save_figure",
    "read_columns",
    "PlotInputError",
    "PLOT_WHAT",
]

_AXES = ("x", "y", "z")


def _figure(nrows: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(nrows, 1, figsize=(7.0, 2.3 * nrows + 0.6), sharex=True)
    return plt, fig, np.atleast_1d(axes)


def _save(plt, fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_study(result, out_dir) -> list[Path]:
    """Write Figures 3-9 as PNG files in ``out_dir`` (created if needed); return their paths.

    Figures 3-5: actual vs EKF-P vs forward-kinematics ``x, y, z`` and their rates.
    Figures 6-7: EKF-P position and velocity errors. Figures 8-9: the same for EKF-UK.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    d = result.robot.d
    t = np.asarray(result.truth.t)
    p_true = np.asarray(result.truth.q[:, :d])
    v_true = np.asarray(result.truth.qd[:, :d])
    ekf, fk = result.estimates["EKF-P"], result.estimates["FK"]
    paths = []
    for i, axis in enumerate(_AXES[:d]):
        plt, fig, (ax_p, ax_v) = _figure(2)
        for ax, true, est, base, unit in (
            (ax_p, p_true, ekf.p, fk.p, "m"),
            (ax_v, v_true, ekf.pd, fk.pd, "m/s"),
        ):
            ax.plot(t, np.asarray(base)[:, i], color="0.65", lw=0.8, label="forward kinematics")
            ax.plot(t, true[:, i], "k", lw=1.6, label="real system")
            ax.plot(t, np.asarray(est)[:, i], "C3--", lw=1.0, label="EKF-P")
            ax.set_ylabel(f"{'d' + axis + '/dt' if unit == 'm/s' else axis} [{unit}]")
            ax.grid(alpha=0.3)
        ax_p.legend(loc="best", fontsize=8)
        ax_v.set_xlabel("t [s]")
        fig.suptitle(f"Figure {3 + i}. Actual and estimated {axis} and d{axis}/dt")
        paths.append(_save(plt, fig, out / f"fig{3 + i}_{axis}.png"))
    number = 6
    for name in ("EKF-P", "EKF-UK"):
        est = result.estimates[name]
        for kind, true, value, unit in (
            ("position", p_true, est.p, "m"),
            ("velocity", v_true, est.pd, "m/s"),
        ):
            plt, fig, axes = _figure(d)
            err = np.asarray(value) - true
            for i, ax in enumerate(axes):
                ax.plot(t, err[:, i], f"C{i}", lw=0.8)
                label = _AXES[i] if kind == "position" else f"d{_AXES[i]}/dt"
                ax.set_ylabel(f"e_{label} [{unit}]")
                ax.grid(alpha=0.3)
            axes[-1].set_xlabel("t [s]")
            fig.suptitle(f"Figure {number}. {name} {kind} estimation errors")
            slug = name.lower().replace("-", "_")
            paths.append(_save(plt, fig, out / f"fig{number}_{slug}_{kind}_errors.png"))
            number += 1
    kind = result.config.augment
    if kind != "none":
        paths.append(_plot_augmented(result, kind, t, out))
    return paths


def _plot_augmented(result, kind: str, t: np.ndarray, out: Path) -> Path:
    """Figure 10: the augmented estimates (payload, force, torque offsets, friction) with
    their 2-sigma bands."""
    from jaxcdpr.options import augmentation_names, augmentation_units

    robot = result.robot
    names, units = augmentation_names(robot, kind), augmentation_units(robot, kind)
    labels = [f"{n} [{u}]" for n, u in zip(names, units, strict=True)]
    plt, fig, axes = _figure(len(labels))
    for i, (ax, label) in enumerate(zip(axes, labels, strict=True)):
        for j, name in enumerate(("EKF-P", "EKF-UK")):
            est = result.estimates[name]
            value, sd = np.asarray(est.extra)[:, i], np.asarray(est.sd_extra)[:, i]
            ax.plot(t, value, f"C{j}", lw=1.0, ls="-" if j == 0 else "--", label=name)
            ax.fill_between(t, value - 2 * sd, value + 2 * sd, color=f"C{j}", alpha=0.15, lw=0)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"Figure 10. Estimated {kind} (2-sigma bands)")
    return _save(plt, fig, out / f"fig10_{kind.replace(',', '_')}.png")


def plot_tuning(results: dict, out_dir) -> list[Path]:
    """Loss vs iteration and parameter trajectories of a tuning run; return the PNG paths.

    Args:
      results: ``{name: {"losses": [...], "history": {param: (steps + 1, ...)}}}`` as
        returned by :func:`jaxcdpr.studies.tuning_study`.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plt, fig, (ax,) = _figure(1)
    for name, res in results.items():
        ax.plot(np.asarray(res["losses"]), label=name)
    ax.set_xlabel("Adam step")
    ax.set_ylabel("loss (normalised RMS)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.suptitle("Tuning: training loss")
    paths = [_save(plt, fig, out / "tune_loss.png")]

    plt, fig, axes = _figure(len(results))
    for ax, (name, res) in zip(axes, results.items(), strict=True):
        for i, (key, values) in enumerate(res["history"].items()):
            v = np.asarray(values).reshape(len(values), -1)
            ratio = v / v[:1]
            lines = ax.plot(ratio, color=f"C{i}", lw=1.2 if ratio.shape[1] == 1 else 0.7)
            lines[0].set_label(key)
        ax.set_yscale("log")
        ax.set_ylabel(f"{name}: value / start")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=3)
    axes[-1].set_xlabel("Adam step")
    fig.suptitle("Tuning: parameter trajectories (each Q and R entry a thin line)")
    paths.append(_save(plt, fig, out / "tune_params.png"))
    return paths


# --- A figure of an estimate file (`jaxcdpr plot`) ------------------------------------------

#: What :func:`plot_estimate` can show, in the figure's order (``--what``).
PLOT_WHAT = ("pose", "velocity", "augmented", "tensions", "nis", "sensors")
#: Suffixes :func:`save_figure` writes (matplotlib's formats by the same names).
FIGURE_SUFFIXES = (".png", ".pdf", ".svg")
#: Lines are drawn with at most this many points (every k-th row of a longer file; the
#: windowed NIS and the warnings are computed from every row first).
MAX_POINTS = 20_000

_XYZ = ("x", "y", "z")
# The augmented states of the estimate file (jaxcdpr.options.augmentation_names), by family:
# (what it is, unit). A family not listed is plotted with its name and "unit not known".
_FAMILIES = {
    "payload": ("payload mass offset", "kg"),
    "force": ("external force", "N"),
    "torque_bias": ("torque bias", "N m"),
    "dfriction_coulomb": ("Coulomb friction correction", "N m"),
    "dfriction_viscous": ("viscous friction correction", "N m s/rad"),
    "dl0": ("cable length offset", "m"),
}
_WARNING_STYLE = {  # kind: (colour, what the legend says)
    "slack": ("tab:red", "slack risk"),
    "inconsistent": ("tab:orange", "NIS inconsistent"),
    "rejected": ("tab:purple", "readings rejected by the gate"),
    "stuck": ("tab:brown", "encoder stuck"),
}


class PlotInputError(ValueError):
    """A file :func:`plot_estimate` cannot use; the message names the file and why."""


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


def _columns(source, what: str) -> tuple[str, dict[str, np.ndarray]]:
    """(name for messages, columns) of a path or a mapping of columns."""
    if source is None:
        return "", {}
    if isinstance(source, dict) or hasattr(source, "keys"):
        return f"the {what}", {k: np.asarray(source[k], dtype=float).reshape(-1) for k in source}
    return str(source), read_columns(source, what)


def _report(report) -> tuple[str, dict]:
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


def _indexed(cols, prefix: str) -> list[str]:
    """Columns ``prefix1, prefix2 ..`` present, in index order."""
    import re

    pattern = re.compile(rf"^{re.escape(prefix)}(\d+)$")
    found = [(int(m.group(1)), c) for c in cols if (m := pattern.match(c))]
    return [c for _, c in sorted(found)]


def _quat_normalised(cols) -> np.ndarray:
    q = np.stack([cols[k] for k in ("qw", "qx", "qy", "qz")], axis=1)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _roll_pitch_yaw(q: np.ndarray) -> np.ndarray:
    """``(T, 3)`` roll, pitch, yaw (rad; z-y-x Tait-Bryan, roll and yaw unwrapped) of unit
    quaternions ``(T, 4)`` (scalar first)."""
    w, x, y, z = q.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([np.unwrap(roll), pitch, np.unwrap(yaw)], axis=1)


def _rotation_error(q_true: np.ndarray, q_est: np.ndarray) -> np.ndarray:
    """``(T, 3)`` rotation vector (rad, world frame) of ``R_true R_est^T`` (SPEC section 6)."""
    w1, v1 = q_true[:, :1], q_true[:, 1:]
    w2, v2 = q_est[:, :1], -q_est[:, 1:]  # the conjugate: R_est^T
    w = w1 * w2 - np.sum(v1 * v2, axis=1, keepdims=True)
    v = w1 * v2 + w2 * v1 + np.cross(v1, v2)
    v = np.where(w < 0, -v, v)  # the shorter way round
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    angle = 2 * np.arctan2(norm[:, 0], np.abs(w[:, 0]))[:, None]
    return np.where(norm > 0, v / np.where(norm > 0, norm, 1.0) * angle, 2 * v)


def _body_rates(q: np.ndarray, w_world: np.ndarray) -> np.ndarray:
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


def _wrap_deg(a: np.ndarray) -> np.ndarray:
    return (a + 180.0) % 360.0 - 180.0


class _Panel:
    """One row of the figure: ``draw(ax)`` the values, ``error(ax)`` the error against the
    truth (the right column) or ``None`` (the panel spans the figure's width)."""

    def __init__(self, section: str, draw, error=None, title: str = ""):
        self.section, self.draw, self.error, self.title = section, draw, error, title


def plot_estimate(
    estimate,
    truth=None,
    log=None,
    report=None,
    what=None,
    *,
    separate: bool = False,
    gravity=None,
    slack_threshold: float | None = None,
    max_points: int = MAX_POINTS,
    title: str | None = None,
):
    """A figure of an estimate file: per axis the estimate and its +-2 sd band, the truth and
    the error against it, the cable tensions with the slack threshold, the windowed NIS with
    its chi-square band, the other sensors against the estimate's predictions, and the run's
    warnings shaded on the (shared) time axis. Columns are read by name (SPEC sections 3 and
    6): point-mass (3-D and planar), rigid platforms (orientation shown as roll-pitch-yaw in
    degrees, ``sd_rx ..`` as the band), the augmented observers' states (any column beyond the
    standard ones, with its ``sd_`` column), filtered or smoothed.

    Args:
      estimate: the estimate file (a path) or its columns (``{name: (T,) array}``).
      truth: the true states in the same format (e.g. ``simulate --truth``), on the same
        times, or ``None``. With it, a right-hand column shows the errors with the +-2 sd band.
      log: the measurement log (path or columns) the estimate came from, on the same times,
        or ``None``: its ``tension_*``, ``acc_*``, ``pos_*`` (rigid: ``quat_*``, ``gyro_*``;
        planar: ``phi``) columns give the sensors' panels (reading minus the estimate's
        prediction), its encoder columns the NIS's degrees of freedom per row.
      report: the run's summary: ``estimate --json``'s file or dict, or a
        :class:`~jaxcdpr.estimation.EstimationReport` (its ``warnings`` shaded, ``smoothed``,
        ``lag``, ``observer``, ``encoders``, ``sensors``, ``slack_threshold`` used), or ``None``.
      what: entries of :data:`PLOT_WHAT` (a comma-separated string or a sequence); default
        every one the inputs allow. An entry asked for whose columns are absent is an error.
      separate: return ``{entry: Figure}``, one figure per entry, instead of one figure.
      gravity: ``(d,)`` m/s^2, to predict a point-mass accelerometer (``dv/dt - g``, by
        finite differences); ``None``: its readings are shown alone.
      slack_threshold: N; default the report's, else
        :data:`jaxcdpr.estimation.SLACK_THRESHOLD`.
      max_points: lines are thinned to at most this many points.
      title: the figure's title (default: what it shows, from the file and the report).

    Returns:
      A :class:`matplotlib.figure.Figure` (no pyplot state: save it with
      :func:`save_figure` or ``fig.savefig``; a notebook shows it as a cell's value), or with
      ``separate`` a dict of them.

    Raises:
      PlotInputError: a missing or unreadable file, a file without the columns needed, a
        truth or log whose times do not match the estimate's, an unknown ``what``.
    """
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    from jaxcdpr.estimation import NIS_FACTOR, NIS_WINDOW, SLACK_THRESHOLD, windowed_nis

    src, est = _columns(estimate, "estimate file")
    truth_src, tru = _columns(truth, "truth file")
    log_src, lg = _columns(log, "log")
    rep_src, rep = _report(report)
    for name, cols, label in ((src, est, "estimate"), (truth_src, tru, "truth")):
        if cols and not all(k in cols for k in ("t", "x", "y")):
            raise PlotInputError(
                f"{name}: expected the columns of an estimate file (t, x, y"
                f"[, z] ..., SPEC section 3) in the {label}, got "
                f"{', '.join(list(cols)[:6])}"
            )
    t = est["t"]
    if not (np.all(np.isfinite(t)) and np.all(np.diff(t) > 0)):
        raise PlotInputError(f"{src}: column t: expected increasing finite times")
    for name, cols, label in ((truth_src, tru, "truth"), (log_src, lg, "log")):
        if not cols:
            continue
        if "t" not in cols:
            raise PlotInputError(f"{name}: expected a time column 't' in the {label}")
        other = cols["t"]
        tol = 1e-9 * max(1.0, float(np.max(np.abs(t))))
        if len(other) != len(t) or not np.allclose(other, t, rtol=0, atol=tol):
            raise PlotInputError(
                f"{name}: the {label}'s times do not match the estimate's ({len(other)} rows, t "
                f"= {other[0]:.6g} .. {other[-1]:.6g} s, against {len(t)} rows, t = "
                f"{t[0]:.6g} .. {t[-1]:.6g} s in {src}): give the {label} of this estimate"
            )
    entries = _what_entries(what, src)

    # --- what the files hold ------------------------------------------------------------
    rigid = all(k in est for k in ("qw", "qx", "qy", "qz"))
    planar_rigid = "phi" in est
    axes = [a for a in _XYZ if a in est]
    if rigid and truth is not None and not all(k in tru for k in ("qw", "qx", "qy", "qz")):
        raise PlotInputError(
            f"{truth_src}: expected the orientation columns qw, qx, qy, qz "
            f"of the estimate in the truth"
        )
    tensions = _indexed(est, "tension_")
    known = {
        "t",
        "nis",
        *axes,
        *(f"v{a}" for a in axes),
        *tensions,
        *_indexed(est, "theta_"),
        *_indexed(est, "omega_"),
        "qw",
        "qx",
        "qy",
        "qz",
        "phi",
        "wx",
        "wy",
        "wz",
    }
    known |= {f"sd_{k}" for k in list(known)} | {"sd_rx", "sd_ry", "sd_rz"}
    extras = [c for c in est if c not in known and not c.startswith("sd_")]
    dt = float(rep.get("dt") or np.median(np.diff(t)))
    smoothed = rep.get("smoothed")
    lag = rep.get("lag")
    kind = (
        "estimate"
        if smoothed is None
        else "filtered"
        if not smoothed
        else "smoothed"
        if lag is None
        else f"fixed-lag smoothed ({lag:g} s)"
    )
    threshold = float(
        rep.get("slack_threshold", SLACK_THRESHOLD) if slack_threshold is None else slack_threshold
    )
    sensor_panels = _sensor_panels(est, lg, rigid, planar_rigid, axes, tensions, gravity, dt)

    available = {
        "pose": True,
        "velocity": any(f"v{a}" in est for a in axes),
        "augmented": bool(extras),
        "tensions": bool(tensions),
        "nis": "nis" in est,
        "sensors": bool(sensor_panels),
    }
    needs = {
        "velocity": "the columns vx, vy ..",
        "augmented": "an augmented observer's columns (payload, force_x, ..: estimate --estimate)",
        "tensions": "the columns tension_1 ..",
        "nis": "the column nis",
        "sensors": "a --log with sensor columns (tension_*, acc_*, pos_*, ..)"
        if lg
        else "a log (--log) with sensor columns",
    }
    if entries is None:
        entries = [w for w in PLOT_WHAT if available[w]]
    for w in entries:
        if not available[w]:
            raise PlotInputError(f"{src}: cannot plot {w!r}: it needs {needs[w]}")

    # thinned views of every column, for drawing
    step = max(1, int(np.ceil(len(t) / max(2, max_points))))

    def thin(a):
        return np.asarray(a)[::step]

    tt = thin(t)
    sd_label = "\u00b12 sd" if kind == "estimate" else f"\u00b12 sd ({kind})"
    est_label = kind if kind == "estimate" else f"{kind} estimate"
    band = f"({est_label} with its \u00b12 sd band)"

    def series(ax, value, sd, truth_value=None, scale=1.0):
        if sd is not None:
            ax.fill_between(
                tt,
                thin(value - 2 * sd) * scale,
                thin(value + 2 * sd) * scale,
                color="C0",
                alpha=0.25,
                lw=0,
                label=sd_label,
            )
        ax.plot(tt, thin(value) * scale, color="C0", lw=1.2, label=est_label)
        if truth_value is not None:
            ax.plot(tt, thin(truth_value) * scale, color="k", lw=0.9, ls="--", label="truth")

    def error_series(ax, err, sd, scale=1.0):
        if sd is not None:
            ax.fill_between(
                tt,
                thin(-2 * sd) * scale,
                thin(2 * sd) * scale,
                color="0.6",
                alpha=0.35,
                lw=0,
                label=sd_label,
            )
        ax.axhline(0.0, color="0.3", lw=0.6)
        ax.plot(tt, thin(err) * scale, color="C3", lw=1.0, label="estimate - truth")

    def sd_of(cols, name):
        sd = cols.get(f"sd_{name}")
        return None if sd is None or not np.any(np.isfinite(sd)) else sd

    panels: list[_Panel] = []

    def add_series(section, name, label, unit, value, sd, true, err, err_unit, scale_err, title=""):
        def draw(ax):
            series(ax, value, sd, true)
            ax.set_ylabel(f"{label} [{unit}]")

        def error(ax):
            error_series(ax, err, sd, scale_err)
            ax.set_ylabel(f"{label} error [{err_unit}]")

        panels.append(_Panel(section, draw, error if err is not None else None, title))

    # --- pose -----------------------------------------------------------------------------
    if "pose" in entries:
        for a in axes:
            true = tru.get(a)
            add_series(
                "pose",
                a,
                a,
                "m",
                est[a],
                sd_of(est, a),
                true,
                None if true is None else est[a] - true,
                "mm",
                1e3,
                f"position {band}" if a == axes[0] else "",
            )
        if rigid:
            q = _quat_normalised(est)
            rpy = np.rad2deg(_roll_pitch_yaw(q))
            err = None
            if tru:
                qt = _quat_normalised(tru)
                rpy_t = np.rad2deg(_roll_pitch_yaw(qt))
                err = np.rad2deg(_rotation_error(qt, q))
            for i, (name, about) in enumerate((("roll", "x"), ("pitch", "y"), ("yaw", "z"))):
                sd = sd_of(est, f"r{about}")
                add_series(
                    "pose",
                    name,
                    f"{name} (about {about})",
                    "deg",
                    rpy[:, i],
                    None if sd is None else np.rad2deg(sd),
                    None if err is None else rpy_t[:, i],
                    None if err is None else err[:, i],
                    "deg",
                    1.0,
                    "orientation: roll-pitch-yaw (z-y-x); band and error: rotation "
                    "vector, world axes"
                    if i == 0
                    else "",
                )
        elif planar_rigid:
            sd = sd_of(est, "phi")
            true = tru.get("phi")
            add_series(
                "pose",
                "phi",
                "phi",
                "deg",
                np.rad2deg(est["phi"]),
                None if sd is None else np.rad2deg(sd),
                None if true is None else np.rad2deg(true),
                None if true is None else _wrap_deg(np.rad2deg(est["phi"] - true)),
                "deg",
                1.0,
            )
    # --- velocity -------------------------------------------------------------------------
    if "velocity" in entries:
        first = True
        for a in axes:
            name = f"v{a}"
            if name not in est:
                continue
            true = tru.get(name)
            add_series(
                "velocity",
                name,
                name,
                "m/s",
                est[name],
                sd_of(est, name),
                true,
                None if true is None else est[name] - true,
                "mm/s",
                1e3,
                f"velocity {band}" if first else "",
            )
            first = False
        for name in ("wx", "wy", "wz"):
            if name in est:
                true = tru.get(name)
                add_series(
                    "velocity",
                    name,
                    f"{name} (world)",
                    "rad/s",
                    est[name],
                    sd_of(est, name),
                    true,
                    None if true is None else est[name] - true,
                    "rad/s",
                    1.0,
                    "angular velocity" if name == "wx" or planar_rigid else "",
                )
    # --- augmented ------------------------------------------------------------------------
    if "augmented" in entries:
        for family, names in _families(extras).items():
            what_it_is, unit = _FAMILIES.get(family, (family, _guess_unit(family)))

            def draw(ax, names=names, what_it_is=what_it_is, unit=unit, family=family):
                for j, name in enumerate(names):
                    sd = sd_of(est, name)
                    colour = f"C{j % 10}"
                    if sd is not None:
                        ax.fill_between(
                            tt,
                            thin(est[name] - 2 * sd),
                            thin(est[name] + 2 * sd),
                            color=colour,
                            alpha=0.18,
                            lw=0,
                        )
                    ax.plot(tt, thin(est[name]), color=colour, lw=1.1, label=name)
                    if name in tru:
                        ax.plot(tt, thin(tru[name]), color=colour, lw=0.9, ls="--")
                short = what_it_is if len(what_it_is) <= 22 else family
                ax.set_ylabel(f"{short} [{unit}]")

            panels.append(
                _Panel("augmented", draw, None, f"{what_it_is} ({est_label}; shaded: {sd_label})")
            )
    # --- tensions -------------------------------------------------------------------------
    if "tensions" in entries:
        true_t = [c for c in tensions if c in tru]

        def draw_tensions(ax):
            for j, name in enumerate(tensions):
                ax.plot(
                    tt,
                    thin(est[name]),
                    color=f"C{j % 10}",
                    lw=1.1,
                    label=f"cable {name.split('_')[1]}",
                )
                if name in tru:
                    ax.plot(tt, thin(tru[name]), color=f"C{j % 10}", lw=0.8, ls="--")
            ax.axhline(
                threshold, color="tab:red", lw=1.0, ls=":", label=f"slack threshold {threshold:g} N"
            )
            if true_t:
                ax.plot([], [], color="0.3", ls="--", lw=0.8, label="truth (dashed)")
            ax.set_ylabel("tension [N]")
            values = np.concatenate([est[c][np.isfinite(est[c])] for c in tensions])
            lo, hi = min(0.0, threshold, *values[:1]), max(threshold, *values[:1])
            if values.size:
                lo, hi = min(lo, values.min()), max(hi, values.max())
            ax.set_ylim(lo - 0.05 * (hi - lo), hi + 0.5 * (hi - lo))  # room for the legend

        def error_tensions(ax):
            ax.axhline(0.0, color="0.3", lw=0.6)
            for j, name in enumerate(tensions):
                if name in tru:
                    ax.plot(tt, thin(est[name] - tru[name]), color=f"C{j % 10}", lw=0.9)
            ax.set_ylabel("tension error [N]")

        panels.append(
            _Panel(
                "tensions",
                draw_tensions,
                error_tensions if true_t else None,
                f"cable tensions ({est_label})",
            )
        )
    # --- NIS ------------------------------------------------------------------------------
    if "nis" in entries:
        nis = est["nis"]
        enc_cols = _indexed(lg, "theta_") or _indexed(lg, "count_")
        fused = rep.get("sensors")
        if lg and enc_cols:
            readings = np.stack([np.isfinite(lg[c]) for c in enc_cols], axis=1)
            observed = readings.all(axis=1).astype(float)
            dof = readings.sum(axis=1).astype(float)
            for sensor, cols in _sensor_columns_in(lg, rigid, planar_rigid).items():
                if fused is None or sensor in fused:
                    dof = dof + np.sum([np.isfinite(lg[c]) for c in cols], axis=0)
            dof_note = "readings per row"
        else:
            n_enc = len(rep.get("encoders") or _indexed(est, "theta_")) or 1
            observed = np.isfinite(nis).astype(float)
            dof = np.full(len(t), float(n_enc))
            dof_note = f"{n_enc} encoders" + (
                "; other sensors not counted without --log" if fused else ""
            )
        window = max(1, int(round(NIS_WINDOW / dt)))
        win = windowed_nis(np.nan_to_num(nis), observed, dof, window, NIS_FACTOR)
        total_dof = win.dof * win.rows
        with np.errstate(invalid="ignore", divide="ignore"):
            from scipy.stats import chi2

            lo = chi2.ppf(0.025, total_dof) / win.rows
            hi = chi2.ppf(0.975, total_dof) / win.rows
        full = np.isfinite(win.mean)
        lo, hi = np.where(full, lo, np.nan), np.where(full, hi, np.nan)

        def draw_nis(ax):
            ax.plot(
                tt,
                thin(np.where(observed > 0, nis, np.nan)),
                color="0.75",
                lw=0.5,
                label="NIS per row",
            )
            ax.fill_between(
                tt, thin(lo), thin(hi), color="C2", alpha=0.3, lw=0, label="95 % chi-square band"
            )
            ax.plot(tt, thin(win.dof), color="C2", lw=0.8, ls="-", label=f"dof ({dof_note})")
            ax.plot(
                tt,
                thin(np.where(full, NIS_FACTOR * win.dof, np.nan)),
                color="tab:red",
                lw=1.0,
                ls=":",
                label=f"warning: {NIS_FACTOR:g} x dof",
            )
            ax.plot(
                tt, thin(win.mean), color="C0", lw=1.3, label=f"windowed NIS ({NIS_WINDOW:g} s)"
            )
            ax.set_yscale("log")
            ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
            ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
            ax.yaxis.set_minor_formatter(NullFormatter())
            positive = np.concatenate([v[np.isfinite(v) & (v > 0)] for v in (win.mean, lo)])
            if positive.size:
                top = np.nanmax(
                    np.concatenate([positive, hi[np.isfinite(hi)], NIS_FACTOR * win.dof[full]])
                )
                ax.set_ylim(positive.min() / 3, top * 3)
            ax.set_ylabel("NIS [1]")

        panels.append(
            _Panel("nis", draw_nis, None, "normalised innovation squared (filter's innovations)")
        )
    # --- sensors --------------------------------------------------------------------------
    if "sensors" in entries:
        for title_, ylabel, lines in sensor_panels:

            def draw(ax, ylabel=ylabel, lines=lines):
                ax.axhline(0.0, color="0.3", lw=0.6)
                for j, (label, values, style) in enumerate(lines):
                    finite = np.isfinite(values)
                    tv, vv = t[finite], values[finite]
                    k = max(1, int(np.ceil(len(tv) / max(2, max_points))))
                    ax.plot(
                        tv[::k], vv[::k], style, color=f"C{j % 10}", ms=1.5, lw=0.8, label=label
                    )
                ax.set_ylabel(ylabel)

            panels.append(_Panel("sensors", draw, None, title_))

    events = rep.get("warnings", [])
    observer = rep.get("observer")
    if title is None:
        shown = Path(src).name if src and not src.startswith("the ") else "estimate"
        title = (
            f"{observer + ' ' if observer else ''}{est_label}: {shown} ({len(t)} rows, "
            f"t = {t[0]:g} .. {t[-1]:g} s; {len(events)} warning(s)"
            f"{'' if rep else ', no --json given'})"
        )
    if separate:
        return {
            w: _compose([p for p in panels if p.section == w], tt, events, dt, f"{title}: {w}")
            for w in entries
        }
    return _compose(panels, tt, events, dt, title)


def _what_entries(what, src: str) -> list[str] | None:
    if what is None:
        return None
    items = [w.strip() for w in (what.split(",") if isinstance(what, str) else what)]
    items = [w for w in items if w]
    unknown = [w for w in items if w not in PLOT_WHAT]
    if unknown or not items:
        raise PlotInputError(
            f"what: expected entries among {', '.join(PLOT_WHAT)}, got "
            f"{', '.join(map(repr, unknown or items)) or 'nothing'}"
        )
    return [w for w in PLOT_WHAT if w in items]


def _families(extras: list[str]) -> dict[str, list[str]]:
    """The augmented columns grouped by family: ``force_x`` -> ``force``, ``dl0_3`` ->
    ``dl0``, ``payload`` -> ``payload``."""
    import re

    groups: dict[str, list[str]] = {}
    for name in extras:
        family = re.sub(r"_(\d+|[xyz])$", "", name)
        groups.setdefault(family, []).append(name)
    return groups


def _guess_unit(family: str) -> str:
    """The unit of a state the estimate file names but :data:`_FAMILIES` does not list (e.g.
    an inertial observer's sensor biases), from its name."""
    for part, unit in (("acc", "m/s^2"), ("gyro", "rad/s"), ("torque", "N m"), ("force", "N")):
        if part in family:
            return unit
    return "unit not known"


def _sensor_columns_in(lg, rigid: bool, planar_rigid: bool) -> dict[str, list[str]]:
    """The log's other sensors (SPEC sections 3 and 6) by the names of ``estimate --json``'s
    ``sensors``, each with its columns present."""
    found = {}
    groups = {
        "tension": _indexed(lg, "tension_"),
        "acceleration": [f"acc_{a}" for a in _XYZ if f"acc_{a}" in lg],
        "position": [f"pos_{a}" for a in _XYZ if f"pos_{a}" in lg],
        "orientation": [f"quat_{a}" for a in "wxyz" if f"quat_{a}" in lg] if rigid else [],
        "angle": ["phi"] if planar_rigid and "phi" in lg else [],
        "gyroscope": [f"gyro_{a}" for a in _XYZ if f"gyro_{a}" in lg],
    }
    for sensor, cols in groups.items():
        if cols and any(np.any(np.isfinite(lg[c])) for c in cols):
            found[sensor] = cols
    return found


def _sensor_panels(est, lg, rigid, planar_rigid, axes, tensions, gravity, dt):
    """``[(title, ylabel, [(legend label, (T,) values, line style)])]``: each sensor's
    reading minus the estimate's prediction (or the reading alone where the estimate file
    cannot predict it)."""
    if not lg:
        return []
    panels = []
    present = _sensor_columns_in(lg, rigid, planar_rigid)
    if "tension" in present:
        # a load cell at t_k reads the tension under tau_{k-1} (SPEC section 3): the estimate
        # file's row k-1 (its tensions are under the torques of their row)
        lines = [
            (f"{c} - estimate", lg[c] - _previous(est[c]), ".")
            for c in present["tension"]
            if c in est
        ]
        if lines:
            panels.append(
                (
                    "load cells: reading - estimated tension (under the previous row's "
                    "torques, as the cells read)",
                    "residual [N]",
                    lines,
                )
            )
    if "position" in present:
        lines = [
            (f"pos_{a} - {a}", (lg[f"pos_{a}"] - est[a]) * 1e3, ".")
            for a in axes
            if f"pos_{a}" in lg
        ]
        panels.append(("position tracker: reading - estimated position", "residual [mm]", lines))
    if "acceleration" in present:
        cols = present["acceleration"]
        body = rigid or planar_rigid
        if gravity is not None and not body and all(f"v{c[-1]}" in est for c in cols):
            g = np.asarray(gravity, dtype=float).reshape(-1)
            # the acceleration over the previous interval (under tau_{k-1}, as it reads)
            lines = [
                (
                    f"{c} - (dv{c[-1]}/dt - g_{c[-1]})",
                    lg[c] - (_backward_rate(est[f"v{c[-1]}"], est["t"]) - g[i]),
                    ".",
                )
                for i, c in enumerate(cols)
            ]
            panels.append(
                (
                    "accelerometer: reading - specific force of the estimate "
                    "(backward differences)",
                    "residual [m/s^2]",
                    lines,
                )
            )
        else:
            why = "platform frame" if body else "pass gravity= to predict it"
            panels.append(
                (
                    f"accelerometer: reading (no prediction: {why})",
                    "specific force [m/s^2]",
                    [(c, lg[c], ".") for c in cols],
                )
            )
    if "orientation" in present and len(present["orientation"]) == 4:
        q_meas = np.stack([lg[f"quat_{a}"] for a in "wxyz"], axis=1)
        q_meas = q_meas / np.linalg.norm(q_meas, axis=1, keepdims=True)
        err = np.rad2deg(_rotation_error(q_meas, _quat_normalised(est)))
        panels.append(
            (
                "orientation tracker: rotation from the estimate to the reading (world)",
                "residual [deg]",
                [(f"r{a}", err[:, i], ".") for i, a in enumerate(_XYZ)],
            )
        )
    if "angle" in present:
        panels.append(
            (
                "angle sensor: reading - estimated phi",
                "residual [deg]",
                [("phi - estimate", _wrap_deg(np.rad2deg(lg["phi"] - est["phi"])), ".")],
            )
        )
    if "gyroscope" in present:
        cols = present["gyroscope"]
        if rigid and all(f"w{a}" in est for a in _XYZ):
            pred = _body_rates(_quat_normalised(est), np.stack([est[f"w{a}"] for a in _XYZ], 1))
            lines = [(f"{c} - estimate", lg[c] - pred[:, "xyz".index(c[-1])], ".") for c in cols]
        else:
            lines = [
                (f"{c} - w{c[-1]}", lg[c] - est[f"w{c[-1]}"], ".")
                for c in cols
                if f"w{c[-1]}" in est
            ]
        if lines:
            panels.append(
                (
                    "gyroscope: reading - estimated angular velocity (platform frame)",
                    "residual [rad/s]",
                    lines,
                )
            )
    return panels


def _previous(a: np.ndarray) -> np.ndarray:
    """Row ``k`` holds row ``k - 1`` of ``a`` (row 0 its own)."""
    return np.concatenate([a[:1], a[:-1]])


def _backward_rate(a: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``(a_k - a_{k-1}) / (t_k - t_{k-1})`` (row 0: the first interval's)."""
    rate = np.diff(a) / np.diff(t)
    return np.concatenate([rate[:1], rate])


def _compose(panels: list[_Panel], t: np.ndarray, events: list, dt: float, title: str):
    """Lay the panels out on a shared time axis (a right-hand error column when any panel
    has one), shade the warnings, and return the Figure."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    two = any(p.error is not None for p in panels)
    rows = max(1, len(panels))
    fig = Figure(figsize=(13.0 if two else 8.0, 1.5 * rows + 1.3), layout="constrained")
    grid = fig.add_gridspec(rows, 2 if two else 1)
    first = None
    all_axes = []
    last_section = None
    for r, panel in enumerate(panels):
        spec = grid[r, 0] if (two and panel.error is not None) else grid[r, :]
        ax = fig.add_subplot(spec, sharex=first)
        first = first or ax
        panel.draw(ax)
        new_section = panel.section != last_section
        if panel.title:
            ax.set_title(panel.title, fontsize=8.5, loc="left")
        if new_section or panel.section in ("augmented", "sensors", "tensions", "nis"):
            handles, _ = ax.get_legend_handles_labels()
            if handles:
                where = "upper right" if panel.section == "tensions" else "best"
                ax.legend(
                    fontsize=7, loc=where, ncol=min(5 if two else 3, len(handles)), framealpha=0.8
                )
        all_axes.append((r, ax))
        if two and panel.error is not None:
            err_ax = fig.add_subplot(grid[r, 1], sharex=first)
            panel.error(err_ax)
            if new_section or panel.section == "tensions":
                err_ax.set_title(
                    "error against the truth"
                    if panel.section != "tensions"
                    else "tension error (estimate - truth), per cable",
                    fontsize=8.5,
                    loc="left",
                )
                handles, _ = err_ax.get_legend_handles_labels()
                if handles:
                    err_ax.legend(fontsize=7, loc="best", ncol=2, framealpha=0.8)
            all_axes.append((r, err_ax))
        last_section = panel.section
    # time labels on the last row, and on the last two-column row above spanning ones
    split = [r for r, p in enumerate(panels) if p.error is not None]
    labelled = {rows - 1, split[-1] if split else rows - 1}
    for r, ax in all_axes:
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7.5)
        ax.yaxis.label.set_size(8.5)
        if r in labelled:
            ax.set_xlabel("t [s]", fontsize=8.5)
        else:
            ax.tick_params(labelbottom=False)
    legend = _shade_warnings([ax for _, ax in all_axes], events, dt)
    if legend:
        fig.legend(
            handles=[Patch(color=c, alpha=0.3, label=label) for c, label in legend],
            loc="outside lower center",
            ncol=min(4, len(legend)),
            fontsize=8,
            title="warnings of the run (shaded on the time axis)",
            title_fontsize=8,
        )
    fig.suptitle(title, fontsize=10)
    if first is not None and len(t):
        first.set_xlim(float(t[0]), float(t[-1]))
    return fig


def _shade_warnings(axes, events: list, dt: float) -> list[tuple[str, str]]:
    """Shade each warning's time range (at least two samples wide) on every axis; return the
    legend's ``(colour, label)`` per kind present."""
    by_kind: dict[str, list] = {}
    for event in events:
        by_kind.setdefault(str(event.get("kind", "other")), []).append(event)
    legend = []
    for kind, group in by_kind.items():
        colour, what = _WARNING_STYLE.get(kind, ("0.5", kind))
        for event in group:
            t0, t1 = float(event["t_start"]), float(event["t_end"])
            if t1 - t0 < 2 * dt:
                t0, t1 = t0 - dt, t1 + dt
            for ax in axes:
                ax.axvspan(t0, t1, color=colour, alpha=0.15, lw=0)
        which = sorted({e[k] for e in group for k in ("cable", "encoder") if k in e})
        noun = "cable" if any("cable" in e for e in group) else "encoder"
        detail = (
            f" ({noun}{'s' if len(which) > 1 else ''} {', '.join(map(str, which))})"
            if which
            else ""
        )
        legend.append((colour, f"{what}{detail}: {len(group)} event{'s' * (len(group) > 1)}"))
    return legend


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
