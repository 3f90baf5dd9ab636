"""The command line as a user meets it (issue 19): help, version, quiet, progress, the
compilation cache, honest labels and input handling. Tiny logs; no study is run."""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

import jaxcdpr.cli as cli
from jaxcdpr.cli import main
from jaxcdpr.logs import LogFileError, iter_log, read_log
from jaxcdpr.robot_files import SHIPPED_ROBOTS, load_robot

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _no_cache(monkeypatch):
    """In-process runs leave JAX's cache configuration alone."""
    monkeypatch.setenv("JAXCDPR_NO_CACHE", "1")


def _static(robot, p):
    """Tensions that hold the mass still at ``p`` (least squares), N, and the angles there."""
    a = np.asarray(robot.exit_points)
    u = (a - p) / np.linalg.norm(a - p, axis=1)[:, None]
    weight = float(robot.mass) * np.asarray(robot.gravity)
    tension = np.linalg.lstsq(u.T, -weight, rcond=None)[0]
    theta = (np.linalg.norm(p - a, axis=1) - np.asarray(robot.l0)) / np.asarray(robot.winch_radius)
    return tension, theta


def write_log(path, rows=40, move=0.0, tau_scale=1.0, theta_scale=1.0, bom=False, t_last=False):
    """A log of the paper robot, quasi-static along a short line from home (``move`` m)."""
    robot = load_robot("paper")
    home = np.asarray(robot.home)
    lines = []
    for k in range(rows):
        p = home + move * k / (rows - 1) * np.array([1.0, 0.5, 0.5])
        tension, theta = _static(robot, p)
        tau = -np.asarray(robot.winch_radius) * tension * tau_scale
        cells = [*(theta * theta_scale), *tau]
        lines.append([f"{v!r}" for v in map(float, cells)])
    names = [f"theta_{i}" for i in range(1, 5)] + [f"tau_{i}" for i in range(1, 5)]
    times = [repr(k * 1e-3) for k in range(rows)]
    if t_last:
        text = [",".join([*names, "t"])] + [
            ",".join([*c, t]) for c, t in zip(lines, times, strict=True)
        ]
    else:
        text = [",".join(["t", *names])] + [
            ",".join([t, *c]) for c, t in zip(lines, times, strict=True)
        ]
    Path(path).write_text(("\ufeff" if bom else "") + "\n".join(text) + "\n", encoding="utf-8")
    return path


# --- help, version, defaults ----------------------------------------------------------------


def test_help_imports_no_jax_and_version_answers():
    code = (
        "import sys\nfrom jaxcdpr.cli import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "print('JAX' if 'jax' in sys.modules else 'NOJAX')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.stdout.strip().endswith("NOJAX"), out.stdout + out.stderr
    ver = subprocess.run([sys.executable, "-m", "jaxcdpr", "--version"], capture_output=True,
                         text=True, cwd=ROOT)  # fmt: skip
    assert ver.returncode == 0 and ver.stdout.startswith("jaxcdpr "), ver.stdout + ver.stderr


def _subparsers():
    parser = cli.build_parser()
    action = next(a for a in parser._actions if a.dest == "command")
    return parser, action.choices


def test_every_option_has_help_and_shows_its_default():
    parser, subs = _subparsers()
    for name, sub in [("jaxcdpr", parser), *subs.items()]:
        text = " ".join(sub.format_help().split())
        for action in sub._actions:
            if action.dest in ("help", "version", "command"):
                continue
            assert action.help, f"{name} {action.option_strings}: no help text"
            default = action.default
            if default is None or default is False or default == "==SUPPRESS==":
                continue
            assert f"(default: {default})" in text or f"({default})" in text, (
                f"{name} {action.option_strings}: default {default!r} not in the help"
            )
    assert "(default: 1000)" in " ".join(subs["sweep"].format_help().split())
    assert "(default: 100000)" in " ".join(subs["estimate"].format_help().split())


def test_robot_help_names_every_shipped_robot():
    _, subs = _subparsers()
    for name in SHIPPED_ROBOTS:
        assert name in cli.ROBOT_HELP
    for sub in subs.values():
        for action in sub._actions:
            if action.dest == "robot":
                assert cli.ROBOT_HELP in action.help


def test_quiet_and_global_options_after_the_command():
    args = cli.build_parser().parse_args(
        ["estimate", "--robot", "r", "--log", "l", "--out", "o", "-q"]
    )
    assert args.quiet and not args.no_cache
    args = cli.build_parser().parse_args(["--no-cache", "simulate", "--robot", "r", "--log", "l"])
    assert args.no_cache and not args.quiet


# --- progress -------------------------------------------------------------------------------


def test_bar_prints_plain_lines_when_stderr_is_not_a_terminal(capsys):
    show = cli.common.Console().bar("sweep")
    for done in range(101):
        show(done, 100)
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = err.splitlines()
    assert 10 <= len(lines) <= 11 and lines[-1] == "[jaxcdpr] sweep 100/100", lines


def test_quiet_silences_progress(capsys):
    console = cli.common.Console(quiet=True)
    console.progress("hello")
    console.bar("tune")(1, 1, 0.5)
    assert capsys.readouterr().err == ""


def test_main_twice_in_one_process_honours_quiet_each_time(tmp_path, capsys):
    """No global state: each call's ``--quiet`` is its own. identify prints its progress line,
    then refuses a 3-row log, too short to hold 30 % of it out (exit 2 before any compile)."""
    log = write_log(tmp_path / "log.csv", rows=3)
    out = tmp_path / "robot.toml"
    argv = ["identify", "--robot", "paper", "--log", str(log), "--save", str(out)]
    for quiet in (True, False, True):
        assert main(argv + ["-q"] * quiet) == 2
        err = capsys.readouterr().err
        assert ("[jaxcdpr] identifying friction of" in err) is not quiet, err
        assert err.endswith(
            "jaxcdpr: error: --validation: validation 0.3: the log's 3 rows "
            "leave 2 to train on and 1 to hold out; expected at least 2 "
            "each\n"
        ), err
    assert not out.exists()


def test_exit_status_follows_the_error_type_not_its_text(tmp_path, capsys, monkeypatch):
    from jaxcdpr.tuning import ValidationSplitError

    identify = importlib.import_module("jaxcdpr.identification")

    def raising(error):
        def fake(*args, **kwargs):
            raise error

        return fake

    log, save = write_log(tmp_path / "log.csv"), tmp_path / "robot.toml"
    argv = ["identify", "--robot", "paper", "--log", str(log), "--save", str(save), "-q"]
    monkeypatch.setattr(identify, "identify", raising(ValidationSplitError("too few rows")))
    assert main(argv) == 2
    assert capsys.readouterr().err == "jaxcdpr: error: --validation: too few rows\n"
    # a ValueError that merely mentions the validation is a bug to see, not a usage error
    monkeypatch.setattr(identify, "identify", raising(ValueError("validation: other")))
    with pytest.raises(ValueError, match="validation: other"):
        main(argv)


# --- the compilation cache ------------------------------------------------------------------


def test_cache_folder_and_its_switches(monkeypatch, tmp_path):
    monkeypatch.delenv("JAXCDPR_NO_CACHE")
    monkeypatch.delenv("JAXCDPR_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cli.cache_dir() == tmp_path / "jaxcdpr" / "jax"
    assert cli.cache_dir(no_cache=True) is None
    monkeypatch.setenv("JAXCDPR_CACHE_DIR", str(tmp_path / "elsewhere"))
    assert cli.cache_dir() == tmp_path / "elsewhere"
    monkeypatch.setenv("JAXCDPR_NO_CACHE", "1")
    assert cli.cache_dir() is None


def test_host_devices_join_a_users_own_xla_flags():
    flags = "--xla_cpu_max_isa=SSE4_2"
    assert cli.host_device_flags(flags, 2) == f"{flags} --xla_force_host_platform_device_count=2"
    assert cli.host_device_flags("", None) == "--xla_force_host_platform_device_count=1"
    mine = "--xla_force_host_platform_device_count=8"
    assert cli.host_device_flags(mine, 2) == mine  # the user's count wins


@pytest.mark.slow  # CI time (~10 s)
def test_estimate_fills_the_cache_quietly(tmp_path):
    log = write_log(tmp_path / "log.csv")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAXCDPR_", "JAX_COMP"))}
    env["JAXCDPR_CACHE_DIR"] = str(tmp_path / "cache")
    cmd = [sys.executable, "-m", "jaxcdpr", "estimate", "--robot", "paper", "--log", str(log),
           "--out", str(tmp_path / "est.csv"), "--quiet"]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "[jaxcdpr]" not in out.stderr and "\r" not in out.stderr, out.stderr
    assert len(list((tmp_path / "cache").iterdir())) >= 1  # the filter's program at least


# --- honest labels --------------------------------------------------------------------------


def test_observers_run_says_tuned_or_default_and_augmented():
    config = types.SimpleNamespace(tuned={"EKF-P": None}, augment="force")
    text = cli.reproduce.observers_run(config, "P.json")
    assert "EKF-P (tuned, P.json; augmented: + force estimation)" in text
    assert "EKF-UK (default parameters; augmented: + force estimation)" in text


def test_reproduce_labels_augmented_tables_figure_10_and_untuned(tmp_path, capsys, monkeypatch):
    import jaxcdpr.paper as paper
    import jaxcdpr.plotting as plotting
    from jaxcdpr.options import default_params, options_for
    from jaxcdpr.robot import paper_robot
    from jaxcdpr.tuning import save_params

    robot = paper_robot()
    params = tmp_path / "p.json"
    save_params(params, {"EKF-P": default_params(robot, options_for("EKF-P"), 1e-3)}, robot)
    fake = types.SimpleNamespace(
        table2={}, table3={}, seconds=1.0, perturbation={}, min_tension=5.0, augmented=None
    )
    monkeypatch.setattr(paper, "reproduce", lambda config, progress: fake)
    monkeypatch.setattr(paper, "format_tables", lambda r: "Table 2. A\n\nTable 3. B")
    figures = [tmp_path / "fig3_x.png", tmp_path / "fig10_force.png"]
    monkeypatch.setattr(plotting, "plot_study", lambda r, out: figures)
    argv = ["reproduce", "--estimate", "force", "--params", str(params), "--out", str(tmp_path)]
    assert main(argv) == 0
    cap = capsys.readouterr()
    assert "Table 2 (observers augmented with force estimation; the paper's are not)." in cap.out
    assert "Table 3 (observers augmented with force estimation" in cap.out
    assert "Figures 3-9 and Figure 10 (force estimate) written" in cap.out
    assert "EKF-UK (default parameters" in cap.out
    assert "has no parameters for EKF-UK" in cap.err and "untuned" in cap.err
    assert "Done in" in cap.out and "all included" in cap.out


def test_sweep_symmetric_law_and_chunk_size(capsys, monkeypatch):
    import jaxcdpr.studies as studies

    rms = {k: 1e-4 for k in ("x", "y", "z", "vx", "vy", "vz")}
    seen = {}

    def fake(config, **kw):
        seen.update(kw)
        stats = {s: rms for s in ("mean", "median", "p95", "max")}
        return {"nominal": {"EKF-P": rms}, "EKF-P": stats, "paper_table3": {"EKF-P": rms},
                "FK": rms, "seconds": 1.0}  # fmt: skip

    monkeypatch.setattr(studies, "sweep_study", fake)
    assert main(["sweep", "--filter", "ekf-p", "--draws", "32", "--law", "symmetric"]) == 0
    out = capsys.readouterr().out
    assert "1+U[-0.1, 0.1]" in out and "U[-," not in out
    assert seen["chunk_size"] == 33  # the 32 draws and the nominal model, not 256


# --- input handling -------------------------------------------------------------------------


def test_log_with_a_bom_and_t_anywhere_reads_the_same(tmp_path):
    robot = load_robot("paper")
    plain = read_log(write_log(tmp_path / "a.csv", move=0.01), robot)
    for kw in ({"bom": True}, {"t_last": True}):
        other = read_log(write_log(tmp_path / "b.csv", move=0.01, **kw), robot)
        np.testing.assert_array_equal(other.t, plain.t)
        np.testing.assert_array_equal(other.thetas, plain.thetas)
        np.testing.assert_array_equal(other.taus, plain.taus)


def test_absurd_finite_numbers_are_refused_with_file_and_line(tmp_path):
    path = write_log(tmp_path / "log.csv")
    lines = path.read_text().splitlines()
    cells = lines[3].split(",")
    cells[6] = "1e300"  # tau_2 on file line 4
    lines[3] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(LogFileError, match=r"log\.csv: line 4: column tau_2: .*1e300"):
        list(iter_log(path, load_robot("paper")))


@pytest.mark.parametrize(
    "case, kw, needle",
    [
        ("mN m", {"tau_scale": 1e3}, "torques look like mN m"),
        ("kN m", {"tau_scale": 1e-3}, "torques look like kN m"),
        ("flipped", {"tau_scale": -1.0}, "flipped torque signs"),
        ("degrees", {"theta_scale": 180 / np.pi, "move": 0.05}, "angles look like degrees"),
    ],
)
def test_units_off_by_orders_of_magnitude_exit_2_naming_the_cause(tmp_path, capsys, case, kw,
                                                                  needle):  # fmt: skip
    log = write_log(tmp_path / "log.csv", **kw)
    out = tmp_path / "est.csv"
    assert main(["estimate", "--robot", "paper", "--log", str(log), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert needle in err and str(log) in err and "--no-plausibility-check" in err, err
    assert not out.exists()


def test_plausibility_passes_a_good_log_and_can_be_overridden(tmp_path, capsys):
    from jaxcdpr.plausibility import check_log

    robot = load_robot("paper")
    check_log(robot, read_log(write_log(tmp_path / "ok.csv", move=0.05), robot), "ok.csv")
    log = write_log(tmp_path / "log.csv", tau_scale=1e3)
    out, summary = tmp_path / "est.csv", tmp_path / "s.json"
    argv = ["estimate", "--robot", "paper", "--log", str(log), "--out", str(out),
            "--no-plausibility-check", "--json", str(summary), "-q"]  # fmt: skip
    status = main(argv)
    err = capsys.readouterr().err
    assert "Likely cause" not in err and status in (0, 1), err  # it ran (and may diverge)
    if status == 0:
        assert json.loads(summary.read_text())["rows"] == 40


def test_zero_motor_inertia_is_refused_by_estimate_with_the_reason(tmp_path, capsys):
    text = (ROOT / "jaxcdpr/robots/paper_cspr.toml").read_text()
    robot = tmp_path / "jm0.toml"
    robot.write_text("\n".join("motor_inertia = 0.0" if line.startswith("motor_inertia") else line
                               for line in text.splitlines()))  # fmt: skip
    log = write_log(tmp_path / "log.csv")
    out = tmp_path / "est.csv"
    assert main(["estimate", "--robot", str(robot), "--log", str(log), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "positive winch inertia" in err and "udwadia_kalaba_phohomsiri_accel" in err, err
    assert str(robot) in err and not out.exists()


def test_readme_documents_the_command_line():
    text = (ROOT / "README.md").read_text()
    for needle in ("## Command line", "~/.cache/jaxcdpr/jax", "JAXCDPR_NO_CACHE", "--no-cache",
                   "--no-plausibility-check", "--quiet"):  # fmt: skip
        assert needle in text, needle
