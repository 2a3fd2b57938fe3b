r"""Tuning the crowd filter's gains (:mod:`fscbf.tune` on case study 2): is the FS-CBF-QP
still better than a CBF-QP whose gains were tuned?

**The draws.** Starts and nominal gains of one Table 1 scene
(:func:`~fscbf.studies.crowd.table1_draws`'s ranges): `train` draws from the stream
`(seed, scene, 0)` used throughout the tuning, `heldout` draws from `(seed, scene, 1)`,
never seen by it.

**The parameters** (:func:`space`): the HOCBF gains `alpha_1` in [0.2, 20] and `alpha_2`
in [0.6, 60] (1/s, shared by the zones' and the humans' families, as the paper's 2 and
6) and, for the FS-CBF-QP, `alpha_v` in [0.1, 10] (1/s); all in log coordinates.

**The training objective** of a parameter vector, over the training draws, each a rollout
that goes on past infeasible steps on the relaxed QP (`on_infeasible="relax"`):

- true (CMA-ES, random search, and the curves of all methods): $J = \overline{T} -
  \lambda\, \overline{d} - \mu\, \overline{I}$, $T$ the time to the first infeasible
  step (clipped to the horizon), $d$ the final distance to the goal (m), $I$ whether the
  robot entered a safe disc (true geometry, every state), $\lambda$ = `progress_weight`
  (s/m), $\mu$ = `safety_weight` (s; default 0: the issue's objective, safety left to the
  held-out check); with `cvar < 1`, $\overline{T}$ is the mean of the worst `cvar`
  fraction of the draws (:class:`Objective`);
- surrogate (the gradient method): $T$ replaced by the soft survival time
  :func:`fscbf.tune.soft_survival` of the signed Chebyshev margins of $U_c$ (inputs
  scaled by the input box's half widths), $I$ by $\sigma(-g / $ :data:`SAFETY_TAU` $)$,
  $g$ the smallest gap to a safe disc (m).

**Held-out evaluation** (the same for the paper's gains and every method's): the held-out
draws under the brake fallback (`on_infeasible="brake"`, what a robot would do): $T$, the
intrusion rate and the smallest distances by true geometry over every state of the run
(:func:`measure`), the time to reach the goal (within :data:`GOAL_TOLERANCE`).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._interrupt import checkpoint
from ..controllers import CONTROLLERS, PAPER_FILTERS
from ..sim import ParameterTable, Trajectory, rollout, sweep
from ..tune import (
    Param,
    Space,
    TuneRun,
    cost_ratio,
    margins,
    soft_survival,
    tune_cmaes,
    tune_grad,
    tune_random,
)
from . import crowd
from ._results import check_out
from ._scenario import CrowdScenario, Table1Scene
from ._study import Result, count
from .crowd import GOAL_TOLERANCE

__all__ = [
    "GOAL_TOLERANCE",
    "METHODS",
    "SAFETY_TAU",
    "Objective",
    "Problem",
    "TuneComparison",
    "TuneResult",
    "compare",
    "measure",
    "one_run",
    "problem",
    "run_method",
    "space",
    "tune",
]

#: the tuning methods, in table order
METHODS = ("grad", "cmaes", "random")
#: candidates per batched evaluation (a CMA-ES generation, a random-search batch, padded)
BATCH = 8


def space(controller: str) -> Space:
    """The tuned parameters of the crowd filter `controller` (see the module doc)."""
    gains = [
        Param("alpha_1", lambda f: tuple(c.alphas[0].gain for c in f.cbfs), 0.2, 20.0),
        Param("alpha_2", lambda f: tuple(c.alphas[1].gain for c in f.cbfs), 0.6, 60.0),
    ]
    if controller == "fs-cbf-qp":
        gains.append(Param("alpha_v", lambda f: f.alpha_v, 0.1, 10.0))
    return Space(tuple(gains))


class Model(eqx.Module):
    """What a tuning rollout needs as one pytree: the crowd batch (filter, scene, nominal)
    and the draws `(D, 5)` (px, py, v, k_x, k_v)."""

    base: crowd.Batch
    draws: jax.Array
    goal: jax.Array
    scale: jax.Array
    space: Space = eqx.field(static=True)
    policy: str = eqx.field(static=True)
    record: bool = eqx.field(static=True)


def _rollout(m: Model, theta: jax.Array, d: jax.Array) -> Trajectory:
    """The rollout of draw `d: (5,)` with the parameters `theta`."""
    b = m.base
    ctrl = m.space.apply(b.ctrl, theta)
    x0 = b.x0.at[0].set(d[0]).at[1].set(d[1]).at[3].set(d[2])
    nom = eqx.tree_at(lambda n: (n.k_x, n.k_v), b.nominal, (d[3], d[4]))
    return rollout(
        ctrl,
        nom,
        x0,
        dt=b.dt,
        steps=b.steps,
        env=b.env,
        env_step=b.crowd.step,
        on_infeasible=m.policy,
        record_env=True,
        record_polytope=m.record,
    )


def one_run(m: Model, p: dict[str, jax.Array]) -> Trajectory:
    """A sweep row: the candidate `p[name]` (tuning coordinates) on draw `p["draw"]`."""
    theta = jnp.stack([p[n] for n in m.space.names])
    return _rollout(m, theta, m.draws[p["draw"].astype(jnp.int32)])


#: (m) the softness of the surrogate's intrusion term: sigmoid(-margin / SAFETY_TAU)
SAFETY_TAU = 0.02


def _safety(m: Model, tr: Trajectory) -> dict[str, jax.Array]:
    """True geometry over every state of the run (the run goes on past infeasible steps
    under `"relax"` and `"brake"`): the smallest distances (m) from the robot to a human's
    and a zone's centre, `margin` (m) the smallest of those minus the safe radius (< 0: an
    intrusion), `intrusion` (1.0 if the robot entered a safe disc) and its first time (s)."""
    b = m.base
    d_h, d_z = crowd.distances(b, tr)
    gap = jnp.minimum(jnp.min(d_h, axis=1) - b.human_radius, jnp.min(d_z, axis=1) - b.zone_radius)
    inside = gap < 0
    return {
        "min_distance_humans": jnp.min(d_h),
        "min_distance_zones": jnp.min(d_z),
        "margin": jnp.min(gap),
        "intrusion": jnp.any(inside).astype(d_h.dtype),
        "intrusion_time": jnp.where(jnp.any(inside), jnp.argmax(inside) * b.dt, jnp.nan),
    }


def measure(m: Model, tr: Trajectory) -> dict[str, jax.Array]:
    """The run's true-geometry safety over all its states (:func:`_safety`), the final
    distance to the goal (m) and the time to reach it (s; NaN if not reached)."""
    out = _safety(m, tr)
    d = jnp.sqrt(jnp.sum((tr.x[:, :2] - m.goal[None]) ** 2, axis=-1))
    at = d <= GOAL_TOLERANCE
    out["final_distance"] = d[-1]
    out["time_to_goal"] = jnp.where(jnp.any(at), jnp.argmax(at) * m.base.dt, jnp.nan)
    return out


@dataclasses.dataclass(frozen=True)
class Objective:
    """The training objective's settings: `progress` (s/m, the final distance's weight),
    `safety` (s per intrusion: the intrusion rate's weight; 0, the default, leaves safety
    out as the issue's objective does), `cvar` (T as the mean of the worst fraction) and
    the `horizon` (s) that clips T."""

    progress: float = 1.0
    safety: float = 0.0
    cvar: float = 1.0
    horizon: float = 7.0

    def __call__(self, t: jax.Array, dist: jax.Array, intrusion: jax.Array) -> jax.Array:
        """`mean(T)` (or of its worst `cvar` fraction) `- progress mean(d) - safety
        mean(intrusion)` over the draws."""
        k = max(1, math.ceil(self.cvar * t.shape[0]))
        worst = jnp.sort(t)[:k]
        return jnp.mean(worst) - self.progress * jnp.mean(dist) - self.safety * jnp.mean(intrusion)


def _surrogate(
    m: Model, theta: jax.Array, tau: jax.Array, obj: Objective
) -> tuple[jax.Array, jax.Array]:
    """`(surrogate, true)` objectives of `theta` over the model's draws (see module doc):
    the surrogate takes the soft survival time for T and `sigmoid(-margin / SAFETY_TAU)`
    for an intrusion."""

    def one(d: jax.Array) -> tuple[jax.Array, ...]:
        tr = _rollout(m, theta, d)
        r = margins(tr.A, tr.b, tr.mask, m.scale)
        dist = jnp.sqrt(jnp.sum((tr.x[-1, :2] - m.goal) ** 2))
        safe = _safety(m, tr)
        soft_in = jax.nn.sigmoid(-safe["margin"] / SAFETY_TAU)
        t_true = jnp.minimum(tr.run_time, obj.horizon)
        return soft_survival(r, tr.dt, tau), t_true, dist, soft_in, safe["intrusion"]

    soft, t_true, dist, soft_in, intr = jax.vmap(one)(m.draws)
    return obj(soft, dist, soft_in), obj(t_true, dist, intr)


@eqx.filter_jit
def _value_and_grad(
    theta: jax.Array, tau: jax.Array, m: Model, obj: Objective
) -> tuple[tuple[jax.Array, jax.Array], jax.Array]:
    """`((surrogate, true), d surrogate / d theta)`: one program per model structure, so
    every run of a comparison shares it."""
    return jax.value_and_grad(lambda th: _surrogate(m, th, tau, obj), has_aux=True)(theta)


@dataclasses.dataclass(frozen=True)
class Problem:
    """A tuning problem: the scene, the filter and its Space, the draws and the settings."""

    setup: crowd.Setup
    controller: str
    space: Space
    train: np.ndarray
    heldout: np.ndarray
    objective: Objective
    #: measured once per problem: a value-and-gradient call's cost per draw (rollouts)
    cache: dict[str, float] = dataclasses.field(default_factory=dict, compare=False)

    def model(self, draws: np.ndarray, policy: str, record: bool = False) -> Model:
        ctrl = crowd.controller(self.setup, self.controller)
        lo, hi = (
            jnp.asarray(v, dtype=float) for v in (self.setup.sc.input_lo, self.setup.sc.input_hi)
        )
        return Model(
            crowd.batch(self.setup, ctrl),
            jnp.asarray(draws, dtype=float),
            jnp.asarray(self.setup.sc.goal, dtype=float),
            (hi - lo) / 2,
            self.space,
            policy,
            record,
        )

    @property
    def paper(self) -> np.ndarray:
        """The scenario's (the paper's) parameters, tuning coordinates."""
        return self.space.theta(self.space.read(crowd.controller(self.setup, self.controller)))

    def sweep(self, thetas: np.ndarray, draws: np.ndarray, policy: str) -> Any:
        """Every candidate of `thetas: (K, P)` on every draw: one :func:`fscbf.sim.sweep`
        (rows candidate-major, one vmapped chunk of `K * D` rows)."""
        k, d = len(thetas), len(draws)
        cols = {n: np.repeat(thetas[:, i], d) for i, n in enumerate(self.space.names)}
        cols["draw"] = np.tile(np.arange(d, dtype=float), k)
        table = ParameterTable(tuple(cols), np.stack(list(cols.values()), axis=1))
        return sweep(
            one_run,
            self.model(draws, policy),
            table,
            horizon=self.objective.horizon,
            measure=measure,
            chunk=k * d,
        )

    def evaluate(self, thetas: np.ndarray) -> np.ndarray:
        """The true training objective of each candidate `(K, P)`, in batches of
        :data:`BATCH` (padded, so every batch is one compiled shape)."""
        out = []
        for lo in range(0, len(thetas), BATCH):
            part = thetas[lo : lo + BATCH]
            pad = np.concatenate([part, np.repeat(part[-1:], BATCH - len(part), 0)])
            r = self.sweep(pad, self.train, "relax")
            t = np.asarray(r.T).reshape(BATCH, -1)
            dist = np.asarray(r.metrics["final_distance"]).reshape(BATCH, -1)
            intr = np.asarray(r.metrics["intrusion"]).reshape(BATCH, -1)
            failed = np.asarray(r.failed).reshape(BATCH, -1).any(axis=1)
            vals = [
                math.nan
                if bad
                else float(self.objective(jnp.asarray(a), jnp.asarray(b), jnp.asarray(c)))
                for a, b, c, bad in zip(t, dist, intr, failed, strict=True)
            ]
            out += vals[: len(part)]
            checkpoint(out)
        return np.asarray(out)

    def heldout_metrics(self, theta: np.ndarray) -> dict[str, Any]:
        """The held-out numbers of one parameter vector (brake fallback)."""
        r = self.sweep(np.asarray(theta)[None], self.heldout, "brake")
        ok = ~np.asarray(r.failed)  # a chunk that failed twice has no numbers
        T = np.asarray(r.T)[ok]
        intr = np.asarray(r.metrics["intrusion"])[ok]
        ttg = np.asarray(r.metrics["time_to_goal"])[ok]
        reached = np.isfinite(ttg)
        if not ok.any():
            raise RuntimeError("every held-out run failed; see the sweep's errors")
        return {
            "heldout_T": {
                "mean": float(T.mean()),
                "std": float(T.std(ddof=1)) if len(T) > 1 else 0.0,
            },
            "heldout_intrusion_rate": float(intr.mean()),
            "heldout_min_distance_humans": float(np.min(r.metrics["min_distance_humans"][ok])),
            "heldout_min_distance_zones": float(np.min(r.metrics["min_distance_zones"][ok])),
            "heldout_time_to_goal": {
                "mean": float(ttg[reached].mean()) if reached.any() else None,
                "reached": int(reached.sum()),
                "n": len(ttg),
            },
        }


def problem(
    sc: CrowdScenario,
    controller: str,
    *,
    seed: int,
    train: int,
    heldout: int,
    scene: int = 3,
    progress_weight: float = 1.0,
    safety_weight: float = 0.0,
    cvar: float = 1.0,
) -> Problem:
    """The tuning problem of `controller` on Table 1 scene `scene` of `sc` (see the module
    doc); errors name the bad value before any computing."""
    if controller not in PAPER_FILTERS:  # the MPC filters' gains are not tuned here
        raise ValueError(
            f"`controller` must be one of {sorted(PAPER_FILTERS)}; got {controller!r}."
        )
    count("seed", seed, 0)
    count("train", train, 1)
    count("heldout", heldout, 2)
    if not (math.isfinite(progress_weight) and progress_weight >= 0):
        raise ValueError(
            f"`progress_weight` must be a finite number >= 0 (s/m); got {progress_weight!r}."
        )
    if not (math.isfinite(safety_weight) and safety_weight >= 0):
        raise ValueError(
            f"`safety_weight` must be a finite number >= 0 (s per intrusion); "
            f"got {safety_weight!r}."
        )
    if not 0 < cvar <= 1:
        raise ValueError(f"`cvar` must be in (0, 1]; got {cvar!r}.")
    specs: dict[int, Table1Scene] = {s.scene: s for s in sc.table1.scenes}
    if scene not in specs:
        raise ValueError(f"`scene` must be one of {sorted(specs)}; got {scene}.")
    spec = specs[scene]
    ranges = {p: spec.ranges[p] for p in spec.PARAMS}
    draws = [
        ParameterTable.uniform(ranges, n, seed, stream=(scene, i)).values
        for i, n in enumerate((train, heldout))
    ]
    setup = crowd.build(sc)
    return Problem(
        setup,
        controller,
        space(controller),
        draws[0],
        draws[1],
        Objective(float(progress_weight), float(safety_weight), float(cvar), float(sc.horizon)),
    )


def run_method(
    p: Problem,
    method: str,
    *,
    budget: float,
    seed: int,
    progress: Callable[[float, float], None] | None = None,
    **options: Any,
) -> TuneRun:
    """One tuning run of `method` (:data:`METHODS`) on problem `p` with `budget`
    rollout-equivalents and optimiser `seed` (`progress(spent, budget)` as it goes)."""
    if method not in METHODS:
        raise ValueError(f"`method` must be one of {METHODS}; got {method!r}.")
    if not (math.isfinite(budget) and budget >= len(p.train)):
        raise ValueError(
            f"`budget` must be at least the training draws ({len(p.train)}); got {budget!r}."
        )
    d = len(p.train)
    if method == "cmaes" and budget < BATCH * d:
        raise ValueError(
            f"`budget` {budget:g} is below one CMA-ES generation ({BATCH} candidates x {d} "
            f"training draws = {BATCH * d} rollouts)."
        )
    if method == "random":
        return tune_random(
            p.evaluate, p.space, budget=budget, per_candidate=d, seed=seed, batch=BATCH
        )
    if method == "cmaes":
        return tune_cmaes(
            p.evaluate,
            p.space,
            p.paper,
            budget=budget,
            per_candidate=d,
            seed=seed,
            population=BATCH,
            progress=progress,
        )
    m = p.model(p.train, "relax", record=True)

    def vg(theta: jax.Array, tau: jax.Array) -> tuple[tuple[jax.Array, jax.Array], jax.Array]:
        return _value_and_grad(theta, tau, m, p.objective)

    theta0 = jnp.asarray(p.paper)
    if "grad" not in p.cache:
        tau0 = jnp.asarray(0.05, dtype=theta0.dtype)
        batch = np.repeat(p.paper[None], BATCH, 0)
        # one value-and-gradient call over the D draws, in value rollouts of the
        # baselines' batched evaluation (BATCH candidates x D draws per call)
        p.cache["grad"] = cost_ratio(lambda: vg(theta0, tau0), lambda: p.evaluate(batch)) * BATCH
    ratio = p.cache["grad"]
    if budget < ratio * d:
        raise ValueError(
            f"`budget` {budget:g} is below one gradient iteration ({ratio * d:.0f} "
            f"rollout-equivalents: {d} training draws x {ratio:.1f}, measured)."
        )
    run = tune_grad(
        vg,
        p.space,
        theta0,
        budget=budget,
        per_iteration=ratio * d,
        seed=seed,
        progress=progress,
        **options,
    )
    run.extra["cost_ratio"] = ratio
    return run


# ---------------------------------------------------------------- results


def _finite(v: float) -> float | None:
    """`v`, or None (JSON null) where no candidate had a finite value yet."""
    return float(v) if math.isfinite(v) else None


def _method_entry(p: Problem, run: TuneRun) -> dict[str, Any]:
    """A method's entry of `tune.json`: its run and its held-out numbers."""
    return {
        "params": run.params,
        "train_value": _finite(run.value),
        "curve": [[float(a), _finite(b)] for a, b in run.curve],
        "rollouts": run.rollouts,
        "iterations": run.iterations,
        "wall_s": run.wall_s,
        "extra": run.extra,
        **p.heldout_metrics(run.theta),
    }


@dataclasses.dataclass(frozen=True, kw_only=True)
class TuneResult(Result):
    """`fscbf crowd tune`: the tuning of one `controller` on Table 1 scene `scene` at step
    `dt`, with `train` and `heldout` draws of `seed`, a `budget` in rollout-equivalents,
    the objective's `progress_weight` (s/m) and `cvar`; `paper` (the scenario's gains:
    `params`, `train_value`, the held-out numbers) and `methods` (per method: `params`,
    `train_value`, `curve` [[rollouts, best value], ...], `rollouts`, `iterations`,
    `wall_s`, `extra`, and the held-out numbers: `heldout_T` {mean, std},
    `heldout_intrusion_rate`, `heldout_min_distance_humans` / `_zones`,
    `heldout_time_to_goal` {mean, reached, n})."""

    JSON: ClassVar[str] = "tune.json"
    MARKDOWN: ClassVar[str | None] = "tune.md"

    controller: str
    seed: int
    train: int
    heldout: int
    budget: float
    scene: int
    dt: float
    progress_weight: float
    cvar: float
    paper: dict[str, Any]
    methods: dict[str, dict[str, Any]]
    safety_weight: float = 0.0

    def to_markdown(self) -> str:
        label = CONTROLLERS[self.controller].label
        lines = [
            f"# Gain tuning (fscbf): {label}, Table 1 scene {self.scene}, dt = {self.dt} s",
            "",
            f"Budget {self.budget:g} rollout-equivalents; {self.train} training draws, "
            f"{self.heldout} held-out draws (seed {self.seed}); objective mean T - "
            f"{self.progress_weight:g} s/m x final distance to the goal"
            + (f" - {self.safety_weight:g} s x intrusion rate" if self.safety_weight else "")
            + (f" (T: CVaR of the worst {self.cvar:g})" if self.cvar < 1 else "")
            + ". Held-out runs brake after an infeasible step.",
            "",
            _table([("paper", self.paper), *self.methods.items()]),
        ]
        return "\n".join(lines) + "\n"

    def write(self, out: str | os.PathLike, figures: Callable[[Path], None] | None = None) -> Path:
        def draw(stage: Path) -> None:
            _figure(
                stage / "tune.png",
                {self.controller: {m: [e] for m, e in self.methods.items()}},
                {self.controller: self.paper},
            )

        return super().write(out, draw if figures is None else figures)


def _cell(d: dict[str, Any] | float | None, digits: str = ".3g") -> str:
    if d is None:
        return "-"
    if isinstance(d, dict):
        std = d.get("std")
        return f"{d['mean']:{digits}}" + (f" ± {std:{digits}}" if std is not None else "")
    return f"{d:{digits}}"


def _params(params: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.3g}" for k, v in params.items())


def _table(entries: Sequence[tuple[str, dict[str, Any]]]) -> str:
    head = (
        "| parameters | gains | train value | held-out T (s) | intrusion rate | "
        "reached goal | time to goal (s) | rollouts | wall (s) |"
    )
    lines = [head, "|---|---|---|---|---|---|---|---|---|"]
    for name, e in entries:
        g = e["heldout_time_to_goal"]
        lines.append(
            f"| {name} | {_params(e['params'])} | {_cell(e.get('train_value'))} | "
            f"{_cell(e['heldout_T'])} | {_cell(e['heldout_intrusion_rate'])} | "
            f"{g['reached']} / {g['n']} | {_cell(g['mean'])} | {_cell(e.get('rollouts'), '.0f')} | "
            f"{_cell(e.get('wall_s'), '.1f')} |"
        )
    return "\n".join(lines)


def _figure(
    path: Path, runs: dict[str, dict[str, list[dict[str, Any]]]], paper: dict[str, dict[str, Any]]
) -> None:
    """Per controller: every run's curve (best training value against the budget) and
    the held-out T per method (mean over runs, bars; the paper's gains dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(runs)
    fig, axes = plt.subplots(len(names), 2, figsize=(10, 3.4 * len(names)), squeeze=False)
    colors = {"grad": "C0", "cmaes": "C1", "random": "C2"}
    for row, ctrl in enumerate(names):
        ax, bx = axes[row]
        for m, entries in runs[ctrl].items():
            for i, e in enumerate(entries):
                c = np.asarray(e["curve"], float)
                if len(c):
                    ax.step(
                        c[:, 0],
                        c[:, 1],
                        where="post",
                        color=colors.get(m, "k"),
                        alpha=0.8,
                        label=m if i == 0 else None,
                    )
        ax.axhline(paper[ctrl]["train_value"], color="k", ls="--", lw=1, label="paper gains")
        ax.set_xlabel("budget spent (rollout-equivalents)")
        ax.set_ylabel("best training objective")
        ax.set_title(f"{CONTROLLERS[ctrl].label}: tuning curves")
        ax.legend(fontsize=8)
        ms = list(runs[ctrl])
        means = [np.mean([e["heldout_T"]["mean"] for e in runs[ctrl][m]]) for m in ms]
        spread = [np.std([e["heldout_T"]["mean"] for e in runs[ctrl][m]]) for m in ms]
        bx.bar(ms, means, yerr=spread, color=[colors.get(m, "k") for m in ms], alpha=0.8)
        bx.axhline(paper[ctrl]["heldout_T"]["mean"], color="k", ls="--", lw=1, label="paper gains")
        bx.set_ylabel("held-out T (s)")
        bx.set_title(f"{CONTROLLERS[ctrl].label}: held-out time to infeasibility")
        bx.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _paper_entry(p: Problem) -> dict[str, Any]:
    value = float(p.evaluate(p.paper[None])[0])
    params = dict(
        zip(p.space.names, p.space.read(crowd.controller(p.setup, p.controller)), strict=True)
    )
    return {
        "params": {k: float(v) for k, v in params.items()},
        "train_value": value,
        **p.heldout_metrics(p.paper),
    }


def _check(methods: Sequence[str], budget: float) -> None:
    import importlib.util

    need = {"grad": "optax", "cmaes": "cmaes"}
    missing = sorted(
        {need[m] for m in methods if m in need and not importlib.util.find_spec(need[m])}
    )
    if missing:
        raise ImportError(
            f"tuning with {', '.join(methods)} needs {', '.join(missing)}: "
            "pip install 'fscbf[tune]'"
        )
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"`method` must be one of {METHODS}; got {m!r}.")
    if len(set(methods)) != len(methods):
        raise ValueError(f"`method`: each method once; got {list(methods)}.")
    if not (math.isfinite(budget) and budget > 0):
        raise ValueError(
            f"`budget` must be a finite number > 0 (rollout-equivalents); got {budget!r}."
        )


def tune(
    sc: CrowdScenario,
    out: str | os.PathLike,
    *,
    controller: str = "fs-cbf-qp",
    methods: Sequence[str] = ("grad",),
    budget: float = 400.0,
    seed: int = 0,
    train: int = 8,
    heldout: int = 32,
    scene: int = 3,
    progress_weight: float = 1.0,
    safety_weight: float = 0.0,
    cvar: float = 1.0,
    progress: Callable[[str, float, float], None] | None = None,
) -> TuneResult:
    """Tune `controller`'s gains with each of `methods` on the same budget (optimiser
    seed `seed`, which also draws the scenes) and evaluate them and the paper's on the
    held-out draws; writes `tune.json`, `tune.md` and `tune.png` under `out`, all or
    none."""
    _check(methods, budget)
    p = problem(
        sc,
        controller,
        seed=seed,
        train=train,
        heldout=heldout,
        scene=scene,
        progress_weight=progress_weight,
        safety_weight=safety_weight,
        cvar=cvar,
    )
    if budget < train:
        raise ValueError(f"`budget` must be at least the training draws ({train}); got {budget!r}.")
    check_out(out)
    say = progress or (lambda m, s, b: None)
    entries = {}
    for m in methods:
        run = run_method(p, m, budget=budget, seed=seed, progress=lambda s, b, m=m: say(m, s, b))
        entries[m] = _method_entry(p, run)
    result = TuneResult(
        controller=controller,
        seed=seed,
        train=train,
        heldout=heldout,
        budget=float(budget),
        scene=scene,
        dt=float(sc.dt),
        progress_weight=float(progress_weight),
        safety_weight=float(safety_weight),
        cvar=float(cvar),
        paper=_paper_entry(p),
        methods=entries,
    )
    result.write(out)
    return result


@dataclasses.dataclass(frozen=True, kw_only=True)
class TuneComparison(Result):
    """`fscbf crowd tune --compare`: every method of :data:`METHODS` for both controllers
    with optimiser `seeds` on one `budget` (the draws of the first seed for all), as
    :class:`TuneResult`'s fields per controller: `controllers[name] = {"paper": entry,
    "methods": {method: {"runs": [entry per seed], "heldout_T": {mean, std over the
    seeds' held-out means}, "heldout_intrusion_rate": {mean, std}, "reached": {mean,
    std}}}}`; `wall_s` the whole comparison's."""

    JSON: ClassVar[str] = "compare.json"
    MARKDOWN: ClassVar[str | None] = "compare.md"

    seeds: tuple[int, ...]
    train: int
    heldout: int
    budget: float
    scene: int
    dt: float
    progress_weight: float
    cvar: float
    controllers: dict[str, dict[str, Any]]
    wall_s: float
    safety_weight: float = 0.0

    def to_markdown(self) -> str:
        lines = [
            f"# Gain tuning compared (fscbf): Table 1 scene {self.scene}, dt = {self.dt} s",
            "",
            f"Budget {self.budget:g} rollout-equivalents per run; optimiser seeds "
            f"{', '.join(map(str, self.seeds))}; {self.train} training and {self.heldout} "
            f"held-out draws; objective mean T - {self.progress_weight:g} s/m x final distance"
            + (f" - {self.safety_weight:g} s x intrusion rate" if self.safety_weight else "")
            + ". "
            "Held-out cells: mean ± std over the seeds of each run's held-out mean; held-out "
            "runs brake after an infeasible step.",
            "",
            "| controller | gains | held-out T (s) | intrusion rate | reached goal (of held-out) |",
            "|---|---|---|---|---|",
        ]
        for ctrl, c in self.controllers.items():
            label = CONTROLLERS[ctrl].label
            pe = c["paper"]
            g = pe["heldout_time_to_goal"]
            lines.append(
                f"| {label} | paper | {_cell(pe['heldout_T']['mean'])} | "
                f"{_cell(pe['heldout_intrusion_rate'])} | {g['reached']} / {g['n']} |"
            )
            for m, e in c["methods"].items():
                worse = e["heldout_intrusion_rate"]["mean"] > pe["heldout_intrusion_rate"]
                flag = " (**more than the paper's gains**)" if worse else ""
                lines.append(
                    f"| {label} | {m} | {_cell(e['heldout_T'])} | "
                    f"{_cell(e['heldout_intrusion_rate'])}{flag} | "
                    f"{_cell(e['reached'])} / {self.heldout} |"
                )
        lines += ["", *self._verdict()]
        for ctrl, c in self.controllers.items():
            lines += ["", f"## {CONTROLLERS[ctrl].label}: every run", ""]
            rows = [("paper", c["paper"])]
            for m, e in c["methods"].items():
                rows += [(f"{m}, seed {s}", r) for s, r in zip(self.seeds, e["runs"], strict=True)]
            lines.append(_table(rows))
        lines += ["", f"Wall time of the comparison: {self.wall_s:.0f} s."]
        return "\n".join(lines) + "\n"

    def _verdict(self) -> list[str]:
        """The question's answer in numbers: the best tuned CBF-QP's held-out T against the
        paper-gain FS-CBF-QP's and the best tuned FS-CBF-QP's."""
        c, f = self.controllers.get("cbf-qp"), self.controllers.get("fs-cbf-qp")
        if c is None or f is None:
            return []

        def best(entry: dict[str, Any]) -> tuple[str, dict[str, float]]:
            m = max(entry["methods"], key=lambda k: entry["methods"][k]["heldout_T"]["mean"])
            return m, entry["methods"][m]["heldout_T"]

        mc, tc = best(c)
        mf, tf = best(f)
        return [
            f"Held-out T: the tuned CBF-QP's best method by it ({mc}) {_cell(tc)} s; the "
            f"FS-CBF-QP with the paper's gains {_cell(f['paper']['heldout_T']['mean'])} s; the "
            f"tuned FS-CBF-QP's best method ({mf}) {_cell(tf)} s; the CBF-QP with the paper's "
            f"gains {_cell(c['paper']['heldout_T']['mean'])} s."
        ]

    def write(self, out: str | os.PathLike, figures: Callable[[Path], None] | None = None) -> Path:
        def draw(stage: Path) -> None:
            runs = {
                k: {m: e["runs"] for m, e in c["methods"].items()}
                for k, c in self.controllers.items()
            }
            _figure(stage / "tune.png", runs, {k: c["paper"] for k, c in self.controllers.items()})

        return super().write(out, draw if figures is None else figures)


def _spread(values: Sequence[float]) -> dict[str, float]:
    v = np.asarray(values, float)
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0}


def compare(
    sc: CrowdScenario,
    out: str | os.PathLike,
    *,
    seeds: int = 5,
    seed: int = 0,
    controllers: Sequence[str] = ("cbf-qp", "fs-cbf-qp"),
    budget: float = 400.0,
    train: int = 8,
    heldout: int = 32,
    scene: int = 3,
    progress_weight: float = 1.0,
    safety_weight: float = 0.0,
    cvar: float = 1.0,
    progress: Callable[[str, float, float], None] | None = None,
) -> TuneComparison:
    """Every method for each of `controllers`, optimiser seeds `seed .. seed + seeds - 1`
    (the draws of `seed` for all, so the runs differ by their optimiser only), on one
    `budget`; writes `compare.json`, `compare.md` and `tune.png` under `out`, all or
    none."""
    import time

    _check(METHODS, budget)
    count("seeds", seeds, 1)
    problems = [
        problem(
            sc,
            c,
            seed=seed,
            train=train,
            heldout=heldout,
            scene=scene,
            progress_weight=progress_weight,
            safety_weight=safety_weight,
            cvar=cvar,
        )
        for c in controllers
    ]
    if budget < train:
        raise ValueError(f"`budget` must be at least the training draws ({train}); got {budget!r}.")
    check_out(out)
    say = progress or (lambda m, s, b: None)
    t0 = time.perf_counter()
    ss = tuple(range(seed, seed + seeds))
    entries: dict[str, dict[str, Any]] = {}
    for p in problems:
        methods = {}
        for m in METHODS:
            runs = []
            for s in ss:
                tag = f"{p.controller} {m} seed {s}"
                r = run_method(
                    p, m, budget=budget, seed=s, progress=lambda a, b, t=tag: say(t, a, b)
                )
                runs.append(_method_entry(p, r))
            methods[m] = {
                "runs": runs,
                "heldout_T": _spread([r["heldout_T"]["mean"] for r in runs]),
                "heldout_intrusion_rate": _spread([r["heldout_intrusion_rate"] for r in runs]),
                "reached": _spread([r["heldout_time_to_goal"]["reached"] for r in runs]),
            }
        entries[p.controller] = {"paper": _paper_entry(p), "methods": methods}
    result = TuneComparison(
        seeds=ss,
        train=train,
        heldout=heldout,
        budget=float(budget),
        scene=scene,
        dt=float(sc.dt),
        progress_weight=float(progress_weight),
        safety_weight=float(safety_weight),
        cvar=float(cvar),
        controllers=entries,
        wall_s=time.perf_counter() - t0,
    )
    result.write(out)
    return result
