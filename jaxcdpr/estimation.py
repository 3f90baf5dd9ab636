"""Estimating the state of a real robot from a log: any robot file, chunked, with tensions.

The observer starts at rest at the forward kinematics of the first complete encoder reading,
with a covariance that covers the quantization; its default parameters follow from the robot
and the sample time (:func:`jaxcdpr.options.default_params`), so any robot file works without
hand tuning. A start the forward kinematics cannot locate (angles that fit no position) is
refused. Long logs are filtered chunk by chunk, carrying the filter state, in bounded memory.
Along the way it reports cable tensions, warns when one drops toward slack or when the
innovations become inconsistent, and stops with a clear message if the estimate diverges.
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

from jaxcdpr.filtering import filter_init, filter_run
from jaxcdpr.kinematics import forward_kinematics_solve
from jaxcdpr.logs import EstimateWriter, Log
from jaxcdpr.model import rest_state, split_estimate
from jaxcdpr.options import ObserverOptions, ObserverParams, default_params
from jaxcdpr.robot import Robot
from jaxcdpr.sensors import encoder_quantum

__all__ = [
    "EstimationDivergedError",
    "StartNotLocatedError",
    "EstimationReport",
    "extra_columns",
    "start_tolerance",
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


def extra_columns(robot: Robot, estimate: str = "none") -> tuple[str, ...]:
    """Columns an estimate file has beyond SPEC's: ``nis``, then the augmented estimates and
    their standard deviations (``payload, sd_payload`` in kg or ``force_x .. sd_force_z`` in N);
    ``estimate`` is an :attr:`ObserverOptions.augment <jaxcdpr.options.ObserverOptions>`."""
    if estimate == "payload":
        names = ("payload",)
    elif estimate == "force":
        names = tuple(f"force_{a}" for a in ("x", "y", "z")[: robot.d])
    else:
        names = ()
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


class _Events:
    """Runs of a condition over time, tracked across chunks; runs closer than ``gap`` merge."""

    def __init__(self, kind: str, gap: float, **fields):
        self.kind, self.gap, self.fields = kind, gap, fields
        self.events, self.open = [], None

    def feed(self, t: np.ndarray, flag: np.ndarray, value: np.ndarray, worst=np.min) -> None:
        for k in np.flatnonzero(flag):
            tk, vk = float(t[k]), float(value[k])
            if self.open is not None and tk - self.open["t_end"] > self.gap:
                self.events.append(self.open)
                self.open = None
            if self.open is None:
                self.open = {"kind": self.kind, **self.fields, "t_start": tk, "t_end": tk,
                             "value": vk}  # fmt: skip
            else:
                self.open["t_end"] = tk
                self.open["value"] = float(worst([self.open["value"], vk]))

    def close(self) -> list:
        if self.open is not None:
            self.events.append(self.open)
            self.open = None
        return self.events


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
# kernel for up to 8 cables (`_linalg.spd_solve` / `spd_inverse`: unrolled Cholesky in the
# formulations, the EKF update and the forward kinematics); the one exception, EKF-UK with
# uk_method="pinv", has one SVD per step, and the steps of a scan run one after another. Keep
# it so: add no second computation to this program, and no LAPACK call to the step.
# `filter_run` is compiled once per distinct chunk length (no padding): `iter_log` gives at most
# two lengths, the full chunks and the last one.
@functools.partial(jax.jit, static_argnames="opts")
def _filter_chunk(robot, opts, params, state, thetas, taus):
    return filter_run(robot, opts, params, state, thetas, taus)


@functools.partial(jax.jit, static_argnames=("iterations", "encoders"))
def _locate(robot, theta, *, iterations, encoders):
    return forward_kinematics_solve(robot, theta, iterations=iterations, encoders=encoders)


def _start(robot: Robot, log: Log) -> jnp.ndarray:
    """``p`` of the first complete reading of the first chunk, checked (see
    :func:`start_tolerance`); raises :class:`StartNotLocatedError`."""
    complete = np.flatnonzero(np.all(np.isfinite(log.thetas), axis=1))
    if complete.size == 0:
        raise EstimationDivergedError(
            "the first chunk of the log has no row where every encoder reads; cannot "
            "locate the robot to start the observer"
        )
    k = int(complete[0])
    fk = _locate(robot, jnp.asarray(log.thetas[k]), iterations=START_ITERATIONS,
                 encoders=tuple(log.encoders))  # fmt: skip
    residual, limit = float(fk.residual), start_tolerance(robot, log.encoders)
    if not residual <= limit:
        raise StartNotLocatedError(
            f"line {log.first_line + k}: the encoder angles fit no end-effector position "
            f"(forward kinematics from home leaves an RMS cable-length residual of "
            f"{residual * 1e3:.3g} mm, more than the encoder resolution allows, "
            f"{limit * 1e3:.3g} mm). Check that the encoders read zero at the robot file's "
            f"home, the angle signs (theta_i > 0 pays cable out) and units (rad or counts), "
            f"and that the log belongs to this robot file."
        )
    return fk.position


def estimate_log(
    robot: Robot,
    chunks: Iterable[Log],
    *,
    opts: ObserverOptions,
    params: ObserverParams | None = None,
    writer: EstimateWriter | None = None,
    slack_threshold: float = 1.0,
    nis_window: float = 0.2,
    nis_factor: float = 3.0,
    merge_gap: float = 0.1,
    progress: Callable[[int], None] | None = None,
) -> EstimationReport:
    """Filter a log chunk by chunk, writing estimates and collecting warnings.

    The chunks may have any lengths: the filter state is carried from one to the next, so the
    result is that of filtering the whole log at once (to rounding).

    Args:
      robot: the observer's model of the robot.
      chunks: :class:`~jaxcdpr.logs.Log` chunks, e.g. from :func:`jaxcdpr.logs.iter_log`.
      opts: the observer (:class:`~jaxcdpr.options.ObserverOptions`); its encoders are set to
        those the log carries.
      params: its parameters for those encoders; default
        :func:`~jaxcdpr.options.default_params` for this robot and the log's sample time.
      writer: where the estimates go (an open :class:`~jaxcdpr.logs.EstimateWriter` whose
        extra columns are :func:`extra_columns`); ``None`` to only summarise.
      slack_threshold: warn while an estimated tension is below this, N.
      nis_window: warn while the NIS averaged over this long (s) exceeds ``nis_factor`` times
        the number of encoders (far outside its chi-square band).
      merge_gap: warnings of one kind (and cable) closer than this (s) are one event.
      progress: called with the number of rows done after each chunk.

    Raises:
      StartNotLocatedError: the first complete reading fits no position (naming its line).
      EstimationDivergedError: at the first non-finite estimate, naming its time.
    """
    slack = [_Events("slack", merge_gap, cable=i + 1) for i in range(robot.n)]
    inconsistent = _Events("inconsistent", merge_gap)
    rows, nis_sum, nis_count, min_tension = 0, 0.0, 0, math.inf
    state = None
    nis_tail = obs_tail = None
    for log in chunks:
        if not len(log.t):
            continue
        if state is None:
            dt = log.dt
            enc = tuple(log.encoders)
            opts = dataclasses.replace(opts, encoders=enc)
            if params is None:
                params = default_params(robot, opts, dt)
            p0 = _start(robot, log)
            state = filter_init(robot, opts, params, rest_state(robot, p0))
            t_first = float(log.t[0])
            window = max(1, int(round(nis_window / dt)))
            nis_tail, obs_tail = np.zeros(0), np.zeros(0)
        state, run = _filter_chunk(robot, opts, params, state, jnp.asarray(log.thetas),
                                   jnp.asarray(log.taus))  # fmt: skip
        means, variances = np.asarray(run.means), np.asarray(run.variances)
        tensions, nis = np.asarray(run.tensions), np.asarray(run.nis)
        bad = ~(np.all(np.isfinite(means), axis=1) & np.all(np.isfinite(variances), axis=1))
        if bad.any():
            k = int(np.argmax(bad))
            raise EstimationDivergedError(
                f"the {opts.name} estimate became non-finite at t = {log.t[k]:.6g} s (line "
                f"{log.first_line + k} of the log). Check the torque units and signs (tau_i > 0 "
                f"pays cable out), the robot file (radii, inertias, exit points), and try a "
                f"larger Q (--params) or a shorter sample time."
            )
        qd, q, extra = split_estimate(robot, means)
        vqd, vq, vextra = split_estimate(robot, variances)
        d = robot.d
        if writer is not None:
            writer.write(log.t, q[:, :d], qd[:, :d], q[:, d:], qd[:, d:], tensions,
                         np.sqrt(vq[:, :d]), np.sqrt(vqd[:, :d]), nis, extra,
                         np.sqrt(vextra))  # fmt: skip
        for i in range(robot.n):
            slack[i].feed(log.t, tensions[:, i] < slack_threshold, tensions[:, i])
        observed = np.all(np.isfinite(log.thetas), axis=1).astype(float)
        nis_all = np.concatenate([nis_tail, nis])
        obs_all = np.concatenate([obs_tail, observed])
        kernel = np.ones(window)
        total = np.convolve(nis_all * obs_all, kernel)[: len(nis_all)]
        n_obs = np.convolve(obs_all, kernel)[: len(obs_all)]
        mean_nis = np.where(n_obs >= window / 2, total / np.maximum(n_obs, 1), 0.0)
        mean_nis = mean_nis[len(nis_tail) :]
        limit = nis_factor * len(enc)
        inconsistent.feed(log.t, mean_nis > limit, mean_nis, worst=np.max)
        keep = len(nis_all) - (window - 1)
        nis_tail, obs_tail = nis_all[keep:], obs_all[keep:]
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
    events.sort(key=lambda e: e["t_start"])
    return EstimationReport(rows, t_last - t_first, dt, enc, events, min_tension,
                            nis_sum / max(nis_count, 1), opts, params, extra[-1].tolist(),
                            np.sqrt(vextra[-1]).tolist())  # fmt: skip
