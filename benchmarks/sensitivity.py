"""Sensitivity study: RMS estimation error vs model mismatch and vs encoder resolution.

    python benchmarks/sensitivity.py [--draws 128] [--out benchmarks/out]
    python benchmarks/sensitivity.py --robot ROBOT.toml --to X Y [Z] [--from X Y [Z]]
        [--duration 2] [--counts 600 2048 8192] [--dt 4e-3 2e-3 1e-3] [--target 1e-3]

Two axes, both EKFs, Monte-Carlo over mass draws (vmapped and sharded, :mod:`jaxcdpr.sweeps`):
1. the spread of the observers' mass error, ``m, Jm x 1 + U[0, spread]`` (inertia only, as the
   paper's Table 3), for spread in 0, 2.5, 5, 10, 20, 40 %;
2. the encoder resolution (pulses per revolution, 4x mode) at the paper's 10 % spread; each
   resolution is a new "real system" run (the quantization changes) and its own ``R``.
It also measures the throughput of the vmapped sweep against a Python loop over the same draws
(side by side, in one run) and writes ``sensitivity.json`` and ``sensitivity.png`` to ``--out``.

With ``--robot``: any robot file and motion; the grid of encoder resolutions (counts per
revolution) and sample times of :func:`jaxcdpr.studies.resolution_study` (each cell a new
"real system" and the observers' defaults for it), written as ``resolution.json`` and
``resolution.png``: the median velocity RMS of EKF-P over the draws per cell against the
``--target`` (1 mm/s), answering "which encoder and which loop rate do I need?".
"""

from __future__ import annotations

import argparse
import dataclasses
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

from jaxcdpr.filtering import run_from_rest  # noqa: E402
from jaxcdpr.options import OBSERVER_NAMES  # noqa: E402
from jaxcdpr.paper import StudyConfig, simulate_paper_motion  # noqa: E402
from jaxcdpr.robot import PAPER_START, paper_robot  # noqa: E402
from jaxcdpr.sweeps import draw_models, sweep  # noqa: E402

SPREADS = (0.0, 0.025, 0.05, 0.1, 0.2, 0.4)
PPRS = (50, 100, 150, 300, 600, 1200)
VELOCITY = slice(3, 6)


def bands(rms: np.ndarray) -> dict:
    """Median and 5-95 % band of the velocity RMS norm ``sqrt(vx^2 + vy^2 + vz^2)``."""
    speed = np.linalg.norm(rms[:, VELOCITY], axis=1)
    return {
        "median": float(np.median(speed)),
        "p5": float(np.percentile(speed, 5)),
        "p95": float(np.percentile(speed, 95)),
    }


def resolution_main(args, out: Path) -> None:
    """``--robot``: the encoder-resolution x sample-time grid of any robot (see the docstring)."""
    from jaxcdpr.robot_files import load_robot
    from jaxcdpr.studies import resolution_study

    robot = load_robot(args.robot)
    if args.to is None or len(args.to) != robot.d:
        sys.exit(f"--to: expected {robot.d} coordinates for {robot.name}")
    result = resolution_study(
        robot, args.to, start=args.from_, duration=args.duration, counts=args.counts,
        dts=args.dt, draws=args.draws, spread=args.spread,
        progress=lambda m: print(f"[sensitivity] {m}", file=sys.stderr, flush=True),
    )  # fmt: skip
    result["target"] = args.target
    (out / "resolution.json").write_text(json.dumps(result, indent=2) + "\n")
    plot_resolution(result, out / "resolution.png")
    med = np.asarray(result["EKF-P"]["median"])
    for i, c in enumerate(result["counts"]):
        cells = "  ".join(f"{v:.2e}" for v in med[i])
        print(f"{c:>7} counts/rev: EKF-P median |v| RMS {cells} m/s (dt {result['dt']})")
    ok = [(c, t) for i, c in enumerate(result["counts"]) for j, t in enumerate(result["dt"])
          if med[i, j] <= args.target]  # fmt: skip
    print(f"cells at or below {args.target:g} m/s: {ok or 'none'}")
    print(f"wrote {out / 'resolution.json'} and {out / 'resolution.png'}", file=sys.stderr)


def plot_resolution(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    med = np.asarray(result["EKF-P"]["median"])
    fk = np.asarray(result["FK"])
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for j, dt in enumerate(result["dt"]):
        ax.plot(result["counts"], med[:, j], f"C{j}o-", label=f"EKF-P, dt {dt * 1e3:g} ms")
        ax.plot(result["counts"], fk[:, j], f"C{j}:", lw=1)
    ax.axhline(result["target"], color="k", lw=1, ls="--", label=f"{result['target']:g} m/s")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("encoder resolution [counts/rev]")
    ax.set_ylabel("velocity RMS norm [m/s] (median; dotted: filtered FK)")
    ax.set_title(f"{result['robot']}: which encoder and loop rate? ({result['draws']} draws, "
                 f"{result['perturb']} x 1+U[0, {result['spread']:g}])", fontsize=9)  # fmt: skip
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--draws", type=int, default=128)
    parser.add_argument("--loop-draws", type=int, default=16)
    parser.add_argument("--out", default="benchmarks/out")
    parser.add_argument("--robot", help="any robot file: the resolution x sample-time grid")
    parser.add_argument("--to", type=float, nargs="+", help="end of the motion (--robot), m")
    parser.add_argument("--from", dest="from_", type=float, nargs="+", help="start, m")
    parser.add_argument("--duration", type=float, default=2.0, help="motion time, s")
    parser.add_argument("--counts", type=int, nargs="+", default=[600, 2048, 8192, 32768])
    parser.add_argument("--dt", type=float, nargs="+", default=[4e-3, 2e-3, 1e-3])
    parser.add_argument("--spread", type=float, default=0.1, help="m, Jm x 1+U[0, spread]")
    parser.add_argument("--target", type=float, default=1e-3, help="velocity RMS goal, m/s")
    args = parser.parse_args()
    jax.config.update("jax_enable_x64", True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.robot:
        resolution_main(args, out)
        return

    robot = paper_robot()
    study = StudyConfig(uk_method="cholesky")  # the paper scenario's options and parameters
    observers = study.observers(robot)  # {name: (ObserverOptions, ObserverParams)}
    p_start = jnp.asarray(PAPER_START)
    truth = simulate_paper_motion(robot, study)
    key = jax.random.PRNGKey(0)
    results = {"spread": {}, "ppr": {}, "draws": args.draws}

    for spread in SPREADS:
        models = draw_models(robot, key, args.draws, spread)
        rms = sweep(models, truth, p_start, observers)
        results["spread"][str(spread)] = {name: bands(rms[name]) for name in OBSERVER_NAMES}
        print(
            f"spread {spread:5.3f}: "
            + ", ".join(
                f"{n} median |v| RMS {results['spread'][str(spread)][n]['median']:.3e}"
                for n in OBSERVER_NAMES
            ),
            file=sys.stderr,
        )

    for ppr in PPRS:
        counts = jnp.full_like(robot.counts_per_rev, 4.0 * ppr)
        true_robot = dataclasses.replace(robot, counts_per_rev=counts)
        truth_ppr = simulate_paper_motion(true_robot, study)
        models = draw_models(true_robot, key, args.draws, 0.1)
        rms = sweep(models, truth_ppr, p_start, study.observers(true_robot))  # its own R
        results["ppr"][str(ppr)] = {name: bands(rms[name]) for name in OBSERVER_NAMES}
        print(
            f"ppr {ppr:5d}: "
            + ", ".join(
                f"{n} median |v| RMS {results['ppr'][str(ppr)][n]['median']:.3e}"
                for n in OBSERVER_NAMES
            ),
            file=sys.stderr,
        )

    # Throughput, side by side: the vmapped + sharded sweep vs a Python loop of jitted runs.
    n = args.loop_draws
    models = draw_models(robot, jax.random.PRNGKey(1), args.draws, 0.1)
    ekf_p = {"EKF-P": observers["EKF-P"]}
    sweep(models, truth, p_start, ekf_p)  # compiled above
    t0 = time.perf_counter()
    sweep(models, truth, p_start, ekf_p)
    t_sweep = time.perf_counter() - t0
    one = [jax.tree.map(lambda x, i=i: x[i], models) for i in range(n)]

    opts, params = observers["EKF-P"]
    one_run = jax.jit(run_from_rest, static_argnums=1)

    def run(m):
        return one_run(
            m, opts, params, p_start, truth.theta_measured, truth.tau
        ).means.block_until_ready()

    run(one[0])
    t0 = time.perf_counter()
    for m in one:
        run(m)
    t_loop = time.perf_counter() - t0
    steps = truth.t.shape[0]
    results["throughput"] = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, "
        f"{len(jax.devices())} {jax.devices()[0].platform} device(s)",
        "sweep_draws_per_s": args.draws / t_sweep,
        "sweep_filter_steps_per_s": args.draws * steps / t_sweep,
        "loop_draws_per_s": n / t_loop,
        "loop_filter_steps_per_s": n * steps / t_loop,
        "speedup": (args.draws / t_sweep) / (n / t_loop),
    }
    print(json.dumps(results["throughput"], indent=2), file=sys.stderr)
    (out / "sensitivity.json").write_text(json.dumps(results, indent=2) + "\n")
    plot(results, out / "sensitivity.png")
    print(f"wrote {out / 'sensitivity.json'} and {out / 'sensitivity.png'}", file=sys.stderr)


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, axis, xlabel, scale in (
        (axes[0], "spread", "mass-model error spread [%] (m, Jm x 1+U[0, s])", 100.0),
        (axes[1], "ppr", "encoder resolution [pulses/rev, 4x], spread 10 %", 1.0),
    ):
        xs = np.array([float(k) for k in results[axis]]) * scale
        for i, name in enumerate(OBSERVER_NAMES):
            rows = [results[axis][k][name] for k in results[axis]]
            med = [r["median"] for r in rows]
            ax.fill_between(
                xs,
                [r["p5"] for r in rows],
                [r["p95"] for r in rows],
                color=f"C{i}",
                alpha=0.2,
                lw=0,
            )
            ax.plot(xs, med, f"C{i}o-" if i == 0 else f"C{i}s--", label=f"{name} median")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("velocity RMS norm [m/s]")
        ax.grid(alpha=0.3)
        if axis == "ppr":
            ax.set_xscale("log")
            ax.set_yscale("log")
    axes[0].legend()
    fig.suptitle(f"Sensitivity of EKF-P and EKF-UK ({results['draws']} draws; 5-95 % bands)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
