"""The CBF-QP against the FS-CBF-QP on a scene of your own: a dynamic unicycle heading
between two discs into a gap that closes as a human walks into it.

    python examples/cbf_vs_fs.py [--steps 400]

Prints, per filter, when it first failed (the paper's T; the horizon when it never did),
the smallest feasible area on the way, and the final position.
"""

import argparse

import jax
import jax.numpy as jnp

import fscbf
from fscbf.barriers import Circle, GroupCircle
from fscbf.nominal import UnicycleToGoal


def main(steps: int = 400) -> dict:
    robot = fscbf.dynamics.DynamicUnicycle(input_set=fscbf.Box(-2 * jnp.ones(2), 2 * jnp.ones(2)))
    cbfs = [
        fscbf.HOCBF(Circle(jnp.array([[2.0, 0.7], [2.0, -0.7]]), 0.5), (2.0, 6.0)),
        fscbf.HOCBF(GroupCircle("humans", 0.5), (2.0, 6.0)),
    ]
    # one human crossing the gap at (-0.3, -0.6) m/s (constant velocity)
    env = fscbf.Env(0.0, humans=fscbf.Group(jnp.array([[2.6, 1.6]]), jnp.array([[-0.3, -0.6]])))
    nominal = UnicycleToGoal(jnp.array([5.0, 0.0]), k_omega=2.0, k_x=1.0, k_v=2.0)
    x0 = jnp.array([0.0, 0.05, 0.0, 1.0])

    def human_walks(t, env, x, u, dt):  # the scene's step: the human moves on
        h = env["humans"]
        walked = fscbf.Group(h.positions + dt * h.velocities, h.velocities)
        return env.replace(time=env.time + dt, humans=walked)

    out = {}
    for filt in (fscbf.CBFQP(robot, cbfs), fscbf.FSCBFQP(robot, cbfs, method="exact")):
        traj = fscbf.rollout(filt, nominal, x0, dt=0.01, steps=steps, env=env,
                             env_step=human_walks, on_infeasible="stop",
                             record_polytope=True)  # fmt: skip
        areas = jax.vmap(lambda A, b, m: fscbf.volume(fscbf.Polytope(A, b, m), "exact"))(
            traj.A, traj.b, traj.mask
        )
        out[filt.label] = {
            "T": float(traj.run_time),
            "min_area": float(jnp.nanmin(areas)),
            "final_position": [round(float(v), 3) for v in traj.x[-1, :2]],
        }
        print(filt.label, out[filt.label])
    return out


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=400)
    main(ap.parse_args().steps)
