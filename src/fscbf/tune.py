r"""Tuning a filter's parameters: a differentiable surrogate of survival, and three
optimisers on one budget (gradient ascent through the rollout, CMA-ES, random search).

**The parameters.** A :class:`Space` names the tuned leaves of a pytree (a filter: class-K
gains, `alpha_v`, any array leaf) as :class:`Param` entries, each with a box `[lo, hi]` and,
for positive parameters, log coordinates: the optimisers work on
$\theta_i = \log p_i$ (or $p_i$), inside the box.

**The surrogate** (:func:`soft_survival`). The time a filter stays feasible, $T$ (the
first step whose QP has no solution), is piecewise constant in the gains. With $r_k$ the
signed Chebyshev margin of $U_c(x_k)$ (the radius of the largest ball inside it, $< 0$
when it is empty; :func:`margins`, in input units scaled to comparable sizes),

$$T_\tau = \Delta t \sum_{t} \prod_{k \le t} \sigma(r_k / \tau),$$

the expected survival time if step $k$ survived with probability $\sigma(r_k / \tau)$: it
tends to $T$ as $\tau \to 0$ and is smooth for $\tau > 0$ (annealed during tuning). The
rollout goes on past infeasible steps on the relaxed QP (`rollout(...,
on_infeasible="relax")`) so that every step has a gradient. Survival alone is maximised
by a robot that stands still: the objectives of :mod:`fscbf.studies.crowd_tune` subtract a
progress term (the final distance to the goal).

**The optimisers** share one budget, counted in *rollout-equivalents*: a value rollout
costs 1; a value-and-gradient rollout costs what it takes in time, measured
(:func:`cost_ratio`).

- :func:`tune_grad`: Adam (`optax`) with gradient clipping on the surrogate, the same
  draws throughout, $\tau$ annealed geometrically, the iterate clipped to the box;
- :func:`tune_cmaes`: CMA-ES (`cmaes`) on the true objective, in the box;
- :func:`tune_random`: uniform draws in the box (:class:`fscbf.sim.ParameterTable`).

Each returns a :class:`TuneRun`: the best parameters by the true objective on the
training draws (measured at every iterate, so the methods are judged alike), the curve of
the best value against the budget spent, and the wall time.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .geometry import chebyshev_ball
from .polytope import Polytope
from .sim import ParameterTable

__all__ = [
    "Param",
    "Space",
    "TuneRun",
    "cost_ratio",
    "margins",
    "soft_survival",
    "tune_cmaes",
    "tune_grad",
    "tune_random",
]


@dataclasses.dataclass(frozen=True)
class Param:
    """One tuned parameter: its `name`, `where` (a function from the tuned pytree to the
    leaf, or to a tuple of leaves that all take its value, e.g. one gain of several
    barrier families), its box `lo <= p <= hi` (natural units) and `log` (tune
    $\\log p$; needs `lo > 0`)."""

    name: str
    where: Callable[[Any], Any]
    lo: float
    hi: float
    log: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lo) and math.isfinite(self.hi) and self.lo < self.hi):
            raise ValueError(
                f"Param `{self.name}`: the box needs finite lo < hi; got [{self.lo}, {self.hi}]."
            )
        if self.log and not self.lo > 0:
            raise ValueError(f"Param `{self.name}`: log coordinates need lo > 0; got {self.lo}.")


@dataclasses.dataclass(frozen=True)
class Space:
    """The tuned parameters, in order: `theta: (P,)` in tuning coordinates (log for the
    `log` ones) <-> values in natural units <-> the leaves of a pytree."""

    params: tuple[Param, ...]

    def __post_init__(self) -> None:
        names = [p.name for p in self.params]
        if not names:
            raise ValueError("a Space needs at least one Param.")
        if len(set(names)) != len(names):
            raise ValueError(f"Param names must be distinct; got {names}.")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params)

    @property
    def lower(self) -> np.ndarray:
        """`(P,)` the box's lower corner in tuning coordinates."""
        return np.array([math.log(p.lo) if p.log else p.lo for p in self.params])

    @property
    def upper(self) -> np.ndarray:
        """`(P,)` the box's upper corner in tuning coordinates."""
        return np.array([math.log(p.hi) if p.log else p.hi for p in self.params])

    def values(self, theta: Array) -> Array:
        """`(P,)` natural values of `theta: (P,)` (jnp: traceable)."""
        theta = jnp.asarray(theta)
        logs = jnp.array([p.log for p in self.params])
        return jnp.where(logs, jnp.exp(theta), theta)

    def theta(self, values: Sequence[float]) -> np.ndarray:
        """`(P,)` tuning coordinates of natural `values`; a `ValueError` naming a value
        outside its box."""
        v = np.asarray(values, float)
        if v.shape != (len(self.params),):
            raise ValueError(f"need {len(self.params)} values for {self.names}; got {v.shape}.")
        for p, x in zip(self.params, v, strict=True):
            if not p.lo <= x <= p.hi:
                raise ValueError(f"`{p.name}` = {x:g} is outside its box [{p.lo:g}, {p.hi:g}].")
        return np.array([math.log(x) if p.log else x for p, x in zip(self.params, v, strict=True)])

    def clip(self, theta: Array) -> Array:
        """`theta` clipped to the box (tuning coordinates)."""
        return jnp.clip(theta, jnp.asarray(self.lower), jnp.asarray(self.upper))

    def read(self, tree: Any) -> np.ndarray:
        """`(P,)` the natural values in `tree` (the first leaf of each Param)."""
        out = []
        for p in self.params:
            leaf = p.where(tree)
            leaf = leaf[0] if isinstance(leaf, tuple) else leaf
            out.append(float(np.asarray(leaf)))
        return np.array(out)

    def apply(self, tree: Any, theta: Array) -> Any:
        """`tree` with every Param's leaves set to its value at `theta` (traceable: the
        gradient flows into `theta`), each in its leaf's dtype."""
        v = self.values(theta)
        wheres, news = [], []
        for i, p in enumerate(self.params):
            leaves = p.where(tree)
            many = isinstance(leaves, tuple)
            for j, leaf in enumerate(leaves if many else (leaves,)):
                wheres.append(lambda t, p=p, j=j, many=many: p.where(t)[j] if many else p.where(t))
                news.append(jnp.asarray(v[i], dtype=jnp.result_type(leaf)))
        return eqx.tree_at(lambda t: tuple(w(t) for w in wheres), tree, tuple(news))

    def uniform(self, n: int, seed: int, stream: Sequence[int] = ()) -> ParameterTable:
        """`n` uniform draws in the box, in tuning coordinates (a :class:`ParameterTable`
        whose columns are the Params' names and whose seed is recorded)."""
        ranges = {
            p.name: (lo, hi) for p, lo, hi in zip(self.params, self.lower, self.upper, strict=True)
        }
        return ParameterTable.uniform(ranges, n, seed, stream)


def soft_survival(margin: Array, dt: float | Array, tau: float | Array) -> Array:
    r"""$T_\tau = \Delta t \sum_t \prod_{k \le t} \sigma(r_k / \tau)$ (s): `margin: (T,)`
    the signed margins $r_k$ of the steps, `dt` (s), `tau > 0` (the margins' units).
    Computed in log space ($\log\sigma$ summed), so long runs of negative margins do not
    underflow into NaN gradients."""
    logp = jnp.cumsum(jax.nn.log_sigmoid(margin / tau))
    return dt * jnp.sum(jnp.exp(logp))


def margins(A: Array, b: Array, mask: Array, scale: Array) -> Array:
    r"""The signed Chebyshev margin of each step's $U_c$ in scaled inputs: `A: (T, N, m)`,
    `b: (T, N)`, `mask: (T, N)` (a rollout's `record_polytope=True` rows), `scale: (m,)`
    (input units per scaled unit, e.g. the input box's half widths, so that $u = D w$
    with $D = \mathrm{diag}(\text{scale})$). Returns `(T,)`: the radius of the largest
    ball in $\{w \mid A D w \le b\}$, negative when the set is empty
    (:func:`fscbf.geometry.chebyshev_ball`; differentiable through its optimal basis)."""
    scale = jnp.asarray(scale, dtype=A.dtype)

    def one(a: Array, bb: Array, mm: Array) -> Array:
        return chebyshev_ball(Polytope(a * scale[None, :], bb, mm)).radius

    return jax.vmap(one)(A, b, mask)


def cost_ratio(slow: Callable[[], Any], fast: Callable[[], Any], repeats: int = 3) -> float:
    """How many `fast()` calls one `slow()` call costs: the ratio of their median wall
    times over `repeats` calls each, after a first call of each (compilation). The
    budget's unit: `slow` a value-and-gradient call, `fast` a value call of the same
    rollouts."""

    def timed(fn: Callable[[], Any]) -> float:
        jax.block_until_ready(fn())  # compile
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts))

    return timed(slow) / timed(fast)


@dataclasses.dataclass(frozen=True)
class TuneRun:
    """One optimiser run: `method`, `seed`, the best `theta` (tuning coordinates) and
    `params` (`{name: value}`, natural units) by the true objective on the training
    draws, its `value`; `curve`: `[(rollouts spent, best true value so far), ...]` after
    each iteration, generation or batch; `rollouts` spent (rollout-equivalents),
    `iterations`, `wall_s` (compilation included) and `extra` (method-specific facts:
    the gradient's cost ratio, the annealing, the population)."""

    method: str
    seed: int
    theta: np.ndarray
    params: dict[str, float]
    value: float
    curve: list[tuple[float, float]]
    rollouts: float
    iterations: int
    wall_s: float
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)


def _run(
    method: str,
    seed: int,
    space: Space,
    best: tuple[float, np.ndarray],
    curve: list,
    spent: float,
    iterations: int,
    t0: float,
    extra: dict,
) -> TuneRun:
    value, theta = best
    params = dict(zip(space.names, map(float, np.asarray(space.values(theta))), strict=True))
    return TuneRun(
        method,
        seed,
        np.asarray(theta),
        params,
        float(value),
        curve,
        float(spent),
        iterations,
        time.perf_counter() - t0,
        extra,
    )


def tune_grad(
    value_and_grad: Callable[[Array, Array], tuple[tuple[Array, Array], Array]],
    space: Space,
    theta0: Array,
    *,
    budget: float,
    per_iteration: float,
    seed: int = 0,
    learning_rate: float = 0.05,
    clip: float = 1.0,
    tau: tuple[float, float] = (0.1, 0.01),
    jitter: float = 0.05,
    progress: Callable[[float, float], None] | None = None,
) -> TuneRun:
    r"""Gradient ascent on a surrogate with Adam (`optax.adam(learning_rate)` after
    `optax.clip_by_global_norm(clip)`), in the box.

    - `value_and_grad(theta, tau) -> ((value, true_value), grad)`: a surrogate's value
      at `theta` and annealing `tau` and its gradient in `theta` (e.g.
      `jax.jit(jax.value_and_grad(surrogate, has_aux=True))`), with the true objective of
      the same rollouts (for the curve and the choice of the best iterate).
    - `per_iteration`: what one value-and-gradient call costs in rollout-equivalents (the
      training draws times :func:`cost_ratio`); iterations = `floor(budget /
      per_iteration)` (at least 1).
    - The start: `theta0` plus `jitter` times the box's width of Gaussian noise from
      `seed` (seed 0 too), clipped; $\tau$ from `tau[0]` to `tau[1]` geometrically.
    - `progress(spent, budget)` after each iteration.
    """
    import optax

    if not budget >= per_iteration > 0:
        raise ValueError(
            f"`budget` {budget:g} is below one iteration ({per_iteration:g} rollout-equivalents)."
        )
    t0 = time.perf_counter()
    n_it = int(budget // per_iteration)
    width = space.upper - space.lower
    rng = np.random.default_rng([int(seed), 17])
    theta = space.clip(jnp.asarray(theta0) + jitter * width * rng.standard_normal(len(width)))
    opt = optax.chain(optax.clip_by_global_norm(clip), optax.adam(learning_rate))
    state = opt.init(theta)
    taus = np.geomspace(tau[0], tau[1], n_it) if n_it > 1 else np.array([tau[1]])
    best: tuple[float, np.ndarray] = (-math.inf, np.asarray(theta))
    curve: list[tuple[float, float]] = []
    spent = 0.0
    for i in range(n_it):
        (_, true), g = value_and_grad(theta, jnp.asarray(taus[i], dtype=theta.dtype))
        spent += per_iteration
        true = float(true)
        if math.isfinite(true) and true > best[0]:
            best = (true, np.asarray(theta))
        curve.append((spent, best[0]))
        if progress is not None:
            progress(spent, budget)
        g = jnp.where(jnp.isfinite(g), g, 0.0)  # a non-finite component is dropped, not followed
        upd, state = opt.update(-g, state, theta)  # ascent
        theta = space.clip(optax.apply_updates(theta, upd))
    extra = {
        "learning_rate": learning_rate,
        "clip": clip,
        "tau": list(tau),
        "jitter": jitter,
        "per_iteration": per_iteration,
    }
    return _run("grad", seed, space, best, curve, spent, n_it, t0, extra)


def tune_cmaes(
    evaluate: Callable[[np.ndarray], np.ndarray],
    space: Space,
    theta0: Array,
    *,
    budget: float,
    per_candidate: float,
    seed: int = 0,
    sigma: float = 0.25,
    population: int | None = None,
    progress: Callable[[float, float], None] | None = None,
) -> TuneRun:
    """CMA-ES (the `cmaes` package) maximising the true objective in the box.

    - `evaluate(thetas: (K, P)) -> (K,)`: the true objective of each candidate (a batch:
      one generation);
    - `per_candidate`: rollout-equivalents per candidate (the training draws);
      `floor(budget / (population * per_candidate))` generations (a `ValueError` below
      one);
    - the start: mean `theta0`, step size `sigma` times the box's mean width, `seed`;
      `population` (default the package's, 4 + 3 ln P); `progress(spent, budget)` after
      each generation."""
    from cmaes import CMA

    t0 = time.perf_counter()
    width = float(np.mean(space.upper - space.lower))
    bounds = np.stack([space.lower, space.upper], axis=1)
    es = CMA(
        mean=np.asarray(theta0, float),
        sigma=sigma * width,
        bounds=bounds,
        seed=int(seed),
        population_size=population,
    )
    k = es.population_size
    gens = int(budget // (k * per_candidate))
    if gens < 1:
        raise ValueError(
            f"`budget` {budget:g} is below one generation ({k} x {per_candidate:g} rollouts)."
        )
    best: tuple[float, np.ndarray] = (-math.inf, np.asarray(theta0, float))
    curve: list[tuple[float, float]] = []
    spent = 0.0
    for _ in range(gens):
        cands = np.stack([es.ask() for _ in range(k)])
        vals = np.asarray(evaluate(cands), float)
        spent += k * per_candidate
        # cmaes minimises; a failed candidate (NaN) ranks last
        es.tell(
            [(c, -v if math.isfinite(v) else math.inf) for c, v in zip(cands, vals, strict=True)]
        )
        i = int(np.nanargmax(np.where(np.isfinite(vals), vals, -np.inf)))
        if math.isfinite(vals[i]) and vals[i] > best[0]:
            best = (float(vals[i]), cands[i])
        curve.append((spent, best[0]))
        if progress is not None:
            progress(spent, budget)
    extra = {"sigma": sigma, "population": k, "generations": gens}
    return _run("cmaes", seed, space, best, curve, spent, gens, t0, extra)


def tune_random(
    evaluate: Callable[[np.ndarray], np.ndarray],
    space: Space,
    *,
    budget: float,
    per_candidate: float,
    seed: int = 0,
    batch: int = 8,
    progress: Callable[[float, float], None] | None = None,
) -> TuneRun:
    """Uniform random search in the box (:meth:`Space.uniform`, `seed`): `floor(budget /
    per_candidate)` candidates (a `ValueError` below one), evaluated `batch` at a time with
    `evaluate(thetas: (K, P)) -> (K,)`; the best by the true objective;
    `progress(spent, budget)` after each batch."""
    n = int(budget // per_candidate)
    if n < 1:
        raise ValueError(f"`budget` {budget:g} is below one candidate ({per_candidate:g}).")
    t0 = time.perf_counter()
    table = space.uniform(n, seed, stream=(23,))
    best: tuple[float, np.ndarray] = (-math.inf, table.values[0])
    curve: list[tuple[float, float]] = []
    spent = 0.0
    for lo in range(0, n, batch):
        cands = table.values[lo : lo + batch]
        vals = np.asarray(evaluate(cands), float)
        spent += len(cands) * per_candidate
        for c, v in zip(cands, vals, strict=True):
            if math.isfinite(v) and v > best[0]:
                best = (float(v), c)
        curve.append((spent, best[0]))
        if progress is not None:
            progress(spent, budget)
    extra = {"candidates": n, "batch": batch}
    return _run("random", seed, space, best, curve, spent, n, t0, extra)
