"""The CLI commands whose written results (JSON, CSV, Markdown) must not change when the
code is restructured: `tests/data/cli_outputs/<case>/` holds what the code before the
application-layer redesign (issue 25) wrote for each, and `test_cli_outputs.py` runs the
same commands and compares every key and number.

`python tests/cli_cases.py DIR` records them (each command in its own process, as a user
runs it); timings (`wall_s`, ...) differ from run to run and are left out of the
comparison, and the output folder's name is replaced by `<out>`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

#: case name -> the command's arguments (its `--out` is added); small sizes, one per study
CASES: dict[str, list[str]] = {
    "demo": ["demo", "--no-animate"],
    "crowd_run": ["crowd", "run", "--no-animate", "--dt", "0.03", "--method", "chebyshev"],
    "crowd_run_scene": [
        "crowd", "run", "--no-animate", "--dt", "0.05", "--table-scene", "2", "--seed", "3",
        "--rows", "prototype", "--controller", "fs-cbf-qp", "--scenario", "crowd_walking",
    ],
    "crowd_table1": [
        "crowd", "table1", "--samples", "2", "--seed", "5", "--dt", "0.1", "--method",
        "chebyshev",
    ],
    "crowd_ablation": [
        "crowd", "ablation", "--samples", "2", "--dt", "0.1", "--method", "chebyshev",
        "--variant", "exact", "--variant", "prototype-humans_first",
    ],
    "crowd_kv_sweep": ["crowd", "kv-sweep", "--dt", "0.05", "--k-v", "1", "--k-v", "2.5"],
    "three_circles": ["three-circles"],
    "reach_dubins": ["reach", "dubins", "--grid", "31", "31", "16", "--precision", "float64"],
    "hospital_run": ["hospital", "run", "--no-animate", "--humans", "3", "--horizon", "8"],
    "hospital_compare": [
        "hospital", "compare", "--runs", "2", "--humans", "2", "--horizon", "5", "--chunk", "2",
    ],
}  # fmt: skip

#: the written files compared (figures, animations and tables of arrays are not)
SUFFIXES = (".json", ".csv", ".md")


def run(case: str, out: Path) -> subprocess.CompletedProcess:
    """Run `case`'s command with `--out out` in a fresh process."""
    args = [
        str(Path(sys.executable).parent / "fscbf"),
        "--no-cache",
        *CASES[case],
        "--out",
        str(out),
    ]
    return subprocess.run(args, capture_output=True, text=True, timeout=1200)


if __name__ == "__main__":
    base = Path(sys.argv[1])
    for case in sys.argv[2:] or CASES:
        res = run(case, base / case)
        print(case, res.returncode, flush=True)
        if res.returncode:
            print(res.stdout[-3000:], res.stderr[-3000:])
