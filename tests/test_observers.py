"""Tests of the CDPR observers (EKF-P, EKF-UK) on the paper's simulated motion.

Every RMS is computed here from the estimates against the simulated truth; none is
hard-coded. The factors asserted are the SPEC's / paper's claims (the observers beat forward
kinematics in velocity by far, and are at least as good in position); the margins observed
are noted next to each assertion.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcdpr import metrics
from jaxcdpr.baselines import forward_kinematics_baseline
from jaxcdpr.filtering import filter_init, filter_run
from jaxcdpr.model import rest_state
from jaxcdpr.options import ObserverParams, default_params, options_for, state_size
from jaxcdpr.robot import PAPER_START

AXES = ("x", "y", "z")
GAP = slice(900, 1100)  # 0.2 s without measurements in the middle of the 2 s motion
_run = jax.jit(filter_run, static_argnums=1, static_argnames=("covariances", "checkpoint"))


def _setup(robot, name, dt, **fields):
    """The SPEC's paper scenario: default (robot-derived) Q and R, P0 = 1e-12 I at rest."""
    opts = options_for(name, **fields)
    nx = state_size(robot, opts)
    params = default_params(robot, opts, dt, P0=1e-12 * jnp.eye(nx, dtype=robot.mass.dtype))
    return opts, params, rest_state(robot, jnp.asarray(PAPER_START, robot.mass.dtype))


def _filter(robot, opts, params, x0, thetas, taus, **kwargs):
    state = filter_init(robot, opts, params, x0)
    return _run(robot, opts, params, state, thetas, taus, **kwargs)[1]


def _rms(robot, out, result, sl=slice(None)):
    d = robot.d
    means = np.asarray(out.means, np.float64)
    k = robot.num_coordinates
    return metrics.rms_errors(
        means[sl, k : k + d], means[sl, :d], result.q[sl, :d], result.qd[sl, :d]
    )


@pytest.fixture(scope="module")
def runs(paper_run):
    """EKF-P, EKF-UK (pinv, with covariances) and the FK baseline on the paper motion."""
    robot, _, result, dt = paper_run
    out = {}
    for name, fields in (("EKF-P", {}), ("EKF-UK", {"uk_method": "pinv"})):
        opts, params, x0 = _setup(robot, name, dt, **fields)
        out[name] = _filter(robot, opts, params, x0, result.theta_measured, result.tau,
                            covariances=True)  # fmt: skip
    fk = forward_kinematics_baseline(robot, result.theta_measured, dt)
    out["FK"] = metrics.rms_errors(fk.p, fk.pd, result.q[:, :3], result.qd[:, :3])
    return out


@pytest.mark.parametrize("name", ["EKF-P", "EKF-UK"])
def test_observer_beats_forward_kinematics(paper_run, runs, name):
    robot, _, result, _ = paper_run
    est = _rms(robot, runs[name], result)
    fk = runs["FK"]
    for a in AXES:
        # Velocity: observed FK/EKF about 6.0, 5.5, 8.0 (x, y, z); SPEC prototype ~(1.8,
        # 2.0, 2.2)e-3 m/s for the EKFs and the 15 Hz FK recipe gives 0.01-0.02 m/s.
        assert fk["v" + a] >= 4.0 * est["v" + a], (a, est, fk)
        # Position: observed EKF/FK about 0.46, 0.54, 0.42.
        assert est[a] <= 0.7 * fk[a], (a, est, fk)
    assert all(np.isfinite(v) for v in est.values())


def test_penalty_and_udwadia_kalaba_nearly_identical(paper_run, runs):
    robot, _, result, _ = paper_run
    vp = np.asarray(runs["EKF-P"].means[:, :3])
    vuk = np.asarray(runs["EKF-UK"].means[:, :3])
    err = _rms(robot, runs["EKF-P"], result)
    # With chi = xi omega, phi = omega the UK model is the alpha -> inf limit of the penalty
    # model; at alpha = 1e5 the estimates differ by <= 2e-7 m/s against ~2e-3 m/s of error.
    diff = np.abs(vp - vuk).max(axis=0)
    for i, a in enumerate(AXES):
        assert diff[i] < 0.01 * err["v" + a], (diff, err)


def test_udwadia_kalaba_pinv_equals_cholesky(paper_run, runs):
    robot, _, result, dt = paper_run
    opts, params, x0 = _setup(robot, "EKF-UK", dt, uk_method="cholesky")
    chol = _filter(robot, opts, params, x0, result.theta_measured, result.tau)
    pinv = runs["EKF-UK"]
    # Two exact formulas for the same B^+ (full row rank); round-off of an SVD vs a solve,
    # accumulated over 2000 filter steps: observed 2e-13 on the means, 5e-15 relative on the
    # variances.
    np.testing.assert_allclose(chol.means, pinv.means, rtol=0, atol=1e-10)
    np.testing.assert_allclose(chol.variances, pinv.variances, rtol=1e-10, atol=0)
    with pytest.raises(ValueError, match="uk_method"):
        options_for("EKF-UK", uk_method="qr")


@pytest.mark.parametrize("name", ["EKF-P", "EKF-UK"])
def test_approximate_linearization(paper_run, runs, name):
    robot, _, result, dt = paper_run
    opts, params, x0 = _setup(robot, name, dt, linearization="approximate", uk_method="pinv")
    out = _filter(robot, opts, params, x0, result.theta_measured, result.tau)
    assert np.all(np.isfinite(out.means)) and np.all(out.variances > 0)
    approx = _rms(robot, out, result)
    exact = _rms(robot, runs[name], result)
    fk = runs["FK"]
    for key in approx:
        # Observed approx/exact about 1.09-1.12 in every coordinate (eq. 21 drops the q
        # dependence of the accelerations, i.e. the constraint stiffness, from F).
        assert 0.8 * exact[key] <= approx[key] <= 1.5 * exact[key], (key, approx, exact)
    for a in AXES:
        assert fk["v" + a] >= 4.0 * approx["v" + a]
    with pytest.raises(ValueError, match="linearization"):
        options_for(name, linearization="x")


def test_measurement_gap_predicts_through_and_recovers(paper_run, runs):
    robot, _, result, dt = paper_run
    opts, params, x0 = _setup(robot, "EKF-P", dt)
    thetas = result.theta_measured.at[GAP].set(jnp.nan)
    out = _filter(robot, opts, params, x0, thetas, result.tau, covariances=True)
    base = runs["EKF-P"]
    assert np.all(np.isfinite(out.means)) and np.all(np.isfinite(out.covariances))
    v = np.asarray(out.variances)
    k = robot.num_coordinates
    pos_var = v[GAP, k : k + 3]
    vel_var = v[GAP, :3]
    # Predict-only: the position variance grows at every step of the gap, and by far
    # (observed ~460x over the 0.2 s); velocity variance ~7x.
    assert np.all(np.diff(pos_var, axis=0) > 0)
    assert np.all(pos_var[-1] > 100.0 * v[GAP.start - 1, k : k + 3])
    assert np.all(vel_var[-1] > 3.0 * v[GAP.start - 1, :3])
    # Nothing was measured: no innovation, no likelihood.
    np.testing.assert_array_equal(out.nis[GAP], 0.0)
    np.testing.assert_array_equal(out.log_likelihood[GAP], 0.0)
    # Recovery: 0.1 s after the gap the errors are back to the no-gap level (observed
    # ratio 1.000 in every coordinate; first 0.1 s after the gap: <= 1.4x).
    after = slice(GAP.stop + 100, None)
    gap_rms = _rms(robot, out, result, after)
    base_rms = _rms(robot, base, result, after)
    for key in gap_rms:
        assert gap_rms[key] <= 1.05 * base_rms[key], (key, gap_rms, base_rms)
    # And the estimate converges back onto the no-gap estimate.
    assert np.abs(np.asarray(out.means[-1] - base.means[-1])).max() < 1e-8


def test_single_encoder_dropouts(paper_run, runs):
    robot, _, result, dt = paper_run
    opts, params, x0 = _setup(robot, "EKF-P", dt)
    thetas = result.theta_measured.at[500:1500:2, 1].set(jnp.nan)
    out = _filter(robot, opts, params, x0, thetas, result.tau)
    assert np.all(np.isfinite(out.means))
    # Three encoders of four still read: the NIS is finite and of order 3 there.
    assert 0.0 < float(np.mean(out.nis[500:1500:2])) < 12.0
    drop = _rms(robot, out, result)
    full = _rms(robot, runs["EKF-P"], result)
    for key in drop:  # observed ratio <= 1.04 (half of one encoder's samples lost)
        assert drop[key] <= 1.2 * full[key], (key, drop, full)


@pytest.mark.parametrize("encoders", [(0, 2), (0, 1, 2)])
def test_encoder_subsets(paper_run, encoders):
    robot, _, result, dt = paper_run
    opts, params, x0 = _setup(robot, "EKF-P", dt, encoders=encoders)
    assert params.R.shape == (len(encoders), len(encoders))
    thetas = result.theta_measured[:, list(encoders)]
    out = _filter(robot, opts, params, x0, thetas, result.tau)
    # Every motor's column given: the unread encoders are ignored, the same estimate.
    full = _filter(robot, opts, params, x0, result.theta_measured, result.tau)
    np.testing.assert_array_equal(out.means, full.means)
    assert np.all(np.isfinite(out.means)) and np.all(out.variances > 0)
    est = _rms(robot, out, result)
    assert all(np.isfinite(v) for v in est.values())
    if len(encoders) >= robot.d:
        fk = forward_kinematics_baseline(robot, thetas, dt, encoders=encoders)
        fk_rms = metrics.rms_errors(fk.p, fk.pd, result.q[:, :3], result.qd[:, :3])
        for a in AXES:  # observed FK/EKF about 7.0, 7.7, 8.5 with encoders (0, 1, 2)
            assert fk_rms["v" + a] >= 4.0 * est["v" + a], (a, est, fk_rms)


def _to_float32(tree):
    def cast(a):
        a = jnp.asarray(a)
        return a.astype(jnp.float32) if jnp.issubdtype(a.dtype, jnp.floating) else a

    return jax.tree.map(cast, tree)


def _check_spd(covs, rel_asym):
    covs = np.asarray(covs)
    assert np.all(np.isfinite(covs))
    asym = np.abs(covs - np.swapaxes(covs, 1, 2)).max()
    assert asym <= rel_asym * np.abs(covs).max(), asym
    eig = np.linalg.eigvalsh(covs.astype(np.float64))
    assert eig.min() > 0.0, eig.min()
    return eig.min()


@pytest.mark.parametrize("name", ["EKF-P", "EKF-UK"])
def test_covariances_spd_float64(runs, name):
    out = runs[name]
    assert out.covariances.dtype == jnp.float64
    _check_spd(out.covariances, 1e-14)  # observed: exactly symmetric, min eigenvalue ~1e-12


@pytest.mark.parametrize("name", ["EKF-P", "EKF-UK"])
def test_covariances_spd_float32(paper_run, runs, name):
    """float32 end to end (x64 stays on: every input is cast explicitly).

    P0 = 1e-12 I as in float64 suffices (the Joseph form keeps P positive definite even
    though its condition number, ~1e8, is past 1/eps of float32).
    """
    robot64, _, result, dt = paper_run
    opts, params64, x0 = _setup(robot64, name, dt)
    robot, params, x0 = _to_float32((robot64, params64, x0))
    ys, us = _to_float32((result.theta_measured, result.tau))
    out = _filter(robot, opts, params, x0, ys, us, covariances=True)
    for leaf in jax.tree.leaves(out):
        assert leaf.dtype == jnp.float32, leaf.dtype
    _check_spd(out.covariances, 1e-6)
    est = _rms(robot64, out, result)
    ref = _rms(robot64, runs[name], result)
    for key in est:  # float32 RMS observed within 0.1% of float64 (velocities), 2% positions
        assert abs(est[key] - ref[key]) <= 0.05 * ref[key], (key, est[key], ref[key])


@pytest.mark.parametrize("name", ["EKF-P", "EKF-UK"])
def test_nees_and_nis(paper_run, runs, name):
    robot, _, result, _ = paper_run
    out = runs[name]
    truth = jnp.concatenate([result.qd, result.q], axis=1)
    nees = np.asarray(metrics.nees(truth - out.means, out.covariances))
    nis = np.asarray(out.nis)
    assert np.all(np.isfinite(nees)) and np.all(nees >= 0)
    # Consistency: the mean NEES of the 14-dim state should be of order 14; quantization makes
    # the errors heavy-tailed, so a band [nx / 2, 2 nx] rather than a chi^2 test. Observed
    # 11.86 for both filters (median 5.35).
    nx = truth.shape[1]
    assert nx / 2 <= nees.mean() <= 2 * nx, nees.mean()
    assert np.all(np.isfinite(nis)) and np.all(nis >= 0)
    ny = robot.n
    # Quantization noise is uniform, not Gaussian, and deterministic given the path, so no
    # chi^2 test; but R = Delta^2 / 12 is its variance, so the NIS mean should be of order
    # n_y = 4: band [n_y / 2, 2 n_y]. Observed 3.79 for both filters.
    assert ny / 2 <= nis.mean() <= 2 * ny, nis.mean()


def test_metrics_against_numpy():
    rng = np.random.default_rng(1)
    e = rng.standard_normal((50, 3))
    L = rng.standard_normal((50, 3, 3))
    P = L @ np.swapaxes(L, 1, 2) + 0.1 * np.eye(3)
    want = np.einsum("ti,tij,tj->t", e, np.linalg.inv(P), e)
    np.testing.assert_allclose(metrics.nees(jnp.asarray(e), jnp.asarray(P)), want, rtol=1e-10)
    np.testing.assert_allclose(metrics.nis(jnp.asarray(e), jnp.asarray(P)), want, rtol=1e-10)
    np.testing.assert_allclose(metrics.rms(jnp.asarray(e)), np.sqrt((e**2).mean(0)), rtol=1e-12)
    r = metrics.rms_errors(jnp.asarray(e[:, :2]), jnp.asarray(e[:, 1:]), 0 * e[:, :2], e[:, 1:])
    assert list(r) == ["x", "y", "vx", "vy"]
    np.testing.assert_allclose([r["x"], r["y"]], np.sqrt((e[:, :2] ** 2).mean(0)), rtol=1e-12)
    assert r["vx"] == 0.0 and r["vy"] == 0.0


SHORT = 300  # 0.3 s: enough for a meaningful loss, short enough to differentiate quickly


def _short_loss(paper_run, name, ys=None):
    """A velocity-RMS loss of (formulation params, Q scale) over 0.3 s of the paper motion."""
    robot, _, result, dt = paper_run
    opts, params, x0 = _setup(robot, name, dt)
    ys = result.theta_measured[:SHORT] if ys is None else ys
    us, v_true = result.tau[:SHORT], result.qd[:SHORT, :3]
    kind = type(params.formulation)

    def loss(*values):
        *form, q_scale = values
        p = ObserverParams(kind(*form), q_scale * params.Q, params.R, params.P0, params.dt)
        out = _filter(robot, opts, p, x0, ys, us)
        return jnp.sqrt(jnp.mean((out.means[:, :3] - v_true) ** 2))

    return loss


def _assert_central_differences(loss, grads, point, indices):
    """``grads[i]`` against central differences of ``loss`` at ``point`` (relative step 1e-4;
    observed agreement better than 1e-5)."""
    f = jax.jit(loss)
    for i in indices:
        h = 1e-4 * point[i]
        up, dn = list(point), list(point)
        up[i] += h
        dn[i] -= h
        fd = (f(*up) - f(*dn)) / (2 * h)
        np.testing.assert_allclose(grads[i], fd, rtol=1e-3)


def test_grad_through_ekf_p(paper_run):
    # Missing rows and components too: the masked branches must not leak NaN into gradients.
    ys = paper_run[2].theta_measured[:SHORT]
    ys = ys.at[100:150].set(jnp.nan).at[200:220, 2].set(jnp.nan)
    loss = _short_loss(paper_run, "EKF-P", ys)
    point = (1e5, 1.0, 50.0, 1.0)
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(*point)
    assert all(np.isfinite(g) for g in grads), grads
    # alpha's gradient is ~1e-14 (saturated penalty) and is only checked finite.
    _assert_central_differences(loss, grads, point, (1, 2, 3))


def test_grad_through_ekf_uk(paper_run):
    loss = _short_loss(paper_run, "EKF-UK")
    point = (50.0, 50.0, 1.0)
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(*point)
    assert all(np.isfinite(g) for g in grads), grads
    _assert_central_differences(loss, grads, point, (0, 1, 2))
