"""The paper's study (Section 4): Table 2, Table 3 and the data of Figures 3-9, and its extensions.

One function, :func:`reproduce`, simulates the "real system" along the paper's motion with the
calibrated numbers of SPEC section 2, runs EKF-P, EKF-UK and the forward-kinematics baseline,
and repeats the EKFs with a mass-perturbed model (Table 3). Everything it uses is public API;
this module only wires it together.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxcdpr.baselines import forward_kinematics_baseline
from jaxcdpr.metrics import coordinate_names, rms_errors
from jaxcdpr.motion import plan_motion
from jaxcdpr.observers import OBSERVER_NAMES, ObserverConfig, estimate_states, split_estimate
from jaxcdpr.robot import PAPER_END, PAPER_START, Robot, paper_robot
from jaxcdpr.simulate import SimulationResult, check_taut, simulate
from jaxcdpr.sweep import (
    concat_robots,
    draw_models,
    perturb_masses,
    stack_robots,
    summarize,
    sweep,
)
from jaxcdpr.tuning import (
    init_params,
    motion_data,
    natural_history,
    natural_params,
    rms_per_coordinate,
    tune,
    tuned_config,
)

__all__ = [
    "PAPER_TABLE2",
    "PAPER_TABLE3",
    "StudyConfig",
    "Estimate",
    "StudyResult",
    "simulate_paper_motion",
    "measured_torques",
    "run_estimators",
    "reproduce",
    "format_tables",
    "sweep_study",
    "tuning_study",
    "VALIDATION_END",
]

#: Table 2 of the paper: RMS errors against the "real system" (m, m/s).
PAPER_TABLE2 = {
    "EKF-P": {
        "x": 1.13e-4,
        "y": 1.32e-4,
        "z": 2.04e-4,
        "vx": 2.13e-3,
        "vy": 2.24e-3,
        "vz": 2.53e-3,
    },
    "EKF-UK": {
        "x": 1.08e-4,
        "y": 1.28e-4,
        "z": 1.99e-4,
        "vx": 2.18e-3,
        "vy": 2.29e-3,
        "vz": 2.55e-3,
    },
    "FK": {"x": 1.20e-4, "y": 1.26e-4, "z": 2.43e-4, "vx": 0.064, "vy": 0.059, "vz": 0.055},
}
#: Table 3 of the paper: RMS errors with the observers' masses perturbed in [0, +10 %].
PAPER_TABLE3 = {
    "EKF-P": {
        "x": 1.13e-4,
        "y": 1.30e-4,
        "z": 2.04e-4,
        "vx": 2.16e-3,
        "vy": 2.23e-3,
        "vz": 2.58e-3,
    },
    "EKF-UK": {
        "x": 1.08e-4,
        "y": 1.27e-4,
        "z": 1.99e-4,
        "vx": 2.21e-3,
        "vy": 2.28e-3,
        "vz": 2.60e-3,
    },
}


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """Settings of the paper's study; the defaults are SPEC section 2's calibrated numbers.

    Attributes:
      dt: sample time of encoders, torques and observers, s.
      duration: motion time of the quintic line, s.
      substeps: RK4 substeps per sample of the "real system".
      observer: parameters, noise and options of EKF-P and EKF-UK.
      tuned: ``((name, ObserverConfig), ...)`` replacing ``observer`` for the named observers
        (e.g. from :func:`jaxcdpr.tuning.load_params`).
      fk_cutoff_hz: low-pass bandwidth of the forward-kinematics baseline, Hz.
      spread: Table 3's perturbation: ``m`` and each ``Jm`` scaled by ``1 + U[0, spread]``.
      perturb: ``"inertia"`` (the paper: weight stays nominal) or ``"mass"`` (weight too).
      seed: PRNG seed of the Table 3 draw (and of torque noise).
      torque_noise: standard deviation of noise added to the torques the observers get, N m.
    """

    dt: float = 1e-3
    duration: float = 2.0
    substeps: int = 10
    observer: ObserverConfig = ObserverConfig()
    tuned: tuple[tuple[str, ObserverConfig], ...] = ()
    fk_cutoff_hz: float = 15.0
    spread: float = 0.1
    perturb: str = "inertia"
    seed: int = 0
    torque_noise: float = 0.0

    def observer_config(self, name: str) -> ObserverConfig:
        """The configuration of observer ``name``: its tuned one if given, else ``observer``."""
        return dict(self.tuned).get(name, self.observer)


class Estimate(NamedTuple):
    """Estimates of one estimator over time: position and velocity ``(T, d)`` (m, m/s), their
    standard deviations, and the augmented entries ``(T, k)`` (payload kg or force N)."""

    p: Any
    pd: Any
    sd_p: Any = None
    sd_pd: Any = None
    extra: Any = None
    sd_extra: Any = None


class StudyResult(NamedTuple):
    """Everything :func:`reproduce` computed.

    Attributes:
      config: the :class:`StudyConfig` used.
      robot: the true robot.
      truth: the simulated "real system" (:class:`jaxcdpr.simulate.SimulationResult`).
      estimates: ``{"EKF-P", "EKF-UK", "FK"}`` -> :class:`Estimate` (Table 2's runs).
      perturbed_estimates: ``{"EKF-P", "EKF-UK"}`` -> :class:`Estimate` (Table 3's runs).
      table2, table3: RMS objects per estimator (SPEC section 4).
      perturbation: ``{"mass_scale": .., "inertia_scale": [..], "perturb": ..}`` of Table 3.
      min_tension: lowest true cable tension along the motion, N.
      seconds: wall time of the study, s.
      augmented: for augmented observers (``observer.estimate``), per observer the last
        estimate of the payload (kg) or force (N) and its standard deviation; else ``None``.
    """

    config: StudyConfig
    robot: Robot
    truth: SimulationResult
    estimates: dict
    perturbed_estimates: dict
    table2: dict
    table3: dict
    perturbation: dict
    min_tension: float
    seconds: float
    augmented: dict | None = None


def simulate_paper_motion(robot: Robot, config: StudyConfig) -> SimulationResult:
    """Plan the paper's motion, simulate the "real system" and refuse a slack cable."""
    plan = plan_motion(robot, PAPER_START, PAPER_END, config.duration, config.dt)
    sim = jax.jit(simulate, static_argnames=("dt", "substeps"))
    return sim(robot, plan, dt=config.dt, substeps=config.substeps)


def _ekf_estimate(result, model: Robot) -> Estimate:
    d = model.d
    qd, q, extra = split_estimate(model, result.means)
    vqd, vq, vextra = split_estimate(model, result.variances)
    return Estimate(q[:, :d], qd[:, :d], jnp.sqrt(vq[:, :d]), jnp.sqrt(vqd[:, :d]), extra,
                    jnp.sqrt(vextra))  # fmt: skip


def measured_torques(truth: SimulationResult, config: StudyConfig):
    """The torques the observers are given: the applied ones, plus noise if configured."""
    if config.torque_noise <= 0:
        return truth.tau
    key = jax.random.fold_in(jax.random.PRNGKey(config.seed), 1)
    noise = jax.random.normal(key, truth.tau.shape, truth.tau.dtype)
    return truth.tau + config.torque_noise * noise


def run_estimators(
    model: Robot, truth: SimulationResult, config: StudyConfig, *, fk: bool = True
) -> dict[str, Estimate]:
    """Run EKF-P, EKF-UK (and the FK baseline) with the observer's ``model`` on ``truth``."""
    taus = measured_torques(truth, config)
    out = {
        name: _ekf_estimate(
            estimate_states(
                name,
                model,
                config.observer_config(name),
                truth.theta_measured,
                taus,
                config.dt,
                PAPER_START,
            ),
            model,
        )
        for name in OBSERVER_NAMES
    }
    if fk:
        enc = config.observer.encoders
        thetas = config.observer.select(truth.theta_measured)
        base = forward_kinematics_baseline(
            model, thetas, config.dt, config.fk_cutoff_hz, encoders=enc
        )
        out["FK"] = Estimate(base.p, base.pd)
    return out


def _rms_table(estimates: dict[str, Estimate], truth: SimulationResult, d: int) -> dict:
    p, pd = truth.q[:, :d], truth.qd[:, :d]
    return {name: rms_errors(e.p, e.pd, p, pd) for name, e in estimates.items()}


def reproduce(
    config: StudyConfig | None = None,
    robot: Robot | None = None,
    *,
    progress: Callable[[str], None] = lambda _: None,
) -> StudyResult:
    """Run the paper's study: Table 2, Table 3 (one draw) and the data of Figures 3-9.

    Args:
      config: study settings (default :class:`StudyConfig`, SPEC section 2).
      robot: the true robot (default :func:`jaxcdpr.robot.paper_robot`).
      progress: called with a short line at the start of each stage (the CLI prints them).

    Raises:
      jaxcdpr.simulate.SlackCableError: if a true cable tension goes negative.
    """
    start = time.perf_counter()
    config = StudyConfig() if config is None else config
    robot = paper_robot() if robot is None else robot
    d = robot.d

    progress("simulating the real system (projection model, RK4)")
    truth = simulate_paper_motion(robot, config)
    min_tension = check_taut(truth)

    progress("running EKF-P, EKF-UK and forward kinematics (Table 2)")
    estimates = run_estimators(robot, truth, config)
    table2 = _rms_table(estimates, truth, d)

    progress(f"running EKF-P and EKF-UK with perturbed masses, +U[0, {config.spread:g}] (Table 3)")
    key = jax.random.PRNGKey(config.seed)
    model = perturb_masses(robot, key, config.spread, perturb=config.perturb)
    perturbed = run_estimators(model, truth, config, fk=False)
    table3 = _rms_table(perturbed, truth, d)
    perturbation = {
        "perturb": config.perturb,
        "spread": config.spread,
        "seed": config.seed,
        "mass_scale": float(model.mass / robot.mass),
        "inertia_scale": [float(s) for s in model.motor_inertia / robot.motor_inertia],
    }
    augmented = None
    kind = config.observer.estimate
    if kind != "none":
        unit = "kg" if kind == "payload" else "N"
        augmented = {
            name: {"estimate": kind, "unit": unit,
                   "final": np.asarray(estimates[name].extra[-1]).tolist(),
                   "final_sd": np.asarray(estimates[name].sd_extra[-1]).tolist()}
            for name in OBSERVER_NAMES
        }  # fmt: skip
    return StudyResult(
        config,
        robot,
        truth,
        estimates,
        perturbed,
        table2,
        table3,
        perturbation,
        min_tension,
        time.perf_counter() - start,
        augmented,
    )


def format_tables(result: StudyResult) -> str:
    """Tables 2 and 3 as text, each value beside the paper's (in parentheses)."""
    keys = list(next(iter(result.table2.values())).keys())

    def table(title, ours, paper):
        names = list(ours)
        lines = [title, f"{'':<10}" + "".join(f"{n + ' (paper)':>24}" for n in names)]
        for k in keys:
            unit = "m/s" if k.startswith("v") else "m"
            cells = "".join(
                f"{ours[n][k]:>11.3e} ({paper[n][k]:.2e})" if n in paper else f"{ours[n][k]:>24.3e}"
                for n in names
            )
            lines.append(f"{k + ' [' + unit + ']':<10}{cells}")
        return "\n".join(lines)

    pert = result.perturbation
    scales = ", ".join(f"{s:.4f}" for s in pert["inertia_scale"])
    return "\n\n".join(
        [
            table("Table 2. RMS errors against the real system", result.table2, PAPER_TABLE2),
            table(
                f"Table 3. RMS errors with model mismatch (one draw, seed {pert['seed']}: "
                f"m x {pert['mass_scale']:.4f}, Jm x [{scales}], {pert['perturb']} only)",
                result.table3,
                PAPER_TABLE3,
            ),
            "Note: the forward-kinematics velocity RMS is ~0.01-0.02 m/s, not the paper's ~0.06: a "
            "first-order 15 Hz low-pass after numerical differentiation gives that for any sample "
            "time from 0.1 to 10 ms (SPEC section 2); the paper's value needs a raw difference at "
            "dt ~ 3.5 ms or a ~100 Hz cutoff.",
        ]
    )


def _nominal_and_draws(robot: Robot, key, draws: int, spread, law: str, perturb: str) -> Robot:
    models = draw_models(robot, key, draws, spread, law=law, perturb=perturb)
    return concat_robots(stack_robots([robot]), models)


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
    progress: Callable[[str], None] = lambda _: None,
    chunk_progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Table 3 as a distribution: RMS statistics over ``draws`` perturbed observer models.

    The nominal model runs in the same compiled program (as draw 0). With ``estimate``
    (``"payload"`` or ``"force"``) the same draws also run through the augmented observers,
    reported under ``"augmented"`` beside the plain ones. Returns SPEC section 4's sweep object:
    ``{"draws", "perturb", "spread", "nominal": {name: RMS}, name: {"mean", "median", "p95",
    "max"}, "seconds", ...}``.
    """
    start = time.perf_counter()
    config = StudyConfig() if config is None else config
    robot = paper_robot()
    progress("simulating the real system (projection model, RK4)")
    truth = simulate_paper_motion(robot, config)
    check_taut(truth)
    models = _nominal_and_draws(robot, jax.random.PRNGKey(seed), draws, spread, law, perturb)
    devices = jax.devices()
    progress(
        f"{draws} draws x {len(observers)} observer(s) over {len(devices)} "
        f"{devices[0].platform} device(s), chunks of {chunk_size}"
    )
    keys = coordinate_names(robot.d)

    def run(augment: str) -> dict:
        configs = {
            name: dataclasses.replace(config.observer_config(name), estimate=augment)
            for name in observers
        }
        rms = sweep(
            models, truth, config.dt, jnp.asarray(PAPER_START), configs,
            taus=measured_torques(truth, config), observers=observers, chunk_size=chunk_size,
            progress=chunk_progress,
        )  # fmt: skip
        table = {"nominal": {n: dict(zip(keys, map(float, rms[n][0]), strict=True))
                             for n in observers}}  # fmt: skip
        table.update({name: summarize(rms[name][1:], robot.d) for name in observers})
        return table

    out = {"draws": draws, "perturb": perturb, "spread": spread, "law": law, "seed": seed}
    out.update(run(config.observer.estimate if estimate is None else "none"))
    if estimate not in (None, "none"):
        progress(f"the same draws with the augmented observers (estimate {estimate})")
        out["augmented"] = {"estimate": estimate, **run(estimate)}
    out["devices"] = [str(d) for d in devices]
    out["paper_table3"] = PAPER_TABLE3
    out["seconds"] = time.perf_counter() - start
    return out


#: End of the held-out validation motion of :func:`tuning_study` (start: the paper's ``P_i``).
VALIDATION_END = (0.7, 1.05, 1.3)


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
) -> dict:
    """Tune EKF-P and EKF-UK on the paper's motion and check them on a held-out one.

    Training: the paper's motion, ``draws`` observer models with Table 3's law (seed ``seed``).
    Validation: a different motion (to :data:`VALIDATION_END`) and different draws
    (seed ``seed + 1``). Also reported: Table 2's case (nominal model, paper's motion) with the
    tuned parameters.

    Returns:
      ``{name: {"before": {"train": RMS, "validation": RMS}, "after": {...},
      "paper_motion_after": RMS, "params": {...}, "losses": [...], "history": {...},
      "config": ObserverConfig}, "seconds": ..}``; RMS objects average over the draws.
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
    val_models = draw_models(robot, jax.random.fold_in(key, 1), draws, config.spread,
                             perturb=perturb)  # fmt: skip
    nominal = stack_robots([robot])

    def table(name, params, models, data, cfg):
        values = np.mean(np.asarray(rms_per_coordinate(name, params, models, data, cfg, config.dt)),
                         axis=0)  # fmt: skip
        return dict(zip(keys, map(float, values), strict=True))

    out = {}
    for name in observers:
        cfg = config.observer_config(name)
        p0 = init_params(robot, cfg)
        before = {"train": table(name, p0, train_models, train, cfg),
                  "validation": table(name, p0, val_models, val, cfg)}  # fmt: skip
        progress(f"tuning {name}: {steps} Adam steps on {draws} perturbed models ({perturb})")
        result = tune(
            name, train_models, train, cfg, config.dt, init=p0, steps=steps,
            learning_rate=learning_rate, trainable=trainable, loss=loss,
            progress=None if step_progress is None else step_progress(name),
        )  # fmt: skip
        after = {"train": table(name, result.params, train_models, train, cfg),
                 "validation": table(name, result.params, val_models, val, cfg)}  # fmt: skip
        tuned = tuned_config(result.params, cfg, robot, name)
        out[name] = {
            "before": before,
            "after": after,
            "paper_motion_after": table(name, result.params, nominal, train, cfg),
            "params": natural_params(name, result.params),
            "losses": result.losses.tolist(),
            "history": {
                k: np.asarray(v).tolist() for k, v in natural_history(name, result.history).items()
            },
            "config": tuned,
        }
    out["seconds"] = time.perf_counter() - start
    return out
