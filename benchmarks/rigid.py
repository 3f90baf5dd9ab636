"""Rigid platforms (issue 24): EKF-P and EKF-UK against filtered forward kinematics, and the
cost of one step against the point-mass 8-cable robot's.

Standalone, from the repository root: ``python benchmarks/rigid.py [--quick] [--out FILE]``
writes ``benchmarks/out/rigid.json``.

The logs are simulated by ``tests/test_rigid_observer.py``'s helpers (the real system in minimal
coordinates, :func:`jaxcdpr.platforms.rigid_minimal_accel`, RK4 with 4 substeps per sample,
torques held over each sample: holding tensions at a ``1 - cos`` pose reference, 5 cm and 0.1
rad at 1 Hz, plus a PD on the winch angles), encoders quantized (600 counts/rev), 2 s at
1 kHz, on the 8-cable crossed frame with a box platform and the planar 4-cable bar. Every
observer runs with ``default_params`` (no tuning), starting at the forward kinematics of the
first reading at rest. Forward kinematics (the baseline): Gauss-Newton poses of the quantized
angles, twists by backward differences low-passed at 15 Hz (first order).

Targets: velocity and angular-velocity RMS at least 5x better than forward kinematics,
orientation RMS no worse, tension relative RMS (``rms(T - T_true) / rms(T_true)``) under 2 %,
one jitted ``filter_step`` of EKF-P on the 8-cable frame within 3x the point-mass
``spatial_8cable`` one (interleaved, round robin, minimum over rounds of the median per call).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import test_rigid_observer as helpers  # noqa: E402

import jaxcdpr as cd  # noqa: E402
from jaxcdpr import platforms as pf  # noqa: E402
from jaxcdpr import rigid_observer as ro  # noqa: E402
from jaxcdpr.encoders import encoder_quantize  # noqa: E402
from jaxcdpr.formulations import cable_tensions, rigid_projection_accel  # noqa: E402
from jaxcdpr.options import options_for  # noqa: E402
from jaxcdpr.robot_files import load_robot  # noqa: E402


def _true_tensions(robot, poses, twists, taus):
    def one(pose, twist, tau):
        q, qd = pf.rigid_lift(robot, pose, twist)
        qdd = rigid_projection_accel(robot, None, q, qd, tau)
        return cable_tensions(robot, q, qd, qdd, tau)

    return jax.jit(jax.vmap(one))(poses, twists, taus)


def accuracy(name, steps):
    robot = helpers._frame8() if name == "frame8" else helpers._bar4()
    poses, twists, taus = helpers._jit_sim(robot, steps)
    ik = jax.vmap(lambda p: pf.pose_inverse_kinematics(robot, p))
    thetas = encoder_quantize(robot, ik(poses))
    t_true = np.asarray(_true_tensions(robot, poses, twists, taus))
    rows = {}
    for observer in ("EKF-P", "EKF-UK"):
        opts = options_for(observer)
        params = cd.default_params(robot, opts, helpers.DT)
        start = pf.pose_forward_kinematics(robot, thetas[0], pf.rest_pose(robot)).pose
        state = cd.filter_init(robot, opts, params, ro.rigid_state(robot, start))
        _, run = helpers._jit_run(robot, opts, params, state, thetas, taus)
        truth = jax.vmap(lambda p, w: ro.rigid_state(robot, p, w))(poses, twists)
        out = dict(robot=robot, run=run, poses=poses, twists=twists, thetas=thetas, truth=truth)
        (v, w, p, o), (v_fk, w_fk, p_fk, o_fk) = helpers._errors(out)
        t_err = np.sqrt(np.mean((np.asarray(run.tensions) - t_true) ** 2))
        rows[observer] = {
            "velocity_rms": v, "angular_velocity_rms": w, "position_rms": p,
            "orientation_rms": o,
            "fk": {"velocity_rms": v_fk, "angular_velocity_rms": w_fk, "position_rms": p_fk,
                   "orientation_rms": o_fk},
            "velocity_gain": v_fk / v, "angular_velocity_gain": w_fk / w,
            "orientation_ratio": o / o_fk,
            "tension_relative_rms": float(t_err / np.sqrt(np.mean(t_true**2))),
            "nees_per_dim": helpers._nees(out),
            "max_quaternion_norm_error": helpers._quat_norm_error(out) if robot.d == 3 else None,
            "finite": bool(np.all(np.isfinite(np.asarray(run.means)))),
        }  # fmt: skip
        print(name, observer, json.dumps(rows[observer]), flush=True)
    return rows


def step_cost(rounds, calls):
    """Median time per jitted ``filter_step`` call, rigid frame8 EKF-P vs point-mass
    ``spatial_8cable`` EKF-P, interleaved (minimum over rounds)."""
    rigid = helpers._frame8()
    point = load_robot(ROOT / "jaxcdpr" / "robots" / "spatial_8cable.toml")
    opts = options_for("EKF-P")
    setups = {}
    for key, robot in (("rigid", rigid), ("point", point)):
        params = cd.default_params(robot, opts, 1e-3)
        if robot.rigid:
            x0 = ro.rigid_state(robot, pf.rest_pose(robot))
            theta = x0[-robot.n :]
        else:
            x0 = cd.rest_state(robot, robot.home)
            theta = x0[robot.num_coordinates + robot.d :]
        state = cd.filter_init(robot, opts, params, x0)
        step = jax.jit(lambda s, th, ta, r=robot, p=params: cd.filter_step(r, opts, p, s, th, ta))
        tau = jnp.zeros((robot.n,))
        jax.block_until_ready(step(state, theta, tau))
        setups[key] = (step, state, theta, tau)
    best = {key: np.inf for key in setups}
    for _ in range(rounds):
        for key, (step, state, theta, tau) in setups.items():
            times = []
            for _ in range(calls):
                t0 = time.perf_counter()
                jax.block_until_ready(step(state, theta, tau))
                times.append(time.perf_counter() - t0)
            best[key] = min(best[key], float(np.median(times)))
    return {"rigid_step_s": best["rigid"], "point_step_s": best["point"],
            "ratio": best["rigid"] / best["point"]}  # fmt: skip


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="0.5 s logs, fewer timing rounds")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "out" / "rigid.json"))
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    steps = 500 if args.quick else 2000
    result = {"steps": steps, "dt": helpers.DT}
    for name in ("frame8", "bar4"):
        result[name] = accuracy(name, steps)
    result["step_cost"] = step_cost(3 if args.quick else 7, 100 if args.quick else 300)
    print("step cost", json.dumps(result["step_cost"]), flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print("wrote", out)


if __name__ == "__main__":
    main()
