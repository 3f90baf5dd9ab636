"""A figure of any estimate file (`jaxcdpr plot`): :func:`plot_estimate`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxcdpr.plot_inputs import (
    COLUMN_FAMILIES,
    MAX_POINTS,
    PLOT_WHAT,
    XYZ,
    PlotInputError,
    indexed_columns,
    quat_normalised,
    report_columns,
    roll_pitch_yaw,
    rotation_error,
    source_columns,
    wrap_deg,
)
from jaxcdpr.plot_panels import (
    Panel,
    build_sensor_panels,
    compose_figure,
    extra_families,
    guess_unit,
    sensor_columns_in,
    what_entries,
)

__all__ = [
    "plot_estimate",
]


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
        :data:`jaxcdpr.log_warnings.SLACK_THRESHOLD`.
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

    from jaxcdpr.log_warnings import NIS_FACTOR, NIS_WINDOW, SLACK_THRESHOLD, windowed_nis

    src, est = source_columns(estimate, "estimate file")
    truth_src, tru = source_columns(truth, "truth file")
    log_src, lg = source_columns(log, "log")
    rep_src, rep = report_columns(report)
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
    entries = what_entries(what, src)

    # --- what the files hold ------------------------------------------------------------
    rigid = all(k in est for k in ("qw", "qx", "qy", "qz"))
    planar_rigid = "phi" in est
    axes = [a for a in XYZ if a in est]
    if rigid and truth is not None and not all(k in tru for k in ("qw", "qx", "qy", "qz")):
        raise PlotInputError(
            f"{truth_src}: expected the orientation columns qw, qx, qy, qz "
            f"of the estimate in the truth"
        )
    tensions = indexed_columns(est, "tension_")
    known = {
        "t",
        "nis",
        *axes,
        *(f"v{a}" for a in axes),
        *tensions,
        *indexed_columns(est, "theta_"),
        *indexed_columns(est, "omega_"),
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
    sensor_panels = build_sensor_panels(est, lg, rigid, planar_rigid, axes, tensions, gravity, dt)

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

    panels: list[Panel] = []

    def add_series(section, name, label, unit, value, sd, true, err, err_unit, scale_err, title=""):
        def draw(ax):
            series(ax, value, sd, true)
            ax.set_ylabel(f"{label} [{unit}]")

        def error(ax):
            error_series(ax, err, sd, scale_err)
            ax.set_ylabel(f"{label} error [{err_unit}]")

        panels.append(Panel(section, draw, error if err is not None else None, title))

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
            q = quat_normalised(est)
            rpy = np.rad2deg(roll_pitch_yaw(q))
            err = None
            if tru:
                qt = quat_normalised(tru)
                rpy_t = np.rad2deg(roll_pitch_yaw(qt))
                err = np.rad2deg(rotation_error(qt, q))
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
                None if true is None else wrap_deg(np.rad2deg(est["phi"] - true)),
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
        for family, names in extra_families(extras).items():
            what_it_is, unit = COLUMN_FAMILIES.get(family, (family, guess_unit(family)))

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
                Panel("augmented", draw, None, f"{what_it_is} ({est_label}; shaded: {sd_label})")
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
            Panel(
                "tensions",
                draw_tensions,
                error_tensions if true_t else None,
                f"cable tensions ({est_label})",
            )
        )
    # --- NIS ------------------------------------------------------------------------------
    if "nis" in entries:
        nis = est["nis"]
        enc_cols = indexed_columns(lg, "theta_") or indexed_columns(lg, "count_")
        fused = rep.get("sensors")
        if lg and enc_cols:
            readings = np.stack([np.isfinite(lg[c]) for c in enc_cols], axis=1)
            observed = readings.all(axis=1).astype(float)
            dof = readings.sum(axis=1).astype(float)
            for sensor, cols in sensor_columns_in(lg, rigid, planar_rigid).items():
                if fused is None or sensor in fused:
                    dof = dof + np.sum([np.isfinite(lg[c]) for c in cols], axis=0)
            dof_note = "readings per row"
        else:
            n_enc = len(rep.get("encoders") or indexed_columns(est, "theta_")) or 1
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
            Panel("nis", draw_nis, None, "normalised innovation squared (filter's innovations)")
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

            panels.append(Panel("sensors", draw, None, title_))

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
            w: compose_figure(
                [p for p in panels if p.section == w], tt, events, dt, f"{title}: {w}"
            )
            for w in entries
        }
    return compose_figure(panels, tt, events, dt, title)
