"""The paper scenario and the jaxcdpr programs the benchmark times (fast path and references).

SPEC section 2: the paper's robot and motion (2 s at 1 kHz, 2001 filter steps), each observer
``options_for("EKF-P")`` / ``options_for("EKF-UK")`` (Cholesky ``B^+``) with
``default_params(robot, opts, 1e-3, P0=1e-12 I)`` and the rest state at the start.

The programs all take ``(robot, params, ys, us)`` and return the filtered means ``(T, nx)``:

- :func:`fast_program`: :func:`jaxcdpr.filtering.filter_run` (the library's only path), its
  means (XLA drops the outputs not returned);
- :func:`full_program`: ``filter_run`` with every output of the contract (means, variances,
  NIS, tensions, log-likelihoods): what a user gets, and the headline's program;
- :func:`no_tension_program`: the same step without the tensions (their cost);
- :func:`generic_program`: the generic :func:`jaxcdpr.ekf.extended_kalman_filter` on the dense
  forward-Euler transition of the formulation's plain ``accel`` (:func:`euler_transition`),
  ``jax.jacfwd`` for ``F`` and ``h(x) = x[idx]``, optionally with ``F`` from a second
  ``jacfwd`` or with the selection update (the optimisation ladder's first rungs);
- :func:`structured_program`: ``filter_run`` of a :class:`~jaxcdpr.formulations.Formulation`
  without analytic Jacobian (one ``jacfwd`` of the accelerations, structured ``F``).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr.ekf import extended_kalman_filter
from jaxcdpr.filtering import filter_init, filter_run, step_with_covariance
from jaxcdpr.formulations import Formulation, join_state
from jaxcdpr.model import augmented_model, measurement_indices, rest_state, split_estimate
from jaxcdpr.motion import plan_motion
from jaxcdpr.options import ObserverOptions, ObserverParams, default_params, options_for
from jaxcdpr.robot import PAPER_END, PAPER_START, Robot, paper_robot, scale_masses
from jaxcdpr.simulation import SimulationResult, simulate

__all__ = [
    "Scenario",
    "paper_scenario",
    "scenario_from",
    "OBSERVERS",
    "observer",
    "euler_transition",
    "fast_program",
    "full_program",
    "no_tension_program",
    "generic_program",
    "structured_program",
    "draw_models",
]

#: The observers compared, by name: EKF-UK with ``B^+ = B^T (B B^T)^-1`` (Cholesky).
OBSERVERS = ("EKF-P", "EKF-UK")
DT = 1e-3
DURATION = 2.0
SUBSTEPS = 10


class Scenario(NamedTuple):
    """The robot, the simulated truth and what every observer is given.

    Attributes:
      robot: the true robot (also the observers' model).
      truth: the simulated run (:class:`jaxcdpr.simulation.SimulationResult`), ``steps`` long.
      dt: sample time, s.
      x0: ``(2 (d + n),)`` the rest state at the start.
      ys: ``(T, n)`` quantized encoder angles; us: ``(T, n)`` torques.
      steps: ``T``.
    """

    robot: Robot
    truth: SimulationResult
    dt: float
    x0: Array
    ys: Array
    us: Array
    steps: int


def scenario_from(robot: Robot, truth: SimulationResult, dt: float, steps: int | None = None):
    """A :class:`Scenario` from a simulated run, cut to its first ``steps`` samples."""
    truth = jax.tree.map(lambda a: a[:steps], truth)
    x0 = rest_state(robot, jnp.asarray(PAPER_START))
    return Scenario(robot, truth, dt, x0, truth.theta_measured, truth.tau,
                    int(truth.tau.shape[0]))  # fmt: skip


def paper_scenario(steps: int | None = None) -> Scenario:
    """SPEC section 2's run: the paper robot's quintic line, RK4 with 10 substeps, 1 kHz."""
    robot = paper_robot()
    plan = plan_motion(robot, PAPER_START, PAPER_END, DURATION, DT)
    sim = jax.jit(simulate, static_argnames=("dt", "substeps"))
    return scenario_from(robot, sim(robot, plan, dt=DT, substeps=SUBSTEPS), DT, steps)


def observer(sc: Scenario, name: str, **fields) -> tuple[ObserverOptions, ObserverParams]:
    """``(options_for(name, **fields), default_params(robot, opts, dt, P0=1e-12 I))``."""
    opts = options_for(name, **fields)
    # P0 on [qd; q] (an augmented observer adds its own prior on a).
    params = default_params(sc.robot, opts, sc.dt, P0=1e-12 * jnp.eye(sc.x0.shape[0]))
    return opts, params


def euler_transition(robot: Robot, opts: ObserverOptions, params: ObserverParams):
    """The dense transition ``f(x, u) = [x + dt [qdd; qd]; a]`` of ``opts.model.accel``."""
    base = 2 * robot.num_coordinates
    accel = opts.model.accel

    def f(x, u):
        qd, q, a = split_estimate(robot, x)
        model, torque = augmented_model(robot, opts.augment, a, u)
        qdd = accel(model, params.formulation, q, qd, torque)
        return jnp.concatenate([x[:base] + params.dt * join_state(qdd, qd), a])

    return f


def _fast_means(robot, params, ys, us, *, opts, x0, checkpoint=False):
    state = filter_init(robot, opts, params, x0)
    return filter_run(robot, opts, params, state, ys, us, checkpoint=checkpoint)[1].means


def fast_program(sc: Scenario, opts: ObserverOptions, *, checkpoint: bool = False):
    """``(robot, params, ys, us) -> means``: ``filter_run`` (``opts`` static), unjitted."""
    return functools.partial(_fast_means, opts=opts, x0=sc.x0, checkpoint=checkpoint)


def _full_run(robot, params, ys, us, *, opts, x0):
    return filter_run(robot, opts, params, filter_init(robot, opts, params, x0), ys, us)


def full_program(sc: Scenario, opts: ObserverOptions):
    """``(robot, params, ys, us) -> (state, FilterRun)``: ``filter_run``, every output."""
    return functools.partial(_full_run, opts=opts, x0=sc.x0)


def _no_tension_run(robot, params, ys, us, *, opts, x0):
    def body(state, inputs):
        state, est, _ = step_with_covariance(robot, opts, params, state, *inputs)
        return state, (est.mean, est.variance, est.nis, est.log_likelihood)

    return jax.lax.scan(body, filter_init(robot, opts, params, x0), (ys, us))


def no_tension_program(sc: Scenario, opts: ObserverOptions):
    """:func:`full_program` without the tensions (the step's ``step_with_covariance``, its tensions
    output dropped, so XLA removes their computation)."""
    return functools.partial(_no_tension_run, opts=opts, x0=sc.x0)


def structured_program(sc: Scenario, opts: ObserverOptions):
    """:func:`fast_program` of ``opts.model.accel`` alone: one ``jacfwd`` of ``qdd`` per step."""
    plain = Formulation(f"{opts.model.name} (jacfwd)", opts.model.accel)
    return fast_program(sc, dataclasses.replace(opts, formulation=plain))


def generic_program(
    sc: Scenario,
    opts: ObserverOptions,
    *,
    separate_jacobian: bool = False,
    selection: bool = False,
    checkpoint: bool = False,
):
    """``(robot, params, ys, us) -> means``: the generic EKF on :func:`euler_transition`.

    Args:
      separate_jacobian: ``F`` from ``jax.jacfwd(f)`` and ``f`` called again (else one
        ``jacfwd`` gives both).
      selection: the update for ``h(x) = x[idx]`` by blocks of ``P`` (else ``jacfwd(h)``).
    """

    def means(robot, params, ys, us):
        f = euler_transition(robot, opts, params)
        idx = measurement_indices(robot, opts)
        extra = {"checkpoint": checkpoint}
        if separate_jacobian:
            extra["f_jacobian"] = jax.jacfwd(f)
        if selection:
            extra["measurement_indices"] = idx

        def h(x):
            return x[jnp.asarray(idx)]

        P0 = params.P0
        x0 = jnp.concatenate([sc.x0, jnp.zeros((P0.shape[0] - sc.x0.shape[0],), P0.dtype)])
        return extended_kalman_filter(f, h, params.Q, params.R, x0, P0, ys, us, **extra).means

    return means


def draw_models(robot: Robot, key: Array, draws: int, spread: float) -> Robot:
    """``draws`` observer models, ``m`` and each ``Jm`` times ``1 + U[0, spread]`` with the
    weight kept nominal, as one batched robot (the draws of ``jaxcdpr.sweeps.draw_models``)."""

    def one(k):
        u = 1.0 + spread * jax.random.uniform(k, (robot.n + 1,), dtype=robot.mass.dtype)
        return scale_masses(robot, u[0], u[1:], keep_weight=True)

    return jax.vmap(one)(jax.random.split(key, draws))
