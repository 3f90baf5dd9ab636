"""The paper's study end to end: the CLI's JSON contract and the headline claims (Tables 2-3)."""

import json
import math
import subprocess
import sys

import pytest

from jaxcdpr.cli import main
from jaxcdpr.metrics import coordinate_names

KEYS = set(coordinate_names(3))


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    status = main(["reproduce", "--out", str(out / "figs"), "--json", str(out / "r.json")])
    assert status == 0
    return out, json.loads((out / "r.json").read_text())


def test_reproduce_json_has_the_spec_keys_and_finite_numbers(reproduced):
    _, data = reproduced
    assert set(data["table2"]) == {"EKF-P", "EKF-UK", "FK"}
    assert set(data["table3"]) == {"EKF-P", "EKF-UK"}
    for table in ("table2", "table3"):
        for rms in data[table].values():
            assert set(rms) == KEYS
            assert all(math.isfinite(v) and v > 0 for v in rms.values())
    assert data["seconds"] > 0


def test_reproduce_writes_figures_3_to_9(reproduced):
    out, data = reproduced
    names = sorted(p.name for p in (out / "figs").glob("fig*.png"))
    assert [n.split("_")[0] for n in names] == [f"fig{i}" for i in range(3, 10)]
    assert all((out / "figs" / n).stat().st_size > 10_000 for n in names)
    assert len(data["figures"]) == 7


def test_ekfs_match_or_beat_the_papers_velocity_accuracy(reproduced):
    """The issue's acceptance: both EKFs at least as accurate as the paper in every velocity."""
    _, data = reproduced
    paper = data["paper"]["table2"]
    for name in ("EKF-P", "EKF-UK"):
        for k in ("vx", "vy", "vz"):
            assert data["table2"][name][k] <= paper[name][k]


def test_inertia_mismatch_costs_little(reproduced):
    """Table 3's claim: a [0, +10 %] inertia error raises the velocity RMS only slightly."""
    _, data = reproduced
    for name in ("EKF-P", "EKF-UK"):
        for k in ("vx", "vy", "vz"):
            ratio = data["table3"][name][k] / data["table2"][name][k]
            assert 0.9 < ratio < 1.15


def test_bad_encoder_choice_exits_with_status_2(capsys):
    assert main(["reproduce", "--encoders", "1", "1", "2", "--no-figures"]) == 2
    assert "--encoders" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv",
    [
        ["sweep", "--draws", "0"],
        ["sweep", "--spread", "-0.1"],
        ["sweep", "--chunk-size", "many"],
        ["tune", "--learning-rate", "nan"],
        ["tune", "--steps", "-1"],
        ["reproduce", "--spread", "inf"],
        ["simulate", "--robot", "paper", "--log", "l.csv", "--dt", "0"],
        ["estimate", "--robot", "paper", "--log", "l.csv", "--out", "e.csv", "--chunk-rows", "0"],
    ],
)
def test_bad_numeric_options_exit_with_status_2_naming_the_option(
    argv, capsys, tmp_path, monkeypatch
):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as err:
        main(argv)
    assert err.value.code == 2
    message = capsys.readouterr().err
    assert f"argument {argv[-2]}: expected" in message
    assert not any(tmp_path.iterdir())


def test_module_entry_point_prints_help():
    out = subprocess.run(
        [sys.executable, "-m", "jaxcdpr", "--help"], capture_output=True, text=True, check=True
    )
    assert "reproduce" in out.stdout
