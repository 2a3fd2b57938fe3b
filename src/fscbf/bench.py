r"""`fscbf bench`: the benchmark suite. Every entry is a ratio to a reference measured in
the same run (or, for Table 1, the authors' published per-step time):

- `cbf_qp_step`: one CBF-QP step (rows + QP, ahead-of-time compiled) against cvxpy + OSQP
  and against `daqp` called from Python, both solving the same QP (rows given);
- `fs_cbf_qp_step`: one FS-CBF-QP step of the crowd scene (ellipsoid + gradient + QP,
  compiled, the previous step's state) against the same step with cvxpylayers (ellipsoid)
  + cvxpy/Clarabel (QP); `fs_cbf_qp_step_batched`: per robot in a vmapped batch;
- `volume_<method>_m<m>_N<N>`: value + gradient of the volume against cvxpylayers (value +
  gradient; chebyshev, ellipsoid) or scipy's qhull (value only; exact);
- `grad_rollout_cbf_qp`, `grad_rollout_fs_cbf_qp`: value and gradient of a 200-step
  crowd rollout in the gains against the forward rollout alone; `grad_qp`: the QP's
  gradient against cvxpylayers' on the same problem;
- `mpc_qp`: the MPC filters' linearised QP at MPC size against daqp; `cbf_mpc_step`,
  `fs_cbf_mpc_step` (and `_batched`): the MPC filters' steps against the QP filters' of
  the same scene, measured in the same run (what the horizon costs);
- `table1`: Table 1 end to end per robot-step (3 scenes x samples x 4 controllers,
  compilation included) against the authors' ~49 ms per step (:data:`AUTHORS_STEP_S`).

`ratio = reference_us / ours_us` (> 1: fscbf is faster). Times are medians of repeated
calls after a warm-up call (compilation excluded, except in `table1`, which is end to
end). Before timing, each entry checks that ours and the reference give the same answer
(the tolerance is in the entry's `agreement`) and refuses to report a ratio otherwise.

The references (cvxpy, cvxpylayers, diffcp, clarabel, osqp, daqp) are imported only here,
when the suite runs (`pip install 'fscbf[bench]'`); the library never imports them.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["AUTHORS_STEP_S", "ENTRIES", "machine", "median_time", "run", "write_json"]

#: the authors' measured controller time per step of their prototype (cvxpylayers +
#: cvxpy, paper case study 2): about 49 ms, the reference of the `table1` entry
AUTHORS_STEP_S = 49e-3


def _need(*modules: str) -> list[Any]:
    import importlib

    out = []
    for name in modules:
        try:
            out.append(importlib.import_module(name))
        except ImportError:
            raise RuntimeError(
                f"`fscbf bench` needs the benchmark references ({name} is missing): "
                "pip install 'fscbf[bench]'"
            ) from None
    return out


def median_time(fn: Callable[[], object], reps: int) -> float:
    """Median wall time (s) of `fn()` over `reps` calls, after one warm-up call."""
    fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def machine(precision: str) -> dict[str, Any]:
    """The facts a timing depends on."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import jaxlib

    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "backend": jax.default_backend(),
        "device": str(jax.devices()[0]),
        "precision": precision,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


def _entry(
    name: str, ours: float, reference: str, ref: float, precision: str, **extra: Any
) -> dict[str, Any]:
    return {
        "name": name,
        "ours_us": ours * 1e6,
        "reference": reference,
        "reference_us": ref * 1e6,
        "ratio": ref / ours,
        "precision": precision,
        **extra,
    }


# --- cbf_qp_step ---------------------------------------------------------------------


def _qp_scene() -> tuple[Any, np.ndarray]:
    import fscbf
    from fscbf.barriers import Circle

    centers = np.array([[x, y] for x in (-1.0, 0.0, 1.0) for y in (-1.2, 0.0, 1.2)]) * 1.6
    cbfs = [fscbf.HOCBF(Circle(jnp.asarray(centers), 0.4), (2.0, 6.0))]  # one family of 9
    return fscbf.CBFQP(fscbf.dynamics.DynamicUnicycle(), cbfs), centers


def bench_cbf_qp(quick: bool, dtype: Any, precision: str, seed: int) -> list[dict[str, Any]]:
    """One CBF-QP step (dynamic unicycle, 9 circle HOCBFs + 4 bound rows): ours (rows +
    QP, compiled) against cvxpy + OSQP and daqp solving the same QP (rows given)."""
    cp, daqp = _need("cvxpy", "daqp")
    import fscbf

    ctrl, centers = _qp_scene()
    rng = np.random.default_rng(seed)
    count = 50 if quick else 300
    xs = []
    while len(xs) < count:
        p = rng.uniform(-2.5, 2.5, size=2)
        if np.min(np.linalg.norm(centers - p, axis=1)) > 0.6:
            xs.append([p[0], p[1], rng.uniform(-np.pi, np.pi), rng.uniform(0.2, 1.0)])
    # one device array per instance, made before timing (indexing one would time a slice)
    X = list(jnp.asarray(np.asarray(xs), dtype))
    U = list(jnp.asarray(rng.uniform(-3.0, 3.0, size=(count, 2)), dtype))
    Un = [-np.asarray(u, float) for u in U]  # the references' linear term, made once
    t0 = jnp.asarray(0.0, dtype)
    step = fscbf.compile_step(ctrl, t0, X[0], None, U[0])
    rows = jax.jit(lambda x: ctrl.constraints(jnp.asarray(0.0, dtype), x, None))
    A = np.stack([np.asarray(rows(x).A, float) for x in X])
    b = np.stack([np.asarray(rows(x).b, float) for x in X])
    N = A.shape[1]
    u_v, A_p, b_p, r_p = cp.Variable(2), cp.Parameter((N, 2)), cp.Parameter(N), cp.Parameter(2)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(u_v - r_p)), [A_p @ u_v <= b_p])
    err, n_ok, mismatch = 0.0, 0, 0
    init = step.init
    for i in range(count):
        res, _ = step(init, t0, X[i], None, U[i])
        xd, _, flag, _ = daqp.solve(np.eye(2), Un[i], A[i], b[i])
        ok = int(res.status) == fscbf.QPStatus.SOLVED
        mismatch += int(ok != (flag == 1))
        if ok and flag == 1:
            n_ok += 1
            err = max(err, float(np.abs(np.asarray(res.u, float) - xd).max()))
    tol = 1e-6 if precision == "float64" else 1e-3
    if mismatch or err > tol:
        raise RuntimeError(
            f"cbf_qp_step: fscbf and daqp disagree (max |du| = {err:.1e}, tolerance {tol:.0e}; "
            f"{mismatch} verdict mismatches): no ratio reported"
        )
    it = iter(range(10**9))
    reps = 200 if quick else 1000
    H2 = np.eye(2)

    def ours() -> None:
        i = next(it) % count
        jax.block_until_ready(step(init, t0, X[i], None, U[i])[0].u)

    def run_daqp() -> None:
        i = next(it) % count
        daqp.solve(H2, Un[i], A[i], b[i])

    def run_osqp() -> None:
        i = next(it) % count
        A_p.value, b_p.value, r_p.value = A[i], b[i], -Un[i]
        prob.solve(solver=cp.OSQP, warm_start=True)

    t_ours = median_time(ours, reps)
    t_daqp = median_time(run_daqp, reps)
    t_osqp = median_time(run_osqp, max(20, reps // 10))
    agree = {"instances": count, "solved_both": n_ok, "max_abs_du_daqp": err, "tolerance": tol}
    note = f"N = {N} rows, m = 2; ours: rows + QP; references: the QP only (rows given)"
    return [
        _entry("cbf_qp_step", t_ours, "cvxpy+osqp", t_osqp, precision, agreement=agree, note=note),
        _entry("cbf_qp_step", t_ours, "daqp", t_daqp, precision, agreement=agree, note=note),
    ]


# --- fs_cbf_qp_step ------------------------------------------------------------------


class _FSReference:
    """The same FS-CBF-QP step as the authors' prototype computes it: rows and their
    pullback in JAX (jit-compiled), the ellipsoid and its gradient through cvxpylayers
    (diffcp + SCS), the chain rule to dV/dt, the QP in (u, delta) by cvxpy + Clarabel."""

    def __init__(self, scene: Any, ctrl: Any):
        import equinox as eqx

        cp, cvl = _need("cvxpy", "cvxpylayers.jax")
        self.cp = cp
        n_rows = ctrl.constraints(0.0, scene.x0, scene.env).A.shape[0]
        A, b = cp.Parameter((n_rows, 2)), cp.Parameter(n_rows)
        B, d = cp.Variable((2, 2), PSD=True), cp.Variable(2)
        cons = [cp.norm(B @ A[i]) + A[i] @ d <= b[i] for i in range(n_rows)]
        layer = cvl.CvxpyLayer(
            cp.Problem(cp.Maximize(cp.log_det(B)), cons), parameters=[A, b], variables=[B, d]
        )

        def vol(A_: jax.Array, b_: jax.Array) -> jax.Array:
            B_, _ = layer(A_, b_)
            return jnp.pi * jnp.linalg.det(B_)

        self.vol = jax.value_and_grad(vol, argnums=(0, 1))
        dyn = scene.dynamics

        @jax.jit
        def rows(t: jax.Array, x: jax.Array, env: Any) -> tuple[jax.Array, jax.Array]:
            P = ctrl.constraints(t, x, env)
            return P.A, P.b

        @eqx.filter_jit
        def chain(t: Any, x: jax.Array, env: Any, gA: jax.Array, gb: jax.Array) -> Any:
            t = jnp.asarray(t, dtype=x.dtype)
            _, pull = eqx.filter_vjp(rows, t, x, env)
            gt, gx, genv = pull((gA, gb))
            rate = scene.crowd.rate(t, env, x)
            c = gt + gx @ dyn.f(x) + genv.time * rate.time
            g, r = genv["humans"], rate["humans"]
            c = c + jnp.sum(g.positions * r.positions) + jnp.sum(g.velocities * r.velocities)
            return c, gx @ dyn.g(x)

        self.ctrl, self.rows, self.chain = ctrl, rows, chain
        self.qA, self.qb = cp.Parameter((n_rows, 2)), cp.Parameter(n_rows)
        self.qa, self.qc, self.uref = cp.Parameter(2), cp.Parameter(), cp.Parameter(2)
        self.u, self.delta = cp.Variable(2), cp.Variable()
        self.qp = cp.Problem(
            cp.Minimize(cp.sum_squares(self.u - self.uref) + ctrl.penalty * self.delta**2),
            [self.qA @ self.u <= self.qb, self.qa @ self.u - self.delta >= self.qc],
        )

    def __call__(self, t: Any, x: jax.Array, env: Any, u_ref: np.ndarray) -> tuple:
        A, b = self.rows(t, x, env)
        V, (gA, gb) = self.vol(A, b)
        c, lgv = self.chain(t, x, env, gA, gb)
        h = float(V) - float(self.ctrl.epsilon)
        self.qA.value, self.qb.value = np.asarray(A), np.asarray(b)
        self.qa.value = np.asarray(lgv)
        self.qc.value = -float(self.ctrl.alpha_v) * h - float(c)
        self.uref.value = np.asarray(u_ref)
        self.qp.solve(solver=self.cp.CLARABEL)
        return self.u.value, float(V)


def _crowd_states(
    scene: Any, step: Any, nominal: Callable, t: Any, x: Any, env: Any, dt: float, quick: bool
) -> tuple[list[tuple[Any, ...]], list[Any]]:
    """States `(t, x, env, u_ref)` of a crowd rollout (braking where a step fails), walked
    with the compiled `step` itself (no rollout to compile), each with the filter state the
    step before it left (the warm start)."""
    import equinox as eqx

    move = eqx.filter_jit(lambda x, u: x + dt * scene.dynamics(x, u))
    env_step = eqx.filter_jit(scene.crowd.step)
    keep = set(np.linspace(20, 150, 5 if quick else 10).astype(int).tolist())
    sts, warm, state = [], [], step.init
    for k in range(max(keep) + 1):
        u_ref = nominal(t, x, env)
        if k in keep:
            sts.append((t, x, env, u_ref))
            warm.append(state)
        res, state = step(state, t, x, env, u_ref)
        u = jnp.where(res.status == 0, res.u, scene.dynamics.brake(x, dt).astype(x.dtype))
        x, env, t = move(x, u), env_step(t, env, x, u, dt), t + dt
    return sts, warm


def bench_fs(quick: bool, dtype: Any, precision: str, seed: int) -> list[dict[str, Any]]:
    """One FS-CBF-QP step of the crowd scene, single call (compiled, the state of the
    previous step) and per robot in a batch, against the cvxpylayers reference."""
    import equinox as eqx

    import fscbf
    from fscbf.studies import crowd

    scene = crowd.build()
    ctrl = crowd.controller(scene, "fs-cbf-qp")
    dt = 0.01
    cast = lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a  # noqa: E731
    x, env = cast(jnp.asarray(scene.x0)), jax.tree_util.tree_map(cast, scene.env)
    t = jnp.asarray(0.0, dtype)
    nominal = eqx.filter_jit(scene.nominal)
    step = fscbf.compile_step(ctrl, t, x, env, nominal(t, x, env))
    sts, warm = _crowd_states(scene, step, nominal, t, x, env, dt, quick)
    ref = _FSReference(scene, ctrl)
    du, dv = 0.0, 0.0
    for (t, x, env, u), s in zip(sts, warm, strict=True):
        res, _ = step(s, t, x, env, u)
        u_r, V_r = ref(t, x, env, np.asarray(u, float))
        du = max(du, float(np.abs(np.asarray(res.u, float) - u_r).max()))
        dv = max(dv, abs(float(res.fs.volume) - V_r) / V_r)
    # SCS's default accuracy bounds the agreement
    if du > 1e-3 or dv > 1e-2:
        raise RuntimeError(
            f"fs_cbf_qp_step: fscbf and the reference disagree (|du| = {du:.1e} > 1e-3 or "
            f"relative |dV| = {dv:.1e} > 1e-2): no ratio reported"
        )
    agree = {"states": len(sts), "max_abs_du": du, "max_rel_dV": dv, "tolerance": [1e-3, 1e-2]}
    reps = 100 if quick else 500
    ts = []
    for (t, x, env, u), s in zip(sts, warm, strict=True):
        ts.append(
            median_time(lambda a=(s, t, x, env, u): jax.block_until_ready(step(*a)[0].u), reps)
        )
    t_ours = float(np.median(ts))
    t_ref = float(
        np.median(
            [
                median_time(
                    lambda a=a: ref(a[0], a[1], a[2], np.asarray(a[3], float)), 3 if quick else 10
                )
                for a in sts[:3]
            ]
        )
    )
    batch = 100 if quick else 1000
    rng = np.random.default_rng(seed)
    idx = np.arange(batch) % len(sts)
    X = jnp.stack([sts[i][1] for i in idx]) + jnp.asarray(1e-3 * rng.normal(size=(batch, 4)), dtype)
    T = jnp.stack([sts[i][0] for i in idx])
    E = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[sts[i][2] for i in idx])
    S = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[warm[i] for i in idx])
    Ub = jax.vmap(scene.nominal)(T, X, E)
    batched = eqx.filter_jit(jax.vmap(ctrl.step))
    t_batch = median_time(
        lambda: jax.block_until_ready(batched(S, T, X, E, Ub)[0].u), 5 if quick else 20
    )
    solved = float(np.mean(np.asarray(batched(S, T, X, E, Ub)[0].status) == 0))
    note = "crowd scene (4 zones + 5 humans + 4 bounds), ellipsoid, radius LP on, warm state"
    return [
        _entry(
            "fs_cbf_qp_step",
            t_ours,
            "cvxpylayers+cvxpy",
            t_ref,
            precision,
            agreement=agree,
            note=note,
        ),
        _entry(
            "fs_cbf_qp_step_batched",
            t_batch / batch,
            "cvxpylayers+cvxpy",
            t_ref,
            precision,
            agreement=agree,
            batch=batch,
            solved=solved,
            note=note + ", per robot",
        ),
    ]


# --- volumes -------------------------------------------------------------------------


def _polytopes(rng: np.random.Generator, N: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """A random bounded polytope: N - 2m random rows around the origin plus a box."""
    k = N - 2 * m
    A = rng.normal(size=(k, m))
    b = rng.exponential(1.0, size=k) + 0.05
    box = np.concatenate([np.eye(m), -np.eye(m)])
    return np.concatenate([A, box]), np.concatenate([b, np.full(2 * m, 2.0)])


def _cvxpylayers_volume(method: str, N: int, m: int) -> Callable:
    cp, cvl = _need("cvxpy", "cvxpylayers.jax")
    import math

    A, b = cp.Parameter((N, m)), cp.Parameter(N)
    kappa = math.pi ** (m / 2) / math.gamma(m / 2 + 1)
    if method == "chebyshev":
        nrm = cp.Parameter(N)
        c, r = cp.Variable(m), cp.Variable()
        prob = cp.Problem(cp.Maximize(r), [A @ c + cp.multiply(nrm, r) <= b])
        layer = cvl.CvxpyLayer(prob, parameters=[A, b, nrm], variables=[c, r])

        def vol(A_: jax.Array, b_: jax.Array) -> jax.Array:
            return kappa * layer(A_, b_, jnp.linalg.norm(A_, axis=1))[1] ** m
    else:
        B, d = cp.Variable((m, m), PSD=True), cp.Variable(m)
        cons = [cp.norm(B @ A[i]) + A[i] @ d <= b[i] for i in range(N)]
        layer = cvl.CvxpyLayer(
            cp.Problem(cp.Maximize(cp.log_det(B)), cons), parameters=[A, b], variables=[B, d]
        )

        def vol(A_: jax.Array, b_: jax.Array) -> jax.Array:
            return kappa * jnp.linalg.det(layer(A_, b_)[0])

    return jax.value_and_grad(vol, argnums=(0, 1))


def _qhull_volume(A: np.ndarray, b: np.ndarray) -> float:
    from scipy.optimize import linprog
    from scipy.spatial import ConvexHull, HalfspaceIntersection

    m = A.shape[1]
    nrm = np.linalg.norm(A, axis=1)
    lp = linprog(
        np.r_[np.zeros(m), -1.0],
        A_ub=np.c_[A, nrm],
        b_ub=b,
        bounds=[(None, None)] * m + [(0, None)],
    )
    hs = HalfspaceIntersection(np.c_[A, -b], lp.x[:m])
    return float(ConvexHull(hs.intersections).volume)


def bench_volume(quick: bool, dtype: Any, precision: str, seed: int) -> list[dict[str, Any]]:
    """Value + gradient of each volume method (single call) against cvxpylayers (chebyshev,
    ellipsoid: value + gradient) and qhull (exact: value only)."""
    import fscbf

    rng = np.random.default_rng(seed)
    sizes = [(2, 15)] if quick else [(2, 15), (2, 30), (3, 15), (3, 30)]
    out = []
    reps = 50 if quick else 300
    for m, N in sizes:
        A, b = _polytopes(rng, N, m)
        Aj, bj = jnp.asarray(A, dtype), jnp.asarray(b, dtype)
        for method in ("ellipsoid", "exact") if quick else ("chebyshev", "ellipsoid", "exact"):
            vg = jax.jit(
                jax.value_and_grad(
                    lambda A_, b_, meth=method: fscbf.volume(fscbf.Polytope(A_, b_), meth),
                    argnums=(0, 1),
                )
            )
            v, (_, gb) = vg(Aj, bj)
            t_ours = median_time(lambda f=vg, a=(Aj, bj): jax.block_until_ready(f(*a)), reps)
            if method == "exact":
                ref_v = _qhull_volume(A, b)
                t_ref = median_time(lambda a=(A, b): _qhull_volume(*a), max(10, reps // 5))
                agree = {"rel_dV": abs(float(v) - ref_v) / ref_v}
                reference, tol = "scipy qhull (value only)", 1e-9
            else:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    ref_fn = _cvxpylayers_volume(method, N, m)
                    A64, b64 = jnp.asarray(A), jnp.asarray(b)
                    rv, (_, rb) = ref_fn(A64, b64)
                    t_ref = median_time(
                        lambda f=ref_fn, a=(A64, b64): jax.block_until_ready(f(*a)),
                        3 if quick else 10,
                    )
                agree = {
                    "rel_dV": abs(float(v) - float(rv)) / float(rv),
                    "rel_dgrad_b": float(
                        np.max(np.abs(np.asarray(gb, float) - np.asarray(rb)))
                        / np.max(np.abs(np.asarray(gb, float)))
                    ),
                }
                reference, tol = "cvxpylayers (value + gradient)", 1e-2
            # our gradient against central differences of our own value (the reference's
            # gradient is SCS-accurate only: off by 10% for the m = 3, N = 30 ellipsoid)
            val = jax.jit(lambda b_, a=Aj, meth=method: fscbf.volume(fscbf.Polytope(a, b_), meth))
            h = 1e-6 if precision == "float64" else 1e-2
            fd = np.array(
                [
                    (float(val(bj.at[i].add(h))) - float(val(bj.at[i].add(-h)))) / (2 * h)
                    for i in range(N)
                ]
            )
            agree["rel_dgrad_b_fd"] = float(
                np.max(np.abs(np.asarray(gb, float) - fd)) / max(np.max(np.abs(fd)), 1e-300)
            )
            if "rel_dgrad_b" in agree:
                agree["rel_dgrad_b_reference"] = agree.pop("rel_dgrad_b")
            fd_tol = 1e-5 if precision == "float64" else 5e-2
            if precision == "float32":
                tol = max(tol, 1e-3)
            if agree["rel_dV"] > tol or agree["rel_dgrad_b_fd"] > fd_tol:
                raise RuntimeError(
                    f"volume {method} m={m} N={N}: disagrees with {reference} (value, "
                    f"tolerance {tol:.0e}) or with finite differences (gradient, {fd_tol:.0e}): "
                    f"{agree}"
                )
            out.append(
                _entry(
                    f"volume_{method}_m{m}_N{N}",
                    t_ours,
                    reference,
                    t_ref,
                    precision,
                    agreement={**agree, "tolerance": tol, "fd_tolerance": fd_tol},
                    note="value + gradient in A and b, single call",
                )
            )
    return out


# --- table1 --------------------------------------------------------------------------


def bench_table1(quick: bool, dtype: Any, precision: str, seed: int) -> list[dict[str, Any]]:
    """Table 1 end to end (compilation included) per robot-step, against the authors'
    ~49 ms per step."""
    import tempfile

    from fscbf.studies import CrowdScenario, crowd, table1

    samples, dt = (2, 0.1) if quick else (100, 0.01)
    sc = CrowdScenario.load().replace(dt=dt)
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        res = table1.table1(sc, out, samples=samples, seed=seed)
        wall = time.perf_counter() - t0
    controllers = 1 + len(sc.table1.alpha_v)
    steps = len(res.scenes) * samples * controllers * crowd.steps(sc)
    return [
        _entry(
            "table1",
            wall / steps,
            "authors' prototype, ~49 ms per step (published)",
            AUTHORS_STEP_S,
            precision,
            wall_s=wall,
            robot_steps=steps,
            samples=samples,
            dt=dt,
            note=f"{len(res.scenes)} scenes x {samples} samples x {controllers} controllers, "
            "end to end, compilation included",
        )
    ]


# --- hj_refine -----------------------------------------------------------------------


def bench_hj_refine(quick: bool, dtype: Any, precision: str, seed: int) -> list[dict[str, Any]]:
    """One refinement of case study 1 (its first disc, default grid 101 x 101 x 64;
    41 x 41 x 32 quick) against hj-reachability's plain solve of the same PDE (its own
    Dubins model, the same clamp, accuracy and time slices) on the same grid. Both after a
    first, compiling run; the two values must agree."""
    (hj,) = _need("hj_reachability")
    import math

    from fscbf.reachability import refine
    from fscbf.studies import dubins

    sc = dubins.DubinsScenario.load()
    if quick:
        sc = sc.replace(grid={"shape": [41, 41, 32]})
    grid = dubins.build_grid(sc)
    disc = sc.obstacles[0]
    p = np.asarray(grid.states(dtype))[..., :2]
    l = jnp.asarray(np.sum((p - np.asarray(disc.center)) ** 2, axis=-1) - disc.radius**2, dtype)
    r = sc.refine
    car = dubins.model(sc)

    def ours() -> Any:
        return refine(
            car, grid, l, tolerance=r.tolerance, slice_time=r.slice_time,
            max_time=r.max_time, accuracy=r.accuracy,
        )  # fmt: skip

    ours()
    t0 = time.perf_counter()
    res = ours()
    t_ours = time.perf_counter() - t0

    class Dubins(hj.ControlAndDisturbanceAffineDynamics):
        def __init__(self) -> None:
            w = sc.omega_max
            zero = hj.sets.Box(jnp.zeros(1, dtype), jnp.zeros(1, dtype))
            super().__init__(
                "max", "min", hj.sets.Box(jnp.array([-w], dtype), jnp.array([w], dtype)), zero
            )

        def open_loop_dynamics(self, state: Any, time: Any) -> Any:
            th = state[2]
            return jnp.stack([sc.speed * jnp.cos(th), sc.speed * jnp.sin(th), 0.0 * th])

        def control_jacobian(self, state: Any, time: Any) -> Any:
            return jnp.array([[0.0], [0.0], [1.0]], dtype)

        def disturbance_jacobian(self, state: Any, time: Any) -> Any:
            return jnp.zeros((3, 1), dtype)

    hj_grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(np.array(grid.lo), np.array(grid.hi)), grid.shape, periodic_dims=2
    )
    lmin = jnp.min(l)
    settings = hj.SolverSettings.with_accuracy(
        r.accuracy, value_postprocessor=lambda t, v: jnp.clip(v, lmin, l)
    )
    model = Dubins()
    times = jnp.asarray(-np.minimum(np.arange(res.slices + 1) * r.slice_time, res.time), dtype)

    def plain() -> Any:
        return hj.solve(settings, model, hj_grid, times, l, progress_bar=False)[-1]

    with jax.numpy_rank_promotion("allow"):  # hj-reachability broadcasts by rank
        plain().block_until_ready()
        t0 = time.perf_counter()
        V = plain().block_until_ready()
    t_plain = time.perf_counter() - t0
    err = float(jnp.max(jnp.abs(V - res.table.values)))
    scale = float(jnp.max(jnp.abs(l)))
    tol = (1e-4 if dtype == jnp.float32 else 1e-9) * scale
    if not err <= tol:
        raise RuntimeError(f"hj_refine: the refinement and the plain solve differ by {err:g}")
    return [
        _entry(
            "hj_refine",
            t_ours,
            "hj-reachability hj.solve, same PDE, grid and time slices",
            t_plain,
            precision,
            agreement=err,
            grid=list(grid.shape),
            slices=res.slices,
            horizon_s=res.time,
            change=res.change,
            status=res.status.name,
            note=f"refinement {t_ours:.2f} s vs plain solve {t_plain:.2f} s "
            f"(goal: refinement <= 1.5x the plain solve) on {math.prod(grid.shape)} nodes; "
            f"the refinement adds a convergence test per slice ({res.slices} slices)",
        )
    ]


# --- gradients -----------------------------------------------------------------------


def _crowd_gain_loss(name: str, steps: int) -> tuple[Callable, jax.Array]:
    """`loss(theta)`: the smallest active barrier value of a crowd rollout with the gains
    `theta = (alpha_1, alpha_2, alpha_V)`, and the scenario's `theta`."""
    import fscbf
    from fscbf.studies import crowd

    s = crowd.build()

    def loss(theta: jax.Array) -> jax.Array:
        cbfs = tuple(fscbf.HOCBF(c.barrier, (theta[0], theta[1])) for c in s.cbfs)
        ctrl = crowd.controller(s._replace(cbfs=cbfs), name, alpha_v=theta[2])
        tr = fscbf.rollout(ctrl, s.nominal, s.x0, dt=s.sc.dt, steps=steps, env=s.env,
                           env_step=s.crowd.step)  # fmt: skip
        return jnp.min(jnp.where(tr.h_mask, tr.h, jnp.inf))

    return loss, jnp.asarray([*s.sc.alphas, s.sc.fs.alpha_v], dtype=float)


def bench_grad(quick: bool, dtype: Any, precision: str, seed: int) -> list[dict[str, Any]]:
    """`grad_rollout_<controller>`: value and gradient (reverse mode) of a 200-step crowd
    rollout's smallest barrier value in `(alpha_1, alpha_2, alpha_V)` against the forward
    rollout alone (the ratio is the forward's share: 1 / the cost of the gradient), with
    the compiled program's temporary memory; checked against central differences.
    `grad_qp`: the VJP of the CBF-QP's `u*` in `(A, b, u_ref)` against cvxpylayers'
    (diffcp) on the same QP."""
    (layers,) = _need("cvxpylayers.jax")
    import cvxpy as cp

    import fscbf

    steps = 50 if quick else 200
    reps = 3 if quick else 5
    out = []
    for name in ("cbf-qp", "fs-cbf-qp"):
        loss, theta = _crowd_gain_loss(name, steps)
        theta = theta.astype(dtype)
        fwd = jax.jit(loss)
        vag = jax.jit(jax.value_and_grad(loss))
        t_fwd = median_time(lambda: jax.block_until_ready(fwd(theta)), reps)  # noqa: B023
        t_vag = median_time(lambda: jax.block_until_ready(vag(theta)), reps)  # noqa: B023
        _, g = vag(theta)
        h = 1e-4 if dtype == jnp.float64 else 1e-2
        e = jnp.zeros_like(theta).at[0].set(h)
        fd = (fwd(theta + e) - fwd(theta - e)) / (2 * h)
        rel = float(abs(g[0] - fd) / max(abs(float(fd)), 1e-12))
        mem = vag.lower(theta).compile().memory_analysis()
        temp = None if mem is None else getattr(mem, "temp_size_in_bytes", None)
        out.append(
            _entry(
                f"grad_rollout_{name.replace('-', '_')}",
                t_vag,
                "the forward rollout alone",
                t_fwd,
                precision,
                agreement={"rel_err_d_alpha1_vs_central_difference": rel},
                steps=steps,
                temp_memory_mb=None if temp is None else temp / 2**20,
                note="value_and_grad of min h over the rollout in (alpha_1, alpha_2, "
                "alpha_V), reverse mode without checkpointing",
            )
        )
    # the QP's gradient against cvxpylayers on the cbf_qp_step scene
    ctrl, _ = _qp_scene()
    # two rows active (a disc and a bound), so the gradient in A and b is not zero
    x = jnp.asarray([-1.0, -1.2, 0.0, 1.5], dtype)
    P = ctrl.constraints(jnp.asarray(0.0, dtype), x, None)
    u_ref = jnp.asarray([3.0, 0.0], dtype)
    N, m = P.A.shape
    w = jnp.asarray(np.random.default_rng(seed).normal(size=m), dtype)
    u = cp.Variable(m)
    Ap, bp, up = cp.Parameter((N, m)), cp.Parameter(N), cp.Parameter(m)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(u - up)), [Ap @ u <= bp])
    layer = layers.CvxpyLayer(prob, parameters=[Ap, bp, up], variables=[u])

    def theirs(A: jax.Array, b: jax.Array, ur: jax.Array) -> jax.Array:
        (sol,) = layer(A, b, ur, solver_args={"eps": 1e-10, "max_iters": 100000})
        return jnp.dot(sol, w)

    def ours(A: jax.Array, b: jax.Array, ur: jax.Array) -> jax.Array:
        return jnp.dot(fscbf.cbf_qp(fscbf.Polytope(A, b, P.mask), ur).u, w)

    ours_g = jax.jit(jax.grad(ours, argnums=(0, 1, 2)))
    theirs_g = jax.grad(theirs, argnums=(0, 1, 2))
    args = (P.A, P.b, u_ref)
    err = max(
        float(jnp.max(jnp.abs(a - b))) for a, b in zip(ours_g(*args), theirs_g(*args), strict=True)
    )
    if err > 1e-4:
        raise RuntimeError(f"grad_qp: ours and cvxpylayers' gradients differ by {err:.2e}")
    t_ours = median_time(lambda: jax.block_until_ready(ours_g(*args)), 20 if quick else 200)
    t_ref = median_time(lambda: jax.block_until_ready(theirs_g(*args)), 3 if quick else 20)
    out.append(
        _entry(
            "grad_qp",
            t_ours,
            "cvxpylayers (diffcp)",
            t_ref,
            precision,
            agreement={"max_abs_dgrad": err},
            rows=int(N),
            note="grad of w . u* in (A, b, u_ref), the cbf_qp_step scene's QP",
        )
    )
    return out


# --- mpc ------------------------------------------------------------------------------


def bench_mpc(quick: bool, dtype: Any, precision: str, seed: int) -> list[dict[str, Any]]:
    """The MPC filters of the crowd scene (horizon 8, 0.1 s): `mpc_qp`, one linearised MPC
    QP (the real-time iteration's, 25 variables, ~120 rows) by :func:`fscbf.cbf_qp`
    (compiled) against daqp on the same QP (its rows given), with the iterations; and
    `cbf_mpc_step` / `fs_cbf_mpc_step` (single call, warm state; `_batched` per robot)
    against the QP filter's step of the same scene measured in the same run (what the
    horizon costs: ratio < 1)."""
    (daqp,) = _need("daqp")
    import equinox as eqx

    import fscbf
    from fscbf.studies import crowd

    scene = crowd.build()
    dt = 0.01
    cast = lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a  # noqa: E731
    t0 = jnp.asarray(0.0, dtype)
    x0, env0 = cast(jnp.asarray(scene.x0)), jax.tree_util.tree_map(cast, scene.env)
    nominal = eqx.filter_jit(scene.nominal)

    def entries(name: str, qp_name: str) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        ctrl = crowd.controller(scene, name)
        step = fscbf.compile_step(ctrl, t0, x0, env0, nominal(t0, x0, env0))
        sts, warm = _crowd_states(scene, step, nominal, t0, x0, env0, dt, quick)
        reps = 50 if quick else 300
        t_ours = float(
            np.median(
                [
                    median_time(lambda a=(s, *a): jax.block_until_ready(step(*a)[0].u), reps)
                    for a, s in zip(sts, warm, strict=True)
                ]
            )
        )
        qp_ctrl = crowd.controller(scene, qp_name, compute_radius=False)
        qp_step = fscbf.compile_step(qp_ctrl, t0, x0, env0, nominal(t0, x0, env0))
        t_qp = float(
            np.median(
                [
                    median_time(
                        lambda a=a: jax.block_until_ready(qp_step(qp_step.init, *a)[0].u), reps
                    )
                    for a in sts
                ]
            )
        )
        its = [int(step(s, *a)[0].mpc.iterations) for a, s in zip(sts, warm, strict=True)]
        batch = 32 if quick else 256
        idx = np.arange(batch) % len(sts)
        T = jnp.stack([sts[i][0] for i in idx])
        X = jnp.stack([sts[i][1] for i in idx])
        E = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[sts[i][2] for i in idx])
        Ub = jnp.stack([sts[i][3] for i in idx])
        S = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[warm[i] for i in idx])
        batched = eqx.filter_jit(jax.vmap(ctrl.step))
        t_batch = median_time(
            lambda: jax.block_until_ready(batched(S, T, X, E, Ub)[0].u), 3 if quick else 10
        )
        note = (
            f"crowd scene, horizon {ctrl.horizon} x {float(ctrl.dt_mpc)} s, {ctrl.iterations}"
            f" QP per step, humans by the social force; reference: the {qp_ctrl.label} step"
        )
        label = name.replace("-", "_")
        extra = {"qp_iterations": {"mean": float(np.mean(its)), "max": int(np.max(its))}}
        out.append(_entry(f"{label}_step", t_ours, qp_name, t_qp, precision, note=note, **extra))
        out.append(
            _entry(
                f"{label}_step_batched",
                t_batch / batch,
                qp_name,
                t_qp,
                precision,
                batch=batch,
                note=note + ", per robot",
                **extra,
            )
        )
        if name != "cbf-mpc":
            return out
        # the QP alone at MPC size, against daqp on the same problems
        qp_of = eqx.filter_jit(lambda c, s, a: c.linearised_qp(*a, s.plan))
        solve = jax.jit(lambda Q, z: fscbf.cbf_qp(Q, z))
        probs = [qp_of(ctrl, s, a) for a, s in zip(sts, warm, strict=True)]
        err, its_qp = 0.0, []
        live = [np.asarray(Q.mask) for Q, _ in probs]
        dense = [
            (np.asarray(Q.A, float)[m], np.asarray(Q.b, float)[m], -np.asarray(z, float))
            for (Q, z), m in zip(probs, live, strict=True)
        ]
        eye = np.eye(probs[0][0].A.shape[1])
        for (Q, z), (A, b, f) in zip(probs, dense, strict=True):
            r = solve(Q, z)
            xd, _, flag, _ = daqp.solve(eye, f, A, b)
            if flag != 1 or int(r.status) != 0:
                raise RuntimeError(f"mpc_qp: a verdict differs (daqp {flag}, ours {int(r.status)})")
            err = max(err, float(np.abs(np.asarray(r.u, float) - xd).max()))
            its_qp.append(int(r.iterations))
        tol = 1e-6 if precision == "float64" else 1e-2
        if err > tol:
            raise RuntimeError(f"mpc_qp: |dz| = {err:.1e} > {tol:.0e} against daqp: no ratio")
        t_q = float(
            np.median(
                [median_time(lambda p=p: jax.block_until_ready(solve(*p).u), reps) for p in probs]
            )
        )
        t_d = float(
            np.median(
                [median_time(lambda d=d: daqp.solve(eye, d[2], d[0], d[1]), reps) for d in dense]
            )
        )
        Z, R = probs[0][0].A.shape[1], probs[0][0].A.shape[0]
        out.append(
            _entry(
                "mpc_qp",
                t_q,
                "daqp",
                t_d,
                precision,
                agreement={"problems": len(probs), "max_abs_dz": err, "tolerance": tol},
                variables=int(Z),
                rows=int(R),
                qp_iterations={"mean": float(np.mean(its_qp)), "max": int(np.max(its_qp))},
                note="the CBF-MPC's linearised QP (cold start) at crowd states; daqp: rows given",
            )
        )
        return out

    return entries("cbf-mpc", "cbf-qp") + entries("fs-cbf-mpc", "fs-cbf-qp")


_BENCHES = {
    "cbf_qp_step": bench_cbf_qp,
    "fs_cbf_qp_step": bench_fs,
    "volume": bench_volume,
    "table1": bench_table1,
    "hj_refine": bench_hj_refine,
    "grad": bench_grad,
    "mpc": bench_mpc,
}
#: the suite's entries, in the order they run (`--only` takes these names)
ENTRIES = tuple(_BENCHES)


def run(
    *,
    quick: bool = False,
    only: tuple[str, ...] = (),
    precision: str = "float64",
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the suite (or the entries in `only`) and return
    `{"machine": {...}, "results": [{"name", "ours_us", "reference", "reference_us",
    "ratio", ...}, ...]}`. `precision`: `"float64"` (enables JAX's x64 for this process)
    or `"float32"`."""
    unknown = [o for o in only if o not in _BENCHES]
    if unknown:
        raise ValueError(f"unknown benchmark {unknown}; choose from {list(_BENCHES)}.")
    if precision not in ("float32", "float64"):
        raise ValueError(f"`precision` must be 'float32' or 'float64'; got {precision!r}.")
    saved = {k: jax.config.values[k] for k in ("jax_enable_x64", "jax_cpu_enable_async_dispatch")}
    # the suite is an application: it picks the precision, and runs single calls without
    # CPU async dispatch (the real-time setting; see fscbf.compiled), restored afterwards
    jax.config.update("jax_enable_x64", precision == "float64")
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    dtype = jnp.float64 if precision == "float64" else jnp.float32
    results = []
    try:
        for name, fn in _BENCHES.items():
            if only and name not in only:
                continue
            if progress is not None:
                progress(name)
            t0 = time.perf_counter()
            entries = fn(quick, dtype, precision, seed)
            for e in entries:
                e["entry_wall_s"] = time.perf_counter() - t0
            results += entries
        info = machine(precision)
    finally:
        for k, v in saved.items():
            jax.config.update(k, v)
    info["cpu_async_dispatch"] = False
    return {"machine": info, "quick": quick, "seed": seed, "results": results}


def write_json(report: dict[str, Any], path: str | os.PathLike) -> None:
    """Write the report whole or not at all."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(json.dumps(report, indent=2))
    os.replace(tmp, path)
