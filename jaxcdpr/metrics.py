"""Accuracy and consistency metrics of state estimates (knows no robot)."""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

__all__ = ["coordinate_names", "rms", "rms_errors", "nees", "nis"]


def coordinate_names(d: int) -> tuple[str, ...]:
    """RMS keys of SPEC section 4: ``x, y, z, vx, vy, vz`` (planar: ``x, y, vx, vy``)."""
    axes = ("x", "y", "z")[:d]
    return axes + tuple("v" + a for a in axes)


def rms(errors: Array, axis: int = 0) -> Array:
    """Root mean square along ``axis`` (time by default)."""
    return jnp.sqrt(jnp.mean(errors**2, axis=axis))


def rms_errors(p_est: Array, pd_est: Array, p_true: Array, pd_true: Array) -> dict[str, float]:
    """RMS error per coordinate of position and velocity estimates, as SPEC's RMS object.

    Args:
      p_est, pd_est, p_true, pd_true: ``(T, d)`` positions (m) and velocities (m/s).

    Returns:
      ``{"x": .., "y": .., "z": .., "vx": .., "vy": .., "vz": ..}`` in SI units.
    """
    values = jnp.concatenate([rms(p_est - p_true), rms(pd_est - pd_true)])
    return {k: float(v) for k, v in zip(coordinate_names(p_est.shape[-1]), values, strict=True)}


def nees(errors: Array, covariances: Array) -> Array:
    """Normalised estimation error squared ``e^T P^-1 e`` per step, ``(T,)``.

    For a consistent filter its mean is the state dimension.
    """
    sol = jnp.linalg.solve(covariances, errors[..., None])[..., 0]
    return jnp.sum(errors * sol, axis=-1)


def nis(innovations: Array, innovation_covariances: Array) -> Array:
    """Normalised innovation squared ``v^T S^-1 v``, ``(T,)``; mean ``n_y`` if consistent."""
    return nees(innovations, innovation_covariances)
