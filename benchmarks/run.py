"""Speed and cost of jaxcdpr's EKFs against what a user would use instead, on the paper scenario.

    python benchmarks/run.py [--quick] [--out benchmarks]     (or python -m benchmarks.run)

Everything runs on the paper's robot and motion (SPEC section 2: 2 s at 1 kHz, 2001 filter steps,
float64), on the CPU unless JAX sees a GPU, with one host device per core (set before JAX starts,
as ``benchmarks/sensitivity.py`` does). It measures, in one run:

1. per-step latency and whole-run time of one jitted EKF-P and EKF-UK over the horizon (one
   trajectory, the filter step inside ``lax.scan``), and the compile time of each;
2. each optimisation of the hot path, before and after, on the same run, with the largest
   difference of the estimates from the generic path;
3. the batched throughput (filter-steps per second) of :func:`jaxcdpr.sweep.sweep`, the vmapped
   and sharded per-draw program, for 1 to 4096 draws;
4. the same EKF-P as a hand-written NumPy loop (analytic and finite-difference Jacobians),
   filterpy's ``ExtendedKalmanFilter`` and dynamax's ``extended_kalman_filter`` (the latter two
   only if installed: ``pip install -e ".[bench]"``), with the ratios to jaxcdpr and the largest
   difference of the estimates;
5. a floor: the floating-point operations of one EKF step, counted by hand, over the best rate
   measured on this machine for small (14 x 14) float64 matrix products;
6. the cost of a tuning gradient (reverse mode through the whole filter) relative to a forward
   run.

It writes ``results.json`` (SPEC section 4's keys, and more) and ``results.md`` to ``--out``.
Timings are the minimum over repeats interleaved between the variants compared (the machine is
shared; the minimum is the least disturbed run); the median is kept in the JSON too.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count()}")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import PartitionSpec  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jaxcdpr._linalg  # noqa: E402
from jaxcdpr.ekf import EulerJacobian, extended_kalman_filter  # noqa: E402
from jaxcdpr.formulations.base import (  # noqa: E402
    BaumgarteParams,
    PenaltyParams,
    accel_jacobian,
    join_state,
    split_state,
)
from jaxcdpr.formulations.penalty import penalty_accel  # noqa: E402
from jaxcdpr.formulations.udwadia_kalaba import udwadia_kalaba_accel  # noqa: E402
from jaxcdpr.metrics import rms  # noqa: E402
from jaxcdpr.observers import (  # noqa: E402
    ObserverConfig,
    default_noise,
    encoder_measurement,
    observer_transition,
    rest_state,
    run_observer,
    udwadia_kalaba_cholesky_accel,
)
from jaxcdpr.paper import StudyConfig, simulate_paper_motion  # noqa: E402
from jaxcdpr.robot import PAPER_START, paper_robot  # noqa: E402
from jaxcdpr.sweep import draw_models, sweep  # noqa: E402

PENALTY = PenaltyParams(1e5, 1.0, 50.0)
BAUMGARTE = BaumgarteParams(50.0, 50.0)
TARGETS = {
    "step_us": 10.0,
    "vs_dynamax": 3.0,
    "vs_numpy": 20.0,
    "batched_steps_per_s": 5e5,
    "floor_ratio": 10.0,
    "compile_s": 2.0,
}


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    dev = jax.devices()
    return (
        f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.machine()}, "
        f"Python {platform.python_version()}, jax {jax.__version__}, numpy {np.__version__}, "
        f"{len(dev)} {dev[0].platform} device(s), float64"
    )


def block(x):
    return jax.block_until_ready(x)


def race(fns: dict, repeats: int) -> dict[str, dict[str, float]]:
    """Time each ``fn()`` ``repeats`` times, round robin; ``{name: {min, median}}`` in s."""
    times = {k: [] for k in fns}
    for fn in fns.values():
        block(fn())
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            block(fn())
            times[k].append(time.perf_counter() - t0)
    return {k: {"min": min(v), "median": float(np.median(v))} for k, v in times.items()}


def aot(jitted, *args, fused: bool = True):
    """``(compiled, seconds)``: trace, lower and compile from empty caches (a first call's cost).

    ``fused=False`` compiles with the small products as dots and the small SPD inverses by
    LAPACK (``jaxcdpr._linalg``'s thresholds set to 0): the ablation of that optimisation.
    """
    with small_kernels(fused):
        jax.clear_caches()
        t0 = time.perf_counter()
        compiled = jitted.lower(*args).compile()
        return compiled, time.perf_counter() - t0


@contextlib.contextmanager
def small_kernels(enabled: bool):
    saved = jaxcdpr._linalg.UNROLL, jaxcdpr._linalg.UNROLL_SOLVE
    if not enabled:
        jaxcdpr._linalg.UNROLL = jaxcdpr._linalg.UNROLL_SOLVE = 0
    try:
        yield
    finally:
        jaxcdpr._linalg.UNROLL, jaxcdpr._linalg.UNROLL_SOLVE = saved


# ------------------------------------------------------------------------------------------
# The scenario


class Scenario:
    """The paper's robot, motion and observer settings (SPEC section 2)."""

    def __init__(self):
        self.robot = paper_robot()
        self.study = StudyConfig()
        self.dt = self.study.dt
        self.truth = simulate_paper_motion(self.robot, self.study)
        self.Q, self.R = default_noise(self.robot)
        self.x0 = rest_state(self.robot, jnp.asarray(PAPER_START))
        self.P0 = 1e-12 * jnp.eye(self.x0.shape[0])
        self.ys = self.truth.theta_measured
        self.us = self.truth.tau
        self.steps = int(self.ys.shape[0])
        k = self.robot.num_coordinates
        self.indices = tuple(k + self.robot.d + i for i in range(self.robot.n))


# ------------------------------------------------------------------------------------------
# 1-2. One trajectory: latency, compile time, and each optimisation before/after


def _ladder(sc: Scenario, accel, params) -> dict:
    """The hot path, one optimisation at a time: ``{name: jitted (robot, ys, us) -> means}``."""
    dt, Q, R, x0, P0 = sc.dt, sc.Q, sc.R, sc.x0, sc.P0

    def generic_accel(robot, params, q, qd, tau):  # an unregistered twin: jacfwd of qdd only
        return accel(robot, params, q, qd, tau)

    def euler_step(linearize, robot):
        def transition(x, u):
            qd, q = split_state(x)
            qdd, jac = linearize(robot, params, q, qd, u)
            return x + dt * join_state(qdd, qd), EulerJacobian(jac, dt)

        return transition

    def original(robot, ys, us):  # before: jacfwd of the transition, and f called again
        f = observer_transition(accel, robot, params, dt)
        h = encoder_measurement(robot)
        return extended_kalman_filter(f, h, Q, R, x0, P0, ys, us, f_jacobian=jax.jacfwd(f)).means

    def one_jacfwd(robot, ys, us):  # the generic library path (run_observer(fast=False))
        return run_observer(accel, robot, params, Q, R, ys, us, dt, x0, P0, fast=False).means

    def selection(robot, ys, us):
        f = observer_transition(accel, robot, params, dt)
        return extended_kalman_filter(
            f, None, Q, R, x0, P0, ys, us, measurement_indices=sc.indices
        ).means

    def euler_jacfwd(robot, ys, us):
        f = observer_transition(accel, robot, params, dt)
        return extended_kalman_filter(
            f, None, Q, R, x0, P0, ys, us, measurement_indices=sc.indices,
            f_value_and_jacobian=euler_step(accel_jacobian(generic_accel), robot),
        ).means  # fmt: skip

    def fast(robot, ys, us):  # the library default (run_observer(fast=True))
        return run_observer(accel, robot, params, Q, R, ys, us, dt, x0, P0).means

    return {
        "generic: jacfwd(f) and f separately": (jax.jit(original), True),
        "one jacfwd gives f and F": (jax.jit(one_jacfwd), True),
        "+ H a selection (S a block of P)": (jax.jit(selection), True),
        "+ F = I + dt [[A],[I,0]] kept structured": (jax.jit(euler_jacfwd), True),
        "+ analytic d qdd/d[qd,q]": (jax.jit(fast), False),
        "+ small products and 4x4 inverses fused (fast path)": (jax.jit(fast), True),
    }


def single_trajectory(sc: Scenario, repeats: int) -> dict:
    out = {"step_us": {}, "run_ms": {}, "compile_s": {}, "optimizations": {}, "fast_vs_generic": {}}
    args = (sc.robot, sc.ys, sc.us)
    observers = {
        "EKF-P": (penalty_accel, PENALTY),
        "EKF-UK": (udwadia_kalaba_cholesky_accel, BAUMGARTE),
    }
    for name, (accel, params) in observers.items():
        log(f"[single] {name}: compiling the optimisation ladder")
        compiled, compile_s = {}, {}
        for k, (fn, fused) in _ladder(sc, accel, params).items():
            compiled[k], compile_s[k] = aot(fn, *args, fused=fused)
        means = {k: np.asarray(fn(*args)) for k, fn in compiled.items()}
        timed = race({k: functools.partial(fn, *args) for k, fn in compiled.items()}, repeats)
        names = list(compiled)
        ref = means[names[1]]  # the generic library path
        rows = []
        for before, after in zip(names[:-1], names[1:], strict=True):
            rows.append(
                {
                    "optimization": after,
                    "before": before,
                    "before_us": 1e6 * timed[before]["min"] / sc.steps,
                    "after_us": 1e6 * timed[after]["min"] / sc.steps,
                    "speedup": timed[before]["min"] / timed[after]["min"],
                    "max_abs_diff_vs_generic": float(np.max(np.abs(means[after] - ref))),
                }
            )
        first, last = names[0], names[-1]
        out["optimizations"][name] = {
            "steps": rows,
            "total_speedup": timed[first]["min"] / timed[last]["min"],
            "compile_s": compile_s,
            "median_us": {k: 1e6 * v["median"] / sc.steps for k, v in timed.items()},
        }
        out["step_us"][name] = 1e6 * timed[last]["min"] / sc.steps
        out["run_ms"][name] = 1e3 * timed[last]["min"]
        out["compile_s"][name] = compile_s[last]
        out["fast_vs_generic"][name] = float(np.max(np.abs(means[last] - ref)))
        log(
            f"[single] {name}: {out['step_us'][name]:.2f} us/step (generic "
            f"{1e6 * timed[names[1]]['min'] / sc.steps:.2f}), compile {compile_s[last]:.2f} s"
        )

    # EKF-UK: the paper's SVD pseudoinverse against B^T (B B^T)^-1 (full row rank here).
    log("[single] EKF-UK: pinv vs cholesky")
    uk_fns = {
        "pinv, generic": (udwadia_kalaba_accel, False),
        "pinv, structured (jacfwd of qdd)": (udwadia_kalaba_accel, True),
        "cholesky, generic": (udwadia_kalaba_cholesky_accel, False),
        "cholesky, fast path": (udwadia_kalaba_cholesky_accel, True),
    }
    uk, uk_compile = {}, {}
    for k, (accel, fast) in uk_fns.items():

        def fn(robot, ys, us, accel=accel, fast=fast):
            obs = (robot, BAUMGARTE, sc.Q, sc.R, ys, us, sc.dt, sc.x0, sc.P0)
            return run_observer(accel, *obs, fast=fast).means

        uk[k], uk_compile[k] = aot(jax.jit(fn), *args)
    uk_means = {k: np.asarray(fn(*args)) for k, fn in uk.items()}
    uk_t = race({k: functools.partial(fn, *args) for k, fn in uk.items()}, repeats)
    ref = uk_means["pinv, generic"]
    out["uk_methods"] = {
        k: {
            "step_us": 1e6 * uk_t[k]["min"] / sc.steps,
            "compile_s": uk_compile[k],
            "max_abs_diff_vs_pinv_generic": float(np.max(np.abs(uk_means[k] - ref))),
        }
        for k in uk
    }
    out["uk_methods"]["speedup_cholesky_fast_over_pinv_generic"] = (
        uk_t["pinv, generic"]["min"] / uk_t["cholesky, fast path"]["min"]
    )
    return out


def _obs_args(sc: Scenario, params):
    return (sc.robot, params, sc.Q, sc.R, sc.ys, sc.us, sc.dt, sc.x0, sc.P0)


# ------------------------------------------------------------------------------------------
# 3. Batched throughput


def _per_draw_program(accel, params, sc: Scenario, fast: bool):
    """sweep's per-draw program (vmap over robots, shard_map over devices), fast or generic."""

    def per_draw(model, ys, us):
        out = run_observer(accel, model, params, sc.Q, sc.R, ys, us, sc.dt, sc.x0, sc.P0,
                           fast=fast)  # fmt: skip
        qd, _ = split_state(out.means)
        return rms(qd[:, :3] - sc.truth.qd[:, :3])

    mesh = jax.sharding.Mesh(np.asarray(jax.devices()), ("draws",))
    specs = (PartitionSpec("draws"), PartitionSpec(), PartitionSpec())
    return jax.jit(
        jax.shard_map(
            jax.vmap(per_draw, in_axes=(0, None, None)),
            mesh=mesh, in_specs=specs, out_specs=PartitionSpec("draws"), check_vma=False,
        )
    )  # fmt: skip


def batched(sc: Scenario, sizes: tuple[int, ...], repeats: int) -> dict:
    configs = {"EKF-P": ObserverConfig(), "EKF-UK": ObserverConfig(uk_method="cholesky")}
    p_start = jnp.asarray(PAPER_START)
    chunk = 256
    out = {"batched_filter_steps_per_s": {}, "batched_seconds": {}}
    for name, cfg in configs.items():
        out["batched_filter_steps_per_s"][name] = {}
        out["batched_seconds"][name] = {}
        for size in sizes:
            models = draw_models(sc.robot, jax.random.PRNGKey(0), size, 0.1)

            def run(models=models, name=name, cfg=cfg):
                return sweep(models, sc.truth, sc.dt, p_start, cfg, observers=(name,),
                             chunk_size=chunk)  # fmt: skip

            reps = repeats if size <= 256 else 1
            if size <= chunk:
                best = race({"sweep": run}, reps)["sweep"]["min"]
            else:  # the chunks are compiled already (same shape as the 256 run): time once
                t0 = time.perf_counter()
                run()
                best = time.perf_counter() - t0
            rate = size * sc.steps / best
            out["batched_filter_steps_per_s"][name][str(size)] = rate
            out["batched_seconds"][name][str(size)] = best
            log(
                f"[batched] {name} {size:5d} draws: {rate / 1e3:7.1f}k filter-steps/s "
                f"({best:.2f} s)"
            )

    # Before/after on the same per-draw program: the generic path vs the fast one.
    size = 256
    models = draw_models(sc.robot, jax.random.PRNGKey(1), size, 0.1)
    progs = {
        "EKF-P generic": (penalty_accel, PENALTY, False, True),
        "EKF-P fast, dots and LAPACK": (penalty_accel, PENALTY, True, False),
        "EKF-P fast": (penalty_accel, PENALTY, True, True),
        "EKF-UK (cholesky) generic": (udwadia_kalaba_cholesky_accel, BAUMGARTE, False, True),
        "EKF-UK (cholesky) fast": (udwadia_kalaba_cholesky_accel, BAUMGARTE, True, True),
        "EKF-UK (pinv) generic": (udwadia_kalaba_accel, BAUMGARTE, False, True),
        "EKF-UK (pinv) structured": (udwadia_kalaba_accel, BAUMGARTE, True, True),
    }
    args = (models, sc.ys, sc.us)
    compiled = {
        k: aot(_per_draw_program(accel, params, sc, fast), *args, fused=fused)[0]
        for k, (accel, params, fast, fused) in progs.items()
    }
    t = race({k: functools.partial(c, *args) for k, c in compiled.items()}, 2)
    out["batched_before_after_256"] = {k: size * sc.steps / v["min"] for k, v in t.items()}
    for k, v in out["batched_before_after_256"].items():
        log(f"[batched] {k:28s} 256 draws: {v / 1e3:7.1f}k filter-steps/s")
    return out


# ------------------------------------------------------------------------------------------
# 4. Peers: NumPy, filterpy, dynamax


class NumpyPenaltyModel:
    """EKF-P's model in plain NumPy, written the way a filterpy user would (float64)."""

    def __init__(self, robot, params: PenaltyParams, dt: float):
        self.a = np.asarray(robot.exit_points)
        self.r = np.asarray(robot.winch_radius)
        self.l0 = np.asarray(robot.l0)
        self.jm = np.asarray(robot.motor_inertia)
        self.m = float(robot.mass)
        self.g = np.asarray(robot.gravity)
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
        f = np.concatenate([self.m * self.g, tau])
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


def peers(sc: Scenario, reference: np.ndarray, jax_step_us: float, repeats: int) -> dict:
    """NumPy loops, filterpy and dynamax on EKF-P's model; ``reference``: jaxcdpr's means."""
    model = NumpyPenaltyModel(sc.robot, PENALTY, sc.dt)
    Q, R, x0, P0 = (np.asarray(a) for a in (sc.Q, sc.R, sc.x0, sc.P0))
    ys, us = np.asarray(sc.ys), np.asarray(sc.us)
    idx = np.asarray(sc.indices)
    out = {"peers_step_us": {}, "peers_ratio": {}, "peers_max_abs_diff": {}, "peers_notes": {}}

    def record(name, fn, reps, note):
        means = fn()
        t = min(_wall(fn) for _ in range(reps))
        out["peers_step_us"][name] = 1e6 * t / sc.steps
        out["peers_ratio"][name] = out["peers_step_us"][name] / jax_step_us
        out["peers_max_abs_diff"][name] = float(np.max(np.abs(means - reference)))
        out["peers_notes"][name] = note
        log(
            f"[peers] {name}: {out['peers_step_us'][name]:.1f} us/step "
            f"({out['peers_ratio'][name]:.1f}x jaxcdpr), max |diff| "
            f"{out['peers_max_abs_diff'][name]:.1e}"
        )

    record(
        "numpy",
        lambda: numpy_ekf(model, Q, R, x0, P0, ys, us, model.jacobian_analytic, idx),
        max(2, repeats // 4),
        "hand-written NumPy loop, analytic Jacobian (Joseph form)",
    )
    record(
        "numpy_fd",
        lambda: numpy_ekf(model, Q, R, x0, P0, ys, us, model.jacobian_fd, idx),
        2,
        "hand-written NumPy loop, forward-difference Jacobian (14 extra model calls)",
    )
    try:
        import filterpy  # noqa: F401
    except ImportError as err:
        out["peers_step_us"]["filterpy"] = None
        out["peers_notes"]["filterpy"] = f"not installed: {err}"
    else:
        record("filterpy", lambda: filterpy_ekf(model, Q, R, x0, P0, ys, us, idx),
               max(2, repeats // 4), "filterpy.kalman.ExtendedKalmanFilter, predict_x "
               "overridden with the NumPy model, analytic NumPy Jacobian")  # fmt: skip
    dyn = _dynamax(sc, reference)
    if isinstance(dyn, str):
        out["peers_step_us"]["dynamax"] = None
        out["peers_notes"]["dynamax"] = dyn
    else:
        fn, compile_s, raw_diff = dyn
        record("dynamax", lambda: np.asarray(block(fn())), repeats,
               "dynamax.nonlinear_gaussian_ssm.extended_kalman_filter on jaxcdpr's transition "
               "(jacfwd inside dynamax) and encoder measurement, angles in mrad (see "
               "dynamax_raw_units_max_abs_diff)")  # fmt: skip
        out["dynamax_compile_s"] = compile_s
        out["dynamax_raw_units_max_abs_diff"] = raw_diff
    return out


def _wall(fn) -> float:
    t0 = time.perf_counter()
    block(fn())
    return time.perf_counter() - t0


def _dynamax(sc: Scenario, reference: np.ndarray):
    """dynamax's EKF on the same model, or a string saying why not (``reference``: ours)."""
    precision = jax.config.jax_default_matmul_precision
    try:
        from dynamax.nonlinear_gaussian_ssm import ParamsNLGSSM
        from dynamax.nonlinear_gaussian_ssm import extended_kalman_filter as dynamax_ekf
    except Exception as err:  # noqa: BLE001 - any import failure means "not available"
        return f"not available: {type(err).__name__}: {err}"
    finally:  # dynamax sets a global matmul precision on import; put ours back
        jax.config.update("jax_default_matmul_precision", precision)

    # dynamax uses u_t for the transition into t (ours: u_k from k to k + 1), so shift the
    # inputs by one. Its psd_solve adds 1e-9 I to S, 1e-4 of our R = Delta^2/12 = 9.1e-6 rad^2;
    # in mrad (R = 9.1 mrad^2) that boost is 1e-10 relative, and the estimates do not depend
    # on the measurement's units otherwise.
    def run(ys, us, scale):
        f = observer_transition(penalty_accel, sc.robot, PENALTY, sc.dt)
        h = encoder_measurement(sc.robot)
        params = ParamsNLGSSM(sc.x0, sc.P0, f, sc.Q, lambda x, u: scale * h(x), scale**2 * sc.R)
        inputs = jnp.concatenate([us[:1], us[:-1]])
        post = dynamax_ekf(
            params, scale * ys, inputs, output_fields=["filtered_means", "filtered_covariances"]
        )
        return post.filtered_means

    compiled, compile_s = aot(jax.jit(functools.partial(run, scale=1e3)), sc.ys, sc.us)
    raw_units = jax.jit(functools.partial(run, scale=1.0))
    raw = float(np.max(np.abs(np.asarray(raw_units(sc.ys, sc.us)) - reference)))
    return (lambda: compiled(sc.ys, sc.us)), compile_s, raw


# ------------------------------------------------------------------------------------------
# 5. The floor


def step_flops(d: int, n: int) -> dict[str, int]:
    """Floating-point operations of one fast EKF-P step (a multiply-add counts 2), by part.

    Counted from the algorithm as implemented (``multiplier_accel_and_jacobian``, the
    selection update, the structured ``F P F^T``), sizes ``k = d + n``, ``nx = 2 k``,
    ``ny = n``; divisions, square roots and logs count 1.
    """
    k, nx, ny = d + n, 2 * (d + n), n
    model = (
        n * d  # v = p - a
        + 3 * n  # w, r w
        + n  # tau / Jm
        + 2 * n * d
        + 4 * n
        + 2 * k  # rhs = J (M^-1 f + b qd): V x_p and the diagonal
        + 3 * n * d
        + 2 * d
        + 6 * n  # Phi and Jdot qd, k Phi
        + 2 * n * n * d
        + 2 * n * n
        + 3 * n  # A = 4/m V V^T + diag + c
        + n**3 // 3
        + 2 * n**3  # Cholesky, A^-1 from it (two triangular solves, n columns)
        + 2 * n * n  # lambda = A^-1 rhs
        + 2 * d * n
        + 2 * n
        + 2 * k  # qdd = M^-1 f - M^-1 J^T lambda
        + 2 * nx  # x + dt [qdd; qd]
    )
    jacobian = (
        n * (3 * d + 2 * d)  # the p blocks of d rhs / d[qd, q]
        + 2 * n * 8  # their diagonal theta blocks
        + 2 * n * n * nx  # A^-1 (n x 2k)
        + 2 * d * n * nx
        + 2 * n * nx  # J^T (...)
        + k * nx
        + k  # -M^-1 (...), D_lambda
    )
    predict = (
        2 * k * nx * nx  # B = A P
        + 2 * k * k * nx  # B A^T
        + 4 * 4 * k * k  # the four blocks of P + dt (GP + PG^T) + dt^2 G P G^T
        + 3 * nx * nx  # + Q, symmetrise
    )
    update = (
        3 * ny * nx
        + 3 * ny * ny  # H P, S (with the missing-measurement weights)
        + ny**3 // 3
        + 2 * ny**3  # Cholesky of S, S^-1
        + 2 * ny * ny * nx  # K^T = S^-1 H P
        + 2 * nx * ny * ny
        + 2 * nx * ny  # E P H^T
        + 2 * nx * ny * ny
        + nx * ny  # K R - E P H^T
        + 2 * nx * ny * nx * 2  # K H P and (K R - E P H^T) K^T
        + 4 * nx * nx  # P - ... + ..., symmetrise
        + 2 * nx * ny
        + nx  # mean
        + 2 * ny * ny
        + 2 * ny
        + 3 * ny
        + 8  # innovation, its norm, log-likelihood
    )
    return {"model": model, "jacobian": jacobian, "covariance_predict": predict,
            "update": update, "total": model + jacobian + predict + update}  # fmt: skip


def dense_step_flops(d: int, n: int) -> int:
    """The same step done densely (jacfwd of the transition, dense F P F^T and Joseph form)."""
    k, nx, ny = d + n, 2 * (d + n), n
    model_once = step_flops(d, n)["model"]
    jacfwd = nx * 2 * model_once  # a tangent per state, each about twice the primal
    predict = 2 * (2 * nx**3) + nx * nx
    update = (2 * ny * nx * nx + 2 * ny * ny * nx) + 2 * ny * nx * nx + 2 * (2 * nx**3)
    update += 2 * nx * ny * ny + 2 * nx * ny * nx + 4 * nx * nx + ny**3
    return model_once + jacfwd + predict + update + k


def peak_rate(repeats: int) -> dict:
    """Best float64 rate measured for 14 x 14 matrix products on this machine, flop/s."""
    n = 14
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n)) / n
    out = {}
    # (i) one trajectory's kind of work: a chain of dependent 14 x 14 products in lax.scan.
    length = 4000

    def chain(m):
        return jax.lax.scan(lambda c, _: (c @ a + m, None), m, None, length=length)[0]

    chain_j = jax.jit(chain)
    m0 = jnp.asarray(rng.standard_normal((n, n)))
    t = race({"c": lambda: chain_j(m0)}, repeats)["c"]["min"]
    out["scan_chain_14x14"] = length * 2 * n**3 / t
    # (ii) throughput: a batch of independent 14 x 14 products (XLA and NumPy), one device.
    batch = 4096
    x = jnp.asarray(rng.standard_normal((batch, n, n)))
    y = jnp.asarray(rng.standard_normal((batch, n, n)))
    bmm = jax.jit(lambda x, y: x @ y)
    t = race({"b": lambda: bmm(x, y)}, repeats)["b"]["min"]
    out["xla_batched_14x14"] = batch * 2 * n**3 / t
    xn, yn = np.asarray(x), np.asarray(y)
    t = min(_wall(lambda: xn @ yn) for _ in range(repeats))
    out["numpy_batched_14x14"] = batch * 2 * n**3 / t
    out["peak"] = max(out.values())
    return out


def floor(sc: Scenario, step_us: dict, repeats: int) -> dict:
    counts = step_flops(sc.robot.d, sc.robot.n)
    rates = peak_rate(repeats)
    floor_us = 1e6 * counts["total"] / rates["peak"]
    res = {
        "flops_per_step": counts,
        "dense_flops_per_step": dense_step_flops(sc.robot.d, sc.robot.n),
        "rates_flop_per_s": rates,
        # EKF-UK's step differs from EKF-P's only in the scalars (b, k, c) of the n x n system.
        "floor_us": {name: floor_us for name in step_us},
        "time_over_floor": {name: us / floor_us for name, us in step_us.items()},
    }
    log(
        f"[floor] {counts['total']} flop/step, peak {rates['peak'] / 1e9:.2f} Gflop/s: floor "
        f"{floor_us:.2f} us; measured/floor "
        + ", ".join(f"{k} {v:.1f}x" for k, v in res["time_over_floor"].items())
    )
    return res


# ------------------------------------------------------------------------------------------
# 6. The tuning gradient


def gradient_cost(sc: Scenario, repeats: int, draws: int = 8) -> dict:
    """Reverse mode through the filter (``checkpoint=True``, as :mod:`jaxcdpr.tuning`)."""
    models = draw_models(sc.robot, jax.random.PRNGKey(2), draws, 0.1)
    v_true = sc.truth.qd[:, :3]

    def loss(log_params, fast):
        pen = PenaltyParams(*jnp.exp(log_params[:3]))
        Q = jnp.diag(jnp.exp(log_params[3:]))

        def one(model):
            out = run_observer(penalty_accel, model, pen, Q, sc.R, sc.ys, sc.us, sc.dt, sc.x0,
                               sc.P0, checkpoint=True, fast=fast)  # fmt: skip
            return jnp.mean(rms(split_state(out.means)[0][:, :3] - v_true))

        return jnp.mean(jax.vmap(one)(models))

    theta = jnp.concatenate([jnp.log(jnp.asarray(PENALTY)), jnp.log(jnp.diagonal(sc.Q))])
    fns = {}
    for fast in (False, True):
        tag = "fast" if fast else "generic"
        fwd = jax.jit(functools.partial(loss, fast=fast))
        grad = jax.jit(jax.value_and_grad(functools.partial(loss, fast=fast)))
        fns[f"forward {tag}"] = functools.partial(fwd, theta)
        fns[f"gradient {tag}"] = functools.partial(grad, theta)
    g_fast = fns["gradient fast"]()[1]
    g_gen = fns["gradient generic"]()[1]
    t = race(fns, max(2, repeats // 4))
    res = {f"{k}_s": v["min"] for k, v in t.items()}
    res["draws"], res["steps"] = draws, sc.steps
    best = {k: v["min"] for k, v in t.items()}
    for tag in ("generic", "fast"):
        res[f"gradient_over_forward_{tag}"] = best[f"gradient {tag}"] / best[f"forward {tag}"]
    res["gradient_speedup_fast_over_generic"] = best["gradient generic"] / best["gradient fast"]
    res["gradient_max_rel_diff"] = float(
        np.max(np.abs(g_fast - g_gen) / np.maximum(np.abs(g_gen), 1e-300))
    )
    log(
        f"[gradient] {draws} draws x {sc.steps} steps: gradient/forward "
        f"{res['gradient_over_forward_fast']:.1f} (fast), "
        f"{res['gradient_over_forward_generic']:.1f} (generic); the fast gradient is "
        f"{res['gradient_speedup_fast_over_generic']:.1f}x faster"
    )
    return res


# ------------------------------------------------------------------------------------------
# Report


def targets_table(r: dict) -> list[dict]:
    step = r["step_us"]
    rows = [
        ("one EKF step <= 10 us (one trajectory)",
         f"EKF-P {step['EKF-P']:.2f} us, EKF-UK {step['EKF-UK']:.2f} us",
         max(step.values()) <= TARGETS["step_us"]),
    ]  # fmt: skip
    dyn = r["peers_step_us"].get("dynamax")
    rows.append(
        (
            "faster than dynamax >= 3x",
            "n/a (not installed)" if dyn is None else f"{r['peers_ratio']['dynamax']:.2f}x",
            None if dyn is None else r["peers_ratio"]["dynamax"] >= TARGETS["vs_dynamax"],
        )
    )
    rows.append(
        (
            "faster than the NumPy loop >= 20x",
            f"{r['peers_ratio']['numpy']:.1f}x",
            r["peers_ratio"]["numpy"] >= TARGETS["vs_numpy"],
        )
    )
    best = max(max(v.values()) for v in r["batched_filter_steps_per_s"].values())
    rows.append(
        (
            "batched >= 500k filter-steps/s (every core)",
            f"{best / 1e3:.0f}k",
            best >= TARGETS["batched_steps_per_s"],
        )
    )
    ratio = max(r["time_over_floor"].values())
    rows.append(("within 10x of the FLOP floor", f"{ratio:.1f}x", ratio <= TARGETS["floor_ratio"]))
    comp = max(r["compile_s"].values())
    rows.append(("compile <= 2 s per observer", f"{comp:.2f} s", comp <= TARGETS["compile_s"]))
    return [{"target": a, "measured": b, "met": c} for a, b, c in rows]


def markdown(r: dict) -> str:
    steps = r["steps"]
    lines = [
        "# jaxcdpr benchmark",
        "",
        f"Machine: {r['machine']}. Paper scenario: {steps} filter steps (2 s at 1 kHz), "
        f"float64; `python benchmarks/run.py` took {r['seconds']:.0f} s.",
        "",
        "## One trajectory (jitted, the step inside `lax.scan`)",
        "",
        "| observer | per step [us] | whole run [ms] | compile [s] | floor [us] | time / floor |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name in r["step_us"]:
        lines.append(
            f"| {name} | {r['step_us'][name]:.2f} | {r['run_ms'][name]:.1f} | "
            f"{r['compile_s'][name]:.2f} | {r['floor_us'][name]:.2f} | "
            f"{r['time_over_floor'][name]:.1f}x |"
        )
    fl = r["floor"]
    lines += [
        "",
        f"Floor: {fl['flops_per_step']['total']} flop per step counted by hand (model "
        f"{fl['flops_per_step']['model']}, Jacobian {fl['flops_per_step']['jacobian']}, covariance "
        f"predict {fl['flops_per_step']['covariance_predict']}, update "
        f"{fl['flops_per_step']['update']}; the dense generic step is about "
        f"{fl['dense_flops_per_step']}) over the best rate measured here for 14 x 14 float64 "
        f"products, {fl['rates_flop_per_s']['peak'] / 1e9:.2f} Gflop/s (a dependent chain in "
        f"`lax.scan` {fl['rates_flop_per_s']['scan_chain_14x14'] / 1e9:.2f}, a batch in XLA "
        f"{fl['rates_flop_per_s']['xla_batched_14x14'] / 1e9:.2f}, in NumPy "
        f"{fl['rates_flop_per_s']['numpy_batched_14x14'] / 1e9:.2f}).",
        "",
        "## Against what a user would use instead (EKF-P's model and motion)",
        "",
        "| implementation | per step [us] | slower than jaxcdpr | max abs diff of estimates |",
        "| --- | --- | --- | --- |",
        f"| jaxcdpr (fast path) | {r['step_us']['EKF-P']:.2f} | 1 | - |",
    ]
    for name, us in r["peers_step_us"].items():
        if us is None:
            lines.append(f"| {name} | not run: {r['peers_notes'][name]} | | |")
        else:
            lines.append(
                f"| {name} | {us:.1f} | {r['peers_ratio'][name]:.1f}x | "
                f"{r['peers_max_abs_diff'][name]:.1e} |"
            )
    lines += [""] + [f"- {k}: {v}" for k, v in r["peers_notes"].items()]
    if "dynamax_raw_units_max_abs_diff" in r:
        lines.append(
            f"- dynamax with the angles in rad differs by {r['dynamax_raw_units_max_abs_diff']:.1e}"
            ": its `psd_solve` adds `1e-9 I` to `S`, 1e-4 of `R` here."
        )
    lines += [
        "",
        "## Batched: the vmapped, sharded sweep (`jaxcdpr.sweep.sweep`, chunks of 256 draws)",
        "",
        "| draws | " + " | ".join(r["batched_filter_steps_per_s"]) + " |",
        "| --- | " + " | ".join("---" for _ in r["batched_filter_steps_per_s"]) + " |",
    ]
    sizes = list(next(iter(r["batched_filter_steps_per_s"].values())))
    for s in sizes:
        cells = [f"{v[s] / 1e3:.0f}k" for v in r["batched_filter_steps_per_s"].values()]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Filter-steps per second (draws x 2001 steps / wall time). Generic path "
        "against the fast one on the same per-draw program, 256 draws:",
        "",
    ]
    for k, v in r["batched_before_after_256"].items():
        lines.append(f"- {k}: {v / 1e3:.0f}k")
    lines += [
        "",
        "## Optimisations of the hot path, before and after (one trajectory)",
        "",
        "| observer | optimisation | before [us/step] | after [us/step] | speed-up | "
        "max abs diff vs generic |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, opt in r["optimizations"].items():
        for row in opt["steps"]:
            lines.append(
                f"| {name} | {row['optimization']} | {row['before_us']:.2f} | "
                f"{row['after_us']:.2f} | {row['speedup']:.2f}x | "
                f"{row['max_abs_diff_vs_generic']:.1e} |"
            )
        lines.append(f"| {name} | all | | | {opt['total_speedup']:.2f}x | |")
    uk = r["uk_methods"]
    lines += [
        "",
        "EKF-UK: the paper's SVD pseudoinverse against `B^T (B B^T)^-1` (`B = J M^-1/2` has full "
        "row rank while every cable has a positive length):",
        "",
    ]
    for k, v in uk.items():
        if isinstance(v, dict):
            lines.append(
                f"- {k}: {v['step_us']:.2f} us/step (max abs diff vs pinv generic "
                f"{v['max_abs_diff_vs_pinv_generic']:.1e})"
            )
    lines.append(
        f"- speed-up of the Cholesky fast path over the generic pinv: "
        f"{uk['speedup_cholesky_fast_over_pinv_generic']:.1f}x"
    )
    g = r["gradient"]
    lines += [
        "",
        f"## Tuning gradient ({g['draws']} draws x {g['steps']} steps, reverse mode with "
        "`jax.checkpoint` per step)",
        "",
        "| path | forward [s] | value and gradient [s] | gradient / forward |",
        "| --- | --- | --- | --- |",
    ]
    for tag in ("generic", "fast"):
        lines.append(
            f"| {tag} | {g[f'forward {tag}_s']:.3f} | {g[f'gradient {tag}_s']:.3f} | "
            f"{g[f'gradient_over_forward_{tag}']:.1f} |"
        )
    lines += [
        "",
        "## Targets",
        "",
        "| target | measured | met |",
        "| --- | --- | --- |",
    ]
    for row in r["targets"]:
        met = "n/a" if row["met"] is None else ("yes" if row["met"] else "**no**")
        lines.append(f"| {row['target']} | {row['measured']} | {met} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent))
    parser.add_argument("--quick", action="store_true", help="fewer repeats and draws")
    args = parser.parse_args()
    t_start = time.perf_counter()
    repeats = 5 if args.quick else 20
    sizes = (1, 16, 256) if args.quick else (1, 16, 256, 4096)

    log(f"machine: {machine()}")
    sc = Scenario()
    results = {"machine": machine(), "steps": sc.steps, "dt": sc.dt}
    single = single_trajectory(sc, repeats)
    results.update(single)
    reference = np.asarray(run_observer(penalty_accel, *_obs_args(sc, PENALTY)).means)
    results.update(peers(sc, reference, single["step_us"]["EKF-P"], repeats))
    fl = floor(sc, single["step_us"], repeats)
    results["floor_us"] = fl["floor_us"]
    results["time_over_floor"] = fl["time_over_floor"]
    results["floor"] = fl
    results.update(batched(sc, sizes, max(2, repeats // 5)))
    cores = os.cpu_count() or 1
    results["batched_time_over_floor"] = {
        name: 1e6 * cores / max(rates.values()) / fl["floor_us"][name]
        for name, rates in results["batched_filter_steps_per_s"].items()
    }
    results["gradient"] = gradient_cost(sc, repeats)
    results["seconds"] = time.perf_counter() - t_start
    results["targets"] = targets_table(results)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    (out / "results.md").write_text(markdown(results))
    log(f"wrote {out / 'results.json'} and {out / 'results.md'} in {results['seconds']:.0f} s")


if __name__ == "__main__":
    main()
