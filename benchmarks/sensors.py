"""More sensors: what load cells, an accelerometer and a position tracker bring, and what they cost.

Standalone, from the repository root: ``python benchmarks/sensors.py [--quick] [--out FILE]``
writes ``benchmarks/out/sensors.json``.

Every log is simulated here (the projection model as the "real system", SPEC section 2) and
held out: nothing is tuned on it, every observer is EKF-P with ``default_params`` (the sensors'
noise from the :class:`~jaxcdpr.robot_files.SensorNoise` below). The readings follow SPEC section 3:
load cells and accelerometer at ``t_k`` under ``tau_{k-1}`` (``tau_0`` on the first row), every
sample; the tracker at 100 Hz (NaN on the other rows); seeded Gaussian noise (seed 1).

- ``table``: the paper robot on the tuning study's validation motion (``PAPER_START ->
  VALIDATION_END``, 2 s at 1 kHz), observer model = the real robot. Velocity, position and
  tension RMS (over samples and axes/cables) for encoders alone, + load cells (0.2 N),
  + accelerometer (0.05 m/s^2), + tracker (100 Hz, 0.5 mm), all together; filtered and
  smoothed (fixed-interval RTS).
- ``targets`` (issue 15):
  ``tracker``: exit points of the observer's model moved by up to 5 mm per axis
  (:func:`jaxcdpr.sweeps.perturb_geometry`, ``l0`` re-zeroed at ``home``), seeds 0-3: position
  RMS with a tracker under 0.2 mm? (plain, and with ``augment="cable-length"``: a state for
  each cable's length offset, what a calibration error mostly is)
  ``accelerometer``: the clean case: velocity RMS at most 0.5x encoders alone?
  ``cost``: ``filter_run`` per step with every sensor against encoders only, interleaved
  (round robin, the minimum of the repeats), jitted, float64: at most 2x?
  ``friction``: winch friction in the real system (Coulomb 0.12 N m, 15 % of the ~0.8 N m
  holding torques, and 0.005 N m s/rad viscous, as ``benchmarks/friction.py``), unknown to the
  observer; load cells with ``augment="torque-bias"``: tension RMS under
  0.3 N and velocity RMS within 1.5x of the friction-free case? (computed only when
  ``"torque-bias"`` is in ``jaxcdpr.options.AUGMENTATIONS``; the same without augmentation
  is reported either way).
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

from jaxcdpr.filtering import filter_init, filter_run
from jaxcdpr.formulations import cable_tensions, projection_accel
from jaxcdpr.measurements import SENSORS, SensorReadings
from jaxcdpr.model import rest_state, split_estimate
from jaxcdpr.motion import plan_motion
from jaxcdpr.options import AUGMENTATIONS, ObserverOptions, default_params
from jaxcdpr.paper import VALIDATION_END
from jaxcdpr.robot import PAPER_START, paper_robot
from jaxcdpr.robot_files import SensorNoise
from jaxcdpr.simulation import simulate
from jaxcdpr.smoothing import smoother_run
from jaxcdpr.sweeps import perturb_geometry

DT, DURATION = 1e-3, 2.0
NOISE = SensorNoise(tension_sd=(0.2,) * 4, acceleration_sd=(0.05,) * 3, position_sd=(5e-4,) * 3)
TRACKER_EVERY = 10  # 100 Hz at 1 kHz
# Winch friction of the real system, as benchmarks/friction.py (issue 18): Coulomb 15 % of the
# ~0.8 N m the planner's tension distribution holds on the paper robot, a little viscous.
COULOMB, VISCOUS = 0.12, 0.005  # N m, N m s/rad
OUT = Path(__file__).parent / "out" / "sensors.json"
ROWS = (
    ("encoders alone", ()),
    ("+ load cells 0.2 N", ("tension",)),
    ("+ accelerometer 0.05 m/s^2", ("acceleration",)),
    ("+ tracker 100 Hz 0.5 mm", ("position",)),
    ("all together", SENSORS),
)

_filter = jax.jit(filter_run, static_argnums=1)
_smoother = jax.jit(smoother_run, static_argnums=1)
_simulate = jax.jit(simulate, static_argnames=("dt",))


def log(msg: str) -> None:
    """Progress on stderr."""
    print(msg, file=sys.stderr, flush=True)


def readings(robot, truth, seed: int = 1) -> SensorReadings:
    """Every sensor's readings of a simulated run (SPEC section 3), seeded noise."""
    d, T = robot.d, truth.q.shape[0]
    tau_prev = jnp.concatenate([truth.tau[:1], truth.tau[:-1]])
    qdd = jax.vmap(lambda q, qd, t: projection_accel(robot, None, q, qd, t))(
        truth.q, truth.qd, tau_prev
    )
    tensions = jax.vmap(lambda q, qd, a, t: cable_tensions(robot, q, qd, a, t))(
        truth.q, truth.qd, qdd, tau_prev
    )
    rng = np.random.default_rng(seed)
    tension = np.asarray(tensions) + np.asarray(NOISE.tension_sd) * rng.standard_normal(
        (T, robot.n)
    )
    acc = np.asarray(qdd[:, :d] - robot.gravity)
    acc = acc + np.asarray(NOISE.acceleration_sd) * rng.standard_normal((T, d))
    pos = np.asarray(truth.q[:, :d]) + np.asarray(NOISE.position_sd) * rng.standard_normal((T, d))
    pos[np.arange(T) % TRACKER_EVERY != 0] = np.nan
    return SensorReadings(tension, acc, pos)


def _only(r: SensorReadings, sensors) -> SensorReadings:
    return SensorReadings(*(getattr(r, s) if s in sensors else None for s in SENSORS))


def _rms(a, b) -> float:
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


def errors(model, means, tensions, truth) -> dict:
    """RMS over samples and axes (cables): velocity m/s, position m, tension N."""
    qd, q, a = split_estimate(model, means)
    d = model.d
    return {
        "velocity": _rms(qd[:, :d], truth.qd[:, :d]),
        "position": _rms(q[:, :d], truth.q[:, :d]),
        "tension": _rms(tensions, truth.tensions),
    }


def observe(model, truth, read, sensors, *, augment="none", smooth=False) -> dict:
    """EKF-P with ``default_params`` on ``model`` over one log: filtered (and smoothed) errors."""
    opts = ObserverOptions(formulation="penalty", augment=augment, sensors=sensors)
    params = default_params(model, opts, DT, sensor_noise=NOISE)
    state = filter_init(model, opts, params, rest_state(model, truth.q[0, : model.d]))
    args = (model, opts, params, state, truth.theta_measured, truth.tau)
    only = _only(read, sensors)
    _, run = _filter(*args, sensors=only)
    out = {"filtered": errors(model, run.means, run.tensions, truth)}
    if smooth:
        sm = _smoother(*args, sensors=only)
        out["smoothed"] = errors(model, sm.means, sm.tensions, truth)
    return out


def _fmt(e: dict) -> str:
    return (f"v {e['velocity'] * 1e3:.3f} mm/s, p {e['position'] * 1e3:.4f} mm, "
            f"T {e['tension']:.3f} N")  # fmt: skip


def table(robot, truth, read) -> list[dict]:
    """The README table: every sensor set on the clean held-out log, filtered and smoothed."""
    rows = []
    for name, sensors in ROWS:
        row = {"sensors": name, **observe(robot, truth, read, sensors, smooth=True)}
        log(f"table {name}: filtered {_fmt(row['filtered'])}; smoothed {_fmt(row['smoothed'])}")
        rows.append(row)
    return rows


def tracker_target(robot, truth, read, seeds) -> dict:
    """Position RMS with and without the tracker under a 5 mm exit-point calibration error."""
    cases = (("encoders", (), "none"), ("tracker", ("position",), "none"),
             ("all_sensors", SENSORS, "none"), ("encoders_cable_length", (), "cable-length"),
             ("tracker_cable_length", ("position",), "cable-length"))  # fmt: skip
    out = {"spread_m": 5e-3, "seeds": list(seeds), **{key: [] for key, _, _ in cases}}
    for seed in seeds:
        bad = perturb_geometry(robot, jax.random.PRNGKey(seed), 5e-3, perturb="exit-points")
        for key, sensors, augment in cases:
            err = observe(bad, truth, read, sensors, augment=augment)["filtered"]["position"]
            out[key].append(err)
        log(f"tracker seed {seed}: position RMS (mm) " + ", ".join(
            f"{key} {out[key][-1] * 1e3:.3f}" for key, _, _ in cases))  # fmt: skip
    out["median_tracker_m"] = float(np.median(out["tracker"]))
    out["target_m"] = 2e-4
    # The target with the observer that has a state for the calibration error.
    out["met"] = bool(max(out["tracker_cable_length"]) < 2e-4)
    out["met_without_augmentation"] = bool(max(out["tracker"]) < 2e-4)
    return out


def accelerometer_target(robot, truth, read) -> dict:
    """Velocity RMS with an accelerometer against encoders alone, clean case (and with the
    external-force augmentation, which gives the accelerometer an unmodelled force to see)."""
    enc = observe(robot, truth, read, ())["filtered"]["velocity"]
    acc = observe(robot, truth, read, ("acceleration",))["filtered"]["velocity"]
    force_enc = observe(robot, truth, read, (), augment="force")["filtered"]["velocity"]
    force = observe(robot, truth, read, ("acceleration",), augment="force")["filtered"]["velocity"]
    out = {"encoders": enc, "accelerometer": acc, "ratio": acc / enc, "target_ratio": 0.5,
           "met": bool(acc / enc <= 0.5), "force_encoders": force_enc,
           "force_accelerometer": force, "force_ratio": force / enc}  # fmt: skip
    log(f"accelerometer: velocity RMS {enc * 1e3:.3f} -> {acc * 1e3:.3f} mm/s "
        f"(ratio {acc / enc:.2f}); with augment='force' {force_enc * 1e3:.3f} -> "
        f"{force * 1e3:.3f} mm/s")  # fmt: skip
    return out


def cost_target(robot, truth, read, repeats: int) -> dict:
    """``filter_run`` per step, every sensor vs encoders only, interleaved, min of repeats."""
    T = truth.tau.shape[0]
    fns = {}
    variants = [("encoders", ()), ("all_sensors", SENSORS)] + [(s, (s,)) for s in SENSORS]
    for key, sensors in variants:
        opts = ObserverOptions(sensors=sensors)
        params = default_params(robot, opts, DT, sensor_noise=NOISE)
        state = filter_init(robot, opts, params, rest_state(robot, truth.q[0, : robot.d]))
        args = (robot, opts, params, state, truth.theta_measured, truth.tau)
        only = _only(read, sensors)
        fns[key] = lambda args=args, only=only: _filter(*args, sensors=only)
    times = {k: [] for k in fns}
    for fn in fns.values():
        jax.block_until_ready(fn())
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            times[k].append(time.perf_counter() - t0)
    out = {k: {"min_us": min(v) / T * 1e6, "median_us": float(np.median(v)) / T * 1e6}
           for k, v in times.items()}  # fmt: skip
    out["ratio"] = out["all_sensors"]["min_us"] / out["encoders"]["min_us"]
    out["target_ratio"] = 2.0
    out["met"] = bool(out["ratio"] <= 2.0)
    out["steps"], out["repeats"] = T, repeats
    log(
        "cost per step: "
        + ", ".join(f"{k} {out[k]['min_us']:.2f} us" for k, _ in variants)
        + f" (every sensor x{out['ratio']:.2f})"
    )
    return out


def friction_target(robot, plan, clean: dict) -> dict:
    """Load cells under unmodelled winch friction (15 % of the holding torques)."""
    real = dataclasses.replace(robot, friction_coulomb=jnp.full((robot.n,), COULOMB),
                               friction_viscous=jnp.full((robot.n,), VISCOUS))  # fmt: skip
    truth = _simulate(real, plan, dt=DT)
    read = readings(real, truth)
    out = {"coulomb_Nm": COULOMB, "viscous_Nm_s": VISCOUS, "friction_free_encoders": clean}
    for key, sensors, augment in (("encoders", (), "none"), ("load_cells", ("tension",), "none")):
        out[key] = observe(robot, truth, read, sensors, augment=augment)["filtered"]
        log(f"friction {key}: {_fmt(out[key])}")
    if "torque-bias" in AUGMENTATIONS:
        for key, sensors in (
            ("torque_bias_encoders", ()),
            ("torque_bias_load_cells", ("tension",)),
        ):
            out[key] = observe(robot, truth, read, sensors, augment="torque-bias")["filtered"]
            log(f"friction {key}: {_fmt(out[key])}")
        best = out["torque_bias_load_cells"]
        out["met"] = bool(best["tension"] < 0.3 and best["velocity"] <= 1.5 * clean["velocity"])
    else:
        out["met"] = None
        out["note"] = "'torque-bias' is not in options.AUGMENTATIONS on this branch: not computed"
        log("friction: " + out["note"])
    out["targets"] = {"tension_N": 0.3, "velocity_over_friction_free": 1.5}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="1 s logs, 2 seeds, 5 repeats")
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # a script: float64 (the library never sets it)
    t0 = time.perf_counter()
    duration = 1.0 if args.quick else DURATION
    repeats = 5 if args.quick else args.repeats
    seeds = range(2) if args.quick else range(4)
    robot = paper_robot()
    start = jnp.asarray(PAPER_START)
    end = start + (jnp.asarray(VALIDATION_END) - start) * duration / DURATION
    plan = plan_motion(robot, start, end, duration, DT)
    truth = _simulate(robot, plan, dt=DT)
    read = readings(robot, truth)
    result = {"machine": f"{jax.devices()[0].platform}, jax {jax.__version__}", "dt": DT,
              "duration": duration, "observer": "EKF-P, default_params",
              "noise": {"tension_sd_N": 0.2, "acceleration_sd_m_s2": 0.05,
                        "position_sd_m": 5e-4, "tracker_hz": 1.0 / (TRACKER_EVERY * DT)},
              "units": "RMS over samples and axes (cables): m/s, m, N"}  # fmt: skip
    result["table"] = table(robot, truth, read)
    result["targets"] = {
        "tracker": tracker_target(robot, truth, read, seeds),
        "accelerometer": accelerometer_target(robot, truth, read),
        "cost": cost_target(robot, truth, read, repeats),
        "friction": friction_target(robot, plan, result["table"][0]["filtered"]),
    }
    result["seconds"] = time.perf_counter() - t0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    log(f"wrote {args.out} ({result['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
