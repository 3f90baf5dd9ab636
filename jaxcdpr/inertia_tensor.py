"""A rigid platform's inertia tensor as unconstrained numbers, what
:func:`jaxcdpr.identification.identify` fits for ``what="inertia-tensor"``.

A body's inertia tensor about its centre of mass ``J = tr(S) I - S`` comes from its second
moment of mass ``S = int r r^T dm``, symmetric positive semidefinite; conversely ``S = tr(J) / 2
I - J``. ``J`` is physically realisable exactly when ``S`` is positive semidefinite: then ``J``
is positive definite where ``S`` is and its principal moments obey the triangle inequality
(``J_1 + J_2 >= J_3``: ``J_3 = s_1 + s_2`` against ``J_1 + J_2 = s_1 + s_2 + 2 s_3``). So the
fit parametrises ``S`` by a Cholesky factor relative to the initial one, ``S = L0 E E^T L0^T``
with ``E`` lower triangular, its diagonal ``exp(u_1..3)`` and below it ``u_4..6``
(:func:`second_moment_from_factor`): every ``u`` gives a symmetric positive definite ``J`` that
satisfies the triangle inequality strictly, and ``u = 0`` is the initial tensor.

The fitted numbers reported (natural units, kg m^2) are the tensor's six entries
``[J_xx, J_yy, J_zz, J_xy, J_xz, J_yz]`` in the platform frame (:func:`inertia_entries`).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import Array

__all__ = [
    "INERTIA_ENTRIES",
    "inertia_entries",
    "inertia_from_entries",
    "second_moment",
    "inertia_from_second_moment",
    "second_moment_from_factor",
    "entries_from_factor",
    "realisable",
]

#: The entries of a spatial inertia tensor that are fitted, in their order: ``(row, column)``.
INERTIA_ENTRIES = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))

_ROWS = np.array([i for i, _ in INERTIA_ENTRIES])
_COLS = np.array([j for _, j in INERTIA_ENTRIES])


def inertia_entries(inertia: Array) -> Array:
    """``(3, 3)`` tensor -> ``(6,)`` entries ``[xx, yy, zz, xy, xz, yz]``."""
    return inertia[_ROWS, _COLS]


def inertia_from_entries(z: Array) -> Array:
    """``(6,)`` entries -> the symmetric ``(3, 3)`` tensor (traceable)."""
    upper = jnp.zeros((3, 3), z.dtype).at[_ROWS, _COLS].set(z)
    return upper + jnp.triu(upper, 1).T


def second_moment(inertia: Array) -> Array:
    """The second moment of mass ``S = tr(J) / 2 I - J`` of an inertia tensor ``J``, ``(3, 3)``."""
    return 0.5 * jnp.trace(inertia) * jnp.eye(3, dtype=inertia.dtype) - inertia


def inertia_from_second_moment(s: Array) -> Array:
    """The inertia tensor ``J = tr(S) I - S`` of a second moment of mass ``S``, ``(3, 3)``."""
    return jnp.trace(s) * jnp.eye(3, dtype=s.dtype) - s


def second_moment_from_factor(u: Array, factor0: Array) -> Array:
    """``S = L0 E E^T L0^T`` with ``E`` lower triangular, ``diag(E) = exp(u[:3])`` and
    ``E[1, 0], E[2, 0], E[2, 1] = u[3:]``; ``factor0`` the Cholesky factor ``L0`` of the
    initial ``S`` (``u = 0`` gives it back)."""
    e = jnp.diag(jnp.exp(u[:3]))
    e = e.at[(1, 2, 2), (0, 0, 1)].set(u[3:])
    f = factor0 @ e
    return f @ f.T


def entries_from_factor(u: Array, factor0: Array) -> Array:
    """The inertia tensor's entries (:func:`inertia_entries`) at the factor ``u`` (``(6,)``)."""
    return inertia_entries(inertia_from_second_moment(second_moment_from_factor(u, factor0)))


def realisable(inertia) -> bool:
    """Whether a ``(3, 3)`` inertia tensor is symmetric with a positive definite second moment
    (so positive definite, with the triangle inequality strict): what a fit can start from."""
    j = np.asarray(inertia, dtype=float)
    if not np.allclose(j, j.T, rtol=0.0, atol=1e-12 * max(float(np.abs(j).max()), 1e-300)):
        return False
    s = 0.5 * np.trace(j) * np.eye(3) - j
    return bool(np.all(np.linalg.eigvalsh(0.5 * (s + s.T)) > 0))
