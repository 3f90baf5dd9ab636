"""Studies on any robot and any log: sweeps, tuning on a log, defaults that scale (issue 13)."""

import json
import math

import jax
import numpy as np
import pytest

from jaxcdpr.cli import main
from jaxcdpr.log_studies import log_tuning_study, read_truth
from jaxcdpr.logs import read_log
from jaxcdpr.options import default_params, options_for
from jaxcdpr.robot import PAPER_END, PAPER_START, make_robot, paper_robot
from jaxcdpr.robot_files import load_robot
from jaxcdpr.studies import sweep_study
from jaxcdpr.sweeps import PERTURBATIONS, draw_models, perturb_geometry

ENDS = {"planar_3cable": ["1.1", "0.7"], "spatial_8cable": ["1.1", "1.1", "1.2"]}
KEYS = {"planar_3cable": {"x", "y", "vx", "vy"},
        "spatial_8cable": {"x", "y", "z", "vx", "vy", "vz"}}  # fmt: skip


# CI time: the planar robot with --slow (the spatial one runs every perturbation by default).
@pytest.mark.parametrize(
    "robot", [r if r != "planar_3cable" else pytest.param(r, marks=pytest.mark.slow)
              for r in sorted(ENDS)]
)  # fmt: skip
def test_sweep_cli_runs_every_perturbation_on_any_robot(robot, tmp_path, capsys):
    """Each --perturb of a point mass prints its table (planar: x, y, vx, vy) and writes
    SPEC's JSON (attachments: rigid platforms only, tests/test_rigid_sweep.py)."""
    for perturb in (p for p in PERTURBATIONS if p != "attachments"):
        spread = "0.003" if perturb == "exit-points" else "0.05"
        out = tmp_path / f"{perturb}.json"
        argv = ["sweep", "--robot", robot, "--to", *ENDS[robot], "--duration", "0.3",
                "--draws", "2", "--filter", "ekf-p", "--perturb", perturb, "--spread", spread,
                "--json", str(out)]  # fmt: skip
        assert main(argv) == 0, perturb
        text = capsys.readouterr().out
        data = json.loads(out.read_text())
        assert data["draws"] == 2 and data["perturb"] == perturb and data["spread"] == float(spread)
        assert set(data["nominal"]["EKF-P"]) == KEYS[robot]
        assert set(data["EKF-P"]) == {"mean", "median", "p95", "max"}
        for stats in data["EKF-P"].values():
            assert set(stats) == KEYS[robot] and all(np.isfinite(list(stats.values())))
        assert set(data["FK"]) == KEYS[robot] and "paper_table3" not in data
        rows = [line.split()[0] for line in text.splitlines() if "[m" in line]
        assert rows == [k for k in ("x", "y", "z", "vx", "vy", "vz") if k in KEYS[robot]]
        # the nominal observer beats filtered forward kinematics on velocity
        assert data["nominal"]["EKF-P"]["vx"] < data["FK"]["vx"]


def test_sweep_cli_refuses_bad_points_and_encoders(capsys):
    argv = ["sweep", "--robot", "planar_3cable", "--draws", "1"]
    assert main([*argv, "--to", "1", "2", "3"]) == 2
    assert "--to: expected 2 coordinates" in capsys.readouterr().err
    assert main(argv) == 2  # a robot needs --to
    assert main([*argv, "--to", "1.1", "0.7", "--encoders", "1", "4"]) == 2
    assert "--encoders: expected distinct motors in 1..3" in capsys.readouterr().err


def test_sweep_study_from_python_matches_the_json_keys():
    robot = load_robot("planar_3cable")
    out = sweep_study(draws=2, spread=0.02, perturb="radius", robot=robot, end=(1.1, 0.7),
                      duration=0.3, observers=("EKF-P",))  # fmt: skip
    assert set(out["EKF-P"]["median"]) == {"x", "y", "vx", "vy"}
    assert out["robot"] == "planar-3cable" and out["motion"]["dt"] == 1e-3


def test_geometry_perturbations_stay_in_their_bounds():
    robot = load_robot("spatial_8cable")
    key = jax.random.PRNGKey(3)
    radius = draw_models(robot, key, 64, 0.1, perturb="radius")
    scale = np.asarray(radius.winch_radius) / np.asarray(robot.winch_radius)
    assert np.all(np.abs(scale - 1) <= 0.1) and scale.min() < 0.95 and scale.max() > 1.05
    np.testing.assert_array_equal(radius.mass, np.full(64, float(robot.mass)))
    moved = perturb_geometry(robot, key, 0.01, perturb="exit-points")
    shift = np.asarray(moved.exit_points - robot.exit_points)
    assert np.all(np.abs(shift) <= 0.01) and np.abs(shift).max() > 0.005
    # encoders zeroed at home: the model's cable lengths there are its l0
    lengths = np.linalg.norm(np.asarray(moved.home - moved.exit_points), axis=-1)
    np.testing.assert_allclose(moved.l0, lengths, atol=1e-12)
    with pytest.raises(ValueError, match="perturb"):
        perturb_geometry(robot, key, 0.01, perturb="friction")


@pytest.fixture(scope="module")
def spatial_log(tmp_path_factory):
    """A short simulated log of spatial_8cable (0.8 s: 801 rows) and its true states."""
    folder = tmp_path_factory.mktemp("log")
    log, truth = folder / "L.csv", folder / "T.csv"
    argv = [
        "simulate",
        "--robot",
        "spatial_8cable",
        "--to",
        "1.1",
        "1.1",
        "1.2",
        "--duration",
        "0.6",
        "--hold",
        "0.2",
        "--log",
        str(log),
        "--truth",
        str(truth),
    ]
    assert main(argv) == 0
    return log, truth


# CI time: tune --log with truth and its CLI run below; the NLL loss in test_tuning.
@pytest.mark.slow
def test_tune_on_a_log_without_truth_lowers_the_held_out_nll(spatial_log, tmp_path, capsys):
    """NLL tuning on the first 70 %: the held-out NLL drops, the held-out velocity (against the
    simulator's truth, not used to tune) does not get worse; the file feeds estimate."""
    log_path, truth_path = spatial_log
    robot = load_robot("spatial_8cable")
    log = read_log(log_path, robot)
    reference = read_truth(truth_path, robot, log.t)
    out = log_tuning_study(robot, log, None, observers=("EKF-P",), steps=8, reference=reference)
    entry = out["EKF-P"]
    assert out["loss"] == "nll" and out["rows"] == {"train": 561, "validation": 240}
    before, after = entry["before"]["validation"]["nll"], entry["after"]["validation"]["nll"]
    assert after < before - 0.02, (before, after)  # achieved -35.301 -> -35.337
    ref = entry["reference"]
    v = {w: [ref[w]["validation"][k] for k in ("vx", "vy", "vz")] for w in ("before", "after")}
    print("held-out velocity RMS before/after NLL tuning", v, entry["consistency"]["after"])
    for a, b in zip(v["after"], v["before"], strict=True):
        assert a <= 1.02 * b, v
    cons = entry["consistency"]["after"]
    assert cons["nis"]["dof"] == 8 and 4 < cons["nis"]["mean"] < 16  # achieved 8.4
    assert cons["nees"]["dof"] == 6 and cons["nees"]["band"][0] < 6 < cons["nees"]["band"][1]

    # the CLI: held-out first, in-sample labelled; --save feeds estimate --params
    save, js = tmp_path / "P.json", tmp_path / "J.json"
    argv = ["tune", "--robot", "spatial_8cable", "--log", str(log_path), "--steps", "2",
            "--filter", "ekf-p", "--save", str(save), "--json", str(js)]  # fmt: skip
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "held-out" in text and "in-sample" in text and "NIS" in text
    data = json.loads(js.read_text())
    assert data["loss"] == "nll" and set(data["EKF-P"]["before"]) == {"train", "validation"}
    assert set(data["EKF-P"]["after"]["validation"]) == {"nll"}
    est = tmp_path / "E.csv"
    argv = ["estimate", "--robot", "spatial_8cable", "--log", str(log_path), "--params",
            str(save), "--out", str(est)]  # fmt: skip
    assert main(argv) == 0 and est.exists()
    # a parameters file is checked against the robot it is used with, not the paper's
    assert main(["sweep", "--robot", "planar_3cable", "--to", "1.1", "0.7", "--draws", "1",
                 "--params", str(save)]) == 2  # fmt: skip
    assert "q_diag: expected 10 values for this robot, got 22" in capsys.readouterr().err


@pytest.mark.slow  # CI time (~25 s; tune --log: tests/test_real_logs.py); run with --slow
def test_tune_on_a_log_with_truth_lowers_the_held_out_rms(spatial_log, tmp_path):
    log_path, truth_path = spatial_log
    js = tmp_path / "J.json"
    argv = ["tune", "--robot", "spatial_8cable", "--log", str(log_path), "--truth",
            str(truth_path), "--steps", "8", "--filter", "ekf-p", "--json", str(js)]  # fmt: skip
    assert main(argv) == 0
    data = json.loads(js.read_text())
    entry = data["EKF-P"]
    assert data["loss"] == "rms" and set(entry["after"]["validation"]) == KEYS["spatial_8cable"]
    speed = {w: math.hypot(*(entry[w]["validation"][k] for k in ("vx", "vy", "vz")))
             for w in ("before", "after")}  # fmt: skip
    print("held-out speed RMS before/after RMS tuning", speed, entry["consistency"])
    assert speed["after"] < 0.95 * speed["before"], speed
    # R stays at the quantization variance under the RMS loss (no Q/R scale drift)
    robot = load_robot("spatial_8cable")
    quantum = 2 * np.pi / np.asarray(robot.counts_per_rev)
    np.testing.assert_allclose(entry["params"]["r_diag"], quantum**2 / 12, rtol=1e-12)
    assert "nees" in entry["consistency"]["after"]


def test_tune_cli_refuses_a_log_without_robot(spatial_log, capsys):
    assert main(["tune", "--log", str(spatial_log[0])]) == 2
    assert "--robot and --log" in capsys.readouterr().err
    argv = ["tune", "--robot", "spatial_8cable", "--log", str(spatial_log[0])]
    assert main([*argv, "--validation", "1.5"]) == 2


def _scaled_paper(k: float):
    """The paper robot ``k`` times larger (frame, winch radii) and heavier (mass; inertias
    ``k^3`` to keep ``Jm / (m r^2)``), with ``k`` times finer encoders so that its real system's
    PD (gains from ``Jm + m r^2``) stays as gentle as the paper's."""
    p = paper_robot()
    return make_robot(np.asarray(p.exit_points) * k, winch_radius=0.05 * k,
                      motor_inertia=5.12e-4 * k**3, mass=3.0 * k,
                      home=np.asarray(PAPER_START) * k, encoder_ppr=int(150 * k),
                      name="paper-x10")  # fmt: skip


@pytest.mark.slow  # CI time (~15 s); run with --slow
def test_a_robot_ten_times_larger_gets_its_own_defaults_and_the_same_margin():
    paper, big = paper_robot(), _scaled_paper(10.0)
    opts = options_for("EKF-P")
    a, b = default_params(paper, opts, 1e-3), default_params(big, opts, 1e-3)
    qa, qb = np.diagonal(a.Q), np.diagonal(b.Q)
    # the same length resolution r Delta (ten times the radius, ten times the counts): the
    # same Q on qd and p, a hundredth on the motor speeds and angles (over r^2)
    np.testing.assert_allclose(qb[[0, 1, 2, 7, 8, 9]], qa[[0, 1, 2, 7, 8, 9]], rtol=1e-12)
    np.testing.assert_allclose(qb[[3, 4, 5, 6, 10, 11, 12, 13]],
                               qa[[3, 4, 5, 6, 10, 11, 12, 13]] / 100, rtol=1e-12)  # fmt: skip
    pa, pb = np.diagonal(a.P0), np.diagonal(b.P0)
    assert not np.allclose(pa, pb, rtol=0.5, atol=0)  # velocity prior: a slower pendulum
    # a fifth of the paper's line, at the time scale sqrt(k) of a pendulum k times longer
    start = np.asarray(PAPER_START)
    end = start + 0.2 * (np.asarray(PAPER_END) - start)
    margins = {}
    for robot, k, duration in ((paper, 1.0, 1.0), (big, 10.0, math.sqrt(10.0))):
        out = sweep_study(draws=1, robot=robot, start=start * k, end=end * k,
                          duration=duration, observers=("EKF-P",))  # fmt: skip
        speed = {n: math.hypot(*(t[c] for c in ("vx", "vy", "vz")))
                 for n, t in (("EKF", out["nominal"]["EKF-P"]), ("FK", out["FK"]))}  # fmt: skip
        margins[robot.name] = speed["FK"] / speed["EKF"]
    ratio = margins["paper-x10"] / margins["paper-cspr"]
    assert 0.6 < ratio < 1.7, margins  # achieved 5.7x (paper) and 7.6x (10x): ratio 1.32
    assert margins["paper-x10"] > 4.0
