"""Identifying the robot from a log: its physical parameters by gradient through the filter.

The observer's model is the robot file; when the file is wrong (winch friction it does not
list, a payload, worn radii, exit points measured off) the innovations show it. Here the
whole filter run is differentiated with respect to the robot's physical leaves (friction,
mass, motor inertias, winch radii, exit points) and those are fitted by optax (L-BFGS by
default), the observer itself (EKF-P, its default parameters from the initial robot) held
fixed but for a second stage that sharpens its process noise. Loss: the innovations' negative
log-likelihood (no ground truth needed), or with a reference trajectory the squared
position/velocity error in the units of :func:`jaxcdpr.tuning.loss_scales`.

The log's tail is held out and reported before and after; each parameter gets an
approximate standard deviation from the curvature of the loss at the optimum, and a
parameter the log cannot inform (near-zero curvature at the start) is not moved at all.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array

from jaxcdpr.estimation import locate_start
from jaxcdpr.filtering import filter_init, filter_run, run_from_rest
from jaxcdpr.inertia_tensor import realisable
from jaxcdpr.kinematics import forward_kinematics
from jaxcdpr.log_studies import training_rows
from jaxcdpr.logs import Log
from jaxcdpr.metrics import coordinate_names, rms
from jaxcdpr.model import split_estimate
from jaxcdpr.options import ObserverOptions, ObserverParams, default_params
from jaxcdpr.platforms import centre_inertia, pose_forward_kinematics
from jaxcdpr.rigid_observer import rigid_state, split_rigid_state
from jaxcdpr.robot import Robot
from jaxcdpr.robot_parameters import (
    ATTACHMENT_SCALE,
    EXIT_POINT_SCALE,
    FRICTION_CORNER,
    IDENTIFIABLE,
    RIGID_ONLY,
    check_what,
    kind_values,
    make_transform,
    natural_scales,
    parameter_names,
    parameter_values,
    with_values,
)
from jaxcdpr.tuning import loss_scales

__all__ = [
    "IDENTIFIABLE",
    "RIGID_ONLY",
    "MIN_CURVATURE",
    "EXIT_POINT_SCALE",
    "ATTACHMENT_SCALE",
    "FRICTION_CORNER",
    "Q_SCALES",
    "ParameterEstimate",
    "IdentifyResult",
    "parameter_names",
    "identify",
]

#: A parameter is informed by a log when moving it by its scale ``s`` raises the train loss
#: (the total NLL, or the least-squares equivalent) by more than 2, i.e. its curvature
#: ``H_ii s^2 > 4``: alone, the log would pin it to a standard deviation below ``s / 2``.
MIN_CURVATURE = 4.0

#: The stages of the fit, as factors on the observer's process noise ``Q``: first the
#: default ``Q`` (an unmodelled acceleration of 7 % of ``g``: an observer that tolerates the
#: initial robot's errors), then a hundredth of it (an observer that trusts its model, whose
#: likelihood sees the remaining errors sharply), from the first stage's result. Measured on
#: a 2 s friction log of the paper robot (3 legs, 1 kHz; friction 0.12 N m and 0.01 N m s/rad
#: not in the robot file): the default ``Q`` alone leaves Coulomb coefficients 0.095-0.125 N m
#: and one viscous coefficient 3x too large; ``Q / 100`` alone brings every coefficient within
#: 3 % (viscous 9 %) but from a worse start (5 % mass error, inertias fitted too) loses a
#: winch's inertia to zero; ``Q / 1000`` is no better. The reported losses use ``params``.
Q_SCALES = (1.0, 0.01)

#: Steps of forward kinematics that re-locate the start for each candidate robot (from the
#: start located once for the initial robot): the start moves with radii and exit points.
_FK_STEPS = 3

#: L-BFGS stops when an iteration lowers the train loss by less than this, in units of
#: log-likelihood (the whitened objective's; a standard deviation is worth 0.5).
_TOLERANCE = 1e-6


class ParameterEstimate(NamedTuple):
    """One identified parameter, in natural units (SI).

    Attributes:
      before: the initial robot's value.
      after: the identified value (``before`` when not informed).
      sd: approximate standard deviation at the optimum from the curvature (``nan`` when
        not informed or where the curvature is not positive definite); see :func:`identify`.
      informed: whether the log informs it (its curvature at the start passed
        :data:`MIN_CURVATURE`); a parameter that is not keeps its value.
      scale: the parameter's scale ``s`` (the curvature test's and the optimizer's unit).
    """

    before: float
    after: float
    sd: float
    informed: bool
    scale: float


class IdentifyResult(NamedTuple):
    """What :func:`identify` found.

    Attributes:
      robot: the identified :class:`~jaxcdpr.robot.Robot` (:func:`jaxcdpr.robot_writer.save_robot`
        writes it as a robot file).
      parameters: ``{name: ParameterEstimate}`` in the order of :func:`parameter_names`.
      loss: ``"nll"`` (the innovations') or ``"rms"`` (the error against the reference).
      before, after: ``{"train": V, "validation": V}`` of the initial and the identified robot,
        from one filter run over the whole log split at its training rows: ``V`` an RMS object
        ``{"x": .., "vz": ..}`` (m, m/s; ``"rms"``) or ``{"nll": ..}`` (per row).
      losses: the objective per train row (the NLL, or the mean square of the normalised
        errors) at each optimizer iteration of every stage (the stages' ``Q`` differ, so it
        jumps between them).
      rows: ``{"train": .., "validation": ..}`` row counts.
      seconds: wall time of :func:`identify`, compilation included.
    """

    robot: Robot
    parameters: dict
    loss: str
    before: dict
    after: dict
    losses: np.ndarray
    rows: dict
    seconds: float

    def as_json(self) -> dict:
        """The SPEC section 4 object, ``{"parameters": {name: {"before", "after", "sd",
        "informed"[, "note"]}}, "before": {"train": V, "validation": V}, "after": {..},
        "seconds": ..}``, plus ``"loss"``, ``"rows"`` and ``"losses"``. ``sd`` is ``None``
        (JSON ``null``) where it is not a number; a parameter the log does not inform has
        ``"informed": false`` and ``"note": "not informed by this log"``."""
        params = {}
        for name, p in self.parameters.items():
            sd = p.sd if math.isfinite(p.sd) else None
            entry = {"before": p.before, "after": p.after, "sd": sd, "informed": p.informed}
            if not p.informed:
                entry["note"] = "not informed by this log"
            params[name] = entry
        return {
            "parameters": params,
            "before": self.before,
            "after": self.after,
            "seconds": self.seconds,
            "loss": self.loss,
            "rows": self.rows,
            "losses": np.asarray(self.losses).tolist(),
        }


class FitSpec(NamedTuple):
    """What changes the program (static, hashable): the parameters fitted, the loss, the
    observer, whether the start is re-located for each candidate robot."""

    what: tuple[str, ...]
    loss: str
    opts: ObserverOptions
    relocate: bool


class FitData(NamedTuple):
    """The training rows and what the loss needs (a pytree of arrays).

    Attributes: ``thetas (T, ne)``, ``taus (T, n)``, ``theta_first (ne,)`` the first complete
    reading, ``p_located (d,)`` the start located for the initial robot, ``p_ref, v_ref (T,
    d)`` the reference (zeros for the NLL), ``units (2,)`` of position and velocity errors.
    """

    thetas: Array
    taus: Array
    theta_first: Array
    p_located: Array
    p_ref: Array
    v_ref: Array
    units: Array


def _start(spec: FitSpec, model: Robot, data: FitData) -> Array:
    if not spec.relocate:
        return data.p_located
    if model.rigid:  # the pose (NaN marks the motors without an encoder)
        enc = spec.opts.encoders
        theta = data.theta_first
        if enc != tuple(range(model.n)):
            theta = jnp.full((model.n,), jnp.nan, theta.dtype).at[jnp.asarray(enc)].set(theta)
        return pose_forward_kinematics(model, theta, data.p_located, iterations=_FK_STEPS).pose
    return forward_kinematics(
        model, data.theta_first, data.p_located, iterations=_FK_STEPS, encoders=spec.opts.encoders
    )


def _run_observer(model: Robot, opts, params, start, thetas, taus, *, checkpoint=False):
    """The observer's run from rest at ``start`` (a position; a rigid platform's pose: the
    error-state filter of :mod:`jaxcdpr.rigid_observer` from :func:`rigid_state`)."""
    if not model.rigid:
        return run_from_rest(model, opts, params, start, thetas, taus, checkpoint=checkpoint)
    state = filter_init(model, opts, params, rigid_state(model, start))
    return filter_run(model, opts, params, state, thetas, taus, checkpoint=checkpoint)[1]


def _split(model: Robot, means: Array):
    """``(qd, q)`` of stacked means: the velocities (a platform's ``[twist; thetad]``) and the
    coordinates (``[pose; theta]``); both start with the position's ``d`` entries."""
    parts = split_rigid_state(model, means) if model.rigid else split_estimate(model, means)
    return parts[0], parts[1]


def total_loss(z: Array, spec: FitSpec, robot: Robot, params, data: FitData) -> Array:
    """The total train loss at parameters ``z`` (natural units): the NLL of the innovations,
    or the sum of squares of the normalised position and velocity errors."""
    model = with_values(robot, spec.what, z)
    run = _run_observer(
        model, spec.opts, params, _start(spec, model, data), data.thetas, data.taus, checkpoint=True
    )
    if spec.loss == "nll":
        return -jnp.sum(run.log_likelihood)
    d = robot.d
    qd, q = _split(model, run.means)
    e_p = (q[:, :d] - data.p_ref) / data.units[0]
    e_v = (qd[:, :d] - data.v_ref) / data.units[1]
    return jnp.sum(e_p**2) + jnp.sum(e_v**2)


@functools.partial(jax.jit, static_argnums=1)
def _curvature(z: Array, spec: FitSpec, robot: Robot, params, data: FitData):
    """``(value, gradient, Hessian)`` of :func:`total_loss` at ``z`` (forward over reverse)."""

    def grad_and_aux(z):
        value, grad = jax.value_and_grad(total_loss)(z, spec, robot, params, data)
        return grad, (value, grad)

    hessian, (value, grad) = jax.jacfwd(grad_and_aux, has_aux=True)(z)
    return value, grad, hessian


def _objective(w, spec, robot, params, data, tr, u_start, whiten, info):
    """The loss the optimizer sees: the total in units of information (over ``info``), at
    ``u = u_start + whiten @ w``."""
    return total_loss(tr.to_natural(u_start + whiten @ w), spec, robot, params, data) / info


@functools.partial(jax.jit, static_argnums=(2, 3))
def _optimizer_step(w, state, spec, opt, *args):
    def fun(w):
        return _objective(w, spec, *args)

    value, grad = optax.value_and_grad_from_state(fun)(w, state=state)
    updates, state = opt.update(grad, state, w, value=value, grad=grad, value_fn=fun)
    return optax.apply_updates(w, updates), state, value


@functools.lru_cache(maxsize=1)
def _lbfgs() -> optax.GradientTransformationExtraArgs:
    # One object, so that the compiled optimizer step is reused across calls.
    return optax.lbfgs()


@functools.partial(jax.jit, static_argnums=1)
def _run(model: Robot, opts: ObserverOptions, params, p_start, thetas, taus):
    return _run_observer(model, opts, params, p_start, thetas, taus)


def _split_metrics(spec, model, params, p_start, thetas, taus, reference, split):
    """``{"train": V, "validation": V}`` of one filter run of ``model`` over the whole log,
    and the run (``V`` as :class:`IdentifyResult`)."""
    run = _run(model, spec.opts, params, p_start, thetas, taus)
    d = model.d
    out = {}
    for part, rows in (("train", slice(0, split)), ("validation", slice(split, None))):
        if spec.loss == "rms":
            qd, q = _split(model, run.means)
            values = jnp.concatenate(
                [rms(q[rows, :d] - reference[0][rows]), rms(qd[rows, :d] - reference[1][rows])]
            )
            out[part] = dict(zip(coordinate_names(d), map(float, values), strict=True))
        else:
            out[part] = {"nll": float(-np.mean(np.asarray(run.log_likelihood)[rows]))}
    return out, run


def _whitening(h, scales, free, tr, u) -> np.ndarray | None:
    """The map ``(P, P)`` from the optimizer's ``w`` to ``u``: along the combinations of the
    informed parameters ``free`` that the log informs (eigenvectors of the scaled curvature
    ``H_ij s_i s_j`` above :data:`MIN_CURVATURE`), each scaled by its curvature, so that the
    optimizer sees a problem close to the identity's and cannot wander along a flat
    combination; carried to ``u`` by ``dz/du`` at ``u``. Zero where the log informs nothing,
    so that the shapes (the compiled step) depend only on what is fitted. ``None`` if the
    log informs nothing."""
    scaled = (scales[:, None] * h * scales[None, :])[np.ix_(free, free)]
    eig, vec = np.linalg.eigh(0.5 * (scaled + scaled.T))
    keep = eig > MIN_CURVATURE
    if not keep.any():
        return None
    out = np.zeros((len(scales), len(scales)))
    if tr.elementwise:
        dz = np.asarray(jax.jvp(tr.to_natural, (u,), (jnp.ones_like(u),))[1])[free]
        out[np.ix_(free, np.flatnonzero(keep))] = (scales[free] / dz)[:, None] * vec[:, keep]
    else:  # an inertia tensor's block: du = (dz/du)^-1 dz (block diagonal, invertible)
        dz_du = np.asarray(jax.jacfwd(tr.to_natural)(u))
        directions = np.zeros((len(scales), int(keep.sum())))
        directions[free] = scales[free][:, None] * vec[:, keep]
        out[:, np.flatnonzero(keep)] = np.linalg.solve(dz_du, directions)
    out[:, np.flatnonzero(keep)] /= np.sqrt(eig[keep])
    return out


def _sd_from_information(information: np.ndarray) -> np.ndarray:
    """``sqrt(diag(I^-1))`` of a curvature in units of information; ``nan`` for a parameter
    with a share in a direction of non-positive curvature (no minimum there, or a combination
    of parameters the log does not inform)."""
    w, v = np.linalg.eigh(0.5 * (information + information.T))
    ok = w > 1e-12 * max(float(np.max(np.abs(w))), 1e-300)
    var = np.sum(v[:, ok] ** 2 / w[ok], axis=1)
    flat = np.any(np.abs(v[:, ~ok]) > 1e-6, axis=1)
    return np.where(flat, np.nan, np.sqrt(var))


def _checked_inputs(robot: Robot, thetas, taus, what, validation, steps, encoders):
    """:func:`identify`'s arguments checked: ``(what, encoders, thetas, taus, split)`` with
    ``thetas``, ``taus`` as float NumPy arrays and ``split`` the number of train rows; raises
    ValueError as :func:`identify` documents."""
    what = check_what(what, robot)
    if not 0.0 < validation < 1.0:
        raise ValueError(f"validation: expected a fraction in (0, 1), got {validation}")
    if steps < 0:
        raise ValueError(f"steps: expected a non-negative integer, got {steps}")
    enc = tuple(range(robot.n)) if encoders is None else tuple(int(i) for i in encoders)
    thetas = np.asarray(thetas, dtype=float)
    taus = np.asarray(taus, dtype=float)
    rows = thetas.shape[0]
    if thetas.shape != (rows, len(enc)) or taus.shape != (rows, robot.n):
        raise ValueError(
            f"thetas, taus: expected ({rows}, {len(enc)}) and ({rows}, {robot.n}), "
            f"got {thetas.shape} and {taus.shape}"
        )
    split = training_rows(rows, validation)
    for kind in set(what) & {"mass", "inertia", "radius"}:
        value = np.asarray(kind_values(robot, kind))
        if not np.all(value > 0):
            raise ValueError(
                f"{kind}: expected positive values to identify (fitted through "
                f"their logarithms), got {value.tolist()}"
            )
    inertia = None if not robot.rigid else centre_inertia(robot)  # about the centre of mass
    if "inertia-tensor" in what and not (
        float(inertia) > 0 if robot.d == 2 else realisable(inertia)
    ):
        raise ValueError(
            "inertia-tensor: expected a realisable inertia tensor to identify (symmetric, "
            "positive definite, its principal moments obeying the triangle inequality "
            f"strictly), got {np.asarray(inertia).tolist()}"
        )
    return what, enc, thetas, taus, split


def _torque_and_speed_scales(robot: Robot, taus: np.ndarray, run0, split: int):
    """The scales of the friction parameters: the RMS torque of each winch over the train rows
    (its weight share if none) and the RMS winch speed the initial observer (``run0``)
    estimates (at least the Coulomb law's speed)."""
    torque_scale = np.sqrt(np.mean(taus[:split] ** 2, axis=0))
    weight = float(robot.mass) * float(jnp.linalg.norm(robot.gravity)) / robot.n
    torque_scale = np.where(torque_scale > 0, torque_scale, weight * np.asarray(robot.winch_radius))
    omega = np.asarray(_split(robot, run0.means)[0])[:split, robot.twist_size :]
    speed_scale = np.maximum(np.sqrt(np.mean(omega**2, axis=0)), np.asarray(robot.friction_speed))
    return torque_scale, speed_scale


def identify(
    robot: Robot,
    thetas,
    taus,
    dt,
    *,
    what: Sequence[str] = ("friction",),
    truth=None,
    validation: float = 0.3,
    steps: int = 50,
    encoders: Sequence[int] | None = None,
    p_start=None,
    params: ObserverParams | None = None,
    q_scales: Sequence[float] = Q_SCALES,
    optimizer: optax.GradientTransformation | None = None,
    progress: Callable[[int, int, float], None] | None = None,
    quantization: str | None = None,
) -> IdentifyResult:
    """Fit physical parameters of the robot to a log by gradient through the whole filter.

    The observer is EKF-P with ``params`` (default :func:`jaxcdpr.options.default_params` of
    the initial robot at ``dt``; held fixed: only the robot changes), no innovation gate,
    started at rest at the forward kinematics of the first complete reading (re-located for
    each candidate robot, so radii and exit points move the start with them). Training uses
    the first ``1 - validation`` of the rows; the reported figures of both parts come from one
    run over the whole log of the observer with ``params``.

    Loss: without ``truth``, the innovations' negative log-likelihood per train row; with
    ``truth = (p, v)`` (``(T, d)`` each, m and m/s), the mean square of the position and
    velocity errors in the units of :func:`jaxcdpr.tuning.loss_scales` (1e-4 m and 1e-3 m/s on
    the paper robot at 1 ms). The fit runs in stages, one per entry of ``q_scales``, with the
    observer's ``Q`` scaled by it, each from the last one's result (:data:`Q_SCALES`: the
    default ``Q``, then ``Q / 100``). In each, the optimizer (``optax.lbfgs()`` by default;
    ``steps`` caps its iterations, it stops earlier when an iteration gains less than 1e-6 of
    log-likelihood) runs on unconstrained values: logs of ``m``, ``Jm_i``, ``r_i`` (``z = z0
    e^u``); for friction ``z = s eps softplus(u / eps)`` (:data:`FRICTION_CORNER`: linear
    above a small corner, zero reachable); exit points additive, ``z = z0 + s u`` (their
    ``l0`` moving with them, as :func:`jaxcdpr.sweeps.perturb_geometry`; a rigid platform's
    attachments too); a spatial platform's inertia tensor through the Cholesky factor of its
    second moment of mass (:mod:`jaxcdpr.inertia_tensor`: it stays realisable; its entries
    informed together). A rigid robot runs the error-state EKF-P of
    :mod:`jaxcdpr.rigid_observer` from rest at the located pose; ``truth`` is then its
    position and velocity, and ``mass`` scales its inertia tensor with it. It moves only the
    combinations the log informs (eigenvectors of the scaled curvature ``H_ij s_i s_j`` above
    :data:`MIN_CURVATURE`), each whitened by its curvature.

    Scales ``s``: friction ``c_i``: the RMS torque of winch ``i`` over the train rows;
    ``b_i``: that over the RMS winch speed the initial observer estimates (at least
    ``friction_speed``); ``m``, ``Jm_i``, ``r_i``: their initial values; exit points
    :data:`EXIT_POINT_SCALE` times the robot's size.

    Curvature: ``H``, the Hessian of the total train loss (of the observer with ``params``)
    in natural units at the result. For the NLL, the total NLL itself: ``sd =
    sqrt(diag(H^-1))`` (the inverse observed Fisher information). For the error loss, the
    nonlinear least-squares form: with ``S`` the sum of squares of the ``N`` normalised
    errors and ``P`` parameters, ``sigma^2 = S / (N - P)`` and ``cov = 2 sigma^2 H^-1`` (``H
    = 2 J^T J`` near the optimum). Both take successive rows as independent, so they would be
    optimistic where the errors are correlated in time. ``sd`` is ``nan`` where ``H`` is not
    positive definite along a combination with the parameter. Before fitting, a parameter
    whose curvature at the start, in units of information like the ``sd`` (``H_ii`` or
    ``H_ii / (2 sigma^2)``), is below :data:`MIN_CURVATURE` ``/ s^2`` is not informed by the
    log: it keeps its value and gets no ``sd``.

    Args:
      robot: the initial robot (e.g. the robot file).
      thetas: ``(T, ne)`` encoder angles of the motors in ``encoders`` (default all), rad; NaN:
        missing.
      taus: ``(T, n)`` motor torques, N m.
      dt: sample time, s.
      what: entries of :data:`IDENTIFIABLE`.
      truth: ``None`` (NLL loss) or reference ``(p, v)`` arrays ``(T, d)``.
      validation: the fraction of the rows held out at the end, in ``(0, 1)``.
      steps: optimizer iterations at most, per stage.
      encoders: the 0-based motors ``thetas`` holds (default all).
      p_start: ``(d,)`` where the robot starts at rest (default: located by forward
        kinematics as ``jaxcdpr estimate`` does; :func:`jaxcdpr.estimation.locate_start`).
      params: the observer's parameters (EKF-P's, over ``encoders``; e.g. tuned ones), held
        fixed; default :func:`jaxcdpr.options.default_params` of ``robot`` at ``dt``.
      q_scales: the stages of the fit: factors on the process noise ``Q`` of ``params``, each
        stage starting from the last one's result (:data:`Q_SCALES`).
      optimizer: another optax transformation (e.g. ``optax.adam(0.05)``; then ``steps`` all
        run).
      progress: called as ``progress(iteration, iterations at most, objective per row)``.
      quantization: the observer's :attr:`jaxcdpr.ObserverOptions.quantization`
        (``"white"``, ``"dwell"``; ``None``: dwell on a rigid platform, white on a point mass).

    Returns:
      :class:`IdentifyResult`.

    Raises:
      ValueError: for an unknown ``what``, ``validation`` outside ``(0, 1)``, too few rows
        (``jaxcdpr.tuning.ValidationSplitError``), a zero mass, inertia or radius to fit by
        its logarithm, or shapes that do not match.
      jaxcdpr.estimation.StartNotLocatedError: when the start cannot be located.
    """
    t_start = time.perf_counter()
    what, enc, thetas, taus, split = _checked_inputs(
        robot, thetas, taus, what, validation, steps, encoders
    )
    dtype = robot.mass.dtype
    rows = thetas.shape[0]
    loss = "nll" if truth is None else "rms"
    zeros = jnp.zeros((rows, robot.d), dtype)
    reference = (zeros, zeros)
    if truth is not None:
        reference = tuple(jnp.asarray(np.asarray(a, float), dtype) for a in truth)
        if len(reference) != 2 or any(a.shape != (rows, robot.d) for a in reference):
            raise ValueError(f"truth: expected (p, v), each ({rows}, {robot.d})")
    opts = ObserverOptions(formulation="penalty", encoders=enc, quantization=quantization)
    spec = FitSpec(what, loss, opts, p_start is None)
    params = default_params(robot, opts, dt) if params is None else params
    if p_start is None:
        log = Log(np.arange(rows) * float(dt), thetas, taus, enc, float(dt), 2)
        p_located = locate_start(robot, log)
    else:
        p_located = jnp.asarray(p_start, dtype)
    complete = np.flatnonzero(np.all(np.isfinite(thetas), axis=1))
    first = int(complete[0]) if complete.size else 0
    units = jnp.asarray(loss_scales(robot, params.dt), dtype)
    thetas_j, taus_j = jnp.asarray(thetas, dtype), jnp.asarray(taus, dtype)
    data = FitData(
        thetas_j[:split],
        taus_j[:split],
        jnp.asarray(thetas[first], dtype),
        p_located,
        reference[0][:split],
        reference[1][:split],
        units,
    )
    before, run0 = _split_metrics(
        spec, robot, params, _start(spec, robot, data), thetas_j, taus_j, reference, split
    )

    names = parameter_names(robot, what)
    scales = natural_scales(robot, what, *_torque_and_speed_scales(robot, taus, run0, split))
    z_before = parameter_values(robot, what)
    tr = make_transform(robot, what, z_before, scales)
    count = split * 2 * robot.d  # normalised errors in the sum of squares

    def curvature(z, stage_params):
        # The gradient and Hessian in units of information (a log-likelihood): the NLL is
        # one; a sum of squares S over 2 sigma^2, sigma^2 = S / (N - P) (its least-squares
        # model's likelihood). Returns the loss, them and that unit.
        value, grad, hessian = _curvature(z, spec, robot, stage_params, data)
        unit = 1.0 if loss == "nll" else 2.0 * float(value) / max(count - len(names), 1)
        return float(value), np.asarray(grad) / unit, np.asarray(hessian) / unit, unit

    u = tr.start()
    stages = [dataclasses.replace(params, Q=params.Q * f) for f in q_scales]
    h = curvature(tr.to_natural(u), stages[0])[2]
    informed = np.diag(h) * scales**2 > MIN_CURVATURE
    if not tr.elementwise:  # the inertia tensor moves as one (it stays realisable)
        block = np.asarray(tr.tensor)
        informed[block] = informed[block].any()
    free = np.flatnonzero(informed)
    per_row = split if loss == "nll" else count
    opt = optax.with_extra_args_support(_lbfgs() if optimizer is None else optimizer)
    losses, done, total_steps = [], 0, steps * len(stages)
    for number, stage in enumerate(stages):
        _, _, h, info = curvature(tr.to_natural(u), stage)
        whiten = _whitening(h, scales, free, tr, u)
        if whiten is None or steps == 0:
            continue
        args = (robot, stage, data, tr, u, jnp.asarray(whiten, dtype), info)
        w = jnp.zeros(len(names), dtype)
        # Strongly typed (the update returns strong types: one compilation, not two).
        state = jax.tree.map(lambda x: jnp.asarray(x).astype(jnp.asarray(x).dtype), opt.init(w))
        previous = math.inf
        for _ in range(steps):
            w, state, value = _optimizer_step(w, state, spec, opt, *args)
            losses.append(float(value) * info / per_row)
            done += 1
            if progress is not None:
                progress(done, total_steps, losses[-1])
            if optimizer is None and previous - float(value) < _TOLERANCE:
                break
            previous = float(value)
        u = u + jnp.asarray(whiten, dtype) @ w
        done = (number + 1) * steps
    z_after = np.where(informed, np.asarray(tr.to_natural(u)), np.asarray(z_before))
    sd = np.full(len(names), np.nan)
    if free.size:
        # The curvature of the reported loss (the observer with ``params``): that of the
        # sharpened stage (Q / 100) measured 8x overconfident (errors up to 9 of its sd).
        h = curvature(jnp.asarray(z_after, dtype), params)[2]
        sd[free] = _sd_from_information(h[np.ix_(free, free)])
    identified = with_values(robot, what, jnp.asarray(z_after, dtype))
    after, _ = _split_metrics(
        spec, identified, params, _start(spec, identified, data), thetas_j, taus_j, reference, split
    )
    table = {
        name: ParameterEstimate(
            float(z_before[i]), float(z_after[i]), float(sd[i]), bool(informed[i]), float(scales[i])
        )
        for i, name in enumerate(names)
    }
    return IdentifyResult(
        identified,
        table,
        loss,
        before,
        after,
        np.asarray(losses),
        {"train": split, "validation": rows - split},
        time.perf_counter() - t_start,
    )
