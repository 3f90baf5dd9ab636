"""Rigid platforms (SPEC section 6): the robot file, kinematics and the three formulations.

The dynamics are checked against an independent Newton-Euler computation in minimal coordinates
(pose and twist) written here from the robot's numbers only, and against energy conservation.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr as cd
from jaxcdpr import platforms as pf
from jaxcdpr.robot_files import RobotFileError, robot_from_dict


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
    np.testing.assert_allclose(frame8.l0, np.linalg.norm(a - 1.0 - b, axis=1), rtol=1e-12)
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
    np.testing.assert_allclose(robot.l0, np.linalg.norm(a - 1.0 - b @ rz.T, axis=1), rtol=1e-12)
    # A quaternion off the unit sphere by rounded decimals is normalised.
    data["platform"]["home_orientation"] = [0.7071, 0.7071, 0.0, 0.0]
    q = np.asarray(robot_from_dict(data).home_orientation)
    np.testing.assert_allclose(q, [np.sqrt(0.5), np.sqrt(0.5), 0, 0], rtol=1e-12)
    bar = _planar_bar_dict()
    bar["platform"]["home_angle"] = 0.3
    robot = robot_from_dict(bar)
    r2 = np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
    a, b = np.asarray(robot.exit_points), np.asarray(robot.attachments)
    np.testing.assert_allclose(robot.l0, np.linalg.norm(a - 1.0 - b @ r2.T, axis=1), rtol=1e-12)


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
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    half = 0.5 * rng.uniform(0, angle)
    return jnp.asarray(np.concatenate([p, [np.cos(half)], np.sin(half) * axis]))


def _random_twist(robot, rng):
    return jnp.asarray(rng.normal(size=robot.twist_size) * 0.5)


@pytest.mark.parametrize("name", ["frame8", pytest.param("bar4", marks=pytest.mark.slow)])
def test_forward_kinematics_inverts_inverse_kinematics(name, request):
    robot = request.getfixturevalue(name)
    rng = np.random.default_rng(3)
    poses = jnp.stack([_random_pose(robot, rng) for _ in range(8)])
    thetas = jax.jit(jax.vmap(lambda x: pf.pose_inverse_kinematics(robot, x)))(poses)

    @jax.jit
    @jax.vmap
    def fk(theta, pose):
        found, residual = pf.pose_forward_kinematics(robot, theta)
        return found, residual, pf.pose_error(robot, found, pose)

    found, residual, err = fk(thetas, poses)
    assert float(jnp.max(residual)) < 1e-13  # achieved 2e-16 m
    assert float(jnp.max(jnp.abs(err))) < 1e-12  # achieved 1.4e-15
    if robot.d == 3:
        np.testing.assert_allclose(jnp.linalg.norm(found[:, 3:], axis=1), 1.0, atol=1e-14)
    # Missing encoders (NaN): 2 of 8 spatial (1 of 4 planar) left out, still located; too few
    # encoders report an infinite residual.
    drop = 2 if robot.d == 3 else 1
    partial = thetas.at[:, :drop].set(jnp.nan)
    found, residual, err = fk(partial, poses)
    # achieved 3e-15 and 2e-16
    assert float(jnp.max(jnp.abs(err))) < 1e-12 and float(jnp.max(residual)) < 1e-13
    few = thetas.at[:, : robot.n - robot.twist_size + 1].set(jnp.nan)
    assert bool(jnp.all(jnp.isinf(fk(few, poses)[1])))


@pytest.mark.parametrize("name", ["frame8", "bar4"])
def test_wrench_matrix_is_the_length_jacobian(name, request):
    robot = request.getfixturevalue(name)
    rng = np.random.default_rng(4)
    pose, twist = _random_pose(robot, rng), _random_twist(robot, rng)

    def lengths_along(t):  # the lengths after moving t seconds along the twist (exact motion)
        return pf.cable_geometry(robot, pf.integrate_pose(robot, pose, twist, t))[0]

    @jax.jit
    def everything():
        ldot = jax.jacfwd(lengths_along)(0.0)
        lddot = jax.jacfwd(jax.jacfwd(lengths_along))(0.0)
        library = (pf.length_rates(robot, pose, twist), pf.wrench_matrix(robot, pose),
                   pf.length_accel_bias(robot, pose, twist))  # fmt: skip
        return ldot, lddot, library, pf.cable_geometry(robot, pose), pf.pose_rotation(robot, pose)

    ldot, lddot, (rates, a, bias), (lengths, units, arms), rmat = everything()
    np.testing.assert_allclose(rates, ldot, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(-a.T @ twist, ldot, rtol=1e-12, atol=1e-15)  # achieved 1e-16
    # Second derivative along the motion at constant twist: -Adot^T twist.
    np.testing.assert_allclose(bias, lddot, rtol=1e-10, atol=1e-14)
    # Units are unit and point from the attachment to the exit point.
    rmat = np.asarray(rmat)
    np.testing.assert_allclose(arms, np.asarray(robot.attachments) @ rmat.T, rtol=1e-12)
    np.testing.assert_allclose(
        np.asarray(robot.exit_points) - np.asarray(pose[: robot.d]) - arms,
        lengths[:, None] * units,
        rtol=1e-12,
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


@pytest.mark.parametrize(
    ("name", "pinv"),
    [
        ("frame8", False),
        pytest.param("frame8", True, marks=pytest.mark.slow),
        pytest.param("bar4", True, marks=pytest.mark.slow),
    ],
)
def test_formulations_match_newton_euler(name, pinv, request):
    robot = request.getfixturevalue(name)
    robot = dataclasses.replace(  # some winch friction, so its sign is checked too
        robot,
        friction_coulomb=jnp.full(robot.n, 0.02),
        friction_viscous=jnp.full(robot.n, 0.003),
    )
    nums = _numbers(robot)
    rng = np.random.default_rng(5)
    t = robot.twist_size
    models = dict(_FORMULATIONS)
    if pinv:  # the paper's SVD form of Udwadia-Kalaba too
        models["udwadia_kalaba_pinv"] = (
            lambda *a: cd.udwadia_kalaba_accel(*a, method="pinv"),
            cd.BaumgarteParams(50.0, 50.0),
        )

    @jax.jit
    @functools.partial(jax.vmap, in_axes=(0, 0, 0, 0, 0))
    def library(pose, twist, q, qd, tau):  # every model, its tensions, the lift: one program
        out = {}
        for key, (accel, params) in models.items():
            qdd = accel(robot, params, q, qd, tau)
            out[key] = (qdd, cd.cable_tensions(robot, q, qd, qdd, tau))
        lifted = pf.rigid_lift(robot, pose, twist)
        return out, lifted, pf.rigid_minimal_accel(robot, pose, twist, tau)

    states = [_consistent_state(robot, rng) for _ in range(4)]
    taus = [_torques(robot, rng) for _ in range(4)]
    out, (q2, qd2), minimal = library(*(jnp.stack(x) for x in zip(*states, strict=True)),
                                      jnp.stack(taus))  # fmt: skip
    worst = {}
    for i, ((pose, twist, q, qd), tau) in enumerate(zip(states, taus, strict=True)):
        twistdot, _, thetadd, tension = newton_euler(nums, pose, twist, tau)
        ref = np.concatenate([twistdot, thetadd])
        for key, (qdd, tens) in out.items():
            err = np.max(np.abs(qdd[i] - ref)) / np.max(np.abs(ref))
            worst[key] = max(worst.get(key, 0.0), err)
            terr = np.max(np.abs(tens[i] - tension)) / np.max(np.abs(tension))
            worst[key + " T"] = max(worst.get(key + " T", 0.0), terr)
        # The lift of the library agrees with the test's own lift.
        np.testing.assert_allclose(q2[i], q, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(qd2[i], qd, rtol=1e-12, atol=1e-14)
        scale = np.max(np.abs(ref))
        np.testing.assert_allclose(minimal[i], twistdot, rtol=1e-12, atol=1e-12 * scale)
    # Achieved (relative): projection 2e-15 (tensions 4e-16), Udwadia-Kalaba and its pinv form
    # 7e-14 (4e-15), penalty with alpha = 1e11 5e-12 (2e-13, the penalty's own 1 / alpha).
    tolerance = {"projection": 1e-12, "udwadia_kalaba": 1e-12, "penalty": 1e-10}
    for key, err in worst.items():
        assert err < tolerance[key.split(" ")[0].replace("_pinv", "")], worst
    assert out["penalty"][0].shape == (4, t + robot.n)


@pytest.mark.slow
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


def _energy(nums, q, qd):
    """Kinetic (platform and winches) plus potential energy, J, from the robot's numbers."""
    d = nums["exit_points"].shape[1]
    k = 7 if d == 3 else 3
    v, w, thetad = qd[:d], qd[d : d + (3 if d == 3 else 1)], qd[-len(nums["l0"]) :]
    if d == 3:
        quat = q[3:7] / jnp.linalg.norm(q[3:7])
        rmat = cd.rotations.quat_to_matrix(quat)
        spin = w @ (rmat @ nums["inertia"] @ rmat.T) @ w
    else:
        spin = nums["inertia"] * w[0] ** 2
    del k
    m = nums["mass"]
    kinetic = 0.5 * m * v @ v + 0.5 * spin + 0.5 * jnp.sum(nums["motor_inertia"] * thetad**2)
    return kinetic - m * nums["gravity"] @ q[:d]


def _energy_run(robot, key, steps, dt=1e-3):
    """RK4 on x = [qd; q; W] (W the work of the torques) with sinusoidal torques; returns the
    energy gained, the work done, the kinetic energy's range, and the worst quaternion norm
    and cable constraint errors."""
    accel, params = _FORMULATIONS[key]
    nums = _numbers(robot)
    rng = np.random.default_rng(7)
    _, _, q0, qd0 = _consistent_state(robot, rng)
    tau0, tau1 = _torques(robot, rng), 0.3 * _torques(robot, rng)
    field = cd.formulations.vector_field(accel, robot, params)
    k = robot.num_velocities

    def rhs(x, t):
        tau = tau0 + tau1 * jnp.sin(2 * jnp.pi * 5.0 * t)
        xdot = field(x[:-1], tau)
        return jnp.concatenate([xdot, (tau @ x[robot.twist_size : k])[None]])

    def step(x, t):
        k1 = rhs(x, t)
        k2 = rhs(x + 0.5 * dt * k1, t + 0.5 * dt)
        k3 = rhs(x + 0.5 * dt * k2, t + 0.5 * dt)
        k4 = rhs(x + dt * k3, t + dt)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        q = x[k:-1]
        norm = jnp.linalg.norm(q[3:7]) - 1.0 if robot.d == 3 else 0.0
        return x, (norm, cd.formulations.rigid_constraints(robot, q), _energy(nums, q, x[:k]))

    @jax.jit
    def run():
        x0 = jnp.concatenate([qd0, q0, jnp.zeros(1)])
        x, (norm, phi, energy) = jax.lax.scan(step, x0, dt * jnp.arange(steps))
        return x[-1], norm, phi, energy

    work, norm, phi, energy = run()
    gained = energy[-1] - _energy(nums, q0, qd0)
    return float(gained), float(work), float(jnp.ptp(energy)), float(jnp.max(jnp.abs(norm))), \
        float(jnp.max(jnp.abs(phi)))  # fmt: skip


@pytest.mark.parametrize(
    ("name", "key"),
    [
        pytest.param("frame8", "udwadia_kalaba", marks=pytest.mark.slow),
        pytest.param("frame8", "projection", marks=pytest.mark.slow),
        pytest.param("frame8", "penalty", marks=pytest.mark.slow),
        ("bar4", "projection"),
        pytest.param("bar4", "penalty", marks=pytest.mark.slow),
        pytest.param("bar4", "udwadia_kalaba", marks=pytest.mark.slow),
    ],
)
def test_energy_balance_without_friction(name, key, request):
    robot = request.getfixturevalue(name)
    gained, work, swing, norm, phi = _energy_run(robot, key, steps=150)
    # Energy gained = work of the torques (tensions of inextensible cables do no work).
    # Achieved |gained - work| / swing, RK4 at 1 ms over 0.15 s: projection 6e-11, penalty and
    # Udwadia-Kalaba 6e-9 spatial, 2e-9 planar (their Baumgarte terms damp the integrator's
    # constraint drift).
    assert abs(gained - work) < (1e-9 if key == "projection" else 5e-8) * swing, (gained, work)
    assert swing > 1.0  # the run does move the platform (J; 4.0 spatial, 1.4 planar)
    assert norm < 1e-10  # quaternion norm (spatial): exact kinematics, RK4 (achieved 2e-12)
    assert phi < 1e-8  # cable constraints held (m^2; achieved 3e-11 projection, 3e-9 others)


def test_exponential_map_keeps_the_quaternion_unit(frame8):
    rng = np.random.default_rng(8)
    twists = jnp.asarray(rng.normal(size=(2000, 6)) * 3.0)

    def step(pose, twist):
        pose = pf.integrate_pose(frame8, pose, twist, 1e-2)
        return pose, jnp.linalg.norm(pose[3:7]) - 1.0

    _, drift = jax.jit(lambda: jax.lax.scan(step, pf.rest_pose(frame8), twists))()
    assert float(jnp.max(jnp.abs(drift))) < 1e-13  # 2000 steps, achieved 2e-15


@pytest.mark.parametrize("d", [2, pytest.param(3, marks=pytest.mark.slow)])
def test_vanishing_platform_tends_to_the_point_mass(d, frame8, bar4):
    rigid_robot = frame8 if d == 3 else bar4
    point = dataclasses.replace(rigid_robot, attachments=None, inertia=None,
                                home_orientation=None)  # fmt: skip
    tiny = dataclasses.replace(
        rigid_robot,
        attachments=jnp.zeros_like(rigid_robot.attachments),
        inertia=1e-12 * (jnp.eye(3) if d == 3 else jnp.ones(())),
        l0=point.l0,
    )
    rng = np.random.default_rng(9)
    p = jnp.asarray(np.asarray(point.home) + rng.uniform(-0.15, 0.15, d))
    v = jnp.asarray(rng.normal(size=d) * 0.5)
    pose = jnp.concatenate([p, jnp.asarray([0.9, 0.1, -0.3, 0.2]) / jnp.sqrt(0.95)]) if d == 3 \
        else jnp.concatenate([p, jnp.asarray([0.3])])  # fmt: skip
    twist = jnp.concatenate([v, jnp.zeros(tiny.twist_size - d)])
    tau = _torques(point, rng)

    @jax.jit
    def both_models():
        q, qd = pf.rigid_lift(tiny, pose, twist)
        qp, qdp = cd.kinematics.lift(point, p, v)
        return {
            key: (accel(tiny, params, q, qd, tau), accel(point, params, qp, qdp, tau))
            for key, (accel, params) in _FORMULATIONS.items()
        }

    for key, (rigid_qdd, point_qdd) in both_models().items():
        both = jnp.concatenate([rigid_qdd[:d], rigid_qdd[tiny.twist_size :]])
        # Achieved 1e-13 relative (the same physics by two different codes).
        np.testing.assert_allclose(both, point_qdd, rtol=1e-11, atol=1e-11, err_msg=key)
        # No moment on the platform: no angular acceleration (achieved ~1e-9 rad/s^2, rounding
        # over an inertia of 1e-12 kg m^2).
        np.testing.assert_allclose(rigid_qdd[d : tiny.twist_size], 0.0, atol=1e-7)


@pytest.mark.parametrize("name", ["bar4", pytest.param("frame8", marks=pytest.mark.slow)])
def test_linearize_is_the_jacobian_of_the_accelerations(name, request):
    frame8 = request.getfixturevalue(name)  # the robot
    rng = np.random.default_rng(10)
    _, _, q, qd = _consistent_state(frame8, rng)
    tau = _torques(frame8, rng)
    form = cd.formulations.UDWADIA_KALABA
    params = cd.BaumgarteParams(50.0, 50.0)
    k = frame8.num_velocities
    x = jnp.concatenate([qd, q])
    h = 1e-6
    p = frame8.pose_size
    cols = jnp.asarray([0, frame8.d, k, k + p - 1, k + p])  # v, w, p, orientation, theta

    @jax.jit
    def both():
        qdd, jac = form.linearize(frame8, params, q, qd, tau)
        accel = jax.vmap(lambda x: form.accel(frame8, params, x[k:], x[:k], tau))
        steps = h * jnp.eye(x.shape[0])[cols]
        values = accel(jnp.concatenate([x[None], x + steps, x - steps]))  # one batch
        m = len(cols)
        return qdd, jac, values[0], (values[1 : m + 1] - values[m + 1 :]) / (2 * h)

    qdd, jac, value, fd = both()
    assert jac.shape == (k, k + frame8.num_coordinates)
    np.testing.assert_allclose(qdd, value, rtol=1e-12)
    for i, c in enumerate(np.asarray(cols)):
        scale = float(jnp.max(jnp.abs(jac[:, c]))) + 1.0
        fd_c = fd[i]
        np.testing.assert_allclose(jac[:, c], fd_c, atol=1e-7 * scale)  # achieved 3e-9


@pytest.mark.slow
def test_grad_reaches_the_platform_leaves_and_float32_runs(bar4):
    rng = np.random.default_rng(11)
    _, _, q, qd = _consistent_state(bar4, rng)
    tau = _torques(bar4, rng)

    def loss(attachments, inertia):
        robot = dataclasses.replace(bar4, attachments=attachments, inertia=inertia)
        return jnp.sum(cd.projection_accel(robot, None, q, qd, tau) ** 2)

    h = 1e-6

    @jax.jit
    def everything(attachments, inertia):
        grads = jax.grad(loss, argnums=(0, 1))(attachments, inertia)
        fd = (loss(attachments.at[0, 0].add(h), inertia)
              - loss(attachments.at[0, 0].add(-h), inertia)) / (2 * h)  # fmt: skip
        robot32 = jax.tree.map(lambda x: x.astype(jnp.float32), bar4)
        f32 = [x.astype(jnp.float32) for x in (q, qd, tau)]
        qdd32 = cd.udwadia_kalaba_accel(robot32, cd.BaumgarteParams(50.0, 50.0), *f32)
        return grads, fd, qdd32

    grads, fd, qdd32 = everything(bar4.attachments, bar4.inertia)
    np.testing.assert_allclose(grads[0][0, 0], fd, rtol=1e-8)  # achieved 3e-10
    assert np.isfinite(float(grads[1]))
    assert qdd32.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(qdd32)))
