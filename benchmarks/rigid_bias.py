"""Why ``planar_4cable_bar`` missed the 0.3 mm target of ``exit_error_pose_cable_length``
(``docs/rigid-observers.md``, "Measured"): the wrench bias that wrong exit points put in the
observer's model, and the runs with and without ``force`` estimated beside the offsets.

Standalone, from the repository root: ``python benchmarks/rigid_bias.py [--out FILE]
[--results benchmarks/results.json] [--robots A,B]`` writes ``benchmarks/out/rigid_bias.json``
(and, with ``--results``, that file's ``"rigid_bias"`` key, its other keys unchanged).

The logs and the wrong model are :mod:`benchmarks.rigid`'s (seed 11, 5 mm exit-point errors,
``l0`` the true one). Per robot:

- ``accel_error``: RMS over the log of the model's acceleration at the true state under the
  log's torques minus the truth's (minimal coordinates,
  :func:`jaxcdpr.platforms.rigid_minimal_accel`; m/s^2 per linear axis, rad/s^2 per angular
  one), the same over the last 0.4 s (the hold) as a mean, and the RMS of the model's length
  error (model minus true length at the true pose) about its value at home, mm per cable;
- the EKF-P runs (defaults) ``pose_cable_length`` and ``encoders_cable_length`` (the
  benchmark's rows) and ``pose_force_cable_length`` / ``encoders_force_cable_length``
  (``augment="force,cable-length"``): position (mm), velocity (mm/s), angular velocity
  (mrad/s), RMS over the log.

The default changes tried against this bias are in the docs' table, run on these functions
with the defaults patched; the rigid ``cable-length`` default kept
(:func:`jaxcdpr.rigid_defaults.cable_length_process_noise`, ``cable_length_walk``) is in the
runs here.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.harness import write_result  # noqa: E402
from benchmarks.rigid import (  # noqa: E402
    EXIT_POINT_ERROR,
    ROBOTS,
    SEED,
    observe,
    perturbed,
    simulated_log,
)
from jaxcdpr import platforms as pf  # noqa: E402

TRACKER = ("position", "orientation")
HOLD_ROWS = 400


def model_bias(robot, model, res):
    """The wrong model's acceleration and length errors along the true motion."""
    k, t, d = robot.pose_size, robot.twist_size, robot.d

    def accel(r):
        return np.asarray(
            jax.vmap(lambda q, qd, tau: pf.rigid_minimal_accel(r, q[:k], qd[:t], tau))(
                res.q, res.qd, res.tau
            )
        )

    da = accel(model) - accel(robot)

    def lengths(r):
        return np.asarray(jax.vmap(lambda q: pf.cable_geometry(r, q[:k])[0])(res.q))

    e = lengths(model) - lengths(robot)
    moved = e - e[:1]
    rms = np.sqrt(np.mean(da**2, axis=0))
    return {
        "linear_rms": rms[:d].tolist(),
        "angular_rms": rms[d:].tolist(),
        "hold_mean": da[-HOLD_ROWS:].mean(axis=0).tolist(),
        "length_error_about_home_mm": (1e3 * np.sqrt(np.mean(moved**2, axis=0))).tolist(),
    }


def bias_row(name, duration, hold):
    robot, noise, res, sens = simulated_log(name, duration, hold)
    model = perturbed(robot, EXIT_POINT_ERROR, SEED)
    row = {"accel_error": model_bias(robot, model, res)}
    print(name, "accel_error", json.dumps(row["accel_error"]), flush=True)
    for label, sensors, augment in (
        ("pose_cable_length", TRACKER, "cable-length"),
        ("encoders_cable_length", (), "cable-length"),
        ("pose_force_cable_length", TRACKER, "force,cable-length"),
        ("encoders_force_cable_length", (), "force,cable-length"),
    ):
        out = observe(model, noise, res, sens, "EKF-P", sensors, augment)
        row[label] = {
            "position_mm": 1e3 * out["position_rms"],
            "velocity_mm_s": 1e3 * out["velocity_rms"],
            "angular_velocity_mrad_s": 1e3 * out["angular_velocity_rms"],
        }
        print(name, label, json.dumps(row[label]), flush=True)
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "out" / "rigid_bias.json"))
    ap.add_argument("--results", default=None,
                    help="also write the 'rigid_bias' key of this results.json")  # fmt: skip
    ap.add_argument("--robots", default=",".join(ROBOTS), help="comma-separated robot names")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    result = {"command": "python benchmarks/rigid_bias.py", "seed": SEED,
              "exit_point_error": EXIT_POINT_ERROR}  # fmt: skip
    t0 = time.perf_counter()
    for name in args.robots.split(","):
        result[name] = bias_row(name, 1.5, 0.5)
    result["seconds"] = time.perf_counter() - t0
    write_result(result, args.out, args.results, "rigid_bias")


if __name__ == "__main__":
    main()
