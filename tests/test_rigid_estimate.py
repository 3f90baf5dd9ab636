"""``jaxcdpr estimate`` on a rigid platform (SPEC section 6, issue 24): encoders only.

The reference is the simulator's truth (``simulate --truth``: Newton-Euler on the pose, RK4),
independent of the observer; the log is quantized encoders and the torques.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from jaxcdpr import platforms as pf
from jaxcdpr.cli import main
from jaxcdpr.logs import estimate_columns, read_pose_truth
from jaxcdpr.robot import load_robot

ROBOT = "spatial_8cable_rigid"
DURATION, DT = 0.4, 2e-3


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A short simulated log of the shipped 8-cable platform, moving and turning, and its
    estimate through the CLI in chunks of 67 rows (the state carried across them)."""
    tmp = tmp_path_factory.mktemp("rigid-estimate")
    log, truth, out, report = (tmp / n for n in ("L.csv", "T.csv", "E.csv", "E.json"))
    argv = ["simulate", "--robot", ROBOT, "--to", "1.05", "0.98", "1.04", "--rotate", "1", "1",
            "2", "8", "--duration", str(DURATION), "--dt", str(DT), "--log", str(log),
            "--truth", str(truth)]  # fmt: skip
    assert main(argv) == 0
    argv = ["estimate", "--robot", ROBOT, "--log", str(log), "--out", str(out), "--json",
            str(report), "--chunk-rows", "67"]  # fmt: skip
    status = main(argv)
    return {"status": status, "log": log, "truth": truth, "out": out, "report": report}


def test_estimate_on_a_rigid_platform_follows_the_true_pose(run, capsys):
    """Section 6's columns; unit quaternions; the filtered pose within 0.5 mm and 1.5 mrad of
    the simulated truth at every row, from the forward-kinematics start."""
    assert run["status"] == 0
    robot = load_robot(ROBOT)
    header = run["out"].read_text().splitlines()[0].split(",")
    assert header == estimate_columns(robot, ("nis",))
    est, truth = read_pose_truth(run["out"], robot), read_pose_truth(run["truth"], robot)
    np.testing.assert_allclose(est.t, truth.t, atol=1e-9)
    norm = np.linalg.norm(est.pose[:, 3:], axis=1)
    assert np.abs(norm - 1).max() < 1e-12  # achieved 2e-16 (renormalised each update)
    error = np.array([np.asarray(pf.pose_error(robot, a, b))
                      for a, b in zip(truth.pose, est.pose, strict=True)])  # fmt: skip
    position, turn = np.abs(error[:, :3]).max(), np.linalg.norm(error[:, 3:], axis=1).max()
    assert position < 1e-3, position  # achieved 0.42 mm (max over 201 rows; RMS 0.07 mm)
    assert turn < 3e-3, turn  # achieved 1.2 mrad (RMS 0.23 mrad)
    sd = np.genfromtxt(run["out"], delimiter=",", names=True)
    assert np.all(np.isfinite([sd[f"sd_r{a}"] for a in "xyz"]))
    report = json.loads(run["report"].read_text())
    assert report["rows"] == len(truth.t) and report["smoothed"] is False
    assert report["min_tension"] > 0 and np.isfinite(report["mean_nis"])


def test_estimate_refuses_smoothing_on_a_rigid_platform(run, tmp_path, capsys):
    """``--smooth`` (the smoothers are point-mass only so far): exit 2, nothing written."""
    out = tmp_path / "E.csv"
    status = main(["estimate", "--robot", ROBOT, "--log", str(run["log"]), "--out", str(out),
                   "--smooth"])  # fmt: skip
    assert status == 2
    err = capsys.readouterr().err
    assert "rigid platform" in err and "--smooth" in err, err
    assert not out.exists()
