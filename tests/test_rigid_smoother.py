"""The smoothers on a rigid platform (issue 24): :mod:`jaxcdpr.rigid_smoothing`, through
:func:`jaxcdpr.smoother_run`, :func:`jaxcdpr.log_smoothing.smooth_log` and ``jaxcdpr estimate
--smooth / --lag``.

The references are independent of the library's smoother: a textbook Rauch-Tung-Striebel pass
written here in NumPy (``np.linalg.solve``) on the filter's own stored moments, with the
quaternion's exponential and logarithm written here too (the manifold RTS of the issue); a
linear-Gaussian model filtered here in NumPy; and the simulator's truth
(:func:`jaxcdpr.simulation.simulate`, Newton-Euler on the pose, RK4) for the errors.
"""

from __future__ import annotations

import functools
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr as cd
from jaxcdpr import platforms as pf
from jaxcdpr import rigid_observer as ro
from jaxcdpr.cli import main
from jaxcdpr.log_writers import write_log
from jaxcdpr.logs import estimate_columns, read_pose_truth
from jaxcdpr.motion import distribute_tensions, plan_motion, platform_wrench
from jaxcdpr.options import options_for
from jaxcdpr.rigid_smoothing import (
    rigid_fixed_lag_backward,
    rigid_forward_pass,
    rigid_rts_backward,
    rigid_smoothed_tensions,
)
from jaxcdpr.robot_files import load_robot
from jaxcdpr.simulation import simulate

PLANAR, SPATIAL = "planar_4cable_bar", "spatial_8cable_rigid"
DT = 2e-3

_simulate = jax.jit(simulate, static_argnames=("dt",))


# --- NumPy references -------------------------------------------------------------------------


def _quat(v):
    """``exp(v)``: the unit quaternion of a rotation vector (scalar first)."""
    a = np.linalg.norm(v)
    axis = v / a if a > 0 else np.zeros(3)
    return np.concatenate([[np.cos(a / 2)], np.sin(a / 2) * axis])


def _hamilton(a, b):
    w1, v1, w2, v2 = a[0], a[1:], b[0], b[1:]
    return np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])


def _rotvec(q):
    """``log(q)``, the rotation vector of the shortest rotation."""
    q = -q if q[0] < 0 else q
    s = np.linalg.norm(q[1:])
    return np.zeros(3) if s == 0 else 2.0 * np.arctan2(s, q[0]) * q[1:] / s


def _plus(robot, x, delta):
    """``x (+) delta``: everything adds, the quaternion turns to ``exp(dphi) (x) q``."""
    if robot.d == 2:
        return x + delta
    nv = robot.num_velocities
    rest = x[nv + 7 :] + delta[nv + 6 :]
    out = np.concatenate([x[: nv + 3] + delta[: nv + 3], np.zeros(4), rest])
    q = _hamilton(_quat(delta[nv + 3 : nv + 6]), x[nv + 3 : nv + 7])
    out[nv + 3 : nv + 7] = q / np.linalg.norm(q)
    return out


def _minus(robot, x, y):
    """``x (-) y``: differences, and the rotation vector of ``q_x (x) q_y^*`` (world frame)."""
    if robot.d == 2:
        return x - y
    nv = robot.num_velocities
    conj = y[nv + 3 : nv + 7] * np.array([1.0, -1.0, -1.0, -1.0])
    turn = _rotvec(_hamilton(x[nv + 3 : nv + 7], conj))
    return np.concatenate([x[: nv + 3] - y[: nv + 3], turn, x[nv + 7 :] - y[nv + 7 :]])


def _textbook_rts(robot, xf, pf_, xp, pp, F, end=None, start=0):
    """The manifold RTS of the issue, backwards from the filtered moments of row ``end``
    (default the last) down to row ``start``: ``G = P_f F^T P_p^-1`` (a solve),
    ``x_s = x_f (+) G (x_s' (-) x_p)``, ``P_s = P_f + G (P_s' - P_p) G^T``. On a planar
    platform (or ``robot=None``) the textbook Euclidean RTS."""
    end = len(xf) - 1 if end is None else end
    plus = (lambda x, d: x + d) if robot is None else functools.partial(_plus, robot)
    minus = (lambda x, y: x - y) if robot is None else functools.partial(_minus, robot)
    xs, ps = {end: xf[end]}, {end: pf_[end]}
    for k in range(end - 1, start - 1, -1):
        G = np.linalg.solve(pp[k], F[k] @ pf_[k]).T
        xs[k] = plus(xf[k], G @ minus(xs[k + 1], xp[k]))
        ps[k] = pf_[k] + G @ (ps[k + 1] - pp[k]) @ G.T
    return np.array([xs[k] for k in range(start, end + 1)]), np.array(
        [ps[k] for k in range(start, end + 1)]
    )


# --- a simulated log and its smoothed estimates -----------------------------------------------


def _truth(name, duration, rows):
    """The shipped robot moving and turning (``plan_motion``, 8 degrees), simulated at ``DT``:
    ``(robot, thetas, taus, poses, twists)`` of the first ``rows`` samples."""
    robot = load_robot(name)
    home = np.asarray(robot.home)
    if robot.d == 3:
        plan = plan_motion(robot, pf.rest_pose(robot), home + [0.05, -0.02, 0.04], duration, DT,
                           axis=(1.0, 1.0, 2.0), angle=math.radians(8.0))  # fmt: skip
    else:
        plan = plan_motion(robot, pf.rest_pose(robot), home + [0.05, -0.02], duration, DT,
                           angle=math.radians(8.0))  # fmt: skip
    truth = _simulate(robot, plan, dt=DT)
    k, t = robot.pose_size, robot.twist_size
    thetas, taus = np.asarray(truth.theta_measured)[:rows], np.asarray(truth.tau)[:rows]
    return robot, thetas, taus, np.asarray(truth.q)[:rows, :k], np.asarray(truth.qd)[:rows, :t]


@functools.partial(jax.jit, static_argnames=("opts", "lags"))
def _smooth_all(robot, opts, params, state, thetas, taus, lags):
    # the forward pass, the fixed-interval smoother (with covariances) and fixed lags, in one
    # program (jaxcdpr.smoother_run's dispatch: the slow tests)
    _, run, lin = rigid_forward_pass(robot, opts, params, state, thetas, taus)
    rts = rigid_rts_backward(robot, *lin, covariances=True)
    lagged = tuple(rigid_fixed_lag_backward(robot, *lin, lag) for lag in lags)
    return run, lin, rts, lagged


@jax.jit
def _start(robot, theta):
    # the pose forward kinematics of the first reading (compiled: eagerly it takes seconds)
    return pf.pose_forward_kinematics(robot, theta, pf.rest_pose(robot)).pose


_CASES = {}


def _case(name, duration, rows, lags):
    """The filter and the smoothers on a simulated log (cached), NumPy arrays."""
    key = (name, duration, rows, lags)
    if key not in _CASES:
        robot, thetas, taus, poses, twists = _truth(name, duration, rows)
        opts = options_for("EKF-P")
        params = cd.default_params(robot, opts, DT)
        x0 = ro.rigid_state(robot, _start(robot, jnp.asarray(thetas[0])))
        state = cd.filter_init(robot, opts, params, x0)
        out = _smooth_all(robot, opts, params, state, thetas, taus, lags)
        run, lin, rts, lagged = jax.tree.map(np.asarray, out)
        _CASES[key] = dict(robot=robot, opts=opts, params=params, state=state, thetas=thetas,
                           taus=taus, run=run, lin=lin, rts=rts, lagged=lagged, poses=poses,
                           twists=twists)  # fmt: skip
    return _CASES[key]


def _planar():
    return _case(PLANAR, 0.3, 120, (6, 200))


def _errors(case, means):
    """RMS errors against the truth: position (m), orientation (rad), velocity (m/s), angular
    velocity (rad/s)."""
    robot = case["robot"]
    d, nv, k, t = robot.d, robot.num_velocities, robot.pose_size, robot.twist_size
    e = np.array([np.asarray(pf.pose_error(robot, a, b))
                  for a, b in zip(case["poses"], means[:, nv : nv + k], strict=True)])  # fmt: skip
    w = means[:, :t] - case["twists"]

    def rms(a):
        return float(np.sqrt(np.mean(np.square(a))))

    return np.array([rms(e[:, :d]), rms(e[:, d:]), rms(w[:, :d]), rms(w[:, d:])])


# --- the smoothers on their own ---------------------------------------------------------------


@pytest.mark.slow  # ~10 s CPU: the simulation, the rigid filter's and the smoothers' programs
def test_planar_rts_equals_the_textbook_rts_on_the_filters_moments():
    """Planar 4-cable bar (the tangent space is the state), 120 rows: the stored predictions
    are the filter's (``P_p = F P_f F^T + Q`` in NumPy); the smoother equals a textbook RTS
    run here on those moments; the smoothed variances are below the filtered ones, equal at
    the last row; positive tensions at the smoothed states."""
    case = _planar()
    xf, pf_, xp, pp, F = case["lin"]
    Q = np.asarray(case["params"].Q)
    np.testing.assert_allclose(pp, F @ pf_ @ np.swapaxes(F, 1, 2) + Q, rtol=1e-12,
                               atol=1e-12 * np.abs(pp).max())  # fmt: skip  # achieved 1.6e-16 rel
    np.testing.assert_allclose(xf, case["run"].means, rtol=0, atol=0)  # the same program's output
    xs, ps = _textbook_rts(None, xf, pf_, xp, pp, F)
    means, covs, _ = case["rts"]
    scale = np.abs(xs).max(axis=0) + 1e-3
    assert np.max(np.abs(means - xs) / scale) < 1e-10  # achieved 5.1e-13 (of each entry's size)
    assert np.max(np.abs(covs - ps)) < 1e-10 * np.abs(ps).max()  # achieved 5.8e-13
    variances, smoothed = np.diagonal(pf_, 0, 1, 2), np.diagonal(covs, 0, 1, 2)
    assert np.all(smoothed <= variances * (1 + 1e-9))
    np.testing.assert_allclose(smoothed[-1], variances[-1], rtol=1e-12)
    robot, opts, params = case["robot"], case["opts"], case["params"]
    tensions = np.asarray(jax.jit(rigid_smoothed_tensions, static_argnums=1)(
        robot, opts, params, jnp.asarray(means), jnp.asarray(case["taus"])))  # fmt: skip
    assert tensions.shape == (len(means), robot.n) and tensions.min() > 0


@pytest.mark.slow  # the same run as the test above
def test_planar_fixed_lag_equals_the_rts_over_each_window():
    """Planar bar: the fixed-lag smoother with ``L = 6`` equals the textbook RTS run from the
    filtered moments of row ``min(k + L, T - 1)`` down to ``k``, at every row; ``L`` past the
    log's end equals the fixed-interval smoother; both below the filtered variances."""
    case = _planar()
    lin = case["lin"]
    (m6, v6), (mbig, vbig) = case["lagged"]
    T = len(lin[0])
    means, covs, _ = case["rts"]
    scale = np.abs(means).max(axis=0) + 1e-3  # each entry's size over the run
    for k in range(T):
        xs, ps = _textbook_rts(None, *lin, end=min(k + 6, T - 1), start=k)
        assert np.max(np.abs(m6[k] - xs[0]) / scale) < 1e-10, k  # achieved 2.1e-13
        np.testing.assert_allclose(v6[k], np.diagonal(ps[0]), rtol=1e-10, atol=0)  # 5e-13
    assert np.max(np.abs(mbig - means) / scale) < 1e-10  # achieved 5.5e-13 (exact, planar)
    np.testing.assert_allclose(vbig, np.diagonal(covs, 0, 1, 2), rtol=1e-10)  # achieved 6.7e-12
    filtered = np.diagonal(lin[1], 0, 1, 2)
    assert np.all(v6 <= filtered * (1 + 1e-9)) and np.all(vbig <= v6 * (1 + 1e-9))


def _linear_model(T=25, nt=28, ny=10, seed=0):
    """A linear-Gaussian model on the spatial tangent space, filtered in NumPy, whose means
    turn about one fixed axis ``n`` only: in coordinates ``u`` whose rotation entries are
    ``(along n, two across)``, the two across never measured, decoupled in ``A``, ``Q`` and
    ``P0`` and starting at zero, so they stay exactly zero. There ``(+)`` and ``(-)`` are
    exactly linear (turns about one axis commute), and the manifold RTS must equal the
    Euclidean one at any size of the turn. Returns the stored moments in tangent coordinates
    ``z`` (``F``, ``P`` rotated into the world frame) and ``n``."""
    rng = np.random.default_rng(seed)
    rot_idx = np.arange(17, 20)  # dphi in [twist (6); thetad (8); dp (3); dphi (3); theta (8)]
    across = rot_idx[1:]
    keep = np.setdiff1d(np.arange(nt), across)

    def blocks(a_keep, a_across):
        out = np.zeros((nt, nt))
        out[np.ix_(keep, keep)] = a_keep
        out[np.ix_(across, across)] = a_across
        return out

    k = len(keep)
    A = blocks(np.eye(k) + 0.15 * rng.normal(size=(k, k)) / np.sqrt(k),
               np.eye(2) + 0.1 * rng.normal(size=(2, 2)))  # fmt: skip
    Q = np.diag(rng.uniform(0.01, 0.05, nt))
    H = np.zeros((ny, nt))
    H[:, keep] = rng.normal(size=(ny, k))
    R = np.diag(rng.uniform(0.1, 0.3, ny))
    b = rng.normal(size=(nt, nt)) * 0.1
    P = blocks(np.eye(k) * 0.2 + (b @ b.T)[np.ix_(keep, keep)], np.eye(2) * 0.2)
    u = np.zeros(nt)
    u[keep] = 0.5 * rng.normal(size=k)
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    basis = np.linalg.qr(np.column_stack([n, rng.normal(size=(3, 2))]))[0]
    basis *= np.sign(basis[:, 0] @ n)  # first column +n
    Tm = np.eye(nt)
    Tm[np.ix_(rot_idx, rot_idx)] = basis  # z = Tm u
    out = {key: [] for key in ("xf", "pf", "xp", "pp", "F")}
    for step in range(T):
        if step % 6 != 4:  # some steps predict only
            y = rng.normal(size=ny)
            K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
            u, P = u + K @ (y - H @ u), (np.eye(nt) - K @ H) @ P
        out["xf"].append(Tm @ u)
        out["pf"].append(Tm @ P @ Tm.T)
        u, P = A @ u, A @ P @ A.T + Q
        out["xp"].append(Tm @ u)
        out["pp"].append(Tm @ P @ Tm.T)
        out["F"].append(Tm @ A @ Tm.T)
    return {key: np.array(v) for key, v in out.items()}, n


def test_spatial_smoothers_equal_the_textbook_ones_on_a_linear_in_tangent_problem():
    """The 8-cable platform's state space, a linear-Gaussian model in its tangent coordinates
    ``z`` around a turned, moving state ``x0``, with rotations about one axis (turns up to
    ~1 rad; see :func:`_linear_model`): the smoothers on the means ``x0 (+) z`` equal the
    Euclidean textbook RTS and fixed-lag smoothers on ``z``, to rounding, and their
    quaternions are unit to 1e-12."""
    robot = load_robot(SPATIAL)
    m, n = _linear_model()
    nv = robot.num_velocities
    # any state will do (the model is linear in its tangent): velocities, pose, angles
    x0 = np.random.default_rng(1).normal(size=nv + robot.num_coordinates)
    x0[nv + 3 : nv + 7] = _quat(np.array([0.4, -0.3, 0.9]))
    assert np.max(np.abs(m["xf"][:, nv + 6 : nv + 9] @ n)) > 0.3  # turns of a fair size

    def lift(z):
        return np.array([_plus(robot, x0, v) for v in z])

    moments = (lift(m["xf"]), m["pf"], lift(m["xp"]), m["pp"], m["F"])
    moments = tuple(jnp.asarray(a) for a in moments)
    T = len(m["xf"])
    lags = (3, T + 5)

    @jax.jit
    def smooth(*moments):  # one program: the fixed interval and the two lags
        lagged = tuple(rigid_fixed_lag_backward(robot, *moments, lag) for lag in lags)
        return rigid_rts_backward(robot, *moments, covariances=True)[:2], lagged

    (means, covs), lagged = jax.tree.map(np.asarray, smooth(*moments))
    xs, ps = _textbook_rts(None, m["xf"], m["pf"], m["xp"], m["pp"], m["F"])
    z = np.array([_minus(robot, x, x0) for x in means])
    np.testing.assert_allclose(z, xs, rtol=0, atol=1e-12)  # achieved 3e-15
    np.testing.assert_allclose(covs, ps, rtol=0, atol=1e-12)  # achieved 1e-15
    norm = np.linalg.norm(means[:, nv + 3 : nv + 7], axis=1)
    assert np.max(np.abs(norm - 1.0)) < 1e-12  # achieved 2.2e-16
    for lag, (lm, lv) in zip(lags, lagged, strict=True):
        assert np.max(np.abs(np.linalg.norm(lm[:, nv + 3 : nv + 7], axis=1) - 1.0)) < 1e-12
        for k in range(T):
            ref, pref = _textbook_rts(None, m["xf"], m["pf"], m["xp"], m["pp"], m["F"],
                                      end=min(k + lag, T - 1), start=k)  # fmt: skip
            np.testing.assert_allclose(_minus(robot, lm[k], x0), ref[0], rtol=0,
                                       atol=1e-12)  # fmt: skip  # achieved 4e-15
            np.testing.assert_allclose(lv[k], np.diagonal(pref[0]), rtol=1e-12, atol=1e-14)


# --- on a spatial run (slow: the spatial filter's compilation) --------------------------------


@pytest.mark.slow  # ~30 s CPU: the simulation and the spatial filter's and smoothers' programs
def test_spatial_smoother_on_a_simulated_log():
    """The 8-cable platform moving 7 cm and turning 8 degrees, 150 rows at 2 ms (EKF-P, the
    robot's defaults): the smoother equals the manifold RTS written here on the filter's
    moments; unit quaternions; a lag past the end equals it to the fixed lag's second-order
    term; a short lag equals the manifold RTS over each window; and the smoothed RMS errors
    beat the filter's in position, orientation, velocity and angular velocity."""
    case = _case(SPATIAL, 0.3, 150, (10, 400))
    robot, lin = case["robot"], case["lin"]
    nv = robot.num_velocities
    means, covs, _ = case["rts"]
    xs, ps = _textbook_rts(robot, *lin)
    diff = np.array([_minus(robot, a, b) for a, b in zip(means, xs, strict=True)])
    scale = np.abs(np.array([_minus(robot, a, b) for a, b in zip(xs, lin[0], strict=True)]))
    # relative to the smoother's correction of each entry
    assert np.max(np.abs(diff) / (scale.max(axis=0) + 1e-9)) < 1e-9  # achieved 1.2e-11
    assert np.max(np.abs(covs - ps)) < 1e-10 * np.abs(ps).max()  # achieved 9e-13
    inputs = (case["state"], case["thetas"], case["taus"])
    sm = jax.jit(cd.smoother_run, static_argnums=1)(robot, case["opts"], case["params"], *inputs)
    # jaxcdpr.smoother_run hands the rigid robot to the same smoother (another program)
    assert sm.means.shape == means.shape and sm.variances.shape == (len(means), 2 * nv)
    np.testing.assert_allclose(sm.means, means, rtol=1e-9, atol=1e-10)  # achieved 2.6e-12 abs
    np.testing.assert_allclose(sm.variances, np.diagonal(covs, 0, 1, 2), rtol=1e-10)  # 5e-12
    np.testing.assert_allclose(sm.filtered.means, case["run"].means, rtol=1e-9, atol=1e-11)
    for m in (means, case["lagged"][0][0], case["lagged"][1][0], np.asarray(sm.means)):
        assert np.max(np.abs(np.linalg.norm(m[:, nv + 3 : nv + 7], axis=1) - 1.0)) < 1e-12
    (m10, v10), (mbig, vbig) = case["lagged"]
    diff = np.array([_minus(robot, a, b) for a, b in zip(mbig, means, strict=True)])
    # the chart's second-order term (module docstring): 1.1e-11 rad on dphi, 6e-10 rad/s
    # through the gains on the velocities, against corrections of 5e-4 rad and 0.15 rad/s
    assert np.max(np.abs(diff) / (scale.max(axis=0) + 1e-9)) < 1e-7  # achieved 3.3e-8
    np.testing.assert_allclose(vbig, np.diagonal(covs, 0, 1, 2), rtol=1e-10)  # achieved 4.6e-12
    T = len(means)
    for k in range(0, T, 7):
        ref, pref = _textbook_rts(robot, *lin, end=min(k + 10, T - 1), start=k)
        e = _minus(robot, m10[k], ref[0])
        assert np.max(np.abs(e) / (scale.max(axis=0) + 1e-9)) < 1e-7, k  # achieved 1.6e-8
        np.testing.assert_allclose(v10[k], np.diagonal(pref[0]), rtol=1e-10)  # achieved 9e-13
    filt, smooth = _errors(case, case["run"].means), _errors(case, means)
    # position, orientation, velocity, angular velocity: filter 47.5 um, 0.251 mrad,
    # 2.05 mm/s, 10.4 mrad/s; smoothed 40.3 um, 0.227 mrad, 1.93 mm/s, 7.2 mrad/s
    assert np.all(smooth < 0.97 * filt), (smooth, filt)  # achieved 0.85, 0.91, 0.94, 0.69
    lag = _errors(case, m10)  # L = 10 (20 ms): 37.5 um, 0.190 mrad, 1.96 mm/s, 8.3 mrad/s
    assert np.all(lag < 0.97 * filt), (lag, filt)  # achieved 0.79, 0.76, 0.95, 0.80


@pytest.mark.slow  # the same run
def test_planar_smoother_beats_the_filter_in_position_and_velocities():
    """Planar bar, 120 rows, white quantization: the smoothed position, velocity and
    angular-velocity RMS below the filter's. (Its orientation RMS is not: 0.68 against 0.18
    mrad here, 0.25 against 0.13 mrad over 0.6 s: the filter's orientation error follows the
    rotation, 0.3 % of it, and grows with 10x finer encoders, so it is the model's, not the
    quantization's; the smoother, trusting the model over a longer span, spreads it.) With
    the dwell (the default, the other cases here) on this 0.12 s start the filter's position
    is coarser (48.6 um: its readings barely leave their counts) and the smoother keeps it
    (49.4 um), velocity 1.63 / 1.64 mm/s, angular velocity 25.0 -> 11.9 mrad/s."""
    case = _planar()
    robot = case["robot"]
    opts = options_for("EKF-P", quantization="white")
    params = cd.default_params(robot, opts, DT)
    state = cd.filter_init(robot, opts, params, case["state"].mean)
    lags = (6, 200)
    out = _smooth_all(robot, opts, params, state, case["thetas"], case["taus"], lags)
    run, _, rts, _ = jax.tree.map(np.asarray, out)
    filt, smooth = _errors(case, run.means), _errors(case, rts[0])
    # filter 28.3 um, 0.18 mrad, 1.66 mm/s, 27.1 mrad/s; smoothed 23.7 um, 0.68 mrad,
    # 1.46 mm/s, 14.0 mrad/s (ratios 0.84, 3.8, 0.88, 0.52)
    assert smooth[0] < 0.9 * filt[0] and smooth[2] < 0.95 * filt[2] and smooth[3] < 0.6 * filt[3]


# --- logs and the command line ----------------------------------------------------------------


def _still_log(path, robot, rows, sensors=False):
    """``rows`` rows of the platform held at home (the holding torques of Newton-Euler at rest,
    tensions mid-range), its encoders at their home readings, and with ``sensors`` the
    orientation tracker (its quaternion's sign flipping every other row) and the gyroscope
    every third row (as tests/test_rigid_estimate.py writes them)."""
    home = np.asarray(pf.rest_pose(robot))
    theta = np.asarray(pf.pose_inverse_kinematics(robot, home))
    zero = np.zeros(robot.twist_size)
    wrench = platform_wrench(robot, home, zero, zero)
    tensions = distribute_tensions(pf.wrench_matrix(robot, home), wrench, 5.0, 200.0)
    tau = np.tile(-np.asarray(robot.winch_radius * tensions), (rows, 1))
    readings = None
    if sensors:
        quat = np.tile(home[3:7], (rows, 1))
        quat[::2] *= -1.0
        gyro = np.full((rows, 3), np.nan)
        gyro[::3] = 0.0
        readings = {"orientation": quat, "gyroscope": gyro}
    write_log(path, robot, np.arange(rows) * DT, np.tile(theta, (rows, 1)), tau, sensors=readings)
    return home


def _estimate(tmp_path, name, flags, rows=30, sensors=False):
    robot = load_robot(name)
    log, out, summary = tmp_path / "L.csv", tmp_path / "E.csv", tmp_path / "E.json"
    home = _still_log(log, robot, rows, sensors)
    argv = ["estimate", "--robot", name, "--log", str(log), "--out", str(out), "--json",
            str(summary), "--no-plausibility-check", *flags]  # fmt: skip
    return robot, home, main(argv), out, summary


@pytest.mark.slow  # ~25 s CPU: the spatial filter's and the smoother's programs
def test_cli_estimate_smooth_on_a_rigid_platform(tmp_path, capsys):
    """``estimate --smooth`` on a 30-row log of the 8-cable platform held at home, with its
    orientation tracker and gyroscope (fused in both passes): exit 0, the SPEC section 6
    columns of the filter (pose, twist, motors, tensions, ``sd_*`` with ``sd_rx..``), unit
    quaternions, the pose at home, every smoothed sd at most the filtered one (a second run
    without ``--smooth``) and below it at the first row, equal at the last, the JSON
    ``smoothed``."""
    robot, home, status, out, summary = _estimate(tmp_path, SPATIAL, ["--smooth"], sensors=True)
    assert status == 0, capsys.readouterr().err
    header = out.read_text().splitlines()[0].split(",")
    assert header == estimate_columns(robot, ("nis",)) and "sd_rx" in header
    smoothed = np.genfromtxt(out, delimiter=",", names=True)
    report = json.loads(summary.read_text())
    assert report["smoothed"] is True and report["rows"] == 30 and report["warnings"] == []
    assert report["sensors"] == ["orientation", "gyroscope"]
    est = read_pose_truth(out, robot)
    assert np.max(np.abs(np.linalg.norm(est.pose[:, 3:], axis=1) - 1.0)) < 1e-12  # 2e-16
    error = np.array([np.asarray(pf.pose_error(robot, home, p)) for p in est.pose])
    assert np.abs(error).max() < 1e-6  # achieved 6.8e-9 (m, rad): the model's drift
    tmp = tmp_path / "filtered"
    tmp.mkdir()
    *_, status, out_f, _ = _estimate(tmp, SPATIAL, [], sensors=True)
    assert status == 0
    filtered = np.genfromtxt(out_f, delimiter=",", names=True)
    sd = [c for c in header if c.startswith("sd_")]
    for c in sd:
        assert np.all(np.isfinite(smoothed[c])) and np.all(smoothed[c] > 0), c
        assert np.all(smoothed[c] <= filtered[c] * (1 + 1e-9)), c
        assert smoothed[c][0] < filtered[c][0], c
    np.testing.assert_allclose(smoothed["nis"], filtered["nis"], rtol=1e-9, atol=1e-12)  # 5e-23
    # the last row's smoothed estimate is its filtered one
    last = [c for c in header if c != "t"]
    np.testing.assert_allclose([smoothed[c][-1] for c in last], [filtered[c][-1] for c in last],
                               rtol=1e-9, atol=1e-12)  # fmt: skip  # achieved 3.5e-18 abs


@pytest.mark.slow  # ~30 s CPU: the three runs' spatial programs
def test_cli_estimate_lag_on_a_rigid_platform(tmp_path, capsys):
    """``estimate --lag 0.04`` (20 samples at 2 ms) on the same log: the section 6 columns,
    unit quaternions, the JSON's lag; its sd between the fixed-interval ones and the filter's
    (not more than the filtered, not less than the smoothed)."""
    robot, _, status, out, summary = _estimate(tmp_path, SPATIAL, ["--lag", "0.04"], rows=40)
    assert status == 0, capsys.readouterr().err
    header = out.read_text().splitlines()[0].split(",")
    assert header == estimate_columns(robot, ("nis",))
    report = json.loads(summary.read_text())
    assert report["smoothed"] is True and report["lag"] == 0.04 and report["rows"] == 40
    est = read_pose_truth(out, robot)
    assert np.max(np.abs(np.linalg.norm(est.pose[:, 3:], axis=1) - 1.0)) < 1e-12
    lagged = np.genfromtxt(out, delimiter=",", names=True)
    runs = {}
    for flags in ([], ["--smooth"]):
        tmp = tmp_path / ("smooth" if flags else "filter")
        tmp.mkdir()
        *_, status, path, _ = _estimate(tmp, SPATIAL, flags, rows=40)
        assert status == 0
        runs[bool(flags)] = np.genfromtxt(path, delimiter=",", names=True)
    for c in (c for c in header if c.startswith("sd_")):
        assert np.all(lagged[c] <= runs[False][c] * (1 + 1e-9)), c
        assert np.all(lagged[c] >= runs[True][c] * (1 - 1e-9)), c
        # rows whose window reaches the log's end are the fixed-interval ones
        np.testing.assert_allclose(lagged[c][-20:], runs[True][c][-20:], rtol=1e-12)  # 8e-15


@pytest.mark.slow  # ~60 s CPU each: smooth_log's block programs on the spatial platform
@pytest.mark.parametrize("lag", [None, 0.012])
def test_smooth_log_in_blocks_equals_one_shot_on_a_rigid_platform(lag):
    """:func:`jaxcdpr.log_smoothing.smooth_log` over blocks of 64 rows (chunks of 77; the
    fixed interval chained by each block's terminal) equals :func:`jaxcdpr.smoother_run` over
    the whole log, spatial platform (mean 29 entries, tangent 28): pose, twist, tensions,
    ``sd_*``."""
    from jaxcdpr.estimation import locate_start
    from jaxcdpr.log_smoothing import smooth_log
    from jaxcdpr.logs import Log

    robot, thetas, taus, _, _ = _truth(SPATIAL, 0.3, 150)
    T, t = len(thetas), np.arange(len(thetas)) * DT
    thetas = thetas.copy()
    thetas[60:66, 2] = np.nan
    enc = tuple(range(robot.n))

    def chunks(n):
        for a in range(0, T, n):
            yield Log(t[a : a + n], thetas[a : a + n], taus[a : a + n], enc, DT, 2 + a)

    opts = options_for("EKF-P", encoders=enc)
    params = cd.default_params(robot, opts, DT)
    state = cd.filter_init(robot, opts, params,
                           ro.rigid_state(robot, locate_start(robot, next(chunks(T)))))  # fmt: skip
    steps = None if lag is None else int(round(lag / DT))
    run = jax.jit(cd.smoother_run, static_argnums=1, static_argnames=("lag",))
    ref = run(robot, opts, params, state, thetas, taus, lag=steps)
    rows = []

    class Writer:
        def write(self, *cols):
            rows.append(np.column_stack([np.reshape(c, (len(cols[0]), -1)) for c in cols]))

    report = smooth_log(robot, chunks(77), opts=opts, writer=Writer(), lag=lag, block_rows=64)
    got = np.concatenate(rows)
    assert report.rows == T and got.shape[0] == T
    # t, pose (7), twist (6), theta (8), omega (8), tension (8), sd pose (6), sd twist (6), nis
    nv = robot.num_velocities
    # achieved (fixed interval / lag): pose 1e-14 / 4e-16, twist 7.6e-13 / 7e-14 (abs),
    # tensions 3.8e-12 / 7.4e-13 N, sd 1.9e-12 / 6.6e-14 relative, nis 3.5e-12 / 2.7e-12
    np.testing.assert_allclose(got[:, 1:8], ref.means[:, nv : nv + 7], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[:, 8:14], ref.means[:, :6], rtol=0, atol=1e-11)
    np.testing.assert_allclose(got[:, 30:38], ref.tensions, rtol=1e-11, atol=1e-10)
    sd = np.sqrt(np.concatenate([ref.variances[:, nv : nv + 6], ref.variances[:, :6]], 1))
    np.testing.assert_allclose(got[:, 38:50], sd, rtol=1e-10)
    np.testing.assert_allclose(got[:, -1], ref.filtered.nis, rtol=1e-9, atol=1e-10)


@pytest.mark.slow  # ~20 s (planar), ~90 s (spatial) CPU: the gradient of the whole smoother
@pytest.mark.parametrize("name, lag", [(PLANAR, None), (SPATIAL, 4)])
def test_smoother_gradient_matches_central_differences(name, lag):
    """``grad`` of a loss of the smoothed twist, orientation and variances over the first rows
    of the simulated log with respect to a scale of ``Q``: finite, equal to central
    differences; the planar bar's fixed interval and the spatial platform's fixed lag (the
    chart's ``jacfwd`` of the quaternion's exponential and logarithm under ``grad``), which
    also ``vmap``s over the scale."""
    import dataclasses

    robot, thetas, taus, _, twists = _truth(name, 0.3, 20 if lag is None else 15)
    opts = options_for("EKF-P")
    params = cd.default_params(robot, opts, DT)
    x0 = ro.rigid_state(robot, _start(robot, jnp.asarray(thetas[0])))
    state = cd.filter_init(robot, opts, params, x0)
    nv, t = robot.num_velocities, robot.twist_size

    def smoothed(s):
        p = dataclasses.replace(params, Q=params.Q * jnp.exp(s))
        return cd.smoother_run(robot, opts, p, state, thetas, taus, lag=lag)

    @jax.jit
    def loss(s):
        sm = smoothed(s)
        turn = jnp.sum(sm.means[:, nv + robot.d : nv + robot.pose_size])
        return jnp.mean((sm.means[:, :t] - twists) ** 2) * 1e6 + jnp.mean(sm.variances) * 1e6 + turn

    g = float(jax.jit(jax.grad(loss))(0.2))
    h = 1e-5
    central = (float(loss(0.2 + h)) - float(loss(0.2 - h))) / (2 * h)
    assert np.isfinite(g)
    # achieved 1.1e-9 (planar, fixed interval), 1.5e-7 (spatial, lag 4: the central
    # difference's own error on a larger loss)
    np.testing.assert_allclose(g, central, rtol=1e-6)
    if lag is not None:
        batch = jax.jit(jax.vmap(lambda s: smoothed(s).means))(jnp.asarray([0.0, 0.5]))
        one = jax.jit(lambda: smoothed(0.0).means)()
        np.testing.assert_allclose(batch[0], one, rtol=1e-12, atol=1e-12)  # achieved 2e-16
        assert np.abs(np.asarray(batch[1] - batch[0])).max() > 1e-4  # achieved 6e-3
