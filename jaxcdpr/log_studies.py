"""Studies on a recorded log (``jaxcdpr consistency``, ``jaxcdpr tune --log``): the truth
file beside a log (:func:`read_truth`), the filter's consistency against it
(:func:`consistency`: NEES and NIS with their chi-square bands) and tuning on a log
(:func:`log_tuning_study`)."""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcdpr.filtering import filter_init, filter_run, run_from_rest
from jaxcdpr.metrics import coordinate_names, rms
from jaxcdpr.model import split_estimate
from jaxcdpr.options import OBSERVER_NAMES, default_params, options_for
from jaxcdpr.platforms import pose_error
from jaxcdpr.rigid_observer import rigid_state
from jaxcdpr.rms_runs import rms_names
from jaxcdpr.robot import Robot
from jaxcdpr.sweeps import cast_floating, stack_robots
from jaxcdpr.tuning import (
    Motion,
    ValidationSplitError,
    natural_params,
    tune,
)


def read_truth(path, robot: Robot, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reference positions and velocities ``(T, d)`` from a CSV in the estimate format (e.g.
    ``jaxcdpr simulate --truth`` or motion capture resampled to the log's times).

    Reads the columns ``t, x, y[, z], vx, vy[, vz]`` (others ignored); its rows must be the
    log's (same count, same times to 1e-6 of a step). A rigid platform: the poses ``(T,
    pose_size)`` and twists ``(T, twist_size)`` of its estimate format (SPEC section 6, read by
    :func:`jaxcdpr.logs.read_pose_truth`: ``t``, the pose, the twist, the winch angles, speeds
    and tensions).

    Raises:
      jaxcdpr.logs.LogFileError: naming the file, and the column or line.
    """
    from jaxcdpr.logs import read_pose_truth, read_truth_columns

    if robot.rigid:
        truth = read_pose_truth(path, robot)
        data = np.concatenate([truth.t[:, None], truth.pose, truth.twist], axis=1)
        check_truth_rows(path, data, t)
        return truth.pose, truth.twist
    names = ["t", *coordinate_names(robot.d)]
    data = read_truth_columns(path, names, f" (the estimate format of a {robot.d}D robot)")
    check_truth_rows(path, data, t)
    d = robot.d
    return data[:, 1 : 1 + d], data[:, 1 + d :]


def check_truth_rows(path, data: np.ndarray, t: np.ndarray) -> None:
    """A truth file's rows ``data`` (time first) against the log's times ``t``: the same count,
    the same times to 1e-6 of a step, finite numbers.

    Raises:
      jaxcdpr.logs.LogFileError: naming the file and the line.
    """
    from jaxcdpr.logs import LogFileError

    src = str(path)
    if data.shape[0] != len(t):
        raise LogFileError(
            f"{src}: expected {len(t)} rows (one per row of the log), got {data.shape[0]}"
        )
    step = float(t[1] - t[0]) if len(t) > 1 else 1.0
    bad = np.flatnonzero(~(np.abs(data[:, 0] - t) <= 1e-6 * step))
    if bad.size:
        k = int(bad[0])
        raise LogFileError(
            f"{src}: line {k + 2}: column t: expected {t[k]:.9g} (the log's "
            f"time), got {data[k, 0]:.9g}"
        )
    if not np.all(np.isfinite(data)):
        k = int(np.argwhere(~np.isfinite(data))[0, 0])
        raise LogFileError(f"{src}: line {k + 2}: expected finite numbers")


__all__ = [
    "read_truth",
    "check_truth_rows",
    "consistency",
    "training_rows",
    "log_tuning_study",
    "rigid_tracking_errors",
]


@functools.partial(jax.jit, static_argnames="opts")
def _full_run(model, opts, params, data: Motion):
    if model.rigid:  # static: from rest at the start pose
        state = filter_init(model, opts, params, rigid_state(model, data.p_start))
        return filter_run(model, opts, params, state, data.thetas, data.taus)[1]
    return run_from_rest(model, opts, params, data.p_start, data.thetas, data.taus)


def rigid_tracking_errors(model: Robot, means, pose_true, twist_true) -> tuple[Array, Array]:
    """A rigid platform's errors against its truth per step: the pose error ``(T,
    twist_size)`` (:func:`jaxcdpr.platforms.pose_error`, ``[p; rotation vector]``, world frame,
    the tangent of the observer's covariance) and the twist error ``(T, twist_size)``, both
    truth minus estimate, from the observer's means ``(T, nx)``."""
    nv, k, t = model.num_velocities, model.pose_size, model.twist_size
    means = jnp.asarray(means)
    e_pose = jax.vmap(lambda a, b: pose_error(model, a, b))(
        jnp.asarray(pose_true), means[:, nv : nv + k]
    )
    return e_pose, jnp.asarray(twist_true) - means[:, :t]


def _chi2_band(dof: float, samples: int, level: float = 0.95) -> list[float]:
    """Band of the mean of ``samples`` independent chi-square(``dof``) values."""
    from scipy.stats import chi2

    lo, hi = chi2.ppf([(1 - level) / 2, (1 + level) / 2], dof * samples)
    return [float(lo / samples), float(hi / samples)]


def consistency(
    model: Robot, opts, params, data: Motion, rows: slice = slice(None), *, truth: bool = True
) -> dict:
    """NIS (and NEES against ``data.p_true, v_true``) of an observer over ``rows`` of a run.

    The run is the whole motion from rest at ``data.p_start``; the statistics use ``rows``
    only (e.g. the held-out tail). NIS: ``v^T S^-1 v`` per measured step, mean ``n_e`` if
    consistent. NEES: of the end-effector position and velocity, ``sum_k e_k^2 / P_kk`` over
    the ``2 d`` coordinates (the marginal variances: cross-correlations ignored), mean ``2 d``
    if consistent. Bands: 95 % of the mean of as many independent chi-square values; the
    errors of successive steps are correlated, so the bands are narrower than a fair test.

    Returns:
      ``{"nis": {"mean", "dof", "band"}, "nees": {"mean", "dof", "band"}}`` (NEES with
      ``truth`` only).
    """
    run = _full_run(model, opts, params, data)
    thetas = np.asarray(data.thetas)[rows]
    measured = np.all(np.isfinite(thetas), axis=1)
    nis = np.asarray(run.nis)[rows][measured]
    ne = thetas.shape[1]
    out = {"nis": {"mean": float(np.mean(nis)), "dof": ne, "band": _chi2_band(ne, nis.size)}}
    if truth and model.rigid:  # tangent errors [dp; dphi], twist; variances on the tangent
        nv, t = model.num_velocities, model.twist_size
        e_pose, e_twist = rigid_tracking_errors(model, run.means, data.p_true, data.v_true)
        err = np.concatenate([np.asarray(e_pose), np.asarray(e_twist)], axis=1)[rows]
        variances = np.asarray(run.variances)
        var = np.concatenate([variances[:, nv : nv + t], variances[:, :t]], axis=1)[rows]
        nees = np.sum(err**2 / var, axis=1)
        out["nees"] = {"mean": float(np.mean(nees)), "dof": 2 * t,
                       "band": _chi2_band(2 * t, nees.size)}  # fmt: skip
    elif truth:
        d = model.d
        qd, q, _ = split_estimate(model, run.means)
        vqd, vq, _ = split_estimate(model, run.variances)
        err = np.concatenate(
            [np.asarray(q[:, :d] - data.p_true), np.asarray(qd[:, :d] - data.v_true)], axis=1
        )[rows]
        var = np.concatenate([np.asarray(vq[:, :d]), np.asarray(vqd[:, :d])], axis=1)[rows]
        nees = np.sum(err**2 / var, axis=1)
        out["nees"] = {
            "mean": float(np.mean(nees)),
            "dof": 2 * d,
            "band": _chi2_band(2 * d, nees.size),
        }
    return out


def _log_metrics(model, opts, params, data: Motion, split: int, loss: str) -> dict:
    """``{"train": V, "validation": V}`` of one run over the whole log, split at row ``split``:
    RMS objects (``loss == "rms"``) or ``{"nll": ..}`` per row."""
    run = _full_run(model, opts, params, data)
    d = model.d
    out = {}
    if loss == "rms" and model.rigid:  # the keys of rms_names: [p; v; orientation; w]
        e_pose, e_twist = rigid_tracking_errors(model, run.means, data.p_true, data.v_true)
        err = jnp.concatenate([e_pose[:, :d], e_twist[:, :d], e_pose[:, d:], e_twist[:, d:]], 1)
    for part, rows in (("train", slice(0, split)), ("validation", slice(split, None))):
        if loss == "rms" and model.rigid:
            values = rms(err[rows])
            out[part] = dict(zip(rms_names(model), map(float, values), strict=True))
        elif loss == "rms":
            qd, q, _ = split_estimate(model, run.means)
            values = jnp.concatenate(
                [rms(q[rows, :d] - data.p_true[rows]), rms(qd[rows, :d] - data.v_true[rows])]
            )
            out[part] = dict(zip(coordinate_names(d), map(float, values), strict=True))
        else:
            ll = np.asarray(run.log_likelihood)[rows]
            out[part] = {"nll": float(-np.mean(ll))}
    return out


def training_rows(rows: int, validation: float) -> int:
    """How many of a log's first ``rows`` a study fits on when it holds out the last
    ``validation`` fraction: ``round((1 - validation) rows)``.

    Raises:
      ValidationSplitError: fewer than 2 rows left to fit on or to hold out.
    """
    split = int(round((1.0 - validation) * rows))
    if split < 2 or rows - split < 2:
        raise ValidationSplitError(
            f"validation {validation}: the log's {rows} rows leave {split} to "
            f"train on and {rows - split} to hold out; expected at least 2 "
            f"each"
        )
    return split


def log_tuning_study(
    robot: Robot,
    log,
    truth=None,
    *,
    validation: float = 0.3,
    observers: Sequence[str] = OBSERVER_NAMES,
    steps: int = 60,
    learning_rate: float = 0.05,
    uk_method: str = "cholesky",
    quantization: str | None = None,
    trainable: Sequence[str] | None = None,
    reference=None,
    progress: Callable[[str], None] = lambda _: None,
    step_progress: Callable[[str], Callable[[int, int, float], None]] | None = None,
) -> dict:
    """Tune the observers on a user's own log; hold out its tail (SPEC section 4, ``--log``).

    The observer starts at rest at the forward kinematics of the first complete reading (as
    ``jaxcdpr estimate``), from :func:`jaxcdpr.options.default_params` for the robot and the
    log's sample time. Training uses the first ``1 - validation`` of the rows only; the
    figures of both parts come from one run over the whole log (the filter is causal: the
    training rows' estimates are those of the training run, the held-out rows continue from
    the state the training rows left). Loss: with ``truth`` (``(p, v)`` arrays ``(T, d)``, or
    a CSV path in the estimate format, :func:`read_truth`) the RMS error
    (:func:`jaxcdpr.tuning.rms_loss`, ``R`` fixed at the quantization variance); without, the
    innovations' negative log-likelihood per row (:func:`jaxcdpr.tuning.nll_loss`, ``Q`` and
    ``R``). The model is the robot file's (no perturbed draws: the log is the real robot).

    Args:
      log: a path (read with :func:`jaxcdpr.logs.read_log`) or a :class:`~jaxcdpr.logs.Log`.
      quantization: the observers' ``ObserverOptions.quantization`` (``None``: white on a
        point mass, dwell on a platform); the tuned ``R`` is the one it scales, so estimate
        with the same (a parameters file does not record it).
      reference: ``(p, v)`` used only to report (RMS and NEES, under ``"reference"``), e.g. a
        simulator's truth when tuning without ``truth``.

    Returns:
      ``{"loss": "rms" | "nll", name: {"before": {"train": V, "validation": V}, "after":
      {..}, "consistency": {"before": .., "after": ..}, "params": {..}, "losses": [..],
      "options", "tuned"}, "rows": {"train", "validation"}, "seconds"}`` with ``V`` an RMS
      object (with ``truth``) or ``{"nll": ..}``; the consistency (:func:`consistency`) is on
      the held-out rows.
    """
    from jaxcdpr.estimation import locate_start
    from jaxcdpr.logs import Log, read_log

    start_time = time.perf_counter()
    if not 0.0 < validation < 1.0:
        raise ValueError(f"validation: expected a fraction in (0, 1), got {validation}")
    if not isinstance(log, Log):
        log = read_log(log, robot)
    rows = len(log.t)
    split = training_rows(rows, validation)
    if isinstance(truth, (str, bytes)) or hasattr(truth, "__fspath__"):
        truth = read_truth(truth, robot, np.asarray(log.t))
    loss = "nll" if truth is None else "rms"
    p0 = locate_start(robot, log)
    dtype = robot.mass.dtype
    d = robot.d
    ref = truth if truth is not None else reference
    zeros = jnp.zeros((rows, d), dtype)
    if robot.rigid:  # (no reference: any pose and twist; unused by the NLL)
        z_pose = jnp.zeros((rows, robot.pose_size), dtype)
        p_ref, v_ref = (z_pose, jnp.zeros((rows, robot.twist_size), dtype))
        if ref is not None:
            p_ref, v_ref = jnp.asarray(ref[0], dtype), jnp.asarray(ref[1], dtype)
    else:
        p_ref, v_ref = (
            (zeros, zeros)
            if ref is None
            else (jnp.asarray(ref[0], dtype), jnp.asarray(ref[1], dtype))
        )
    data = Motion(jnp.asarray(log.thetas, dtype), jnp.asarray(log.taus, dtype), p_ref, v_ref, p0)
    train = jax.tree.map(lambda x: x[:split], data._replace(p_start=None))._replace(p_start=p0)
    model = stack_robots([robot])
    held_out = slice(split, None)
    out = {
        "loss": loss,
        "rows": {"train": split, "validation": rows - split},
        "encoders": [i + 1 for i in log.encoders],
        "dt": float(log.dt),
    }
    for name in observers:
        opts = options_for(
            name, uk_method=uk_method, encoders=tuple(log.encoders), quantization=quantization
        )
        p_init = default_params(robot, opts, log.dt)
        before = _log_metrics(robot, opts, p_init, data, split, loss)
        cons_before = consistency(robot, opts, p_init, data, held_out, truth=ref is not None)
        what = "RMS error against the truth" if loss == "rms" else "innovations' NLL"
        progress(
            f"tuning {name}: {steps} Adam steps on {split} rows ({what}), {rows - split} held out"
        )
        result = tune(
            opts,
            p_init,
            model,
            train,
            steps=steps,
            learning_rate=learning_rate,
            trainable=trainable,
            loss=loss,
            progress=None if step_progress is None else step_progress(name),
            dtype=dtype,
        )
        result = result._replace(params=cast_floating(result.params, p_init.Q.dtype))
        after = _log_metrics(robot, opts, result.params, data, split, loss)
        entry = {
            "before": before,
            "after": after,
            "consistency": {
                "before": cons_before,
                "after": consistency(
                    robot, opts, result.params, data, held_out, truth=ref is not None
                ),
            },
            "params": natural_params(opts, result.params, robot=robot),
            "losses": np.asarray(result.losses).tolist(),
            "options": opts,
            "tuned": result.params,
        }
        if truth is None and reference is not None:
            entry["reference"] = {
                "before": _log_metrics(robot, opts, p_init, data, split, "rms"),
                "after": _log_metrics(robot, opts, result.params, data, split, "rms"),
            }
        out[name] = entry
    out["seconds"] = time.perf_counter() - start_time
    return out
