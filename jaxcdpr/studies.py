"""Studies beyond the paper on its scenario: model-error sweeps and tuning (SPEC section 4).

:func:`sweep_study` turns Table 3's single draw into a distribution over many perturbed
observer models (:func:`jaxcdpr.sweep.sweep`); :func:`tuning_study` tunes the observers by
gradient on the paper's motion and checks them on a held-out one (:func:`jaxcdpr.tuning.tune`).
Both use the paper's scenario (:class:`jaxcdpr.paper.StudyConfig`, SPEC section 2); data flow
one way: this module imports :mod:`jaxcdpr.paper`, never the reverse.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxcdpr.metrics import coordinate_names
from jaxcdpr.motion import plan_motion
from jaxcdpr.options import OBSERVER_NAMES
from jaxcdpr.paper import (
    PAPER_TABLE3,
    VALIDATION_END,
    StudyConfig,
    measured_torques,
    simulate_paper_motion,
)
from jaxcdpr.robot import PAPER_START, Robot, paper_robot
from jaxcdpr.simulate import check_taut, simulate
from jaxcdpr.sweep import concat_robots, draw_models, stack_robots, summarize, sweep
from jaxcdpr.tuning import (
    motion_data,
    natural_history,
    natural_params,
    rms_per_coordinate,
    tune,
)

__all__ = ["sweep_study", "tuning_study", "VALIDATION_END"]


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

    The nominal model runs in the same compiled program (as draw 0). The observers are those
    of ``config`` (its options, and its tuned or scenario parameters). With ``estimate``
    (``"payload"`` or ``"force"``) the plain observers run, and the same draws also run through
    the augmented ones, reported under ``"augmented"``; with ``estimate=None`` the observers
    estimate what ``config.augment`` says. Returns SPEC section 4's sweep object:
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
        rms = sweep(
            models, truth, jnp.asarray(PAPER_START),
            config.observers(robot, observers, augment=augment),
            taus=measured_torques(truth, config), chunk_size=chunk_size, progress=chunk_progress,
        )  # fmt: skip
        table = {"nominal": {n: dict(zip(keys, map(float, rms[n][0]), strict=True))
                             for n in observers}}  # fmt: skip
        table.update({name: summarize(rms[name][1:], robot.d) for name in observers})
        return table

    out = {"draws": draws, "perturb": perturb, "spread": spread, "law": law, "seed": seed}
    out.update(run(config.augment if estimate is None else "none"))
    if estimate not in (None, "none"):
        progress(f"the same draws with the augmented observers (estimate {estimate})")
        out["augmented"] = {"estimate": estimate, **run(estimate)}
    out["devices"] = [str(d) for d in devices]
    out["paper_table3"] = PAPER_TABLE3
    out["seconds"] = time.perf_counter() - start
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
) -> dict:
    """Tune EKF-P and EKF-UK on the paper's motion and check them on a held-out one.

    Training: the paper's motion, ``draws`` observer models with Table 3's law (seed ``seed``).
    Validation: a different motion (to :data:`VALIDATION_END`) and different draws
    (seed ``seed + 1``). Also reported: Table 2's case (nominal model, paper's motion) with the
    tuned parameters. Tuning starts from ``config``'s parameters (tuned or the scenario's).

    Returns:
      ``{name: {"before": {"train": RMS, "validation": RMS}, "after": {...},
      "paper_motion_after": RMS, "params": {...}, "losses": [...], "history": {...},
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
    val_models = draw_models(robot, jax.random.fold_in(key, 1), draws, config.spread,
                             perturb=perturb)  # fmt: skip
    nominal = stack_robots([robot])

    def table(opts, params, models, data):
        values = np.mean(np.asarray(rms_per_coordinate(opts, params, models, data)), axis=0)
        return dict(zip(keys, map(float, values), strict=True))

    out = {}
    for name, (opts, p0) in config.observers(robot, observers).items():
        before = {"train": table(opts, p0, train_models, train),
                  "validation": table(opts, p0, val_models, val)}  # fmt: skip
        progress(f"tuning {name}: {steps} Adam steps on {draws} perturbed models ({perturb})")
        result = tune(
            opts, p0, train_models, train, steps=steps, learning_rate=learning_rate,
            trainable=trainable, loss=loss,
            progress=None if step_progress is None else step_progress(name),
        )  # fmt: skip
        after = {"train": table(opts, result.params, train_models, train),
                 "validation": table(opts, result.params, val_models, val)}  # fmt: skip
        out[name] = {
            "before": before,
            "after": after,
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
