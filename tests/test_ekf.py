"""Tests of the generic EKF (jaxcdpr.ekf) against closed-form Kalman filters written in numpy.

Reference convention (the library's): at step ``k`` update with ``y_k`` (skipping missing
components), record ``x_{k|k}, P_{k|k}``, then predict to ``k + 1`` with ``u_k``.

Tolerances: the references are exact float64 recursions of the same equations (numpy uses
the textbook ``P - K S K^T`` update and explicit inverses, the library the Joseph form and
Cholesky solves), so the two agree to round-off: ``1e-10`` absolute on O(1) states and
covariances leaves a margin of ~1e4 over the observed ~1e-14.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcdpr.ekf import extended_kalman_filter, symmetrize

NX, NY, NU, T, DT = 4, 2, 2, 200, 0.1
TOL = {"rtol": 1e-10, "atol": 1e-10}


def _linear_model(seed=0):
    """A 2-D constant-velocity model with a random stable perturbation, forcing and mixing."""
    rng = np.random.default_rng(seed)
    cv = np.block([[np.eye(2), DT * np.eye(2)], [np.zeros((2, 2)), 0.97 * np.eye(2)]])
    A = cv + 0.03 * rng.standard_normal((NX, NX))
    radius = np.max(np.abs(np.linalg.eigvals(A)))
    if radius >= 0.99:
        A *= 0.98 / radius
    B = np.vstack([0.5 * DT**2 * np.eye(2), DT * np.eye(2)]) + 0.01 * rng.standard_normal((NX, NU))
    H = np.hstack([np.eye(2), np.zeros((2, 2))]) + 0.1 * rng.standard_normal((NY, NX))
    Lq = 0.1 * rng.standard_normal((NX, NX))
    Q = Lq @ Lq.T + 1e-3 * np.eye(NX)
    R = np.array([[0.04, 0.015], [0.015, 0.09]])  # correlated: tests partial-row handling
    x0 = rng.standard_normal(NX)
    P0 = 0.5 * np.eye(NX) + 0.1 * np.ones((NX, NX))
    us = rng.standard_normal((T, NU))
    # Measurements from the model itself, so the innovations are of the size S predicts.
    x = x0 + np.linalg.cholesky(P0) @ rng.standard_normal(NX)
    ys = np.empty((T, NY))
    for k in range(T):
        ys[k] = H @ x + np.linalg.cholesky(R) @ rng.standard_normal(NY)
        x = A @ x + B @ us[k] + np.linalg.cholesky(Q) @ rng.standard_normal(NX)
    return {"A": A, "B": B, "H": H, "Q": Q, "R": R, "x0": x0, "P0": P0, "ys": ys, "us": us}


def numpy_kf(A, B, H, Q, R, x0, P0, ys, us, A_cov=None):
    """Closed-form Kalman filter; missing (non-finite) components are left out of the update.

    ``A_cov`` (default ``A``) propagates the covariance, to check a Jacobian override.
    Returns means, covariances, innovations (zero where missing), the observed blocks of S
    (as a list of (mask, S_obs)) and the log-likelihood.
    """
    A_cov = A if A_cov is None else A_cov
    x, P = np.array(x0, float), np.array(P0, float)
    means, covs, innovations, s_blocks, ll = [], [], [], [], 0.0
    for y, u in zip(ys, us, strict=True):
        obs = np.isfinite(y)
        v_full = np.zeros(len(y))
        if obs.any():
            Ho, Ro = H[obs], R[np.ix_(obs, obs)]
            v = y[obs] - Ho @ x
            S = Ho @ P @ Ho.T + Ro
            Sinv = np.linalg.inv(S)
            K = P @ Ho.T @ Sinv
            x = x + K @ v
            P = P - K @ S @ K.T
            v_full[obs] = v
            ll += -0.5 * (v @ Sinv @ v + np.linalg.slogdet(S)[1] + obs.sum() * np.log(2 * np.pi))
            s_blocks.append((obs, S))
        else:
            s_blocks.append((obs, None))
        means.append(x)
        covs.append(P)
        innovations.append(v_full)
        x = A @ x + B @ u
        P = A_cov @ P @ A_cov.T + Q
    return np.array(means), np.array(covs), np.array(innovations), s_blocks, ll


@functools.partial(jax.jit, static_argnames=("override", "return_covariances"))
def _linear_filter(
    A, B, H, Q, R, x0, P0, ys, us, A_cov=None, *, override=False, return_covariances=True
):
    """The library's EKF on ``f = A x + B u``, ``h = H x`` (jitted once per static choice)."""
    return extended_kalman_filter(
        lambda x, u: A @ x + B @ u,
        lambda x: H @ x,
        Q,
        R,
        x0,
        P0,
        ys,
        us,
        f_jacobian=(lambda x, u: A_cov) if override else None,
        return_covariances=return_covariances,
    )


def _jax_linear(m, Q=None, ys=None, A_cov=None, return_covariances=True):
    return _linear_filter(
        *(jnp.asarray(m[k]) for k in "ABH"),
        jnp.asarray(m["Q"] if Q is None else Q),
        *(jnp.asarray(m[k]) for k in ("R", "x0", "P0")),
        jnp.asarray(m["ys"] if ys is None else ys),
        jnp.asarray(m["us"]),
        None if A_cov is None else jnp.asarray(A_cov),
        override=A_cov is not None,
        return_covariances=return_covariances,
    )


def _ref(m, ys=None, Q=None, **kwargs):
    return numpy_kf(
        m["A"],
        m["B"],
        m["H"],
        m["Q"] if Q is None else Q,
        m["R"],
        m["x0"],
        m["P0"],
        m["ys"] if ys is None else ys,
        m["us"],
        **kwargs,
    )


def _check_against_reference(out, ref, R):
    means, covs, innovations, s_blocks, ll = ref
    np.testing.assert_allclose(out.means, means, **TOL)
    np.testing.assert_allclose(out.covariances, covs, **TOL)
    np.testing.assert_allclose(out.variances, np.diagonal(covs, axis1=1, axis2=2), **TOL)
    np.testing.assert_allclose(out.innovations, innovations, **TOL)
    S_out = np.asarray(out.innovation_covariances)
    for k, (obs, S) in enumerate(s_blocks):
        if S is not None:
            np.testing.assert_allclose(S_out[k][np.ix_(obs, obs)], S, **TOL)
        # Unobserved components carry only their own R variance, uncoupled from the rest.
        miss = ~obs
        np.testing.assert_allclose(S_out[k][miss][:, miss], np.diag(np.diag(R)[miss]), **TOL)
        np.testing.assert_array_equal(S_out[k][np.ix_(miss, obs)], 0.0)
    np.testing.assert_allclose(out.log_likelihood, ll, rtol=1e-12, atol=1e-10)


@pytest.fixture(scope="module")
def model():
    return _linear_model()


def test_linear_gaussian_equals_closed_form_kalman_filter(model):
    out = _jax_linear(model)
    _check_against_reference(out, _ref(model), model["R"])


def test_without_covariances_returns_the_same_means_and_variances(model):
    full = _jax_linear(model)
    lean = _jax_linear(model, return_covariances=False)
    assert lean.covariances is None and lean.innovation_covariances is None
    np.testing.assert_array_equal(lean.means, full.means)
    np.testing.assert_array_equal(lean.variances, full.variances)
    np.testing.assert_array_equal(lean.log_likelihood, full.log_likelihood)


def test_missing_whole_rows_mean_predict_only(model):
    ys = model["ys"].copy()
    ys[40:70] = np.nan  # a stretch of missing rows
    ys[100] = np.inf  # any non-finite value counts as missing
    ys[150::7] = np.nan
    out = _jax_linear(model, ys=ys)
    ref = _ref(model, ys=ys)
    _check_against_reference(out, ref, model["R"])
    # Predict-only: the covariance trace grows over the gap.
    tr = np.trace(np.asarray(out.covariances)[40:70], axis1=1, axis2=2)
    assert np.all(np.diff(tr) > 0)
    assert np.all(np.isfinite(out.means))


def test_missing_single_components_use_only_the_observed_rows(model):
    ys = model["ys"].copy()
    ys[10:30, 0] = np.nan
    ys[50:60, 1] = np.nan
    ys[80, :] = np.nan
    ys[120::3, 1] = np.nan
    out = _jax_linear(model, ys=ys)
    _check_against_reference(out, _ref(model, ys=ys), model["R"])


def test_log_likelihood_is_the_sum_of_gaussian_innovation_log_densities(model):
    out = _jax_linear(model)
    # Independent of the filter's own bookkeeping: evaluate log N(v; 0, S) from its outputs.
    v = np.asarray(out.innovations)
    S = np.asarray(out.innovation_covariances)
    logdens = [
        -0.5 * (vk @ np.linalg.solve(Sk, vk) + np.linalg.slogdet(Sk)[1] + NY * np.log(2 * np.pi))
        for vk, Sk in zip(v, S, strict=True)
    ]
    np.testing.assert_allclose(out.log_likelihood, np.sum(logdens), rtol=1e-12)
    np.testing.assert_allclose(out.log_likelihood, _ref(model)[4], rtol=1e-12)


def test_covariances_stay_symmetric_positive_definite(model):
    ys = model["ys"].copy()
    ys[60:90] = np.nan
    out = _jax_linear(model, ys=ys)
    for stack in (np.asarray(out.covariances), np.asarray(out.innovation_covariances)):
        np.testing.assert_array_equal(stack, np.swapaxes(stack, 1, 2))  # symmetrised: exact
        assert np.linalg.eigvalsh(stack).min() > 0.0


def test_transition_jacobian_override_is_used(model):
    # A deliberately different Jacobian: the mean follows f, the covariance follows A_cov.
    A_cov = 0.9 * model["A"] + 0.05 * np.eye(NX)
    out = _jax_linear(model, A_cov=A_cov)
    _check_against_reference(out, _ref(model, A_cov=A_cov), model["R"])
    default = _jax_linear(model)
    assert np.abs(np.asarray(out.covariances - default.covariances)).max() > 1e-3


def test_nonlinear_model_equals_numpy_ekf_with_analytic_jacobians():
    """A damped pendulum observed through sin(angle): the EKF with jacfwd Jacobians."""
    dt, g, c = 0.05, 9.81, 0.3
    rng = np.random.default_rng(3)
    n = 150
    us = 0.5 * rng.standard_normal((n, 1))
    Q = np.diag([1e-4, 1e-3])
    R = np.array([[0.01]])
    x = np.array([1.0, 0.0])
    ys = np.empty((n, 1))
    for k in range(n):
        ys[k] = np.sin(x[0]) + 0.1 * rng.standard_normal()
        x = np.array([x[0] + dt * x[1], x[1] + dt * (-g * np.sin(x[0]) - c * x[1] + us[k, 0])])
    ys[60:75] = np.nan

    def f(x, u):
        return jnp.stack([x[0] + dt * x[1], x[1] + dt * (-g * jnp.sin(x[0]) - c * x[1] + u[0])])

    out = extended_kalman_filter(
        f,
        lambda x: jnp.sin(x[:1]),
        jnp.asarray(Q),
        jnp.asarray(R),
        jnp.array([0.8, 0.1]),
        0.2 * jnp.eye(2),
        jnp.asarray(ys),
        jnp.asarray(us),
        return_covariances=True,
    )
    xm, P, ll = np.array([0.8, 0.1]), 0.2 * np.eye(2), 0.0
    for k in range(n):
        if np.isfinite(ys[k, 0]):
            Hk = np.array([[np.cos(xm[0]), 0.0]])
            v = ys[k] - np.sin(xm[:1])
            S = Hk @ P @ Hk.T + R
            K = P @ Hk.T @ np.linalg.inv(S)
            xm, P = xm + K @ v, P - K @ S @ K.T
            ll += -0.5 * (v @ np.linalg.solve(S, v) + np.log(S[0, 0]) + np.log(2 * np.pi))
        np.testing.assert_allclose(out.means[k], xm, **TOL)
        np.testing.assert_allclose(out.covariances[k], P, **TOL)
        F = np.array([[1.0, dt], [-dt * g * np.cos(xm[0]), 1.0 - dt * c]])
        xm = np.array(
            [xm[0] + dt * xm[1], xm[1] + dt * (-g * np.sin(xm[0]) - c * xm[1] + us[k, 0])]
        )
        P = F @ P @ F.T + Q
    np.testing.assert_allclose(out.log_likelihood, ll, rtol=1e-12)


def test_jit_and_vmap_over_q_scalings(model):
    A, B, H = (jnp.asarray(model[k]) for k in "ABH")
    run = functools.partial(
        extended_kalman_filter,
        lambda x, u: A @ x + B @ u,
        lambda x: H @ x,
        return_covariances=True,
    )
    args = [jnp.asarray(model[k]) for k in ("R", "x0", "P0", "ys", "us")]
    scales = jnp.array([0.25, 1.0, 4.0])

    @jax.jit
    def batched(scales):
        return jax.vmap(lambda s: run(s * jnp.asarray(model["Q"]), *args))(scales)

    out = batched(scales)
    assert out.means.shape == (3, T, NX) and out.covariances.shape == (3, T, NX, NX)
    for i, s in enumerate(np.asarray(scales)):
        means, covs, _, _, ll = _ref(model, Q=s * model["Q"])
        np.testing.assert_allclose(out.means[i], means, **TOL)
        np.testing.assert_allclose(out.covariances[i], covs, **TOL)
        np.testing.assert_allclose(out.log_likelihood[i], ll, rtol=1e-12)


def test_grad_of_log_likelihood_wrt_q_scale(model):
    def ll(s, ys):
        return _jax_linear(model, Q=s * jnp.asarray(model["Q"]), ys=ys).log_likelihood

    grad = jax.jit(jax.grad(ll))
    missing = model["ys"].copy()
    missing[30:40, 1] = np.nan
    missing[90:95] = np.nan
    for ys in (model["ys"], missing):
        g = grad(1.0, jnp.asarray(ys))
        assert np.isfinite(g)
        # Central difference of the numpy reference (step 1e-5: truncation ~1e-10,
        # round-off ~eps |ll| / h ~ 1e-8, against |g| of order 10).
        h = 1e-5
        up = _ref(model, ys=ys, Q=(1 + h) * model["Q"])[4]
        dn = _ref(model, ys=ys, Q=(1 - h) * model["Q"])[4]
        np.testing.assert_allclose(g, (up - dn) / (2 * h), rtol=1e-6, atol=1e-6)


def test_float32_inputs_give_float32_outputs(model):
    f32 = {k: np.asarray(v, np.float32) for k, v in model.items()}
    A, B, H = (jnp.asarray(f32[k]) for k in "ABH")
    ys = f32["ys"].copy()
    ys[20:30] = np.nan
    out = extended_kalman_filter(
        lambda x, u: A @ x + B @ u,
        lambda x: H @ x,
        jnp.asarray(f32["Q"]),
        jnp.asarray(f32["R"]),
        jnp.asarray(f32["x0"]),
        jnp.asarray(f32["P0"]),
        jnp.asarray(ys),
        jnp.asarray(f32["us"]),
        return_covariances=True,
    )
    for leaf in jax.tree.leaves(out):
        assert leaf.dtype == jnp.float32
    # float32 round-off on O(1) numbers over 200 steps: 1e-4 relative is ~1e3 eps.
    # Reference: float64 on the same (float32-rounded) numbers.
    rounded = {k: v.astype(np.float64) for k, v in f32.items()}
    means, covs, _, _, ll = _ref(rounded, ys=ys.astype(np.float64))
    np.testing.assert_allclose(out.means, means, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(out.covariances, covs, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(out.log_likelihood, ll, rtol=1e-4)


def test_symmetrize():
    # Properties, not the formula again: the result is symmetric, a symmetric matrix is kept,
    # an antisymmetric one vanishes, and the last two axes of a batch are the matrix axes.
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.standard_normal((3, 3)))
    s = symmetrize(a)
    np.testing.assert_array_equal(s, s.T)
    np.testing.assert_array_equal(symmetrize(s), s)
    np.testing.assert_allclose(symmetrize(a - a.T), 0.0, atol=1e-15)
    np.testing.assert_allclose(s + (a - a.T) / 2, a, rtol=1e-12)  # achieved 1 ulp
    batch = jnp.stack([a, 2 * a.T])
    np.testing.assert_allclose(symmetrize(batch)[1], 2 * s, rtol=1e-12)  # achieved 0
