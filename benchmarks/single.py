"""One trajectory: per-step latency, compile time, and the hot path's optimisations one by one.

Each observer's ladder starts from the generic EKF (``jax.jacfwd`` of the dense transition and
of ``h``) and adds one optimisation per rung, ending at ``filter_run`` (the fast path). The
rung that separated "analytic Jacobian" from "small products and 4 x 4 inverses fused"
(:mod:`jaxcdpr.linalg`) is gone: it needed the module's thresholds patched at trace time, and
the fused kernels are now part of the one path (the analytic rung includes them).
"""

from __future__ import annotations

import functools
import time

import jax
import numpy as np

from benchmarks.flops import xla_step_flops
from benchmarks.harness import aot, log, race
from benchmarks.scenario import (
    OBSERVERS,
    Scenario,
    fast_program,
    full_program,
    generic_program,
    no_tension_program,
    observer,
    structured_program,
)
from jaxcdpr.filtering import Estimator, filter_init, filter_step

__all__ = ["ladder", "single_trajectory", "uk_methods", "step_flops_xla", "estimator_latency"]

GENERIC = "one jacfwd gives f and F"  # the reference every rung is compared with
FAST = "+ analytic d qdd/d[qd,q] (fast path)"
#: Raced with the ladder: the headline's program (every output) and it without the tensions.
FULL = "filter_run, every output (headline)"
NO_TENSIONS = "filter_run, every output but the tensions"


def ladder(sc: Scenario, opts) -> dict:
    """The hot path, one optimisation at a time: ``{rung: (robot, params, ys, us) -> means}``."""
    return {
        "generic: jacfwd(f) and f separately": generic_program(sc, opts, separate_jacobian=True),
        GENERIC: generic_program(sc, opts),
        "+ H a selection (S a block of P)": generic_program(sc, opts, selection=True),
        "+ F = I + dt [[A],[I,0]] kept structured": structured_program(sc, opts),
        FAST: fast_program(sc, opts),
    }


def _compile_all(programs: dict, args) -> tuple[dict, dict]:
    compiled, seconds = {}, {}
    for k, fn in programs.items():
        compiled[k], seconds[k] = aot(jax.jit(fn), *args)
    return compiled, seconds


def _keep(programs: dict, only) -> dict:
    return programs if only is None else {k: v for k, v in programs.items() if k in only}


def single_trajectory(sc: Scenario, repeats: int, rungs=None) -> dict:
    """Latency, whole-run time and compile time of each observer, and its ladder.

    Args:
      rungs: the rungs to run (None: all); :data:`GENERIC` and :data:`FAST` are needed.
    """
    out = {"step_us": {}, "run_ms": {}, "compile_s": {}, "optimizations": {}, "fast_vs_generic": {}}
    for name in OBSERVERS:
        opts, params = observer(sc, name)
        args = (sc.robot, params, sc.ys, sc.us)
        log(f"[single] {name}: compiling the optimisation ladder")
        compiled, compile_s = _compile_all(_keep(ladder(sc, opts), rungs), args)
        means = {k: np.asarray(fn(*args)) for k, fn in compiled.items()}
        names = list(compiled)
        extra = {FULL: full_program(sc, opts), NO_TENSIONS: no_tension_program(sc, opts)}
        more, more_s = _compile_all(extra, args)
        compile_s.update(more_s)
        full_means = np.asarray(more[FULL](*args)[1].means)
        timed = race(
            {k: functools.partial(fn, *args) for k, fn in {**compiled, **more}.items()}, repeats
        )
        ref = means[GENERIC]
        rows = [
            {
                "optimization": after,
                "before": before,
                "before_us": 1e6 * timed[before]["min"] / sc.steps,
                "after_us": 1e6 * timed[after]["min"] / sc.steps,
                "speedup": timed[before]["min"] / timed[after]["min"],
                "max_abs_diff_vs_generic": float(np.max(np.abs(means[after] - ref))),
            }
            for before, after in zip(names[:-1], names[1:], strict=True)
        ]
        first, last = names[0], FAST
        out["optimizations"][name] = {
            "steps": rows,
            "total_speedup": timed[first]["min"] / timed[last]["min"],
            "compile_s": compile_s,
            "median_us": {k: 1e6 * v["median"] / sc.steps for k, v in timed.items()},
        }
        us = {k: 1e6 * v["min"] / sc.steps for k, v in timed.items()}
        out["step_us"][name] = us[FULL]
        out["run_ms"][name] = 1e3 * timed[FULL]["min"]
        out["compile_s"][name] = compile_s[FULL]
        out["fast_vs_generic"][name] = float(np.max(np.abs(full_means - ref)))
        out.setdefault("step_us_means_only", {})[name] = us[last]
        out.setdefault("step_us_without_tensions", {})[name] = us[NO_TENSIONS]
        out.setdefault("tensions_us", {})[name] = us[FULL] - us[NO_TENSIONS]
        log(
            f"[single] {name}: {us[FULL]:.2f} us/step (means only {us[last]:.2f}, without the "
            f"tensions {us[NO_TENSIONS]:.2f}, generic {us[GENERIC]:.2f}), compile "
            f"{compile_s[FULL]:.2f} s"
        )
    return out


def step_flops_xla(sc: Scenario) -> dict:
    """``{observer: XLA's flop count of one compiled filter_step}`` (the cross-check of the
    hand count of :func:`benchmarks.flops.step_flops`)."""
    out = {}
    for name in OBSERVERS:
        opts, params = observer(sc, name)
        state = filter_init(sc.robot, opts, params, sc.x0)
        step = jax.jit(filter_step, static_argnums=1)
        compiled = step.lower(sc.robot, opts, params, state, sc.ys[0], sc.us[0]).compile()
        out[name] = xla_step_flops(compiled)
    return out


def estimator_latency(sc: Scenario, name: str = "EKF-P", passes: int = 2) -> dict:
    """``Estimator.update`` called from Python once per sample (NumPy in and out), us: the
    median and the 99th percentile over ``passes`` runs of the scenario's samples (the first
    call, which compiles, is not counted)."""
    opts, params = observer(sc, name)
    ys, us = np.asarray(sc.ys), np.asarray(sc.us)
    est = Estimator(sc.robot, opts, params, sc.x0)
    est.update(ys[0], us[0])  # compiles
    times = []
    for _ in range(passes):
        est = Estimator(sc.robot, opts, params, sc.x0)
        for k in range(sc.steps):
            t0 = time.perf_counter()
            est.update(ys[k], us[k])
            times.append(time.perf_counter() - t0)
    t = 1e6 * np.asarray(times)
    res = {"median": float(np.median(t)), "p99": float(np.percentile(t, 99)),
           "max": float(t.max()), "samples": int(t.size), "observer": name}  # fmt: skip
    log(f"[estimator] {name}.update from Python: median {res['median']:.1f} us, p99 "
        f"{res['p99']:.1f} us ({t.size} samples)")  # fmt: skip
    return res


def uk_methods(sc: Scenario, repeats: int, methods=None) -> dict:
    """EKF-UK: the paper's SVD pseudoinverse against ``B^T (B B^T)^-1`` (full row rank here).

    Args:
      methods: the variants to run (None: all); ``"pinv, generic"`` and ``"cholesky, fast
        path"`` are needed.
    """
    log("[single] EKF-UK: pinv vs cholesky")
    pinv, params = observer(sc, "EKF-UK", uk_method="pinv")
    chol, _ = observer(sc, "EKF-UK")
    programs = {
        "pinv, generic": generic_program(sc, pinv),
        "pinv, structured (jacfwd of qdd)": fast_program(sc, pinv),
        "cholesky, generic": generic_program(sc, chol),
        "cholesky, fast path": fast_program(sc, chol),
    }
    programs = _keep(programs, methods)
    args = (sc.robot, params, sc.ys, sc.us)
    compiled, compile_s = _compile_all(programs, args)
    means = {k: np.asarray(fn(*args)) for k, fn in compiled.items()}
    timed = race({k: functools.partial(fn, *args) for k, fn in compiled.items()}, repeats)
    ref = means["pinv, generic"]
    out = {
        k: {
            "step_us": 1e6 * timed[k]["min"] / sc.steps,
            "compile_s": compile_s[k],
            "max_abs_diff_vs_pinv_generic": float(np.max(np.abs(means[k] - ref))),
        }
        for k in programs
    }
    out["speedup_cholesky_fast_over_pinv_generic"] = (
        timed["pinv, generic"]["min"] / timed["cholesky, fast path"]["min"]
    )
    return {"uk_methods": out}
