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
    "AUGMENTATIONS",
    "augmentation_size",
    "augmented_robot",
    "run_augmented_observer",
    "split_estimate",
    "run_any_observer",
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
    static_argnames=(
        "accel", "encoders", "linearization", "return_covariances", "checkpoint", "fast"
    ),
)  # fmt: skip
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
    fast: bool = True,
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
      fast: use the model's structure (static; equal to ``fast=False`` to rounding): the
        encoders are a selection of the state (``measurement_indices``), the transition
        Jacobian is ``I + dt [[d qdd/d[qd, q]], [I, 0]]`` kept in that form
        (:class:`jaxcdpr.ekf.EulerJacobian`), and ``d qdd/d[qd, q]`` is analytic for the
        penalty and Cholesky Udwadia-Kalaba formulations (one ``jax.jacfwd`` of the
        accelerations for any other). ``False``: the generic EKF on ``jax.jacfwd`` of the
        whole transition.

    Returns:
      :class:`jaxcdpr.ekf.FilterResult` whose means are ``x_{k|k} = [qd; q]``.
    """
    from jaxcdpr.ekf import EulerJacobian
    from jaxcdpr.formulations.base import accel_jacobian

    if linearization not in ("exact", "approximate"):
        raise ValueError(f"linearization: expected 'exact' or 'approximate', got {linearization!r}")
    f = observer_transition(accel, robot, params, dt)
    h = encoder_measurement(robot, encoders)
    common = dict(return_covariances=return_covariances, checkpoint=checkpoint)
    if not fast:
        f_jac = None
        if linearization == "approximate":
            f_jac = approximate_transition_jacobian(accel, robot, params, dt)
        return extended_kalman_filter(
            f, h, Q, R, x0, P0, thetas, taus, f_jacobian=f_jac, **common
        )  # fmt: skip

    linearize = accel_jacobian(accel)
    k = robot.num_coordinates
    chosen = range(robot.n) if encoders is None else encoders
    indices = tuple(k + robot.d + int(i) for i in chosen)

    def transition(x: Array, u: Array):
        qd, q = split_state(x)
        qdd, jac = linearize(robot, params, q, qd, u)
        if linearization == "approximate":  # eq. 21: the q columns are dropped
            jac = jnp.concatenate([jac[:, :k], jnp.zeros_like(jac[:, k:])], axis=1)
        return x + dt * join_state(qdd, qd), EulerJacobian(jac, dt)

    return extended_kalman_filter(
        f, h, Q, R, x0, P0, thetas, taus,
        f_value_and_jacobian=transition, measurement_indices=indices, **common,
    )  # fmt: skip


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


#: What an observer may estimate besides ``[qd; q]`` (issue: payload and external force).
AUGMENTATIONS = ("none", "payload", "force")


def augmentation_size(robot: Robot, augment: str) -> int:
    """Extra state entries: 0 (``"none"``), 1 (``"payload"``, kg) or ``d`` (``"force"``, N)."""
    sizes = {"none": 0, "payload": 1, "force": robot.d}
    if augment not in sizes:
        raise ValueError(f"estimate: expected one of {AUGMENTATIONS}, got {augment!r}")
    return sizes[augment]


def split_estimate(robot: Robot, x: Array) -> tuple[Array, Array, Array]:
    """Split (stacked) observer states ``[qd; q; a]`` into ``qd``, ``q`` and the augmented ``a``
    (empty for a plain observer)."""
    k = robot.num_coordinates
    return x[..., :k], x[..., k : 2 * k], x[..., 2 * k :]


def augmented_robot(robot: Robot, augment: str, extra: Array) -> Robot:
    """The model robot with the augmented parameters applied (the formulations are reused).

    ``"payload"``: the end-effector mass becomes ``m + dm`` (inertia and weight);
    ``"force"``: a constant external force ``F`` on the end-effector, entered as the gravity
    ``g + F / m`` so that the generalized force is ``[m g + F; tau]``.
    """
    if augment == "payload":
        return dataclasses.replace(robot, mass=robot.mass + extra[0])
    if augment == "force":
        return dataclasses.replace(robot, gravity=robot.gravity + extra / robot.mass)
    return robot


@functools.partial(
    jax.jit, static_argnames=("accel", "augment", "encoders", "return_covariances", "checkpoint")
)
def run_augmented_observer(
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
    augment: str,
    encoders: tuple[int, ...] | None = None,
    return_covariances: bool = False,
    checkpoint: bool = False,
) -> FilterResult:
    """An EKF whose state ``[qd; q; a]`` also carries a payload offset or an external force.

    ``a`` follows a random walk (its intensity is the corresponding block of ``Q``) and acts
    through :func:`augmented_robot` on the same formulation ``accel``. Arguments as
    :func:`run_observer`, with ``Q, P0`` of size ``2 (d + n) + k`` (``k`` from
    :func:`augmentation_size`); only the exact (``jax.jacfwd``) linearisation is offered, since
    the payload is observable only through the Jacobian's ``a`` columns.
    """
    base = 2 * robot.num_coordinates

    def f(x, u):
        a = x[base:]
        step = observer_transition(accel, augmented_robot(robot, augment, a), params, dt)
        return jnp.concatenate([step(x[:base], u), a])

    h_base = encoder_measurement(robot, encoders)
    return extended_kalman_filter(
        f, lambda x: h_base(x[:base]), Q, R, x0, P0, thetas, taus,
        return_covariances=return_covariances, checkpoint=checkpoint,
    )  # fmt: skip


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
      estimate: also estimate ``"payload"`` (a mass offset ``dm``, kg, on inertia and weight)
        or ``"force"`` (a constant external force, N); ``"none"`` is the plain observer.
      q_payload, q_force: random-walk variance per step of ``dm`` (kg^2) and of each force
        component (N^2).
      p0_payload, p0_force: their prior variances (the prior mean is zero).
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
    estimate: str = "none"
    q_payload: float = 1e-8
    q_force: float = 1e-6
    p0_payload: float = 0.25
    p0_force: float = 4.0

    def augmentation(self, robot: Robot) -> tuple[Array, Array]:
        """Random-walk variances and prior variances of the augmented entries, ``(k,)`` each."""
        k = augmentation_size(robot, self.estimate)
        q = self.q_payload if self.estimate == "payload" else self.q_force
        p = self.p0_payload if self.estimate == "payload" else self.p0_force
        dtype = robot.mass.dtype
        return jnp.full((k,), q, dtype), jnp.full((k,), p, dtype)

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
        q_aug, _ = self.augmentation(robot)
        if q_aug.shape[0]:
            Q = jax.scipy.linalg.block_diag(Q, jnp.diag(q_aug))
        return Q, R

    def prior(self, robot: Robot, x0: Array, P0: Array) -> tuple[Array, Array]:
        """Extend a prior on ``[qd; q]`` with the augmented entries (zero mean)."""
        _, p_aug = self.augmentation(robot)
        if not p_aug.shape[0]:
            return x0, P0
        return (jnp.concatenate([x0, jnp.zeros_like(p_aug)]),
                jax.scipy.linalg.block_diag(P0, jnp.diag(p_aug)))  # fmt: skip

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
    x0, P0 = config.prior(model, x0, config.p0 * jnp.eye(x0.shape[0], dtype=x0.dtype))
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
      x0, P0: prior of the full (augmented, if ``config.estimate``) state.
    """
    accel, params = observer_model(name, config)
    Q, R = config.noise(model)
    return run_any_observer(
        accel, model, params, Q, R, thetas, taus, dt, x0, P0, augment=config.estimate,
        encoders=config.encoders, linearization=config.linearization,
        return_covariances=return_covariances,
    )  # fmt: skip


def run_any_observer(
    accel: Accel,
    model: Robot,
    params,
    Q: Array,
    R: Array,
    thetas: Array,
    taus: Array,
    dt,
    x0: Array,
    P0: Array,
    *,
    augment: str = "none",
    encoders: tuple[int, ...] | None = None,
    linearization: str = "exact",
    return_covariances: bool = False,
    checkpoint: bool = False,
) -> FilterResult:
    """:func:`run_observer` or, if ``augment`` is not ``"none"``, :func:`run_augmented_observer`
    (the parameters may be traced, e.g. under ``jax.grad``)."""
    if augment == "none":
        return run_observer(
            accel, model, params, Q, R, thetas, taus, dt, x0, P0, encoders=encoders,
            linearization=linearization, return_covariances=return_covariances,
            checkpoint=checkpoint,
        )  # fmt: skip
    if linearization != "exact":
        raise ValueError("estimate: augmented observers use the exact linearization")
    return run_augmented_observer(
        accel, model, params, Q, R, thetas, taus, dt, x0, P0, augment=augment,
        encoders=encoders, return_covariances=return_covariances, checkpoint=checkpoint,
    )  # fmt: skip


def observer_tensions(
    name: str, model: Robot, config: ObserverConfig, means: Array, taus: Array
) -> Array:
    """Cable tensions ``(T, n)`` (N) implied by estimated states and measured torques.

    From the observer model's multipliers at each estimated state ``x_k`` under ``tau_k``
    (SPEC section 3: the torques of row ``k``, acting until row ``k + 1``).
    """
    accel, params = observer_model(name, config)
    base = 2 * model.num_coordinates

    def one(x, tau):
        robot = augmented_robot(model, config.estimate, x[base:])
        qd, q = split_state(x[:base])
        return cable_tensions(robot, q, qd, accel(robot, params, q, qd, tau), tau)

    return jax.vmap(one)(means, taus)
