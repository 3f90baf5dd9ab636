"""Identifying the robot from a log: known friction and mass recovered from simulated logs,
exact gradients, refusal of what a log does not inform, the robot file writer, the CLI."""

import dataclasses
import json
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr as cd
import jaxcdpr.identification as identify_module
from jaxcdpr.cli import main
from jaxcdpr.identification import IDENTIFIABLE, RIGID_ONLY, parameter_names
from jaxcdpr.log_writers import write_log
from jaxcdpr.options import ObserverOptions, default_params
from jaxcdpr.robot import make_robot, paper_robot
from jaxcdpr.robot_files import SensorNoise, load_robot, load_sensor_noise
from jaxcdpr.robot_writer import robot_to_toml, save_robot

DT = 2e-3
LEG = 0.5  # s per leg: 3 legs, 751 rows
#: Out along x and up, across along y and down, back: every cable both pays out and reels
#: in, so each winch's friction shows (a single straight line leaves the combination along
#: the cables' internal force, which cancels on the end-effector, nearly unseen).
OFFSETS = ((0.0, 0.0, 0.0), (0.15, 0.0, 0.1), (0.15, 0.15, 0.0), (0.0, 0.0, 0.0))
COULOMB, VISCOUS = 0.12, 0.01  # N m, N m s/rad: ~15 % of the ~0.8 N m holding torques
WHAT = ("friction", "mass", "inertia")  # one compiled program for every log below


def legs(robot, offsets, dt=DT, leg=LEG):
    """Rest-to-rest legs through ``PAPER_START + offsets``, concatenated into one plan."""
    points = [np.asarray(cd.PAPER_START) + np.asarray(o) for o in offsets]
    plans = [cd.plan_motion(robot, a, b, leg, dt) for a, b in zip(points, points[1:], strict=False)]
    plan = jax.tree.map(lambda *xs: jnp.concatenate([xs[0]] + [x[1:] for x in xs[1:]]), *plans)
    t = jnp.arange(plan.tau.shape[0]) * dt
    return plan._replace(trajectory=plan.trajectory._replace(t=t))


@pytest.fixture(scope="module")
def logs():
    """Three logs of the paper robot (same shape): ``"friction"`` (friction and a 5 % heavier
    end-effector than the file says), ``"clean"`` (the file's robot), ``"rest"`` (friction,
    held at rest)."""
    robot = paper_robot()
    friction = {"friction_coulomb": jnp.full(4, COULOMB), "friction_viscous": jnp.full(4, VISCOUS)}
    true = dataclasses.replace(robot, mass=1.05 * robot.mass, **friction)
    sim = jax.jit(cd.simulate, static_argnames=("dt",))
    plan = legs(robot, OFFSETS)
    rest = legs(robot, [OFFSETS[0]] * 4)
    return (
        robot,
        true,
        {
            "friction": sim(true, legs(true, OFFSETS), dt=DT),
            "clean": sim(robot, plan, dt=DT),
            "rest": sim(dataclasses.replace(true, mass=robot.mass), rest, dt=DT),
        },
    )


class _Identified(dict):
    """``identify`` of each log, on first use (the default tests need the friction log's)."""

    def __init__(self, robot, runs):
        super().__init__()
        self.robot, self.runs = robot, runs

    def __missing__(self, name):
        run = self.runs[name]
        self[name] = cd.identify(self.robot, run.theta_measured, run.tau, DT, what=WHAT)
        return self[name]


@pytest.fixture(scope="module")
def identified(logs):
    robot, _, runs = logs
    return _Identified(robot, runs)


def test_recovers_friction_and_a_mass_error(logs, identified):
    _, true, _ = logs
    res = identified["friction"]
    p = res.parameters
    assert list(p) == list(parameter_names(true, WHAT))
    coulomb = np.array([p[f"friction_coulomb_{i}"].after for i in range(1, 5)])
    viscous = np.array([p[f"friction_viscous_{i}"].after for i in range(1, 5)])
    # Achieved: Coulomb within 0.0090 N m of 0.12 (7.5 %), viscous within 0.0012 of 0.01,
    # the mass 3.163 kg for 3.15 (0.4 %), from a file that says no friction and 3 kg.
    assert np.max(np.abs(coulomb - COULOMB)) < 0.02
    assert np.max(np.abs(viscous - VISCOUS)) < 0.0025
    assert abs(p["mass"].after - float(true.mass)) < 0.03
    # The curvature's sd is about right: every error within 1.6 sd here.
    truth = dict.fromkeys([k for k in p if "coulomb" in k], COULOMB)
    truth |= dict.fromkeys([k for k in p if "viscous" in k], VISCOUS)
    truth["mass"] = float(true.mass)
    z = [abs(p[k].after - v) / p[k].sd for k, v in truth.items()]
    assert max(z) < 3.2, z
    # The held-out tail is explained far better (NLL per row 7.1 -> -17.4).
    assert res.after["validation"]["nll"] < res.before["validation"]["nll"] - 20.0
    assert res.after["train"]["nll"] < res.before["train"]["nll"]
    assert res.robot.friction_coulomb.shape == (4,) and res.loss == "nll"


@pytest.mark.slow  # CI time (~15 s: a second identification); run with --slow
def test_a_log_without_friction_identifies_friction_near_zero(logs, identified):
    robot, _, _ = logs
    p = identified["clean"].parameters
    coulomb = [p[f"friction_coulomb_{i}"].after for i in range(1, 5)]
    viscous = [p[f"friction_viscous_{i}"].after for i in range(1, 5)]
    # Achieved: Coulomb below 2.1e-9 N m, viscous below 4.3e-4 N m s/rad (4 % of the
    # friction log's), mass 3.0020 kg.
    assert max(coulomb) < 1e-4 and min(coulomb) >= 0.0
    assert max(viscous) < 1e-3 and min(viscous) >= 0.0
    assert abs(p["mass"].after - float(robot.mass)) < 0.005


@pytest.mark.slow  # CI time (~15 s: a third identification); run with --slow
def test_refuses_to_move_what_the_log_does_not_inform(logs, identified):
    robot, _, _ = logs
    res = identified["rest"]
    p = res.parameters
    # At rest nothing accelerates: the winch inertias are not informed (curvature H s^2 = 0.06
    # against MIN_CURVATURE 4), and kept; the weight is (the holding torques carry it).
    for i in range(1, 5):
        entry = p[f"motor_inertia_{i}"]
        assert not entry.informed and entry.after == entry.before and np.isnan(entry.sd)
    assert np.array_equal(res.robot.motor_inertia, robot.motor_inertia)
    assert p["mass"].informed and abs(p["mass"].after - float(robot.mass)) < 1e-4  # 1.1e-6
    payload = json.loads(json.dumps(res.as_json()))
    assert payload["parameters"]["motor_inertia_1"]["sd"] is None
    assert payload["parameters"]["motor_inertia_1"]["note"] == "not informed by this log"
    assert payload["parameters"]["mass"]["informed"] is True


@pytest.mark.parametrize("loss", [pytest.param("nll", marks=pytest.mark.slow), "rms"])  # CI time
def test_loss_gradient_matches_central_differences(logs, loss):
    robot, true, runs = logs
    run = jax.tree.map(lambda x: x[:120], runs["friction"])
    what = ("friction", "mass", "radius")
    opts = ObserverOptions(encoders=(0, 1, 2, 3))
    params = default_params(robot, opts, DT)
    spec = identify_module.FitSpec(what, loss, opts, True)
    units = jnp.asarray(cd.tuning.loss_scales(robot, DT))
    data = identify_module.FitData(run.theta_measured, run.tau, run.theta_measured[0],
                                 run.q[0, :3], run.q[:, :3], run.qd[:, :3], units)  # fmt: skip
    z = identify_module.parameter_values(true, what)
    total = jax.jit(lambda z: identify_module.total_loss(z, spec, robot, params, data))
    grad = np.asarray(jax.grad(total)(z))
    steps = np.concatenate([np.full(4, 1e-5), np.full(4, 1e-6), [1e-5], np.full(4, 1e-8)])
    fd = [(total(z.at[i].add(h)) - total(z.at[i].add(-h))) / (2 * h) for i, h in enumerate(steps)]
    # Achieved: relative errors below 1.6e-7 (NLL) and 4.1e-6 (error loss; radii, h = 1e-8 m).
    np.testing.assert_allclose(grad, np.asarray(fd), rtol=1e-5, atol=1e-6 * np.max(np.abs(grad)))
    assert np.all(np.isfinite(grad))


@pytest.mark.slow  # float32 of the encoder-only filter runs in the default suite
def test_float32_hessian_through_the_filter_is_finite():
    # jax.hessian (forward over reverse) of a filter run inside lax.scan once met the raw
    # cofactor inverse of the innovation covariance (det ~1e-20: 1 / det^2 overflows float32):
    # NaN. The library must still run in float32.
    script = textwrap.dedent("""
        import dataclasses
        import jax, jax.numpy as jnp
        import jaxcdpr as cd
        robot = cd.paper_robot()
        opts = cd.ObserverOptions()
        params = cd.default_params(robot, opts, 2e-3)
        thetas, taus = jnp.full((3, 4), 1e-3), jnp.full((3, 4), -0.8)
        def nll(z):
            model = dataclasses.replace(robot, friction_viscous=z)
            run = cd.filtering.run_from_rest(model, opts, params, jnp.asarray(cd.PAPER_START),
                                             thetas, taus)
            return -jnp.sum(run.log_likelihood)
        h = jax.hessian(nll)(jnp.full(4, 0.01))
        assert not jax.config.jax_enable_x64 and h.dtype == jnp.float32
        assert bool(jnp.all(jnp.isfinite(h))), h
        print("ok")
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr


def test_parameter_names_and_bad_arguments(logs):
    robot, _, runs = logs
    names = parameter_names(robot, ["exit-points", "radius", "mass"])
    assert names[:5] == ("mass", "winch_radius_1", "winch_radius_2", "winch_radius_3",
                         "winch_radius_4")  # fmt: skip
    assert names[5:8] == ("exit_point_1_x", "exit_point_1_y", "exit_point_1_z")
    point_mass = [w for w in IDENTIFIABLE if w not in RIGID_ONLY]  # the rest: rigid platforms
    assert len(parameter_names(robot, point_mass)) == 8 + 1 + 4 + 4 + 12
    run = runs["clean"]
    with pytest.raises(ValueError, match="what: expected entries"):
        cd.identify(robot, run.theta_measured, run.tau, DT, what=("friction", "payload"))
    for bad in (0.0, 1.0, -0.2):
        with pytest.raises(ValueError, match="validation"):
            cd.identify(robot, run.theta_measured, run.tau, DT, validation=bad)


def _leaves_equal(a, b):
    return a.name == b.name and all(
        np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


def test_robot_file_round_trip(tmp_path):
    odd = make_robot(
        [(0.0, 0.0), (2.0, 0.1), (1.0, 1.7)],
        winch_radius=[0.03, 0.031, 1 / 3],
        motor_inertia=[1e-4, 0.0, 2.5e-4],
        mass=1.2345678901234567,
        home=(1.0, 0.5),
        l0=[1.1, float("nan"), 1.3],
        encoder_ppr=[1000, 1001, 77],
        encoder_mult=[4, 1, 2],
        friction_coulomb=[0.1, 0.0, 1e-17],
        friction_viscous=[0.0, 0.02, 3e-3],
        friction_speed=[0.1, 0.2, 0.05],
        name='odd "robot" \\ é',
    )
    robots = [load_robot(name) for name in ("paper", "planar_3cable", "spatial_8cable")]
    for robot in [*robots, odd]:
        path = tmp_path / "r.toml"
        save_robot(robot, path, comment="a comment\nof two lines")
        back = load_robot(path)
        assert _leaves_equal(robot, back), robot.name  # every leaf to the last bit
        assert path.read_text().startswith("# a comment\n# of two lines\n")
    # The [sensors] table, which the robot does not hold, is written when given.
    noise = SensorNoise(tension_sd=(0.1, 0.2, 0.3), position_sd=(1e-3, 2e-3))
    save_robot(odd, tmp_path / "s.toml", sensors=noise)
    assert load_sensor_noise(tmp_path / "s.toml") == noise
    assert _leaves_equal(load_robot(tmp_path / "s.toml"), odd)
    with pytest.raises(ValueError, match="external_force"):
        robot_to_toml(cd.robot.scale_masses(paper_robot(), 1.1, 1.0))


def test_cli_writes_a_robot_file_and_the_spec_json(tmp_path, logs, identified):
    robot, _, runs = logs
    run = runs["friction"]
    log = tmp_path / "log.csv"
    write_log(log, robot, np.asarray(run.t), np.asarray(run.theta_measured),
              np.asarray(run.tau))  # fmt: skip
    out, report = tmp_path / "out" / "robot.toml", tmp_path / "id.json"
    args = ["identify", "--robot", "paper", "--log", str(log), "--what", "friction,mass,inertia",
            "--save", str(out), "--json", str(report), "-q"]  # fmt: skip
    assert main(args) == 0
    written = load_robot(out)  # a valid robot file: the identified robot, bit for bit
    assert _leaves_equal(written, identified["friction"].robot)
    payload = json.loads(report.read_text())
    assert set(payload) >= {"parameters", "before", "after", "seconds"}
    assert list(payload["parameters"]) == list(parameter_names(robot, WHAT))
    for entry in payload["parameters"].values():
        assert set(entry) >= {"before", "after", "sd"}
    for when in ("before", "after"):
        assert set(payload[when]) == {"train", "validation"}
        assert set(payload[when]["train"]) == {"nll"}
    mass = payload["parameters"]["mass"]
    assert mass["after"] == pytest.approx(identified["friction"].parameters["mass"].after)


@pytest.mark.parametrize(
    "change, needle",
    [
        (["--what", "friction,payload"], "--what"),
        (["--validation", "1.5"], "--validation"),
        (["--log", "missing.csv"], "missing.csv"),
        (["--robot", "missing.toml"], "missing.toml"),
    ],
)
def test_cli_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, logs, change, needle):
    robot, _, runs = logs
    run = runs["clean"]
    log = tmp_path / "log.csv"
    write_log(log, robot, np.asarray(run.t)[:50], np.asarray(run.theta_measured)[:50],
              np.asarray(run.tau)[:50])  # fmt: skip
    out, report = tmp_path / "robot.toml", tmp_path / "id.json"
    args = {"--robot": "paper", "--log": str(log), "--save": str(out), "--json": str(report)}
    for key, value in zip(change[::2], change[1::2], strict=True):
        args[key] = str(tmp_path / value) if value.startswith("missing") else value
    assert main(["identify", *[x for kv in args.items() for x in kv]]) == 2
    err = capsys.readouterr().err
    assert needle in err, err
    assert not out.exists() and not report.exists()


def test_quantization_reaches_the_observer(logs, capsys):
    robot, _, runs = logs
    run = runs["clean"]
    with pytest.raises(ValueError, match="quantization"):  # ObserverOptions' own check
        cd.identify(robot, run.theta_measured, run.tau, DT, quantization="coarse")
    args = ["identify", "--robot", "paper", "--log", "x.csv", "--save", "r.toml"]
    with pytest.raises(SystemExit) as exit_:
        main([*args, "--quantization", "coarse"])
    assert exit_.value.code == 2 and "--quantization" in capsys.readouterr().err


@pytest.mark.slow  # CI time (~10 s: two more compiled identifications); run with --slow
def test_dwell_quantization_changes_the_likelihood(logs):
    robot, _, runs = logs
    run = runs["clean"]
    kwargs = dict(what=("mass",), steps=0)
    white = cd.identify(robot, run.theta_measured, run.tau, DT, quantization="white", **kwargs)
    dwell = cd.identify(robot, run.theta_measured, run.tau, DT, quantization="dwell", **kwargs)
    nll = [r.before["train"]["nll"] for r in (white, dwell)]
    # the two noise models of the same readings differ (achieved: -17.40 white, -15.70 dwell
    # per train row, 9.8 % apart)
    assert abs(nll[0] - nll[1]) > 0.05 * abs(nll[0]), nll
