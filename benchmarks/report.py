"""The report: ``results.json`` (SPEC section 4's keys, and more) and ``results.md``."""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["TARGETS", "targets_table", "markdown", "write"]

TARGETS = {
    "step_us": 3.0,
    "vs_dynamax_analytic": 3.0,
    "vs_numpy": 20.0,
    "batched_steps_per_s": 1.5e6,
    "floor_ratio": 8.0,
    "compile_s": 2.0,
    "estimator_p99_us": 100.0,
}


def _ratio_row(r: dict, peer: str, label: str, target: float):
    us = r["peers_step_us"].get(peer)
    if us is None:
        return (label, f"n/a ({r['peers_notes'].get(peer, 'not run')})", None)
    ratio = r["peers_ratio"][peer]
    return (label, f"{ratio:.2f}x ({us:.1f} us vs {r['peers_jaxcdpr_step_us']:.2f} us, same race)",
            ratio >= target)  # fmt: skip


def targets_table(r: dict) -> list[dict]:
    """Issue 16's targets: ``[{target, measured, met}]`` (``met`` None: not measured)."""
    step = r["step_us"]
    rows = [
        (f"one EKF step <= {TARGETS['step_us']:g} us (one trajectory, every output)",
         f"EKF-P {step['EKF-P']:.2f} us, EKF-UK {step['EKF-UK']:.2f} us",
         max(step.values()) <= TARGETS["step_us"]),
        _ratio_row(r, "dynamax_analytic", "faster than dynamax with the same analytic Jacobian "
                   ">= 3x", TARGETS["vs_dynamax_analytic"]),
        _ratio_row(r, "numpy", "faster than the NumPy loop (one model evaluation per step) "
                   ">= 20x", TARGETS["vs_numpy"]),
    ]  # fmt: skip
    best = max(max(v.values()) for v in r["batched_filter_steps_per_s"].values())
    rows.append(
        (
            f"batched >= {TARGETS['batched_steps_per_s'] / 1e6:g}M filter-steps/s (every core)",
            f"{best / 1e3:.0f}k",
            best >= TARGETS["batched_steps_per_s"],
        )
    )
    ratio = max(r["time_over_floor"].values())
    rows.append((f"within {TARGETS['floor_ratio']:g}x of the floor at the single-core DGEMM "
                 f"peak", f"{ratio:.1f}x", ratio <= TARGETS["floor_ratio"]))  # fmt: skip
    comp = max(r["compile_s"].values())
    rows.append(("compile <= 2 s per observer", f"{comp:.2f} s", comp <= TARGETS["compile_s"]))
    lat = r.get("estimator_update_us")
    if lat:
        rows.append((f"Estimator.update p99 < {TARGETS['estimator_p99_us']:g} us (from Python)",
                     f"median {lat['median']:.1f} us, p99 {lat['p99']:.1f} us",
                     lat["p99"] < TARGETS["estimator_p99_us"]))  # fmt: skip
    return [{"target": a, "measured": b, "met": c} for a, b, c in rows]


def markdown(r: dict) -> str:
    """``results.md`` from the results."""
    steps = r["steps"]
    horizon, rate = (steps - 1) * r["dt"], 1 / r["dt"]
    lines = [
        "# jaxcdpr benchmark",
        "",
        f"Machine: {r['machine']}. Paper scenario: {steps} filter steps ({horizon:g} s at "
        f"{rate:g} Hz), "
        f"float64; `python benchmarks/run.py{' --quick' if r.get('quick') else ''}` took "
        f"{r['seconds']:.0f} s.",
        "",
        "## One trajectory (jitted, the step inside `lax.scan`)",
        "",
        "| observer | per step [us] | means only | without tensions | whole run [ms] | "
        "compile [s] | floor [us] | time / floor |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name in r["step_us"]:
        lines.append(
            f"| {name} | {r['step_us'][name]:.2f} | {r['step_us_means_only'][name]:.2f} | "
            f"{r['step_us_without_tensions'][name]:.2f} | {r['run_ms'][name]:.1f} | "
            f"{r['compile_s'][name]:.2f} | {r['floor_us'][name]:.2f} | "
            f"{r['time_over_floor'][name]:.1f}x |"
        )
    fl = r["floor"]
    small = fl["small_products_flop_per_s"]
    lat = r["estimator_update_us"]
    lines += [
        "",
        f"Per step: `filter_run` with every output (means, variances, NIS, tensions, "
        f"log-likelihoods); 'means only' returns the means alone (XLA drops the rest); "
        f"'without tensions' every output but the tensions. `Estimator.update` called from "
        f"Python per sample: median {lat['median']:.1f} us, p99 {lat['p99']:.1f} us.",
        "",
        f"Floor: {fl['flops_per_step']['total']} flop per step counted by hand (model "
        f"{fl['flops_per_step']['model']}, Jacobian {fl['flops_per_step']['jacobian']}, covariance "
        f"predict {fl['flops_per_step']['covariance_predict']}, update "
        f"{fl['flops_per_step']['update']}; XLA counts "
        + ", ".join(f"{k} {v:.0f}" for k, v in fl["xla_flops"].items())
        + f" for the compiled step; the dense generic step is about "
        f"{fl['dense_flops_per_step']}) over the single-core DGEMM peak measured in this run, "
        f"{fl['peak_gflops']:.1f} Gflop/s (sizes "
        + ", ".join(f"{k}: {v:.1f}" for k, v in fl["dgemm_gflops_by_size"].items())
        + f"; for 14 x 14 products: a dependent chain in `lax.scan` "
        f"{small['scan_chain_14x14'] / 1e9:.2f}, a batch in XLA "
        f"{small['xla_batched_14x14'] / 1e9:.2f}, in NumPy "
        f"{small['numpy_batched_14x14'] / 1e9:.2f}).",
        "",
        "## Against what a user would use instead (EKF-P's model and motion, one race)",
        "",
        "| implementation | per step [us] | slower than jaxcdpr | max abs diff of estimates |",
        "| --- | --- | --- | --- |",
        f"| jaxcdpr (`filter_run`, every output) | {r['peers_jaxcdpr_step_us']:.2f} | 1 | - |",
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
    smooth = {k: v for k, v in r.get("smoother_step_us", {}).items() if v is not None}
    if smooth:
        lines += ["", "Fixed-interval RTS smoother per step (from `benchmarks/smoothing.py`, raced "
                  "there with the filter): " + ", ".join(f"{k} {v:.2f} us" for k, v in
                                                        smooth.items()) + "."]  # fmt: skip
    lines += [
        "",
        "## Batched: a sweep's per-draw program (vmap over draws, shard_map over devices, chunks "
        "of 256)",
        "",
    ]
    cols = [(name, "", v) for name, v in r["batched_filter_steps_per_s"].items()]
    cols += [(name, " float32", v) for name, v in
             r.get("batched_filter_steps_per_s_float32", {}).items()]  # fmt: skip
    lines += [
        "| draws | " + " | ".join(f"{name}{tag}" for name, tag, _ in cols) + " |",
        "| --- | " + " | ".join("---" for _ in cols) + " |",
    ]
    sizes = list(next(iter(r["batched_filter_steps_per_s"].values())))
    for s in sizes:
        cells = [f"{v[s] / 1e3:.0f}k" if s in v else "" for _, _, v in cols]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    lines += ["", f"Filter-steps per second (draws x {steps} steps / wall time)."]
    run = r.get("batched_run")
    if run:
        lines += ["", f"This section: {run['when']}, `{run['command']}`, load average "
                  f"{run['load_before']:.1f} before and {run['load_after']:.1f} after "
                  f"({run['seconds']:.0f} s); {run.get('note', '')}"]  # fmt: skip
    if "batched_time_over_floor" in r:
        lines.append("Best batched rate over the floor (both cores at the single-core DGEMM "
                     "peak): " + ", ".join(f"{k} {v:.1f}x" for k, v in
                                           r["batched_time_over_floor"].items()) + ".")  # fmt: skip
    for dt, by in r.get("batched_dtype_rms_diff", {}).items():
        lines.append(f"{dt} against float64, the RMS errors of the same draws: " + ", ".join(
            f"{k} max rel diff {v['max_rel']:.1e} (max abs {v['max_abs']:.1e} m or m/s, "
            f"smallest RMS {v['min_rms']:.1e})" for k, v in by.items()) + ".")  # fmt: skip
    lines += [
        "",
        "The generic path against the fast one on the same per-draw program, one chunk, float64:",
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
    for tag in [t for t in ("generic", "fast", "fast_float32") if f"forward {t}_s" in g]:
        lines.append(
            f"| {tag} | {g[f'forward {tag}_s']:.3f} | {g[f'gradient {tag}_s']:.3f} | "
            f"{g[f'gradient_over_forward_{tag}']:.1f} |"
        )
    if "gradient_filter_steps_per_s" in g:
        lines += ["", "Gradient throughput (draws x steps / value-and-gradient time): " + ", ".join(
            f"{k} {v / 1e3:.0f}k filter-steps/s" for k, v in
            g["gradient_filter_steps_per_s"].items()) + "."]  # fmt: skip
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


def write(results: dict, out: Path) -> tuple[Path, Path]:
    """Write ``results.json`` and ``results.md`` into ``out`` (created); their paths.

    The long-log measurement (``benchmarks/long_log.py``, minutes of CSV work, run on its own)
    is carried into ``results.json`` as ``long_log`` from the ``long_log.json`` in ``out``.
    """
    out.mkdir(parents=True, exist_ok=True)
    long_log = out / "long_log.json"
    if long_log.exists():
        results = {**results, "long_log": json.loads(long_log.read_text())}
    paths = out / "results.json", out / "results.md"
    paths[0].write_text(json.dumps(results, indent=2) + "\n")
    paths[1].write_text(markdown(results))
    return paths
