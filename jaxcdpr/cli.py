"""The ``jaxcdpr`` command line (SPEC section 4): parses, calls the library, prints."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from pathlib import Path

__all__ = ["main"]


class UsageError(ValueError):
    """A command-line value that cannot be used (exit status 2)."""


def _progress(message: str) -> None:
    print(f"[jaxcdpr] {message}", file=sys.stderr, flush=True)


def _bar(label: str):
    """A progress bar on stderr: ``show(done, total, loss=None)``."""

    def show(done: int, total: int, loss: float | None = None) -> None:
        width = 30
        filled = int(width * done / max(total, 1))
        tail = "" if loss is None else f"  loss {loss:.4f}"
        end = "\n" if done == total else ""
        bar = "#" * filled + "." * (width - filled)
        print(f"\r[jaxcdpr] {label} [{bar}] {done}/{total}{tail}", end=end, file=sys.stderr,
              flush=True)  # fmt: skip

    return show


def _write_json(path: str, payload: dict) -> None:
    def finite(obj):
        if isinstance(obj, float) and not math.isfinite(obj):
            raise ValueError(f"non-finite number in the JSON output: {obj}")
        if isinstance(obj, dict):
            return {k: finite(v) for k, v in obj.items()}
        if isinstance(obj, (list, tuple)):
            return [finite(v) for v in obj]
        return obj

    text = json.dumps(finite(payload), indent=2)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(text + "\n")


def _observer_names(choice: str) -> tuple[str, ...]:
    from jaxcdpr.observers import OBSERVER_NAMES

    return OBSERVER_NAMES if choice == "both" else (choice.upper(),)


def _study_config(args, **overrides):
    """A :class:`StudyConfig` from the options shared by the study commands."""
    from jaxcdpr.observers import ObserverConfig
    from jaxcdpr.paper import StudyConfig
    from jaxcdpr.tuning import load_params

    encoders = None
    if getattr(args, "encoders", None):
        enc = args.encoders
        if len(set(enc)) != len(enc) or not all(1 <= i <= 4 for i in enc) or len(enc) < 3:
            raise UsageError(f"--encoders: expected at least 3 distinct motors in 1..4, got {enc}")
        encoders = tuple(sorted(i - 1 for i in enc))
    observer = ObserverConfig(
        linearization=getattr(args, "linearization", "exact"),
        uk_method=args.uk_method,
        encoders=encoders,
    )
    tuned = ()
    if getattr(args, "params", None):
        from jaxcdpr.robot import paper_robot

        tuned = tuple(load_params(args.params, observer, robot=paper_robot()).items())
    return StudyConfig(observer=observer, tuned=tuned, **overrides)


def _rms_line(label: str, values: list[float]) -> str:
    return f"{label:<9}" + "".join(f"{v:>11.3e}" for v in values)


def _reproduce(args) -> int:
    from jaxcdpr.paper import PAPER_TABLE2, PAPER_TABLE3, format_tables, reproduce
    from jaxcdpr.plotting import plot_study

    config = _study_config(args, seed=args.seed, spread=args.spread, perturb=args.perturb)
    result = reproduce(config, progress=_progress)
    print(format_tables(result))
    figures = []
    if not args.no_figures:
        _progress(f"writing Figures 3-9 to {args.out}")
        figures = [str(p) for p in plot_study(result, args.out)]
        print(f"\nFigures 3-9 written to {args.out}/")
    print(
        f"Done in {result.seconds:.1f} s (minimum true cable tension {result.min_tension:.2f} N)."
    )
    if args.json:
        cfg = dataclasses.asdict(dataclasses.replace(config, tuned=()))
        _write_json(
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
            },
        )
    return 0


def _sweep(args) -> int:
    from jaxcdpr.metrics import coordinate_names
    from jaxcdpr.paper import sweep_study

    if args.draws < 1:
        raise UsageError(f"--draws: expected a positive number, got {args.draws}")
    if args.spread < 0:
        raise UsageError(f"--spread: expected a non-negative fraction, got {args.spread}")
    if args.chunk_size < 1:
        raise UsageError(f"--chunk-size: expected a positive number, got {args.chunk_size}")
    names = _observer_names(args.filter)
    out = sweep_study(
        _study_config(args),
        draws=args.draws,
        spread=args.spread,
        law=args.law,
        perturb=args.perturb,
        seed=args.seed,
        observers=names,
        chunk_size=args.chunk_size,
        progress=_progress,
        chunk_progress=_bar("sweep"),
    )
    low = "-" if args.law == "symmetric" else "0"
    which = "inertia only" if args.perturb == "inertia" else "weight too"
    for name in names:
        law = f"m and Jm x 1+U[{low}, {args.spread:g}] ({which})"
        print(f"\n{name}: RMS over {args.draws} draws, {law}")
        heads = ("nominal", "mean", "median", "p95", "max", "paper T3")
        print(f"{'':<9}" + "".join(f"{h:>11}" for h in heads))
        for k in coordinate_names(3):
            unit = "m/s" if k.startswith("v") else "m"
            stats = [out[name][s][k] for s in ("mean", "median", "p95", "max")]
            row = [out["nominal"][name][k], *stats, out["paper_table3"][name][k]]
            print(_rms_line(f"{k} [{unit}]", row))
    print(f"\nDone in {out['seconds']:.1f} s.")
    if args.json:
        _write_json(args.json, out)
    return 0


def _tune(args) -> int:
    from jaxcdpr.metrics import coordinate_names
    from jaxcdpr.paper import PAPER_TABLE2, tuning_study
    from jaxcdpr.plotting import plot_tuning
    from jaxcdpr.tuning import save_params

    if args.steps < 0:
        raise UsageError(f"--steps: expected a non-negative number, got {args.steps}")
    if args.draws < 1:
        raise UsageError(f"--draws: expected a positive number, got {args.draws}")
    if not args.learning_rate > 0:
        raise UsageError(f"--learning-rate: expected a positive number, got {args.learning_rate}")
    names = _observer_names(args.filter)
    out = tuning_study(
        _study_config(args),
        observers=names,
        steps=args.steps,
        learning_rate=args.learning_rate,
        draws=args.draws,
        perturb=args.perturb,
        seed=args.seed,
        loss=args.loss,
        progress=_progress,
        step_progress=lambda name: _bar(f"tune {name}"),
    )
    for name in names:
        res = out[name]
        print(f"\n{name}: RMS before and after tuning (mean over {args.draws} perturbed models)")
        heads = ("train", "-> after", "valid.", "-> after", "paper mot.", "paper T2")
        print(f"{'':<9}" + "".join(f"{h:>11}" for h in heads))
        for k in coordinate_names(3):
            unit = "m/s" if k.startswith("v") else "m"
            row = [res["before"]["train"][k], res["after"]["train"][k],
                   res["before"]["validation"][k], res["after"]["validation"][k],
                   res["paper_motion_after"][k], PAPER_TABLE2[name][k]]  # fmt: skip
            print(_rms_line(f"{k} [{unit}]", row))
        params = ", ".join(f"{k} = {v:.4g}" for k, v in res["params"].items() if k[-4:] != "diag")
        print(f"tuned: {params}; loss {res['losses'][0]:.4f} -> {res['losses'][-1]:.4f}")
    print(f"\nDone in {out['seconds']:.1f} s.")
    if args.save:
        save_params(args.save, {name: out[name]["config"] for name in names})
        print(f"Parameters saved to {args.save} (use with --params).")
    if not args.no_figures:
        paths = plot_tuning({name: out[name] for name in names}, args.out)
        print(f"Figures written to {', '.join(str(p) for p in paths)}")
    if args.json:
        payload = {
            name: {k: v for k, v in out[name].items() if k != "config"} for name in names
        }  # fmt: skip
        payload["seconds"] = out["seconds"]
        _write_json(args.json, payload)
    return 0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxcdpr", description="State estimation of cable-driven parallel robots in JAX."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p, uk_default: str):
        p.add_argument("--json", metavar="FILE", help="write machine-readable results here")
        p.add_argument("--params", metavar="P.json", help="tuned parameters (from tune --save)")
        p.add_argument(
            "--uk-method",
            choices=("pinv", "cholesky"),
            default=uk_default,
            help="EKF-UK: SVD pseudoinverse (paper) or Cholesky solve (equal here)",
        )
        p.add_argument("--seed", type=int, default=0, help="seed of the mass draws")
        p.add_argument(
            "--perturb",
            choices=("inertia", "mass"),
            default="inertia",
            help="perturb the inertia only (the paper's Table 3) or the weight too",
        )

    rep = sub.add_parser("reproduce", help="run the paper's study: Tables 2 and 3, Figures 3-9")
    common(rep, "pinv")
    rep.add_argument("--out", default="jaxcdpr-out", help="folder for the figures (PNG)")
    rep.add_argument("--spread", type=float, default=0.1, help="Table 3: masses x 1+U[0,spread]")
    rep.add_argument(
        "--linearization",
        choices=("exact", "approximate"),
        default="exact",
        help="EKF transition Jacobian: jax.jacfwd, or the paper's eq. 21",
    )
    rep.add_argument(
        "--encoders",
        type=int,
        nargs="+",
        metavar="I",
        help="motors (1-based) that carry an encoder; default all",
    )
    rep.add_argument("--no-figures", action="store_true", help="skip writing the figures")
    rep.set_defaults(run=_reproduce)

    swp = sub.add_parser("sweep", help="Monte-Carlo mass-perturbation study (vmapped, sharded)")
    common(swp, "cholesky")
    swp.add_argument("--filter", choices=("ekf-p", "ekf-uk", "both"), default="both")
    swp.add_argument("--draws", type=int, default=1000, help="number of random models")
    swp.add_argument("--spread", type=float, default=0.1, help="masses x 1+U[0,spread]")
    swp.add_argument(
        "--law",
        choices=("uniform", "symmetric"),
        default="uniform",
        help="U[0, spread] (the paper) or U[-spread, spread]",
    )
    swp.add_argument("--chunk-size", type=int, default=256, help="draws per compiled call")
    swp.set_defaults(run=_sweep)

    tun = sub.add_parser("tune", help="tune the observers' parameters by gradient (optax)")
    common(tun, "cholesky")
    tun.add_argument("--filter", choices=("ekf-p", "ekf-uk", "both"), default="both")
    tun.add_argument("--steps", type=int, default=60, help="Adam steps per observer")
    tun.add_argument("--learning-rate", type=float, default=0.05, help="on the log parameters")
    tun.add_argument("--draws", type=int, default=8, help="perturbed models per loss")
    tun.add_argument(
        "--loss",
        choices=("rms", "nll"),
        default="rms",
        help="RMS error (needs truth) or innovations' negative log-likelihood",
    )
    tun.add_argument("--save", metavar="P.json", help="write the tuned parameters here")
    tun.add_argument("--out", default="jaxcdpr-out", help="folder for the tuning figures")
    tun.add_argument("--no-figures", action="store_true", help="skip writing the figures")
    tun.set_defaults(run=_tune)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``jaxcdpr`` console script; returns the exit status."""
    args = _parser().parse_args(argv)
    # One XLA host device per core, so sharded sweeps use every core (must precede JAX's
    # backend initialisation; a user's own XLA_FLAGS win).
    os.environ.setdefault(
        "XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}"
    )
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxcdpr.motion import MotionInfeasibleError
    from jaxcdpr.robot import RobotFileError
    from jaxcdpr.simulate import SlackCableError
    from jaxcdpr.tuning import ParamsFileError

    try:
        return args.run(args)
    except (
        UsageError,
        RobotFileError,
        ParamsFileError,
        MotionInfeasibleError,
        SlackCableError,
    ) as err:
        print(f"jaxcdpr: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
