"""The suite's own tolerances hold on any CPU (issue 27).

Two different float64 computations agree only as closely as the machine's kernels round: on
one CPU's code generation a variance matched its reference to 1.4e-14, on another to 6.6e-14.
So no test asks two computations for a relative agreement tighter than ``1e-12``, unless both
sides come from the same program by construction, said on the line or the two before it.
"""

import pathlib
import re

#: ``rtol=`` / ``rel=`` with a literal number.
_TOLERANCE = re.compile(r"\b(rtol|rel)\s*=\s*([0-9]*\.?[0-9]+(?:e-?\d+)?)")
#: How a test says that both sides are one program's output (bit-for-bit by construction).
_SAME_PROGRAM = re.compile(r"same program|bit-for-bit|bitwise|same compiled", re.IGNORECASE)
PORTABLE_RTOL = 1e-12


def tight_tolerances(folder: pathlib.Path) -> list[str]:
    """``file:line: rtol=..`` for every relative tolerance under :data:`PORTABLE_RTOL` in the
    test files of ``folder`` without a same-program note on the line or the two before."""
    found = []
    for path in sorted(folder.glob("test_*.py")):
        lines = path.read_text().splitlines()
        for i, line in enumerate(lines):
            for match in _TOLERANCE.finditer(line):
                value = float(match.group(2))
                context = "\n".join(lines[max(0, i - 2) : i + 1])
                if 0 < value < PORTABLE_RTOL and not _SAME_PROGRAM.search(context):
                    found.append(f"{path.name}:{i + 1}: {match.group(0)}")
    return found


def test_no_relative_tolerance_is_tighter_than_the_machines_rounding():
    assert tight_tolerances(pathlib.Path(__file__).parent) == []


def test_the_check_finds_a_tight_tolerance_and_accepts_a_same_program_one(tmp_path):
    rtol = "rtol="  # split, so that this file does not match itself
    (tmp_path / "test_x.py").write_text(
        f"assert_allclose(a, b, {rtol}3e-14)\n"
        "# both from the same program: bit-for-bit\n"
        f"assert_allclose(a, b, {rtol}1e-15)\n"
        "assert b == approx(a, rel=1e-12)\n"
    )
    assert tight_tolerances(tmp_path) == [f"test_x.py:1: {rtol}3e-14"]
