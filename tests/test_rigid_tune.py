"""``tune --robot R --log L`` on rigid platforms (issue 24): the held-out loss against the
truth, the parameters file on the error-state filter's tangent space (save, load, refusals) and
the command line on a short log."""

from __future__ import annotations

import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr as cd
from jaxcdpr import rigid_observer as ro
from jaxcdpr.cli import main
from jaxcdpr.log_studies import log_tuning_study
from jaxcdpr.options import PAPER_LENGTH_QUANTUM, length_quantum, options_for
from jaxcdpr.robot_files import load_robot
from jaxcdpr.tuning import ParamsFileError, load_params, save_params

BAR = "planar_4cable_bar"


def _simulate(tmp_path, robot, to, rotate, duration, name="L"):
    log, truth = tmp_path / f"{name}.csv", tmp_path / f"{name}_truth.csv"
    argv = ["-q", "simulate", "--robot", robot, "--to", *to, "--rotate", *rotate,
            "--duration", duration, "--log", str(log), "--truth", str(truth)]  # fmt: skip
    assert main(argv) == 0
    return log, truth


@pytest.fixture(scope="module")
def bar_log(tmp_path_factory):
    """A 40-row log of ``planar_4cable_bar`` turning 3 degrees, with its truth."""
    return _simulate(tmp_path_factory.mktemp("bar"), BAR, ["1.01", "1.005"], ["3"], "0.039")


def _tangent_params(robot, name):
    """Default parameters with every tunable leaf moved off its default (distinct values)."""
    opts = options_for(name, uk_method="cholesky")
    params = cd.default_params(robot, opts, 1e-3)
    size = ro.tangent_size(robot, opts)
    q = np.linspace(1.0, 2.0, size) * np.diagonal(np.asarray(params.Q))
    form = type(params.formulation)(*(1.5 * v for v in params.formulation))
    return params, dataclasses.replace(params, formulation=form, Q=jnp.diag(q), R=1.25 * params.R)


@pytest.mark.parametrize("robot_name", [BAR, "spatial_8cable_rigid"])
def test_params_file_round_trip_is_tangent_sized(robot_name, tmp_path):
    robot = load_robot(robot_name)
    path = tmp_path / "P.json"
    defaults, tuned = {}, {}
    for name in ("EKF-P", "EKF-UK"):
        defaults[name], tuned[name] = _tangent_params(robot, name)
    save_params(path, tuned, robot)
    data = json.loads(path.read_text())
    nv = robot.num_velocities  # 3 + 4 on the bar, 6 + 8 spatial: the tangent, not the pose
    assert data["platform"] == "rigid" and len(data["EKF-P"]["q_diag"]) == 2 * nv
    loaded = load_params(path, robot, defaults)
    for name in ("EKF-P", "EKF-UK"):
        a, b = loaded[name], tuned[name]
        assert ro.tangent_size(robot) == 2 * nv and a.Q.shape == (2 * nv, 2 * nv)
        # a float through JSON's repr: the same double (bit-for-bit)
        np.testing.assert_array_equal(np.asarray(a.Q), np.asarray(b.Q))
        np.testing.assert_array_equal(np.asarray(a.R), np.asarray(b.R))
        for x, y in zip(a.formulation, b.formulation, strict=True):
            assert float(x) == float(y)
        np.testing.assert_array_equal(np.asarray(a.P0), np.asarray(defaults[name].P0))


def test_params_file_of_the_other_kind_of_robot_is_refused(tmp_path, capsys):
    bar, point = load_robot(BAR), load_robot("planar_3cable")
    name = "EKF-P"
    rigid_file, point_file = tmp_path / "rigid.json", tmp_path / "point.json"
    save_params(rigid_file, {name: _tangent_params(bar, name)[1]}, bar)
    opts = options_for(name)
    point_params = cd.default_params(point, opts, 1e-3)
    save_params(point_file, {name: point_params}, point)
    assert "platform" not in json.loads(point_file.read_text())  # the point-mass format as it was
    with pytest.raises(ParamsFileError, match=r"point\.json: platform: expected \"rigid\""):
        load_params(point_file, bar, {name: _tangent_params(bar, name)[0]})
    with pytest.raises(ParamsFileError, match=r"rigid\.json: platform: .*is a point mass"):
        load_params(rigid_file, point, {name: point_params})
    data = json.loads(rigid_file.read_text())
    data[name]["q_diag"] = data[name]["q_diag"][:-1]
    rigid_file.write_text(json.dumps(data))
    with pytest.raises(ParamsFileError, match=r"EKF-P\.q_diag: expected 14 values .*tangent"):
        load_params(rigid_file, bar, {name: _tangent_params(bar, name)[0]})
    # the command line: exit 2 naming the file, before anything runs or is written
    log = tmp_path / "L.csv"
    rows = "".join(f"{k * 1e-3},0,0,0,0,0,0,0,0\n" for k in range(3))  # at home
    log.write_text("t,theta_1,theta_2,theta_3,theta_4,tau_1,tau_2,tau_3,tau_4\n" + rows)
    out = tmp_path / "E.csv"
    argv = ["estimate", "--robot", BAR, "--log", str(log), "--params", str(point_file),
            "--out", str(out), "--no-plausibility-check"]  # fmt: skip
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2 and "point.json" in err and not out.exists(), err


@pytest.mark.slow  # CI time (~21 s: the rigid filter's gradient compiles); run with --slow
def test_tune_on_a_rigid_log_cli(bar_log, tmp_path, capsys):
    """The rigid CLI path, cheaply (~40 s on 2 busy cores, the compilation of the rigid filter
    and its gradient): 2 Adam steps of EKF-P on 40 rows, --save; a point mass's truth file is
    refused naming its missing column (estimate --params: the slow test below)."""
    log, truth = bar_log
    save, js = tmp_path / "P.json", tmp_path / "J.json"
    argv = ["tune", "--robot", BAR, "--log", str(log), "--truth", str(truth), "--steps", "2",
            "--filter", "ekf-p", "--save", str(save), "--json", str(js)]  # fmt: skip
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "phi [rad]" in text and "wz [rad/s]" in text and "held-out" in text
    data = json.loads(js.read_text())
    entry = data["EKF-P"]
    keys = {"x", "y", "vx", "vy", "phi", "wz"}
    assert data["loss"] == "rms" and set(entry["after"]["validation"]) == keys
    assert data["rows"] == {"train": 28, "validation": 12}
    assert entry["consistency"]["after"]["nees"]["dof"] == 6  # [dp; dphi; v; w]
    assert (
        len(entry["params"]["q_diag"]) == 14 == len(json.loads(save.read_text())["EKF-P"]["q_diag"])
    )
    # the truth of another robot: exit 2 naming the file and the column, nothing written
    point_truth = tmp_path / "T.csv"
    point_truth.write_text("t,x,y,vx,vy\n0,1,1,0,0\n")
    save.unlink()
    argv = ["tune", "--robot", BAR, "--log", str(log), "--truth", str(point_truth),
            "--save", str(save)]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "T.csv" in err and "phi" in err and not save.exists(), err


def _held_out_loss(robot, rms: dict, dt: float) -> float:
    """The RMS loss's units re-derived here (``tuning.rms_loss``): position ``1e-4`` m and
    velocity ``1e-3`` m/s per paper length quantum (and per sample), orientation and angular
    velocity those over the RMS distance of the attachments from the centre of mass."""
    sigma = float(np.mean(np.asarray(length_quantum(robot))))
    pos, vel = 1e-4 * sigma / PAPER_LENGTH_QUANTUM, 1e-3 * 1e-3 * sigma / PAPER_LENGTH_QUANTUM / dt
    span = float(np.sqrt(np.mean(np.sum(np.asarray(robot.attachments) ** 2, axis=1))))
    unit = {"x": pos, "y": pos, "z": pos, "vx": vel, "vy": vel, "vz": vel}
    unit |= {k: pos / span for k in ("rx", "ry", "rz", "phi")}
    unit |= {k: vel / span for k in ("wx", "wy", "wz")}
    return float(np.mean([v / unit[k] for k, v in rms.items()]))


@pytest.mark.slow  # ~2 min on 2 cores (two observers' gradients of the rigid filter)
def test_tuning_on_a_rigid_log_lowers_the_held_out_loss(tmp_path):
    log, truth = _simulate(tmp_path, BAR, ["1.05", "1.02"], ["10"], "0.4")
    robot = load_robot(BAR)
    out = log_tuning_study(robot, log, truth, steps=10, learning_rate=0.1)
    for name in ("EKF-P", "EKF-UK"):
        entry = out[name]
        before = _held_out_loss(robot, entry["before"]["validation"], out["dt"])
        after = _held_out_loss(robot, entry["after"]["validation"], out["dt"])
        print(name, "held-out loss", before, "->", after, entry["consistency"]["after"])
        assert after < 0.7 * before, (name, before, after)  # achieved 1.34 -> 0.77, 0.82
        assert entry["losses"][-1] < entry["losses"][0]
    # the saved file feeds estimate --params on the rigid robot (which also fuses the log's
    # platform sensors): the tuned parameters are used, the estimate stays near the truth
    save = tmp_path / "P.json"
    save_params(save, {name: out[name]["tuned"] for name in ("EKF-P", "EKF-UK")}, robot)
    true = np.loadtxt(truth, delimiter=",", skiprows=1, usecols=range(7))
    runs = {}
    for label, extra in (("default", []), ("tuned", ["--params", str(save)])):
        est = tmp_path / f"E_{label}.csv"
        argv = ["-q", "estimate", "--robot", BAR, "--log", str(log), "--out", str(est), *extra]
        assert main(argv) == 0
        assert est.read_text().split("\n", 1)[0].startswith("t,x,y,phi,vx,vy,wz,")
        runs[label] = np.loadtxt(est, delimiter=",", skiprows=1, usecols=range(7))
    assert not np.array_equal(runs["default"], runs["tuned"])
    rms = {k: np.sqrt(np.mean((r - true) ** 2, axis=0)) for k, r in runs.items()}
    print("estimate RMS t x y phi vx vy wz, default / tuned", rms)
    # achieved x 2.1e-5 m, phi 3.2e-4 rad (default 1.2e-4: the tuning did not see the tracker
    # and gyroscope that estimate fuses), vx, vy 0.72, 0.39 mm/s (default 0.74, 0.52; with
    # white quantization, before the dwell default: tuned 0.78, 0.76, default 0.96, 1.02)
    assert rms["tuned"][1] < 5e-5 and rms["tuned"][3] < 1e-3
    assert rms["tuned"][4] < rms["default"][4] and rms["tuned"][5] < 0.85 * rms["default"][5]
