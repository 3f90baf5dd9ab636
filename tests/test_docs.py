"""The documentation site builds strictly and every Python block of it (and of the README) runs.

Blocks follow the convention of docs/development.md: the ``python`` blocks of one page run in
order in one namespace (as a notebook), in a temporary directory; a block whose first line is
``# not run: <reason>`` never runs, one whose first line is ``# slow: <reason>`` only with
``--slow``. A page may need files of yours (the README's example reads ``my_robot.toml`` and
``log.csv``): :data:`SETUP` writes stand-ins into the directory first. The strict build needs the
``docs`` extra (in the ``test`` extra too, so CI has it).
"""

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").rglob("*.md")])
FENCE = re.compile(r"^```python[^\n]*\n(.*?)^```", re.M | re.S)
MARK = re.compile(r"#\s*(not run|slow):\s*(.*)")
DOCS_PLUGINS = ("mkdocs", "material", "mkdocstrings_handlers.python", "mkdocs_jupyter")


def _your_robot_files(directory: Path) -> None:
    """The README's ``my_robot.toml`` (a copy of ``spatial_8cable``) and ``log.csv``: 0.2 s at
    1 kHz at rest at ``home`` (angles zero, the holding torques), cheap to write."""
    import numpy as np

    import jaxcdpr as cd
    from jaxcdpr.options import holding_torques

    text = (ROOT / "jaxcdpr/robots/spatial_8cable.toml").read_text()
    (directory / "my_robot.toml").write_text(text)
    robot = cd.load_robot(directory / "my_robot.toml")
    t = 1e-3 * np.arange(200)
    taus = np.tile(-np.asarray(holding_torques(robot)), (t.size, 1))  # pay-out positive
    cd.write_log(directory / "log.csv", robot, t, np.zeros((t.size, robot.n)), taus)


#: Files a page's blocks read, written into their directory before they run.
SETUP = {"README.md": _your_robot_files}


def _blocks(path: Path) -> list[tuple[str | None, str]]:
    """``(marker, code)`` of every ``python`` block: marker ``"not run"``, ``"slow"`` or None."""
    out = []
    for code in FENCE.findall(path.read_text()):
        first = code.split("\n", 1)[0].strip()
        mark = MARK.fullmatch(first)
        if mark and len(mark.group(2).strip()) < 10:
            raise AssertionError(f"{path.name}: a '# {mark.group(1)}:' block without its reason")
        out.append((mark.group(1) if mark else None, code))
    return out


def _params():
    for path in PAGES:
        blocks = _blocks(path)
        if not any(mark is None or mark == "slow" for mark, _ in blocks):
            continue
        slow = any(mark == "slow" for mark, _ in blocks)
        yield pytest.param(
            path, id=str(path.relative_to(ROOT)), marks=[pytest.mark.slow] if slow else []
        )


def test_the_block_convention_is_followed_and_blocks_exist():
    marks = [mark for path in PAGES for mark, _ in _blocks(path)]
    assert marks.count(None) >= 2, marks  # the README's example among them
    assert _blocks(ROOT / "README.md")[0][0] is None  # the README's example runs by default


@pytest.mark.parametrize("path", list(_params()))
def test_python_blocks_run(path, tmp_path, monkeypatch):
    """Every runnable block of the page runs without an error, in order, in one namespace."""
    monkeypatch.chdir(tmp_path)
    SETUP.get(str(path.relative_to(ROOT)), lambda _: None)(tmp_path)
    environ = dict(os.environ)
    namespace = {"__name__": "__docs__"}
    try:
        for i, (mark, code) in enumerate(_blocks(path)):
            if mark == "not run":
                continue
            exec(compile(code, f"{path.name}:block{i}", "exec"), namespace)  # noqa: S102
    finally:
        os.environ.clear()
        os.environ.update(environ)  # a block may set XLA_FLAGS (docs/sweeps.md)


def test_every_curated_name_has_an_api_entry():
    import jaxcdpr as cd

    text = (ROOT / "docs/api/index.md").read_text()
    entries = re.findall(r"^::: jaxcdpr\.(\w+)\.(\w+)$", text, re.M)
    assert sorted(name for _, name in entries) == sorted(cd.__all__)
    for module, name in entries:
        assert cd._EXPORTS[name] == module, (name, module)


HAVE_MKDOCS = all(importlib.util.find_spec(m.split(".")[0]) for m in DOCS_PLUGINS)


@pytest.mark.skipif(
    not HAVE_MKDOCS, reason="mkdocs and its plugins are not installed: pip install -e '.[docs]'"
)
def test_the_site_builds_strictly(tmp_path):
    """``mkdocs build --strict``: a broken link or anchor, a page missing from the nav, a
    docstring the API reference cannot render fail it."""
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "mkdocs",
            "build",
            "--strict",
            "--quiet",
            "--site-dir",
            str(tmp_path / "site"),
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    for page in (
        "index.html",
        "getting-started/index.html",
        "api/index.html",
        "notebooks/04_your_robot/index.html",
    ):
        assert (tmp_path / "site" / page).is_file(), page
    api = (tmp_path / "site/api/index.html").read_text()  # generated from the docstrings
    assert 'id="jaxcdpr.filtering.filter_run"' in api and "over <code>T</code> samples" in api
