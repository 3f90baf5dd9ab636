"""Faulty sensors (issue 17): a burst of wrong counts, a stuck encoder, dropped rows.

A simulated paper log with a +100-count burst of 5 samples on encoder 1, encoder 2 stuck for
0.2 s and 30 rows without readings: the innovation gate keeps the estimate within a few percent
of the clean log's and the warnings name the encoders and the times; without the gate the
estimate is lost (tens of mm/s).
"""

import csv
import json

import numpy as np
import pytest

from jaxcdpr.cli import main
from jaxcdpr.options import ObserverOptions
from jaxcdpr.updates import gate_readings


def _rms(est_path, truth_path, axes=("vx", "vy", "vz")):
    est = np.genfromtxt(est_path, delimiter=",", names=True)
    truth = np.genfromtxt(truth_path, delimiter=",", names=True)
    return np.array([np.sqrt(np.mean((est[a] - truth[a]) ** 2)) for a in axes])


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("faults")
    log, truth, bad = folder / "L.csv", folder / "T.csv", folder / "G.csv"
    assert main(["-q", "simulate", "--robot", "paper", "--to", "1.0", "1.0", "1.5", "--duration",
                 "1.6", "--log", str(log), "--truth", str(truth), "--counts"]) == 0  # fmt: skip
    rows = list(csv.reader(open(log)))
    head, body = rows[0], rows[1:]
    c1, c2 = head.index("count_1"), head.index("count_2")
    for k in range(600, 605):  # a burst of +100 counts on encoder 1
        body[k][c1] = str(int(body[k][c1]) + 100)
    for k in range(900, 1100):  # encoder 2 stuck for 0.2 s
        body[k][c2] = body[899][c2]
    for k in range(1200, 1230):  # 30 rows without readings
        for c, name in enumerate(head):
            if name.startswith("count_"):
                body[k][c] = ""
    csv.writer(open(bad, "w", newline="")).writerows([head] + body)
    return folder, log, truth, bad


def _estimate(folder, log, tag, gate):
    out, summary = folder / f"E_{tag}.csv", folder / f"S_{tag}.json"
    argv = ["-q", "estimate", "--robot", "paper", "--log", str(log), "--out", str(out),
            "--gate", str(gate), "--json", str(summary)]  # fmt: skip
    assert main(argv) == 0
    return out, json.loads(summary.read_text())


def test_gated_estimate_of_a_faulty_log_stays_near_the_clean_one(logs, capsys):
    folder, log, truth, bad = logs
    clean, clean_summary = _estimate(folder, log, "clean", 5)
    gated, summary = _estimate(folder, bad, "gated", 5)
    ungated, _ = _estimate(folder, bad, "ungated", 0)
    ref, got, lost = (_rms(p, truth) for p in (clean, gated, ungated))
    # Observed: gated / clean 1.00-1.04 per axis (target 1.5); ungated 20-25x the clean RMS.
    assert np.all(got <= 1.15 * ref), (got, ref)
    assert np.all(lost >= 5.0 * ref), (lost, ref)
    assert clean_summary["warnings"] == []  # the gate rejects nothing on a clean log
    kinds = {(w["kind"], w.get("encoder")) for w in summary["warnings"]}
    assert ("rejected", 1) in kinds and ("stuck", 2) in kinds
    burst = next(w for w in summary["warnings"] if w["kind"] == "rejected" and w["encoder"] == 1)
    assert 0.599 <= burst["t_start"] <= burst["t_end"] <= 0.606  # the burst's 5 samples
    stuck = next(w for w in summary["warnings"] if w["kind"] == "stuck")
    assert 0.9 <= stuck["t_start"] and stuck["t_end"] <= 1.1
    err = capsys.readouterr().err
    assert "encoder 1 readings rejected" in err and "encoder 2 stuck" in err


def test_gate_readings_rejects_only_the_far_readings():
    theta = np.array([0.10, 0.50, np.nan])
    mean = np.zeros(6)
    cov = np.diag([1.0, 1.0, 1.0, 1e-4, 1e-4, 1e-4])
    R = np.diag([1e-4, 1e-4, 1e-4])
    out = np.asarray(gate_readings(theta, mean, cov, (3, 4, 5), R, 5.0))
    # sd sqrt(2e-4) = 0.0141: 0.10 is 7.1 sd off (rejected), 0.50 is 35 sd (rejected)
    assert np.isnan(out).all()
    out = np.asarray(gate_readings(theta * 0.1, mean, cov, (3, 4, 5), R, 5.0))
    np.testing.assert_array_equal(out[:2], 0.1 * theta[:2])  # 0.7 and 3.5 sd: kept
    assert np.isnan(out[2])  # a missing reading stays missing
    assert gate_readings(theta, mean, cov, (3, 4, 5), R, None) is theta
    with pytest.raises(ValueError, match="gate"):
        ObserverOptions(gate=-1.0)


def test_a_log_of_binary_garbage_exits_2_naming_the_file(tmp_path, capsys):
    log, out = tmp_path / "garbage.csv", tmp_path / "E.csv"
    log.write_bytes(bytes(range(256)) * 40)
    assert main(["-q", "estimate", "--robot", "paper", "--log", str(log), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "garbage.csv" in err and "Traceback" not in err
    assert not out.exists() and not list(tmp_path.glob("E.csv*"))


def test_blind_run_counts_like_a_row_by_row_loop():
    # The lost-track guard counts, across chunks, readings rows of which none was used; its
    # vectorised count against the plain loop it replaces, on random masks.
    from jaxcdpr.log_warnings import blind_run

    def loop(read, used, carried, limit):
        count, hit = carried, None
        for k in np.flatnonzero(read):
            count = 0 if used[k] else count + 1
            if hit is None and count >= limit:
                hit = int(k)
        return count, hit

    rng = np.random.default_rng(0)
    for _ in range(500):
        size = int(rng.integers(1, 30))
        read, used = rng.random(size) < 0.8, rng.random(size) < 0.4
        carried, limit = int(rng.integers(0, 5)), int(rng.integers(1, 6))
        assert blind_run(read, used, carried, limit) == loop(read, used, carried, limit)
