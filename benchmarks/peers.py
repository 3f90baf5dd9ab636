"""The peers: EKF-P as a user would write it without jaxcdpr, each timed and checked.

- a hand-written NumPy loop, with the analytic Jacobian or forward differences;
- filterpy's ``ExtendedKalmanFilter`` on the same NumPy model (if installed);
- dynamax's ``extended_kalman_filter`` on jaxcdpr's dense transition (if installed).

``pip install -e ".[bench]"`` installs the optional two. :func:`estimators` gives each peer's
run as a function of nothing (the test checks they equal jaxcdpr's estimates);
:func:`measure` times them against jaxcdpr's per-step time.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.harness import aot, block, log, wall
from benchmarks.scenario import Scenario, euler_transition, observer
from jaxcdpr.formulations import PenaltyParams
from jaxcdpr.model import measurement_indices

__all__ = [
    "NumpyPenaltyModel",
    "numpy_ekf",
    "filterpy_ekf",
    "dynamax_ekf",
    "estimators",
    "measure",
]

NOTES = {
    "numpy": "hand-written NumPy loop, analytic Jacobian (Joseph form)",
    "numpy_fd": "hand-written NumPy loop, forward-difference Jacobian (14 extra model calls)",
    "filterpy": "filterpy.kalman.ExtendedKalmanFilter, predict_x overridden with the NumPy "
    "model, analytic NumPy Jacobian",
    "dynamax": "dynamax.nonlinear_gaussian_ssm.extended_kalman_filter on jaxcdpr's transition "
    "(jacfwd inside dynamax) and encoder measurement, angles in mrad (see "
    "dynamax_raw_units_max_abs_diff)",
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
        d, n = self.d, self.n
        k = d + n
        qd, q = x[:k], x[k:]
        qdd, J, lam, lhs, v, w = self.accel(q, qd, u)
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
        return F

    def jacobian_fd(self, x, u):
        """Forward differences, one model call per state (steps ``sqrt(eps) max(1, |x_j|)``)."""
        fx = self.f(x, u)
        F = np.empty((x.size, x.size))
        for j in range(x.size):
            h = 1.49e-8 * max(1.0, abs(x[j]))
            xp = x.copy()
            xp[j] += h
            F[:, j] = (self.f(xp, u) - fx) / h
        return F


def numpy_ekf(model: NumpyPenaltyModel, Q, R, x0, P0, ys, us, jacobian, idx):
    """A plain NumPy EKF loop with the library's conventions (update, then predict; Joseph)."""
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
        F = jacobian(x, us[t])
        x = model.f(x, us[t])
        P = F @ P @ F.T + Q
    return means


def filterpy_ekf(model: NumpyPenaltyModel, Q, R, x0, P0, ys, us, idx):
    """filterpy's ExtendedKalmanFilter on the same NumPy model (predict_x overridden)."""
    from filterpy.kalman import ExtendedKalmanFilter

    class CableRobotEKF(ExtendedKalmanFilter):
        def predict_x(self, u=0):
            self.x = model.f(self.x, u)

    nx = x0.size
    H = np.zeros((idx.size, nx))
    H[np.arange(idx.size), idx] = 1.0
    ekf = CableRobotEKF(dim_x=nx, dim_z=idx.size)
    ekf.x, ekf.P, ekf.Q, ekf.R = np.array(x0), np.array(P0), np.array(Q), np.array(R)
    means = np.empty((ys.shape[0], nx))
    for t in range(ys.shape[0]):
        ekf.update(ys[t], HJacobian=lambda x: H, Hx=lambda x: x[idx])
        means[t] = ekf.x
        ekf.F = model.jacobian_analytic(ekf.x, us[t])
        ekf.predict(us[t])
    return means


def dynamax_ekf(sc: Scenario, scale: float = 1e3):
    """``(ys, us) -> means`` of dynamax's EKF on EKF-P's model (unjitted), or a string saying
    why not. ``scale``: the unit of the angles given to dynamax (1e3: mrad).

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


def estimators(sc: Scenario) -> dict:
    """``{peer: () -> means (T, nx)}`` for every peer available; ``{peer: reason}`` otherwise."""
    model, args, idx = _numpy_args(sc)
    out = {
        "numpy": lambda: numpy_ekf(model, *args, model.jacobian_analytic, idx),
        "numpy_fd": lambda: numpy_ekf(model, *args, model.jacobian_fd, idx),
    }
    try:
        import filterpy  # noqa: F401
    except ImportError as err:
        out["filterpy"] = f"not installed: {err}"
    else:
        out["filterpy"] = lambda: filterpy_ekf(model, *args, idx)
    dyn = dynamax_ekf(sc)
    if isinstance(dyn, str):
        out["dynamax"] = dyn
    else:
        jitted = jax.jit(dyn)
        out["dynamax"] = lambda: np.asarray(jitted(sc.ys, sc.us))
    return out


def measure(sc: Scenario, reference: np.ndarray, jax_step_us: float, repeats: int) -> dict:
    """Each peer's time per step, its ratio to ``jax_step_us`` and the largest difference of
    its estimates from ``reference`` (jaxcdpr's EKF-P means)."""
    out = {"peers_step_us": {}, "peers_ratio": {}, "peers_max_abs_diff": {}, "peers_notes": {}}
    reps = {"numpy": max(2, repeats // 4), "numpy_fd": 2, "filterpy": max(2, repeats // 4),
            "dynamax": repeats}  # fmt: skip
    runs = estimators(sc)
    dyn = runs.get("dynamax")
    if callable(dyn):  # compiled ahead of time, to report the compile time
        run = dynamax_ekf(sc)
        compiled, out["dynamax_compile_s"] = aot(jax.jit(run), sc.ys, sc.us)
        runs["dynamax"] = lambda: np.asarray(block(compiled(sc.ys, sc.us)))
        raw = jax.jit(dynamax_ekf(sc, scale=1.0))
        out["dynamax_raw_units_max_abs_diff"] = float(
            np.max(np.abs(np.asarray(raw(sc.ys, sc.us)) - reference))
        )
    for name, fn in runs.items():
        if isinstance(fn, str):
            out["peers_step_us"][name] = None
            out["peers_notes"][name] = fn
            continue
        means = fn()
        t = min(wall(fn) for _ in range(reps[name]))
        out["peers_step_us"][name] = 1e6 * t / sc.steps
        out["peers_ratio"][name] = out["peers_step_us"][name] / jax_step_us
        out["peers_max_abs_diff"][name] = float(np.max(np.abs(means - reference)))
        out["peers_notes"][name] = NOTES[name]
        log(
            f"[peers] {name}: {out['peers_step_us'][name]:.1f} us/step "
            f"({out['peers_ratio'][name]:.1f}x jaxcdpr), max |diff| "
            f"{out['peers_max_abs_diff'][name]:.1e}"
        )
    return out
