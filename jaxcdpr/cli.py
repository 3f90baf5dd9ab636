"""The ``jaxcdpr`` command line (SPEC section 4): parses, calls the library, prints."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

__all__ = ["main"]

#: When the command started (before JAX's import): "Done in" counts from here.
_T0 = time.perf_counter()
#: ``--quiet``: no progress lines on stderr (warnings and errors still print).
_QUIET = False
#: The robots shipped in ``jaxcdpr/robots`` (names that ``--robot`` and ``load_robot`` take).
ROBOT_HELP = (
    "robot file (TOML), or a shipped robot by name: paper (= paper_cspr, the paper's 4-cable "
    "robot), planar_3cable, spatial_8cable; with a rigid platform: spatial_8cable_rigid, "
    "planar_4cable_bar"
)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("jaxcdpr")
    except PackageNotFoundError:  # run from a source tree that was not installed
        return "unknown (not installed)"


def _elapsed() -> float:
    """Seconds since the command started, imports, compilation and figures included."""
    return time.perf_counter() - _T0


def _cache_dir(no_cache: bool = False) -> Path | None:
    """Folder of JAX's persistent compilation cache for the command line, or ``None`` (off).

    Off with ``--no-cache`` or ``JAXCDPR_NO_CACHE=1``; ``JAXCDPR_CACHE_DIR`` moves it; default
    ``$XDG_CACHE_HOME/jaxcdpr/jax`` (``~/.cache/jaxcdpr/jax``).
    """
    if no_cache or os.environ.get("JAXCDPR_NO_CACHE", "").strip() not in ("", "0"):
        return None
    if os.environ.get("JAXCDPR_CACHE_DIR"):
        return Path(os.environ["JAXCDPR_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "jaxcdpr" / "jax"


class UsageError(ValueError):
    """A command-line value that cannot be used (exit status 2)."""


def _number(kind: type, what: str, *, zero_ok: bool = False):
    """An argparse ``type`` accepting a finite ``kind`` above zero (or at zero if ``zero_ok``).

    argparse turns the ``ArgumentTypeError`` into ``jaxcdpr <cmd>: error: argument --x: ...``
    and exit status 2, the same contract as :class:`UsageError`.
    """

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not math.isfinite(value) or value < 0 or (value == 0 and not zero_ok):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    return parse


POSITIVE_INT = _number(int, "a positive whole number")
NON_NEGATIVE_INT = _number(int, "a non-negative whole number", zero_ok=True)
POSITIVE = _number(float, "a positive number")
NON_NEGATIVE = _number(float, "a non-negative number", zero_ok=True)
#: The parts ``--estimate`` accepts (as jaxcdpr.options.AUGMENTATIONS, which imports JAX:
#: ``--help`` must not); tests/test_cli.py checks that the two agree.
ESTIMATE_PARTS = ("payload", "force", "torque-bias", "friction", "cable-length")


def _estimate_parts(text: str) -> str:
    """An argparse ``type`` for ``--estimate``: ``none`` or distinct parts joined by commas."""
    parts = [p.strip() for p in text.split(",")]
    if parts != ["none"] and (
        any(p not in ESTIMATE_PARTS for p in parts) or len(set(parts)) != len(parts)
    ):
        raise argparse.ArgumentTypeError(
            f"expected none or distinct parts of {', '.join(ESTIMATE_PARTS)} joined by commas "
            f"(e.g. payload,friction), got {text!r}"
        )
    return ",".join(p for p in ESTIMATE_PARTS if p in parts) or "none"


def _progress(message: str) -> None:
    if not _QUIET:
        print(f"[jaxcdpr] {message}", file=sys.stderr, flush=True)


def _bar(label: str):
    """A progress bar on stderr: ``show(done, total, loss=None)``.

    On a terminal it redraws one line (``\\r``); elsewhere (a file, a pipe, CI) it prints plain
    lines, one per tenth of the work, so captured logs stay readable. Silent with ``--quiet``.
    """
    tty = sys.stderr.isatty()
    shown = {"tenth": -1}

    def show(done: int, total: int, loss: float | None = None) -> None:
        if _QUIET:
            return
        tail = "" if loss is None else f"  loss {loss:.4f}"
        if not tty:
            tenth = 10 * done // max(total, 1)
            if tenth > shown["tenth"] or done == total:
                shown["tenth"] = tenth
                print(f"[jaxcdpr] {label} {done}/{total}{tail}", file=sys.stderr, flush=True)
            return
        width = 30
        filled = int(width * done / max(total, 1))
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
    from jaxcdpr.options import OBSERVER_NAMES

    return OBSERVER_NAMES if choice == "both" else (choice.upper(),)


def _study_config(args, robot=None, **overrides):
    """A :class:`StudyConfig` from the options shared by the study commands.

    ``robot``: the robot the study runs on (default the paper's); ``--encoders`` and
    ``--params`` are checked against it. ``--params`` replaces the observers' parameters of the
    observers in the file (:func:`jaxcdpr.tuning.load_params` on the defaults for ``robot``).
    """
    from jaxcdpr.options import default_params
    from jaxcdpr.paper import StudyConfig
    from jaxcdpr.robot import paper_robot
    from jaxcdpr.tuning import load_params

    paper = robot is None
    robot = paper_robot() if paper else robot
    encoders = None
    if getattr(args, "encoders", None):
        encoders = _encoders(args.encoders, robot)
    if getattr(args, "dt", None) is not None:
        overrides.setdefault("dt", args.dt)
    if getattr(args, "duration", None) is not None:
        overrides.setdefault("duration", args.duration)
    config = StudyConfig(
        linearization=getattr(args, "linearization", "exact"),
        uk_method=args.uk_method,
        encoders=encoders,
        augment="none" if args.command == "sweep" else getattr(args, "estimate", "none"),
        **overrides,
    )
    if getattr(args, "params", None):
        if paper:
            defaults = {name: params for name, (_, params) in config.observers(robot).items()}
        else:
            defaults = {}
            for name in ("EKF-P", "EKF-UK"):
                opts = config.options(name, augment="none")
                defaults[name] = default_params(robot, opts, config.dt)
        tuned = load_params(args.params, robot, defaults)
        config = dataclasses.replace(config, tuned=tuned)
    return config


def _rms_line(label: str, values: list[float]) -> str:
    return f"{label:<9}" + "".join(f"{v:>11.3e}" for v in values)


def _observers_run(config, params_file: str | None) -> str:
    """What ran, per observer: ``EKF-P (tuned, P.json; + force estimation), EKF-UK (...)``."""
    from jaxcdpr.options import OBSERVER_NAMES

    parts = []
    for name in OBSERVER_NAMES:
        what = [f"tuned, {params_file}" if name in config.tuned else "default parameters"]
        if config.augment != "none":
            what.append(f"augmented: + {config.augment} estimation")
        parts.append(f"{name} ({'; '.join(what)})")
    return "Observers run: " + ", ".join(parts)


def _reproduce(args) -> int:
    from jaxcdpr.options import OBSERVER_NAMES
    from jaxcdpr.paper import PAPER_TABLE2, PAPER_TABLE3, format_tables, reproduce
    from jaxcdpr.plotting import plot_study

    config = _study_config(args, seed=args.seed, spread=args.spread, perturb=args.perturb)
    untuned = [name for name in OBSERVER_NAMES if args.params and name not in config.tuned]
    if untuned:
        print(f"jaxcdpr: warning: {args.params} has no parameters for {', '.join(untuned)}; "
              f"it runs untuned (the scenario's default parameters)", file=sys.stderr)  # fmt: skip
    result = reproduce(config, progress=_progress)
    tables = format_tables(result)
    if config.augment != "none":  # the tables' rows are then the augmented observers'
        aug = f"observers augmented with {config.augment} estimation; the paper's are not"
        for table in ("Table 2", "Table 3"):
            tables = tables.replace(f"{table}. ", f"{table} ({aug}). ", 1)
    print(_observers_run(config, args.params))
    print(tables)
    figures = []
    if not args.no_figures:
        _progress(f"writing the figures to {args.out}")
        figures = [str(p) for p in plot_study(result, args.out)]
        which = "Figures 3-9"
        if any(Path(p).name.startswith("fig10") for p in figures):
            which += f" and Figure 10 ({config.augment} estimate)"
        print(f"\n{which} written to {args.out}/")
    print(f"Done in {_elapsed():.1f} s, all included (the study itself {result.seconds:.1f} s; "
          f"minimum true cable tension {result.min_tension:.2f} N).")  # fmt: skip
    if args.json:
        cfg = dataclasses.asdict(dataclasses.replace(config, tuned={}))
        cfg["tuned"] = sorted(config.tuned)  # the observers whose parameters --params replaced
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
                "augmented": result.augmented,
                "wall_seconds": _elapsed(),
            },
        )
    return 0


def _point(values, robot, flag: str):
    import numpy as np

    point = np.asarray(values, dtype=float)
    if point.shape != (robot.d,):
        raise UsageError(f"{flag}: expected {robot.d} coordinates for this robot, got "
                         f"{len(values)}")  # fmt: skip
    return point


def _sweep(args) -> int:
    from jaxcdpr.metrics import coordinate_names
    from jaxcdpr.robot_files import load_robot
    from jaxcdpr.studies import sweep_study

    names = _observer_names(args.filter)
    robot = None
    motion = {}
    if args.robot:
        robot = load_robot(args.robot)
        _point_mass_only(robot, args.robot, "sweep")
        if args.to is None:
            raise UsageError("--to: expected the motion's end point with --robot")
        start = robot.home if args.from_ is None else _point(args.from_, robot, "--from")
        motion = dict(robot=robot, start=start, end=_point(args.to, robot, "--to"))
    elif args.to is not None or args.from_ is not None:
        raise UsageError("--to/--from: give --robot too (without it, the paper's motion)")
    if args.perturb == "exit-points" and args.spread > 0.05:
        _progress(f"exit points moved by up to {args.spread:g} m per axis (--spread is in m here)")
    out = sweep_study(
        _study_config(args, robot),
        draws=args.draws,
        spread=args.spread,
        law=args.law,
        perturb=args.perturb,
        seed=args.seed,
        observers=names,
        chunk_size=min(args.chunk_size, args.draws + 1),  # + the nominal model: what runs
        estimate=args.estimate,
        progress=_progress,
        chunk_progress=_bar("sweep"),
        dtype=args.dtype,
        **motion,
        **_tension_flags(args, robot),
    )
    low = f"-{args.spread:g}" if args.law == "symmetric" else "0"
    laws = {
        "inertia": f"m and Jm x 1+U[{low}, {args.spread:g}] (inertia only)",
        "mass": f"m and Jm x 1+U[{low}, {args.spread:g}] (weight too)",
        "radius": f"winch radii x 1+U[-{args.spread:g}, {args.spread:g}]",
        "exit-points": f"exit points + U[-{args.spread:g}, {args.spread:g}] m per axis",
    }
    tables = [("", out)]
    if "augmented" in out:
        tables.append((f" + {args.estimate} estimation", out["augmented"]))
    d = 3 if robot is None else robot.d
    paper = out.get("paper_table3")
    for name in names:
        for label, table in tables:
            where = "" if robot is None else f" on {robot.name}"
            print(f"\n{name}{label}{where}: RMS over {args.draws} draws, {laws[args.perturb]}")
            last = "paper T3" if paper else "FK"
            heads = ("nominal", "mean", "median", "p95", "max", last)
            print(f"{'':<9}" + "".join(f"{h:>11}" for h in heads))
            for k in coordinate_names(d):
                unit = "m/s" if k.startswith("v") else "m"
                stats = [table[name][s][k] for s in ("mean", "median", "p95", "max")]
                ref = paper[name][k] if paper else out["FK"][k]
                row = [table["nominal"][name][k], *stats, ref]
                print(_rms_line(f"{k} [{unit}]", row))
    print(f"\nDone in {_elapsed():.1f} s, all included (the sweep {out['seconds']:.1f} s).")
    if args.json:
        _write_json(args.json, out)
    return 0


def _tune(args) -> int:
    if args.log or args.robot or args.truth:
        return _tune_log(args)
    from jaxcdpr.metrics import coordinate_names
    from jaxcdpr.paper import PAPER_TABLE2
    from jaxcdpr.plotting import plot_tuning
    from jaxcdpr.robot import paper_robot
    from jaxcdpr.studies import tuning_study
    from jaxcdpr.tuning import save_params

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
        print(f"\n{name}: held-out RMS (validation motion and draws) before and after tuning, "
              f"mean over {args.draws} perturbed models; in-sample (the motion and draws tuned "
              f"on) for reference")  # fmt: skip
        heads = ("valid.", "-> after", "in-sample", "-> after", "paper T2")
        print(f"{'':<9}" + "".join(f"{h:>11}" for h in heads))
        for k in coordinate_names(3):
            unit = "m/s" if k.startswith("v") else "m"
            row = [res["before"]["validation"][k], res["after"]["validation"][k],
                   res["before"]["train"][k], res["after"]["train"][k],
                   PAPER_TABLE2[name][k]]  # fmt: skip
            print(_rms_line(f"{k} [{unit}]", row))
        params = ", ".join(f"{k} = {v:.4g}" for k, v in res["params"].items()
                           if not isinstance(v, list))  # fmt: skip
        print(f"tuned: {params}; training loss {res['losses'][0]:.4f} -> "
              f"{res['losses'][-1]:.4f}")  # fmt: skip
        _print_consistency(res["consistency"])
    print(f"\nDone in {_elapsed():.1f} s, all included (the tuning {out['seconds']:.1f} s).")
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
        }  # fmt: skip
        payload["seconds"] = out["seconds"]
        _write_json(args.json, payload)
    return 0


def _print_consistency(consistency: dict) -> None:
    """The held-out NIS and NEES before and after tuning, against their chi-square bands."""
    for when in ("before", "after"):
        cons = consistency[when]
        parts = []
        for stat in ("nis", "nees"):
            if stat in cons:
                c = cons[stat]
                inside = c["band"][0] <= c["mean"] <= c["band"][1]
                parts.append(f"mean {stat.upper()} {c['mean']:.3g} (expected {c['dof']}, "
                             f"95 % band {c['band'][0]:.3g}..{c['band'][1]:.3g}: "
                             f"{'consistent' if inside else 'outside'})")  # fmt: skip
        print(f"held-out consistency {when}: " + "; ".join(parts))


@contextlib.contextmanager
def _fit_errors(log_path: str):
    """Usage errors (exit 2) of a fit to a log (``tune --log``, ``identify``): a start that
    forward kinematics cannot locate, a validation fraction that leaves a part empty."""
    from jaxcdpr.estimation import StartNotLocatedError

    try:
        yield
    except StartNotLocatedError as err:
        raise UsageError(f"{log_path}: {err}") from None
    except ValueError as err:
        if "validation" in str(err):
            raise UsageError(f"--validation: {err}") from None
        raise


def _tune_log(args) -> int:
    """``tune --robot R.toml --log L.csv [--truth T.csv]``: tuning on a user's own log."""
    from jaxcdpr.log_studies import log_tuning_study
    from jaxcdpr.metrics import coordinate_names
    from jaxcdpr.robot_files import load_robot
    from jaxcdpr.tuning import save_params

    if not (args.robot and args.log):
        raise UsageError("--robot and --log: expected both to tune on a log (--truth optional)")
    if not 0.0 < args.validation < 1.0:
        raise UsageError(f"--validation: expected a fraction in (0, 1), got {args.validation}")
    robot = load_robot(args.robot)
    _point_mass_only(robot, args.robot, "tune")
    names = _observer_names(args.filter)
    with _fit_errors(args.log):
        out = log_tuning_study(
            robot, args.log, args.truth, validation=args.validation, observers=names,
            steps=args.steps, learning_rate=args.learning_rate, uk_method=args.uk_method,
            progress=_progress, step_progress=lambda name: _bar(f"tune {name}"),
        )  # fmt: skip
    rows = out["rows"]
    for name in names:
        res = out[name]
        print(f"\n{name} on {robot.name}: held-out tail ({rows['validation']} rows, "
              f"{args.validation:g} of the log) before and after tuning on the first "
              f"{rows['train']} rows; in-sample for reference")  # fmt: skip
        heads = ("held-out", "-> after", "in-sample", "-> after")
        print(f"{'':<9}" + "".join(f"{h:>11}" for h in heads))
        keys = coordinate_names(robot.d) if out["loss"] == "rms" else ("nll",)
        for k in keys:
            unit = "" if k == "nll" else (" [m/s]" if k.startswith("v") else " [m]")
            row = [res["before"]["validation"][k], res["after"]["validation"][k],
                   res["before"]["train"][k], res["after"]["train"][k]]  # fmt: skip
            print(_rms_line(f"{k}{unit}", row))
        _print_consistency(res["consistency"])
    what = "RMS error against --truth" if out["loss"] == "rms" else "innovations NLL"
    print(f"\nDone in {_elapsed():.1f} s (the tuning {out['seconds']:.1f} s; loss: {what}).")
    if args.save:
        save_params(args.save, {name: out[name]["tuned"] for name in names}, robot)
        print(f"Parameters saved to {args.save} (use with estimate --robot {args.robot} "
              f"--params).")  # fmt: skip
    if args.json:
        payload = {"loss": out["loss"], "rows": rows, "dt": out["dt"],
                   "encoders": out["encoders"]}  # fmt: skip
        for name in names:
            payload[name] = {k: v for k, v in out[name].items() if k not in ("options", "tuned")}
        payload["seconds"] = out["seconds"]
        _write_json(args.json, payload)
    return 0


def _identify(args) -> int:
    """``identify --robot R.toml --log L.csv [--truth T.csv] --save OUT.toml``: fits the
    robot's physical parameters to a log (:func:`jaxcdpr.identify.identify`)."""
    import numpy as np

    from jaxcdpr.identification import IDENTIFIABLE, identify
    from jaxcdpr.log_studies import read_truth
    from jaxcdpr.logs import read_log
    from jaxcdpr.metrics import coordinate_names
    from jaxcdpr.robot_files import load_robot, load_sensor_noise
    from jaxcdpr.robot_writer import robot_to_toml

    what = [w.strip() for w in args.what.split(",") if w.strip()]
    bad = [w for w in what if w not in IDENTIFIABLE]
    if bad or not what:
        raise UsageError(f"--what: expected a comma-separated list of {', '.join(IDENTIFIABLE)}, "
                         f"got {args.what!r}")  # fmt: skip
    if not 0.0 < args.validation < 1.0:
        raise UsageError(f"--validation: expected a fraction in (0, 1), got {args.validation}")
    robot = load_robot(args.robot)
    _point_mass_only(robot, args.robot, "identify")
    log = read_log(args.log, robot)
    truth = None if args.truth is None else read_truth(args.truth, robot, np.asarray(log.t))
    loss = "innovations' NLL" if truth is None else "RMS error against --truth"
    _progress(f"identifying {', '.join(what)} of {robot.name} from {len(log.t)} rows "
              f"({args.validation:g} held out; loss: {loss})")  # fmt: skip
    with _fit_errors(args.log):
        res = identify(
            robot, log.thetas, log.taus, log.dt, what=what, truth=truth,
            validation=args.validation, steps=args.steps, encoders=log.encoders,
            progress=_bar("identify"),
        )  # fmt: skip
    values = [p.after for p in res.parameters.values()]
    losses = [v for part in res.after.values() for v in part.values()]
    if not (np.all(np.isfinite(values)) and np.all(np.isfinite(losses))):
        print("jaxcdpr: error: the identification diverged (a non-finite parameter or loss); "
              "nothing written", file=sys.stderr)  # fmt: skip
        return 1
    print(f"\n{robot.name}: identified from {args.log} ({res.rows['train']} rows; the last "
          f"{res.rows['validation']} held out), loss: {loss}")  # fmt: skip
    print(f"{'parameter':<22}{'before':>13}{'after':>13}{'sd':>11}{'change/sd':>11}")
    skipped = []
    for name, p in res.parameters.items():
        if not p.informed:
            skipped.append(name)
            print(f"{name:<22}{p.before:>13.6g}{p.after:>13.6g}{'':>11}{'':>11}  "
                  f"not informed by this log (kept)")  # fmt: skip
            continue
        sd = f"{p.sd:.3g}" if math.isfinite(p.sd) else "n/a"
        z = f"{(p.after - p.before) / p.sd:+.1f}" if math.isfinite(p.sd) and p.sd > 0 else ""
        print(f"{name:<22}{p.before:>13.6g}{p.after:>13.6g}{sd:>11}{z:>11}")
    keys = coordinate_names(robot.d) if res.loss == "rms" else ("nll",)
    heads = ("held-out", "-> after", "in-sample", "-> after")
    print(f"\n{'':<9}" + "".join(f"{h:>11}" for h in heads))
    for k in keys:
        unit = "" if k == "nll" else (" [m/s]" if k.startswith("v") else " [m]")
        row = [res.before["validation"][k], res.after["validation"][k],
               res.before["train"][k], res.after["train"][k]]  # fmt: skip
        print(_rms_line(f"{k}{unit}", row))
    print(f"\nDone in {_elapsed():.1f} s (the identification {res.seconds:.1f} s).")
    kept = f"; not informed by this log, kept: {', '.join(skipped)}" if skipped else ""
    comment = (
        f"Identified by jaxcdpr identify from {args.robot} and {args.log}\n"
        f"(what: {', '.join(what)}; loss: {loss}; held out: {args.validation:g}{kept})."
    )
    # The file's [sensors] table is kept (the robot does not hold it).
    text = robot_to_toml(res.robot, comment=comment, sensors=load_sensor_noise(args.robot))
    Path(args.save).parent.mkdir(parents=True, exist_ok=True)
    Path(args.save).write_text(text, encoding="utf-8")
    print(f"Robot saved to {args.save} (use with estimate --robot {args.save}).")
    if args.json:
        _write_json(args.json, res.as_json())
    return 0


def _tension_flags(args, robot) -> dict:
    """``--t-min`` / ``--t-max`` for the planner (``plan_motion``'s keywords), checked against
    the robot's own limits (a flag against the other limit from the file: exit 2)."""
    from jaxcdpr.motion import tension_limits
    from jaxcdpr.robot import paper_robot

    override = ("--t-min", "--t-max")
    try:
        tension_limits(paper_robot() if robot is None else robot, args.t_min, args.t_max,
                       override=override)  # fmt: skip
    except ValueError as err:
        raise UsageError(str(err)) from None
    return dict(t_min=args.t_min, t_max=args.t_max, override=override)


def _simulate(args) -> int:
    import jax
    import numpy as np

    from jaxcdpr.log_writers import EstimateWriter, write_log
    from jaxcdpr.logs import sensor_columns
    from jaxcdpr.motion import plan_motion
    from jaxcdpr.robot_files import load_robot, load_sensor_noise
    from jaxcdpr.simulation import check_taut, measure_sensors, simulate

    robot = load_robot(args.robot)
    noise = load_sensor_noise(args.robot)
    if robot.rigid:
        return _simulate_platform(args, robot, noise)
    if args.rotate is not None:
        raise UsageError(f"--rotate: {args.robot} has a point-mass end-effector (no [platform] "
                         f"table), which cannot rotate; drop --rotate")  # fmt: skip
    start = np.asarray(robot.home)
    end = start + 0.1 if args.to is None else np.asarray(args.to, dtype=float)
    if end.shape != start.shape:
        raise UsageError(f"--to: expected {robot.d} coordinates for this robot, got {len(end)}")
    encoders = _encoders(args.encoders, robot)
    if noise.position_sd is not None and args.position_rate > (1 + 1e-9) / args.dt:
        raise UsageError(f"--position-rate: expected at most one sample per row, {1 / args.dt:g} "
                         f"Hz at --dt {args.dt:g} s, got {args.position_rate:g} Hz")  # fmt: skip
    _progress(f"planning {robot.name}: {start.tolist()} -> {end.tolist()} in {args.duration} s")
    plan = plan_motion(robot, start, end, args.duration, args.dt, hold=args.hold,
                       **_tension_flags(args, robot))  # fmt: skip
    _progress("simulating the real system (projection model, RK4)")
    truth = jax.jit(simulate, static_argnames=("dt",))(robot, plan, dt=args.dt)
    lowest = float(np.min(np.asarray(truth.tensions)))
    if not args.allow_slack:
        lowest = check_taut(truth)
    idx = list(encoders)
    sensors = measure_sensors(jax.random.key(args.seed), truth, noise, args.dt,
                              position_rate=args.position_rate)  # fmt: skip
    sensors = {name: np.asarray(values) for name, values in sensors.items()}
    write_log(args.log, robot, np.asarray(truth.t), np.asarray(truth.theta_measured)[:, idx],
              np.asarray(truth.tau), encoders=encoders, counts=args.counts,
              sensors=sensors)  # fmt: skip
    print(f"wrote {len(truth.t)} samples to {args.log} (lowest true tension {lowest:.2f} N)")
    for name in sensors:
        columns = sensor_columns(robot, name)
        rate = args.position_rate if name == "position" else 1 / args.dt
        print(f"  with {columns[0]} .. {columns[-1]} ({_SENSOR_WHAT[name]}, {rate:g} Hz, "
              f"noise seed {args.seed})")  # fmt: skip
    if args.truth:
        d = robot.d
        q, qd = np.asarray(truth.q), np.asarray(truth.qd)
        zeros = np.zeros((len(truth.t), d))
        with EstimateWriter(args.truth, robot) as out:
            out.write(truth.t, q[:, :d], qd[:, :d], q[:, d:], qd[:, d:], truth.tensions,
                      zeros, zeros)  # fmt: skip
            out.commit()
        print(f"wrote the true states to {args.truth}")
    return 0


#: The sensors besides the encoders, as a user calls them.
_SENSOR_WHAT = {"tension": "load cells", "acceleration": "accelerometer",
                "position": "position tracker", "orientation": "orientation tracker",
                "gyroscope": "gyroscope"}  # fmt: skip


def _point_mass_only(robot, source, command) -> None:
    """Refuse a rigid platform where only point-mass observers exist yet (exit status 2)."""
    if robot.rigid:
        raise UsageError(f"{command}: {source} has a rigid platform ([platform] table); the "
                         f"observers and studies take point-mass robots only so far (simulate "
                         f"takes both)")  # fmt: skip


def _rigid_estimate_only(args, robot) -> None:
    """``estimate`` on a rigid platform: refuse what its observer lacks yet (exit status 2)."""
    if not robot.rigid:
        return
    lacking = [flag for flag, used in (("--smooth", args.smooth), ("--lag", args.lag is not None),
                                       (f"--estimate {args.estimate}", args.estimate != "none"),
                                       ("--motion inertial", args.motion == "inertial"))
               if used]  # fmt: skip
    if lacking:
        raise UsageError(f"estimate: {args.robot} has a rigid platform ([platform] table), whose "
                         f"observer (encoders only, filtering) does not take "
                         f"{', '.join(lacking)} yet")  # fmt: skip


def _ignored_sensors(path, robot, log) -> None:
    """``estimate`` on a rigid platform: warn of the log's sensor columns besides the encoders
    (:attr:`Log.sensors <jaxcdpr.logs.Log>` and the platform's ``quat_*``, ``gyro_*``), which
    its observer does not read yet."""
    import csv

    from jaxcdpr.logs import PLATFORM_SENSORS, sensor_columns

    with open(path, newline="", encoding="utf-8-sig") as handle:
        header = {h.strip() for h in next(csv.reader(handle), [])}
    names = [*log.sensors, *(s for s in PLATFORM_SENSORS if header & set(sensor_columns(robot, s)))]
    if names:
        ignored = ", ".join(f"{_SENSOR_WHAT[s]} ({sensor_columns(robot, s)[0]} ..)" for s in names)
        print(f"jaxcdpr: warning: {path}: the observer of a rigid platform fuses the encoders "
              f"only so far; ignoring the columns of the {ignored}", file=sys.stderr)  # fmt: skip


def _rotation(values, robot, source) -> tuple:
    """``--rotate``: ``(axis, angle in rad)``; spatial ``AX AY AZ DEG``, planar ``DEG``."""
    if values is None:
        return None, 0.0
    want = "AX AY AZ DEG (an axis in the world frame and an angle in degrees)" if robot.d == 3 \
        else "DEG (an angle in degrees)"  # fmt: skip
    if len(values) != (4 if robot.d == 3 else 1) or not all(math.isfinite(v) for v in values):
        raise UsageError(f"--rotate: expected {want} for {source}, a {robot.d}D platform; got "
                         f"{' '.join(f'{v:g}' for v in values)}")  # fmt: skip
    if robot.d == 2:
        return None, math.radians(values[0])
    axis = values[:3]
    if math.hypot(*axis) < 1e-12:
        raise UsageError(f"--rotate: expected a non-zero axis AX AY AZ, got {axis}")
    return axis, math.radians(values[3])


def _simulate_platform(args, robot, noise) -> int:
    """``simulate`` for a robot with a rigid platform (SPEC section 6)."""
    import jax
    import numpy as np

    from jaxcdpr.log_writers import EstimateWriter, write_log
    from jaxcdpr.logs import sensor_columns
    from jaxcdpr.motion import plan_motion
    from jaxcdpr.platforms import rest_pose
    from jaxcdpr.simulation import check_taut, measure_sensors, simulate

    start = np.asarray(rest_pose(robot))
    home = np.asarray(robot.home)
    end = home + 0.1 if args.to is None else np.asarray(args.to, dtype=float)
    if end.shape != home.shape:
        raise UsageError(f"--to: expected {robot.d} coordinates (the centre of mass) for this "
                         f"robot, got {len(end)}")  # fmt: skip
    axis, angle = _rotation(args.rotate, robot, args.robot)
    encoders = _encoders(args.encoders, robot)
    if len(encoders) < robot.twist_size:
        raise UsageError(f"--encoders: a {robot.d}D platform needs at least {robot.twist_size} "
                         f"motors with an encoder, got {len(encoders)}")  # fmt: skip
    tracked = noise.position_sd is not None or noise.orientation_sd is not None or \
        noise.angle_sd is not None  # fmt: skip
    if tracked and args.position_rate > (1 + 1e-9) / args.dt:
        raise UsageError(f"--position-rate: expected at most one sample per row, {1 / args.dt:g} "
                         f"Hz at --dt {args.dt:g} s, got {args.position_rate:g} Hz")  # fmt: skip
    turn = f", turning {math.degrees(angle):g} deg" if angle else ""
    _progress(f"planning {robot.name}: {home.tolist()} -> {end.tolist()}{turn} in "
              f"{args.duration} s")  # fmt: skip
    plan = plan_motion(robot, start, end, args.duration, args.dt, hold=args.hold, axis=axis,
                       angle=angle, **_tension_flags(args, robot))  # fmt: skip
    _progress("simulating the real system (Newton-Euler on the pose, RK4)")
    truth = jax.jit(simulate, static_argnames=("dt",))(robot, plan, dt=args.dt)
    lowest = float(np.min(np.asarray(truth.tensions)))
    if not args.allow_slack:
        lowest = check_taut(truth)
    # one compiled program (op by op, each random draw and rotation compiles on its own)
    measure = jax.jit(measure_sensors, static_argnames=("noise", "dt", "position_rate"))
    sensors = measure(jax.random.key(args.seed), truth, noise, args.dt,
                      position_rate=args.position_rate)  # fmt: skip
    # in the log's order (a compiled program returns its dict sorted by name)
    sensors = {name: np.asarray(sensors[name]) for name in _SENSOR_WHAT if name in sensors}
    write_log(args.log, robot, np.asarray(truth.t),
              np.asarray(truth.theta_measured)[:, list(encoders)], np.asarray(truth.tau),
              encoders=encoders, counts=args.counts, sensors=sensors)  # fmt: skip
    print(f"wrote {len(truth.t)} samples to {args.log} (lowest true tension {lowest:.2f} N)")
    for name in sensors:
        columns = sensor_columns(robot, name)
        rate = args.position_rate if name in ("position", "orientation") else 1 / args.dt
        print(f"  with {columns[0]} .. {columns[-1]} ({_SENSOR_WHAT[name]}, {rate:g} Hz, "
              f"noise seed {args.seed})")  # fmt: skip
    if args.truth:
        q, qd = np.asarray(truth.q), np.asarray(truth.qd)
        ps, ts = robot.pose_size, robot.twist_size
        zeros = np.zeros((len(truth.t), ts))
        with EstimateWriter(args.truth, robot) as out:
            out.write(truth.t, q[:, :ps], qd[:, :ts], q[:, ps:], qd[:, ts:], truth.tensions,
                      zeros, zeros)  # fmt: skip
            out.commit()
        print(f"wrote the true states to {args.truth}")
    return 0


def _encoders(chosen, robot) -> tuple[int, ...]:
    if not chosen:
        return tuple(range(robot.n))
    if len(set(chosen)) != len(chosen) or not all(1 <= i <= robot.n for i in chosen):
        raise UsageError(f"--encoders: expected distinct motors in 1..{robot.n}, got {chosen}")
    if len(chosen) < robot.d:
        raise UsageError(f"--encoders: expected at least {robot.d} motors, got {chosen}")
    return tuple(sorted(i - 1 for i in chosen))


class _Watchdog:
    """Ends the process (status 1, with a message) if it is not fed for ``timeout`` seconds.

    A guard for a computation that never returns: a blocked XLA computation cannot be
    interrupted from Python, so the watchdog's thread removes ``cleanup`` (the partial output)
    and calls ``os._exit``. ``timeout = 0`` disables it.
    """

    def __init__(self, timeout: float, what: str, cleanup=()):
        import threading

        self.timeout, self.what, self.cleanup = timeout, what, cleanup
        self._fed = threading.Event()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)

    def _watch(self) -> None:
        while not self._done.is_set():
            if not self._fed.wait(self.timeout):
                for path in self.cleanup:
                    Path(path).unlink(missing_ok=True)
                print(f"jaxcdpr: error: {self.what} made no progress for {self.timeout:g} s; "
                      "stopped (nothing written). Rerun it; if it stalls again, report it with "
                      "the robot file and the log (--stall-timeout sets this limit, 0 turns it "
                      "off).", file=sys.stderr, flush=True)  # fmt: skip
                os._exit(1)
            self._fed.clear()

    def feed(self, *_) -> None:
        self._fed.set()

    def __enter__(self):
        if self.timeout > 0:
            self._thread.start()
        return self

    def __exit__(self, *exc):
        self._done.set()
        self._fed.set()
        return False


def _estimate(args) -> int:
    import itertools

    from jaxcdpr.estimation import (
        EstimationDivergedError,
        StartNotLocatedError,
        estimate_log,
        extra_columns,
        log_sensors,
    )
    from jaxcdpr.log_smoothing import smooth_log
    from jaxcdpr.log_writers import EstimateWriter
    from jaxcdpr.logs import iter_log, sensor_columns
    from jaxcdpr.options import (
        augmentation_names,
        augmentation_units,
        default_params,
        options_for,
    )
    from jaxcdpr.plausibility import check_log, require_winch_inertias
    from jaxcdpr.robot_files import load_robot, load_sensor_noise
    from jaxcdpr.tuning import ParamsFileError, load_params

    robot = load_robot(args.robot)
    _rigid_estimate_only(args, robot)
    noise = load_sensor_noise(args.robot)
    require_winch_inertias(robot, args.robot)
    name = args.filter.upper()
    # a sensor sample the robot file gives no noise for: exit 2, naming column and key
    chunks = iter_log(args.log, robot, chunk_rows=args.chunk_rows, noise=noise,
                      robot_source=args.robot)  # fmt: skip
    first = next(chunks)  # validates the header and the first chunk before anything runs
    if not args.no_plausibility_check:
        check_log(robot, first, args.log)  # units off by orders of magnitude: exit 2
    sensors = log_sensors(first, noise)
    if robot.rigid:  # the rigid observer reads the encoders only so far
        _ignored_sensors(args.log, robot, first)
        sensors = ()
    if args.motion == "inertial":  # the accelerometer drives the motion (jaxcdpr.inertial)
        problem = None
        if "acceleration" not in sensors:
            problem = ("needs accelerometer columns (acc_x ..) in the log and "
                       "sensors.acceleration_sd in the robot file")  # fmt: skip
        elif args.estimate != "none":
            problem = f"takes no --estimate (got {args.estimate})"
        if problem:
            print(f"jaxcdpr: error: {args.log}: --motion inertial {problem}", file=sys.stderr)
            return 2
        if "tension" in sensors:
            _progress("--motion inertial: the load cells are not fused")
            sensors = tuple(s for s in sensors if s != "tension")
    opts = options_for(name, uk_method=args.uk_method, augment=args.estimate,
                       encoders=tuple(first.encoders), gate=args.gate or None,
                       sensors=sensors, motion=args.motion)  # fmt: skip
    params = default_params(robot, opts, first.dt, sensor_noise=noise)
    if args.params:
        tuned = load_params(args.params, robot, {name: params})
        if name not in tuned:
            raise ParamsFileError(f"{args.params}: has no parameters for {name}")
        params = tuned[name]  # the sensors' noise stays the robot file's

    def described(names):
        return ", ".join(f"{_SENSOR_WHAT[s]} ({sensor_columns(robot, s)[0]} .. "
                         f"{sensor_columns(robot, s)[-1]})" for s in names)  # fmt: skip

    also = f"; sensor columns: {described(sensors)}" if sensors else ""
    _progress(f"estimating with {name} on {robot.name} ({robot.n} cables, encoders "
              f"{[i + 1 for i in first.encoders]}{also}, dt = {first.dt:g} s)")  # fmt: skip
    try:
        columns = extra_columns(robot, args.estimate, args.motion)
        with (
            EstimateWriter(args.out, robot, extra=columns) as writer,
            _Watchdog(args.stall_timeout, "the estimate", cleanup=(writer.tmp,)) as watchdog,
        ):

            def progress(rows):
                watchdog.feed()
                _progress(f"{rows} rows")

            shown = {}

            def smooth_progress(stage, rows):  # a line per stage and ~100k rows
                watchdog.feed()
                if rows - shown.get(stage, -math.inf) >= 100_000 or stage not in shown:
                    shown[stage] = rows
                    _progress(f"{stage}: {rows} rows")

            log_rows = itertools.chain([first], chunks)
            if args.smooth or args.lag is not None:
                what = "fixed-interval" if args.smooth else f"fixed-lag ({args.lag:g} s)"
                _progress(f"smoothing: {what}")
                report = smooth_log(robot, log_rows, opts=opts, params=params, writer=writer,
                                    lag=None if args.smooth else args.lag,
                                    slack_threshold=args.slack_threshold,
                                    progress=smooth_progress, sensor_noise=noise)  # fmt: skip
            else:
                report = estimate_log(
                    robot, log_rows, opts=opts, params=params, writer=writer,
                    slack_threshold=args.slack_threshold, progress=progress, sensor_noise=noise,
                )  # fmt: skip
            writer.commit()
    except StartNotLocatedError as err:
        print(f"jaxcdpr: error: {args.log}: {err}", file=sys.stderr)
        return 2
    except EstimationDivergedError as err:
        print(f"jaxcdpr: error: {err}", file=sys.stderr)
        return 1
    for event in report.warnings:
        if event["kind"] == "slack":
            what = (f"cable {event['cable']} tension below {args.slack_threshold:g} N "
                    f"(lowest {event['value']:.3g} N): slack risk")  # fmt: skip
        elif event["kind"] == "rejected":
            what = (
                f"encoder {event['encoder']} readings rejected by the innovation gate "
                f"(up to {event['value']:.3g} rad off the estimate): a glitch or wrong counts"
            )
        elif event["kind"] == "stuck":
            what = (f"encoder {event['encoder']} stuck (its reading did not change while its "
                    f"winch moved)")  # fmt: skip
        else:
            what = f"innovations inconsistent (windowed NIS up to {event['value']:.3g})"
        if event.get("hint"):
            what += f" [{event['hint']}]"
        print(f"jaxcdpr: warning: {what}, t = {event['t_start']:.3f} .. {event['t_end']:.3f} s",
              file=sys.stderr)  # fmt: skip
        if event.get("hint"):  # the likely cause and the remedy (estimation._REMEDY)
            print(f"jaxcdpr:   hint: {event['hint']}", file=sys.stderr)
    empty = [s for s in sensors if s not in report.sensors]
    if empty:
        _progress(f"not fused (every cell empty): {described(empty)}")
    _progress("fused: encoders " + ", ".join(str(i + 1) for i in report.encoders)
              + "".join(f", {_SENSOR_WHAT[s]}" for s in report.sensors))  # fmt: skip
    plus = "".join(f" + {_SENSOR_WHAT[s]}" for s in report.sensors)
    print(f"wrote {report.rows} estimates to {args.out} ({report.duration:.3f} s of log; "
          f"lowest estimated tension {report.min_tension:.2f} N; mean NIS {report.mean_nis:.2f} "
          f"for {len(report.encoders)} encoders{plus}; {len(report.warnings)} "
          f"warning(s))")  # fmt: skip
    if args.estimate != "none":
        names = augmentation_names(robot, args.estimate)
        units = augmentation_units(robot, args.estimate)
        values = ", ".join(
            f"{n} {v:.4g} +- {sd:.2g} {u}"
            for n, u, v, sd in zip(
                names, units, report.final_extra, report.final_extra_sd, strict=True
            )  # fmt: skip
        )
        print(f"estimated {args.estimate} at the end of the log: {values}")
    if args.motion == "inertial":
        from jaxcdpr.inertial import bias_names

        values = ", ".join(f"{n} {v:.4g} +- {sd:.2g} m/s^2" for n, v, sd in zip(
            bias_names(robot), report.final_extra, report.final_extra_sd, strict=True))  # fmt: skip
        print(f"accelerometer bias at the end of the log: {values}")
    if args.json:
        _write_json(args.json, {
            "observer": name, "rows": report.rows, "duration": report.duration,
            "dt": report.dt, "encoders": [i + 1 for i in report.encoders],
            "min_tension": report.min_tension, "mean_nis": report.mean_nis,
            "warnings": report.warnings, "out": args.out, "estimate": args.estimate,
            "final": report.final_extra, "final_sd": report.final_extra_sd,
            "smoothed": bool(args.smooth or args.lag is not None),
            "lag": args.lag, "sensors": list(report.sensors),
            "slack_threshold": args.slack_threshold,
        })  # fmt: skip
    if args.plot:
        _estimate_figure(args, name, report)
    return 0


# --- jaxcdpr plot, estimate --plot ----------------------------------------------------------
_FIGURE_SUFFIXES = (".png", ".pdf", ".svg")  # as jaxcdpr.plotting.FIGURE_SUFFIXES (no import)


def _figure_path(text: str) -> str:
    """An argparse ``type``: a figure file name ending in .png, .pdf or .svg."""
    if Path(text).suffix.lower() not in _FIGURE_SUFFIXES:
        ends = ", ".join(_FIGURE_SUFFIXES)
        raise argparse.ArgumentTypeError(f"expected a figure file ending in {ends}, got {text!r}")
    return text


def _estimate_figure(args, name: str, report) -> None:
    """``estimate --plot``: the figure of the estimate just written, with the run's warnings."""
    from jaxcdpr.estimate_figure import plot_estimate
    from jaxcdpr.plot_inputs import save_figure

    summary = {"observer": name, "dt": report.dt, "warnings": report.warnings,
               "encoders": [i + 1 for i in report.encoders], "sensors": list(report.sensors),
               "smoothed": bool(args.smooth or args.lag is not None), "lag": args.lag,
               "slack_threshold": args.slack_threshold}  # fmt: skip
    fig = plot_estimate(args.out, log=args.log, report=summary)
    print(f"wrote the figure to {save_figure(fig, args.plot)}")


def _plot(args) -> int:
    from jaxcdpr.estimate_figure import plot_estimate
    from jaxcdpr.plot_inputs import PlotInputError, save_figure

    each = "{what}" in args.out
    try:
        figures = plot_estimate(args.estimate, truth=args.truth, log=args.log,
                                report=args.json, what=args.what, separate=each)  # fmt: skip
    except PlotInputError as err:
        text = str(err)
        raise UsageError("--" + text if text.startswith("what:") else text) from None
    for what, fig in figures.items() if each else [(None, figures)]:
        out = args.out.replace("{what}", what) if each else args.out
        print(f"wrote {save_figure(fig, out)}")
    return 0


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's default in its help, except where there is none (None, a flag's False)."""

    def _get_help_string(self, action):
        if action.default is False or action.default in (None, argparse.SUPPRESS):
            return action.help or ""
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    """``jaxcdpr``'s parsers: defaults in the help, and the global options (``--quiet``,
    ``--no-cache``) before or after the command (``globals_default``: the main parser's
    defaults; a subcommand's copies leave the main parser's value unless given)."""

    def __init__(self, *args, globals_default=argparse.SUPPRESS, **kwargs):
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)
        self.add_argument(
            "-q",
            "--quiet",
            action="store_true",
            default=globals_default,
            help="no progress lines on stderr (warnings, errors still print)",
        )
        self.add_argument("--no-cache", action="store_true", default=globals_default,
                          help="do not use the persistent compilation cache (~/.cache/jaxcdpr/"
                          "jax; also JAXCDPR_NO_CACHE=1; JAXCDPR_CACHE_DIR moves it)")  # fmt: skip


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="jaxcdpr",
        description="State estimation of cable-driven parallel robots in JAX.",
        epilog="jaxcdpr COMMAND --help shows a command's options and their defaults.",
        globals_default=False,
    )
    parser.add_argument("--version", action="version", version=f"jaxcdpr {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                parser_class=_Parser)  # fmt: skip

    def common(p, uk_default: str, perturbations=("inertia", "mass")):
        p.add_argument("--json", metavar="FILE", help="write machine-readable results here")
        p.add_argument("--params", metavar="P.json", help="tuned parameters (from tune --save)")
        p.add_argument(
            "--uk-method",
            choices=("pinv", "cholesky"),
            default=uk_default,
            help="EKF-UK: SVD pseudoinverse (paper) or Cholesky solve (equal here)",
        )
        p.add_argument("--seed", type=int, default=0, help="seed of the mass draws")
        geometry = "radius" in perturbations
        p.add_argument(
            "--perturb",
            choices=perturbations,
            default="inertia",
            help=(
                "model error: inertia (Table 3), mass (weight too), radius (winch radii x "
                "1+U[-s, s]), exit-points (moved by U[-s, s] m per axis)"
                if geometry
                else "perturb the inertia only (the paper's Table 3) or the weight too"
            ),
        )

    def figures(p):
        p.add_argument("--out", default="jaxcdpr-out", help="folder for the figures (PNG)")
        p.add_argument("--no-figures", action="store_true", help="skip writing the figures")

    def which(p):
        p.add_argument(
            "--filter",
            choices=("ekf-p", "ekf-uk", "both"),
            default="both",
            help="the observer(s): EKF-P (penalty), EKF-UK (Udwadia-Kalaba)",
        )

    def tension_flags(p):  # the planner's limits (SPEC section 3), over the robot file's
        for flag, key in (("--t-min", "tension_min"), ("--t-max", "tension_max")):
            p.add_argument(flag, type=NON_NEGATIVE, default=None, metavar="N",
                           help=f"{'lowest' if key == 'tension_min' else 'highest'} planned "
                           f"tension, N (default: the robot file's {key}, else derived from "
                           "the weight)")  # fmt: skip

    def augment(p):
        p.add_argument(
            "--estimate",
            type=_estimate_parts,
            default="none",
            metavar="WHAT",
            help="also estimate: none, payload (mass offset), force (external force), "
            "torque-bias (a torque offset per winch), friction (Coulomb and viscous "
            "coefficients per winch), cable-length (an offset of each cable's l0: calibration); "
            "combine with commas, e.g. payload,friction",
        )

    rep = sub.add_parser("reproduce", help="run the paper's study: Tables 2 and 3, Figures 3-9",
                         description="The paper's study on its robot and motion: Table 2, "
                         "Table 3 (one perturbed draw) beside the paper's numbers, Figures 3-9 "
                         "(and Figure 10 with --estimate) as PNG.")  # fmt: skip
    common(rep, "pinv")
    figures(rep)
    rep.add_argument(
        "--spread", type=NON_NEGATIVE, default=0.1, help="Table 3: masses x 1+U[0,spread]"
    )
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
    augment(rep)
    rep.set_defaults(run=_reproduce)

    swp = sub.add_parser("sweep", help="Monte-Carlo model-error study (vmapped, sharded)")
    common(swp, "cholesky", ("inertia", "mass", "radius", "exit-points"))  # SPEC section 4
    which(swp)
    swp.add_argument("--draws", type=POSITIVE_INT, default=1000, help="number of random models")
    swp.add_argument("--spread", type=NON_NEGATIVE, default=0.1, help="masses x 1+U[0,spread]")
    swp.add_argument(
        "--law",
        choices=("uniform", "symmetric"),
        default="uniform",
        help="U[0, spread] (the paper) or U[-spread, spread]",
    )
    swp.add_argument("--chunk-size", type=POSITIVE_INT, default=256, help="draws per compiled call")
    swp.add_argument("--dtype", choices=("float64", "float32"), default="float64",
                     help="the observers' precision (see docs/performance.md)")  # fmt: skip
    swp.add_argument("--robot", metavar="ROBOT.toml", help=f"{ROBOT_HELP} (default: the paper's)")
    swp.add_argument("--to", type=float, nargs="+", metavar="X", help="end of the motion, m")
    swp.add_argument("--from", dest="from_", type=float, nargs="+", metavar="X",
                     help="start of the motion, m (default: the robot's home)")  # fmt: skip
    swp.add_argument("--duration", type=POSITIVE, default=None, help="motion time, s (2)")
    swp.add_argument("--dt", type=POSITIVE, default=None, help="sample time, s (1e-3)")
    swp.add_argument("--encoders", type=int, nargs="+", metavar="I",
                     help="motors (1-based) that carry an encoder; default all")  # fmt: skip
    tension_flags(swp)
    augment(swp)
    swp.set_defaults(run=_sweep)

    tun = sub.add_parser("tune", help="tune the observers' parameters by gradient (optax)")
    common(tun, "cholesky")
    which(tun)
    figures(tun)
    tun.add_argument("--steps", type=NON_NEGATIVE_INT, default=60, help="Adam steps per observer")
    tun.add_argument("--learning-rate", type=POSITIVE, default=0.05, help="on the log parameters")
    tun.add_argument("--draws", type=POSITIVE_INT, default=8, help="perturbed models per loss")
    tun.add_argument(
        "--loss",
        choices=("rms", "nll"),
        default="rms",
        help="RMS error (needs truth) or innovations' negative log-likelihood",
    )
    tun.add_argument("--save", metavar="P.json", help="write the tuned parameters here")
    tun.add_argument("--robot", metavar="ROBOT.toml", help=f"the log's robot: {ROBOT_HELP}")
    tun.add_argument("--log", metavar="LOG.csv", help="the log to tune on (with --robot)")
    tun.add_argument("--truth", metavar="TRUTH.csv",
                     help="reference states (estimate format): RMS loss; else the NLL")  # fmt: skip
    tun.add_argument("--validation", type=POSITIVE, default=0.3,
                     help="fraction of the log held out at its end (%(default)s)")  # fmt: skip
    tun.set_defaults(run=_tune)

    idn = sub.add_parser("identify", help="fit the robot's physical parameters to a log "
                         "(friction, mass, inertia, radius, exit points)",
                         description="Fits physical parameters of the robot file to a log by "
                         "gradient through the whole filter (EKF-P, default parameters): the "
                         "innovations' negative log-likelihood, or the RMS error against "
                         "--truth. The log's tail is held out; each parameter is reported with "
                         "an approximate standard deviation, and one the log does not inform "
                         "is kept.")  # fmt: skip
    idn.add_argument("--robot", required=True, metavar="ROBOT.toml", help=ROBOT_HELP)
    idn.add_argument("--log", required=True, metavar="LOG.csv", help="the measurement log")
    idn.add_argument("--truth", metavar="TRUTH.csv",
                     help="reference states (estimate format): RMS loss; else the NLL")  # fmt: skip
    idn.add_argument("--what", default="friction", metavar="LIST",
                     help="what to fit, comma-separated: friction, mass, inertia, radius, "
                     "exit-points")  # fmt: skip
    idn.add_argument("--validation", type=POSITIVE, default=0.3,
                     help="fraction of the log held out at its end")  # fmt: skip
    idn.add_argument("--steps", type=NON_NEGATIVE_INT, default=50,
                     help="L-BFGS iterations at most per stage (stops when converged)")  # fmt: skip
    idn.add_argument("--save", required=True, metavar="OUT.toml",
                     help="where the identified robot file goes")  # fmt: skip
    idn.add_argument("--json", metavar="FILE", help="write machine-readable results here")
    idn.set_defaults(run=_identify)

    sim = sub.add_parser("simulate", help="simulate a robot file and write an encoder/torque log",
                         description="Plans a motion (rest to rest), simulates the real system "
                         "(projection model, RK4; winch inertias may be 0) and writes the "
                         "encoder/torque log that estimate reads, with the columns of the load "
                         "cells, accelerometer and position tracker whose noise the robot "
                         "file's [sensors] table gives (seeded Gaussian noise). A rigid platform "
                         "(a [platform] table) is simulated by Newton-Euler on its pose, may "
                         "turn (--rotate), and adds an orientation tracker and a "
                         "gyroscope.")  # fmt: skip
    sim.add_argument("--robot", required=True, metavar="ROBOT.toml", help=ROBOT_HELP)
    sim.add_argument(
        "--to",
        type=float,
        nargs="+",
        metavar="X",
        help="end point, a platform's centre of mass (default: home + 0.1 m on every axis)",
    )
    sim.add_argument("--rotate", type=float, nargs="+", metavar="V",
                     help="a rigid platform's rotation during the motion: AX AY AZ DEG about a "
                     "world axis through the centre of mass (planar: DEG)")  # fmt: skip
    sim.add_argument("--duration", type=POSITIVE, default=2.0, help="motion time, s")
    sim.add_argument("--hold", type=NON_NEGATIVE, default=0.0, help="time at rest at the end, s")
    sim.add_argument("--dt", type=POSITIVE, default=1e-3, help="sample time, s")
    sim.add_argument("--log", required=True, metavar="LOG.csv", help="where the log goes")
    sim.add_argument("--truth", metavar="TRUTH.csv",
                     help="also write the true states: the estimate's columns t .. tension_i and "
                     "sd_* (all 0: exact), without nis")  # fmt: skip
    sim.add_argument("--counts", action="store_true", help="log integer counts, not angles")
    sim.add_argument(
        "--encoders",
        type=int,
        nargs="+",
        metavar="I",
        help="motors (1-based) with an encoder; default all",
    )
    tension_flags(sim)
    sim.add_argument("--seed", type=int, default=0,
                     help="seed of the sensors' noise (robot file [sensors])")  # fmt: skip
    sim.add_argument("--position-rate", type=POSITIVE, default=100.0, metavar="HZ",
                     help="sampling rate of the position tracker (pos_* columns; the rows "
                     "between are empty), Hz")  # fmt: skip
    sim.add_argument(
        "--allow-slack",
        action="store_true",
        help="write the log even if a true tension goes negative",
    )
    sim.set_defaults(run=_simulate)

    est = sub.add_parser("estimate", help="run an observer over a log (CSV in, CSV out)")
    est.add_argument("--robot", required=True, metavar="ROBOT.toml", help=ROBOT_HELP)
    est.add_argument("--log", required=True, metavar="LOG.csv",
                     help="the measurement log: CSV with t (s), theta_i (rad) or count_i, "
                     "tau_i (N m); optionally tension_i (N), acc_x.. (m/s^2), pos_x.. (m), "
                     "fused with their noise from the robot file's [sensors]")  # fmt: skip
    est.add_argument("--filter", choices=("ekf-p", "ekf-uk"), default="ekf-p",
                     help="the observer: EKF-P (penalty) or EKF-UK (Udwadia-Kalaba)")  # fmt: skip
    est.add_argument("--no-plausibility-check", action="store_true",
                     help="run even if the torques or angles look like wrong units (mN m, "
                     "degrees: refused by default)")  # fmt: skip
    est.add_argument("--params", metavar="P.json", help="tuned parameters (from tune --save)")
    est.add_argument("--out", required=True, metavar="EST.csv", help="where the estimates go")
    est.add_argument("--json", metavar="FILE", help="write a summary with the warnings here")
    est.add_argument("--plot", type=_figure_path, metavar="FIG.png",
                     help="also write a figure of the estimate (jaxcdpr plot with the log and "
                     "the run's warnings): .png, .pdf or .svg")  # fmt: skip
    est.add_argument(
        "--slack-threshold",
        type=NON_NEGATIVE,
        default=1.0,
        help="warn when an estimated tension drops below this, N",
    )
    est.add_argument(
        "--chunk-rows",
        type=POSITIVE_INT,
        default=100_000,
        help="rows filtered per compiled call (bounds memory on long logs)",
    )
    est.add_argument(
        "--uk-method",
        choices=("cholesky", "pinv"),
        default="cholesky",
        help="EKF-UK: Cholesky solve (equal to the pinv while every cable is taut, 4x faster) "
        "or the paper's SVD pseudoinverse (default: %(default)s)",
    )
    est.add_argument(
        "--gate",
        type=NON_NEGATIVE,
        default=5.0,
        metavar="SIGMA",
        help="treat an encoder reading as missing when its innovation exceeds SIGMA standard "
        "deviations of its prediction (a glitch); 0: use every reading (default: %(default)s)",
    )
    est.add_argument("--motion", choices=("dynamic", "inertial"), default="dynamic",
                     help="what predicts the motion: the robot's model under the torques, or "
                     "the accelerometer (acc_* columns; a bias state per axis; "
                     "docs/inertial.md)")  # fmt: skip
    est.add_argument(
        "--stall-timeout",
        type=NON_NEGATIVE,
        default=300.0,
        metavar="S",
        help="stop with exit status 1 if a chunk makes no progress for S seconds; 0: never "
        "(default: %(default)s)",
    )
    smoothing = est.add_mutually_exclusive_group()
    smoothing.add_argument(
        "--smooth",
        action="store_true",
        help="write the fixed-interval (Rauch-Tung-Striebel) smoothed estimates of the whole "
        "log instead of the filtered ones (offline; sd_* are then the smoothed ones)",
    )
    smoothing.add_argument(
        "--lag",
        type=NON_NEGATIVE,
        metavar="S",
        help="write the fixed-lag smoothed estimates: row k from the rows up to t_k + S (s)",
    )
    augment(est)
    est.set_defaults(run=_estimate)

    plo = sub.add_parser(
        "plot", help="a figure of an estimate file (PNG, PDF or SVG)",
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
    )  # fmt: skip
    plo.add_argument("estimate", metavar="EST.csv", help="the estimate file")
    plo.add_argument("--truth", metavar="TRUTH.csv",
                     help="the true states (estimate format: simulate --truth), same "
                     "times")  # fmt: skip
    plo.add_argument("--log", metavar="LOG.csv",
                     help="the measurement log of the estimate: sensors' panels, and the "
                     "encoders read per row for the NIS band")  # fmt: skip
    plo.add_argument("--json", metavar="EST.json",
                     help="estimate --json's summary: warnings shaded, filtered or "
                     "smoothed")  # fmt: skip
    plo.add_argument("--out", required=True, type=_figure_path, metavar="FIG.png",
                     help="the figure: .png, .pdf or .svg (with {what} in it: one per "
                     "entry)")  # fmt: skip
    plo.add_argument("--what", metavar="LIST",
                     help="comma-separated: pose, velocity, augmented (payload, force, ... of "
                     "estimate --estimate), tensions, nis, sensors; default: all the files "
                     "allow")  # fmt: skip
    plo.set_defaults(run=_plot)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``jaxcdpr`` console script; returns the exit status."""
    global _QUIET
    args = _parser().parse_args(argv)
    _QUIET = bool(args.quiet)
    # One XLA host device per core, so sharded sweeps use every core (must precede JAX's
    # backend initialisation; a user's own XLA_FLAGS win).
    os.environ.setdefault(
        "XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}"
    )
    import jax

    jax.config.update("jax_enable_x64", True)
    # JAX's persistent compilation cache: a second run of a command on a robot and log shape
    # seen before loads its programs instead of compiling them (README "Command line"). Set
    # before the first compilation; a user's own JAX_COMPILATION_CACHE_DIR wins.
    cache = _cache_dir(args.no_cache)
    if cache is not None and not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", str(cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    from jaxcdpr.logs import LogFileError
    from jaxcdpr.motion import MotionInfeasibleError
    from jaxcdpr.robot_files import RobotFileError
    from jaxcdpr.simulation import SlackCableError
    from jaxcdpr.tuning import ParamsFileError

    try:
        return args.run(args)
    except (
        UsageError,
        RobotFileError,
        LogFileError,
        ParamsFileError,
        MotionInfeasibleError,
        SlackCableError,
    ) as err:
        print(f"jaxcdpr: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
