"""Tuning the observers by gradient: optax on the RMS error (or the innovations' likelihood).

The paper tunes ``alpha, xi, omega`` / ``chi, phi`` and the noise covariances by trial and error;
here the whole estimation run is differentiated. The losses take the observer's
:class:`~jaxcdpr.options.ObserverParams` directly (new values never recompile); the optimizer
works on their logs (:class:`Unconstrained`), mapped back in one place
(:func:`from_unconstrained`).

With the nominal masses the observer's model equals the "real system" up to the Euler step, so
shrinking ``Q`` keeps lowering the error with no optimum. The loss therefore averages over a
batch of mass-perturbed observer models (the paper's Table 3 law by default), which makes the
optimum a real trade-off between trusting the model and trusting the encoders.

Every run is :func:`jaxcdpr.filtering.filter_run` with ``jax.checkpoint`` on each step: the
backward pass stores only ``(x, P)`` per step and recomputes the rest, about one extra forward
pass of compute (measured here: no slower than without, 0.7 s per gradient of 8 draws x 2001
steps on a 2-core CPU) for memory linear in the horizon with a small constant.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array

from jaxcdpr.filtering import filter_init, filter_run, run_from_rest
from jaxcdpr.formulations.base import BaumgarteParams, PenaltyParams
from jaxcdpr.measurements import SensorReadings
from jaxcdpr.options import (
    OBSERVER_NAMES,
    PAPER_LENGTH_QUANTUM,
    ObserverOptions,
    ObserverParams,
    augmentation_size,
    length_quantum,
)
from jaxcdpr.rigid_observer import platform_span, rigid_state
from jaxcdpr.rms_runs import rigid_rms_from_start, rms_from_rest
from jaxcdpr.robot import Robot
from jaxcdpr.simulation import SimulationResult
from jaxcdpr.sweeps import cast_floating

__all__ = [
    "TRAINABLE",
    "SENSOR_TRAINABLE",
    "Unconstrained",
    "Motion",
    "TuneResult",
    "motion_data",
    "rigid_motion_data",
    "to_unconstrained",
    "from_unconstrained",
    "rms_per_coordinate",
    "loss_scales",
    "rms_loss",
    "nll_loss",
    "tune",
    "save_params",
    "load_params",
    "ParamsFileError",
    "q_base_size",
    "ValidationSplitError",
    "natural_params",
    "natural_history",
]

#: The formulation parameters of each observer (also the keys of a parameters file).
_KEYS = {"EKF-P": PenaltyParams._fields, "EKF-UK": BaumgarteParams._fields}
#: Names of the tunable parameters of each observer (by ``ObserverOptions.name``): the fields
#: of its formulation's parameters, then ``"Q"`` and ``"R"``. An observer with other sensors
#: (``ObserverOptions.sensors``) may also tune their noise, :data:`SENSOR_TRAINABLE`.
TRAINABLE = {name: keys + ("Q", "R") for name, keys in _KEYS.items()}
#: The noise leaves of the other sensors, tunable where the observer uses the sensor (named in
#: ``trainable``; under ``"nll"`` they are tuned by default, under ``"rms"`` kept, like ``R``).
SENSOR_TRAINABLE = ("R_tension", "R_acceleration", "R_position")
#: The file format written by :func:`save_params`.
_FORMAT = "jaxcdpr-params/1"


class Unconstrained(NamedTuple):
    """The tunable parameters in unconstrained form (natural logs of positive numbers).

    Attributes:
      formulation: the formulation's parameters (same NamedTuple type as
        ``ObserverParams.formulation``) holding the logs of their values.
      log_q: ``(nx,)`` log-diagonal of ``Q`` (per step, the whole state incl. augmented).
      log_r: ``(ne,)`` log-diagonal of ``R``.
      log_r_tension, log_r_acceleration, log_r_position: log-diagonals of the other sensors'
        noise (``None`` for a sensor the observer does not use).
    """

    formulation: PenaltyParams | BaumgarteParams
    log_q: Array
    log_r: Array
    log_r_tension: Array | None = None
    log_r_acceleration: Array | None = None
    log_r_position: Array | None = None


class Motion(NamedTuple):
    """One recorded motion to tune or validate on (all arrays over time ``T``).

    Attributes: ``thetas (T, n)`` encoder readings, ``taus (T, n)`` torques,
    ``p_true, v_true (T, d)`` reference position and velocity, ``p_start (d,)``, and the other
    sensors' readings (a :class:`~jaxcdpr.measurements.SensorReadings` or ``None``).
    """

    thetas: Array
    taus: Array
    p_true: Array
    v_true: Array
    p_start: Array
    sensors: SensorReadings | None = None


def motion_data(truth: SimulationResult, d: int, p_start=None, sensors=None) -> Motion:
    """A :class:`Motion` from a simulated run (starting at rest at its first position), with
    the other sensors' readings ``sensors`` if given."""
    p_start = truth.q[0, :d] if p_start is None else jnp.asarray(p_start)
    return Motion(
        truth.theta_measured, truth.tau, truth.q[:, :d], truth.qd[:, :d], p_start, sensors
    )


def rigid_motion_data(robot: Robot, truth: SimulationResult, sensors=None) -> Motion:
    """A :class:`Motion` of a rigid platform's simulated run: ``p_true`` the poses ``(T,
    pose_size)``, ``v_true`` the twists ``(T, twist_size)``, ``p_start`` the first pose (the
    observers start there at rest, :func:`jaxcdpr.rms_runs.rigid_rms_from_start`)."""
    k, t = robot.pose_size, robot.twist_size
    return Motion(
        truth.theta_measured, truth.tau, truth.q[:, :k], truth.qd[:, :t], truth.q[0, :k], sensors
    )


def to_unconstrained(params: ObserverParams) -> Unconstrained:
    """The logs of the tunable parameters: the formulation's, and the diagonals of ``Q``, ``R``.

    Off-diagonal entries of ``Q`` and ``R`` are not tuned (:func:`from_unconstrained` builds
    diagonal matrices); the same for the other sensors' noise leaves that ``params`` has.
    """
    log_diag = lambda a: None if a is None else jnp.log(jnp.diagonal(a, axis1=-2, axis2=-1))  # noqa: E731
    return Unconstrained(
        jax.tree.map(jnp.log, params.formulation),
        log_diag(params.Q),
        log_diag(params.R),
        *(log_diag(getattr(params, key)) for key in SENSOR_TRAINABLE),
    )


def from_unconstrained(u: Unconstrained, like: ObserverParams) -> ObserverParams:
    """The one mapping from unconstrained to observer parameters (``P0`` and ``dt`` of ``like``)."""
    diag = lambda v: jnp.vectorize(jnp.diag, signature="(k)->(k,k)")(jnp.exp(v))  # noqa: E731
    formulation = jax.tree.map(jnp.exp, u.formulation)
    # (the other leaves, P0 and dt, as in ``like``; a sensor's noise where u has none)
    sensors = {
        key: diag(getattr(u, "log_" + key.lower()))
        for key in SENSOR_TRAINABLE
        if getattr(u, "log_" + key.lower()) is not None
    }
    return dataclasses.replace(
        like, formulation=formulation, Q=diag(u.log_q), R=diag(u.log_r), **sensors
    )


def _run(opts: ObserverOptions, params: ObserverParams, model: Robot, data: Motion):
    if model.rigid:  # static: from rest at the start pose (a Motion of rigid_motion_data)
        state = filter_init(model, opts, params, rigid_state(model, data.p_start))
        return filter_run(model, opts, params, state, data.thetas, data.taus,
                          sensors=data.sensors, checkpoint=True)[1]  # fmt: skip
    return run_from_rest(
        model,
        opts,
        params,
        data.p_start,
        data.thetas,
        data.taus,
        sensors=data.sensors,
        checkpoint=True,
    )


def rms_per_coordinate(
    opts: ObserverOptions, params: ObserverParams, models: Robot, data: Motion
) -> Array:
    """RMS errors ``(draws, 2 d)`` (``x, y, z, vx, vy, vz``) of the observer per model; rigid
    platforms ``(draws, 2 twist_size)`` with the orientation and angular velocity
    (:func:`jaxcdpr.rms_runs.rms_names`; ``data`` from :func:`rigid_motion_data`).

    Args:
      models: a batched robot (leading draw axis), e.g. :func:`jaxcdpr.sweeps.draw_models`.
    """

    def one(model):  # summed in the scan (rms_runs): no stacked outputs, equal to rounding
        if model.rigid:
            return rigid_rms_from_start(model, opts, params, data.p_start, data.thetas,
                                        data.taus, data.p_true, data.v_true,
                                        sensors=data.sensors, checkpoint=True)  # fmt: skip
        return rms_from_rest(model, opts, params, data.p_start, data.thetas, data.taus,
                             data.p_true, data.v_true, sensors=data.sensors,
                             checkpoint=True)  # fmt: skip

    return jax.vmap(one)(models)


#: The paper's loss units (1e-4 m, 1e-3 m/s at 1 ms) over its length quantization
#: ``sigma_l`` (:func:`jaxcdpr.options.length_quantum`) and ``sigma_l / dt``: dimensionless, so
#: that :func:`loss_scales` carries them to any robot.
POSITION_UNIT = 1e-4 / PAPER_LENGTH_QUANTUM
VELOCITY_UNIT = 1e-3 * 1e-3 / PAPER_LENGTH_QUANTUM


def loss_scales(models: Robot, dt) -> tuple[Array, Array]:
    """The units of :func:`rms_loss`: ``(POSITION_UNIT sigma_l, VELOCITY_UNIT sigma_l / dt)``.

    ``sigma_l`` is the quantization of a cable length (m, mean over a batch of models),
    ``dt`` the sample time (s): the errors a good estimate reaches scale with the encoder's
    length resolution (position) and that over a sample (velocity). On the paper robot at
    1 ms these are the paper-tuned units ``1e-4`` m and ``1e-3`` m/s (``POSITION_UNIT = 0.66``,
    ``VELOCITY_UNIT = 6.6e-3``).
    """
    sigma = jnp.mean(jnp.atleast_1d(_length_quantum_batched(models)))
    return POSITION_UNIT * sigma, VELOCITY_UNIT * sigma / dt


def _length_quantum_batched(models: Robot) -> Array:
    if models.winch_radius.ndim == 1:
        return length_quantum(models)
    return jax.vmap(length_quantum)(models)


def rms_loss(
    params: ObserverParams,
    opts: ObserverOptions,
    models: Robot,
    data: Motion,
    *,
    coordinates: Sequence[int] | None = None,
    scales=None,
) -> Array:
    """Mean normalised RMS error over a batch of observer models.

    Each coordinate's RMS is divided by its unit (``scales = (position m, velocity m/s)``;
    default :func:`loss_scales` of the models at ``params.dt``, ``1e-4`` m and ``1e-3`` m/s on
    the paper robot at 1 ms), then averaged over ``coordinates`` (indices into ``x, y, z, vx,
    vy, vz``; default all) and over the models.

    Rigid platforms: the orientation's unit is the position's over the cables' lever arm
    (:func:`jaxcdpr.rigid_observer.platform_span`, mean over the models), the angular
    velocity's the velocity's over it (the same error at the attachments); ``coordinates``
    index :func:`jaxcdpr.rms_runs.rms_names`.
    """
    d = data.p_true.shape[-1]
    scales = loss_scales(models, params.dt) if scales is None else scales
    if models.rigid:
        d, nr = models.d, models.twist_size - models.d
        batched = models.attachments.ndim == 3
        span = jnp.mean(jax.vmap(platform_span)(models) if batched else platform_span(models))
        unit = jnp.concatenate([jnp.full((d,), scales[0]), jnp.full((d,), scales[1]),
                                jnp.full((nr,), scales[0] / span),
                                jnp.full((nr,), scales[1] / span)])  # fmt: skip
    else:
        unit = jnp.concatenate([jnp.full((d,), scales[0]), jnp.full((d,), scales[1])])
    errors = rms_per_coordinate(opts, params, models, data) / unit
    if coordinates is not None:
        errors = errors[:, jnp.asarray(coordinates)]
    return jnp.mean(errors)


def nll_loss(params: ObserverParams, opts: ObserverOptions, models: Robot, data: Motion) -> Array:
    """Negative log-likelihood of the innovations per step, averaged over the models.

    Needs no ground truth (only ``data.thetas`` and ``data.taus``), so it can tune on logs of a
    real robot.
    """
    steps = data.thetas.shape[0]
    ll = jax.vmap(lambda m: jnp.sum(_run(opts, params, m, data).log_likelihood))(models)
    return -jnp.mean(ll) / steps


class TuneResult(NamedTuple):
    """The outcome of :func:`tune`.

    Attributes:
      params: the tuned :class:`~jaxcdpr.options.ObserverParams`.
      losses: ``(steps + 1,)`` loss before each step and after the last.
      history: :class:`~jaxcdpr.options.ObserverParams` stacked ``(steps + 1, ...)`` along the
        run (the start first).
    """

    params: ObserverParams
    losses: np.ndarray
    history: ObserverParams


def trainable_labels(opts: ObserverOptions, u: Unconstrained, trainable: Sequence[str] | None):
    """``"tune"`` or ``"freeze"`` per leaf of ``u`` (an optax ``multi_transform`` labelling)."""
    fields = type(u.formulation)._fields
    present = [key for key in SENSOR_TRAINABLE if getattr(u, "log_" + key.lower()) is not None]
    allowed = tuple(fields) + ("Q", "R") + tuple(present)
    chosen = allowed if trainable is None else tuple(trainable)
    bad = [t for t in chosen if t not in allowed]
    if bad:
        raise ValueError(f"trainable: {opts.name} tunes {allowed}, got {bad}")
    label = lambda key: "tune" if key in chosen else "freeze"  # noqa: E731
    sensors = [label(key) if key in present else None for key in SENSOR_TRAINABLE]
    return Unconstrained(type(u.formulation)(*map(label, fields)), label("Q"), label("R"), *sensors)


def tune(
    opts: ObserverOptions,
    params: ObserverParams,
    models: Robot,
    data: Motion,
    *,
    steps: int = 60,
    learning_rate: float = 0.05,
    trainable: Sequence[str] | None = None,
    loss: str = "rms",
    optimizer: optax.GradientTransformation | None = None,
    progress: Callable[[int, int, float], None] | None = None,
    dtype=None,
) -> TuneResult:
    """Tune an observer by gradient descent on a loss over a batch of observer models.

    The optimizer steps on :func:`to_unconstrained` ``(params)``; the parameters not in
    ``trainable`` get no update at all (``optax.multi_transform`` with ``set_to_zero``, so
    weight decay does not move them either); ``P0`` and ``dt`` stay those of ``params``.

    Args:
      opts: the observer (formulation, encoders, linearization, augmentation).
      params: the starting point.
      models: batched observer models (e.g. Table 3 draws; see the module docstring for why).
      data: the training :class:`Motion`.
      steps: optimizer steps (the run is capped by steps).
      learning_rate: Adam's step size on the log parameters.
      trainable: which of the formulation's fields, ``"Q"`` and ``"R"`` to tune (see
        :data:`TRAINABLE`), and of the other sensors' noise leaves the observer uses
        (:data:`SENSOR_TRAINABLE`, with ``data.sensors`` their readings). Default: all of
        them under ``"nll"``; all but ``"R"`` (and the sensors' noise) under ``"rms"``,
        which keeps ``R`` at its value (the quantization variance ``Delta^2 / 12`` by
        default). The RMS error cannot see the common scale of ``Q`` and ``R`` (scaling both
        by ``e^2`` leaves the Kalman gain, hence the estimates, almost unchanged), so tuning
        both lets ``R``, the reported ``sd_*`` and the NIS drift freely; with ``R`` fixed the
        tuned ``Q`` has a meaning and the filter's consistency can be checked
        (:func:`consistency`).
      loss: ``"rms"`` (:func:`rms_loss`, needs ground truth) or ``"nll"`` (:func:`nll_loss`).
      optimizer: an optax transformation instead of Adam.
      progress: called as ``progress(step, steps, loss)``.
      dtype: ``"float32"`` or ``"float64"`` (any floating dtype): the parameters, the models
        and the motion are cast to it (:func:`jaxcdpr.sweeps.cast_floating`) and the filter,
        its gradient and the optimizer run in it (JAX's configuration unchanged); ``None``
        (default): as given. The tuned parameters are returned in that dtype. On the paper
        scenario (2 draws, 250 steps, 3 Adam steps) the float32 losses differ from float64's
        by at most 9e-5 of themselves and the tuned parameters by at most 3e-3
        (``tests/test_tuning.py``, ``docs/performance.md``).
    """
    if steps < 0:
        raise ValueError(f"steps: expected a non-negative integer, got {steps}")
    if loss not in ("rms", "nll"):
        raise ValueError(f"loss: expected 'rms' or 'nll', got {loss!r}")
    if trainable is None and loss == "rms":
        trainable = tuple(type(params.formulation)._fields) + ("Q",)
    params, models, data = cast_floating((params, models, data), dtype)
    u = to_unconstrained(params)
    inner = optax.adam(learning_rate) if optimizer is None else optimizer
    opt = optax.multi_transform(
        {"tune": inner, "freeze": optax.set_to_zero()}, trainable_labels(opts, u, trainable)
    )
    objective = rms_loss if loss == "rms" else nll_loss

    def value(u, like, models, data):
        return objective(from_unconstrained(u, like), opts, models, data)

    @jax.jit
    def step(u, state, like, models, data):
        val, grads = jax.value_and_grad(value)(u, like, models, data)
        updates, state = opt.update(grads, state, u)
        return optax.apply_updates(u, updates), state, val

    state = opt.init(u)
    losses, history = [], [u]
    for k in range(steps):
        u, state, val = step(u, state, params, models, data)
        losses.append(float(val))
        history.append(u)
        if progress is not None:
            progress(k + 1, steps, losses[-1])
    losses.append(float(jax.jit(value)(u, params, models, data)))
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *history)
    path = jax.vmap(from_unconstrained, in_axes=(0, None))(stacked, params)
    return TuneResult(from_unconstrained(u, params), np.asarray(losses), path)


def _aug_size(opts: ObserverOptions, robot: Robot | None) -> int:
    if robot is not None:
        return augmentation_size(robot, opts.augment)
    if opts.augment == "force":
        raise ValueError("augment 'force': pass robot= to split the diagonal of Q")
    return {"none": 0, "payload": 1}[opts.augment]


def natural_params(opts: ObserverOptions, params: ObserverParams, *, robot=None) -> dict:
    """The tunable parameters in natural units (plain floats and lists).

    Returns:
      ``{field: value}`` of the formulation, ``"q_diag"`` (the diagonal of ``Q`` on
      ``[qd; q]``, a rigid platform's tangent space: :func:`q_base_size`), ``"r_diag"``, and
      for an augmented observer ``"q_aug"`` (the rest; ``robot`` needed to split it).
    """
    return {
        k: np.asarray(v).tolist() for k, v in natural_history(opts, params, robot=robot).items()
    }


def natural_history(
    opts: ObserverOptions, history: ObserverParams, *, robot=None
) -> dict[str, np.ndarray]:
    """Trajectories ``(steps + 1, ...)`` of the tunable parameters in natural units.

    The keys are those of :func:`natural_params` (any leading axes of ``history`` are kept).
    """
    out = {k: np.asarray(v) for k, v in history.formulation._asdict().items()}
    q = np.diagonal(np.asarray(history.Q), axis1=-2, axis2=-1)
    base = q.shape[-1] - _aug_size(opts, robot)
    out["q_diag"] = q[..., :base]
    out["r_diag"] = np.diagonal(np.asarray(history.R), axis1=-2, axis2=-1)
    if base < q.shape[-1]:
        out["q_aug"] = q[..., base:]
    return out


def q_base_size(robot: Robot) -> int:
    """The size of the block of ``Q`` a parameters file holds (``q_diag``): ``2 (d + n)`` on
    ``[qd; q]`` of a point mass, ``2 num_velocities`` on a rigid platform's tangent space
    ``[twist; thetad; dp; dphi; theta]`` (:func:`jaxcdpr.rigid_state.tangent_size`)."""
    return 2 * (robot.num_velocities if robot.rigid else robot.num_coordinates)


class ParamsFileError(ValueError):
    """A tuned-parameters file that cannot be used."""


class ValidationSplitError(ValueError):
    """A held-out fraction (``validation``) that leaves fewer than 2 rows of a log to fit on or
    to hold out (``log_tuning_study``, ``identify``)."""


def save_params(path, params_by_name: Mapping[str, ObserverParams], robot: Robot) -> None:
    """Write tuned observer parameters as JSON (what ``jaxcdpr tune --save`` writes).

    Format: ``{"format": "jaxcdpr-params/1", "EKF-P": {"alpha", "xi", "omega", "q_diag",
    "r_diag"}, "EKF-UK": {"chi", "phi", "q_diag", "r_diag"}}``; ``q_diag`` is the diagonal of
    ``Q`` per step on ``x = [qd; q]`` of ``robot`` (an augmented block is not saved),
    ``r_diag`` that of ``R`` over the encoders. A rigid platform's file adds ``"platform":
    "rigid"`` and its ``q_diag`` is on the error-state filter's tangent space ``[twist; thetad;
    dp; dphi; theta]`` (:func:`q_base_size`), so that a point mass's file is not read as one.
    """
    base = q_base_size(robot)
    payload = {"format": _FORMAT}
    if robot.rigid:
        payload["platform"] = "rigid"
    for name, params in params_by_name.items():
        if name not in _KEYS:
            raise ValueError(
                f"save_params: observer expected one of {OBSERVER_NAMES}, got {name!r}"
            )
        form = params.formulation._asdict()
        if tuple(form) != _KEYS[name]:
            raise ValueError(
                f"{name}: expected formulation parameters {_KEYS[name]}, got {tuple(form)}"
            )
        q = np.diagonal(np.asarray(params.Q))
        if q.shape[0] < base:
            raise ValueError(f"{name}: Q has {q.shape[0]} rows, expected at least {base}")
        entry = {k: float(v) for k, v in form.items()}
        entry["q_diag"] = [float(v) for v in q[:base]]
        entry["r_diag"] = [float(v) for v in np.diagonal(np.asarray(params.R))]
        payload[name] = entry
    Path(path).write_text(json.dumps(payload, indent=2) + "\n")


def _positive(src: str, name: str, key: str, value):
    values = value if isinstance(value, list) else [value]
    ok = bool(values) and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) and v > 0
        for v in values
    )
    if not ok:
        raise ParamsFileError(f"{src}: {name}.{key}: expected positive numbers, got {value}")
    return value


def _read(path) -> dict:
    src = str(path)
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ParamsFileError(f"{src}: no such parameters file") from None
    except json.JSONDecodeError as err:
        raise ParamsFileError(f"{src}: not valid JSON ({err})") from None
    if not isinstance(data, dict) or data.get("format") != _FORMAT:
        raise ParamsFileError(f'{src}: format: expected "{_FORMAT}"')
    unknown = set(data) - {"format", "platform", *OBSERVER_NAMES}
    if unknown:
        raise ParamsFileError(f"{src}: unknown keys {sorted(unknown)}; expected {OBSERVER_NAMES}")
    if "platform" in data and data["platform"] != "rigid":
        raise ParamsFileError(f'{src}: platform: expected "rigid", got {data["platform"]!r}')
    return data


def _check_platform(src: str, data: dict, robot: Robot) -> None:
    """A rigid platform's file for a rigid robot, a point mass's for a point mass."""
    rigid = data.get("platform") == "rigid"
    if rigid == robot.rigid:
        return
    if robot.rigid:
        raise ParamsFileError(
            f'{src}: platform: expected "rigid" ({robot.name} has a rigid platform, whose Q is '
            f"on the tangent space [twist; thetad; dp; dphi; theta]); the file has a point "
            f"mass's parameters"
        )
    raise ParamsFileError(
        f'{src}: platform: the file has a rigid platform\'s parameters ("platform": "rigid"), '
        f"{robot.name} is a point mass"
    )


def _entry(src: str, name: str, entry, robot: Robot, encoders: int | None):
    """The checked ``(formulation values, q_diag, r_diag)`` of one observer of a file."""
    expected = set(_KEYS[name]) | {"q_diag", "r_diag"}
    if not isinstance(entry, dict) or set(entry) != expected:
        got = sorted(entry) if isinstance(entry, dict) else type(entry).__name__
        raise ParamsFileError(f"{src}: {name}: expected keys {sorted(expected)}, got {got}")
    scalars = [float(_positive(src, name, k, entry[k])) for k in _KEYS[name]]
    q = [float(v) for v in _positive(src, name, "q_diag", entry["q_diag"])]
    r = [float(v) for v in _positive(src, name, "r_diag", entry["r_diag"])]
    base = q_base_size(robot)
    where = " (its tangent space)" if robot.rigid else ""
    for key, values, size, what in (
        ("q_diag", q, base, f"for this robot{where}"),
        ("r_diag", r, encoders, "(one per encoder)"),
    ):
        if size is not None and len(values) != size:
            raise ParamsFileError(
                f"{src}: {name}.{key}: expected {size} values {what}, got {len(values)}"
            )
    return scalars, q, r


def load_params(
    path, robot: Robot, defaults: Mapping[str, ObserverParams]
) -> dict[str, ObserverParams]:
    """Read a file written by :func:`save_params` into ``{name: ObserverParams}``.

    Each observer of the file that ``defaults`` has becomes ``defaults[name]`` with its
    formulation parameters, the ``[qd; q]`` block of ``Q`` (``diag(q_diag)``; an augmented
    block is kept) and ``R`` replaced; ``P0`` and ``dt`` stay. Observers absent from the file
    are absent from the result (they keep their defaults). Every entry of the file is checked
    (keys, positive values, ``q_diag`` of ``2 (d + n)`` values for ``robot``, ``r_diag`` of one
    per encoder of ``defaults[name]``). A rigid platform: ``q_diag`` of ``2 num_velocities``
    values on its tangent space (:func:`q_base_size`), from a file with ``"platform": "rigid"``
    (a point mass's file for a rigid robot, or the reverse, is refused).

    Raises:
      ParamsFileError: naming the file, the observer, the key and what was expected.
    """
    src = str(path)
    data = _read(path)
    _check_platform(src, data, robot)
    base = q_base_size(robot)
    out = {}
    for name in OBSERVER_NAMES:
        if name not in data:
            continue
        like = defaults.get(name)
        encoders = None if like is None else int(np.shape(like.R)[-1])
        scalars, q, r = _entry(src, name, data[name], robot, encoders)
        if like is None:
            continue
        if tuple(like.formulation._fields) != _KEYS[name]:
            raise ParamsFileError(
                f"{src}: {name}: the defaults' formulation has {like.formulation._fields}, the "
                f"file {_KEYS[name]}"
            )
        dtype = like.Q.dtype
        form = type(like.formulation)(*(jnp.asarray(v, dtype) for v in scalars))
        Q = like.Q.at[:base, :base].set(jnp.diag(jnp.asarray(q, dtype)))
        out[name] = dataclasses.replace(
            like, formulation=form, Q=Q, R=jnp.diag(jnp.asarray(r, dtype))
        )
    return out
