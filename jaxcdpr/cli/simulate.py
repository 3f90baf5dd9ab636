"""``jaxcdpr simulate``: a robot file's motion simulated, written as an encoder/torque log."""

from __future__ import annotations

import math

from jaxcdpr.cli import common


def add_parser(sub) -> None:
    """The ``simulate`` subcommand and its options."""
    sim = sub.add_parser(
        "simulate",
        help="simulate a robot file and write an encoder/torque log",
        description="Plans a motion (rest to rest), simulates the real system "
        "(projection model, RK4; winch inertias may be 0) and writes the "
        "encoder/torque log that estimate reads, with the columns of the load "
        "cells, accelerometer and position tracker whose noise the robot "
        "file's [sensors] table gives (seeded Gaussian noise). A rigid platform "
        "(a [platform] table) is simulated by Newton-Euler on its pose, may "
        "turn (--rotate), and adds an orientation tracker and a "
        "gyroscope.",
    )
    common.add_robot(sim, required=True)
    sim.add_argument(
        "--to",
        type=float,
        nargs="+",
        metavar="X",
        help="end point, a platform's centre of mass (default: home + 0.1 m on every axis)",
    )
    sim.add_argument(
        "--rotate",
        type=float,
        nargs="+",
        metavar="V",
        help="a rigid platform's rotation during the motion: AX AY AZ DEG about a "
        "world axis through the centre of mass (planar: DEG)",
    )
    sim.add_argument("--duration", type=common.POSITIVE, default=2.0, help="motion time, s")
    sim.add_argument(
        "--hold", type=common.NON_NEGATIVE, default=0.0, help="time at rest at the end, s"
    )
    sim.add_argument("--dt", type=common.POSITIVE, default=1e-3, help="sample time, s")
    common.add_log(sim, "where the log goes", required=True)
    common.add_truth(
        sim,
        "also write the true states: the estimate's columns t .. tension_i and "
        "sd_* (all 0: exact), without nis",
    )
    sim.add_argument("--counts", action="store_true", help="log integer counts, not angles")
    common.add_encoders(sim, "motors (1-based) with an encoder; default all")
    common.add_tension_limits(sim)
    sim.add_argument(
        "--seed", type=int, default=0, help="seed of the sensors' noise (robot file [sensors])"
    )
    sim.add_argument(
        "--position-rate",
        type=common.POSITIVE,
        default=100.0,
        metavar="HZ",
        help="sampling rate of the position tracker (pos_* columns; the rows "
        "between are empty), Hz",
    )
    sim.add_argument(
        "--allow-slack",
        action="store_true",
        help="write the log even if a true tension goes negative",
    )
    sim.set_defaults(run=run)


def run(args, console: common.Console) -> int:
    """Simulates the robot file's motion and writes the log (and ``--truth``)."""
    import jax
    import numpy as np

    from jaxcdpr.motion import plan_motion
    from jaxcdpr.robot_files import load_robot, load_sensor_noise
    from jaxcdpr.simulation import measure_sensors, simulate

    robot = load_robot(args.robot)
    noise = load_sensor_noise(args.robot)
    if robot.rigid:
        return _run_platform(args, console, robot, noise)
    if args.rotate is not None:
        raise common.UsageError(
            f"--rotate: {args.robot} has a point-mass end-effector (no "
            f"[platform] table), which cannot rotate; drop "
            f"--rotate"
        )
    start = np.asarray(robot.home)
    end = start + 0.1 if args.to is None else np.asarray(args.to, dtype=float)
    if end.shape != start.shape:
        raise common.UsageError(
            f"--to: expected {robot.d} coordinates for this robot, got {len(end)}"
        )
    encoders = common.encoders(args.encoders, robot)
    _check_position_rate(args, noise.position_sd is not None)
    console.progress(
        f"planning {robot.name}: {start.tolist()} -> {end.tolist()} in {args.duration} s"
    )
    plan = plan_motion(
        robot,
        start,
        end,
        args.duration,
        args.dt,
        hold=args.hold,
        **common.tension_flags(args, robot),
    )
    console.progress("simulating the real system (projection model, RK4)")
    truth = jax.jit(simulate, static_argnames=("dt",))(robot, plan, dt=args.dt)
    lowest = _lowest_tension(args, truth)
    sensors = measure_sensors(
        jax.random.key(args.seed), truth, noise, args.dt, position_rate=args.position_rate
    )
    sensors = {name: np.asarray(values) for name, values in sensors.items()}
    _write(args, robot, truth, encoders, sensors, lowest)
    return 0


def _check_position_rate(args, tracked: bool) -> None:
    """A tracker's rate of at most one sample per row (else exit 2)."""
    if tracked and args.position_rate > (1 + 1e-9) / args.dt:
        raise common.UsageError(
            f"--position-rate: expected at most one sample per row, "
            f"{1 / args.dt:g} Hz at --dt {args.dt:g} s, got "
            f"{args.position_rate:g} Hz"
        )


def _lowest_tension(args, truth) -> float:
    """The lowest true tension, N; a slack cable is refused unless ``--allow-slack``."""
    import numpy as np

    from jaxcdpr.simulation import check_taut

    lowest = float(np.min(np.asarray(truth.tensions)))
    if not args.allow_slack:
        lowest = check_taut(truth)
    return lowest


def _write(args, robot, truth, encoders, sensors, lowest) -> None:
    """The log (``--log``), its sensors' lines, and the true states (``--truth``)."""
    import numpy as np

    from jaxcdpr.log_writers import EstimateWriter, write_log
    from jaxcdpr.logs import sensor_columns

    write_log(
        args.log,
        robot,
        np.asarray(truth.t),
        np.asarray(truth.theta_measured)[:, list(encoders)],
        np.asarray(truth.tau),
        encoders=encoders,
        counts=args.counts,
        sensors=sensors,
    )
    print(f"wrote {len(truth.t)} samples to {args.log} (lowest true tension {lowest:.2f} N)")
    for name in sensors:
        columns = sensor_columns(robot, name)
        rate = args.position_rate if name in ("position", "orientation") else 1 / args.dt
        print(
            f"  with {columns[0]} .. {columns[-1]} ({common.SENSOR_WHAT[name]}, {rate:g} Hz, "
            f"noise seed {args.seed})"
        )
    if args.truth:
        q, qd = np.asarray(truth.q), np.asarray(truth.qd)
        ps, ts = robot.pose_size, robot.twist_size  # d and d for a point mass
        zeros = np.zeros((len(truth.t), ts))
        with EstimateWriter(args.truth, robot) as out:
            out.write(
                truth.t, q[:, :ps], qd[:, :ts], q[:, ps:], qd[:, ts:], truth.tensions, zeros, zeros
            )
            out.commit()
        print(f"wrote the true states to {args.truth}")


def parse_rotation(values, robot, source) -> tuple:
    """``--rotate``: ``(axis, angle in rad)``; spatial ``AX AY AZ DEG``, planar ``DEG``."""
    if values is None:
        return None, 0.0
    want = (
        "AX AY AZ DEG (an axis in the world frame and an angle in degrees)"
        if robot.d == 3
        else "DEG (an angle in degrees)"
    )
    if len(values) != (4 if robot.d == 3 else 1) or not all(math.isfinite(v) for v in values):
        raise common.UsageError(
            f"--rotate: expected {want} for {source}, a {robot.d}D "
            f"platform; got {' '.join(f'{v:g}' for v in values)}"
        )
    if robot.d == 2:
        return None, math.radians(values[0])
    axis = values[:3]
    if math.hypot(*axis) < 1e-12:
        raise common.UsageError(f"--rotate: expected a non-zero axis AX AY AZ, got {axis}")
    return axis, math.radians(values[3])


def _run_platform(args, console, robot, noise) -> int:
    """``simulate`` for a robot with a rigid platform (SPEC section 6)."""
    import jax
    import numpy as np

    from jaxcdpr.motion import plan_motion
    from jaxcdpr.platforms import rest_pose
    from jaxcdpr.simulation import measure_sensors, simulate

    start = np.asarray(rest_pose(robot))
    home = np.asarray(robot.home)
    end = home + 0.1 if args.to is None else np.asarray(args.to, dtype=float)
    if end.shape != home.shape:
        raise common.UsageError(
            f"--to: expected {robot.d} coordinates (the centre of mass) for "
            f"this robot, got {len(end)}"
        )
    axis, angle = parse_rotation(args.rotate, robot, args.robot)
    encoders = common.encoders(args.encoders, robot)
    if len(encoders) < robot.twist_size:
        raise common.UsageError(
            f"--encoders: a {robot.d}D platform needs at least "
            f"{robot.twist_size} motors with an encoder, got "
            f"{len(encoders)}"
        )
    _check_position_rate(
        args,
        noise.position_sd is not None
        or noise.orientation_sd is not None
        or noise.angle_sd is not None,
    )
    turn = f", turning {math.degrees(angle):g} deg" if angle else ""
    console.progress(
        f"planning {robot.name}: {home.tolist()} -> {end.tolist()}{turn} in {args.duration} s"
    )
    plan = plan_motion(
        robot,
        start,
        end,
        args.duration,
        args.dt,
        hold=args.hold,
        axis=axis,
        angle=angle,
        **common.tension_flags(args, robot),
    )
    console.progress("simulating the real system (Newton-Euler on the pose, RK4)")
    truth = jax.jit(simulate, static_argnames=("dt",))(robot, plan, dt=args.dt)
    lowest = _lowest_tension(args, truth)
    # one compiled program (op by op, each random draw and rotation compiles on its own)
    measure = jax.jit(measure_sensors, static_argnames=("noise", "dt", "position_rate"))
    sensors = measure(
        jax.random.key(args.seed), truth, noise, args.dt, position_rate=args.position_rate
    )
    # in the log's order (a compiled program returns its dict sorted by name)
    sensors = {name: np.asarray(sensors[name]) for name in common.SENSOR_WHAT if name in sensors}
    _write(args, robot, truth, encoders, sensors, lowest)
    return 0
