"""A long process: build and roll out N filters of different gains in one process, and
watch what it keeps (issue 27: before, every CBF-QP that differed in `alpha_1`, a Python
float, recompiled its rollout and kept ~10 MB and ~370 memory maps).

The README's library scene (dynamic unicycle, two zones and five walking humans, HOCBF
gains `(alpha_1, alpha_2)`), each filter a 50-step rollout (dt 0.01) with gains of its own:
filters alternate CBF-QP and FS-CBF-QP (ellipsoid, `alpha_V` of its own), and their gains
alternate Python floats and arrays. Every `--every` filters it prints the process's RSS
(`VmRSS` of /proc/self/status), its memory maps (lines of /proc/self/maps), the programs
compiled so far (JAX's backend-compile events) and the wall time of the last block.

    python benchmarks/bench_long_process.py [--n 500] [--every 50] [--x64] [--json PATH]

Writes `{"machine": {...}, "n", "rows": [{"filters", "rss_mb", "maps", "compiles",
"block_s"}, ...]}` with `--json`. Run it without a persistent compilation cache (this
process sets none), so every program is compiled here and counted.
"""

from __future__ import annotations

import argparse
import gc
import json
import time
from pathlib import Path

import jax

COMPILED = "/jax/core/compile/backend_compile_duration"
_COUNT = {"compiles": 0}


def _listen(event: str, duration: float, **kwargs: object) -> None:
    if event == COMPILED:
        _COUNT["compiles"] += 1


jax.monitoring.register_event_duration_secs_listener(_listen)

import jax.numpy as jnp  # noqa: E402

import fscbf  # noqa: E402
from fscbf.barriers import Circle, GroupCircle  # noqa: E402
from fscbf.bench import machine  # noqa: E402
from fscbf.nominal import UnicycleToGoal  # noqa: E402


def rss_mb() -> float:
    """The process's resident set (MB), from /proc/self/status."""
    with open("/proc/self/status") as f:
        kb = next(int(ln.split()[1]) for ln in f if ln.startswith("VmRSS:"))
    return kb / 1024


def maps() -> int:
    """The process's memory mappings: lines of /proc/self/maps."""
    with open("/proc/self/maps", "rb") as f:
        return sum(1 for _ in f)


def scene() -> dict[str, object]:
    """The README's library scene (built after the precision is chosen)."""
    humans = fscbf.Group(
        jnp.array([[-1.7, 0.5], [-1.7, 1.3], [-2.2, 0.4], [-2.2, 1.4], [-2.2, 0.1]]),
        jnp.array([[1.0, 0.0]] * 5),
    )
    return {
        "robot": fscbf.dynamics.DynamicUnicycle(),
        "zones": jnp.array([[0.0, 2.2], [-1.0, 2.2]]),
        "env": fscbf.Env(0.0, humans=humans),
        "x0": jnp.array([1.0, 1.0, jnp.pi, 1.3]),
        "nominal": UnicycleToGoal(jnp.array([-3.0, -1.0]), k_omega=3.0, k_x=1.0, k_v=2.5),
    }


def one_filter(sc: dict, i: int) -> None:
    """Build the `i`-th filter (gains of its own) in scene `sc` and roll it out 50 steps."""
    a1, a2 = 2.0 + 0.004 * i, 6.0 - 0.002 * i
    if i % 4 >= 2:  # arrays, as a study's sweep passes them
        a1, a2 = jnp.asarray(a1), jnp.asarray(a2)
    cbfs = [
        fscbf.HOCBF(Circle(sc["zones"], 0.5), (a1, a2)),
        fscbf.HOCBF(GroupCircle("humans", 0.5), (a1, a2)),
    ]
    if i % 2 == 0:
        filt = fscbf.CBFQP(sc["robot"], cbfs)
    else:
        filt = fscbf.FSCBFQP(sc["robot"], cbfs, method="ellipsoid", alpha_v=a1 / 2)
    tr = fscbf.rollout(filt, sc["nominal"], sc["x0"], dt=0.01, steps=50, env=sc["env"])
    jax.block_until_ready(tr.x)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=500, help="filters to build and roll out")
    ap.add_argument("--every", type=int, default=50, help="print a row every this many")
    ap.add_argument("--x64", action="store_true", help="float64 (default: JAX's float32)")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = ap.parse_args()
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    sc = scene()
    rows = []
    start = {"filters": 0, "rss_mb": rss_mb(), "maps": maps(), "compiles": _COUNT["compiles"]}
    print(f"{'filters':>8} {'RSS MB':>8} {'maps':>6} {'compiles':>9} {'block s':>8}")
    print(f"{0:>8} {start['rss_mb']:>8.1f} {start['maps']:>6} {start['compiles']:>9} {'':>8}")
    t0 = time.perf_counter()
    for i in range(args.n):
        one_filter(sc, i)
        if (i + 1) % args.every == 0 or i + 1 == args.n:
            gc.collect()
            t1 = time.perf_counter()
            row = {"filters": i + 1, "rss_mb": round(rss_mb(), 1), "maps": maps(),
                   "compiles": _COUNT["compiles"], "block_s": round(t1 - t0, 2)}  # fmt: skip
            t0 = t1
            rows.append(row)
            print(f"{row['filters']:>8} {row['rss_mb']:>8.1f} {row['maps']:>6} "
                  f"{row['compiles']:>9} {row['block_s']:>8.2f}", flush=True)  # fmt: skip
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        report = {
            "machine": machine("float64" if args.x64 else "float32"),
            "n": args.n,
            "start": start,
            "rows": rows,
        }
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
