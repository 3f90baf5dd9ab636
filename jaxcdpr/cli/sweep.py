"""``jaxcdpr sweep``: the Monte-Carlo model-error study (vmapped, sharded)."""

from __future__ import annotations

from jaxcdpr.cli import common


def add_parser(sub) -> None:
    """The ``sweep`` subcommand and its options."""
    swp = sub.add_parser("sweep", help="Monte-Carlo model-error study (vmapped, sharded)")
    common.add_study_options(
        swp, "cholesky", ("inertia", "mass", "radius", "exit-points", "attachments")
    )
    common.add_observers(swp)
    swp.add_argument(
        "--draws", type=common.POSITIVE_INT, default=1000, help="number of random models"
    )
    swp.add_argument(
        "--spread", type=common.NON_NEGATIVE, default=0.1, help="masses x 1+U[0,spread]"
    )
    swp.add_argument(
        "--law",
        choices=("uniform", "symmetric"),
        default="uniform",
        help="U[0, spread] (the paper) or U[-spread, spread]",
    )
    swp.add_argument(
        "--chunk-size", type=common.POSITIVE_INT, default=256, help="draws per compiled call"
    )
    swp.add_argument(
        "--dtype",
        choices=("float64", "float32"),
        default="float64",
        help="the observers' precision (see docs/performance.md)",
    )
    common.add_robot(swp, f"{common.ROBOT_HELP} (default: the paper's)")
    swp.add_argument("--to", type=float, nargs="+", metavar="X", help="end of the motion, m")
    swp.add_argument(
        "--from",
        dest="from_",
        type=float,
        nargs="+",
        metavar="X",
        help="start of the motion, m (default: the robot's home)",
    )
    swp.add_argument(
        "--rotate",
        type=float,
        nargs="+",
        metavar="V",
        help="a rigid platform's rotation during the motion: AX AY AZ DEG about a world axis "
        "through the centre of mass (planar: DEG)",
    )
    swp.add_argument("--duration", type=common.POSITIVE, default=None, help="motion time, s (2)")
    swp.add_argument("--dt", type=common.POSITIVE, default=None, help="sample time, s (1e-3)")
    common.add_encoders(swp)
    common.add_tension_limits(swp)
    common.add_augmentation(swp)
    swp.set_defaults(run=run)


def _point(values, robot, flag: str):
    import numpy as np

    point = np.asarray(values, dtype=float)
    if point.shape != (robot.d,):
        raise common.UsageError(
            f"{flag}: expected {robot.d} coordinates for this robot, got {len(values)}"
        )
    return point


def _motion(args) -> tuple:
    """``(robot or None, the sweep_study keywords of --robot, --to, --from, --rotate)``."""
    from jaxcdpr.cli.simulate import parse_rotation
    from jaxcdpr.robot_files import load_robot

    if not args.robot:
        if args.to is not None or args.from_ is not None or args.rotate is not None:
            raise common.UsageError(
                "--to/--from/--rotate: give --robot too (without it, the paper's motion)"
            )
        if args.perturb == "attachments":
            raise common.UsageError(
                "--perturb attachments: the paper's robot has a point-mass end-effector (no "
                "attachment points); give --robot with a rigid platform ([platform] table)"
            )
        return None, {}
    robot = load_robot(args.robot)
    _check_platform_flags(args, robot)
    if args.to is None:
        raise common.UsageError("--to: expected the motion's end point with --robot")
    start = robot.home if args.from_ is None else _point(args.from_, robot, "--from")
    motion = dict(robot=robot, start=start, end=_point(args.to, robot, "--to"))
    if robot.rigid:
        axis, angle = parse_rotation(args.rotate, robot, args.robot)
        motion.update(axis=axis, angle=angle)
    return robot, motion


def _check_platform_flags(args, robot) -> None:
    """The flags that need (or cannot take) a rigid platform: exit 2, naming the flag."""
    if not robot.rigid:
        if args.perturb == "attachments":
            raise common.UsageError(
                f"--perturb attachments: {args.robot} has a point-mass end-effector (no "
                f"[platform] table, no attachment points); use exit-points, radius, inertia "
                f"or mass"
            )
        if args.rotate is not None:
            raise common.UsageError(
                f"--rotate: {args.robot} has a point-mass end-effector (no [platform] table), "
                f"which cannot rotate; drop --rotate"
            )
        return
    if args.encoders and len(args.encoders) < robot.twist_size:
        raise common.UsageError(
            f"--encoders: a {robot.d}D platform needs at least {robot.twist_size} motors with "
            f"an encoder, got {len(args.encoders)}"
        )


def run(args, console: common.Console) -> int:
    """Runs the sweep, prints the RMS statistics per observer, writes ``--json``."""
    from jaxcdpr.studies import sweep_study

    names = common.observer_names(args.filter)
    robot, motion = _motion(args)
    common.platform_estimate_only(args.estimate, robot, args.robot)
    if args.perturb in ("exit-points", "attachments") and args.spread > 0.05:
        what = args.perturb.replace("-", " ").replace("attachments", "attachment points")
        console.progress(
            f"{what} moved by up to {args.spread:g} m per axis (--spread is in m here)"
        )
    out = sweep_study(
        common.study_config(args, robot),
        draws=args.draws,
        spread=args.spread,
        law=args.law,
        perturb=args.perturb,
        seed=args.seed,
        observers=names,
        chunk_size=min(args.chunk_size, args.draws + 1),  # + the nominal model: what runs
        estimate=args.estimate,
        progress=console.progress,
        chunk_progress=console.bar("sweep"),
        dtype=args.dtype,
        **motion,
        **common.tension_flags(args, robot),
    )
    _print_tables(args, names, robot, out)
    print(f"\nDone in {console.elapsed():.1f} s, all included (the sweep {out['seconds']:.1f} s).")
    if args.json:
        common.write_json(args.json, out)
    return 0


def _print_tables(args, names, robot, out) -> None:
    """Per observer (and augmented observer): the RMS over the draws, nominal to max."""
    from jaxcdpr.rms_runs import rms_names
    from jaxcdpr.robot import paper_robot

    low = f"-{args.spread:g}" if args.law == "symmetric" else "0"
    laws = {
        "inertia": f"m and Jm x 1+U[{low}, {args.spread:g}] (inertia only)",
        "mass": f"m and Jm x 1+U[{low}, {args.spread:g}] (weight too)",
        "radius": f"winch radii x 1+U[-{args.spread:g}, {args.spread:g}]",
        "exit-points": f"exit points + U[-{args.spread:g}, {args.spread:g}] m per axis",
        "attachments": f"attachments + U[-{args.spread:g}, {args.spread:g}] m per axis",
    }
    if robot is not None and robot.rigid and args.perturb in ("inertia", "mass"):
        laws[args.perturb] = laws[args.perturb].replace("m and Jm", "m, I and Jm")
    tables = [("", out)]
    if "augmented" in out:
        tables.append((f" + {args.estimate} estimation", out["augmented"]))
    keys = rms_names(paper_robot() if robot is None else robot)
    paper = out.get("paper_table3")
    for name in names:
        for label, table in tables:
            where = "" if robot is None else f" on {robot.name}"
            print(f"\n{name}{label}{where}: RMS over {args.draws} draws, {laws[args.perturb]}")
            last = "paper T3" if paper else "FK"
            heads = ("nominal", "mean", "median", "p95", "max", last)
            wide = 11 if any(len(k) > 1 and k[0] == "w" for k in keys) else 9  # rad/s
            print(f"{'':<{wide}}" + "".join(f"{h:>11}" for h in heads))
            for k in keys:
                unit = _UNITS.get(k[0], "m")
                stats = [table[name][s][k] for s in ("mean", "median", "p95", "max")]
                ref = paper[name][k] if paper else out["FK"][k]
                row = [table["nominal"][name][k], *stats, ref]
                print(f"{k + ' [' + unit + ']':<{wide}}" + common.rms_line("", row)[9:])


#: The unit of an RMS key by its first letter (x, y, z: m).
_UNITS = {"v": "m/s", "r": "rad", "p": "rad", "w": "rad/s"}
