"""Rotations of a rigid platform: unit quaternions (spatial) and angles (planar), SPEC section 6.

Quaternions are ``[qw, qx, qy, qz]`` (scalar first), composed with the Hamilton product;
``quat_to_matrix(q)`` takes platform to world. Angular velocities ``w`` are in the WORLD frame, so
the kinematics are ``qdot = 0.5 [0, w] (x) q`` and one step of constant ``w`` is
``exp(w dt) (x) q``. Every function is pure ``jax.numpy``, safe under ``jit``, ``vmap`` and
``grad``, with finite gradients at zero rotation (series expansions below a small angle instead
of ``sin(x) / x``).

Our own ~100 lines rather than the ``jaxlie`` dependency: we need the world-frame conventions
(``w`` left-multiplied), a rotation matrix that ignores the quaternion's norm (the redundant
model's coordinates drift off the unit sphere by rounding), the planar case beside the spatial
one, and float32/float64 alike without a new package in every install.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

__all__ = [
    "quat_multiply",
    "quat_conjugate",
    "quat_normalize",
    "quat_to_matrix",
    "quat_from_rotvec",
    "rotvec_from_quat",
    "quat_rate",
    "quat_integrate",
    "orientation_error",
    "rotation_2d",
    "cross",
    "skew",
    "angle_error",
]

#: Below this squared angle (rad^2) the series expansions replace ``sin(x) / x`` and friends;
#: their first omitted term is then below 1e-18 relative.
_SMALL = 1e-4


def quat_multiply(a: Array, b: Array) -> Array:
    """Hamilton product ``a (x) b`` of quaternions ``[w, x, y, z]``, ``(..., 4)``.

    ``quat_to_matrix(a (x) b) = quat_to_matrix(a) @ quat_to_matrix(b)``.
    """
    aw, av = a[..., :1], a[..., 1:]
    bw, bv = b[..., :1], b[..., 1:]
    w = aw * bw - jnp.sum(av * bv, axis=-1, keepdims=True)
    v = aw * bv + bw * av + jnp.cross(av, bv)
    return jnp.concatenate([w, v], axis=-1)


def quat_conjugate(q: Array) -> Array:
    """``[w, -x, -y, -z]``: the inverse rotation of a unit quaternion, ``(..., 4)``."""
    return q * jnp.asarray([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_normalize(q: Array) -> Array:
    """``q / ||q||``, ``(..., 4)`` (``q`` must not be zero)."""
    return q / jnp.sqrt(jnp.sum(q * q, axis=-1, keepdims=True))


def quat_to_matrix(q: Array) -> Array:
    """Rotation matrix of a quaternion, platform to world, ``(..., 3, 3)``.

    Uses the homogeneous form ``((w^2 - |v|^2) I + 2 v v^T + 2 w [v]x) / |q|^2``, equal to the
    matrix of ``q / |q|``: orthonormal for any non-zero ``q``, so the cable lengths of the
    redundant model do not depend on the quaternion's norm.
    """
    w, v = q[..., 0], q[..., 1:]
    n2 = jnp.sum(q * q, axis=-1)
    eye = jnp.eye(3, dtype=q.dtype)
    diag = (w * w - jnp.sum(v * v, axis=-1))[..., None, None] * eye
    outer = 2.0 * v[..., :, None] * v[..., None, :]
    return (diag + outer + 2.0 * w[..., None, None] * skew(v)) / n2[..., None, None]


def quat_from_rotvec(v: Array) -> Array:
    """The unit quaternion ``exp(v)`` of a rotation vector ``v`` (axis times angle, rad), ``(4,)``.

    Grad-safe at ``v = 0`` (series of ``cos(a / 2)`` and ``sin(a / 2) / a`` below a small
    angle).
    """
    a2 = jnp.sum(v * v, axis=-1, keepdims=True)
    small = a2 < _SMALL
    a = jnp.sqrt(jnp.where(small, 1.0, a2))
    half_sinc = jnp.where(small, 0.5 - a2 / 48.0 + a2 * a2 / 3840.0, jnp.sin(0.5 * a) / a)
    cos = jnp.where(small, 1.0 - a2 / 8.0 + a2 * a2 / 384.0, jnp.cos(0.5 * a))
    return jnp.concatenate([cos, half_sinc * v], axis=-1)


def rotvec_from_quat(q: Array) -> Array:
    """Rotation vector ``log(q)`` of the shortest rotation (angle in ``[0, pi]``), rad, ``(3,)``.

    ``q`` and ``-q`` give the same vector; the norm of ``q`` does not matter. Grad-safe near the
    identity (series of ``2 atan(s / w) / s`` below a small ``s = |v|``).
    """
    q = jnp.where(q[..., :1] < 0, -q, q)
    w, v = q[..., :1], q[..., 1:]
    s2 = jnp.sum(v * v, axis=-1, keepdims=True)
    small = s2 < _SMALL * w * w
    s = jnp.sqrt(jnp.where(small, 1.0, s2))
    wsafe = jnp.where(small, w, 1.0)
    t2 = s2 / (wsafe * wsafe)
    series = (2.0 / wsafe) * (1.0 - t2 / 3.0 + t2 * t2 / 5.0)
    factor = jnp.where(small, series, 2.0 * jnp.arctan2(s, w) / s)
    return factor * v


def quat_rate(q: Array, w: Array) -> Array:
    """Quaternion rate ``qdot = 0.5 [0, w] (x) q`` for a world-frame angular velocity ``w`` (rad/s),
    ``(4,)``. It is orthogonal to ``q``, so it keeps the norm."""
    zero = jnp.zeros_like(w[..., :1])
    return 0.5 * quat_multiply(jnp.concatenate([zero, w], axis=-1), q)


def quat_integrate(q: Array, w: Array, dt) -> Array:
    """One step of constant world-frame angular velocity: ``exp(w dt) (x) q``, ``(4,)``.

    Exact for constant ``w`` and norm-preserving (to rounding).
    """
    return quat_multiply(quat_from_rotvec(w * dt), q)


def orientation_error(q_true: Array, q_est: Array) -> Array:
    """Orientation error: the rotation vector of ``R_true R_est^T`` (world frame), rad, ``(3,)``
    (SPEC section 6)."""
    return rotvec_from_quat(quat_multiply(q_true, quat_conjugate(q_est)))


def rotation_2d(phi: Array) -> Array:
    """Planar rotation ``[[cos phi, -sin phi], [sin phi, cos phi]]``, platform to world,
    ``(2, 2)``."""
    c, s = jnp.cos(phi), jnp.sin(phi)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def angle_error(phi_true: Array, phi_est: Array) -> Array:
    """Planar orientation error ``phi_true - phi_est`` wrapped to ``(-pi, pi]``, rad."""
    e = phi_true - phi_est
    return jnp.arctan2(jnp.sin(e), jnp.cos(e))


def cross(a: Array, b: Array) -> Array:
    """Cross product ``a x b``: ``(..., 3)`` for spatial vectors, the scalar ``a_x b_y - a_y b_x``
    for planar ones (``(..., 2)`` in, ``(...)`` out)."""
    if a.shape[-1] == 2:
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return jnp.cross(a, b)


def skew(v: Array) -> Array:
    """Skew-symmetric matrix ``[v]x`` with ``[v]x u = v x u``, ``(..., 3, 3)``."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = jnp.zeros_like(x)
    rows = [
        jnp.stack([zero, -z, y], -1),
        jnp.stack([z, zero, -x], -1),
        jnp.stack([-y, x, zero], -1),
    ]
    return jnp.stack(rows, -2)
