"""The MPC filters in the crowd of paper Fig. 5: a CBF-MPC and an FS-CBF-MPC that look
0.8 s ahead, with the humans predicted by their own social force, against the CBF-QP.

    python examples/fs_mpc_in_a_crowd.py [--steps 700]

Prints, per filter, the run time T (to the first step whose U_c(x) is empty; the horizon
when it never was), the largest relaxation the plan needed at a predicted knot, the
smallest distance to a human (m) and the milliseconds per control step (compiled).
"""

import argparse
import time

import jax
import jax.numpy as jnp

import fscbf
from fscbf.studies import crowd


def main(steps: int = 700) -> dict:
    scene = crowd.build()  # the authors' scene: robot, zones, humans, nominal controller
    robot, cbfs, nominal = scene.dynamics, scene.cbfs, scene.nominal
    mpc = dict(horizon=8, dt_mpc=0.1, env_step=scene.crowd.step, nominal=nominal)
    filters = (
        fscbf.CBFQP(robot, cbfs),
        fscbf.CBFMPC(robot, cbfs, **mpc),
        fscbf.FSCBFMPC(robot, cbfs, method="ellipsoid", alpha_v=1.0, **mpc),
    )
    out = {}
    for filt in filters:
        run = dict(dt=0.01, steps=steps, env=scene.env, env_step=scene.crowd.step, record_env=True)
        traj = fscbf.rollout(filt, nominal, scene.x0, **run)  # compiles, then runs
        t0 = time.perf_counter()
        fscbf.rollout(filt, nominal, scene.x0, **run).x.block_until_ready()
        ms = 1e3 * (time.perf_counter() - t0) / steps
        k = int(traj.steps_run)
        gaps = jnp.linalg.norm(
            traj.x[: k + 1, None, :2] - traj.env["humans"].positions[: k + 1], axis=-1
        )
        out[filt.label] = {
            "T": float(traj.run_time),
            "relaxation": float(jnp.nan_to_num(jnp.nanmax(traj.mpc.relaxation[:k]), nan=0.0)),
            "min_distance_humans": float(jnp.min(gaps)),
            "min_slack": float(jnp.min(traj.min_slack[:k])),  # >= 0: u in U_c at every step
            "ms_per_step": ms,
        }
        print(filt.label, {q: round(v, 4) for q, v in out[filt.label].items()})
    return out


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=700)
    main(ap.parse_args().steps)
