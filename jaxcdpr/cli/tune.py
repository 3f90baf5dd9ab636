"""``jaxcdpr tune``: the observers' parameters by gradient, on the paper's scenario or a log."""

from __future__ import annotations

from jaxcdpr.cli import common


def add_parser(sub) -> None:
    """The ``tune`` subcommand and its options."""
    tun = sub.add_parser("tune", help="tune the observers' parameters by gradient (optax)")
    common.add_study_options(tun, "cholesky")
    common.add_observers(tun)
    common.add_figures(tun)
    tun.add_argument(
        "--steps", type=common.NON_NEGATIVE_INT, default=60, help="Adam steps per observer"
    )
    tun.add_argument(
        "--learning-rate", type=common.POSITIVE, default=0.05, help="on the log parameters"
    )
    tun.add_argument(
        "--draws", type=common.POSITIVE_INT, default=8, help="perturbed models per loss"
    )
    tun.add_argument(
        "--loss",
        choices=("rms", "nll"),
        default="rms",
        help="RMS error (needs truth) or innovations' negative log-likelihood",
    )
    tun.add_argument("--save", metavar="P.json", help="write the tuned parameters here")
    tun.add_argument(
        "--dtype",
        choices=("float64", "float32"),
        default="float64",
        help="the tuning's precision (see docs/tuning.md)",
    )
    common.add_robot(tun, f"the log's robot: {common.ROBOT_HELP}")
    common.add_log(tun, "the log to tune on (with --robot)")
    common.add_truth(tun)
    common.add_validation(tun, "fraction of the log held out at its end (%(default)s)")
    tun.set_defaults(run=run)


def run(args, console: common.Console) -> int:
    """``tune`` on the paper's scenario, or on a log with ``--robot``, ``--log``, ``--truth``."""
    if args.log or args.robot or args.truth:
        if args.dtype != "float64":
            raise common.UsageError("--dtype: float32 tunes the simulated study only, not --log")
        return run_log(args, console)
    from jaxcdpr.paper import PAPER_TABLE2
    from jaxcdpr.plotting import plot_tuning
    from jaxcdpr.robot import paper_robot
    from jaxcdpr.studies import tuning_study
    from jaxcdpr.tuning import save_params

    names = common.observer_names(args.filter)
    out = tuning_study(
        common.study_config(args),
        observers=names,
        steps=args.steps,
        learning_rate=args.learning_rate,
        draws=args.draws,
        perturb=args.perturb,
        seed=args.seed,
        loss=args.loss,
        progress=console.progress,
        step_progress=lambda name: console.bar(f"tune {name}"),
        dtype=args.dtype,
    )
    for name in names:
        res = out[name]
        print(
            f"\n{name}: held-out RMS (validation motion and draws) before and after tuning, "
            f"mean over {args.draws} perturbed models; in-sample (the motion and draws tuned "
            f"on) for reference"
        )
        heads = ("valid.", "-> after", "in-sample", "-> after", "paper T2")
        _print_rms(res, heads, 3, extra=PAPER_TABLE2[name])
        params = ", ".join(
            f"{k} = {v:.4g}" for k, v in res["params"].items() if not isinstance(v, list)
        )
        print(f"tuned: {params}; training loss {res['losses'][0]:.4f} -> {res['losses'][-1]:.4f}")
        print_consistency(res["consistency"])
    print(f"\nDone in {console.elapsed():.1f} s, all included (the tuning {out['seconds']:.1f} s).")
    if args.save:
        save_params(args.save, {name: out[name]["tuned"] for name in names}, paper_robot())
        print(f"Parameters saved to {args.save} (use with --params).")
    if not args.no_figures:
        paths = plot_tuning({name: out[name] for name in names}, args.out)
        print(f"Figures written to {', '.join(str(p) for p in paths)}")
    if args.json:
        payload = {
            name: {k: v for k, v in out[name].items() if k not in ("options", "tuned")}
            for name in names
        }
        payload["seconds"] = out["seconds"]
        common.write_json(args.json, payload)
    return 0


def _unit(key: str) -> str:
    """The unit of an RMS key: ``m``, ``m/s``, a rigid platform's ``rad`` and ``rad/s``."""
    if key.startswith("v"):
        return "m/s"
    if key.startswith("w"):
        return "rad/s"
    return "rad" if key in ("rx", "ry", "rz", "phi") else "m"


def _print_rms(res, heads, d, extra=None, loss="rms", names=None) -> None:
    """The table of one observer: held-out and in-sample, before and after (and ``extra``);
    ``names``: the RMS keys (default those of a point mass in ``d`` dimensions)."""
    from jaxcdpr.metrics import coordinate_names

    print(f"{'':<9}" + "".join(f"{h:>11}" for h in heads))
    names = coordinate_names(d) if names is None else names
    for k in names if loss == "rms" else ("nll",):
        row = [
            res["before"]["validation"][k],
            res["after"]["validation"][k],
            res["before"]["train"][k],
            res["after"]["train"][k],
        ]
        if extra is not None:  # the paper's scenario: units in brackets, without a space
            unit = "m/s" if k.startswith("v") else "m"
            print(common.rms_line(f"{k} [{unit}]", [*row, extra[k]]))
            continue
        unit = "" if k == "nll" else f" [{_unit(k)}]"
        print(common.rms_line(f"{k}{unit}", row))


def print_consistency(consistency: dict) -> None:
    """The held-out NIS and NEES before and after tuning, against their chi-square bands."""
    for when in ("before", "after"):
        cons = consistency[when]
        parts = []
        for stat in ("nis", "nees"):
            if stat in cons:
                c = cons[stat]
                inside = c["band"][0] <= c["mean"] <= c["band"][1]
                parts.append(
                    f"mean {stat.upper()} {c['mean']:.3g} (expected {c['dof']}, "
                    f"95 % band {c['band'][0]:.3g}..{c['band'][1]:.3g}: "
                    f"{'consistent' if inside else 'outside'})"
                )
        print(f"held-out consistency {when}: " + "; ".join(parts))


def run_log(args, console: common.Console) -> int:
    """``tune --robot R.toml --log L.csv [--truth T.csv]``: tuning on a user's own log."""
    from jaxcdpr.log_studies import log_tuning_study
    from jaxcdpr.rms_runs import rms_names
    from jaxcdpr.robot_files import load_robot
    from jaxcdpr.tuning import save_params

    if not (args.robot and args.log):
        raise common.UsageError(
            "--robot and --log: expected both to tune on a log (--truth optional)"
        )
    if not 0.0 < args.validation < 1.0:
        raise common.UsageError(
            f"--validation: expected a fraction in (0, 1), got {args.validation}"
        )
    robot = load_robot(args.robot)
    names = common.observer_names(args.filter)
    with common.fit_errors(args.log):
        out = log_tuning_study(
            robot,
            args.log,
            args.truth,
            validation=args.validation,
            observers=names,
            steps=args.steps,
            learning_rate=args.learning_rate,
            uk_method=args.uk_method,
            quantization=common.quantization(args),
            progress=console.progress,
            step_progress=lambda name: console.bar(f"tune {name}"),
        )
    rows = out["rows"]
    for name in names:
        print(
            f"\n{name} on {robot.name}: held-out tail ({rows['validation']} rows, "
            f"{args.validation:g} of the log) before and after tuning on the first "
            f"{rows['train']} rows; in-sample for reference"
        )
        heads = ("held-out", "-> after", "in-sample", "-> after")
        _print_rms(out[name], heads, robot.d, loss=out["loss"], names=rms_names(robot))
        print_consistency(out[name]["consistency"])
    what = "RMS error against --truth" if out["loss"] == "rms" else "innovations NLL"
    print(f"\nDone in {console.elapsed():.1f} s (the tuning {out['seconds']:.1f} s; loss: {what}).")
    if args.save:
        save_params(args.save, {name: out[name]["tuned"] for name in names}, robot)
        print(f"Parameters saved to {args.save} (use with estimate --robot {args.robot} --params).")
    if args.json:
        payload = {"loss": out["loss"], "rows": rows, "dt": out["dt"], "encoders": out["encoders"]}
        for name in names:
            payload[name] = {k: v for k, v in out[name].items() if k not in ("options", "tuned")}
        payload["seconds"] = out["seconds"]
        common.write_json(args.json, payload)
    return 0
