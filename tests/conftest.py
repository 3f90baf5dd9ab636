"""Test configuration: float64 everywhere, chosen once at the entry point (not on import)."""

import os

# XLA:CPU compiles faster than it runs these small programs: most of the suite's time on a
# 2-core machine is compilation (hundreds of programs per test file, each eager operation one).
# The tests check the mathematics, not XLA's code generation, so they compile without LLVM's
# optimisations and with the classic elemental emitters (about 40 % less time; same HLO, same
# IEEE arithmetic, results equal to rounding). Set before JAX starts its backend; a user's own
# XLA_FLAGS win, and JAXCDPR_TEST_XLA_DEFAULTS=1 runs the suite with XLA's defaults. Benchmarks
# and the command line never set these.
if os.environ.get("JAXCDPR_TEST_XLA_DEFAULTS", "").strip() in ("", "0"):
    os.environ.setdefault(
        "XLA_FLAGS", "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
    )

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
# The command line keeps a persistent compilation cache in the user's folder; tests that call
# it (in process or in a subprocess, which inherits this) must not write there.
os.environ.setdefault("JAXCDPR_NO_CACHE", "1")


@pytest.fixture(scope="session")
def paper_robot():
    from jaxcdpr.robot import paper_robot

    return paper_robot()


@pytest.fixture(scope="session")
def paper_run(paper_robot):
    """The paper's motion simulated once: ``(robot, plan, result, dt)`` (2 s at 1 kHz)."""
    from jaxcdpr.motion import plan_motion
    from jaxcdpr.robot import PAPER_END, PAPER_START
    from jaxcdpr.simulation import simulate

    dt = 1e-3
    plan = plan_motion(paper_robot, PAPER_START, PAPER_END, 2.0, dt)
    result = jax.jit(simulate, static_argnames=("dt", "substeps"))(paper_robot, plan, dt=dt)
    return paper_robot, plan, result, dt


def pytest_addoption(parser):
    parser.addoption("--slow", action="store_true", help="also run the tests marked slow")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--slow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
