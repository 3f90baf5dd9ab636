"""Plausibility of a log's units, checked before an observer runs (NumPy only, no compilation).

A log in the wrong units passes every format check and then misleads the observer quietly
(torques in mN m give tensions of kN, angles in degrees a motion the cables cannot make). Two
checks catch units that are off by orders of magnitude:

- **torques**: at the first complete reading, the cable tensions ``T_i = -tau_i / r_i`` (SPEC
  section 1, static equilibrium, winch inertia and friction neglected) at the position that
  forward kinematics gives must exert a net force on the end-effector of the order of its
  weight (``0.1 .. 10 x m |g|``, i.e. an acceleration under ``9 g``), pointing against gravity.
  Pretension cancels in the net force, so redundant robots are judged as fairly as others.
- **angles**: every sampled reading of the first chunk must fit an end-effector position (RMS
  cable-length residual of forward kinematics under :func:`angle_tolerance`). Possible only when
  more encoders than dimensions are read; otherwise every reading fits and the check is skipped.

A failed check raises :class:`PlausibilityError` (a :class:`jaxcdpr.logs.LogFileError`, exit
status 2 on the command line) naming the file, the line and the likely cause.
"""

from __future__ import annotations

import numpy as np

from jaxcdpr.logs import Log, LogFileError
from jaxcdpr.robot import Robot
from jaxcdpr.robot_files import RobotFileError

__all__ = [
    "PlausibilityError",
    "check_log",
    "check_torques",
    "check_angles",
    "angle_tolerance",
    "require_winch_inertias",
    "fk_position",
]

#: The net cable force at the first reading, in units of the weight, must lie in this band.
FORCE_RATIO_BAND = (0.1, 10.0)
#: Readings sampled per chunk by :func:`check_angles`.
ANGLE_SAMPLES = 64
_OVERRIDE = " (--no-plausibility-check runs it anyway)"


class PlausibilityError(LogFileError):
    """A log whose numbers are valid but implausible for the robot (wrong units or signs)."""


def require_winch_inertias(robot: Robot, source: str) -> None:
    """Refuse a robot with a zero winch inertia for the observers.

    Both observers integrate the winch rows of ``M qdd = f - J^T lambda`` (penalty: ``M^{-1}``;
    Udwadia-Kalaba: ``M^{-1/2}``), so ``Jm_i = 0`` divides by zero at the first step. Massless
    winches are served by :func:`jaxcdpr.formulations.udwadia_kalaba_phohomsiri_accel` and by
    the simulator (``jaxcdpr simulate``), not by an observer.

    Raises:
      RobotFileError: naming the file, the cables and why.
    """
    jm = np.asarray(robot.motor_inertia, dtype=float)
    zero = [i + 1 for i in np.flatnonzero(~(jm > 0))]
    if zero:
        raise RobotFileError(
            f"{source}: motor_inertia: the observers need a positive winch inertia (kg m^2) on "
            f"every cable, got 0 on cable(s) {zero}: both EKF-P and EKF-UK divide by the "
            f"winch inertias. Massless winches are served only by the simulator (jaxcdpr "
            f"simulate) and udwadia_kalaba_phohomsiri_accel; give the observer the motor's "
            f"rotor inertia (its data sheet), however small.",
            source,
            "motor_inertia",
        )


def fk_position(robot: Robot, theta, encoders, iterations: int = 30):
    """Least-squares position of angles ``theta`` of cables ``encoders`` (Gauss-Newton from
    ``robot.home``) and its RMS cable-length residual, m. A rigid platform: its pose
    (:func:`jaxcdpr.platforms.pose_forward_kinematics` from the rest pose) and residual."""
    if robot.rigid:  # the cables end at the attachments (static)
        import jax.numpy as jnp

        from jaxcdpr.estimation import locate_pose

        pose, res = locate_pose(
            robot,
            jnp.asarray(theta, robot.home.dtype),
            iterations=iterations,
            encoders=tuple(int(i) for i in encoders),
        )
        return np.asarray(pose), float(res)
    idx = np.asarray(encoders, dtype=int)
    a = np.asarray(robot.exit_points, dtype=float)[idx]
    lengths = np.asarray(robot.l0, dtype=float)[idx] + np.asarray(robot.winch_radius)[idx] * theta
    p = np.asarray(robot.home, dtype=float).copy()
    reach = 0.25 * float(np.max(np.linalg.norm(a - p, axis=1)))  # largest step: no runaway
    for _ in range(iterations):
        diff = p - a
        dist = np.maximum(np.linalg.norm(diff, axis=1), 1e-12)
        res = dist - lengths
        jac = diff / dist[:, None]
        step = np.linalg.lstsq(jac, -res, rcond=None)[0]
        step *= min(1.0, reach / max(float(np.linalg.norm(step)), 1e-300))
        p = p + step
        if np.linalg.norm(step) < 1e-12:
            break
    res = np.linalg.norm(p - a, axis=1) - lengths
    return p, float(np.sqrt(np.mean(res**2)))


def angle_tolerance(robot: Robot, encoders) -> float:
    """RMS residual (m) above which a reading in motion fits no position: ``20 x`` the start
    tolerance of :func:`jaxcdpr.estimation.start_tolerance` (``2 max r_i Delta_i``) and at least
    1 cm, loose enough for cable stretch and modelling error, far below a unit error."""
    idx = np.asarray(encoders, dtype=int)
    quantum = 2.0 * np.pi / np.asarray(robot.counts_per_rev, dtype=float)[idx]
    start = 2.0 * float(np.max(np.asarray(robot.winch_radius, dtype=float)[idx] * quantum))
    return max(20.0 * start, 0.01)


def _first_complete(log: Log) -> int | None:
    complete = np.flatnonzero(np.all(np.isfinite(log.thetas), axis=1))
    return None if complete.size == 0 else int(complete[0])


def check_torques(robot: Robot, log: Log, src: str) -> None:
    """Refuse torques whose net cable force at the first complete reading is far from the
    weight (see the module docstring). Skipped for a robot without gravity."""
    weight = float(robot.mass) * np.asarray(robot.gravity, dtype=float)
    weight = weight + np.asarray(robot.external_force, dtype=float)
    k = _first_complete(log)
    if k is None or np.linalg.norm(weight) < 1e-9:
        return
    p, _ = fk_position(robot, log.thetas[k], log.encoders)
    rows = log.taus[k : k + 10]  # a few rows' mean: the torque noise averages out
    tension = -np.mean(rows, axis=0) / np.asarray(robot.winch_radius, dtype=float)
    if robot.rigid:  # the cables' directions at the pose, from the attachments (static)
        import jax

        from jaxcdpr.platforms import cable_geometry

        u = np.asarray(jax.jit(cable_geometry)(robot, p)[1], dtype=float)
    else:
        a = np.asarray(robot.exit_points, dtype=float)
        u = (a - p) / np.linalg.norm(a - p, axis=1)[:, None]
    force = tension @ u
    ratio = float(np.linalg.norm(force) / np.linalg.norm(weight))
    line = log.first_line + k
    what = (
        f"{src}: line {line}: the torques (as tensions -tau_i / r_i at the position forward "
        f"kinematics gives) exert a net force of {np.linalg.norm(force):.3g} N on the "
        f"end-effector, {ratio:.3g} times its weight ({np.linalg.norm(weight):.3g} N); a "
        f"robot near rest needs about 1x"
    )
    low, high = FORCE_RATIO_BAND
    if ratio > high or ratio < low:
        if 300 <= ratio <= 3000:
            cause = "the torques look like mN m (divide by 1000: the log must be in N m)"
        elif 3e-4 <= ratio <= 3e-3:
            cause = "the torques look like kN m (multiply by 1000: the log must be in N m)"
        else:
            cause = (
                "expected tau_i in N m at the winch shaft: check the units and a gearbox "
                "ratio (motor-side torques), and that the log belongs to this robot"
            )
        raise PlausibilityError(f"{what}. Likely cause: {cause}{_OVERRIDE}.")
    if float(force @ -weight) < 0:
        raise PlausibilityError(
            f"{what}, but along gravity. Likely cause: flipped torque signs (SPEC: tau_i > 0 "
            f"pays cable out, so a cable holding the mass has tau_i = -r_i T_i < 0){_OVERRIDE}."
        )


def check_angles(robot: Robot, log: Log, src: str) -> None:
    """Refuse angles that fit no end-effector position (sampled rows of ``log``, see the
    module docstring), naming the likely unit. Skipped when no more encoders read than the
    degrees of freedom (``d``; a rigid platform's ``twist_size``)."""
    if len(log.encoders) <= robot.twist_size:
        return
    complete = np.flatnonzero(np.all(np.isfinite(log.thetas), axis=1))
    if complete.size == 0:
        return
    excursion = np.linalg.norm(log.thetas[complete] - log.thetas[complete[0]], axis=1)
    picks = np.unique(
        np.concatenate(
            [
                complete[
                    np.linspace(0, complete.size - 1, min(ANGLE_SAMPLES, complete.size)).astype(int)
                ],
                complete[[int(np.argmax(excursion))]],
            ]
        )
    )
    limit = angle_tolerance(robot, log.encoders)
    worst, worst_k = -1.0, int(picks[0])
    for k in picks:
        _, residual = fk_position(robot, log.thetas[k], log.encoders)
        if not residual <= worst:  # NaN-safe: a failed solve counts as the worst
            worst, worst_k = residual, int(k)
    if worst <= limit:
        return
    theta = log.thetas[worst_k]
    quantum = 2.0 * np.pi / np.asarray(robot.counts_per_rev, dtype=float)[list(log.encoders)]
    guesses = [
        (
            "the angles look like degrees (the log must be in radians, or counts as count_i)",
            theta * np.pi / 180.0,
        ),
        (
            "the angles look like encoder counts (name those columns count_i, not theta_i)",
            theta * quantum,
        ),
        ("the angles look like revolutions (the log must be in radians)", theta * 2.0 * np.pi),
        ("flipped angle signs (SPEC: theta_i grows as cable is paid out)", -theta),
    ]
    cause = (
        "check that the encoders read zero at the robot file's home, the angle signs "
        "(theta_i > 0 pays cable out) and units (rad), and that the log belongs to this "
        "robot file"
    )
    for text, converted in guesses:
        if fk_position(robot, converted, log.encoders)[1] <= limit:
            cause = text
            break
    raise PlausibilityError(
        f"{src}: line {log.first_line + worst_k}: the encoder angles fit no end-effector "
        f"position (forward kinematics leaves an RMS cable-length residual of {worst:.3g} m, "
        f"more than {limit:.3g} m). Likely cause: {cause}{_OVERRIDE}."
    )


def check_log(robot: Robot, log: Log, src: str) -> None:
    """Both checks on a (first) chunk of a log; raises :class:`PlausibilityError`."""
    check_angles(robot, log, src)
    check_torques(robot, log, src)
