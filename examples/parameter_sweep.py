"""A vmapped parameter sweep: the CBF-QP's time to failure on the crowd scene over random
nominal gains `k_v` and start speeds `v`, seeded and recorded with the result.

    python examples/parameter_sweep.py [--samples 64] [--seed 0] [--steps 300]

Runs the rows as vmapped batches through `fscbf.sim.sweep` and prints the statistics of
`T` and how the runs ended.
"""

import argparse
from collections import Counter

import equinox as eqx
import jax

import fscbf
from fscbf.nominal import UnicycleToGoal
from fscbf.studies import crowd


class Model(eqx.Module):
    """What every run shares: the filter, the scene and the nominal law (a pytree)."""

    filt: fscbf.AbstractFilter
    crowd: fscbf.humans.Crowd
    env: fscbf.Env
    x0: jax.Array
    nominal: UnicycleToGoal
    dt: float
    steps: int = eqx.field(static=True)


def one_run(m: Model, p: dict) -> fscbf.Trajectory:
    """One rollout for the row `p` (module level: it keys the compiled batch)."""
    nominal = eqx.tree_at(lambda n: n.k_v, m.nominal, p["k_v"])
    x0 = m.x0.at[3].set(p["v"])
    return fscbf.rollout(m.filt, nominal, x0, dt=m.dt, steps=m.steps, env=m.env,
                         env_step=m.crowd.step, on_infeasible="stop")  # fmt: skip


def main(samples: int = 64, seed: int = 0, steps: int = 300) -> fscbf.sim.SweepResult:
    s = crowd.build()
    model = Model(crowd.controller(s, "cbf-qp"), s.crowd, s.env, s.x0, s.nominal, s.sc.dt, steps)
    table = fscbf.sim.ParameterTable.uniform({"k_v": (1.5, 3.0), "v": (1.0, 1.4)}, samples, seed)
    res = fscbf.sim.sweep(one_run, model, table, horizon=steps * s.sc.dt, chunk=32)
    print(f"{samples} runs (seed {seed}): T {res.stats('T')}")
    print("ended:", dict(Counter(res.end_names())))
    return res


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=300)
    main(**vars(ap.parse_args()))
