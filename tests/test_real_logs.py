"""Real robots and real logs (issue 27): tension limits from the robot file, logs with jittered
and dropped rows stepped by their actual intervals, warnings with a hint of what to do."""

import contextlib
import dataclasses
import io
import itertools
import json
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcdpr as cd
from jaxcdpr.cli import main
from jaxcdpr.encoders import encoder_quantize
from jaxcdpr.estimation import estimate_log, extra_columns
from jaxcdpr.formulations.projection import projection_minimal_accel
from jaxcdpr.kinematics import inverse_kinematics, unit_vectors
from jaxcdpr.log_writers import EstimateWriter, write_log
from jaxcdpr.logs import MAX_STEP_FACTOR, LogFileError, iter_log
from jaxcdpr.motion import plan_motion, tension_limits
from jaxcdpr.options import options_for
from jaxcdpr.robot_files import load_robot
from jaxcdpr.robot_writer import robot_to_toml
from jaxcdpr.simulation import measure_sensors
from jaxcdpr.sweeps import perturb_geometry

SHIPPED = Path(cd.__file__).parent / "robots"


def heavy_robot_text(extra: str = "") -> str:
    """The shipped 8-cable cube with a 25 kg end-effector, its frame moved so that the motion
    of issue 27 (from (0.1, -0.2, 0.9) to (0.5, 0.3, 1.3)) lies inside it."""
    text = (SHIPPED / "spatial_8cable.toml").read_text()
    text = re.sub(r"^mass = 2\.0", "mass = 25.0", text, flags=re.M)
    text = text.replace("home = [1.0, 1.0, 1.0]", "home = [0.0, 0.0, 1.0]")

    def shift(m):
        x, y, z = (float(v) for v in m.group(1).split(","))
        return f"exit_point = [{x - 1}, {y - 1}, {z}]"

    text = re.sub(r"exit_point = \[([^\]]*)\]", shift, text)
    return text.replace("[[cables]]", extra + "\n[[cables]]", 1)


ISSUE_MOTION = ((0.1, -0.2, 0.9), (0.5, 0.3, 1.3))


# -- tension limits ------------------------------------------------------------------------


def test_heavy_robot_plans_with_limits_from_its_file(tmp_path):
    """The 25 kg 8-cable robot of issue 27: the motion (2.5 s; a coarser dt keeps the test
    cheap) that the old constants [5, 200] N refused (``test_t_min_t_max_flags_...``) plans
    with the limits its file gives, and the defaults derived from its weight."""
    path = tmp_path / "heavy.toml"
    path.write_text(heavy_robot_text("tension_min = 10.0\ntension_max = 3000.0\n"))
    robot = load_robot(path)
    limits = tension_limits(robot)
    assert (limits.low, limits.high) == (10.0, 3000.0)
    assert "robot file's tension_min" in limits.low_origin
    plan = plan_motion(robot, *ISSUE_MOTION, 2.5, 0.01)
    tensions = np.asarray(plan.tensions)
    assert tensions.min() >= 10.0 - 1e-6 and tensions.max() <= 3000.0 + 1e-6
    # independent check (Newton): the planned tensions supply the wrench m (g - pdd)
    traj = plan.trajectory
    u = jax.vmap(lambda p: unit_vectors(robot, p))(traj.p)  # (T, n, d)
    wrench = np.einsum("tn,tnd->td", tensions, np.asarray(u))
    expected = float(robot.mass) * (np.asarray(robot.gravity) - np.asarray(traj.pdd))
    # achieved 6e-12 N on forces up to 254 N (2e-14 relative)
    np.testing.assert_allclose(wrench, expected, rtol=0, atol=1e-12 * np.abs(expected).max())
    # without the keys: the defaults derived from the weight (m g = 245 N, 8 cables)
    path.write_text(heavy_robot_text())
    limits = tension_limits(load_robot(path))
    weight = 25.0 * 9.81
    np.testing.assert_allclose([limits.low, limits.high], [0.5 * weight / 8, 10 * weight],
                               rtol=1e-12)  # fmt: skip
    assert "derived from the weight" in limits.high_origin


@pytest.mark.slow
def test_heavy_robot_plans_the_issues_motion_with_default_limits(tmp_path):
    """``jaxcdpr sweep --robot R.toml --from 0.1 -0.2 0.9 --to 0.5 0.3 1.3 --duration 2.5
    --dt 0.002`` of issue 27, planned with the defaults from the weight (no keys)."""
    robot = load_robot(_write(tmp_path / "heavy.toml", heavy_robot_text()))
    plan = plan_motion(robot, *ISSUE_MOTION, 2.5, 0.002)
    limits = tension_limits(robot)
    tensions = np.asarray(plan.tensions)
    # achieved: 399 .. 2009 N within [15.3, 2452] N
    assert limits.low <= tensions.min() and tensions.max() <= limits.high


def test_the_paper_robot_keeps_its_limits_and_files_keep_the_keys(tmp_path):
    paper = cd.paper_robot()
    shipped = load_robot("paper")
    for robot in (paper, shipped):
        assert (robot.tension_min, robot.tension_max) == (5.0, 200.0)
        limits = tension_limits(robot)
        assert (limits.low, limits.high) == (5.0, 200.0)
    robot = load_robot(_write(tmp_path / "r.toml", heavy_robot_text("tension_min = 12.5\n")))
    again = load_robot(_write(tmp_path / "again.toml", robot_to_toml(robot)))
    assert (again.tension_min, again.tension_max) == (12.5, None)
    cd.save_robot(paper, tmp_path / "paper.toml")
    assert load_robot(tmp_path / "paper.toml").tension_max == 200.0


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.mark.parametrize("extra, key", [
    ("tension_min = -1.0\n", "tension_min"),
    ("tension_max = nan\n", "tension_max"),
    ("tension_min = 50.0\ntension_max = 20.0\n", "tension_max"),
    ("tension_max = \"a lot\"\n", "tension_max"),
])  # fmt: skip
def test_bad_tension_keys_exit_2_naming_the_key(tmp_path, capsys, extra, key):
    robot = _write(tmp_path / "r.toml", heavy_robot_text(extra))
    log = tmp_path / "log.csv"
    assert main(["simulate", "--robot", str(robot), "--to", "0.1", "0", "1", "--log",
                 str(log)]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert f"{robot}: {key}: expected" in err, err
    assert not log.exists()


@pytest.mark.parametrize("command", ["sweep", pytest.param("simulate", marks=pytest.mark.slow)])
def test_t_min_t_max_flags_override_the_robot_file(tmp_path, capsys, command):
    robot = _write(tmp_path / "heavy.toml", heavy_robot_text("tension_max = 3000.0\n"))
    start, end = ISSUE_MOTION
    motion = ["--from", *map(str, start)] if command == "sweep" else []
    out = ["--log", str(tmp_path / "log.csv")] if command == "simulate" else ["--draws", "1"]
    argv = [command, "--robot", str(robot), *motion, "--to", *map(str, end), "--duration",
            "2.5", "--dt", "0.01", "--t-min", "5", "--t-max", "200", *out]  # fmt: skip
    assert main(argv) == 2  # the motion of issue 27 under the old constants [5, 200] N
    err = capsys.readouterr().err
    assert "outside [5, 200] N (T_min from --t-min, T_max from --t-max" in err, err
    assert "tension_min / tension_max in the robot file or --t-min / --t-max" in err, err
    # a flag against the file's other limit: exit 2 before anything runs
    argv[argv.index("--t-max") : argv.index("--t-max") + 2] = []
    argv[argv.index("--t-min") + 1] = "4000"
    assert main(argv) == 2
    assert "T_min = 4000 N (--t-min) and T_max = 3000 N (the robot file's" in (
        capsys.readouterr().err
    )


# -- logs as real controllers write them ------------------------------------------------------


@jax.jit
def simulate_on_clock(robot, taus, t, s0):
    """The "real system" (projection model, RK4 with 10 substeps) when torque ``tau_k`` is held
    from ``t_k`` to ``t_{k+1}`` (the last row: its previous step): states ``[pd; p]`` at each
    ``t_k`` and the quantized encoder angles there."""
    d = robot.d

    def field(s, tau):
        return jnp.concatenate([projection_minimal_accel(robot, s[d:], s[:d], tau), s[:d]])

    def body(s, inputs):
        tau, h = inputs
        hs = h / 10

        def one(_, x):
            k1 = field(x, tau)
            k2 = field(x + 0.5 * hs * k1, tau)
            k3 = field(x + 0.5 * hs * k2, tau)
            k4 = field(x + hs * k3, tau)
            return x + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

        return jax.lax.fori_loop(0, 10, one, s), s

    _, states = jax.lax.scan(body, s0, (taus, jnp.diff(t, append=2 * t[-1] - t[-2])))
    thetas = jax.vmap(lambda p: encoder_quantize(robot, inverse_kinematics(robot, p)))(
        states[:, d:]
    )
    return states, thetas


def estimate_rms(robot, folder, name, t, thetas, taus, truth, chunk_rows=600):
    """``estimate_log`` (EKF-P, defaults) of a log written to CSV and read back in chunks of
    ``chunk_rows``: position and velocity RMS norms (m, m/s) against ``truth`` ``[pd; p]``."""
    log, out = folder / f"{name}.csv", folder / f"{name}_est.csv"
    write_log(log, robot, t, np.asarray(thetas), np.asarray(taus))
    chunks = iter_log(log, robot, chunk_rows=chunk_rows)
    first = next(chunks)
    opts = options_for("EKF-P", encoders=tuple(first.encoders))
    with EstimateWriter(out, robot, extra=extra_columns(robot)) as writer:
        estimate_log(robot, itertools.chain([first], chunks), opts=opts, writer=writer)
        writer.commit()
    est = np.genfromtxt(out, delimiter=",", names=True)
    p = np.column_stack([est[c] for c in ("x", "y", "z")])
    v = np.column_stack([est[c] for c in ("vx", "vy", "vz")])
    truth = np.asarray(truth)
    rms = [np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))) for a, b in
           ((p, truth[:, 3:]), (v, truth[:, :3]))]  # fmt: skip
    return np.asarray(rms)


def test_jittered_and_dropped_rows_are_estimated_like_exact_timestamps(paper_run, tmp_path):
    """A logger stamping a 1 kHz loop with +-5 % jitter of each 1 ms step (the physics on the
    exact clock, the stamps perturbed: the same log with and without exact timestamps, so the
    comparison has no other difference), and the same log with one row dropped (1 s of the
    paper run; every estimate one compiled program, chunks of 500 rows)."""
    robot, _, result, dt = paper_run
    rows = 1000
    states = np.concatenate([result.qd[:, :3], result.q[:, :3]], axis=1)
    thetas, taus = np.asarray(result.theta_measured), np.asarray(result.tau)
    t = np.asarray(result.t)

    def rms(name, keep, stamps=None):
        stamps = t[keep] if stamps is None else stamps
        return estimate_rms(robot, tmp_path, name, stamps, thetas[keep], taus[keep],
                            states[keep], chunk_rows=500)  # fmt: skip

    first = np.arange(rows)
    exact = rms("exact", first)
    rng = np.random.default_rng(0)
    stamps = t[first] + rng.uniform(-0.025, 0.025, rows) * dt  # steps within 1 ms +- 5 %
    steps = np.diff(stamps)
    assert steps.min() < 0.96 * dt and steps.max() > 1.04 * dt
    # achieved: position RMS +0.1 %, velocity +0.03 % (2 s: 0.1143 -> 0.1144 mm, 3.534 ->
    # 3.535 mm/s)
    np.testing.assert_allclose(rms("jittered", first, stamps), exact, rtol=0.02)
    # its torque is lost too: the model holds the one before for 2 ms
    dropped = rms("dropped", np.delete(np.arange(rows + 1), 700))
    # achieved: position +0.2 %, velocity +3.4 % (the lost torque is a model error)
    assert dropped[0] < 1.02 * exact[0] and dropped[1] < 1.05 * exact[1], (exact, dropped)


@pytest.mark.slow
def test_a_jittered_clock_is_followed_by_its_intervals(paper_run, tmp_path):
    """The loop itself irregular (steps 1 ms +- 5 %, the torque held over each): the truth
    integrated on that clock. With fine encoders (16384 counts/rev, so the quantization does
    not hide the dynamics) stepping by the intervals keeps the estimate near the exact-clock
    one, and ignoring them (the log's t on the nominal grid) is 3x worse in position."""
    robot, _, result, dt = paper_run
    t = np.arange(len(result.t)) * dt
    s0 = jnp.concatenate([result.qd[0, :3], result.q[0, :3]])
    states, thetas = simulate_on_clock(robot, result.tau, jnp.asarray(t), s0)
    # the test's real system on the exact clock is jaxcdpr.simulation's (achieved 1e-15 m and
    # identical counts: the same physics, integrated independently)
    np.testing.assert_allclose(states[:, 3:], result.q[:, :3], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(thetas, result.theta_measured)
    fine = dataclasses.replace(robot, counts_per_rev=jnp.full((robot.n,), 16384.0))
    states, thetas = simulate_on_clock(fine, result.tau, jnp.asarray(t), s0)
    exact = estimate_rms(fine, tmp_path, "exact", t, thetas, result.tau, states)
    rng = np.random.default_rng(0)
    clock = np.concatenate([[0.0], np.cumsum(1e-3 * (1 + rng.uniform(-0.05, 0.05, len(t) - 1)))])
    states, thetas = simulate_on_clock(fine, result.tau, jnp.asarray(clock), s0)
    followed = estimate_rms(fine, tmp_path, "followed", clock, thetas, result.tau, states)
    ignored = estimate_rms(fine, tmp_path, "ignored", t, thetas, result.tau, states)
    # achieved: position 7.66 / 7.97 / 23.1 um, velocity 0.448 / 0.463 / 2.21 mm/s (exact,
    # followed, ignored): followed within 4 % of the exact clock (a different trajectory
    # quantized differently), ignored 3x and 5x worse
    np.testing.assert_allclose(followed, exact, rtol=0.08)
    assert np.all(ignored > 2.5 * followed), (exact, followed, ignored)


def test_time_going_backwards_or_jumping_is_refused_naming_the_line(tmp_path):
    robot = cd.paper_robot()
    t = np.arange(12) * 1e-3
    thetas, taus = np.zeros((12, 4)), np.full((12, 4), -0.6)

    def lines(times):
        path = tmp_path / "log.csv"
        write_log(path, robot, times, thetas, taus)
        return list(iter_log(path, robot, chunk_rows=4))

    chunks = lines(t + np.r_[0, 0, 0, 0, 0.4, np.zeros(7)] * 1e-3)  # one late stamp: accepted
    whole = np.concatenate([c.t for c in chunks])
    # the intervals across chunk boundaries are the log's own (each chunk knows the next t)
    np.testing.assert_allclose(np.concatenate([c.intervals() for c in chunks])[:-1],
                               np.diff(whole), rtol=0, atol=1e-15)  # fmt: skip
    gap = t.copy()
    gap[5:] += (MAX_STEP_FACTOR + 0.5) * 1e-3  # a step of 6.5 median steps, at a chunk's end
    with pytest.raises(LogFileError, match=r"line 7: column t: a step of 0.0065 s .* more "
                       r"than 5 times the log's median step of 0.001 s"):  # fmt: skip
        lines(gap)
    back = t.copy()
    back[9] = back[8] - 1e-4
    with pytest.raises(LogFileError, match=r"line 11: column t: expected increasing times, got "
                       r".* \(time goes backwards\)"):  # fmt: skip
        lines(back)


def _contract_case(paper_run, T=20):
    robot, _, result, dt = paper_run
    opts = cd.ObserverOptions()
    params = cd.default_params(robot, opts, dt)
    state0 = cd.filter_init(robot, opts, params, cd.rest_state(robot, jnp.asarray(cd.PAPER_START)))
    thetas, taus = result.theta_measured[:T], result.tau[:T]
    dts = dt * (1 + 0.05 * jnp.sin(jnp.arange(T)))
    return robot, opts, params, state0, thetas, taus, dts, dt


_RUN = jax.jit(cd.filter_run, static_argnums=1)


def test_intervals_keep_the_library_contract(paper_run):
    """SPEC section 5 with per-row intervals: ``filter_step`` sample by sample equals
    ``filter_run`` (the same step), and ``vmap`` over a batch of interval sequences runs each
    one (the gradient: the next test, ``--slow``)."""
    robot, opts, params, state0, thetas, taus, dts, dt = _contract_case(paper_run)
    T, run = len(dts), _RUN
    _, whole = run(robot, opts, params, state0, thetas, taus, dts=dts)
    state, means = state0, []
    step = jax.jit(cd.filter_step, static_argnums=1)
    for k in range(T):
        state, est = step(robot, opts, params, state, thetas[k], taus[k], dt=dts[k])
        means.append(est.mean)
    # achieved 9e-19 (two compiled programs, so to rounding)
    np.testing.assert_allclose(np.stack(means), whole.means, rtol=1e-12, atol=1e-15)

    batch = jnp.stack([jnp.full((T,), dt), dts])
    batched = jax.vmap(lambda d: run(robot, opts, params, state0, thetas, taus, dts=d)[1].means)(
        batch
    )
    uniform = run(robot, opts, params, state0, thetas, taus, dts=batch[0])[1]
    # a batch of interval sequences runs each one (achieved 7e-16: a batched program)
    np.testing.assert_allclose(batched[1], whole.means, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(batched[0], uniform.means, rtol=1e-12, atol=1e-15)
    assert np.abs(np.asarray(batched[1] - batched[0])).max() > 1e-6  # the intervals matter


@pytest.mark.slow
def test_gradients_through_intervals_match_central_differences(paper_run):
    """SPEC section 5: ``jax.grad`` of a loss of ``filter_run`` with intervals, with respect
    to ``params``, is finite and matches central differences."""
    robot, opts, params, state0, thetas, taus, dts, dt = _contract_case(paper_run)
    run = _RUN

    def loss(scale):  # through the compiled run: the differences reuse its program
        p = dataclasses.replace(params, Q=params.Q * scale)
        return jnp.sum(run(robot, opts, p, state0, thetas, taus, dts=dts)[1].log_likelihood)

    g = jax.grad(loss)(1.0)
    h = 1e-4
    fd = (loss(1.0 + h) - loss(1.0 - h)) / (2 * h)
    assert np.isfinite(g)
    # achieved 3e-8 relative (central differences' own error)
    np.testing.assert_allclose(g, fd, rtol=1e-5)


# -- warnings that say what to do ---------------------------------------------------------------


def test_a_miscalibrated_tracker_warning_hints_at_cable_length(paper_run, tmp_path):
    """Exit points off by up to 5 mm per axis and a 0.5 mm tracker at 100 Hz (the paper's
    motion): the innovations become inconsistent on the tracker's rows; the warning names
    the calibration and ``--estimate cable-length`` (text and JSON)."""
    robot, _, result, dt = paper_run
    noise = cd.SensorNoise(position_sd=(5e-4,) * 3)
    sensors = measure_sensors(jax.random.key(0), result, noise, dt, position_rate=100.0)
    log, rows = tmp_path / "log.csv", 1500  # the inconsistency starts at 0.92 s
    write_log(log, robot, np.asarray(result.t)[:rows], np.asarray(result.theta_measured)[:rows],
              np.asarray(result.tau)[:rows],
              sensors={"position": np.asarray(sensors["position"])[:rows]})  # fmt: skip
    bad = perturb_geometry(robot, jax.random.PRNGKey(0), 5e-3, perturb="exit-points")
    model = _write(tmp_path / "bad.toml", robot_to_toml(bad, sensors=noise))
    summary = tmp_path / "est.json"
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert main(["estimate", "--robot", str(model), "--log", str(log), "--out",
                     str(tmp_path / "est.csv"), "--json", str(summary)]) == 0  # fmt: skip
    text = err.getvalue()
    assert "innovations inconsistent" in text and "hint:" in text, text
    assert "--estimate cable-length" in text and "identify --what exit-points" in text, text
    warnings = [w for w in json.loads(summary.read_text())["warnings"]
                if w["kind"] == "inconsistent"]  # fmt: skip
    assert warnings and warnings[0]["suspect"] == "position", warnings
    assert "--estimate cable-length" in warnings[0]["hint"]
