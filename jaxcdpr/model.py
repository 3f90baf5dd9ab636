"""The observer's model: the discrete transition, its Jacobian, the encoders, the tensions.

An observer's state is ``x = [qd; q; a]``: velocities first (eq. 24), then the redundant
coordinates, then the augmented entries ``a`` (a payload mass offset in kg, an external force
on the end-effector in N, torque offsets on the winches in N m, corrections to the winches'
friction coefficients; empty for the plain observers). The transition is forward Euler at the
sample time (eqs. 21-24) of the formulation's accelerations on the model robot and torques
with ``a`` applied (:func:`augmented_model`), with ``a`` a random walk.
Its Jacobian is kept in the structured form ``I + dt [[d qdd / d x], [I, 0, 0], 0]``
(:class:`jaxcdpr.ekf.EulerJacobian`), analytic in ``[qd, q]`` where the formulation has it
and by forward mode in the few ``a`` columns. The encoders are a selection of the state.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr.ekf import EulerJacobian
from jaxcdpr.formulations import cable_tensions, join_state
from jaxcdpr.kinematics import inverse_kinematics
from jaxcdpr.options import ObserverOptions, ObserverParams, augmentation_parts, part_size
from jaxcdpr.robot import Robot

__all__ = [
    "Transition",
    "augmented_model",
    "split_estimate",
    "rest_state",
    "measurement_indices",
    "transition",
]


class Transition(NamedTuple):
    """One step of the observer model from ``x`` under ``tau``.

    Attributes:
      mean: ``x_next = f(x, tau)``.
      jacobian: ``df/dx`` as an :class:`~jaxcdpr.ekf.EulerJacobian`.
      tensions: ``(n,)`` the model's cable tensions at ``x`` under ``tau``, N.
    """

    mean: Array
    jacobian: EulerJacobian
    tensions: Array


def augmented_model(robot: Robot, augment: str, a: Array, tau: Array) -> tuple[Robot, Array]:
    """The model robot and torques with the augmented entries ``a`` applied, part by part in
    the state's order (the formulations are reused unchanged).

    ``"payload"``: the end-effector mass becomes ``m + a_0`` (inertia and weight);
    ``"force"``: ``a`` (N) is added to ``robot.external_force``; ``"torque-bias"``: ``a`` (N m)
    is added to the torques; ``"friction"``: ``a = [dc; db]`` is added to the winches'
    ``friction_coulomb`` (N m) and ``friction_viscous`` (N m s/rad); ``"cable-length"``: ``a``
    (m) is added to ``robot.l0``; ``"none"``: unchanged.
    """
    start = 0
    for part in augmentation_parts(augment):
        size = part_size(robot, part)
        e = a[..., start : start + size]
        start += size
        if part == "payload":
            robot = dataclasses.replace(robot, mass=robot.mass + e[..., 0])
        elif part == "force":
            robot = dataclasses.replace(robot, external_force=robot.external_force + e)
        elif part == "torque-bias":
            tau = tau + e
        elif part == "cable-length":
            robot = dataclasses.replace(robot, l0=robot.l0 + e)
        else:  # friction
            n = robot.n
            robot = dataclasses.replace(
                robot,
                friction_coulomb=robot.friction_coulomb + e[..., :n],
                friction_viscous=robot.friction_viscous + e[..., n:],
            )
    return robot, tau


def split_estimate(robot: Robot, x: Array) -> tuple[Array, Array, Array]:
    """Split (stacked) states ``[qd; q; a]`` into ``qd``, ``q`` and the augmented ``a``."""
    k = robot.num_coordinates
    return x[..., :k], x[..., k : 2 * k], x[..., 2 * k :]


def rest_state(robot: Robot, p: Array) -> Array:
    """The state ``x = [0; p; theta(p)]`` of the robot at rest at ``p``, ``(2 (d + n),)``."""
    p = jnp.asarray(p, robot.mass.dtype)
    q = jnp.concatenate([p, inverse_kinematics(robot, p)])
    return join_state(jnp.zeros_like(q), q)


def measurement_indices(robot: Robot, opts: ObserverOptions) -> tuple[int, ...]:
    """State indices of the encoder angles read (``h(x) = x[indices]``), static."""
    k = robot.num_coordinates
    return tuple(k + robot.d + i for i in opts.encoder_indices(robot))


def transition(
    robot: Robot,
    opts: ObserverOptions,
    params: ObserverParams,
    x: Array,
    tau: Array,
    dt: Array | float | None = None,
) -> Transition:
    """The observer model's step ``x_next = x + dt [qdd; qd; 0]``, its Jacobian and tensions.

    Args:
      robot: the observer's model of the robot.
      x: ``[qd; q; a]``; tau: ``(n,)`` torques acting over the step, N m.
      dt: ``()`` the step's length, s (a log row's actual interval ``t_{k+1} - t_k``, the
        torque held over it); ``None``: the nominal ``params.dt``.
    """
    base = 2 * robot.num_coordinates
    k = robot.num_coordinates
    qd, q, a = split_estimate(robot, x)
    form, fparams = opts.model, params.formulation

    def accel(a_):
        model, torque = augmented_model(robot, opts.augment, a_, tau)
        qdd, jac = form.linearize(model, fparams, q, qd, torque)
        return qdd, (qdd, jac, model, torque)

    if x.shape[-1] == base:
        _, (qdd, jac, model, torque) = accel(a)
    else:
        # The few augmented columns by forward mode, the [qd, q] ones from the formulation.
        d_da, (qdd, jac, model, torque) = jax.jacfwd(accel, has_aux=True)(a)
        jac = jnp.concatenate([jac, d_da], axis=1)
    if opts.linearization == "approximate":  # eq. 21: the q columns are dropped
        jac = jac.at[:, k:base].set(0.0)
    dt = params.dt if dt is None else jnp.asarray(dt, x.dtype)
    mean = jnp.concatenate([x[:base] + dt * join_state(qdd, qd), a])
    tensions = cable_tensions(model, q, qd, qdd, torque)
    return Transition(mean, EulerJacobian(jac, dt), tensions)
