"""The paper's study (Section 4): Table 2, Table 3 and the data of Figures 3-9, and its extensions.

One function, :func:`reproduce`, simulates the "real system" along the paper's motion with the
calibrated numbers of SPEC section 2, runs EKF-P, EKF-UK and the forward-kinematics baseline,
and repeats the EKFs with a mass-perturbed model (Table 3). Everything it uses is public API;
this module only wires it together. The studies beyond the paper (sweeps over many model
errors, tuning) are in :mod:`jaxcdpr.studies`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxcdpr.baselines import forward_kinematics_baseline
from jaxcdpr.filtering import FilterRun, run_from_rest
from jaxcdpr.metrics import rms_errors
from jaxcdpr.model import split_estimate
from jaxcdpr.motion import plan_motion
from jaxcdpr.options import (
    OBSERVER_NAMES,
    ObserverOptions,
    ObserverParams,
    augmentation_names,
    augmentation_units,
    default_params,
    options_for,
    state_size,
)
from jaxcdpr.robot import PAPER_END, PAPER_START, Robot, paper_robot
from jaxcdpr.simulation import SimulationResult, check_taut, simulate
from jaxcdpr.sweeps import perturb_masses

__all__ = [
    "PAPER_TABLE2",
    "PAPER_TABLE3",
    "StudyConfig",
    "StudyEstimate",
    "StudyResult",
    "simulate_paper_motion",
    "measured_torques",
    "run_estimators",
    "reproduce",
    "format_tables",
    "PAPER_P0",
    "VALIDATION_END",
    "scenario_params",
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


#: End of the held-out validation motion of the tuning study (start: the paper's ``P_i``).
VALIDATION_END = (0.7, 1.05, 1.3)
#: The paper scenario's initial covariance ``P0 = PAPER_P0 I`` on ``[qd; q]`` (SPEC section 2).
PAPER_P0 = 1e-12


def scenario_params(
    robot: Robot, opts: ObserverOptions, dt, tuned: ObserverParams | None = None
) -> ObserverParams:
    """The parameters of an observer in the paper's scenario (SPEC section 2).

    Without ``tuned``: :func:`jaxcdpr.options.default_params` with ``P0 = PAPER_P0 I`` (the
    augmented prior as the defaults). ``tuned`` is used as given when its shapes fit ``opts``;
    a plain observer's ``tuned`` parameters given to an augmented ``opts`` keep their
    formulation values, ``Q`` and ``R`` on ``[qd; q]`` and get the default augmented blocks.
    """
    base = 2 * robot.num_coordinates
    if tuned is None:
        return default_params(robot, opts, dt, P0=PAPER_P0 * jnp.eye(base, dtype=robot.mass.dtype))
    if tuned.Q.shape[-1] == state_size(robot, opts):
        return tuned
    return default_params(
        robot,
        opts,
        dt,
        formulation=tuned.formulation,
        q_diag=jnp.diagonal(tuned.Q)[:base],
        r_diag=jnp.diagonal(tuned.R),
        P0=tuned.P0[:base, :base],
    )


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """Settings of the paper's study; the defaults are SPEC section 2's calibrated numbers.

    Attributes:
      dt: sample time of encoders, torques and observers, s.
      duration: motion time of the quintic line, s.
      substeps: RK4 substeps per sample of the "real system".
      uk_method: EKF-UK's ``B^+``: ``"pinv"`` (the paper's SVD pseudoinverse) or
        ``"cholesky"`` (equal while every cable is taut, faster).
      linearization: ``"exact"`` or ``"approximate"`` (the paper's eq. 21).
      encoders: 0-based motors that carry an encoder (``None``: all).
      augment: also estimate a payload, a force, torque offsets or friction (an
        :attr:`ObserverOptions.augment <jaxcdpr.options.ObserverOptions>`; ``"none"``: the
        plain observers).
      tuned: ``{name: ObserverParams}`` replacing the scenario's parameters for the named
        observers (e.g. from :func:`jaxcdpr.tuning.load_params`).
      fk_cutoff_hz: low-pass bandwidth of the forward-kinematics baseline, Hz.
      spread: Table 3's perturbation: ``m`` and each ``Jm`` scaled by ``1 + U[0, spread]``.
      perturb: ``"inertia"`` (the paper: weight stays nominal) or ``"mass"`` (weight too).
      seed: PRNG seed of the Table 3 draw (and of torque noise).
      torque_noise: standard deviation of noise added to the torques the observers get, N m.
      quantization: the encoders' quantization model of the observers
        (:attr:`ObserverOptions.quantization <jaxcdpr.options.ObserverOptions>`; ``None``:
        white on a point mass, the paper's ``R``).
    """

    dt: float = 1e-3
    duration: float = 2.0
    substeps: int = 10
    uk_method: str = "pinv"
    linearization: str = "exact"
    encoders: tuple[int, ...] | None = None
    augment: str = "none"
    tuned: Mapping[str, ObserverParams] = dataclasses.field(default_factory=dict)
    fk_cutoff_hz: float = 15.0
    spread: float = 0.1
    perturb: str = "inertia"
    seed: int = 0
    torque_noise: float = 0.0
    quantization: str | None = None

    def __post_init__(self):
        # a mapping or ``((name, params), ...)`` pairs
        object.__setattr__(self, "tuned", dict(self.tuned))

    def options(self, name: str, **overrides) -> ObserverOptions:
        """The :class:`~jaxcdpr.options.ObserverOptions` of observer ``name`` (``"EKF-P"``,
        ``"EKF-UK"``), with fields in ``overrides`` replaced (e.g. ``augment``)."""
        fields = dict(
            uk_method=self.uk_method,
            linearization=self.linearization,
            encoders=self.encoders,
            augment=self.augment,
            quantization=self.quantization,
        )
        return options_for(name, **{**fields, **overrides})

    def params(self, robot: Robot, opts: ObserverOptions) -> ObserverParams:
        """The parameters of observer ``opts`` on ``robot``: the tuned ones of ``opts.name`` if
        given, else the scenario's (:func:`scenario_params`)."""
        return scenario_params(robot, opts, self.dt, self.tuned.get(opts.name))

    def observers(
        self, robot: Robot, names=OBSERVER_NAMES, **overrides
    ) -> dict[str, tuple[ObserverOptions, ObserverParams]]:
        """``{name: (options, params)}`` of the named observers (as :func:`jaxcdpr.sweeps.sweep`
        takes them)."""
        out = {}
        for name in names:
            opts = self.options(name, **overrides)
            out[name] = (opts, self.params(robot, opts))
        return out


class StudyEstimate(NamedTuple):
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
      truth: the simulated "real system" (:class:`jaxcdpr.simulation.SimulationResult`).
      estimates: ``{"EKF-P", "EKF-UK", "FK"}`` -> :class:`StudyEstimate` (Table 2's runs).
      perturbed_estimates: ``{"EKF-P", "EKF-UK"}`` -> :class:`StudyEstimate` (Table 3's runs).
      table2, table3: RMS objects per estimator (SPEC section 4).
      perturbation: ``{"mass_scale": .., "inertia_scale": [..], "perturb": ..}`` of Table 3.
      min_tension: lowest true cable tension along the motion, N.
      seconds: wall time of the study, s.
      augmented: for augmented observers (``config.augment``), per observer the last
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


def simulate_paper_motion(
    robot: Robot, config: StudyConfig, start=PAPER_START, end=PAPER_END, **limits
) -> SimulationResult:
    """Plan the paper's motion (or ``start -> end`` on another robot), simulate the "real
    system" (the caller refuses a slack cable with :func:`jaxcdpr.simulation.check_taut`).
    ``limits``: ``t_min``, ``t_max``, ``override`` of :func:`jaxcdpr.motion.plan_motion` (by
    default the robot's tension limits: ``[5, 200]`` N for the paper's)."""
    plan = plan_motion(robot, start, end, config.duration, config.dt, **limits)
    sim = jax.jit(simulate, static_argnames=("dt", "substeps"))
    return sim(robot, plan, dt=config.dt, substeps=config.substeps)


def _ekf_estimate(run: FilterRun, model: Robot) -> StudyEstimate:
    d = model.d
    qd, q, extra = split_estimate(model, run.means)
    vqd, vq, vextra = split_estimate(model, run.variances)
    return StudyEstimate(
        q[:, :d], qd[:, :d], jnp.sqrt(vq[:, :d]), jnp.sqrt(vqd[:, :d]), extra, jnp.sqrt(vextra)
    )


_run_from_rest = jax.jit(run_from_rest, static_argnums=1)


def measured_torques(truth: SimulationResult, config: StudyConfig):
    """The torques the observers are given: the applied ones, plus noise if configured."""
    if config.torque_noise <= 0:
        return truth.tau
    key = jax.random.fold_in(jax.random.PRNGKey(config.seed), 1)
    noise = jax.random.normal(key, truth.tau.shape, truth.tau.dtype)
    return truth.tau + config.torque_noise * noise


def run_estimators(
    model: Robot,
    truth: SimulationResult,
    config: StudyConfig,
    *,
    fk: bool = True,
    observers: Mapping[str, tuple[ObserverOptions, ObserverParams]] | None = None,
    p_start=PAPER_START,
) -> dict[str, StudyEstimate]:
    """Run EKF-P, EKF-UK (and the FK baseline) with the observer's ``model`` on ``truth``.

    Args:
      observers: ``{name: (options, params)}``; default ``config.observers(model)``.
      p_start: ``(d,)`` where the motion starts at rest (the observers start there), m.
    """
    taus = measured_torques(truth, config)
    observers = config.observers(model) if observers is None else observers
    out = {
        name: _ekf_estimate(
            _run_from_rest(model, opts, params, jnp.asarray(p_start), truth.theta_measured, taus),
            model,
        )
        for name, (opts, params) in observers.items()
    }
    if fk:
        enc = config.encoders
        thetas = truth.theta_measured
        thetas = thetas if enc is None else thetas[:, jnp.asarray(enc)]
        base = forward_kinematics_baseline(
            model, thetas, config.dt, config.fk_cutoff_hz, encoders=enc
        )
        out["FK"] = StudyEstimate(base.p, base.pd)
    return out


def _rms_table(estimates: dict[str, StudyEstimate], truth: SimulationResult, d: int) -> dict:
    p, pd = truth.q[:, :d], truth.qd[:, :d]
    return {name: rms_errors(e.p, e.pd, p, pd) for name, e in estimates.items()}


def reproduce(
    config: StudyConfig | None = None,
    robot: Robot | None = None,
    *,
    start=None,
    end=None,
    progress: Callable[[str], None] = lambda _: None,
) -> StudyResult:
    """Run the paper's study: Table 2, Table 3 (one draw) and the data of Figures 3-9.

    Args:
      config: study settings (default :class:`StudyConfig`, SPEC section 2).
      robot: the true robot (default :func:`jaxcdpr.robot.paper_robot`).
      start, end: the rest-to-rest line, m (default the paper's ``P_i -> P_f``; give both
        for a robot whose workspace does not hold them).
      progress: called with a short line at the start of each stage (the CLI prints them).

    Raises:
      jaxcdpr.simulation.SlackCableError: if a true cable tension goes negative.
    """
    t0 = time.perf_counter()
    config = StudyConfig() if config is None else config
    robot = paper_robot() if robot is None else robot
    d = robot.d

    p_start = PAPER_START if start is None else start
    p_end = PAPER_END if end is None else end
    progress("simulating the real system (projection model, RK4)")
    truth = simulate_paper_motion(robot, config, p_start, p_end)
    min_tension = check_taut(truth)

    progress("running EKF-P, EKF-UK and forward kinematics (Table 2)")
    observers = config.observers(robot)  # the parameters of the true robot, for both tables
    estimates = run_estimators(robot, truth, config, observers=observers, p_start=p_start)
    table2 = _rms_table(estimates, truth, d)

    progress(f"running EKF-P and EKF-UK with perturbed masses, +U[0, {config.spread:g}] (Table 3)")
    key = jax.random.PRNGKey(config.seed)
    model = perturb_masses(robot, key, config.spread, perturb=config.perturb)
    perturbed = run_estimators(model, truth, config, fk=False, observers=observers, p_start=p_start)
    table3 = _rms_table(perturbed, truth, d)
    perturbation = {
        "perturb": config.perturb,
        "spread": config.spread,
        "seed": config.seed,
        "mass_scale": float(model.mass / robot.mass),
        "inertia_scale": [float(s) for s in model.motor_inertia / robot.motor_inertia],
    }
    augmented = None
    kind = config.augment
    if kind != "none":
        units = augmentation_units(robot, kind)
        augmented = {
            name: {
                "estimate": kind,
                "names": list(augmentation_names(robot, kind)),
                "unit": units[0] if len(set(units)) == 1 else list(units),
                "final": np.asarray(estimates[name].extra[-1]).tolist(),
                "final_sd": np.asarray(estimates[name].sd_extra[-1]).tolist(),
            }
            for name in OBSERVER_NAMES
        }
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
        time.perf_counter() - t0,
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
    which = "inertia only" if pert["perturb"] == "inertia" else "weight too"
    tuned = sorted(result.config.tuned)
    given = f" ({', '.join(tuned)} with the given parameters)" if tuned else ""
    return "\n\n".join(
        [
            table(
                f"Table 2. RMS errors against the real system{given}", result.table2, PAPER_TABLE2
            ),
            table(
                f"Table 3. RMS errors with model mismatch (one draw, seed {pert['seed']}: "
                f"m x {pert['mass_scale']:.4f}, Jm x [{scales}], {which}){given}",
                result.table3,
                PAPER_TABLE3,
            ),
            "Note: the forward-kinematics velocity RMS is ~0.01-0.02 m/s, not the paper's ~0.06: a "
            "first-order 15 Hz low-pass after numerical differentiation gives that for any sample "
            "time from 0.1 to 10 ms (SPEC section 2); the paper's value needs a raw difference at "
            "dt ~ 3.5 ms or a ~100 Hz cutoff.",
        ]
    )
