"""Gradients through a closed loop: how the smallest barrier value of a crowd rollout
(the closest the robot comes to a zone or a human, in h = d^2 - r^2) moves with the
class-K gains alpha_1, alpha_2 and the FS-CBF-QP's alpha_V.

    python examples/gradients_through_a_rollout.py [--steps 150] [--method chebyshev]

One `jax.value_and_grad` of the whole rollout (the QPs differentiate through their final
active sets, the volume through its own implicit derivative, twice: the FS row holds
grad V), checked against central finite differences of the same rollout.
"""

import argparse

import jax
import jax.numpy as jnp

import fscbf
from fscbf.studies import crowd


def smallest_barrier(theta: jax.Array, steps: int, method: str) -> jax.Array:
    """`min_k,t h_k(t)` over the active members of a crowd rollout with the gains
    `theta = (alpha_1, alpha_2, alpha_V)` (arrays: one compiled rollout for any value)."""
    s = crowd.build()
    a1, a2, alpha_v = theta
    cbfs = [fscbf.HOCBF(c.barrier, (a1, a2)) for c in s.cbfs]  # the scene's families
    fs = s.sc.fs
    filt = fscbf.FSCBFQP(s.dynamics, cbfs, method=method, alpha_v=alpha_v,
                         epsilon=fs.epsilon, penalty=fs.penalty, env_rate=s.crowd.rate)  # fmt: skip
    tr = fscbf.rollout(filt, s.nominal, s.x0, dt=s.sc.dt, steps=steps, env=s.env,
                       env_step=s.crowd.step)  # fmt: skip
    return jnp.min(jnp.where(tr.h_mask, tr.h, jnp.inf))


def main(steps: int = 150, method: str = "chebyshev", h: float = 1e-4) -> dict:
    s = crowd.build()
    theta = jnp.asarray([*s.sc.alphas, s.sc.fs.alpha_v], dtype=float)
    loss = jax.jit(lambda th: smallest_barrier(th, steps, method))
    value, grad = jax.jit(jax.value_and_grad(lambda th: smallest_barrier(th, steps, method)))(theta)
    fd = jnp.stack([(loss(theta + h * e) - loss(theta - h * e)) / (2 * h) for e in jnp.eye(3)])
    out = {
        "theta": [float(v) for v in theta],
        "min_h": float(value),
        "grad": [float(v) for v in grad],
        "finite_differences": [float(v) for v in fd],
    }
    for name, g, d in zip(("alpha_1", "alpha_2", "alpha_V"), grad, fd, strict=True):
        print(f"d min_h / d {name} = {float(g): .6e}   (central difference {float(d): .6e})")
    print(f"min_h = {float(value):.6f} over {steps} steps of dt = {s.sc.dt} s")
    return out


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--method", default="chebyshev", choices=["chebyshev", "exact", "ellipsoid"])
    a = ap.parse_args()
    main(a.steps, a.method)
