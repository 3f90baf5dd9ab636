"""Smoothing: accuracy of filtered vs fixed-lag vs fixed-interval estimates, and the cost per step.

Standalone: ``python benchmarks/smoothing.py [--quick]`` writes ``benchmarks/out/smoothing.json``.

Accuracy: velocity RMS (m/s) per axis against the simulated truth, on the paper scenario (SPEC
settings: ``default_params(robot, opts, 1e-3, P0=1e-12 I)``, the paper's motion
``PAPER_START -> PAPER_END`` in 2 s at 1 ms) and on the shipped robots (``home -> home + 0.1``
m per axis in 2 s at 1 ms, started at rest at ``home``), and the paper's robot on the tuning study's
validation motion (``PAPER_START -> VALIDATION_END``), for EKF-P and EKF-UK: the filter, the
fixed-lag smoother (10, 50, 200 ms), the fixed-interval RTS smoother, the iterated RTS smoother,
and filtered forward kinematics (the paper's FK baseline, 15 Hz). Each with three noise models
(:data:`NOISE`): SPEC's, issue 14's for smoothing (velocity process noise 1e-8 (m/s)^2, motor
speeds 1e-10 (rad/s)^2 per step, EKF-P ``omega = 100``) and the same with 5e-10 (m/s)^2.

Cost: ``filter_run`` vs ``smoother_run`` (fixed-interval, fixed-lag 50) per step on the paper
run, interleaved (round robin, minimum and median of the repeats), jitted, float64, one core.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxcdpr.baselines import forward_kinematics_baseline
from jaxcdpr.filtering import FilterRun, FilterState, filter_init, filter_run
from jaxcdpr.model import rest_state, transition
from jaxcdpr.motion import plan_motion
from jaxcdpr.options import default_params, options_for
from jaxcdpr.paper import VALIDATION_END
from jaxcdpr.robot import PAPER_END, PAPER_START, paper_robot
from jaxcdpr.robot_files import load_robot
from jaxcdpr.robots import __path__ as _robots_path
from jaxcdpr.simulation import simulate
from jaxcdpr.smoothing import rts_backward, smoothed_tensions, smoother_run

DT, DURATION = 1e-3, 2.0
LAGS_MS = (10, 50, 200)
OUT = Path(__file__).parent / "out" / "smoothing.json"


class IteratedSmootherRun(NamedTuple):
    """:class:`SmootherRun` of the last pass of :func:`iterated_smoother_run`, and its
    convergence: ``changes`` ``(iterations,)``, per re-linearised pass the largest change of a
    smoothed mean over the run, in units of its smoothed standard deviation."""

    means: jax.Array
    variances: jax.Array
    tensions: jax.Array
    filtered: FilterRun
    changes: jax.Array


def _relinearised_pass(robot, opts, params, state, thetas, taus, nominal):
    """The filter with the transition linearised about ``nominal`` ``(T, nx)`` (not about the
    filtered means): ``x_{k+1|k} = f(n_k) + F(n_k) (x_{k|k} - n_k)``. The measurement is a
    selection of the state (linear), so its update is the filter's."""
    from jaxcdpr.ekf import predict_covariance, update_selection
    from jaxcdpr.filtering import Estimate, encoder_readings
    from jaxcdpr.model import measurement_indices

    idx = measurement_indices(robot, opts)
    thetas = encoder_readings(robot, opts, jnp.asarray(thetas, params.R.dtype))

    def body(carry, inputs):
        theta, tau, n = inputs
        up = update_selection(carry.mean, carry.covariance, theta, idx, params.R)
        step = transition(robot, opts, params, n, tau)
        F = step.jacobian.dense()
        mean = step.mean + F @ (up.mean - n)
        cov = predict_covariance(step.jacobian, up.covariance, params.Q)
        est = Estimate(up.mean, jnp.diagonal(up.covariance), up.nis, step.tensions,
                       up.log_likelihood)  # fmt: skip
        return FilterState(mean, cov), (est, (up.mean, up.covariance, mean, cov, F))

    _, (est, moments) = jax.lax.scan(body, state, (thetas, taus, nominal))
    return FilterRun(*est), moments


def iterated_smoother_run(
    robot,
    opts,
    params,
    state,
    thetas,
    taus,
    *,
    iterations: int = 3,
):
    """The iterated extended RTS smoother (Gauss-Newton on the whole trajectory); measured here
    and not in the library, as on these scenarios it changes nothing (see the README).

    Pass 0 is :func:`smoother_run`; each of the ``iterations`` passes after it re-runs the
    filter with the transition linearised about the previous pass's smoothed trajectory and
    smooths again (Bell 1994; Särkkä, *Bayesian Filtering and Smoothing*, 2nd ed., sec. 13.3).
    A fixed number of passes (static), so ``jit`` and ``grad`` go through; ``changes`` says
    whether it converged (a change far below 1 sd: further passes change nothing).
    """
    taus = jnp.asarray(taus, params.R.dtype)
    first = smoother_run(robot, opts, params, state, thetas, taus)
    means, variances, filtered = first.means, first.variances, first.filtered
    changes = []
    for _ in range(int(iterations)):
        _, moments = _relinearised_pass(robot, opts, params, state, thetas, taus, means)
        new, variances, _ = rts_backward(*moments)
        changes.append(jnp.max(jnp.abs(new - means) / jnp.sqrt(variances)))
        means = new
    tensions = smoothed_tensions(robot, opts, params, means, taus)
    changes = jnp.stack(changes) if changes else jnp.zeros((0,), means.dtype)
    return IteratedSmootherRun(means, variances, tensions, filtered, changes)


_filter = jax.jit(filter_run, static_argnums=1)
_smoother = jax.jit(smoother_run, static_argnums=1, static_argnames=("lag",))
_iterated = jax.jit(iterated_smoother_run, static_argnums=1, static_argnames=("iterations",))
_simulate = jax.jit(simulate, static_argnames=("dt",))
_fk = jax.jit(forward_kinematics_baseline, static_argnames=("encoders", "iterations"))


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _params(robot, opts, velocity_q: float | None):
    """SPEC settings (``velocity_q=None``) or the noise model for smoothing: velocity process
    noise ``velocity_q`` (m/s)^2 per step, motor speeds 1e-10 (rad/s)^2, EKF-P omega = 100."""
    base = 2 * robot.num_coordinates
    p = default_params(robot, opts, DT, P0=1e-12 * jnp.eye(base))
    if velocity_q is None:
        return p
    k, d = robot.num_coordinates, robot.d
    q = np.array(jnp.diagonal(p.Q))
    q[:d], q[d:k] = velocity_q, 1e-10
    form = p.formulation
    if opts.name == "EKF-P":
        form = form._replace(omega=jnp.asarray(100.0))
    return default_params(robot, opts, DT, formulation=form, q_diag=q[:base],
                          P0=1e-12 * jnp.eye(base))  # fmt: skip


#: Noise models compared: SPEC's, issue 14's for smoothing, and one tuned on the paper motion
#: (a grid over the velocity, motor-speed and position noise and omega; checked on the
#: validation motion, which it was not tuned on).
NOISE = (("", None), (" smoothing-Q", 1e-8), (" tuned-Q", 5e-10))


def _rms(v, truth_v):
    return np.sqrt(np.mean((np.asarray(v) - np.asarray(truth_v)) ** 2, axis=0)).tolist()


def accuracy(robot, start, end, name: str, iterations: int) -> dict:
    """Velocity RMS per axis of every variant on one robot and motion."""
    plan = plan_motion(robot, jnp.asarray(start), jnp.asarray(end), DURATION, DT)
    truth = _simulate(robot, plan, dt=DT)
    d = robot.d
    v = np.asarray(truth.qd[:, :d])
    thetas, taus = truth.theta_measured, truth.tau
    fk = _fk(robot, thetas, DT, 15.0)
    out = {"robot": name, "FK": _rms(fk.pd, v)}
    for obs in ("EKF-P", "EKF-UK"):
        opts = options_for(obs, uk_method="cholesky")
        for tag, velocity_q in NOISE:
            params = _params(robot, opts, velocity_q)
            state = filter_init(robot, opts, params, rest_state(robot, jnp.asarray(start)))
            row = {}
            _, run = _filter(robot, opts, params, state, thetas, taus)
            row["filtered"] = _rms(run.means[:, :d], v)
            for lag in LAGS_MS:
                sm = _smoother(robot, opts, params, state, thetas, taus, lag=int(lag))
                row[f"lag {lag} ms"] = _rms(sm.means[:, :d], v)
            sm = _smoother(robot, opts, params, state, thetas, taus)
            row["fixed-interval"] = _rms(sm.means[:, :d], v)
            it = _iterated(robot, opts, params, state, thetas, taus, iterations=iterations)
            row["iterated"] = _rms(it.means[:, :d], v)
            row["iterated_changes_sd"] = np.asarray(it.changes).tolist()
            row["ratio fixed-interval / filtered"] = (
                np.asarray(row["fixed-interval"]) / np.asarray(row["filtered"])
            ).tolist()
            out[obs + tag] = row
            log(f"{name} {obs}{tag}: filtered {np.round(np.asarray(row['filtered']) * 1e3, 3)} "
                f"smoothed {np.round(np.asarray(row['fixed-interval']) * 1e3, 3)} "
                f"iterated {np.round(np.asarray(row['iterated']) * 1e3, 3)} mm/s")  # fmt: skip
    return out


def cost(repeats: int) -> dict:
    """Cost per step (us) of the filter and the smoothers on the paper run, interleaved."""
    robot = paper_robot()
    plan = plan_motion(robot, jnp.asarray(PAPER_START), jnp.asarray(PAPER_END), DURATION, DT)
    truth = _simulate(robot, plan, dt=DT)
    thetas, taus = truth.theta_measured, truth.tau
    T = thetas.shape[0]
    out = {"steps": T, "repeats": repeats}
    for obs in ("EKF-P", "EKF-UK"):
        opts = options_for(obs, uk_method="cholesky")
        params = _params(robot, opts, None)
        state = filter_init(robot, opts, params, rest_state(robot, jnp.asarray(PAPER_START)))
        a = (robot, opts, params, state, thetas, taus)
        fns = {
            "filter": lambda a=a: _filter(*a),
            "smoother": lambda a=a: _smoother(*a),
            "fixed_lag_50": lambda a=a: _smoother(*a, lag=50),
        }
        times = {k: [] for k in fns}
        for fn in fns.values():
            jax.block_until_ready(fn())
        for _ in range(repeats):
            for k, fn in fns.items():
                t0 = time.perf_counter()
                jax.block_until_ready(fn())
                times[k].append(time.perf_counter() - t0)
        row = {k: {"min_us": min(v) / T * 1e6, "median_us": float(np.median(v)) / T * 1e6}
               for k, v in times.items()}  # fmt: skip
        row["smoother_over_filter"] = row["smoother"]["min_us"] / row["filter"]["min_us"]
        out[obs] = row
        log(f"cost {obs}: " + ", ".join(f"{k} {v['min_us']:.2f} us" for k, v in row.items()
                                        if isinstance(v, dict)))  # fmt: skip
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the paper scenario only")
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--iterations", type=int, default=3)
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # a script: float64 (the library never sets it)
    t0 = time.perf_counter()
    result = {"machine": f"{jax.devices()[0].platform}, jax {jax.__version__}", "dt": DT,
              "duration": DURATION, "units": "m/s, per axis"}  # fmt: skip
    result["cost"] = cost(args.repeats)
    result["smoother_step_us"] = {k: v["smoother"]["min_us"] for k, v in result["cost"].items()
                                  if isinstance(v, dict)}  # fmt: skip
    robot = paper_robot()
    runs = [accuracy(robot, PAPER_START, PAPER_END, "paper", args.iterations),
            accuracy(robot, PAPER_START, VALIDATION_END, "paper, validation motion",
                     args.iterations)]  # fmt: skip
    if not args.quick:
        for path in sorted(Path(_robots_path[0]).glob("*.toml")):
            if path.stem == "paper_cspr":
                continue
            shipped = load_robot(path)
            home = np.asarray(shipped.home)
            runs.append(accuracy(shipped, home, home + 0.1, path.stem, args.iterations))
    result["accuracy"] = runs
    result["seconds"] = time.perf_counter() - t0
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=1))
    log(f"wrote {OUT} ({result['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
