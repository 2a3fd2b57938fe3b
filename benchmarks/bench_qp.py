"""Benchmark: one CBF-QP step (row assembly + QP) for the dynamic unicycle with 9 circle
barriers (HOCBF, r = 2) and 4 input-bound rows, next to cvxpy + OSQP and daqp solving the
same QP, all measured in this run.

    python benchmarks/bench_qp.py [--reps 300] [--batch 1000] [--out results/bench_qp.json]

References (cvxpy, osqp, daqp) are benchmark-only dependencies, never imported by fscbf.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # the benchmark's choice, not the library's

import cvxpy as cp  # noqa: E402
import daqp  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from timing import median_time  # noqa: E402

import fscbf  # noqa: E402
from fscbf.barriers import Circle  # noqa: E402


def scene() -> tuple[fscbf.CBFQP, np.ndarray]:
    centers = np.array([[x, y] for x in (-1.0, 0.0, 1.0) for y in (-1.2, 0.0, 1.2)]) * 1.6
    cbfs = [fscbf.HOCBF(Circle(jnp.asarray(centers), 0.4), (2.0, 6.0))]  # one family of 9
    return fscbf.CBFQP(fscbf.dynamics.DynamicUnicycle(), cbfs), centers


def sample_states(rng: np.random.Generator, centers: np.ndarray, k: int) -> np.ndarray:
    out = []
    while len(out) < k:
        p = rng.uniform(-2.5, 2.5, size=2)
        if np.min(np.linalg.norm(centers - p, axis=1)) > 0.6:
            out.append([p[0], p[1], rng.uniform(-np.pi, np.pi), rng.uniform(0.2, 1.0)])
    return np.asarray(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=300)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("results/bench_qp.json"))
    args = ap.parse_args()

    rng = np.random.default_rng(args.seed)
    ctrl, centers = scene()
    xs = sample_states(rng, centers, args.reps)
    u_refs = rng.uniform(-3.0, 3.0, size=(args.reps, 2))

    step = jax.jit(lambda x, u: ctrl(0.0, x, None, u))
    qp_only = jax.jit(lambda P, u: fscbf.cbf_qp(P, u))
    assemble = jax.jit(lambda x: ctrl.constraints(0.0, x, None))
    batched = jax.jit(jax.vmap(lambda x, u: ctrl(0.0, x, None, u)))

    Ps = [jax.device_get(assemble(jnp.asarray(x))) for x in xs]
    A = np.stack([np.asarray(P.A) for P in Ps])
    b = np.stack([np.asarray(P.b) for P in Ps])
    N = A.shape[1]

    # correctness first: the same answer as daqp and OSQP on every sampled instance
    u_v, A_p, b_p, r_p = cp.Variable(2), cp.Parameter((N, 2)), cp.Parameter(N), cp.Parameter(2)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(u_v - r_p)), [A_p @ u_v <= b_p])
    ours = [
        jax.device_get(step(jnp.asarray(x), jnp.asarray(u)))
        for x, u in zip(xs, u_refs, strict=True)
    ]
    n_feas, err_daqp, err_osqp, verdict_mismatch = 0, 0.0, 0.0, 0
    for i in range(args.reps):
        xd, _, flag, _ = daqp.solve(np.eye(2), -u_refs[i], A[i], b[i])
        ok = int(ours[i].status) == fscbf.QPStatus.SOLVED
        verdict_mismatch += int(ok != (flag == 1))
        if ok and flag == 1:
            n_feas += 1
            err_daqp = max(err_daqp, float(np.abs(ours[i].u - xd).max()))
            A_p.value, b_p.value, r_p.value = A[i], b[i], u_refs[i]
            prob.solve(solver=cp.OSQP, eps_abs=1e-9, eps_rel=1e-9, polish=True)
            err_osqp = max(err_osqp, float(np.abs(ours[i].u - u_v.value).max()))

    # timings (the first call of each jitted function compiles; it is excluded)
    x0, u0 = jnp.asarray(xs[0]), jnp.asarray(u_refs[0])
    step(x0, u0).u.block_until_ready()
    qp_only(Ps[0], u0).u.block_until_ready()
    it = iter(range(10**9))

    def run_step():
        i = next(it) % args.reps
        step(xs[i], u_refs[i]).u.block_until_ready()

    def run_qp():
        i = next(it) % args.reps
        qp_only(Ps[i], u_refs[i]).u.block_until_ready()

    def run_daqp():
        i = next(it) % args.reps
        daqp.solve(np.eye(2), -u_refs[i], A[i], b[i])

    def run_osqp():
        i = next(it) % args.reps
        A_p.value, b_p.value, r_p.value = A[i], b[i], u_refs[i]
        prob.solve(solver=cp.OSQP, warm_start=True)

    xb = jnp.asarray(sample_states(rng, centers, args.batch))
    ub = jnp.asarray(rng.uniform(-3.0, 3.0, size=(args.batch, 2)))
    batched(xb, ub).u.block_until_ready()

    t = {
        "fscbf_step_single": median_time(run_step, args.reps),
        "fscbf_qp_only_single": median_time(run_qp, args.reps),
        "cvxpy_osqp_qp_only": median_time(run_osqp, args.reps),
        "daqp_qp_only": median_time(run_daqp, args.reps),
    }
    t_batch = median_time(lambda: batched(xb, ub).u.block_until_ready(), 20)
    t["fscbf_step_batched_per_robot"] = t_batch / args.batch

    ref = t["cvxpy_osqp_qp_only"]
    print(
        f"dynamic unicycle, 9 circle HOCBFs + 4 bound rows (N = {N}), float64, "
        f"{os.cpu_count()} CPUs, jax {jax.__version__} on {jax.devices()[0].platform}"
    )
    print(
        f"agreement on {n_feas} feasible of {args.reps} instances: max |u - u_daqp| = "
        f"{err_daqp:.1e}, max |u - u_osqp| = {err_osqp:.1e}; verdict mismatches vs daqp: "
        f"{verdict_mismatch}"
    )
    print(f"{'what':40s} {'median':>12s} {'cvxpy+OSQP / this':>18s}")
    for k, v in t.items():
        print(f"{k:40s} {v * 1e6:10.1f} us {ref / v:17.1f}x")
    result = {
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "jax": jax.__version__,
            "platform": jax.devices()[0].platform,
        },
        "seed": args.seed,
        "reps": args.reps,
        "batch": args.batch,
        "rows": N,
        "median_seconds": t,
        "ratio_vs_cvxpy_osqp": {k: ref / v for k, v in t.items()},
        "agreement": {
            "feasible_instances": n_feas,
            "max_abs_err_daqp": err_daqp,
            "max_abs_err_osqp": err_osqp,
            "verdict_mismatch_daqp": verdict_mismatch,
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
