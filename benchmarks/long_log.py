"""Long logs: ``jaxcdpr estimate`` on 1e5 and 1e6 rows, rows per second and peak memory.

The log is the paper robot at rest at its home for the whole length, with the encoder counts of
that pose plus a slow one-count dither and the static holding torques, written as counts (a
valid log of any length without simulating it). Each size runs in its own process; the peak
resident memory is that process's ``ru_maxrss``. Memory must not grow with the log length
(the log is read and filtered in chunks of ``--chunk-rows``, 100 000 by default).

    python benchmarks/long_log.py [--rows 100000 1000000] [--smooth] [--out benchmarks/out]

Writes ``long_log.json``: ``{"rows": {"filter": {N: {"seconds": .., "rows_per_s": ..,
"peak_rss_mb": ..}}, "smooth": {..}}}`` (``smooth`` with ``--smooth``: ``estimate --smooth``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

_MEASURE = """
import resource, subprocess, sys, time
start = time.perf_counter()
status = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE).returncode
seconds = time.perf_counter() - start
peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss  # KiB on Linux
print(status, seconds, peak)
"""


def write_rest_log(path: Path, rows: int, dt: float = 1e-3) -> None:
    """The paper robot at rest at home for ``rows`` samples (counts and holding torques)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxcdpr.motion import tension_distribution
    from jaxcdpr.robot import paper_robot

    robot = paper_robot()
    # Holding torques tau = -r T, with tensions that carry the weight (wrench m (g - pdd)).
    tension = tension_distribution(robot, robot.home, robot.mass * robot.gravity, 5.0, 200.0)
    assert np.all(np.asarray(tension) >= 5.0 - 1e-9)
    tau = -robot.winch_radius * tension
    n = robot.n
    k = np.arange(rows)
    dither = ((k // 5000) % 2)[:, None] * (np.arange(n)[None, :] == 0)  # one count, slowly
    counts = np.zeros((rows, n), dtype=np.int64) + dither
    header = ["t", *(f"count_{i + 1}" for i in range(n)), *(f"tau_{i + 1}" for i in range(n))]
    taus = " ,".join(f"{float(v):.9g}" for v in np.asarray(tau)).replace(" ", "")
    with open(path, "w") as handle:
        handle.write(",".join(header) + "\n")
        block = 100_000
        for lo in range(0, rows, block):
            hi = min(lo + block, rows)
            lines = [
                f"{kk * dt:.6f}," + ",".join(str(c) for c in counts[kk]) + "," + taus
                for kk in range(lo, hi)
            ]
            handle.write("\n".join(lines) + "\n")


def measure(log: Path, out: Path, chunk_rows: int, smooth: bool = False) -> dict:
    cmd = [sys.executable, "-m", "jaxcdpr", "estimate", "--robot", "paper", "--log", str(log),
           "--out", str(out), "--chunk-rows", str(chunk_rows)]  # fmt: skip
    if smooth:
        cmd.append("--smooth")
    proc = subprocess.run([sys.executable, "-c", _MEASURE, *cmd], capture_output=True, text=True)
    status, seconds, peak = proc.stdout.split()[-3:]
    if int(status) != 0:
        raise RuntimeError(f"estimate failed on {log}: {proc.stderr[-2000:]}")
    return {"seconds": float(seconds), "peak_rss_mb": int(peak) / 1024}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, nargs="+", default=[100_000, 1_000_000])
    parser.add_argument("--chunk-rows", type=int, default=100_000)
    parser.add_argument("--out", default="benchmarks/out", help="folder of long_log.json")
    parser.add_argument("--smooth", action="store_true", help="also time estimate --smooth")
    args = parser.parse_args(argv)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for rows in args.rows:
            log = Path(tmp) / f"rest_{rows}.csv"
            start = time.perf_counter()
            write_rest_log(log, rows)
            written = time.perf_counter() - start
            for mode in ("filter", "smooth") if args.smooth else ("filter",):
                r = measure(log, Path(tmp) / f"est_{rows}.csv", args.chunk_rows, mode == "smooth")
                r["rows_per_s"] = rows / r["seconds"]
                r["log_written_s"] = written
                results.setdefault(mode, {})[str(rows)] = r
                print(f"{mode}: {rows:>9} rows: {r['seconds']:.1f} s "
                      f"({r['rows_per_s'] / 1e3:.1f}k rows/s), peak RSS {r['peak_rss_mb']:.0f} MB",
                      flush=True)  # fmt: skip
    Path(args.out).mkdir(parents=True, exist_ok=True)
    payload = {"chunk_rows": args.chunk_rows, "rows": results}
    (Path(args.out) / "long_log.json").write_text(json.dumps(payload, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
