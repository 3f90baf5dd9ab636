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

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr.augmentations import augmented_model
from jaxcdpr.ekf import EulerJacobian
from jaxcdpr.formulations import cable_tensions, join_state
from jaxcdpr.kinematics import inverse_kinematics
from jaxcdpr.options import ObserverOptions, ObserverParams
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
