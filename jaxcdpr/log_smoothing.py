"""Smoothing a log (fixed-interval and fixed-lag), in bounded memory (``jaxcdpr estimate
--smooth``): the log's rows in compiled blocks of :data:`SMOOTH_BLOCK_ROWS`, each smoothed with
the Rauch-Tung-Striebel or fixed-lag recursions of :mod:`jaxcdpr.smoothing` after the forward
pass of :mod:`jaxcdpr.filtering` (a rigid platform: those of :mod:`jaxcdpr.rigid_smoothing`),
with the warnings of :func:`jaxcdpr.estimation.estimate_log`.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from collections.abc import Callable, Iterable

import jax
import jax.numpy as jnp
import numpy as np

from jaxcdpr.estimation import (
    EstimationReport,
    check_finite,
    chunk_inputs,
    estimate_rows,
    filter_chunk,
    locate_start,
    log_readings,
    sensor_counts,
    start_state,
)
from jaxcdpr.filtering import filter_init, forward_pass
from jaxcdpr.hints import inconsistency_hint, residual_evidence
from jaxcdpr.log_warnings import (
    NIS_FACTOR,
    NIS_WINDOW,
    SLACK_THRESHOLD,
    EventTracker,
    slack_events,
    windowed_nis,
)
from jaxcdpr.log_writers import EstimateWriter
from jaxcdpr.logs import Log
from jaxcdpr.options import (
    ObserverOptions,
    ObserverParams,
    default_params,
)
from jaxcdpr.robot import Robot
from jaxcdpr.robot_files import SensorNoise

__all__ = ["SMOOTH_BLOCK_ROWS", "smooth_log"]

#: Rows per compiled smoothing block (the moments kept per row: ~4 kB at nx = 14).
SMOOTH_BLOCK_ROWS = 4096


def _blocks(chunks: Iterable[Log], rows: int):
    """The log's rows re-cut into blocks of exactly ``rows`` (the last may be shorter), so the
    compiled programs see at most two lengths. Yields ``(t, thetas, taus, first_line, log)``."""
    parts, have = [], 0
    template = None
    for log in chunks:
        if not len(log.t):
            continue
        template = template or log
        start = 0
        while start < len(log.t):
            take = min(rows - have, len(log.t) - start)
            parts.append((log, start, start + take))
            have += take
            start += take
            if have == rows:
                yield _join(parts)
                parts, have = [], 0
    if parts:
        yield _join(parts)


def _join(parts) -> Log:
    first, a, _ = parts[0]
    last, _, end = parts[-1]
    return Log(
        np.concatenate([log.t[i:j] for log, i, j in parts]),
        np.concatenate([log.thetas[i:j] for log, i, j in parts]),
        np.concatenate([log.taus[i:j] for log, i, j in parts]),
        first.encoders,
        first.dt,
        first.first_line + a,
        {s: np.concatenate([log.sensors[s][i:j] for log, i, j in parts]) for s in first.sensors},
        float(last.t[end]) if end < len(last.t) else last.t_next,
    )


def _tail(log: Log, rows: int) -> Log:
    # The log without its first ``rows`` rows.
    return Log(
        log.t[rows:],
        log.thetas[rows:],
        log.taus[rows:],
        log.encoders,
        log.dt,
        log.first_line + rows,
        {s: v[rows:] for s, v in log.sensors.items()},
        log.t_next,
    )


class _Monitor:
    """The warnings and summaries of :func:`estimate_log`, fed in time order (smoothing)."""

    def __init__(self, robot, opts, dt, slack_threshold, nis_window, nis_factor, merge_gap):
        self.slack = slack_events(robot, merge_gap)
        self.robot, self.params, self.last_tension = robot, None, None
        hint = functools.partial(inconsistency_hint, robot=robot)
        self.inconsistent = EventTracker("inconsistent", merge_gap, hint)
        self.opts, self.n_enc, self.factor = opts, len(opts.encoders), nis_factor
        self.threshold = slack_threshold
        self.window = max(1, int(round(nis_window / dt)))
        self.nis_tail, self.obs_tail, self.dof_tail = np.zeros(0), np.zeros(0), np.zeros(0)
        self.nis_sum, self.nis_count, self.min_tension = 0.0, 0, math.inf
        self.fused = set()

    def innovations(self, log: Log, nis, means=None, tensions=None) -> None:
        # means, tensions: the filtered estimates of these rows, the hints' evidence
        observed = np.all(np.isfinite(log.thetas), axis=1).astype(float)
        extra_dof, sampled = sensor_counts(self.opts, log)
        self.fused |= sampled
        nis_all = np.concatenate([self.nis_tail, nis])
        obs_all = np.concatenate([self.obs_tail, observed])
        dof_all = np.concatenate([self.dof_tail, self.n_enc + extra_dof])
        win = windowed_nis(nis_all, obs_all, dof_all, self.window, self.factor)
        start = len(self.nis_tail)
        evidence = None
        if means is not None and self.params is not None:
            evidence = residual_evidence(
                self.robot, self.opts, self.params, log, nis, means, tensions, self.last_tension
            )
            self.last_tension = None if tensions is None else tensions[-1]
        self.inconsistent.feed(
            log.t, win.flag[start:], win.mean[start:], worst=np.max, evidence=evidence
        )
        keep = len(nis_all) - (self.window - 1)
        self.nis_tail, self.obs_tail = nis_all[keep:], obs_all[keep:]
        self.dof_tail = dof_all[keep:]
        self.nis_sum += float(np.sum(nis * observed))
        self.nis_count += int(np.sum(observed))

    def tensions(self, t, tensions) -> None:
        for i, tracker in enumerate(self.slack):
            tracker.feed(t, tensions[:, i] < self.threshold, tensions[:, i])
        self.min_tension = min(self.min_tension, float(tensions.min()))

    def events(self) -> list:
        events = [e for tracker in self.slack for e in tracker.close()]
        events += self.inconsistent.close()
        return sorted(events, key=lambda e: e["t_start"])


def _forward(robot, opts, params, state, thetas, taus, sensors, dts):
    # the forward pass with its linearisation (a rigid platform's: its own, static)
    if robot.rigid:
        from jaxcdpr.rigid_smoothing import rigid_forward_pass

        return rigid_forward_pass(robot, opts, params, state, thetas, taus, sensors=sensors,
                                  dts=dts)  # fmt: skip
    return forward_pass(robot, opts, params, state, thetas, taus, sensors=sensors, dts=dts)


@functools.partial(jax.jit, static_argnames="opts")
def _smooth_block(robot, opts, params, state, thetas, taus, sensors, terminal, dts):
    # Forward pass of one block from its stored prior (recomputed, so nothing per step is kept
    # between the passes), then the RTS backward pass from the smoothed moments of the next
    # block's first row. The LAPACK factorisations of the backward pass depend on the forward
    # pass and on each other: they never run side by side.
    from jaxcdpr.smoothing import dense_jacobians, rts_backward, smoothed_tensions

    _, run, lin = _forward(robot, opts, params, state, thetas, taus, sensors, dts)
    if robot.rigid:  # the manifold RTS (jaxcdpr.rigid_smoothing)
        from jaxcdpr.rigid_smoothing import rigid_rts_backward

        means, variances, first = rigid_rts_backward(robot, *lin, terminal)
    else:
        F = dense_jacobians(lin, params.dt, dts)
        means, variances, first = rts_backward(
            lin.filtered_mean, lin.filtered_cov, lin.predicted_mean, lin.predicted_cov, F, terminal
        )
    return means, variances, smoothed_tensions(robot, opts, params, means, taus), run.nis, first


@functools.partial(jax.jit, static_argnames="opts")
def _forward_moments(robot, opts, params, state, thetas, taus, sensors, dts):
    state, run, lin = _forward(robot, opts, params, state, thetas, taus, sensors, dts)
    return state, run.nis, lin


@functools.partial(jax.jit, static_argnames=("opts", "lag", "rows"))
def _lag_block(robot, opts, params, lin, taus, dts, lag, rows):
    # Fixed-lag outputs of the first ``rows`` rows of a buffer of moments (all of it if the
    # log ends there); dts: the buffer's rows' intervals.
    from jaxcdpr.smoothing import dense_jacobians, fixed_lag_backward, smoothed_tensions

    if robot.rigid:  # the tangent-space fixed lag (jaxcdpr.rigid_smoothing)
        from jaxcdpr.rigid_smoothing import rigid_fixed_lag_backward

        means, variances = rigid_fixed_lag_backward(robot, *lin, lag)
    else:
        F = dense_jacobians(lin, params.dt, dts)
        means, variances = fixed_lag_backward(
            lin.filtered_mean, lin.filtered_cov, lin.predicted_mean, lin.predicted_cov, F, lag
        )
    means, variances = means[:rows], variances[:rows]
    return means, variances, smoothed_tensions(robot, opts, params, means, taus[:rows])


def smooth_log(
    robot: Robot,
    chunks: Iterable[Log],
    *,
    opts: ObserverOptions,
    params: ObserverParams | None = None,
    writer: EstimateWriter | None = None,
    lag: float | None = None,
    slack_threshold: float = SLACK_THRESHOLD,
    nis_window: float = NIS_WINDOW,
    nis_factor: float = NIS_FACTOR,
    merge_gap: float = 0.1,
    block_rows: int = SMOOTH_BLOCK_ROWS,
    progress: Callable[[str, int], None] | None = None,
    workdir=None,
    sensor_noise: SensorNoise | None = None,
) -> EstimationReport:
    """Smooth a log: :func:`estimate_log` with the smoothed estimates written instead.

    Same start, parameters, columns and warnings as :func:`estimate_log` (``nis`` stays the
    forward pass's; slack warnings and ``min_tension`` are on the smoothed tensions), except
    the faulty-encoder warnings (``rejected``, ``stuck``) and the lost-track guard, which only
    :func:`estimate_log` reports: filter a log first to check its encoders. Memory
    stays bounded for any log length:

    - fixed-interval (``lag=None``), three passes over blocks of ``block_rows`` rows: (1) the
      filter, keeping only each block's prior and the log's rows (a temporary file, ~8 bytes per
      number of a row); (2) backwards, block by block, the filter recomputed from its prior and
      the RTS backward pass from the next block's first smoothed row, the results to a second
      temporary file; (3) these written out in order. About 2x the filter's cost plus the
      backward pass; disk ``T (n_e + 2 n + n_s + 2 nx + 1)`` numbers (``n_s``: the other
      sensors' components).
    - fixed-lag (``lag`` in s, ``L = round(lag / dt)`` samples): one forward pass, each block's
      outputs computed once the moments of ``L`` more rows are in (a buffer of ``block_rows +
      L`` rows); cost per row independent of ``L``.

    Args: as :func:`estimate_log`, and
      lag: ``None`` (fixed-interval) or the lag in s (``>= 0``; ``0`` is the filter).
      progress: called with ``(pass name, rows done)``.
      workdir: where the temporary files go (default: the system's temporary directory).

    Raises: as :func:`estimate_log`.
    """
    import tempfile

    if lag is not None and not (math.isfinite(lag) and lag >= 0):
        raise ValueError(f"lag: expected a time >= 0 in s, got {lag}")
    blocks = _blocks(chunks, block_rows)
    first = next(blocks, None)
    if first is None:
        raise ValueError("smooth_log: the log has no samples")
    dt, enc = first.dt, tuple(first.encoders)
    opts = dataclasses.replace(opts, encoders=enc)
    if params is None:
        params = default_params(robot, opts, dt, sensor_noise=sensor_noise)
    state = filter_init(robot, opts, params, start_state(robot, locate_start(robot, first)))
    monitor = _Monitor(robot, opts, dt, slack_threshold, nis_window, nis_factor, merge_gap)
    monitor.params = params
    blocks = itertools.chain([first], blocks)
    report = functools.partial(_smooth_report, robot, opts, params, enc, monitor, first)

    def write(t, means, variances, tensions, nis):
        monitor.tensions(t, tensions)
        if writer is not None:  # the columns of estimate_log (pose, twist, motors, sd_*, extra)
            columns = estimate_rows(robot, means, variances)
            writer.write(t, *columns[:4], tensions, *columns[4:6], nis, *columns[6:])
        return means[-1], variances[-1]

    if lag is not None:
        steps = int(round(lag / dt))
        last = None
        rows, buffer = 0, None  # buffer: (log rows, nis, moments) not yet written
        for log in blocks:
            state, nis, lin = _forward_moments(
                robot,
                opts,
                params,
                state,
                *chunk_inputs(opts, log),
            )
            nis, lin = np.asarray(nis), jax.tree.map(np.asarray, lin)
            check_finite(opts, log, lin.filtered_mean, np.diagonal(lin.filtered_cov, 0, 1, 2))
            monitor.innovations(log, nis, lin.filtered_mean)
            item = (log, nis, lin)
            buffer = item if buffer is None else _concat(buffer, item)
            while len(buffer[0].t) >= block_rows + steps:
                last = _emit_lag(robot, opts, params, buffer, steps, block_rows, write)
                buffer = _drop(buffer, block_rows)
                rows += block_rows
                if progress is not None:
                    progress("fixed-lag", rows)
        if buffer is not None and len(buffer[0].t):
            last = _emit_lag(robot, opts, params, buffer, steps, len(buffer[0].t), write)
            rows += len(buffer[0].t)
        return report(rows, float(log.t[-1]), last)

    with tempfile.TemporaryDirectory(dir=workdir, prefix="jaxcdpr-smooth-") as tmp:
        # pass 1: the filter; keep the rows (with the readings of opts.sensors) and each
        # block's prior
        stored = [s for s in opts.sensors if s in first.sensors]
        widths = [first.sensors[s].shape[1] for s in stored]
        priors, sizes, rows = [], [], 0
        with open(f"{tmp}/rows.bin", "wb") as rows_file:
            for log in blocks:
                priors.append(state)
                # the filter alone, the program of estimate_log (compiled once for both)
                state, run = filter_chunk(
                    robot,
                    opts,
                    params,
                    state,
                    *chunk_inputs(opts, log),
                )
                means, variances, nis = (np.asarray(a) for a in (run.means, run.variances, run.nis))
                check_finite(opts, log, means, variances)
                monitor.innovations(log, nis, means, np.asarray(run.tensions))
                readings = [log.sensors[s] for s in stored]
                np.column_stack([log.t, log.thetas, log.taus, *readings]).astype(np.float64).tofile(
                    rows_file
                )
                sizes.append(len(log.t))
                rows += len(log.t)
                if progress is not None:
                    progress("forward", rows)
        # the mean's size and the covariance's (a rigid platform: the tangent space's)
        n_enc, nx, nt = len(enc), int(state.mean.shape[-1]), int(params.Q.shape[-1])
        width_in = 1 + n_enc + robot.n + sum(widths)
        data = np.memmap(f"{tmp}/rows.bin", np.float64, "r", shape=(rows, width_in))
        width = nx + nt + robot.n + 1
        out = np.memmap(f"{tmp}/smoothed.bin", np.float64, "w+", shape=(rows, width))
        # pass 2: backwards, block by block
        # from the last row's own prediction (so its smoothed moments are its filtered ones)
        terminal, end, done = (state.mean, state.covariance), rows, 0
        for b in range(len(sizes) - 1, -1, -1):
            start = end - sizes[b]
            block = data[start:end]
            thetas = block[:, 1 : 1 + n_enc]
            taus = block[:, 1 + n_enc : 1 + n_enc + robot.n]
            at, readings = 1 + n_enc + robot.n, {}
            for s, w in zip(stored, widths, strict=True):
                readings[s], at = block[:, at : at + w], at + w
            t_next = float(data[end, 0]) if end < rows else math.nan
            view = Log(
                block[:, 0], thetas, taus, enc, dt, first.first_line + start, readings, t_next
            )
            means, variances, tensions, nis, terminal = _smooth_block(
                robot,
                opts,
                params,
                priors[b],
                jnp.asarray(thetas),
                jnp.asarray(taus),
                log_readings(opts, view),
                terminal,
                jnp.asarray(view.intervals()),
            )
            means, variances = np.asarray(means), np.asarray(variances)
            check_finite(opts, view, means, variances)
            out[start:end] = np.column_stack(
                [means, variances, np.asarray(tensions), np.asarray(nis)]
            )
            end = start
            done += sizes[b]
            if progress is not None:
                progress("backward", done)
        # pass 3: in order
        last = None
        for start in range(0, rows, block_rows):
            part = np.asarray(out[start : start + block_rows])
            t = np.asarray(data[start : start + block_rows, 0])
            last = write(t, part[:, :nx], part[:, nx : nx + nt], part[:, nx + nt : -1], part[:, -1])
            if progress is not None:
                progress("writing", min(start + block_rows, rows))
        t_last = float(data[-1, 0])
        del data, out
    return report(rows, t_last, last)


def _concat(a, b):
    (la, na, ma), (lb, nb, mb) = a, b
    log = _join([(la, 0, len(la.t)), (lb, 0, len(lb.t))])
    return log, np.concatenate([na, nb]), jax.tree.map(lambda x, y: np.concatenate([x, y]), ma, mb)


def _drop(buffer, rows: int):
    log, nis, lin = buffer
    return _tail(log, rows), nis[rows:], jax.tree.map(lambda a: a[rows:], lin)


def _emit_lag(robot, opts, params, buffer, steps, rows, write):
    log, nis, lin = buffer
    means, variances, tensions = _lag_block(
        robot, opts, params, lin, jnp.asarray(log.taus), jnp.asarray(log.intervals()), steps, rows
    )
    means, variances = np.asarray(means), np.asarray(variances)
    check_finite(opts, log, means, variances)
    return write(log.t[:rows], means, variances, np.asarray(tensions), nis[:rows])


def _smooth_report(robot, opts, params, enc, monitor, first, rows, t_last, last):
    means, variances = last
    *_, extra, sd_extra = estimate_rows(robot, means[None], variances[None])
    return EstimationReport(
        rows,
        t_last - float(first.t[0]),
        first.dt,
        enc,
        monitor.events(),
        monitor.min_tension,
        monitor.nis_sum / max(monitor.nis_count, 1),
        opts,
        params,
        extra[0].tolist(),
        sd_extra[0].tolist(),
        tuple(s for s in opts.sensors if s in monitor.fused),
    )
