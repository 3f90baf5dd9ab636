"""Kinematics in redundant coordinates: Jacobian, velocity term, inverse/forward kinematics, lift.

Every check has an independent reference: automatic differentiation of ``constraints`` for the
analytic Jacobian and velocity term, the inverse kinematics for the forward kinematics, and a
linearised error bound (from the singular values of the cable directions) for quantized angles.
"""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr
from jaxcdpr.encoders import encoder_quantize, encoder_quantum
from jaxcdpr.kinematics import (
    constraint_jacobian,
    constraint_velocity_term,
    constraints,
    forward_kinematics,
    forward_kinematics_solve,
    inverse_kinematics,
    lift,
)
from jaxcdpr.robot import paper_robot
from jaxcdpr.robot_files import load_robot

ROBOTS_DIR = pathlib.Path(jaxcdpr.__file__).parent / "robots"

# name -> (loader, box of random workspace points (lo, hi), a subset of d encoders).
# The boxes lie well inside each workspace and below/beside the exit points; the subsets are
# d cables with non-collinear exit points whose mirror solution lies on the far side of the
# plane (line) through them, away from the start guess ``robot.home``.
CASES = {
    "paper": (paper_robot, ([0.5, 0.5, 0.6], [1.3, 1.2, 1.5]), (0, 1, 2)),
    "planar3": (
        lambda: load_robot(ROBOTS_DIR / "planar_3cable.toml"),
        ([0.8, 0.4], [1.2, 0.8]),
        (0, 1),
    ),
    "spatial8": (
        lambda: load_robot(ROBOTS_DIR / "spatial_8cable.toml"),
        ([0.6, 0.6, 0.6], [1.4, 1.4, 1.4]),
        (0, 1, 2),
    ),
}


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request):
    """``(robot, points (8, d), encoder subset)`` for each shipped robot."""
    loader, (lo, hi), subset = CASES[request.param]
    robot = loader()
    rng = np.random.default_rng(sorted(CASES).index(request.param))
    points = rng.uniform(lo, hi, size=(8, robot.d))
    return robot, jnp.asarray(points), subset


@pytest.fixture(scope="module")
def fk_pair(case):
    """Jitted, vmapped forward kinematics with every encoder and with the subset (compiled once
    per robot and shared by the tests)."""
    robot, _, subset = case
    fk = jax.jit(jax.vmap(lambda th: forward_kinematics(robot, th)))
    fk_subset = jax.jit(jax.vmap(lambda th: forward_kinematics(robot, th, encoders=subset)))
    return fk, fk_subset


def _random_q_qd(robot, points, seed=0):
    """Arbitrary (not necessarily consistent) coordinates and rates around the points."""
    rng = np.random.default_rng(seed)
    k = points.shape[0]
    theta = rng.normal(scale=2.0, size=(k, robot.n))
    q = jnp.concatenate([points, jnp.asarray(theta)], axis=1)
    qd = jnp.asarray(
        rng.normal(scale=[0.5] * robot.d + [10.0] * robot.n, size=(k, robot.d + robot.n))
    )
    return q, qd


def test_constraint_jacobian_is_jacfwd_of_constraints(case):
    """Analytic ``J`` equals ``jax.jacfwd(constraints)``.

    Tolerance 1e-12 (absolute, entries of size ~1-4): both are exact formulas for the same
    polynomial derivative, so they differ by rounding only.
    """
    robot, points, _ = case
    q, _ = _random_q_qd(robot, points)
    analytic, auto = jax.jit(
        jax.vmap(
            lambda x: (
                constraint_jacobian(robot, x),
                jax.jacfwd(lambda y: constraints(robot, y))(x),
            )
        )
    )(q)
    assert analytic.shape == (points.shape[0], robot.n, robot.d + robot.n)
    np.testing.assert_allclose(analytic, auto, rtol=0, atol=1e-12)


def test_constraint_velocity_term_is_jvp_of_j_qd(case):
    """``Jdot qd`` equals ``d/dt (J(q) qd)`` along ``qd``: ``jax.jvp`` of ``q -> J(q) qd``.

    Tolerance: 1e-12 relative to the largest term (values up to ~1e3 with thetad ~ 10 rad/s);
    the two are the same quadratic form evaluated differently, so only rounding separates them.
    """
    robot, points, _ = case
    q, qd = _random_q_qd(robot, points, seed=1)

    def reference(x, v):
        return jax.jvp(lambda y: constraint_jacobian(robot, y) @ v, (x,), (v,))[1]

    expected, got = jax.jit(
        jax.vmap(lambda x, v: (reference(x, v), constraint_velocity_term(robot, x, v)))
    )(q, qd)
    scale = float(jnp.max(jnp.abs(expected)))
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * scale)


def test_lift_is_consistent(case):
    """``lift`` gives ``Phi = 0`` and ``J qd = 0``.

    Tolerance 1e-12 (m^2 and m^2/s): ``Phi`` is a difference of squared lengths of ~1-4 m^2,
    so the inverse kinematics can only leave rounding of that size.
    """
    robot, points, _ = case
    pd = jnp.asarray(np.random.default_rng(2).normal(scale=0.5, size=points.shape))

    def one(p, v):
        q, qd = lift(robot, p, v)
        return q, qd, constraints(robot, q), constraint_jacobian(robot, q) @ qd

    q, qd, phi, phid = jax.jit(jax.vmap(one))(points, pd)
    np.testing.assert_allclose(q[:, : robot.d], points, rtol=0, atol=0)
    np.testing.assert_allclose(qd[:, : robot.d], pd, rtol=0, atol=0)
    np.testing.assert_allclose(phi, 0.0, atol=1e-12)
    np.testing.assert_allclose(phid, 0.0, atol=1e-12)


def test_forward_kinematics_inverts_inverse_kinematics(case, fk_pair):
    """``forward_kinematics(inverse_kinematics(p)) = p`` with all encoders and with a subset.

    Tolerance 1e-10 m: 12 Levenberg-Marquardt steps from ``home`` converge quadratically (the
    observed error is ~1e-16 m); 1e-10 m is far below the encoder resolution (~5e-4 m) yet far
    above rounding.
    """
    robot, points, subset = case
    fk, fk_subset = fk_pair
    theta = jax.jit(jax.vmap(lambda p: inverse_kinematics(robot, p)))(points)
    np.testing.assert_allclose(fk(theta), points, rtol=0, atol=1e-10)
    if robot.n > robot.d:
        np.testing.assert_allclose(fk_subset(theta[:, list(subset)]), points, rtol=0, atol=1e-10)


def _linear_bound(robot, p, cables, half_quantum_length):
    """Linearised worst-case position error for length errors ``|dl_i| <= r_i Delta_i / 2``.

    ``dp = U^+ dl`` with ``U`` the rows ``u_i^T`` of the cables used, so
    ``|dp| <= ||U^+||_2 ||dl||_2 <= sqrt(n_e) max_i(r_i Delta_i / 2) / sigma_min(U)``.
    """
    v = np.asarray(p)[None, :] - np.asarray(robot.exit_points)[list(cables)]
    u = v / np.linalg.norm(v, axis=1, keepdims=True)
    sigma_min = np.linalg.svd(u, compute_uv=False)[-1]
    return np.sqrt(len(cables)) * half_quantum_length / sigma_min


def test_forward_kinematics_with_quantized_angles(case, fk_pair):
    """Quantized angles give a position error of the order of the quantum ``r Delta``.

    Two references: the linearised worst-case bound of :func:`_linear_bound` (allowed 5% over
    it for the second-order terms, which are ~(r Delta)^2 / l, and the LM's exact convergence)
    and the SPEC's "a few r Delta": < 3 r Delta with every encoder or a subset of ``d`` (a
    subset is solved exactly, so the error is the full linear map of the length errors; the
    observed worst case is ~1.6 r Delta on the paper robot, ~0.5 r Delta with all encoders).
    """
    robot, points, subset = case
    fk, fk_subset = fk_pair
    theta = jax.jit(jax.vmap(lambda p: inverse_kinematics(robot, p)))(points)
    theta_q = encoder_quantize(robot, theta)
    r_delta = float(jnp.max(robot.winch_radius * encoder_quantum(robot)))
    runs = [(tuple(range(robot.n)), fk(theta_q))]
    if robot.n > robot.d:
        runs.append((subset, fk_subset(theta_q[:, list(subset)])))
    for cables, estimate in runs:
        error = np.linalg.norm(np.asarray(estimate) - np.asarray(points), axis=1)
        bounds = np.array([_linear_bound(robot, p, cables, r_delta / 2) for p in points])
        assert np.all(error <= 1.05 * bounds), (cables, error / r_delta, bounds / r_delta)
        assert error.max() < 3 * r_delta, (cables, error.max() / r_delta)
        assert error.max() > 1e-3 * r_delta  # the quantization did reach the estimate


@pytest.fixture(scope="module")
def fk_solve(case):
    """Jitted, vmapped :func:`forward_kinematics_solve` with every encoder (30 steps)."""
    robot, _, _ = case
    return jax.jit(jax.vmap(lambda th: forward_kinematics_solve(robot, th)))


def test_forward_kinematics_solve_reports_its_residual(case, fk_solve):
    """The residual is ~0 for exact angles, within ``r Delta / 2`` for quantized ones (each
    length is off by at most that, and least squares can only do better), and large for angles
    that fit no position (one encoder 20 counts off; only where ``n > d`` is that detectable).

    Observed: exact 2.5e-16 m; quantized up to 0.33 r Delta; offset at least 4.6 r Delta.
    """
    robot, points, _ = case
    theta = jax.jit(jax.vmap(lambda p: inverse_kinematics(robot, p)))(points)
    exact = fk_solve(theta)
    assert exact.position.shape == points.shape and np.all(exact.iterations == 30)
    np.testing.assert_allclose(exact.position, points, rtol=0, atol=1e-10)
    assert float(jnp.max(exact.residual)) < 1e-12
    r_delta = float(jnp.max(robot.winch_radius * encoder_quantum(robot)))
    quantized = fk_solve(encoder_quantize(robot, theta))
    assert float(jnp.max(quantized.residual)) <= 0.5 * r_delta
    # the plain wrapper is the solver's position
    np.testing.assert_array_equal(
        jax.vmap(lambda th: forward_kinematics(robot, th, iterations=30))(theta), exact.position
    )
    if robot.n > robot.d:
        offset = theta.at[:, 0].add(20 * float(encoder_quantum(robot)[0]))
        assert float(jnp.min(fk_solve(offset).residual)) > 2 * r_delta


def test_mirror_of_coplanar_exit_points_is_consistent():
    """The paper robot's exit points are coplanar (z = 1.89 m): the reflection of a position
    through that plane has the same cable lengths, so the residual cannot tell it apart. Started
    above the plane the solver lands on the mirror, from ``home`` (below) on the position;
    hence :func:`jaxcdpr.estimation.estimate_log` always starts from ``home``."""
    robot = paper_robot()
    p = jnp.array([0.7, 0.9, 1.2])
    mirror = p.at[2].set(2 * 1.89 - p[2])
    theta = inverse_kinematics(robot, p)
    below = forward_kinematics_solve(robot, theta)
    above = forward_kinematics_solve(robot, theta, p_init=mirror + 0.05)
    np.testing.assert_allclose(below.position, p, atol=1e-10)
    np.testing.assert_allclose(above.position, mirror, atol=1e-10)
    assert float(below.residual) < 1e-12 and float(above.residual) < 1e-12
