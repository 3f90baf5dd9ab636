"""A robot's physical parameters as one vector, what :func:`jaxcdpr.identification.identify`
fits: their names (:func:`parameter_names`), values (:func:`parameter_values`), a robot with
new values (:func:`with_values`), their natural scales and the transform the optimiser works in."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcdpr import inertia_tensor as it
from jaxcdpr.options import workspace_length
from jaxcdpr.platforms import centre_inertia, origin_inertia, rezeroed
from jaxcdpr.robot import Robot

__all__ = [
    "IDENTIFIABLE",
    "RIGID_ONLY",
    "EXIT_POINT_SCALE",
    "ATTACHMENT_SCALE",
    "FRICTION_CORNER",
    "parameter_names",
    "parameter_values",
    "with_values",
    "check_what",
    "kind_values",
    "natural_scales",
    "Transform",
    "make_transform",
]

#: What :func:`~jaxcdpr.identification.identify` can fit (``what=``): both friction
#: coefficients of every winch, the end-effector mass (inertia and weight; on a rigid platform
#: with its inertia tensor scaled by the same factor), the motor inertias, the winch radii, the
#: exit points (every coordinate); on a rigid platform also its inertia tensor about the
#: centre of mass (platform frame; :mod:`jaxcdpr.inertia_tensor`; also with a robot file's
#: ``centre_of_mass``, :func:`jaxcdpr.platforms.centre_inertia`) and the attachment points.
IDENTIFIABLE = ("friction", "mass", "inertia", "radius", "exit-points", "inertia-tensor",
                "attachments")  # fmt: skip

#: The entries of :data:`IDENTIFIABLE` a point-mass robot does not have.
RIGID_ONLY = ("inertia-tensor", "attachments")

#: The scale of an attachment point's coordinates, as a fraction of the platform's span
#: (:func:`jaxcdpr.rigid_observer.platform_span`, the RMS distance of the attachments from
#: the centre of mass).
ATTACHMENT_SCALE = 0.1

#: The scale of an exit point's coordinates, as a fraction of the robot's size
#: (:func:`jaxcdpr.options.workspace_length`; 0.15 m on the paper robot).
EXIT_POINT_SCALE = 0.1

#: Width of the rounded corner at zero of a friction coefficient's parametrisation, as a
#: fraction of its scale: ``z = s eps softplus(u / eps)`` is ``s u`` above a few ``eps`` (the
#: loss stays nearly quadratic in ``u`` where friction acts linearly), and reaches zero as
#: ``u -> -inf``. A zero friction starts the fit at ``eps log 2`` times its scale.
FRICTION_CORNER = 0.01


def parameter_names(robot: Robot, what: Sequence[str] = ("friction",)) -> tuple[str, ...]:
    """The names :func:`~jaxcdpr.identification.identify` gives the parameters of ``what``,
    in its order.

    ``friction_coulomb_i`` (N m) then ``friction_viscous_i`` (N m s/rad), ``mass`` (kg),
    ``motor_inertia_i`` (kg m^2), ``winch_radius_i`` (m), ``exit_point_i_x`` (m; ``_y``,
    ``_z``), cables numbered from 1 as in the robot file; on a rigid platform
    ``platform_inertia_xx`` (kg m^2; ``_yy, _zz, _xy, _xz, _yz``; planar ``platform_inertia``)
    and ``attachment_i_x`` (m, platform frame); ``what`` in the order of :data:`IDENTIFIABLE`
    whatever the order given.
    """
    return tuple(name for kind in check_what(what, robot) for name in _names(robot, kind))


def check_what(what, robot: Robot | None = None) -> tuple[str, ...]:
    """``what`` (a name or names of :data:`IDENTIFIABLE`) as a tuple; ValueError if unknown or
    empty, or (given ``robot``) an entry of :data:`RIGID_ONLY` on a point mass."""
    chosen = (what,) if isinstance(what, str) else tuple(what)
    bad = [w for w in chosen if w not in IDENTIFIABLE]
    if bad or not chosen:
        got = ", ".join(map(repr, bad)) if bad else "nothing"
        raise ValueError(f"what: expected entries of {', '.join(IDENTIFIABLE)}, got {got}")
    rigid_only = [w for w in RIGID_ONLY if w in chosen]
    if robot is not None and not robot.rigid and rigid_only:
        raise ValueError(
            f"what: {', '.join(rigid_only)} need a rigid platform (a [platform] table); this "
            f"robot has a point-mass end-effector"
        )
    return tuple(k for k in IDENTIFIABLE if k in chosen)  # canonical order, no repeats


def _names(robot: Robot, kind: str) -> list[str]:
    cables = range(1, robot.n + 1)
    if kind == "friction":
        return [f"friction_coulomb_{i}" for i in cables] + [f"friction_viscous_{i}" for i in cables]
    if kind == "mass":
        return ["mass"]
    if kind == "inertia":
        return [f"motor_inertia_{i}" for i in cables]
    if kind == "radius":
        return [f"winch_radius_{i}" for i in cables]
    axes = ("x", "y", "z")[: robot.d]
    if kind == "inertia-tensor":
        if robot.d == 2:
            return ["platform_inertia"]
        return [f"platform_inertia_{axes[i]}{axes[j]}" for i, j in it.INERTIA_ENTRIES]
    point = "attachment" if kind == "attachments" else "exit_point"
    return [f"{point}_{i}_{a}" for i in cables for a in axes]


def kind_values(robot: Robot, kind: str) -> Array:
    """The current values of one kind of parameter of ``robot`` (``(k,)``, natural units)."""
    if kind == "friction":
        return jnp.concatenate([robot.friction_coulomb, robot.friction_viscous])
    if kind == "mass":
        return robot.mass[None]
    if kind == "inertia":
        return robot.motor_inertia
    if kind == "radius":
        return robot.winch_radius
    if kind == "inertia-tensor":  # about the centre of mass, as a robot file gives it
        inertia = centre_inertia(robot)
        return inertia[None] if robot.d == 2 else it.inertia_entries(inertia)
    if kind == "attachments":
        return robot.attachments.reshape(-1)
    return robot.exit_points.reshape(-1)


def _put(robot: Robot, kind: str, z: Array) -> Robot:
    n, d = robot.n, robot.d
    if kind == "friction":
        return dataclasses.replace(robot, friction_coulomb=z[:n], friction_viscous=z[n:])
    if kind == "mass":
        if robot.rigid:  # the inertia tensor scales with the mass (a mass spread like it)
            scale = z[0] / robot.mass
            first = None if robot.first_moment is None else robot.first_moment * scale
            return dataclasses.replace(
                robot, mass=z[0], inertia=robot.inertia * scale, first_moment=first
            )  # a first moment too: the centre of mass stays where it was
        return dataclasses.replace(robot, mass=z[0])
    if kind == "inertia":
        return dataclasses.replace(robot, motor_inertia=z)
    if kind == "radius":
        return dataclasses.replace(robot, winch_radius=z)
    if kind == "inertia-tensor":
        inertia = z[0] if d == 2 else it.inertia_from_entries(z)
        return dataclasses.replace(robot, inertia=origin_inertia(robot, inertia))
    if kind == "attachments":
        return rezeroed(robot, dataclasses.replace(robot, attachments=z.reshape(n, d)))
    if robot.rigid:
        return rezeroed(robot, dataclasses.replace(robot, exit_points=z.reshape(n, d)))
    # l0 follows the exit points (the encoders were zeroed at home), keeping each cable's
    # offset from ||home - a_i||, as jaxcdpr.sweeps.perturb_geometry does.
    moved = z.reshape(n, d)
    old = jnp.linalg.norm(robot.home - robot.exit_points, axis=-1)
    new = jnp.linalg.norm(robot.home - moved, axis=-1)
    return dataclasses.replace(robot, exit_points=moved, l0=robot.l0 - old + new)


def parameter_values(robot: Robot, what: tuple[str, ...]) -> Array:
    """The fitted parameters ``what`` of ``robot`` concatenated, natural units (the vector ``z``
    of :func:`total_loss`)."""
    return jnp.concatenate([kind_values(robot, kind) for kind in what])


def with_values(robot: Robot, what: tuple[str, ...], z: Array) -> Robot:
    """``robot`` with the parameters of ``what`` set to ``z`` (natural units; traceable)."""
    start = 0
    for kind in what:
        k = kind_values(robot, kind).shape[0]
        robot = _put(robot, kind, z[start : start + k])
        start += k
    return robot


def natural_scales(
    robot: Robot, what, torque_scale: np.ndarray, speed_scale: np.ndarray
) -> np.ndarray:
    """The scale ``s`` of every parameter (see :func:`~jaxcdpr.identification.identify`),
    NumPy ``(P,)``."""
    out = []
    for kind in what:
        if kind == "friction":
            out += [torque_scale, torque_scale / speed_scale]
        elif kind == "exit-points":
            size = EXIT_POINT_SCALE * float(workspace_length(robot))
            out.append(np.full(robot.n * robot.d, size))
        elif kind == "attachments":
            span = np.sqrt(np.mean(np.sum(np.asarray(robot.attachments) ** 2, axis=-1)))
            out.append(np.full(robot.n * robot.d, ATTACHMENT_SCALE * span))
        elif kind == "inertia-tensor" and robot.d == 3:
            # diagonal: its value; off the diagonal: sqrt(J_ii J_jj), its bound
            j = np.asarray(centre_inertia(robot), dtype=float)
            out.append(np.array([np.sqrt(j[a, a] * j[b, b]) for a, b in it.INERTIA_ENTRIES]))
        else:
            out.append(np.asarray(kind_values(robot, kind), dtype=float))
    return np.concatenate(out)


def _softplus_inverse(y):
    return y + jnp.log(-jnp.expm1(-y))


class Transform(NamedTuple):
    """The one map between the optimizer's unconstrained ``u`` and the natural ``z``: per
    entry ``kind`` 0 (``z = z0 e^u``), 1 (``z = s eps softplus(u / eps)``) or 2 (``z = z0 +
    s u``); a pytree of arrays. A spatial platform's inertia tensor (kind 3, the entries at
    ``tensor``, ``(6,)``; empty without one) is one block: its entries are
    :func:`jaxcdpr.inertia_tensor.entries_from_factor` of ``u[tensor]`` and ``factor0``, the
    Cholesky factor of the initial second moment of mass (symmetric positive definite, the
    triangle inequality strict, whatever ``u``)."""

    kind: Array
    z0: Array
    scale: Array
    tensor: Array
    factor0: Array

    @property
    def elementwise(self) -> bool:
        """Whether each ``z_i`` depends on ``u_i`` alone (no inertia tensor block; static)."""
        return self.tensor.shape[0] == 0

    def to_natural(self, u: Array) -> Array:
        eps = FRICTION_CORNER
        log = self.z0 * jnp.exp(u)
        soft = self.scale * eps * jax.nn.softplus(u / eps)
        shift = self.z0 + self.scale * u
        z = jnp.where(self.kind == 0, log, jnp.where(self.kind == 1, soft, shift))
        if self.elementwise:
            return z
        return z.at[self.tensor].set(it.entries_from_factor(u[self.tensor], self.factor0))

    def start(self) -> Array:
        eps = FRICTION_CORNER
        frac = jnp.maximum(self.z0 / (eps * self.scale), math.log(2.0))
        return jnp.where(self.kind == 1, eps * _softplus_inverse(frac), 0.0)


def make_transform(robot: Robot, what, z0: Array, scale: np.ndarray) -> Transform:
    """The :class:`Transform` between the optimiser's unknowns and the parameters ``what``
    (starting at ``z0``, scales ``scale``): friction through a softplus corner, exit and
    attachment points additive, a spatial inertia tensor by its second moment's Cholesky
    factor, the rest by their logarithms."""
    codes = {"friction": 1, "exit-points": 2, "attachments": 2}
    if robot.rigid and robot.d == 3:
        codes["inertia-tensor"] = 3
    kind = np.concatenate([np.full(kind_values(robot, k).shape[0], codes.get(k, 0)) for k in what])
    tensor = np.flatnonzero(kind == 3)
    factor0 = np.eye(3)
    if tensor.size:
        s0 = np.asarray(it.second_moment(jnp.asarray(centre_inertia(robot), float)))
        factor0 = np.linalg.cholesky(0.5 * (s0 + s0.T))
    return Transform(
        jnp.asarray(kind),
        z0,
        jnp.asarray(scale, z0.dtype),
        jnp.asarray(tensor, jnp.int32),
        jnp.asarray(factor0, z0.dtype),
    )
