"""The wheel alone, as a user gets it: install it (with the `[hj]` extra) into a fresh
virtual environment outside the checkout, then, from an empty folder, run the CLI's
studies and check that their result files exist. Scenarios, maps and figure styles must
come from the installed package: nothing of the checkout is on the path.

    python tools/check_wheel.py dist/fscbf-*.whl [--keep DIR]

Exit code 0 when every check passes; else 1, with one line per failed check.
Standard library only (it runs before anything is installed).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: (name, arguments after `fscbf`, files the command must write under its --out)
COMMANDS: list[tuple[str, list[str], list[str]]] = [
    ("demo", ["demo", "--no-animate", "--out", "demo"], ["summary.json", "paths.png"]),
    (
        "hospital",
        [
            "hospital", "run", "--map", "aws-hospital", "--horizon", "5", "--humans", "4",
            "--no-animate", "--out", "hospital",
        ],
        ["metrics.json", "hospital.png", "volume.png"],
    ),
    (
        "table1",
        ["crowd", "table1", "--samples", "2", "--out", "table1"],
        ["table1.json", "table1.md", "samples.csv"],
    ),
    (
        "dubins",
        ["reach", "dubins", "--case", "1", "--grid", "21", "21", "12", "--out", "dubins"],
        ["summary.json"],
    ),
]  # fmt: skip

#: files the installed package must hold (package data), relative to its folder
PACKAGE_DATA = [
    "py.typed",
    "studies/scenarios/crowd.toml",
    "studies/scenarios/hospital.toml",
    "navigation/maps/aws_hospital/hospital.yaml",
    "navigation/maps/aws_hospital/hospital.png",
    "navigation/maps/aws_hospital/LICENSE",
    "navigation/maps/aws_hospital/README.md",
]


def run(cmd: list[str], cwd: Path, env: dict[str, str]) -> tuple[int, str, float]:
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    return p.returncode, p.stdout + p.stderr, time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("wheel", type=Path)
    ap.add_argument("--keep", type=Path, help="work here and keep it (default: a temp dir)")
    args = ap.parse_args()
    wheel = args.wheel.resolve()
    if not wheel.is_file() or wheel.suffix != ".whl":
        print(f"check_wheel: not a wheel file: {args.wheel}")
        return 1
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    work = args.keep.resolve() if args.keep else Path(tempfile.mkdtemp(prefix="fscbf-wheel-"))
    if work.is_relative_to(ROOT):
        print(f"check_wheel: {work} is inside the checkout; use a folder outside it")
        return 1
    work.mkdir(parents=True, exist_ok=True)
    venv, empty = work / "venv", work / "empty"
    shutil.rmtree(venv, ignore_errors=True)
    shutil.rmtree(empty, ignore_errors=True)
    empty.mkdir()
    # nothing of the checkout or of the caller's environment leaks in
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.update(FSCBF_NO_CACHE="1", MPLBACKEND="Agg", COLUMNS="200")
    failures: list[str] = []

    print(f"check_wheel: {wheel.name} -> {venv}")
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py, fscbf = venv / "bin" / "python", venv / "bin" / "fscbf"
    rc, out, _ = run([str(py), "-m", "pip", "install", "--quiet", f"{wheel}[hj]"], empty, env)
    if rc != 0:
        print(out)
        print("check_wheel: FAILED: pip install of the wheel")
        return 1
    print(f"  installed with [hj] in {time.perf_counter() - t0:.0f} s")

    # the package is the installed one, with its data, typing marker and licences
    probe = (
        "import fscbf, importlib.metadata as m, pathlib; "
        "print(pathlib.Path(fscbf.__file__).parent); "
        "print(*[f for f in m.files('fscbf') if 'licen' in str(f).lower()], sep=',')"
    )
    rc, out, _ = run([str(py), "-c", probe], empty, env)
    if rc != 0:
        failures.append(f"import fscbf: {out.strip()[-300:]}")
    else:
        pkg_dir, licences = out.splitlines()[:2]
        pkg = Path(pkg_dir)
        if not pkg.is_relative_to(venv):
            failures.append(f"fscbf imported from {pkg}, not from the fresh environment")
        failures += [f"package data missing: {f}" for f in PACKAGE_DATA if not (pkg / f).is_file()]
        want = {"licenses/LICENSE", "licenses/src/fscbf/navigation/maps/aws_hospital/LICENSE"}
        found = {w for w in want if any(f.endswith(".dist-info/" + w) for f in licences.split(","))}
        if found != want:
            failures.append(f"the wheel lacks licence files {sorted(want - found)}: {licences!r}")

    rc, out, dt = run([str(fscbf), "--version"], empty, env)
    if rc != 0 or out.strip() != f"fscbf {version}":
        failures.append(
            f"fscbf --version: exit {rc}, printed {out.strip()!r}, want 'fscbf {version}'"
        )
    else:
        print(f"  fscbf --version: {out.strip()}")

    for name, cmd, files in COMMANDS:
        rc, out, dt = run([str(fscbf), *cmd], empty, env)
        if rc != 0:
            failures.append(f"fscbf {' '.join(cmd)}: exit {rc}\n{out[-2000:]}")
            continue
        missing = [f for f in files if not (empty / cmd[-1] / f).is_file()]
        for f in files:
            p = empty / cmd[-1] / f
            if p.suffix == ".json" and p.is_file():
                try:
                    json.loads(p.read_text())
                except ValueError as e:
                    failures.append(f"fscbf {name}: {f} is not JSON: {e}")
        if missing:
            failures.append(f"fscbf {' '.join(cmd)}: did not write {', '.join(missing)}")
        else:
            print(f"  fscbf {' '.join(cmd)}: ok in {dt:.0f} s ({', '.join(files)})")

    stray = [p.name for p in empty.iterdir() if p.name not in {c[1][-1] for c in COMMANDS}]
    if stray:
        failures.append(f"the commands wrote outside their --out folders: {stray}")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    for f in failures:
        print(f"check_wheel: FAILED: {f}")
    print(f"check_wheel: {'FAILED' if failures else 'ok'} in {time.perf_counter() - t0:.0f} s")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
