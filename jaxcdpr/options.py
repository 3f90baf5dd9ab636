"""What an observer is (static options) and what it is tuned by (array parameters).

:class:`ObserverOptions` changes the program: the formulation, the linearisation, which motors
carry an encoder, what is estimated besides ``[qd; q]``. It is hashable, a static argument of
``jax.jit``. :class:`ObserverParams` holds every number a user may tune or sweep (the
formulation's ``alpha, xi, omega`` or ``chi, phi``, ``Q``, ``R``, ``P0``, ``dt``) as array
leaves of a pytree: ``jax.grad`` and ``jax.vmap`` reach them, and new values never recompile.
:func:`default_params` derives them from the robot itself.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxcdpr.augmentations import (
    AUGMENTATIONS,
    TORQUE_PRIOR_RATIO,
    augmentation_names,
    augmentation_parts,
    augmentation_size,
    augmentation_units,
    augmentation_variances,
    holding_torques,
    workspace_length,
)
from jaxcdpr.encoders import dwell_samples, encoder_quantum, quantization_variance
from jaxcdpr.formulations import (
    PENALTY,
    UDWADIA_KALABA,
    UDWADIA_KALABA_PINV,
    BaumgarteParams,
    Formulation,
    PenaltyParams,
)
from jaxcdpr.robot import Robot
from jaxcdpr.robot_files import SensorNoise

__all__ = [
    "FORMULATIONS",
    "AUGMENTATIONS",
    "ObserverOptions",
    "ObserverParams",
    "default_params",
    "default_process_noise",
    "initial_covariance",
    "length_quantum",
    "workspace_length",
    "unmodelled_acceleration",
    "augmentation_size",
    "augmentation_parts",
    "augmentation_names",
    "augmentation_units",
    "holding_torques",
    "state_size",
    "OBSERVER_NAMES",
    "options_for",
    "SENSORS",
    "PLATFORM_SENSORS",
    "sensor_sizes",
    "refuse_platform_sensors",
    "MOTIONS",
    "QUANTIZATIONS",
    "encoder_noise",
    "model_error_variance",
]

#: The formulations an observer may be built on, by name.
FORMULATIONS = ("penalty", "udwadia_kalaba")
#: The observers by the names the paper and the command line use.
OBSERVER_NAMES = ("EKF-P", "EKF-UK")
#: The sensors an observer may fuse besides the encoders (SPEC section 3), in the canonical
#: order of ``ObserverOptions.sensors`` and of the stacked measurement: load cells (cable
#: tensions, N), an accelerometer (the end-effector's specific force ``pdd - g``, m/s^2) and a
#: position tracker (the end-effector's position, m). See :mod:`jaxcdpr.measurements`.
SENSORS = ("tension", "acceleration", "position")
#: A rigid platform's sensors (SPEC section 6): those, then an orientation tracker and a
#: gyroscope (:mod:`jaxcdpr.platform_sensors`); the canonical order of ``opts.sensors``.
PLATFORM_SENSORS = SENSORS + ("orientation", "gyroscope")
#: What predicts the motion: the formulation under the torques, or the accelerometer
#: (:mod:`jaxcdpr.inertial`).
MOTIONS = ("dynamic", "inertial")
#: How the encoders' quantization error is modelled (``ObserverOptions(quantization=...)``):
#: ``"white"`` (independent from sample to sample, ``R`` per reading) or ``"dwell"`` (``R``
#: times the samples a reading keeps its error: :func:`encoder_noise`).
QUANTIZATIONS = ("white", "dwell")

# The SPEC's starting Q for the paper robot at dt = 1 ms, written as dimensionless design numbers
# so that it carries over to any robot and sample time (see unmodelled_acceleration):
# TRACKING_INDEX = sigma_a dt^2 / sigma_l, the end-effector's unmodelled acceleration over one
# step against the quantization of a cable length (Kalata's tracking index; 4.68e-3 on the
# paper robot: sqrt(5e-7) 1e-3 m over 0.05 m x 2 pi / 600 / sqrt(12)); SIGMA_G = sigma_a / |g|
# (0.072); MOTOR_RATIO and ANGLE_RATIO, the shares of that acceleration noise seen directly by
# the motor speeds and the winch angles (over r_i).
PAPER_LENGTH_QUANTUM = 0.05 * 2.0 * math.pi / 600.0 / math.sqrt(12.0)  # m, SPEC section 2
TRACKING_INDEX = math.sqrt(5e-7) * 1e-3 / PAPER_LENGTH_QUANTUM
SIGMA_G = math.sqrt(5e-7) / (1e-3 * 9.81)
MOTOR_RATIO = 0.005
ANGLE_RATIO = 0.05


@dataclasses.dataclass(frozen=True)
class ObserverOptions:
    """The static choices that make an observer (hashable; ``jax.jit`` static argument).

    Attributes:
      formulation: ``"penalty"`` (EKF-P, eqs. 6-9), ``"udwadia_kalaba"`` (EKF-UK, eqs. 10-14)
        or a :class:`~jaxcdpr.formulations.Formulation` of your own (its ``accel_and_jacobian``
        gives the fast path; without one, one ``jax.jacfwd`` of ``accel`` per step).
      linearization: ``"exact"`` (the whole transition Jacobian) or ``"approximate"`` (the
        paper's eq. 21: the dependence of the accelerations on ``q`` dropped).
      uk_method: EKF-UK's ``B^+``: ``"cholesky"`` (``B^T (B B^T)^-1``, equal while every cable
        is taut, analytic Jacobian) or ``"pinv"`` (the paper's SVD pseudoinverse).
      encoders: ``None`` (every motor) or a tuple of the 0-based motors that carry an encoder.
      augment: ``"none"`` or one or more of ``"payload"``, ``"payload-com"`` (rigid
        platforms; not with ``"payload"``), ``"force"``, ``"torque-bias"``, ``"friction"``,
        ``"cable-length"``, ``"exit-points"``, ``"attachments"`` (a rigid platform's) joined
        by commas (:data:`AUGMENTATIONS`), or a
        sequence of those names or :class:`~jaxcdpr.augmentations.Augmentation` values; kept
        as the comma-joined string in canonical order (:mod:`jaxcdpr.augmentations`).
      gate: innovation gate in standard deviations per encoder (``None``: every reading is
        used): a reading whose innovation exceeds ``gate sqrt(P_ii + R_ii)`` is treated as
        missing (:func:`jaxcdpr.updates.gate_readings`; ``jaxcdpr estimate`` uses 5).
        It applies per component to the other sensors too.
      sensors: the sensors fused besides the encoders, a tuple of names of :data:`SENSORS`
        (or one comma-separated string), kept in that canonical order; ``()``: encoders only.
        Each needs its noise in ``ObserverParams`` (``R_tension``, ``R_acceleration``,
        ``R_position``; :func:`default_params` takes them from a
        :class:`~jaxcdpr.robot_files.SensorNoise`).
      motion: ``"dynamic"`` (the formulation under the torques predicts the motion) or
        ``"inertial"`` (the accelerometer drives the prediction of position and velocity, with
        a bias state per axis at the end of the state; needs ``"acceleration"`` in
        ``sensors``, no load cells and no augmentation: :mod:`jaxcdpr.inertial`; a rigid
        platform also needs ``"gyroscope"``, a strapdown: :mod:`jaxcdpr.rigid_inertial`).
      quantization: ``"white"`` (each reading's error independent: ``params.R`` per reading,
        the paper's), ``"dwell"`` (``params.R`` times the samples the reading keeps its error,
        :func:`encoder_noise`) or ``None``: ``"dwell"`` on a rigid platform, ``"white"`` on a
        point mass (SPEC section 2's scenario).
    """

    formulation: str | Formulation = "penalty"
    linearization: str = "exact"
    uk_method: str = "cholesky"
    encoders: tuple[int, ...] | None = None
    augment: str = "none"
    gate: float | None = None
    sensors: tuple[str, ...] = ()
    motion: str = "dynamic"
    quantization: str | None = None

    def __post_init__(self):
        if not isinstance(self.formulation, Formulation) and self.formulation not in FORMULATIONS:
            raise ValueError(
                f"formulation: expected one of {FORMULATIONS} or a Formulation, got "
                f"{self.formulation!r}"
            )
        if self.linearization not in ("exact", "approximate"):
            raise ValueError(
                f"linearization: expected 'exact' or 'approximate', got {self.linearization!r}"
            )
        if self.uk_method not in ("cholesky", "pinv"):
            raise ValueError(f"uk_method: expected 'cholesky' or 'pinv', got {self.uk_method!r}")
        if self.gate is not None and not (float(self.gate) > 0 and math.isfinite(self.gate)):
            raise ValueError(
                f"gate: expected a positive number of standard deviations or None, "
                f"got {self.gate!r}"
            )
        object.__setattr__(self, "augment", ",".join(augmentation_parts(self.augment)) or "none")
        if self.encoders is not None:
            enc = tuple(int(i) for i in self.encoders)
            if not enc or len(set(enc)) != len(enc) or min(enc) < 0:
                raise ValueError(f"encoders: expected distinct 0-based motors, got {enc}")
            object.__setattr__(self, "encoders", enc)
        object.__setattr__(self, "sensors", _canonical_sensors(self.sensors))
        if self.quantization is not None and self.quantization not in QUANTIZATIONS:
            raise ValueError(
                f"quantization: expected one of {QUANTIZATIONS} or None, got {self.quantization!r}"
            )
        if self.motion not in MOTIONS:
            raise ValueError(f"motion: expected one of {MOTIONS}, got {self.motion!r}")
        if self.motion == "inertial" and (
            "acceleration" not in self.sensors
            or "tension" in self.sensors
            or self.augment != "none"
        ):
            raise ValueError(
                f"motion='inertial': needs the accelerometer in sensors and takes neither load "
                f"cells nor an augmentation (got sensors={self.sensors}, augment="
                f"{self.augment!r}; jaxcdpr.inertial)"
            )

    @property
    def model(self) -> Formulation:
        """The :class:`~jaxcdpr.formulations.Formulation` the observer runs."""
        if isinstance(self.formulation, Formulation):
            return self.formulation
        if self.formulation == "penalty":
            return PENALTY
        return UDWADIA_KALABA if self.uk_method == "cholesky" else UDWADIA_KALABA_PINV

    @property
    def name(self) -> str:
        """``"EKF-P"``, ``"EKF-UK"`` or the custom formulation's name."""
        if isinstance(self.formulation, Formulation):
            return self.formulation.name
        return "EKF-P" if self.formulation == "penalty" else "EKF-UK"

    def quantization_for(self, robot: Robot) -> str:
        """``quantization`` on ``robot``: ``None`` is ``"dwell"`` on a rigid platform and
        ``"white"`` on a point mass."""
        if self.quantization is not None:
            return self.quantization
        return "dwell" if robot.rigid else "white"

    def encoder_indices(self, robot: Robot) -> tuple[int, ...]:
        """The motors read, checked against ``robot`` (fewer than ``d`` encoders are allowed:
        the model may still make the state observable, but forward kinematics cannot start)."""
        enc = tuple(range(robot.n)) if self.encoders is None else self.encoders
        if max(enc) >= robot.n:
            raise ValueError(f"encoders: expected motors in 0..{robot.n - 1}, got {enc}")
        return enc


def _canonical_sensors(sensors) -> tuple[str, ...]:
    """``sensors`` as a tuple of distinct names of :data:`SENSORS` in canonical order."""
    names = sensors.split(",") if isinstance(sensors, str) else sensors
    try:
        names = [str(s).strip() for s in names if str(s).strip()]
    except TypeError:
        names = None
    known = PLATFORM_SENSORS
    if names is None or any(s not in known for s in names) or len(set(names)) != len(names):
        raise ValueError(f"sensors: expected distinct names of {known}, got {sensors!r}")
    return tuple(s for s in known if s in names)


def sensor_sizes(robot: Robot) -> dict[str, int]:
    """Components of each sensor the robot may carry: ``n`` load cells, ``d`` axes of the
    accelerometer and of the tracker; a rigid platform also the orientation tracker's and the
    gyroscope's ``twist_size - d`` (3 spatial, 1 planar: the innovation's size)."""
    sizes = {"tension": robot.n, "acceleration": robot.d, "position": robot.d}
    if robot.rigid:
        sizes.update(orientation=robot.twist_size - robot.d, gyroscope=robot.twist_size - robot.d)
    return sizes


def options_for(name: str, **kwargs) -> ObserverOptions:
    """:class:`ObserverOptions` of observer ``"EKF-P"`` or ``"EKF-UK"`` (other fields as given)."""
    if name not in OBSERVER_NAMES:
        raise ValueError(f"observer: expected one of {OBSERVER_NAMES}, got {name!r}")
    return ObserverOptions(formulation="penalty" if name == "EKF-P" else "udwadia_kalaba", **kwargs)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ObserverParams:
    """Every number of an observer, as array leaves (a pytree: ``grad``, ``vmap``, no recompile).

    Attributes:
      formulation: :class:`~jaxcdpr.formulations.PenaltyParams` ``(alpha, xi, omega)`` or
        :class:`~jaxcdpr.formulations.BaumgarteParams` ``(chi, phi)``.
      Q: ``(nx, nx)`` process noise per step on ``x = [qd; q; a]`` ((m/s)^2, (rad/s)^2, m^2,
        rad^2; kg^2 or N^2 on the augmented ``a``).
      R: ``(ne, ne)`` encoder noise, rad^2, over the encoders read.
      P0: ``(nx, nx)`` covariance of the initial state.
      dt: ``()`` sample time, s.
      R_tension: ``(n, n)`` load-cell noise, N^2; ``None`` without load cells
        (``ObserverOptions.sensors``).
      R_acceleration: ``(d, d)`` accelerometer noise, (m/s^2)^2; ``None`` without.
      R_position: ``(d, d)`` position-tracker noise, m^2; ``None`` without.
      R_orientation, R_gyroscope: a rigid platform's orientation tracker (rad^2, world-frame
        rotation vector) and gyroscope ((rad/s)^2, body frame), ``(3, 3)`` (planar ``(1, 1)``).
    """

    formulation: PenaltyParams | BaumgarteParams
    Q: Array
    R: Array
    P0: Array
    dt: Array
    R_tension: Array | None = None
    R_acceleration: Array | None = None
    R_position: Array | None = None
    R_orientation: Array | None = None
    R_gyroscope: Array | None = None


def state_size(robot: Robot, opts: ObserverOptions) -> int:
    """Size of the observer's state ``[qd; q; a]``: ``2 (d + n)`` plus the augmentation (plus
    ``d`` accelerometer biases with ``motion="inertial"``)."""
    inertial = robot.d if opts.motion == "inertial" else 0
    return 2 * robot.num_coordinates + augmentation_size(robot, opts.augment) + inertial


def length_quantum(robot: Robot) -> Array:
    """RMS over the cables of a cable length's quantization, ``sigma_l = r_i Delta_i / sqrt(12)``,
    m (1.51e-4 m on the paper robot)."""
    return jnp.sqrt(jnp.mean((robot.winch_radius * encoder_quantum(robot)) ** 2 / 12.0))


def unmodelled_acceleration(robot: Robot, dt) -> Array:
    """The default end-effector acceleration noise ``sigma_a``, m/s^2 (0.707 on the paper robot
    at 1 ms): the geometric mean of two ways to carry the paper's value to another robot,

    - ``a_q = TRACKING_INDEX sigma_l / dt^2``: the paper's balance between the model and the
      encoders (Kalata's tracking index), in the robot's own length resolution ``sigma_l``
      (:func:`length_quantum`: winch radii and encoder counts) and sample time;
    - ``a_m = SIGMA_G |g|``: the paper's model error as a fraction of gravity (7.2 %), which
      sets the size of a cable robot's accelerations.

    ``sigma_a = sqrt(a_q a_m)``. Either alone fails on a robot far from the paper's: ``a_m``
    trusts a fine encoder too little, ``a_q`` trusts the model too much at a slow loop (the
    Euler step's error grows with ``dt``). Measured on ``spatial_8cable`` (1 s motion, 10 %
    inertia error, median velocity RMS over 4 draws, mm/s; 8192 counts/rev at 2 / 1 ms):
    ``a_q`` 2.46 / 1.40, ``a_m`` 1.66 / 1.23, ``sqrt(a_q a_m)`` 0.97 / 0.80; at 600 counts/rev
    the three are within 15 % of each other (2.4-3.0).
    """
    a_q = TRACKING_INDEX * length_quantum(robot) / jnp.asarray(dt) ** 2
    a_m = SIGMA_G * jnp.linalg.norm(robot.gravity)
    return jnp.sqrt(a_q * a_m)


def default_process_noise(robot: Robot, dt) -> Array:
    """Diagonal of ``Q`` per step on ``x = [qd; q]`` for any robot and sample time, ``(2(d+n),)``.

    From one unmodelled acceleration ``sigma_a`` (:func:`unmodelled_acceleration`: the
    robot's winch radii, encoder resolution, gravity and ``dt``): ``(sigma_a dt)^2`` on the
    end-effector velocities; ``(MOTOR_RATIO sigma_a dt / r_i)^2`` on the motor speeds;
    ``2 (sigma_a dt^2)^2`` on the positions (a random walk of the integrated noise) and
    ``2 (ANGLE_RATIO sigma_a dt^2 / r_i)^2`` on the angles (through the robot's own radii).
    On the paper robot at 1 ms these are the SPEC's 5e-7, 5e-9 and 1e-12. A robot with ten
    times its winch radii (same encoders) gets 10 times the variances on ``qd`` and ``p``
    (its cable lengths are quantized 10 times coarser) and a tenth on motor speeds and angles.
    """
    r = robot.winch_radius
    sigma_a = unmodelled_acceleration(robot, dt)
    d = robot.d
    ones = jnp.ones((d,), r.dtype)
    return jnp.concatenate(
        [
            ones * (sigma_a * dt) ** 2,
            (MOTOR_RATIO * sigma_a * dt / r) ** 2,
            ones * 2.0 * (sigma_a * dt**2) ** 2,
            2.0 * (ANGLE_RATIO * sigma_a * dt**2 / r) ** 2,
        ]
    )


def encoder_noise(
    robot: Robot, opts: ObserverOptions, params: ObserverParams, x: Array, dt=None
) -> Array:
    """The encoders' noise covariance for the update of the prior mean ``x``, ``(ne, ne)``.

    ``"white"`` quantization (:meth:`ObserverOptions.quantization_for`): ``params.R``.
    ``"dwell"``: ``D params.R D`` with ``D = diag(sqrt(N_i))``, ``N_i`` the samples encoder
    ``i``'s reading keeps its error at the prior's winch speed
    (:func:`jaxcdpr.encoders.dwell_samples`, capped by :func:`unmodelled_acceleration`): the
    information of a count spread over the readings that share it. The gate still judges a
    reading against ``params.R`` (the size of one error).

    Args:
      x: the prior mean (its winch speeds: ``x[num_velocities - n : num_velocities]``);
      dt: the sample time, s (``None``: ``params.dt``).
    """
    if opts.quantization_for(robot) == "white":
        return params.R
    dt = params.dt if dt is None else dt
    nv = robot.num_velocities
    thetad = x[nv - robot.n : nv]
    accel = unmodelled_acceleration(robot, dt)
    n = dwell_samples(robot, thetad, dt, accel)[jnp.asarray(opts.encoder_indices(robot))]
    scale = jnp.sqrt(n).astype(params.R.dtype)
    return params.R * scale[:, None] * scale[None, :]


def initial_covariance(robot: Robot) -> Array:
    """``P0`` on ``[qd; q]`` for a robot at rest located by quantized forward kinematics.

    Positions: ``s_p^2 = (2 max_i r_i Delta_i)^2`` (the start-location tolerance); angles:
    ``Delta_i^2``; velocities ``(s_p sqrt(|g| / L))^2``, the speed of the suspended mass
    swinging as a pendulum of the robot's size ``L`` (:func:`workspace_length`) with amplitude
    ``s_p`` (2.6 mm/s on the paper robot), and motor speeds that over ``r_i``.
    """
    quantum = encoder_quantum(robot)
    r = robot.winch_radius
    s_p = 2.0 * jnp.max(r * quantum)
    g = jnp.linalg.norm(robot.gravity)
    s_v = s_p * jnp.sqrt(jnp.maximum(g, 1e-12) / workspace_length(robot))
    d = robot.d
    diag = jnp.concatenate(
        [
            jnp.full((d,), s_v**2, r.dtype),
            (s_v / r) ** 2,
            jnp.full((d,), s_p**2, r.dtype),
            quantum**2,
        ]
    )
    return jnp.diag(diag)


def default_params(
    robot: Robot,
    opts: ObserverOptions,
    dt,
    *,
    formulation: PenaltyParams | BaumgarteParams | None = None,
    q_diag=None,
    r_diag=None,
    P0=None,
    sensor_noise: SensorNoise | None = None,
) -> ObserverParams:
    """Parameters of an observer of ``robot`` at sample time ``dt``, derived from the robot.

    ``Q`` from :func:`default_process_noise` (the SPEC's values on the paper robot at 1 ms),
    ``R = Delta_i^2 / 12`` per encoder read (uniform quantization), ``P0`` from
    :func:`initial_covariance` (a start located by forward kinematics), the formulation's
    defaults (``alpha = 1e5, xi = 1, omega = 50``; ``chi = phi = 50``), and for an augmented
    observer random-walk and prior variances of ``1e-8`` and ``0.25`` kg^2 (payload) or
    ``1e-6`` and ``4`` N^2 (force) per entry; for torque offsets and Coulomb coefficients a
    prior sd of a quarter of the robot's :func:`holding_torques` that a torque offset may move
    in 3 s (``TORQUE_BIAS_TIME``) and a friction coefficient in 100 s
    (``FRICTION_DRIFT_TIME``), the viscous coefficients that over a fast winch speed; for
    cable-length offsets a prior sd of 1 % of :func:`workspace_length`, drifting over 100 s;
    for exit-point corrections 0.5 % of it per coordinate and for a platform's attachment
    corrections 4 % of its :func:`~jaxcdpr.platforms.platform_span`, drifting as the offsets.

    Args:
      formulation, q_diag, r_diag, P0: given values instead of the defaults (``q_diag`` on
        ``[qd; q]`` only, ``P0`` on ``[qd; q]`` or the whole state).
      sensor_noise: the standard deviations of the other sensors (a
        :class:`~jaxcdpr.robot_files.SensorNoise`, e.g.
        :func:`jaxcdpr.robot_files.load_sensor_noise`):
        ``R_tension``, ``R_acceleration``, ``R_position`` are their squares on the diagonal,
        for the sensors in ``opts.sensors`` (the others stay ``None``); without an
        augmentation, plus :func:`model_error_variance` on the model-derived ones (load
        cells, accelerometer).

    Raises:
      ValueError: a sensor of ``opts.sensors`` without its noise, naming the key (e.g.
        ``sensors.tension_sd``), or a noise of the wrong length or not positive.
    """
    if robot.rigid:  # a rigid platform: Q and P0 on the tangent space of its error-state filter
        from jaxcdpr.rigid_observer import rigid_default_params

        return rigid_default_params(
            robot,
            opts,
            dt,
            formulation=formulation,
            q_diag=q_diag,
            r_diag=r_diag,
            P0=P0,
            sensor_noise=sensor_noise,
        )
    dtype = robot.mass.dtype
    dt = jnp.asarray(dt, dtype)
    if formulation is None:
        default_penalty = isinstance(opts.formulation, str) and opts.formulation == "penalty"
        formulation = PenaltyParams() if default_penalty else BaumgarteParams()
    formulation = jax.tree.map(lambda v: jnp.asarray(v, dtype), formulation)
    base = 2 * robot.num_coordinates
    q = default_process_noise(robot, dt) if q_diag is None else jnp.asarray(q_diag, dtype)
    enc = opts.encoder_indices(robot)
    r = quantization_variance(robot)[jnp.asarray(enc)] if r_diag is None else r_diag
    r = jnp.asarray(r, dtype)
    if q.shape != (base,):
        raise ValueError(f"q_diag: expected {base} values for this robot, got {q.shape[0]}")
    if r.shape != (len(enc),):
        raise ValueError(f"r_diag: expected {len(enc)} values (one per encoder), got {r.shape}")
    q_aug, p_aug = augmentation_variances(robot, opts.augment, dt)
    P0 = initial_covariance(robot) if P0 is None else jnp.asarray(P0, dtype)
    if P0.shape[0] == base and q_aug.shape[0]:
        P0 = jax.scipy.linalg.block_diag(P0, jnp.diag(p_aug))
    size = base + q_aug.shape[0]
    if opts.motion == "inertial" and P0.shape == (size + robot.d,) * 2:
        size += robot.d  # a whole inertial P0 (with the biases)
    if P0.shape != (size, size):
        raise ValueError(f"P0: expected ({base}, {base}) or ({size}, {size}), got {P0.shape}")
    Q = jnp.diag(jnp.concatenate([q, q_aug]))
    from jaxcdpr.measurements import sensor_variances  # it builds on this module

    noise = sensor_variances(robot, opts, sensor_noise, dtype)
    if opts.augment == "none" and opts.motion == "dynamic":
        # a model-derived reading measures the model's prediction: its variance about it
        # includes the model's own error (docs/inertial.md, "A sensor never hurts")
        for name, var in model_error_variance(robot, dt).items():
            if f"R_{name}" in noise:
                noise[f"R_{name}"] = noise[f"R_{name}"] + jnp.diag(var.astype(dtype))
    if opts.motion == "inertial":  # Q and P0 from the accelerometer's noise (jaxcdpr.inertial)
        from jaxcdpr.inertial import inertial_noise

        Q, P0 = inertial_noise(robot, dt, noise["R_acceleration"], q_diag, P0)
    return ObserverParams(formulation, Q, jnp.diag(r), P0, dt, **noise)


def model_error_variance(robot: Robot, dt) -> dict[str, Array]:
    """The model's own error in what a model-derived sensor reads, per component:
    ``{"acceleration": (d,) sigma_a^2`` ((m/s^2)^2, :func:`unmodelled_acceleration`, the
    acceleration noise ``Q`` already assumes), ``"tension": (n,) (TORQUE_PRIOR_RATIO
    holding_torques / r)^2`` (N^2, the torque error the ``"torque-bias"`` prior allows, at
    the drum)``}``.

    :func:`default_params` adds it to ``R_acceleration`` and ``R_tension`` of an observer
    without an augmentation (nothing in its state can explain a model error, so a load cell
    or an accelerometer read against the model must not pull the geometry the encoders
    measure: with it, neither is worse than the encoders alone on the friction and clean
    benchmarks, ``benchmarks/inertial.py``); an augmented observer models the error and gets
    the sensors' own noise.
    """
    sigma_a = unmodelled_acceleration(robot, dt)
    tension = TORQUE_PRIOR_RATIO * holding_torques(robot) / robot.winch_radius
    return {"acceleration": jnp.full((robot.d,), 1.0) * sigma_a**2, "tension": tension**2}


def refuse_platform_sensors(robot: Robot, opts: ObserverOptions) -> None:
    """Raise ValueError for a sensor of ``opts.sensors`` the robot cannot carry (an orientation
    tracker or a gyroscope on a point mass)."""
    bad = [s for s in opts.sensors if s not in sensor_sizes(robot)]
    if bad:
        raise ValueError(f"sensors: {bad} need a rigid platform (SPEC section 6); this robot's "
                         f"end-effector is a point mass")  # fmt: skip


def check_params(robot: Robot, opts: ObserverOptions, params: ObserverParams) -> None:
    """Static shape checks of ``params`` against the robot and options (raise ValueError)."""
    nx, ne = state_size(robot, opts), len(opts.encoder_indices(robot))
    for key, value, shape in (
        ("Q", params.Q, (nx, nx)),
        ("R", params.R, (ne, ne)),
        ("P0", params.P0, (nx, nx)),
    ):
        if tuple(np.shape(value))[-2:] != shape:
            raise ValueError(
                f"ObserverParams.{key}: expected shape {shape} for this robot and options, got "
                f"{tuple(np.shape(value))}"
            )
    refuse_platform_sensors(robot, opts)
    for name, size in sensor_sizes(robot).items():
        value = getattr(params, f"R_{name}")
        if name in opts.sensors and (value is None or tuple(np.shape(value))[-2:] != (size, size)):
            shape = None if value is None else tuple(np.shape(value))
            raise ValueError(
                f"ObserverParams.R_{name}: expected shape {(size, size)} (ObserverOptions.sensors "
                f"has {name!r}), got {shape}"
            )
    expected = PenaltyParams if opts.name == "EKF-P" else BaumgarteParams
    if isinstance(opts.formulation, str) and not isinstance(params.formulation, expected):
        raise ValueError(
            f"ObserverParams.formulation: expected {expected.__name__} for {opts.name}, got "
            f"{type(params.formulation).__name__}"
        )
