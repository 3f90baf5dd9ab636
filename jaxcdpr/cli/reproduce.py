"""``jaxcdpr reproduce``: the paper's study, Tables 2 and 3 and Figures 3-9."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from jaxcdpr.cli import common


def add_parser(sub) -> None:
    """The ``reproduce`` subcommand and its options."""
    rep = sub.add_parser(
        "reproduce",
        help="run the paper's study: Tables 2 and 3, Figures 3-9",
        description="The paper's study on its robot and motion: Table 2, "
        "Table 3 (one perturbed draw) beside the paper's numbers, Figures 3-9 "
        "(and Figure 10 with --estimate) as PNG.",
    )
    common.add_study_options(rep, "pinv")
    common.add_figures(rep)
    rep.add_argument(
        "--spread", type=common.NON_NEGATIVE, default=0.1, help="Table 3: masses x 1+U[0,spread]"
    )
    rep.add_argument(
        "--linearization",
        choices=("exact", "approximate"),
        default="exact",
        help="EKF transition Jacobian: jax.jacfwd, or the paper's eq. 21",
    )
    common.add_encoders(rep)
    common.add_augmentation(rep)
    rep.set_defaults(run=run)


def observers_run(config, params_file: str | None) -> str:
    """What ran, per observer: ``EKF-P (tuned, P.json; + force estimation), EKF-UK (...)``."""
    from jaxcdpr.options import OBSERVER_NAMES

    parts = []
    for name in OBSERVER_NAMES:
        what = [f"tuned, {params_file}" if name in config.tuned else "default parameters"]
        if config.augment != "none":
            what.append(f"augmented: + {config.augment} estimation")
        parts.append(f"{name} ({'; '.join(what)})")
    return "Observers run: " + ", ".join(parts)


def run(args, console: common.Console) -> int:
    """Runs the study, prints the tables, writes the figures and ``--json``."""
    from jaxcdpr.options import OBSERVER_NAMES
    from jaxcdpr.paper import format_tables, reproduce
    from jaxcdpr.plotting import plot_study

    common.platform_estimate_only(args.estimate, None, None)
    config = common.study_config(args, seed=args.seed, spread=args.spread, perturb=args.perturb)
    untuned = [name for name in OBSERVER_NAMES if args.params and name not in config.tuned]
    if untuned:
        print(
            f"jaxcdpr: warning: {args.params} has no parameters for {', '.join(untuned)}; "
            f"it runs untuned (the scenario's default parameters)",
            file=sys.stderr,
        )
    result = reproduce(config, progress=console.progress)
    tables = format_tables(result)
    if config.augment != "none":  # the tables' rows are then the augmented observers'
        aug = f"observers augmented with {config.augment} estimation; the paper's are not"
        for table in ("Table 2", "Table 3"):
            tables = tables.replace(f"{table}. ", f"{table} ({aug}). ", 1)
    print(observers_run(config, args.params))
    print(tables)
    figures = []
    if not args.no_figures:
        console.progress(f"writing the figures to {args.out}")
        figures = [str(p) for p in plot_study(result, args.out)]
        which = "Figures 3-9"
        if any(Path(p).name.startswith("fig10") for p in figures):
            which += f" and Figure 10 ({config.augment} estimate)"
        print(f"\n{which} written to {args.out}/")
    print(
        f"Done in {console.elapsed():.1f} s, all included (the study itself "
        f"{result.seconds:.1f} s; minimum true cable tension {result.min_tension:.2f} "
        f"N)."
    )
    if args.json:
        _write_results(args, console, config, result, figures)
    return 0


def _write_results(args, console, config, result, figures) -> None:
    """``--json``: the tables beside the paper's, the configuration, the figures."""
    from jaxcdpr.paper import PAPER_TABLE2, PAPER_TABLE3

    cfg = dataclasses.asdict(dataclasses.replace(config, tuned={}))
    cfg["tuned"] = sorted(config.tuned)  # the observers whose parameters --params replaced
    common.write_json(
        args.json,
        {
            "table2": result.table2,
            "table3": result.table3,
            "seconds": result.seconds,
            "paper": {"table2": PAPER_TABLE2, "table3": PAPER_TABLE3},
            "perturbation": result.perturbation,
            "min_tension": result.min_tension,
            "figures": figures,
            "config": cfg,
            "params": args.params,
            "augmented": result.augmented,
            "wall_seconds": console.elapsed(),
        },
    )
