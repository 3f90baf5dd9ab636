"""Discrete step makers for first-order systems ``xdot = F(x, u)`` (knows no robot).

Each maker returns a pure ``step(x, u) -> x_next`` with the input held over the step
(zero-order hold), as ``jax-md``'s ``(init_fn, step_fn)`` pairs return pure steps.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
from jax import Array

__all__ = ["explicit_euler", "semi_implicit_euler", "rk4"]

VectorField = Callable[[Array, Array], Array]
Step = Callable[[Array, Array], Array]


def explicit_euler(field: VectorField, dt) -> Step:
    """Forward Euler, ``x_{k+1} = x_k + dt F(x_k, u_k)``: the observers' scheme (eq. 21-22)."""

    def step(x: Array, u: Array) -> Array:
        return x + dt * field(x, u)

    return step


def semi_implicit_euler(field: VectorField, dt) -> Step:
    """Symplectic (semi-implicit) Euler for ``x = [v; q]`` with ``F = [a(x, u); v]``.

    ``v_{k+1} = v_k + dt a(x_k, u_k)``, then ``q_{k+1} = q_k + dt v_{k+1}``.
    """

    def step(x: Array, u: Array) -> Array:
        k = x.shape[-1] // 2
        v_next = x[..., :k] + dt * field(x, u)[..., :k]
        return x.at[..., :k].set(v_next).at[..., k:].add(dt * v_next)

    return step


def rk4(field: VectorField, dt, substeps: int = 1) -> Step:
    """Classical 4th-order Runge-Kutta with ``substeps`` equal substeps per ``dt`` (static)."""
    h = dt / substeps

    def one(x: Array, u: Array) -> Array:
        k1 = field(x, u)
        k2 = field(x + 0.5 * h * k1, u)
        k3 = field(x + 0.5 * h * k2, u)
        k4 = field(x + h * k3, u)
        return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def step(x: Array, u: Array) -> Array:
        if substeps == 1:
            return one(x, u)
        return jax.lax.fori_loop(0, substeps, lambda _, y: one(y, u), x)

    return step
