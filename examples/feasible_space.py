"""The feasible space of a polytope `U_c = {u | A u <= b}`: its volume by the five
estimators, their statuses, and the gradient of the exact area and of the inscribed
ellipsoid's volume with respect to the offsets `b` (checked against finite differences).

    python examples/feasible_space.py
"""

import jax
import jax.numpy as jnp

import fscbf


def main() -> dict:
    # the input box |a| <= 2, |omega| <= 2 cut by two CBF rows
    A = jnp.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0], [1.0, 1.0], [-0.5, 1.0]])
    b = jnp.array([2.0, 2.0, 2.0, 2.0, 1.0, 1.5])
    P = fscbf.Polytope(A, b)
    out = {}
    for method in ("exact", "chebyshev", "ellipsoid", "smooth"):
        r = fscbf.volume_result(P, method)
        out[method] = (float(r.volume), fscbf.GeometryStatus(int(r.status)).name)
    mc = fscbf.volume_result(P, "monte_carlo", key=jax.random.key(0), samples=20000)
    out["monte_carlo"] = (float(mc.volume), fscbf.GeometryStatus(int(mc.status)).name)
    ball = fscbf.chebyshev_ball(P)
    out["chebyshev_radius"] = float(ball.radius)

    def area(b):
        return fscbf.volume(fscbf.Polytope(A, b), "exact")

    def ellipsoid(b):
        return fscbf.volume(fscbf.Polytope(A, b), "ellipsoid")

    for name, fn in (("exact", area), ("ellipsoid", ellipsoid)):
        grad = jax.grad(fn)(b)
        eps = 1e-5
        fd = jnp.array([(fn(b.at[i].add(eps)) - fn(b.at[i].add(-eps))) / (2 * eps)
                        for i in range(len(b))])  # fmt: skip
        out[f"d_{name}/db"] = [round(float(v), 4) for v in grad]
        out[f"d_{name}/db vs finite differences"] = float(jnp.max(jnp.abs(grad - fd)))
    # an empty polytope says so, with a negative margin (by how much the rows conflict)
    empty = fscbf.Polytope(A, b.at[4].set(-5.0))
    out["empty"] = fscbf.GeometryStatus(int(fscbf.volume_result(empty, "exact").status)).name
    out["empty_margin"] = float(fscbf.chebyshev_ball(empty).radius)
    for k, v in out.items():
        print(f"{k:40s} {v}")
    return out


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)  # an application may choose (the library never does)
    main()
