"""The timing harness: interleaved repeats, the minimum, compile time from empty caches.

The machine is shared, so every variant compared is timed in the same rounds (round robin) and
the minimum is kept (the least disturbed run); the median is kept too. Nothing here touches JAX's
configuration: :func:`benchmarks.run.main` sets the device count and float64.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

__all__ = ["log", "machine", "block", "wall", "race", "aot", "write_result"]


def log(msg: str) -> None:
    """Progress on stderr (stdout stays free)."""
    print(msg, file=sys.stderr, flush=True)


def machine() -> str:
    """One line naming the CPU, the cores, the software versions and JAX's devices."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    dev = jax.devices()
    precision = "float64" if jax.config.jax_enable_x64 else "float32"
    return (
        f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.machine()}, "
        f"Python {platform.python_version()}, jax {jax.__version__}, numpy {np.__version__}, "
        f"{len(dev)} {dev[0].platform} device(s), {precision}"
    )


def block(x):
    """``x`` once every array in it is computed."""
    return jax.block_until_ready(x)


def wall(fn: Callable[[], object]) -> float:
    """Seconds of one ``fn()``, waiting for its arrays."""
    t0 = time.perf_counter()
    block(fn())
    return time.perf_counter() - t0


def race(
    fns: dict[str, Callable[[], object]], repeats: int, rounds: dict[str, int] | None = None
) -> dict[str, dict[str, float]]:
    """Time each ``fn()`` ``repeats`` times, round robin after one warm-up call each.

    Args:
      rounds: for a slow ``fn``, how many of the first rounds include it (default every one):
        it is still timed side by side with the others.

    Returns:
      ``{name: {"min": s, "median": s}}``.
    """
    rounds = rounds or {}
    times = {k: [] for k in fns}
    for fn in fns.values():
        block(fn())
    for i in range(repeats):
        for k, fn in fns.items():
            if i < rounds.get(k, repeats):
                times[k].append(wall(fn))
    return {k: {"min": min(v), "median": float(np.median(v))} for k, v in times.items()}


def aot(jitted, *args):
    """``(compiled, seconds)``: trace, lower and compile ``jitted`` from empty caches.

    The seconds are what a first call costs (the caches are cleared first).
    """
    jax.clear_caches()
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    return compiled, time.perf_counter() - t0


def write_result(result: dict, out, results=None, key: str | None = None) -> None:
    """Write a standalone benchmark's ``result`` to ``out`` (JSON) and, with ``results`` (a
    results.json path), replace that file's ``key`` with it, its other keys unchanged."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print("wrote", out)
    if results:
        path = Path(results)
        whole = json.loads(path.read_text())
        whole[key] = result
        path.write_text(json.dumps(whole, indent=2) + "\n")
        print(f"wrote the {key!r} key of", path)
