"""The crowd scene's answers are those of the code before the seams change (vectorised
barrier families, scene groups, stateful filters), recorded in `tests/data/crowd_golden.npz`
by the pre-change code: the same `U_c`, `u`, `V` to 1e-10 at twenty states along the
FS-CBF-QP's rollout, and the same run times `T` (and closed loops) of both filters.

Closed loops are compared to a looser tolerance than single steps, for a reason that is not
a change of answer: the chain rule of dV/dt now sums the members' contributions in a
different order (1e-14 apart), and the ellipsoid stops at a duality gap of 1e-9, so a
rollout of hundreds of steps drifts by up to ~1e-7 in u while every step agrees to 1e-12.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fscbf import Env, Group, StepStatus
from fscbf.sim import sweep
from fscbf.studies import CrowdScenario, crowd

GOLDEN = np.load(Path(__file__).parent / "data" / "crowd_golden.npz")
SETUP = crowd.build(CrowdScenario.load("crowd_walking"))  # the scene the goldens were recorded on


def _env(i: int) -> Env:
    return Env(
        GOLDEN["steps_env_time"][i],
        humans=Group(GOLDEN["steps_env_pos"][i], GOLDEN["steps_env_vel"][i]),
    )


@pytest.fixture(scope="module")
def steps() -> dict[str, np.ndarray]:
    """Both filters at the twenty recorded states, as one vmapped call each."""
    fs = crowd.controller(SETUP, "fs-cbf-qp", compute_radius=True)
    cbf = crowd.controller(SETUP, "cbf-qp")
    n = len(GOLDEN["steps_k"])
    envs = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[_env(i) for i in range(n)])
    t, x = jnp.asarray(GOLDEN["steps_t"]), jnp.asarray(GOLDEN["steps_x"])

    @jax.jit
    @jax.vmap
    def both(t: jax.Array, x: jax.Array, env: Env) -> tuple:
        u_ref = SETUP.nominal(t, x, env)
        r, c = fs(t, x, env, u_ref), cbf(t, x, env, u_ref)
        return u_ref, r.polytope.A, r.polytope.b, r.u, r.fs, c.u, c.status

    u_ref, A, b, u, info, cu, cs = both(t, x, envs)
    return {
        "u_ref": u_ref, "A": A, "b": b, "fs_u": u, "fs_V": info.volume,
        "fs_slack": info.slack, "fs_dhv": info.dh_v, "fs_radius": info.chebyshev_radius,
        "cbf_u": cu, "cbf_status": cs,
    }  # fmt: skip


@pytest.mark.slow  # the recorded answers are the acceptance tier's (~20 s to compile)
@pytest.mark.parametrize(
    "name", ["u_ref", "A", "b", "fs_u", "fs_V", "fs_slack", "fs_dhv", "fs_radius", "cbf_u"]
)
def test_single_steps_match_the_recorded_answers(steps: dict, name: str) -> None:
    np.testing.assert_allclose(np.asarray(steps[name]), GOLDEN[f"steps_{name}"], rtol=0, atol=1e-10)


@pytest.mark.slow
def test_single_step_statuses_match(steps: dict) -> None:
    np.testing.assert_array_equal(np.asarray(steps["cbf_status"]), GOLDEN["steps_cbf_status"])


@pytest.mark.parametrize(
    ("dt", "k_v"), [pytest.param(0.01, 2.5, marks=pytest.mark.slow), (0.03, 1.5)]
)  # dt = 0.01 (700 steps, ~15 s for the FS-CBF-QP) in `make test-all`
@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=pytest.mark.slow) for n in ("cbf-qp", "fs-cbf-qp")]
)  # ~5-15 s each; the golden answers are the acceptance tier's (`make test-all`)
def test_closed_loops_match_the_recorded_rollouts(name: str, dt: float, k_v: float) -> None:
    setup = crowd.build(SETUP.sc.replace(dt=dt))  # crowd_walking fixes the step width
    ctrl = crowd.controller(setup, name, compute_radius=False)
    tr = crowd.simulate(setup, ctrl, k_v=k_v, record=False)
    key = f"{'cbf' if name == 'cbf-qp' else 'fs'}_dt{dt}_kv{k_v}"
    assert float(tr.run_time) == pytest.approx(float(GOLDEN[f"{key}_T"]), abs=1e-12)
    k = int(tr.steps_run)
    np.testing.assert_array_equal(np.asarray(tr.status), GOLDEN[f"{key}_status"])
    if name == "cbf-qp":  # no iterative estimator in the loop: identical to round-off
        np.testing.assert_allclose(np.asarray(tr.u)[:k], GOLDEN[f"{key}_u"][:k], atol=1e-12)
        np.testing.assert_allclose(
            np.asarray(tr.x)[: k + 1], GOLDEN[f"{key}_x"][: k + 1], atol=1e-12
        )
    else:
        np.testing.assert_allclose(np.asarray(tr.u)[:k], GOLDEN[f"{key}_u"][:k], atol=1e-6)
        np.testing.assert_allclose(np.asarray(tr.fs.volume)[:k], GOLDEN[f"{key}_V"][:k], atol=1e-7)
        np.testing.assert_allclose(
            np.asarray(tr.x)[: k + 1], GOLDEN[f"{key}_x"][: k + 1], atol=1e-8
        )
    status = np.asarray(tr.status)
    if k < len(status):  # the failed step, then nothing run
        assert status[k] != StepStatus.SOLVED and np.all(status[k + 1 :] == StepStatus.NOT_RUN)


@pytest.mark.parametrize(
    "scene", [pytest.param(k, marks=pytest.mark.slow) for k in (1, 2, 3)]
)  # ~28 s each, in `make test-all`; the default tier keeps the recorded closed loops
def test_table1_sweeps_match_the_recorded_run_times(scene: int) -> None:
    draws = GOLDEN[f"table1_s{scene}_draws"]
    spec = {s.scene: s for s in SETUP.sc.table1.scenes}[scene]
    table = crowd.table1_draws(spec, 4, 0)
    np.testing.assert_array_equal(table.values, draws)
    setup = crowd.build(SETUP.sc.replace(dt=0.03))
    batch = crowd.batch(setup, crowd.controller(setup, "cbf-qp"))
    cbf = sweep(crowd.one_run, batch, table, horizon=setup.sc.horizon)
    np.testing.assert_allclose(cbf.T, GOLDEN[f"table1_s{scene}_cbf_T"], atol=1e-12)
    np.testing.assert_allclose(
        cbf.metrics["min_h"], GOLDEN[f"table1_s{scene}_cbf_minh"], atol=1e-10
    )
    fs = crowd.controller(setup, "fs-cbf-qp", alpha_v=0.8, compute_radius=False)
    out = sweep(crowd.one_run, crowd.batch(setup, fs), table, horizon=7.0, chunk=3)
    np.testing.assert_allclose(out.T, GOLDEN[f"table1_s{scene}_fs0.8_T"], atol=1e-12)
    np.testing.assert_allclose(
        out.metrics["min_h"], GOLDEN[f"table1_s{scene}_fs0.8_minh"], atol=1e-7
    )
