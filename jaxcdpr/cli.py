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


def _progress(message: str) -> None:
    print(f"[jaxcdpr] {message}", file=sys.stderr, flush=True)


def _fail(message: str) -> int:
    print(f"jaxcdpr: error: {message}", file=sys.stderr)
    return 2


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


def _reproduce(args) -> int:
    from jaxcdpr.observers import ObserverConfig
    from jaxcdpr.paper import PAPER_TABLE2, PAPER_TABLE3, StudyConfig, format_tables, reproduce
    from jaxcdpr.plotting import plot_study

    encoders = None
    if args.encoders:
        if (
            len(set(args.encoders)) != len(args.encoders)
            or not all(1 <= i <= 4 for i in args.encoders)
            or len(args.encoders) < 3
        ):
            return _fail(
                f"--encoders: expected at least 3 distinct motors in 1..4, got {args.encoders}"
            )
        encoders = tuple(sorted(i - 1 for i in args.encoders))
    config = StudyConfig(
        seed=args.seed,
        spread=args.spread,
        perturb=args.perturb,
        observer=ObserverConfig(
            linearization=args.linearization, uk_method=args.uk_method, encoders=encoders
        ),
    )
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
        cfg = dataclasses.asdict(config)
        cfg["observer"]["penalty"] = dict(config.observer.penalty._asdict())
        cfg["observer"]["baumgarte"] = dict(config.observer.baumgarte._asdict())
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
            },
        )
    return 0


def _progress_bar(label: str):
    def show(done: int, total: int) -> None:
        width = 30
        filled = int(width * done / total)
        end = "\n" if done == total else ""
        bar = "#" * filled + "." * (width - filled)
        print(f"\r[jaxcdpr] {label} [{bar}] {done}/{total}", end=end, file=sys.stderr, flush=True)

    return show


def _sweep(args) -> int:
    import jax
    import jax.numpy as jnp

    from jaxcdpr.observers import OBSERVER_NAMES, ObserverConfig
    from jaxcdpr.paper import PAPER_TABLE3, StudyConfig, simulate_paper_motion
    from jaxcdpr.robot import PAPER_START, paper_robot
    from jaxcdpr.simulate import check_taut
    from jaxcdpr.sweep import concat_robots, draw_models, stack_robots, summarize, sweep

    if args.draws < 1:
        return _fail(f"--draws: expected a positive number, got {args.draws}")
    if args.spread < 0:
        return _fail(f"--spread: expected a non-negative fraction, got {args.spread}")
    if args.chunk_size < 1:
        return _fail(f"--chunk-size: expected a positive number, got {args.chunk_size}")
    import time

    start = time.perf_counter()
    names = OBSERVER_NAMES if args.filter == "both" else (args.filter.upper(),)
    robot = paper_robot()
    study = StudyConfig()
    _progress("simulating the real system (projection model, RK4)")
    truth = simulate_paper_motion(robot, study)
    check_taut(truth)
    draws = draw_models(
        robot,
        jax.random.PRNGKey(args.seed),
        args.draws,
        args.spread,
        law=args.law,
        perturb=args.perturb,
    )
    models = concat_robots(stack_robots([robot]), draws)  # draw 0 is the nominal model
    config = ObserverConfig(uk_method=args.uk_method)
    devices = jax.devices()
    _progress(
        f"{args.draws} draws x {len(names)} observer(s) over {len(devices)} "
        f"{devices[0].platform} device(s), chunks of {args.chunk_size}"
    )
    rms = sweep(
        models,
        truth,
        study.dt,
        jnp.asarray(PAPER_START),
        config,
        observers=names,
        chunk_size=args.chunk_size,
        progress=_progress_bar("sweep"),
    )
    seconds = time.perf_counter() - start
    keys = list(PAPER_TABLE3["EKF-P"])
    payload = {
        "draws": args.draws,
        "perturb": args.perturb,
        "spread": args.spread,
        "law": args.law,
        "seed": args.seed,
        "nominal": {},
        "seconds": seconds,
        "devices": [str(d) for d in devices],
        "paper_table3": PAPER_TABLE3,
    }
    for name in names:
        nominal = dict(zip(keys, map(float, rms[name][0]), strict=True))
        stats = summarize(rms[name][1:], robot.d)
        payload["nominal"][name] = nominal
        payload[name] = stats
        print(
            f"\n{name}: RMS over {args.draws} draws, m and Jm x 1+{args.law} "
            f"[{'-' if args.law == 'symmetric' else '0'}, {args.spread:g}] ({args.perturb})"
        )
        print(
            f"{'':<9}{'nominal':>11}{'mean':>11}{'median':>11}{'p95':>11}{'max':>11}"
            f"{'paper T3':>11}"
        )
        for k in keys:
            unit = "m/s" if k.startswith("v") else "m"
            row = [nominal[k]] + [stats[s][k] for s in ("mean", "median", "p95", "max")]
            cells = "".join(f"{v:>11.3e}" for v in row)
            print(f"{k + ' [' + unit + ']':<9}{cells}{PAPER_TABLE3[name][k]:>11.2e}")
    print(f"\nDone in {seconds:.1f} s.")
    if args.json:
        _write_json(args.json, payload)
    return 0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxcdpr", description="State estimation of cable-driven parallel robots in JAX."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    rep = sub.add_parser("reproduce", help="run the paper's study: Tables 2 and 3, Figures 3-9")
    rep.add_argument("--out", default="jaxcdpr-out", help="folder for the figures (PNG)")
    rep.add_argument("--json", metavar="FILE", help="write machine-readable results here")
    rep.add_argument("--seed", type=int, default=0, help="seed of Table 3's mass draw")
    rep.add_argument("--spread", type=float, default=0.1, help="Table 3: masses x 1+U[0,spread]")
    rep.add_argument(
        "--perturb",
        choices=("inertia", "mass"),
        default="inertia",
        help="Table 3: perturb the inertia only (paper) or the weight too",
    )
    rep.add_argument(
        "--linearization",
        choices=("exact", "approximate"),
        default="exact",
        help="EKF transition Jacobian: jax.jacfwd, or the paper's eq. 21",
    )
    rep.add_argument(
        "--uk-method",
        choices=("pinv", "cholesky"),
        default="pinv",
        help="EKF-UK: SVD pseudoinverse (paper) or Cholesky solve",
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
    swp.add_argument("--filter", choices=("ekf-p", "ekf-uk", "both"), default="both")
    swp.add_argument("--draws", type=int, default=1000, help="number of random models")
    swp.add_argument("--spread", type=float, default=0.1, help="masses x 1+U[0,spread]")
    swp.add_argument(
        "--perturb",
        choices=("inertia", "mass"),
        default="inertia",
        help="perturb the inertia only (paper) or the weight too",
    )
    swp.add_argument(
        "--law",
        choices=("uniform", "symmetric"),
        default="uniform",
        help="U[0, spread] (paper) or U[-spread, spread]",
    )
    swp.add_argument("--seed", type=int, default=0)
    swp.add_argument("--chunk-size", type=int, default=256, help="draws per compiled call")
    swp.add_argument(
        "--uk-method",
        choices=("pinv", "cholesky"),
        default="cholesky",
        help="EKF-UK solve (equal here; cholesky is ~2.5x faster batched)",
    )
    swp.add_argument("--json", metavar="FILE", help="write machine-readable results here")
    swp.set_defaults(run=_sweep)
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

    try:
        return args.run(args)
    except (RobotFileError, MotionInfeasibleError, SlackCableError) as err:
        return _fail(str(err))


if __name__ == "__main__":
    sys.exit(main())
