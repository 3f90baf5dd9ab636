"""Speed and cost of jaxcdpr's EKFs against what a user would use instead, on the paper scenario.

    python benchmarks/run.py [--quick] [--out DIR]      (or python -m benchmarks.run)

Everything runs on the paper's robot and motion (SPEC section 2: 2 s at 1 kHz, 2001 filter
steps, float64), on the CPU unless JAX sees a GPU, with one host device per core. It measures:

1. per-step latency, whole-run time and compile time of one jitted ``filter_run`` of EKF-P and
   EKF-UK (every output), without the tensions, and the hot path's optimisations one by one;
   ``Estimator.update``'s latency from Python (:mod:`benchmarks.single`);
2. the same EKF-P as a NumPy loop, filterpy, dynamax with ``jacfwd`` and dynamax with the
   analytic Jacobian, raced against jaxcdpr (:mod:`benchmarks.peers`);
3. a floor: the step's flops (by hand, cross-checked against XLA's count of the compiled step)
   over the single-core DGEMM rate measured in the run (:mod:`benchmarks.flops`);
4. the batched throughput of a sweep's per-draw program, float64 and float32 side by side, and
   the cost of a tuning gradient (:mod:`benchmarks.batched`; ``python -m benchmarks.batched``
   re-measures that section alone);
5. the smoother's step from ``benchmarks/smoothing.py`` when it provides it (else null).

Timings are the minimum over interleaved repeats (:mod:`benchmarks.harness`). It writes
``results.json`` and ``results.md`` (:mod:`benchmarks.report`) to ``--out``, by default the
git-ignored ``benchmarks/out/``; ``--out benchmarks`` updates the committed results.
``--quick`` is a smoke run (300 steps, few repeats, small batches; well under a minute) whose
numbers mean little.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the package `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import batched, flops, harness, peers, report, scenario, single  # noqa: E402

HERE = Path(__file__).resolve().parent
#: The full run, and ``--quick``'s: steps (None: the whole horizon), repeats, batch sizes,
#: gradient draws, and the variants compiled (None: all; ``--quick`` compiles 17 programs).
CONFIGS = {
    "full": {"steps": None, "repeats": 20, "sizes": (1, 16, 256, 4096), "draws": 8},
    "quick": {
        "steps": 300,
        "repeats": 2,
        "sizes": (2,),
        "draws": 1,
        "rungs": (single.GENERIC, single.FAST),
        "uk": ("pinv, generic", "cholesky, fast path"),
        "variants": ("EKF-P generic", "EKF-P fast"),
    },
}


def configure_jax() -> None:
    """One host device per core and float64 (before JAX starts its backend)."""
    os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count()}")
    import jax

    jax.config.update("jax_enable_x64", True)


def smoother_step_us(sc, repeats) -> dict:
    """``{"EKF-P": us, ..}``: the fixed-interval smoother's time per step, from
    :mod:`benchmarks.smoothing` (its ``step_us(sc, repeats)``, else the ``"smoother"`` rows of
    its ``cost(repeats)``, timed there interleaved with the filter); ``{"EKF-P": None}`` when
    that module or the smoother is not available."""
    try:
        from benchmarks import smoothing

        if hasattr(smoothing, "step_us"):
            res = smoothing.step_us(sc, repeats)
            return res if isinstance(res, dict) else {"EKF-P": float(res)}
        rows = smoothing.cost(repeats)
        return {k: v["smoother"]["min_us"] for k, v in rows.items() if isinstance(v, dict)}
    except Exception as err:  # noqa: BLE001 - another module's work in progress: recorded, not fatal
        harness.log(f"[smoother] not measured: {type(err).__name__}: {err}")
        return {"EKF-P": None}


def run_all(steps, repeats, sizes, draws, rungs=None, uk=None, variants=None) -> dict:
    """Every measurement on the paper scenario (cut to ``steps``), as ``results.json``'s dict
    (the arguments as :data:`CONFIGS`)."""
    t_start = time.perf_counter()
    sc = scenario.paper_scenario(steps)
    results = {"machine": harness.machine(), "steps": sc.steps, "dt": sc.dt}
    harness.log(f"machine: {results['machine']}")
    results.update(single.single_trajectory(sc, repeats, rungs))
    results.update(single.uk_methods(sc, repeats, uk))
    results["estimator_update_us"] = single.estimator_latency(sc)
    opts, params = scenario.observer(sc, "EKF-P")
    args = (sc.robot, params, sc.ys, sc.us)
    full, _ = harness.aot(jax.jit(scenario.full_program(sc, opts)), *args)
    reference = np.asarray(full(*args)[1].means)
    results.update(peers.measure(sc, lambda: full(*args), reference, repeats))
    fl = flops.floor(sc.robot.d, sc.robot.n, results["step_us"], repeats,
                     single.step_flops_xla(sc))  # fmt: skip
    results["floor_us"] = fl["floor_us"]
    results["time_over_floor"] = fl["time_over_floor"]
    results["floor"] = fl
    results["smoother_step_us"] = smoother_step_us(sc, repeats)
    results.update(batched.batched(sc, sizes, max(2, repeats // 5), variants))
    cores = os.cpu_count() or 1
    results["batched_time_over_floor"] = {
        name: 1e6 * cores / max(rates.values()) / fl["floor_us"][name]
        for name, rates in results["batched_filter_steps_per_s"].items()
    }
    results.update(batched.gradient_cost(sc, repeats, draws))
    results["seconds"] = time.perf_counter() - t_start
    results["targets"] = report.targets_table(results)
    return results


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(HERE / "out"),
                        help="folder of results.json and results.md (default benchmarks/out; "
                        "--out benchmarks updates the committed files)")  # fmt: skip
    parser.add_argument("--quick", action="store_true", help="a smoke run (numbers mean little)")
    args = parser.parse_args(argv)
    configure_jax()
    results = run_all(**CONFIGS["quick" if args.quick else "full"])
    results["quick"] = args.quick
    json_path, md_path = report.write(results, Path(args.out))
    harness.log(f"wrote {json_path} and {md_path} in {results['seconds']:.0f} s")


if __name__ == "__main__":
    main()
