"""Concurrent estimates and the command line's watchdog (issue 20: the hang of parallel runs)."""

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_watchdog_stops_a_stalled_estimate_with_status_1_and_writes_nothing(tmp_path):
    # A stand-in for a computation that never returns: estimate_log blocks for longer than the
    # watchdog's limit. The process must exit 1 with a message and leave no output behind.
    log, out = tmp_path / "L.csv", tmp_path / "E.csv"
    script = textwrap.dedent(f"""
        import sys, time
        from jaxcdpr.cli import main
        assert main(["simulate", "--robot", "paper", "--to", "0.9", "0.85", "0.95",
                     "--duration", "0.3", "--log", r"{log}"]) == 0
        import jaxcdpr.estimation as est
        def stalled(*args, **kwargs):
            time.sleep(60)
        est.estimate_log = stalled
        sys.exit(main(["estimate", "--robot", "paper", "--log", r"{log}", "--out", r"{out}",
                       "--stall-timeout", "2"]))
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert proc.returncode == 1, proc.stderr
    assert "made no progress for 2 s" in proc.stderr
    assert not out.exists()
    assert not list(tmp_path.glob("E.csv*"))


@pytest.mark.slow
def test_concurrent_estimates_all_finish():
    # Two rounds of four processes on two cores; a hang shows as a timeout (before the fix,
    # about one process in 16 hung for ever). The full check is benchmarks/concurrency.py.
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "concurrency.py"), "--rounds", "2",
         "--duration", "1.0", "--timeout", "240"],
        capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
