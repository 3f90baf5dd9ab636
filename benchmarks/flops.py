"""The floor: the floating-point operations of one EKF step, counted by hand and
cross-checked against XLA's count of the compiled step, over the peak single-core float64
matrix-multiply rate (DGEMM) measured on this machine in the same run."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.harness import log, race, wall

__all__ = [
    "step_flops",
    "dense_step_flops",
    "xla_step_flops",
    "peak_dgemm",
    "peak_rate",
    "floor",
]

#: DGEMM sizes timed for the peak (large enough to run at the core's peak rate).
DGEMM_SIZES = (512, 768, 1024)
_DGEMM = """
import json, sys, time
import numpy as np
sizes, repeats = json.loads(sys.argv[1]), int(sys.argv[2])
rng = np.random.default_rng(0)
out = {}
for n in sizes:
    a, b = rng.standard_normal((n, n)), rng.standard_normal((n, n))
    a @ b
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter(); a @ b; best = min(best, time.perf_counter() - t0)
    out[str(n)] = 2 * n**3 / best
print(json.dumps(out))
"""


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


def xla_step_flops(compiled) -> float:
    """XLA's own count of the floating-point operations of a compiled program
    (``compiled.cost_analysis()["flops"]``)."""
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost["flops"])


def peak_dgemm(repeats: int, sizes=DGEMM_SIZES) -> dict:
    """The single-core float64 matrix-multiply rate, flop/s, by size and its best (``peak``).

    Measured with NumPy's BLAS in a subprocess started with one BLAS/OpenMP thread (the
    thread count is read when the BLAS library loads, so it cannot be set in this process
    once NumPy is imported).
    """
    env = dict(os.environ)
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
                "BLIS_NUM_THREADS"):  # fmt: skip
        env[var] = "1"
    res = subprocess.run(
        [sys.executable, "-c", _DGEMM, json.dumps(list(sizes)), str(max(3, repeats))],
        env=env, capture_output=True, text=True, check=True,
    )  # fmt: skip
    rates = json.loads(res.stdout)
    return {"by_size": rates, "peak": max(rates.values())}


def peak_rate(repeats: int) -> dict:
    """Best float64 rate measured for 14 x 14 matrix products on this machine, flop/s (for
    reference: the floor uses :func:`peak_dgemm`)."""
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
    t = min(wall(lambda: xn @ yn) for _ in range(repeats))
    out["numpy_batched_14x14"] = batch * 2 * n**3 / t
    out["best"] = max(out.values())
    return out


def floor(d: int, n: int, step_us: dict, repeats: int, xla_flops: dict) -> dict:
    """The floor of a step of a robot with ``d`` and ``n`` at the peak DGEMM rate, and
    ``step_us`` over it; ``xla_flops``: ``{observer: XLA's count of its compiled step}``.

    The hand count (:func:`step_flops`) is the algorithm's; XLA's also counts the elementwise
    work of the step as compiled (the missing-measurement masks, symmetrisations, tensions),
    so it is larger. The floor uses the hand count, the stricter of the two.
    """
    counts = step_flops(d, n)
    dgemm = peak_dgemm(repeats)
    small = peak_rate(repeats)
    peak = dgemm["peak"]
    floor_us = 1e6 * counts["total"] / peak
    res = {
        # EKF-UK's step differs from EKF-P's only in the scalars (b, k, c) of the n x n system.
        "flops": {name: counts["total"] for name in step_us},
        "xla_flops": dict(xla_flops),
        "xla_over_hand": {k: v / counts["total"] for k, v in xla_flops.items()},
        "peak_gflops": peak / 1e9,
        "dgemm_gflops_by_size": {k: v / 1e9 for k, v in dgemm["by_size"].items()},
        "flops_per_step": counts,
        "dense_flops_per_step": dense_step_flops(d, n),
        "small_products_flop_per_s": small,
        "floor_us": {name: floor_us for name in step_us},
        "time_over_floor": {name: us / floor_us for name, us in step_us.items()},
    }
    log(
        f"[floor] {counts['total']} flop/step by hand (XLA: "
        + ", ".join(f"{k} {v:.0f}" for k, v in xla_flops.items())
        + f"), single-core DGEMM peak {peak / 1e9:.2f} Gflop/s: floor {floor_us:.2f} us; "
        "measured/floor " + ", ".join(f"{k} {v:.1f}x" for k, v in res["time_over_floor"].items())
    )
    return res
