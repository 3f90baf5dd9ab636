"""Planning and simulating rigid platforms (issue 29, SPEC section 6), against physics.

The reference dynamics here is written from the robot's numbers alone: Newton-Euler of the
platform in minimal coordinates (pose and twist) with each winch's equation and the cable
length's second derivative worked out by hand, no library dynamics.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from jaxcdpr.cli import main
from jaxcdpr.logs import read_pose_truth
from jaxcdpr.motion import (
    MotionInfeasibleError,
    distribute_tensions,
    plan_motion,
    quintic_pose,
)
from jaxcdpr.platforms import rigid_minimal_accel
from jaxcdpr.robot_files import RobotFileError, load_robot, load_sensor_noise, robot_from_dict

# The "done when": a translation and a 15-degree rotation, short and coarse for CI.
SPATIAL = {"to": (1.08, 0.95, 1.1), "rotate": (1.0, 1.0, 2.0, 15.0)}
PLANAR = {"to": (1.1, 1.05), "rotate": (15.0,)}
DURATION, DT = 0.6, 2e-3


# ------------------------------------------------------------------- the independent reference


def _cross2(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def newton_euler_accel(robot, pose, twist, tau):
    """The platform's acceleration ``[pdd; wd]`` (planar ``[pdd; wzd]``) by hand, in NumPy.

    Unknowns the acceleration ``a``, the tensions ``T`` and the winch accelerations. Newton-Euler:
    ``m pdd = m g + sum T_i u_i``, ``I_w wd + w x I_w w = sum s_i x T_i u_i``; winches
    ``Jm_i thetadd_i = tau_i + r_i T_i - f_i(thetad_i)``; the cables ``r_i thetadd_i = ldd_i``
    with, for ``e_i = a_i - p - s_i`` (``l_i = |e_i|``, ``u_i = e_i / l_i``) and the attachment's
    velocity ``c_i = pd + w x s_i``: ``ldot_i = -u_i . c_i`` and ``ldd_i = (|c_i|^2 - (u_i .
    c_i)^2) / l_i - u_i . (pdd + wd x s_i + w x (w x s_i))``.
    """
    a_pts = np.asarray(robot.exit_points)
    b = np.asarray(robot.attachments)
    r, jm = np.asarray(robot.winch_radius), np.asarray(robot.motor_inertia)
    m, g = float(robot.mass), np.asarray(robot.gravity)
    coulomb, viscous = np.asarray(robot.friction_coulomb), np.asarray(robot.friction_viscous)
    speed = np.asarray(robot.friction_speed)
    p = pose[:2] if robot.d == 2 else pose[:3]
    if robot.d == 3:
        rot = Rotation.from_quat(pose[[4, 5, 6, 3]]).as_matrix()  # SciPy: scalar last
        v, w = twist[:3], twist[3:]
        s = b @ rot.T
        e = a_pts - p - s
        length = np.linalg.norm(e, axis=1)
        u = e / length[:, None]
        c = v + np.cross(w, s)
        centripetal = np.cross(w, np.cross(w, s))
        moment_arm = np.cross(s, u)
        inertia_w = rot @ np.diag(np.asarray(robot.inertia)) @ rot.T if np.ndim(
            robot.inertia) == 1 else rot @ np.asarray(robot.inertia) @ rot.T  # fmt: skip
        mass_matrix = np.block([[m * np.eye(3), np.zeros((3, 3))], [np.zeros((3, 3)), inertia_w]])
        bias = np.concatenate([m * g, -np.cross(w, inertia_w @ w)])
    else:
        phi = pose[2]
        rot = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
        v, wz = twist[:2], twist[2]
        s = b @ rot.T
        e = a_pts - p - s
        length = np.linalg.norm(e, axis=1)
        u = e / length[:, None]
        c = v + wz * np.stack([-s[:, 1], s[:, 0]], axis=1)
        centripetal = -(wz**2) * s
        moment_arm = _cross2(s, u)[:, None]
        mass_matrix = np.diag([m, m, float(robot.inertia)])
        bias = np.concatenate([m * g, [0.0]])
    wrench_matrix = np.concatenate([u.T, moment_arm.T], axis=0)  # columns [u_i; s_i x u_i]
    along = np.sum(u * c, axis=1)
    # ldd = -A^T a + h: h without the acceleration
    h = (np.sum(c * c, axis=1) - along**2) / length - np.sum(u * centripetal, axis=1)
    thetad = -along / r
    friction = coulomb * np.tanh(thetad / speed) + viscous * thetad
    # T = (Jm ldd / r - tau + friction) / r, substituted into Newton-Euler
    k = jm / r**2
    lhs = mass_matrix + (wrench_matrix * k) @ wrench_matrix.T
    rhs = bias + wrench_matrix @ (k * h - (tau - friction) / r)
    return np.linalg.solve(lhs, rhs)


def _wrench_matrix(robot, pose):
    """``A`` with columns ``[u_i; s_i x u_i]`` from the geometry (spatial pose)."""
    rot = Rotation.from_quat(pose[[4, 5, 6, 3]]).as_matrix()
    s = np.asarray(robot.attachments) @ rot.T
    e = np.asarray(robot.exit_points) - pose[:3] - s
    u = e / np.linalg.norm(e, axis=1)[:, None]
    return np.concatenate([u.T, np.cross(s, u).T])


def _relative(a, b):
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


# --------------------------------------------------------------------------- planning pieces


def test_tension_distribution_is_the_nearest_feasible_to_the_middle():
    """Against SciPy's SLSQP on ``min |T - T_m|^2, A T = w, T_min <= T <= T_max`` at wrenches
    whose closed form leaves the box (redundancy 2, the shipped 8-cable platform's A)."""
    robot = load_robot("spatial_8cable_rigid")
    a = _wrench_matrix(robot, np.array([1.2, 1.1, 1.2, 1.0, 0.0, 0.0, 0.0]))
    rng = np.random.default_rng(3)
    t_min, t_max = 5.0, 60.0
    solve = jax.jit(distribute_tensions)
    outside = 0
    worst = [0.0, 0.0]
    for _ in range(8):
        feasible = rng.uniform(t_min, t_max, robot.n)
        extreme = rng.permutation(robot.n)[:3]
        feasible[extreme] = [t_min + 0.5, t_min + 1.0, t_max - 0.5]
        wrench = a @ feasible
        t_mid = np.full(robot.n, 0.5 * (t_min + t_max))
        closed = t_mid + np.linalg.pinv(a) @ (wrench - a @ t_mid)
        if np.any((closed < t_min) | (closed > t_max)):
            outside, binding = outside + 1, wrench
        got = np.asarray(solve(a, wrench, t_min, t_max))
        ref = minimize(lambda x, tm=t_mid: 0.5 * np.sum((x - tm) ** 2), t_mid,
                       jac=lambda x, tm=t_mid: x - tm, method="SLSQP",
                       constraints=[{"type": "eq", "fun": lambda x, w=wrench: a @ x - w,
                                     "jac": lambda x: a}],
                       bounds=[(t_min, t_max)] * robot.n,
                       options={"ftol": 1e-15, "maxiter": 500}).x  # fmt: skip
        worst = [max(worst[0], np.abs(a @ got - wrench).max()),
                 max(worst[1], np.abs(got - ref).max())]  # fmt: skip
        assert got.min() >= t_min - 1e-9 and got.max() <= t_max + 1e-9
    assert worst[0] < 1e-10 and worst[1] < 1e-7, worst  # achieved 4e-14 N and 5e-9 N
    assert outside >= 3  # the projection was exercised, not only the closed form
    # differentiable where the limits bind: the gradient against central differences
    direction = rng.normal(size=6)

    @jax.jit
    def loss(w):
        return jnp.sum(distribute_tensions(a, w, t_min, t_max) ** 2)

    grad = np.asarray(jax.jit(jax.grad(loss))(binding))
    h = 1e-5
    fd = (loss(binding + h * direction) - loss(binding - h * direction)) / (2 * h)
    assert np.all(np.isfinite(grad))
    np.testing.assert_allclose(grad @ direction, fd, rtol=1e-7)  # achieved 2e-10


def test_quintic_pose_rates_are_the_derivatives_of_the_pose():
    """Twist against central differences of the pose (w from ``R(t+h) R(t-h)^T``), twistdot
    against those of the twist; rest at both ends; the end pose is the rotation asked for."""
    start = jnp.asarray(
        [1.0, 1.0, 1.0, *Rotation.from_rotvec([0.1, 0.0, 0.2]).as_quat()[[3, 0, 1, 2]]]
    )
    axis, angle = np.array([1.0, 1.0, 2.0]), math.radians(15.0)
    dt = 2e-4
    traj = quintic_pose(start, [1.1, 0.9, 1.2], 0.5, dt, axis=axis, angle=angle)
    pose, twist, twistdot = (np.asarray(x) for x in (traj.pose, traj.twist, traj.twistdot))
    rot = Rotation.from_quat(pose[:, [4, 5, 6, 3]])
    w_fd = (rot[2:] * rot[:-2].inv()).as_rotvec() / (2 * dt)
    v_fd = (pose[2:, :3] - pose[:-2, :3]) / (2 * dt)
    np.testing.assert_allclose(w_fd, twist[1:-1, 3:], rtol=0, atol=1e-6)  # ~1e-8 rad/s, O(h^2)
    np.testing.assert_allclose(v_fd, twist[1:-1, :3], rtol=0, atol=1e-6)
    acc_fd = (twist[2:] - twist[:-2]) / (2 * dt)
    np.testing.assert_allclose(acc_fd, twistdot[1:-1], rtol=0, atol=1e-5)  # ~1e-7
    np.testing.assert_allclose(np.linalg.norm(pose[:, 3:], axis=1), 1.0, rtol=0, atol=1e-14)
    assert np.abs(twist[[0, -1]]).max() < 1e-12 and np.abs(twistdot[[0, -1]]).max() < 1e-9
    turn = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle) * rot[0]
    assert (turn.inv() * rot[-1]).magnitude() < 1e-12


def test_planned_tensions_realise_the_newton_euler_wrench():
    """The plan's tensions give Newton-Euler's wrench through ``A`` (written here from the
    geometry), within the limits; an impossible motion is refused naming cable and time."""
    robot = load_robot("spatial_8cable_rigid")
    plan = plan_motion(robot, None, SPATIAL["to"], DURATION, DT, axis=SPATIAL["rotate"][:3],
                       angle=math.radians(SPATIAL["rotate"][3]))  # fmt: skip
    traj = plan.trajectory
    pose, twist, twistdot = (np.asarray(x) for x in (traj.pose, traj.twist, traj.twistdot))
    inertia = np.diag(np.asarray(robot.inertia))
    worst = 0.0
    for k in range(0, len(traj.t), 10):
        rot = Rotation.from_quat(pose[k, [4, 5, 6, 3]]).as_matrix()
        inertia_w, w = rot @ np.diag(inertia) @ rot.T, twist[k, 3:]
        wrench = np.concatenate(
            [
                float(robot.mass) * (twistdot[k, :3] - np.asarray(robot.gravity)),
                inertia_w @ twistdot[k, 3:] + np.cross(w, inertia_w @ w),
            ]
        )
        a = _wrench_matrix(robot, pose[k])
        worst = max(worst, np.abs(a @ np.asarray(plan.tensions[k]) - wrench).max())
    assert worst < 1e-9, worst  # achieved 2e-13 N
    assert np.asarray(plan.tensions).min() >= 5.0 - 1e-9
    with pytest.raises(MotionInfeasibleError, match=r"at t = .* cable \d+ needs a tension"):
        plan_motion(robot, None, (1.75, 1.0, 1.0), DURATION, DT)


# --------------------------------------------------------------- the "done when" (CLI)


def _run(tmp_path, robot_name, spec, capsys):
    log, truth = tmp_path / "L.csv", tmp_path / "T.csv"
    argv = ["simulate", "--robot", robot_name, "--to", *map(str, spec["to"]), "--rotate",
            *map(str, spec["rotate"]), "--duration", str(DURATION), "--dt", str(DT),
            "--log", str(log), "--truth", str(truth)]  # fmt: skip
    assert main(argv) == 0
    capsys.readouterr()
    return log, truth


def _log_table(path):
    header = path.read_text().splitlines()[0].split(",")
    data = np.genfromtxt(path, delimiter=",", skip_header=1)
    return header, data


@pytest.mark.parametrize(
    "robot_name, spec", [("spatial_8cable_rigid", SPATIAL),
                         pytest.param("planar_4cable_bar", PLANAR, marks=pytest.mark.slow)],
)  # fmt: skip
def test_simulate_cli_truth_obeys_newton_euler_and_ends_at_the_plan(
    robot_name, spec, tmp_path, capsys
):
    """``jaxcdpr simulate --to .. --rotate ..`` writes section 6's columns; at every sample the
    truth's state and the log's torques give the same acceleration by the test's Newton-Euler
    as by the simulator's dynamics (1e-8 relative); the run ends at the planned pose."""
    robot = load_robot(robot_name)
    log, truth_path = _run(tmp_path, robot_name, spec, capsys)
    header, data = _log_table(log)
    n = robot.n
    sensors = (["quat_w", "quat_x", "quat_y", "quat_z", "gyro_x", "gyro_y", "gyro_z"]
               if robot.d == 3 else ["phi", "gyro_z"])  # fmt: skip
    axes = ("x", "y", "z")[: robot.d]
    assert header == (
        ["t"]
        + [f"theta_{i}" for i in range(1, n + 1)]
        + [f"tau_{i}" for i in range(1, n + 1)]
        + [f"tension_{i}" for i in range(1, n + 1)]
        + [f"acc_{a}" for a in axes]
        + [f"pos_{a}" for a in axes]
        + sensors
    )
    truth = read_pose_truth(truth_path, robot)
    pose_names = ["qw", "qx", "qy", "qz"] if robot.d == 3 else ["phi"]
    turn = ["wx", "wy", "wz"] if robot.d == 3 else ["wz"]
    truth_header = truth_path.read_text().splitlines()[0].split(",")
    expected = ["t", *axes, *pose_names, *("v" + a for a in axes), *turn] + [
        f"{k}_{i}" for k in ("theta", "omega", "tension") for i in range(1, n + 1)
    ]
    assert truth_header[: len(expected)] == expected
    tau = data[:, 1 + n : 1 + 2 * n]
    np.testing.assert_array_equal(truth.t, data[:, 0])
    accel = jax.jit(jax.vmap(rigid_minimal_accel, in_axes=(None, 0, 0, 0)))
    mine = accel(robot, truth.pose, truth.twist, tau)
    ref = np.stack([newton_euler_accel(robot, truth.pose[k], truth.twist[k], tau[k])
                    for k in range(len(truth.t))])  # fmt: skip
    # relative per sample; at rest (row 0) both are rounding noise of the holding torques
    # (~1e-14 m/s^2), hence a floor of 1e-3 m/s^2 under the scale
    scale = np.maximum(np.abs(ref).max(axis=1), 1e-3)
    worst = float(np.max(np.abs(np.asarray(mine) - ref).max(axis=1) / scale))
    assert worst < 1e-8, worst  # achieved 7e-13 (spatial)
    # the closed loop ends at the planned pose (the PD holds the crossed cables' instability);
    # an encoder count is 0.42 mm of cable (spatial; planar 0.31 mm)
    start = np.asarray(robot.home)
    end = np.asarray(spec["to"])
    np.testing.assert_allclose(truth.pose[-1, : robot.d], end, rtol=0, atol=2e-3)  # 9.7e-4 m
    if robot.d == 3:
        axis = np.asarray(spec["rotate"][:3]) / np.linalg.norm(spec["rotate"][:3])
        planned = Rotation.from_rotvec(axis * math.radians(spec["rotate"][3]))
        final = Rotation.from_quat(truth.pose[-1, [4, 5, 6, 3]])
        assert (planned.inv() * final).magnitude() < 4e-3  # achieved 2.0e-3 rad
        np.testing.assert_allclose(np.linalg.norm(truth.pose[:, 3:7], axis=1), 1.0, atol=1e-12)
        assert np.abs(truth.pose[:, :3] - start).max() > 0.05  # it did move
    else:
        assert abs(truth.pose[-1, 2] - math.radians(spec["rotate"][0])) < 4e-3  # 8.4e-4 rad
    assert np.linalg.norm(truth.pose[0, : robot.d] - start) < 1e-12
    assert truth.tension.min() > 0
    # and it stays near the plan all along (the planner's program is compiled already)
    rotate = spec["rotate"]
    plan = plan_motion(robot, None, spec["to"], DURATION, DT, axis=rotate[:3] if robot.d == 3
                       else None, angle=math.radians(rotate[-1])).trajectory.pose  # fmt: skip
    plan = np.asarray(plan)
    off = np.abs(truth.pose[:, : robot.d] - plan[:, : robot.d]).max()
    if robot.d == 3:
        turn = Rotation.from_quat(truth.pose[:, [4, 5, 6, 3]]) * Rotation.from_quat(
            plan[:, [4, 5, 6, 3]]).inv()  # fmt: skip
        turn = turn.magnitude().max()
    else:
        turn = np.abs(truth.pose[:, 2] - plan[:, 2]).max()
    assert off < 2e-3 and turn < 4e-3, (off, turn)  # achieved 1.0e-3 m, 2.7e-3 rad (spatial)


def test_newton_euler_reference_with_friction_and_a_full_inertia():
    """The same agreement off the shipped numbers: winch friction on, a full (non-diagonal)
    inertia tensor, a moving, turned platform, on both kinds of platform."""
    rng = np.random.default_rng(7)
    for name in ("spatial_8cable_rigid", "planar_4cable_bar"):
        robot = load_robot(name)
        changes = {"friction_coulomb": jnp.full(robot.n, 0.05),
                   "friction_viscous": jnp.full(robot.n, 0.01)}  # fmt: skip
        if robot.d == 3:
            q = Rotation.from_rotvec([0.2, -0.1, 0.3]).as_matrix()
            changes["inertia"] = jnp.asarray(q @ np.diag([0.05, 0.06, 0.08]) @ q.T)
        robot = dataclasses.replace(robot, **changes)
        accel = jax.jit(rigid_minimal_accel)
        for _ in range(3):
            if robot.d == 3:
                quat = Rotation.from_rotvec(rng.normal(0, 0.2, 3)).as_quat()[[3, 0, 1, 2]]
                pose = np.concatenate([1.0 + rng.normal(0, 0.1, 3), quat])
            else:
                pose = np.array([1.0, 1.0, 0.0]) + rng.normal(0, 0.1, 3)
            twist = rng.normal(0, 0.5, robot.twist_size)
            tau = -rng.uniform(1.0, 3.0, robot.n)
            mine = np.asarray(accel(robot, jnp.asarray(pose), jnp.asarray(twist),
                                    jnp.asarray(tau)))  # fmt: skip
            ref = newton_euler_accel(robot, pose, twist, tau)
            assert _relative(mine, ref) < 1e-8  # achieved 2e-15


# --------------------------------------------------------------------------------- bad input


def test_simulate_refuses_bad_rotations(tmp_path, capsys):
    log = tmp_path / "L.csv"
    base = ["simulate", "--log", str(log)]
    cases = [
        (["--robot", "paper", "--rotate", "0", "0", "1", "15"], "point-mass end-effector"),
        (["--robot", "spatial_8cable_rigid", "--rotate", "0", "0", "15"], "AX AY AZ DEG"),
        (["--robot", "spatial_8cable_rigid", "--rotate", "0", "0", "0", "15"], "non-zero axis"),
        (["--robot", "spatial_8cable_rigid", "--rotate", "0", "0", "1", "nan"], "AX AY AZ DEG"),
        (["--robot", "planar_4cable_bar", "--rotate", "0", "0", "1", "15"], "DEG (an angle"),
        (["--robot", "planar_4cable_bar", "--to", "1", "1", "1"], "--to: expected 2"),
    ]
    for extra, needle in cases:
        assert main(base + extra) == 2, extra
        err = capsys.readouterr().err
        assert needle in err and "--" in err, (extra, err)
        assert not log.exists()


def test_platform_sensor_keys_are_validated():
    """``orientation_sd``, ``angle_sd`` and ``gyro_sd`` belong to platforms of their kind, with
    one value or one per axis; else the file's key is named."""
    import importlib.resources

    import tomllib

    text = (importlib.resources.files("jaxcdpr.robots") / "planar_4cable_bar.toml").read_text()
    planar = tomllib.loads(text)
    noise = load_sensor_noise("planar_4cable_bar")
    assert noise.angle_sd == (2e-3,) and noise.gyro_sd == (5e-3,) and noise.orientation_sd is None
    spatial = load_sensor_noise("spatial_8cable_rigid")
    assert spatial.orientation_sd == (2e-3,) * 3 and spatial.gyro_sd == (5e-3,) * 3
    point = tomllib.loads(
        (importlib.resources.files("jaxcdpr.robots") / "paper_cspr.toml").read_text()
    )
    bad = [
        (planar, {"orientation_sd": 1e-3}, "sensors.orientation_sd"),
        (planar, {"gyro_sd": [1e-3, 1e-3]}, "sensors.gyro_sd"),
        (point, {"gyro_sd": 1e-3}, "sensors.gyro_sd"),
        (point, {"angle_sd": 1e-3}, "sensors.angle_sd"),
    ]
    from jaxcdpr.robot_files import sensor_noise_from_dict

    for data, sensors, key in bad:
        data = {**data, "sensors": sensors}
        with pytest.raises(RobotFileError, match=key.replace(".", r"\.")):
            robot_from_dict(data, "R.toml")
        with pytest.raises(RobotFileError, match=key.replace(".", r"\.")):
            sensor_noise_from_dict(data, "R.toml")


@pytest.mark.slow
def test_platform_integration_converges_at_fourth_order():
    """RK4 with the quaternion renormalised: halving the substep divides the error by ~16
    (open loop, 0.3 s of the planned motion; the reference is 40 substeps)."""
    from jaxcdpr.simulation import Controller, simulate

    robot = load_robot("spatial_8cable_rigid")
    plan = plan_motion(robot, None, SPATIAL["to"], 0.3, DT, axis=SPATIAL["rotate"][:3],
                       angle=math.radians(SPATIAL["rotate"][3]))  # fmt: skip
    run = jax.jit(simulate, static_argnames=("dt", "substeps"))
    off = Controller(enabled=False)
    poses = {s: np.asarray(run(robot, plan, dt=DT, substeps=s, controller=off).q[:, :7])
             for s in (1, 2, 40)}  # fmt: skip
    err = {s: np.abs(poses[s] - poses[40]).max() for s in (1, 2)}
    assert 10 < err[1] / err[2] < 22, err  # achieved 15.8 (errors 3.1e-8 and 1.9e-9 m)
    assert err[1] < 6e-8  # 3.1e-8 since the planned motions changed (2.8e-9 when written)
