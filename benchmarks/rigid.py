"""Rigid platforms (issue 24): EKF-P and EKF-UK against filtered forward kinematics, with and
without a pose tracker, and the cost of one step against the point-mass 8-cable robot's.

Standalone, from the repository root: ``python benchmarks/rigid.py [--quick] [--out FILE]
[--results benchmarks/results.json]`` writes ``benchmarks/out/rigid.json`` (and, with
``--results``, that file's ``"rigid"`` key, its other keys unchanged); ``--only step-cost``
times only the step, merged into the result already there.

The logs come from the library alone: the shipped robots (``spatial_8cable_rigid``, crossed;
``spatial_8cable_suspended_rigid``; ``planar_4cable_bar``), a rest-to-rest motion planned by
:func:`jaxcdpr.motion.plan_motion` (spatial: the centre of mass from home to ``(1.08, 0.95,
1.1)`` turning 15 degrees about ``(1, 1, 2)``; planar: to ``(1.1, 1.05)`` turning 15 degrees;
1.5 s and 0.5 s of hold), the real system of :func:`jaxcdpr.simulation.simulate` (minimal
coordinates, RK4 with 10 substeps, the PD on the quantized angles) at 1 kHz, 600 counts/rev,
the sensors of :func:`jaxcdpr.simulation.measure_sensors` with the robot file's noise (seed 11,
held out: the tests use others), the tracker at 100 Hz. Every observer runs with
``default_params`` (no tuning), starting at the forward kinematics of the first reading.
Baseline: :func:`jaxcdpr.baselines.pose_kinematics_baseline` (Gauss-Newton poses, backward
differences low-passed at 15 Hz). RMS over the whole log.

The observers' encoders have the rigid default ``quantization="dwell"``
(:func:`jaxcdpr.options.encoder_noise`); ``EKF-P white`` and ``EKF-P+pose white`` are the same
runs with ``"white"`` (every reading's error independent, ``R = Delta^2 / 12``), side by side.

Targets: velocity and angular-velocity RMS at least 5x better than forward kinematics,
orientation RMS no worse, tension relative RMS (``rms(T - T_true) / rms(T_true)``) under 2 %;
with the pose tracker under 5 mm exit-point errors and ``--estimate cable-length``, position
RMS under 0.3 mm (the runs under those errors also without the augmentation and without the
tracker, for comparison); one jitted ``filter_step`` of EKF-P on the 8-cable frame within
3x the point-mass ``spatial_8cable`` one (interleaved, round robin, minimum over rounds of the
median per call).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]

import jaxcdpr as cd  # noqa: E402
from benchmarks.harness import write_result  # noqa: E402
from jaxcdpr import platforms as pf  # noqa: E402
from jaxcdpr import rigid_observer as ro  # noqa: E402
from jaxcdpr.baselines import pose_kinematics_baseline  # noqa: E402
from jaxcdpr.formulations import PENALTY, Formulation  # noqa: E402
from jaxcdpr.measurements import SensorReadings  # noqa: E402
from jaxcdpr.motion import plan_motion  # noqa: E402
from jaxcdpr.options import ObserverOptions, options_for  # noqa: E402
from jaxcdpr.robot_files import load_robot, load_sensor_noise  # noqa: E402
from jaxcdpr.simulation import measure_sensors, simulate  # noqa: E402

DT = 1e-3
SEED = 11
ROBOTS = ("spatial_8cable_rigid", "spatial_8cable_suspended_rigid", "planar_4cable_bar")
EXIT_POINT_ERROR = 5e-3  # m, per axis, U[-e, e] on the observer's model
TRACKER_HZ = 100.0


def simulated_log(name, duration, hold):
    """The robot, its sensor noise, the simulation and the sensors' readings."""
    robot = load_robot(name)
    noise = load_sensor_noise(name)
    if robot.d == 3:
        plan = plan_motion(robot, None, jnp.asarray([1.08, 0.95, 1.1]), duration, DT,
                           axis=[1.0, 1.0, 2.0], angle=np.radians(15.0), hold=hold)  # fmt: skip
    else:
        plan = plan_motion(robot, None, jnp.asarray([1.1, 1.05]), duration, DT,
                           angle=np.radians(15.0), hold=hold)  # fmt: skip
    res = jax.jit(lambda r, p: simulate(r, p, DT))(robot, plan)
    key = jax.random.PRNGKey(SEED)
    sens = measure_sensors(key, res, noise, DT, position_rate=TRACKER_HZ)
    return robot, noise, res, sens


def perturbed(robot, spread, seed):
    """The robot with every exit point moved by ``U[-spread, spread]`` m per axis."""
    rng = np.random.default_rng(seed)
    move = rng.uniform(-spread, spread, size=np.shape(robot.exit_points))
    return dataclasses.replace(robot, exit_points=robot.exit_points + jnp.asarray(move))


_run = jax.jit(
    lambda robot, opts, params, state, thetas, taus, sensors: cd.filter_run(
        robot, opts, params, state, thetas, taus, sensors=sensors
    ),
    static_argnums=(1,),
)


def rms(a):
    return float(np.sqrt(np.mean(np.square(np.asarray(a)))))


def errors(robot, res, pose, twist):
    """RMS errors against the simulated truth: velocity (m/s), angular velocity (rad/s),
    position (m), orientation (rad)."""
    k, t, d = robot.pose_size, robot.twist_size, robot.d
    e = jax.vmap(lambda a, b: pf.pose_error(robot, a, b))(res.q[:, :k], pose)
    ev = np.asarray(twist) - np.asarray(res.qd[:, :t])
    return {"velocity_rms": rms(ev[:, :d]), "angular_velocity_rms": rms(ev[:, d:]),
            "position_rms": rms(e[:, :d]), "orientation_rms": rms(e[:, d:])}  # fmt: skip


def observe(model, noise, res, sens, observer, sensors, augment="none", quantization=None):
    """One observer on the log (``model``: the observer's robot): its errors, the tension
    relative RMS, the largest quaternion norm error, the seconds it took (compile included)."""
    opts = options_for(observer, sensors=sensors, augment=augment, quantization=quantization)
    params = cd.default_params(model, opts, DT, sensor_noise=noise)
    start = pf.pose_forward_kinematics(model, res.theta_measured[0], pf.rest_pose(model)).pose
    state = cd.filter_init(model, opts, params, ro.rigid_state(model, start))
    readings = SensorReadings(**{s: sens[s] for s in sensors}) if sensors else None
    t0 = time.perf_counter()
    run = _run(model, opts, params, state, res.theta_measured, res.tau, readings)[1]
    jax.block_until_ready(run.means)
    seconds = time.perf_counter() - t0
    nv, k = model.num_velocities, model.pose_size
    out = errors(model, res, run.means[:, nv : nv + k], run.means[:, : model.twist_size])
    true = np.asarray(res.tensions)
    out["tension_relative_rms"] = rms(np.asarray(run.tensions) - true) / rms(true)
    if model.d == 3:
        norm = np.linalg.norm(np.asarray(run.means[:, nv + 3 : nv + 7]), axis=-1)
        out["max_quaternion_norm_error"] = float(np.max(np.abs(norm - 1.0)))
    out["finite"] = bool(np.all(np.isfinite(np.asarray(run.means))))
    out["seconds"] = seconds
    return out


def accuracy(name, duration, hold):
    robot, noise, res, sens = simulated_log(name, duration, hold)
    base = pose_kinematics_baseline(robot, res.theta_measured, DT, 15.0)
    fk = errors(robot, res, base.pose, base.twist)
    row = {"fk": fk, "samples": int(res.t.shape[0]), "min_true_tension": float(
        np.min(np.asarray(res.tensions)))}  # fmt: skip
    pose_tracker = ("position", "orientation")
    for label, observer, sensors, quantization in (
        ("EKF-P", "EKF-P", (), None), ("EKF-UK", "EKF-UK", (), None),
        ("EKF-P+pose", "EKF-P", pose_tracker, None),
        ("EKF-P white", "EKF-P", (), "white"), ("EKF-P+pose white", "EKF-P", pose_tracker, "white"),
    ):  # fmt: skip
        out = observe(robot, noise, res, sens, observer, sensors, quantization=quantization)
        out["velocity_gain"] = fk["velocity_rms"] / out["velocity_rms"]
        out["angular_velocity_gain"] = fk["angular_velocity_rms"] / out["angular_velocity_rms"]
        out["orientation_ratio"] = out["orientation_rms"] / fk["orientation_rms"]
        row[label] = out
        print(name, label, json.dumps(out), flush=True)
    # 5 mm exit-point errors on the observer's model (the log unchanged)
    model = perturbed(robot, EXIT_POINT_ERROR, SEED)
    for label, sensors, augment in (
        ("exit_error_encoders", (), "none"),
        ("exit_error_pose", pose_tracker, "none"),
        ("exit_error_pose_cable_length", pose_tracker, "cable-length"),
        ("exit_error_encoders_cable_length", (), "cable-length"),
    ):
        out = observe(model, noise, res, sens, "EKF-P", sensors, augment)
        row[label] = out
        print(name, label, json.dumps(out), flush=True)
    return row


def step_cost(rounds, calls):
    """Time per jitted ``filter_step`` call, rigid ``spatial_8cable_rigid`` EKF-P vs
    point-mass ``spatial_8cable`` EKF-P, ``calls`` back to back (as a stream runs them) in
    each of ``rounds`` interleaved rounds: ``ratio`` the median over rounds of each round's
    ratio of medians (``round_ratios``; ``*_step_s`` the minimum over
    rounds of the median per call, ``ratio_of_minimums`` theirs); beside them the
    rigid step with ``F`` by one ``jax.jacfwd`` of the whole prediction (the penalty
    accelerations as a :class:`~jaxcdpr.formulations.Formulation` without an analytic
    Jacobian: the rigid observer before its analytic one), in the same rounds."""
    opts = options_for("EKF-P")
    jacfwd = ObserverOptions(formulation=Formulation("penalty (jacfwd)", PENALTY.accel))
    setups = {}
    for key, name, options in (
        ("rigid", "spatial_8cable_rigid", opts),
        ("rigid_jacfwd", "spatial_8cable_rigid", jacfwd),
        ("point", "spatial_8cable", opts),
    ):
        robot = load_robot(name)
        params = cd.default_params(robot, opts, DT)
        if robot.rigid:
            x0 = ro.rigid_state(robot, pf.rest_pose(robot))
            theta = x0[-robot.n :]
        else:
            x0 = cd.rest_state(robot, robot.home)
            theta = x0[robot.num_coordinates + robot.d :]
        state = cd.filter_init(robot, options, params, x0)
        step = jax.jit(
            lambda s, th, ta, r=robot, o=options, p=params: cd.filter_step(r, o, p, s, th, ta)
        )
        tau = jnp.zeros((robot.n,))
        jax.block_until_ready(step(state, theta, tau))
        setups[key] = (step, state, theta, tau)
    medians = {key: [] for key in setups}
    for _ in range(rounds):  # each step called back to back as a stream would; rounds interleaved
        for key, (step, state, theta, tau) in setups.items():
            times = []
            for _ in range(calls):
                t0 = time.perf_counter()
                jax.block_until_ready(step(state, theta, tau))
                times.append(time.perf_counter() - t0)
            medians[key].append(float(np.median(times)))
    m = {key: np.asarray(v) for key, v in medians.items()}
    best = {key: float(v.min()) for key, v in m.items()}
    ratio = float(np.median(m["rigid"] / m["point"]))
    jacfwd_ratio = float(np.median(m["rigid_jacfwd"] / m["point"]))
    return {"rigid_step_s": best["rigid"], "point_step_s": best["point"],
            "ratio": ratio, "ratio_of_minimums": best["rigid"] / best["point"],
            "round_ratios": (m["rigid"] / m["point"]).tolist(),
            "rigid_jacfwd_step_s": best["rigid_jacfwd"], "jacfwd_ratio": jacfwd_ratio,
            "analytic_speedup": float(np.median(m["rigid_jacfwd"] / m["rigid"])),
            "load_average": os.getloadavg()[0]}  # fmt: skip


def step_cost_only(args):
    """``--only step-cost``: the step cost alone, merged into the existing result (the ``"rigid"``
    key of ``--results``, else ``--out``), its other keys unchanged."""
    source = Path(args.results) if args.results else Path(args.out)
    whole = json.loads(source.read_text()) if source.exists() else {}
    result = whole.get("rigid", {}) if args.results else whole
    result["step_cost"] = step_cost(3 if args.quick else 11, 100 if args.quick else 300)
    result["step_cost"]["command"] = "python benchmarks/rigid.py --only step-cost" + (
        " --quick" if args.quick else ""
    )
    print("step cost", json.dumps(result["step_cost"]), flush=True)
    if "targets" in result:
        cost = result["step_cost"]["ratio"]
        result["targets"]["step_cost_ratio<=3"] = [cost, cost <= 3]
    write_result(result, args.out, args.results, "rigid")


def targets(result):
    """Each issue target, per robot: the measured value and whether it is met."""
    out = {}
    for name in ROBOTS:
        row = result[name]
        best = row["EKF-P"]
        out[name] = {
            "velocity_gain>=5": [best["velocity_gain"], best["velocity_gain"] >= 5],
            "angular_velocity_gain>=5": [best["angular_velocity_gain"],
                                         best["angular_velocity_gain"] >= 5],
            "orientation_ratio<=1": [best["orientation_ratio"], best["orientation_ratio"] <= 1],
            "tension_relative_rms<0.02": [best["tension_relative_rms"],
                                          best["tension_relative_rms"] < 0.02],
            "pose_tracker_exit_error_cable_length_position_rms<3e-4": [
                row["exit_error_pose_cable_length"]["position_rms"],
                row["exit_error_pose_cable_length"]["position_rms"] < 3e-4],
        }  # fmt: skip
    cost = result["step_cost"]["ratio"]
    out["step_cost_ratio<=3"] = [cost, cost <= 3]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="0.6 s logs, fewer timing rounds")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "out" / "rigid.json"))
    ap.add_argument("--results", default=None,
                    help="also write the 'rigid' key of this results.json")  # fmt: skip
    ap.add_argument("--robots", default=",".join(ROBOTS), help="comma-separated robot names")
    ap.add_argument("--only", choices=("step-cost",), default=None,
                    help="run only this part, merged into the existing result")  # fmt: skip
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    if args.only == "step-cost":
        step_cost_only(args)
        return
    duration, hold = (0.5, 0.1) if args.quick else (1.5, 0.5)
    result = {"command": "python benchmarks/rigid.py" + (" --quick" if args.quick else ""),
              "dt": DT, "seed": SEED, "tracker_hz": TRACKER_HZ,
              "exit_point_error": EXIT_POINT_ERROR}  # fmt: skip
    t0 = time.perf_counter()
    for name in args.robots.split(","):
        result[name] = accuracy(name, duration, hold)
    result["step_cost"] = step_cost(3 if args.quick else 11, 100 if args.quick else 300)
    print("step cost", json.dumps(result["step_cost"]), flush=True)
    if all(name in result for name in ROBOTS):
        result["targets"] = targets(result)
    result["seconds"] = time.perf_counter() - t0
    write_result(result, args.out, args.results, "rigid")


if __name__ == "__main__":
    main()
