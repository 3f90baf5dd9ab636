"""Many trajectories: the batched throughput of the per-draw program, and the tuning gradient.

The per-draw program is what a Monte-Carlo sweep runs (``jaxcdpr.sweep``): the observer on one
perturbed model, reduced to the RMS errors of position and velocity; ``vmap`` over the draws,
``shard_map`` over the host devices, in chunks of 256 draws.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec

from benchmarks.harness import aot, log, race
from benchmarks.scenario import (
    OBSERVERS,
    Scenario,
    draw_models,
    fast_program,
    generic_program,
    observer,
    structured_program,
)
from jaxcdpr.formulations import PenaltyParams
from jaxcdpr.metrics import rms

__all__ = ["CHUNK", "per_draw_program", "batched", "gradient_cost"]

CHUNK = 256
SPREAD = 0.1


def per_draw_program(sc: Scenario, means_fn, params):
    """Jitted ``models -> (draws, 2 d)`` RMS of ``p`` and ``pd``: ``vmap`` and ``shard_map``.

    The number of draws must be a multiple of the device count (:func:`_run_chunked` pads).
    """
    d = sc.robot.d
    p_true, v_true = sc.truth.q[:, :d], sc.truth.qd[:, :d]
    k = sc.robot.num_coordinates

    def per_draw(model, ys, us):
        means = means_fn(model, params, ys, us)
        return jnp.concatenate([rms(means[:, k : k + d] - p_true), rms(means[:, :d] - v_true)])

    mesh = jax.sharding.Mesh(np.asarray(jax.devices()), ("draws",))
    specs = (PartitionSpec("draws"), PartitionSpec(), PartitionSpec())
    return jax.jit(
        jax.shard_map(
            jax.vmap(per_draw, in_axes=(0, None, None)),
            mesh=mesh, in_specs=specs, out_specs=PartitionSpec("draws"), check_vma=False,
        )
    )  # fmt: skip


def _pad(models, size: int):
    """``models`` (``n`` draws) padded with copies of the last draw to ``size``."""
    return jax.tree.map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], size - a.shape[0], 0)]),
                        models)  # fmt: skip


def _run_chunked(program, models, draws: int, sc: Scenario) -> np.ndarray:
    """The program over ``draws`` models in chunks of :data:`CHUNK` (the last padded)."""
    devices = len(jax.devices())
    outs = []
    for start in range(0, draws, CHUNK):
        chunk = jax.tree.map(lambda a, s=start: a[s : s + CHUNK], models)
        n = min(CHUNK, draws - start)
        size = -(-n // devices) * devices
        outs.append(np.asarray(program(_pad(chunk, size), sc.ys, sc.us))[:n])
    return np.concatenate(outs)


def batched(sc: Scenario, sizes: tuple[int, ...], repeats: int, variants=None) -> dict:
    """Filter-steps per second of the fast per-draw program for each number of draws, and the
    generic and structured programs against it at one chunk of 256 draws (or the largest of
    ``sizes``); ``variants``: the names of those to run (None: all)."""
    out = {"batched_filter_steps_per_s": {}, "batched_seconds": {}}
    for name in OBSERVERS:
        opts, params = observer(sc, name)
        program = per_draw_program(sc, fast_program(sc, opts), params)
        out["batched_filter_steps_per_s"][name] = {}
        out["batched_seconds"][name] = {}
        for size in sizes:
            models = draw_models(sc.robot, jax.random.PRNGKey(0), size, SPREAD)
            run = functools.partial(_run_chunked, program, models, size, sc)
            if size <= CHUNK:
                best = race({"run": run}, repeats)["run"]["min"]
            else:  # the chunks have the 256 run's shape, compiled already: time once
                t0 = time.perf_counter()
                run()
                best = time.perf_counter() - t0
            rate = size * sc.steps / best
            out["batched_filter_steps_per_s"][name][str(size)] = rate
            out["batched_seconds"][name][str(size)] = best
            log(f"[batched] {name} {size:5d} draws: {rate / 1e3:7.1f}k filter-steps/s "
                f"({best:.2f} s)")  # fmt: skip

    # Before/after on the same per-draw program, one chunk.
    size = min(CHUNK, max(sizes))
    models = draw_models(sc.robot, jax.random.PRNGKey(1), size, SPREAD)
    p_opts, p_params = observer(sc, "EKF-P")
    c_opts, uk_params = observer(sc, "EKF-UK")
    v_opts, _ = observer(sc, "EKF-UK", uk_method="pinv")
    progs = {
        "EKF-P generic": (generic_program(sc, p_opts), p_params),
        "EKF-P fast": (fast_program(sc, p_opts), p_params),
        "EKF-UK (cholesky) generic": (generic_program(sc, c_opts), uk_params),
        "EKF-UK (cholesky) fast": (fast_program(sc, c_opts), uk_params),
        "EKF-UK (pinv) generic": (generic_program(sc, v_opts), uk_params),
        "EKF-UK (pinv) structured": (structured_program(sc, v_opts), uk_params),
    }
    progs = progs if variants is None else {k: v for k, v in progs.items() if k in variants}
    devices = len(jax.devices())
    models = _pad(models, -(-size // devices) * devices)
    args = (models, sc.ys, sc.us)
    compiled = {k: aot(per_draw_program(sc, fn, prm), *args)[0] for k, (fn, prm) in progs.items()}
    t = race({k: functools.partial(c, *args) for k, c in compiled.items()}, 2)
    out["batched_before_after_256"] = {k: size * sc.steps / v["min"] for k, v in t.items()}
    for k, v in out["batched_before_after_256"].items():
        log(f"[batched] {k:28s} {size} draws: {v / 1e3:7.1f}k filter-steps/s")
    return out


def gradient_cost(sc: Scenario, repeats: int, draws: int = 8) -> dict:
    """Reverse mode through the whole filter (``checkpoint=True``, as ``jaxcdpr.tuning``)
    against a forward run, for the fast path and the generic EKF; ``draws`` models vmapped."""
    models = draw_models(sc.robot, jax.random.PRNGKey(2), draws, SPREAD)
    v_true = sc.truth.qd[:, :3]
    opts, base = observer(sc, "EKF-P")
    programs = {
        "generic": generic_program(sc, opts, checkpoint=True),
        "fast": fast_program(sc, opts, checkpoint=True),
    }

    def loss(log_params, tag):
        params = dataclasses.replace(
            base,
            formulation=PenaltyParams(*jnp.exp(log_params[:3])),
            Q=jnp.diag(jnp.exp(log_params[3:])),
        )

        def one(model):
            means = programs[tag](model, params, sc.ys, sc.us)
            return jnp.mean(rms(means[:, :3] - v_true))

        return jnp.mean(jax.vmap(one)(models))

    theta = jnp.log(jnp.concatenate([jnp.stack(base.formulation), jnp.diagonal(base.Q)]))
    fns = {}
    for tag in programs:
        fwd = jax.jit(functools.partial(loss, tag=tag))
        grad = jax.jit(jax.value_and_grad(functools.partial(loss, tag=tag)))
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
    return {"gradient": res}
