"""The encoders' dwell (``quantization="dwell"``) against white quantization on motions not
used in choosing it, with and without an inertia error of the model, and on the paper scenario.

Standalone, from the repository root: ``python benchmarks/dwell.py [--robots A,B]
[--out FILE] [--results benchmarks/results.json]`` writes ``benchmarks/out/dwell.json`` (and,
with ``--results``, that file's ``"dwell"`` key, its other keys unchanged).

Rigid robots: the "other motion" of ``docs/rigid-observers.md`` (spatial: home to ``(1.05,
1.04, 0.93)`` turning 10 degrees about ``(2, -1, 1)``; planar: to ``(1.06, 0.92)`` turning 9
degrees; 1.5 s and 0.5 s of hold), simulated as :mod:`benchmarks.rigid` does (the encoders
only: no noise draw); EKF-P with ``default_params`` from the forward kinematics of the first
reading; the model nominal, with its mass, winch inertias and inertia tensor 10 % high and the
weight nominal (``scale_masses(..., keep_weight=True)``: "inertia+10%"), or with the weight
10 % high too (an unmodelled payload: "weight+10%"). Point mass: the paper scenario (SPEC
section 2, ``jaxcdpr.paper``), EKF-P with its parameters, nominal and the same 10 % error.
RMS over the whole log; the forward kinematics' RMS for the gains.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # benchmarks.rigid, run as a script

import jaxcdpr as cd  # noqa: E402
from benchmarks import rigid as br  # noqa: E402
from benchmarks.harness import write_result  # noqa: E402
from jaxcdpr import paper  # noqa: E402
from jaxcdpr import platforms as pf  # noqa: E402
from jaxcdpr import rigid_observer as ro  # noqa: E402
from jaxcdpr.baselines import pose_kinematics_baseline  # noqa: E402
from jaxcdpr.motion import plan_motion  # noqa: E402
from jaxcdpr.options import options_for  # noqa: E402
from jaxcdpr.robot import paper_robot, scale_masses  # noqa: E402
from jaxcdpr.robot_files import load_robot, load_sensor_noise  # noqa: E402
from jaxcdpr.simulation import simulate  # noqa: E402

DT = 1e-3
MISMATCH = 1.1
QUANTIZATIONS = ("white", "dwell")


def other_motion(name):
    robot = load_robot(name)
    if robot.d == 3:
        plan = plan_motion(robot, None, jnp.asarray([1.05, 1.04, 0.93]), 1.5, DT,
                           axis=[2.0, -1.0, 1.0], angle=np.radians(10.0), hold=0.5)  # fmt: skip
    else:
        plan = plan_motion(robot, None, jnp.asarray([1.06, 0.92]), 1.5, DT,
                           angle=np.radians(9.0), hold=0.5)  # fmt: skip
    res = jax.jit(lambda r, p: simulate(r, p, DT))(robot, plan)
    return robot, load_sensor_noise(name), res


def mismatched(robot, scale, keep_weight=True):
    model = scale_masses(robot, scale, scale, keep_weight=keep_weight)
    if robot.rigid:
        model = dataclasses.replace(model, inertia=robot.inertia * scale)
    return model


def rigid_row(name):
    robot, noise, res = other_motion(name)
    base = pose_kinematics_baseline(robot, res.theta_measured, DT, 15.0)
    fk = br.errors(robot, res, base.pose, base.twist)
    row = {"fk": fk}
    cases = (("nominal", 1.0, True), ("inertia+10%", MISMATCH, True),
             ("weight+10%", MISMATCH, False))  # fmt: skip
    for label, scale, keep_weight in cases:
        model = mismatched(robot, scale, keep_weight)
        for q in QUANTIZATIONS:
            opts = options_for("EKF-P", quantization=q)
            params = cd.default_params(model, opts, DT, sensor_noise=noise)
            fk0 = pf.pose_forward_kinematics(model, res.theta_measured[0], pf.rest_pose(model))
            state = cd.filter_init(model, opts, params, ro.rigid_state(model, fk0.pose))
            run = br._run(model, opts, params, state, res.theta_measured, res.tau, None)[1]
            nv, k = model.num_velocities, model.pose_size
            out = br.errors(model, res, run.means[:, nv : nv + k], run.means[:, : model.twist_size])
            out["velocity_gain"] = fk["velocity_rms"] / out["velocity_rms"]
            out["angular_velocity_gain"] = fk["angular_velocity_rms"] / out["angular_velocity_rms"]
            row[f"{label} {q}"] = out
            print(name, label, q, json.dumps(out), flush=True)
    return row


def paper_row():
    robot, config = paper_robot(), paper.StudyConfig()
    truth = paper.simulate_paper_motion(robot, config)
    p, pd = np.asarray(truth.q[:, :3]), np.asarray(truth.qd[:, :3])
    row = {}
    for scale in (1.0, MISMATCH):
        model = mismatched(robot, scale)
        observers = {}
        for q in QUANTIZATIONS:
            opts = options_for("EKF-P", quantization=q)
            observers[q] = (opts, paper.scenario_params(model, opts, config.dt))
        for key, est in paper.run_estimators(model, truth, config, observers=observers).items():
            rms = lambda a, b: np.sqrt(np.mean((np.asarray(a) - b) ** 2, axis=0)).tolist()  # noqa: E731
            out = {"position_rms_xyz": rms(est.p, p), "velocity_rms_xyz": rms(est.pd, pd)}
            row[f"{'nominal' if scale == 1.0 else 'inertia+10%'} {key}"] = out
            print("paper", scale, key, json.dumps(out), flush=True)
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", default=",".join(br.ROBOTS), help="comma-separated rigid robots")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "out" / "dwell.json"))
    ap.add_argument("--results", default=None, help="also write the 'dwell' key of this file")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    result = {"command": "python benchmarks/dwell.py", "dt": DT}
    for name in args.robots.split(","):
        result[name] = rigid_row(name)
    result["paper"] = paper_row()
    write_result(result, args.out, args.results, "dwell")


if __name__ == "__main__":
    main()
