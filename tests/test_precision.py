"""The core suite in both precisions (issue 10, item 1): every estimator, its gradient,
the QP and both filters' steps against independent references, parametrised over float32
and float64, with float32's tolerances stated here (and measured in
`benchmarks/accuracy_float32.py`, the README's table).

The instances are float32-representable, so both precisions solve the same problem and
the float64 references (scipy/qhull, HiGHS, cvxpy + Clarabel, finite differences in
float64) apply to both."""

from __future__ import annotations

import functools

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    CLARABEL_TOL,
    cast_floats,
    clarabel_ellipsoid,
    highs_chebyshev,
    random_polytope,
    scipy_volume,
)

import fscbf
from fscbf import GeometryStatus, Polytope, QPStatus, StepStatus
from fscbf.studies import crowd

DTYPES = {"float32": jnp.float32, "float64": jnp.float64}
#: relative tolerances per dtype: float64's are the core suite's, float32's the stated ones
RTOL = {
    "exact": {"float64": 1e-9, "float32": 2e-6},
    "chebyshev": {"float64": 1e-9, "float32": 2e-6},
    "ellipsoid": {"float64": 1e-6, "float32": 2e-4},  # float32: its duality gap 1e-4
    "smooth": {"float64": 1e-9, "float32": 2e-5},  # against float64's own V_s
    "cbf_qp": {"float64": 1e-6, "float32": 2e-5},
    "grad": {"float64": 1e-5, "float32": 1e-4},
    "filter": {"float32": 1e-3},  # float32 against float64
}
CLARABEL = dict(solver=cp.CLARABEL, **CLARABEL_TOL)
N = 12


def _instances(m: int, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """`count` random bounded polytopes of `N` rows, rounded to float32 (kept in float64)."""
    rng = np.random.default_rng(seed)
    data = [random_polytope(rng, m, N) for _ in range(count)]
    A = np.stack([d[0] for d in data]).astype(np.float32).astype(np.float64)
    b = np.stack([d[1] for d in data]).astype(np.float32).astype(np.float64)
    return A, b


def _opts(name: str, m: int) -> dict:
    """smooth's box and sharpness held fixed, so that its gradient is the derivative of its
    value (by default both follow the bounding box, which its gradient holds fixed)."""
    if name != "smooth":
        return {}
    box = fscbf.Box(-3.5 * np.ones(m), 3.5 * np.ones(m))
    return {"box": box, "sharpness": 8.0, "resolution": 64 if m == 2 else 16}


def _one(A, b):
    P = Polytope(A, b)
    m = A.shape[1]
    out = {}
    for name in ("exact", "chebyshev", "ellipsoid", "smooth"):
        (v, s), g = jax.value_and_grad(
            lambda bb, n=name: (lambda r: (r.volume, r.status))(
                fscbf.volume_result(Polytope(A, bb), n, **_opts(n, m))
            ),
            has_aux=True,
        )(b)
        out[name] = (v, s, g)
    mc = fscbf.volume_result(P, "monte_carlo", key=jax.random.key(1), samples=4096)
    out["monte_carlo"] = (mc.volume, mc.status, mc.stderr)
    ball = fscbf.chebyshev_ball(P)
    out["ball"] = (ball.radius, ball.status)
    E = fscbf.inscribed_ellipsoid(P)
    out["ellipsoid_set"] = (E.B, E.d)
    return out


_batched = jax.jit(jax.vmap(_one))
_qp_batched = jax.jit(
    jax.vmap(lambda A, b: (lambda q: (q.u, q.status))(fscbf.cbf_qp(Polytope(A, b), 2.5 + 0 * A[0])))
)


@functools.cache
def _results(m: int, dtype: str):
    A, b = _instances(m, 24, 100 + m)
    dt = DTYPES[dtype]
    out = _batched(jnp.asarray(A, dt), jnp.asarray(b, dt))
    return A, b, jax.tree_util.tree_map(np.asarray, out)


@functools.cache
def _results64(m: int):
    return _results(m, "float64")


@pytest.mark.parametrize(
    ("m", "dtype"),
    [
        # ~45 s each: every method over 40 instances in one dtype; the default tier checks
        # each method in float32 in test_geometry_* and test_fuzz at small sizes
        pytest.param(2, "float32", marks=pytest.mark.slow),
        pytest.param(2, "float64", marks=pytest.mark.slow),
        pytest.param(3, "float32", marks=pytest.mark.slow),
        pytest.param(3, "float64", marks=pytest.mark.slow),
    ],
)
def test_volumes_against_references(m, dtype):
    A, b, out = _results(m, dtype)
    ref = np.array([scipy_volume(a, c) for a, c in zip(A, b, strict=True)])
    v, s, _ = out["exact"]
    assert np.all(s == GeometryStatus.OK)
    np.testing.assert_allclose(v, ref, rtol=RTOL["exact"][dtype])
    # Chebyshev radius against HiGHS
    radius, s = out["ball"]
    assert np.all(s == GeometryStatus.OK)
    for i in range(len(A)):
        _, r_ref = highs_chebyshev(A[i], b[i])
        assert radius[i] == pytest.approx(r_ref, rel=RTOL["chebyshev"][dtype])
    # the inscribed ellipsoid against Clarabel (6 instances)
    B, _ = out["ellipsoid_set"]
    for i in range(6):
        B_ref, _ = clarabel_ellipsoid(A[i], b[i])
        det = np.linalg.det(B_ref)
        assert np.linalg.det(B[i]) == pytest.approx(det, rel=RTOL["ellipsoid"][dtype])
    # smooth against float64's own V_s (its reference is exact's bound V_s <= V)
    vs, s, _ = out["smooth"]
    assert np.all(s == GeometryStatus.OK) and np.all(vs <= ref * (1 + 1e-6))
    np.testing.assert_allclose(vs, _results64(m)[2]["smooth"][0], rtol=RTOL["smooth"][dtype])
    # Monte Carlo within 5 standard errors of the exact volume
    vm, s, se = out["monte_carlo"]
    assert np.all(s == GeometryStatus.OK) and np.all(np.abs(vm - ref) <= 5 * se + 1e-6)


@pytest.mark.slow  # four methods' gradients per dtype, ~30 s each (float64: test_geometry_*)
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_gradients_against_float64_finite_differences(dtype):
    """dV/db of exact, chebyshev, ellipsoid and smooth against central differences of the
    float64 value (the gradient at a generic instance is unique)."""
    A, b, out = _results(2, dtype)
    f64 = jax.jit(
        jax.vmap(
            lambda A, b: jnp.stack(
                [
                    fscbf.volume(Polytope(A, b), n, **_opts(n, 2))
                    for n in ("exact", "chebyshev", "ellipsoid", "smooth")
                ]
            )
        )
    )
    h = 1e-6
    k = 6  # instances checked
    eye = np.eye(N)
    fd = np.stack(
        [
            (
                np.asarray(f64(jnp.asarray(A[:k]), jnp.asarray(b[:k] + h * eye[j])))
                - np.asarray(f64(jnp.asarray(A[:k]), jnp.asarray(b[:k] - h * eye[j])))
            )
            / (2 * h)
            for j in range(N)
        ],
        axis=-1,
    )  # (k, methods, N)
    for n, name in enumerate(("exact", "chebyshev", "ellipsoid", "smooth")):
        g = out[name][2][:k]
        scale = np.abs(fd[:, n]).max(axis=1, keepdims=True)
        assert np.all(np.abs(g - fd[:, n]) <= RTOL["grad"][dtype] * scale + 1e-6), name


@pytest.mark.parametrize("dtype", sorted(DTYPES))
@pytest.mark.parametrize("m", [2, pytest.param(3, marks=pytest.mark.slow)])
def test_cbf_qp_against_clarabel(m, dtype):
    A, b = _instances(m, 24, 100 + m)
    dt = DTYPES[dtype]
    u, s = (np.asarray(v) for v in _qp_batched(jnp.asarray(A, dt), jnp.asarray(b, dt)))
    assert np.all(s == QPStatus.SOLVED)
    x = cp.Variable(m)
    for i in range(len(A)):
        cp.Problem(cp.Minimize(cp.sum_squares(x - 2.5)), [A[i] @ x <= b[i]]).solve(**CLARABEL)
        np.testing.assert_allclose(u[i], x.value, rtol=0, atol=RTOL["cbf_qp"][dtype] * 3)


SCENE = crowd.build()


@functools.cache
def _filter_steps(dtype: str):
    dt = DTYPES[dtype]
    ctrls = cast_floats(
        {
            "cbf-qp": crowd.controller(SCENE, "cbf-qp"),
            "fs-cbf-qp": crowd.controller(SCENE, "fs-cbf-qp", method="chebyshev"),
        },
        dt,
    )
    env = cast_floats(SCENE.env, dt)
    return jax.jit(
        jax.vmap(lambda x, u: {k: c(jnp.asarray(0.0, dt), x, env, u) for k, c in ctrls.items()})
    )


@pytest.mark.slow  # both filters in both dtypes, ~30 s (float32 steps: test_fuzz)
def test_filter_steps_agree_across_precisions():
    """Both filters' steps at 30 states near the crowd's start: float32's status matches
    float64's; where both kept the FS row (float32 re-solves as the CBF-QP, `fs_row`
    False, where round-off defeats the lifted QP: a steep FS row), `u` matches to 1e-3
    relative (the FS row carries a volume derivative)."""
    rng = np.random.default_rng(5)
    x = (np.asarray(SCENE.x0) + 0.3 * rng.normal(size=(30, 4))).astype(np.float32)
    u = rng.normal(size=(30, 2)).astype(np.float32) * 2
    r64 = jax.tree_util.tree_map(
        np.asarray,
        _filter_steps("float64")(jnp.asarray(x, jnp.float64), jnp.asarray(u, jnp.float64)),
    )
    r32 = jax.tree_util.tree_map(
        np.asarray, _filter_steps("float32")(jnp.asarray(x), jnp.asarray(u))
    )
    fs64, fs32 = r64["fs-cbf-qp"].fs, r32["fs-cbf-qp"].fs
    assert np.mean(fs64.fs_row == fs32.fs_row) >= 0.85
    assert not np.any(fs32.fs_row & ~fs64.fs_row)  # float32 only ever drops it
    for name in r64:
        s64, s32 = r64[name].status, r32[name].status
        np.testing.assert_array_equal(s32, s64)
        both = s64 == StepStatus.SOLVED
        if name == "fs-cbf-qp":
            both &= fs64.fs_row == fs32.fs_row
        assert both.sum() >= 20, name
        du = np.abs(r32[name].u[both] - r64[name].u[both])
        assert np.all(du <= RTOL["filter"]["float32"] * (1 + np.abs(r64[name].u[both]))), name
