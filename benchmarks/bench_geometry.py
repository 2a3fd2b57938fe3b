"""Benchmark: value + gradient (w.r.t. A and b) of the feasible-space volume by the
Chebyshev ball, the inscribed ellipsoid and the exact method, m = 2, N = 15 and 30,
float64 on the CPU; a single jitted call and per instance in a vmapped batch, next to
cvxpylayers (JAX interface, diffcp + SCS) doing the same forward + backward for the
Chebyshev LP and the ellipsoid, all measured in this run.

    python benchmarks/bench_geometry.py [--reps 50] [--batch 1000]
        [--out results/bench_geometry.json]

cvxpy and cvxpylayers are benchmark-only dependencies, never imported by fscbf.
"""

from __future__ import annotations

import argparse
import json
import os
import warnings
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # the benchmark's choice, not the library's

import cvxpy as cp  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from cvxpylayers.jax import CvxpyLayer  # noqa: E402
from timing import median_time  # noqa: E402

import fscbf  # noqa: E402
from fscbf import Polytope  # noqa: E402


def instances(rng: np.random.Generator, N: int, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Random bounded polygons: N - 4 random rows around the origin plus a box."""
    k = N - 4
    A = rng.normal(size=(count, k, 2))
    b = rng.exponential(1.0, size=(count, k)) + 0.05
    box = np.concatenate([np.eye(2), -np.eye(2)])
    A = np.concatenate([A, np.broadcast_to(box, (count, 4, 2))], axis=1)
    b = np.concatenate([b, np.full((count, 4), 2.0)], axis=1)
    return A, b


def cvxpylayers_cheb(N: int):
    A, b, nrm = cp.Parameter((N, 2)), cp.Parameter(N), cp.Parameter(N)
    c, r = cp.Variable(2), cp.Variable()
    prob = cp.Problem(cp.Maximize(r), [A @ c + cp.multiply(nrm, r) <= b])
    layer = CvxpyLayer(prob, parameters=[A, b, nrm], variables=[c, r])

    def vol(A_, b_):
        _, r_ = layer(A_, b_, jnp.linalg.norm(A_, axis=1))
        return jnp.pi * r_**2

    return jax.value_and_grad(vol, argnums=(0, 1))


def cvxpylayers_ellipsoid(N: int):
    A, b = cp.Parameter((N, 2)), cp.Parameter(N)
    B, d = cp.Variable((2, 2), PSD=True), cp.Variable(2)
    cons = [cp.norm(B @ A[i]) + A[i] @ d <= b[i] for i in range(N)]
    prob = cp.Problem(cp.Maximize(cp.log_det(B)), cons)
    layer = CvxpyLayer(prob, parameters=[A, b], variables=[B, d])

    def vol(A_, b_):
        B_, _ = layer(A_, b_)
        return jnp.pi * jnp.linalg.det(B_)

    return jax.value_and_grad(vol, argnums=(0, 1))


def ours(method: str):
    def vol(A_, b_):
        return fscbf.volume(Polytope(A_, b_), method)

    vg = jax.value_and_grad(vol, argnums=(0, 1))
    return jax.jit(vg), jax.jit(jax.vmap(vg))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--ref-reps", type=int, default=10)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("results/bench_geometry.json"))
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    rng = np.random.default_rng(args.seed)
    rows = []
    for N in (15, 30):
        A, b = instances(rng, N, args.batch)
        A0, b0 = jnp.asarray(A[0]), jnp.asarray(b[0])
        refs = {"chebyshev": cvxpylayers_cheb(N), "ellipsoid": cvxpylayers_ellipsoid(N)}
        for method in ("chebyshev", "ellipsoid", "exact"):
            single, batched = ours(method)
            t_single = median_time(
                lambda s=single, A0=A0, b0=b0: jax.block_until_ready(s(A0, b0)), args.reps
            )
            t_batch = (
                median_time(
                    lambda f=batched, A=A, b=b: jax.block_until_ready(f(A, b)),
                    max(3, args.reps // 10),
                )
                / args.batch
            )
            row = {
                "N": N,
                "method": method,
                "fscbf_single_s": t_single,
                "fscbf_batched_per_instance_s": t_batch,
            }
            v, (_, gb) = single(A0, b0)
            if method in refs:
                ref = refs[method]
                rv, (_, rb) = ref(A0, b0)
                t_ref = median_time(
                    lambda r=ref, A0=A0, b0=b0: jax.block_until_ready(r(A0, b0)), args.ref_reps
                )
                row.update(
                    cvxpylayers_s=t_ref,
                    speedup_single=t_ref / t_single,
                    speedup_batched=t_ref / t_batch,
                    value_rel_diff=float(abs(v - rv) / abs(rv)),
                    grad_b_rel_diff=float(jnp.max(jnp.abs(gb - rb)) / jnp.max(jnp.abs(gb))),
                )
            rows.append(row)
    print(f"m = 2, float64, {os.cpu_count()} CPUs, jax {jax.__version__}, batch {args.batch}")
    hdr = (
        f"{'N':>3} {'method':10} {'single':>10} {'batched/inst':>13} {'cvxpylayers':>12} "
        f"{'x single':>9} {'x batched':>10} {'|dV| rel':>9} {'|dV/db| rel':>11}"
    )
    print(hdr)
    for r in rows:
        ref = r.get("cvxpylayers_s")
        print(
            f"{r['N']:>3} {r['method']:10} {r['fscbf_single_s'] * 1e6:8.1f}us "
            f"{r['fscbf_batched_per_instance_s'] * 1e6:11.2f}us "
            + (
                f"{ref * 1e3:10.2f}ms {r['speedup_single']:8.0f}x {r['speedup_batched']:9.0f}x "
                f"{r['value_rel_diff']:9.1e} {r['grad_b_rel_diff']:11.1e}"
                if ref
                else ""
            )
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps({"seed": args.seed, "batch": args.batch, "rows": rows}, indent=2))
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
