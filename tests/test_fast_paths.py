"""Every fast path equals the generic code it replaces (no timings here: see benchmarks/run.py).

References are independent: NumPy's inverse and log-determinant, ``jax.jacfwd`` of the
formulations' accelerations, the dense ``F P F^T``, the generic EKF with ``h`` and its
``jax.jacfwd``, and ``run_observer(fast=False)``.

Tolerances: the fast paths reorder the same float64 arithmetic, so single evaluations agree to
a few ulps of their largest terms (observed <= 1e-14 relative; asserted 1e-10). Filter runs
accumulate that round-off over hundreds of steps of a stiff model (Jacobian entries ~3e4): the
observed differences of the means are ~3e-13 after 2001 steps, asserted 1e-9 absolute on
states of size O(1); variances (~1e-10 to 1e-6) are compared relative, 1e-7.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcdpr._linalg import UNROLL_SOLVE, small_matmul, small_matvec, spd_inverse
from jaxcdpr.ekf import EulerJacobian, _predict_covariance, extended_kalman_filter
from jaxcdpr.formulations.base import (
    BaumgarteParams,
    PenaltyParams,
    accel_jacobian,
    register_accel_jacobian,
)
from jaxcdpr.formulations.penalty import penalty_accel, penalty_accel_and_jacobian
from jaxcdpr.formulations.projection import projection_accel
from jaxcdpr.formulations.udwadia_kalaba import (
    udwadia_kalaba_accel,
    udwadia_kalaba_accel_and_jacobian,
)
from jaxcdpr.kinematics import lift
from jaxcdpr.observers import default_noise, rest_state, run_observer
from jaxcdpr.robot import PAPER_START, load_robot

PENALTY = PenaltyParams(1e5, 1.0, 50.0)
BAUMGARTE = BaumgarteParams(50.0, 50.0)
UK_CHOLESKY = functools.partial(udwadia_kalaba_accel, method="cholesky")
STEPS = 400
RUN_TOL = {"rtol": 0, "atol": 1e-9}
VAR_TOL = {"rtol": 1e-7, "atol": 0}


# --------------------------------------------------------------------------------------------
# Small dense linear algebra


@pytest.mark.parametrize("n", [1, 2, 3, 4, 7, UNROLL_SOLVE, UNROLL_SOLVE + 1])
def test_spd_inverse_equals_numpy(n):
    """One matrix and a vmapped batch (unrolled up to UNROLL_SOLVE rows, LAPACK beyond)."""
    rng = np.random.default_rng(n)
    m = rng.standard_normal((5, n, n))
    a = m @ m.transpose(0, 2, 1) + 0.5 * np.eye(n)
    ref_inv, ref_logdet = np.linalg.inv(a), np.linalg.slogdet(a)[1]
    # Well conditioned (cond < 1e4): both are backward stable, 1e-10 relative is ample.
    tol = {"rtol": 1e-10, "atol": 1e-12}
    inv, logdet = jax.jit(spd_inverse)(jnp.asarray(a[0]))
    np.testing.assert_allclose(inv, ref_inv[0], **tol)
    np.testing.assert_allclose(logdet, ref_logdet[0], **tol)
    inv, logdet = jax.jit(jax.vmap(spd_inverse))(jnp.asarray(a))
    np.testing.assert_allclose(inv, ref_inv, **tol)
    np.testing.assert_allclose(logdet, ref_logdet, **tol)
    inv, _ = jax.vmap(jax.vmap(spd_inverse))(jnp.asarray(a[None]))
    np.testing.assert_allclose(inv[0], ref_inv, **tol)


def test_spd_inverse_not_positive_definite_is_nan():
    bad = jnp.asarray([[1.0, 2.0], [2.0, 1.0]])
    for fn in (spd_inverse, lambda a: jax.vmap(spd_inverse)(a[None])):
        inv, logdet = fn(bad)
        assert np.all(np.isnan(logdet)) and np.any(np.isnan(inv))


@pytest.mark.parametrize("n", [4, UNROLL_SOLVE + 1])
def test_spd_inverse_derivatives_against_finite_differences(n):
    rng = np.random.default_rng(10 + n)
    m = rng.standard_normal((n, n))
    a = jnp.asarray(m @ m.T + n * np.eye(n))
    w = jnp.asarray(rng.standard_normal((n, n)))
    direction = jnp.asarray(rng.standard_normal((n, n)))
    direction = direction + direction.T  # the function is defined on symmetric matrices

    def f(a):
        inv, logdet = spd_inverse(a)
        return jnp.sum(w * inv) + logdet

    h = 1e-6
    fd = (f(a + h * direction) - f(a - h * direction)) / (2 * h)
    _, jvp = jax.jvp(f, (a,), (direction,))
    grad = jnp.sum(jax.grad(f)(a) * direction)
    batched = jax.vmap(jax.grad(f))(jnp.stack([a, a]))
    # Central differences with h = 1e-6 on O(1) values: truncation ~1e-12, round-off ~1e-10.
    np.testing.assert_allclose(jvp, fd, rtol=1e-7)
    np.testing.assert_allclose(grad, fd, rtol=1e-7)
    np.testing.assert_allclose(jnp.sum(batched * direction, axis=(1, 2)), fd, rtol=1e-7)


@pytest.mark.parametrize("shape", [(3, 4, 5), (7, 14, 14), (14, 4, 1), (2, 40, 3)])
def test_small_matmul_equals_dot_under_jit_vmap_and_grad(shape):
    m, n, p = shape
    rng = np.random.default_rng(m * n * p)
    a = jnp.asarray(rng.standard_normal((m, n)))
    b = jnp.asarray(rng.standard_normal((n, p)))
    np.testing.assert_allclose(jax.jit(small_matmul)(a, b), a @ b, rtol=1e-13, atol=1e-13)
    batch = jnp.asarray(rng.standard_normal((5, m, n)))
    np.testing.assert_allclose(
        jax.vmap(small_matmul, in_axes=(0, None))(batch, b), batch @ b, rtol=1e-13, atol=1e-13
    )
    np.testing.assert_allclose(
        jax.vmap(small_matmul, in_axes=(None, 0))(a, batch.transpose(0, 2, 1)[:, :n, :m]),
        a @ batch.transpose(0, 2, 1)[:, :n, :m],
        rtol=1e-13,
        atol=1e-13,
    )
    ga = jax.grad(lambda a: jnp.sum(jnp.sin(small_matmul(a, b))))(a)
    ref = jax.grad(lambda a: jnp.sum(jnp.sin(a @ b)))(a)
    np.testing.assert_allclose(ga, ref, rtol=1e-12, atol=1e-12)
    v = jnp.asarray(rng.standard_normal(n))
    np.testing.assert_allclose(small_matvec(a, v), a @ v, rtol=1e-13, atol=1e-13)


# --------------------------------------------------------------------------------------------
# Analytic Jacobians of the formulations


def _random_state(robot, seed):
    """A state near the workspace centre, off the constraint manifold (the filter sees those)."""
    rng = np.random.default_rng(seed)
    k = robot.num_coordinates
    p = robot.home + 0.05 * rng.standard_normal(robot.d)
    q, qd = lift(robot, p, 0.3 * rng.standard_normal(robot.d))
    q = q + 1e-3 * rng.standard_normal(k)
    qd = qd + 1e-2 * rng.standard_normal(k)
    tau = -2.0 * robot.winch_radius + 0.1 * rng.standard_normal(robot.n)
    return q, qd, tau


def _jacfwd(accel, robot, params, q, qd, tau):
    k = q.shape[0]
    return jax.jacfwd(lambda x: accel(robot, params, x[k:], x[:k], tau))(jnp.concatenate([qd, q]))


@pytest.mark.parametrize("robot_name", ["paper", "planar_3cable", "spatial_8cable"])
@pytest.mark.parametrize(
    "fast, accel, params",
    [
        (penalty_accel_and_jacobian, penalty_accel, PENALTY),
        (penalty_accel_and_jacobian, penalty_accel, PenaltyParams(3e3, 0.7, 20.0)),
        (udwadia_kalaba_accel_and_jacobian, UK_CHOLESKY, BAUMGARTE),
        (udwadia_kalaba_accel_and_jacobian, udwadia_kalaba_accel, BaumgarteParams(30.0, 80.0)),
    ],
)
def test_analytic_accel_jacobian_equals_jacfwd(robot_name, fast, accel, params):
    robot = load_robot(robot_name)
    fast = jax.jit(fast)
    reference = jax.jit(lambda *args: (accel(*args), _jacfwd(accel, *args)))
    for seed in range(3):
        q, qd, tau = _random_state(robot, seed)
        qdd, jac = fast(robot, params, q, qd, tau)
        ref_qdd, ref_jac = reference(robot, params, q, qd, tau)
        assert jac.shape == (robot.num_coordinates, 2 * robot.num_coordinates)
        # Relative to the largest entry (the constraint stiffness, ~1e4 here); the pinv form
        # of Udwadia-Kalaba is compared too (equal while J M^-1/2 has full row rank).
        np.testing.assert_allclose(qdd, ref_qdd, rtol=0, atol=1e-10 * np.max(np.abs(ref_qdd)))
        np.testing.assert_allclose(jac, ref_jac, rtol=0, atol=1e-10 * np.max(np.abs(ref_jac)))


def test_accel_jacobian_dispatch():
    assert accel_jacobian(penalty_accel) is penalty_accel_and_jacobian
    assert accel_jacobian(UK_CHOLESKY) is udwadia_kalaba_accel_and_jacobian
    # The paper's pinv form (and any other formulation) gets one jacfwd of its accelerations.
    robot = load_robot("paper")
    q, qd, tau = _random_state(robot, 7)
    for accel, params in ((udwadia_kalaba_accel, BAUMGARTE), (projection_accel, None)):
        generic = accel_jacobian(accel)
        assert generic is not udwadia_kalaba_accel_and_jacobian
        qdd, jac = generic(robot, params, q, qd, tau)
        np.testing.assert_allclose(qdd, accel(robot, params, q, qd, tau), rtol=1e-13)
        np.testing.assert_allclose(jac, _jacfwd(accel, robot, params, q, qd, tau), rtol=1e-13)


def test_register_accel_jacobian_for_a_partial():
    calls = []

    def scaled(robot, params, q, qd, tau, *, gain=1.0):
        return gain * penalty_accel(robot, params, q, qd, tau)

    def scaled_jacobian(robot, params, q, qd, tau):
        calls.append(1)
        qdd, jac = penalty_accel_and_jacobian(robot, params, q, qd, tau)
        return 2.0 * qdd, 2.0 * jac

    register_accel_jacobian(scaled, scaled_jacobian, gain=2.0)
    assert accel_jacobian(functools.partial(scaled, gain=2.0)) is scaled_jacobian
    assert accel_jacobian(functools.partial(scaled, gain=3.0)) is not scaled_jacobian
    assert accel_jacobian(scaled) is not scaled_jacobian


# --------------------------------------------------------------------------------------------
# The EKF's structured paths


def test_euler_jacobian_covariance_predict_equals_dense():
    rng = np.random.default_rng(3)
    k = 7
    a = jnp.asarray(3e4 * rng.standard_normal((k, 2 * k)))
    m = rng.standard_normal((2 * k, 2 * k))
    cov = jnp.asarray(1e-8 * (m @ m.T))
    Q = jnp.asarray(np.diag(rng.uniform(1e-12, 1e-7, 2 * k)))
    F = EulerJacobian(a, 1e-3)
    dense = F.dense()
    ref = dense @ cov @ dense.T + Q
    np.testing.assert_allclose(dense[:k, :k], np.eye(k) + 1e-3 * a[:, :k])
    np.testing.assert_allclose(dense[k:], np.hstack([1e-3 * np.eye(k), np.eye(k)]))
    out = _predict_covariance(F, cov, Q)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-12 * np.max(np.abs(ref)))
    np.testing.assert_array_equal(out, out.T)


def _nonlinear_model(seed=0, nx=6, ny=3):
    """A damped pendulum-like second-order model with a selection measurement."""
    rng = np.random.default_rng(seed)
    k = nx // 2
    stiff = jnp.asarray(rng.uniform(1.0, 3.0, k))
    coupling = jnp.asarray(0.2 * rng.standard_normal((k, k)))
    dt = 0.01

    def accel(x, u):
        v, q = x[:k], x[k:]
        return -stiff * jnp.sin(q) - 0.3 * v + coupling @ jnp.tanh(q) + u

    def f(x, u):
        return x + dt * jnp.concatenate([accel(x, u), x[:k]])

    idx = (nx - 1, k, k + 1)[:ny]
    T = 150
    us = jnp.asarray(0.5 * rng.standard_normal((T, k)))
    x = rng.standard_normal(nx)
    ys = np.empty((T, ny))
    for t in range(T):
        ys[t] = x[list(idx)] + 0.05 * rng.standard_normal(ny)
        x = np.asarray(f(jnp.asarray(x), us[t])) + 0.01 * rng.standard_normal(nx)
    ys[40:50] = np.nan  # whole rows missing
    ys[80:90, 1] = np.nan  # single components
    Lq = 0.01 * rng.standard_normal((nx, nx))
    model = {
        "f": f,
        "accel": accel,
        "dt": dt,
        "idx": idx,
        "Q": jnp.asarray(Lq @ Lq.T + 1e-5 * np.eye(nx)),
        "R": jnp.asarray([[0.0025, 0.0004, 0.0], [0.0004, 0.003, 0.0002], [0.0, 0.0002, 0.002]]),
        "x0": jnp.zeros(nx),
        "P0": jnp.asarray(0.3 * np.eye(nx) + 0.05),
        "ys": jnp.asarray(ys),
        "us": us,
    }
    return model


def _assert_results_equal(a, b, atol=1e-10):
    np.testing.assert_allclose(a.means, b.means, rtol=0, atol=atol)
    np.testing.assert_allclose(a.variances, b.variances, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(a.innovations, b.innovations, rtol=0, atol=atol)
    np.testing.assert_allclose(a.nis, b.nis, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(a.log_likelihood, b.log_likelihood, rtol=1e-11)
    np.testing.assert_allclose(a.final_mean, b.final_mean, rtol=0, atol=atol)
    np.testing.assert_allclose(a.final_covariance, b.final_covariance, rtol=1e-9, atol=1e-14)
    if a.covariances is not None:
        np.testing.assert_allclose(a.covariances, b.covariances, rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(
            a.innovation_covariances, b.innovation_covariances, rtol=1e-12, atol=1e-15
        )


@pytest.mark.parametrize("return_covariances", [False, True])
def test_selection_measurement_equals_generic_update(return_covariances):
    m = _nonlinear_model()
    idx = m["idx"]

    def h(x):
        return x[jnp.asarray(idx)]

    args = (m["Q"], m["R"], m["x0"], m["P0"], m["ys"], m["us"])
    generic = extended_kalman_filter(m["f"], h, *args, return_covariances=return_covariances)
    fast = extended_kalman_filter(
        m["f"], None, *args, measurement_indices=idx, return_covariances=return_covariances
    )
    # O(1) states, 150 steps, the same equations reordered: observed ~1e-15.
    _assert_results_equal(fast, generic)
    with pytest.raises(ValueError, match="measurement_indices"):
        extended_kalman_filter(m["f"], None, *args, measurement_indices=(0, 1))
    with pytest.raises(ValueError, match="measurement_indices"):
        extended_kalman_filter(m["f"], None, *args, measurement_indices=(0, 1, 6))


def test_structured_transition_jacobian_equals_generic():
    m = _nonlinear_model(1)
    k = m["x0"].shape[0] // 2
    dt = m["dt"]

    def h(x):
        return x[jnp.asarray(m["idx"])]

    def value_and_jacobian(x, u):
        a = jax.jacfwd(m["accel"])(x, u)
        return m["f"](x, u), EulerJacobian(a, dt)

    args = (m["Q"], m["R"], m["x0"], m["P0"], m["ys"], m["us"])
    generic = extended_kalman_filter(m["f"], h, *args, return_covariances=True)
    explicit = extended_kalman_filter(
        m["f"], h, *args, f_jacobian=jax.jacfwd(m["f"]), return_covariances=True
    )
    structured = extended_kalman_filter(
        m["f"], h, *args, f_value_and_jacobian=value_and_jacobian, return_covariances=True
    )
    via_f_jacobian = extended_kalman_filter(
        m["f"], h, *args, f_jacobian=lambda x, u: value_and_jacobian(x, u)[1]
    )
    both = extended_kalman_filter(
        m["f"], None, *args, f_value_and_jacobian=value_and_jacobian,
        measurement_indices=m["idx"], return_covariances=True,
    )  # fmt: skip
    assert k == 3
    _assert_results_equal(explicit, generic, atol=0)  # one jacfwd or two: the same arithmetic
    for out in (structured, via_f_jacobian, both):
        _assert_results_equal(out, generic)


# --------------------------------------------------------------------------------------------
# The observers: run_observer(fast=True) against fast=False on the paper motion


def _observer_setup(paper_run, encoders=None):
    robot, _, result, dt = paper_run
    Q, R = default_noise(robot, encoders)
    x0 = rest_state(robot, jnp.asarray(PAPER_START))
    P0 = 1e-12 * jnp.eye(x0.shape[0])
    thetas = result.theta_measured[:STEPS]
    if encoders is not None:
        thetas = thetas[:, jnp.asarray(encoders)]
    return robot, Q, R, thetas, result.tau[:STEPS], dt, x0, P0


@pytest.mark.parametrize(
    "accel, params",
    [(penalty_accel, PENALTY), (UK_CHOLESKY, BAUMGARTE), (udwadia_kalaba_accel, BAUMGARTE)],
    ids=["EKF-P", "EKF-UK-cholesky", "EKF-UK-pinv"],
)
@pytest.mark.parametrize("linearization", ["exact", "approximate"])
def test_fast_observer_equals_generic(paper_run, accel, params, linearization):
    robot, Q, R, thetas, taus, dt, x0, P0 = _observer_setup(paper_run)
    thetas = thetas.at[150:170].set(jnp.nan).at[250:260, 1].set(jnp.nan)
    run = functools.partial(
        run_observer, accel, robot, params, Q, R, thetas, taus, dt, x0, P0,
        linearization=linearization, return_covariances=True,
    )  # fmt: skip
    fast, generic = run(), run(fast=False)
    np.testing.assert_allclose(fast.means, generic.means, **RUN_TOL)
    np.testing.assert_allclose(fast.variances, generic.variances, **VAR_TOL)
    np.testing.assert_allclose(fast.covariances, generic.covariances, rtol=0, atol=1e-15)
    np.testing.assert_allclose(fast.innovations, generic.innovations, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast.nis, generic.nis, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(fast.log_likelihood, generic.log_likelihood, rtol=1e-10)


@pytest.mark.parametrize("encoders", [(0, 2, 3), (3, 1, 0)])
def test_fast_observer_with_an_encoder_subset(paper_run, encoders):
    robot, Q, R, thetas, taus, dt, x0, P0 = _observer_setup(paper_run, encoders)
    run = functools.partial(
        run_observer, penalty_accel, robot, PENALTY, Q, R, thetas, taus, dt, x0, P0,
        encoders=encoders,
    )  # fmt: skip
    fast, generic = run(), run(fast=False)
    np.testing.assert_allclose(fast.means, generic.means, **RUN_TOL)
    np.testing.assert_allclose(fast.variances, generic.variances, **VAR_TOL)


def test_fast_cholesky_uk_equals_paper_pinv(paper_run):
    """The analytic structure for EKF-UK (Cholesky solve) against the paper's SVD pinv."""
    robot, Q, R, thetas, taus, dt, x0, P0 = _observer_setup(paper_run)
    args = (robot, BAUMGARTE, Q, R, thetas, taus, dt, x0, P0)
    fast = run_observer(UK_CHOLESKY, *args)
    pinv = run_observer(udwadia_kalaba_accel, *args, fast=False)
    # B = J M^-1/2 has full row rank (every cable taut): two exact formulas for B^+; observed
    # ~1e-13 over 400 steps.
    np.testing.assert_allclose(fast.means, pinv.means, **RUN_TOL)
    np.testing.assert_allclose(fast.variances, pinv.variances, **VAR_TOL)


def test_fast_observer_gradients_equal_generic(paper_run):
    robot, Q, R, thetas, taus, dt, x0, P0 = _observer_setup(paper_run)
    v_true = paper_run[2].qd[:STEPS, :3]

    def loss(alpha, xi, omega, q_scale, fast):
        out = run_observer(
            penalty_accel, robot, PenaltyParams(alpha, xi, omega), q_scale * Q, R, thetas,
            taus, dt, x0, P0, checkpoint=True, fast=fast,
        )  # fmt: skip
        return jnp.sqrt(jnp.mean((out.means[:, :3] - v_true) ** 2))

    point = (1e5, 1.0, 50.0, 1.0)
    grads = {
        fast: jax.jit(jax.grad(functools.partial(loss, fast=fast), argnums=(1, 2, 3)))(*point)
        for fast in (True, False)
    }
    # Reverse mode through 400 steps of two exact linearisations: observed ~1e-10 relative.
    for g_fast, g_gen in zip(grads[True], grads[False], strict=True):
        np.testing.assert_allclose(g_fast, g_gen, rtol=1e-6)


def test_fast_observer_float32(paper_run):
    robot, Q, R, thetas, taus, dt, x0, P0 = _observer_setup(paper_run)
    to32 = functools.partial(jax.tree.map, lambda a: jnp.asarray(a, jnp.float32))
    robot32, Q32, R32, th32, tau32, x032, P032 = to32((robot, Q, R, thetas, taus, x0, P0))
    out = run_observer(
        penalty_accel, robot32, PenaltyParams(*to32(PENALTY)), Q32, R32, th32, tau32,
        jnp.float32(dt), x032, P032, return_covariances=True,
    )  # fmt: skip
    ref = run_observer(penalty_accel, robot, PENALTY, Q, R, thetas, taus, dt, x0, P0)
    assert out.means.dtype == jnp.float32
    eig = np.linalg.eigvalsh(np.asarray(out.covariances, np.float64))
    assert np.all(eig > -1e-3 * np.abs(eig).max(axis=-1, keepdims=True))
    # float32 against float64: angles of a few rad to ~1e-6, i.e. tens of float32 ulps.
    np.testing.assert_allclose(out.means, ref.means, rtol=0, atol=1e-3)
