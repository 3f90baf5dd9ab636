"""RMS errors of an observer run, accumulated inside the filter's scan (sweeps and tuning).

A sweep (:mod:`jaxcdpr.sweeps`) and the RMS tuning loss (:mod:`jaxcdpr.tuning`) keep nothing of a
run but its RMS errors of position and velocity against the truth. Computing them from
:func:`jaxcdpr.filtering.run_from_rest` stacks a row of every output per step (means,
variances, NIS, log-likelihood, tensions, readings used: one packed array, so XLA cannot drop
the unused columns) and reduces the means afterwards. Here the squared errors are summed in the
scan's carry instead: no stacked output at all, and XLA removes the outputs no one reads (the
NIS, the log-likelihood, the variances and their kernels). On the paper's sweep (256 draws,
2 host devices, 2-core CPU) that is 12 fewer kernels per step and 1.3x the filter-steps per
second in float64 and float32 (``docs/performance.md``); the RMS errors equal the stacked
form's to rounding (1.6e-15 relative in float64: the sum is sequential instead of pairwise).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr.filtering import filter_init, filter_step
from jaxcdpr.measurements import SensorReadings
from jaxcdpr.model import rest_state, split_estimate
from jaxcdpr.options import ObserverOptions, ObserverParams
from jaxcdpr.robot import Robot

__all__ = ["rms_from_rest"]


def rms_from_rest(
    model: Robot,
    opts: ObserverOptions,
    params: ObserverParams,
    p_start: Array,
    thetas: Array,
    taus: Array,
    p_true: Array,
    v_true: Array,
    *,
    sensors: SensorReadings | None = None,
    checkpoint: bool = False,
) -> Array:
    """RMS errors ``[x, y, z, vx, vy, vz]`` (``2 d``) of an observer run that starts at rest.

    The same run as :func:`jaxcdpr.filtering.run_from_rest` (``filter_init`` at
    :func:`jaxcdpr.model.rest_state`, then :func:`jaxcdpr.filtering.filter_step` per
    sample), reduced to ``sqrt(mean_t (estimate_t - truth_t)^2)`` per coordinate of the
    position and the velocity. Traceable, ``vmap``- and ``grad``-safe.

    Args:
      p_start: ``(d,)`` where the run starts at rest.
      thetas, taus: ``(T, ...)`` readings and torques, as :func:`jaxcdpr.filtering.filter_run`.
      p_true, v_true: ``(T, d)`` the true positions (m) and velocities (m/s).
      sensors: the other sensors' readings stacked over the run, as ``filter_run``'s.
      checkpoint: ``jax.checkpoint`` each step (reverse mode then stores the carry per step).
    """
    state = filter_init(model, opts, params, rest_state(model, p_start))
    d = p_true.shape[-1]

    def body(carry, xs):
        state, total = carry
        theta, tau, p, v, y = xs
        state, est = filter_step(model, opts, params, state, theta, tau, y)
        qd, q, _ = split_estimate(model, est.mean)
        err = jnp.concatenate([q[:d] - p, qd[:d] - v])
        return (state, total + err * err), None

    body = jax.checkpoint(body) if checkpoint else body
    total = jnp.zeros((2 * d,), state.mean.dtype)
    xs = (thetas, taus, p_true, v_true, sensors)
    (_, total), _ = jax.lax.scan(body, (state, total), xs)
    return jnp.sqrt(total / thetas.shape[0])
