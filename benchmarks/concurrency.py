"""Several ``jaxcdpr estimate`` processes at once must all finish (the hang of issue 20).

Simulates four logs (the paper robot and the 8-cable robot, two motions each, 0.5 ms, 2.4 s),
then runs rounds of four concurrent ``jaxcdpr estimate`` processes (EKF-P, EKF-UK with the
Cholesky and with the pinv form), each under a timeout, and counts the processes that did not
finish. Before the fix about 1 process in 16 hung for ever on a 2-core machine.

    python benchmarks/concurrency.py [--rounds 8] [--timeout 120] [--rows-dt 5e-4]

Exit status 1 if any process timed out or failed; a JSON summary on stdout.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROBOTS = {
    "a": ("paper", ["1.0", "1.0", "1.2"], ["--filter", "ekf-p"]),
    "b": ("spatial_8cable", ["1.1", "1.1", "1.1"], ["--filter", "ekf-uk"]),
    "c": ("paper", ["1.0", "0.7", "1.2"], ["--filter", "ekf-uk", "--uk-method", "pinv"]),
    "d": ("spatial_8cable", ["0.9", "1.1", "0.95"], ["--filter", "ekf-p"]),
}


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "jaxcdpr", *args]


def _robot_path(name: str) -> str:
    if name == "paper":
        return "paper"
    from importlib.resources import files

    return str(files("jaxcdpr.robots") / f"{name}.toml")


def run(rounds: int, timeout: float, dt: float, duration: float, folder: Path) -> dict:
    """Simulate the logs in ``folder`` and run ``rounds`` rounds of concurrent estimates."""
    for key, (robot, to, _) in ROBOTS.items():
        subprocess.run(
            _cli("simulate", "--robot", _robot_path(robot), "--to", *to, "--duration",
                 str(duration), "--dt", str(dt), "--log", str(folder / f"L_{key}.csv")),
            check=True, capture_output=True,
        )  # fmt: skip
    outcomes = []
    start = time.perf_counter()
    for r in range(rounds):
        procs = {
            key: subprocess.Popen(
                _cli(
                    "estimate",
                    "--robot",
                    _robot_path(robot),
                    "--log",
                    str(folder / f"L_{key}.csv"),
                    "--out",
                    str(folder / f"E_{key}.csv"),
                    *flags,
                ),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
            )  # fmt: skip
            for key, (robot, _, flags) in ROBOTS.items()
        }
        deadline = time.perf_counter() + timeout
        for key, proc in procs.items():
            try:
                proc.wait(max(deadline - time.perf_counter(), 0.1))
                status = "ok" if proc.returncode == 0 else f"exit {proc.returncode}"
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                status = "hung"
            outcomes.append({"round": r + 1, "log": key, "status": status})
    bad = [o for o in outcomes if o["status"] != "ok"]
    return {
        "processes": len(outcomes),
        "hung": sum(o["status"] == "hung" for o in outcomes),
        "failed": len(bad),
        "bad": bad,
        "seconds": time.perf_counter() - start,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=8, help="rounds of 4 (default: 8)")
    parser.add_argument("--timeout", type=float, default=120.0, help="per round, s (default 120)")
    parser.add_argument("--dt", type=float, default=5e-4, help="sample time, s (default 5e-4)")
    parser.add_argument("--duration", type=float, default=2.4, help="motion, s (default 2.4)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        summary = run(args.rounds, args.timeout, args.dt, args.duration, Path(tmp))
    print(json.dumps(summary, indent=2))
    return 1 if summary["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
