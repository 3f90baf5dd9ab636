"""Many trajectories: the batched throughput of the per-draw program, and the tuning gradient.

The per-draw program is what a Monte-Carlo sweep runs (``jaxcdpr.sweeps``): the observer on one
perturbed model, reduced to the RMS errors of position and velocity inside the filter's scan
(:func:`jaxcdpr.rms_runs.rms_from_rest`, :func:`sweep_program`); ``vmap`` over the draws,
``shard_map`` over the host devices, in chunks of 256 draws; in float64 and, side by side in
the same rounds, float32 (``jaxcdpr.sweep(..., dtype="float32")``: the models, parameters and
readings cast, JAX's configuration unchanged).

    python -m benchmarks.batched [--sizes 1,16,256,4096] [--merge benchmarks/results.json]

re-measures this section alone (float64 and float32 at each size, the floor ratio, the tuning
gradient) and writes it into an existing ``results.json`` (and its ``results.md``), recording
when, under what load and with which command in ``batched_run``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import json
import os
import sys
import time
from pathlib import Path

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
    scenario_from,
    structured_program,
)
from jaxcdpr.formulations import PenaltyParams
from jaxcdpr.metrics import rms
from jaxcdpr.rms_runs import rms_from_rest
from jaxcdpr.robot import PAPER_START
from jaxcdpr.sweeps import cast_floating

__all__ = ["CHUNK", "DTYPES", "per_draw_program", "sweep_program", "batched", "gradient_cost",
           "main"]  # fmt: skip

CHUNK = 256
SPREAD = 0.1
#: The precisions timed side by side: float64 (the key ``batched_filter_steps_per_s``) and
#: float32 (``batched_filter_steps_per_s_float32``).
DTYPES = ("float64", "float32")


def sharded_over_draws(per_draw):
    """``per_draw(model, ys, us)`` vmapped over the models' leading axis and sharded over
    every device (``shard_map``), jitted."""
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()), ("draws",))
    specs = (PartitionSpec("draws"), PartitionSpec(), PartitionSpec())
    return jax.jit(
        jax.shard_map(
            jax.vmap(per_draw, in_axes=(0, None, None)),
            mesh=mesh, in_specs=specs, out_specs=PartitionSpec("draws"), check_vma=False,
        )
    )  # fmt: skip


def per_draw_program(sc: Scenario, means_fn, params, dtype=None):
    """Jitted ``models -> (draws, 2 d)`` RMS of ``p`` and ``pd``: ``vmap`` and ``shard_map``.

    The number of draws must be a multiple of the device count (:func:`_run_chunked` pads);
    ``dtype``: the truth's precision (the models and readings are cast by the caller).
    """
    d = sc.robot.d
    p_true, v_true = cast_floating((sc.truth.q[:, :d], sc.truth.qd[:, :d]), dtype)
    k = sc.robot.num_coordinates

    def per_draw(model, ys, us):
        means = means_fn(model, params, ys, us)
        return jnp.concatenate([rms(means[:, k : k + d] - p_true), rms(means[:, :d] - v_true)])

    return sharded_over_draws(per_draw)


def sweep_program(sc: Scenario, opts, params, dtype=None):
    """The sweep's own per-draw program, as :func:`per_draw_program`'s signature: the RMS
    errors summed in the filter's scan (:func:`jaxcdpr.rms_runs.rms_from_rest`, as
    ``jaxcdpr.sweep``), ``vmap`` and ``shard_map``; ``params`` already in ``dtype``."""
    d = sc.robot.d
    p_true, v_true, p_start = cast_floating(
        (sc.truth.q[:, :d], sc.truth.qd[:, :d], jnp.asarray(PAPER_START)), dtype
    )

    def per_draw(model, ys, us):
        return rms_from_rest(model, opts, params, p_start, ys, us, p_true, v_true)

    return sharded_over_draws(per_draw)


def _pad(models, size: int):
    """``models`` (``n`` draws) padded with copies of the last draw to ``size``."""
    return jax.tree.map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], size - a.shape[0], 0)]),
                        models)  # fmt: skip


def _run_chunked(program, models, draws: int, ys, us) -> np.ndarray:
    """The program over ``draws`` models in chunks of :data:`CHUNK` (the last padded)."""
    devices = len(jax.devices())
    outs = []
    for start in range(0, draws, CHUNK):
        chunk = jax.tree.map(lambda a, s=start: a[s : s + CHUNK], models)
        n = min(CHUNK, draws - start)
        size = -(-n // devices) * devices
        outs.append(np.asarray(program(_pad(chunk, size), ys, us))[:n])
    return np.concatenate(outs)


def _chunks(program, models, sc: Scenario, dtype: str, draws: int) -> np.ndarray:
    """:func:`_run_chunked` of ``draws`` models, the models and readings cast to ``dtype``."""
    models, ys, us = cast_floating((models, sc.ys, sc.us), dtype)
    return _run_chunked(program, models, draws, ys, us)


def _key(dtype: str) -> str:
    return "" if dtype == "float64" else f"_{dtype}"


#: Above this many draws the rates are timed over the scenario's first ``large_steps`` samples
#: (``--large-steps``): a draw-step costs the same at any horizon (the scan's body does not
#: depend on it), and the whole motion would take an hour at 65536 draws.
LARGE = 4096


def batched(
    sc: Scenario,
    sizes: tuple[int, ...],
    repeats: int,
    variants=None,
    dtypes=DTYPES,
    large_steps: int | None = None,
) -> dict:
    """Filter-steps per second of the fast per-draw program for each number of draws, each of
    ``dtypes`` timed in the same rounds; the largest size's RMS errors in each dtype against
    float64's; and the generic and structured programs against the fast one at one chunk of
    256 draws (or the largest of ``sizes``), float64; ``variants``: the names of those to run
    (None: all); ``large_steps``: the horizon above :data:`LARGE` draws (None: the whole
    scenario), recorded in ``batched_steps``."""
    short = sc if large_steps is None else scenario_from(sc.robot, sc.truth, sc.dt, large_steps)
    out = {"batched_steps": {}}
    for dt in dtypes:
        out[f"batched_filter_steps_per_s{_key(dt)}"] = {}
        out[f"batched_seconds{_key(dt)}"] = {}
    out["batched_dtype_rms_diff"] = {}
    for name in OBSERVERS:
        opts, params = observer(sc, name)
        horizons = {sc.steps: sc, short.steps: short}.values()
        programs = {(dt, s.steps): sweep_program(s, opts, cast_floating(params, dt), dt)
                    for dt in dtypes for s in horizons}  # fmt: skip
        for dt in dtypes:
            out[f"batched_filter_steps_per_s{_key(dt)}"][name] = {}
            out[f"batched_seconds{_key(dt)}"][name] = {}
        for size in sizes:
            here = short if size > LARGE else sc
            out["batched_steps"][str(size)] = here.steps
            models = draw_models(sc.robot, jax.random.PRNGKey(0), size, SPREAD)
            cast = {dt: cast_floating((models, here.ys, here.us), dt) for dt in dtypes}
            runs = {dt: functools.partial(_run_chunked, programs[dt, here.steps], m, size, ys, us)
                    for dt, (m, ys, us) in cast.items()}  # fmt: skip
            if size <= CHUNK:
                t = race(runs, repeats)
                best = {dt: t[dt]["min"] for dt in dtypes}
            else:  # many chunks of one compiled shape: compiled first, then timed once each
                for dt, (m, ys, us) in cast.items():
                    _run_chunked(programs[dt, here.steps], m, CHUNK, ys, us)
                best = {}
                for dt in dtypes:
                    t0 = time.perf_counter()
                    runs[dt]()
                    best[dt] = time.perf_counter() - t0
            for dt in dtypes:
                rate = size * here.steps / best[dt]
                out[f"batched_filter_steps_per_s{_key(dt)}"][name][str(size)] = rate
                out[f"batched_seconds{_key(dt)}"][name][str(size)] = best[dt]
                load = os.getloadavg()[0]
                log(f"[batched] {name} {dt} {size:5d} draws: {rate / 1e3:7.1f}k "
                    f"filter-steps/s ({best[dt]:.2f} s, load {load:.1f})")  # fmt: skip
        size = min(CHUNK, max(sizes))
        models = draw_models(sc.robot, jax.random.PRNGKey(0), size, SPREAD)
        ref = None
        if "float64" in dtypes:
            ref = _chunks(programs["float64", sc.steps], models, sc, "float64", size)
        for dt in dtypes:
            if ref is None or dt == "float64":
                continue
            got = _chunks(programs[dt, sc.steps], models, sc, dt, size).astype(np.float64)
            diff = np.abs(got - ref)
            out["batched_dtype_rms_diff"].setdefault(dt, {})[name] = {
                "draws": size, "max_abs": float(diff.max()),
                "max_rel": float(np.max(diff / ref)), "min_rms": float(ref.min()),
            }  # fmt: skip
            log(f"[batched] {name} {dt} vs float64, {size} draws: RMS max rel diff "
                f"{np.max(diff / ref):.1e} (max abs {diff.max():.1e}, smallest RMS "
                f"{ref.min():.1e})")  # fmt: skip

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
    against a forward run, for the fast path (the tuning loss's own form: the RMS summed in the
    scan, :func:`jaxcdpr.rms_runs.rms_from_rest`), the same in float32 (``fast_float32``:
    ``jaxcdpr.tune(..., dtype="float32")``) and the generic EKF; ``draws`` models vmapped."""
    models = draw_models(sc.robot, jax.random.PRNGKey(2), draws, SPREAD)
    d = sc.robot.d
    opts, base = observer(sc, "EKF-P")
    generic = generic_program(sc, opts, checkpoint=True)

    def loss(log_params, tag):
        dtype = "float32" if tag.endswith("float32") else "float64"
        like, ms, ys, us, p_true, v_true, p_start = cast_floating(
            (base, models, sc.ys, sc.us, sc.truth.q[:, :d], sc.truth.qd[:, :d],
             jnp.asarray(PAPER_START)), dtype)  # fmt: skip
        log_params = log_params.astype(dtype)
        params = dataclasses.replace(
            like,
            formulation=PenaltyParams(*jnp.exp(log_params[:3])),
            Q=jnp.diag(jnp.exp(log_params[3:])),
        )

        def one(model):
            if tag == "generic":
                return jnp.mean(rms(generic(model, params, ys, us)[:, :d] - v_true))
            errors = rms_from_rest(model, opts, params, p_start, ys, us, p_true, v_true,
                                   checkpoint=True)  # fmt: skip
            return jnp.mean(errors[d:])

        return jnp.mean(jax.vmap(one)(ms))

    theta = jnp.log(jnp.concatenate([jnp.stack(base.formulation), jnp.diagonal(base.Q)]))
    tags = ("generic", "fast", "fast_float32")
    fns = {}
    for tag in tags:
        fwd = jax.jit(functools.partial(loss, tag=tag))
        grad = jax.jit(jax.value_and_grad(functools.partial(loss, tag=tag)))
        fns[f"forward {tag}"] = functools.partial(fwd, theta)
        fns[f"gradient {tag}"] = functools.partial(grad, theta)
    grads = {tag: np.asarray(fns[f"gradient {tag}"]()[1], np.float64) for tag in tags}
    t = race(fns, max(2, repeats // 4))
    res = {f"{k}_s": v["min"] for k, v in t.items()}
    res["draws"], res["steps"] = draws, sc.steps
    best = {k: v["min"] for k, v in t.items()}
    for tag in tags:
        res[f"gradient_over_forward_{tag}"] = best[f"gradient {tag}"] / best[f"forward {tag}"]
    res["gradient_speedup_fast_over_generic"] = best["gradient generic"] / best["gradient fast"]
    res["gradient_filter_steps_per_s"] = {
        tag: draws * sc.steps / best[f"gradient {tag}"] for tag in tags
    }
    g_gen = grads["generic"]
    res["gradient_max_rel_diff"] = float(
        np.max(np.abs(grads["fast"] - g_gen) / np.maximum(np.abs(g_gen), 1e-300))
    )
    res["gradient_float32_max_rel_diff"] = float(
        np.max(np.abs(grads["fast_float32"] - grads["fast"]) / np.abs(grads["fast"]))
    )
    log(
        f"[gradient] {draws} draws x {sc.steps} steps: gradient/forward "
        f"{res['gradient_over_forward_fast']:.1f} (fast), "
        f"{res['gradient_over_forward_generic']:.1f} (generic); the fast gradient is "
        f"{res['gradient_speedup_fast_over_generic']:.1f}x faster; float32 "
        f"{best['gradient fast'] / best['gradient fast_float32']:.2f}x float64's speed, "
        f"gradient within {res['gradient_float32_max_rel_diff']:.1e} relative"
    )
    return {"gradient": res}


def _without_note(argv: list[str]) -> list[str]:
    out, skip = [], False
    for a in argv:
        if skip or a.startswith("--note="):
            skip = False
            continue
        if a == "--note":
            skip = True
            continue
        out.append(a)
    return out


def main(argv=None) -> None:
    """Re-measure the batched section into an existing ``results.json`` (see the docstring)."""
    parser = argparse.ArgumentParser(description="the batched section of benchmarks/run.py")
    parser.add_argument("--sizes", default="1,16,256,4096", help="numbers of draws, ascending")
    parser.add_argument("--repeats", type=int, default=4, help="rounds per size up to a chunk")
    parser.add_argument("--draws", type=int, default=8, help="draws of the tuning gradient")
    parser.add_argument("--merge", default=str(Path(__file__).resolve().parent / "results.json"),
                        help="results.json to update (its results.md is rewritten)")  # fmt: skip
    parser.add_argument("--note", default="", help="a line on the run, kept in batched_run")
    parser.add_argument("--large-steps", type=int, default=None,
                        help=f"the horizon (samples) timed above {LARGE} draws (default: the "
                        "whole motion)")  # fmt: skip
    parser.add_argument("--rates-only", action="store_true",
                        help="only the rates by size and dtype: the generic/fast comparison and "
                        "the gradient's timings are kept from the file")  # fmt: skip
    args = parser.parse_args(argv)
    from benchmarks import report, run
    from benchmarks.scenario import paper_scenario

    run.configure_jax()
    load_before, t0 = os.getloadavg()[0], time.perf_counter()
    path = Path(args.merge)
    results = json.loads(path.read_text())
    sc = paper_scenario()
    sizes = tuple(int(x) for x in args.sizes.split(","))
    part = batched(sc, sizes, args.repeats, variants=() if args.rates_only else None,
                   large_steps=args.large_steps)  # fmt: skip
    if args.rates_only:
        del part["batched_before_after_256"]
    results.update(part)
    cores = os.cpu_count() or 1
    results["batched_time_over_floor"] = {
        name: 1e6 * cores / max(rates.values()) / results["floor_us"][name]
        for name, rates in results["batched_filter_steps_per_s"].items()
    }
    if not args.rates_only:
        results.update(gradient_cost(sc, 4 * args.repeats, args.draws))
    g = results["gradient"]
    g.setdefault("gradient_filter_steps_per_s", {
        tag: g["draws"] * g["steps"] / g[f"gradient {tag}_s"] for tag in ("generic", "fast")
    })  # fmt: skip
    results["batched_run"] = {
        "when": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "command": "python -m benchmarks.batched " + " ".join(_without_note(argv or sys.argv[1:])),
        "load_before": load_before, "load_after": os.getloadavg()[0],
        "seconds": time.perf_counter() - t0, "note": args.note,
    }  # fmt: skip
    results["targets"] = report.targets_table(results)
    json_path, md_path = report.write(results, path.parent)
    log(f"wrote {json_path} and {md_path}")


if __name__ == "__main__":
    main()
