"""Test configuration: float64 everywhere, chosen once at the entry point (not on import)."""

import os

import jax
import pytest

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
