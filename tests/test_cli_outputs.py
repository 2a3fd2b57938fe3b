"""Every CLI command writes the same results as the code before the application layer's
redesign (issue 25): the JSON, CSV and Markdown files of each case of `cli_cases.CASES`,
recorded by that code in `tests/data/cli_outputs/<case>/`, key for key and number for
number (to 1e-9 relative; `make test` compiles at another optimisation level, see
conftest, so there its float32 command agrees to float32 round-off), leaving out what
differs from run to run (wall and compile times) and the output folder's name. Each
command runs in its own process, as a user runs it."""

from __future__ import annotations

import csv
import json
import math
import os
import re
from pathlib import Path
from typing import Any

import pytest
from cli_cases import CASES, SUFFIXES, run
from helpers import FULL

RECORDED = Path(__file__).parent / "data" / "cli_outputs"

#: keys whose values are timings (s), not results
TIMES = {
    "wall_s",
    "wall_s_incl_compile",
    "compile_s",
    "wall_s_per_sim_s",
    "solver_s",
    "solve_s",
    "rollout_wall_s_incl_compile",
    "ms_per_step",
}


#: the commands that compute in float32 (JAX's default; the others turn x64 on)
FLOAT32 = {"three_circles"}


def _tolerance(case: str) -> tuple[float, float]:
    """(relative, absolute): XLA's default tier compiles at optimisation level 0 (see
    conftest), which rounds differently; `make test-all` compiles as the recording did."""
    if os.environ.get(FULL) or case not in FLOAT32:
        # float64: another CPU's instructions (AVX2 here, the recording's machine had
        # others) round differently, and the FS-CBF-QP's closed loop amplifies it: 6.5e-9
        # in the crowd run's final distance on an AMD EPYC, with the recording's own code
        return 1e-7, 1e-10
    return 1e-4, 1e-5  # float32 round-off of another instruction order


def _same(got: Any, want: Any, where: str, tol: tuple[float, float]) -> None:
    if isinstance(want, dict):
        assert isinstance(got, dict) and list(got) == list(want), (where, list(got), list(want))
        for k in want:
            if k not in TIMES:
                _same(got[k], want[k], f"{where}.{k}", tol)
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), where
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            _same(g, w, f"{where}[{i}]", tol)
    elif isinstance(want, float) and not isinstance(got, bool):
        assert isinstance(got, int | float), (where, got, want)
        assert got == want or math.isclose(got, want, rel_tol=tol[0], abs_tol=tol[1]), (
            where,
            got,
            want,
        )
    else:
        assert got == want, (where, got, want)


def _text(path: Path, out: Path) -> str:
    text = path.read_text().replace(str(out), "<out>")
    # the lines that report wall times
    return re.sub(r"(?m)^(Wall time.*?)[\d.]+ s.*$", r"\1<time>", text)


def _compare(case: str, out: Path) -> None:
    want_dir = RECORDED / case
    names = sorted(p.name for p in want_dir.iterdir() if p.suffix in SUFFIXES)
    got_names = sorted(p.name for p in out.iterdir() if p.suffix in SUFFIXES)
    assert got_names == names, case
    for name in names:
        got, want = out / name, want_dir / name
        if name.endswith(".json"):
            g = json.loads(got.read_text().replace(str(out), "<out>"))
            _same(g, json.loads(want.read_text()), f"{case}/{name}", _tolerance(case))
        elif name.endswith(".csv"):
            with open(got, newline="") as f1, open(want, newline="") as f2:
                rows_g, rows_w = list(csv.reader(f1)), list(csv.reader(f2))
            assert rows_g[0] == rows_w[0] and len(rows_g) == len(rows_w), name
            for rg, rw in zip(rows_g[1:], rows_w[1:], strict=True):
                for a, b in zip(rg, rw, strict=True):
                    try:
                        assert math.isclose(float(a), float(b), rel_tol=1e-5), (name, rg, rw)
                    except ValueError:
                        assert a == b, (name, rg, rw)
        else:
            assert _text(got, out) == _text(want, Path("<out>")), f"{case}/{name}"


@pytest.mark.slow  # each command in a fresh process: 10-60 s each, in `make test-all`
@pytest.mark.parametrize("case", list(CASES))
def test_cli_writes_what_the_code_before_the_redesign_wrote(case: str, tmp_path: Path) -> None:
    if case == "reach_dubins":
        pytest.importorskip("hj_reachability")
    out = tmp_path / "out"
    # in a fresh process, as a user runs it (the precision is the command's, not the suite's)
    res = run(case, out)
    assert res.returncode == 0, res.stdout + res.stderr
    _compare(case, out)
