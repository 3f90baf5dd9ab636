"""The panels of a figure of an estimate file (:func:`jaxcdpr.estimate_figure.plot_estimate`):
one :class:`Panel` per row, the other sensors' panels, and the composition of the rows into one
figure with the warnings shaded."""

from __future__ import annotations

import numpy as np

from jaxcdpr.plot_inputs import (
    PLOT_WHAT,
    WARNING_STYLE,
    XYZ,
    PlotWhatError,
    body_rates,
    indexed_columns,
    quat_normalised,
    rotation_error,
    wrap_deg,
)


class Panel:
    """One row of the figure: ``draw(ax)`` the values, ``error(ax)`` the error against the
    truth (the right column) or ``None`` (the panel spans the figure's width)."""

    def __init__(self, section: str, draw, error=None, title: str = ""):
        self.section, self.draw, self.error, self.title = section, draw, error, title


def what_entries(what, src: str) -> list[str] | None:
    """The entries of ``what`` (``--what``: a comma-joined string or a sequence) in the figure's
    order (:data:`~jaxcdpr.plot_inputs.PLOT_WHAT`), ``None`` for the default; PlotInputError
    if unknown."""
    if what is None:
        return None
    items = [w.strip() for w in (what.split(",") if isinstance(what, str) else what)]
    items = [w for w in items if w]
    unknown = [w for w in items if w not in PLOT_WHAT]
    if unknown or not items:
        raise PlotWhatError(
            f"what: expected entries among {', '.join(PLOT_WHAT)}, got "
            f"{', '.join(map(repr, unknown or items)) or 'nothing'}"
        )
    return [w for w in PLOT_WHAT if w in items]


def extra_families(extras: list[str]) -> dict[str, list[str]]:
    """The augmented columns grouped by family: ``force_x`` -> ``force``, ``dl0_3`` ->
    ``dl0``, ``da_2_y`` -> ``da``, ``payload`` -> ``payload``."""
    import re

    groups: dict[str, list[str]] = {}
    for name in extras:
        family = re.sub(r"_(\d+_[xyz]|\d+|[xyz])$", "", name)
        groups.setdefault(family, []).append(name)
    return groups


def guess_unit(family: str) -> str:
    """The unit of a state the estimate file names but :data:`COLUMN_FAMILIES` does not list (e.g.
    an inertial observer's sensor biases), from its name."""
    for part, unit in (("acc", "m/s^2"), ("gyro", "rad/s"), ("torque", "N m"), ("force", "N")):
        if part in family:
            return unit
    return "unit not known"


def sensor_columns_in(lg, rigid: bool, planar_rigid: bool) -> dict[str, list[str]]:
    """The log's other sensors (SPEC sections 3 and 6) by the names of ``estimate --json``'s
    ``sensors``, each with its columns present."""
    found = {}
    groups = {
        "tension": indexed_columns(lg, "tension_"),
        "acceleration": [f"acc_{a}" for a in XYZ if f"acc_{a}" in lg],
        "position": [f"pos_{a}" for a in XYZ if f"pos_{a}" in lg],
        "orientation": [f"quat_{a}" for a in "wxyz" if f"quat_{a}" in lg] if rigid else [],
        "angle": ["phi"] if planar_rigid and "phi" in lg else [],
        "gyroscope": [f"gyro_{a}" for a in XYZ if f"gyro_{a}" in lg],
    }
    for sensor, cols in groups.items():
        if cols and any(np.any(np.isfinite(lg[c])) for c in cols):
            found[sensor] = cols
    return found


def build_sensor_panels(est, lg, rigid, planar_rigid, axes, tensions, gravity, dt):
    """``[(title, ylabel, [(legend label, (T,) values, line style)])]``: each sensor's
    reading minus the estimate's prediction (or the reading alone where the estimate file
    cannot predict it)."""
    if not lg:
        return []
    panels = []
    present = sensor_columns_in(lg, rigid, planar_rigid)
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
        err = np.rad2deg(rotation_error(q_meas, quat_normalised(est)))
        panels.append(
            (
                "orientation tracker: rotation from the estimate to the reading (world)",
                "residual [deg]",
                [(f"r{a}", err[:, i], ".") for i, a in enumerate(XYZ)],
            )
        )
    if "angle" in present:
        panels.append(
            (
                "angle sensor: reading - estimated phi",
                "residual [deg]",
                [("phi - estimate", wrap_deg(np.rad2deg(lg["phi"] - est["phi"])), ".")],
            )
        )
    if "gyroscope" in present:
        cols = present["gyroscope"]
        if rigid and all(f"w{a}" in est for a in XYZ):
            pred = body_rates(quat_normalised(est), np.stack([est[f"w{a}"] for a in XYZ], 1))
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


def compose_figure(panels: list[Panel], t: np.ndarray, events: list, dt: float, title: str):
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
        colour, what = WARNING_STYLE.get(kind, ("0.5", kind))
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
