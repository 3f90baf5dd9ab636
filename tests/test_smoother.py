"""The smoothers (jaxcdpr.smoothing) and smoothing a log (jaxcdpr.log_smoothing.smooth_log)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcdpr.estimation import locate_start
from jaxcdpr.filtering import filter_init, filter_run
from jaxcdpr.log_smoothing import smooth_log
from jaxcdpr.logs import Log
from jaxcdpr.model import rest_state
from jaxcdpr.options import default_params, options_for
from jaxcdpr.paper import scenario_params
from jaxcdpr.robot import PAPER_START
from jaxcdpr.smoothing import fixed_lag_backward, rts_backward, smoother_run

_smoother = jax.jit(smoother_run, static_argnums=1, static_argnames=("lag", "covariances"))


def _linear_gaussian(T=30, nx=4, ny=2, seed=0):
    """A random linear-Gaussian model, filtered in NumPy: the stored moments and the data."""
    rng = np.random.default_rng(seed)
    A = np.eye(nx) + 0.2 * rng.normal(size=(nx, nx))
    Q = np.diag(rng.uniform(0.05, 0.2, nx))
    H = rng.normal(size=(ny, nx))
    R = np.diag(rng.uniform(0.5, 1.0, ny))
    x, P = rng.normal(size=nx), np.eye(nx)
    out = {k: [] for k in ("xf", "pf", "xp", "pp", "F")}
    for k in range(T):
        y = rng.normal(size=ny)
        if k % 7 == 3:  # a step without measurement: predict only
            pass
        else:
            K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
            x, P = x + K @ (y - H @ x), (np.eye(nx) - K @ H) @ P
        out["xf"].append(x)
        out["pf"].append(P)
        x, P = A @ x, A @ P @ A.T + Q
        out["xp"].append(x)
        out["pp"].append(P)
        out["F"].append(A)
    return {k: np.array(v) for k, v in out.items()}


def _textbook_rts(m):
    """Rauch-Tung-Striebel, written out in NumPy (Särkkä 2013, Theorem 8.2)."""
    T = len(m["xf"])
    xs, ps = [None] * T, [None] * T
    xs[-1], ps[-1] = m["xf"][-1], m["pf"][-1]
    for k in range(T - 2, -1, -1):
        G = m["pf"][k] @ m["F"][k].T @ np.linalg.inv(m["pp"][k])
        xs[k] = m["xf"][k] + G @ (xs[k + 1] - m["xp"][k])
        ps[k] = m["pf"][k] + G @ (ps[k + 1] - m["pp"][k]) @ G.T
    return np.array(xs), np.array(ps)


def _moments(m):
    return tuple(jnp.asarray(m[k]) for k in ("xf", "pf", "xp", "pp", "F"))


def test_rts_equals_textbook_on_a_linear_gaussian_model():
    m = _linear_gaussian()
    xs, ps = _textbook_rts(m)
    means, covs, first = rts_backward(*_moments(m), covariances=True)
    np.testing.assert_allclose(means, xs, rtol=0, atol=1e-10)  # achieved ~4e-16
    np.testing.assert_allclose(covs, ps, rtol=0, atol=1e-10)
    np.testing.assert_allclose(first[1], ps[0], rtol=0, atol=1e-10)
    # smoothed covariance below the filtered one (PSD difference), equal at the last step
    for k in range(len(xs)):
        assert np.linalg.eigvalsh(m["pf"][k] - ps[k]).min() > -1e-12
    np.testing.assert_array_equal(means[-1], m["xf"][-1])


def test_rts_over_chunks_equals_one_pass():
    m = _linear_gaussian(T=40)
    mom = _moments(m)
    full, _, _ = rts_backward(*mom)
    later, _, terminal = rts_backward(*(a[25:] for a in mom))
    earlier, _, _ = rts_backward(*(a[:25] for a in mom), terminal)
    np.testing.assert_allclose(np.concatenate([earlier, later]), full, rtol=0, atol=1e-13)


@pytest.mark.parametrize("lag", [1, 3, 7, 29, 50])
def test_fixed_lag_equals_rts_over_each_window(lag):
    m = _linear_gaussian()
    mom = _moments(m)
    means, variances = fixed_lag_backward(*mom, lag)
    T = len(m["xf"])
    for k in range(T):
        end = min(k + lag, T - 1)
        xs, ps = _textbook_rts({key: v[k : end + 1] for key, v in m.items()})
        np.testing.assert_allclose(means[k], xs[0], rtol=0, atol=1e-10)  # achieved ~5e-16
        np.testing.assert_allclose(variances[k], np.diagonal(ps[0]), rtol=0, atol=1e-10)
    np.testing.assert_array_equal(fixed_lag_backward(*mom, 0)[0], m["xf"])


def _paper_setup(paper_run, name="EKF-P", T=None, **fields):
    robot, _, result, dt = paper_run
    opts = options_for(name, **fields)
    params = scenario_params(robot, opts, dt)
    state = filter_init(robot, opts, params, rest_state(robot, jnp.asarray(PAPER_START)))
    thetas, taus = np.array(result.theta_measured), np.asarray(result.tau)
    if T is not None:
        thetas, taus = thetas[:T], taus[:T]
    return robot, opts, params, state, thetas, taus


@pytest.mark.parametrize(
    "name, fields",
    [
        ("EKF-P", {}),
        ("EKF-UK", {"uk_method": "cholesky"}),
        pytest.param("EKF-P", {"augment": "payload"}, marks=pytest.mark.slow),  # CI time
        ("EKF-UK", {"uk_method": "cholesky", "augment": "force"}),
    ],  # fmt: skip
)
def test_smoother_on_both_observers_with_missing_readings(paper_run, name, fields):
    robot, opts, params, state, thetas, taus = _paper_setup(paper_run, name, T=120, **fields)
    thetas[40:60, 1] = np.nan  # one encoder drops out for 20 ms
    thetas[90, :] = np.nan
    sm = _smoother(robot, opts, params, state, thetas, taus)
    _, run = filter_run(robot, opts, params, state, thetas, taus)
    np.testing.assert_allclose(sm.filtered.means, run.means, rtol=0, atol=1e-12)
    assert np.all(np.isfinite(sm.means)) and np.all(np.isfinite(sm.tensions))
    # the smoothed variance never exceeds the filtered one; the last row is the filtered one
    assert np.all(sm.variances <= run.variances * (1 + 1e-9) + 1e-30)
    np.testing.assert_allclose(sm.means[-1], run.means[-1], rtol=0, atol=1e-12)
    # and it uses the readings after t_k: the velocity variance falls well below the filter's
    assert np.median(sm.variances[:-10, :3] / run.variances[:-10, :3]) < 0.7


def test_smoother_gradient_matches_central_differences(paper_run):
    robot, opts, params, state, thetas, taus = _paper_setup(paper_run, T=30)
    target = np.asarray(paper_run[2].qd[:30, :3])

    def loss(params):
        sm = smoother_run(robot, opts, params, state, thetas, taus)
        return jnp.mean((sm.means[:, :3] - target) ** 2) * 1e6 + jnp.mean(sm.variances[:, :3])

    def with_scale(s):  # Q and alpha scaled by exp(s)
        form = params.formulation._replace(alpha=params.formulation.alpha * jnp.exp(s))
        return dataclasses.replace(params, Q=params.Q * jnp.exp(s), formulation=form)

    grad = jax.jit(jax.grad(loss))(params)
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grad))
    # d loss / d s at s = 0 by the chain rule, against central differences
    analytic = jnp.sum(grad.Q * params.Q) + grad.formulation.alpha * params.formulation.alpha
    h, scaled = 1e-5, jax.jit(lambda s: loss(with_scale(s)))
    central = (scaled(h) - scaled(-h)) / (2 * h)
    np.testing.assert_allclose(analytic, central, rtol=1e-6)  # achieved 1.4e-7 relative


def test_paper_run_smoothed_error_inside_its_band(paper_run):
    """NEES of (p, pd), 6 dof, on the paper run (SPEC settings, 2 s at 1 ms)."""
    robot, opts, params, state, thetas, taus = _paper_setup(paper_run)
    result = paper_run[2]
    sm = _smoother(robot, opts, params, state, thetas, taus, covariances=True)
    idx = np.r_[7:10, 0:3]
    e = np.asarray(sm.means)[:, idx] - np.concatenate([result.q[:, :3], result.qd[:, :3]], 1)
    P = np.asarray(sm.covariances)[:, idx][:, :, idx]
    nees = np.einsum("ki,kij,kj->k", e, np.linalg.inv(P), e)
    # the 3-sigma band of chi-square(6): P(NEES <= 20.06) = 0.9973. Achieved 0.84 of the steps
    # (the quantization error is not white: the error is heavier-tailed than Gaussian).
    assert np.mean(nees <= 20.06) > 0.83
    # per axis |e| <= 3 sd: achieved x 0.95, y 0.90, z 0.94, vx 1.0, vy 0.99, vz 0.99
    inside = np.mean(np.abs(e) <= 3 * np.sqrt(np.diagonal(P, 0, 1, 2)), axis=0)
    assert np.all(inside[:3] > 0.88) and np.all(inside[3:] > 0.97)
    # and it beats the filter: smoothed velocity RMS 0.59-0.70x the filtered (issue 14)
    v = np.asarray(result.qd[:, :3])
    ratio = np.sqrt(np.mean((sm.means[:, :3] - v) ** 2, 0) / np.mean((sm.filtered.means[:, :3]
                                                                    - v) ** 2, 0))  # fmt: skip
    assert np.all(ratio < 0.75)


@pytest.mark.parametrize("lag", [None, pytest.param(0.012, marks=pytest.mark.slow)])
def test_smooth_log_in_blocks_equals_one_shot(paper_run, lag):
    robot, _, result, dt = paper_run
    T = 300
    thetas, taus = np.array(result.theta_measured[:T]), np.asarray(result.tau[:T])
    thetas[100:110, 2] = np.nan
    t = np.arange(T) * dt
    enc = tuple(range(robot.n))

    def chunks(n):
        for a in range(0, T, n):
            yield Log(t[a : a + n], thetas[a : a + n], taus[a : a + n], enc, dt, 2 + a)

    opts = options_for("EKF-P", encoders=enc)
    params = default_params(robot, opts, dt)
    start = locate_start(robot, next(chunks(T)))
    state = filter_init(robot, opts, params, rest_state(robot, start))
    steps = None if lag is None else int(round(lag / dt))
    ref = _smoother(robot, opts, params, state, thetas, taus, lag=steps)
    rows = []

    class Writer:
        def write(self, *cols):
            rows.append(np.column_stack([np.reshape(c, (len(cols[0]), -1)) for c in cols]))

    report = smooth_log(robot, chunks(77), opts=opts, writer=Writer(), lag=lag, block_rows=64)
    got = np.concatenate(rows)
    assert report.rows == T and got.shape[0] == T
    # columns: t, p (3), pd (3), theta (4), omega (4), tension (4), sd_p (3), sd_pd (3), nis
    np.testing.assert_allclose(got[:, 4:7], ref.means[:, :3], rtol=0, atol=1e-11)  # ~2e-13
    np.testing.assert_allclose(got[:, 1:4], ref.means[:, 7:10], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[:, 15:19], ref.tensions, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got[:, 22:25], np.sqrt(ref.variances[:, :3]), rtol=1e-9)
    np.testing.assert_allclose(got[:, -1], ref.filtered.nis, rtol=1e-9, atol=1e-12)


@pytest.mark.slow  # CI time (~8 s)
def test_smoother_vmaps_over_params(paper_run):
    robot, opts, params, state, thetas, taus = _paper_setup(paper_run, T=25)
    batch = jax.tree.map(lambda a: jnp.stack([a, a]), params)
    batch = dataclasses.replace(batch, Q=batch.Q.at[1].multiply(4.0))
    run = jax.jit(jax.vmap(lambda p: smoother_run(robot, opts, p, state, thetas, taus)))(batch)
    one = _smoother(robot, opts, params, state, thetas, taus)
    np.testing.assert_allclose(run.means[0], one.means, rtol=0, atol=1e-12)
    assert not np.allclose(run.variances[1], run.variances[0])


def test_cli_estimate_lag_writes_smoothed_json(paper_run, tmp_path):
    import json

    from jaxcdpr.cli import main
    from jaxcdpr.log_writers import write_log
    from jaxcdpr.logs import read_log

    robot, _, result, dt = paper_run
    T = 200
    log, est, summary = tmp_path / "log.csv", tmp_path / "est.csv", tmp_path / "est.json"
    write_log(log, robot, np.arange(T) * dt, np.asarray(result.theta_measured[:T]),
              np.asarray(result.tau[:T]))  # fmt: skip
    assert read_log(log, robot).t.shape == (T,)
    assert main(["estimate", "--robot", "paper", "--log", str(log), "--lag", "0.02", "--out",
                 str(est), "--json", str(summary)]) == 0  # fmt: skip
    out = json.loads(summary.read_text())
    assert out["smoothed"] is True and out["lag"] == 0.02 and out["rows"] == T
    header = est.read_text().splitlines()[0].split(",")
    assert header[:4] == ["t", "x", "y", "z"] and "sd_vz" in header
