"""One FS-CBF-QP step of the crowd scene (paper case study 2: 4 zones + 5 humans + 4 bound
rows, ellipsoid volume + gradient + QP): fscbf against a reference implementation of the
same step written with cvxpy + cvxpylayers, measured in the same run.

The reference does what the authors' prototype does: the HOCBF rows `A(t, x), b(t, x)`
and their pullback in JAX (jit-compiled, so the reference is not charged for eager JAX),
the maximum-volume inscribed ellipsoid and its gradient through cvxpylayers' JAX layer
(diffcp + SCS), the chain rule to `dV/dt`, and the QP in `(u, delta)` by cvxpy + Clarabel
(a DPP-parametrised problem, canonicalised once).

    python benchmarks/bench_fs.py [--reps 20] [--ref-reps 10] [--batch 1000]

cvxpy and cvxpylayers are benchmark-only dependencies, never imported by fscbf.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import cvxpy as cp  # noqa: E402
import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from cvxpylayers.jax import CvxpyLayer  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from timing import median_time  # noqa: E402

from fscbf.studies import crowd  # noqa: E402


def states(scene: crowd.Setup, count: int) -> list[tuple[float, jax.Array, object]]:
    """States along an FS-CBF-QP rollout of the scene (t in [0.2, 1.5] s)."""
    ctrl = crowd.controller(scene, "fs-cbf-qp", compute_radius=False)
    tr = crowd.simulate(scene, ctrl, dt=0.01)
    ks = np.linspace(20, min(150, int(tr.steps_run) - 1), count).astype(int)
    return [
        (float(tr.t[k]), tr.x[k], jax.tree_util.tree_map(lambda a, k=k: a[k], tr.env)) for k in ks
    ]


class Reference:
    """The same FS-CBF-QP step with cvxpylayers (ellipsoid) and cvxpy + Clarabel (QP)."""

    def __init__(self, scene: crowd.Setup, ctrl: object):
        self.scene, self.ctrl = scene, ctrl
        n_rows = ctrl.constraints(0.0, scene.x0, scene.env).A.shape[0]
        A, b = cp.Parameter((n_rows, 2)), cp.Parameter(n_rows)
        B, d = cp.Variable((2, 2), PSD=True), cp.Variable(2)
        cons = [cp.norm(B @ A[i]) + A[i] @ d <= b[i] for i in range(n_rows)]
        self.layer = CvxpyLayer(
            cp.Problem(cp.Maximize(cp.log_det(B)), cons), parameters=[A, b], variables=[B, d]
        )

        def vol(A_: jax.Array, b_: jax.Array) -> jax.Array:
            B_, _ = self.layer(A_, b_)
            return jnp.pi * jnp.linalg.det(B_)

        self.vol = jax.value_and_grad(vol, argnums=(0, 1))
        dyn = scene.dynamics

        @jax.jit
        def rows(t: jax.Array, x: jax.Array, env: object) -> tuple[jax.Array, jax.Array]:
            P = ctrl.constraints(t, x, env)
            return P.A, P.b

        @eqx.filter_jit
        def chain(t, x, env, gA, gb):
            t = jnp.asarray(t, dtype=x.dtype)
            _, pull = eqx.filter_vjp(rows, t, x, env)
            gt, gx, genv = pull((gA, gb))
            rate = scene.crowd.rate(t, env, x)
            c = gt + gx @ dyn.f(x) + genv.time * rate.time
            g, r = genv["humans"], rate["humans"]
            c = c + jnp.sum(g.positions * r.positions) + jnp.sum(g.velocities * r.velocities)
            return c, gx @ dyn.g(x)

        self.rows, self.chain = rows, chain
        self.qA, self.qb = cp.Parameter((n_rows, 2)), cp.Parameter(n_rows)
        self.qa, self.qc, self.uref = cp.Parameter(2), cp.Parameter(), cp.Parameter(2)
        self.u, self.delta = cp.Variable(2), cp.Variable()
        self.qp = cp.Problem(
            cp.Minimize(cp.sum_squares(self.u - self.uref) + ctrl.penalty * self.delta**2),
            [self.qA @ self.u <= self.qb, self.qa @ self.u - self.delta >= self.qc],
        )

    def __call__(self, t: float, x: jax.Array, env: object, u_ref: np.ndarray):
        ctrl = self.ctrl
        A, b = self.rows(t, x, env)
        V, (gA, gb) = self.vol(A, b)
        c, lgv = self.chain(t, x, env, gA, gb)
        h = float(V) - float(ctrl.epsilon)
        # dV/dt = c + lgv u >= -alpha h + delta
        self.qA.value, self.qb.value = np.asarray(A), np.asarray(b)
        self.qa.value = np.asarray(lgv)
        self.qc.value = -float(ctrl.alpha_v) * h - float(c)
        self.uref.value = np.asarray(u_ref)
        self.qp.solve(solver=cp.CLARABEL)
        return self.u.value, float(V), float(self.delta.value)


def time_reference(ref: Reference, scene: crowd.Setup, sts: list, reps: int) -> float:
    def call(s: tuple) -> object:
        return ref(s[0], s[1], s[2], np.asarray(scene.nominal(s[0], s[1], s[2])))

    return float(np.median([median_time(lambda s=s: call(s), reps) for s in sts[:3]]))


def time_single(step: object, scene: crowd.Setup, sts: list, reps: int) -> float:
    ts = []
    for t, x, env in sts:
        u_ref = scene.nominal(t, x, env)
        ts.append(median_time(lambda a=(t, x, env, u_ref): step(*a).u.block_until_ready(), reps))
    return float(np.median(ts))


def time_batched(ctrl: object, scene: crowd.Setup, sts: list, batch: int, reps: int):
    """Per-robot time of the vmapped step over `batch` states (the states tiled, the robot
    state perturbed by 1e-3), and the fraction solved."""
    rng = np.random.default_rng(0)
    idx = np.arange(batch) % len(sts)
    X = jnp.stack([sts[i][1] for i in idx]) + 1e-3 * rng.normal(size=(batch, 4))
    T = jnp.asarray([sts[i][0] for i in idx])
    E = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[sts[i][2] for i in idx])
    U = jax.vmap(scene.nominal)(T, X, E)
    batched = eqx.filter_jit(jax.vmap(ctrl))
    t = median_time(lambda: batched(T, X, E, U).u.block_until_ready(), reps) / batch
    return t, float(np.mean(np.asarray(batched(T, X, E, U).status) == 0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--ref-reps", type=int, default=5)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--states", type=int, default=10)
    args = ap.parse_args()

    scene = crowd.build()
    sts = states(scene, args.states)
    ref = Reference(scene, crowd.controller(scene, "fs-cbf-qp"))
    step = eqx.filter_jit(crowd.controller(scene, "fs-cbf-qp"))
    du, dv = [], []
    for t, x, env in sts:
        u_ref = scene.nominal(t, x, env)
        ours = step(t, x, env, u_ref)
        u_r, V_r, _ = ref(t, x, env, np.asarray(u_ref))
        du.append(np.abs(np.asarray(ours.u) - u_r).max())
        dv.append(abs(float(ours.fs.volume) - V_r) / V_r)
    # SCS's default accuracy bounds the agreement
    print(
        f"same step on {len(sts)} states: max |u - u_reference| = {max(du):.2e}, "
        f"max relative |V - V_reference| = {max(dv):.2e}"
    )
    if max(du) > 1e-3 or max(dv) > 1e-2:
        raise SystemExit("fscbf and the reference disagree beyond tolerance (1e-3 in u, 1e-2 in V)")
    t_ref = time_reference(ref, scene, sts, args.ref_reps)
    rows = []
    for margin in (True, False):
        ctrl = crowd.controller(scene, "fs-cbf-qp", compute_radius=margin)
        t_single = time_single(eqx.filter_jit(ctrl), scene, sts, args.reps)
        t_batch, ok = time_batched(ctrl, scene, sts, args.batch, args.reps)
        rows.append((margin, t_single, t_batch, ok))
    print(f"\nreference (cvxpylayers ellipsoid + cvxpy/Clarabel QP): {t_ref * 1e3:.1f} ms/step")
    print("| radius LP | fscbf single | fscbf batched / robot | x single | x batched | solved |")
    print("|---|---|---|---|---|---|")
    for margin, ts, tb, ok in rows:
        print(
            f"| {'yes' if margin else 'no'} | {ts * 1e6:.0f} us | {tb * 1e6:.1f} us | "
            f"{t_ref / ts:.0f}x | {t_ref / tb:.0f}x | {ok:.0%} |"
        )


if __name__ == "__main__":
    main()
