"""`jaxcdpr plot` and cd.estimate_figure.plot_estimate (issue 26): a figure of any estimate file.

One short real run (simulate + estimate --json --plot, a robot with load cells and a tracker);
the other kinds of estimate file (planar, augmented, smoothed, rigid) are small synthetic files
written here, checked against independent references (numpy by hand, scipy's rotations)."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxcdpr.cli import main
from jaxcdpr.estimate_figure import plot_estimate
from jaxcdpr.estimation import extra_columns
from jaxcdpr.log_warnings import NIS_WINDOW
from jaxcdpr.log_writers import EstimateWriter
from jaxcdpr.plot_inputs import PlotInputError, save_figure
from jaxcdpr.robot_files import load_robot

SIGNATURES = {".png": b"\x89PNG\r\n\x1a\n", ".pdf": b"%PDF-", ".svg": b"<svg"}

PAPER_WITH_SENSORS = """name = "paper-cspr"
gravity = [0.0, 0.0, -9.81]
mass = 3.0
home = [0.8875, 0.8425, 0.945]
[sensors]
tension_sd = 0.2
position_sd = 0.001
""" + "".join(
    f"""[[cables]]
exit_point = {a}
winch_radius = 0.05
motor_inertia = 5.12e-4
"""
    for a in ([0.0, 0.0, 1.89], [1.775, 0.0, 1.89], [1.775, 1.685, 1.89], [0.0, 1.685, 1.89])
)


@pytest.fixture(scope="module")
def run(paper_run, tmp_path_factory):
    """A real run: the first 0.5 s of the session's simulated paper motion as a log with load
    cells and a tracker (the robot file's noise), its truth, and estimate --json --plot."""
    import jax

    from jaxcdpr.log_writers import write_log
    from jaxcdpr.robot_files import load_sensor_noise
    from jaxcdpr.simulation import measure_sensors

    robot, _, result, dt = paper_run
    d = tmp_path_factory.mktemp("plot")
    files = {k: d / f"{k}.csv" for k in ("log", "truth", "est")}
    files["json"], files["fig"], files["robot"] = d / "est.json", d / "est.png", d / "robot.toml"
    files["robot"].write_text(PAPER_WITH_SENSORS)
    rows = 501
    sensors = measure_sensors(jax.random.key(0), result, load_sensor_noise(files["robot"]), dt)
    write_log(files["log"], robot, np.asarray(result.t)[:rows],
              np.asarray(result.theta_measured)[:rows], np.asarray(result.tau)[:rows],
              sensors={k: np.asarray(v)[:rows] for k, v in sensors.items()})  # fmt: skip
    q, qd = np.asarray(result.q)[:rows], np.asarray(result.qd)[:rows]
    zeros = np.zeros((rows, 3))
    with EstimateWriter(files["truth"], robot) as out:
        out.write(np.asarray(result.t)[:rows], q[:, :3], qd[:, :3], q[:, 3:], qd[:, 3:],
                  np.asarray(result.tensions)[:rows], zeros, zeros)  # fmt: skip
        out.commit()
    assert main(["-q", "estimate", "--robot", str(files["robot"]), "--log", str(files["log"]),
                 "--out", str(files["est"]), "--json", str(files["json"]), "--plot",
                 str(files["fig"])]) == 0  # fmt: skip
    return files


def _table(path):
    with open(path, newline="") as handle:
        rows = list(csv.reader(handle))
    return {n: np.array([float(r[i]) if r[i] else np.nan for r in rows[1:]])
            for i, n in enumerate(rows[0])}  # fmt: skip


def _ylabels(fig):
    return [ax.get_ylabel() for ax in fig.axes]


def _legend_texts(fig):
    texts = [t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().texts]
    return texts + [t.get_text() for leg in fig.legends for t in leg.texts]


def _line(fig, ylabel, label):
    ax = next(ax for ax in fig.axes if ax.get_ylabel() == ylabel)
    return next(ln for ln in ax.get_lines() if ln.get_label() == label)


def test_real_run_figure_with_truth_log_and_json(run):
    est, truth = _table(run["est"]), _table(run["truth"])
    assert run["fig"].read_bytes().startswith(SIGNATURES[".png"])  # estimate --plot
    fig = plot_estimate(run["est"], truth=run["truth"], log=run["log"], report=run["json"])
    labels = _ylabels(fig)
    # pose and velocity: 3 value + 3 error panels each; tensions and their error; NIS; the
    # load cells' and the tracker's residuals
    assert len(fig.axes) == 6 + 6 + 2 + 1 + 2, labels
    for needle in ("x [m]", "z error [mm]", "vy [m/s]", "vz error [mm/s]", "tension [N]",
                   "tension error [N]", "NIS [1]", "residual [N]", "residual [mm]"):  # fmt: skip
        assert needle in labels, (needle, labels)
    legend = _legend_texts(fig)
    for needle in ("filtered estimate", "\u00b12 sd (filtered)", "truth", "estimate - truth",
                   "slack threshold 1 N", "95 % chi-square band", "cable 4",
                   f"windowed NIS ({NIS_WINDOW:g} s)", "pos_z - z"):  # fmt: skip
        assert needle in legend, (needle, legend)
    # the drawn error is the files' difference (mm), the windowed NIS a plain moving average
    np.testing.assert_allclose(_line(fig, "y error [mm]", "estimate - truth").get_ydata(),
                               (est["y"] - truth["y"]) * 1e3, rtol=1e-12, atol=1e-12)  # fmt: skip
    window = int(round(NIS_WINDOW / 1e-3))
    k = len(est["t"]) - 1
    by_hand = np.mean(est["nis"][k - window + 1 : k + 1])  # every encoder reads every row
    drawn = _line(fig, "NIS [1]", f"windowed NIS ({NIS_WINDOW:g} s)").get_ydata()[k]
    np.testing.assert_allclose(drawn, by_hand, rtol=1e-12)  # convolution vs mean: ~1e-15
    log = _table(run["log"])
    rows = np.isfinite(log["pos_x"])
    residual = _line(fig, "residual [mm]", "pos_x - x").get_ydata()
    np.testing.assert_allclose(residual, (log["pos_x"] - est["x"])[rows] * 1e3, rtol=1e-12)
    # a load cell at row k reads under the torques of row k - 1 (SPEC section 3): estimate row
    # k - 1; the residual is then the cells' noise (0.2 N): sd 0.20 N (1.1 N against row k)
    cell = _line(fig, "residual [N]", "tension_2 - estimate").get_ydata()
    np.testing.assert_allclose(cell[1:], log["tension_2"][1:] - est["tension_2"][:-1], rtol=1e-12)
    assert np.std(cell) < 0.3
    # without truth: one column; the NIS's degrees of freedom from the JSON's encoders
    fig = plot_estimate(run["est"], report=run["json"], what="pose,nis")
    assert len(fig.axes) == 4 and "dof (4 encoders; other sensors not counted without --log)" \
        in _legend_texts(fig)  # fmt: skip


def test_cli_writes_png_svg_pdf_and_one_file_per_what(run, tmp_path):
    for suffix in (".png", ".svg", ".pdf"):
        out = tmp_path / f"fig{suffix}"
        assert main(["plot", str(run["est"]), "--json", str(run["json"]), "--what", "nis",
                     "--out", str(out)]) == 0  # fmt: skip
        head = out.read_bytes()[:400]
        assert head.startswith(SIGNATURES[suffix]) or SIGNATURES[suffix] in head, head[:40]
    pattern = str(tmp_path / "each_{what}.png")
    assert main(["plot", str(run["est"]), "--what", "tensions,nis", "--out", pattern]) == 0
    assert sorted(p.name for p in tmp_path.glob("each_*")) == ["each_nis.png",
                                                               "each_tensions.png"]  # fmt: skip


def test_bad_input_exits_2_naming_the_file_and_writes_nothing(run, tmp_path, capsys):
    out = tmp_path / "fig.png"
    short = tmp_path / "short.csv"
    short.write_text("".join(open(run["truth"]).readlines()[:50]))
    broken = tmp_path / "broken.csv"
    broken.write_text("t,x,y,z\n0,1,2,3\n0.001,1,oops,3\n")
    bad_json = tmp_path / "bad.json"
    bad_json.write_text("{not json")
    est = str(run["est"])
    cases = [
        ([str(tmp_path / "missing.csv")], "missing.csv: no such estimate file"),
        ([est, "--truth", str(short)], "short.csv: the truth's times do not match"),
        ([str(run["log"])], "log.csv: expected the columns of an estimate file"),
        ([str(broken)], "broken.csv: line 3: column y: expected a number, got 'oops'"),
        ([est, "--json", str(bad_json)], "bad.json: not a JSON file"),
        ([est, "--what", "pose,speed"], "--what: expected entries among"),
        ([est, "--what", "sensors"], "cannot plot 'sensors'"),
        ([est, "--log", str(short)], "short.csv: the log's times do not match"),
    ]
    for args, needle in cases:
        assert main(["plot", *args, "--out", str(out)]) == 2, args
        err = capsys.readouterr().err
        assert needle in err, (needle, err)
        assert not out.exists()
    with pytest.raises(SystemExit) as exit_:  # argparse: a figure type it cannot write
        main(["plot", est, "--out", str(tmp_path / "fig.jpg")])
    assert exit_.value.code == 2 and "fig.jpg" in capsys.readouterr().err


def _synthetic(robot, path, extra=(), t=None, offset=0.0):
    """A smooth synthetic estimate of ``robot`` written by the library's writer."""
    t = np.linspace(0.0, 0.5, 101) if t is None else t
    d, n = robot.d, robot.n
    p = np.asarray(robot.home) + 0.05 * np.sin(np.outer(t, np.arange(1, d + 1))) + offset
    v = np.gradient(p, t, axis=0)
    cols = [t, p, v, np.zeros((len(t), n)), np.zeros((len(t), n)),
            5.0 + np.cos(np.outer(t, np.arange(n))), np.full((len(t), d), 1e-3),
            np.full((len(t), d), 1e-2)]  # fmt: skip
    with EstimateWriter(path, robot, extra=extra) as out:
        extras = [np.full(len(t), 0.1 * (i + 1)) for i in range(len(extra))]
        out.write(*cols, *extras)
        out.commit()
    return _table(path)


def test_planar_point_mass_with_truth(tmp_path):
    robot = load_robot("planar_3cable")
    est = _synthetic(robot, tmp_path / "est.csv", extra=("nis",))
    truth = _synthetic(robot, tmp_path / "truth.csv", offset=1e-3)
    fig = plot_estimate(tmp_path / "est.csv", truth=tmp_path / "truth.csv")
    labels = _ylabels(fig)
    assert len(fig.axes) == 2 * 2 + 2 * 2 + 2 + 1, labels  # x, y; vx, vy; tensions; NIS
    assert not any(lab.startswith(("z", "vz")) for lab in labels), labels
    assert "estimate" in _legend_texts(fig)  # no JSON: neither filtered nor smoothed claimed
    np.testing.assert_allclose(_line(fig, "x error [mm]", "estimate - truth").get_ydata(),
                               (est["x"] - truth["x"]) * 1e3, rtol=1e-12)  # fmt: skip


def test_augmented_and_smoothed(tmp_path, paper_robot):
    extra = extra_columns(paper_robot, "payload,force,torque-bias,friction,cable-length")
    _synthetic(paper_robot, tmp_path / "est.csv", extra=extra)
    warnings = [
        {"kind": "slack", "cable": 2, "t_start": 0.1, "t_end": 0.2, "value": 0.4},
        {"kind": "rejected", "encoder": 3, "t_start": 0.3, "t_end": 0.3, "value": 0.1},
    ]
    report = {"smoothed": True, "lag": None, "warnings": warnings}
    fig = plot_estimate(tmp_path / "est.csv", report=report, what=["augmented", "tensions"])
    labels = _ylabels(fig)
    assert labels == ["payload mass offset [kg]", "external force [N]", "torque bias [N m]",
                      "dfriction_coulomb [N m]", "dfriction_viscous [N m s/rad]",
                      "cable length offset [m]", "tension [N]"], labels  # fmt: skip
    legend = _legend_texts(fig)
    assert {"force_z", "torque_bias_4", "dl0_1"} <= set(legend), legend
    assert "slack risk (cable 2): 1 event" in legend and \
        "readings rejected by the gate (encoder 3): 1 event" in legend  # fmt: skip
    titles = [ax.get_title(loc="left") for ax in fig.axes]
    assert "payload mass offset (smoothed estimate; shaded: \u00b12 sd (smoothed))" in titles
    # every warning shaded on every panel (one span each)
    assert all(len(ax.patches) == 2 for ax in fig.axes)
    lag = plot_estimate(tmp_path / "est.csv", report={"smoothed": True, "lag": 0.05},
                        what="pose")  # fmt: skip
    assert "fixed-lag smoothed (0.05 s) estimate" in _legend_texts(lag)
    # a state column the library does not know yet (e.g. an inertial observer's bias) still
    # gets its panel and band, its unit guessed from its name
    cols = _table(tmp_path / "est.csv")
    cols |= {"acc_bias_x": 0 * cols["t"], "sd_acc_bias_x": 0.1 + 0 * cols["t"]}
    assert _ylabels(plot_estimate(cols, what="augmented"))[-1] == "acc_bias [m/s^2]"
    with pytest.raises(PlotInputError, match="needs an augmented observer"):
        plot_estimate(_synthetic(paper_robot, tmp_path / "plain.csv"), what="augmented")


def _rigid_file(path, t, quats, w, extra_cols=None):
    """A synthetic rigid-platform estimate (SPEC section 6 columns), 6 cables."""
    n = 6
    p = np.stack([0.5 + 0.1 * t, 0.4 + 0 * t, 1.0 + 0.05 * t], 1)
    cols = {"t": t, **{a: p[:, i] for i, a in enumerate("xyz")},
            **{f"q{a}": quats[:, i] for i, a in enumerate("wxyz")},
            "vx": 0.1 + 0 * t, "vy": 0 * t, "vz": 0.05 + 0 * t,
            **{f"w{a}": w[:, i] for i, a in enumerate("xyz")},
            **{f"theta_{i + 1}": 0 * t for i in range(n)},
            **{f"omega_{i + 1}": 0 * t for i in range(n)},
            **{f"tension_{i + 1}": 10 + 0 * t for i in range(n)},
            **{f"sd_{a}": 1e-3 + 0 * t for a in ("x", "y", "z", "rx", "ry", "rz", "vx", "vy",
                                                 "vz", "wx", "wy", "wz")},
            "nis": 6 + 0 * t, **(extra_cols or {})}  # fmt: skip
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(cols)
        writer.writerows(np.column_stack(list(cols.values())).tolist())
    return cols


def test_rigid_platform_roll_pitch_yaw_rotation_error_and_gyroscope(tmp_path):
    t = np.linspace(0.0, 1.0, 51)
    # a tumbling platform: yaw, pitch and roll ramps (z-y-x), as scipy builds them
    rpy = np.stack([0.3 * t, -0.2 * t, 2.5 * t], 1)  # roll, pitch, yaw, rad (yaw past 90 deg)
    rot = Rotation.from_euler("ZYX", rpy[:, ::-1])
    q_est = rot.as_quat()[:, [3, 0, 1, 2]]  # scalar first
    w = np.stack([0.1 + 0 * t, 0.2 * np.cos(t), -0.3 + 0 * t], 1)
    _rigid_file(tmp_path / "est.csv", t, q_est, w)
    # truth: the estimate turned by a known rotation vector (world frame): R_true = R_d R_est
    delta = np.array([0.01, -0.02, 0.03])
    q_true = (Rotation.from_rotvec(delta) * rot).as_quat()[:, [3, 0, 1, 2]]
    q_true[::2] *= -1  # the same rotations, half of them as the opposite quaternion
    _rigid_file(tmp_path / "truth.csv", t, q_true, w)
    # a gyroscope reading R^T w exactly (body frame), and an orientation tracker = estimate
    gyro = rot.inv().apply(w)
    log = {"t": t, **{f"gyro_{a}": gyro[:, i] for i, a in enumerate("xyz")},
           **{f"quat_{a}": q_est[:, i] for i, a in enumerate("wxyz")},
           **{f"theta_{i + 1}": 0 * t for i in range(6)}}  # fmt: skip
    fig = plot_estimate(tmp_path / "est.csv", truth=tmp_path / "truth.csv", log=log)
    labels = _ylabels(fig)
    for needle in ("roll (about x) [deg]", "yaw (about z) [deg]", "pitch (about y) error [deg]",
                   "wz (world) [rad/s]", "wx (world) error [rad/s]"):  # fmt: skip
        assert needle in labels, (needle, labels)
    for i, name in enumerate(("roll", "pitch", "yaw")):
        about = "xyz"[i]
        drawn = _line(fig, f"{name} (about {about}) [deg]", "estimate").get_ydata()
        np.testing.assert_allclose(drawn, np.rad2deg(rpy[:, i]), atol=1e-9)  # ~1e-13 achieved
        error = _line(fig, f"{name} (about {about}) error [deg]", "estimate - truth")
        # the rotation vector of R_true R_est^T is delta for every row (either quaternion sign)
        np.testing.assert_allclose(error.get_ydata(), np.rad2deg(delta[i]), atol=1e-9)
    gyro_res = [ln.get_ydata() for ax in fig.axes if ax.get_ylabel() == "residual [rad/s]"
                for ln in ax.get_lines()[1:]]  # fmt: skip
    assert len(gyro_res) == 3 and np.max(np.abs(gyro_res)) < 1e-12  # ~1e-16 achieved
    quat_res = [ln.get_ydata() for ax in fig.axes if ax.get_ylabel() == "residual [deg]"
                for ln in ax.get_lines()[1:]]  # fmt: skip
    assert len(quat_res) == 3 and np.max(np.abs(quat_res)) < 1e-9


def test_planar_rigid_platform_phi_in_degrees(tmp_path):
    t = np.linspace(0.0, 1.0, 41)
    phi = 0.5 * np.sin(t)
    cols = {"t": t, "x": 1 + 0 * t, "y": 1 + 0.1 * t, "phi": phi, "vx": 0 * t, "vy": 0.1 + 0 * t,
            "wz": 0.5 * np.cos(t), "tension_1": 3 + t, "tension_2": 3 + t, "tension_3": 3 + t,
            "sd_x": 1e-3 + 0 * t, "sd_y": 1e-3 + 0 * t, "sd_phi": 1e-2 + 0 * t,
            "sd_vx": 1e-2 + 0 * t, "sd_vy": 1e-2 + 0 * t, "sd_wz": 1e-2 + 0 * t}  # fmt: skip
    fig = plot_estimate(cols, what="pose,velocity")
    assert _ylabels(fig) == ["x [m]", "y [m]", "phi [deg]", "vx [m/s]", "vy [m/s]",
                             "wz (world) [rad/s]"]  # fmt: skip
    np.testing.assert_allclose(_line(fig, "phi [deg]", "estimate").get_ydata(),
                               phi * 180 / np.pi, rtol=1e-12)  # fmt: skip


def test_save_figure_refuses_other_formats(tmp_path, paper_robot):
    fig = plot_estimate(_synthetic(paper_robot, tmp_path / "e.csv"), what="tensions")
    with pytest.raises(PlotInputError, match="expected a figure file ending in"):
        save_figure(fig, tmp_path / "fig.jpg")
    assert not list(tmp_path.glob("fig*"))
    assert b"<svg" in save_figure(fig, tmp_path / "sub" / "fig.svg").read_bytes()[:1000]


def test_windowed_nis_against_a_loop():
    from jaxcdpr.log_warnings import windowed_nis

    rng = np.random.default_rng(0)
    nis, dof = rng.chisquare(4, 60), rng.integers(3, 6, 60).astype(float)
    observed = (rng.random(60) > 0.3).astype(float)
    win = windowed_nis(nis, observed, dof, window=8, factor=1.2)
    for k in range(60):
        rows = [j for j in range(max(0, k - 7), k + 1) if observed[j]]
        if len(rows) < 4:  # fewer than half the window measured: no value, no warning
            assert np.isnan(win.mean[k]) and not win.flag[k]
            continue
        total, dofs = sum(nis[j] for j in rows), sum(dof[j] for j in rows)
        np.testing.assert_allclose(win.mean[k], total / len(rows), rtol=1e-12)  # ~1e-16
        np.testing.assert_allclose(win.dof[k], dofs / len(rows), rtol=1e-12)
        assert win.rows[k] == len(rows) and win.flag[k] == (total > 1.2 * dofs)
