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


def test_headline_accuracy_within_a_two_sided_band(reproduced):
    """A regression of 20 % in either direction must fail: the observers' velocity RMS, as a
    multiple of filtered forward kinematics' (both computed here), stays within 12 % of what
    the paper scenario gives today (FK / EKF-P = 6.04, 5.50, 7.96 in vx, vy, vz; EKF-UK the
    same to 1e-4), and the EKF-P position RMS within 12 % of 0.462, 0.542, 0.417 x FK."""
    _, data = reproduced
    table = data["table2"]
    velocity = {"vx": 6.04, "vy": 5.50, "vz": 7.96}
    position = {"x": 0.462, "y": 0.542, "z": 0.417}
    for name in ("EKF-P", "EKF-UK"):
        for k, ratio in velocity.items():
            assert 0.88 * ratio < table["FK"][k] / table[name][k] < 1.12 * ratio, (name, k)
        for k, ratio in position.items():
            assert 0.88 * ratio < table[name][k] / table["FK"][k] < 1.12 * ratio, (name, k)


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


def test_scenario_parameters_are_spec_section_2(paper_robot):
    """The paper scenario: default_params with P0 = 1e-12 I; Q the SPEC's starting point."""
    import numpy as np

    from jaxcdpr.options import options_for
    from jaxcdpr.paper import StudyConfig

    observers = StudyConfig().observers(paper_robot)
    for name, (opts, params) in observers.items():
        assert opts == options_for(name, uk_method="pinv")  # the paper's SVD pseudoinverse
        expected = np.r_[[5e-7] * 3, [5e-9] * 4, [1e-12] * 7]
        # SIGMA_G etc. rebuild the SPEC's numbers to rounding (achieved 4e-16)
        np.testing.assert_allclose(np.diagonal(params.Q), expected, rtol=1e-12)
        np.testing.assert_array_equal(params.P0, 1e-12 * np.eye(14))
        assert float(params.dt) == 1e-3
    (opts, params) = StudyConfig(augment="payload").observers(paper_robot)["EKF-UK"]
    assert opts.augment == "payload" and params.P0.shape == (15, 15)
    assert float(params.P0[-1, -1]) == 0.25 and float(params.P0[0, 0]) == 1e-12


def test_params_file_of_the_scenario_defaults_reproduces_table2(reproduced, tmp_path, capsys):
    """--params goes through load_params on the scenario's defaults; the tables say so."""
    from jaxcdpr.paper import StudyConfig
    from jaxcdpr.robot import paper_robot
    from jaxcdpr.tuning import save_params

    robot = paper_robot()
    defaults = {n: p for n, (_, p) in StudyConfig().observers(robot).items()}
    save_params(tmp_path / "p.json", {"EKF-P": defaults["EKF-P"]}, robot)
    argv = ["reproduce", "--no-figures", "--params", str(tmp_path / "p.json")]
    assert main([*argv, "--json", str(tmp_path / "r.json")]) == 0
    assert "(EKF-P with the given parameters)" in capsys.readouterr().out
    data = json.loads((tmp_path / "r.json").read_text())
    assert data["config"]["tuned"] == ["EKF-P"]
    for name in ("EKF-P", "EKF-UK"):
        for k in KEYS:  # the same numbers through the JSON file (achieved: equal)
            assert data["table2"][name][k] == pytest.approx(reproduced[1]["table2"][name][k],
                                                            rel=1e-12)  # fmt: skip


def test_sweep_study_nominal_is_table2(reproduced):
    """The sweep's draw 0 is the nominal model: Table 2 again, batched (achieved 2e-13)."""
    from jaxcdpr.studies import sweep_study

    out = sweep_study(draws=2, observers=("EKF-P",), chunk_size=4)
    assert set(out) >= {"draws", "perturb", "spread", "nominal", "EKF-P", "seconds"}
    for k in KEYS:
        assert out["nominal"]["EKF-P"][k] == pytest.approx(
            reproduced[1]["table2"]["EKF-P"][k], rel=1e-9
        )
        assert out["EKF-P"]["median"][k] <= out["EKF-P"]["max"][k]


@pytest.mark.slow  # CI time (~35 s; tuning: tests/test_tuning.py); run with --slow
def test_tuning_study_reports_the_spec_keys():
    """A two-step tuning on a short motion: the SPEC's keys and the tuned ObserverParams."""
    from jaxcdpr.options import ObserverParams
    from jaxcdpr.paper import StudyConfig
    from jaxcdpr.studies import tuning_study

    out = tuning_study(StudyConfig(duration=1.0), observers=("EKF-P",), steps=2, draws=1)
    res = out["EKF-P"]
    assert set(res) >= {"before", "after", "paper_motion_after", "params", "losses", "tuned"}
    for when in ("before", "after"):
        assert set(res[when]) == {"train", "validation"}
        assert all(set(v) == KEYS for v in res[when].values())
    assert isinstance(res["tuned"], ObserverParams) and res["tuned"].Q.shape == (14, 14)
    assert {"alpha", "xi", "omega", "q_diag", "r_diag"} <= set(res["params"])
    assert all(math.isfinite(v) for v in res["losses"]) and len(res["losses"]) >= 2
    json.dumps({k: v for k, v in res.items() if k not in ("options", "tuned")})  # serialisable
