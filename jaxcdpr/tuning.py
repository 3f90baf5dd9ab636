"""Tuning the observers by gradient: optax on the RMS error (or the innovations' likelihood).

The paper tunes ``alpha, xi, omega`` / ``chi, phi`` and the noise covariances by trial and error;
here the whole estimation run is differentiated. Positive numbers live in log form
(:class:`TuningParams`) and are mapped to the observer's parameters in one place
(:func:`observer_parameters`).

With the nominal masses the observer's model equals the "real system" up to the Euler step, so
shrinking ``Q`` keeps lowering the error with no optimum. The loss therefore averages over a
batch of mass-perturbed observer models (the paper's Table 3 law by default), which makes the
optimum a real trade-off between trusting the model and trusting the encoders.

Gradients flow through the full ``lax.scan`` of the EKF with ``jax.checkpoint`` on each step:
the backward pass stores only ``(x, P)`` per step and recomputes the rest, about one extra
forward pass of compute (measured here: no slower than without, 0.7 s per gradient of 8 draws
x 2001 steps on a 2-core CPU) for memory linear in the horizon with a small constant.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array

from jaxcdpr.formulations.base import BaumgarteParams, PenaltyParams
from jaxcdpr.metrics import rms
from jaxcdpr.observers import (
    OBSERVER_NAMES,
    ObserverConfig,
    observer_model,
    rest_state,
    run_any_observer,
    split_estimate,
)
from jaxcdpr.robot import Robot
from jaxcdpr.simulate import SimulationResult

__all__ = [
    "TRAINABLE",
    "TuningParams",
    "Motion",
    "TuneResult",
    "motion_data",
    "init_params",
    "observer_parameters",
    "tuned_config",
    "rms_per_coordinate",
    "rms_loss",
    "nll_loss",
    "tune",
    "save_params",
    "load_params",
    "ParamsFileError",
    "natural_params",
    "natural_history",
]

#: The formulation parameters of each observer.
_KEYS = {"EKF-P": ("alpha", "xi", "omega"), "EKF-UK": ("chi", "phi")}
#: Names of the tunable parameters of each observer.
TRAINABLE = {name: keys + ("Q", "R") for name, keys in _KEYS.items()}


class TuningParams(NamedTuple):
    """Unconstrained tunable parameters (natural logs of positive numbers).

    Attributes:
      log_alpha, log_xi, log_omega: penalty parameters (EKF-P).
      log_chi, log_phi: Baumgarte parameters (EKF-UK).
      log_q: ``(2 (d + n),)`` log-diagonal of ``Q`` (per step).
      log_r: ``(n_e,)`` log-diagonal of ``R``.
    """

    log_alpha: Array
    log_xi: Array
    log_omega: Array
    log_chi: Array
    log_phi: Array
    log_q: Array
    log_r: Array


class Motion(NamedTuple):
    """One recorded motion to tune or validate on (all arrays over time ``T``).

    Attributes: ``thetas (T, n)`` encoder readings, ``taus (T, n)`` torques,
    ``p_true, v_true (T, d)`` reference position and velocity, ``p_start (d,)``.
    """

    thetas: Array
    taus: Array
    p_true: Array
    v_true: Array
    p_start: Array


def motion_data(truth: SimulationResult, d: int, p_start=None) -> Motion:
    """A :class:`Motion` from a simulated run (starting at rest at its first position)."""
    p_start = truth.q[0, :d] if p_start is None else jnp.asarray(p_start)
    return Motion(truth.theta_measured, truth.tau, truth.q[:, :d], truth.qd[:, :d], p_start)


def init_params(robot: Robot, config: ObserverConfig) -> TuningParams:
    """The unconstrained form of an :class:`ObserverConfig`'s parameters."""
    Q, R = config.noise(robot)
    pen, bg = config.penalty, config.baumgarte
    log = lambda v: jnp.log(jnp.asarray(v, dtype=robot.mass.dtype))  # noqa: E731
    return TuningParams(
        log(pen.alpha), log(pen.xi), log(pen.omega), log(bg.chi), log(bg.phi),
        jnp.log(jnp.diagonal(Q)), jnp.log(jnp.diagonal(R)),
    )  # fmt: skip


def observer_parameters(params: TuningParams):
    """The one mapping from unconstrained to observer parameters.

    Returns:
      ``(PenaltyParams, BaumgarteParams, Q, R)``.
    """
    e = jnp.exp
    return (
        PenaltyParams(e(params.log_alpha), e(params.log_xi), e(params.log_omega)),
        BaumgarteParams(e(params.log_chi), e(params.log_phi)),
        jnp.diag(e(params.log_q)),
        jnp.diag(e(params.log_r)),
    )


def tuned_config(
    params: TuningParams, config: ObserverConfig, robot: Robot, name: str | None = None
) -> ObserverConfig:
    """An :class:`ObserverConfig` carrying tuned parameters (plain floats, hashable).

    With ``name``, only that observer's formulation parameters are taken from ``params`` (the
    other's stay exactly as in ``config``). The entries of ``Q`` beyond ``[qd; q]`` (augmented
    observers) become ``q_payload`` or ``q_force`` (their mean, if several).
    """
    pen, bg = jax.tree.map(float, observer_parameters(params)[:2])
    q = np.exp(np.asarray(params.log_q))
    base = 2 * robot.num_coordinates
    tuned = dataclasses.replace(
        config,
        penalty=config.penalty if name == "EKF-UK" else PenaltyParams(*pen),
        baumgarte=config.baumgarte if name == "EKF-P" else BaumgarteParams(*bg),
        q_diag=tuple(float(v) for v in q[:base]),
        r_diag=tuple(float(v) for v in np.exp(np.asarray(params.log_r))),
    )
    if q.shape[0] > base:
        key = "q_payload" if config.estimate == "payload" else "q_force"
        tuned = dataclasses.replace(tuned, **{key: float(np.mean(q[base:]))})
    return tuned


def _run(name, params, model, data, config, dt):
    pen, bg, Q, R = observer_parameters(params)
    accel, _ = observer_model(name, config)
    form = pen if name == "EKF-P" else bg
    x0 = rest_state(model, data.p_start)
    x0, P0 = config.prior(model, x0, config.p0 * jnp.eye(x0.shape[0], dtype=x0.dtype))
    return run_any_observer(
        accel, model, form, Q, R, config.select(data.thetas), data.taus, dt, x0, P0,
        augment=config.estimate, encoders=config.encoders, linearization=config.linearization,
        checkpoint=True,
    )  # fmt: skip


def rms_per_coordinate(name, params, models, data, config, dt) -> Array:
    """RMS errors ``(draws, 2 d)`` (``x, y, z, vx, vy, vz``) of observer ``name`` per model.

    Args:
      models: a batched robot (leading draw axis), e.g. :func:`jaxcdpr.sweep.draw_models`.
    """
    d = data.p_true.shape[-1]

    def one(model):
        qd, q, _ = split_estimate(model, _run(name, params, model, data, config, dt).means)
        return jnp.concatenate([rms(q[:, :d] - data.p_true), rms(qd[:, :d] - data.v_true)])

    return jax.vmap(one)(models)


def rms_loss(
    params: TuningParams,
    name: str,
    models: Robot,
    data: Motion,
    config: ObserverConfig,
    dt,
    *,
    coordinates: Sequence[int] | None = None,
    scales=(1e-4, 1e-3),
) -> Array:
    """Mean normalised RMS error over a batch of observer models.

    Each coordinate's RMS is divided by its unit (``scales = (position m, velocity m/s)``, the
    size of a good estimate's error on the paper robot), then averaged over ``coordinates``
    (indices into ``x, y, z, vx, vy, vz``; default all) and over the models.
    """
    d = data.p_true.shape[-1]
    unit = jnp.concatenate([jnp.full((d,), scales[0]), jnp.full((d,), scales[1])])
    errors = rms_per_coordinate(name, params, models, data, config, dt) / unit
    if coordinates is not None:
        errors = errors[:, jnp.asarray(coordinates)]
    return jnp.mean(errors)


def nll_loss(
    params: TuningParams, name: str, models: Robot, data: Motion, config: ObserverConfig, dt
) -> Array:
    """Negative log-likelihood of the innovations per step, averaged over the models.

    Needs no ground truth (only ``data.thetas`` and ``data.taus``), so it can tune on logs of a
    real robot.
    """
    steps = data.thetas.shape[0]
    ll = jax.vmap(lambda m: _run(name, params, m, data, config, dt).log_likelihood)(models)
    return -jnp.mean(ll) / steps


class TuneResult(NamedTuple):
    """The outcome of :func:`tune`.

    Attributes:
      params: the tuned :class:`TuningParams`.
      losses: ``(steps + 1,)`` loss before each step and after the last.
      history: ``(steps + 1,)`` stacked :class:`TuningParams` along the run.
    """

    params: TuningParams
    losses: np.ndarray
    history: TuningParams


def _mask(name: str, trainable: Sequence[str] | None) -> TuningParams:
    allowed = TRAINABLE[name]
    chosen = allowed if trainable is None else tuple(trainable)
    bad = [t for t in chosen if t not in allowed]
    if bad:
        raise ValueError(f"trainable: {name} tunes {allowed}, got {bad}")
    on = lambda key: 1.0 if key in chosen else 0.0  # noqa: E731
    return TuningParams(on("alpha"), on("xi"), on("omega"), on("chi"), on("phi"), on("Q"), on("R"))


def tune(
    name: str,
    models: Robot,
    data: Motion,
    config: ObserverConfig,
    dt,
    *,
    init: TuningParams | None = None,
    steps: int = 60,
    learning_rate: float = 0.05,
    trainable: Sequence[str] | None = None,
    loss: str = "rms",
    optimizer: optax.GradientTransformation | None = None,
    progress: Callable[[int, int, float], None] | None = None,
) -> TuneResult:
    """Tune observer ``name`` by gradient descent on a loss over a batch of observer models.

    Args:
      name: ``"EKF-P"`` or ``"EKF-UK"``.
      models: batched observer models (e.g. Table 3 draws; see the module docstring for why).
      data: the training :class:`Motion`.
      config: the starting point (and the options: encoders, linearization, UK method).
      dt: sample time, s.
      init: starting parameters; default :func:`init_params` of ``config``.
      steps: optimizer steps (the run is capped by steps).
      learning_rate: Adam's step size on the log parameters.
      trainable: which of :data:`TRAINABLE` ``[name]`` to tune; default all of them.
      loss: ``"rms"`` (:func:`rms_loss`, needs ground truth) or ``"nll"`` (:func:`nll_loss`).
      optimizer: an optax transformation instead of Adam.
      progress: called as ``progress(step, steps, loss)``.
    """
    if steps < 0:
        raise ValueError(f"steps: expected a non-negative integer, got {steps}")
    if loss not in ("rms", "nll"):
        raise ValueError(f"loss: expected 'rms' or 'nll', got {loss!r}")
    robot0 = jax.tree.map(lambda x: x[0], models)
    params = init_params(robot0, config) if init is None else init
    mask = _mask(name, trainable)
    opt = optax.adam(learning_rate) if optimizer is None else optimizer
    objective = rms_loss if loss == "rms" else nll_loss
    value_and_grad = jax.value_and_grad(lambda p: objective(p, name, models, data, config, dt))

    @jax.jit
    def step(params, state):
        value, grads = value_and_grad(params)
        grads = jax.tree.map(lambda g, m: g * m, grads, mask)
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state, value

    state = opt.init(params)
    losses, history = [], [params]
    for k in range(steps):
        params, state, value = step(params, state)
        losses.append(float(value))
        history.append(params)
        if progress is not None:
            progress(k + 1, steps, losses[-1])
    losses.append(float(jax.jit(lambda p: objective(p, name, models, data, config, dt))(params)))
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *history)
    return TuneResult(params, np.asarray(losses), stacked)


class ParamsFileError(ValueError):
    """A tuned-parameters file that cannot be used."""


def save_params(path, configs: dict[str, ObserverConfig]) -> None:
    """Write tuned observer parameters as JSON (what ``jaxcdpr tune --save`` writes).

    Format: ``{"format": "jaxcdpr-params/1", "EKF-P": {"alpha", "xi", "omega", "q_diag",
    "r_diag"}, "EKF-UK": {"chi", "phi", "q_diag", "r_diag"}}``; ``q_diag`` is the diagonal of
    ``Q`` per step on ``x = [qd; q]``, ``r_diag`` that of ``R`` over the encoders.
    """
    payload = {"format": "jaxcdpr-params/1"}
    for name, cfg in configs.items():
        form = cfg.penalty if name == "EKF-P" else cfg.baumgarte
        entry = {k: float(getattr(form, k)) for k in _KEYS[name]}
        if cfg.q_diag is None or cfg.r_diag is None:
            raise ValueError(f"{name}: save_params needs explicit q_diag and r_diag")
        entry["q_diag"] = list(cfg.q_diag)
        entry["r_diag"] = list(cfg.r_diag)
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


def load_params(
    path, base: ObserverConfig | None = None, robot: Robot | None = None
) -> dict[str, ObserverConfig]:
    """Read a file written by :func:`save_params` into ``{name: ObserverConfig}``.

    Observers absent from the file are absent from the result (they keep their defaults).
    With ``robot``, the lengths of ``q_diag`` and ``r_diag`` are checked against it (and
    ``base.encoders``).

    Raises:
      ParamsFileError: naming the file, the key and what was expected.
    """
    base = ObserverConfig() if base is None else base
    src = str(path)
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ParamsFileError(f"{src}: no such parameters file") from None
    except json.JSONDecodeError as err:
        raise ParamsFileError(f"{src}: not valid JSON ({err})") from None
    if not isinstance(data, dict) or data.get("format") != "jaxcdpr-params/1":
        raise ParamsFileError(f'{src}: format: expected "jaxcdpr-params/1"')
    unknown = set(data) - {"format", *OBSERVER_NAMES}
    if unknown:
        raise ParamsFileError(f"{src}: unknown keys {sorted(unknown)}; expected {OBSERVER_NAMES}")
    out = {}
    for name in OBSERVER_NAMES:
        if name not in data:
            continue
        entry = data[name]
        expected = set(_KEYS[name]) | {"q_diag", "r_diag"}
        if not isinstance(entry, dict) or set(entry) != expected:
            got = sorted(entry) if isinstance(entry, dict) else type(entry).__name__
            raise ParamsFileError(f"{src}: {name}: expected keys {sorted(expected)}, got {got}")

        scalars = [float(_positive(src, name, k, entry[k])) for k in _KEYS[name]]
        q = tuple(float(v) for v in _positive(src, name, "q_diag", entry["q_diag"]))
        r = tuple(float(v) for v in _positive(src, name, "r_diag", entry["r_diag"]))
        if name == "EKF-P":
            cfg = dataclasses.replace(base, penalty=PenaltyParams(*scalars))
        else:
            cfg = dataclasses.replace(base, baumgarte=BaumgarteParams(*scalars))
        out[name] = dataclasses.replace(cfg, q_diag=q, r_diag=r)
        if robot is not None:
            try:
                out[name].noise(robot)
            except ValueError as err:
                raise ParamsFileError(f"{src}: {name}.{err}") from None
    return out


def natural_params(name: str, params: TuningParams) -> dict:
    """The tunable parameters of observer ``name`` in natural units (plain floats and lists)."""
    pen, bg, Q, R = observer_parameters(params)
    form = pen if name == "EKF-P" else bg
    out = {k: float(getattr(form, k)) for k in _KEYS[name]}
    out["q_diag"] = [float(v) for v in jnp.diagonal(Q)]
    out["r_diag"] = [float(v) for v in jnp.diagonal(R)]
    return out


def natural_history(name: str, history: TuningParams) -> dict[str, np.ndarray]:
    """Trajectories ``(steps + 1, ...)`` of the tunable parameters in natural units."""
    out = {k: np.exp(np.asarray(getattr(history, "log_" + k))) for k in _KEYS[name]}
    out["q_diag"] = np.exp(np.asarray(history.log_q))
    out["r_diag"] = np.exp(np.asarray(history.log_r))
    return out
