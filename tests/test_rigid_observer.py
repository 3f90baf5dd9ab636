"""EKF-P and EKF-UK on a rigid platform (issue 24): the error-state filter of
:mod:`jaxcdpr.rigid_observer`.

The references are independent of the filter: the motion is simulated here in minimal
coordinates (:func:`jaxcdpr.platforms.rigid_minimal_accel`, RK4 with the exponential map, torques
from a tension distribution and a PD on the winch angles); the forward-kinematics baseline is
written here (Gauss-Newton poses from the quantized lengths, differentiated, low-passed at 15 Hz);
the update is checked against a textbook Kalman update in NumPy and the tangent Jacobian against
central differences of the retraction.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr as cd
from jaxcdpr import platforms as pf
from jaxcdpr import rigid_observer as ro
from jaxcdpr import rotations as rot
from jaxcdpr.encoders import encoder_quantize
from jaxcdpr.options import options_for, unmodelled_acceleration
from jaxcdpr.robot_files import robot_from_dict

DT = 1e-3


def _frame8():
    """An 8-cable crossed frame (2 m cube) with a 0.3 x 0.3 x 0.2 m box platform of 5 kg."""
    half = np.array([0.15, 0.15, 0.1])
    cables = []
    for z in (2.0, 0.0):
        for x, y in ((0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0)):
            sx, sy = np.sign(x - 1.0), np.sign(y - 1.0)
            side = [sx, -sy, 1.0] if z > 1 else [-sx, sy, -1.0]
            cables.append({"exit_point": [x, y, z], "winch_radius": 0.04, "motor_inertia": 2e-4,
                           "attachment": (half * side).tolist()})  # fmt: skip
    m, (a, b, c) = 5.0, 2 * half
    inertia = [m * (b * b + c * c) / 12, m * (a * a + c * c) / 12, m * (a * a + b * b) / 12]
    data = {"name": "frame8", "mass": m, "home": [1.0, 1.0, 1.0], "cables": cables,
            "platform": {"inertia": inertia}}  # fmt: skip
    return robot_from_dict(data)


def _bar4():
    """A planar 4-cable bar: 2 m x 2 m frame, a 0.4 m bar of 2 kg."""
    cables = [
        {"exit_point": [x, y], "winch_radius": 0.03, "motor_inertia": 1e-4, "attachment": [bx, 0.0]}
        for x, y, bx in ((0.0, 2.0, -0.2), (2.0, 2.0, 0.2), (2.0, 0.0, 0.2), (0.0, 0.0, -0.2))
    ]
    data = {"name": "bar4", "mass": 2.0, "home": [1.0, 1.0], "cables": cables,
            "platform": {"inertia": 2.0 * 0.4**2 / 12}}  # fmt: skip
    return robot_from_dict(data)


def _reference(robot, t):
    """A smooth pose reference that starts at rest: ``1 - cos`` in position and orientation."""
    s = 1.0 - jnp.cos(2.0 * jnp.pi * t)
    home = pf.rest_pose(robot)
    d = robot.d
    p = home[:d] + 0.05 * s * jnp.asarray([1.0, 0.6, 0.4][:d])
    if d == 3:
        turn = rot.quat_from_rotvec(0.1 * s * jnp.asarray([0.3, -0.5, 1.0]))
        return jnp.concatenate([p, rot.quat_multiply(turn, home[3:7])])
    return jnp.concatenate([p, home[2:] + 0.1 * s])


def _holding_tensions(robot, pose, t_ref=40.0):
    """Tensions that balance the weight at ``pose``, nearest to ``t_ref`` in the null space."""
    a = pf.wrench_matrix(robot, pose)
    w = -jnp.concatenate([robot.mass * robot.gravity, jnp.zeros(robot.twist_size - robot.d)])
    pinv = jnp.linalg.pinv(a)
    tp = pinv @ w
    return tp + (jnp.eye(robot.n) - pinv @ a) @ (t_ref - tp)


def _simulate(robot, steps, dt=DT, substeps=4, kp=20.0, kd=0.5):
    """The real system: ``(poses (T, k), twists (T, t), taus (T, n))``, torques held over each
    sample (feed-forward holding tensions at the reference plus a PD on the winch angles)."""
    r = robot.winch_radius

    def law(k, pose, twist):
        t = k * dt
        ref, ahead = _reference(robot, t), _reference(robot, t + 1e-5)
        th_r = pf.pose_inverse_kinematics(robot, ref)
        thd_r = (pf.pose_inverse_kinematics(robot, ahead) - th_r) / 1e-5
        th = pf.pose_inverse_kinematics(robot, pose)
        thd = pf.rigid_winch_speeds(robot, pose, twist)
        return -r * _holding_tensions(robot, ref) + kp * (th_r - th) + kd * (thd_r - thd)

    h = dt / substeps
    stages = (jnp.asarray([0.0, 0.5, 0.5, 1.0]), jnp.asarray([1.0, 2.0, 2.0, 1.0]) / 6.0)

    def rk4(state, tau):
        # classic RK4 on (pose' = twist, twist' = a), the pose moved by the exponential map;
        # the four stages as a scan (one copy of the dynamics in the program)
        pose, twist = state

        def stage(carry, cw):
            v_prev, k_prev, sum_v, sum_k = carry
            c, w = cw
            v = twist + c * h * k_prev
            k = pf.rigid_minimal_accel(robot, pf.integrate_pose(robot, pose, v_prev, c * h), v, tau)
            return (v, k, sum_v + w * v, sum_k + w * k), None

        zero = jnp.zeros_like(twist)
        (_, _, sum_v, sum_k), _ = jax.lax.scan(stage, (twist, zero, zero, zero), stages)
        return (pf.integrate_pose(robot, pose, sum_v, h), twist + h * sum_k), None

    def body(state, k):
        tau = law(k, *state)
        new, _ = jax.lax.scan(lambda s, _: rk4(s, tau), state, None, length=substeps)
        return new, (*state, tau)

    start = (pf.rest_pose(robot), jnp.zeros((robot.twist_size,)))
    _, out = jax.lax.scan(body, start, jnp.arange(steps))
    return out


def _fk_baseline(robot, thetas, dt=DT, cutoff=15.0):
    """Forward kinematics: poses by Gauss-Newton from the quantized angles, twists by backward
    differences (position; rotation vector of ``q_k q_{k-1}^*``) low-passed at 15 Hz
    (first order, exact ZOH coefficient)."""
    guess = pf.rest_pose(robot)
    poses = jax.vmap(lambda th: pf.pose_forward_kinematics(robot, th, guess).pose)(thetas)
    poses = np.asarray(poses)
    d = robot.d
    raw = np.zeros((len(poses), robot.twist_size))
    raw[1:, :d] = np.diff(poses[:, :d], axis=0) / dt
    if d == 3:
        turn = jax.vmap(lambda a, b: rot.orientation_error(a, b))(poses[1:, 3:], poses[:-1, 3:])
        raw[1:, 3:] = np.asarray(turn) / dt
    else:
        raw[1:, 2:] = np.diff(poses[:, 2:], axis=0) / dt
    beta = 1.0 - np.exp(-2.0 * np.pi * cutoff * dt)
    out = np.zeros_like(raw)
    for k in range(1, len(raw)):
        out[k] = out[k - 1] + beta * (raw[k] - out[k - 1])
    return poses, out


_RUNS = {}


def _run(robot_name, observer, steps):
    """One simulated run and the observer on it (cached): a dict of arrays."""
    key = (robot_name, observer, steps)
    if key in _RUNS:
        return _RUNS[key]
    robot = _frame8() if robot_name == "frame8" else _bar4()
    poses, twists, taus = _jit_sim(robot, steps)
    ik = jax.vmap(lambda p: pf.pose_inverse_kinematics(robot, p))
    thetas = encoder_quantize(robot, ik(poses))
    opts = options_for(observer)
    params = cd.default_params(robot, opts, DT)
    start = pf.pose_forward_kinematics(robot, thetas[0], pf.rest_pose(robot)).pose
    state = cd.filter_init(robot, opts, params, ro.rigid_state(robot, start))
    _, run = _jit_run(robot, opts, params, state, thetas, taus)
    truth = jax.vmap(lambda p, w: ro.rigid_state(robot, p, w))(poses, twists)
    out = dict(robot=robot, opts=opts, params=params, poses=poses, twists=twists, taus=taus,
               thetas=thetas, run=run, truth=truth, state=state)  # fmt: skip
    _RUNS[key] = out
    return out


_jit_sim = jax.jit(_simulate, static_argnums=(1,))


_jit_run = jax.jit(
    lambda robot, opts, params, state, thetas, taus: cd.filter_run(
        robot, opts, params, state, thetas, taus, covariances=True
    ),
    static_argnums=(1,),
)


def _errors(out):
    """RMS errors of the filter and of the FK baseline: velocity (m/s), angular velocity
    (rad/s), position (m), orientation (rad)."""
    robot, run = out["robot"], out["run"]
    d, nv, k = robot.d, robot.num_velocities, robot.pose_size
    twist = run.means[:, : robot.twist_size]
    pose = run.means[:, nv : nv + k]
    fk_pose, fk_twist = _fk_baseline(robot, out["thetas"])

    def rms(e):
        return float(np.sqrt(np.mean(np.square(e))))

    def pose_rms(est):
        e = jax.vmap(lambda a, b: pf.pose_error(robot, a, b))(out["poses"], est)
        return rms(e[:, :d]), rms(e[:, d:])

    true = out["twists"]
    filt = (rms(twist[:, :d] - true[:, :d]), rms(twist[:, d:] - true[:, d:]), *pose_rms(pose))
    base = (rms(fk_twist[:, :d] - true[:, :d]), rms(fk_twist[:, d:] - true[:, d:]),
            *pose_rms(jnp.asarray(fk_pose)))  # fmt: skip
    return filt, base


def _nees(out):
    """Mean NEES per dimension of the filtered pose and twist against the simulated truth, on
    their marginal covariance (the tangent entries ``[twist; dp; dphi]``). The whole redundant
    state is not used: its covariance is nearly singular across the cable constraints, which
    the truth meets exactly and the estimate to the penalty's tolerance."""
    robot, run = out["robot"], out["run"]
    t, nv = robot.twist_size, robot.num_velocities
    idx = np.r_[0:t, nv : nv + t]
    e = jax.vmap(lambda a, b: ro.state_difference(robot, a, b))(out["truth"], run.means)[:, idx]
    cov = run.covariances[:, idx][:, :, idx]
    nees = jnp.einsum("ti,tij,tj->t", e, jnp.linalg.inv(cov), e)
    return float(jnp.mean(nees)) / len(idx)


def _quat_norm_error(out):
    nv = out["robot"].num_velocities
    quat = np.asarray(out["run"].means[:, nv + 3 : nv + 7])
    return float(np.max(np.abs(np.linalg.norm(quat, axis=-1) - 1.0)))


@pytest.mark.slow
def test_spatial_unit_quaternion_bounded_and_better_than_fk():
    """8-cable crossed frame, EKF-P, 0.4 s: a unit quaternion after every update, velocity and
    angular velocity 5x better than filtered forward kinematics, orientation no worse, NEES of
    the pose and twist of order one (the unstable rotation held)."""
    out = _run("frame8", "EKF-P", 400)
    assert _quat_norm_error(out) < 1e-12  # achieved 2.2e-16
    (v, w, p, o), (v_fk, w_fk, p_fk, o_fk) = _errors(out)
    assert v < 0.2 * v_fk  # achieved 0.096 (0.10 with the point mass's P0 on the pose)
    assert w < 0.2 * w_fk  # achieved 0.085 (0.10)
    assert o < 1.0 * o_fk  # achieved 0.31 (0.49)
    assert 0.1 < _nees(out) < 3.0  # achieved 0.46


@pytest.mark.slow  # CI time (13 s): the update, step = run and vmap checks stay by default
def test_planar_bar_better_than_fk():
    """Planar 4-cable bar, EKF-UK, 0.4 s: velocities better than filtered forward kinematics,
    NEES of order one."""
    out = _run("bar4", "EKF-UK", 400)
    (v, w, p, o), (v_fk, w_fk, p_fk, o_fk) = _errors(out)
    assert v < 0.2 * v_fk  # achieved 0.074
    assert w < 0.4 * w_fk  # achieved 0.16 (the first 0.2 s included; 0.28 with the old P0)
    assert o < 1.0 * o_fk  # achieved 0.33 (0.81 with the point mass's P0 on the pose)
    assert 0.1 < _nees(out) < 3.0  # achieved 0.33


def _quat(v):
    """Unit quaternion of a rotation vector, written here in NumPy (scalar first)."""
    a = np.linalg.norm(v)
    axis = v / a if a > 0 else np.zeros(3)
    return np.concatenate([[np.cos(a / 2)], np.sin(a / 2) * axis])


def _hamilton(a, b):
    w1, v1, w2, v2 = a[0], a[1:], b[0], b[1:]
    return np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])


def _expected_mean(x, delta, nv):
    """``x (+) delta`` written here: velocities, position, angles add; ``exp(dphi) (x) q``."""
    expected = x.copy()
    expected[: nv + 3] += delta[: nv + 3]
    expected[nv + 3 : nv + 7] = _hamilton(_quat(delta[nv + 3 : nv + 6]), x[nv + 3 : nv + 7])
    expected[nv + 7 :] += delta[nv + 6 :]
    return expected


def _dwell_noise(robot, R, thetad):
    """``R`` with each encoder's variance times the samples its reading keeps its error,
    written here: ``N = Delta / (|thetad| dt)``, between 1 and ``sqrt(2 r Delta / sigma_a) /
    dt``."""
    quantum = 2.0 * np.pi / np.asarray(robot.counts_per_rev)
    sigma_a = float(unmodelled_acceleration(robot, DT))
    longest = np.sqrt(2.0 * np.asarray(robot.winch_radius) * quantum / sigma_a) / DT
    n = np.clip(quantum / (np.abs(thetad) * DT), 1.0, longest)
    return R * np.sqrt(np.outer(n, n))


@pytest.mark.parametrize("quantization", ["white", "dwell"])
def test_update_equals_textbook_kalman_update_and_exponential_retraction(quantization):
    """The error-state update against a textbook Kalman update written in NumPy (``K = P H^T
    (H P H^T + R)^-1`` with ``H`` the selection of the angles in the tangent space, Joseph
    covariance) and the mean moved by ``exp(dphi) (x) q``, on the spatial frame with a full,
    correlated prior and one encoder missing; ``"dwell"``: ``R`` scaled by the readings'
    dwell at the prior's winch speeds (:func:`_dwell_noise`)."""
    robot = _frame8()
    opts = options_for("EKF-P", quantization=quantization)
    params = cd.default_params(robot, opts, DT)
    rng = np.random.default_rng(3)
    pose = pf.rest_pose(robot).at[3:7].set(jnp.asarray(_quat(np.array([0.1, -0.2, 0.3]))))
    x = np.asarray(ro.rigid_state(robot, pose, jnp.asarray(rng.normal(size=6) * 0.1)))
    nt = ro.tangent_size(robot)
    a = rng.normal(size=(nt, nt)) * 1e-3
    P = a @ a.T + np.diag(np.asarray(jnp.diagonal(params.P0)))
    nv, k = robot.num_velocities, robot.pose_size
    theta = x[nv + k :] + rng.normal(size=8) * 2e-3
    theta[5] = np.nan
    update = jax.jit(lambda *a: ro.rigid_update(robot, opts, params, *a))
    mean, up = update(jnp.asarray(x), jnp.asarray(P), jnp.asarray(theta))
    seen = [i for i in range(8) if i != 5]
    H = np.zeros((7, nt))
    H[np.arange(7), nv + robot.twist_size + np.asarray(seen)] = 1.0
    R = np.asarray(params.R)
    if quantization == "dwell":
        R = _dwell_noise(robot, R, x[robot.twist_size : nv])
    R = R[np.ix_(seen, seen)]
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    delta = K @ (theta[seen] - x[nv + k :][seen])
    eye_kh = np.eye(nt) - K @ H
    P_ref = eye_kh @ P @ eye_kh.T + K @ R @ K.T
    scale = np.max(np.abs(P_ref))
    assert np.max(np.abs(np.asarray(up.covariance) - P_ref)) < 1e-12 * scale  # achieved 3e-16
    assert np.max(np.abs(np.asarray(up.mean) - delta)) < 1e-12 * np.max(np.abs(delta))  # 1e-16
    expected = _expected_mean(x, delta, nv)
    np.testing.assert_allclose(np.asarray(mean), expected, rtol=1e-12, atol=1e-14)  # achieved 0
    assert abs(np.linalg.norm(np.asarray(mean)[nv + 3 : nv + 7]) - 1.0) < 1e-15


@pytest.mark.slow
def test_tangent_jacobian_matches_central_differences_of_the_retraction():
    """``F = d (f(x (+) delta) (-) f(x)) / d delta`` (jacfwd) against central differences of
    the prediction through the retraction, on the spatial frame turning."""
    robot = _frame8()
    opts = options_for("EKF-UK")
    params = cd.default_params(robot, opts, DT)
    pose = pf.rest_pose(robot).at[3:7].set(jnp.asarray(_quat(np.array([0.2, 0.1, -0.3]))))
    x = ro.rigid_state(robot, pose, jnp.asarray([0.1, -0.2, 0.05, 0.5, -0.3, 0.8]))
    tau = -robot.winch_radius * _holding_tensions(robot, pose)
    mean, F, _ = jax.jit(lambda x: ro.rigid_transition(robot, opts, params, x, tau))(x)
    nt = ro.tangent_size(robot)
    h = 1e-6

    @jax.jit
    @jax.vmap
    def moved(delta):
        nxt = ro._predict(robot, opts, params, ro.retract(robot, x, delta), tau)[0]
        return ro.state_difference(robot, nxt, mean)

    eye = np.eye(nt)
    fd = (moved(jnp.asarray(h * eye)) - moved(jnp.asarray(-h * eye))).T / (2 * h)
    scale = np.max(np.abs(np.asarray(F)), axis=1, keepdims=True)
    assert np.max(np.abs(np.asarray(F) - np.asarray(fd)) / scale) < 1e-8  # achieved 2.7e-10


def test_step_equals_run_and_no_recompile():
    """Stepping :func:`jaxcdpr.filter_step` equals the scan of :func:`jaxcdpr.filter_run`, to
    rounding; a run with other parameters reuses the compiled program (planar bar)."""
    out = _run("bar4", "EKF-UK", 400)
    robot, opts, params = out["robot"], out["opts"], out["params"]
    step = jax.jit(lambda s, th, ta: cd.filter_step(robot, opts, params, s, th, ta))
    state, means = out["state"], []
    for k in range(60):
        state, est = step(state, out["thetas"][k], out["taus"][k])
        means.append(est.mean)
    ref = out["run"].means[:60]
    err = np.max(np.abs(np.asarray(means) - ref) / (np.abs(ref) + 1e-3))
    assert err < 1e-10  # achieved 4e-16
    size = _jit_run._cache_size()
    other = dataclasses.replace(params, Q=params.Q * 2.0)
    _jit_run(robot, opts, other, out["state"], out["thetas"], out["taus"])
    assert _jit_run._cache_size() == size


def test_vmap_over_params_matches_single_runs():
    """``vmap`` over the process noise scale equals the runs one by one (planar bar)."""
    out = _run("bar4", "EKF-UK", 400)
    robot, opts, params = out["robot"], out["opts"], out["params"]
    args = (out["state"], out["thetas"], out["taus"])

    def one(scale):
        p = dataclasses.replace(params, Q=params.Q * scale)
        return cd.filter_run(robot, opts, p, *args)[1].means

    batch = jax.jit(jax.vmap(one))(jnp.asarray([1.0, 4.0]))
    other = dataclasses.replace(params, Q=params.Q * 4.0)
    refs = (out["run"].means, _jit_run(robot, opts, other, *args)[1].means)
    pairs = zip(batch, refs, strict=True)
    err = max(np.max(np.abs(np.asarray(b - r)) / (np.abs(r) + 1e-3)) for b, r in pairs)
    assert err < 1e-10  # achieved 3e-14


@pytest.mark.slow
def test_grad_matches_central_differences():
    """``grad`` of a velocity loss over a short run with respect to the process-noise scale and
    the Baumgarte gain is finite and matches central differences (planar bar)."""
    out = _run("bar4", "EKF-UK", 400)
    robot, opts, params = out["robot"], out["opts"], out["params"]
    steps = 30
    true = out["twists"][:steps]

    @jax.jit
    def loss(z):
        form = params.formulation._replace(chi=params.formulation.chi * jnp.exp(z[1]))
        p = dataclasses.replace(params, Q=params.Q * jnp.exp(z[0]), formulation=form)
        run = cd.filter_run(
            robot, opts, p, out["state"], out["thetas"][:steps], out["taus"][:steps]
        )
        return jnp.mean((run[1].means[:, : robot.twist_size] - true) ** 2) * 1e6

    z = jnp.asarray([0.3, -0.2])
    g = np.asarray(jax.jit(jax.grad(loss))(z))
    h = 1e-5
    fd = np.asarray([(loss(z + h * e) - loss(z - h * e)) / (2 * h) for e in jnp.eye(2)])
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g, fd, rtol=1e-6)  # achieved 1.3e-8


def _float32(tree):
    return jax.tree.map(
        lambda a: (
            a.astype(jnp.float32) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a
        ),
        tree,
    )


def test_float32_run_close_to_float64():
    """The planar bar's observer in float32: finite, and its velocity error within 20 % of the
    float64 one's."""
    out = _run("bar4", "EKF-UK", 400)
    robot, opts = _float32(out["robot"]), out["opts"]
    params, state = _float32(out["params"]), _float32(out["state"])
    run = _jit_run(robot, opts, params, state, _float32(out["thetas"]), _float32(out["taus"]))[1]
    assert run.means.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(run.means)))
    t = robot.twist_size
    e32 = np.sqrt(np.mean((np.asarray(run.means[:, :t], float) - out["twists"]) ** 2))
    e64 = np.sqrt(np.mean((np.asarray(out["run"].means[:, :t]) - out["twists"]) ** 2))
    assert e32 < 1.05 * e64  # achieved 1.0


@pytest.mark.slow
def test_spatial_two_seconds_bounded_ekf_uk():
    """The crossed frame over 2 s with EKF-UK (unstable in rotation under the logged torques):
    bounded, unit quaternion, velocities 5x better than forward kinematics, NEES of order one."""
    out = _run("frame8", "EKF-UK", 2000)
    assert bool(jnp.all(jnp.isfinite(out["run"].means)))
    assert _quat_norm_error(out) < 1e-12  # achieved 2.2e-16
    (v, w, p, o), (v_fk, w_fk, p_fk, o_fk) = _errors(out)
    assert v < 0.2 * v_fk  # achieved 0.095
    assert w < 0.2 * w_fk  # achieved 0.089
    assert o < o_fk  # achieved 0.34
    assert 0.1 < _nees(out) < 3.0  # achieved 0.59


@pytest.mark.slow
def test_spatial_float32_unit_quaternion():
    """The crossed frame in float32: finite, the quaternion unit to float32 rounding, the
    velocity error within 20 % of the float64 one's."""
    out = _run("frame8", "EKF-P", 400)
    robot, opts = _float32(out["robot"]), out["opts"]
    params, state = _float32(out["params"]), _float32(out["state"])
    run = _jit_run(robot, opts, params, state, _float32(out["thetas"]), _float32(out["taus"]))[1]
    assert bool(jnp.all(jnp.isfinite(run.means)))
    nv = robot.num_velocities
    norm = np.linalg.norm(np.asarray(run.means[:, nv + 3 : nv + 7], float), axis=-1)
    assert np.max(np.abs(norm - 1.0)) < 1e-6  # achieved
    t = robot.twist_size
    e32 = np.sqrt(np.mean((np.asarray(run.means[:, :t], float) - out["twists"]) ** 2))
    e64 = np.sqrt(np.mean((np.asarray(out["run"].means[:, :t]) - out["twists"]) ** 2))
    assert e32 < 1.2 * e64  # achieved


@pytest.mark.parametrize("make", [_frame8, _bar4])
def test_initial_pose_covariance_is_least_squares_forward_kinematics(make):
    """P0's pose block is the covariance of least-squares forward kinematics from quantized
    lengths, ``(J^T W J)^-1``, with ``J`` the lengths' Jacobian on the pose tangent taken here
    by ``jax.jacfwd`` of the inverse kinematics through the retraction (NumPy inverse)."""
    robot = make()
    x0 = ro.rigid_state(robot, pf.rest_pose(robot))
    nv, t = robot.num_velocities, robot.twist_size

    def lengths(dpose):
        delta = jnp.zeros((ro.tangent_size(robot),)).at[nv : nv + t].set(dpose)
        pose = ro.retract(robot, x0, delta)[nv : nv + robot.pose_size]
        return robot.l0 + robot.winch_radius * pf.pose_inverse_kinematics(robot, pose)

    J = np.asarray(jax.jit(jax.jacfwd(lengths))(jnp.zeros((t,))))  # compiled once (CI time)
    sigma_l = np.asarray(robot.winch_radius) * 2 * np.pi / np.asarray(robot.counts_per_rev)
    ref = np.linalg.inv(J.T @ np.diag(12.0 / sigma_l**2) @ J)
    P0 = np.asarray(ro.rigid_initial_covariance(robot))
    block = P0[nv : nv + t, nv : nv + t]
    np.testing.assert_allclose(block, ref, rtol=1e-9, atol=1e-20)  # achieved 8e-16 relative
    assert np.all(P0[:nv, nv : nv + t] == 0) and np.all(P0[nv + t :, nv : nv + t] == 0)
