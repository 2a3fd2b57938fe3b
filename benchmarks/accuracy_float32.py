"""Accuracy of float32 against float64, per method: the table the README quotes.

For random bounded polytopes (m = 2 and 3, 6 to 12 rows: random rows around an interior
point plus a box, and the same with one row nearly parallel to another), each entry point
runs on the float32 numbers and on the same numbers cast exactly to float64; the table
gives the median and the largest relative difference of the value and of the gradient in
`b`, and how often float32's status differs from float64's, for plain instances, for
those with a nearly parallel pair, and for those with a far row (a gain at round-off,
1e-9 to 1e-2, or an offset 1e2 to 1e8 times the set's), apart. `cbf_qp` compares `u`.
Monte Carlo draws other samples in each dtype, so its row is its sampling noise
(~1/sqrt(4096)), not round-off.

    python benchmarks/accuracy_float32.py [--count 200] [--json results/bench/precision.json]

Numbers, not timings: nothing here depends on the machine's load.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # the script's choice, not the library's

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import fscbf  # noqa: E402
from fscbf import GeometryStatus, Polytope, QPStatus  # noqa: E402
from fscbf.geometry import METHODS  # noqa: E402

N = 12


def instances(rng: np.random.Generator, m: int, count: int) -> tuple[np.ndarray, np.ndarray]:
    """`count` polytopes padded to `N` rows (masked padding), every other one with a row
    `1e-4` rad from another; float32-representable."""
    A = np.zeros((count, N, m))
    b = -np.ones((count, N))
    mask = np.zeros((count, N), bool)
    for k in range(count):
        n = int(rng.integers(6, N + 1))
        r = n - 2 * m
        a = rng.normal(size=(r, m))
        c = rng.exponential(1.0, size=r) + 0.05
        if k % 2 and r >= 2:
            a[-1] = a[0] + 1e-4 * np.linalg.norm(a[0]) * rng.normal(size=m)
            c[-1] = c[0]
        A[k, :n] = np.concatenate([a, np.eye(m), -np.eye(m)])
        b[k, :n] = np.concatenate([c, 2.0 * np.ones(2 * m)])
        mask[k, :n] = True
    A, b = A.astype(np.float32).astype(np.float64), b.astype(np.float32).astype(np.float64)
    return A, b, mask


def far_instances(
    rng: np.random.Generator, m: int, count: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`count` polytopes as :func:`instances` (no near-parallel pair), each with one far
    row: its gain scaled to `10^U(-9, -2)` (a barrier flat in the input: redundant) or,
    every other one, its offset scaled by `10^U(2, 8)`; float32-representable."""
    A, b, mask = instances(rng, m, 4 * count)
    # plain ones whose first row is a random row, not the box's (its far copy would
    # stretch the box: an elongated set, not a far row)
    keep = np.flatnonzero((np.arange(4 * count) % 2 == 0) & (mask.sum(axis=1) > 2 * m))
    keep = keep[:count]
    A, b, mask = A[keep].copy(), b[keep].copy(), mask[keep]
    for k in range(count):
        if k % 2:
            b[k, 0] *= 10.0 ** rng.uniform(2, 8)
        else:
            A[k, 0] *= 10.0 ** rng.uniform(-9, -2) / np.linalg.norm(A[k, 0])
    A, b = A.astype(np.float32).astype(np.float64), b.astype(np.float32).astype(np.float64)
    return A, b, mask


def _opts(name: str) -> dict:
    return {"key": jax.random.key(0)} if name == "monte_carlo" else {}


def _one(A, b, mask):
    out = {}
    for name in METHODS:
        if name == "exact" and A.shape[1] > 3:
            continue

        def vol(bb, name=name):
            r = fscbf.volume_result(Polytope(A, bb, mask), name, **_opts(name))
            return r.volume, r.status

        if name == "monte_carlo":  # no derivative (it refuses one): its row says 0
            (v, s), g = vol(b), jnp.zeros_like(b)
        else:
            (v, s), g = jax.value_and_grad(vol, has_aux=True)(b)
        out[name] = (v, s, g)
    u_ref = jnp.full(A.shape[1], 3.0, A.dtype)
    q = fscbf.cbf_qp(Polytope(A, b, mask), u_ref)
    out["cbf_qp"] = (q.u, q.status)
    return out


_batched = jax.jit(jax.vmap(_one))


def _rel(x32: np.ndarray, x64: np.ndarray, axis=None) -> np.ndarray:
    num = np.linalg.norm(np.atleast_1d(x32 - x64).reshape(len(x32), -1), axis=1)
    den = np.linalg.norm(np.atleast_1d(x64).reshape(len(x64), -1), axis=1)
    return num / np.maximum(den, 1e-300)


def _row(n, differs, ev, eg=None) -> dict:
    def stat(e, f):
        return None if e is None or not e.size else float(f(e))

    return {
        "instances": int(n),
        "status_differs": int(np.sum(differs)),
        "value_rel_median": stat(ev, np.median),
        "value_rel_max": stat(ev, np.max),
        "grad_b_rel_median": stat(eg, np.median),
        "grad_b_rel_max": stat(eg, np.max),
    }


def table(count: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    rows = {}
    for m in (2, 3):
        A, b, mask = instances(rng, m, count)
        far = far_instances(rng, m, count // 2)
        A, b, mask = (np.concatenate([x, y]) for x, y in zip((A, b, mask), far, strict=True))
        r64 = jax.tree_util.tree_map(np.asarray, _batched(jnp.asarray(A), jnp.asarray(b), mask))
        r32 = jax.tree_util.tree_map(
            np.asarray,
            _batched(jnp.asarray(A, jnp.float32), jnp.asarray(b, jnp.float32), mask),
        )
        i = np.arange(len(A))
        kinds = {
            "plain": (i < count) & (i % 2 == 0),
            "near-parallel": (i < count) & (i % 2 == 1),
            "far row": i >= count,
        }
        for kind, sel in kinds.items():
            for name in METHODS:
                v64, s64, g64 = (x[sel] for x in r64[name])
                v32, s32, g32 = (x[sel] for x in r32[name])
                ok = (s64 == GeometryStatus.OK) & (s32 == GeometryStatus.OK)
                ev, eg = _rel(v32[ok], v64[ok]), _rel(g32[ok], g64[ok])
                rows[f"{name} m={m} {kind}"] = _row(sel.sum(), s32 != s64, ev, eg)
            u64, q64 = (x[sel] for x in r64["cbf_qp"])
            u32, q32 = (x[sel] for x in r32["cbf_qp"])
            ok = (q64 == QPStatus.SOLVED) & (q32 == QPStatus.SOLVED)
            rows[f"cbf_qp m={m} {kind}"] = _row(sel.sum(), q32 != q64, _rel(u32[ok], u64[ok]))
    return {"seed": seed, "count": count, "rows": rows}


def markdown(res: dict) -> str:
    lines = [
        "| method | status differs | value: median | value: max | grad b: median | grad b: max |",
        "|---|---|---|---|---|---|",
    ]

    def f(x):
        return "-" if x is None else f"{x:.1e}"

    for k, r in res["rows"].items():
        lines.append(
            f"| {k} | {r['status_differs']}/{r['instances']} | {f(r['value_rel_median'])} | "
            f"{f(r['value_rel_max'])} | {f(r.get('grad_b_rel_median'))} | "
            f"{f(r.get('grad_b_rel_max'))} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    res = table(args.count, args.seed)
    print(markdown(res))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
