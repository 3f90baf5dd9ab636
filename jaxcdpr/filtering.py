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

from jaxcdpr.ekf import predict_covariance
from jaxcdpr.measurements import (
    SensorModel,
    SensorReadings,
    sensor_model,
    sensor_slices,
    stack_readings,
)
from jaxcdpr.model import rest_state, transition
from jaxcdpr.options import (
    SENSORS,
    ObserverOptions,
    ObserverParams,
    check_params,
    sensor_sizes,
    state_size,
)
from jaxcdpr.robot import Robot
from jaxcdpr.updates import (
    READMIT_TIME,
    encoder_update,
    fused_update,
    gate_readings,
    gate_sensors,
)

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
        up, y = fused_update(robot, opts, params, state, up, y, model, rejected)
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
        step = _rigid().rigid_filter_step
        return step(robot, opts, params, state, theta, tau, dt, sensors=sensors)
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
            sensors=sensors,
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


def _unpack(rows: Array, nx: int, n: int, nt: int | None = None) -> Estimate:
    # nt: the variances' size (nx on a point mass, the tangent's on a platform)
    k = nx + (nx if nt is None else nt)
    mean, variance = rows[..., :nx], rows[..., nx:k]
    nis, ll = rows[..., k], rows[..., k + 1]
    tensions, used = rows[..., k + 2 : k + 2 + n], rows[..., k + 2 + n :]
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
        self._nt = self.state.covariance.shape[-1]  # the variances' size (a platform's tangent)
        stepper, sizes = step_with_covariance, sensor_sizes(robot)
        if robot.rigid:  # the error-state filter; a quaternion reading has 4 entries
            from jaxcdpr.platform_sensors import reading_sizes

            stepper, sizes = _rigid().rigid_step_with_covariance, reading_sizes(robot)
        self._slices, start = {}, 0
        for name in opts.sensors:
            self._slices[name] = (slice(start, start + sizes[name]), sizes[name])
            start += sizes[name]
        self._ns = start

        def step(state, theta, tau, *y, dt=None):
            state, est = stepper(robot, opts, params, state, theta, tau, *y, dt=dt)[:2]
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
        return _unpack(np.asarray(row), self._nx, self.robot.n, self._nt)
