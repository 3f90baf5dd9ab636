"""The rigid multiplier models' analytic tangent Jacobian (jaxcdpr.formulations.rigid_jacobian)
against jax.jacfwd, and the rigid observers' transition built on it against one jax.jacfwd of
the whole prediction (a formulation without an analytic Jacobian takes that path)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr as cd
from jaxcdpr import platforms as pf
from jaxcdpr import rigid_observer as ro
from jaxcdpr.formulations import (
    PENALTY,
    UDWADIA_KALABA,
    UDWADIA_KALABA_PINV,
    BaumgarteParams,
    Formulation,
    PenaltyParams,
    rigid_penalty_accel,
    rigid_udwadia_kalaba_accel,
)
from jaxcdpr.formulations.rigid_jacobian import (
    moved_pose,
    rigid_penalty_tangent_jacobian,
    rigid_tangent_linearizer,
    rigid_udwadia_kalaba_tangent_jacobian,
)
from jaxcdpr.options import options_for
from jaxcdpr.robot_files import load_robot

MODELS = (
    (rigid_penalty_accel, rigid_penalty_tangent_jacobian, PenaltyParams()),
    (rigid_udwadia_kalaba_accel, rigid_udwadia_kalaba_tangent_jacobian, BaumgarteParams()),
)


def _state(robot, seed=0, slip=0.1):
    """A state away from rest: a moved pose, a twist, winch speeds and angles off the cables'
    (``slip``: the constraints violated, as in a filter's prior)."""
    rng = np.random.default_rng(seed)
    t, n = robot.twist_size, robot.n
    pose = moved_pose(robot, pf.rest_pose(robot), jnp.asarray(0.05 * rng.normal(size=t)))
    if robot.d == 3:
        pose = pose.at[3:7].set(pose[3:7] / jnp.linalg.norm(pose[3:7]))
    x = ro.rigid_state(robot, pose, jnp.asarray(0.3 * rng.normal(size=t)))
    nv = robot.num_velocities
    x = x.at[t:nv].add(jnp.asarray(slip * rng.normal(size=n)))
    x = x.at[nv + robot.pose_size :].add(jnp.asarray(1e-3 * rng.normal(size=n)))
    return x, jnp.asarray(rng.normal(size=n))


def _with_friction(robot):
    n = robot.n
    return dataclasses.replace(
        robot, friction_coulomb=jnp.full((n,), 0.02), friction_viscous=jnp.full((n,), 1e-3)
    )


SLOW = pytest.mark.slow


@pytest.mark.parametrize(
    ("name", "payload"),
    [
        ("planar_4cable_bar", True),  # CI time: the spatial robots in the transition's test
        pytest.param("spatial_8cable_rigid", True, marks=SLOW),
        pytest.param("planar_4cable_bar", False, marks=SLOW),
        pytest.param("spatial_8cable_rigid", False, marks=SLOW),
        pytest.param("spatial_8cable_suspended_rigid", False, marks=SLOW),
        pytest.param("spatial_8cable_suspended_rigid", True, marks=SLOW),
    ],
)
def test_tangent_jacobian_matches_jacfwd(name, payload):
    robot = _with_friction(load_robot(name))
    if payload:  # first_moment set: the coupled mass matrix, the weight's moment
        robot = pf.point_payload(robot, 0.4, jnp.full((robot.d,), 0.03))
    assert (robot.first_moment is not None) == payload
    x, tau = _state(robot)
    nv = robot.num_velocities
    q, qd = x[nv:], x[:nv]
    for accel, linearize, params in MODELS:

        def moved(delta, accel=accel, params=params):
            y = ro.retract(robot, x, delta)
            return accel(robot, params, y[nv:], y[:nv], tau)

        ref = jax.jit(jax.jacfwd(moved))(jnp.zeros((2 * nv,)))
        value, jac = jax.jit(linearize)(robot, params, q, qd, tau)
        assert jac.shape == (nv, 2 * nv)
        plain = jax.jit(accel)(robot, params, q, qd, tau)
        scale = np.max(np.abs(plain))
        # two different computations (one Cholesky inverse against LU): achieved 7e-15
        np.testing.assert_allclose(value, plain, rtol=0, atol=1e-12 * scale)
        # achieved 1.2e-15 of the largest entry on every robot, with and without a payload
        np.testing.assert_allclose(jac, ref, rtol=0, atol=1e-12 * np.max(np.abs(ref)))


def test_linearizer_dispatch():
    assert rigid_tangent_linearizer(PENALTY) is rigid_penalty_tangent_jacobian
    assert rigid_tangent_linearizer(UDWADIA_KALABA) is rigid_udwadia_kalaba_tangent_jacobian
    assert rigid_tangent_linearizer(UDWADIA_KALABA_PINV) is None
    assert rigid_tangent_linearizer(Formulation("mine", PENALTY.accel)) is None


def _jacfwd_options(opts):
    """The same observer with its accelerations as a formulation without an analytic
    Jacobian: the transition then takes one jax.jacfwd of the whole prediction."""
    return dataclasses.replace(opts, formulation=Formulation("jacfwd", opts.model.accel))


@pytest.mark.parametrize(
    ("name", "observer", "augment", "linearization"),
    [
        ("spatial_8cable_rigid", "EKF-P", "none", "exact"),
        pytest.param(
            "spatial_8cable_suspended_rigid", "EKF-P", "friction,cable-length", "exact", marks=SLOW
        ),  # fmt: skip
        ("planar_4cable_bar", "EKF-UK", "none", "approximate"),
        pytest.param("spatial_8cable_rigid", "EKF-UK", "payload-com", "exact", marks=SLOW),
        pytest.param("spatial_8cable_rigid", "EKF-P", "payload", "approximate", marks=SLOW),
        pytest.param("planar_4cable_bar", "EKF-P", "torque-bias", "exact", marks=SLOW),
    ],
)
def test_transition_matches_jacfwd(name, observer, augment, linearization):
    robot = load_robot(name)
    opts = options_for(observer, augment=augment, linearization=linearization)
    params = cd.default_params(robot, opts, 1e-3)
    x, tau = _state(robot, seed=3)
    extra = ro.mean_size(robot, opts) - x.shape[0]
    x = jnp.concatenate([x, jnp.asarray(0.01 * np.random.default_rng(4).normal(size=extra))])
    mean, F, tensions = jax.jit(lambda x: ro.rigid_transition(robot, opts, params, x, tau))(x)
    slow = _jacfwd_options(opts)
    mean0, F0, tensions0 = jax.jit(lambda x: ro.rigid_transition(robot, slow, params, x, tau))(x)
    nt = ro.tangent_size(robot, opts)
    assert F.shape == (nt, nt)
    # two different computations: achieved 8.7e-16 of the largest entry (F), 7.7e-16 (mean,
    # tensions) over these cases and the other augmentations
    np.testing.assert_allclose(F, F0, rtol=0, atol=1e-12 * np.max(np.abs(F0)))
    np.testing.assert_allclose(mean, mean0, rtol=0, atol=1e-12 * np.max(np.abs(mean0)))
    np.testing.assert_allclose(tensions, tensions0, rtol=0, atol=1e-12 * np.max(np.abs(tensions0)))
    if linearization == "approximate":
        nv = robot.num_velocities
        assert np.all(np.asarray(F[:nv, nv : ro.tangent_size(robot)]) == 0.0)


def test_float32_smoke():
    robot = load_robot("spatial_8cable_rigid")
    x, tau = _state(robot, seed=5)
    nv = robot.num_velocities
    value, jac = jax.jit(rigid_penalty_tangent_jacobian)(
        robot, PenaltyParams(), x[nv:], x[:nv], tau
    )
    robot32 = jax.tree.map(
        lambda a: a.astype(jnp.float32) if jnp.issubdtype(a.dtype, jnp.floating) else a, robot
    )
    x32, tau32 = x.astype(jnp.float32), tau.astype(jnp.float32)
    params32 = PenaltyParams(*(jnp.float32(p) for p in PenaltyParams()))
    v32, j32 = jax.jit(rigid_penalty_tangent_jacobian)(robot32, params32, x32[nv:], x32[:nv], tau32)
    assert v32.dtype == jnp.float32 and j32.dtype == jnp.float32
    # float32 against float64: achieved 2e-5 of the largest entry (the penalty's stiff scale)
    np.testing.assert_allclose(v32, value, rtol=0, atol=1e-3 * np.max(np.abs(value)))
    np.testing.assert_allclose(j32, jac, rtol=0, atol=1e-3 * np.max(np.abs(jac)))


def test_vmap():
    robot = load_robot("spatial_8cable_rigid")
    opts = options_for("EKF-P")
    params = cd.default_params(robot, opts, 1e-3)
    xs = jnp.stack([_state(robot, seed=s)[0] for s in range(3)])
    tau = _state(robot, seed=0)[1]
    step = jax.jit(jax.vmap(lambda x: ro.rigid_transition(robot, opts, params, x, tau)[1]))
    Fs = step(xs)
    one = jax.jit(lambda x: ro.rigid_transition(robot, opts, params, x, tau)[1])
    for i in range(3):
        F = one(xs[i])
        # vmap against one state: achieved 0 to 4e-16 of the largest entry
        np.testing.assert_allclose(Fs[i], F, rtol=0, atol=1e-12 * np.max(np.abs(F)))


@SLOW
def test_grad_through_a_short_run():
    robot = load_robot("spatial_8cable_rigid")
    opts = options_for("EKF-P")
    params = cd.default_params(robot, opts, 1e-3)
    tau = _state(robot, seed=0)[1]
    x0 = ro.rigid_state(robot, pf.rest_pose(robot))
    state = cd.filter_init(robot, opts, params, x0)
    thetas = jnp.tile(x0[-robot.n :], (4, 1)) + 1e-3
    taus = jnp.tile(tau, (4, 1))

    def loss(omega):
        p = dataclasses.replace(params, formulation=params.formulation._replace(omega=omega))
        run = cd.filter_run(robot, opts, p, state, thetas, taus)[1]
        return jnp.sum(run.means**2)

    g = jax.jit(jax.grad(loss))(params.formulation.omega)
    assert np.isfinite(float(g)) and float(g) != 0.0
