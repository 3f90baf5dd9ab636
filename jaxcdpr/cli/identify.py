"""``jaxcdpr identify``: the robot's physical parameters fitted to a log."""

from __future__ import annotations

import math
import sys
from pathlib import Path

from jaxcdpr.cli import common


def add_parser(sub) -> None:
    """The ``identify`` subcommand and its options."""
    idn = sub.add_parser(
        "identify",
        help="fit the robot's physical parameters to a log "
        "(friction, mass, inertia, radius, exit points; a rigid platform's inertia "
        "tensor and attachment points)",
        description="Fits physical parameters of the robot file to a log by "
        "gradient through the whole filter (EKF-P, default parameters): the "
        "innovations' negative log-likelihood, or the RMS error against "
        "--truth. The log's tail is held out; each parameter is reported with "
        "an approximate standard deviation, and one the log does not inform "
        "is kept. Rigid platforms too (the error-state observer; the loss against "
        "--truth on the position and velocity).",
    )
    common.add_robot(idn, required=True)
    common.add_log(idn, "the measurement log", required=True)
    common.add_truth(idn)
    idn.add_argument(
        "--what",
        default="friction",
        metavar="LIST",
        help="what to fit, comma-separated: friction, mass (on a rigid platform the inertia "
        "tensor scales with it), inertia (the motors'), radius, exit-points; on a rigid "
        "platform also inertia-tensor (about the centre of mass, platform frame) and "
        "attachments",
    )
    common.add_validation(idn, "fraction of the log held out at its end")
    idn.add_argument(
        "--steps",
        type=common.NON_NEGATIVE_INT,
        default=50,
        help="L-BFGS iterations at most per stage (stops when converged)",
    )
    idn.add_argument(
        "--save", required=True, metavar="OUT.toml", help="where the identified robot file goes"
    )
    common.add_quantization(idn)
    common.add_json(idn)
    idn.set_defaults(run=run)


def _what(args) -> list[str]:
    """``--what`` as a list of :data:`jaxcdpr.identification.IDENTIFIABLE` entries (else exit 2)."""
    from jaxcdpr.identification import IDENTIFIABLE

    what = [w.strip() for w in args.what.split(",") if w.strip()]
    bad = [w for w in what if w not in IDENTIFIABLE]
    if bad or not what:
        raise common.UsageError(
            f"--what: expected a comma-separated list of "
            f"{', '.join(IDENTIFIABLE)}, got {args.what!r}"
        )
    return what


def _check_rigid_only(what, robot, source) -> None:
    """Exit 2 for ``--what`` entries a point-mass robot does not have."""
    from jaxcdpr.identification import RIGID_ONLY

    bad = [w for w in what if w in RIGID_ONLY]
    if bad and not robot.rigid:
        raise common.UsageError(
            f"--what: {', '.join(bad)} need a rigid platform (a [platform] table); {source} "
            f"has a point-mass end-effector"
        )
    if "inertia-tensor" in what and robot.d == 3:
        from jaxcdpr.inertia_tensor import realisable
        from jaxcdpr.platforms import centre_inertia

        if not realisable(centre_inertia(robot)):  # about the centre of mass, as the file
            raise common.UsageError(
                f"{source}: platform.inertia: --what inertia-tensor needs a realisable tensor "
                f"to start from (positive definite, the triangle inequality strict)"
            )


def run(args, console: common.Console) -> int:
    """``identify --robot R.toml --log L.csv [--truth T.csv] --save OUT.toml``: fits the
    robot's physical parameters to a log (:func:`jaxcdpr.identification.identify`)."""
    import numpy as np

    from jaxcdpr.identification import identify
    from jaxcdpr.log_studies import read_truth
    from jaxcdpr.logs import read_log
    from jaxcdpr.robot_files import load_robot

    what = _what(args)
    if not 0.0 < args.validation < 1.0:
        raise common.UsageError(
            f"--validation: expected a fraction in (0, 1), got {args.validation}"
        )
    robot = load_robot(args.robot)
    _check_rigid_only(what, robot, args.robot)
    log = read_log(args.log, robot)
    truth = None if args.truth is None else read_truth(args.truth, robot, np.asarray(log.t))
    loss = "innovations' NLL" if truth is None else "RMS error against --truth"
    console.progress(
        f"identifying {', '.join(what)} of {robot.name} from {len(log.t)} rows "
        f"({args.validation:g} held out; loss: {loss})"
    )
    with common.fit_errors(args.log):
        res = identify(
            robot,
            log.thetas,
            log.taus,
            log.dt,
            what=what,
            truth=truth,
            validation=args.validation,
            steps=args.steps,
            encoders=log.encoders,
            progress=console.bar("identify"),
            quantization=common.quantization(args),
        )
    values = [p.after for p in res.parameters.values()]
    losses = [v for part in res.after.values() for v in part.values()]
    if not (np.all(np.isfinite(values)) and np.all(np.isfinite(losses))):
        print(
            "jaxcdpr: error: the identification diverged (a non-finite parameter or loss); "
            "nothing written",
            file=sys.stderr,
        )
        return 1
    print(
        f"\n{robot.name}: identified from {args.log} ({res.rows['train']} rows; the last "
        f"{res.rows['validation']} held out), loss: {loss}"
    )
    skipped = _print_parameters(res)
    _print_losses(res, robot.d)
    print(f"\nDone in {console.elapsed():.1f} s (the identification {res.seconds:.1f} s).")
    _save(args, res, what, loss, skipped)
    if args.json:
        common.write_json(args.json, res.as_json())
    return 0


def _print_parameters(res) -> list[str]:
    """The table of the parameters, before and after; returns those the log does not inform."""
    print(f"{'parameter':<22}{'before':>13}{'after':>13}{'sd':>11}{'change/sd':>11}")
    skipped = []
    for name, p in res.parameters.items():
        if not p.informed:
            skipped.append(name)
            print(
                f"{name:<22}{p.before:>13.6g}{p.after:>13.6g}{'':>11}{'':>11}  "
                f"not informed by this log (kept)"
            )
            continue
        sd = f"{p.sd:.3g}" if math.isfinite(p.sd) else "n/a"
        z = f"{(p.after - p.before) / p.sd:+.1f}" if math.isfinite(p.sd) and p.sd > 0 else ""
        print(f"{name:<22}{p.before:>13.6g}{p.after:>13.6g}{sd:>11}{z:>11}")
    return skipped


def _print_losses(res, d: int) -> None:
    """The held-out and in-sample losses before and after."""
    from jaxcdpr.metrics import coordinate_names

    keys = coordinate_names(d) if res.loss == "rms" else ("nll",)
    heads = ("held-out", "-> after", "in-sample", "-> after")
    print(f"\n{'':<9}" + "".join(f"{h:>11}" for h in heads))
    for k in keys:
        unit = "" if k == "nll" else (" [m/s]" if k.startswith("v") else " [m]")
        row = [
            res.before["validation"][k],
            res.after["validation"][k],
            res.before["train"][k],
            res.after["train"][k],
        ]
        print(common.rms_line(f"{k}{unit}", row))


def _save(args, res, what, loss, skipped) -> None:
    """``--save``: the identified robot file, with how it was made in its comment."""
    from jaxcdpr.robot_files import load_sensor_noise
    from jaxcdpr.robot_writer import robot_to_toml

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
