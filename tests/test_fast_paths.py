"""The fast path equals independent references (no timings here: see benchmarks/run.py).

``filter_run`` has one path: the analytic linearisation of the formulation, the structured
``F = I + dt [[A], [I, 0]]``, the selection update and :mod:`jaxcdpr.linalg`'s small kernels.
Each piece is checked against code that shares none of it:

(a) whole runs against the generic :func:`jaxcdpr.ekf.extended_kalman_filter` with
    ``jax.jacfwd`` of a dense forward-Euler transition of the formulation's plain ``accel``
    (written here) and a generic ``h(x) = x[idx]`` (``jax.jacfwd(h)``, Joseph form);
(b) every analytic Jacobian against ``jax.jacfwd``;
(c) a wrapped formulation keeps its analytic Jacobian;
(d) the small kernels against plain ``jnp``;
and the generic EKF's own structured options against its generic path.

Tolerances: single evaluations reorder the same float64 arithmetic (a few ulps of their
largest terms); filter runs accumulate that over hundreds of steps of a stiff model (Jacobian
entries ~3e4). Achieved values are written next to each assertion.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcdpr.ekf import EulerJacobian, extended_kalman_filter, predict_covariance
from jaxcdpr.filtering import filter_init, filter_run
from jaxcdpr.formulations import (
    PENALTY,
    UDWADIA_KALABA,
    UDWADIA_KALABA_PINV,
    BaumgarteParams,
    Formulation,
    PenaltyParams,
    join_state,
)
from jaxcdpr.kinematics import lift
from jaxcdpr.linalg import (
    UNROLL,
    UNROLL_SOLVE,
    UNROLL_WORK,
    small_matmul,
    small_matvec,
    spd_inverse,
    spd_solve,
)
from jaxcdpr.model import augmented_model, rest_state, split_estimate, transition
from jaxcdpr.options import ObserverOptions, augmentation_size, default_params, options_for
from jaxcdpr.robot import PAPER_START
from jaxcdpr.robot_files import load_robot

STEPS = 300
#: The observers of (a): (name, ObserverOptions fields).
OBSERVERS = {
    "EKF-P": ("EKF-P", {}),
    "EKF-UK-cholesky": ("EKF-UK", {}),
    "EKF-UK-pinv": ("EKF-UK", {"uk_method": "pinv"}),
}


# --------------------------------------------------------------------------------------------
# (d) Small dense linear algebra against plain jnp


def _spd(rng, shape, n):
    m = rng.standard_normal(shape + (n, n))
    return jnp.asarray(m @ np.swapaxes(m, -1, -2) + 0.5 * np.eye(n))  # cond < 1e4


def _sym_direction(rng, n):
    d = rng.standard_normal((n, n))
    return jnp.asarray(d + d.T)  # spd_inverse is a function of symmetric matrices


@pytest.mark.parametrize(
    "n",
    [
        1,
        2,
        3,
        4,
        *(pytest.param(k, marks=pytest.mark.slow) for k in (7, UNROLL_SOLVE)),
        UNROLL_SOLVE + 1,
    ],
)  # 7 with --slow (CI time: each size compiles its own programs)
def test_spd_inverse_and_solve_equal_plain_jnp(n):
    """One matrix and a vmapped batch (unrolled up to UNROLL_SOLVE rows, LAPACK beyond)."""
    rng = np.random.default_rng(n)
    a = _spd(rng, (5,), n)
    b = jnp.asarray(rng.standard_normal((5, n, 3)))
    ref_inv, ref_logdet = jnp.linalg.inv(a), jnp.linalg.slogdet(a)[1]
    # Backward stable on cond < 1e4: achieved <= 1e-13 relative.
    tol = {"rtol": 1e-10, "atol": 1e-12}
    inv, logdet = jax.jit(spd_inverse)(a[0])
    np.testing.assert_allclose(inv, ref_inv[0], **tol)
    np.testing.assert_allclose(logdet, ref_logdet[0], **tol)
    inv, logdet = jax.jit(jax.vmap(spd_inverse))(a)
    np.testing.assert_allclose(inv, ref_inv, **tol)
    np.testing.assert_allclose(logdet, ref_logdet, **tol)
    inv, _ = jax.vmap(jax.vmap(spd_inverse))(a[None])
    np.testing.assert_allclose(inv[0], ref_inv, **tol)
    np.testing.assert_allclose(spd_solve(a[0], b[0]), jnp.linalg.solve(a[0], b[0]), **tol)
    np.testing.assert_allclose(
        spd_solve(a[0], b[0, :, 0]), jnp.linalg.solve(a[0], b[0, :, 0]), **tol
    )
    np.testing.assert_allclose(jax.vmap(spd_solve)(a, b), jnp.linalg.solve(a, b), **tol)


def test_spd_inverse_not_positive_definite_is_nan():
    bad = jnp.asarray([[1.0, 2.0], [2.0, 1.0]])
    for fn in (spd_inverse, lambda a: jax.vmap(spd_inverse)(a[None])):
        inv, logdet = fn(bad)
        assert np.all(np.isnan(logdet)) and np.any(np.isnan(inv))


@pytest.mark.parametrize(
    "n", [pytest.param(4, marks=pytest.mark.slow), UNROLL_SOLVE + 1]
)  # CI time
def test_spd_inverse_and_solve_jvp_equal_jacfwd_of_plain(n):
    rng = np.random.default_rng(10 + n)
    a = _spd(rng, (), n) + n * jnp.eye(n)
    da = _sym_direction(rng, n)
    b = jnp.asarray(rng.standard_normal((n, 2)))

    def plain(a):
        return jnp.linalg.inv(a), jnp.linalg.slogdet(a)[1]

    want = jax.tree.map(lambda j: jnp.tensordot(j, da, axes=2), jax.jacfwd(plain)(a))
    _, got = jax.jvp(spd_inverse, (a,), (da,))
    # The same derivative formula in other orders: achieved ~1e-15 relative.
    np.testing.assert_allclose(got[0], want[0], rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(got[1], want[1], rtol=1e-10)
    _, batched = jax.vmap(lambda a, d: jax.jvp(spd_inverse, (a,), (d,)))(
        jnp.stack([a, a]), jnp.stack([da, -da])
    )
    np.testing.assert_allclose(batched[0][1], -want[0], rtol=1e-10, atol=1e-13)
    want_solve = jnp.tensordot(jax.jacfwd(jnp.linalg.solve)(a, b), da, axes=([2, 3], [0, 1]))
    _, got_solve = jax.jvp(lambda a: spd_solve(a, b), (a,), (da,))
    np.testing.assert_allclose(got_solve, want_solve, rtol=1e-10, atol=1e-13)
    # Reverse mode (through the custom JVP's transpose) along the same direction.
    w = jnp.asarray(rng.standard_normal((n, n)))
    grad = jax.grad(lambda a: jnp.sum(w * spd_inverse(a)[0]) + spd_inverse(a)[1])(a)
    np.testing.assert_allclose(jnp.sum(grad * da), jnp.sum(w * want[0]) + want[1], rtol=1e-10)


@pytest.mark.parametrize("shape", [(3, 4, 5), (7, 14, 14), (14, 4, 1), (2, 40, 3), (28, 28, 28)])
def test_small_matmul_equals_matmul_batched_and_differentiated(shape):
    m, n, p = shape
    rng = np.random.default_rng(m * n * p)
    a = jnp.asarray(rng.standard_normal((m, n)))
    b = jnp.asarray(rng.standard_normal((n, p)))
    tol = {"rtol": 1e-13, "atol": 1e-13}  # achieved: a few ulps
    np.testing.assert_allclose(jax.jit(small_matmul)(a, b), a @ b, **tol)
    batch_a = jnp.asarray(rng.standard_normal((5, m, n)))
    batch_b = jnp.asarray(rng.standard_normal((5, n, p)))
    np.testing.assert_allclose(jax.vmap(small_matmul, (0, None))(batch_a, b), batch_a @ b, **tol)
    np.testing.assert_allclose(jax.vmap(small_matmul, (None, 0))(a, batch_b), a @ batch_b, **tol)
    np.testing.assert_allclose(jax.vmap(small_matmul)(batch_a, batch_b), batch_a @ batch_b, **tol)
    v = jnp.asarray(rng.standard_normal(n))
    np.testing.assert_allclose(small_matvec(a, v), a @ v, **tol)
    got = jax.jacfwd(small_matmul, argnums=(0, 1))(a, b)
    want = jax.jacfwd(jnp.matmul, argnums=(0, 1))(a, b)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, **tol)
    ga = jax.grad(lambda a: jnp.sum(jnp.sin(small_matmul(a, b))))(a)
    np.testing.assert_allclose(ga, jax.grad(lambda a: jnp.sum(jnp.sin(a @ b)))(a), **tol)
    # the form: a fused reduction for a short contraction and few multiply-adds, else a dot
    dot = "dot_general" in str(jax.make_jaxpr(small_matmul)(a, b))
    assert dot == (n > UNROLL or m * n * p > UNROLL_WORK), (shape, dot)


# --------------------------------------------------------------------------------------------
# (b) Analytic Jacobians against jax.jacfwd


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


@pytest.mark.parametrize(
    "robot_name", ["paper", "planar_3cable", pytest.param("spatial_8cable", marks=pytest.mark.slow)]
)  # spatial with --slow (CI time)
@pytest.mark.parametrize(
    "form, params, reference",
    [
        (PENALTY, PenaltyParams(), PENALTY.accel),
        (PENALTY, PenaltyParams(3e3, 0.7, 20.0), PENALTY.accel),
        (UDWADIA_KALABA, BaumgarteParams(), UDWADIA_KALABA.accel),
        # The paper's pinv form: equal while J M^-1/2 has full row rank.
        (UDWADIA_KALABA, BaumgarteParams(30.0, 80.0), UDWADIA_KALABA_PINV.accel),
    ],
)
def test_analytic_accel_jacobian_equals_jacfwd(robot_name, form, params, reference):
    robot = load_robot(robot_name)
    analytic = jax.jit(form.accel_and_jacobian)
    ref = jax.jit(lambda *args: (reference(*args), _jacfwd(reference, *args)))
    for seed in range(3):
        # An external force on the end-effector too (it enters f = [m g + F; tau]).
        model = dataclasses.replace(robot, external_force=jnp.full((robot.d,), 0.7 * seed))
        q, qd, tau = _random_state(robot, seed)
        qdd, jac = analytic(model, params, q, qd, tau)
        ref_qdd, ref_jac = ref(model, params, q, qd, tau)
        assert jac.shape == (robot.num_coordinates, 2 * robot.num_coordinates)
        # Relative to the largest entry (the constraint stiffness, ~1e4): achieved <= 1e-14.
        np.testing.assert_allclose(qdd, ref_qdd, rtol=0, atol=1e-10 * np.max(np.abs(ref_qdd)))
        np.testing.assert_allclose(jac, ref_jac, rtol=0, atol=1e-10 * np.max(np.abs(ref_jac)))


def euler_transition(robot, opts, params):
    """The dense reference transition ``[x + dt [qdd; qd]; a]`` of ``opts.model.accel``."""
    base = 2 * robot.num_coordinates
    accel = opts.model.accel

    def f(x, u):
        qd, q, a = split_estimate(robot, x)
        model, torque = augmented_model(robot, opts.augment, a, u)
        qdd = accel(model, params.formulation, q, qd, torque)
        return jnp.concatenate([x[:base] + params.dt * join_state(qdd, qd), a])

    return f


def reference_jacobian(robot, opts, f):
    """``jax.jacfwd(f)``; for ``linearization="approximate"`` without ``d qdd / d q`` (eq. 21)."""
    k, base = robot.num_coordinates, 2 * robot.num_coordinates

    def jac(x, u):
        F = jax.jacfwd(f)(x, u)
        return F.at[:k, k:base].set(0.0) if opts.linearization == "approximate" else F

    return jac


def _augment_values(robot, augment, seed):
    rng = np.random.default_rng(100 + seed)
    return jnp.asarray(0.3 * rng.standard_normal(augmentation_size(robot, augment)))


#: Exactly linearised with --slow only (CI time: a program each; the others stay by default).
SLOW_AUGMENTS = ("force", "torque-bias", "friction")
# Every observer with every augmentation, exactly linearised; the approximate linearisation
# (the same Jacobian with its q columns dropped) with none and with one augmentation.
JACOBIAN_CASES = (
    [
        pytest.param(o, a, "exact", marks=[pytest.mark.slow] * (a in SLOW_AUGMENTS))
        for o in OBSERVERS
        for a in ("none", "payload", "force", "torque-bias", "friction", "cable-length")
    ]
    + [(o, "none", "approximate") for o in OBSERVERS]
    + [("EKF-P", "force", "approximate")]
)


@pytest.mark.parametrize(("observer", "augment", "linearization"), JACOBIAN_CASES)
def test_transition_jacobian_equals_jacfwd(paper_robot, observer, augment, linearization):
    """``transition(...).jacobian.dense()``, augmented columns included, against jacfwd."""
    name, fields = OBSERVERS[observer]
    opts = options_for(name, augment=augment, linearization=linearization, **fields)
    params = default_params(paper_robot, opts, 1e-3)
    f = euler_transition(paper_robot, opts, params)
    ours = jax.jit(lambda x, u: transition(paper_robot, opts, params, x, u))
    ref_jac = jax.jit(reference_jacobian(paper_robot, opts, f))
    mean_jac = jax.jit(jax.jacfwd(lambda x, u: transition(paper_robot, opts, params, x, u).mean))
    for seed in range(2):
        q, qd, tau = _random_state(paper_robot, seed)
        x = jnp.concatenate([qd, q, _augment_values(paper_robot, augment, seed)])
        step = ours(x, tau)
        want_F = ref_jac(x, tau)
        # F = I + dt A with A ~ 3e4: entries up to ~30; achieved ~1e-15 of that.
        np.testing.assert_allclose(step.mean, f(x, tau), rtol=0, atol=1e-13)
        np.testing.assert_allclose(step.jacobian.dense(), want_F, rtol=0, atol=1e-12)
        if linearization == "exact":  # the mean's own derivative is the Jacobian
            np.testing.assert_allclose(mean_jac(x, tau), want_F, rtol=0, atol=1e-12)


# --------------------------------------------------------------------------------------------
# (a) filter_run against the generic EKF on the paper motion


def _paper_inputs(paper_run):
    robot, _, result, dt = paper_run
    thetas = result.theta_measured[:STEPS]
    thetas = thetas.at[150:170].set(jnp.nan).at[250:260, 1].set(jnp.nan)  # missing samples
    return robot, thetas, result.tau[:STEPS], dt


def _both_runs(robot, opts, thetas, taus, dt):
    """``(filter_run's FilterState and FilterRun, the generic EKF's FilterResult)``."""
    params = default_params(robot, opts, dt, P0=1e-12 * jnp.eye(2 * robot.num_coordinates))
    x0 = rest_state(robot, jnp.asarray(PAPER_START))

    @jax.jit
    def fast(params):
        return filter_run(robot, opts, params, filter_init(robot, opts, params, x0), thetas, taus)

    @jax.jit
    def generic(params):
        f = euler_transition(robot, opts, params)
        enc = jnp.asarray(opts.encoder_indices(robot))
        k, d = robot.num_coordinates, robot.d
        x0_full = jnp.concatenate([x0, jnp.zeros((params.P0.shape[0] - x0.shape[0],))])
        return extended_kalman_filter(
            f, lambda x: x[k + d + enc], params.Q, params.R, x0_full, params.P0,
            thetas[:, enc], taus, f_jacobian=reference_jacobian(robot, opts, f),
        )  # fmt: skip

    return fast(params), generic(params)


def _assert_runs_equal(fast, generic):
    (state, run), ref = fast, generic
    # Means O(1) (angles of a few rad): achieved <= 1.1e-13 over 300 steps (pinv, force).
    np.testing.assert_allclose(run.means, ref.means, rtol=0, atol=1e-10)
    np.testing.assert_allclose(state.mean, ref.final_mean, rtol=0, atol=1e-10)
    # Variances 1e-12..1e-6 (and 0.25 kg^2 / 4 N^2 on a): achieved <= 3e-14 relative.
    np.testing.assert_allclose(run.variances, ref.variances, rtol=1e-10, atol=0)
    np.testing.assert_allclose(state.covariance, ref.final_covariance, rtol=1e-10, atol=1e-18)
    # NIS O(1): achieved <= 1.3e-12; log-likelihood: achieved <= 6e-16 relative.
    np.testing.assert_allclose(run.nis, ref.nis, rtol=0, atol=1e-10)
    np.testing.assert_allclose(jnp.sum(run.log_likelihood), ref.log_likelihood, rtol=1e-12)


# Every observer with the first augmentations, exactly linearised; the approximate
# linearisation on plain EKF-P (the other approximate cases differ only in the
# dropped q columns, which the Jacobian test above covers).
RUN_CASES = (
    [(o, a, "exact") for o in OBSERVERS for a in ("none", "payload", "force")]
    + [("EKF-P", "none", "approximate")]
    + [("EKF-P", "torque-bias", "exact"), ("EKF-UK-cholesky", "payload,friction", "exact")]
)


@pytest.mark.parametrize(("observer", "augment", "linearization"), RUN_CASES)
def test_filter_run_equals_generic_ekf(paper_run, observer, augment, linearization):
    robot, thetas, taus, dt = _paper_inputs(paper_run)
    name, fields = OBSERVERS[observer]
    opts = options_for(name, augment=augment, linearization=linearization, **fields)
    _assert_runs_equal(*_both_runs(robot, opts, thetas, taus, dt))


def test_filter_run_with_an_encoder_subset_equals_generic_ekf(paper_run):
    robot, thetas, taus, dt = _paper_inputs(paper_run)
    opts = options_for("EKF-P", encoders=(3, 1, 0))
    _assert_runs_equal(*_both_runs(robot, opts, thetas, taus, dt))


def test_filter_run_gradients_equal_generic_ekf(paper_run):
    robot, thetas, taus, dt = _paper_inputs(paper_run)
    thetas = thetas[:200]
    taus = taus[:200]
    v_true = paper_run[2].qd[:200, :3]
    opts = options_for("EKF-P")
    base = default_params(robot, opts, dt, P0=1e-12 * jnp.eye(14))
    x0 = rest_state(robot, jnp.asarray(PAPER_START))
    enc = jnp.arange(robot.n)

    def means(params, fast):
        if fast:
            state = filter_init(robot, opts, params, x0)
            return filter_run(robot, opts, params, state, thetas, taus, checkpoint=True)[1].means
        f = euler_transition(robot, opts, params)
        return extended_kalman_filter(f, lambda x: x[7 + 3 + enc], params.Q, params.R, x0,
                                      params.P0, thetas, taus, checkpoint=True).means  # fmt: skip

    def loss(xi, omega, q_scale, fast):
        params = dataclasses.replace(
            base, formulation=PenaltyParams(1e5, xi, omega), Q=q_scale * base.Q
        )
        return jnp.sqrt(jnp.mean((means(params, fast)[:, :3] - v_true) ** 2))

    grads = {
        fast: jax.jit(jax.grad(functools.partial(loss, fast=fast), argnums=(0, 1, 2)))(
            1.0, 50.0, 1.0
        )
        for fast in (True, False)
    }
    # Reverse mode through two exact linearisations: achieved ~1e-10 relative.
    for g_fast, g_gen in zip(grads[True], grads[False], strict=True):
        np.testing.assert_allclose(g_fast, g_gen, rtol=1e-6)


def test_filter_run_float32(paper_run):
    robot, thetas, taus, dt = _paper_inputs(paper_run)
    opts = options_for("EKF-P")
    x0 = rest_state(robot, jnp.asarray(PAPER_START))
    params = default_params(robot, opts, dt, P0=1e-12 * jnp.eye(14))
    to32 = functools.partial(jax.tree.map, lambda a: jnp.asarray(a, jnp.float32))
    robot32, params32, x032, th32, tau32 = to32((robot, params, x0, thetas, taus))
    state32 = filter_init(robot32, opts, params32, x032)
    state32, out = jax.jit(filter_run, static_argnums=1)(
        robot32, opts, params32, state32, th32, tau32
    )
    ref = jax.jit(filter_run, static_argnums=1)(
        robot, opts, params, filter_init(robot, opts, params, x0), thetas, taus
    )[1]
    assert out.means.dtype == jnp.float32
    eig = np.linalg.eigvalsh(np.asarray(state32.covariance, np.float64))
    assert np.all(eig > -1e-3 * np.abs(eig).max())
    # float32 against float64 over 300 steps, about 2x the largest difference observed per
    # block: end-effector velocities 6.0e-6 m/s (against ~2e-3 m/s of estimation error), motor
    # speeds 9.7e-5 rad/s, positions 3.8e-7 m, angles 8.5e-7 rad (tens of float32 ulps).
    diff = np.abs(np.asarray(out.means, np.float64) - np.asarray(ref.means))
    k, d = robot.num_coordinates, robot.d
    for cols, bound in ((slice(0, d), 1.2e-5), (slice(d, k), 2e-4), (slice(k, k + d), 8e-7),
                        (slice(k + d, 2 * k), 2e-6)):  # fmt: skip
        assert diff[:, cols].max() <= bound, (cols, diff[:, cols].max())


# --------------------------------------------------------------------------------------------
# (c) A wrapped formulation keeps its analytic Jacobian


@pytest.mark.parametrize("wrapper", ["jit", "lambda", "partial"])
def test_wrapped_formulation_keeps_its_fast_path(paper_run, wrapper):
    robot, thetas, taus, dt = _paper_inputs(paper_run)
    calls = {"accel": 0, "analytic": 0}  # counted while tracing

    def counted_accel(robot, params, q, qd, tau, *, gain=1.0):
        calls["accel"] += 1
        return gain * PENALTY.accel(robot, params, q, qd, tau)

    def counted_analytic(*args):
        calls["analytic"] += 1
        return PENALTY.accel_and_jacobian(*args)

    accel = {
        "jit": jax.jit(counted_accel),
        "lambda": lambda *args: counted_accel(*args),
        "partial": functools.partial(counted_accel, gain=1.0),
    }[wrapper]
    wrapped = ObserverOptions(formulation=Formulation("wrapped", accel, counted_analytic))
    P0 = 1e-12 * jnp.eye(14)
    params = default_params(robot, wrapped, dt, formulation=PenaltyParams(), P0=P0)
    x0 = rest_state(robot, jnp.asarray(PAPER_START))
    run = jax.jit(filter_run, static_argnums=1)
    ours = run(robot, wrapped, params, filter_init(robot, wrapped, params, x0), thetas, taus)
    assert calls == {"accel": 0, "analytic": 1}  # the step traced once, accel never called
    opts = options_for("EKF-P")
    ref = run(robot, opts, params, filter_init(robot, opts, params, x0), thetas, taus)
    # The same program as EKF-P's: achieved 0.
    np.testing.assert_allclose(ours[1].means, ref[1].means, rtol=0, atol=1e-14)
    # Without an analytic Jacobian, the accelerations are differentiated (one jacfwd).
    plain = Formulation("plain", accel)
    qdd, jac = plain.linearize(robot, PenaltyParams(), *_random_state(robot, 0))
    assert calls["accel"] >= 1
    q, qd, tau = _random_state(robot, 0)
    want = PENALTY.accel_and_jacobian(robot, PenaltyParams(), q, qd, tau)
    np.testing.assert_allclose(qdd, want[0], rtol=0, atol=1e-10 * np.max(np.abs(want[0])))
    np.testing.assert_allclose(jac, want[1], rtol=0, atol=1e-10 * np.max(np.abs(want[1])))


# --------------------------------------------------------------------------------------------
# The generic EKF's own structured options (selection update, EulerJacobian)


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
    out = predict_covariance(F, cov, Q)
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
