"""A sensor never hurts, and the accelerometer can drive the motion model (issue 28).

Standalone, from the repository root: ``python benchmarks/inertial.py [--quick] [--out FILE]``
writes ``benchmarks/out/inertial.json``. Runs on any checkout (``PYTHONPATH=/path/to/other``
gives the "before" numbers; rows of ``--motion inertial`` need this branch and are skipped
where ``ObserverOptions`` has no ``motion``).

The logs are simulated by ``benchmarks/sensors.py``'s recipe (the projection model as the
real system, readings at ``t_k`` under ``tau_{k-1}``, seed 1, accelerometer 0.05 m/s^2, load
cells 0.2 N) on the paper robot's held-out validation motion (``PAPER_START ->
VALIDATION_END``, 2 s at 1 kHz): a clean log, and one with winch friction unknown to the
observer's robot file (Coulomb 0.12 N m, about 15 % of the holding torque, viscous 0.005 N m
s/rad). Every observer is EKF-P with ``default_params`` and the innovation gate of
``jaxcdpr estimate`` (5 sd), started at rest at the true start. Reported: velocity RMS of the
norm (m/s), position RMS of the worst axis (m), the longest run of rejected readings of any
encoder (s), and the targets of the issue.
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

sys.path.insert(0, str(Path(__file__).parent))
import sensors as S  # noqa: E402  (the sensor benchmark's simulated readings)

from jaxcdpr.filtering import filter_init  # noqa: E402
from jaxcdpr.model import rest_state  # noqa: E402
from jaxcdpr.motion import plan_motion  # noqa: E402
from jaxcdpr.options import ObserverOptions, default_params  # noqa: E402
from jaxcdpr.paper import VALIDATION_END  # noqa: E402
from jaxcdpr.robot import PAPER_START, paper_robot  # noqa: E402

OUT = Path(__file__).parent / "out" / "inertial.json"
GATE = 5.0
HAS_MOTION = "motion" in ObserverOptions.__dataclass_fields__
ROWS = (  # name, sensors, augment, motion
    ("encoders alone", (), "none", "dynamic"),
    ("encoders + accelerometer", ("acceleration",), "none", "dynamic"),
    ("encoders + load cells", ("tension",), "none", "dynamic"),
    ("encoders + accelerometer, --estimate torque-bias", ("acceleration",), "torque-bias",
     "dynamic"),
    ("encoders + accelerometer, --motion inertial", ("acceleration",), "none", "inertial"),
)  # fmt: skip


def log(msg: str) -> None:
    """Progress on stderr."""
    print(msg, file=sys.stderr, flush=True)


def _longest_run(rejected: np.ndarray, dt: float) -> float:
    longest = 0
    for column in rejected.T:
        run = 0
        for r in column:
            run = run + 1 if r else 0
            longest = max(longest, run)
    return longest * dt


def observe(robot, truth, read, sensors, augment, motion) -> dict:
    """One observer over one log: velocity RMS (norm), worst-axis position RMS, longest
    rejection."""
    extra = {"motion": motion} if HAS_MOTION else {}
    opts = ObserverOptions(sensors=sensors, augment=augment, gate=GATE, **extra)
    params = default_params(robot, opts, S.DT, sensor_noise=S.NOISE)
    state = filter_init(robot, opts, params, rest_state(robot, truth.q[0, : robot.d]))
    _, run = S._filter(robot, opts, params, state, truth.theta_measured, truth.tau,
                       sensors=S._only(read, sensors))  # fmt: skip
    d, k = robot.d, robot.num_coordinates
    means = np.asarray(run.means)
    v = np.linalg.norm(means[:, :d] - np.asarray(truth.qd[:, :d]), axis=1)
    p = np.sqrt(np.mean((means[:, k : k + d] - np.asarray(truth.q[:, :d])) ** 2, axis=0))
    finite = np.isfinite(means).all()
    rejected = np.asarray(truth.theta_measured)[:, : robot.n] * 0 == 0  # readings present
    rejected = rejected & (np.asarray(run.used)[:, : robot.n] < 0.5)
    return {"velocity": float(np.sqrt(np.mean(v**2))) if finite else float("nan"),
            "position": float(p.max()) if finite else float("nan"),
            "longest_rejection_s": _longest_run(rejected, S.DT)}  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="1 s logs")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # a script: float64 (the library never sets it)
    t0 = time.perf_counter()
    duration = 1.0 if args.quick else S.DURATION
    robot = paper_robot()
    start = jnp.asarray(PAPER_START)
    end = start + (jnp.asarray(VALIDATION_END) - start) * duration / S.DURATION
    plan = plan_motion(robot, start, end, duration, S.DT)
    real = dataclasses.replace(robot, friction_coulomb=jnp.full((robot.n,), S.COULOMB),
                               friction_viscous=jnp.full((robot.n,), S.VISCOUS))  # fmt: skip
    result = {"machine": f"{jax.devices()[0].platform}, jax {jax.__version__}", "dt": S.DT,
              "duration": duration, "gate": GATE, "inertial_available": HAS_MOTION,
              "units": "velocity RMS of the norm, m/s; position RMS, worst axis, m"}  # fmt: skip
    for key, system in (("friction", real), ("clean", robot)):
        truth = S._simulate(system, plan, dt=S.DT)
        read = S.readings(system, truth)
        rows = []
        for name, sensors, augment, motion in ROWS:
            if motion != "dynamic" and not HAS_MOTION:
                continue
            row = {"log": key, "observer": name,
                   **observe(robot, truth, read, sensors, augment, motion)}  # fmt: skip
            log(f"{key} {name}: v {row['velocity']:.3e} m/s, p {row['position']:.3e} m, "
                f"longest rejection {row['longest_rejection_s']:.3f} s")  # fmt: skip
            rows.append(row)
        result[key] = rows
    enc_c = result["clean"][0]
    targets = {}
    for key in ("friction", "clean"):
        enc = result[key][0]
        for row in result[key][1:3]:
            for m in ("velocity", "position"):
                ratio = row[m] / enc[m]
                targets[f"{key}: {row['observer']} / encoders alone, {m}"] = {
                    "ratio": ratio, "target": 1.1, "met": bool(ratio <= 1.1)}  # fmt: skip
    if HAS_MOTION:
        inertial_f, inertial_c = result["friction"][-1], result["clean"][-1]
        ratio = inertial_f["velocity"] / enc_c["velocity"]
        targets["friction: inertial / friction-free encoders alone, velocity"] = {
            "ratio": ratio, "target": 1.3, "met": bool(ratio <= 1.3)}  # fmt: skip
        ratio = inertial_c["velocity"] / enc_c["velocity"]
        targets["clean: inertial / encoders alone, velocity"] = {
            "ratio": ratio, "target": 0.6, "met": bool(ratio <= 0.6)}  # fmt: skip
    result["targets"] = targets
    for name, t in targets.items():
        met = "met" if t["met"] else "NOT met"
        log(f"target {name}: {t['ratio']:.2f} (<= {t['target']}: {met})")
    result["seconds"] = time.perf_counter() - t0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    log(f"wrote {args.out} ({result['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
