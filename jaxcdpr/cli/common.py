"""What the commands share: progress output, errors, argument types, JSON, study options."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

#: The robots shipped in ``jaxcdpr/robots`` (names that ``--robot`` and ``load_robot`` take).
ROBOT_HELP = (
    "robot file (TOML), or a shipped robot by name: paper (= paper_cspr, the paper's 4-cable "
    "robot), planar_3cable, spatial_8cable; with a rigid platform: spatial_8cable_rigid, "
    "spatial_8cable_suspended_rigid, planar_4cable_bar"
)


class UsageError(ValueError):
    """A command-line value that cannot be used (exit status 2)."""


def number(kind: type, what: str, *, zero_ok: bool = False):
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


POSITIVE_INT = number(int, "a positive whole number")
NON_NEGATIVE_INT = number(int, "a non-negative whole number", zero_ok=True)
POSITIVE = number(float, "a positive number")
NON_NEGATIVE = number(float, "a non-negative number", zero_ok=True)
#: The parts ``--estimate`` accepts (as jaxcdpr.options.AUGMENTATIONS, which imports JAX:
#: ``--help`` must not); tests/test_cli.py checks that the two agree.
ESTIMATE_PARTS = ("payload", "payload-com", "force", "torque-bias", "friction", "cable-length",
                  "exit-points", "attachments")  # fmt: skip


def estimate_parts(text: str) -> str:
    """An argparse ``type`` for ``--estimate``: ``none`` or distinct parts joined by commas."""
    parts = [p.strip() for p in text.split(",")]
    if parts != ["none"] and (
        any(p not in ESTIMATE_PARTS for p in parts) or len(set(parts)) != len(parts)
    ):
        raise argparse.ArgumentTypeError(
            f"expected none or distinct parts of {', '.join(ESTIMATE_PARTS)} joined by commas "
            f"(e.g. payload,friction), got {text!r}"
        )
    if "payload" in parts and "payload-com" in parts:
        raise argparse.ArgumentTypeError(
            f"payload and payload-com are exclusive (payload-com also estimates the payload's "
            f"position), got {text!r}"
        )
    return ",".join(p for p in ESTIMATE_PARTS if p in parts) or "none"


FIGURE_SUFFIXES = (".png", ".pdf", ".svg")  # as jaxcdpr.plot_inputs.FIGURE_SUFFIXES (no import)


def figure_path(text: str) -> str:
    """An argparse ``type``: a figure file name ending in .png, .pdf or .svg."""
    if Path(text).suffix.lower() not in FIGURE_SUFFIXES:
        ends = ", ".join(FIGURE_SUFFIXES)
        raise argparse.ArgumentTypeError(f"expected a figure file ending in {ends}, got {text!r}")
    return text


@dataclasses.dataclass(frozen=True)
class Console:
    """A command's progress output: ``[jaxcdpr] ...`` lines and bars on stderr, and its clock.

    Attributes:
      quiet: ``--quiet``: no progress lines or bars (warnings and errors still print).
      t0: when the command started (``time.perf_counter()``, before JAX's import): "Done in"
        counts from here.
    """

    quiet: bool = False
    t0: float = dataclasses.field(default_factory=time.perf_counter)

    def elapsed(self) -> float:
        """Seconds since the command started, imports, compilation and figures included."""
        return time.perf_counter() - self.t0

    def progress(self, message: str) -> None:
        """A progress line on stderr (none with ``quiet``)."""
        if not self.quiet:
            print(f"[jaxcdpr] {message}", file=sys.stderr, flush=True)

    def bar(self, label: str):
        """A progress bar on stderr: ``show(done, total, loss=None)``.

        On a terminal it redraws one line (``\\r``); elsewhere (a file, a pipe, CI) it prints
        plain lines, one per tenth of the work, so captured logs stay readable. Silent with
        ``quiet``.
        """
        tty = sys.stderr.isatty()
        shown = {"tenth": -1}
        quiet = self.quiet

        def show(done: int, total: int, loss: float | None = None) -> None:
            if quiet:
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
            print(
                f"\r[jaxcdpr] {label} [{bar}] {done}/{total}{tail}",
                end=end,
                file=sys.stderr,
                flush=True,
            )

        return show


def write_json(path: str, payload: dict) -> None:
    """``--json``: ``payload`` as indented JSON at ``path`` (its folder made); NaN or inf is
    refused (``ValueError``: JSON has neither)."""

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


def rms_line(label: str, values: list[float]) -> str:
    """A row of a table of RMS values: the label, then each value in 11 columns."""
    return f"{label:<9}" + "".join(f"{v:>11.3e}" for v in values)


#: The sensors besides the encoders, as a user calls them.
SENSOR_WHAT = {
    "tension": "load cells",
    "acceleration": "accelerometer",
    "position": "position tracker",
    "orientation": "orientation tracker",
    "gyroscope": "gyroscope",
}


# --- values checked against the robot ------------------------------------------------------


def observer_names(choice: str) -> tuple[str, ...]:
    """``--filter``: ``("EKF-P",)``, ``("EKF-UK",)`` or both."""
    from jaxcdpr.options import OBSERVER_NAMES

    return OBSERVER_NAMES if choice == "both" else (choice.upper(),)


def encoders(chosen, robot) -> tuple[int, ...]:
    """``--encoders`` (1-based, any order) as sorted 0-based motors; default all (else exit 2)."""
    if not chosen:
        return tuple(range(robot.n))
    if len(set(chosen)) != len(chosen) or not all(1 <= i <= robot.n for i in chosen):
        raise UsageError(f"--encoders: expected distinct motors in 1..{robot.n}, got {chosen}")
    if len(chosen) < robot.d:
        raise UsageError(f"--encoders: expected at least {robot.d} motors, got {chosen}")
    return tuple(sorted(i - 1 for i in chosen))


def platform_estimate_only(estimate: str, robot, source) -> None:
    """Exit 2 (:class:`UsageError`) for ``--estimate`` parts that need a rigid platform on a
    point-mass robot (``robot`` ``None``: the paper's): ``payload-com`` (a payload's position
    on the platform) and ``attachments``."""
    if robot is not None and robot.rigid:
        return
    what = "the paper's robot" if robot is None else source
    parts = estimate.split(",")
    if "payload-com" in parts:
        raise UsageError(
            f"--estimate payload-com: {what} is a point mass (no [platform] table), which has "
            "no centre-of-mass offset; use --estimate payload"
        )
    if "attachments" in parts:
        raise UsageError(
            f"--estimate attachments: {what} has a point-mass end-effector (no [platform] "
            f"table, no attachment points); use exit-points or cable-length"
        )


def point_mass_only(robot, source, command) -> None:
    """Refuse a rigid platform where only point-mass observers exist yet (exit status 2)."""
    if robot.rigid:
        raise UsageError(
            f"{command}: {source} has a rigid platform ([platform] table); the "
            f"observers and studies take point-mass robots only so far (simulate "
            f"takes both)"
        )


def tension_flags(args, robot) -> dict:
    """``--t-min`` / ``--t-max`` for the planner (``plan_motion``'s keywords), checked against
    the robot's own limits (a flag against the other limit from the file: exit 2)."""
    from jaxcdpr.motion import tension_limits
    from jaxcdpr.robot import paper_robot

    override = ("--t-min", "--t-max")
    try:
        tension_limits(
            paper_robot() if robot is None else robot, args.t_min, args.t_max, override=override
        )
    except ValueError as err:
        raise UsageError(str(err)) from None
    return dict(t_min=args.t_min, t_max=args.t_max, override=override)


def study_config(args, robot=None, **overrides):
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
    platform_estimate_only(
        getattr(args, "estimate", "none"), None if paper else robot, getattr(args, "robot", None)
    )
    chosen = None
    if getattr(args, "encoders", None):
        chosen = encoders(args.encoders, robot)
    if getattr(args, "dt", None) is not None:
        overrides.setdefault("dt", args.dt)
    if getattr(args, "duration", None) is not None:
        overrides.setdefault("duration", args.duration)
    config = StudyConfig(
        linearization=getattr(args, "linearization", "exact"),
        uk_method=args.uk_method,
        encoders=chosen,
        augment="none" if args.command == "sweep" else getattr(args, "estimate", "none"),
        quantization=quantization(args),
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


@contextlib.contextmanager
def fit_errors(log_path: str):
    """Usage errors (exit 2) of a fit to a log (``tune --log``, ``identify``): a start that
    forward kinematics cannot locate, a validation fraction that leaves a part empty."""
    from jaxcdpr.estimation import StartNotLocatedError
    from jaxcdpr.tuning import ValidationSplitError

    try:
        yield
    except StartNotLocatedError as err:
        raise UsageError(f"{log_path}: {err}") from None
    except ValidationSplitError as err:
        raise UsageError(f"--validation: {err}") from None


# --- options that several commands take ----------------------------------------------------


def add_study_options(p, uk_default: str, perturbations=("inertia", "mass")) -> None:
    """``--json``, ``--params``, ``--uk-method``, ``--seed``, ``--perturb`` of the studies."""
    add_json(p)
    add_params(p)
    p.add_argument(
        "--uk-method",
        choices=("pinv", "cholesky"),
        default=uk_default,
        help="EKF-UK: SVD pseudoinverse (paper) or Cholesky solve (equal here)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the mass draws")
    add_quantization(p)
    geometry = "radius" in perturbations
    attachments = (
        ", attachments (a rigid platform's, moved by U[-s, s] m per axis; on a rigid "
        "platform inertia and mass scale its inertia tensor too)"
        if "attachments" in perturbations
        else ""
    )
    p.add_argument(
        "--perturb",
        choices=perturbations,
        default="inertia",
        help=(
            "model error: inertia (Table 3), mass (weight too), radius (winch radii x "
            "1+U[-s, s]), exit-points (moved by U[-s, s] m per axis)" + attachments
            if geometry
            else "perturb the inertia only (the paper's Table 3) or the weight too"
        ),
    )


def add_quantization(p) -> None:
    """``--quantization auto|white|dwell`` (:func:`quantization` reads it)."""
    p.add_argument(
        "--quantization",
        choices=("auto", "white", "dwell"),
        default="auto",
        help="the encoders' quantization error: independent per reading (white), or a "
        "reading's variance times the samples it keeps its error (dwell); auto: dwell on a "
        "rigid platform, white on a point mass (docs/rigid-observers.md)",
    )


def quantization(args) -> str | None:
    """``ObserverOptions.quantization`` from ``--quantization`` (``auto``: ``None``)."""
    value = getattr(args, "quantization", "auto")
    return None if value == "auto" else value


def add_json(p, help: str = "write machine-readable results here", metavar: str = "FILE") -> None:
    """``--json FILE``: the command's results, machine-readable."""
    p.add_argument("--json", metavar=metavar, help=help)


def add_params(p) -> None:
    """``--params P.json``: the observers' parameters from ``tune --save``."""
    p.add_argument("--params", metavar="P.json", help="tuned parameters (from tune --save)")


def add_figures(p) -> None:
    """``--out`` (the figures' folder) and ``--no-figures``."""
    p.add_argument("--out", default="jaxcdpr-out", help="folder for the figures (PNG)")
    p.add_argument("--no-figures", action="store_true", help="skip writing the figures")


def add_observers(p) -> None:
    """``--filter``: one observer or both."""
    p.add_argument(
        "--filter",
        choices=("ekf-p", "ekf-uk", "both"),
        default="both",
        help="the observer(s): EKF-P (penalty), EKF-UK (Udwadia-Kalaba)",
    )


def add_tension_limits(p) -> None:
    """``--t-min``, ``--t-max``: the planner's limits (SPEC section 3), over the robot file's."""
    for flag, key in (("--t-min", "tension_min"), ("--t-max", "tension_max")):
        p.add_argument(
            flag,
            type=NON_NEGATIVE,
            default=None,
            metavar="N",
            help=f"{'lowest' if key == 'tension_min' else 'highest'} planned "
            f"tension, N (default: the robot file's {key}, else derived from "
            "the weight)",
        )


def add_augmentation(p) -> None:
    """``--estimate``: the augmented states."""
    p.add_argument(
        "--estimate",
        type=estimate_parts,
        default="none",
        metavar="WHAT",
        help="also estimate: none, payload (mass offset), payload-com (a rigid platform's "
        "payload: its mass and position on the platform, exclusive with payload), force "
        "(external force), "
        "torque-bias (a torque offset per winch), friction (Coulomb and viscous "
        "coefficients per winch), cable-length (an offset of each cable's l0: calibration), "
        "exit-points (a correction to every exit point, m, l0 following), attachments (to "
        "every attachment point of a rigid platform); combine with commas, e.g. "
        "payload,friction",
    )


def add_encoders(p, help: str = "motors (1-based) that carry an encoder; default all") -> None:
    """``--encoders I ...``: the motors with an encoder."""
    p.add_argument("--encoders", type=int, nargs="+", metavar="I", help=help)


def add_robot(p, help: str = ROBOT_HELP, *, required: bool = False) -> None:
    """``--robot ROBOT.toml``: a robot file or a shipped robot's name."""
    p.add_argument("--robot", required=required, metavar="ROBOT.toml", help=help)


def add_log(p, help: str, *, required: bool = False) -> None:
    """``--log LOG.csv``."""
    p.add_argument("--log", required=required, metavar="LOG.csv", help=help)


#: ``--truth`` of the fits to a log (``tune``, ``identify``).
FIT_TRUTH_HELP = "reference states (estimate format): RMS loss; else the NLL"


def add_truth(p, help: str = FIT_TRUTH_HELP) -> None:
    """``--truth TRUTH.csv``."""
    p.add_argument("--truth", metavar="TRUTH.csv", help=help)


def add_validation(p, help: str) -> None:
    """``--validation``: the fraction of a log held out at its end."""
    p.add_argument("--validation", type=POSITIVE, default=0.3, help=help)
