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
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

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
    "PlatformError",
    "QUATERNION_NORM_TOLERANCE",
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
        the platform frame (origin at the centre of mass unless ``first_moment`` is set);
        ``None`` for a point mass.
      inertia: the platform's inertia about its centre of mass in the platform frame, kg m^2:
        ``(3, 3)`` spatial, ``()`` planar (about the axis normal to the plane); ``None`` for a
        point mass. About the frame's origin instead where ``first_moment`` is set.
      home_orientation: the platform's orientation at ``home`` (where the encoders read zero
        unless ``l0`` was given): a unit quaternion ``(4,)`` ``[qw, qx, qy, qz]`` spatial, an
        angle ``()`` (rad) planar; ``None`` for a point mass.
      name: a label (static metadata).
      external_moment: a constant moment on a rigid platform about its centre of mass besides
        the cables', world frame, N m: ``(3,)`` spatial, ``(1,)`` planar; ``None`` (none) for a
        point mass and a robot from a file (an observer's estimated moment, the ``"force"``
        augmentation on a platform).
      tension_min, tension_max: the lowest and highest cable tension the motion planner keeps
        (N, static metadata: a planner's setting, not swept); ``None``: derived from the
        weight (:func:`jaxcdpr.motion.tension_limits`).
      first_moment: the first moment ``s = m c`` of a rigid platform's body about the platform
        frame's origin ``O`` (``c`` its centre of mass, platform frame), ``(d,)``, kg m; ``None``
        (a point mass, a robot file without ``platform.centre_of_mass``): ``O`` is the centre of
        mass. With it (a file's ``centre_of_mass``, a platform carrying an off-centre payload,
        the ``"payload-com"`` augmentation) the attachments, ``home``, the pose, twist,
        position tracker and accelerometer still refer to ``O``, ``inertia`` is the body's
        inertia about ``O`` (not its centre of mass), the weight acts at ``O + R c`` and
        translation and rotation couple (:func:`jaxcdpr.platforms.platform_mass_matrix`).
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
    external_moment: Array | None = None
    first_moment: Array | None = None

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
        "external_moment",
        "first_moment",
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


class PlatformError(ValueError):
    """A bad platform number given to :func:`make_robot` (a robot file's reader names the key);
    ``key`` is ``attachments``, ``inertia`` or ``home_orientation``."""

    def __init__(self, key: str, message: str):
        super().__init__(f"{key}: {message}")
        self.key = key
        self.detail = message


def _check_inertia(inertia, d: int) -> np.ndarray:
    """The inertia as an array (``(3, 3)`` or ``()``), or :class:`PlatformError`."""
    value = np.asarray(inertia, dtype=float)
    if d == 2:
        if value.shape not in ((), (1,)) or not (np.isfinite(value).all() and value > 0).all():
            raise PlatformError(
                "inertia",
                "expected one positive moment (kg m^2) for a planar platform, got "
                f"{value.tolist()}",
            )
        return value.reshape(())
    if value.shape == (3,):
        value = np.diag(value)
    if value.shape != (3, 3) or not np.all(np.isfinite(value)):
        raise PlatformError(
            "inertia",
            f"expected a 3x3 matrix or 3 principal moments (kg m^2), got {value.tolist()}",
        )
    scale = np.max(np.abs(value))
    if np.max(np.abs(value - value.T)) > 1e-9 * scale:
        raise PlatformError("inertia", f"expected a symmetric matrix, got {value.tolist()}")
    moments = np.linalg.eigvalsh(value)
    if not moments[0] > 0:
        raise PlatformError(
            "inertia",
            f"expected a positive-definite matrix, its principal moments are {moments.tolist()}",
        )
    if moments[0] + moments[1] < moments[2] * (1.0 - 1e-9):
        raise PlatformError(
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
            raise PlatformError(
                "home_orientation", f"expected one angle (rad) for a planar platform, got {value}"
            )
        return value.reshape(())
    value = np.asarray([1.0, 0.0, 0.0, 0.0] if orientation is None else orientation, dtype=float)
    if value.shape != (4,) or not np.all(np.isfinite(value)):
        raise PlatformError(
            "home_orientation",
            f"expected a quaternion [qw, qx, qy, qz] of 4 finite numbers, got {value.tolist()}",
        )
    norm = float(np.linalg.norm(value))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise PlatformError(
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
                raise PlatformError(
                    key, "only a rigid platform has one (give the cables' attachments too)"
                )
        return None
    b = np.asarray(attachments, dtype=float)
    if b.shape != (n, d) or not np.all(np.isfinite(b)):
        raise PlatformError(
            "attachments",
            f"expected an ({n}, {d}) array of finite coordinates (m), got shape {b.shape}",
        )
    if inertia is None:
        raise PlatformError("inertia", "a rigid platform needs its inertia (kg m^2)")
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
        raise ValueError(
            f"tension_max: expected more than tension_min = {out[0]!r} N, got {out[1]!r}"
        )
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
