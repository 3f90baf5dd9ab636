"""What an inconsistency of a log's estimate likely means, and the library's remedy.

An ``"inconsistent"`` event of :func:`jaxcdpr.estimation.estimate_log` (the windowed NIS above
its band) gets a ``"hint"``: the sensor whose residuals stand out (:func:`evidence`, summed
over the event's rows) and what to do about it (:data:`REMEDY`, :func:`remedy`).
"""

from __future__ import annotations

import numpy as np

from jaxcdpr.options import (
    ObserverOptions,
)
from jaxcdpr.robot import Robot

__all__ = [
    "HINT_SHARE",
    "HINT_OFFSET",
    "REMEDY",
    "residual_evidence",
    "inconsistency_hint",
    "remedy",
]

#: A sensor sampled on only some rows (a tracker at 100 Hz in a 1 kHz log) carries an
#: inconsistency when the mean NIS of its rows exceeds that of the other rows by more than
#: this many per degree of freedom it adds (a consistent sensor adds 1 per degree of freedom,
#: whatever the encoders' own NIS: the difference of the two means removes theirs).
HINT_SHARE = 2.0
#: A persistent pattern in a sensor's residuals (reading minus estimate, in standard deviations
#: of its noise, averaged over the event): a mean above this is an offset, not noise.
HINT_OFFSET = 0.5

REMEDY = {
    "position": (
        "the position tracker disagrees with where the encoders and the robot file's "
        "geometry put the end-effector ({evidence}): likely a calibration error of "
        "the exit points or cable lengths; estimate it with --estimate cable-length, "
        "or fit the geometry with `jaxcdpr identify --what exit-points`"
    ),
    "tension": (
        "the load cells disagree with the tensions the model predicts under the "
        "logged torques ({evidence}): likely a torque error (an offset, or winch "
        "friction the robot file lacks); try --estimate torque-bias or --estimate "
        "friction, or `jaxcdpr identify --what friction`"
    ),
    "acceleration": (
        "the accelerometer disagrees with the model's acceleration ({evidence}): "
        "likely a mass or external-force error (or the sensor's axes or units); "
        "try --estimate payload or --estimate force, or `jaxcdpr identify --what "
        "mass`"
    ),
    "encoders": (
        "the encoders' residuals show {evidence}: the logged torques do not move "
        "the model as the winches moved, likely a torque error ({which}); try "
        "--estimate torque-bias or --estimate friction, or `jaxcdpr identify --what "
        "friction`"
    ),
    "noise": (
        "no pattern points to one cause ({evidence}): the innovations are larger than "
        "the noise the observer assumes; tune Q and R on this log (`jaxcdpr tune "
        "--robot ROBOT.toml --log LOG.csv --save P.json`, then --params P.json)"
    ),
}
_SENSOR_DOF_NAME = {"position": "axis", "tension": "cable", "acceleration": "axis"}


def residual_evidence(robot, opts, params, log, nis, means, tensions=None, previous=None) -> dict:
    """Per row of a chunk, the numbers a hint is made of (summed over an event's rows):
    ``nis`` and a count; per sensor of ``opts.sensors`` its rows (``n_<s>``) and their NIS;
    the encoders' residuals ``theta - theta_est`` in standard deviations of ``R`` (their sum,
    and their sum times the sign of the winch speed: friction follows it); with load cells and
    ``tensions`` (the estimate's, row by row; ``previous``: the row before the chunk), their
    residuals against the previous row's estimated tension (they read under its torques)."""
    rows = len(log.t)
    k = robot.num_coordinates
    enc = list(opts.encoders)
    ev = {"nis": nis, "one": np.ones(rows)}
    for s in opts.sensors:
        has = (
            np.any(np.isfinite(log.sensors[s]), axis=1)
            if s in log.sensors
            else np.zeros(rows, bool)
        )
        ev[f"n_{s}"], ev[f"nis_{s}"] = has.astype(float), nis * has
    sd = np.sqrt(np.diagonal(np.asarray(params.R)))
    nv, ps = robot.num_velocities, robot.pose_size
    r = (log.thetas - means[:, nv + ps : nv + k][:, enc]) / sd  # theta of [qd; q]
    ok = np.isfinite(r)
    r = np.where(ok, r, 0.0)
    ev["enc_n"], ev["enc_r"] = ok.astype(float), r
    ev["enc_rs"] = r * np.sign(means[:, robot.twist_size : nv][:, enc])  # thetad
    if "tension" in opts.sensors and "tension" in log.sensors and tensions is not None:
        before = tensions[:1] if previous is None else previous[None]
        model = np.concatenate([before, tensions[:-1]])
        e = (log.sensors["tension"] - model) / np.sqrt(np.diagonal(np.asarray(params.R_tension)))
        ok = np.isfinite(e)
        ev["lc_n"], ev["lc_e"] = ok.astype(float), np.where(ok, e, 0.0)
    return ev


def inconsistency_hint(event: dict, robot: Robot) -> dict:
    """The likely cause of an ``"inconsistent"`` event and the library's remedy, from the
    sums of :func:`residual_evidence` over its rows, as ``event["hint"]`` (and ``"suspect"``: the
    sensor blamed, ``"encoders"`` or ``"noise"``). In order:

    1. a sensor sampled on some of the rows whose rows' NIS exceed the others' by more than
       :data:`HINT_SHARE` per degree of freedom (a tracker against a mis-calibrated
       geometry);
    2. load cells whose residual has a mean above :data:`HINT_OFFSET` standard deviations on
       some cable (a torque error: an offset or friction);
    3. encoders whose residual has such a mean, or such a mean once multiplied by the sign of
       the winch speed (friction follows the speed's sign, an offset does not);
    4. none of those: the noise levels (tuning).
    """
    sums = event.get("_sums")
    if not sums:
        return event
    n_enc = max(1, len(np.atleast_1d(sums["enc_n"])))
    best = None
    for key in sums:
        if not key.startswith("n_"):
            continue
        s = key[2:]
        with_rows, rows = float(sums[key]), float(sums["one"])
        if with_rows < 1 or rows - with_rows < 1:
            continue
        dof = robot.n if s == "tension" else robot.d
        mean_with = float(sums[f"nis_{s}"]) / with_rows
        mean_without = (float(sums["nis"]) - float(sums[f"nis_{s}"])) / (rows - with_rows)
        share, base = (mean_with - mean_without) / dof, mean_without / n_enc
        if share > HINT_SHARE and (best is None or share > best[1]):
            best = (s, share, base)
    if best is not None:
        s, share, base = best
        evidence = (
            f"its rows' NIS exceed the others' by {share:.3g} per "
            f"{_SENSOR_DOF_NAME[s]}, the encoders' {base:.3g} per encoder"
        )
        return {**event, "suspect": s, "hint": REMEDY[s].format(evidence=evidence)}
    if "lc_n" in sums:
        mean = np.asarray(sums["lc_e"]) / np.maximum(np.asarray(sums["lc_n"]), 1)
        i = int(np.argmax(np.abs(mean)))
        if abs(mean[i]) > HINT_OFFSET:
            evidence = f"cable {i + 1} reads {mean[i]:+.3g} sd off the model on average"
            return {
                **event,
                "suspect": "tension",
                "hint": REMEDY["tension"].format(evidence=evidence),
            }
    count = np.maximum(np.asarray(sums["enc_n"]), 1)
    offset = np.asarray(sums["enc_r"]) / count
    signed = np.asarray(sums["enc_rs"]) / count
    i, j = int(np.argmax(np.abs(offset))), int(np.argmax(np.abs(signed)))
    if max(abs(offset[i]), abs(signed[j])) > HINT_OFFSET:
        if abs(signed[j]) > abs(offset[i]):
            evidence = (
                f"a pattern following the winch speed's sign ({signed[j]:+.3g} sd on "
                f"encoder {j + 1})"
            )
            which = "likely friction the robot file lacks"
        else:
            evidence = f"a persistent offset ({offset[i]:+.3g} sd on encoder {i + 1})"
            which = "likely a torque offset"
        return {
            **event,
            "suspect": "encoders",
            "hint": REMEDY["encoders"].format(evidence=evidence, which=which),
        }
    evidence = (
        f"no sensor's rows stand out, the encoders' mean residual at most "
        f"{max(abs(offset[i]), abs(signed[j])):.2g} sd"
    )
    return {**event, "suspect": "noise", "hint": REMEDY["noise"].format(evidence=evidence)}


def remedy(opts: ObserverOptions) -> str:
    """What a persistent contradiction between the sensors likely means and what to do (the
    ``"hint"`` of :func:`estimate_log`'s warnings)."""
    if opts.motion == "inertial":
        return (
            "likely a calibration error (exit points, radii, the accelerometer's axes or "
            "scale) or an accelerometer bias drifting faster than the default: check the "
            "robot file and its [sensors], or run jaxcdpr identify"
        )
    return (
        "likely an unmodelled force or friction, or a calibration error: try --estimate "
        "torque-bias, friction or force, --motion inertial (with an accelerometer), or "
        "jaxcdpr identify"
    )
