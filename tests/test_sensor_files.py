"""The other sensors in files and on the command line (issue 15): the robot file's [sensors]
table, the log's sensor columns, ``jaxcdpr simulate`` writing them and ``jaxcdpr estimate``
fusing them. One short simulated motion (0.4 s at 1 kHz) serves every test."""

from __future__ import annotations

import contextlib
import csv
import io
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxcdpr.cli import main
from jaxcdpr.log_writers import write_log
from jaxcdpr.logs import LOG_SENSORS, LogFileError, iter_log, read_log, sensor_columns
from jaxcdpr.options import SENSORS
from jaxcdpr.robot import paper_robot
from jaxcdpr.robot_files import RobotFileError, SensorNoise, load_robot, load_sensor_noise

ROOT = Path(__file__).resolve().parents[1]
PAPER = (ROOT / "jaxcdpr/robots/paper_cspr.toml").read_text()
NOISE = {"tension_sd": 0.2, "acceleration_sd": 0.05, "position_sd": [5e-4, 1e-3, 2e-3]}
#: the short motion every test uses (from the paper robot's home)
MOTION = ["--to", "0.9", "0.86", "0.96", "--duration", "0.4"]


def robot_file(path: Path, sensors: str | None = None, base: str = PAPER) -> Path:
    """A robot file: ``base`` with a ``[sensors]`` table of the given body (TOML lines)."""
    path.write_text(base + ("" if sensors is None else "\n[sensors]\n" + sensors + "\n"))
    return path


def toml_table(table: dict) -> str:
    return "\n".join(f"{k} = {v!r}" for k, v in table.items())


def read_csv(path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    data = np.array([[float(c) if c else np.nan for c in row] for row in rows[1:]])
    return {name: data[:, j] for j, name in enumerate(rows[0])}


def columns(table, names) -> np.ndarray:
    return np.column_stack([table[n] for n in names])


@pytest.fixture(scope="session")
def sim(tmp_path_factory):
    """``jaxcdpr simulate`` with every sensor: (robot file, log, truth, stdout)."""
    folder = tmp_path_factory.mktemp("sensors")
    robot = robot_file(folder / "robot.toml", toml_table(NOISE))
    log, truth = folder / "log.csv", folder / "truth.csv"
    argv = ["simulate", "--robot", str(robot), *MOTION, "--log", str(log), "--truth", str(truth)]
    assert main(argv) == 0
    return robot, log, truth


@pytest.fixture(scope="session")
def estimated(sim, tmp_path_factory):
    """``jaxcdpr estimate`` of the simulated log with load cells only, and with load cells
    and accelerometer columns left empty: {name: (out, json, stderr)}."""
    robot, log, _ = sim
    folder = tmp_path_factory.mktemp("estimates")
    table = read_csv(log)
    keep = ["t", *(f"theta_{i}" for i in range(1, 5)), *(f"tau_{i}" for i in range(1, 5)),
            *(f"tension_{i}" for i in range(1, 5))]  # fmt: skip
    logs = {"tension": folder / "tension.csv", "empty_acc": folder / "empty_acc.csv"}
    for name, path in logs.items():
        names = keep + (["acc_x", "acc_y", "acc_z"] if name == "empty_acc" else [])
        with open(path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(names)
            for k in range(len(table["t"])):
                writer.writerow([repr(float(table[c][k])) if c in keep else "" for c in names])
    out = {}
    for name, path in logs.items():
        est, summary = folder / f"{name}_est.csv", folder / f"{name}.json"
        argv = ["estimate", "--robot", str(robot), "--log", str(path), "--out", str(est),
                "--json", str(summary)]  # fmt: skip
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            assert main(argv) == 0
        out[name] = (est, json.loads(summary.read_text()), err.getvalue())
    return out


# --- the robot file's [sensors] ---------------------------------------------------------------


def test_sensor_noise_from_the_robot_file(tmp_path):
    path = robot_file(tmp_path / "r.toml", toml_table(NOISE))
    noise = load_sensor_noise(path)
    assert noise == SensorNoise((0.2,) * 4, (0.05,) * 3, (5e-4, 1e-3, 2e-3))
    # the robot is the same as without the table; no table: no noise
    plain = robot_file(tmp_path / "plain.toml")
    jax.tree.map(np.testing.assert_array_equal, load_robot(path), load_robot(plain))
    assert load_sensor_noise(plain) == SensorNoise() == load_sensor_noise("paper")
    assert tuple(LOG_SENSORS) == SENSORS  # the log's sensors are the observer's


@pytest.mark.parametrize(
    "body, key, needle",
    [
        ("tension_sd = -0.2", "sensors.tension_sd", "got -0.2"),
        ("tension_sd = 0", "sensors.tension_sd", "positive standard deviation (N)"),
        ("tension_sd = [0.1, 0.2]", "sensors.tension_sd", "a list of 4 (one per cable)"),
        ("acceleration_sd = [0.05, 0.05]", "sensors.acceleration_sd", "list of 3 (one per axis)"),
        ("position_sd = 'small'", "sensors.position_sd", "(m)"),
        ("position_sd = true", "sensors.position_sd", "got True"),
        ("compass_sd = 1", "sensors.compass_sd", "unknown key; the keys allowed in [sensors] are"),
        ("gyro_sd = 0.1", "sensors.gyro_sd", "only a rigid platform ([platform] table) has"),
    ],
)
def test_bad_sensors_table_names_the_file_and_key_and_exits_2(tmp_path, capsys, body, key,
                                                             needle):  # fmt: skip
    path = robot_file(tmp_path / "bad.toml", body)
    for load in (load_robot, load_sensor_noise):
        with pytest.raises(RobotFileError) as err:
            load(path)
        assert err.value.key == key and str(path) in str(err.value) and needle in str(err.value)
    log = tmp_path / "log.csv"
    assert main(["simulate", "--robot", str(path), *MOTION, "--log", str(log)]) == 2
    message = capsys.readouterr().err
    assert f"{path}: {key}:" in message and not log.exists()


def test_sensors_must_be_a_table(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('sensors = "load cells"\n' + PAPER)
    with pytest.raises(RobotFileError, match=r"bad\.toml: sensors: expected a table"):
        load_robot(path)


# --- log columns -------------------------------------------------------------------------------


def small_log(path, robot, sensors, rows=4):
    t = np.arange(rows) * 1e-3
    thetas, taus = np.zeros((rows, robot.n)), -0.6 * np.ones((rows, robot.n))
    write_log(path, robot, t, thetas, taus, sensors=sensors)
    return path


def test_sensor_columns_read_with_empty_cells_missing(tmp_path):
    robot = paper_robot()
    tension = np.arange(16.0).reshape(4, 4) + 10.0
    tension[1, 2] = np.nan  # one cable missing on one row
    position = np.full((4, 3), np.nan)
    position[0] = [0.9, 0.8, 0.95]  # a tracker sample on the first row only
    path = small_log(tmp_path / "log.csv", robot, {"tension": tension, "position": position})
    header = path.read_text().splitlines()[0].split(",")
    assert header[9:] == sensor_columns(robot, "tension") + ["pos_x", "pos_y", "pos_z"]
    chunks = list(iter_log(path, robot, chunk_rows=3))
    assert [sorted(c.sensors) for c in chunks] == [["position", "tension"]] * 2
    np.testing.assert_array_equal(np.concatenate([c.sensors["tension"] for c in chunks]), tension)
    np.testing.assert_array_equal(np.concatenate([c.sensors["position"] for c in chunks]),
                                  position)  # fmt: skip
    assert read_log(path, robot).sensors.keys() == {"tension", "position"}


def test_planar_sensor_columns_have_two_axes(tmp_path):
    planar = load_robot("planar_3cable")
    assert sensor_columns(planar, "acceleration") == ["acc_x", "acc_y"]
    assert sensor_columns(planar, "position") == ["pos_x", "pos_y"]
    path = small_log(tmp_path / "planar.csv", planar, {"acceleration": np.zeros((4, 2))})
    text = path.read_text().replace("acc_y", "acc_y,acc_z", 1)
    text = "\n".join([text.splitlines()[0]] + [line + ",0.0" for line in text.splitlines()[1:]])
    path.write_text(text + "\n")
    with pytest.raises(LogFileError, match=r"column 'acc_z' does not match the robot, which has "
                                           r"axes x, y"):  # fmt: skip
        list(iter_log(path, planar))


@pytest.mark.parametrize(
    "old, new, needle",
    [
        ("acc_z", "acc_q", r"column\(s\) acc_x, acc_y without acc_z: .* all of them or none"),
        ("tension_3", "extra", r"column\(s\) tension_1, tension_2, tension_4 without tension_3"),
        ("tension_4", "tension_5", r"column 'tension_5' does not match the robot, which has "
                                   r"cables 1..4"),
    ],
)  # fmt: skip
def test_partial_or_foreign_sensor_columns_are_refused(tmp_path, capsys, old, new, needle):
    robot = paper_robot()
    path = small_log(tmp_path / "log.csv", robot,
                     {"tension": np.ones((4, 4)), "acceleration": np.ones((4, 3))})  # fmt: skip
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0].replace(old, new)] + lines[1:]) + "\n")
    with pytest.raises(LogFileError, match=r"log\.csv: line 1: " + needle):
        list(iter_log(path, robot))
    out = tmp_path / "est.csv"
    argv = ["estimate", "--robot", "paper", "--log", str(path), "--out", str(out)]
    assert main(argv) == 2 and not out.exists()
    assert "line 1" in capsys.readouterr().err


def test_a_sample_without_noise_names_the_column_and_the_key(sim, tmp_path, capsys):
    robot, log, _ = sim
    # the paper's robot file has no [sensors]: the first load-cell sample is refused
    plain = robot_file(tmp_path / "plain.toml")
    out = tmp_path / "est.csv"
    argv = ["estimate", "--robot", str(plain), "--log", str(log), "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"{log}: line 2: column tension_1:" in err, err
    assert f"{plain} gives no noise for it (key sensors.tension_sd)" in err, err
    assert not out.exists()
    # noise for the load cells but not the tracker: refused at the first tracker sample
    partial = robot_file(tmp_path / "partial.toml", "tension_sd = 0.2\nacceleration_sd = 0.05")
    argv[2] = str(partial)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "column pos_x" in err and "sensors.position_sd" in err and not out.exists(), err


def test_an_empty_column_without_noise_is_no_column(tmp_path):
    robot = paper_robot()
    path = small_log(tmp_path / "log.csv", robot, {"acceleration": np.full((4, 3), np.nan)})
    (log,) = iter_log(path, robot, noise=SensorNoise(), robot_source="r.toml")
    assert np.isnan(log.sensors["acceleration"]).all()


# --- simulate ----------------------------------------------------------------------------------


def test_simulated_sensor_signals_obey_the_physics_and_the_observers_model():
    """The true signals of :func:`simulate`: Newton on the point mass (``m (pdd - g) =
    sum_i T_i (a_i - p) / ||a_i - p||``, the load cells' tensions against the accelerometer's
    specific force), the first row under its own torque, and equal to the Udwadia-Kalaba
    observer's measurement model ``h(x_k, tau_{k-1})`` at the true state (another
    formulation of the same dynamics)."""
    from jaxcdpr.measurements import sensor_measurement
    from jaxcdpr.motion import plan_motion
    from jaxcdpr.options import default_params, options_for
    from jaxcdpr.simulation import measure_sensors, simulate, tracker_rows

    robot, dt = paper_robot(), 1e-3
    # the motion of the `sim` fixture, as `jaxcdpr simulate` plans and runs it
    plan = plan_motion(robot, np.asarray(robot.home), np.array([0.9, 0.86, 0.96]), 0.4, dt,
                       hold=0.0, t_min=5.0)  # fmt: skip
    res = jax.jit(simulate, static_argnames=("dt",))(robot, plan, dt=dt)
    p, tension, force = (np.asarray(a) for a in (res.position, res.sensed_tensions,
                                                 res.specific_force))  # fmt: skip
    np.testing.assert_array_equal(p, np.asarray(res.q)[:, :3])
    towards = np.asarray(robot.exit_points)[None] - p[:, None]
    towards /= np.linalg.norm(towards, axis=-1, keepdims=True)
    newton = np.einsum("ki,kij->kj", tension, towards) / float(robot.mass)
    np.testing.assert_allclose(force, newton, rtol=0, atol=1e-11)  # achieved 7e-15 m/s^2
    np.testing.assert_array_equal(tension[0], np.asarray(res.tensions)[0])
    opts = options_for("EKF-UK", sensors=SENSORS)
    noise = SensorNoise((0.2,) * 4, (0.05,) * 3, (5e-4,) * 3)
    params = default_params(robot, opts, dt, sensor_noise=noise)
    x = np.concatenate([res.qd, res.q], axis=1)
    u = np.concatenate([res.tau[:1], res.tau[:-1]])
    h = jax.jit(jax.vmap(lambda x, u: sensor_measurement(robot, opts, params, x, u)))(x, u)
    reference = np.concatenate([tension, force, p], axis=1)
    np.testing.assert_allclose(h, reference, rtol=0, atol=1e-9)  # achieved 2e-13
    # measure_sensors: the tracker on its rows only, the others everywhere, seeded
    got = measure_sensors(jax.random.key(3), res, noise, dt, position_rate=100.0)
    again = measure_sensors(jax.random.key(3), res, noise, dt, position_rate=100.0)
    jax.tree.map(np.testing.assert_array_equal, got, again)
    rows = tracker_rows(len(p), dt, 100.0)
    assert np.isfinite(got["position"][rows]).all() and np.isnan(got["position"][~rows]).all()
    assert measure_sensors(jax.random.key(3), res, SensorNoise(), dt) == {}
    with pytest.raises(ValueError, match="rate_hz"):
        tracker_rows(10, dt, 1001.0)


def test_simulate_writes_the_sensor_columns_at_their_rates(sim):
    robot, log, truth = sim
    table, true = read_csv(log), read_csv(truth)
    t = table["t"]
    model = load_robot(robot)
    for name in ("tension", "acceleration"):  # every sample
        assert np.isfinite(columns(table, sensor_columns(model, name))).all()
    pos = columns(table, sensor_columns(model, "position"))
    rows = np.flatnonzero(np.isfinite(pos[:, 0]))
    np.testing.assert_array_equal(rows, np.arange(0, len(t), 10))  # 100 Hz in a 1 kHz log
    assert np.isfinite(pos[rows]).all() and np.isnan(np.delete(pos, rows, axis=0)).all()
    # the truth file keeps its columns (no sensor columns)
    assert not any(c.startswith(("acc_", "pos_")) for c in true)


def test_simulate_noise_has_the_robot_files_standard_deviations(sim):
    """Residuals against the truth file: the load cells at t_k read the tension under
    tau_{k-1}, within 3e-3 N of the truth's tension at t_{k-1} under the same torque; the
    specific force against the truth's velocity difference ``(v_k - v_{k-1}) / dt - g``
    (RK4 against the instantaneous model: within 6e-3 m/s^2); the tracker against the true
    position."""
    robot, log, truth = sim
    table, true = read_csv(log), read_csv(truth)
    model = load_robot(robot)
    dt = table["t"][1] - table["t"][0]
    tension = columns(table, sensor_columns(model, "tension"))[1:]
    tension_res = tension - columns(true, [f"tension_{i}" for i in range(1, 5)])[:-1]
    velocity = columns(true, ["vx", "vy", "vz"])
    specific = np.diff(velocity, axis=0) / dt - np.asarray(model.gravity)
    acc_res = columns(table, sensor_columns(model, "acceleration"))[1:] - specific
    pos_res = columns(table, sensor_columns(model, "position")) - columns(true, ["x", "y", "z"])
    pos_res = pos_res[np.isfinite(pos_res[:, 0])]
    # sample sd of N draws: relative standard error 1/sqrt(2N); tolerance about 3x that
    assert np.std(tension_res) == pytest.approx(0.2, rel=0.06)  # N = 1600: 0.2026 (1.3 %)
    assert np.std(acc_res) == pytest.approx(0.05, rel=0.07)  # N = 1200: 0.0505 (1 %)
    assert abs(np.mean(tension_res)) < 3 * 0.2 / np.sqrt(tension_res.size)
    for axis, sd in enumerate(NOISE["position_sd"]):  # N = 41 per axis: 11 % standard error
        assert np.std(pos_res[:, axis]) == pytest.approx(sd, rel=0.35)


def test_simulate_seed_and_position_rate(sim, tmp_path, capsys):
    robot, log, _ = sim
    other = tmp_path / "log.csv"
    argv = ["simulate", "--robot", str(robot), *MOTION, "--log", str(other), "--seed", "7",
            "--position-rate", "30"]  # fmt: skip
    assert main(argv) == 0
    assert "pos_x .. pos_z (position tracker, 30 Hz, noise seed 7)" in capsys.readouterr().out
    a, b = read_csv(log), read_csv(other)
    for name in ("theta_1", "tau_4"):  # the same run
        np.testing.assert_array_equal(a[name], b[name])
    assert not np.allclose(a["tension_1"], b["tension_1"])  # other noise
    rows = np.flatnonzero(np.isfinite(b["pos_x"]))
    assert rows[0] == 0 and len(rows) == 13 and set(np.diff(rows)) <= {33, 34}  # 0.4 s x 30 Hz
    bad = ["simulate", "--robot", str(robot), *MOTION, "--log", str(tmp_path / "no.csv"),
           "--position-rate", "2000"]  # fmt: skip
    assert main(bad) == 2 and not (tmp_path / "no.csv").exists()
    assert "--position-rate: expected at most one sample per row" in capsys.readouterr().err


# --- estimate ----------------------------------------------------------------------------------


def test_estimate_fuses_the_load_cells_and_says_so(estimated):
    est, summary, err = estimated["tension"]
    assert summary["sensors"] == ["tension"] and summary["rows"] == 401
    assert "fused: encoders 1, 2, 3, 4, load cells" in err, err
    assert not [w for w in summary["warnings"] if w["kind"] == "inconsistent"]
    # NIS over the 4 encoders and 4 load cells of every row, 8 degrees of freedom; without an
    # augmentation the load cells' default R includes the model's error (model_error_variance),
    # so their share is small: near the encoders' 4
    assert 2.0 < summary["mean_nis"] < 12.0  # achieved 3.94 (7.6 without the floor)
    assert np.isfinite(columns(read_csv(est), ["x", "vx", "tension_1"])).all()


def test_an_all_empty_sensor_column_equals_no_column(estimated):
    (a, sa, _), (b, sb, err) = estimated["tension"], estimated["empty_acc"]
    first, second = read_csv(a), read_csv(b)
    assert list(first) == list(second)  # the same columns
    for name in first:  # the same numbers: 4e-11 relative under the suite's XLA flags
        # (tests/conftest.py), bit-for-bit with XLA's defaults (its program is compiled apart)
        np.testing.assert_allclose(second[name], first[name], rtol=1e-9, atol=1e-12)
    assert sb["sensors"] == ["tension"] == sa["sensors"]
    assert "not fused (every cell empty): accelerometer (acc_x .. acc_z)" in err, err


@pytest.mark.slow  # CI time (~17 s; chunked sensors: tests/test_sensors.py)
def test_estimate_chunked_and_smoothed_with_every_sensor(sim, tmp_path):
    """The log's sensors pass chunk by chunk: filtering 400 rows in two chunks and smoothing
    them in two blocks equal the filter and the smoother over the whole run at once
    (:func:`jaxcdpr.smoothing.smoother_run`), to rounding."""
    from jaxcdpr.estimation import estimate_log, locate_start, log_sensors
    from jaxcdpr.filtering import filter_init
    from jaxcdpr.log_smoothing import smooth_log
    from jaxcdpr.log_writers import EstimateWriter
    from jaxcdpr.measurements import SensorReadings
    from jaxcdpr.model import rest_state
    from jaxcdpr.options import default_params, options_for
    from jaxcdpr.smoothing import smoother_run

    robot_path, log_path, _ = sim
    robot, noise = load_robot(robot_path), load_sensor_noise(robot_path)
    whole = read_log(log_path, robot)
    assert log_sensors(whole, noise) == SENSORS
    opts = options_for("EKF-P", encoders=whole.encoders, sensors=SENSORS)
    params = default_params(robot, opts, whole.dt, sensor_noise=noise)

    def rows(a, b):
        return whole._replace(t=whole.t[a:b], thetas=whole.thetas[a:b], taus=whole.taus[a:b],
                              first_line=2 + a,
                              sensors={s: v[a:b] for s, v in whole.sensors.items()})  # fmt: skip

    chunks = [rows(0, 200), rows(200, 400)]
    out = {}
    for name in ("filtered", "smoothed"):
        out[name] = tmp_path / f"{name}.csv"
        with EstimateWriter(out[name], robot, extra=("nis",)) as writer:
            if name == "filtered":
                report = estimate_log(robot, chunks, opts=opts, params=params, writer=writer)
            else:
                report = smooth_log(robot, chunks, opts=opts, params=params, writer=writer,
                                    block_rows=200)  # fmt: skip
            writer.commit()
        assert report.sensors == SENSORS and report.rows == 400
    cut = rows(0, 400)
    state = filter_init(robot, opts, params, rest_state(robot, locate_start(robot, cut)))
    readings = SensorReadings(**{s: cut.sensors[s] for s in SENSORS})
    ref = jax.jit(smoother_run, static_argnames="opts")(robot, opts, params, state, cut.thetas,
                                                        cut.taus, sensors=readings)  # fmt: skip
    for name, means in (("filtered", ref.filtered.means), ("smoothed", ref.means)):
        got, means = read_csv(out[name]), np.asarray(means)
        # achieved: equal to the last digit (the same programs on the same rows)
        np.testing.assert_allclose(columns(got, ["x", "y", "z"]), means[:, 7:10], rtol=0,
                                   atol=1e-12)  # fmt: skip
        np.testing.assert_allclose(columns(got, ["vx", "vy", "vz"]), means[:, :3], rtol=0,
                                   atol=1e-10)  # fmt: skip
