"""CDPR observers: EKF-P and EKF-UK (paper Sections 3, 4.2-4.3).

An observer is a formulation (penalty or Udwadia-Kalaba) discretised by forward Euler at the
sample time (eqs. 21-24), observed through the encoder angles, and run by the generic
:func:`jaxcdpr.ekf.extended_kalman_filter`. The state is ``x = [qd; q]`` of size ``2 (d + n)``
(velocities first, eq. 24); the inputs are the measured motor torques.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import Array

from jaxcdpr.ekf import FilterResult, extended_kalman_filter
from jaxcdpr.formulations.base import (
    Accel,
    BaumgarteParams,
    PenaltyParams,
    cable_tensions,
    join_state,
    split_state,
    vector_field,
)
from jaxcdpr.formulations.penalty import penalty_accel
from jaxcdpr.formulations.udwadia_kalaba import udwadia_kalaba_accel
from jaxcdpr.integrators import explicit_euler
from jaxcdpr.kinematics import inverse_kinematics
from jaxcdpr.robot import Robot
from jaxcdpr.sensors import quantization_variance

__all__ = [
    "default_noise",
    "rest_state",
    "encoder_measurement",
    "observer_transition",
    "approximate_transition_jacobian",
    "run_observer",
    "ekf_p",
    "ekf_uk",
    "udwadia_kalaba_cholesky_accel",
    "OBSERVER_NAMES",
    "ObserverConfig",
    "estimate_states",
    "filter_from",
    "observer_model",
    "observer_tensions",
]

#: Udwadia-Kalaba with ``B^+ = B^T (B B^T)^-1`` instead of the SVD pseudoinverse.
udwadia_kalaba_cholesky_accel = functools.partial(udwadia_kalaba_accel, method="cholesky")


def default_noise(
    robot: Robot,
    encoders: tuple[int, ...] | None = None,
    *,
    q_velocity: float = 5e-7,
    q_motor_speed: float = 5e-9,
    q_position: float = 1e-12,
) -> tuple[Array, Array]:
    """The SPEC's starting ``Q`` (per step) and ``R`` for a robot (SPEC section 2).

    ``Q = diag(q_velocity I_d, q_motor_speed I_n, q_position I_{d+n})`` on ``x = [qd; q]``,
    in (m/s)^2, (rad/s)^2, m^2 and rad^2; ``R = diag(Delta_i^2 / 12)`` over the encoders used.
    """
    dtype = robot.mass.dtype
    q_diag = jnp.concatenate(
        [
            jnp.full((robot.d,), q_velocity, dtype),
            jnp.full((robot.n,), q_motor_speed, dtype),
            jnp.full((robot.num_coordinates,), q_position, dtype),
        ]
    )
    idx = jnp.arange(robot.n) if encoders is None else jnp.asarray(encoders)
    return jnp.diag(q_diag), jnp.diag(quantization_variance(robot)[idx])


def rest_state(robot: Robot, p: Array) -> Array:
    """The state ``x = [0; p; theta(p)]`` of the robot at rest at ``p``, ``(2 (d + n),)``."""
    q = jnp.concatenate([p, inverse_kinematics(robot, p)])
    return join_state(jnp.zeros_like(q), q)


def encoder_measurement(robot: Robot, encoders: tuple[int, ...] | None = None):
    """``h(x) = theta[encoders]``: the angles of the motors that carry an encoder."""
    idx = jnp.arange(robot.n) if encoders is None else jnp.asarray(encoders)

    def h(x: Array) -> Array:
        _, q = split_state(x)
        return q[robot.d + idx]

    return h


def observer_transition(accel: Accel, robot: Robot, params, dt) -> Callable[[Array, Array], Array]:
    """Forward-Euler transition ``x_k = x_{k-1} + dt [qdd; qd]`` of a formulation (eq. 22)."""
    return explicit_euler(vector_field(accel, robot, params), dt)


def approximate_transition_jacobian(accel: Accel, robot: Robot, params, dt):
    """The paper's approximate linearisation (eq. 21): the dependence on ``q`` is dropped.

    ``A_d = I + dt [[d qdd / d qd, 0], [I, 0]]``: only the velocity Jacobian of the
    accelerations is kept (the paper's ``-Mbar^-1 Cbar``), the ``q`` columns are those of a
    double integrator.
    """

    def jacobian(x: Array, u: Array) -> Array:
        qd, q = split_state(x)
        k = qd.shape[-1]
        dacc = jax.jacfwd(lambda v: accel(robot, params, q, v, u))(qd)
        eye = jnp.eye(k, dtype=x.dtype)
        top = jnp.concatenate([dacc, jnp.zeros((k, k), x.dtype)], axis=1)
        bottom = jnp.concatenate([eye, jnp.zeros((k, k), x.dtype)], axis=1)
        return jnp.eye(2 * k, dtype=x.dtype) + dt * jnp.concatenate([top, bottom], axis=0)

    return jacobian


@functools.partial(
    jax.jit,
    static_argnames=("accel", "encoders", "linearization", "return_covariances", "checkpoint"),
)
def run_observer(
    accel: Accel,
    robot: Robot,
    params,
    Q: Array,
    R: Array,
    thetas: Array,
    taus: Array,
    dt,
    x0: Array,
    P0: Array,
    *,
    encoders: tuple[int, ...] | None = None,
    linearization: str = "exact",
    return_covariances: bool = False,
    checkpoint: bool = False,
) -> FilterResult:
    """Run a CDPR EKF built on any formulation over encoder angles and torques.

    Args:
      accel: a formulation, ``accel(robot, params, q, qd, tau) -> qdd`` (static).
      robot: the observer's model of the robot (may differ from the "real system").
      params: the formulation's parameters (e.g. :class:`PenaltyParams`).
      Q, R: ``(2(d+n), 2(d+n))`` process and ``(n_e, n_e)`` measurement noise covariances.
      thetas: ``(T, n_e)`` measured angles of the encoders in ``encoders``, rad (NaN: missing).
      taus: ``(T, n)`` measured torques, N m; ``tau_k`` acts from sample ``k`` to ``k + 1``.
      dt: sample time, s.
      x0, P0: prior mean and covariance of the state at the first sample.
      encoders: indices of the motors that carry an encoder (static); default all.
      linearization: ``"exact"`` (``jax.jacfwd`` of the transition) or ``"approximate"``
        (eq. 21, :func:`approximate_transition_jacobian`).
      return_covariances: keep the full covariance histories.
      checkpoint: ``jax.checkpoint`` each filter step (bounded memory for long gradients).

    Returns:
      :class:`jaxcdpr.ekf.FilterResult` whose means are ``x_{k|k} = [qd; q]``.
    """
    f = observer_transition(accel, robot, params, dt)
    if linearization == "exact":
        f_jac = None
    elif linearization == "approximate":
        f_jac = approximate_transition_jacobian(accel, robot, params, dt)
    else:
        raise ValueError(f"linearization: expected 'exact' or 'approximate', got {linearization!r}")
    return extended_kalman_filter(
        f,
        encoder_measurement(robot, encoders),
        Q,
        R,
        x0,
        P0,
        thetas,
        taus,
        f_jacobian=f_jac,
        return_covariances=return_covariances,
        checkpoint=checkpoint,
    )


def ekf_p(robot: Robot, params: PenaltyParams, Q, R, thetas, taus, dt, x0, P0, **kwargs):
    """EKF-P: the observer on the penalty formulation (Section 4.2). See :func:`run_observer`."""
    return run_observer(penalty_accel, robot, params, Q, R, thetas, taus, dt, x0, P0, **kwargs)


def ekf_uk(
    robot: Robot,
    params: BaumgarteParams,
    Q,
    R,
    thetas,
    taus,
    dt,
    x0,
    P0,
    *,
    method: str = "pinv",
    **kwargs,
):
    """EKF-UK: the observer on Udwadia-Kalaba with Baumgarte terms (Section 4.3).

    ``method="pinv"`` is the paper's SVD pseudoinverse; ``"cholesky"`` is equal while
    ``J M^-1/2`` has full row rank, and cheaper. See :func:`run_observer`.
    """
    accel = {"pinv": udwadia_kalaba_accel, "cholesky": udwadia_kalaba_cholesky_accel}.get(method)
    if accel is None:
        raise ValueError(f"method: expected 'pinv' or 'cholesky', got {method!r}")
    return run_observer(accel, robot, params, Q, R, thetas, taus, dt, x0, P0, **kwargs)


#: The observers by the names the paper and the command line use.
OBSERVER_NAMES = ("EKF-P", "EKF-UK")


@dataclasses.dataclass(frozen=True)
class ObserverConfig:
    """Everything an observer needs besides the robot model and the data (hashable, static).

    The defaults are SPEC section 2's starting point.

    Attributes:
      penalty: EKF-P's ``(alpha, xi, omega)``.
      baumgarte: EKF-UK's ``(chi, phi)``.
      q_velocity, q_motor_speed, q_position: diagonal of ``Q`` per step, see
        :func:`default_noise`.
      p0: initial covariance ``P0 = p0 I``.
      encoders: motors that carry an encoder (0-based indices; ``None``: all).
      linearization: ``"exact"`` (``jax.jacfwd``) or ``"approximate"`` (eq. 21).
      uk_method: ``"pinv"`` (the paper's SVD pseudoinverse) or ``"cholesky"``.
      q_diag: the full diagonal of ``Q`` (``2 (d + n)`` values, e.g. tuned); overrides the
        three ``q_*`` numbers.
      r_diag: the diagonal of ``R`` (one value per encoder used); default ``Delta^2 / 12``.
    """

    penalty: PenaltyParams = PenaltyParams(1e5, 1.0, 50.0)
    baumgarte: BaumgarteParams = BaumgarteParams(50.0, 50.0)
    q_velocity: float = 5e-7
    q_motor_speed: float = 5e-9
    q_position: float = 1e-12
    p0: float = 1e-12
    encoders: tuple[int, ...] | None = None
    linearization: str = "exact"
    uk_method: str = "pinv"
    q_diag: tuple[float, ...] | None = None
    r_diag: tuple[float, ...] | None = None

    def noise(self, robot: Robot) -> tuple[Array, Array]:
        """``(Q, R)`` for ``robot`` (see :func:`default_noise`)."""
        Q, R = default_noise(
            robot,
            self.encoders,
            q_velocity=self.q_velocity,
            q_motor_speed=self.q_motor_speed,
            q_position=self.q_position,
        )
        for key, value, default in (("q_diag", self.q_diag, Q), ("r_diag", self.r_diag, R)):
            if value is not None and len(value) != default.shape[0]:
                raise ValueError(
                    f"{key}: expected {default.shape[0]} values for this robot and encoder "
                    f"set, got {len(value)}"
                )
        if self.q_diag is not None:
            Q = jnp.diag(jnp.asarray(self.q_diag, dtype=Q.dtype))
        if self.r_diag is not None:
            R = jnp.diag(jnp.asarray(self.r_diag, dtype=R.dtype))
        return Q, R

    def select(self, thetas: Array) -> Array:
        """The columns of ``(T, n)`` angles read by this observer's encoders."""
        return thetas if self.encoders is None else thetas[:, jnp.asarray(self.encoders)]


def estimate_states(
    name: str,
    model: Robot,
    config: ObserverConfig,
    thetas: Array,
    taus: Array,
    dt,
    p_start: Array,
    *,
    return_covariances: bool = False,
) -> FilterResult:
    """Run observer ``name`` (``"EKF-P"`` or ``"EKF-UK"``) from rest at ``p_start``.

    Args:
      model: the observer's robot model.
      config: parameters, noise and options of the observer.
      thetas: ``(T, n)`` angles of all motors as the encoders report them (the observer reads
        only ``config.encoders``), rad.
      taus: ``(T, n)`` measured torques, N m.
      dt: sample time, s.
      p_start: ``(d,)`` position where the robot starts at rest, m.
    """
    x0 = rest_state(model, jnp.asarray(p_start, dtype=model.mass.dtype))
    P0 = config.p0 * jnp.eye(x0.shape[0], dtype=x0.dtype)
    return filter_from(
        name, model, config, config.select(thetas), taus, dt, x0, P0,
        return_covariances=return_covariances,
    )  # fmt: skip


def observer_model(name: str, config: ObserverConfig) -> tuple[Accel, object]:
    """The formulation and its parameters behind observer ``name``: ``(accel, params)``."""
    if name == "EKF-P":
        return penalty_accel, config.penalty
    if name == "EKF-UK":
        if config.uk_method not in ("pinv", "cholesky"):
            raise ValueError(f"uk_method: expected 'pinv' or 'cholesky', got {config.uk_method!r}")
        cholesky = config.uk_method == "cholesky"
        return (udwadia_kalaba_cholesky_accel if cholesky else udwadia_kalaba_accel), (
            config.baumgarte
        )
    raise ValueError(f"observer: expected one of {OBSERVER_NAMES}, got {name!r}")


def filter_from(
    name: str,
    model: Robot,
    config: ObserverConfig,
    thetas: Array,
    taus: Array,
    dt,
    x0: Array,
    P0: Array,
    *,
    return_covariances: bool = False,
) -> FilterResult:
    """Run observer ``name`` from a given prior ``(x0, P0)`` (e.g. to continue a long log).

    Args:
      thetas: ``(T, n_e)`` angles of ``config.encoders`` only (already selected), rad.
    """
    accel, params = observer_model(name, config)
    Q, R = config.noise(model)
    return run_observer(
        accel, model, params, Q, R, thetas, taus, dt, x0, P0,
        encoders=config.encoders, linearization=config.linearization,
        return_covariances=return_covariances,
    )  # fmt: skip


def observer_tensions(
    name: str, model: Robot, config: ObserverConfig, means: Array, taus: Array
) -> Array:
    """Cable tensions ``(T, n)`` (N) implied by estimated states and measured torques.

    From the observer model's multipliers at each estimated state ``x_k`` under ``tau_k``
    (SPEC section 3: the torques of row ``k``, acting until row ``k + 1``).
    """
    accel, params = observer_model(name, config)

    def one(x, tau):
        qd, q = split_state(x)
        return cable_tensions(model, q, qd, accel(model, params, q, qd, tau), tau)

    return jax.vmap(one)(means, taus)
