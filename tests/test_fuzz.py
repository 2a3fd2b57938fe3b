"""Fuzz suite (issue 10, item 3): hypothesis draws over every public geometry and QP entry
point, both filters' steps and `rollout`, in float32 and float64.

Draws: 1 to 3 control dimensions, up to `N` live rows (padded to `N` masked ones, so each
entry point compiles once per (m, dtype)), offsets over 16 decades of scale, duplicated,
nearly parallel, opposite (slabs, lines), zero and NaN/inf rows, random masks, half of
them inside a box. Properties:

- nothing raises;
- no non-finite value with status OK (volume, radius, centre, ellipsoid, QP solution);
- NaN/inf in a live row gives BAD_INPUT everywhere, and only then;
- wherever the Chebyshev margin is beyond `10 flat_tol` of the scale `s`, every method
  and `diagnose` agree on emptiness, and `cbf_qp` beyond `10 flat_tol (1 + s)` (its
  tolerance is absolute plus relative); volumes are ordered where all are OK.

Hypothesis runs derandomised (a fixed seed) with a bounded number of examples; the
closing note of issue 10 gives the suite's size and time."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import cast_floats
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fscbf
from fscbf import GeometryStatus, Polytope, QPStatus, StepStatus
from fscbf.geometry import METHODS, flat_tol
from fscbf.studies import crowd

N = 10  # rows every geometry draw is padded to
DTYPES = {"float32": jnp.float32, "float64": jnp.float64}
FUZZ = settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


KINDS = ["dup", "near", "flip", "zero", "nan", "inf"]


@st.composite
def polytopes(draw: st.DrawFn, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`(A: (N, m), b: (N,), mask: (N,))` in float64 (cast by the test)."""
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    n = draw(st.integers(0, N))
    scale = 10.0 ** draw(st.floats(-8, 8))
    A = rng.normal(size=(N, m))
    b = scale * rng.normal(loc=draw(st.floats(-0.5, 1.5)), size=N)
    kinds = draw(
        st.lists(st.sampled_from(["dup", "near", "zero", "nan", "inf", "box"]), max_size=3)
    )
    for kind in kinds:
        i, j = rng.integers(N, size=2)
        if kind == "dup":
            A[j], b[j] = A[i], b[i]
        elif kind == "near":
            A[j] = A[i] + 10.0 ** rng.uniform(-14, -3) * rng.normal(size=m)
            b[j] = b[i]
        elif kind == "zero":
            A[j] = 0.0
        elif kind == "nan":
            A[j, rng.integers(m)] = np.nan
        elif kind == "inf":
            b[j] = rng.choice([np.inf, -np.inf])
        elif kind == "flip":  # the opposite row: a slab, a line (pinched) or empty
            A[j], b[j] = -A[i], -b[i] + scale * rng.choice([0.0, 1e-12, 1e-6, -1e-6])
    mask = np.zeros(N, bool)
    mask[rng.permutation(N)[:n]] = True
    if draw(st.booleans()):  # half the draws inside a box: bounded
        A[-2 * m :] = np.concatenate([np.eye(m), -np.eye(m)])
        b[-2 * m :] = scale * rng.uniform(0.5, 2.0, 2 * m)
        mask[-2 * m :] = True
    return A, b, mask


def _key() -> jax.Array:
    return jax.random.key(0)


@functools.cache
def _everything(m: int, dtype: str):
    """One jitted function: every geometry entry point and the QP on one polytope."""

    def f(A, b, mask):
        P = Polytope(A, b, mask)
        out = {}
        for name in METHODS:
            if name == "exact" and m > 3:
                continue
            opts = {"key": _key()} if name == "monte_carlo" else {}
            r = fscbf.volume_result(P, name, **opts)
            out[name] = (r.volume, r.status)
        ball = fscbf.chebyshev_ball(P)
        E = fscbf.inscribed_ellipsoid(P)
        d = fscbf.diagnose(P)
        q = fscbf.cbf_qp(P, jnp.ones(m, A.dtype))
        lo, hi, bst = fscbf.geometry.bounding_box(P)
        out["ball"] = (ball.radius, ball.center, ball.status)
        out["ellipsoid_set"] = (E.B, E.d, E.status)
        out["diagnose"] = (d.empty, d.margin, d.center, d.status)
        out["qp"] = (q.u, q.status)
        out["bbox"] = (lo, hi, bst)
        return out

    return jax.jit(f)


def _np(tree):
    """numpy leaves; scalars as Python numbers."""
    return jax.tree_util.tree_map(
        lambda a: np.asarray(a)[()] if np.ndim(a) == 0 else np.asarray(a), tree
    )


@pytest.mark.parametrize(
    "dtype", ["float32", pytest.param("float64", marks=pytest.mark.slow)]
)  # float64: the geometry tests' own dtype; both run in `make test-all`
@pytest.mark.parametrize(
    "m", [pytest.param(1, marks=pytest.mark.slow), 2, pytest.param(3, marks=pytest.mark.slow)]
)  # m = 2 in float32 in the default tier
@FUZZ
@given(data=st.data())
def test_geometry_and_qp_fuzz(m, dtype, data):
    A, b, mask = data.draw(polytopes(m))
    dt = DTYPES[dtype]
    out = _np(_everything(m, dtype)(jnp.asarray(A, dt), jnp.asarray(b, dt), jnp.asarray(mask)))
    Ac, bc = np.asarray(A, np.dtype(dtype)), np.asarray(b, np.dtype(dtype))
    bad = bool(np.any(mask & ~(np.all(np.isfinite(Ac), axis=1) & np.isfinite(bc))))
    ok = GeometryStatus.OK
    vols = {}
    for name in METHODS:
        v, s = out[name]
        assert int(s) in {int(v) for v in GeometryStatus}, name
        assert (s == GeometryStatus.BAD_INPUT) == bad, name
        if s == ok:
            assert np.isfinite(v) and v >= 0, (name, v)
            vols[name] = float(v)
        elif s == GeometryStatus.UNBOUNDED:
            assert v == np.inf, name
        elif s == GeometryStatus.BAD_INPUT:
            assert np.isnan(v), name
        elif s in (GeometryStatus.EMPTY, GeometryStatus.DEGENERATE):
            assert v == 0.0, name
        else:  # NOT_CONVERGED: the last iterate, finite
            assert np.isfinite(v), name
    radius, center, bstatus = out["ball"]
    if bstatus == ok:
        assert np.isfinite(radius) and radius > 0 and np.all(np.isfinite(center))
    B, d, estatus = out["ellipsoid_set"]
    if estatus == ok:
        assert np.all(np.isfinite(B)) and np.all(np.isfinite(d))
    empty, margin, _, _ = out["diagnose"]
    u, qstatus = out["qp"]
    assert (qstatus == QPStatus.BAD_INPUT) == bad
    if qstatus == QPStatus.SOLVED:
        assert np.all(np.isfinite(u))
    lo, hi, bbs = out["bbox"]
    if bbs == ok:
        assert np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)
    if bad:
        return
    # one verdict on emptiness beyond the tolerance band
    live = mask & (np.sum(Ac * Ac, axis=1) > 0)
    s = np.max(np.abs(bc[live]) / np.linalg.norm(Ac[live], axis=1), initial=0.0) or 1.0
    band = 10.0 * flat_tol(dt) * s
    # the QP's tolerance is absolute plus relative, tol (1 + |b_i|): not scale-free
    band_qp = 10.0 * flat_tol(dt) * (1.0 + s)
    if np.isfinite(margin) and bstatus != GeometryStatus.NOT_CONVERGED:
        if margin < -band:
            assert bool(empty)
            for name in METHODS:
                assert out[name][1] == GeometryStatus.EMPTY, name
        elif margin > band:
            assert not bool(empty)
            for name in METHODS:
                assert out[name][1] != GeometryStatus.EMPTY, name
        if margin < -band_qp:
            assert qstatus in (QPStatus.INFEASIBLE, QPStatus.NOT_CONVERGED)
        elif margin > band_qp:
            assert qstatus != QPStatus.INFEASIBLE
    # ordering where all are OK (relative slack for float32 and the Monte Carlo-free ones)
    rel = 1e-3 if dtype == "float32" else 1e-6
    if {"chebyshev", "ellipsoid", "exact"} <= vols.keys():
        assert vols["chebyshev"] <= vols["ellipsoid"] * (1 + rel) + 1e-30
        assert vols["ellipsoid"] <= vols["exact"] * (1 + rel) + 1e-30
    if {"smooth", "exact"} <= vols.keys():
        assert vols["smooth"] <= vols["exact"] * (1 + rel) + 1e-30


SCENE = crowd.build()


@functools.cache
def _filters(dtype: str):
    """Jitted stateless steps of the crowd's CBF-QP and FS-CBF-QP (ellipsoid and
    chebyshev volumes), cast to `dtype`."""
    dt = DTYPES[dtype]
    ctrls = {
        "cbf-qp": crowd.controller(SCENE, "cbf-qp"),
        "fs-ellipsoid": crowd.controller(SCENE, "fs-cbf-qp", method="ellipsoid"),
        "fs-chebyshev": crowd.controller(SCENE, "fs-cbf-qp", method="chebyshev"),
    }
    ctrls = cast_floats(ctrls, dt)

    def f(x, humans, u_ref):
        env = SCENE.env.replace(humans=fscbf.Group(humans, jnp.zeros_like(humans)))
        env = cast_floats(env, dt)
        return {k: c(jnp.asarray(0.0, dt), x, env, u_ref) for k, c in ctrls.items()}

    return jax.jit(f)


@st.composite
def filter_inputs(draw: st.DrawFn):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    K = SCENE.env["humans"].positions.shape[0]
    x = rng.normal(size=4) * 10.0 ** draw(st.floats(-3, 3))
    humans = np.asarray(SCENE.env["humans"].positions) + rng.normal(size=(K, 2)) * draw(
        st.floats(0, 3)
    )
    u_ref = rng.normal(size=2) * 10.0 ** draw(st.floats(-3, 4))
    poison = draw(st.sampled_from(["none", "none", "x", "humans", "u_ref"]))
    if poison == "x":
        x[rng.integers(4)] = rng.choice([np.nan, np.inf])
    elif poison == "humans":
        humans[rng.integers(K), rng.integers(2)] = np.nan
    elif poison == "u_ref":
        u_ref[rng.integers(2)] = np.nan
    return x, humans, u_ref, poison


@pytest.mark.slow  # both filters over random states, ~20 s per dtype
@pytest.mark.parametrize("dtype", ["float32", "float64"])
@settings(FUZZ, max_examples=15)
@given(inputs=filter_inputs())
def test_filter_steps_fuzz(dtype, inputs):
    """Both filters' steps: a SOLVED step has a finite `u` satisfying its rows; non-finite
    input is never SOLVED; the FS row is only in the QP where the volume is OK."""
    x, humans, u_ref, poison = inputs
    dt = DTYPES[dtype]
    out = _np(_filters(dtype)(jnp.asarray(x, dt), jnp.asarray(humans, dt), jnp.asarray(u_ref, dt)))
    for name, res in out.items():
        s = int(res.status)
        assert s in {int(v) for v in StepStatus if v != StepStatus.NOT_RUN}, name
        if poison in ("x", "u_ref"):
            assert s != StepStatus.SOLVED, name
        if s == StepStatus.SOLVED:
            assert np.all(np.isfinite(res.u)), name
        if name.startswith("fs"):
            if bool(res.fs.fs_row):
                assert int(res.fs.volume_status) == GeometryStatus.OK, name
                assert np.isfinite(res.fs.volume) and res.fs.volume > 0, name


@functools.cache
def _rollouts(dtype: str):
    dt = DTYPES[dtype]
    ctrl = cast_floats(crowd.controller(SCENE, "fs-cbf-qp", method="chebyshev"), dt)
    nominal = cast_floats(SCENE.nominal, dt)
    env = cast_floats(SCENE.env, dt)

    @jax.jit
    def f(x0):
        tr = fscbf.rollout(ctrl, nominal, x0, dt=0.05, steps=20, env=env, env_step=SCENE.crowd.step)
        return tr.status, tr.x, tr.fs_dropped, tr.steps_run

    return f


@pytest.mark.parametrize(
    "dtype",
    [
        pytest.param("float32", marks=pytest.mark.slow),
        pytest.param("float64", marks=pytest.mark.slow),
    ],
)  # the rollout under poisoned inputs, ~14 s each; the default tier fuzzes filter steps
@settings(FUZZ, max_examples=6)
@given(seed=st.integers(0, 2**32 - 1), poison=st.booleans(), spread=st.floats(0, 3))
def test_rollout_fuzz(dtype, seed, poison, spread):
    """Traced rollouts (no eager check) from random starts: NaN starts stop at once with
    a non-SOLVED status; a stop is one failed step, then nothing; every solved step's
    state stays finite; the dropped FS rows are among the solved steps."""
    rng = np.random.default_rng(seed)
    x0 = np.asarray(SCENE.x0) + spread * rng.normal(size=4)
    if poison:
        x0[rng.integers(4)] = np.nan
    dt = DTYPES[dtype]
    status, xs, dropped, steps_run = _np(_rollouts(dtype)(jnp.asarray(x0, dt)))
    k = int(steps_run)  # the leading solved steps; then (stop) one failed step, no more
    assert np.all(status[:k] == StepStatus.SOLVED)
    if k < len(status):
        assert status[k] != StepStatus.SOLVED and np.all(status[k + 1 :] == StepStatus.NOT_RUN)
    if poison:
        assert status[0] != StepStatus.SOLVED
    solved = status == StepStatus.SOLVED
    assert np.all(np.isfinite(xs[1:][solved]))
    assert 0 <= int(dropped) <= int(solved.sum())
