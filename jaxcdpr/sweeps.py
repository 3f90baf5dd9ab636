"""Vectorised Monte-Carlo sensitivity sweeps over the observers' mass model (Table 3, extended).

Each draw is a perturbed robot pytree; one compiled program runs ``jax.vmap`` over a chunk of
draws, and the chunk is split over every device JAX sees with ``jax.shard_map`` (one CPU, several
host devices, several GPUs). Only the RMS errors leave the program: no state or covariance
history is kept for a sweep, so memory is bounded by the chunk size.

On a CPU, XLA runs a vmapped program on one core. To use every core, create one host device per
core *before JAX initialises its backend*::

    import os
    os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count()}")
    import jax

The ``jaxcdpr`` command line does this for you unless ``XLA_FLAGS`` is already set.

``sweep(..., dtype="float32")`` runs the draws in single precision without touching JAX's
configuration: the models, parameters and readings are cast (:func:`cast_floating`) and the
program is traced for float32 arrays (with ``jax_enable_x64`` on, float32 inputs stay float32).
The RMS errors it measures differ from float64's by at most about 1e-3 of themselves on the paper
scenario (``benchmarks/batched.py``, ``docs/performance.md``).

A batch of rigid platforms (SPEC section 6, ``robot.rigid``) runs the error-state filter of
:mod:`jaxcdpr.rigid_observer` (:func:`jaxcdpr.rms_runs.rigid_rms_from_start`): its RMS errors
gain the orientation (rad, the rotation vector of ``R_true R_est^T``) and the angular velocity
(rad/s), keys :func:`jaxcdpr.rms_runs.rms_names`. On a rigid platform ``"inertia"`` and
``"mass"`` scale the inertia tensor with the mass, and ``"attachments"`` moves the platform's
attachment points.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
from collections.abc import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.sharding import PartitionSpec

from jaxcdpr.metrics import coordinate_names
from jaxcdpr.options import ObserverOptions, ObserverParams
from jaxcdpr.platforms import rezeroed
from jaxcdpr.rms_runs import rigid_rms_from_start, rms_from_rest
from jaxcdpr.robot import Robot, scale_masses
from jaxcdpr.simulation import SimulationResult

__all__ = [
    "PERTURBATIONS",
    "perturb_masses",
    "perturb_geometry",
    "perturb_model",
    "draw_models",
    "stack_robots",
    "concat_robots",
    "cast_floating",
    "sweep",
    "summarize",
]


#: The observer model errors a sweep draws (SPEC sections 4 and 6, ``--perturb``;
#: ``"attachments"`` on rigid platforms only).
PERTURBATIONS = ("inertia", "mass", "radius", "exit-points", "attachments")


def perturb_masses(
    robot: Robot, key: Array, spread, *, law: str = "uniform", perturb: str = "inertia"
) -> Robot:
    """One draw of the observer's model: ``m`` and each ``Jm`` scaled independently.

    Args:
      key: a PRNG key.
      spread: relative size of the perturbation.
      law: ``"uniform"`` scales by ``1 + U[0, spread]`` (the paper's Table 3);
        ``"symmetric"`` by ``1 + U[-spread, +spread]``.
      perturb: ``"inertia"`` keeps the weight ``m g`` nominal (the paper's "entries of M");
        ``"mass"`` scales the weight as well (an unknown payload).

    A rigid platform's inertia tensor is scaled by the mass's factor (a positive scalar: it
    stays symmetric positive definite), in both cases: its entries are entries of ``M`` too,
    and a payload spread like the platform adds inertia in proportion. So is its
    ``first_moment`` where it has one (a file's ``centre_of_mass``: the centre stays put);
    ``"inertia"`` then keeps the weight's force nominal, not its moment about the frame's
    origin (scaled with the mass).
    """
    if law not in ("uniform", "symmetric"):
        raise ValueError(f"law: expected 'uniform' or 'symmetric', got {law!r}")
    if perturb not in ("inertia", "mass"):
        raise ValueError(f"perturb: expected 'inertia' or 'mass', got {perturb!r}")
    u = jax.random.uniform(key, (robot.n + 1,), dtype=robot.mass.dtype)
    if law == "symmetric":
        u = 2.0 * u - 1.0
    scales = 1.0 + spread * u
    model = scale_masses(robot, scales[0], scales[1:], keep_weight=perturb == "inertia")
    if robot.rigid:  # a first moment scales too: the centre of mass stays where it was
        first = None if robot.first_moment is None else robot.first_moment * scales[0]
        model = dataclasses.replace(model, inertia=robot.inertia * scales[0], first_moment=first)
    return model


def perturb_geometry(robot: Robot, key: Array, spread, *, perturb: str = "radius") -> Robot:
    """One draw of the observer's geometry (a calibration error); the masses stay nominal.

    Args:
      key: a PRNG key.
      spread: ``"radius"``: relative (every winch radius scaled by ``1 + U[-spread, spread]``,
        independently); ``"exit-points"``, ``"attachments"``: absolute, m (every exit point,
        or every attachment point of a rigid platform in the platform frame, moved by
        ``U[-spread, spread]`` per axis, independently).
      perturb: ``"radius"``, ``"exit-points"`` or ``"attachments"`` (rigid platforms only).

    The lengths at zero reading ``l0`` are recomputed from the moved points and the robot's
    ``home`` (with a rigid platform's home orientation: the rest pose; as a robot file defines
    them: the encoders were zeroed there), so the erroneous model is self-consistent there, as
    a user's miscalibrated file would be.

    Raises:
      ValueError: ``"attachments"`` on a point mass.
    """
    if perturb == "radius":
        u = jax.random.uniform(key, (robot.n,), dtype=robot.mass.dtype, minval=-1.0, maxval=1.0)
        return dataclasses.replace(robot, winch_radius=robot.winch_radius * (1.0 + spread * u))
    if perturb == "exit-points":
        u = jax.random.uniform(key, robot.exit_points.shape, dtype=robot.mass.dtype,
                               minval=-1.0, maxval=1.0)  # fmt: skip
        moved = robot.exit_points + spread * u
        if robot.rigid:
            return rezeroed(robot, dataclasses.replace(robot, exit_points=moved))
        old = jnp.linalg.norm(robot.home - robot.exit_points, axis=-1)
        new = jnp.linalg.norm(robot.home - moved, axis=-1)
        return dataclasses.replace(robot, exit_points=moved, l0=robot.l0 - old + new)
    if perturb == "attachments":
        if not robot.rigid:
            raise ValueError("perturb: 'attachments' needs a rigid platform (attachment points); "
                             "this robot has a point-mass end-effector")  # fmt: skip
        u = jax.random.uniform(key, robot.attachments.shape, dtype=robot.mass.dtype,
                               minval=-1.0, maxval=1.0)  # fmt: skip
        moved = dataclasses.replace(robot, attachments=robot.attachments + spread * u)
        return rezeroed(robot, moved)
    raise ValueError(f"perturb: expected 'radius', 'exit-points' or 'attachments', got {perturb!r}")


def perturb_model(
    robot: Robot, key: Array, spread, *, law: str = "uniform", perturb: str = "inertia"
) -> Robot:
    """One draw of any of :data:`PERTURBATIONS`: :func:`perturb_masses` (``"inertia"``,
    ``"mass"``, with ``law``) or :func:`perturb_geometry` (``"radius"``, ``"exit-points"``,
    ``"attachments"``, always symmetric)."""
    if perturb not in PERTURBATIONS:
        raise ValueError(f"perturb: expected one of {PERTURBATIONS}, got {perturb!r}")
    if perturb in ("inertia", "mass"):
        return perturb_masses(robot, key, spread, law=law, perturb=perturb)
    return perturb_geometry(robot, key, spread, perturb=perturb)


def draw_models(
    robot: Robot,
    key: Array,
    draws: int,
    spread,
    *,
    law: str = "uniform",
    perturb: str = "inertia",
) -> Robot:
    """``draws`` perturbed models as one batched robot (every leaf has a leading ``draws`` axis).

    ``perturb`` is any of :data:`PERTURBATIONS` (:func:`perturb_model`; ``law`` applies to the
    mass ones). Draw ``i`` uses ``jax.random.split(key, draws)[i]``, so a sweep is
    reproducible by seed.
    """
    if draws < 1:
        raise ValueError(f"draws: expected a positive number of draws, got {draws}")
    keys = jax.random.split(key, draws)
    return jax.vmap(lambda k: perturb_model(robot, k, spread, law=law, perturb=perturb))(keys)


def stack_robots(robots: Sequence[Robot]) -> Robot:
    """Stack same-shaped robots into one batched robot (user-supplied model arrays)."""
    if not robots:
        raise ValueError("stack_robots: expected at least one robot")
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *robots)


def concat_robots(a: Robot, b: Robot) -> Robot:
    """Concatenate two batched robots along the draw axis."""
    return jax.tree.map(lambda x, y: jnp.concatenate([x, y]), a, b)


def cast_floating(tree, dtype):
    """``tree`` with every floating-point array leaf cast to ``dtype`` (others unchanged).

    Args:
      tree: any pytree (a :class:`~jaxcdpr.robot.Robot`, batched or not, an
        :class:`~jaxcdpr.options.ObserverParams`, readings).
      dtype: a floating dtype (``"float32"``, ``"float64"``, ``jnp.float32``, ...); ``None``
        returns ``tree`` unchanged.

    Raises:
      ValueError: ``dtype`` is not a floating-point type.
    """
    if dtype is None:
        return tree
    dtype = _floating_dtype(dtype)

    def cast(x):
        if isinstance(x, (jax.Array, np.ndarray)) and jnp.issubdtype(x.dtype, jnp.floating):
            return jnp.asarray(x, dtype)
        return x

    return jax.tree.map(cast, tree)


def _floating_dtype(dtype) -> np.dtype:
    try:
        dt = np.dtype(dtype)
    except TypeError:
        dt = None
    if dt is None or not np.issubdtype(dt, np.floating):
        raise ValueError(f"dtype: expected a floating-point type such as 'float32' or "
                         f"'float64', got {dtype!r}")  # fmt: skip
    return dt


def _batch_size(models: Robot) -> int:
    return int(jax.tree.leaves(models)[0].shape[0])


def _gather(x: Array) -> np.ndarray:
    if jax.process_count() > 1:  # pragma: no cover - multi-host only
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def _draw_rms(model, opts, params, thetas, taus, p_true, v_true, p_start):
    """RMS errors ``[x, y, z, vx, vy, vz]`` of one observer model against the truth (a rigid
    platform: ``p_true``, ``v_true``, ``p_start`` are poses and twists, and the RMS gains the
    orientation and angular velocity, :func:`jaxcdpr.rms_runs.rms_names`)."""
    if model.rigid:  # static: the error-state filter of a rigid platform
        return rigid_rms_from_start(model, opts, params, p_start, thetas, taus, p_true, v_true)
    # Summed in the scan (no stacked outputs): 1.3x faster batched, equal to rounding.
    return rms_from_rest(model, opts, params, p_start, thetas, taus, p_true, v_true)


@functools.lru_cache(maxsize=32)
def _program(opts: ObserverOptions, devices: tuple):
    """The compiled sweep of one observer: vmap over draws, shard_map over devices.

    Cached on the static options and the devices only: the parameters are a traced argument,
    so new ``Q``, ``R`` or formulation values reuse the program.
    """

    def per_draw(model, params, *data):
        return _draw_rms(model, opts, params, *data)

    batched = jax.vmap(per_draw, in_axes=(0,) + (None,) * 6)
    mesh = jax.sharding.Mesh(np.asarray(devices), ("draws",))
    specs = (PartitionSpec("draws"),) + (PartitionSpec(),) * 6
    return jax.jit(
        jax.shard_map(
            batched, mesh=mesh, in_specs=specs, out_specs=PartitionSpec("draws"), check_vma=False
        )
    )


def sweep(
    models: Robot,
    truth: SimulationResult,
    p_start: Array,
    observers: Mapping[str, tuple[ObserverOptions, ObserverParams]],
    *,
    taus: Array | None = None,
    chunk_size: int = 256,
    devices: Sequence | None = None,
    progress: Callable[[int, int], None] | None = None,
    dtype=None,
) -> dict[str, np.ndarray]:
    """RMS errors of each observer for each model in a batch of robots.

    Args:
      models: a batched :class:`~jaxcdpr.robot.Robot` (leading draw axis), e.g. from
        :func:`draw_models` or :func:`stack_robots`.
      truth: the simulated "real system": its encoder readings are the measurements (each
        observer reads its own encoders), its applied torques the inputs, its states the
        reference of the RMS errors.
      p_start: ``(d,)`` where the robot starts at rest; a rigid platform: its start pose
        ``(pose_size,)`` (e.g. ``truth.q[0, :pose_size]``).
      observers: ``{label: (ObserverOptions, ObserverParams)}``, e.g.
        ``{"EKF-P": (opts, default_params(robot, opts, dt))}``; the sample time is
        ``params.dt``. One program is compiled per options (and device set) and reused for
        any parameters (``uk_method="cholesky"`` is about 2.5x faster batched than the SVD
        pseudoinverse and equal while ``J M^-1/2`` has full row rank).
      taus: ``(T, n)`` torques given to the observers instead of ``truth.tau`` (e.g. noisy).
      chunk_size: draws per compiled call (rounded up to a multiple of the device count);
        memory grows with it, speed saturates around a few hundred on a CPU.
      devices: devices to split the draws over; default ``jax.devices()``.
      progress: called as ``progress(done, total)`` after each chunk (chunks of all observers).
      dtype: ``"float32"`` or ``"float64"`` (any floating dtype): the models, the parameters,
        the readings and the truth are cast to it (:func:`cast_floating`) and the filter runs
        in it; ``None`` (default): as given (float64 with ``jax_enable_x64``). JAX's
        configuration is not changed.

    Returns:
      ``{label: (draws, 2 d) array}`` of RMS errors per coordinate (``x, y, z, vx, vy, vz``),
      in ``dtype``; rigid platforms ``(draws, 2 twist_size)``, the orientation (rad) and the
      angular velocity (rad/s) after them (:func:`jaxcdpr.rms_runs.rms_names`).
    """
    if chunk_size < 1:
        raise ValueError(f"chunk_size: expected a positive integer, got {chunk_size}")
    for label, pair in observers.items():
        if not (isinstance(pair, tuple) and len(pair) == 2 and isinstance(pair[0], ObserverOptions)
                and isinstance(pair[1], ObserverParams)):  # fmt: skip
            raise TypeError(
                f"observers[{label!r}]: expected (ObserverOptions, ObserverParams), got "
                f"{type(pair).__name__}"
            )
    if dtype is not None:
        dtype = _floating_dtype(dtype)
    thetas = truth.theta_measured
    taus = truth.tau if taus is None else taus
    devices = list(jax.devices() if devices is None else devices)
    ndev = len(devices)
    total = _batch_size(models)
    chunk = -(-min(chunk_size, total) // ndev) * ndev
    n_chunks = -(-total // chunk)
    d = truth.q.shape[-1] - thetas.shape[-1]
    dv = truth.qd.shape[-1] - thetas.shape[-1]  # twist_size on a rigid platform, else d
    if models.rigid and jnp.shape(p_start) != (d,):
        raise ValueError(f"p_start: expected the start pose ({d},) of this rigid platform, got "
                         f"shape {jnp.shape(p_start)}")  # fmt: skip
    data = (thetas, taus, truth.q[:, :d], truth.qd[:, :dv], jnp.asarray(p_start))
    data = cast_floating(tuple(jnp.asarray(x) for x in data), dtype)
    models = cast_floating(models, dtype)

    host = jax.tree.map(np.asarray, models)  # cut into chunks on the host: copies, no JAX op
    mesh = jax.sharding.Mesh(np.asarray(devices), ("draws",))
    split = jax.sharding.NamedSharding(mesh, PartitionSpec("draws"))
    cast = {label: cast_floating(params, dtype) for label, (_, params) in observers.items()}
    parts = {label: [] for label in observers}
    in_flight = collections.deque()

    def read_oldest():
        label, c, out = in_flight.popleft()
        parts[label].append(_gather(out)[: min(chunk, total - c * chunk)])
        if progress is not None:
            progress(sum(map(len, parts.values())), n_chunks * len(observers))

    # Up to IN_FLIGHT chunks (of every observer, in turn) are dispatched before the oldest is
    # read: the devices run them back to back while the host cuts the next chunks and traces
    # the next observer's program.
    for label, (opts, _) in observers.items():
        run = _program(opts, tuple(devices))
        for c in range(n_chunks):
            batch = jax.device_put(_chunk(host, c, chunk, total), split)
            in_flight.append((label, c, run(batch, cast[label], *data)))
            if len(in_flight) > IN_FLIGHT:
                read_oldest()
    while in_flight:
        read_oldest()
    return {label: np.concatenate(p) for label, p in parts.items()}


#: Chunks a sweep dispatches ahead of the one it reads (bounds the memory held in flight).
IN_FLIGHT = 1


def _chunk(host: Robot, c: int, chunk: int, total: int) -> Robot:
    """Chunk ``c`` (``chunk`` draws) of the ``total`` host (NumPy) models, padded with the last
    draw: a NumPy copy, the same numbers."""
    idx = np.minimum(np.arange(c * chunk, (c + 1) * chunk), total - 1)
    return jax.tree.map(lambda x: x[idx], host)


def summarize(
    rms_draws: np.ndarray, d: int | None = None, *, names: Sequence[str] | None = None
) -> dict[str, dict[str, float]]:
    """Mean, median, 95th percentile and worst RMS per coordinate over the draws.

    ``d`` (2 planar, 3 spatial) defaults to half the number of columns of ``rms_draws``;
    ``names``: the RMS object's keys instead (a rigid platform's,
    :func:`jaxcdpr.rms_runs.rms_names`).

    Returns:
      ``{"mean": RMS, "median": RMS, "p95": RMS, "max": RMS}`` with SPEC's RMS objects.
    """
    rms_draws = np.asarray(rms_draws)
    if names is not None:
        keys = tuple(names)
    else:
        keys = coordinate_names(rms_draws.shape[-1] // 2 if d is None else d)
    stats = {
        "mean": np.mean(rms_draws, axis=0),
        "median": np.median(rms_draws, axis=0),
        "p95": np.percentile(rms_draws, 95, axis=0),
        "max": np.max(rms_draws, axis=0),
    }
    return {s: {k: float(v) for k, v in zip(keys, vals, strict=True)} for s, vals in stats.items()}
