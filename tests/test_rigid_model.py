"""Rigid platforms (SPEC section 6): the robot file, kinematics and the three formulations.

The dynamics are checked against an independent Newton-Euler computation in minimal coordinates
(pose and twist) written here from the robot's numbers only, and against energy conservation.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr as cd
from jaxcdpr import platforms as pf
from jaxcdpr.robot import RobotFileError, robot_from_dict


def _spatial_frame_dict():
    """An 8-cable fully constrained spatial frame: a 2 m cube, exit points at its corners, a
    0.3 x 0.3 x 0.2 m box platform of 5 kg, crossed cables: a cable from a top corner attaches
    at the platform's top corner on its own side in x and the opposite side in y, one from a
    bottom corner at the bottom corner on the opposite side in x and its own side in y, so
    neighbouring cables cross. (Attaching each cable at the diagonally opposite corner in both x
    and y puts every cable in a vertical plane through the centre: no moment about z at home,
    a singular wrench matrix there.)"""
    half = np.array([0.15, 0.15, 0.1])
    cables = []
    for z in (2.0, 0.0):
        for x, y in ((0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0)):
            corner = np.array([x, y, z])
            sx, sy = np.sign(x - 1.0), np.sign(y - 1.0)  # the exit point's side
            side = [sx, -sy, 1.0] if z > 1 else [-sx, sy, -1.0]
            attach = (half * side).tolist()
            cables.append(
                {
                    "exit_point": corner.tolist(),
                    "winch_radius": 0.04,
                    "motor_inertia": 2e-4,
                    "attachment": attach,
                }
            )
    m, (a, b, c) = 5.0, 2 * half
    return {
        "name": "frame8",
        "mass": m,
        "home": [1.0, 1.0, 1.0],
        "cables": cables,
        "platform": {
            "inertia": [
                m * (b * b + c * c) / 12,
                m * (a * a + c * c) / 12,
                m * (a * a + b * b) / 12,
            ]
        },  # fmt: skip
    }


def _planar_bar_dict():
    """A planar 4-cable bar: a 2 m x 2 m frame, a 0.4 m bar of 2 kg, ``I = m L^2 / 12``."""
    cables = []
    for x, y, bx in ((0.0, 2.0, -0.2), (2.0, 2.0, 0.2), (2.0, 0.0, 0.2), (0.0, 0.0, -0.2)):
        cables.append(
            {
                "exit_point": [x, y],
                "winch_radius": 0.03,
                "motor_inertia": 1e-4,
                "attachment": [bx, 0.0],
            }
        )
    return {
        "name": "bar4",
        "mass": 2.0,
        "home": [1.0, 1.0],
        "cables": cables,
        "platform": {"inertia": 2.0 * 0.4**2 / 12},
    }


@pytest.fixture(scope="module")
def frame8():
    return robot_from_dict(_spatial_frame_dict())


@pytest.fixture(scope="module")
def bar4():
    return robot_from_dict(_planar_bar_dict())


# --------------------------------------------------------------------------------------------
# The robot file


def test_platform_robot_loads_with_its_leaves(frame8, bar4):
    assert frame8.rigid and bar4.rigid and not cd.paper_robot().rigid
    assert (frame8.pose_size, frame8.twist_size, frame8.num_coordinates) == (7, 6, 15)
    assert (bar4.pose_size, bar4.twist_size, bar4.num_coordinates) == (3, 3, 7)
    assert frame8.attachments.shape == (8, 3) and frame8.inertia.shape == (3, 3)
    assert bar4.attachments.shape == (4, 2) and bar4.inertia.shape == ()
    np.testing.assert_array_equal(frame8.home_orientation, [1.0, 0.0, 0.0, 0.0])
    # l0 from the home pose: ||a_i - home - R_home b_i|| (identity at home here).
    a, b = np.asarray(frame8.exit_points), np.asarray(frame8.attachments)
    np.testing.assert_allclose(frame8.l0, np.linalg.norm(a - 1.0 - b, axis=1), rtol=1e-15)
    # A point-mass robot's pytree is unchanged: the platform fields are None (no leaves).
    paper = cd.paper_robot()
    assert paper.attachments is None and len(jax.tree.leaves(paper)) == 12
    assert len(jax.tree.leaves(frame8)) == 15
    # vmap and grad reach the new leaves.
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), frame8)
    out = jax.vmap(lambda r: jnp.sum(r.attachments) + jnp.trace(r.inertia))(batch)
    assert out.shape == (2,)


def test_home_orientation_rotates_l0_and_planar_home_angle():
    data = _spatial_frame_dict()
    c, s = np.cos(0.1), np.sin(0.1)
    data["platform"]["home_orientation"] = [c, 0.0, 0.0, s]  # 0.2 rad about z
    robot = robot_from_dict(data)
    rz = np.array([[np.cos(0.2), -np.sin(0.2), 0], [np.sin(0.2), np.cos(0.2), 0], [0, 0, 1]])
    a, b = np.asarray(robot.exit_points), np.asarray(robot.attachments)
    np.testing.assert_allclose(robot.l0, np.linalg.norm(a - 1.0 - b @ rz.T, axis=1), rtol=1e-14)
    # A quaternion off the unit sphere by rounded decimals is normalised.
    data["platform"]["home_orientation"] = [0.7071, 0.7071, 0.0, 0.0]
    q = np.asarray(robot_from_dict(data).home_orientation)
    np.testing.assert_allclose(q, [np.sqrt(0.5), np.sqrt(0.5), 0, 0], rtol=1e-15)
    bar = _planar_bar_dict()
    bar["platform"]["home_angle"] = 0.3
    robot = robot_from_dict(bar)
    r2 = np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
    a, b = np.asarray(robot.exit_points), np.asarray(robot.attachments)
    np.testing.assert_allclose(robot.l0, np.linalg.norm(a - 1.0 - b @ r2.T, axis=1), rtol=1e-14)


def _set(data, path, value):
    """A copy of ``data`` with ``path`` (keys and indices) set, or removed for ``...``."""
    data = _deep(data)
    *head, last = path
    table = data
    for key in head:
        table = table[key]
    if value is ...:
        del table[last]
    else:
        table[last] = value
    return data


def _deep(x):
    if isinstance(x, dict):
        return {k: _deep(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_deep(v) for v in x]
    return x


@pytest.mark.parametrize(
    ("make", "path", "value", "key", "words"),
    [
        (_spatial_frame_dict, ("cables", 2, "attachment"), ..., "cables[3].attachment",
         "missing required key"),
        (_spatial_frame_dict, ("platform",), ..., "cables[1].attachment", "only a rigid"),
        (_spatial_frame_dict, ("platform", "inertia"), ..., "platform.inertia", "missing"),
        (_spatial_frame_dict, ("platform", "inertia"), [1.0, 1.0, 3.0], "platform.inertia",
         "triangle inequality"),
        (_spatial_frame_dict, ("platform", "inertia"), [[1.0, 0.2, 0], [0, 1, 0], [0, 0, 1]],
         "platform.inertia", "symmetric"),
        (_spatial_frame_dict, ("platform", "inertia"), [[1.0, 2.0, 0], [2.0, 1, 0], [0, 0, 1]],
         "platform.inertia", "positive-definite"),
        (_spatial_frame_dict, ("platform", "inertia"), [1.0, -1.0, 1.0], "platform.inertia",
         "positive-definite"),
        (_spatial_frame_dict, ("platform", "inertia"), 0.1, "platform.inertia", "3x3"),
        (_spatial_frame_dict, ("platform", "home_orientation"), [1.0, 0.1, 0, 0],
         "platform.home_orientation", "unit quaternion"),
        (_spatial_frame_dict, ("platform", "home_orientation"), [1.0, 0.0, 0.0],
         "platform.home_orientation", "4 finite numbers"),
        (_spatial_frame_dict, ("platform", "home_angle"), 0.1, "platform.home_angle",
         "unknown key"),
        (_spatial_frame_dict, ("cables", 0, "attachment"), [0.1, 0.2], "cables[1].attachment",
         "3 finite numbers"),
        (_planar_bar_dict, ("platform", "inertia"), [0.1, 0.1, 0.1], "platform.inertia",
         "one number"),
        (_planar_bar_dict, ("platform", "inertia"), -0.1, "platform.inertia", "positive"),
        (_planar_bar_dict, ("platform", "home_orientation"), [1.0, 0, 0, 0],
         "platform.home_orientation", "unknown key"),
        (_planar_bar_dict, ("platform", "home_angle"), "up", "platform.home_angle", "angle"),
    ],
)  # fmt: skip
def test_bad_platform_is_refused_naming_the_key(make, path, value, key, words):
    data = _set(make(), path, value)
    with pytest.raises(RobotFileError) as info:
        robot_from_dict(data, "r.toml")
    assert info.value.key == key, str(info.value)
    assert str(info.value).startswith(f"r.toml: {key}: ")
    assert words in str(info.value)


def test_make_robot_refuses_partial_platforms():
    data = _spatial_frame_dict()
    a = [c["exit_point"] for c in data["cables"]]
    with pytest.raises(ValueError, match="inertia: a rigid platform needs"):
        cd.make_robot(a, 0.04, 2e-4, 5.0, [1.0, 1.0, 1.0], attachments=np.zeros((8, 3)))
    with pytest.raises(ValueError, match="inertia: only a rigid platform"):
        cd.make_robot(a, 0.04, 2e-4, 5.0, [1.0, 1.0, 1.0], inertia=[1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match=r"attachments: expected an \(8, 3\)"):
        cd.make_robot(a, 0.04, 2e-4, 5.0, [1.0, 1.0, 1.0], attachments=np.zeros((7, 3)),
                      inertia=[1.0, 1.0, 1.0])  # fmt: skip


def test_save_load_round_trip_every_bit(frame8, bar4, tmp_path):
    data = _spatial_frame_dict()
    data["platform"]["home_orientation"] = [0.7071, 0.0, 0.7071, 0.0]
    data["platform"]["inertia"] = [[0.2, 0.01, 0.0], [0.01, 0.3, 0.02], [0.0, 0.02, 0.25]]
    for robot in (frame8, bar4, robot_from_dict(data)):
        path = tmp_path / "r.toml"
        cd.save_robot(robot, path)
        back = cd.load_robot(path)
        assert back.rigid and back.name == robot.name
        assert jax.tree.structure(back) == jax.tree.structure(robot)
        for x, y in zip(jax.tree.leaves(robot), jax.tree.leaves(back), strict=True):
            np.testing.assert_array_equal(x, y)  # every bit (same numbers read back)


# --------------------------------------------------------------------------------------------
# Kinematics


def _random_pose(robot, rng, spread=0.2, angle=0.4):
    p = np.asarray(robot.home) + rng.uniform(-spread, spread, robot.d)
    if robot.d == 2:
        return jnp.asarray(np.concatenate([p, [rng.uniform(-angle, angle)]]))
    v = rng.normal(size=3)
    v *= rng.uniform(0, angle) / np.linalg.norm(v)
    return jnp.asarray(
        np.concatenate([p, np.asarray(cd.rotations.quat_from_rotvec(jnp.asarray(v)))])
    )


def _random_twist(robot, rng):
    return jnp.asarray(rng.normal(size=robot.twist_size) * 0.5)


@pytest.mark.parametrize("name", ["frame8", "bar4"])
def test_forward_kinematics_inverts_inverse_kinematics(name, request):
    robot = request.getfixturevalue(name)
    rng = np.random.default_rng(3)
    poses = jnp.stack([_random_pose(robot, rng) for _ in range(8)])
    thetas = jax.vmap(lambda x: pf.pose_inverse_kinematics(robot, x))(poses)
    fk = jax.jit(jax.vmap(lambda t: pf.pose_forward_kinematics(robot, t)))
    found, residual = fk(thetas)
    err = jax.vmap(lambda a, b: pf.pose_error(robot, a, b))(found, poses)
    assert float(jnp.max(residual)) < 1e-13  # achieved ~1e-16 m
    assert float(jnp.max(jnp.abs(err))) < 1e-12  # achieved ~1e-15
    if robot.d == 3:
        np.testing.assert_allclose(jnp.linalg.norm(found[:, 3:], axis=1), 1.0, atol=1e-14)
    # Missing encoders (NaN): 2 of 8 spatial (1 of 4 planar) left out, still located; too few
    # encoders report an infinite residual.
    drop = 2 if robot.d == 3 else 1
    partial = thetas.at[:, :drop].set(jnp.nan)
    found, residual = fk(partial)
    err = jax.vmap(lambda a, b: pf.pose_error(robot, a, b))(found, poses)
    assert float(jnp.max(jnp.abs(err))) < 1e-10 and float(jnp.max(residual)) < 1e-13
    few = thetas.at[:, : robot.n - robot.twist_size + 1].set(jnp.nan)
    assert bool(jnp.all(jnp.isinf(fk(few)[1])))


@pytest.mark.parametrize("name", ["frame8", "bar4"])
def test_wrench_matrix_is_the_length_jacobian(name, request):
    robot = request.getfixturevalue(name)
    rng = np.random.default_rng(4)
    pose, twist = _random_pose(robot, rng), _random_twist(robot, rng)

    def lengths_along(t):  # the lengths after moving t seconds along the twist (exact motion)
        return pf.cable_geometry(robot, pf.integrate_pose(robot, pose, twist, t))[0]

    ldot = jax.jit(jax.jacfwd(lengths_along))(0.0)
    np.testing.assert_allclose(pf.length_rates(robot, pose, twist), ldot, rtol=1e-12, atol=1e-15)
    a = pf.wrench_matrix(robot, pose)
    np.testing.assert_allclose(-a.T @ twist, ldot, rtol=1e-12, atol=1e-15)  # achieved 1e-16
    # Second derivative along the motion at constant twist: -Adot^T twist.
    lddot = jax.jit(jax.jacfwd(jax.jacfwd(lengths_along)))(0.0)
    np.testing.assert_allclose(pf.length_accel_bias(robot, pose, twist), lddot, rtol=1e-10,
                               atol=1e-14)  # fmt: skip
    # Units are unit and point from the attachment to the exit point.
    lengths, units, arms = pf.cable_geometry(robot, pose)
    rmat = np.asarray(pf.pose_rotation(robot, pose))
    np.testing.assert_allclose(arms, np.asarray(robot.attachments) @ rmat.T, rtol=1e-14)
    np.testing.assert_allclose(
        np.asarray(robot.exit_points) - np.asarray(pose[: robot.d]) - arms,
        lengths[:, None] * units,
        rtol=1e-14,
    )


# --------------------------------------------------------------------------------------------
# Dynamics: an independent Newton-Euler computation in minimal coordinates (numpy, from the
# robot's numbers only; no library dynamics or kinematics).


def _numbers(robot):
    return {k: np.asarray(getattr(robot, k), float) for k in (
        "exit_points", "attachments", "l0", "winch_radius", "motor_inertia", "mass", "gravity",
        "inertia", "friction_coulomb", "friction_viscous", "friction_speed")}  # fmt: skip


def _np_rotation(pose):
    if len(pose) == 3:
        c, s = np.cos(pose[2]), np.sin(pose[2])
        return np.array([[c, -s], [s, c]])
    w, x, y, z = np.asarray(pose[3:7]) / np.linalg.norm(pose[3:7])
    return np.array([
        [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
    ])  # fmt: skip


def _wx(w, s):
    """w x s: spatial, or planar with the scalar w about the normal."""
    if np.ndim(w) == 0 or len(np.atleast_1d(w)) == 1:
        w = float(np.atleast_1d(w)[0])
        return w * np.stack([-s[..., 1], s[..., 0]], -1)
    return np.cross(w, s)


def _sx(s, u):
    """s x u: spatial vectors, planar scalars (as (n, 1))."""
    if s.shape[-1] == 2:
        return (s[..., 0] * u[..., 1] - s[..., 1] * u[..., 0])[..., None]
    return np.cross(s, u)


def newton_euler(nums, pose, twist, tau):
    """Newton-Euler of the platform and the winches, solved for ``[twistdot, T]`` together.

    Platform: ``m pdd = m g + sum T_i u_i``, ``I_w wd + w x I_w w = sum s_i x T_i u_i``.
    Winches: ``Jm_i thetadd_i = tau_i + r_i T_i - friction_i(thetad_i)``, with ``r_i thetadd_i``
    the second derivative of the cable length ``|a_i - p - s_i|`` along the motion:
    ``-u_i . alpha_i + (|c_i|^2 - (u_i . c_i)^2) / l_i``, ``c_i`` and ``alpha_i`` the velocity
    and acceleration of the attachment point.
    Returns ``(twistdot, thetad, thetadd, T)``.
    """
    pose, twist, tau = (np.asarray(x, float) for x in (pose, twist, tau))
    d = nums["exit_points"].shape[1]
    n = len(tau)
    rot_dim = 3 if d == 3 else 1
    p, v, w = pose[:d], twist[:d], twist[d:]
    rmat = _np_rotation(pose)
    s = nums["attachments"] @ rmat.T
    e = nums["exit_points"] - p - s
    lengths = np.linalg.norm(e, axis=1)
    u = e / lengths[:, None]
    c = v + _wx(w, s)
    r, jm, m = nums["winch_radius"], nums["motor_inertia"], float(nums["mass"])
    thetad = -np.sum(u * c, 1) / r
    friction = (nums["friction_coulomb"] * np.tanh(thetad / nums["friction_speed"])
                + nums["friction_viscous"] * thetad)  # fmt: skip
    inertia_w = rmat @ nums["inertia"] @ rmat.T if d == 3 else np.reshape(nums["inertia"], (1, 1))
    moment_arms = _sx(s, u)  # (n, rot_dim)
    size = d + rot_dim + n
    lhs, rhs = np.zeros((size, size)), np.zeros(size)
    lhs[:d, :d] = m * np.eye(d)
    lhs[:d, d + rot_dim :] = -u.T
    rhs[:d] = m * nums["gravity"]
    lhs[d : d + rot_dim, d : d + rot_dim] = inertia_w
    lhs[d : d + rot_dim, d + rot_dim :] = -moment_arms.T
    rhs[d : d + rot_dim] = -np.cross(w, inertia_w @ w) if d == 3 else 0.0
    # Length accelerations: lddot = -u . (pdd + wd x s + w x (w x s)) + (|c|^2 - (u.c)^2) / l.
    centripetal = -np.sum(u * _wx(w, _wx(w, s)), 1)
    velocity_part = centripetal + (np.sum(c * c, 1) - np.sum(u * c, 1) ** 2) / lengths
    for i in range(n):
        row = d + rot_dim + i
        k = jm[i] / r[i] ** 2  # Jm thetadd = (Jm / r) lddot / ... in tension units: divide by r
        lhs[row, :d] = -k * u[i]
        lhs[row, d : d + rot_dim] = -k * moment_arms[i]  # u . (wd x s) = wd . (s x u)
        lhs[row, d + rot_dim + i] = -1.0
        rhs[row] = (tau[i] - friction[i]) / r[i] - k * velocity_part[i]
    sol = np.linalg.solve(lhs, rhs)
    twistdot, tension = sol[: d + rot_dim], sol[d + rot_dim :]
    thetadd = (-(u * (twistdot[:d] + _wx(twistdot[d:], s))).sum(1) + velocity_part) / r
    return twistdot, thetad, thetadd, tension


def _consistent_state(robot, rng):
    """A random pose and twist lifted to ``(q, qd)`` with numpy geometry (theta from the lengths,
    thetad from the attachment velocities)."""
    nums = _numbers(robot)
    pose = np.asarray(_random_pose(robot, rng, spread=0.15, angle=0.3))
    twist = np.asarray(_random_twist(robot, rng))
    d = robot.d
    s = nums["attachments"] @ _np_rotation(pose).T
    e = nums["exit_points"] - pose[:d] - s
    lengths = np.linalg.norm(e, axis=1)
    theta = (lengths - nums["l0"]) / nums["winch_radius"]
    thetad = newton_euler(nums, pose, twist, np.zeros(robot.n))[1]
    return (
        pose,
        twist,
        jnp.asarray(np.concatenate([pose, theta])),
        jnp.asarray(np.concatenate([twist, thetad])),
    )


def _torques(robot, rng):
    """Torques about those that hold the weight, with some spread (N m)."""
    return jnp.asarray(-robot.winch_radius * (20.0 + 10.0 * rng.uniform(-1, 1, robot.n)))


_FORMULATIONS = {
    "projection": (cd.projection_accel, None),
    "penalty": (cd.penalty_accel, cd.PenaltyParams(alpha=1e11, xi=1.0, omega=50.0)),
    "udwadia_kalaba": (cd.udwadia_kalaba_accel, cd.BaumgarteParams(50.0, 50.0)),
}


@pytest.mark.parametrize("name", ["frame8", "bar4"])
def test_formulations_match_newton_euler(name, request):
    robot = request.getfixturevalue(name)
    robot = dataclasses.replace(  # some winch friction, so its sign is checked too
        robot,
        friction_coulomb=jnp.full(robot.n, 0.02),
        friction_viscous=jnp.full(robot.n, 0.003),
    )
    nums = _numbers(robot)
    rng = np.random.default_rng(5)
    t = robot.twist_size
    accels = {
        key: jax.jit(lambda q, qd, tau, f=f, p=p: f(robot, p, q, qd, tau))
        for key, (f, p) in _FORMULATIONS.items()
    }
    accels["udwadia_kalaba_pinv"] = jax.jit(
        lambda q, qd, tau: cd.udwadia_kalaba_accel(
            robot, cd.BaumgarteParams(50.0, 50.0), q, qd, tau, method="pinv"
        )  # fmt: skip
    )
    tensions = jax.jit(lambda q, qd, qdd, tau: cd.cable_tensions(robot, q, qd, qdd, tau))
    worst = {}
    for _ in range(4):
        pose, twist, q, qd = _consistent_state(robot, rng)
        tau = _torques(robot, rng)
        twistdot, _, thetadd, tension = newton_euler(nums, pose, twist, tau)
        ref = np.concatenate([twistdot, thetadd])
        for key, accel in accels.items():
            qdd = np.asarray(accel(q, qd, tau))
            err = np.max(np.abs(qdd - ref)) / np.max(np.abs(ref))
            worst[key] = max(worst.get(key, 0.0), err)
            tens = np.asarray(tensions(q, qd, jnp.asarray(qdd), tau))
            terr = np.max(np.abs(tens - tension)) / np.max(np.abs(tension))
            worst[key + " T"] = max(worst.get(key + " T", 0.0), terr)
        # The lift of the library agrees with the test's own lift.
        q2, qd2 = pf.rigid_lift(robot, jnp.asarray(pose), jnp.asarray(twist))
        np.testing.assert_allclose(q2, q, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(qd2, qd, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(
            pf.rigid_minimal_accel(robot, jnp.asarray(pose), jnp.asarray(twist), tau),
            twistdot, rtol=1e-10, atol=1e-12 * np.max(np.abs(ref)))  # fmt: skip
    # Achieved (relative): projection 2e-15 (tensions 4e-16), Udwadia-Kalaba and its pinv form
    # 7e-14 (4e-15), penalty with alpha = 1e11 5e-12 (2e-13, the penalty's own 1 / alpha).
    tolerance = {"projection": 1e-12, "udwadia_kalaba": 1e-12, "penalty": 1e-10}
    for key, err in worst.items():
        assert err < tolerance[key.split(" ")[0].replace("_pinv", "")], worst
    assert qdd.shape == (t + robot.n,)


def test_penalty_tends_to_the_constraint_as_alpha_grows(frame8):
    rng = np.random.default_rng(6)
    pose, twist, q, qd = _consistent_state(frame8, rng)
    tau = _torques(frame8, rng)
    twistdot, _, thetadd, _ = newton_euler(_numbers(frame8), pose, twist, tau)
    ref = np.concatenate([twistdot, thetadd])
    errs = []
    for alpha in (1e5, 1e7):
        qdd = cd.penalty_accel(frame8, cd.PenaltyParams(alpha, 1.0, 50.0), q, qd, tau)
        errs.append(np.max(np.abs(np.asarray(qdd) - ref)))
    # A penalty force of finite stiffness: the error falls as 1 / alpha (achieved ratio ~100).
    assert 50 < errs[0] / errs[1] < 200, errs
