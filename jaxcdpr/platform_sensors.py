"""The sensors on a rigid platform (SPEC section 6, issue 24): measurement models on the tangent
space of :mod:`jaxcdpr.rigid_observer`.

Each sensor is ``y = h(x, u) (+) v`` with ``x = [twist; thetad; pose; theta]`` the observer's
mean, ``u`` the torques of the previous sample (the sensors are read at ``t_k`` with the
encoders, before ``tau_k`` acts: SPEC section 3) and ``v`` Gaussian noise. The filter uses the
*residual* ``e = y (-) h(x)`` and its Jacobian ``H = -d (y (-) h(x (+) delta)) / d delta`` at
``delta = 0`` on the tangent ``delta = [twist; thetad; dp; dphi; theta]`` (``dphi`` a world-frame
rotation vector, :func:`jaxcdpr.rigid_state.retract`), so one update is the textbook
``delta = K e`` with ``K = P H^T (H P H^T + R)^-1``, then ``x (+) delta``.

- ``"position"`` (``d``, m): the pose's position, world frame: the centre of mass, or the frame's
  origin where ``robot.first_moment`` is set; ``e = y - p``, ``H`` a selection.
- ``"orientation"`` (a reading of 4: a unit quaternion ``[qw, qx, qy, qz]``, either sign; the
  residual 3, rad): ``e = log(y (x) q^-1)``, the world-frame rotation vector that turns the
  estimate onto the reading (the simulator's noise, ``y = exp(v) (x) q_true``, and SPEC
  section 6's orientation error). ``y`` and ``-y`` give the same residual (the shortest
  rotation, :func:`jaxcdpr.rotations.rotvec_from_quat`). With ``x (+) delta`` turning ``q`` by
  ``exp(dphi)``, ``e(delta) = log(exp(e) exp(-dphi)) = e - J_r^-1(e) dphi`` to first order, so
  ``H = J_r^-1(e)`` on ``dphi`` (:func:`inverse_right_jacobian`). Planar: the angle ``phi``,
  ``e`` the wrapped difference, ``H`` a selection.
- ``"gyroscope"`` (3, rad/s): the body-frame angular velocity ``R^T w``; with ``w + dw`` and
  ``R`` turned to ``exp(dphi) R``, ``h = R^T w + R^T dw + R^T [w]x dphi``: ``H = [R^T`` on
  ``dw``, ``R^T [w]x`` on ``dphi]``. Planar: ``wz``, a selection.
- ``"acceleration"`` (``d``, m/s^2): the body-frame specific force at the centre of mass (the
  frame's origin with a ``first_moment``) ``R^T (pdd - g)`` with ``pdd`` the formulation's
  acceleration at ``x`` under ``u``, as the simulator's accelerometer
  (:func:`jaxcdpr.simulation.simulate`).
- ``"tension"`` (``n``, N): the formulation's cable tensions at ``x`` under ``u``
  (:func:`jaxcdpr.formulations.cable_tensions`).

The first three Jacobians are analytic; the model-derived two (accelerometer, load cells) are
``nt`` forward-mode derivatives of one evaluation of the formulation along the retraction's
directions (:func:`retraction_jacobian`). Readings come as
:class:`~jaxcdpr.measurements.SensorReadings`; a NaN component is a missing sample (a
quaternion with any NaN component is missing whole), so sensors at their own rates share the
log's time grid.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr import rotations as rot
from jaxcdpr.augmentations import augmented_model
from jaxcdpr.formulations import cable_tensions
from jaxcdpr.measurements import SensorReadings
from jaxcdpr.options import ObserverOptions, ObserverParams, sensor_sizes
from jaxcdpr.robot import Robot

__all__ = [
    "reading_sizes",
    "stack_platform_readings",
    "platform_noise",
    "inverse_right_jacobian",
    "tangent_of",
    "retraction_jacobian",
    "orientation_residual",
    "platform_measurement",
    "platform_residuals",
]

#: Below this squared angle (rad^2) :func:`inverse_right_jacobian` uses its series.
_SMALL = 1e-4


def reading_sizes(robot: Robot) -> dict[str, int]:
    """Components of each sensor's *reading* (the residual's are
    :func:`jaxcdpr.options.sensor_sizes`): the spatial orientation tracker reads a quaternion,
    4."""
    sizes = sensor_sizes(robot)
    if robot.d == 3:
        sizes["orientation"] = 4
    return sizes


def stack_platform_readings(
    robot: Robot, opts: ObserverOptions, readings: SensorReadings | None, dtype, batch=()
) -> Array | None:
    """The readings of ``opts.sensors`` stacked in canonical order, ``batch + (nr,)`` (NaN: a
    sensor without readings); ``None`` without sensors.

    Raises:
      ValueError: not a :class:`~jaxcdpr.measurements.SensorReadings`, readings of a sensor
        not in ``opts.sensors``, or of the wrong shape (naming the sensor).
    """
    readings = SensorReadings() if readings is None else readings
    if not isinstance(readings, SensorReadings):
        raise ValueError(f"sensors: expected a SensorReadings, got {type(readings).__name__}")
    for name in SensorReadings._fields:
        if getattr(readings, name) is not None and name not in opts.sensors:
            raise ValueError(f"sensors: readings of {name!r} given, but ObserverOptions.sensors "
                             f"is {opts.sensors} (add {name!r} to fuse them)")  # fmt: skip
    if not opts.sensors:
        return None
    sizes, parts = reading_sizes(robot), []
    for name in opts.sensors:
        value, shape = getattr(readings, name), tuple(batch) + (sizes[name],)
        value = jnp.full(shape, jnp.nan, dtype) if value is None else jnp.asarray(value, dtype)
        if value.shape != shape:
            raise ValueError(f"sensors.{name}: expected readings of shape {shape}, got "
                             f"{value.shape}")  # fmt: skip
        parts.append(value)
    return jnp.concatenate(parts, axis=-1)


def platform_noise(params: ObserverParams, opts: ObserverOptions) -> tuple[Array, ...]:
    """The noise matrices of ``opts.sensors`` in canonical order (``R_tension``, ...,
    ``R_gyroscope``), on their residuals."""
    return tuple(getattr(params, f"R_{name}") for name in opts.sensors)


def inverse_right_jacobian(v: Array) -> Array:
    """``J_r^-1(v)`` of SO(3), ``(3, 3)``: ``log(exp(v) exp(u)) = v + J_r^-1(v) u + O(u^2)``.

    ``I + [v]x / 2 + (1 / a^2 - (1 + cos a) / (2 a sin a)) [v]x^2`` with ``a = |v|``; the
    coefficient's series ``1/12 + a^2 / 720 + a^4 / 30240`` below a small angle (grad-safe at
    ``v = 0``).
    """
    a2 = jnp.sum(v * v)
    small = a2 < _SMALL
    a = jnp.sqrt(jnp.where(small, 1.0, a2))
    exact = 1.0 / (a * a) - (1.0 + jnp.cos(a)) / (2.0 * a * jnp.sin(a))
    coef = jnp.where(small, 1.0 / 12.0 + a2 / 720.0 + a2 * a2 / 30240.0, exact)
    k = rot.skew(v)
    return jnp.eye(3, dtype=v.dtype) + 0.5 * k + coef * (k @ k)


def retraction_jacobian(robot: Robot, x: Array) -> Array:
    """``d (x (+) delta) / d delta`` at ``delta = 0``, ``(nx, nt)``: the identity but on the
    quaternion, whose column for ``dphi_i`` is ``0.5 [0, e_i] (x) q``
    (:func:`jaxcdpr.rotations.quat_rate`). Planar: the identity. The augmented entries after
    ``theta``, if any, are Euclidean."""
    nt = tangent_of(robot, x)
    if robot.d == 2:
        return jnp.eye(nt, dtype=x.dtype)
    nv = robot.num_velocities
    quat = x[nv + 3 : nv + 7]
    turn = jax.vmap(lambda e: rot.quat_rate(quat, e))(jnp.eye(3, dtype=x.dtype)).T  # (4, 3)
    top = jnp.eye(nv + 3, nt, dtype=x.dtype)
    bottom = jnp.eye(nt - nv - 6, nt, nv + 6, dtype=x.dtype)
    middle = jnp.zeros((4, nt), x.dtype).at[:, nv + 3 : nv + 6].set(turn)
    return jnp.concatenate([top, middle, bottom])


def orientation_residual(robot: Robot, reading: Array, pose: Array) -> Array:
    """``reading (-) orientation``: spatial ``log(y (x) q^-1)`` (world frame, rad, ``(3,)``;
    ``y`` and ``-y`` alike), planar the wrapped ``phi_y - phi`` ``(1,)``; NaN where the reading
    is missing (any NaN component), with a finite gradient."""
    d = robot.d
    if d == 2:
        seen = jnp.isfinite(reading)
        safe = jnp.where(seen, reading, pose[2:3])
        return jnp.where(seen, rot.angle_error(safe, pose[2:3]), jnp.nan)
    quat = pose[3:7]
    seen = jnp.all(jnp.isfinite(reading))
    safe = jnp.where(seen, reading, quat)
    e = rot.rotvec_from_quat(rot.quat_multiply(safe, rot.quat_conjugate(quat)))
    return jnp.where(seen, e, jnp.nan)


def tangent_of(robot: Robot, x: Array) -> int:
    """The tangent size of a mean ``x`` (static): one less than its size on a spatial platform
    (the quaternion's 4 against ``dphi``'s 3), its size on a planar one."""
    return x.shape[-1] - (1 if robot.d == 3 else 0)


def _dynamic(robot, opts, params, x, u, names) -> Array:
    """The model-derived readings (load cells, body-frame specific force) at ``x`` under ``u``
    (on the model robot with ``x``'s augmented entries applied)."""
    nv, nq = robot.num_velocities, robot.num_coordinates
    qd, q = x[:nv], x[nv : nv + nq]
    robot, u = augmented_model(robot, opts.augment, x[nv + nq :], u)
    qdd = opts.model.accel(robot, params.formulation, q, qd, u)
    parts = []
    if "tension" in names:
        parts.append(cable_tensions(robot, q, qd, qdd, u))
    if "acceleration" in names:
        d = robot.d
        R = rot.quat_to_matrix(q[3:7]) if d == 3 else rot.rotation_2d(q[2])
        parts.append(R.T @ (qdd[:d] - robot.gravity))
    return jnp.concatenate(parts)


def platform_measurement(
    robot: Robot, opts: ObserverOptions, params: ObserverParams, x: Array, u: Array
) -> Array:
    """``h(x, u)``: what ``opts.sensors`` read at ``x`` under ``u``, stacked in canonical order
    as their readings (tensions N, body-frame specific force m/s^2, position m, the unit
    quaternion or planar angle, body-frame angular velocity rad/s)."""
    nv, d, t = robot.num_velocities, robot.d, robot.twist_size
    dyn = tuple(s for s in opts.sensors if s in ("tension", "acceleration"))
    parts = [_dynamic(robot, opts, params, x, u, dyn)] if dyn else []
    pose = x[nv : nv + robot.pose_size]
    if "position" in opts.sensors:
        parts.append(pose[:d])
    if "orientation" in opts.sensors:
        parts.append(pose[d:])
    if "gyroscope" in opts.sensors:
        w = x[d:t]
        parts.append(rot.quat_to_matrix(pose[3:7]).T @ w if d == 3 else w)
    return jnp.concatenate(parts)


def platform_residuals(
    robot: Robot, opts: ObserverOptions, params: ObserverParams, x: Array, y: Array, u: Array
) -> tuple[Array, Array]:
    """The residuals ``e = y (-) h(x, u)`` of ``opts.sensors`` and their tangent Jacobian ``H``.

    Args:
      x: ``(nx,)`` the mean ``[twist; thetad; pose; theta]``.
      y: the stacked readings (:func:`stack_platform_readings`), NaN: missing.
      u: ``(n,)`` the torques the sensors read under (the previous sample's), N m.

    Returns:
      ``(e (ns,), H (ns, nt))`` in canonical order, the orientation's residual a rotation
      vector (3; planar 1); ``e`` NaN where a reading is missing.
    """
    nv, d, t = robot.num_velocities, robot.d, robot.twist_size
    nt, nr = tangent_of(robot, x), t - d
    pose = x[nv : nv + robot.pose_size]
    sizes = reading_sizes(robot)
    start, rows = 0, {}
    for name in opts.sensors:
        rows[name] = y[start : start + sizes[name]]
        start += sizes[name]
    out = []
    dyn = tuple(s for s in opts.sensors if s in ("tension", "acceleration"))
    if dyn:
        G = retraction_jacobian(robot, x)

        def h(z):
            return _dynamic(robot, opts, params, z, u, dyn)

        value, lin = jax.linearize(h, x)
        H = jax.vmap(lin, in_axes=1, out_axes=1)(G)
        reading = jnp.concatenate([rows[s] for s in dyn])
        out.append((reading - value, H))
    R = rot.quat_to_matrix(pose[3:7]) if d == 3 else rot.rotation_2d(pose[2])
    if "position" in opts.sensors:
        out.append((rows["position"] - pose[:d], jnp.eye(d, nt, nv, dtype=x.dtype)))
    if "orientation" in opts.sensors:
        e = orientation_residual(robot, rows["orientation"], pose)
        if d == 3:
            block = inverse_right_jacobian(jnp.where(jnp.isfinite(e), e, 0.0))
            H = jnp.zeros((3, nt), x.dtype).at[:, nv + 3 : nv + 6].set(block)
        else:
            H = jnp.eye(1, nt, nv + 2, dtype=x.dtype)
        out.append((e, H))
    if "gyroscope" in opts.sensors:
        w = x[d:t]
        if d == 3:
            H = jnp.zeros((3, nt), x.dtype).at[:, 3:6].set(R.T)
            H = H.at[:, nv + 3 : nv + 6].set(R.T @ rot.skew(w))
            out.append((rows["gyroscope"] - R.T @ w, H))
        else:
            out.append((rows["gyroscope"] - w, jnp.eye(nr, nt, d, dtype=x.dtype)))
    return jnp.concatenate([e for e, _ in out]), jnp.concatenate([H for _, H in out])
