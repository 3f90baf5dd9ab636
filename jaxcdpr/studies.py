"""Studies beyond the paper: model-error sweeps and tuning, on any robot (SPEC section 4).

:func:`sweep_study` turns Table 3's single draw into a distribution over many perturbed
observer models (:func:`jaxcdpr.sweeps.sweep`), on the paper's scenario or on any robot and
motion; :func:`resolution_study` sweeps the encoder resolution and the sample time of any robot
("which encoder and loop rate for 1 mm/s?"); :func:`tuning_study` tunes the observers by
gradient on the paper's motion and checks them on a held-out one (:func:`jaxcdpr.tuning.tune`);
:func:`jaxcdpr.log_studies.log_tuning_study` tunes them on a user's own log, holding out its
tail. Data flow one way: this module imports :mod:`jaxcdpr.paper`, never the reverse.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxcdpr.baselines import forward_kinematics_baseline, pose_kinematics_baseline
from jaxcdpr.log_studies import consistency
from jaxcdpr.metrics import coordinate_names, rms
from jaxcdpr.motion import plan_motion
from jaxcdpr.options import OBSERVER_NAMES, default_params
from jaxcdpr.paper import (
    PAPER_TABLE3,
    VALIDATION_END,
    StudyConfig,
    measured_torques,
    scenario_params,
    simulate_paper_motion,
)
from jaxcdpr.platforms import pose_error, rest_pose
from jaxcdpr.rms_runs import rms_names
from jaxcdpr.robot import PAPER_START, Robot, paper_robot
from jaxcdpr.simulation import check_taut, simulate
from jaxcdpr.sweeps import (
    cast_floating,
    concat_robots,
    draw_models,
    stack_robots,
    summarize,
    sweep,
)
from jaxcdpr.tuning import (
    motion_data,
    natural_history,
    natural_params,
    rms_per_coordinate,
    tune,
)

__all__ = [
    "sweep_study",
    "resolution_study",
    "tuning_study",
    "VALIDATION_END",
]


def _nominal_and_draws(robot: Robot, key, draws: int, spread, law: str, perturb: str) -> Robot:
    models = draw_models(robot, key, draws, spread, law=law, perturb=perturb)
    return concat_robots(stack_robots([robot]), models)


def _robot_observers(robot: Robot, config: StudyConfig, names, dt, augment: str) -> dict:
    """``{name: (options, params)}`` on any robot: :func:`jaxcdpr.options.default_params`
    (derived from the robot and ``dt``), or ``config.tuned[name]`` where given."""
    out = {}
    for name in names:
        opts = config.options(name, augment=augment)
        tuned = config.tuned.get(name)
        params = (
            default_params(robot, opts, dt)
            if tuned is None
            else scenario_params(robot, opts, dt, tuned)
        )
        out[name] = (opts, params)
    return out


def simulate_motion(
    robot: Robot, start, end, duration: float, dt: float, substeps: int = 10, **limits
):
    """Plan a rest-to-rest line on ``robot`` (:func:`jaxcdpr.motion.plan_motion`), simulate the
    "real system" (:func:`jaxcdpr.simulation.simulate`) and refuse a slack cable. ``limits``:
    ``t_min``, ``t_max`` (N), ``override`` of ``plan_motion`` (default: the robot's limits);
    a rigid platform's ``axis``, ``angle`` (rad) and ``start`` its start pose, as
    ``plan_motion``'s."""
    plan = plan_motion(robot, start, end, duration, dt, **limits)
    sim = jax.jit(simulate, static_argnames=("dt", "substeps"))
    truth = sim(robot, plan, dt=dt, substeps=substeps)
    check_taut(truth)
    return truth


def _fk_rms(robot: Robot, truth, dt: float, encoders, cutoff_hz: float) -> dict:
    enc = tuple(range(robot.n)) if encoders is None else tuple(encoders)
    thetas = truth.theta_measured[:, jnp.asarray(enc)]
    base = forward_kinematics_baseline(robot, thetas, dt, cutoff_hz, encoders=enc)
    d = robot.d
    values = jnp.concatenate([rms(base.p - truth.q[:, :d]), rms(base.pd - truth.qd[:, :d])])
    return dict(zip(coordinate_names(d), map(float, values), strict=True))


def _pose_fk_rms(robot: Robot, truth, dt: float, encoders, cutoff_hz: float) -> dict:
    """The rigid platform's filtered forward kinematics
    (:func:`jaxcdpr.baselines.pose_kinematics_baseline`): RMS object with the orientation and
    angular velocity (:func:`jaxcdpr.rms_runs.rms_names`)."""
    enc = tuple(range(robot.n)) if encoders is None else tuple(encoders)
    thetas = truth.theta_measured[:, jnp.asarray(enc)]
    base = pose_kinematics_baseline(robot, thetas, dt, cutoff_hz, encoders=enc)
    k, t, d = robot.pose_size, robot.twist_size, robot.d
    e_pose = jax.vmap(lambda a, b: pose_error(robot, a, b))(truth.q[:, :k], base.pose)
    e_twist = truth.qd[:, :t] - base.twist
    parts = (e_pose[:, :d], e_twist[:, :d], e_pose[:, d:], e_twist[:, d:])
    values = jnp.concatenate([rms(e) for e in parts])
    return dict(zip(rms_names(robot), map(float, values), strict=True))


def sweep_study(
    config: StudyConfig | None = None,
    *,
    draws: int = 1000,
    spread: float = 0.1,
    law: str = "uniform",
    perturb: str = "inertia",
    seed: int = 0,
    observers: Sequence[str] = OBSERVER_NAMES,
    chunk_size: int = 256,
    estimate: str | None = None,
    robot: Robot | None = None,
    start=None,
    end=None,
    duration: float | None = None,
    progress: Callable[[str], None] = lambda _: None,
    chunk_progress: Callable[[int, int], None] | None = None,
    dtype: str = "float64",
    t_min: float | None = None,
    t_max: float | None = None,
    override: tuple[str, str] = ("t_min", "t_max"),
    axis=None,
    angle: float = 0.0,
) -> dict:
    """Table 3 as a distribution: RMS statistics over ``draws`` perturbed observer models.

    Without ``robot``: the paper's robot and motion, the scenario's parameters. With ``robot``
    (any :class:`~jaxcdpr.robot.Robot`): the rest-to-rest line ``start`` (default
    ``robot.home``) to ``end`` in ``duration`` s (default ``config.duration``) at
    ``config.dt``, planned and simulated on that robot, observers with the parameters derived
    from it (:func:`jaxcdpr.options.default_params`, or ``config.tuned``), and the filtered
    forward kinematics on the same readings under ``"FK"``. ``perturb`` is any of
    :data:`jaxcdpr.sweeps.PERTURBATIONS` (``spread`` relative for the masses and radii, in m for
    ``"exit-points"``). ``t_min``, ``t_max`` (N) override the robot's tension limits for the
    planner (:func:`jaxcdpr.motion.tension_limits`; ``override``: their names in messages).

    ``dtype``: ``"float32"`` runs the observers in single precision (:func:`jaxcdpr.sweeps.sweep`;
    the truth is simulated in float64 either way), recorded as ``"dtype"``.

    A robot with a rigid platform (SPEC section 6): ``start`` and ``end`` are its centre of
    mass's (the start at the home orientation), ``axis``, ``angle`` (rad; planar ``angle``) a
    rotation during the motion (:func:`jaxcdpr.motion.plan_pose_motion`); the observers are
    the error-state filters of :mod:`jaxcdpr.rigid_observer`, starting at rest at the true
    start pose; every RMS object gains ``rx, ry, rz`` (rad) and ``wx, wy, wz`` (rad/s), planar
    ``phi, wz`` (:func:`jaxcdpr.rms_runs.rms_names`), ``"FK"`` is
    :func:`jaxcdpr.baselines.pose_kinematics_baseline`'s, and ``"motion"`` gains
    ``"rotation": {"axis", "angle"}``.

    The nominal model runs in the same compiled program (as draw 0). With ``estimate``
    (``"payload"`` or ``"force"``) the plain observers run, and the same draws also run through
    the augmented ones, reported under ``"augmented"``; with ``estimate=None`` the observers
    estimate what ``config.augment`` says. Returns SPEC section 4's sweep object:
    ``{"draws", "perturb", "spread", "nominal": {name: RMS}, name: {"mean", "median", "p95",
    "max"}, "seconds", ...}`` (planar robots: RMS objects without ``z, vz``).
    """
    start_time = time.perf_counter()
    config = StudyConfig() if config is None else config
    paper = robot is None
    limits = dict(t_min=t_min, t_max=t_max, override=override)
    if paper:
        robot = paper_robot()
        progress("simulating the real system (projection model, RK4)")
        truth = simulate_paper_motion(robot, config, **limits)
        check_taut(truth)
        p_start = jnp.asarray(PAPER_START)
        taus = measured_torques(truth, config)
    else:
        if end is None:
            raise ValueError("sweep_study: a robot needs the motion's end point (end=)")
        p_start = jnp.asarray(robot.home if start is None else start, robot.mass.dtype)
        p_end = jnp.asarray(end, robot.mass.dtype)
        for what, point in (("start", p_start), ("end", p_end)):
            if point.shape != (robot.d,):
                raise ValueError(
                    f"{what}: expected {robot.d} coordinates for this robot, got "
                    f"{point.shape[0] if point.ndim else 1}"
                )
        duration = config.duration if duration is None else duration
        a, b = (np.round(np.asarray(x), 4).tolist() for x in (p_start, p_end))
        progress(f"planning {robot.name}: {a} -> {b} in {duration:g} s, simulating")
        if robot.rigid:  # the start pose (home orientation) and the rotation
            limits.update(axis=axis, angle=angle)
            p_start = rest_pose(robot).at[: robot.d].set(p_start)
        truth = simulate_motion(
            robot, p_start, p_end, duration, config.dt, config.substeps, **limits
        )
        taus = measured_torques(truth, config)
    models = _nominal_and_draws(robot, jax.random.PRNGKey(seed), draws, spread, law, perturb)
    devices = jax.devices()
    progress(
        f"{draws} draws x {len(observers)} observer(s) over {len(devices)} "
        f"{devices[0].platform} device(s), chunks of {chunk_size}"
    )
    keys = rms_names(robot)

    def run(augment: str) -> dict:
        obs = (
            config.observers(robot, observers, augment=augment)
            if paper
            else _robot_observers(robot, config, observers, config.dt, augment)
        )
        rms_draws = sweep(
            models,
            truth,
            p_start,
            obs,
            taus=taus,
            chunk_size=chunk_size,
            progress=chunk_progress,
            dtype=dtype,
        )
        table = {
            "nominal": {
                n: dict(zip(keys, map(float, rms_draws[n][0]), strict=True)) for n in observers
            }
        }
        table.update(
            {name: summarize(rms_draws[name][1:], robot.d, names=keys) for name in observers}
        )
        return table

    out = {
        "draws": draws,
        "perturb": perturb,
        "spread": spread,
        "law": law,
        "seed": seed,
        "dtype": str(np.dtype(dtype)),
    }
    out.update(run(config.augment if estimate is None else "none"))
    if estimate not in (None, "none"):
        progress(f"the same draws with the augmented observers (estimate {estimate})")
        out["augmented"] = {"estimate": estimate, **run(estimate)}
    out["devices"] = [str(d) for d in devices]
    if paper:
        out["paper_table3"] = PAPER_TABLE3
    else:
        out["robot"] = robot.name
        out["motion"] = {
            "start": np.asarray(p_start[: robot.d]).tolist(),
            "end": np.asarray(truth.q[-1, : robot.d]).tolist(),
            "duration": float(duration),
            "dt": config.dt,
        }
        fk = _pose_fk_rms if robot.rigid else _fk_rms
        out["FK"] = fk(robot, truth, config.dt, config.encoders, config.fk_cutoff_hz)
        if robot.rigid:
            turn = None if axis is None else np.asarray(axis, dtype=float).tolist()
            out["motion"]["rotation"] = {"axis": turn, "angle": float(angle)}
    out["seconds"] = time.perf_counter() - start_time
    return out


def resolution_study(
    robot: Robot,
    end,
    *,
    start=None,
    duration: float = 2.0,
    counts: Sequence[int] = (600, 2048, 8192, 32768),
    dts: Sequence[float] = (4e-3, 2e-3, 1e-3, 5e-4),
    draws: int = 16,
    spread: float = 0.1,
    perturb: str = "inertia",
    observers: Sequence[str] = ("EKF-P",),
    seed: int = 0,
    config: StudyConfig | None = None,
    progress: Callable[[str], None] = lambda _: None,
) -> dict:
    """RMS errors over a grid of encoder resolutions and sample times, on any robot.

    For each ``counts`` (counts per revolution, every encoder) and ``dt`` (s): the robot with
    those encoders, the motion ``start -> end`` simulated at that ``dt`` (a new "real system":
    the quantization and the loop rate change), the observers with their defaults for it
    (:func:`jaxcdpr.options.default_params`) over ``draws`` perturbed models
    (:func:`jaxcdpr.sweeps.draw_models`), and the filtered forward kinematics.

    Returns:
      dict: ``{"counts": [..], "dt": [..], name: {"median": grid, "p95": grid, "nominal": grid},
      "FK": grid, "seconds": ..}`` with ``grid[i][j]`` the velocity RMS norm
      ``sqrt(sum_k v_k^2)`` (m/s) at ``counts[i]``, ``dts[j]``.
    """
    start_time = time.perf_counter()
    config = StudyConfig() if config is None else config
    p_start = np.asarray(robot.home if start is None else start, dtype=float)
    d = robot.d
    out = {
        "counts": [int(c) for c in counts],
        "dt": [float(t) for t in dts],
        "draws": draws,
        "spread": spread,
        "perturb": perturb,
        "robot": robot.name,
    }
    for name in observers:
        out[name] = {"nominal": [], "median": [], "p95": []}
    out["FK"] = []
    for c in counts:
        rows = {name: {"nominal": [], "median": [], "p95": []} for name in observers}
        fk_row = []
        cpr = jnp.full((robot.n,), float(c), robot.mass.dtype)
        variant = dataclasses.replace(robot, counts_per_rev=cpr)
        for dt in dts:
            progress(f"{c} counts/rev, dt = {dt:g} s")
            truth = simulate_motion(variant, p_start, end, duration, dt, config.substeps)
            models = _nominal_and_draws(
                variant, jax.random.PRNGKey(seed), draws, spread, "uniform", perturb
            )
            cfg = dataclasses.replace(config, dt=dt)
            obs = _robot_observers(variant, cfg, observers, dt, "none")
            result = sweep(models, truth, jnp.asarray(p_start), obs)
            for name in observers:
                speed = np.linalg.norm(result[name][:, d:], axis=1)
                rows[name]["nominal"].append(float(speed[0]))
                rows[name]["median"].append(float(np.median(speed[1:])))
                rows[name]["p95"].append(float(np.percentile(speed[1:], 95)))
            fk = _fk_rms(variant, truth, dt, None, config.fk_cutoff_hz)
            fk_row.append(float(np.linalg.norm([v for k, v in fk.items() if k.startswith("v")])))
        for name in observers:
            for stat in ("nominal", "median", "p95"):
                out[name][stat].append(rows[name][stat])
        out["FK"].append(fk_row)
    out["seconds"] = time.perf_counter() - start_time
    return out


def tuning_study(
    config: StudyConfig | None = None,
    *,
    observers: Sequence[str] = OBSERVER_NAMES,
    steps: int = 60,
    learning_rate: float = 0.05,
    draws: int = 8,
    perturb: str = "inertia",
    seed: int = 0,
    loss: str = "rms",
    trainable: Sequence[str] | None = None,
    progress: Callable[[str], None] = lambda _: None,
    step_progress: Callable[[str], Callable[[int, int, float], None]] | None = None,
    dtype=None,
) -> dict:
    """Tune EKF-P and EKF-UK on the paper's motion and check them on a held-out one.

    ``dtype="float32"`` tunes in float32 (:func:`jaxcdpr.tuning.tune`'s ``dtype``); the tuned
    parameters are cast back to the models' precision for the tables and ``"tuned"``.

    Training: the paper's motion, ``draws`` observer models with Table 3's law (seed ``seed``).
    Validation: a different motion (to :data:`VALIDATION_END`) and different draws
    (seed ``seed + 1``). Also reported: Table 2's case (nominal model, paper's motion) with the
    tuned parameters. Tuning starts from ``config``'s parameters (tuned or the scenario's).

    Returns:
      ``{name: {"before": {"train": RMS, "validation": RMS}, "after": {...},
      "consistency": {"before", "after"} (:func:`consistency` on the held-out motion with the
      nominal model), "paper_motion_after": RMS, "params": {...}, "losses": [...], "history": {...},
      "options": ObserverOptions, "tuned": ObserverParams}, "seconds": ..}``; RMS objects
      average over the draws. ``"params"`` and ``"history"`` are in natural units
      (:func:`jaxcdpr.tuning.natural_params`); ``"tuned"`` is what
      :func:`jaxcdpr.tuning.save_params` writes.
    """
    start = time.perf_counter()
    config = StudyConfig() if config is None else config
    robot = paper_robot()
    keys = coordinate_names(robot.d)
    progress("simulating the training (paper) and validation motions")
    train_truth = simulate_paper_motion(robot, config)
    check_taut(train_truth)
    plan = plan_motion(robot, PAPER_START, VALIDATION_END, config.duration, config.dt)
    sim = jax.jit(simulate, static_argnames=("dt", "substeps"))
    val_truth = sim(robot, plan, dt=config.dt, substeps=config.substeps)
    check_taut(val_truth)
    train = motion_data(train_truth, robot.d, PAPER_START)
    val = motion_data(val_truth, robot.d, PAPER_START)
    key = jax.random.PRNGKey(seed)
    train_models = draw_models(robot, key, draws, config.spread, perturb=perturb)
    val_models = draw_models(
        robot, jax.random.fold_in(key, 1), draws, config.spread, perturb=perturb
    )
    nominal = stack_robots([robot])

    def table(opts, params, models, data):
        values = np.mean(np.asarray(rms_per_coordinate(opts, params, models, data)), axis=0)
        return dict(zip(keys, map(float, values), strict=True))

    out = {}
    for name, (opts, p0) in config.observers(robot, observers).items():
        before = {
            "train": table(opts, p0, train_models, train),
            "validation": table(opts, p0, val_models, val),
        }
        progress(f"tuning {name}: {steps} Adam steps on {draws} perturbed models ({perturb})")
        result = tune(
            opts,
            p0,
            train_models,
            train,
            steps=steps,
            learning_rate=learning_rate,
            trainable=trainable,
            loss=loss,
            progress=None if step_progress is None else step_progress(name),
            dtype=dtype,
        )
        result = result._replace(params=cast_floating(result.params, p0.Q.dtype))
        after = {
            "train": table(opts, result.params, train_models, train),
            "validation": table(opts, result.params, val_models, val),
        }
        out[name] = {
            "before": before,
            "after": after,
            "consistency": {  # the held-out motion, nominal model
                "before": consistency(robot, opts, p0, val),
                "after": consistency(robot, opts, result.params, val),
            },
            "paper_motion_after": table(opts, result.params, nominal, train),
            "params": natural_params(opts, result.params, robot=robot),
            "losses": np.asarray(result.losses).tolist(),
            "history": {
                k: np.asarray(v).tolist()
                for k, v in natural_history(opts, result.history, robot=robot).items()
            },
            "options": opts,
            "tuned": result.params,
        }
    out["seconds"] = time.perf_counter() - start
    return out
