"""The ``jaxcdpr`` command line (SPEC section 4): parses, calls the library, prints.

One module per command (:mod:`~jaxcdpr.cli.reproduce`, ``sweep``, ``tune``, ``identify``,
``simulate``, ``estimate``, ``plot``), each with ``add_parser(subparsers)`` and
``run(args, console)`` (a :class:`~jaxcdpr.cli.common.Console`: ``--quiet`` and the clock,
no global state); what they share is in :mod:`jaxcdpr.cli.common`. Importing the package imports
no JAX (``jaxcdpr --help`` stays fast): the commands import the library when they run.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from jaxcdpr.cli import common, estimate, identify, plot, reproduce, simulate, sweep, tune
from jaxcdpr.cli.common import ESTIMATE_PARTS, ROBOT_HELP, UsageError

__all__ = ["main", "build_parser", "ESTIMATE_PARTS", "ROBOT_HELP", "UsageError"]

#: The commands, in the order ``jaxcdpr --help`` lists them.
COMMANDS = (reproduce, sweep, tune, identify, simulate, estimate, plot)


def package_version() -> str:
    """The installed package's version."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("jaxcdpr")
    except PackageNotFoundError:  # run from a source tree that was not installed
        return "unknown (not installed)"


def cache_dir(no_cache: bool = False) -> Path | None:
    """Folder of JAX's persistent compilation cache for the command line, or ``None`` (off).

    Off with ``--no-cache`` or ``JAXCDPR_NO_CACHE=1``; ``JAXCDPR_CACHE_DIR`` moves it; default
    ``$XDG_CACHE_HOME/jaxcdpr/jax`` (``~/.cache/jaxcdpr/jax``).
    """
    if no_cache or os.environ.get("JAXCDPR_NO_CACHE", "").strip() not in ("", "0"):
        return None
    if os.environ.get("JAXCDPR_CACHE_DIR"):
        return Path(os.environ["JAXCDPR_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "jaxcdpr" / "jax"


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's default in its help, except where there is none (None, a flag's False)."""

    def _get_help_string(self, action):
        if action.default is False or action.default in (None, argparse.SUPPRESS):
            return action.help or ""
        return super()._get_help_string(action)


class Parser(argparse.ArgumentParser):
    """``jaxcdpr``'s parsers: defaults in the help, and the global options (``--quiet``,
    ``--no-cache``) before or after the command (``globals_default``: the main parser's
    defaults; a subcommand's copies leave the main parser's value unless given)."""

    def __init__(self, *args, globals_default=argparse.SUPPRESS, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)
        self.add_argument(
            "-q",
            "--quiet",
            action="store_true",
            default=globals_default,
            help="no progress lines on stderr (warnings, errors still print)",
        )
        self.add_argument(
            "--no-cache",
            action="store_true",
            default=globals_default,
            help="do not use the persistent compilation cache (~/.cache/jaxcdpr/"
            "jax; also JAXCDPR_NO_CACHE=1; JAXCDPR_CACHE_DIR moves it)",
        )


def build_parser() -> argparse.ArgumentParser:
    """The ``jaxcdpr`` parser with every command's subparser (``args.run`` runs it)."""
    parser = Parser(
        prog="jaxcdpr",
        description="State estimation of cable-driven parallel robots in JAX.",
        epilog="jaxcdpr COMMAND --help shows a command's options and their defaults.",
        globals_default=False,
    )
    parser.add_argument("--version", action="version", version=f"jaxcdpr {package_version()}")
    sub = parser.add_subparsers(
        dest="command", required=True, metavar="COMMAND", parser_class=Parser
    )
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def host_device_flags(flags: str, cores: int | None) -> str:
    """``XLA_FLAGS`` with one XLA host device per core added, unless ``flags`` (a user's own)
    already set a device count: ``"--a=1"`` -> ``"--a=1 --xla_force_host_platform_device_count=2"``
    on 2 cores."""
    if "xla_force_host_platform_device_count" in flags:
        return flags
    return f"{flags} --xla_force_host_platform_device_count={cores or 1}".strip()


def _configure_jax(no_cache: bool) -> None:
    """float64, one XLA host device per core, and the persistent compilation cache."""
    # One XLA host device per core, so sharded sweeps use every core (must precede JAX's
    # backend initialisation).
    os.environ["XLA_FLAGS"] = host_device_flags(os.environ.get("XLA_FLAGS", ""), os.cpu_count())
    import jax

    jax.config.update("jax_enable_x64", True)
    # JAX's persistent compilation cache: a second run of a command on a robot and log shape
    # seen before loads its programs instead of compiling them (README "Command line"). Set
    # before the first compilation; a user's own JAX_COMPILATION_CACHE_DIR wins.
    cache = cache_dir(no_cache)
    if cache is not None and not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", str(cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``jaxcdpr`` console script; returns the exit status."""
    t0 = time.perf_counter()
    args = build_parser().parse_args(argv)
    console = common.Console(quiet=bool(args.quiet), t0=t0)
    _configure_jax(args.no_cache)
    from jaxcdpr.logs import LogFileError
    from jaxcdpr.motion import MotionInfeasibleError
    from jaxcdpr.robot_files import RobotFileError
    from jaxcdpr.simulation import SlackCableError
    from jaxcdpr.tuning import ParamsFileError

    try:
        return args.run(args, console)
    except (
        UsageError,
        RobotFileError,
        LogFileError,
        ParamsFileError,
        MotionInfeasibleError,
        SlackCableError,
    ) as err:
        print(f"jaxcdpr: error: {err}", file=sys.stderr)
        return 2
