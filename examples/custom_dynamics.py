"""Your own robot and barriers: a double integrator with drag, written with `ControlAffine`,
kept out of a disc, off a wall and under a speed limit by a CBF-QP.

    python examples/custom_dynamics.py [--steps 300]

The goal lies beyond the wall and the nominal law asks for 2 m/s: the wall and the speed
barrier hold it. Prints where the robot ended, the closest it came to the disc (safe
distance 0.5 m), its top speed and highest y, and whether every step solved.
"""

import argparse

import jax.numpy as jnp

import fscbf
from fscbf.barriers import Barrier, Circle, Halfspace
from fscbf.nominal import GoToGoal

DRAG = 0.3  # 1/s


def f(x):  # x = (p_x, p_y, v_x, v_y): drag on the velocity
    return jnp.concatenate([x[2:], -DRAG * x[2:]])


def g(x):  # u = (a_x, a_y) acts on the velocity
    return jnp.concatenate([jnp.zeros((2, 2)), jnp.eye(2)])


def speed_limit(t, x, env):  # a barrier of your own: |v|^2 <= 1 (relative degree 1)
    return 1.0 - jnp.sum(x[2:] ** 2)


def main(steps: int = 300) -> dict:
    robot = fscbf.dynamics.ControlAffine(
        f, g, state_dim=4, control_dim=2, input_set=fscbf.Box(-2 * jnp.ones(2), 2 * jnp.ones(2))
    )
    cbfs = [
        fscbf.HOCBF(Circle(jnp.array([[1.5, 1.4]]), 0.5), (2.0, 4.0)),  # relative degree 2
        # a wall: n . p >= o with n = (0, -1), o = -3.5, i.e. y <= 3.5
        fscbf.HOCBF(Halfspace(jnp.array([[0.0, -1.0]]), jnp.array([-3.5])), (2.0, 4.0)),
        fscbf.HOCBF(Barrier(speed_limit), (2.0,)),
    ]
    filt = fscbf.CBFQP(robot, cbfs)
    goal = jnp.array([3.0, 4.5])  # beyond the wall: the nominal law would cross it

    def nominal(t, x, env):  # PD towards the goal, through a velocity reference
        return 2.0 * (GoToGoal(goal, gain=1.0, max_speed=2.0)(t, x) - x[2:])

    x0 = jnp.zeros(4)
    traj = fscbf.rollout(filt, nominal, x0, dt=0.02, steps=steps, on_infeasible="stop")
    gap = jnp.linalg.norm(traj.x[:, :2] - jnp.array([[1.5, 1.4]]), axis=1).min()
    out = {
        "final_position": [float(v) for v in traj.x[-1, :2]],
        "closest_to_disc_m": float(gap),
        "max_speed": float(jnp.linalg.norm(traj.x[:, 2:], axis=1).max()),
        "max_y": float(traj.x[:, 1].max()),
        "all_solved": bool(jnp.all(traj.status == fscbf.StepStatus.SOLVED)),
    }
    print(out)
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    main(ap.parse_args().steps)
