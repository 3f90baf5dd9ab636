"""The robot description: a pytree of arrays (SPEC sections 1 and 6).

A robot has ``n`` cables and an end-effector in ``d`` dimensions (``d = 3`` spatial, ``d = 2``
planar): a point mass, or a rigid platform (SPEC section 6) when it has ``attachments`` and an
``inertia``. Every number a user may sweep or tune (masses, radii, exit points, attachments, ...)
is an array leaf, so ``jax.vmap`` and ``jax.grad`` reach it; only the name is static. A point-mass
robot holds ``None`` in the platform's fields (an empty pytree node), so its pytree is exactly
what it was before rigid platforms existed.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import json
import math
import numbers
import os
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "Robot",
    "make_robot",
    "paper_robot",
    "mass_diagonal",
    "generalized_force",
    "winch_friction",
    "winch_friction_slope",
    "FRICTION_SPEED",
    "free_acceleration",
    "scale_masses",
    "PAPER_START",
    "PAPER_END",
    "RobotFileError",
    "SensorNoise",
    "robot_from_dict",
    "sensor_noise_from_dict",
    "load_robot",
    "load_sensor_noise",
    "robot_to_toml",
    "save_robot",
]

#: Default speed of the smooth Coulomb law, rad/s: ``tanh(omega / omega_s)`` is 0.76 at
#: ``omega_s`` and above 0.999 at ``4 omega_s`` (a winch turning at 0.4 rad/s, 1.2 cm/s of
#: cable on a 3 cm radius). A regularisation, not a property of one robot: per cable in the
#: robot file (``friction_speed``).
FRICTION_SPEED = 0.1

#: Start and end of the paper's rest-to-rest motion, m (Section 4.1).
PAPER_START = (0.8875, 0.8425, 0.9450)
PAPER_END = (1.0, 1.0, 1.5)


@dataclasses.dataclass(frozen=True)
class Robot:
    """A cable-driven parallel robot: a point-mass end-effector, or a rigid platform (SPEC
    section 6) when ``attachments`` is given.

    Attributes:
      exit_points: ``(n, d)`` exit points ``a_i`` of the cables on the frame, m.
      winch_radius: ``(n,)`` winch radii ``r_i``, m.
      l0: ``(n,)`` cable lengths when encoder ``i`` reads zero, m.
      motor_inertia: ``(n,)`` motor + winch inertias ``Jm_i`` at the winch shaft, kg m^2.
      mass: ``()`` end-effector mass ``m``, kg.
      gravity: ``(d,)`` gravity vector ``g``, m/s^2.
      home: ``(d,)`` a configuration inside the workspace (where the encoders read zero unless
        ``l0`` was given per cable); used as the starting guess of forward kinematics.
      counts_per_rev: ``(n,)`` encoder counts per revolution ``N = ppr * mult``.
      external_force: ``(d,)`` a constant force on the end-effector besides its weight, N
        (zero for a robot from a file; an observer's estimated force, or the correction that
        keeps a perturbed model's weight nominal, see :func:`scale_masses`).
      friction_coulomb: ``(n,)`` Coulomb friction torque of each winch, N m (smooth law, see
        :func:`winch_friction`; zero: none).
      friction_viscous: ``(n,)`` viscous friction of each winch, N m s/rad.
      friction_speed: ``(n,)`` speed ``omega_s`` of the smooth Coulomb law, rad/s.
      attachments: ``(n, d)`` attachment points ``b_i`` of the cables on a rigid platform, m, in
        the platform frame (origin at the centre of mass); ``None`` for a point mass.
      inertia: the platform's inertia about its centre of mass in the platform frame, kg m^2:
        ``(3, 3)`` spatial, ``()`` planar (about the axis normal to the plane); ``None`` for a
        point mass.
      home_orientation: the platform's orientation at ``home`` (where the encoders read zero
        unless ``l0`` was given): a unit quaternion ``(4,)`` ``[qw, qx, qy, qz]`` spatial, an
        angle ``()`` (rad) planar; ``None`` for a point mass.
      name: a label (static metadata).
      tension_min, tension_max: the lowest and highest cable tension the motion planner keeps
        (N, static metadata: a planner's setting, not swept); ``None``: derived from the
        weight (:func:`jaxcdpr.motion.tension_limits`).
    """

    exit_points: Array
    winch_radius: Array
    l0: Array
    motor_inertia: Array
    mass: Array
    gravity: Array
    home: Array
    counts_per_rev: Array
    external_force: Array
    friction_coulomb: Array
    friction_viscous: Array
    friction_speed: Array
    attachments: Array | None = None
    inertia: Array | None = None
    home_orientation: Array | None = None
    name: str = "robot"
    tension_min: float | None = None
    tension_max: float | None = None

    @property
    def n(self) -> int:
        """Number of cables (static: read from the array shapes)."""
        return self.exit_points.shape[-2]

    @property
    def d(self) -> int:
        """Dimension of the end-effector's workspace, 2 or 3 (static)."""
        return self.exit_points.shape[-1]

    @property
    def rigid(self) -> bool:
        """Whether the end-effector is a rigid platform (SPEC section 6), static."""
        return self.attachments is not None

    @property
    def pose_size(self) -> int:
        """Size of a pose (static): ``d`` for a point mass, 7 (``[p; quaternion]``) for a spatial
        platform, 3 (``[x, y, phi]``) for a planar one."""
        if not self.rigid:
            return self.d
        return 7 if self.d == 3 else 3

    @property
    def twist_size(self) -> int:
        """Size of a twist (static): ``d`` for a point mass, 6 (``[v; w]``) spatial, 3 planar."""
        if not self.rigid:
            return self.d
        return 6 if self.d == 3 else 3

    @property
    def num_coordinates(self) -> int:
        """Size of the redundant coordinates ``q = [pose; theta]``: ``d + n`` for a point mass,
        ``pose_size + n`` for a rigid platform."""
        return self.pose_size + self.n

    @property
    def num_velocities(self) -> int:
        """Size of the redundant velocities ``qd = [twist; thetad]``: ``twist_size + n`` (equal to
        :attr:`num_coordinates` except on a spatial platform, ``6 + n`` against ``7 + n``)."""
        return self.twist_size + self.n


jax.tree_util.register_dataclass(
    Robot,
    data_fields=[
        "exit_points",
        "winch_radius",
        "l0",
        "motor_inertia",
        "mass",
        "gravity",
        "home",
        "counts_per_rev",
        "external_force",
        "friction_coulomb",
        "friction_viscous",
        "friction_speed",
        "attachments",
        "inertia",
        "home_orientation",
    ],
    meta_fields=["name", "tension_min", "tension_max"],
)


def _float_array(x) -> Array:
    return jnp.asarray(x, dtype=jnp.result_type(float))


def make_robot(
    exit_points,
    winch_radius,
    motor_inertia,
    mass,
    home,
    *,
    gravity=None,
    l0=None,
    encoder_ppr=150,
    encoder_mult=4,
    friction_coulomb=0.0,
    friction_viscous=0.0,
    friction_speed=FRICTION_SPEED,
    attachments=None,
    inertia=None,
    home_orientation=None,
    name: str = "robot",
    tension_min: float | None = None,
    tension_max: float | None = None,
) -> Robot:
    """Build and validate a :class:`Robot` from plain numbers.

    Args:
      exit_points: ``(n, d)`` exit points, m; ``d`` is 2 or 3 and ``n >= d``.
      winch_radius: scalar or ``(n,)`` winch radii, m, positive.
      motor_inertia: scalar or ``(n,)`` inertias at the winch shaft, kg m^2, non-negative (zero
        models a massless winch: use the Udwadia-Kalaba-Phohomsiri formulation then).
      mass: end-effector mass, kg, positive.
      home: ``(d,)`` where every encoder reads zero; defines ``l0 = ||home - a_i||``.
      gravity: ``(d,)`` gravity; default ``[0, 0, -9.81]`` (spatial) or ``[0, -9.81]`` (planar).
      l0: optional ``(n,)`` lengths at zero reading, overriding ``home`` cable by cable
        (``nan`` entries fall back to ``home``).
      encoder_ppr, encoder_mult: scalars or ``(n,)``; ``N = ppr * mult`` counts per revolution.
      friction_coulomb, friction_viscous: scalars or ``(n,)``, non-negative: winch friction,
        N m and N m s/rad (:func:`winch_friction`); default none.
      friction_speed: scalar or ``(n,)``, positive: the smooth Coulomb law's speed, rad/s.
      attachments: ``(n, d)`` attachment points on a rigid platform, m, platform frame (origin
        at the centre of mass); ``None`` (default) for a point mass. Needs ``inertia``.
      inertia: the platform's inertia about its centre of mass, kg m^2, platform frame: a
        ``(3, 3)`` symmetric positive-definite matrix whose principal moments satisfy the
        triangle inequality, or its 3 principal values; planar: one positive number. Only with
        ``attachments``.
      home_orientation: the platform's orientation at ``home``: a quaternion ``[qw, qx, qy,
        qz]`` (spatial; default identity; a norm within 1e-3 of 1 is normalised, others are
        refused) or an angle in rad (planar; default 0). Only with ``attachments``. With a
        platform, ``l0_i = ||a_i - home - R_home b_i||``.
      name: a label.
      tension_min, tension_max: the planner's tension limits, N (finite, ``0 <= tension_min
        < tension_max`` where both are given); ``None``: derived from the weight.

    Raises:
      ValueError: with a message naming the offending argument and what was expected.
    """
    a = np.asarray(exit_points, dtype=float)
    if a.ndim != 2 or a.shape[1] not in (2, 3):
        raise ValueError(f"exit_points: expected an (n, 2) or (n, 3) array, got shape {a.shape}")
    n, d = a.shape
    if n < d:
        raise ValueError(f"exit_points: a robot in {d}D needs at least {d} cables, got {n}")

    def per_cable(value, key):
        v = (
            np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()
            if np.ndim(value) == 0
            else np.asarray(value, dtype=float)
        )
        if v.shape != (n,):
            raise ValueError(f"{key}: expected {n} values (one per cable), got shape {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{key}: expected finite numbers, got {v.tolist()}")
        return v

    r = per_cable(winch_radius, "winch_radius")
    if np.any(r <= 0):
        raise ValueError(f"winch_radius: expected positive radii (m), got {r.tolist()}")
    jm = per_cable(motor_inertia, "motor_inertia")
    if np.any(jm < 0):
        raise ValueError(
            f"motor_inertia: expected non-negative inertias (kg m^2), got {jm.tolist()}"
        )
    m = float(mass)
    if not (math.isfinite(m) and m > 0):
        raise ValueError(f"mass: expected a positive end-effector mass (kg), got {mass!r}")
    if not np.all(np.isfinite(a)):
        raise ValueError("exit_points: expected finite coordinates")
    dist = np.linalg.norm(a[:, None, :] - a[None, :, :], axis=-1) + np.eye(n)
    i, j = np.unravel_index(np.argmin(dist), dist.shape)
    if dist[i, j] < 1e-9:
        raise ValueError(f"exit_points: cables {i + 1} and {j + 1} have coincident exit points")
    g = np.asarray(gravity if gravity is not None else [0.0] * (d - 1) + [-9.81], dtype=float)
    if g.shape != (d,) or not np.all(np.isfinite(g)):
        raise ValueError(
            f"gravity: expected {d} finite numbers, got {np.asarray(gravity).tolist()}"
        )
    h = np.asarray(home, dtype=float)
    if h.shape != (d,) or not np.all(np.isfinite(h)):
        raise ValueError(f"home: expected {d} finite coordinates, got {np.asarray(home).tolist()}")
    platform = _platform_numbers(attachments, inertia, home_orientation, n, d)
    if platform is None:
        lengths = np.linalg.norm(h[None, :] - a, axis=-1)
    else:
        b, _, orientation = platform
        rot = _home_rotation(orientation, d)
        lengths = np.linalg.norm(a - h[None, :] - b @ rot.T, axis=-1)
    if np.any(lengths < 1e-9):
        raise ValueError("home: coincides with an exit point (a cable of zero length)")
    if l0 is None:
        l0v = lengths
    else:
        l0v = np.asarray(l0, dtype=float)
        if l0v.shape != (n,):
            raise ValueError(f"l0: expected {n} values, got shape {l0v.shape}")
        l0v = np.where(np.isnan(l0v), lengths, l0v)
        if np.any(~np.isfinite(l0v)) or np.any(l0v <= 0):
            raise ValueError(f"l0: expected positive cable lengths (m), got {l0v.tolist()}")
    ppr = per_cable(encoder_ppr, "encoder_ppr")
    mult = per_cable(encoder_mult, "encoder_mult")
    if np.any(ppr <= 0) or np.any(mult <= 0):
        raise ValueError("encoder_ppr, encoder_mult: expected positive counts")
    coulomb = per_cable(friction_coulomb, "friction_coulomb")
    viscous = per_cable(friction_viscous, "friction_viscous")
    speed = per_cable(friction_speed, "friction_speed")
    for key, v in (("friction_coulomb", coulomb), ("friction_viscous", viscous)):
        if np.any(v < 0):
            raise ValueError(f"{key}: expected non-negative friction, got {v.tolist()}")
    if np.any(speed <= 0):
        raise ValueError(f"friction_speed: expected positive speeds (rad/s), got {speed.tolist()}")
    limits = _tension_limits(tension_min, tension_max)
    return Robot(
        exit_points=_float_array(a),
        winch_radius=_float_array(r),
        l0=_float_array(l0v),
        motor_inertia=_float_array(jm),
        mass=_float_array(m),
        gravity=_float_array(g),
        home=_float_array(h),
        counts_per_rev=_float_array(ppr * mult),
        external_force=_float_array(np.zeros(d)),
        friction_coulomb=_float_array(coulomb),
        friction_viscous=_float_array(viscous),
        friction_speed=_float_array(speed),
        attachments=None if platform is None else _float_array(platform[0]),
        inertia=None if platform is None else _float_array(platform[1]),
        home_orientation=None if platform is None else _float_array(platform[2]),
        name=name,
        tension_min=limits[0],
        tension_max=limits[1],
    )


#: A home quaternion whose norm is within this of 1 is normalised; others are refused (they are
#: more likely a typo or an axis-angle than rounded decimals).
QUATERNION_NORM_TOLERANCE = 1e-3


class _PlatformError(ValueError):
    """A bad platform number; ``key`` is ``attachments``, ``inertia`` or ``home_orientation``."""

    def __init__(self, key: str, message: str):
        super().__init__(f"{key}: {message}")
        self.key = key
        self.detail = message


def _check_inertia(inertia, d: int) -> np.ndarray:
    """The inertia as an array (``(3, 3)`` or ``()``), or :class:`_PlatformError`."""
    value = np.asarray(inertia, dtype=float)
    if d == 2:
        if value.shape not in ((), (1,)) or not (np.isfinite(value).all() and value > 0).all():
            raise _PlatformError(
                "inertia",
                "expected one positive moment (kg m^2) for a planar platform, got "
                f"{value.tolist()}",
            )
        return value.reshape(())
    if value.shape == (3,):
        value = np.diag(value)
    if value.shape != (3, 3) or not np.all(np.isfinite(value)):
        raise _PlatformError(
            "inertia",
            f"expected a 3x3 matrix or 3 principal moments (kg m^2), got {value.tolist()}",
        )
    scale = np.max(np.abs(value))
    if np.max(np.abs(value - value.T)) > 1e-9 * scale:
        raise _PlatformError("inertia", f"expected a symmetric matrix, got {value.tolist()}")
    moments = np.linalg.eigvalsh(value)
    if not moments[0] > 0:
        raise _PlatformError(
            "inertia",
            f"expected a positive-definite matrix, its principal moments are {moments.tolist()}",
        )
    if moments[0] + moments[1] < moments[2] * (1.0 - 1e-9):
        raise _PlatformError(
            "inertia",
            "expected principal moments that satisfy the triangle inequality (no moment larger "
            f"than the sum of the other two: no rigid body has them), got {moments.tolist()}",
        )
    return value


def _check_orientation(orientation, d: int) -> np.ndarray:
    """The home orientation as an array (``(4,)`` unit quaternion or ``()`` angle)."""
    if d == 2:
        value = np.asarray(0.0 if orientation is None else orientation, dtype=float)
        if value.shape not in ((), (1,)) or not np.all(np.isfinite(value)):
            raise _PlatformError(
                "home_orientation", f"expected one angle (rad) for a planar platform, got {value}"
            )
        return value.reshape(())
    value = np.asarray([1.0, 0.0, 0.0, 0.0] if orientation is None else orientation, dtype=float)
    if value.shape != (4,) or not np.all(np.isfinite(value)):
        raise _PlatformError(
            "home_orientation",
            f"expected a quaternion [qw, qx, qy, qz] of 4 finite numbers, got {value.tolist()}",
        )
    norm = float(np.linalg.norm(value))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise _PlatformError(
            "home_orientation",
            f"expected a unit quaternion [qw, qx, qy, qz] (norm within "
            f"{QUATERNION_NORM_TOLERANCE} of 1, then normalised), got norm {norm:.6g}",
        )
    # Normalised unless already unit to rounding (so a saved robot reads back bit for bit).
    return value / norm if abs(norm - 1.0) > 1e-12 else value


def _home_rotation(orientation: np.ndarray, d: int) -> np.ndarray:
    """The rotation matrix (numpy) of a validated home orientation."""
    if d == 2:
        c, s = math.cos(float(orientation)), math.sin(float(orientation))
        return np.array([[c, -s], [s, c]])
    w, x, y, z = (float(v) for v in orientation)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _platform_numbers(attachments, inertia, orientation, n: int, d: int):
    """Validated ``(attachments (n, d), inertia, home_orientation)``, or ``None`` (point mass)."""
    if attachments is None:
        for key, value in (("inertia", inertia), ("home_orientation", orientation)):
            if value is not None:
                raise _PlatformError(
                    key, "only a rigid platform has one (give the cables' attachments too)"
                )
        return None
    b = np.asarray(attachments, dtype=float)
    if b.shape != (n, d) or not np.all(np.isfinite(b)):
        raise _PlatformError(
            "attachments",
            f"expected an ({n}, {d}) array of finite coordinates (m), got shape {b.shape}",
        )
    if inertia is None:
        raise _PlatformError("inertia", "a rigid platform needs its inertia (kg m^2)")
    return b, _check_inertia(inertia, d), _check_orientation(orientation, d)


def _tension_limits(low, high) -> tuple[float | None, float | None]:
    """``(tension_min, tension_max)`` as plain floats (static metadata), validated."""
    out = []
    for key, value in (("tension_min", low), ("tension_max", high)):
        if value is not None:
            value = float(value)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{key}: expected a finite tension >= 0 (N), got {value!r}")
        out.append(value)
    if out[0] is not None and out[1] is not None and not out[0] < out[1]:
        raise ValueError(f"tension_max: expected more than tension_min = {out[0]!r} N, got "
                         f"{out[1]!r}")  # fmt: skip
    return out[0], out[1]


def paper_robot() -> Robot:
    """The paper's 4-cable suspended robot with SPEC section 2's calibrated numbers.

    Frame ``l x w x h = 1.775 x 1.69 x 1.89`` m (``l`` along x), exit points at the upper
    vertices, ``m = 3`` kg, ``Jm = 5.12e-4`` kg m^2, ``r = 0.05`` m, 150 ppr encoders in 4x mode,
    reading zero at the start of the paper's motion, tensions planned within ``[5, 200]`` N
    (SPEC section 2). The same robot ships as
    ``jaxcdpr/robots/paper_cspr.toml``.
    """
    length, width, height = 1.775, 1.69, 1.89
    exit_points = [
        (0.0, 0.0, height),
        (length, 0.0, height),
        (length, width, height),
        (0.0, width, height),
    ]
    return make_robot(
        exit_points,
        winch_radius=0.05,
        motor_inertia=5.12e-4,
        mass=3.0,
        home=PAPER_START,
        gravity=(0.0, 0.0, -9.81),
        name="paper-cspr",
        tension_min=5.0,
        tension_max=200.0,
    )


def mass_diagonal(robot: Robot) -> Array:
    """Diagonal of ``M = diag(m I_d, Jm_1 .. Jm_n)``, shape ``(d + n,)`` (eq. 1)."""
    m = jnp.broadcast_to(robot.mass, (robot.d,))
    return jnp.concatenate([m, robot.motor_inertia])


def winch_friction(robot: Robot, thetad: Array) -> Array:
    """Friction torque on each winch, ``c_i tanh(thetad_i / omega_s,i) + b_i thetad_i``, N m.

    A smooth Coulomb law (differentiable everywhere, so the observers' Jacobians and
    ``jax.grad`` stay finite) plus viscous friction; it opposes the winch speed ``thetad``
    (rad/s), so the winch feels ``tau - winch_friction(robot, thetad)``. Zero for a robot
    without friction.
    """
    speed = robot.friction_speed
    return robot.friction_coulomb * jnp.tanh(thetad / speed) + robot.friction_viscous * thetad


def winch_friction_slope(robot: Robot, thetad: Array) -> Array:
    """``d winch_friction / d thetad`` per winch (the Jacobian is diagonal), N m s/rad."""
    speed = robot.friction_speed
    sech2 = 1.0 - jnp.tanh(thetad / speed) ** 2
    return robot.friction_coulomb * sech2 / speed + robot.friction_viscous


def generalized_force(robot: Robot, tau: Array, thetad: Array) -> Array:
    """Generalized force ``f = [m g + F; tau - tau_f(thetad)]``, ``(d + n,)`` (eq. 1; SPEC 1).

    ``F`` is ``robot.external_force`` (zero for a robot from a file), ``tau_f`` the winch
    friction (:func:`winch_friction`, zero without).

    Args:
      tau: ``(n,)`` motor torques, N m, positive in the direction of ``theta`` (pay-out).
      thetad: ``(n,)`` winch speeds, rad/s (friction depends on them).
    """
    winch = tau - winch_friction(robot, thetad)
    return jnp.concatenate([robot.mass * robot.gravity + robot.external_force, winch])


def free_acceleration(robot: Robot) -> Array:
    """End-effector acceleration under its weight and the external force alone, ``g + F / m``,
    ``(d,)``, m/s^2 (the ``p`` rows of ``M^-1 f`` without the cables)."""
    return robot.gravity + robot.external_force / robot.mass


def scale_masses(robot: Robot, mass_scale, inertia_scale, *, keep_weight: bool = True) -> Robot:
    """A robot whose ``m`` and ``Jm`` are scaled, e.g. an observer's perturbed model (Table 3).

    Args:
      mass_scale: scalar factor on ``m``.
      inertia_scale: scalar or ``(n,)`` factors on ``Jm``.
      keep_weight: if true (the paper's reading of Table 3: "the entries of M"), only the
        inertia of ``m`` changes and the gravity load stays the nominal ``m g``: the change of
        weight is cancelled by an explicit ``external_force`` of ``(m - m') g``. If false, the
        weight scales too (an unknown payload).
    """
    mass = robot.mass * jnp.asarray(mass_scale)
    force = robot.external_force
    if keep_weight:
        force = force + (robot.mass - mass) * robot.gravity
    return dataclasses.replace(
        robot, mass=mass, motor_inertia=robot.motor_inertia * inertia_scale, external_force=force
    )


# --------------------------------------------------------------------------------------------
# Robot description files (SPEC section 3).

_TOP_KEYS = ("name", "gravity", "mass", "home", "tension_min", "tension_max", "cables", "sensors",
             "platform")  # fmt: skip
_CABLE_KEYS = (
    "exit_point",
    "winch_radius",
    "motor_inertia",
    "encoder_ppr",
    "encoder_mult",
    "l0",
    "friction_coulomb",
    "friction_viscous",
    "friction_speed",
    "attachment",
)
#: Keys of the ``[platform]`` table of a rigid platform (SPEC section 6), spatial and planar.
_PLATFORM_KEYS = {3: ("inertia", "home_orientation"), 2: ("inertia", "home_angle")}
#: Keys of the ``[sensors]`` table: the noise of each sensor besides the encoders, with its unit
#: and what its list runs over (SPEC section 3).
_SENSOR_KEYS = {
    "tension_sd": ("N", "cable"),
    "acceleration_sd": ("m/s^2", "axis"),
    "position_sd": ("m", "axis"),
    # rigid platforms only (SPEC section 6): "turn" runs over the 3 axes of rotation (planar: 1)
    "orientation_sd": ("rad", "turn"),
    "angle_sd": ("rad", "turn"),
    "gyro_sd": ("rad/s", "turn"),
}
#: Which platforms a rigid platform's sensor key belongs to: spatial (3) or planar (2) ones.
_PLATFORM_SENSOR_KEYS = {"orientation_sd": (3,), "angle_sd": (2,), "gyro_sd": (2, 3)}
#: Robots shipped in ``jaxcdpr/robots/``, loadable by name with :func:`load_robot`.
SHIPPED_ROBOTS = {
    "paper": "paper_cspr.toml",
    "paper_cspr": "paper_cspr.toml",
    "planar_3cable": "planar_3cable.toml",
    "spatial_8cable": "spatial_8cable.toml",
    "spatial_8cable_rigid": "spatial_8cable_rigid.toml",
    "planar_4cable_bar": "planar_4cable_bar.toml",
}


@dataclasses.dataclass(frozen=True)
class SensorNoise:
    """Noise of the sensors besides the encoders (the robot file's ``[sensors]``, SPEC 3).

    Plain numbers (no JAX): what a file says. ``None`` where the file gives no noise for that
    sensor (its log columns can then not be used).

    Attributes:
      tension_sd: ``(n,)`` load-cell noise per cable, N.
      acceleration_sd: ``(d,)`` accelerometer noise per world axis (a rigid platform's: per
        body axis), m/s^2.
      position_sd: ``(d,)`` position-tracker noise per world axis, m.
      orientation_sd: ``(3,)`` a spatial platform's orientation tracker, rad per world axis
        (the rotation vector of its error, SPEC section 6).
      angle_sd: ``(1,)`` a planar platform's orientation tracker, rad.
      gyro_sd: ``(3,)`` (planar ``(1,)``) a platform's gyroscope, rad/s per body axis.
    """

    tension_sd: tuple[float, ...] | None = None
    acceleration_sd: tuple[float, ...] | None = None
    position_sd: tuple[float, ...] | None = None
    orientation_sd: tuple[float, ...] | None = None
    angle_sd: tuple[float, ...] | None = None
    gyro_sd: tuple[float, ...] | None = None


class RobotFileError(ValueError):
    """A robot description that cannot be used.

    The message is one line, ``"<file>: <key>: <what was expected>, got <value>"``, e.g.
    ``robot.toml: cables[2].winch_radius: expected a positive number (m), got -0.05``. Cables
    are numbered from 1 in the order of their ``[[cables]]`` tables, like ``theta_1 .. theta_n``.
    ``source`` and ``key`` hold the file and the key (``None`` where there is none).
    """

    def __init__(self, message: str, source: str | None = None, key: str | None = None):
        super().__init__(" ".join(str(message).splitlines()))
        self.source, self.key = source, key


def _is_number(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))


def robot_from_dict(data: dict, source: str = "<dict>") -> Robot:
    """Build a :class:`Robot` from a parsed robot description (the TOML of SPEC section 3).

    Args:
      data: the table: ``name`` (str, optional), ``gravity`` (optional, ``d`` numbers), ``mass``,
        ``home`` (``d`` numbers, ``d`` = 2 or 3), optionally ``tension_min`` and
        ``tension_max`` (N, the planner's limits: finite, ``0 <= tension_min < tension_max``)
        and ``cables``, a list of at least ``d`` tables
        with ``exit_point`` (``d`` numbers), ``winch_radius``, ``motor_inertia`` and optionally
        ``encoder_ppr``, ``encoder_mult`` (positive integers, default 150 and 4), ``l0``
        (a positive length overriding ``home`` for that cable), ``friction_coulomb`` (N m),
        ``friction_viscous`` (N m s/rad; both non-negative, default 0) and ``friction_speed``
        (rad/s, positive, default :data:`FRICTION_SPEED`); optionally ``sensors``, the noise of
        the other sensors (validated here, read by :func:`sensor_noise_from_dict`). A rigid
        platform (SPEC section 6) adds a ``platform`` table (``inertia``: a 3x3 list or 3
        principal moments, planar one number, kg m^2; optional ``home_orientation``, a unit
        quaternion ``[qw, qx, qy, qz]``, planar ``home_angle``, rad) and an ``attachment``
        (``d`` numbers, m, platform frame) in every cable; without ``platform`` no cable may
        give one. See :func:`make_robot` for what the values must satisfy.
      source: the file name used in error messages.

    Raises:
      RobotFileError: naming ``source``, the key and what was expected.
    """

    def fail(key, message):
        raise RobotFileError(f"{source}: {key}: {message}", source, key)

    def number(table, key, where, expected, check=lambda v: True, required=True):
        if key not in table:
            if required:
                fail(where, f"missing required key; expected {expected}")
            return None
        v = table[key]
        if not (_is_number(v) and math.isfinite(v) and check(v)):
            fail(where, f"expected {expected}, got {v!r}")
        return float(v)

    def integer(table, key, where, default):
        v = table.get(key, default)
        if not (isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_)) and v > 0):
            fail(where, f"expected a positive integer, got {v!r}")
        return int(v)

    def vector(v, where, d, unit="m"):
        if not (
            isinstance(v, (list, tuple))
            and len(v) == d
            and all(_is_number(x) and math.isfinite(x) for x in v)
        ):
            fail(where, f"expected a list of {d} finite numbers ({unit}), got {v!r}")
        return [float(x) for x in v]

    def check_keys(table, allowed, prefix, what):
        for key in table:
            if key not in allowed:
                fail(
                    f"{prefix}{key}",
                    f"unknown key; the keys allowed {what} are " + ", ".join(allowed),
                )

    if not isinstance(data, dict):
        raise RobotFileError(
            f"{source}: expected a table of keys, got {type(data).__name__}", source
        )
    check_keys(data, _TOP_KEYS, "", "at the top level")
    for key in ("mass", "home", "cables"):
        if key not in data:
            fail(key, "missing required key")
    name = data.get("name", "robot")
    if not isinstance(name, str):
        fail("name", f"expected a string, got {name!r}")
    home = data["home"]
    if not (isinstance(home, (list, tuple)) and len(home) in (2, 3)):
        fail("home", f"expected a list of 2 (planar) or 3 (spatial) coordinates (m), got {home!r}")
    d = len(home)
    home = vector(home, "home", d)
    gravity = vector(data["gravity"], "gravity", d, "m/s^2") if "gravity" in data else None
    mass = number(data, "mass", "mass", "a positive number (kg)", lambda v: v > 0)
    t_low = number(data, "tension_min", "tension_min", "a finite tension >= 0 (N)",
                   lambda v: v >= 0, False)  # fmt: skip
    t_high = number(data, "tension_max", "tension_max", "a finite tension > 0 (N)",
                    lambda v: v > 0, False)  # fmt: skip
    if t_low is not None and t_high is not None and not t_low < t_high:
        fail("tension_max", f"expected more than tension_min = {t_low!r} N, got {t_high!r}")
    cables = data["cables"]
    if not (isinstance(cables, (list, tuple)) and all(isinstance(c, dict) for c in cables)):
        fail("cables", f"expected an array of [[cables]] tables, got {cables!r}")
    if len(cables) < d:
        fail(
            "cables",
            f"expected at least {d} [[cables]] tables for a {d}D robot "
            f"(d = len(home)), got {len(cables)}",
        )
    cols = {k: [] for k in _CABLE_KEYS}
    for i, cable in enumerate(cables, start=1):
        at = f"cables[{i}]."
        check_keys(cable, _CABLE_KEYS, at, "in a cable")
        if "exit_point" not in cable:
            fail(at + "exit_point", f"missing required key; expected a list of {d} numbers (m)")
        cols["exit_point"].append(vector(cable["exit_point"], at + "exit_point", d))
        cols["winch_radius"].append(
            number(
                cable, "winch_radius", at + "winch_radius", "a positive number (m)", lambda v: v > 0
            )
        )
        cols["motor_inertia"].append(
            number(
                cable,
                "motor_inertia",
                at + "motor_inertia",
                "a non-negative number (kg m^2)",
                lambda v: v >= 0,
            )
        )
        cols["encoder_ppr"].append(integer(cable, "encoder_ppr", at + "encoder_ppr", 150))
        cols["encoder_mult"].append(integer(cable, "encoder_mult", at + "encoder_mult", 4))
        l0 = number(cable, "l0", at + "l0", "a positive length (m)", lambda v: v > 0, False)
        cols["l0"].append(math.nan if l0 is None else l0)
        for key, unit in (("friction_coulomb", "N m"), ("friction_viscous", "N m s/rad")):
            value = number(cable, key, at + key, f"a non-negative number ({unit})",
                           lambda v: v >= 0, False)  # fmt: skip
            cols[key].append(0.0 if value is None else value)
        speed = number(cable, "friction_speed", at + "friction_speed",
                       "a positive number (rad/s)", lambda v: v > 0, False)  # fmt: skip
        cols["friction_speed"].append(FRICTION_SPEED if speed is None else speed)
    a = np.asarray(cols["exit_point"])
    for i in range(len(a)):
        for j in range(i + 1, len(a)):
            if np.linalg.norm(a[i] - a[j]) < 1e-9:
                fail(
                    f"cables[{i + 1}].exit_point and cables[{j + 1}].exit_point",
                    f"expected distinct exit points, both are {a[i].tolist()}",
                )
        if np.linalg.norm(a[i] - np.asarray(home)) < 1e-9:
            fail(
                "home",
                f"expected a point off the exit points, coincides with "
                f"cables[{i + 1}].exit_point {a[i].tolist()}",
            )
    l0 = None if all(math.isnan(x) for x in cols["l0"]) else cols["l0"]
    _sensor_table(data.get("sensors", {}), len(cables), d, source, "platform" in data)
    platform = _platform_table(data, cables, d, fail, vector, check_keys)
    try:
        return make_robot(
            a,
            cols["winch_radius"],
            cols["motor_inertia"],
            mass,
            home,
            gravity=gravity,
            l0=l0,
            encoder_ppr=cols["encoder_ppr"],
            encoder_mult=cols["encoder_mult"],
            friction_coulomb=cols["friction_coulomb"],
            friction_viscous=cols["friction_viscous"],
            friction_speed=cols["friction_speed"],
            name=name,
            tension_min=t_low,
            tension_max=t_high,
            **platform,
        )
    except _PlatformError as e:
        key = {"attachments": "cables", "inertia": "platform.inertia"}.get(
            e.key, "platform." + ("home_orientation" if d == 3 else "home_angle")
        )
        raise RobotFileError(f"{source}: {key}: {e.detail}", source, key) from e
    except ValueError as e:
        raise RobotFileError(f"{source}: {e}", source) from e


def _platform_table(data: dict, cables: list, d: int, fail, vector, check_keys) -> dict:
    """``make_robot``'s platform arguments from ``[platform]`` and the cables' ``attachment``
    (empty for a point mass), the keys' presence and shapes checked (values by make_robot)."""
    has = ["attachment" in cable for cable in cables]
    if "platform" not in data:
        if any(has):
            i = has.index(True) + 1
            fail(
                f"cables[{i}].attachment",
                "only a rigid platform has attachments: add a [platform] table with its "
                "inertia, or remove the attachments",
            )
        return {}
    table = data["platform"]
    if not isinstance(table, dict):
        fail("platform", f"expected a table ([platform]), got {table!r}")
    check_keys(table, _PLATFORM_KEYS[d], "platform.", f"in [platform] of a {d}D robot")
    if not all(has):
        i = has.index(False) + 1
        fail(
            f"cables[{i}].attachment",
            f"missing required key (a [platform] robot gives every cable its attachment); "
            f"expected a list of {d} numbers (m, platform frame)",
        )
    attachments = [
        vector(cable["attachment"], f"cables[{i}].attachment", d)
        for i, cable in enumerate(cables, start=1)
    ]
    if "inertia" not in table:
        fail("platform.inertia", "missing required key; expected the inertia (kg m^2)")
    inertia = table["inertia"]
    if d == 3:
        ok = isinstance(inertia, list) and (
            (len(inertia) == 3 and all(_is_number(v) for v in inertia))
            or (
                len(inertia) == 3
                and all(
                    isinstance(row, list) and len(row) == 3 and all(_is_number(v) for v in row)
                    for row in inertia
                )
            )
        )
        expected = "a 3x3 list or 3 principal moments [Ixx, Iyy, Izz] (kg m^2)"
    else:
        ok = _is_number(inertia)
        expected = "one number (kg m^2, about the axis normal to the plane)"
    if not ok:
        fail("platform.inertia", f"expected {expected}, got {inertia!r}")
    key = "home_orientation" if d == 3 else "home_angle"
    orientation = table.get(key)
    if orientation is not None:
        if d == 3:
            orientation = vector(orientation, "platform.home_orientation", 4, "[qw, qx, qy, qz]")
        elif not (_is_number(orientation) and math.isfinite(orientation)):
            fail("platform.home_angle", f"expected one angle (rad), got {orientation!r}")
    return {"attachments": attachments, "inertia": inertia, "home_orientation": orientation}


def _sensor_table(table, n: int, d: int, source: str, rigid: bool = False) -> SensorNoise:
    """The ``[sensors]`` table of a robot with ``n`` cables in ``d`` dimensions (``rigid``: with
    a platform), validated."""

    def fail(key, message):
        raise RobotFileError(f"{source}: {key}: {message}", source, key)

    if not isinstance(table, dict):
        fail("sensors", f"expected a table ([sensors]) of noise levels, got {table!r}")
    values = {}
    for key, value in table.items():
        if key not in _SENSOR_KEYS:
            fail(f"sensors.{key}", "unknown key; the keys allowed in [sensors] are "
                 + ", ".join(_SENSOR_KEYS))  # fmt: skip
        unit, per = _SENSOR_KEYS[key]
        if key in _PLATFORM_SENSOR_KEYS and not (rigid and d in _PLATFORM_SENSOR_KEYS[key]):
            kind = "spatial " if _PLATFORM_SENSOR_KEYS[key] == (3,) else (
                "planar " if _PLATFORM_SENSOR_KEYS[key] == (2,) else "")  # fmt: skip
            have = f"a {d}D rigid platform" if rigid else "a point-mass end-effector"
            other = {"orientation_sd": "; a planar platform's tracker is angle_sd",
                     "angle_sd": "; a spatial platform's tracker is orientation_sd"}  # fmt: skip
            fail(f"sensors.{key}", f"only a {kind}rigid platform ([platform] table) has this "
                 f"sensor; this robot has {have}{other.get(key, '') if rigid else ''}")  # fmt: skip
        size = n if per == "cable" else (d if per == "axis" else (3 if d == 3 else 1))
        per = "axis of rotation" if per == "turn" else per
        expected = (f"a positive standard deviation ({unit}) or a list of {size} (one per "
                    f"{per})")  # fmt: skip
        items = value if isinstance(value, list) else [value] * size
        if not (len(items) == size and all(_is_number(v) and math.isfinite(v) and v > 0
                                           for v in items)):  # fmt: skip
            fail(f"sensors.{key}", f"expected {expected}, got {value!r}")
        values[key] = tuple(float(v) for v in items)
    return SensorNoise(**values)


def sensor_noise_from_dict(data: dict, source: str = "<dict>") -> SensorNoise:
    """The noise of the sensors besides the encoders, from a parsed robot description.

    Args:
      data: the robot's table (SPEC section 3), validated whole by :func:`robot_from_dict`;
        its optional ``[sensors]`` table holds ``tension_sd`` (N, per cable),
        ``acceleration_sd`` (m/s^2, per world axis) and ``position_sd`` (m, per world axis),
        each a positive number (every cable or axis alike) or a list of ``n`` or ``d``; a
        rigid platform's also ``orientation_sd`` (rad, 3 world axes; planar ``angle_sd``, one)
        and ``gyro_sd`` (rad/s, 3 body axes; planar one), SPEC section 6.
      source: the file name used in error messages.

    Returns:
      :class:`SensorNoise`, ``None`` for each sensor the table does not mention.

    Raises:
      RobotFileError: naming ``source`` and the key (e.g. ``sensors.tension_sd``).
    """
    robot = robot_from_dict(data, source)
    return _sensor_table(data.get("sensors", {}), robot.n, robot.d, source, robot.rigid)


def _read_robot_file(path) -> tuple[dict, str]:
    """The parsed TOML of a robot file or shipped robot, and the name used in messages."""
    if isinstance(path, str) and path in SHIPPED_ROBOTS:
        resource = importlib.resources.files("jaxcdpr.robots") / SHIPPED_ROBOTS[path]
        source, read = SHIPPED_ROBOTS[path], resource.read_bytes
    else:
        source = os.fspath(path)
        read = pathlib.Path(path).read_bytes
        if not os.path.isfile(path):
            raise RobotFileError(
                f"{source}: no such robot file (expected a TOML file, or "
                f"one of the shipped names {', '.join(SHIPPED_ROBOTS)})",
                source,
            )
    try:
        return tomllib.loads(read().decode("utf-8")), source
    except OSError as e:
        raise RobotFileError(
            f"{source}: cannot read the robot file: {e.strerror or e}", source
        ) from e
    except UnicodeDecodeError as e:
        raise RobotFileError(f"{source}: expected UTF-8 text (TOML): {e}", source) from e
    except tomllib.TOMLDecodeError as e:
        raise RobotFileError(f"{source}: TOML syntax error: {e}", source) from e


def load_robot(path: str | os.PathLike) -> Robot:
    """Load a robot description file (TOML, SPEC section 3).

    Args:
      path: the file, or the name of a shipped robot: ``"paper"`` (the robot of
        :func:`paper_robot`, ``jaxcdpr/robots/paper_cspr.toml``), ``"planar_3cable"`` or
        ``"spatial_8cable"``.

    Raises:
      RobotFileError: for a missing or unreadable file, a TOML syntax error (with the parser's
        line and column) or a bad description (see :func:`robot_from_dict`; a bad
        ``[sensors]`` table too, although the robot does not hold it: see
        :func:`load_sensor_noise`).
    """
    data, source = _read_robot_file(path)
    return robot_from_dict(data, source)


def load_sensor_noise(path: str | os.PathLike) -> SensorNoise:
    """The ``[sensors]`` table of a robot file: the noise of its load cells, accelerometer and
    position tracker (SPEC section 3; see :func:`sensor_noise_from_dict`).

    Args:
      path: as :func:`load_robot`.

    Raises:
      RobotFileError: as :func:`load_robot`.
    """
    data, source = _read_robot_file(path)
    return sensor_noise_from_dict(data, source)


def _toml_float(value: float, key: str) -> str:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{key}: expected a finite number to write, got {v}")
    return repr(v)  # the shortest text that reads back to the same double


def _toml_list(values, key: str) -> str:
    return "[" + ", ".join(_toml_float(v, key) for v in np.asarray(values).ravel()) + "]"


def robot_to_toml(
    robot: Robot, *, comment: str | None = None, sensors: SensorNoise | None = None
) -> str:
    """A robot description file (TOML, SPEC section 3) that :func:`load_robot` reads back as
    ``robot``, every number to the last bit.

    Every cable gets its ``l0`` (so the lengths at zero reading survive a change of exit
    points or radii) and its ``friction_coulomb``, ``friction_viscous`` and
    ``friction_speed``; a rigid platform its ``[platform]`` table (the inertia as a 3x3 list,
    ``home_orientation`` or planar ``home_angle``) and every cable's ``attachment``; the
    planner's ``tension_min`` / ``tension_max`` where the robot has them. Encoder counts per
    revolution ``N`` are written as ``encoder_ppr = N / 4`` in 4x mode where ``N`` is a
    multiple of 4, else as ``encoder_ppr = N`` and ``encoder_mult = 1``.

    Args:
      robot: one robot (not a batch), with no ``external_force`` (a robot file cannot hold
        one: it comes from an observer or :func:`scale_masses`).
      comment: lines written as ``#`` comments at the top.
      sensors: the ``[sensors]`` table to write (e.g. :func:`load_sensor_noise` of the file
        ``robot`` came from; a robot does not hold it); none if ``None`` or empty.

    Raises:
      ValueError: for a batched robot, an external force, non-integer counts per revolution
        or a non-finite number.
    """
    if np.ndim(robot.mass) != 0:
        raise ValueError(f"robot: expected one robot, got a batch of shape {np.shape(robot.mass)}")
    if np.any(np.asarray(robot.external_force) != 0):
        raise ValueError(
            "external_force: a robot file has no external force (expected zero, got "
            f"{np.asarray(robot.external_force).tolist()})"
        )
    lines = [f"# {line}".rstrip() for line in (comment or "").splitlines()]
    lines += [
        f"name = {json.dumps(robot.name)}",
        f"gravity = {_toml_list(robot.gravity, 'gravity')}  # m/s^2",
        f"mass = {_toml_float(robot.mass, 'mass')}  # kg",
        f"home = {_toml_list(robot.home, 'home')}  # m",
    ]
    for key in ("tension_min", "tension_max"):
        value = getattr(robot, key)
        if value is not None:
            lines.append(f"{key} = {_toml_float(value, key)}  # N, the planner's limit")
    counts = np.asarray(robot.counts_per_rev, dtype=float)
    for i in range(robot.n):
        key = f"cables[{i + 1}]"
        n_counts = counts[i]
        if not (n_counts > 0 and float(n_counts).is_integer()):
            raise ValueError(f"{key}: expected whole encoder counts per revolution, got {n_counts}")
        ppr, mult = (int(n_counts) // 4, 4) if int(n_counts) % 4 == 0 else (int(n_counts), 1)
        cable = [
            ("exit_point", _toml_list(robot.exit_points[i], key), "m"),
            ("winch_radius", _toml_float(robot.winch_radius[i], key), "m"),
            ("motor_inertia", _toml_float(robot.motor_inertia[i], key), "kg m^2"),
            ("encoder_ppr", str(ppr), ""),
            ("encoder_mult", str(mult), ""),
            ("l0", _toml_float(robot.l0[i], key), "m, length at zero reading"),
            ("friction_coulomb", _toml_float(robot.friction_coulomb[i], key), "N m"),
            ("friction_viscous", _toml_float(robot.friction_viscous[i], key), "N m s/rad"),
            ("friction_speed", _toml_float(robot.friction_speed[i], key), "rad/s"),
        ]
        if robot.rigid:
            cable.append(("attachment", _toml_list(robot.attachments[i], key), "m, platform frame"))
        lines += ["", "[[cables]]"]
        lines += [f"{k} = {v}" + (f"  # {unit}" if unit else "") for k, v, unit in cable]
    if robot.rigid:
        inertia = np.asarray(robot.inertia)
        lines += ["", "[platform]"]
        if robot.d == 3:
            rows = ", ".join(_toml_list(row, "platform.inertia") for row in inertia)
            lines.append(f"inertia = [{rows}]  # kg m^2, about the centre of mass")
            orientation = _toml_list(robot.home_orientation, "platform.home_orientation")
            lines.append(f"home_orientation = {orientation}  # [qw, qx, qy, qz]")
        else:
            lines.append(f"inertia = {_toml_float(inertia, 'platform.inertia')}  # kg m^2")
            angle = _toml_float(robot.home_orientation, "platform.home_angle")
            lines.append(f"home_angle = {angle}  # rad")
    noise = {} if sensors is None else {k: getattr(sensors, k) for k in _SENSOR_KEYS}
    noise = {k: v for k, v in noise.items() if v is not None}
    if noise:
        lines += ["", "[sensors]"]
        lines += [f"{k} = {_toml_list(v, 'sensors.' + k)}  # {_SENSOR_KEYS[k][0]}"
                  for k, v in noise.items()]  # fmt: skip
    return "\n".join(lines) + "\n"


def save_robot(
    robot: Robot,
    path: str | os.PathLike,
    *,
    comment: str | None = None,
    sensors: SensorNoise | None = None,
) -> None:
    """Write ``robot`` as a robot description file (:func:`robot_to_toml`; the whole text is
    made before anything is written)."""
    text = robot_to_toml(robot, comment=comment, sensors=sensors)
    pathlib.Path(path).write_text(text, encoding="utf-8")
