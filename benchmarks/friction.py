"""Winch friction the torques do not say: what each observer makes of it (issue 18's table).

Standalone: ``python benchmarks/friction.py [--out DIR]`` writes ``DIR/friction.json``
(default ``benchmarks/out``) and prints a Markdown table.

The "real system" is the paper robot with winch friction unknown to the planner and to the
observers' robot file: Coulomb ``COULOMB`` N m (15 % of the ~0.8 N m the planner's tension
distribution holds) and viscous ``VISCOUS`` N m s/rad on every winch. Two logs are simulated,
encoders and torques only, at 1 kHz: a held-out motion (``PAPER_START -> VALIDATION_END``,
2 s; every figure of the table is on it) and two training logs for ``identify``: a 3-leg log
(rest to rest through ``PAPER_START + (0.15, 0, 0.1)`` and ``+ (0.15, 0.15, 0)`` m and back,
2 s: every cable pays out and reels in) and the paper's straight line (``PAPER_START ->
PAPER_END``, 2 s). Observers: EKF-P with the defaults derived from the robot
(``default_params``), started at rest at ``PAPER_START``, on the friction-free file, with
each augmentation; the same plain observer with the friction-free log (reference); and the
plain observer on the robot that :func:`jaxcdpr.identify` fitted to each training log
(``what=("friction",)``, likelihood of the innovations, its default held-out tail).

Columns: velocity RMS over the three axes (m/s), its gain over filtered forward kinematics (the
paper's 15 Hz baseline, same log), tension RMS against the true tensions (N), mean NIS (4
encoders: 4 when consistent).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxcdpr.baselines import forward_kinematics_baseline
from jaxcdpr.filtering import run_from_rest
from jaxcdpr.identification import identify
from jaxcdpr.motion import plan_motion
from jaxcdpr.options import default_params, options_for
from jaxcdpr.paper import VALIDATION_END
from jaxcdpr.robot import PAPER_END, PAPER_START, paper_robot
from jaxcdpr.simulation import check_taut, simulate

COULOMB, VISCOUS = 0.12, 0.005  # N m, N m s/rad
DT, DURATION = 1e-3, 2.0
OUT = Path(__file__).parent / "out"
AUGMENTS = ("none", "force", "payload", "torque-bias", "friction", "payload,friction")


def with_friction(robot, coulomb=COULOMB, viscous=VISCOUS):
    """``robot`` with the same Coulomb and viscous friction on every winch."""
    n = robot.n
    return dataclasses.replace(robot, friction_coulomb=jnp.full(n, coulomb),
                               friction_viscous=jnp.full(n, viscous))  # fmt: skip


def simulate_log(robot, end=None, plan=None):
    """The "real system" ``robot`` along the planned (friction-free) motion to ``end``."""
    plan = plan_motion(paper_robot(), PAPER_START, end, DURATION, DT) if plan is None else plan
    log = jax.jit(simulate, static_argnames="dt")(robot, plan, dt=DT)
    check_taut(log)
    return log


def score(model, log, augment="none"):
    """Velocity RMS, its gain over filtered FK, tension RMS and mean NIS of EKF-P on ``log``."""
    opts = options_for("EKF-P", augment=augment)
    params = default_params(model, opts, DT)
    run = jax.jit(lambda p: run_from_rest(model, opts, p, jnp.asarray(PAPER_START),
                                          log.theta_measured, log.tau))(params)  # fmt: skip
    v_true = np.asarray(log.qd[:, :3])
    v_rms = float(np.sqrt(np.mean((np.asarray(run.means[:, :3]) - v_true) ** 2)))
    fk = forward_kinematics_baseline(model, log.theta_measured, DT, p_init=jnp.asarray(PAPER_START))
    fk_rms = float(np.sqrt(np.mean((np.asarray(fk.pd) - v_true) ** 2)))
    t_rms = float(np.sqrt(np.mean((np.asarray(run.tensions) - np.asarray(log.tensions)) ** 2)))
    k = 2 * model.num_coordinates
    return {"velocity_rms": v_rms, "gain_over_fk": fk_rms / v_rms, "tension_rms": t_rms,
            "mean_nis": float(np.mean(run.nis)),
            "final_augmented": np.asarray(run.means[-1, k:]).round(4).tolist()}  # fmt: skip


def legs(robot, offsets, duration):
    """Rest-to-rest legs through ``PAPER_START + offsets`` in ``duration`` s, one plan."""
    points = [np.asarray(PAPER_START) + np.asarray(o) for o in offsets]
    leg = duration / (len(points) - 1)
    plans = [plan_motion(robot, a, b, leg, DT) for a, b in zip(points, points[1:], strict=False)]
    plan = jax.tree.map(lambda *xs: jnp.concatenate([xs[0]] + [x[1:] for x in xs[1:]]), *plans)
    t = jnp.arange(plan.tau.shape[0]) * DT
    return plan._replace(trajectory=plan.trajectory._replace(t=t))


def identified_robot(robot, log):
    """The robot :func:`jaxcdpr.identify` fits (friction) to ``log``, and the seconds taken."""
    start = time.perf_counter()
    result = identify(robot, log.theta_measured, log.tau, DT, what=("friction",))
    return result, time.perf_counter() - start


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=OUT, help="folder for friction.json")
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    start = time.perf_counter()
    nominal = paper_robot()
    true = with_friction(nominal)
    held_out = simulate_log(true, VALIDATION_END)
    rows = {"same log without friction": score(nominal, simulate_log(nominal, VALIDATION_END))}
    for augment in AUGMENTS:
        label = "plain EKF-P" if augment == "none" else f"--estimate {augment}"
        rows[f"with friction, {label}"] = score(nominal, held_out, augment)
    rows["with friction, true friction in the model"] = score(true, held_out)
    three_legs = legs(nominal, ((0, 0, 0), (0.15, 0, 0.1), (0.15, 0.15, 0), (0, 0, 0)), DURATION)
    for name, log in (("3-leg log", simulate_log(true, plan=three_legs)),
                      ("straight line", simulate_log(true, PAPER_END))):  # fmt: skip
        fitted, seconds = identified_robot(nominal, log)
        row = score(fitted.robot, held_out)
        row["identify_seconds"] = seconds
        row["identified"] = {k: round(v.after, 4) for k, v in fitted.parameters.items()}
        rows[f"with friction, after identify ({name})"] = row
    out = {"coulomb": COULOMB, "viscous": VISCOUS, "dt": DT, "duration": DURATION,
           "rows": rows, "seconds": time.perf_counter() - start}  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "friction.json").write_text(json.dumps(out, indent=2) + "\n")
    print("| observer (encoders + torques) | velocity RMS (m/s) | gain over filtered FK | "
          "tension RMS (N) | mean NIS |\n| --- | --- | --- | --- | --- |")  # fmt: skip
    for name, r in rows.items():
        print(f"| {name} | {r['velocity_rms']:.2e} | {r['gain_over_fk']:.1f}x | "
              f"{r['tension_rms']:.3f} | {r['mean_nis']:.2f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
