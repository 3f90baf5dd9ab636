"""Rotations (jaxcdpr.rotations) against textbook formulas: Rodrigues, hand rotations, jacfwd."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxcdpr import rotations as rot


def _rodrigues(v):
    """Rotation matrix of a rotation vector by Rodrigues' formula (numpy, the reference)."""
    v = np.asarray(v, float)
    a = np.linalg.norm(v)
    k = v / a
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * kx @ kx


def test_exp_log_round_trip_and_matrix():
    rng = np.random.default_rng(0)
    exp, log, matrix = (jax.jit(f) for f in (rot.quat_from_rotvec, rot.rotvec_from_quat,
                                               rot.quat_to_matrix))  # fmt: skip
    for scale in (1e-7, 1e-3, 0.5, 3.0):
        v = rng.normal(size=3)
        v = scale * v / np.linalg.norm(v)
        q = exp(jnp.asarray(v))
        np.testing.assert_allclose(float(jnp.linalg.norm(q)), 1.0, rtol=0, atol=1e-15)
        # achieved ~1e-16 relative
        np.testing.assert_allclose(log(q), v, rtol=1e-12, atol=1e-18)
        r = np.asarray(matrix(q))
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-14)  # achieved 4e-16
        np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-14)
        np.testing.assert_allclose(r, _rodrigues(v), atol=1e-14)  # achieved 3e-16
    # The shortest rotation: q and -q give the same vector; the norm of q does not matter.
    q = rot.quat_from_rotvec(jnp.asarray([0.3, -0.2, 0.1]))
    np.testing.assert_allclose(rot.rotvec_from_quat(-2.0 * q), rot.rotvec_from_quat(q), atol=1e-15)
    np.testing.assert_allclose(rot.quat_to_matrix(3.0 * q), rot.quat_to_matrix(q), atol=1e-15)


def test_hamilton_product_composes_matrices_and_rate_is_the_derivative():
    a = rot.quat_from_rotvec(jnp.asarray([0.4, 0.1, -0.7]))
    b = rot.quat_from_rotvec(jnp.asarray([-1.0, 0.5, 0.2]))
    np.testing.assert_allclose(
        rot.quat_to_matrix(rot.quat_multiply(a, b)),
        rot.quat_to_matrix(a) @ rot.quat_to_matrix(b),
        atol=1e-15,
    )
    # qdot = 0.5 [0, w] (x) q with w in the world frame: Rdot = [w]x R (central differences
    # of the exact integration exp(w t) (x) q).
    w = jnp.asarray([0.3, -1.2, 0.8])
    h = 1e-6
    step = jax.jit(rot.quat_integrate)
    qdot_fd = (step(a, w, h) - step(a, w, -h)) / (2 * h)
    np.testing.assert_allclose(rot.quat_rate(a, w), qdot_fd, atol=1e-10)  # achieved 5e-11
    rdot = jax.jit(jax.jacfwd(rot.quat_to_matrix))(a) @ rot.quat_rate(a, w)
    np.testing.assert_allclose(rdot, rot.skew(w) @ rot.quat_to_matrix(a), atol=1e-14)
    np.testing.assert_allclose(jnp.dot(rot.quat_rate(a, w), a), 0.0, atol=1e-16)


def test_gradients_finite_at_zero_rotation():
    zero = jnp.zeros(3)
    ident = jnp.asarray([1.0, 0.0, 0.0, 0.0])

    @jax.jit
    def derivatives():
        def round_trip(v):
            return jnp.sum(rot.rotvec_from_quat(rot.quat_from_rotvec(v)) ** 2)

        def error(v):
            return jnp.sum(rot.orientation_error(rot.quat_from_rotvec(v), ident))

        return (jax.jacfwd(rot.quat_from_rotvec)(zero), jax.jacfwd(rot.rotvec_from_quat)(ident),
                jax.grad(round_trip)(zero), jax.grad(error)(zero))  # fmt: skip

    jac, jlog, g_round, g_error = derivatives()
    np.testing.assert_allclose(jac, np.vstack([np.zeros((1, 3)), 0.5 * np.eye(3)]), atol=0)
    assert np.all(np.isfinite(jlog))
    np.testing.assert_allclose(jlog[:, 1:], 2.0 * np.eye(3), atol=0)
    assert np.all(np.isfinite(g_round))
    np.testing.assert_allclose(g_error, np.ones(3), atol=1e-15)
    # The series and the closed form agree across the switch (continuity of exp and log).
    a = np.sqrt([0.99e-4, 1.01e-4])
    v = jnp.asarray(np.stack([a, 0 * a, 0 * a], 1))
    ref = np.stack([np.cos(a / 2), np.sin(a / 2), 0 * a, 0 * a], 1)
    np.testing.assert_allclose(jax.jit(rot.quat_from_rotvec)(v), ref, rtol=1e-12, atol=1e-15)


def test_orientation_error_against_a_hand_rotation():
    # Estimate: 30 deg about z. Truth: a further 10 deg about the world x axis, applied after
    # (R_true = Rx(10 deg) R_est), so R_true R_est^T = Rx(10 deg): the error is (10 deg, 0, 0).
    c, s = np.cos(np.radians(15)), np.sin(np.radians(15))
    q_est = jnp.asarray([c, 0.0, 0.0, s])
    c, s = np.cos(np.radians(5)), np.sin(np.radians(5))
    q_x = jnp.asarray([c, s, 0.0, 0.0])
    q_true = rot.quat_multiply(q_x, q_est)
    err = rot.orientation_error(q_true, q_est)
    np.testing.assert_allclose(err, [np.radians(10), 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(rot.orientation_error(q_est, q_est), 0.0, atol=0)
    # Planar: the angle error wraps, and rotation_2d is a rotation by phi.
    np.testing.assert_allclose(rot.angle_error(3.0, -3.0), 6.0 - 2 * np.pi, atol=1e-15)
    np.testing.assert_allclose(rot.rotation_2d(np.pi / 2) @ jnp.asarray([1.0, 0.0]), [0, 1],
                               atol=1e-16)  # fmt: skip


def test_vmap_and_jit():
    vs = jnp.asarray(np.random.default_rng(1).normal(size=(5, 3)))

    @jax.jit
    def batch(vs):
        qs = jax.vmap(rot.quat_from_rotvec)(vs)
        return jax.vmap(rot.rotvec_from_quat)(qs), jax.vmap(rot.quat_to_matrix)(qs)

    back, mats = batch(vs)
    np.testing.assert_allclose(back, vs, rtol=1e-12)
    assert mats.shape == (5, 3, 3)
