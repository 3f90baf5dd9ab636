"""Encoders and the signal processing applied to their readings (SPEC section 1, paper 4.1)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr.robot import Robot

__all__ = [
    "encoder_quantum",
    "encoder_counts",
    "counts_to_angles",
    "encoder_quantize",
    "quantization_variance",
    "dwell_samples",
    "lowpass_coefficient",
    "lowpass_difference_step",
    "lowpass_difference",
]


def encoder_quantum(robot: Robot) -> Array:
    """Angle of one encoder count, ``Delta_i = 2 pi / N_i``, ``(n,)``, rad."""
    return 2.0 * jnp.pi / robot.counts_per_rev


def encoder_counts(robot: Robot, theta: Array) -> Array:
    """Nearest encoder count, ``round(theta N / 2 pi)`` (float array of integers), ``(..., n)``."""
    return jnp.round(theta / encoder_quantum(robot))


def counts_to_angles(robot: Robot, counts: Array) -> Array:
    """Angles reported for integer ``counts``, ``count * 2 pi / N``, rad."""
    return counts * encoder_quantum(robot)


def encoder_quantize(robot: Robot, theta: Array) -> Array:
    """What the encoders report for true angles ``theta``: the nearest count, as an angle (rad).

    Unbiased rounding (SPEC section 1). Its gradient is zero, as for any quantizer.
    """
    return counts_to_angles(robot, encoder_counts(robot, theta))


def quantization_variance(robot: Robot) -> Array:
    """Variance ``Delta^2 / 12`` of uniform quantization per encoder, ``(n,)``, rad^2."""
    return encoder_quantum(robot) ** 2 / 12.0


def dwell_samples(robot: Robot, thetad: Array, dt, accel) -> Array:
    """How many samples an encoder's quantization error lasts, ``(n,)`` (at least 1): the
    ``Delta_i / (|thetad_i| dt)`` samples the winch takes to turn one count, at most
    ``sqrt(2 r_i Delta_i / accel) / dt``, the time in which an acceleration ``accel`` (m/s^2, the
    model's unmodelled acceleration) moves the cable by one count.

    A reading keeps its error ``theta - round(theta)`` until the angle leaves its count: at
    1 kHz and slow speeds, tens of readings share one error, so they carry the information of
    about one reading, not of tens (``Delta^2 / 12`` is the variance of one error, not of their
    mean). The cap: past it, the motion the model cannot predict has moved the cable by a count
    and the error is new to the model (a platform at rest never leaves its count).

    Args:
      thetad: ``(n,)`` winch speeds, rad/s (the prior's); dt: sample time, s; accel: m/s^2.
    """
    quantum = encoder_quantum(robot)
    longest = jnp.sqrt(2.0 * robot.winch_radius * quantum / accel) / dt
    speed = jnp.maximum(jnp.abs(thetad), quantum / (longest * dt))
    return jnp.maximum(1.0, quantum / (speed * dt))


def lowpass_coefficient(dt, cutoff_hz) -> float | Array:
    """Smoothing factor ``beta = 1 - exp(-2 pi f_c dt)`` of a first-order low-pass (exact ZOH)."""
    if isinstance(dt, (int, float)) and isinstance(cutoff_hz, (int, float)):
        return 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt)
    return 1.0 - jnp.exp(-2.0 * jnp.pi * cutoff_hz * dt)


def lowpass_difference_step(carry, x: Array, dt, cutoff_hz):
    """One step of numerical differentiation followed by a first-order low-pass.

    Args:
      carry: ``(x_prev, rate_prev)``, the previous sample and filtered rate.
      x: the new sample.

    Returns:
      ``(new_carry, rate)`` with ``rate = rate_prev + beta ((x - x_prev) / dt - rate_prev)``.
    """
    x_prev, rate_prev = carry
    beta = lowpass_coefficient(dt, cutoff_hz)
    rate = rate_prev + beta * ((x - x_prev) / dt - rate_prev)
    return (x, rate), rate


def lowpass_difference(samples: Array, dt, cutoff_hz=15.0, initial_rate=None) -> Array:
    """Filtered numerical derivative of a sampled signal (paper Section 4.1), ``(T, ...)``.

    Backward difference then a first-order low-pass of bandwidth ``cutoff_hz``; the first
    sample's rate is ``initial_rate`` (default zero: a robot at rest).
    """
    rate0 = jnp.zeros_like(samples[0]) if initial_rate is None else initial_rate

    def step(carry, x):
        return lowpass_difference_step(carry, x, dt, cutoff_hz)

    _, rates = jax.lax.scan(step, (samples[0], rate0), samples[1:])
    return jnp.concatenate([rate0[None], rates], axis=0)
