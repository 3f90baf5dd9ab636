"""jaxcdpr: state estimation of cable-driven parallel robots in JAX.

Pure-functional dynamics of cable robots in redundant coordinates ``q = [p; theta]`` (projection,
penalty and Udwadia-Kalaba formulations), extended Kalman filters built on them, and the study of
Boschetti et al., "Synthesis of an Extended Kalman Filter for Cable-Driven Parallel Robots".
Nothing here changes JAX's configuration: choose float64 at your entry point with
``jax.config.update("jax_enable_x64", True)``.

The names below are the curated API; everything else lives in the submodules (``cd.kinematics``,
``cd.formulations``, ``cd.ekf``, ``cd.encoders``, ``cd.sweeps``, ``cd.tuning``, ...), each one
concept. Names are imported on first use, so ``import jaxcdpr`` is cheap.
"""

from __future__ import annotations

import importlib

#: ``name -> submodule`` of every top-level name.
_EXPORTS = {
    # the robot
    "Robot": "robot",
    "make_robot": "robot",
    "load_robot": "robot_files",
    "paper_robot": "robot",
    "RobotFileError": "robot_files",
    "SensorNoise": "robot_files",
    "save_robot": "robot_writer",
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
    "simulate": "simulation",
    "SimulationResult": "simulation",
    "check_taut": "simulation",
    "forward_kinematics_baseline": "baselines",
    "rms": "metrics",
    "rms_errors": "metrics",
    "nees": "metrics",
    "nis": "metrics",
    # logs and real use
    "read_log": "logs",
    "iter_log": "logs",
    "write_log": "log_writers",
    "EstimateWriter": "log_writers",
    "estimate_log": "estimation",
    # studies
    "sweep": "sweeps",
    "draw_models": "sweeps",
    "tune": "tuning",
    "save_params": "tuning",
    "load_params": "tuning",
    "identify": "identification",
    "IdentifyResult": "identification",
    "reproduce": "paper",
}

__all__ = sorted(_EXPORTS)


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
