"""Estimating the state of a real robot from a log: any robot file, chunked, with tensions.

The observer starts at rest at the forward kinematics of the first complete encoder reading,
with a covariance that covers the quantization; its default parameters follow from the robot
and the sample time (:func:`jaxcdpr.options.default_params`), so any robot file works without
hand tuning. A start the forward kinematics cannot locate (angles that fit no position) is
refused. Long logs are filtered chunk by chunk, carrying the filter state, in bounded memory.
Along the way it reports cable tensions, warns when one drops toward slack or when the
innovations become inconsistent, and stops with a clear message if the estimate diverges.
The other sensors of a log (load cells, accelerometer, tracker: :attr:`jaxcdpr.logs.Log.sensors`)
are fused when ``ObserverOptions.sensors`` names them (:func:`log_sensors`), chunk by chunk too.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Iterable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxcdpr.encoders import encoder_quantum
from jaxcdpr.filtering import READMIT_TIME, filter_init, filter_run
from jaxcdpr.hints import inconsistency_hint, remedy, residual_evidence
from jaxcdpr.kinematics import forward_kinematics_solve
from jaxcdpr.log_warnings import (
    NIS_FACTOR,
    NIS_WINDOW,
    REJECTED_HINT,
    SLACK_THRESHOLD,
    STUCK_HINT,
    EventTracker,
    blind_run,
    longest_event,
    slack_events,
    stuck_flags,
    windowed_nis,
)
from jaxcdpr.log_writers import EstimateWriter
from jaxcdpr.logs import LOG_SENSORS, Log
from jaxcdpr.measurements import SensorReadings
from jaxcdpr.model import rest_state
from jaxcdpr.options import (
    PLATFORM_SENSORS,
    ObserverOptions,
    ObserverParams,
    augmentation_names,
    default_params,
)
from jaxcdpr.platforms import pose_forward_kinematics, rest_pose
from jaxcdpr.robot import Robot
from jaxcdpr.robot_files import SensorNoise

__all__ = [
    "EstimationDivergedError",
    "StartNotLocatedError",
    "EstimationReport",
    "extra_columns",
    "log_sensors",
    "start_tolerance",
    "locate_start",
    "start_state",
    "estimate_rows",
    "estimate_log",
]

#: Steps of the forward kinematics that locate the start (from ``robot.home``).
START_ITERATIONS = 30


class EstimationDivergedError(RuntimeError):
    """The estimate or its covariance became non-finite."""


class StartNotLocatedError(ValueError):
    """The first complete encoder reading fits no end-effector position (see
    :func:`start_tolerance`): encoders not zeroed at ``home``, another robot's file, a wrong
    sign or unit, or a start the forward kinematics from ``home`` does not reach."""


class EstimationReport(NamedTuple):
    """Summary of :func:`estimate_log`.

    Attributes:
      rows: samples processed. duration: s. dt: sample time, s.
      encoders: 0-based motors whose readings were used.
      warnings: events ``{"kind": "slack" | "inconsistent", "t_start", "t_end", ...}``.
      min_tension: lowest estimated tension, N. mean_nis: mean NIS over measured steps.
      opts: the :class:`~jaxcdpr.options.ObserverOptions` used (encoders: the log's).
      params: the :class:`~jaxcdpr.options.ObserverParams` used.
      final_extra, final_extra_sd: the last estimate of the augmented entries (payload kg or
        force N, see ``opts.augment``) and its standard deviation; empty if none.
      sensors: the sensors of ``opts.sensors`` fused: those with at least one sample in the
        log (a sensor whose columns are all empty changed nothing).
    """

    rows: int
    duration: float
    dt: float
    encoders: tuple[int, ...]
    warnings: list
    min_tension: float
    mean_nis: float
    opts: ObserverOptions
    params: ObserverParams
    final_extra: list
    final_extra_sd: list
    sensors: tuple[str, ...] = ()


def log_sensors(log: Log, noise: SensorNoise | None) -> tuple[str, ...]:
    """The sensors a log carries columns of and ``noise`` (the robot file's ``[sensors]``)
    gives the noise of: what ``ObserverOptions.sensors`` fuses (canonical order)."""
    noise = SensorNoise() if noise is None else noise
    keys = {
        **{s: (k,) for s, k in LOG_SENSORS.items()},
        "orientation": ("orientation_sd", "angle_sd"),
        "gyroscope": ("gyro_sd",),
    }
    return tuple(
        s
        for s in PLATFORM_SENSORS
        if s in log.sensors and any(getattr(noise, k) is not None for k in keys[s])
    )


def log_readings(opts: ObserverOptions, log: Log) -> SensorReadings | None:
    """The chunk's readings of ``opts.sensors`` (a sensor the log lacks: missing throughout);
    ``None`` without other sensors."""
    if not opts.sensors:
        return None
    return SensorReadings(
        **{s: jnp.asarray(log.sensors[s]) for s in opts.sensors if s in log.sensors}
    )


def chunk_inputs(opts: ObserverOptions, log: Log) -> tuple:
    """A chunk's filter inputs after the state: ``(thetas, taus, sensor readings, intervals)``
    as :func:`filter_chunk` (and the smoothers' forward pass) take them."""
    return (
        jnp.asarray(log.thetas),
        jnp.asarray(log.taus),
        log_readings(opts, log),
        jnp.asarray(log.intervals()),
    )


def sensor_counts(opts: ObserverOptions, log: Log) -> tuple[np.ndarray, set]:
    """Per row, the finite components of ``opts.sensors`` (the NIS's extra degrees of
    freedom); and the sensors with at least one sample in the chunk."""
    count, sampled = np.zeros(len(log.t)), set()
    for s in opts.sensors:
        finite = np.isfinite(log.sensors[s]) if s in log.sensors else np.zeros((len(log.t), 0))
        if s == "orientation" and finite.shape[1] == 4:  # a quaternion: 3 degrees of freedom
            finite = np.repeat(np.all(finite, axis=1, keepdims=True), 3, axis=1)
        count += finite.sum(axis=1)
        if finite.any():
            sampled.add(s)
    return count, sampled


def extra_columns(robot: Robot, estimate: str = "none", motion: str = "dynamic") -> tuple[str, ...]:
    """Columns an estimate file has beyond SPEC's: ``nis``, then the augmented estimates and
    their standard deviations (``payload, sd_payload`` in kg, ``force_x .. sd_force_z`` in N,
    ``torque_bias_i`` in N m, ``dfriction_coulomb_i``, ``dfriction_viscous_i``: see
    :func:`jaxcdpr.options.augmentation_names`); ``estimate`` is an
    :attr:`ObserverOptions.augment <jaxcdpr.options.ObserverOptions>`; with ``motion =
    "inertial"`` the accelerometer biases ``accel_bias_x ..`` (m/s^2) instead."""
    names = augmentation_names(robot, estimate)
    if motion == "inertial":
        from jaxcdpr.inertial import bias_names

        names = bias_names(robot)
    return ("nis", *names, *(f"sd_{n}" for n in names))


def start_tolerance(robot: Robot, encoders: tuple[int, ...]) -> float:
    """Largest RMS cable-length residual (m) of a start located by forward kinematics.

    ``2 max_i r_i Delta_i`` over the encoders read (``Delta_i = 2 pi / N_i``, one count):
    angles of a real position, rounded to the nearest count, leave each cable length within
    ``r_i Delta_i / 2`` of the truth, so the least-squares residual stays below a quarter of
    this; a reading that fits no position (or a solve that did not converge) exceeds it.
    """
    idx = np.asarray(encoders)
    r = np.asarray(robot.winch_radius)[idx]
    return float(2.0 * np.max(r * np.asarray(encoder_quantum(robot))[idx]))


# One XLA program per chunk, the filter, and nothing beside it. Two LAPACK kernels side by side
# in one program deadlock XLA:CPU: jaxlib's LAPACK kernels split their batch over XLA's
# intra-op thread pool and block their own thread until the pieces are done, so two of them at
# once on a 2-thread pool wait for each other for ever. That happened when the tensions were a
# second computation in the same program as the filter (the SVD of the pinv Udwadia-Kalaba step
# beside an LU solve): on a loaded machine (several estimates at once) about 1 run in 10 hung
# in `PyArray_bf_getbuffer -> BlockUntilReady`, both `tf_XLAEigen` threads in
# `jax::ParallelBatchMap` (one under `lapack_dgesdd_ffi`, one under `lapack_dgetrf_ffi`).
# It stays true because (1) the tensions are now part of the filter step (`run.tensions`, read
# off the winch rows, no solve), not a program of their own; (2) the step calls no LAPACK
# kernel for up to 8 cables (`linalg.spd_solve` / `spd_inverse`: unrolled Cholesky in the
# formulations, the EKF update and the forward kinematics); the one exception, EKF-UK with
# uk_method="pinv", has one SVD per step, and the steps of a scan run one after another. Keep
# it so: add no second computation to this program, and no LAPACK call to the step.
# `filter_run` is compiled once per distinct chunk length (no padding): `iter_log` gives at most
# two lengths, the full chunks and the last one.
@functools.partial(jax.jit, static_argnames="opts")
def filter_chunk(robot, opts, params, state, thetas, taus, sensors, dts=None):
    """:func:`~jaxcdpr.filtering.filter_run` of one chunk of a log, compiled on its own (see above);
    ``dts``: each row's interval to the next (a real controller's jittered log)."""
    return filter_run(robot, opts, params, state, thetas, taus, sensors=sensors, dts=dts)


@functools.partial(jax.jit, static_argnames=("iterations", "encoders"))
def locate_pose(robot, theta, *, iterations, encoders):
    """Forward kinematics of encoder readings ``theta`` (of the motors ``encoders``):
    ``(position or pose, residual)``; a rigid platform's pose solved from rest."""
    if robot.rigid:  # the pose from rest (static): NaN marks the motors without an encoder
        full = jnp.full((robot.n,), jnp.nan, theta.dtype).at[jnp.asarray(encoders)].set(theta)
        fk = pose_forward_kinematics(robot, full, rest_pose(robot), iterations=iterations)
        return fk.pose, fk.residual
    fk = forward_kinematics_solve(robot, theta, iterations=iterations, encoders=encoders)
    return fk.position, fk.residual


def start_state(robot: Robot, start: jnp.ndarray) -> jnp.ndarray:
    """The observer's first mean, at rest at ``start`` (:func:`locate_start`): ``rest_state``
    on a point mass, :func:`jaxcdpr.rigid_state.rigid_state` on a rigid platform."""
    if robot.rigid:
        from jaxcdpr.rigid_observer import rigid_state

        return rigid_state(robot, start)
    return rest_state(robot, start)


def estimate_rows(robot: Robot, means, variances) -> tuple[np.ndarray, ...]:
    """The estimate file's columns (:func:`jaxcdpr.logs.estimate_columns`) of stacked filtered
    states ``means (T, nx)`` ``[qd; q; extra]`` and their variances ``(T, nt)``.

    Returns ``(pose, twist, theta, omega, sd_pose, sd_twist, extra, sd_extra)``: a point mass's
    position and velocity (``d`` each), a rigid platform's ``[p; quaternion]`` and ``[v; w]``
    (planar ``[x, y, phi]``, ``[vx, vy, wz]``), with the standard deviations of the tangent
    errors ``[dp; dphi]`` and of the twist (the variances' layout of
    :mod:`jaxcdpr.rigid_observer`, the same as the mean's on a point mass).
    """
    nv, nc = robot.num_velocities, robot.num_coordinates
    ps, ts = robot.pose_size, robot.twist_size
    means, sd = np.asarray(means), np.sqrt(np.asarray(variances))
    qd, q, extra = means[:, :nv], means[:, nv : nv + nc], means[:, nv + nc :]
    sqd, sq, sextra = sd[:, :nv], sd[:, nv : 2 * nv], sd[:, 2 * nv :]
    return q[:, :ps], qd[:, :ts], q[:, ps:], qd[:, ts:], sq[:, :ts], sqd[:, :ts], extra, sextra


def locate_start(robot: Robot, log: Log) -> jnp.ndarray:
    """Where the robot starts: forward kinematics of the first complete reading of ``log``
    (a chunk), checked against :func:`start_tolerance`; raises :class:`StartNotLocatedError`.
    Returns the position ``(d,)``, on a rigid platform the pose ``(pose_size,)``
    (:func:`jaxcdpr.platforms.pose_forward_kinematics` from ``rest_pose``)."""
    complete = np.flatnonzero(np.all(np.isfinite(log.thetas), axis=1))
    if complete.size == 0:
        raise EstimationDivergedError(
            "the first chunk of the log has no row where every encoder reads; cannot "
            "locate the robot to start the observer"
        )
    k = int(complete[0])
    start, residual = locate_pose(
        robot, jnp.asarray(log.thetas[k]), iterations=START_ITERATIONS, encoders=tuple(log.encoders)
    )
    residual, limit = float(residual), start_tolerance(robot, log.encoders)
    if not residual <= limit:
        what = "platform pose" if robot.rigid else "end-effector position"
        raise StartNotLocatedError(
            f"line {log.first_line + k}: the encoder angles fit no {what} "
            f"(forward kinematics from home leaves an RMS cable-length residual of "
            f"{residual * 1e3:.3g} mm, more than the encoder resolution allows, "
            f"{limit * 1e3:.3g} mm). Check that the encoders read zero at the robot file's "
            f"home, the angle signs (theta_i > 0 pays cable out) and units (rad or counts), "
            f"and that the log belongs to this robot file."
        )
    return start


def estimate_log(
    robot: Robot,
    chunks: Iterable[Log],
    *,
    opts: ObserverOptions,
    params: ObserverParams | None = None,
    writer: EstimateWriter | None = None,
    slack_threshold: float = SLACK_THRESHOLD,
    nis_window: float = NIS_WINDOW,
    nis_factor: float = NIS_FACTOR,
    merge_gap: float = 0.1,
    stuck_time: float = 0.1,
    lost_time: float = 0.5,
    progress: Callable[[int], None] | None = None,
    sensor_noise: SensorNoise | None = None,
) -> EstimationReport:
    """Filter a log chunk by chunk, writing estimates and collecting warnings.

    Besides slack and inconsistency it warns of faulty encoders: ``"rejected"`` while the
    innovation gate (``opts.gate``) discards an encoder's readings (a glitch, a burst of wrong
    counts), and ``"stuck"`` while an encoder's reading stays the same for ``stuck_time``
    seconds although the estimated angle of its winch moves by three counts or more.

    The chunks may have any lengths: the filter state is carried from one to the next, so the
    result is that of filtering the whole log at once (to rounding).

    Args:
      robot: the observer's model of the robot.
      chunks: :class:`~jaxcdpr.logs.Log` chunks, e.g. from :func:`jaxcdpr.logs.iter_log`.
      opts: the observer (:class:`~jaxcdpr.options.ObserverOptions`); its encoders are set to
        those the log carries; it fuses the log's columns of the sensors ``opts.sensors``
        names (e.g. :func:`log_sensors`; a sensor without columns: no sample).
      params: its parameters for those encoders (and sensors); default
        :func:`~jaxcdpr.options.default_params` for this robot and the log's sample time,
        with ``sensor_noise``.
      sensor_noise: the other sensors' noise, for the default ``params``.
      writer: where the estimates go (an open :class:`~jaxcdpr.log_writers.EstimateWriter` whose
        extra columns are :func:`extra_columns`); ``None`` to only summarise.
      slack_threshold: warn while an estimated tension is below this, N.
      nis_window: warn while the NIS averaged over this long (s) exceeds ``nis_factor`` times
        its degrees of freedom, the readings per row (far outside its chi-square band).
      merge_gap: warnings of one kind (and cable) closer than this (s) are one event.
      stuck_time: how long an unchanged reading of a moving winch makes a ``"stuck"`` warning, s.
      lost_time: if the gate rejects every reading for this long (s), the observer has lost
        track (it would run open loop): :class:`EstimationDivergedError`.
      progress: called with the number of rows done after each chunk.

    Raises:
      StartNotLocatedError: the first complete reading fits no position (naming its line).
      EstimationDivergedError: at the first non-finite estimate, naming its time.
    """
    slack = slack_events(robot, merge_gap)
    inconsistent = EventTracker(
        "inconsistent", merge_gap, functools.partial(inconsistency_hint, robot=robot)
    )
    last_tension = None  # the previous chunk's last estimated tensions (the hints' evidence)
    faults = []  # per encoder read: (EventTracker rejected, EventTracker stuck)
    stuck_tail = None
    blind = 0  # consecutive rows whose readings were all rejected
    rows, nis_sum, nis_count, min_tension = 0, 0.0, 0, math.inf
    state = None
    nis_tail = obs_tail = dof_tail = None
    fused = set()
    for log in chunks:
        if not len(log.t):
            continue
        if state is None:
            dt = log.dt
            enc = tuple(log.encoders)
            opts = dataclasses.replace(opts, encoders=enc)
            if params is None:
                params = default_params(robot, opts, dt, sensor_noise=sensor_noise)
            state = filter_init(robot, opts, params, start_state(robot, locate_start(robot, log)))
            t_first = float(log.t[0])
            window = max(1, int(round(nis_window / dt)))
            nis_tail, obs_tail, dof_tail = np.zeros(0), np.zeros(0), np.zeros(0)
            faults = [
                (
                    EventTracker(
                        "rejected", merge_gap, encoder=i + 1, hint=REJECTED_HINT.format(i + 1)
                    ),
                    EventTracker("stuck", merge_gap, encoder=i + 1, hint=STUCK_HINT.format(i + 1)),
                )
                for i in enc
            ]
            stuck_rows = max(2, int(round(stuck_time / dt)))
            quantum = np.asarray(encoder_quantum(robot))[list(enc)]
            stuck_tail = (np.zeros((0, len(enc))), np.zeros((0, len(enc))))
        state, run = filter_chunk(
            robot,
            opts,
            params,
            state,
            *chunk_inputs(opts, log),
        )
        extra_dof, sampled = sensor_counts(opts, log)
        fused |= sampled
        means, variances = np.asarray(run.means), np.asarray(run.variances)
        tensions, nis = np.asarray(run.tensions), np.asarray(run.nis)
        check_finite(opts, log, means, variances)
        columns = estimate_rows(robot, means, variances)
        angles, extra, sd_extra = columns[2][:, list(enc)], columns[-2], columns[-1]
        if writer is not None:
            writer.write(log.t, *columns[:4], tensions, *columns[4:6], nis, extra, sd_extra)
        for i in range(robot.n):
            slack[i].feed(log.t, tensions[:, i] < slack_threshold, tensions[:, i])
        used = np.asarray(run.used) > 0  # the encoders, then the other sensors' components
        read = np.any(np.isfinite(log.thetas), axis=1) | (extra_dof > 0)
        blind, lost = blind_run(
            read, used.any(axis=1), blind, max(1, int(math.ceil(lost_time / dt - 1e-9)))
        )
        if lost is not None:
            raise EstimationDivergedError(
                f"the {opts.name} observer lost track at t = {log.t[lost]:.6g} s (line "
                f"{log.first_line + lost} of the log): the innovation gate rejected every "
                f"reading for {lost_time:g} s. Check the torque units and signs and the "
                f"robot file, or widen the gate (--gate)."
            )
        stuck, stuck_tail = stuck_flags(log.thetas, angles, stuck_tail, stuck_rows, 3.0 * quantum)
        for j, (rejected, frozen) in enumerate(faults):
            reading = log.thetas[:, j]
            rejected.feed(
                log.t,
                np.isfinite(reading) & ~used[:, j],
                reading - angles[:, j],
                worst=lambda v: max(v, key=abs),
            )
            frozen.feed(log.t, stuck[:, j], reading)
        # encoders rejected for lost_time in spite of the re-admissions: with fewer than d
        # left the encoders no longer locate the robot, and the estimate would drift
        lost_enc = [
            enc[j] + 1
            for j, (rejected, _) in enumerate(faults)
            if longest_event(rejected) >= lost_time
        ]
        if lost_enc and len(enc) - len(lost_enc) < robot.twist_size:
            raise EstimationDivergedError(
                f"the {opts.name} observer lost encoders {lost_enc}: the innovation gate "
                f"rejected their readings for {lost_time:g} s or more although re-admitted "
                f"every {READMIT_TIME:g} s, and the others cannot locate the robot; the "
                f"estimate would drift. {remedy(opts)}"
            )
        observed = np.all(np.isfinite(log.thetas), axis=1).astype(float)
        nis_all = np.concatenate([nis_tail, nis])
        obs_all = np.concatenate([obs_tail, observed])
        dof_all = np.concatenate([dof_tail, len(enc) + extra_dof])
        win = windowed_nis(nis_all, obs_all, dof_all, window, nis_factor)
        mean_nis, flag = win.mean[len(nis_tail) :], win.flag[len(nis_tail) :]
        evidence = residual_evidence(robot, opts, params, log, nis, means, tensions, last_tension)
        inconsistent.feed(log.t, flag, mean_nis, worst=np.max, evidence=evidence)
        last_tension = tensions[-1]
        keep = len(nis_all) - (window - 1)
        nis_tail, obs_tail, dof_tail = nis_all[keep:], obs_all[keep:], dof_all[keep:]
        nis_sum += float(np.sum(nis * observed))
        nis_count += int(np.sum(observed))
        min_tension = min(min_tension, float(tensions.min()))
        rows += len(log.t)
        t_last = float(log.t[-1])
        if progress is not None:
            progress(rows)
    if state is None:
        raise ValueError("estimate_log: the log has no samples")
    events = [e for tracker in slack for e in tracker.close()] + inconsistent.close()
    events += [e for pair in faults for tracker in pair for e in tracker.close()]
    for e in events:  # an encoder re-admitted after READMIT_TIME: the model or its sensors
        if e["kind"] == "rejected" and e["t_end"] - e["t_start"] >= READMIT_TIME - 1.5 * dt:
            e["hint"] = f"re-admitted after {READMIT_TIME:g} s of rejections: {remedy(opts)}"
    events.sort(key=lambda e: e["t_start"])
    return EstimationReport(
        rows,
        t_last - t_first,
        dt,
        enc,
        events,
        min_tension,
        nis_sum / max(nis_count, 1),
        opts,
        params,
        extra[-1].tolist(),
        sd_extra[-1].tolist(),
        tuple(s for s in opts.sensors if s in fused),
    )


def check_finite(opts, log: Log, means, variances, offset: int = 0) -> None:
    """Raise :class:`EstimationDivergedError` naming the log's time and line where the estimate
    (``means``, ``variances`` of the rows from ``offset``) first became non-finite."""
    bad = ~(np.all(np.isfinite(means), axis=1) & np.all(np.isfinite(variances), axis=1))
    if bad.any():
        k = int(np.argmax(bad))
        raise EstimationDivergedError(
            f"the {opts.name} estimate became non-finite at t = {log.t[offset + k]:.6g} s (line "
            f"{log.first_line + offset + k} of the log). Check the torque units and signs "
            f"(tau_i > 0 pays cable out), the robot file (radii, inertias, exit points), and try "
            f"a larger Q (--params) or a shorter sample time."
        )
