"""Compile time against the number of barriers: the CBF-QP and FS-CBF-QP steps of the crowd
scene's robot (dynamic unicycle, HOCBF gains 2 and 6, input box) among K moving
social-force humans, K = 9, 36, 72.

Every human is one member of a single `GroupCircle` family, so its rows come from one
`vmap`: the trace, and so the compile time, should not grow with K. Reported per (filter,
K): `seconds`, the first call (trace + compile + one run), and `step_us`, the median warm
step. The FS-CBF-QP uses the ellipsoid and the crowd's social-force rate (the humans'
accelerations in dV/dt), as in the crowd study.

    python benchmarks/bench_compile.py [--k 9 36 72] [--reps 200] [--json PATH]

Writes `{"machine": {...}, "results": [{"name", "k", "seconds", "step_us"}, ...]}`.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import fscbf  # noqa: E402
from fscbf.barriers import GroupCircle  # noqa: E402
from fscbf.bench import median_time  # noqa: E402
from fscbf.humans import Crowd  # noqa: E402


def machine() -> dict[str, object]:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "python": platform.python_version(),
    }


def scene(k: int, seed: int = 0) -> tuple[fscbf.CBFQP, fscbf.FSCBFQP, tuple]:
    """The two filters and a step's arguments for `k` humans placed 2-6 m around the robot
    (seeded), walking at 1 m/s towards goals across the room."""
    rng = np.random.default_rng([seed, k])
    robot = fscbf.dynamics.DynamicUnicycle()
    ang = rng.uniform(0, 2 * np.pi, k)
    rad = rng.uniform(2.0, 6.0, k)
    start = np.c_[rad * np.cos(ang), rad * np.sin(ang)]
    goals = -start + rng.normal(size=(k, 2))
    crowd = Crowd(jnp.asarray(goals), robot, jnp.array([-3.0, -1.0]))
    env = crowd.initial_env(jnp.asarray(start))
    cbfs = [fscbf.HOCBF(GroupCircle("humans", 0.5), (2.0, 6.0))]
    cbf = fscbf.CBFQP(robot, cbfs)
    fs = fscbf.FSCBFQP(robot, cbfs, method="ellipsoid", env_rate=crowd.rate, compute_radius=False)
    x = jnp.array([0.0, 0.0, 0.3, 1.0])
    return cbf, fs, (jnp.asarray(0.0), x, env, jnp.array([0.5, 0.2]))


@eqx.filter_jit
def _step(ctrl: fscbf.AbstractFilter, t: jax.Array, x: jax.Array, env: object, u_ref: jax.Array):
    return ctrl(t, x, env, u_ref)


def measure(ctrl: fscbf.AbstractFilter, args: tuple, reps: int) -> tuple[float, float, int]:
    t0 = time.perf_counter()
    res = _step(ctrl, *args)
    jax.block_until_ready(res)
    first = time.perf_counter() - t0
    step = median_time(lambda: jax.block_until_ready(_step(ctrl, *args)), reps)
    return first, step, int(res.status)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--k", type=int, nargs="+", default=[9, 36, 72])
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    # JAX's and the library's one-time tracing costs, paid before the first measurement
    for warm in scene(3)[:2]:
        jax.block_until_ready(_step(warm, *scene(3)[2]))
    results = []
    print("| filter | K | first call (s) | warm step (us) | status |")
    print("|---|---|---|---|---|")
    for name in ("compile_cbf_qp_step", "compile_fs_cbf_qp_step"):
        for k in args.k:
            cbf, fs, step_args = scene(k)
            ctrl = cbf if name == "compile_cbf_qp_step" else fs
            first, step, status = measure(ctrl, step_args, args.reps)
            results.append({"name": name, "k": k, "seconds": first, "step_us": step * 1e6})
            print(f"| {ctrl.label} | {k} | {first:.2f} | {step * 1e6:.0f} | {status} |")
    for name in ("compile_cbf_qp_step", "compile_fs_cbf_qp_step"):
        s = {r["k"]: r["seconds"] for r in results if r["name"] == name}
        if len(s) > 1:
            print(
                f"{name}: compile-time ratio K={max(s)} / K={min(s)} = "
                f"{s[max(s)] / s[min(s)]:.2f} (goal <= 1.5)"
            )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"machine": machine(), "results": results}, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
