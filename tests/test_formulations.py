"""The DAE-to-ODE formulations against each other, against the simulator, and against physics.

References: the projection model (exact minimal-coordinate dynamics) at consistent states; the
Udwadia-Kalaba limit of the penalty formulation; the "real system" of the simulator along the
paper's motion; a linear-stability argument for forward Euler; conservation of energy; statics
solved by hand with NumPy; finite differences for gradients; float64 for float32.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcdpr.formulations import (
    BaumgarteParams,
    PenaltyParams,
    baumgarte_rhs,
    cable_tensions,
    join_state,
    penalty_accel,
    projection_accel,
    projection_minimal_accel,
    split_state,
    udwadia_kalaba_accel,
    udwadia_kalaba_phohomsiri_accel,
    vector_field,
)
from jaxcdpr.integrators import explicit_euler, rk4
from jaxcdpr.kinematics import (
    constraint_jacobian,
    constraints,
    lift,
)
from jaxcdpr.robot import mass_diagonal, scale_masses

uk_cholesky = functools.partial(udwadia_kalaba_accel, method="cholesky")

#: id -> (accel, default params). The redundant ones use the SPEC's tuning (alpha = 1e5,
#: xi = 1, omega = 50; chi = phi = 50).
FORMULATIONS = {
    "projection": (projection_accel, None),
    "penalty": (penalty_accel, PenaltyParams(1e5, 1.0, 50.0)),
    "uk_pinv": (udwadia_kalaba_accel, BaumgarteParams(50.0, 50.0)),
    "uk_cholesky": (uk_cholesky, BaumgarteParams(50.0, 50.0)),
    "ukp": (udwadia_kalaba_phohomsiri_accel, BaumgarteParams(50.0, 50.0)),
}
ALL = sorted(FORMULATIONS)
EXACT_UK = ["uk_pinv", "uk_cholesky", "ukp"]  # exact at consistent states
ALPHAS = (1e4, 1e6, 1e8)


# --------------------------------------------------------------------------------------------
# States


@pytest.fixture(scope="module")
def states(paper_robot):
    """Six random consistent states of the paper robot (``lift`` of random ``p, pd``) and random
    torques around the holding torques (tensions 5-25 N)."""
    rng = np.random.default_rng(0)
    p = rng.uniform([0.5, 0.5, 0.6], [1.3, 1.2, 1.5], size=(6, 3))
    pd = rng.normal(scale=0.4, size=(6, 3))
    q, qd = jax.vmap(lambda a, b: lift(paper_robot, a, b))(jnp.asarray(p), jnp.asarray(pd))
    tau = jnp.asarray(-0.05 * rng.uniform(5.0, 25.0, size=(6, 4)))
    return q, qd, tau


@pytest.fixture(scope="module")
def violated_states(states):
    """The same states pushed off the constraints: angle errors of ~1e-2 rad (length errors of
    ~5e-4 m) and rate errors of ~0.1 rad/s, plus position-velocity errors of ~1 cm/s."""
    q, qd, tau = states
    rng = np.random.default_rng(1)
    dq = rng.normal(scale=[0.0] * 3 + [1e-2] * 4, size=q.shape)
    dqd = rng.normal(scale=[1e-2] * 3 + [1e-1] * 4, size=qd.shape)
    return q + dq, qd + dqd, tau


@functools.partial(jax.jit, static_argnames="accel")
def _batched(accel, robot, params, q, qd, tau):
    """``accel`` over a batch of states (compiled once per formulation and shape)."""
    return jax.vmap(lambda a, b, c: accel(robot, params, a, b, c))(q, qd, tau)


@jax.jit
def _jacobians(robot, q):
    return jax.vmap(lambda a: constraint_jacobian(robot, a))(q)


def _penalty_uk_gap_bound(robot, jac, lam_uk, alpha):
    """Bound on ``|qdd_penalty - qdd_UK|`` for the same ``(q, qd, tau)`` and ``chi = xi omega``,
    ``phi = omega``.

    With ``A = J M^-1 J^T`` both solve for multipliers with the same right-hand side ``r``:
    ``lambda_UK = A^-1 r``, ``lambda_P = (A + I / alpha)^-1 r``, so
    ``lambda_UK - lambda_P = (A + I/alpha)^-1 A^-1 r / alpha`` and, ``A`` being SPD,
    ``|qdd_P - qdd_UK| <= ||M^-1 J^T|| ||A^-1|| |lambda_UK| / alpha``.
    """
    minv = 1.0 / np.asarray(mass_diagonal(robot))
    a = (jac * minv) @ jac.T
    return (
        np.linalg.norm(minv[:, None] * jac.T, 2)
        * np.linalg.norm(np.linalg.inv(a), 2)
        * np.linalg.norm(lam_uk)
        / alpha
    )


def _uk_multipliers(robot, jac, qdd, tau):
    """``lambda`` with ``M qdd + J^T lambda = f`` (least squares in NumPy: independent of the
    library's :func:`multipliers`)."""
    f = np.concatenate([float(robot.mass) * np.asarray(robot.gravity), np.asarray(tau)])
    residual = f - np.asarray(mass_diagonal(robot)) * np.asarray(qdd)
    return np.linalg.lstsq(jac.T, residual, rcond=None)[0]


# --------------------------------------------------------------------------------------------
# Agreement at a state


@pytest.mark.parametrize("name", EXACT_UK)
def test_uk_equals_projection_at_consistent_states(paper_robot, states, name):
    """At ``Phi = 0, J qd = 0`` the Baumgarte terms vanish and UK (both solvers) and UKP give
    the exact constrained acceleration, that of the projection model.

    Tolerance 1e-10 of the largest acceleration (~130 rad/s^2): two exact formulas for the
    same quantity, observed to agree to ~1e-13 relative.
    """
    q, qd, tau = states
    accel, params = FORMULATIONS[name]
    reference = _batched(projection_accel, paper_robot, None, q, qd, tau)
    got = _batched(accel, paper_robot, params, q, qd, tau)
    scale = float(jnp.max(jnp.abs(reference)))
    np.testing.assert_allclose(got, reference, rtol=0, atol=1e-10 * scale)


def _assert_penalty_converges(robot, reference, q, qd, tau, xi, omega):
    """Penalty ``(alpha, xi, omega)`` vs the reference accelerations (its alpha -> inf limit)
    for alpha in 1e4, 1e6, 1e8: below the bound of :func:`_penalty_uk_gap_bound` (allowed 1%
    for rounding) at every state, and shrinking by over 50x per 100x of alpha (1/alpha: 100x).
    """
    reference = np.asarray(reference)
    jac = np.asarray(_jacobians(robot, q))
    lam = [_uk_multipliers(robot, jac[k], reference[k], tau[k]) for k in range(q.shape[0])]
    gaps = []
    for alpha in ALPHAS:
        pen = np.asarray(
            _batched(penalty_accel, robot, PenaltyParams(alpha, xi, omega), q, qd, tau)
        )
        gap = np.linalg.norm(pen - reference, axis=1)
        bound = np.array(
            [_penalty_uk_gap_bound(robot, j, m, alpha) for j, m in zip(jac, lam, strict=True)]
        )
        assert np.all(gap <= 1.01 * bound), (alpha, gap / bound)
        gaps.append(gap.max())
    assert gaps[0] / gaps[1] > 50 and gaps[1] / gaps[2] > 50, gaps


def test_penalty_approaches_projection_as_one_over_alpha(paper_robot, states):
    """At consistent states the penalty accelerations tend to the projection model's as
    ``1 / alpha`` (the UK limit equals the projection model there); see
    :func:`_assert_penalty_converges`.
    """
    q, qd, tau = states
    reference = _batched(projection_accel, paper_robot, None, q, qd, tau)
    _assert_penalty_converges(paper_robot, reference, q, qd, tau, 1.0, 50.0)


@pytest.mark.parametrize("uk_name", ["uk_pinv", "uk_cholesky", "ukp"])
def test_penalty_alpha_to_infinity_is_uk(paper_robot, states, violated_states, uk_name):
    """With ``chi = xi omega`` and ``phi = omega`` the penalty formulation tends to UK as
    ``alpha -> inf`` as ``1 / alpha``, also off the constraints (``Phi != 0``, ``J qd != 0``),
    where the Baumgarte terms are active. ``xi = 0.7`` so that ``chi != phi``.
    """
    xi, omega = 0.7, 50.0
    uk_accel, _ = FORMULATIONS[uk_name]
    for q, qd, tau in (states, violated_states):
        uk = _batched(uk_accel, paper_robot, BaumgarteParams(xi * omega, omega), q, qd, tau)
        _assert_penalty_converges(paper_robot, uk, q, qd, tau, xi, omega)


def test_violated_states_do_violate(paper_robot, violated_states):
    """Guard for the test above: the perturbed states are really off the constraints."""
    q, qd, _ = violated_states
    phi = jax.vmap(lambda a: constraints(paper_robot, a))(q)
    phid = jnp.einsum("kij,kj->ki", _jacobians(paper_robot, q), qd)
    assert float(jnp.min(jnp.max(jnp.abs(phi), axis=1))) > 1e-4
    assert float(jnp.min(jnp.max(jnp.abs(phid), axis=1))) > 1e-3


# --------------------------------------------------------------------------------------------
# Along the paper motion


#: Every open-loop run below has this many steps (the paper motion's 2 s at 1 ms), so that
#: ``_replay`` compiles once per formulation and scheme.
STEPS = 2000


@functools.partial(jax.jit, static_argnames=("accel", "scheme"))
def _replay(robot, accel, params, x0, taus, dt, scheme, substeps):
    """Integrate ``accel`` open loop under the sampled torques (each held over its sample):
    RK4 with one step per sample, or forward Euler with ``substeps`` steps per sample.
    Returns the states at the samples, ``(len(taus) + 1, 2 (d + n))``."""
    field = vector_field(accel, robot, params)
    if scheme == "rk4":
        step = rk4(field, dt)
    else:
        euler = explicit_euler(field, dt / substeps)

        def step(x, u):
            return jax.lax.fori_loop(0, substeps, lambda _, y: euler(y, u), x)

    def body(x, u):
        x = step(x, u)
        return x, x

    _, xs = jax.lax.scan(body, x0, taus)
    return jnp.concatenate([x0[None], xs])


def _replay_paper(paper_run, accel, params, scheme="rk4", substeps=1):
    """Replay the simulator's applied torques from its initial state; ``q`` and the
    simulator's ``q`` over the samples."""
    robot, _, result, dt = paper_run
    assert result.tau.shape[0] == STEPS + 1
    x0 = join_state(result.qd[0], result.q[0])
    _, q = split_state(_replay(robot, accel, params, x0, result.tau[:-1], dt, scheme, substeps))
    return q, result.q


@pytest.mark.parametrize("name", ALL)
def test_rk4_replay_matches_simulator(paper_run, name):
    """Each formulation, fed the torques the simulator applied (2 s paper motion, open loop,
    RK4 at dt = 1 ms), reproduces the simulator's ``q`` (projection model, RK4, 10 substeps).

    Tolerances: 1e-10 m on ``p`` and 1e-8 rad on ``theta`` for the exact models (projection,
    UK, UKP): both integrations are 4th order and the Baumgarte terms only act on drift
    (observed 8e-13 m, 1e-10 rad). Penalty: ``3e-3 / alpha`` m and ``0.3 / alpha`` rad for
    alpha = 1e4, 1e6, 1e8: the penalty model itself is off by O(1/alpha) (observed
    1.0e-3 / alpha m and 7e-2 / alpha rad at every alpha), and the gap must shrink over 10x
    per 100x of alpha.
    """
    accel, params = FORMULATIONS[name]
    if name != "penalty":
        q, q_ref = _replay_paper(paper_run, accel, params)
        assert float(jnp.max(jnp.abs(q[:, :3] - q_ref[:, :3]))) < 1e-10
        assert float(jnp.max(jnp.abs(q[:, 3:] - q_ref[:, 3:]))) < 1e-8
        return
    gaps = []
    for alpha in ALPHAS:
        q, q_ref = _replay_paper(paper_run, accel, params._replace(alpha=alpha))
        gap_p = float(jnp.max(jnp.abs(q[:, :3] - q_ref[:, :3])))
        gap_theta = float(jnp.max(jnp.abs(q[:, 3:] - q_ref[:, 3:])))
        assert gap_p < 3e-3 / alpha, (alpha, gap_p)
        assert gap_theta < 0.3 / alpha, (alpha, gap_theta)
        gaps.append(gap_p)
    assert gaps[0] > 10 * gaps[1] > 100 * gaps[2], gaps


def _length_violation(robot, q):
    """``max |(||p - a_i|| - (l0_i + r_i theta_i))|`` over time and cables, m (NumPy)."""
    q = np.asarray(q)
    p, theta = q[:, : robot.d], q[:, robot.d :]
    lengths = np.linalg.norm(p[:, None, :] - np.asarray(robot.exit_points)[None], axis=-1)
    wound = np.asarray(robot.l0) + np.asarray(robot.winch_radius) * theta
    return float(np.max(np.abs(lengths - wound)))


@pytest.mark.parametrize("name", ["penalty", "uk_pinv"])
def test_euler_replay_first_order_and_bounded_drift(paper_run, name):
    """Forward Euler (the observers' scheme) over the 2 s paper motion, open loop.

    - The gap to the simulator is bounded: < 2e-3 m at dt = 1 ms (observed 6.7e-4 m; the open
      loop is undamped, so Euler's error accumulates over the 2000 steps), and it is first
      order: quartering the step (0.25 ms, the torques held as before) divides it by 3 to 5
      (observed 4.01).
    - Constraint drift stays bounded with the Baumgarte/penalty terms (omega = chi = phi = 50,
      xi = 1, alpha = 1e5): the length violation ``| ||p - a_i|| - (l0_i + r_i theta_i) |``
      stays below 1e-5 m over the whole motion at dt = 1 ms (observed 4.0e-6 m, under a
      hundredth of the encoder quantum r Delta = 5.2e-4 m).
    """
    robot = paper_run[0]
    accel, params = FORMULATIONS[name]
    gaps = []
    for substeps in (1, 4):
        q, q_ref = _replay_paper(paper_run, accel, params, "euler", substeps)
        gaps.append(float(jnp.max(jnp.abs(q[:, :3] - q_ref[:, :3]))))
        if substeps == 1:
            assert _length_violation(robot, q) < 1e-5
    assert gaps[0] < 2e-3, gaps
    assert 3.0 < gaps[0] / gaps[1] < 5.0, gaps


# --------------------------------------------------------------------------------------------
# Forward Euler stability of the constraint stabilisation


@pytest.mark.parametrize("omega_dt, grows", [(1.5, False), (2.5, True)])
@pytest.mark.parametrize("name", ["penalty", "uk_pinv"])
def test_euler_stability_of_constraint_stabilisation(paper_robot, name, omega_dt, grows):
    """Forward Euler needs ``omega dt < 2``.

    With ``xi = 1`` (penalty) or ``chi = phi = omega`` (UK) the violation obeys
    ``Phi'' + 2 omega Phi' + omega^2 Phi ~ 0``, a double eigenvalue at ``-omega``; Euler maps it
    to ``1 - omega dt`` (a Jordan block: times a factor growing like ``k``), inside the unit
    circle iff ``omega dt < 2``. From rest with length violations of 5e-5 to 1e-4 m, 20 Euler
    steps at dt = 1 ms: ``omega dt = 1.5`` (0.5 per step, 1e-6 in 20 steps before the ``k``
    factor) must shrink ``max |Phi|`` by over 100x, ``omega dt = 2.5`` (1.5 per step, 3e3)
    must grow it by over 100x (observed 6e-5x and 2.5e6x).
    """
    dt = 1e-3
    omega = omega_dt / dt
    accel, params = FORMULATIONS[name]
    params = (
        params._replace(xi=1.0, omega=omega)
        if name == "penalty"
        else params._replace(chi=omega, phi=omega)
    )
    p = jnp.array([0.9, 0.8, 1.0])
    q, _ = lift(paper_robot, p, jnp.zeros(3))
    q = q.at[3:].add(jnp.array([-1e-3, 2e-3, 1e-3, -2e-3]))
    tau = jnp.asarray(-np.asarray(paper_robot.winch_radius) * _static_tensions(paper_robot, p))
    x0 = join_state(jnp.zeros(7), q)
    # A run of STEPS (shares the compilation); only the first 20 steps are looked at (the
    # unstable run overflows later on).
    xs = _replay(paper_robot, accel, params, x0, jnp.broadcast_to(tau, (STEPS, 4)), dt, "euler", 1)
    phi = jax.vmap(lambda x: constraints(paper_robot, split_state(x)[1]))(xs[:21])
    ratio = float(jnp.max(jnp.abs(phi[20])) / jnp.max(jnp.abs(phi[0])))
    assert (ratio > 100.0) if grows else (ratio < 1e-2), ratio


# --------------------------------------------------------------------------------------------
# Energy and statics


def _static_tensions(robot, p):
    """Hand-solved statics ``m g - sum_i T_i u_i = 0`` (``u_i`` from exit point to mass): the
    minimum-norm solution of the 3 x 4 system, which must be all positive at these points."""
    a = np.asarray(robot.exit_points)
    v = np.asarray(p)[None, :] - a
    u = v / np.linalg.norm(v, axis=1, keepdims=True)
    weight = float(robot.mass) * np.asarray(robot.gravity)
    tensions = np.linalg.lstsq(u.T, weight, rcond=None)[0]
    np.testing.assert_allclose(u.T @ tensions, weight, atol=1e-12)
    assert np.all(tensions > 1.0), tensions
    return tensions


#: |E - E0| / (initial kinetic energy) allowed over 2 s (see the test's docstring).
ENERGY_TOL = {
    "projection": 1e-9,
    "penalty": 1e-5,
    "uk_pinv": 1e-7,
    "uk_cholesky": 1e-7,
    "ukp": 1e-7,
}


@pytest.mark.parametrize("name", ALL)
def test_energy_is_conserved(paper_robot, name):
    """Unforced, undamped motion under constant torques ``tau = -r T`` (holding torques at
    ``p = (0.9, 0.8, 1.0)``), starting with 0.45 m/s: the energy
    ``E = 1/2 qd^T M qd - m g . p - tau . theta`` is constant (constant torques do work
    ``tau . dtheta``, so ``-tau . theta`` is their potential). RK4 at dt = 1 ms over 2 s.

    Tolerances, relative to the initial kinetic energy (0.31 J; |E| itself is ~28 J): the
    projection model is conservative and smooth, RK4's error is ~1e-12 (allowed 1e-9). UK/UKP
    are exact on the constraint manifold; the Baumgarte terms only act on the integrator's
    drift (observed 4e-10, allowed 1e-7). The penalty model dissipates through its damping
    term and is wrong by O(1/alpha) at alpha = 1e5 (observed 1e-6, allowed 1e-5).
    """
    accel, params = FORMULATIONS[name]
    p = jnp.array([0.9, 0.8, 1.0])
    tau = jnp.asarray(-np.asarray(paper_robot.winch_radius) * _static_tensions(paper_robot, p))
    q, qd = lift(paper_robot, p, jnp.array([0.3, -0.2, 0.25]))
    x0 = join_state(qd, q)
    xs = _replay(paper_robot, accel, params, x0, jnp.broadcast_to(tau, (STEPS, 4)), 1e-3, "rk4", 1)
    v, c = (np.asarray(y) for y in split_state(xs))
    mdiag = np.asarray(mass_diagonal(paper_robot))
    weight = float(paper_robot.mass) * np.asarray(paper_robot.gravity)
    energy = 0.5 * np.sum(mdiag * v**2, axis=1) - c[:, :3] @ weight - c[:, 3:] @ np.asarray(tau)
    kinetic = 0.5 * np.sum(mdiag * v[0] ** 2)
    assert np.max(np.linalg.norm(c[:, :3] - c[0, :3], axis=1)) > 0.1  # it did move
    assert np.max(np.abs(energy - energy[0])) < ENERGY_TOL[name] * kinetic


@pytest.mark.parametrize("name", ALL)
def test_static_equilibrium(paper_robot, name):
    """Under the torques ``tau = -r T`` of hand-solved statics, at rest on the constraints
    (at ``P_i`` and at an off-centre point): zero acceleration, and ``cable_tensions`` (from
    each formulation's own accelerations) returns ``T``.

    Tolerances: 1e-10 m/s^2 and rad/s^2 for the exact models (rounding; gravity alone would
    give 9.81 m/s^2 and 200 rad/s^2) and 1e-9 N on ``T`` (~12 N). The penalty multipliers are
    ``(A + I/alpha)^-1 A lambda*`` with ``A = J M^-1 J^T``, off by
    ``|dlambda| <= |lambda*| / (alpha lambda_min(A))`` (~2e-7 relative at alpha = 1e5); the
    test bounds ``|dT| <= 2 max_i l_i |dlambda|`` and ``|qdd| <= ||M^-1 J^T|| |dlambda|``
    (allowed 1% over the bounds, for rounding).
    """
    accel, params = FORMULATIONS[name]
    points = jnp.asarray([(0.8875, 0.8425, 0.9450), (0.6, 1.1, 1.3)])
    tensions = np.stack([_static_tensions(paper_robot, p) for p in points])
    tau = jnp.asarray(-np.asarray(paper_robot.winch_radius) * tensions)
    q, qd = jax.vmap(lambda p: lift(paper_robot, p, jnp.zeros(3)))(points)
    # Tiled to the batch of six states used above, so the compiled ``_batched`` is reused.
    qdd = _batched(accel, paper_robot, params, *(jnp.tile(x, (3, 1)) for x in (q, qd, tau)))[:2]
    got = jax.vmap(lambda *a: cable_tensions(paper_robot, *a))(q, qd, qdd, tau)
    if name != "penalty":
        np.testing.assert_allclose(got, tensions, rtol=0, atol=1e-9)
        np.testing.assert_allclose(qdd, 0.0, rtol=0, atol=1e-10)
        return
    alpha = params.alpha
    minv = 1.0 / np.asarray(mass_diagonal(paper_robot))
    for k, jac in enumerate(np.asarray(_jacobians(paper_robot, q))):
        lengths = np.linalg.norm(
            np.asarray(points[k]) - np.asarray(paper_robot.exit_points), axis=1
        )
        lam_star = tensions[k] / (2.0 * lengths)
        a = (jac * minv) @ jac.T
        dlam = np.linalg.norm(lam_star) / (alpha * np.linalg.eigvalsh(a)[0])
        assert np.linalg.norm(got[k] - tensions[k]) <= 1.01 * 2.0 * lengths.max() * dlam
        assert np.linalg.norm(qdd[k]) <= 1.01 * np.linalg.norm(minv[:, None] * jac.T, 2) * dlam
        assert np.linalg.norm(qdd[k]) > 0.0  # the penalty model is not exact


# --------------------------------------------------------------------------------------------
# Massless winches


def test_ukp_with_massless_winches(paper_robot, states, violated_states):
    """With every ``Jm = 0`` (``M`` singular) UKP still runs, satisfies ``J qdd = b`` (also
    off the constraints, where ``b`` carries the Baumgarte terms) and, on the constraints,
    gives the end-effector accelerations of the projection model of the massless-winch robot.

    Tolerances 1e-10 of the largest ``|b|`` / acceleration: exact solutions, rounding only
    (observed ~1e-14 relative).
    """
    robot = dataclasses.replace(paper_robot, motor_inertia=jnp.zeros(4))
    params = BaumgarteParams(50.0, 50.0)
    q, qd, tau = states

    @jax.jit
    @jax.vmap
    def one(a, v, t):
        qdd = udwadia_kalaba_phohomsiri_accel(robot, params, a, v, t)
        return (
            qdd,
            constraint_jacobian(robot, a) @ qdd,
            baumgarte_rhs(robot, params, a, v),
            projection_minimal_accel(robot, a[:3], v[:3], t),
        )

    qdd, lhs, b, pdd = one(q, qd, tau)
    assert bool(jnp.all(jnp.isfinite(qdd)))
    np.testing.assert_allclose(lhs, b, rtol=0, atol=1e-10 * float(jnp.max(jnp.abs(b))))
    _, lhs_v, b_v, _ = one(*violated_states)
    np.testing.assert_allclose(lhs_v, b_v, rtol=0, atol=1e-10 * float(jnp.max(jnp.abs(b_v))))
    np.testing.assert_allclose(qdd[:, :3], pdd, rtol=0, atol=1e-10 * float(jnp.max(jnp.abs(pdd))))


# --------------------------------------------------------------------------------------------
# Transformations: jit, vmap, grad; float32


@functools.partial(jax.jit, static_argnames="accel")
def _over_robots(accel, robots, params, q, qd, tau):
    """``accel`` for a stack of robots (leading axis) times a batch of states."""

    def one_robot(robot):
        return jax.vmap(lambda a, b, c: accel(robot, params, a, b, c))(q, qd, tau)

    return jax.vmap(one_robot)(robots)


@pytest.mark.parametrize("name", ALL)
def test_jit_and_vmap_over_robots(paper_robot, states, name):
    """``vmap`` over a stack of robots with perturbed masses (:func:`scale_masses`, payload
    included, stacked leaf by leaf) gives the per-robot jitted results, which differ.

    Tolerance 1e-12 relative: the same arithmetic, batched or not.
    """
    accel, params = FORMULATIONS[name]
    q, qd, tau = states
    robots = [scale_masses(paper_robot, s, s, keep_weight=False) for s in (1.0, 1.05, 1.1)]
    loop = np.stack([_batched(accel, r, params, q, qd, tau) for r in robots])
    stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *robots)
    batched = _over_robots(accel, stacked, params, q, qd, tau)
    np.testing.assert_allclose(batched, loop, rtol=1e-12, atol=1e-12 * np.abs(loop).max())
    assert np.max(np.abs(loop[0] - loop[2])) > 1e-3  # the masses did matter


_WEIGHTS = np.linspace(0.5, 1.5, 7)


@functools.partial(jax.jit, static_argnames="accel")
def _scalar_and_grads(accel, robot, params, q, qd, tau):
    """A weighted sum ``s`` of the accelerations and its gradients with respect to the robot
    and the parameters (one compilation per formulation, reused for finite differences)."""

    def scalar(r, prm):
        return jnp.sum(_WEIGHTS * accel(r, prm, q, qd, tau))

    return jax.value_and_grad(scalar, argnums=(0, 1))(robot, params)


@pytest.mark.parametrize("name", ALL)
def test_gradients_are_finite_and_match_finite_differences(
    paper_robot, states, violated_states, name
):
    """``jax.grad`` of a scalar of the accelerations with respect to every tuning parameter
    (alpha, xi, omega; chi, phi) and to the mass and motor inertias: finite (no NaN) at a
    moving state, at rest (``qd = 0``) and off the constraints; and equal to central finite
    differences at the off-constraint state (where every parameter matters).

    Finite-difference tolerance 1e-6 relative: the central difference with a step of 1e-4
    relative has a truncation error ~(h^2 / 6) |d3s/dx3| ~ 1e-8 relative (observed 9e-9 on the
    mass) and a rounding error ~1e-16 |s| / h (s the scalar, ~100), which matters only for
    alpha, whose derivative is tiny (~1/alpha^2, 2e-8; observed 2e-7 relative).
    """
    accel, params = FORMULATIONS[name]
    q, qd, tau = states[0][1], states[1][1], states[2][1]
    qv, qdv = violated_states[0][1], violated_states[1][1]
    for a, b in ((q, qd), (q, jnp.zeros(7)), (qv, qdv)):
        _, (g_robot, g_params) = _scalar_and_grads(accel, paper_robot, params, a, b, tau)
        leaves = [g_robot.mass, g_robot.motor_inertia] + jax.tree.leaves(g_params)
        assert all(bool(jnp.all(jnp.isfinite(v))) for v in leaves), leaves

    def check(make, x0, derivative, rtol=1e-6):
        h = 1e-4 * abs(x0)
        up = _scalar_and_grads(accel, *make(x0 + h), qv, qdv, tau)[0]
        down = _scalar_and_grads(accel, *make(x0 - h), qv, qdv, tau)[0]
        fd = (float(up) - float(down)) / (2.0 * h)
        assert abs(float(derivative) - fd) <= rtol * abs(fd), (float(derivative), fd)

    _, (g_robot, g_params) = _scalar_and_grads(accel, paper_robot, params, qv, qdv, tau)
    check(
        lambda m: (
            dataclasses.replace(paper_robot, mass=jnp.asarray(m, paper_robot.mass.dtype)),
            params,
        ),
        float(paper_robot.mass),
        g_robot.mass,
    )
    jm = paper_robot.motor_inertia
    check(
        lambda j: (dataclasses.replace(paper_robot, motor_inertia=jm.at[0].set(j)), params),
        float(jm[0]),
        g_robot.motor_inertia[0],
    )
    if params is not None:
        for field, value, derivative in zip(params._fields, params, g_params, strict=True):
            # alpha's difference quotient is rounding-bound: |s| ~ 1e3 carries ~1e-12 of
            # rounding, against h |ds/dalpha| = 10 x 2.3e-8 (observed 2.1e-6 relative; the
            # derivative itself is unchanged to 1e-16 between LU and Cholesky solves).
            check(
                lambda v, field=field: (paper_robot, params._replace(**{field: v})),
                float(value),
                derivative,
                rtol=5e-6 if field == "alpha" else 1e-6,
            )


@pytest.mark.parametrize("name", ALL)
def test_float32(paper_robot, states, name):
    """Every formulation runs in float32 (robot leaves, state, torques and parameters cast)
    and stays close to float64 at the six random states (accelerations up to ~7 m/s^2 and
    ~130 rad/s^2).

    Tolerances. Projection: 1e-5 of the largest acceleration (float32 rounding ~6e-8 through
    the 3 x 3 solve of ``Mbar``; observed 2.6e-7). Redundant models: they evaluate
    ``Phi = ||p - a||^2 - (l0 + r theta)^2``, a cancellation that leaves
    ``dPhi ~ 3e-7 m^2`` (eps32 ~ 6e-8 on lengths of ~1.3 m, squared, and on the cast
    coordinates); the stabilisation adds ``phi^2 dPhi ~ 7.5e-4 m^2/s^2`` to the constraint
    right-hand side ``b``, which a winch turns into ``thetadd`` errors of
    ``~ phi^2 dPhi / (2 r l) ~ 6e-3 rad/s^2`` (observed 6-7e-3) and the heavy mass into
    ``~1e-5 m/s^2`` (observed 3e-5 to 9e-5): allowed 3e-2 rad/s^2 and 5e-4 m/s^2.
    """
    accel, params = FORMULATIONS[name]
    robot32 = jax.tree.map(lambda x: x.astype(jnp.float32), paper_robot)
    params32 = jax.tree.map(jnp.float32, params)  # None stays None
    q, qd, tau = states
    ref = np.asarray(_batched(accel, paper_robot, params, q, qd, tau))
    got = _batched(
        accel,
        robot32,
        params32,
        q.astype(jnp.float32),
        qd.astype(jnp.float32),
        tau.astype(jnp.float32),
    )
    assert got.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(got)))
    got = np.asarray(got, dtype=float)
    if name == "projection":
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-5 * np.abs(ref).max())
    else:
        np.testing.assert_allclose(got[:, :3], ref[:, :3], rtol=0, atol=5e-4)
        np.testing.assert_allclose(got[:, 3:], ref[:, 3:], rtol=0, atol=3e-2)
