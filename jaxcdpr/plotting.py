"""Figures: the paper's Figures 3-9 from a :class:`jaxcdpr.paper.StudyResult` and the tuning's;
matplotlib, headless. A figure of any estimate file (`jaxcdpr plot`):
:func:`jaxcdpr.estimate_figure.plot_estimate`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = [
    "plot_study",
    "plot_tuning",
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
