"""jaxcdpr: state estimation of cable-driven parallel robots in JAX.

Pure-functional dynamics of cable robots in redundant coordinates ``q = [p; theta]`` (projection,
penalty and Udwadia-Kalaba formulations), extended Kalman filters built on them, and the study of
Boschetti et al., "Synthesis of an Extended Kalman Filter for Cable-Driven Parallel Robots".
Nothing here changes JAX's configuration: choose float64 at your entry point with
``jax.config.update("jax_enable_x64", True)``.

The names below are the curated API; everything else lives in the submodules (``cd.kinematics``,
``cd.formulations``, ``cd.ekf``, ``cd.sensors``, ``cd.sweep``, ``cd.tuning``, ...), each one
concept. Names are imported on first use, so ``import jaxcdpr`` is cheap.
"""

from __future__ import annotations

import importlib
import sys
import types

#: ``name -> submodule`` of every top-level name.
_EXPORTS = {
    # the robot
    "Robot": "robot",
    "make_robot": "robot",
    "load_robot": "robot",
    "paper_robot": "robot",
    "RobotFileError": "robot",
    "SensorNoise": "robot",
    "save_robot": "robot",
    "PAPER_START": "robot",
    "PAPER_END": "robot",
    # its model
    "Formulation": "formulations",
    "PenaltyParams": "formulations",
    "BaumgarteParams": "formulations",
    "projection_accel": "formulations",
    "penalty_accel": "formulations",
    "udwadia_kalaba_accel": "formulations",
    "cable_tensions": "formulations",
    "inverse_kinematics": "kinematics",
    "forward_kinematics": "kinematics",
    # the observer
    "ObserverOptions": "options",
    "ObserverParams": "options",
    "default_params": "options",
    "SensorReadings": "measurements",
    "rest_state": "model",
    "split_estimate": "model",
    "FilterState": "filtering",
    "Estimate": "filtering",
    "FilterRun": "filtering",
    "filter_init": "filtering",
    "filter_step": "filtering",
    "filter_run": "filtering",
    "Estimator": "filtering",
    "smoother_run": "smoothing",
    "SmootherRun": "smoothing",
    # simulation, baseline, metrics
    "plan_motion": "motion",
    "simulate": "simulate",
    "SimulationResult": "simulate",
    "check_taut": "simulate",
    "forward_kinematics_baseline": "baselines",
    "rms": "metrics",
    "rms_errors": "metrics",
    "nees": "metrics",
    "nis": "metrics",
    # logs and real use
    "read_log": "logs",
    "iter_log": "logs",
    "write_log": "logs",
    "EstimateWriter": "logs",
    "estimate_log": "estimation",
    # studies
    "sweep": "sweep",
    "draw_models": "sweep",
    "tune": "tuning",
    "save_params": "tuning",
    "load_params": "tuning",
    "identify": "identify",
    "IdentifyResult": "identify",
    "reproduce": "paper",
}

__all__ = sorted(_EXPORTS)

#: Names that are also submodules: importing ``jaxcdpr.simulate`` (``.sweep``, ``.identify``) makes
#: the import system set the package attribute to the module. :class:`_Package` ignores that, so
#: the name stays the function, bound lazily like the others (eager binding imported JAX on
#: ``import jaxcdpr``, e.g. for ``jaxcdpr --help``).
_SHADOWED = frozenset({"simulate", "sweep", "identify"})


class _Package(types.ModuleType):
    """The package's module type: keeps :data:`_SHADOWED` names bound to their functions."""

    def __setattr__(self, name, value):
        if name in _SHADOWED and isinstance(value, types.ModuleType):
            return  # the import system binding the submodule of the same name
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        try:
            return importlib.import_module(f"jaxcdpr.{name}")  # a submodule: cd.kinematics
        except ModuleNotFoundError:
            raise AttributeError(f"module 'jaxcdpr' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(f"jaxcdpr.{module}"), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
