"""What an observer may estimate besides ``[qd; q]``: the augmentations, each a value.

An :class:`Augmentation` holds everything about one part of the augmented state ``a``: its
name (as ``ObserverOptions(augment=...)`` spells it), its size on a robot, its estimate-file
columns and units, its default random-walk and prior variances, and how it enters the model
(:func:`augmented_model`: the formulations and the measurement models are reused unchanged, on
the model robot with ``a`` applied). :data:`REGISTRY` lists them in the canonical order of the
state; adding one is adding one value there. The defaults' scales (:func:`holding_torques`,
:func:`workspace_length`) are here too, as the augmentations' priors are built on them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from jaxcdpr.kinematics import unit_vectors
from jaxcdpr.linalg import spd_solve
from jaxcdpr.platforms import platform_span, point_payload, rezeroed
from jaxcdpr.robot import Robot

__all__ = [
    "Augmentation",
    "REGISTRY",
    "AUGMENTATIONS",
    "augmentation_parts",
    "part_size",
    "augmentation_size",
    "augmentation_names",
    "augmentation_units",
    "augmentation_variances",
    "augmented_model",
    "holding_torques",
    "workspace_length",
    "PAYLOAD_POSITION_DRIFT_TIME",
]

# Random-walk variance per step and prior variance of the augmented entries.
Q_PAYLOAD, P0_PAYLOAD = 1e-8, 0.25  # kg^2
Q_FORCE, P0_FORCE = 1e-6, 4.0  # N^2
# Torque offsets and friction coefficients, in units of the robot's holding torques
# (holding_torques): prior sd of either; the time over which a torque offset may change by its
# prior sd, and over which the friction coefficients may (they are constants to the model).
# Measured on a held-out 2 s friction log of the paper robot (velocity RMS, mm/s, for a bias
# time of 0.1 / 1 / 3 / 10 s): 5.8 / 3.7 / 3.2 / 3.2 with friction, 6.2 / 3.8 / 3.1 / 2.7
# without (plain EKF-P 1.9); friction drift 10 / 100 s: 1.89 / 1.77 with friction.
TORQUE_PRIOR_RATIO = 0.25
TORQUE_BIAS_TIME = 3.0  # s
FRICTION_DRIFT_TIME = 100.0  # s
# The winch speed that relates the viscous to the Coulomb prior: a cable moving at
# VISCOUS_SPEED_RATIO sqrt(|g| L) (0.38 m/s on the paper robot, its fast moves).
VISCOUS_SPEED_RATIO = 0.1
# Cable-length offsets: prior sd as a fraction of the robot's size (workspace_length: 15 mm on
# the paper robot, three times the 5 mm exit-point errors of the calibration benchmark), a
# constant to the model (random walk over CALIBRATION_DRIFT_TIME).
LENGTH_PRIOR_RATIO = 0.01
CALIBRATION_DRIFT_TIME = 100.0  # s
# Exit-point and attachment corrections: prior sd per coordinate as a fraction of the robot's
# size (workspace_length: 8.7 mm on the crossed 8-cable frame, 7.1 mm on the planar bar) and
# of the platform's span (platform_span: 9.4 mm on the shipped 8-cable platforms, 8 mm on the
# bar): the corner of a 5 mm survey error's box. Constants to the model like the offsets
# (random walk over CALIBRATION_DRIFT_TIME). Not tuned.
EXIT_POINT_PRIOR_RATIO = 0.005
ATTACHMENT_PRIOR_RATIO = 0.04


def workspace_length(robot: Robot) -> Array:
    """RMS cable length at ``robot.home``, m: the robot's size (1.5 m on the paper robot)."""
    lengths = jnp.linalg.norm(robot.home - robot.exit_points, axis=-1)
    return jnp.sqrt(jnp.mean(lengths**2))


def holding_torques(robot: Robot) -> Array:
    """Torques ``r_i T_i`` that hold the robot at rest at ``robot.home``, ``(n,)``, N m: the
    least-squares (minimum-norm) cable tensions ``T = U (U^T U)^-1 w`` that balance the
    weight and external force ``w = m g + F`` (``sum_i T_i u_i = w``, ``U`` the ``(n, d)``
    unit vectors from exit point to mass; 0.6 N m on the paper robot, whose planner's tension
    distribution holds about 0.8 N m). The scale of the torque augmentations' priors."""
    u = unit_vectors(robot, robot.home)  # (n, d), exit point -> mass
    weight = robot.mass * robot.gravity + robot.external_force
    tensions = u @ spd_solve(u.T @ u, weight)
    return robot.winch_radius * jnp.abs(tensions)


class Augmentation(NamedTuple):
    """One part of the augmented state (a value, as a :class:`~jaxcdpr.formulations.Formulation`).

    Attributes:
      name: how ``ObserverOptions(augment=...)`` and ``--estimate`` spell it.
      size: ``size(robot)``, its number of state entries.
      names: ``names(robot)``, its estimate-file columns, in state order.
      units: ``units(robot)``, their units.
      variances: ``variances(robot, dt)``: the per-step random-walk variances and the prior
        variances of its entries, ``((size,), (size,))`` in the robot's dtype.
      apply: ``apply(robot, tau, e) -> (robot, tau)``: the model robot and torques with its
        entries ``e`` applied.
    """

    name: str
    size: Callable[[Robot], int]
    names: Callable[[Robot], list]
    units: Callable[[Robot], list]
    variances: Callable[[Robot, object], tuple]
    apply: Callable[[Robot, Array, Array], tuple]


def _cables(robot: Robot) -> range:
    return range(1, robot.n + 1)


def _torque_prior(robot: Robot) -> Array:
    return TORQUE_PRIOR_RATIO * holding_torques(robot)  # prior sd, N m


def _friction_variances(robot: Robot, dt):
    torque = _torque_prior(robot)
    speed = (
        VISCOUS_SPEED_RATIO
        * jnp.sqrt(jnp.linalg.norm(robot.gravity) * workspace_length(robot))
        / robot.winch_radius
    )
    prior = jnp.concatenate([torque, torque / speed]) ** 2
    return prior * dt / FRICTION_DRIFT_TIME, prior


def _length_variances(robot: Robot, dt):
    length = jnp.full((robot.n,), LENGTH_PRIOR_RATIO * workspace_length(robot), robot.mass.dtype)
    return length**2 * dt / CALIBRATION_DRIFT_TIME, length**2


def _point_variances(sd, robot: Robot, dt):
    prior = jnp.full((robot.n * robot.d,), sd**2, robot.mass.dtype)
    return prior * dt / CALIBRATION_DRIFT_TIME, prior


def _exit_point_variances(robot: Robot, dt):
    return _point_variances(EXIT_POINT_PRIOR_RATIO * workspace_length(robot), robot, dt)


def _rigid_only(robot: Robot, what: str) -> None:
    """ValueError naming ``what`` (a part of ``augment``) on a point-mass robot."""
    if not robot.rigid:
        hint = {
            "payload-com": "a point mass has no centre-of-mass offset; use 'payload'",
            "attachments": "a point mass has no attachment points; use 'exit-points'",
        }
        raise ValueError(
            f"augment: {what!r} needs a rigid platform (a [platform] table): {hint[what]}"
        )


def _attachment_variances(robot: Robot, dt):
    _rigid_only(robot, "attachments")
    return _point_variances(ATTACHMENT_PRIOR_RATIO * platform_span(robot), robot, dt)


def _point_names(robot: Robot, prefix: str, rigid_only: bool = False) -> list:
    if rigid_only:
        _rigid_only(robot, "attachments")
    return [f"{prefix}_{i}_{a}" for i in _cables(robot) for a in "xyz"[: robot.d]]


def _as_points(robot: Robot, e: Array) -> Array:
    return jnp.reshape(e, (*e.shape[:-1], robot.n, robot.d))


def _with_exit_points(robot: Robot, tau: Array, e: Array):
    moved = dataclasses.replace(robot, exit_points=robot.exit_points + _as_points(robot, e))
    return rezeroed(robot, moved), tau


def _with_attachments(robot: Robot, tau: Array, e: Array):
    _rigid_only(robot, "attachments")
    moved = dataclasses.replace(robot, attachments=robot.attachments + _as_points(robot, e))
    return rezeroed(robot, moved), tau


def _with_friction(robot: Robot, tau: Array, e: Array):
    n = robot.n
    robot = dataclasses.replace(
        robot,
        friction_coulomb=robot.friction_coulomb + e[..., :n],
        friction_viscous=robot.friction_viscous + e[..., n:],
    )
    return robot, tau


#: A payload mass offset (kg, one entry): the end-effector mass becomes ``m + a_0`` (inertia
#: and weight; on a rigid platform a point payload at its centre of mass: the rotational
#: inertia is unchanged).
PAYLOAD = Augmentation(
    "payload",
    size=lambda robot: 1,
    names=lambda robot: ["payload"],
    units=lambda robot: ["kg"],
    variances=lambda robot, dt: (
        jnp.full((1,), Q_PAYLOAD, robot.mass.dtype),
        jnp.full((1,), P0_PAYLOAD, robot.mass.dtype),
    ),
    apply=lambda robot, tau, e: (dataclasses.replace(robot, mass=robot.mass + e[..., 0]), tau),
)


#: The payload's position (``"payload-com"``): a random walk whose variance grows by its prior
#: over this time (a payload bolted on: a constant to the model, as the calibration offsets).
PAYLOAD_POSITION_DRIFT_TIME = 100.0  # s


def _payload_com_size(robot: Robot) -> int:
    _rigid_only(robot, "payload-com")
    return 1 + robot.d


def _payload_com_variances(robot: Robot, dt):
    """The payload's (kg^2, as ``"payload"``) then its position's: prior sd the platform's
    lever arm (:func:`jaxcdpr.platforms.platform_span`: the payload sits on the platform),
    a random walk over :data:`PAYLOAD_POSITION_DRIFT_TIME`."""
    _rigid_only(robot, "payload-com")
    dtype = robot.mass.dtype
    position = jnp.full((robot.d,), platform_span(robot) ** 2, dtype)
    q = jnp.concatenate(
        [jnp.full((1,), Q_PAYLOAD, dtype), position * dt / PAYLOAD_POSITION_DRIFT_TIME]
    )
    p0 = jnp.concatenate([jnp.full((1,), P0_PAYLOAD, dtype), position])
    return q, p0


#: A point payload on a rigid platform (``1 + d`` entries): its mass ``m_p`` (kg) and its
#: position ``c_p`` (m, platform frame, from the frame's origin, the unloaded platform's centre
#: of mass): the model's mass becomes ``m + m_p``, its first moment ``s + m_p c_p`` and its
#: inertia about the origin ``I_O + m_p (|c_p|^2 I - c_p c_p^T)``
#: (:func:`jaxcdpr.platforms.point_payload`). Refused on a point mass; exclusive with
#: ``"payload"``. The position is unobservable while ``m_p`` is zero (its variance then only
#: grows by its random walk).
PAYLOAD_COM = Augmentation(
    "payload-com",
    size=_payload_com_size,
    names=lambda robot: (
        ["payload"] + [f"payload_pos_{a}" for a in "xyz"[: _payload_com_size(robot) - 1]]
    ),
    units=lambda robot: ["kg"] + ["m"] * (_payload_com_size(robot) - 1),
    variances=_payload_com_variances,
    apply=lambda robot, tau, e: (point_payload(robot, e[..., 0], e[..., 1:]), tau),
)


def _moment_axes(robot: Robot) -> str:
    # the moment's components on a rigid platform: 3 spatial, the plane's normal planar
    if not robot.rigid:
        return ""
    return "xyz" if robot.d == 3 else "z"


def _force_variances(robot: Robot, dt):
    dtype = robot.mass.dtype
    q, p0 = jnp.full((robot.d,), Q_FORCE, dtype), jnp.full((robot.d,), P0_FORCE, dtype)
    if robot.rigid:  # a moment: the force's variances at the platform's lever arm
        arm2 = jnp.ones((len(_moment_axes(robot)),), dtype) * platform_span(robot) ** 2
        q, p0 = jnp.concatenate([q, Q_FORCE * arm2]), jnp.concatenate([p0, P0_FORCE * arm2])
    return q, p0


def _with_force(robot: Robot, tau: Array, e: Array):
    d = robot.d
    robot = dataclasses.replace(robot, external_force=robot.external_force + e[..., :d])
    if robot.rigid:
        moment = e[..., d:] if robot.external_moment is None else robot.external_moment + e[..., d:]
        robot = dataclasses.replace(robot, external_moment=moment)
    return robot, tau


#: A constant external force on the end-effector (N, ``d`` entries), added to
#: ``robot.external_force``; on a rigid platform also a moment about its centre of mass (N m,
#: world frame, 3 entries spatial, 1 planar: ``robot.external_moment``), with the force's
#: variances times the platform's squared lever arm (RMS attachment distance).
FORCE = Augmentation(
    "force",
    size=lambda robot: robot.twist_size,
    names=lambda robot: (
        [f"force_{a}" for a in "xyz"[: robot.d]] + [f"moment_{a}" for a in _moment_axes(robot)]
    ),
    units=lambda robot: ["N"] * robot.d + ["N m"] * len(_moment_axes(robot)),
    variances=_force_variances,
    apply=_with_force,
)
#: A torque offset on each winch (N m, ``n`` entries: friction, motor-constant error), added
#: to the torques; a random walk over :data:`TORQUE_BIAS_TIME`.
TORQUE_BIAS = Augmentation(
    "torque-bias",
    size=lambda robot: robot.n,
    names=lambda robot: [f"torque_bias_{i}" for i in _cables(robot)],
    units=lambda robot: ["N m"] * robot.n,
    variances=lambda robot, dt: (
        _torque_prior(robot) ** 2 * dt / TORQUE_BIAS_TIME,
        _torque_prior(robot) ** 2,
    ),
    apply=lambda robot, tau, e: (robot, tau + e),
)
#: Corrections ``[dc; db]`` to each winch's Coulomb and viscous friction coefficients (``2 n``
#: entries, N m and N m s/rad), added to ``friction_coulomb`` and ``friction_viscous``.
FRICTION = Augmentation(
    "friction",
    size=lambda robot: 2 * robot.n,
    names=lambda robot: (
        [f"dfriction_coulomb_{i}" for i in _cables(robot)]
        + [f"dfriction_viscous_{i}" for i in _cables(robot)]
    ),
    units=lambda robot: ["N m"] * robot.n + ["N m s/rad"] * robot.n,
    variances=_friction_variances,
    apply=_with_friction,
)
#: Offsets of each cable's length at zero reading ``l0`` (``n`` entries, m: a calibration
#: error of the exit points or ``home``, a cable that slipped on its drum), added to
#: ``robot.l0``.
CABLE_LENGTH = Augmentation(
    "cable-length",
    size=lambda robot: robot.n,
    names=lambda robot: [f"dl0_{i}" for i in _cables(robot)],
    units=lambda robot: ["m"] * robot.n,
    variances=_length_variances,
    apply=lambda robot, tau, e: (dataclasses.replace(robot, l0=robot.l0 + e), tau),
)
#: Corrections to every exit point ``a_i`` (``n d`` entries, m, world frame, cable by cable:
#: ``da_1_x, da_1_y, .., da_n_z``): the model's exit points are ``exit_points + e.reshape(n,
#: d)``. The lengths at zero reading follow them (:func:`jaxcdpr.platforms.rezeroed`: ``l0``
#: changes by the change of each cable's length at the rest pose, where the encoders were
#: zeroed), so a file whose exit points were surveyed wrong and whose ``l0`` is the default
#: (the wrong geometry's length at home) becomes the true robot at ``e = a_true - a``; an
#: ``l0`` measured independently is recovered with ``"cable-length"`` besides (its ``dl0``
#: then cancels the change at home).
EXIT_POINTS = Augmentation(
    "exit-points",
    size=lambda robot: robot.n * robot.d,
    names=lambda robot: _point_names(robot, "da"),
    units=lambda robot: ["m"] * (robot.n * robot.d),
    variances=_exit_point_variances,
    apply=_with_exit_points,
)


def _attachments_size(robot: Robot) -> int:
    _rigid_only(robot, "attachments")
    return robot.n * robot.d


#: Corrections to every attachment ``b_i`` of a rigid platform (``n d`` entries, m, platform
#: frame: ``db_1_x .. db_n_z``), added to ``robot.attachments``, ``l0`` following as for
#: :data:`EXIT_POINTS`. ValueError on a point mass.
ATTACHMENTS = Augmentation(
    "attachments",
    size=_attachments_size,
    names=lambda robot: _point_names(robot, "db", rigid_only=True),
    units=lambda robot: ["m"] * _attachments_size(robot),
    variances=_attachment_variances,
    apply=_with_attachments,
)

#: Every augmentation by name, in the canonical order of the state (the one place to add one).
REGISTRY = {
    a.name: a
    for a in (
        PAYLOAD,
        PAYLOAD_COM,
        FORCE,
        TORQUE_BIAS,
        FRICTION,
        CABLE_LENGTH,
        EXIT_POINTS,
        ATTACHMENTS,
    )
}
#: What ``ObserverOptions(augment=...)`` accepts: ``"none"`` or parts of these joined by commas
#: (``"payload,friction"``), kept in this order in the state.
AUGMENTATIONS = ("none", *REGISTRY)


def augmentation_parts(augment) -> tuple[str, ...]:
    """The parts of an ``augment`` in canonical order: ``"friction,payload"`` (or a sequence of
    names or :class:`Augmentation` values) -> ``("payload", "friction")``; ``"none"`` -> ``()``.
    Raises ValueError for an unknown or repeated part."""
    if isinstance(augment, (tuple, list)):
        names = [a.name if isinstance(a, Augmentation) else a for a in augment]
        if not all(isinstance(n, str) for n in names):
            raise ValueError(f"augment: expected names such as 'payload', got {augment!r}")
        augment = ",".join(names) or "none"
    if not isinstance(augment, str):
        raise ValueError(f"augment: expected a string such as 'payload,friction', got {augment!r}")
    parts = [p.strip() for p in augment.split(",")]
    if parts == ["none"]:
        return ()
    known = AUGMENTATIONS[1:]
    bad = [p for p in parts if p not in known]
    if bad or len(set(parts)) != len(parts):
        raise ValueError(
            f"augment: expected 'none' or distinct parts of {known} joined by commas, got "
            f"{augment!r}"
        )
    if "payload" in parts and "payload-com" in parts:
        raise ValueError(
            f"augment: 'payload' and 'payload-com' are exclusive (both estimate the payload's "
            f"mass; 'payload-com' also its position), got {augment!r}"
        )
    return tuple(p for p in known if p in parts)


def part_size(robot: Robot, part: str) -> int:
    """The number of state components of augmentation ``part`` on ``robot``."""
    return REGISTRY[part].size(robot)


def augmentation_size(robot: Robot, augment: str) -> int:
    """Extra state entries: 1 for ``"payload"`` (kg), ``1 + d`` for ``"payload-com"`` (kg, m;
    rigid platforms only), ``d`` for ``"force"`` (N; a rigid
    platform's ``twist_size``: force and moment), ``n`` for
    ``"torque-bias"`` (N m), ``2 n`` for ``"friction"``, ``n`` for ``"cable-length"`` (m),
    ``n d`` for ``"exit-points"`` and ``"attachments"`` (m), summed over the parts; 0 for
    ``"none"``."""
    return sum(part_size(robot, p) for p in augmentation_parts(augment))


def augmentation_names(robot: Robot, augment: str) -> tuple[str, ...]:
    """Names of the augmented entries, in state order (the estimate file's columns):
    ``payload``; ``payload, payload_pos_x ..`` (``"payload-com"``: kg, then m in the platform
    frame); ``force_x ..``; ``torque_bias_1 ..``; ``dfriction_coulomb_1 ..,
    dfriction_viscous_1 ..`` (corrections to the robot's coefficients, as ``payload`` is one
    to its mass); ``dl0_1 ..`` (corrections to ``l0``, m); ``da_1_x ..`` and ``db_1_x ..``
    (corrections to the exit points and the attachments, m)."""
    return tuple(n for p in augmentation_parts(augment) for n in REGISTRY[p].names(robot))


def augmentation_units(robot: Robot, augment: str) -> tuple[str, ...]:
    """Units of the augmented entries, as :func:`augmentation_names`."""
    return tuple(u for p in augmentation_parts(augment) for u in REGISTRY[p].units(robot))


def augmentation_variances(robot: Robot, augment: str, dt) -> tuple[Array, Array]:
    """Per-step random-walk variances and prior variances of the augmented entries (``(0,)``
    for ``"none"``), in the robot's dtype."""
    dtype = robot.mass.dtype
    chosen = [REGISTRY[p].variances(robot, dt) for p in augmentation_parts(augment)]
    q = jnp.concatenate([jnp.zeros((0,), dtype)] + [c[0] for c in chosen])
    p0 = jnp.concatenate([jnp.zeros((0,), dtype)] + [c[1] for c in chosen])
    return q.astype(dtype), p0.astype(dtype)


def augmented_model(robot: Robot, augment: str, a: Array, tau: Array) -> tuple[Robot, Array]:
    """The model robot and torques with the augmented entries ``a`` applied, part by part in
    the state's order (:attr:`Augmentation.apply`; the formulations are reused unchanged).

    ``"payload"``: the end-effector mass becomes ``m + a_0`` (inertia and weight);
    ``"payload-com"``: a point payload of ``a_0`` kg at ``a_1..`` (m, platform frame)
    (:func:`jaxcdpr.platforms.point_payload`: mass, first moment, inertia about the origin);
    ``"force"``: ``a`` (N) is added to ``robot.external_force`` (a rigid platform: then to
    ``robot.external_moment``, N m); ``"torque-bias"``: ``a`` (N m)
    is added to the torques; ``"friction"``: ``a = [dc; db]`` is added to the winches'
    ``friction_coulomb`` (N m) and ``friction_viscous`` (N m s/rad); ``"cable-length"``: ``a``
    (m) is added to ``robot.l0``; ``"exit-points"``, ``"attachments"``: ``a`` (m, ``(n, d)``
    cable by cable) is added to the exit points or the attachments, ``l0`` following
    (:func:`jaxcdpr.platforms.rezeroed`); ``"none"``: unchanged.
    """
    start = 0
    for part in augmentation_parts(augment):
        value = REGISTRY[part]
        size = value.size(robot)
        e = a[..., start : start + size]
        start += size
        robot, tau = value.apply(robot, tau, e)
    return robot, tau
