"""Geometry errors on rigid platforms: the ``exit-points`` and ``attachments`` augmentations
against ``cable-length`` and the plain EKF-P, with and without the pose tracker.

Standalone, from the repository root: ``python benchmarks/geometry.py [--quick] [--out FILE]
[--results benchmarks/results.json] [--robots A,B]`` writes ``benchmarks/out/geometry.json``
(and, with ``--results``, that file's ``"rigid_geometry"`` key, its other keys unchanged).

The logs are :mod:`benchmarks.rigid`'s (the shipped rigid robots, its motion, 1 kHz, the
robot file's sensor noise, seed 11, the tracker at 100 Hz); the log is the true robot's, the
observer's model is wrong (``model_error``):

- ``exit``: every exit point moved by ``U[-5, 5]`` mm per axis, ``l0`` following
  (:func:`jaxcdpr.platforms.rezeroed`: the exit points were surveyed wrong, the encoders
  zeroed at home, the file's ``l0`` the default: the wrong geometry's length at home);
- ``attach``: every attachment point moved likewise (platform frame), ``l0`` following;
- ``exit_l0_given``: the exit points moved, ``l0`` the true one (an ``l0`` measured
  independently; what ``benchmarks/rigid.py``'s ``exit_error_*`` runs do).

Every observer is EKF-P with ``default_params`` (no tuning), starting at the forward
kinematics of the first reading on its model. Baseline: forward kinematics on the same wrong
model (:func:`jaxcdpr.baselines.pose_kinematics_baseline`, low-passed at 15 Hz). RMS over the
whole log: position (mm), orientation (mrad), velocity (mm/s), angular velocity (mrad/s), and
the compile-and-run seconds of each observer.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.harness import write_result  # noqa: E402
from benchmarks.rigid import ROBOTS, SEED, errors, observe, simulated_log  # noqa: E402
from jaxcdpr.baselines import pose_kinematics_baseline  # noqa: E402
from jaxcdpr.platforms import rezeroed  # noqa: E402

DT = 1e-3
GEOMETRY_ERROR = 5e-3  # m, per axis, U[-e, e] on the observer's model
TRACKER = ("position", "orientation")


def model_error(robot, kind, spread=GEOMETRY_ERROR, seed=SEED):
    """The observer's wrong robot: ``kind`` ``"exit"``, ``"attach"`` or ``"exit_l0_given"``."""
    rng = np.random.default_rng(seed)
    field = "attachments" if kind == "attach" else "exit_points"
    move = jnp.asarray(rng.uniform(-spread, spread, size=np.shape(getattr(robot, field))))
    moved = dataclasses.replace(robot, **{field: getattr(robot, field) + move})
    return moved if kind == "exit_l0_given" else rezeroed(robot, moved)


def runs(kind):
    """``(label, sensors, augment)`` of one error's observers."""
    own = "attachments" if kind == "attach" else "exit-points"
    out = [("encoders", (), "none"), ("tracker", TRACKER, "none"),
           ("tracker_cable_length", TRACKER, "cable-length"),
           (f"tracker_{own}", TRACKER, own), (f"encoders_{own}", (), own)]  # fmt: skip
    if kind == "exit_l0_given":  # the independent l0 needs the offsets besides
        out = [out[2], out[3], ("tracker_exit_points_cable_length", TRACKER,
                                "cable-length,exit-points")]  # fmt: skip
    return out


def scaled(out):
    """The errors in mm, mrad, mm/s, mrad/s (and the seconds)."""
    keys = ("position_rms", "orientation_rms", "velocity_rms", "angular_velocity_rms")
    row = {k: 1e3 * out[k] for k in keys}
    for k in ("seconds", "finite"):
        if k in out:
            row[k] = out[k]
    return row


def geometry(name, duration, hold, kinds):
    robot, noise, res, sens = simulated_log(name, duration, hold)
    row = {"samples": int(res.t.shape[0])}
    for kind in kinds:
        model = model_error(robot, kind)
        base = pose_kinematics_baseline(model, res.theta_measured, DT, 15.0)
        block = {"fk": scaled(errors(model, res, base.pose, base.twist))}
        print(name, kind, "fk", json.dumps(block["fk"]), flush=True)
        for label, sensors, augment in runs(kind):
            out = scaled(observe(model, noise, res, sens, "EKF-P", sensors, augment))
            block[label] = out
            print(name, kind, label, json.dumps(out), flush=True)
        row[kind] = block
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="0.6 s logs")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "out" / "geometry.json"))
    ap.add_argument("--results", default=None,
                    help="also write the 'rigid_geometry' key of this results.json")  # fmt: skip
    ap.add_argument("--robots", default=",".join(ROBOTS), help="comma-separated robot names")
    ap.add_argument("--kinds", default="exit,attach,exit_l0_given",
                    help="comma-separated model errors: exit, attach, exit_l0_given")  # fmt: skip
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    duration, hold = (0.5, 0.1) if args.quick else (1.5, 0.5)
    result = {"command": "python benchmarks/geometry.py" + (" --quick" if args.quick else ""),
              "dt": DT, "seed": SEED, "geometry_error": GEOMETRY_ERROR,
              "units": "mm, mrad, mm/s, mrad/s"}  # fmt: skip
    t0 = time.perf_counter()
    for name in args.robots.split(","):
        result[name] = geometry(name, duration, hold, args.kinds.split(","))
    result["seconds"] = time.perf_counter() - t0
    write_result(result, args.out, args.results, "rigid_geometry")


if __name__ == "__main__":
    main()
