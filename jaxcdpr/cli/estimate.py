"""``jaxcdpr estimate``: an observer run over a log (CSV in, CSV out)."""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path

from jaxcdpr.cli import common


def add_parser(sub) -> None:
    """The ``estimate`` subcommand and its options."""
    est = sub.add_parser("estimate", help="run an observer over a log (CSV in, CSV out)")
    common.add_robot(est, required=True)
    common.add_log(
        est,
        "the measurement log: CSV with t (s), theta_i (rad) or count_i, "
        "tau_i (N m); optionally tension_i (N), acc_x.. (m/s^2), pos_x.. (m), "
        "fused with their noise from the robot file's [sensors]",
        required=True,
    )
    est.add_argument(
        "--filter",
        choices=("ekf-p", "ekf-uk"),
        default="ekf-p",
        help="the observer: EKF-P (penalty) or EKF-UK (Udwadia-Kalaba)",
    )
    est.add_argument(
        "--no-plausibility-check",
        action="store_true",
        help="run even if the torques or angles look like wrong units (mN m, "
        "degrees: refused by default)",
    )
    common.add_params(est)
    est.add_argument("--out", required=True, metavar="EST.csv", help="where the estimates go")
    common.add_json(est, "write a summary with the warnings here")
    est.add_argument(
        "--plot",
        type=common.figure_path,
        metavar="FIG.png",
        help="also write a figure of the estimate (jaxcdpr plot with the log and "
        "the run's warnings): .png, .pdf or .svg",
    )
    _add_filter_options(est)
    smoothing = est.add_mutually_exclusive_group()
    smoothing.add_argument(
        "--smooth",
        action="store_true",
        help="write the fixed-interval (Rauch-Tung-Striebel) smoothed estimates of the whole "
        "log instead of the filtered ones (offline; sd_* are then the smoothed ones)",
    )
    smoothing.add_argument(
        "--lag",
        type=common.NON_NEGATIVE,
        metavar="S",
        help="write the fixed-lag smoothed estimates: row k from the rows up to t_k + S (s)",
    )
    common.add_augmentation(est)
    est.set_defaults(run=run)


def _add_filter_options(est) -> None:
    """``--slack-threshold`` .. ``--stall-timeout``: how the filter runs and what it flags."""
    est.add_argument(
        "--slack-threshold",
        type=common.NON_NEGATIVE,
        default=1.0,
        help="warn when an estimated tension drops below this, N",
    )
    est.add_argument(
        "--chunk-rows",
        type=common.POSITIVE_INT,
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
        type=common.NON_NEGATIVE,
        default=5.0,
        metavar="SIGMA",
        help="treat an encoder reading as missing when its innovation exceeds SIGMA standard "
        "deviations of its prediction (a glitch); 0: use every reading (default: %(default)s)",
    )
    est.add_argument(
        "--motion",
        choices=("dynamic", "inertial"),
        default="dynamic",
        help="what predicts the motion: the robot's model under the torques, or "
        "the accelerometer (acc_* columns; a bias state per axis; "
        "docs/inertial.md)",
    )
    common.add_quantization(est)
    est.add_argument(
        "--stall-timeout",
        type=common.NON_NEGATIVE,
        default=300.0,
        metavar="S",
        help="stop with exit status 1 if a chunk makes no progress for S seconds; 0: never "
        "(default: %(default)s)",
    )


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
                print(
                    f"jaxcdpr: error: {self.what} made no progress for {self.timeout:g} s; "
                    "stopped (nothing written). Rerun it; if it stalls again, report it with "
                    "the robot file and the log (--stall-timeout sets this limit, 0 turns it "
                    "off).",
                    file=sys.stderr,
                    flush=True,
                )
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


def _described(robot, names) -> str:
    """The sensors ``names`` and their columns, as the progress lines name them."""
    from jaxcdpr.logs import sensor_columns

    return ", ".join(
        f"{common.SENSOR_WHAT[s]} ({sensor_columns(robot, s)[0]} .. {sensor_columns(robot, s)[-1]})"
        for s in names
    )


def _fused_sensors(args, console, robot, noise, first) -> tuple[str, ...]:
    """The sensors the observer fuses: the log's with a noise in the robot file, as the
    observer and ``--motion`` take them; exit 2 for an inertial run
    without an accelerometer or with ``--estimate``."""
    from jaxcdpr.estimation import log_sensors

    sensors = log_sensors(first, noise)
    if args.motion == "inertial":  # the accelerometer drives the motion (jaxcdpr.inertial)
        problem = None
        if "acceleration" not in sensors:
            problem = (
                "needs accelerometer columns (acc_x ..) in the log and "
                "sensors.acceleration_sd in the robot file"
            )
        elif robot.rigid and "gyroscope" not in sensors:  # the strapdown's body rate
            from jaxcdpr.logs import sensor_columns

            columns = ", ".join(sensor_columns(robot, "gyroscope"))
            problem = (
                f"on a rigid platform needs gyroscope columns ({columns}) in the log and "
                f"sensors.gyro_sd in the robot file"
            )
        elif args.estimate != "none":
            problem = f"takes no --estimate (got {args.estimate})"
        if problem:
            raise common.UsageError(f"{args.log}: --motion inertial {problem}")
        if "tension" in sensors:
            console.progress("--motion inertial: the load cells are not fused")
            sensors = tuple(s for s in sensors if s != "tension")
    return sensors


def run(args, console: common.Console) -> int:
    """Runs the observer over ``--log``, writes ``--out`` (and ``--json``, ``--plot``)."""
    from jaxcdpr.estimation import EstimationDivergedError, StartNotLocatedError
    from jaxcdpr.logs import iter_log
    from jaxcdpr.options import default_params, options_for
    from jaxcdpr.plausibility import check_log, require_winch_inertias
    from jaxcdpr.robot_files import load_robot, load_sensor_noise
    from jaxcdpr.tuning import ParamsFileError, load_params

    robot = load_robot(args.robot)
    common.platform_estimate_only(args.estimate, robot, args.robot)
    noise = load_sensor_noise(args.robot)
    require_winch_inertias(robot, args.robot)
    name = args.filter.upper()
    # a sensor sample the robot file gives no noise for: exit 2, naming column and key
    chunks = iter_log(
        args.log, robot, chunk_rows=args.chunk_rows, noise=noise, robot_source=args.robot
    )
    first = next(chunks)  # validates the header and the first chunk before anything runs
    if not args.no_plausibility_check:
        check_log(robot, first, args.log)  # units off by orders of magnitude: exit 2
    sensors = _fused_sensors(args, console, robot, noise, first)
    opts = options_for(
        name,
        uk_method=args.uk_method,
        augment=args.estimate,
        encoders=tuple(first.encoders),
        gate=args.gate or None,
        sensors=sensors,
        motion=args.motion,
        quantization=common.quantization(args),
    )
    params = default_params(robot, opts, first.dt, sensor_noise=noise)
    if args.params:
        tuned = load_params(args.params, robot, {name: params})
        if name not in tuned:
            raise ParamsFileError(f"{args.params}: has no parameters for {name}")
        params = tuned[name]  # the sensors' noise stays the robot file's
    also = f"; sensor columns: {_described(robot, sensors)}" if sensors else ""
    console.progress(
        f"estimating with {name} on {robot.name} ({robot.n} cables, encoders "
        f"{[i + 1 for i in first.encoders]}{also}, dt = {first.dt:g} s)"
    )
    try:
        report = _filter(args, console, robot, noise, first, chunks, opts, params)
    except StartNotLocatedError as err:
        raise common.UsageError(f"{args.log}: {err}") from None
    except EstimationDivergedError as err:
        print(f"jaxcdpr: error: {err}", file=sys.stderr)
        return 1
    _print_warnings(args, report)
    _print_summary(args, console, robot, sensors, report)
    if args.json:
        common.write_json(args.json, _summary(args, name, report))
    if args.plot:
        _estimate_figure(args, name, report)
    return 0


def _summary(args, name: str, report) -> dict:
    """``--json``: the run's summary (SPEC section 4), its warnings included."""
    return {
        "observer": name,
        "rows": report.rows,
        "duration": report.duration,
        "dt": report.dt,
        "encoders": [i + 1 for i in report.encoders],
        "min_tension": report.min_tension,
        "mean_nis": report.mean_nis,
        "warnings": report.warnings,
        "out": args.out,
        "estimate": args.estimate,
        "final": report.final_extra,
        "final_sd": report.final_extra_sd,
        "smoothed": bool(args.smooth or args.lag is not None),
        "lag": args.lag,
        "sensors": list(report.sensors),
        "slack_threshold": args.slack_threshold,
    }


def _filter(args, console, robot, noise, first, chunks, opts, params):
    """Filters (or smooths) the log's chunks into ``--out``, under the stall watchdog."""
    import itertools

    from jaxcdpr.estimation import estimate_log, extra_columns
    from jaxcdpr.log_smoothing import smooth_log
    from jaxcdpr.log_writers import EstimateWriter

    columns = extra_columns(robot, args.estimate, args.motion)
    with (
        EstimateWriter(args.out, robot, extra=columns) as writer,
        _Watchdog(args.stall_timeout, "the estimate", cleanup=(writer.tmp,)) as watchdog,
    ):

        def progress(rows):
            watchdog.feed()
            console.progress(f"{rows} rows")

        shown = {}

        def smooth_progress(stage, rows):  # a line per stage and ~100k rows
            watchdog.feed()
            if rows - shown.get(stage, -math.inf) >= 100_000 or stage not in shown:
                shown[stage] = rows
                console.progress(f"{stage}: {rows} rows")

        log_rows = itertools.chain([first], chunks)
        if args.smooth or args.lag is not None:
            what = "fixed-interval" if args.smooth else f"fixed-lag ({args.lag:g} s)"
            console.progress(f"smoothing: {what}")
            report = smooth_log(
                robot,
                log_rows,
                opts=opts,
                params=params,
                writer=writer,
                lag=None if args.smooth else args.lag,
                slack_threshold=args.slack_threshold,
                progress=smooth_progress,
                sensor_noise=noise,
            )
        else:
            report = estimate_log(
                robot,
                log_rows,
                opts=opts,
                params=params,
                writer=writer,
                slack_threshold=args.slack_threshold,
                progress=progress,
                sensor_noise=noise,
            )
        writer.commit()
    return report


def _print_warnings(args, report) -> None:
    """The run's warnings on stderr, each with its time span (and hint)."""
    for event in report.warnings:
        if event["kind"] == "slack":
            what = (
                f"cable {event['cable']} tension below {args.slack_threshold:g} N "
                f"(lowest {event['value']:.3g} N): slack risk"
            )
        elif event["kind"] == "rejected":
            what = (
                f"encoder {event['encoder']} readings rejected by the innovation gate "
                f"(up to {event['value']:.3g} rad off the estimate): a glitch or wrong counts"
            )
        elif event["kind"] == "stuck":
            what = (
                f"encoder {event['encoder']} stuck (its reading did not change while its "
                f"winch moved)"
            )
        else:
            what = f"innovations inconsistent (windowed NIS up to {event['value']:.3g})"
        if event.get("hint"):
            what += f" [{event['hint']}]"
        print(
            f"jaxcdpr: warning: {what}, t = {event['t_start']:.3f} .. {event['t_end']:.3f} s",
            file=sys.stderr,
        )
        if event.get("hint"):  # the likely cause and the remedy (hints.REMEDY)
            print(f"jaxcdpr:   hint: {event['hint']}", file=sys.stderr)


def _print_summary(args, console, robot, sensors, report) -> None:
    """What was fused and written, and the augmented states (or biases) at the log's end."""
    from jaxcdpr.options import augmentation_names, augmentation_units

    empty = [s for s in sensors if s not in report.sensors]
    if empty:
        console.progress(f"not fused (every cell empty): {_described(robot, empty)}")
    console.progress(
        "fused: encoders "
        + ", ".join(str(i + 1) for i in report.encoders)
        + "".join(f", {common.SENSOR_WHAT[s]}" for s in report.sensors)
    )
    plus = "".join(f" + {common.SENSOR_WHAT[s]}" for s in report.sensors)
    print(
        f"wrote {report.rows} estimates to {args.out} ({report.duration:.3f} s of log; "
        f"lowest estimated tension {report.min_tension:.2f} N; mean NIS {report.mean_nis:.2f} "
        f"for {len(report.encoders)} encoders{plus}; {len(report.warnings)} "
        f"warning(s))"
    )
    if args.estimate != "none":
        names = augmentation_names(robot, args.estimate)
        units = augmentation_units(robot, args.estimate)
        values = ", ".join(
            f"{n} {v:.4g} +- {sd:.2g} {u}"
            for n, u, v, sd in zip(
                names, units, report.final_extra, report.final_extra_sd, strict=True
            )
        )
        print(f"estimated {args.estimate} at the end of the log: {values}")
    if args.motion == "inertial":
        from jaxcdpr.inertial import bias_names

        values = ", ".join(
            f"{n} {v:.4g} +- {sd:.2g} {'rad/s' if n.startswith('gyro') else 'm/s^2'}"
            for n, v, sd in zip(
                bias_names(robot), report.final_extra, report.final_extra_sd, strict=True
            )
        )
        what = "accelerometer and gyroscope biases" if robot.rigid else "accelerometer bias"
        print(f"{what} at the end of the log: {values}")


def _estimate_figure(args, name: str, report) -> None:
    """``estimate --plot``: the figure of the estimate just written, with the run's warnings."""
    from jaxcdpr.estimate_figure import plot_estimate
    from jaxcdpr.plot_inputs import save_figure

    summary = {
        "observer": name,
        "dt": report.dt,
        "warnings": report.warnings,
        "encoders": [i + 1 for i in report.encoders],
        "sensors": list(report.sensors),
        "smoothed": bool(args.smooth or args.lag is not None),
        "lag": args.lag,
        "slack_threshold": args.slack_threshold,
    }
    fig = plot_estimate(args.out, log=args.log, report=summary)
    print(f"wrote the figure to {save_figure(fig, args.plot)}")
