"""The observer as a filter you can step: ``filter_init``, ``filter_step``, ``filter_run``.

One step, used by everything (a control loop, a chunked log, a sweep, tuning): update with the
encoder angles of sample ``k`` (NaN components are missing) and with the other sensors of
``opts.sensors`` (load cells, accelerometer, tracker: :mod:`jaxcdpr.measurements`), report the
estimate after that measurement, then predict to ``k + 1`` under ``tau_k`` (SPEC sections 3
and 5).

The other sensors are fused in sequential updates after the encoders', all linearised at the
prior ``x_{k|k-1}`` (each one's predicted reading carried to the updated mean by its
Jacobian), in groups of at most ``UNROLL_COFACTOR`` rows (one per sensor on the paper robot;
the tracker joins the encoders' selection update where it fits), so that each innovation
covariance is inverted by its cofactors (a sensor of more rows, the load cells of a robot of
more than 4 cables, is one update of its own: no LAPACK call in the step up to 8 cables). For
independent noises that equals one joint update with the stacked measurement, to rounding
(``tests/test_sensors.py``).

:func:`filter_run` is a ``lax.scan`` of :func:`filter_step`; :class:`Estimator` wraps the step
for a real-time loop (compiled once, NumPy in and out).

All functions are pure and take ``(robot, opts, params, ...)``: ``opts``
(:class:`~jaxcdpr.options.ObserverOptions`) is static under ``jax.jit``; the robot and
``params`` (:class:`~jaxcdpr.options.ObserverParams`) are pytrees of arrays that ``jax.grad``
and ``jax.vmap`` reach.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcdpr.ekf import Update, predict_covariance, update_linearized, update_selection
from jaxcdpr.linalg import UNROLL_COFACTOR
from jaxcdpr.linalg import small_matmul as _matmul
from jaxcdpr.linalg import small_matvec as _matvec
from jaxcdpr.measurements import (
    SensorModel,
    SensorReadings,
    sensor_model,
    sensor_slices,
    stack_readings,
)
from jaxcdpr.model import measurement_indices, rest_state, transition
from jaxcdpr.options import (
    SENSORS,
    ObserverOptions,
    ObserverParams,
    check_params,
    sensor_sizes,
    state_size,
)
from jaxcdpr.robot import Robot

__all__ = [
    "READMIT_TIME",
    "FilterState",
    "Estimate",
    "FilterRun",
    "filter_init",
    "filter_step",
    "gate_readings",
    "gate_sensors",
    "filter_run",
    "Estimator",
    "run_from_rest",
    "process_noise",
]


#: How long an encoder's readings may be rejected in a row by the innovation gate while
#: another encoder is used before they are re-admitted (with the covariance re-located), s.
READMIT_TIME = 0.25


class FilterState(NamedTuple):
    """What the filter carries from sample to sample: the prior of the next sample.

    Attributes:
      mean: ``(nx,)`` ``x_{k|k-1}``.
      covariance: ``(nx, nx)`` ``P_{k|k-1}``.
      torque: ``(n,)`` the torques of the previous sample, N m, under which the load cells
        and the accelerometer read the next sample (SPEC section 3); NaN before the first
        sample (which then reads under its own torques). ``None`` for an observer without
        those sensors (nothing reads it) or a state built by hand (as NaN).
      accel: ``(2, d)`` for ``motion="inertial"``: the last accelerometer sample (held while
        the rows have none) and the previous row's (NaN if it had none), m/s^2
        (:mod:`jaxcdpr.inertial`); ``None`` otherwise.
      rejected: ``(ne,)`` with an innovation gate: for how long each encoder's readings have
        been rejected in a row, s (:data:`READMIT_TIME`); ``None`` without a gate.
    """

    mean: Array
    covariance: Array
    torque: Array | None = None
    accel: Array | None = None
    rejected: Array | None = None


class Estimate(NamedTuple):
    """The estimate after the measurement of one sample.

    Attributes:
      mean: ``(nx,)`` ``x_{k|k} = [qd; q; a]``.
      variance: ``(nx,)`` diagonal of ``P_{k|k}``.
      nis: ``()`` normalised innovation squared (zero without a measurement).
      tensions: ``(n,)`` the model's cable tensions at ``x_{k|k}`` under ``tau_k``, N.
      log_likelihood: ``()`` log-density of the observed innovation.
      used: ``(ne + ns,)`` 1 for each reading the update used, 0 where it was missing or
        rejected by the innovation gate (``ObserverOptions.gate``): the encoders, then the
        components of ``opts.sensors`` in their canonical order (``(ne,)`` without them).
    """

    mean: Array
    variance: Array
    nis: Array
    tensions: Array
    log_likelihood: Array
    used: Array


class FilterRun(NamedTuple):
    """:class:`Estimate` fields stacked over the ``T`` samples of a run (``means (T, nx)``, ...),
    and the filtered covariances ``(T, nx, nx)`` if asked for (else ``None``)."""

    means: Array
    variances: Array
    nis: Array
    tensions: Array
    log_likelihood: Array
    used: Array
    covariances: Array | None = None


def filter_init(
    robot: Robot, opts: ObserverOptions, params: ObserverParams, x0: Array
) -> FilterState:
    """The filter's state before the first sample: mean ``x0``, covariance ``params.P0``.

    Args:
      x0: ``(2 (d + n),)`` prior mean of ``[qd; q]`` (e.g. :func:`jaxcdpr.rest_state`), the
        augmented entries then start at zero; or the whole ``(nx,)`` state. A rigid platform:
        :func:`jaxcdpr.rigid_observer.rigid_filter_init` (``x0`` a ``rigid_state``).
    """
    if robot.rigid:  # the error-state filter of a rigid platform (static)
        return _rigid().rigid_filter_init(robot, opts, params, x0)
    check_params(robot, opts, params)
    nx = state_size(robot, opts)
    x0 = jnp.asarray(x0, params.P0.dtype)
    if x0.shape[-1] not in (2 * robot.num_coordinates, nx):
        base = 2 * robot.num_coordinates
        raise ValueError(f"x0: expected {base} or {nx} entries, got {x0.shape}")
    pad = jnp.zeros((nx - x0.shape[-1],), x0.dtype)
    return _with_torque(robot, opts, FilterState(jnp.concatenate([x0, pad]), params.P0))


def _rigid():
    # the rigid platform's error-state filter (imported here: it builds on this module)
    from jaxcdpr import rigid_observer

    return rigid_observer


def _with_torque(robot: Robot, opts: ObserverOptions, state: FilterState) -> FilterState:
    # An observer with the other sensors carries the previous torques (NaN: none yet), an
    # inertial one the last accelerometer samples (NaN: none yet), a gated one for how long
    # each encoder has been rejected.
    dtype = state.mean.dtype
    if opts.sensors and state.torque is None:
        state = state._replace(torque=jnp.full((robot.n,), jnp.nan, dtype))
    if opts.motion == "inertial" and state.accel is None:
        state = state._replace(accel=jnp.full((2, robot.d), jnp.nan, dtype))
    if opts.gate is not None and state.rejected is None:
        ne = len(opts.encoder_indices(robot))
        state = state._replace(rejected=jnp.zeros((ne,), dtype))
    return state


def _reading_torque(state: FilterState, tau: Array) -> Array:
    """The torques the sensors read under: the previous sample's, on the first sample its own
    (``where``, not arithmetic, on the NaN: no NaN reaches a gradient)."""
    if state.torque is None:
        return tau
    return jnp.where(jnp.isnan(state.torque), tau, state.torque)


def encoder_readings(robot: Robot, opts: ObserverOptions, theta: Array) -> Array:
    """The readings of the encoders of ``opts`` from ``theta``, ``(..., ne)``: one per encoder
    read (returned as given) or one per motor (the read ones selected); else ValueError."""
    enc = opts.encoder_indices(robot)
    if theta.shape[-1] == len(enc):
        return theta
    if theta.shape[-1] == robot.n:
        return theta[..., jnp.asarray(enc)]
    raise ValueError(
        f"theta: expected {len(enc)} readings (the encoders {enc}) or {robot.n} (every motor), "
        f"got {theta.shape[-1]}"
    )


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
    None)``. Without a gate, one update with every reading.
    """
    idx = measurement_indices(robot, opts)
    slices = sensor_slices(robot, opts)
    joined = opts.sensors and update_plan(robot, opts)[0]
    R = params.R
    extra = ()
    if joined:
        k = robot.num_coordinates
        extra = tuple(range(k, k + robot.d))
        R = jax.scipy.linalg.block_diag(params.R, params.R_position)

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


def _fused_update(robot, opts, params, prior: FilterState, up: Update, y, model, rejected=None):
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


def process_noise(params: ObserverParams, dt=None) -> Array:
    """The process noise of one step of length ``dt`` (s): ``Q dt / params.dt``.

    ``params.Q`` is the noise of one nominal step ``params.dt``; a step ``m`` times as long (a
    log row after a dropped one, jitter) gets ``m`` times as much, so a gap of ``m`` nominal
    steps predicts with the noise of ``m`` of them. That is exact for the random walks (the
    augmented entries, and any white-noise rate: their variance grows linearly with time) and
    the first order for the velocity and position blocks, whose ``m`` steps would also couple
    through the transition (a relative difference of ``O(dt)`` in those blocks, below the
    margin of their defaults; ``tests/test_real_logs.py`` checks the estimates of a jittered
    log against those of exact steps). ``dt=None``: ``params.Q`` itself (unchanged numbers).

    Args:
      params: the observer's parameters (``Q (nx, nx)``, ``dt ()`` the nominal step, s).
      dt: ``()`` the step's actual length, s, or ``None``.
    """
    if dt is None:
        return params.Q
    return params.Q * (jnp.asarray(dt, params.Q.dtype) / params.dt)


def _step_parts(robot, opts, params, state, theta, tau, y=None, dt=None):
    # The one filter step; also returns the transition's Jacobian (for the smoothers).
    # dt: this row's interval to the next (None: params.dt), the prediction's length.
    if opts.motion == "inertial":
        from jaxcdpr.inertial import inertial_step

        return inertial_step(robot, opts, params, state, theta, tau, y, dt)
    if opts.sensors:
        model = sensor_model(robot, opts, params, state.mean, _reading_torque(state, tau))
        if opts.gate is not None and "position" in opts.sensors:
            # the tracker (model-free) is gated at the prior before it joins the encoders
            sl = sensor_slices(robot, opts)["position"]
            one = SensorModel(model.value[sl], model.jacobian[sl])
            y = y.at[sl].set(
                gate_sensors(y[sl], one, state.covariance, params.R_position, opts.gate)
            )
        up, theta, rejected = encoder_update(robot, opts, params, state, theta, y)
        up, y = _fused_update(robot, opts, params, state, up, y, model, rejected)
    else:
        up, theta, rejected = encoder_update(robot, opts, params, state, theta)
    step = transition(robot, opts, params, up.mean, tau, dt)
    cov = predict_covariance(step.jacobian, up.covariance, process_noise(params, dt))
    used = jnp.isfinite(theta).astype(cov.dtype)
    if opts.sensors:
        used = jnp.concatenate([used, jnp.isfinite(y).astype(cov.dtype)])
    est = Estimate(
        up.mean, jnp.diagonal(up.covariance), up.nis, step.tensions, up.log_likelihood, used
    )
    torque = None if state.torque is None and not opts.sensors else tau
    new = FilterState(step.mean, cov, torque, None, rejected)
    return new, est, up.covariance, step.jacobian.accel_jacobian


def step_with_covariance(robot, opts, params, state, theta, tau, y=None, dt=None):
    """One filter step (:func:`filter_step` on validated inputs), ``(state, estimate,
    covariance)``: the covariance after the update, which a smoother or a benchmark needs.
    ``dt``: this row's interval to the next (``None``: ``params.dt``)."""
    return _step_parts(robot, opts, params, state, theta, tau, y, dt)[:3]


def filter_step(
    robot: Robot,
    opts: ObserverOptions,
    params: ObserverParams,
    state: FilterState,
    theta: Array,
    tau: Array,
    sensors: SensorReadings | None = None,
    dt: Array | float | None = None,
) -> tuple[FilterState, Estimate]:
    """One sample: update with ``theta`` (and ``sensors``), estimate, predict under ``tau``
    (eqs. 25-27).

    Args:
      theta: encoder angles of this sample, rad: one per encoder read (``opts.encoders``), or
        one per motor (the unread ones are ignored); NaN components are missing.
      tau: ``(n,)`` motor torques of this sample, N m, acting until the next sample.
      sensors: readings of the other sensors of this sample
        (:class:`~jaxcdpr.measurements.SensorReadings`, NaN components missing), for the
        sensors of ``opts.sensors`` (a sensor not given: missing); they read under the
        previous sample's torques (``state.torque``).
      dt: ``()`` the time to the next sample, s, over which ``tau`` is held (a real
        controller's log: jitter, dropped rows); ``None``: the nominal ``params.dt``. The
        prediction steps by it and its process noise is :func:`process_noise`.

    Returns:
      ``(state, estimate)``: the prior of the next sample and the :class:`Estimate` of this one.

    Raises:
      ValueError: readings of a sensor not in ``opts.sensors``.

    A rigid platform: :func:`jaxcdpr.rigid_observer.rigid_filter_step`.
    """
    if robot.rigid:
        if sensors is not None:
            raise ValueError("sensors: not yet fused on a rigid platform")
        return _rigid().rigid_filter_step(robot, opts, params, state, theta, tau, dt)
    dtype = params.R.dtype
    theta = encoder_readings(robot, opts, jnp.asarray(theta, dtype))
    y = stack_readings(robot, opts, sensors, dtype)
    state = _with_torque(robot, opts, state)
    dt = None if dt is None else jnp.asarray(dt, dtype)
    tau = jnp.asarray(tau, dtype)
    return step_with_covariance(robot, opts, params, state, theta, tau, y, dt)[:2]


def filter_run(
    robot: Robot,
    opts: ObserverOptions,
    params: ObserverParams,
    state: FilterState,
    thetas: Array,
    taus: Array,
    *,
    sensors: SensorReadings | None = None,
    dts: Array | None = None,
    checkpoint: bool = False,
    covariances: bool = False,
) -> tuple[FilterState, FilterRun]:
    """:func:`filter_step` over ``T`` samples, as a ``lax.scan``.

    Args:
      thetas: ``(T, ne)`` or ``(T, n)`` encoder angles (as :func:`filter_step`), rad.
      taus: ``(T, n)`` torques, N m.
      sensors: the other sensors' readings stacked over the run (``(T, n)``, ``(T, d)``;
        NaN: missing, so a sensor slower than the log is NaN between its samples).
      dts: ``(T,)`` each sample's interval to the next, s (``t_{k+1} - t_k``; the last: to
        the sample after the run), as :func:`filter_step`'s ``dt``; ``None``: every step
        ``params.dt``.
      checkpoint: ``jax.checkpoint`` each step, so a reverse-mode gradient stores only the
        carried state per step (static).
      covariances: also return the filtered covariances ``(T, nx, nx)`` (static).

    Returns:
      ``(state, run)``: the prior of the sample after the last (to continue with the next
      chunk of a log) and the stacked :class:`FilterRun`. A rigid platform:
      :func:`jaxcdpr.rigid_observer.rigid_filter_run`.
    """
    if robot.rigid:
        if sensors is not None:
            raise ValueError("sensors: not yet fused on a rigid platform")
        run = _rigid().rigid_filter_run
        return run(
            robot,
            opts,
            params,
            state,
            thetas,
            taus,
            checkpoint=checkpoint,
            covariances=covariances,
            dts=dts,
        )
    thetas, taus, inputs, state = _run_inputs(robot, opts, params, state, thetas, taus, sensors)
    dts = row_intervals(dts, thetas, params)

    def body(carry, xs):
        inputs, dt = xs
        state, est, cov = step_with_covariance(robot, opts, params, carry, *inputs, dt=dt)
        # One row per step (one write into the stacked outputs, not five), split after.
        row = _pack(est)
        return state, (row, cov) if covariances else (row,)

    body = jax.checkpoint(body) if checkpoint else body
    state, out = jax.lax.scan(body, state, (inputs, dts))
    run = FilterRun(*_unpack(out[0], state.mean.shape[-1], robot.n))
    return state, run._replace(covariances=out[1] if covariances else None)


def _run_inputs(robot, opts, params, state, thetas, taus, sensors):
    # The scanned inputs of a run: (thetas, taus) and the stacked readings of opts.sensors.
    check_params(robot, opts, params)
    dtype = params.R.dtype
    thetas = encoder_readings(robot, opts, jnp.asarray(thetas, dtype))
    taus = jnp.asarray(taus, dtype)
    y = stack_readings(robot, opts, sensors, dtype, batch=thetas.shape[:1])
    inputs = (thetas, taus) if y is None else (thetas, taus, y)
    return thetas, taus, inputs, _with_torque(robot, opts, state)


def row_intervals(dts, thetas, params):
    """The per-row intervals of a run, ``(T,)`` in the filter's dtype (``None`` stays ``None``);
    ValueError unless one interval per sample of ``thetas``."""
    if dts is None:
        return None
    dts = jnp.asarray(dts, params.R.dtype)
    if dts.shape != thetas.shape[:1]:
        raise ValueError(
            f"dts: expected one interval per sample, shape {thetas.shape[:1]}, got {dts.shape}"
        )
    return dts


def run_from_rest(
    model: Robot,
    opts: ObserverOptions,
    params: ObserverParams,
    p_start: Array,
    thetas: Array,
    taus: Array,
    *,
    sensors: SensorReadings | None = None,
    checkpoint: bool = False,
) -> FilterRun:
    """Run an observer over a whole motion that starts at rest at ``p_start`` (traceable).

    ``filter_run`` from ``filter_init`` at :func:`jaxcdpr.model.rest_state` (augmented entries
    at zero, covariance ``params.P0``). Arguments as :func:`filter_run`.
    """
    state = filter_init(model, opts, params, rest_state(model, p_start))
    return filter_run(
        model, opts, params, state, thetas, taus, sensors=sensors, checkpoint=checkpoint
    )[1]


def _pack(est: Estimate) -> Array:
    parts = [est.mean, est.variance, est.nis[..., None], est.log_likelihood[..., None]]
    return jnp.concatenate([*parts, est.tensions, est.used], axis=-1)


def _unpack(rows: Array, nx: int, n: int) -> Estimate:
    mean, variance = rows[..., :nx], rows[..., nx : 2 * nx]
    nis, ll = rows[..., 2 * nx], rows[..., 2 * nx + 1]
    tensions, used = rows[..., 2 * nx + 2 : 2 * nx + 2 + n], rows[..., 2 * nx + 2 + n :]
    return Estimate(mean, variance, nis, tensions, ll, used)


class Linearisation(NamedTuple):
    """Per step ``k`` of a forward pass, what a smoother needs (see
    :mod:`jaxcdpr.smoothing`).

    Attributes:
      filtered_mean, filtered_cov: ``x_{k|k}`` ``(T, nx)`` and ``P_{k|k}`` ``(T, nx, nx)``.
      predicted_mean, predicted_cov: ``x_{k+1|k}`` and ``P_{k+1|k}``, the prediction under
        ``tau_k`` (of the last row: the prior of the sample after the run).
      accel_jacobian: ``(T, k, nx)`` the transition's ``A_k`` (an
        :class:`~jaxcdpr.ekf.EulerJacobian` at ``x_{k|k}``, with step ``params.dt`` or the
        run's ``dts``).
    """

    filtered_mean: Array
    filtered_cov: Array
    predicted_mean: Array
    predicted_cov: Array
    accel_jacobian: Array


def forward_pass(
    robot, opts, params, state, thetas, taus, *, sensors=None, checkpoint=False, dts=None
):
    """:func:`filter_run` (the same :func:`step_with_covariance`) that also returns the
    :class:`Linearisation` of every step: ``(state, run, linearisation)``. ``thetas``,
    ``sensors``, ``dts`` as :func:`filter_run`."""
    thetas, taus, inputs, state = _run_inputs(robot, opts, params, state, thetas, taus, sensors)
    dts = row_intervals(dts, thetas, params)

    def body(carry, xs):
        inputs, dt = xs
        state, est, cov, accel_jac = _step_parts(robot, opts, params, carry, *inputs, dt=dt)
        lin = Linearisation(est.mean, cov, state.mean, state.covariance, accel_jac)
        return state, (est, lin)

    body = jax.checkpoint(body) if checkpoint else body
    state, (est, lin) = jax.lax.scan(body, state, (inputs, dts))
    return state, FilterRun(*est), lin


class Estimator:
    """A filter for a real-time loop: built once, ``update(theta, tau)`` per sample.

    The step is compiled on the first call and reused (no retracing while the shapes stay
    the same); inputs and outputs are NumPy arrays. The robot and the parameters are closed
    over (constants of the compiled step: a call passes only the state and the sample), the
    estimate comes back as one array, split on the host: a call costs the dispatch of one
    small program and one copy, not one per output.

    Args:
      robot, opts, params: as :func:`filter_step`.
      x0: prior mean, as :func:`filter_init`.
    """

    def __init__(self, robot: Robot, opts: ObserverOptions, params: ObserverParams, x0):
        self.robot, self.opts, self.params = robot, opts, params
        self.state = filter_init(robot, opts, params, x0)
        self._enc = np.asarray(opts.encoder_indices(robot))
        self._dtype = np.dtype(params.R.dtype)
        self._nx = self.state.mean.shape[-1]
        sizes = sensor_sizes(robot)
        self._slices = {name: (sl, sizes[name]) for name, sl in sensor_slices(robot, opts).items()}
        self._ns = sum(sizes[name] for name in opts.sensors)

        def step(state, theta, tau, *y, dt=None):
            state, est = step_with_covariance(robot, opts, params, state, theta, tau, *y, dt=dt)[:2]
            return state, _pack(est)

        self._step = jax.jit(step)

    def _sensor_row(self, sensors: SensorReadings | None) -> tuple[np.ndarray, ...]:
        # The stacked readings of opts.sensors on the host (NaN: missing), as stack_readings.
        sensors = SensorReadings() if sensors is None else sensors
        for name in SENSORS:
            if getattr(sensors, name) is not None and name not in self._slices:
                raise ValueError(
                    f"sensors: readings of {name!r} given, but ObserverOptions.sensors is "
                    f"{self.opts.sensors} (add {name!r} to fuse them)"
                )
        if not self._slices:
            return ()
        y = np.full((self._ns,), np.nan, self._dtype)
        for name, (sl, size) in self._slices.items():
            value = getattr(sensors, name)
            if value is not None:
                value = np.asarray(value, self._dtype)
                if value.shape != (size,):
                    raise ValueError(
                        f"sensors.{name}: expected readings of shape {(size,)}, got {value.shape}"
                    )
                y[sl] = value
        return (y,)

    def update(self, theta, tau, sensors: SensorReadings | None = None, dt=None) -> Estimate:
        """Filter one sample (``theta``, ``sensors``, ``dt`` as :func:`filter_step`; NaN:
        missing); returns the :class:`Estimate` of this sample as NumPy arrays and keeps the
        prior of the next. ``dt``: the time to the next sample, s, if known (``None``: the
        nominal ``params.dt``; giving it compiles a second program, once)."""
        theta = np.asarray(theta, self._dtype)
        if theta.shape[-1] != len(self._enc):
            theta = theta[self._enc] if theta.shape[-1] == self.robot.n else theta
        y = self._sensor_row(sensors)
        dt = None if dt is None else np.asarray(dt, self._dtype)
        self.state, row = self._step(self.state, theta, np.asarray(tau, self._dtype), *y, dt=dt)
        return _unpack(np.asarray(row), self._nx, self.robot.n)
