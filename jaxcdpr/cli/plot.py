"""``jaxcdpr plot``: a figure of an estimate file (PNG, PDF or SVG)."""

from __future__ import annotations

from jaxcdpr.cli import common


def add_parser(sub) -> None:
    """The ``plot`` subcommand and its options."""
    plo = sub.add_parser(
        "plot",
        help="a figure of an estimate file (PNG, PDF or SVG)",
        description="A figure of an estimate file (estimate --out, or a truth in its format): "
        "per axis the estimate and its +-2 sd band (filtered or smoothed, as --json says), "
        "the truth and the error against it (--truth), the cable tensions with the slack "
        "threshold, the windowed NIS with its chi-square band, the other sensors' readings "
        "minus the estimate's predictions (--log), and the run's warnings (--json) shaded on "
        "the shared time axis. Every --what entry asked for goes into ONE figure, a block of "
        "panels per entry, unless --out contains {what}: then one file per entry, e.g. --out "
        "fig_{what}.png writes fig_pose.png, fig_nis.png, ... Bad input (a missing or "
        "unreadable file, a file without the columns needed, a truth or log on other times, "
        "an unknown --what) exits 2 naming it, with nothing written.",
    )
    plo.add_argument("estimate", metavar="EST.csv", help="the estimate file")
    common.add_truth(plo, "the true states (estimate format: simulate --truth), same times")
    common.add_log(
        plo,
        "the measurement log of the estimate: sensors' panels, and the "
        "encoders read per row for the NIS band",
    )
    common.add_json(
        plo, "estimate --json's summary: warnings shaded, filtered or smoothed", metavar="EST.json"
    )
    plo.add_argument(
        "--out",
        required=True,
        type=common.figure_path,
        metavar="FIG.png",
        help="the figure: .png, .pdf or .svg (with {what} in it: one per entry)",
    )
    plo.add_argument(
        "--what",
        metavar="LIST",
        help="comma-separated: pose, velocity, augmented (payload, force, ... of "
        "estimate --estimate), tensions, nis, sensors; default: all the files "
        "allow",
    )
    plo.set_defaults(run=run)


def run(args, console: common.Console) -> int:
    """Draws the figure(s) and writes them to ``--out``."""
    from jaxcdpr.estimate_figure import plot_estimate
    from jaxcdpr.plot_inputs import PlotInputError, PlotWhatError, save_figure

    each = "{what}" in args.out
    try:
        figures = plot_estimate(
            args.estimate,
            truth=args.truth,
            log=args.log,
            report=args.json,
            what=args.what,
            separate=each,
        )
    except PlotWhatError as err:  # "what: ..." of the library is --what here
        raise common.UsageError(f"--{err}") from None
    except PlotInputError as err:
        raise common.UsageError(str(err)) from None
    for what, fig in figures.items() if each else [(None, figures)]:
        out = args.out.replace("{what}", what) if each else args.out
        print(f"wrote {save_figure(fig, out)}")
    return 0
