"""Estimating the state of a real robot from a log: any robot file, chunked, with tensions.

The observer starts at rest at the forward kinematics of the first complete encoder reading,
with a covariance that covers the quantization; its default ``Q`` and ``R`` follow from the
robot and the sample time (:func:`robot_observer_config`), so any robot file works without hand
tuning. Long logs are filtered chunk by chunk, carrying the filter state, in bounded memory.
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

from jaxcdpr.kinematics import forward_kinematics
from jaxcdpr.logs import EstimateWriter, Log
from jaxcdpr.observers import (
    ObserverConfig,
    filter_from,
    observer_tensions,
    rest_state,
    split_estimate,
)
from jaxcdpr.robot import Robot
from jaxcdpr.sensors import encoder_quantum

__all__ = [
    "EstimationDivergedError",
    "EstimationReport",
    "robot_observer_config",
    "initial_covariance",
    "extra_columns",
    "estimate_log",
]

# The SPEC's starting Q for the paper robot at dt = 1 ms, written as noise intensities so that
# it carries over to other robots and sample times: an unmodelled end-effector acceleration of
# SIGMA_G |g|, motor accelerations MOTOR_RATIO times that over the winch radius, and position
# and angle random walks of sqrt(2) times the acceleration noise integrated twice.
SIGMA_G = math.sqrt(5e-7) / (1e-3 * 9.81)
MOTOR_RATIO = 0.005
ANGLE_LENGTH = 0.05  # m: the paper's winch radius, converting the position walk to angles


class EstimationDivergedError(RuntimeError):
    """The estimate or its covariance became non-finite."""


class EstimationReport(NamedTuple):
    """Summary of :func:`estimate_log`.

    Attributes:
      rows: samples processed. duration: s. dt: sample time, s.
      encoders: 0-based motors whose readings were used.
      warnings: events ``{"kind": "slack" | "inconsistent", "t_start", "t_end", ...}``.
      min_tension: lowest estimated tension, N. mean_nis: mean NIS over measured steps.
      config: the :class:`ObserverConfig` used.
      final_extra, final_extra_sd: the last estimate of the augmented entries (payload kg or
        force N, see ``config.estimate``) and its standard deviation; empty if none.
    """

    rows: int
    duration: float
    dt: float
    encoders: tuple[int, ...]
    warnings: list
    min_tension: float
    mean_nis: float
    config: ObserverConfig
    final_extra: list
    final_extra_sd: list


def robot_observer_config(
    robot: Robot, dt: float, encoders=None, base: ObserverConfig | None = None
) -> ObserverConfig:
    """Default observer settings for any robot and sample time (``Q`` from the robot itself).

    ``Q`` per step on ``x = [qd; q]``: ``(sigma_a dt)^2`` on end-effector velocities with
    ``sigma_a = SIGMA_G |g|``; ``(MOTOR_RATIO sigma_a dt / r_i)^2`` on motor speeds;
    ``2 (sigma_a dt^2)^2`` on positions and ``2 (sigma_a dt^2 ANGLE_LENGTH / r_i)^2`` on angles.
    On the paper robot at 1 ms these are the SPEC's 5e-7, 5e-9 and 1e-12. ``R`` is the
    quantization variance ``Delta^2 / 12`` of each encoder.
    """
    base = ObserverConfig() if base is None else base
    g = float(np.linalg.norm(np.asarray(robot.gravity)))
    r = np.asarray(robot.winch_radius, dtype=float)
    sigma_a = SIGMA_G * g
    q = np.concatenate([
        np.full(robot.d, (sigma_a * dt) ** 2),
        (MOTOR_RATIO * sigma_a * dt / r) ** 2,
        np.full(robot.d, 2 * (sigma_a * dt**2) ** 2),
        2 * (sigma_a * dt**2 * ANGLE_LENGTH / r) ** 2,
    ])  # fmt: skip
    enc = None if encoders is None else tuple(int(i) for i in encoders)
    return dataclasses.replace(base, q_diag=tuple(float(v) for v in q), encoders=enc)


def extra_columns(robot: Robot, estimate: str = "none") -> tuple[str, ...]:
    """Columns an estimate file has beyond SPEC's: ``nis``, then the augmented estimates and
    their standard deviations (``payload, sd_payload`` in kg or ``force_x .. sd_force_z`` in N)."""
    if estimate == "payload":
        names = ("payload",)
    elif estimate == "force":
        names = tuple(f"force_{a}" for a in ("x", "y", "z")[: robot.d])
    else:
        names = ()
    return ("nis", *names, *(f"sd_{n}" for n in names))


def initial_covariance(robot: Robot) -> jnp.ndarray:
    """``P0`` for a robot at rest located by quantized forward kinematics.

    Positions: ``(2 max_i r_i Delta_i)^2``; angles: ``Delta_i^2``; velocities ``(1 mm/s)^2``
    and motor speeds ``(1 mm/s / r_i)^2`` (at rest, up to drift of the encoder reading).
    """
    quantum = encoder_quantum(robot)
    r = robot.winch_radius
    pos = (2.0 * jnp.max(r * quantum)) ** 2
    d = robot.d
    diag = jnp.concatenate([
        jnp.full((d,), 1e-6), (1e-3 / r) ** 2, jnp.full((d,), pos), quantum**2
    ])  # fmt: skip
    return jnp.diag(diag)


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


# The filter and the tensions are two programs, run one after the other, not one program.
# In one program XLA:CPU runs them side by side, and both may hold a LAPACK kernel (the SVD of
# the pinv Udwadia-Kalaba step, an LU or Cholesky solve): jaxlib's LAPACK kernels split their
# batch over XLA's intra-op thread pool and block their own thread until the pieces are done,
# so two of them at once on a 2-thread pool wait for each other for ever. On a loaded machine
# (several estimates at once) that interleaving happened in about 1 run in 10; the hung
# process sat in `PyArray_bf_getbuffer -> BlockUntilReady`, both `tf_XLAEigen` threads in
# `jax::ParallelBatchMap` (one under `lapack_dgesdd_ffi`, one under `lapack_dgetrf_ffi`).
# The formulations also avoid LAPACK for up to 8 cables (`_linalg.spd_solve`).
@functools.partial(jax.jit, static_argnames=("name", "config"))
def _filter_chunk(name, robot, config, thetas, taus, dt, x0, P0):
    return filter_from(name, robot, config, thetas, taus, dt, x0, P0)


@functools.partial(jax.jit, static_argnames=("name", "config"))
def _chunk_tensions(name, robot, config, means, taus):
    return observer_tensions(name, robot, config, means, taus)


def _chunk(name, robot, config, thetas, taus, dt, x0, P0):
    result = _filter_chunk(name, robot, config, thetas, taus, dt, x0, P0)
    result.means.block_until_ready()  # the tensions' program starts only after the filter's
    return result, _chunk_tensions(name, robot, config, result.means, taus)


def estimate_log(
    robot: Robot,
    chunks: Iterable[Log],
    *,
    observer: str = "EKF-P",
    config: ObserverConfig | None = None,
    writer: EstimateWriter | None = None,
    slack_threshold: float = 1.0,
    nis_window: float = 0.2,
    nis_factor: float = 3.0,
    merge_gap: float = 0.1,
    progress: Callable[[int], None] | None = None,
) -> EstimationReport:
    """Filter a log chunk by chunk, writing estimates and collecting warnings.

    Args:
      robot: the observer's model of the robot.
      chunks: :class:`~jaxcdpr.logs.Log` chunks, e.g. from :func:`jaxcdpr.logs.iter_log`.
      observer: ``"EKF-P"`` or ``"EKF-UK"``.
      config: observer settings; default :func:`robot_observer_config` for this robot and the
        log's sample time. Its encoders are set to those the log carries.
      writer: where the estimates go (an open :class:`~jaxcdpr.logs.EstimateWriter` whose
        extra columns are :func:`extra_columns`); ``None`` to only summarise.
      slack_threshold: warn while an estimated tension is below this, N.
      nis_window: warn while the NIS averaged over this long (s) exceeds ``nis_factor`` times
        the number of encoders (far outside its chi-square band).
      merge_gap: warnings of one kind (and cable) closer than this (s) are one event.
      progress: called with the number of rows done after each chunk.

    Raises:
      EstimationDivergedError: at the first non-finite estimate, naming its time.
    """
    slack = [_Events("slack", merge_gap, cable=i + 1) for i in range(robot.n)]
    inconsistent = _Events("inconsistent", merge_gap)
    rows, nis_sum, nis_count, min_tension = 0, 0.0, 0, math.inf
    x_prior = P_prior = None
    nis_tail = obs_tail = None
    size = None
    for log in chunks:
        if x_prior is None:
            dt = log.dt
            enc = log.encoders
            if config is None:
                config = robot_observer_config(robot, dt, enc)
            else:
                config = dataclasses.replace(config, encoders=enc)
            config.noise(robot)  # validates the lengths of q_diag and r_diag
            complete = np.flatnonzero(np.all(np.isfinite(log.thetas), axis=1))
            if complete.size == 0:
                raise EstimationDivergedError(
                    "the first chunk of the log has no row where every encoder reads; cannot "
                    "locate the robot to start the observer"
                )
            theta0 = jnp.asarray(log.thetas[complete[0]])
            p0 = forward_kinematics(robot, theta0, robot.home, iterations=30, encoders=enc)
            x_prior, P_prior = config.prior(robot, rest_state(robot, p0), initial_covariance(robot))
            size = len(log.t)
            t_first = float(log.t[0])
            window = max(1, int(round(nis_window / dt)))
            nis_tail, obs_tail = np.zeros(0), np.zeros(0)
        count = len(log.t)
        pad = size - count
        thetas = np.concatenate([log.thetas, np.full((pad, log.thetas.shape[1]), np.nan)])
        taus = np.concatenate([log.taus, np.zeros((pad, robot.n))])
        result, tensions = _chunk(observer, robot, config, jnp.asarray(thetas),
                                  jnp.asarray(taus), dt, x_prior, P_prior)  # fmt: skip
        means = np.asarray(result.means[:count])
        variances = np.asarray(result.variances[:count])
        tensions = np.asarray(tensions[:count])
        nis = np.asarray(result.nis[:count])
        bad = ~(np.all(np.isfinite(means), axis=1) & np.all(np.isfinite(variances), axis=1))
        if bad.any():
            k = int(np.argmax(bad))
            raise EstimationDivergedError(
                f"the {observer} estimate became non-finite at t = {log.t[k]:.6g} s (line "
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
        rows += count
        t_last = float(log.t[-1])
        x_prior, P_prior = result.final_mean, result.final_covariance
        if progress is not None:
            progress(rows)
    if x_prior is None:
        raise ValueError("estimate_log: the log has no samples")
    events = [e for tracker in slack for e in tracker.close()] + inconsistent.close()
    events.sort(key=lambda e: e["t_start"])
    return EstimationReport(rows, t_last - t_first, dt, enc, events, min_tension,
                            nis_sum / max(nis_count, 1), config, extra[-1].tolist(),
                            np.sqrt(vextra[-1]).tolist())  # fmt: skip
