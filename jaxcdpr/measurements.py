"""The sensors besides the encoders: load cells, an accelerometer, a position tracker.

Each is a measurement model ``y = h(x, u) + v`` of the observer's state ``x = [qd; q; a]``
(SPEC section 3), with ``u`` the torques of the *previous* sample: the sensors are read at
``t_k`` together with the encoders, before ``tau_k`` is applied, so what they see depends on
``tau_{k-1}`` (:class:`~jaxcdpr.filtering.FilterState` carries it).

- ``"tension"`` (``n``, N): the observer model's cable tensions at ``x`` under ``u``,
  ``T_i = 2 lambda_i ||p - a_i||`` with ``lambda_i = (Jm_i thetadd_i - tau_i + tau_f,i) /
  (2 r_i w_i)`` and ``qdd`` from the formulation (:func:`jaxcdpr.formulations.cable_tensions`),
  on the model robot with the augmented entries applied, as in
  :func:`jaxcdpr.model.transition` (so load cells make a payload observable at once).
- ``"acceleration"`` (``d``, m/s^2): an accelerometer on the end-effector, world-aligned: the
  specific force ``pdd - g`` (at rest it reads ``-g``, i.e. ``+9.81`` up).
- ``"position"`` (``d``, m): a tracker's world-frame position ``p``, a selection of ``x``.

The Jacobians ``dh/dx`` are analytic, from the formulation's own linearisation of ``qdd``
(:meth:`~jaxcdpr.formulations.Formulation.linearize`: the ``p`` rows for the accelerometer,
the ``theta`` rows through the winch equation for the load cells), with ``jax.jacfwd`` for
the few augmented columns (as the transition). They are the exact Jacobians whatever
``ObserverOptions.linearization`` (which is about the transition, eq. 21).

Readings come as :class:`SensorReadings`; a NaN component is a missing sample of that
component only, so sensors at their own rates share the log's time grid (a 100 Hz tracker in
a 1 kHz log is NaN on 9 rows of 10).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcdpr.formulations import cable_tensions
from jaxcdpr.kinematics import split_coordinates
from jaxcdpr.model import augmented_model, split_estimate
from jaxcdpr.options import (
    SENSORS,
    ObserverOptions,
    ObserverParams,
    refuse_platform_sensors,
    sensor_sizes,
)
from jaxcdpr.robot import Robot, winch_friction_slope
from jaxcdpr.robot_files import SensorNoise

__all__ = [
    "SENSORS",
    "SensorReadings",
    "SensorModel",
    "sensor_sizes",
    "sensor_slices",
    "sensor_noise",
    "stack_readings",
    "sensor_measurement",
    "sensor_model",
    "sensor_variances",
]


class SensorReadings(NamedTuple):
    """Readings of the sensors besides the encoders at one sample, or stacked over ``T``.

    ``None`` for a sensor not read (all its samples missing); NaN components are missing
    samples of that component only.

    Attributes:
      tension: ``(n,)`` or ``(T, n)`` load-cell tensions, N.
      acceleration: ``(d,)`` or ``(T, d)`` world-aligned specific force ``pdd - g``, m/s^2.
      position: ``(d,)`` or ``(T, d)`` end-effector position, world frame, m.
      orientation: a rigid platform's orientation tracker, ``(4,)`` or ``(T, 4)`` unit
        quaternions ``[qw, qx, qy, qz]`` (either sign), planar ``(1,)`` angle, rad.
      gyroscope: a rigid platform's gyroscope, ``(3,)`` body-frame angular velocity, rad/s
        (planar ``(1,)``). On a rigid platform ``acceleration`` is in the body frame too,
        ``R^T (pdd - g)``, and ``position`` is the centre of mass (the frame's origin where
        ``robot.first_moment`` is set; :mod:`jaxcdpr.platform_sensors`).
    """

    tension: Array | None = None
    acceleration: Array | None = None
    position: Array | None = None
    orientation: Array | None = None
    gyroscope: Array | None = None


class SensorModel(NamedTuple):
    """The stacked measurement of ``opts.sensors`` at a state and its Jacobian.

    Attributes:
      value: ``(ns,)`` ``h(x, u)``, the sensors in canonical order (:data:`SENSORS`).
      jacobian: ``(ns, nx)`` ``dh/dx``.
    """

    value: Array
    jacobian: Array


def sensor_slices(robot: Robot, opts: ObserverOptions) -> dict[str, slice]:
    """Where each sensor of ``opts.sensors`` sits in the stacked measurement (static)."""
    sizes, out, start = sensor_sizes(robot), {}, 0
    for name in opts.sensors:
        out[name] = slice(start, start + sizes[name])
        start += sizes[name]
    return out


def sensor_noise(params: ObserverParams, opts: ObserverOptions) -> tuple[Array, ...]:
    """The noise variance matrices of ``opts.sensors``, in that order (``R_tension``, ...)."""
    return tuple(getattr(params, f"R_{name}") for name in opts.sensors)


def stack_readings(
    robot: Robot, opts: ObserverOptions, readings: SensorReadings | None, dtype, batch=()
) -> Array | None:
    """The readings of ``opts.sensors`` stacked in canonical order, ``batch + (ns,)``.

    A sensor of ``opts.sensors`` without readings is all NaN (missing); ``None`` when
    ``opts.sensors`` is empty and nothing was given.

    Args:
      readings: a :class:`SensorReadings` (or ``None``).
      dtype: the filter's float type.
      batch: the leading shape expected (``()`` for one sample, ``(T,)`` for a run).

    Raises:
      ValueError: readings of a sensor not in ``opts.sensors``, or of the wrong shape.
    """
    if readings is None:
        readings = SensorReadings()
    if not isinstance(readings, SensorReadings):
        raise ValueError(f"sensors: expected a SensorReadings, got {type(readings).__name__}")
    refuse_platform_sensors(robot, opts)
    sizes = sensor_sizes(robot)
    for name in SensorReadings._fields:
        if getattr(readings, name) is not None and name not in opts.sensors:
            raise ValueError(
                f"sensors: readings of {name!r} given, but ObserverOptions.sensors is "
                f"{opts.sensors} (add {name!r} to fuse them)"
            )
    if not opts.sensors:
        return None
    parts = []
    for name in opts.sensors:
        value = getattr(readings, name)
        shape = tuple(batch) + (sizes[name],)
        if value is None:
            parts.append(jnp.full(shape, jnp.nan, dtype))
            continue
        value = jnp.asarray(value, dtype)
        if value.shape != shape:
            raise ValueError(
                f"sensors.{name}: expected readings of shape {shape}, got {value.shape}"
            )
        parts.append(value)
    return jnp.concatenate(parts, axis=-1)


def sensor_measurement(
    robot: Robot, opts: ObserverOptions, params: ObserverParams, x: Array, u: Array
) -> Array:
    """``h(x, u)``: what ``opts.sensors`` read at state ``x`` under torques ``u``, ``(ns,)``.

    The plain model (no Jacobian; :func:`sensor_model` adds the analytic one): tensions (N),
    specific force ``pdd - g`` (m/s^2), position (m), stacked in canonical order.

    Args:
      x: ``(nx,)`` the state ``[qd; q; a]``.
      u: ``(n,)`` the torques acting on the robot at the reading (the previous sample's), N m.
    """
    qd, q, a = split_estimate(robot, x)
    model, torque = augmented_model(robot, opts.augment, a, u)
    parts = []
    if {"tension", "acceleration"} & set(opts.sensors):
        qdd = opts.model.accel(model, params.formulation, q, qd, torque)
    for name in opts.sensors:
        if name == "tension":
            parts.append(cable_tensions(model, q, qd, qdd, torque))
        elif name == "acceleration":
            parts.append(qdd[: robot.d] - model.gravity)
        else:
            parts.append(q[: robot.d])
    return jnp.concatenate(parts)


def _tension_jacobian(model: Robot, q: Array, qd: Array, jac: Array, tensions: Array) -> Array:
    """``dT / d[qd, q]`` from the formulation's ``d qdd / d[qd, q]``, ``(n, 2 (d + n))``.

    ``T_i = N_i L_i / (r_i w_i)`` with ``N_i = Jm_i thetadd_i - tau_i + tau_f,i(thetad_i)``,
    ``L_i = ||p - a_i||`` and ``w_i = l0_i + r_i theta_i``, so
    ``dT_i = L_i / (r_i w_i) (Jm_i dthetadd_i + s_i dthetad_i) + T_i (p - a_i)^T dp / L_i^2
    - T_i r_i / w_i dtheta_i`` (``s`` the friction's slope).
    """
    d, n = model.d, model.n
    k = d + n
    p, theta = split_coordinates(model, q)
    _, thetad = split_coordinates(model, qd)
    r = model.winch_radius
    v = p[None, :] - model.exit_points  # (n, d)
    length2 = jnp.sum(v * v, axis=-1)
    length = jnp.sqrt(length2)
    w = model.l0 + r * theta
    scale = length / (r * w)  # (n,)
    eye = jnp.eye(n, dtype=jac.dtype)
    slope = winch_friction_slope(model, thetad)
    # the direct terms by column block [pd, thetad, p, theta], added in one go (no scatters)
    direct = jnp.concatenate(
        [
            jnp.zeros((n, d), jac.dtype),
            eye * (scale * slope),
            (tensions / length2)[:, None] * v,
            eye * (-tensions * r / w),
        ],
        axis=1,
    )
    return (scale * model.motor_inertia)[:, None] * jac[d:k] + direct


def sensor_model(
    robot: Robot, opts: ObserverOptions, params: ObserverParams, x: Array, u: Array
) -> SensorModel:
    """:func:`sensor_measurement` and its Jacobian ``dh/dx``, ``(ns,)`` and ``(ns, nx)``.

    One linearisation of the formulation serves the load cells and the accelerometer
    (analytic in ``[qd, q]``; ``jax.jacfwd`` in the augmented columns); the tracker's rows
    are a selection. Equal to :func:`sensor_measurement` and its ``jax.jacfwd`` to rounding.

    Args: as :func:`sensor_measurement`.
    """
    k = robot.num_coordinates
    d = robot.d
    base = 2 * k
    nx = x.shape[-1]
    qd, q, a = split_estimate(robot, x)
    form, fparams = opts.model, params.formulation
    dynamic = [s for s in opts.sensors if s in ("tension", "acceleration")]
    rows = {}
    if dynamic:

        def accel(a_):
            model, torque = augmented_model(robot, opts.augment, a_, u)
            qdd, jac = form.linearize(model, fparams, q, qd, torque)
            tens = cable_tensions(model, q, qd, qdd, torque) if "tension" in dynamic else None
            return (qdd, tens), (qdd, jac, tens, model)

        if nx == base:
            _, (qdd, jac, tens, model) = accel(a)
            aug = None
        else:
            aug, (qdd, jac, tens, model) = jax.jacfwd(accel, has_aux=True)(a)
        if "acceleration" in dynamic:
            h_acc = jac[:d]
            if aug is not None:
                h_acc = jnp.concatenate([h_acc, aug[0][:d]], axis=1)
            rows["acceleration"] = (qdd[:d] - model.gravity, h_acc)
        if "tension" in dynamic:
            h_t = _tension_jacobian(model, q, qd, jac, tens)
            if aug is not None:
                h_t = jnp.concatenate([h_t, aug[1]], axis=1)
            rows["tension"] = (tens, h_t)
    if "position" in opts.sensors:
        select = jnp.zeros((d, nx), x.dtype).at[:, k : k + d].set(jnp.eye(d, dtype=x.dtype))
        rows["position"] = (q[:d], select)
    value = jnp.concatenate([rows[s][0] for s in opts.sensors])
    jacobian = jnp.concatenate([rows[s][1] for s in opts.sensors], axis=0)
    return SensorModel(value, jacobian)


#: The ``SensorNoise`` field (robot file key under ``[sensors]``) of each sensor's noise.
_NOISE_KEYS = {"tension": "tension_sd", "acceleration": "acceleration_sd",
               "position": "position_sd", "orientation": "orientation_sd",
               "gyroscope": "gyro_sd"}  # fmt: skip
_NOISE_UNITS = {"tension": "N", "acceleration": "m/s^2", "position": "m", "orientation": "rad",
                "gyroscope": "rad/s"}  # fmt: skip


def sensor_variances(
    robot: Robot, opts: ObserverOptions, noise: SensorNoise | None, dtype
) -> dict[str, Array]:
    """``{"R_tension": diag(sd^2), ...}`` for the sensors of ``opts.sensors`` from a
    :class:`~jaxcdpr.robot.SensorNoise` (a planar platform's orientation: ``angle_sd``)."""
    out = {}
    refuse_platform_sensors(robot, opts)
    sizes = sensor_sizes(robot)
    for name in opts.sensors:
        key = "angle_sd" if name == "orientation" and robot.d == 2 else _NOISE_KEYS[name]
        sd = None if noise is None else getattr(noise, key)
        if sd is None:
            raise ValueError(
                f"sensors.{key}: ObserverOptions.sensors has {name!r} but no noise was given "
                f"for it (default_params(..., sensor_noise=SensorNoise({key}=...)), "
                f"{_NOISE_UNITS[name]})"
            )
        sd = np.broadcast_to(np.asarray(sd, float), (sizes[name],)) if np.ndim(sd) == 0 else sd
        sd = np.asarray(sd, float)
        if sd.shape != (sizes[name],) or not np.all(np.isfinite(sd)) or not np.all(sd > 0):
            raise ValueError(
                f"sensors.{key}: expected {sizes[name]} positive standard deviations "
                f"({_NOISE_UNITS[name]}), got {sd.tolist()}"
            )
        out[f"R_{name}"] = jnp.diag(jnp.asarray(sd**2, dtype))
    return out
