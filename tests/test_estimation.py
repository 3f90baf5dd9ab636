"""Real use end to end: simulate, log, estimate on three robots; tensions, warnings, refusal."""

import csv
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from jaxcdpr.baselines import forward_kinematics_baseline
from jaxcdpr.cli import main
from jaxcdpr.encoders import quantization_variance
from jaxcdpr.estimation import StartNotLocatedError, estimate_log, start_tolerance
from jaxcdpr.log_writers import EstimateWriter
from jaxcdpr.logs import Log, iter_log, read_log
from jaxcdpr.options import ObserverOptions, default_params
from jaxcdpr.robot import paper_robot
from jaxcdpr.robot_files import load_robot

ROBOTS = Path(__file__).resolve().parents[1] / "jaxcdpr" / "robots"


def table(path):
    return np.genfromtxt(path, delimiter=",", names=True)


def rms(a, b):
    return float(np.sqrt(np.mean((a - b) ** 2)))


@pytest.fixture(scope="module")
def paper_files(tmp_path_factory):
    """The paper motion simulated once through the CLI: (folder, log, truth, estimates)."""
    out = tmp_path_factory.mktemp("paper")
    log, truth, est = out / "log.csv", out / "truth.csv", out / "est.csv"
    assert main(["simulate", "--robot", "paper", "--to", "1.0", "1.0", "1.5",
                 "--log", str(log), "--truth", str(truth)]) == 0  # fmt: skip
    assert main(["estimate", "--robot", "paper", "--log", str(log), "--out", str(est),
                 "--json", str(out / "est.json")]) == 0  # fmt: skip
    return out, log, truth, est


@pytest.mark.parametrize(
    "robot_file",
    [
        "paper",
        pytest.param("planar_3cable.toml", marks=pytest.mark.slow),
        pytest.param("spatial_8cable.toml", marks=pytest.mark.slow),
    ],
)  # planar and spatial with --slow (CI time; other robots: tests/test_any_robot.py)
def test_round_trip_beats_forward_kinematics(tmp_path, robot_file, paper_files):
    if robot_file == "paper":
        _, log, truth, est = paper_files
        path = "paper"
    else:
        path = str(ROBOTS / robot_file)
        log, truth, est = tmp_path / "log.csv", tmp_path / "truth.csv", tmp_path / "est.csv"
        assert main(["simulate", "--robot", path, "--duration", "1.5", "--log", str(log),
                     "--truth", str(truth)]) == 0  # fmt: skip
        assert main(["estimate", "--robot", path, "--log", str(log), "--out", str(est)]) == 0
    robot = load_robot(path)
    data = read_log(log, robot)
    fk = forward_kinematics_baseline(robot, jnp.asarray(data.thetas), data.dt,
                                     encoders=data.encoders)  # fmt: skip
    e, t = table(est), table(truth)
    axes = ("x", "y", "z")[: robot.d]
    for i, a in enumerate(axes):
        ekf_v = rms(e["v" + a], t["v" + a])
        fk_v = rms(np.asarray(fk.pd[:, i]), t["v" + a])
        assert ekf_v < fk_v / 4, (robot_file, a, ekf_v, fk_v)  # FK is 5-8x worse here
        assert rms(e[a], t[a]) < 2 * rms(np.asarray(fk.p[:, i]), t[a])


def test_estimated_tensions_match_the_true_ones(paper_files):
    _, _, truth, est = paper_files
    e, t = table(est), table(truth)
    for i in range(1, 5):
        # 0.1 N: the tensions follow from the estimated accelerations, whose error is about
        # 1e-2 m/s^2 x 3 kg; measured here: RMS 5 mN, worst 25 mN
        assert np.max(np.abs(e[f"tension_{i}"] - t[f"tension_{i}"])) < 0.1
    summary = json.loads((paper_files[0] / "est.json").read_text())
    assert summary["warnings"] == [] and summary["rows"] == len(e)


def test_estimate_file_has_the_spec_columns(paper_files):
    _, _, _, est = paper_files
    header = next(csv.reader(open(est)))
    axes = ["x", "y", "z"]
    expected = (["t", *axes, "vx", "vy", "vz"] + [f"theta_{i}" for i in range(1, 5)]
                + [f"omega_{i}" for i in range(1, 5)] + [f"tension_{i}" for i in range(1, 5)]
                + [f"sd_{a}" for a in axes] + [f"sd_v{a}" for a in axes])  # fmt: skip
    assert header[: len(expected)] == expected
    assert np.all(table(est)["sd_vz"] > 0)


def test_a_slackening_motion_raises_the_warning(tmp_path, capsys):
    log, est, summary = tmp_path / "log.csv", tmp_path / "est.csv", tmp_path / "s.json"
    # a 0.25 m drop in 0.4 s needs ~9 m/s^2 downward: the cables go slack
    assert main(["simulate", "--robot", "paper", "--to", "0.8875", "0.8425", "0.70",
                 "--duration", "0.4", "--hold", "0.2", "--t-min", "0.2", "--allow-slack",
                 "--log", str(log)]) == 0  # fmt: skip
    assert main(["estimate", "--robot", "paper", "--log", str(log), "--out", str(est),
                 "--json", str(summary)]) == 0  # fmt: skip
    assert "slack risk" in capsys.readouterr().err
    events = json.loads(summary.read_text())["warnings"]
    assert {e["cable"] for e in events if e["kind"] == "slack"} == {1, 2, 3, 4}
    assert all(e["value"] < 1.0 for e in events)


@pytest.mark.slow  # CI time (~11 s)
def test_refuses_a_slack_simulation_unless_allowed(tmp_path, capsys):
    status = main(
        [
            "simulate",
            "--robot",
            "paper",
            "--to",
            "0.8875",
            "0.8425",
            "0.70",
            "--duration",
            "0.4",
            "--t-min",
            "0.2",
            "--log",
            str(tmp_path / "l.csv"),
        ]
    )
    assert status == 2 and "slack" in capsys.readouterr().err
    assert not (tmp_path / "l.csv").exists()


def test_missing_stretch_is_estimated_through(tmp_path, paper_files):
    _, log, truth, _ = paper_files
    rows = list(csv.reader(open(log)))
    for row in rows[1 + 800 : 1 + 1000]:  # 0.2 s without encoder readings
        row[1:5] = ["", "", "nan", ""]
    gap = tmp_path / "gap.csv"
    csv.writer(open(gap, "w", newline="")).writerows(rows)
    est = tmp_path / "est.csv"
    assert main(["estimate", "--robot", "paper", "--log", str(gap), "--out", str(est)]) == 0
    e, t = table(est), table(truth)
    assert np.all(np.isfinite(e["vz"]))
    assert np.all(e["sd_x"][800:1000] > e["sd_x"][799])  # uncertainty grows in the gap
    after = slice(1100, None)
    assert rms(e["vz"][after], t["vz"][after]) < 3e-3  # recovered: nominal level ~2e-3


def _estimate_chunks(robot, chunks, path, **kwargs):
    with EstimateWriter(path, robot, extra=("nis",)) as w:
        report = estimate_log(robot, chunks, opts=ObserverOptions(), writer=w, **kwargs)
        w.commit()
    return report, table(path)


def test_chunked_processing_equals_one_shot(paper_files, tmp_path):
    _, log, _, _ = paper_files
    robot = paper_robot()
    outputs = [_estimate_chunks(robot, iter_log(log, robot, chunk_rows=rows), tmp_path / f"{rows}")
               for rows in (10_000, 300)]  # fmt: skip
    for name in outputs[0][1].dtype.names:
        # two chunkings compile two programs: agreement to rounding
        np.testing.assert_allclose(outputs[1][1][name], outputs[0][1][name], rtol=1e-12,
                                   atol=1e-12)  # fmt: skip


@pytest.mark.slow  # CI time (~10 s; chunks: test_chunked_processing_equals_one_shot)
def test_uneven_chunks_equal_one_shot(paper_files, tmp_path):
    # No padding: chunks of any lengths, in any order, are one run of the filter. The log
    # (2001 rows) split 700, 300, 1001 (three compiled lengths) against one chunk.
    _, log, _, _ = paper_files
    robot = paper_robot()
    whole = read_log(log, robot)
    assert len(whole.t) == 2001
    cuts = [0, 700, 1000, 2001]
    pieces = [
        Log(whole.t[a:b], whole.thetas[a:b], whole.taus[a:b], whole.encoders, whole.dt,
            whole.first_line + a)
        for a, b in zip(cuts[:-1], cuts[1:], strict=True)
    ]  # fmt: skip
    one, e1 = _estimate_chunks(robot, [whole], tmp_path / "one.csv")
    split, e3 = _estimate_chunks(robot, pieces, tmp_path / "split.csv")
    for name in e1.dtype.names:
        # measured: identical to the last bit on this machine; rounding allowed
        np.testing.assert_allclose(e3[name], e1[name], rtol=1e-12, atol=1e-15, err_msg=name)
    assert split.rows == one.rows == 2001 and split.warnings == one.warnings
    np.testing.assert_allclose(split.min_tension, one.min_tension, rtol=1e-12)
    np.testing.assert_allclose(split.mean_nis, one.mean_nis, rtol=1e-12)
    assert split.opts == one.opts == ObserverOptions(encoders=(0, 1, 2, 3))


def test_counts_and_a_subset_of_encoders(tmp_path, paper_files):
    _, _, truth, est_all = paper_files
    log = tmp_path / "counts.csv"
    assert main(["simulate", "--robot", "paper", "--to", "1.0", "1.0", "1.5", "--counts",
                 "--encoders", "1", "2", "4", "--log", str(log)]) == 0  # fmt: skip
    assert next(csv.reader(open(log)))[:4] == ["t", "count_1", "count_2", "count_4"]
    est = tmp_path / "est.csv"
    assert main(["estimate", "--robot", "paper", "--log", str(log), "--out", str(est)]) == 0
    e, t = table(est), table(truth)
    assert rms(e["vz"], t["vz"]) < 5e-3  # three encoders of four still estimate velocities


def test_default_noise_from_the_robot_matches_the_spec_on_the_paper_robot():
    # SPEC section 2 at dt = 1 ms: Q = diag(5e-7 I_3, 5e-9 I_4, 1e-12 I_7), R = Delta^2 / 12
    robot = paper_robot()
    params = default_params(robot, ObserverOptions(encoders=(0, 1, 2, 3)), 1e-3)
    q_spec = np.concatenate([np.full(3, 5e-7), np.full(4, 5e-9), np.full(7, 1e-12)])
    np.testing.assert_allclose(np.diag(params.Q), q_spec, rtol=1e-9)
    np.testing.assert_allclose(params.R, np.diag(quantization_variance(robot)), rtol=1e-12)
    np.testing.assert_allclose(params.Q, np.diag(np.diag(params.Q)), atol=0)


def _offset_log(log, path, cable, radians):
    """The log with encoder ``cable`` (1-based) reading ``radians`` more throughout."""
    rows = list(csv.reader(open(log)))
    for row in rows[1:]:
        row[cable] = repr(float(row[cable]) + radians)
    csv.writer(open(path, "w", newline="")).writerows(rows)


def test_a_start_that_fits_no_position_is_refused(tmp_path, paper_files, capsys):
    # Encoder 1 not zeroed at home (1 rad = 5 cm of cable): the four lengths fit no point.
    # The FK residual is then ~1e-2 m, far above the tolerance 2 r Delta = 1.05 mm.
    _, log, _, _ = paper_files
    bad, est = tmp_path / "offset.csv", tmp_path / "est.csv"
    _offset_log(log, bad, 1, 1.0)
    assert main(["estimate", "--robot", "paper", "--log", str(bad), "--out", str(est)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "line 2:" in err and "fit no end-effector position" in err, err
    assert not est.exists() and not list(tmp_path.glob("*.partial"))
    robot = paper_robot()
    with pytest.raises(StartNotLocatedError, match="line 2: "):
        estimate_log(robot, iter_log(bad, robot), opts=ObserverOptions())


def test_a_normal_start_is_accepted_with_margin(paper_files, tmp_path):
    # The quantized start of a real log: residual well inside the tolerance (here 0, the robot
    # starts at home where every encoder reads 0), and an offset of one count still passes.
    _, log, _, _ = paper_files
    robot = paper_robot()
    assert start_tolerance(robot, (0, 1, 2, 3)) == pytest.approx(2 * 0.05 * 2 * np.pi / 600)
    shifted = tmp_path / "one_count.csv"
    _offset_log(log, shifted, 2, 2 * np.pi / 600)
    report = estimate_log(robot, iter_log(shifted, robot), opts=ObserverOptions())
    assert report.rows == 2001


def test_diverging_estimate_stops_with_a_message_and_writes_nothing(tmp_path, paper_files, capsys):
    _, log, _, _ = paper_files
    rows = list(csv.reader(open(log)))
    for row in rows[1:]:
        row[5:] = [str(float(v) * 1e4) for v in row[5:]]  # torques in the wrong units
    bad = tmp_path / "bad.csv"
    csv.writer(open(bad, "w", newline="")).writerows(rows)
    est = tmp_path / "est.csv"
    # The unit check would refuse this log first (exit 2); past it, the innovation gate stops
    # a run that rejects every reading (exit 1), and without the gate the divergence guard.
    argv = ["estimate", "--robot", "paper", "--log", str(bad), "--out", str(est)]
    assert main([*argv, "--no-plausibility-check", "--gate", "0"]) == 1
    err = capsys.readouterr().err
    assert "non-finite at t =" in err and "torque units" in err
    assert main([*argv, "--no-plausibility-check"]) == 1
    err = capsys.readouterr().err
    assert "lost track" in err and "torque units" in err
    assert main(argv) == 2
    assert "torque" in capsys.readouterr().err
    assert not est.exists() and not list(tmp_path.glob("*.partial"))


HEADER = "t,theta_1,theta_2,theta_3,theta_4,tau_1,tau_2,tau_3,tau_4"
ROW = "{t},0.0,0.0,0.0,0.0,-0.6,-0.6,-0.6,-0.6"


def rows(n=5, **change):
    lines = [HEADER] + [ROW.format(t=k * 1e-3) for k in range(n)]
    for k, text in change.items():
        lines[int(k[1:])] = text
    return "\n".join(lines) + "\n"


BAD_LOGS = [
    ("missing torque", HEADER.replace(",tau_4", "") + "\n0,0,0,0,0,1,1,1\n0.001,0,0,0,0,1,1,1\n",
     "missing torque column(s) tau_4"),
    ("cable 5", HEADER.replace("theta_4", "theta_5") + "\n" + "\n".join(
        ROW.format(t=k * 1e-3) for k in range(3)), "theta_5"),
    ("mixed kinds", HEADER.replace("theta_4", "count_4") + "\n" + "\n".join(
        ROW.format(t=k * 1e-3) for k in range(3)), "mixes theta_i and count_i"),
    ("too few encoders", "t,theta_1,theta_2,tau_1,tau_2,tau_3,tau_4\n0,0,0,1,1,1,1\n"
     "0.001,0,0,1,1,1,1\n", "at least 3 encoder columns"),
    # jitter and dropped rows are accepted (tests/test_real_logs.py); a gap beyond
    # MAX_STEP_FACTOR median steps, or a repeated time, is not
    ("gap in t", rows(l5="0.011,0,0,0,0,-0.6,-0.6,-0.6,-0.6"), "line 6: column t: a step of "
     "0.008 s"),
    ("repeated t", rows(l3="0.001,0,0,0,0,-0.6,-0.6,-0.6,-0.6"), "line 4: column t: expected "
     "increasing times, got 0.001 after 0.001 (time repeats)"),
    ("decreasing t", rows(l2="-0.001,0,0,0,0,-0.6,-0.6,-0.6,-0.6"), "increasing"),
    ("empty torque", rows(l3="0.002,0,0,0,0,-0.6,,-0.6,-0.6"), "line 4: column tau_2"),
    ("nan torque", rows(l3="0.002,0,0,0,0,-0.6,-0.6,nan,-0.6"), "column tau_3: expected a finite"),
    ("text cell", rows(l2="0.001,0,zero,0,0,-0.6,-0.6,-0.6,-0.6"), "column theta_2: expected a "
     "number, got 'zero'"),
    ("short row", rows(l2="0.001,0,0,0,0,-0.6,-0.6"), "line 3: expected 9 fields"),
    ("bad header", "time,theta_1\n0,1\n", "first column is 't'"),
    ("duplicate column", HEADER + ",tau_1\n", "appears twice"),
    ("one sample", rows(n=1), "at least 2 samples"),
    ("empty file", "", "empty"),
    ("fractional count", HEADER.replace("theta", "count") + "\n0,0,0,0,0,1,1,1,1\n"
     "0.001,0.5,0,0,0,1,1,1,1\n", "integer count"),
]  # fmt: skip


@pytest.mark.parametrize("case, content, needle", BAD_LOGS, ids=[c[0] for c in BAD_LOGS])
def test_bad_logs_exit_2_with_a_clear_message_and_write_nothing(tmp_path, capsys, case, content,
                                                                needle):  # fmt: skip
    log = tmp_path / "log.csv"
    log.write_text(content)
    est = tmp_path / "est.csv"
    assert main(["estimate", "--robot", "paper", "--log", str(log), "--out", str(est)]) == 2
    err = capsys.readouterr().err
    assert needle in err and str(log) in err, err
    assert not est.exists() and not list(tmp_path.glob("*.partial"))


def test_bad_robot_file_and_missing_log_exit_2(tmp_path, capsys):
    robot = tmp_path / "r.toml"
    robot.write_text("mass = -1.0\nhome = [0, 0, 0]\n")
    assert main(["estimate", "--robot", str(robot), "--log", "x.csv", "--out", "e.csv"]) == 2
    assert str(robot) in capsys.readouterr().err
    assert main(["estimate", "--robot", "paper", "--log", str(tmp_path / "none.csv"),
                 "--out", str(tmp_path / "e.csv")]) == 2  # fmt: skip
    assert "no such log file" in capsys.readouterr().err


def test_params_that_do_not_fit_the_robot_are_refused(tmp_path, capsys):
    params = tmp_path / "p.json"
    params.write_text(
        json.dumps(
            {
                "format": "jaxcdpr-params/1",
                "EKF-P": {
                    "alpha": 1e5,
                    "xi": 1.0,
                    "omega": 50.0,
                    "q_diag": [1e-7] * 10,
                    "r_diag": [1e-6] * 3,
                },
            }
        )
    )
    log = tmp_path / "log.csv"
    log.write_text(rows())
    assert main(["estimate", "--robot", "paper", "--log", str(log), "--params", str(params),
                 "--out", str(tmp_path / "e.csv")]) == 2  # fmt: skip
    assert "q_diag: expected 14" in capsys.readouterr().err
