"""The measurement update of a filter step (:func:`jaxcdpr.filtering.filter_step`): the
encoders' selection update with its innovation gate (:func:`encoder_update`, the rule of
``docs/inertial.md``), then the other sensors fused in groups (:func:`update_plan`,
:func:`fused_update`), each reading gated against the prior (:func:`gate_readings`,
:func:`gate_sensors`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr.ekf import Update, update_linearized, update_selection
from jaxcdpr.linalg import UNROLL_COFACTOR
from jaxcdpr.linalg import small_matmul as _matmul
from jaxcdpr.linalg import small_matvec as _matvec
from jaxcdpr.measurements import (
    SensorModel,
    sensor_slices,
)
from jaxcdpr.model import measurement_indices
from jaxcdpr.options import (
    ObserverOptions,
    encoder_noise,
    sensor_sizes,
)
from jaxcdpr.robot import Robot

if TYPE_CHECKING:  # the type of the prior only (filtering imports this module)
    from jaxcdpr.filtering import FilterState

__all__ = [
    "READMIT_TIME",
    "gate_readings",
    "gate_sensors",
    "update_plan",
    "encoder_update",
    "fused_update",
]

#: How long an encoder's readings may be rejected in a row by the innovation gate while
#: another encoder is used before they are re-admitted (with the covariance re-located), s.
READMIT_TIME = 0.25


def gate_readings(theta: Array, mean: Array, cov: Array, idx, R: Array, gate) -> Array:
    """Innovation gating: ``theta`` with each reading NaN (missing) whose innovation exceeds
    ``gate`` standard deviations of its prediction, ``|y_i - x_i| > gate sqrt(P_ii + R_ii)``.

    Each encoder is tested on its own (a chi-square test with one degree of freedom: ``gate =
    5`` rejects a consistent reading with probability 5.7e-7), so one glitching encoder does
    not take the others with it. ``gate = None``: ``theta`` unchanged.
    """
    if gate is None:
        return theta
    idx = jnp.asarray(idx)
    variance = jnp.diagonal(cov)[idx] + jnp.diagonal(R)
    z2 = (theta - mean[idx]) ** 2 / variance
    return jnp.where(z2 <= gate**2, theta, jnp.nan)


def gate_sensors(y: Array, model: SensorModel, cov: Array, R: Array, gate) -> Array:
    """:func:`gate_readings` for the other sensors: each component of ``y`` NaN whose
    innovation exceeds ``gate sqrt((H P H^T)_ii + R_ii)`` at the prior (``model``: the stacked
    prediction and Jacobian, ``R`` the stacked noise); ``gate = None``: ``y`` unchanged."""
    if gate is None:
        return y
    H = model.jacobian
    variance = jnp.sum(H * _matmul(H, cov), axis=-1) + jnp.diagonal(R)
    z2 = (y - model.value) ** 2 / variance
    return jnp.where(z2 <= gate**2, y, jnp.nan)


def update_plan(robot: Robot, opts: ObserverOptions) -> tuple[bool, tuple[tuple[str, ...], ...]]:
    """How the other sensors are fused (static): whether the tracker (a selection of the state,
    like the encoders) joins the encoders' update, and the groups of the others updated
    together, each of at most ``UNROLL_COFACTOR`` components, consecutive in canonical order.

    The innovation covariance of each update is then inverted by its cofactors (no LAPACK
    call in the step, see :mod:`jaxcdpr.estimation`, and no unrolled Cholesky): measured on
    the paper robot, four updates of 3-4 rows cost less than two of 7 (whose 7 x 7 unrolled
    Cholesky costs about three 4-row updates)."""
    sizes = sensor_sizes(robot)
    ne = len(opts.encoder_indices(robot))
    joined = "position" in opts.sensors and ne + robot.d <= UNROLL_COFACTOR
    groups, current, size = [], [], 0
    for name in opts.sensors:
        if name == "position" and joined:
            continue
        if current and size + sizes[name] > UNROLL_COFACTOR:
            groups.append(tuple(current))
            current, size = [], 0
        current.append(name)
        size += sizes[name]
    return joined, tuple(groups) + ((tuple(current),) if current else ())


def encoder_update(robot, opts, params, state, theta, y=None) -> tuple[Update, Array, Array]:
    """The encoders' selection update (with the tracker when it joins, :func:`update_plan`),
    gated so that a reading is judged against the other sensors (the rule of
    ``docs/inertial.md``):

    1. each reading against the prior (:func:`gate_readings`), the accepted ones update it;
    2. each reading rejected in 1 again against that posterior: a reading the other encoders
       (and the tracker) now agree with is used (it was the prior that was off, e.g. after a
       model error, not the reading);
    3. a reading still rejected after ``READMIT_TIME`` s of rejections in a row while another
       encoder is used is re-admitted with the covariance of ``[qd; q]`` inflated by
       ``params.P0``'s (the observer re-locates: the start's tolerance).

    Returns ``(update, readings used (NaN: missing or rejected), rejected times (ne,) or
    None)``. Without a gate, one update with every reading. The update's encoder noise is
    :func:`jaxcdpr.options.encoder_noise` (``params.R`` but with ``"dwell"`` quantization), the
    gate's ``params.R``.
    """
    idx = measurement_indices(robot, opts)
    slices = sensor_slices(robot, opts)
    joined = opts.sensors and update_plan(robot, opts)[0]
    R = encoder_noise(robot, opts, params, state.mean)  # params.R unless "dwell"
    extra = ()
    if joined:
        k = robot.num_coordinates
        extra = tuple(range(k, k + robot.d))
        R = jax.scipy.linalg.block_diag(R, params.R_position)

    def update(mean, cov, readings):
        full = jnp.concatenate([readings, y[slices["position"]]]) if joined else readings
        if not joined:
            return update_selection(mean, cov, full, idx, R)
        return update_selection(mean, cov, full, idx + extra, R)

    if opts.gate is None:
        return update(state.mean, state.covariance, theta), theta, None
    first = gate_readings(theta, state.mean, state.covariance, idx, params.R, opts.gate)
    up = update(state.mean, state.covariance, first)
    rejected = jnp.isfinite(theta) & ~jnp.isfinite(first)
    second = gate_readings(
        jnp.where(rejected, theta, jnp.nan), up.mean, up.covariance, idx, params.R, opts.gate
    )
    others = jnp.sum(jnp.isfinite(first)) - jnp.isfinite(first) > 0  # another encoder used
    readmit = rejected & ~jnp.isfinite(second) & others
    readmit = readmit & (state.rejected + params.dt >= READMIT_TIME)
    base = 2 * robot.num_coordinates
    relocate = jnp.zeros_like(params.P0).at[:base, :base].set(params.P0[:base, :base])
    cov = up.covariance + jnp.where(jnp.any(readmit), 1.0, 0.0) * relocate
    late = jnp.where(jnp.isfinite(second) | readmit, theta, jnp.nan)
    nan_extra = jnp.full((len(extra),), jnp.nan, theta.dtype)
    full = jnp.concatenate([late, nan_extra]) if joined else late
    up2 = update_selection(up.mean, cov, full, idx + extra, R)
    used = jnp.where(jnp.isfinite(first), first, late)
    still = jnp.isfinite(theta) & ~jnp.isfinite(used)
    times = jnp.where(
        still, state.rejected + params.dt, jnp.where(jnp.isfinite(theta), 0.0, state.rejected)
    )
    up2 = up2._replace(nis=up.nis + up2.nis, log_likelihood=up.log_likelihood + up2.log_likelihood)
    return up2, used, times


def fused_update(robot, opts, params, prior: FilterState, up: Update, y, model, rejected=None):
    """The other sensors' updates after the encoders' (``up``): one linearised update per
    group (:func:`update_plan`), each linearised at the prior: the predicted reading
    ``h(x_prior) + H (x - x_prior)``. For independent noises that is the joint update (to
    rounding); NIS and log-likelihoods add up to the joint ones (the innovations' chain
    rule). With a gate, the model-derived readings (load cells, accelerometer: ``h(x, u)``
    of the model) are gated against the state after the encoders' update, sensor by sensor:
    they never judge the encoders, and while an encoder is being rejected (``rejected``, the
    times of :func:`encoder_update`, above zero) they are not used: a contradiction between
    the encoders and the model's prediction is the model's. Returns ``(update, y gated)``."""
    slices = sensor_slices(robot, opts)
    _, groups = update_plan(robot, opts)
    if opts.gate is not None:
        # sensor by sensor: each one's test is then the same program whatever the others
        # (a column with every cell empty gives the same numbers as no column, to the bit)
        parts = []
        for name, sl in slices.items():
            if name == "position":  # model-free: gated at the prior already (_step_parts)
                parts.append(y[sl])
                continue
            H = model.jacobian[sl]
            one = SensorModel(model.value[sl] + _matvec(H, up.mean - prior.mean), H)
            R = getattr(params, f"R_{name}")
            gated = gate_sensors(y[sl], one, up.covariance, R, opts.gate)
            if rejected is not None:
                gated = jnp.where(jnp.any(rejected > 0), jnp.nan, gated)
            parts.append(gated)
        y = jnp.concatenate(parts)
    nis, ll = up.nis, up.log_likelihood
    for group in groups:
        rows = slice(slices[group[0]].start, slices[group[-1]].stop)
        R = jax.scipy.linalg.block_diag(*(getattr(params, f"R_{name}") for name in group))
        H = model.jacobian[rows]
        y_hat = model.value[rows] + _matvec(H, up.mean - prior.mean)
        up = update_linearized(up.mean, up.covariance, y[rows], y_hat, H, R)
        nis, ll = nis + up.nis, ll + up.log_likelihood
    return up._replace(nis=nis, log_likelihood=ll), y
