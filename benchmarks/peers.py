"""The peers: EKF-P as a user would write it without jaxcdpr, each given its best fair form.

- a hand-written NumPy loop, with the analytic Jacobian or forward differences, one model
  evaluation per step for the value and the analytic Jacobian together;
- filterpy's ``ExtendedKalmanFilter`` on the same NumPy model (if installed), also one model
  evaluation per step;
- dynamax's ``extended_kalman_filter`` (if installed) on the same transition twice: with
  ``jax.jacfwd`` of it (``dynamax``, what a user would write) and with jaxcdpr's analytic
  Jacobian given through ``jax.custom_jvp`` (``dynamax_analytic``: the same model work as
  jaxcdpr, so the ratio is the filter's own).

``pip install -e ".[bench]"`` installs the optional ones. :func:`estimators` gives each peer's
run as a function of nothing (the test checks they equal jaxcdpr's estimates); :func:`measure`
times them and jaxcdpr in one interleaved race (:func:`benchmarks.harness.race`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.harness import aot, block, log, race
from benchmarks.scenario import Scenario, euler_transition, observer
from jaxcdpr.formulations import PenaltyParams
from jaxcdpr.model import measurement_indices, transition

__all__ = [
    "NumpyPenaltyModel",
    "numpy_ekf",
    "filterpy_ekf",
    "dynamax_ekf",
    "analytic_transition",
    "estimators",
    "measure",
]

NOTES = {
    "numpy": "hand-written NumPy loop, analytic Jacobian, one model evaluation per step for "
    "f and F together (Joseph form)",
    "numpy_fd": "hand-written NumPy loop, forward-difference Jacobian (15 model calls per step, "
    "f reused)",
    "filterpy": "filterpy.kalman.ExtendedKalmanFilter, predict_x overridden to return the value "
    "computed with the analytic NumPy Jacobian (one model evaluation per step)",
    "dynamax": "dynamax.nonlinear_gaussian_ssm.extended_kalman_filter on the dense Euler "
    "transition of the same accelerations, F by jax.jacfwd inside dynamax (as a user would "
    "write it); angles in mrad (see dynamax_raw_units_max_abs_diff)",
    "dynamax_analytic": "the same dynamax filter on jaxcdpr's transition with its analytic "
    "Jacobian given through jax.custom_jvp (jacfwd then returns F = I + dt [[A], [I, 0]]): "
    "the same model work as jaxcdpr",
}


class NumpyPenaltyModel:
    """EKF-P's model in plain NumPy, written the way a filterpy user would (float64)."""

    def __init__(self, robot, params: PenaltyParams, dt: float):
        """From the robot, the penalty parameters ``(alpha, xi, omega)`` and the step, s."""
        self.a = np.asarray(robot.exit_points)
        self.r = np.asarray(robot.winch_radius)
        self.l0 = np.asarray(robot.l0)
        self.jm = np.asarray(robot.motor_inertia)
        self.m = float(robot.mass)
        self.weight = self.m * np.asarray(robot.gravity) + np.asarray(robot.external_force)
        self.alpha, self.xi, self.omega = (float(v) for v in params)
        self.dt = float(dt)
        self.d, self.n = self.a.shape[1], self.a.shape[0]
        self.minv = 1.0 / np.concatenate([np.full(self.d, self.m), self.jm])
        self.idx = np.arange(self.n)

    def accel(self, q, qd, tau):
        d, n = self.d, self.n
        v = q[:d] - self.a
        w = self.l0 + self.r * q[d:]
        J = np.zeros((n, d + n))
        J[:, :d] = 2.0 * v
        J[self.idx, d + self.idx] = -2.0 * self.r * w
        f = np.concatenate([self.weight, tau])
        phi = np.sum(v * v, axis=1) - w * w
        jdot = 2.0 * qd[:d] @ qd[:d] - 2.0 * (self.r * qd[d:]) ** 2
        rhs = J @ (self.minv * f) + jdot + 2 * self.xi * self.omega * (J @ qd) + self.omega**2 * phi
        lhs = (J * self.minv) @ J.T + np.eye(n) / self.alpha
        lam = np.linalg.solve(lhs, rhs)
        return self.minv * (f - J.T @ lam), J, lam, lhs, v, w

    def f(self, x, u):
        k = x.shape[0] // 2
        return x + self.dt * np.concatenate([self.accel(x[k:], x[:k], u)[0], x[:k]])

    def jacobian_analytic(self, x, u):
        """``F = I + dt [[d qdd/d[qd, q]], [I, 0]]`` from the analytic derivative of eq. (8)."""
        return self.value_and_jacobian(x, u)[1]

    def value_and_jacobian(self, x, u):
        """``(f(x, u), F)`` from one evaluation of the model (the Jacobian reuses ``qdd``)."""
        d, n = self.d, self.n
        k = d + n
        qd, q = x[:k], x[k:]
        qdd, J, lam, lhs, v, w = self.accel(q, qd, u)
        fx = x + self.dt * np.concatenate([qdd, qd])
        r, c, s = self.r, 2 * self.xi * self.omega, self.omega**2
        rhs_v = np.zeros((n, k))
        rhs_v[:, :d] = 4.0 * qd[:d]
        rhs_v[self.idx, d + self.idx] = -4.0 * r * r * qd[d:]
        rhs_v += c * J
        y = qdd + c * qd
        d_lam = np.concatenate([np.full(d, 2.0 * lam.sum()), -2.0 * r * r * lam])
        rhs_q = np.zeros((n, k))
        rhs_q[:, :d] = 2.0 * y[:d]
        rhs_q[self.idx, d + self.idx] = -2.0 * r * r * y[d:]
        rhs_q += s * J - J * (self.minv * d_lam)
        dlam = np.linalg.solve(lhs, np.hstack([rhs_v, rhs_q]))
        A = -self.minv[:, None] * (J.T @ dlam)
        A[:, k:] -= np.diag(self.minv * d_lam)
        F = np.eye(2 * k)
        F[:k] += self.dt * A
        F[k:, :k] += self.dt * np.eye(k)
        return fx, F

    def jacobian_fd(self, x, u):
        """Forward differences (steps ``sqrt(eps) max(1, |x_j|)``)."""
        return self.value_and_jacobian_fd(x, u)[1]

    def value_and_jacobian_fd(self, x, u):
        """``(f(x, u), F)`` with ``F`` by forward differences: ``1 + nx`` model calls."""
        fx = self.f(x, u)
        F = np.empty((x.size, x.size))
        for j in range(x.size):
            h = 1.49e-8 * max(1.0, abs(x[j]))
            xp = x.copy()
            xp[j] += h
            F[:, j] = (self.f(xp, u) - fx) / h
        return fx, F


def numpy_ekf(Q, R, x0, P0, ys, us, value_and_jacobian, idx):
    """A plain NumPy EKF loop with the library's conventions (update, then predict; Joseph);
    ``value_and_jacobian(x, u) -> (f(x, u), F)``."""
    x, P = np.array(x0), np.array(P0)
    nx = x.size
    eye = np.eye(nx)
    means = np.empty((ys.shape[0], nx))
    for t in range(ys.shape[0]):
        hp = P[idx]
        S = hp[:, idx] + R
        K = np.linalg.solve(S, hp).T
        x = x + K @ (ys[t] - x[idx])
        IKH = eye.copy()
        IKH[:, idx] -= K
        P = IKH @ P @ IKH.T + K @ R @ K.T
        P = 0.5 * (P + P.T)
        means[t] = x
        x, F = value_and_jacobian(x, us[t])
        P = F @ P @ F.T + Q
    return means


def filterpy_ekf(model: NumpyPenaltyModel, Q, R, x0, P0, ys, us, idx):
    """filterpy's ExtendedKalmanFilter on the same NumPy model: ``F`` and ``f(x)`` from one
    model evaluation before ``predict``, whose ``predict_x`` takes that value."""
    from filterpy.kalman import ExtendedKalmanFilter

    class CableRobotEKF(ExtendedKalmanFilter):
        def predict_x(self, u=0):
            self.x = self.x_next

    nx = x0.size
    H = np.zeros((idx.size, nx))
    H[np.arange(idx.size), idx] = 1.0
    ekf = CableRobotEKF(dim_x=nx, dim_z=idx.size)
    ekf.x, ekf.P, ekf.Q, ekf.R = np.array(x0), np.array(P0), np.array(Q), np.array(R)
    means = np.empty((ys.shape[0], nx))
    for t in range(ys.shape[0]):
        ekf.update(ys[t], HJacobian=lambda x: H, Hx=lambda x: x[idx])
        means[t] = ekf.x
        ekf.x_next, ekf.F = model.value_and_jacobian(ekf.x, us[t])
        ekf.predict(us[t])
    return means


def analytic_transition(sc: Scenario, opts, params):
    """``f(x, u)``: jaxcdpr's transition mean with ``jax.custom_jvp`` giving its analytic
    Jacobian, so ``jax.jacfwd(f)`` (as dynamax calls it) returns ``F = I + dt [[A], [I, 0]]``
    from the same model evaluation as jaxcdpr's step. Only ``x`` is differentiable."""

    @jax.custom_jvp
    def f(x, u):
        return transition(sc.robot, opts, params, x, u).mean

    def f_jvp(primals, tangents):
        x, u = primals
        dx, du = tangents
        if not isinstance(du, jax.custom_derivatives.SymbolicZero):
            raise NotImplementedError("analytic_transition: no derivative in u")
        step = transition(sc.robot, opts, params, x, u)
        return step.mean, step.jacobian.dense() @ dx

    f.defjvp(f_jvp, symbolic_zeros=True)
    return f


def dynamax_ekf(sc: Scenario, scale: float = 1e3, analytic: bool = False):
    """``(ys, us) -> means`` of dynamax's EKF on EKF-P's model (unjitted), or a string saying
    why not. ``scale``: the unit of the angles given to dynamax (1e3: mrad); ``analytic``:
    the transition of :func:`analytic_transition` (else :func:`euler_transition`, ``F`` by
    ``jax.jacfwd``).

    dynamax uses ``u_t`` for the transition into ``t`` (ours: ``u_k`` from ``k`` to ``k + 1``),
    so the inputs are shifted by one. Its ``psd_solve`` adds ``1e-9 I`` to ``S``, 1e-4 of our
    ``R = Delta^2/12 = 9.1e-6 rad^2``; in mrad (``R = 9.1 mrad^2``) that is 1e-10 relative,
    and the estimates do not depend on the measurement's units otherwise.
    """
    precision = jax.config.jax_default_matmul_precision
    try:
        from dynamax.nonlinear_gaussian_ssm import ParamsNLGSSM
        from dynamax.nonlinear_gaussian_ssm import extended_kalman_filter as ekf
    except Exception as err:  # noqa: BLE001 - any import failure means "not available"
        return f"not available: {type(err).__name__}: {err}"
    finally:  # dynamax sets a global matmul precision on import; put ours back
        jax.config.update("jax_default_matmul_precision", precision)
    opts, params = observer(sc, "EKF-P")
    if analytic:
        f = analytic_transition(sc, opts, params)
    else:
        f = euler_transition(sc.robot, opts, params)
    idx = jnp.asarray(measurement_indices(sc.robot, opts))

    def run(ys, us):
        model = ParamsNLGSSM(sc.x0, params.P0, f, params.Q, lambda x, u: scale * x[idx],
                             scale**2 * params.R)  # fmt: skip
        inputs = jnp.concatenate([us[:1], us[:-1]])
        post = ekf(model, scale * ys, inputs, output_fields=["filtered_means"])
        return post.filtered_means

    return run


def _numpy_args(sc: Scenario):
    opts, params = observer(sc, "EKF-P")
    model = NumpyPenaltyModel(sc.robot, params.formulation, sc.dt)
    arrays = (params.Q, params.R, sc.x0, params.P0, sc.ys, sc.us)
    idx = np.asarray(measurement_indices(sc.robot, opts))
    return model, tuple(np.asarray(a) for a in arrays), idx


def _dynamax_runs(sc: Scenario) -> dict:
    """``{"dynamax": run, "dynamax_analytic": run}`` (``run: (ys, us) -> means``) or reasons."""
    return {"dynamax": dynamax_ekf(sc), "dynamax_analytic": dynamax_ekf(sc, analytic=True)}


def _jitted_peer(run, sc: Scenario):
    jitted = jax.jit(run)
    return lambda: np.asarray(jitted(sc.ys, sc.us))


def estimators(sc: Scenario) -> dict:
    """``{peer: () -> means (T, nx)}`` for every peer available; ``{peer: reason}`` otherwise."""
    model, args, idx = _numpy_args(sc)
    out = {
        "numpy": lambda: numpy_ekf(*args, model.value_and_jacobian, idx),
        "numpy_fd": lambda: numpy_ekf(*args, model.value_and_jacobian_fd, idx),
    }
    try:
        import filterpy  # noqa: F401
    except ImportError as err:
        out["filterpy"] = f"not installed: {err}"
    else:
        out["filterpy"] = lambda: filterpy_ekf(model, *args, idx)
    for name, run in _dynamax_runs(sc).items():
        if isinstance(run, str):
            out[name] = run
        else:
            out[name] = _jitted_peer(run, sc)
    return out


#: Repeats of a peer in the race, as a fraction of the jitted programs' (the NumPy loops take
#: 0.3-1 s a run; they are timed in the first rounds, interleaved with the rest).
SLOW_SHARE = {"numpy": 4, "filterpy": 4, "numpy_fd": 10}


def measure(sc: Scenario, jaxcdpr_run, reference: np.ndarray, repeats: int) -> dict:
    """Each peer's time per step, in one interleaved race with ``jaxcdpr_run`` (a function of
    nothing: jaxcdpr's compiled EKF-P on the scenario), its ratio to jaxcdpr's time and the
    largest difference of its estimates from ``reference`` (jaxcdpr's EKF-P means)."""
    out = {"peers_step_us": {}, "peers_ratio": {}, "peers_max_abs_diff": {}, "peers_notes": {},
           "peers_compile_s": {}}  # fmt: skip
    runs = estimators(sc)
    for name, run in _dynamax_runs(sc).items():  # compiled ahead of time, for the compile time
        if callable(run):
            compiled, out["peers_compile_s"][name] = aot(jax.jit(run), sc.ys, sc.us)
            runs[name] = lambda c=compiled: np.asarray(block(c(sc.ys, sc.us)))
    if callable(runs["dynamax"]):
        raw = jax.jit(dynamax_ekf(sc, scale=1.0))
        out["dynamax_raw_units_max_abs_diff"] = float(
            np.max(np.abs(np.asarray(raw(sc.ys, sc.us)) - reference))
        )
    timed_fns, rounds = {"jaxcdpr": jaxcdpr_run}, {}
    for name, fn in runs.items():
        if isinstance(fn, str):
            out["peers_step_us"][name] = None
            out["peers_notes"][name] = fn
            continue
        out["peers_max_abs_diff"][name] = float(np.max(np.abs(fn() - reference)))
        timed_fns[name] = fn
        rounds[name] = max(2, repeats // SLOW_SHARE.get(name, 1))
    log(f"[peers] racing {', '.join(timed_fns)} ({repeats} rounds)")
    t = race(timed_fns, repeats, rounds=rounds)
    out["peers_jaxcdpr_step_us"] = 1e6 * t["jaxcdpr"]["min"] / sc.steps
    for name in timed_fns:
        if name == "jaxcdpr":
            continue
        out["peers_step_us"][name] = 1e6 * t[name]["min"] / sc.steps
        out["peers_ratio"][name] = t[name]["min"] / t["jaxcdpr"]["min"]
        out["peers_notes"][name] = NOTES[name]
        log(
            f"[peers] {name}: {out['peers_step_us'][name]:.1f} us/step "
            f"({out['peers_ratio'][name]:.1f}x jaxcdpr's {out['peers_jaxcdpr_step_us']:.2f}), "
            f"max |diff| {out['peers_max_abs_diff'][name]:.1e}"
        )
    return out
