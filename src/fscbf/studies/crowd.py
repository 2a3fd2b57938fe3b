"""Paper case study 2 (section V-B): a dynamic unicycle among prohibited zones and
social-force humans, under the CBF-QP and the FS-CBF-QP; Fig. 5 and Table 1.

The scene is data (`scenarios/crowd.toml`); this module only wires the library together:
:func:`build` makes the robot, barriers, crowd and nominal controller, :func:`run_times`
runs a vmapped batch of rollouts, :func:`table1` the Monte Carlo of Table 1, :func:`run`
one scene with figures and an animation, :func:`kv_sweep` the k_v comparison of Fig. 5 a-b.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import time
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import CBFQP, FSCBFQP, HOCBF, Box, Polytope, StepStatus, rollout, volume
from ..barriers import Circle, GroupCircle
from ..controllers import CONTROLLERS, controller_class
from ..dynamics import DynamicUnicycle
from ..humans import Crowd, SocialForce
from ..nominal import UnicycleToGoal
from ..scene import Env
from ..sim import Trajectory
from ._results import write_all

SCENARIO = Path(__file__).parent / "scenarios" / "crowd.toml"
#: the sampled quantities of Table 1, in column order
PARAMS = ("px", "py", "v", "k_x", "k_v")

__all__ = [
    "PARAMS",
    "SCENARIO",
    "Scene",
    "build",
    "controller",
    "kv_sweep",
    "load_scenario",
    "run",
    "run_times",
    "sample",
    "simulate",
    "table1",
]


class Scene(NamedTuple):
    dynamics: DynamicUnicycle
    cbfs: tuple[HOCBF, ...]
    crowd: Crowd
    env: Env
    x0: jax.Array
    nominal: UnicycleToGoal
    sc: dict[str, Any]


def load_scenario(path: str | os.PathLike = SCENARIO) -> dict[str, Any]:
    with open(path, "rb") as f:
        return tomllib.load(f)


def build(sc: dict[str, Any]) -> Scene:
    """Robot, HOCBF families (the zones, then the humans of the scene's group `"humans"`),
    crowd, initial scene and nominal controller."""
    dyn = DynamicUnicycle(input_set=Box(jnp.asarray(sc["input_lo"]), jnp.asarray(sc["input_hi"])))
    alphas = tuple(sc["alphas"])
    obs, hum = sc["obstacles"], sc["humans"]
    cbfs = [
        HOCBF(Circle(jnp.asarray(obs["centers"]), obs["safe_distance"]), alphas),
        HOCBF(GroupCircle("humans", hum["safe_distance"]), alphas),
    ]
    goal = jnp.asarray(sc["goal"], dtype=float)
    crowd = Crowd(
        jnp.asarray(hum["goals"]),
        dyn,
        goal,
        desired_speed=hum["desired_speed"],
        model=SocialForce(**sc["social_force"]),
    )
    env = crowd.initial_env(jnp.asarray(hum["start"]), speed=hum["initial_speed"])
    nom = sc["nominal"]
    nominal = UnicycleToGoal(goal, nom["k_omega"], nom["k_x"], nom["k_v"])
    return Scene(dyn, tuple(cbfs), crowd, env, jnp.asarray(sc["start"], dtype=float), nominal, sc)


def controller(
    scene: Scene,
    name: str,
    *,
    alpha_v: float | None = None,
    method: str | None = None,
    compute_radius: bool = True,
) -> CBFQP | FSCBFQP:
    """The filter registered as `name` (`"cbf-qp"`, `"fs-cbf-qp"`) over the scene; the
    FS-CBF-QP with the scenario's `[fs]` settings (`alpha_v`, `method` override them).
    `alpha_v` is stored as an array so that one compiled rollout serves every value."""
    if controller_class(name) is CBFQP:
        return CBFQP(scene.dynamics, scene.cbfs)
    fs = scene.sc["fs"]
    return FSCBFQP(
        scene.dynamics,
        scene.cbfs,
        method=method or fs["method"],
        alpha_v=jnp.asarray(fs["alpha_v"] if alpha_v is None else alpha_v, dtype=float),
        epsilon=jnp.asarray(fs["epsilon"], dtype=float),
        penalty=jnp.asarray(fs["penalty"], dtype=float),
        barrier=fs["barrier"],
        env_rate=scene.crowd.rate,
        compute_radius=compute_radius,
    )


def _steps(sc: dict[str, Any], dt: float) -> int:
    """Steps that cover the horizon (the run time is then clipped to it)."""
    return max(1, math.ceil(sc["horizon"] / dt - 1e-9))


def simulate(
    scene: Scene,
    ctrl: Any,
    *,
    dt: float | None = None,
    x0: Any = None,
    k_x: float | None = None,
    k_v: float | None = None,
    record: bool = True,
) -> Trajectory:
    """One rollout of the scene (optionally another start and gains)."""
    dt = scene.sc["dt"] if dt is None else dt
    nominal = scene.nominal
    if k_x is not None:
        nominal = eqx.tree_at(lambda n: n.k_x, nominal, jnp.asarray(k_x, dtype=float))
    if k_v is not None:
        nominal = eqx.tree_at(lambda n: n.k_v, nominal, jnp.asarray(k_v, dtype=float))
    return rollout(
        ctrl,
        nominal,
        scene.x0 if x0 is None else jnp.asarray(x0, dtype=float),
        dt=dt,
        steps=_steps(scene.sc, dt),
        env=scene.env,
        env_step=scene.crowd.step,
        record_polytope=record,
        record_env=record,
    )


def sample(ranges: dict[str, Sequence[float]], n: int, seed: int, scene: int) -> np.ndarray:
    """`(n, 5)` uniform draws of `PARAMS` within `ranges`, from the stream `(seed, scene)`."""
    if n < 1:
        raise ValueError(f"`samples` must be >= 1; got {n}.")
    rng = np.random.default_rng([seed, scene])
    lo = np.array([ranges[p][0] for p in PARAMS], float)
    hi = np.array([ranges[p][1] for p in PARAMS], float)
    if np.any(hi < lo):
        raise ValueError(f"`ranges` must have lower <= upper for each of {PARAMS}; got {ranges}.")
    return lo + (hi - lo) * rng.random((n, len(PARAMS)))


@eqx.filter_jit
def _batch(
    ctrl: Any,
    scene_x0: jax.Array,
    nominal: UnicycleToGoal,
    crowd: Crowd,
    env: Env,
    samples: jax.Array,
    dt: jax.Array,
    steps: int,
    horizon: float,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    def one(s: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        x0 = scene_x0.at[0].set(s[0]).at[1].set(s[1]).at[3].set(s[2])
        nom = eqx.tree_at(lambda n: (n.k_x, n.k_v), nominal, (s[3], s[4]))
        tr = rollout(ctrl, nom, x0, dt=dt, steps=steps, env=env, env_step=crowd.step)
        k = tr.steps_run
        end = jnp.where(k < steps, tr.status[jnp.minimum(k, steps - 1)], StepStatus.NOT_RUN)
        return jnp.minimum(tr.run_time, horizon), end, jnp.min(jnp.where(tr.h_mask, tr.h, jnp.inf))

    return jax.vmap(one)(samples)


def run_times(
    scene: Scene, ctrl: Any, samples: np.ndarray, dt: float | None = None
) -> dict[str, np.ndarray]:
    """Run every sample `(S, 5)` (`PARAMS`) as one vmapped batch. Returns `T: (S,)` (s),
    `end: (S,)` the status of the first failed step (`StepStatus.NOT_RUN` if none) and `min_h: (S,)`
    the smallest barrier value met."""
    dt = scene.sc["dt"] if dt is None else dt
    T, end, min_h = _batch(
        ctrl,
        scene.x0,
        scene.nominal,
        scene.crowd,
        scene.env,
        jnp.asarray(samples, dtype=float),
        jnp.asarray(dt, dtype=float),
        _steps(scene.sc, dt),
        float(scene.sc["horizon"]),
    )
    return {"T": np.asarray(T), "end": np.asarray(end), "min_h": np.asarray(min_h)}


def _end_name(code: int) -> str:
    return "horizon" if code == StepStatus.NOT_RUN else StepStatus(code).name


def _stats(T: np.ndarray) -> dict[str, float | int]:
    return {
        "mean": float(T.mean()),
        "std": float(T.std(ddof=1)) if len(T) > 1 else 0.0,
        "n": len(T),
    }


def _table1_markdown(res: dict[str, Any], paper: list[dict[str, Any]]) -> str:
    lines = [
        f"# Table 1 (fscbf): {res['samples']} samples per scene, seed {res['seed']}, "
        f"dt = {res['dt']} s, horizon {res['horizon']} s, volume `{res['volume_method']}`",
        "",
        "Mean (std) run time in s; the paper's value in brackets.",
        "",
        "| scene | T1 (CBF-QP) | T2 (FS-CBF-QP) | alpha_V | p_x | p_y | v | k_x | k_v |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s, p in zip(res["scenes"], paper, strict=True):
        r = s["ranges"]
        rng = " | ".join(f"[{r[q][0]}, {r[q][1]}]" for q in PARAMS)
        c = s["cbf_qp"]
        for i, f in enumerate(s["fs_cbf_qp"]):
            t1 = f"{c['mean']:.2f} ({c['std']:.2f}) [{p['T1']}]" if i == 0 else ""
            t2 = f"{f['mean']:.2f} ({f['std']:.2f}) [{p['T2'][i]}]"
            head = f"{s['scene']}" if i == 0 else ""
            cells = rng if i == 0 else " | ".join([""] * len(PARAMS))
            lines.append(f"| {head} | {t1} | {t2} | {f['alpha_v']} | {cells} |")
    lines += ["", f"Wall time of the batch runs: {res['wall_s']:.1f} s (incl. compilation)."]
    return "\n".join(lines) + "\n"


def table1(
    out: str | os.PathLike,
    *,
    samples: int = 100,
    seed: int = 0,
    dt: float | None = None,
    method: str | None = None,
    scenario: str | os.PathLike = SCENARIO,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Table 1: for each scene, the same `samples` draws under the CBF-QP and the FS-CBF-QP
    for each `alpha_V`; writes `table1.json`, `table1.md` and `samples.csv` under `out`
    (all or none) and returns the JSON's content."""
    sc = load_scenario(scenario)
    dt = sc["dt"] if dt is None else float(dt)
    scene = build(sc)
    method = method or sc["fs"]["method"]
    cbf = controller(scene, "cbf-qp")
    alphas = sc["table1"]["alpha_v"]
    res: dict[str, Any] = {
        "seed": seed,
        "samples": samples,
        "dt": dt,
        "horizon": sc["horizon"],
        "volume_method": method,
        "scenes": [],
    }
    rows = []
    start = time.perf_counter()
    for spec in sc["table1"]["scenes"]:
        draws = sample(spec["ranges"], samples, seed, spec["scene"])
        runs = {"cbf_qp": run_times(scene, cbf, draws, dt)}
        for a in alphas:
            fs = controller(scene, "fs-cbf-qp", alpha_v=a, method=method, compute_radius=False)
            runs[f"fs_cbf_qp/{a}"] = run_times(scene, fs, draws, dt)
        res["scenes"].append(
            {
                "scene": spec["scene"],
                "ranges": {q: list(spec["ranges"][q]) for q in PARAMS},
                "cbf_qp": _stats(runs["cbf_qp"]["T"]),
                "fs_cbf_qp": [
                    {"alpha_v": a, **_stats(runs[f"fs_cbf_qp/{a}"]["T"])} for a in alphas
                ],
            }
        )
        for name, r in runs.items():
            ctrl, _, a = name.partition("/")
            for i in range(samples):
                rows.append(
                    [
                        spec["scene"],
                        i,
                        *(f"{v:.6g}" for v in draws[i]),
                        ctrl,
                        a,
                        f"{r['T'][i]:.6g}",
                        _end_name(int(r["end"][i])),
                        f"{r['min_h'][i]:.6g}",
                    ]
                )
        if progress is not None:
            progress(f"scene {spec['scene']} done")
    res["wall_s"] = time.perf_counter() - start
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["scene", "sample", *PARAMS, "controller", "alpha_v", "T", "end", "min_h"])
    w.writerows(rows)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paper = [s["paper"] for s in sc["table1"]["scenes"]]
    write_all(
        {
            out / "table1.json": json.dumps(res, indent=2),
            out / "table1.md": _table1_markdown(res, paper),
            out / "samples.csv": buf.getvalue(),
        }
    )
    return res


@jax.jit
@jax.vmap
def _areas(A: jax.Array, b: jax.Array, mask: jax.Array) -> jax.Array:
    return volume(Polytope(A, b, mask), "exact")


def _exact_area(tr: Trajectory) -> np.ndarray:
    """The exact area of each recorded `U_c`: `(T,)`."""
    return np.asarray(_areas(tr.A, tr.b, tr.mask))


def _np(tree: Any) -> Any:
    return jax.tree_util.tree_map(np.asarray, tree)


def _describe(tr: Trajectory, goal: np.ndarray, horizon: float) -> dict[str, Any]:
    status = np.asarray(tr.status)
    k = int(tr.steps_run)
    out = {
        "run_time_s": min(float(tr.run_time), horizon),
        "end": "horizon" if k == len(status) else StepStatus(int(status[k])).name,
        "final_distance_to_goal": float(np.linalg.norm(np.asarray(tr.x)[k, :2] - goal)),
        "min_barrier_value": float(np.min(np.where(tr.h_mask, tr.h, np.inf)[: k + 1])),
    }
    vol = np.asarray(tr.fs.volume)[:k]
    if k and np.any(np.isfinite(vol)):  # a filter with an FS row
        out["min_volume"] = float(np.nanmin(vol))
    return out


def run(
    out: str | os.PathLike,
    *,
    controllers: Sequence[str] = ("cbf-qp", "fs-cbf-qp"),
    k_v: float | None = None,
    k_x: float | None = None,
    method: str | None = None,
    alpha_v: float | None = None,
    dt: float | None = None,
    table_scene: int | None = None,
    seed: int = 0,
    animate: bool = True,
    times: Sequence[float] | None = None,
    scenario: str | os.PathLike = SCENARIO,
) -> dict[str, Any]:
    """One rollout per controller; writes `paths.png`, `polygons.png` (Fig. 5 c-f),
    `volume.png`, `summary.json` and (with `animate`) `crowd_<controller>.gif` under `out`.

    With `table_scene` in {1, 2, 3}, the start and gains are one draw (`seed`) from that
    Table 1 scene's ranges; else the scenario's start with `k_x`, `k_v` overrides.
    `times` are the polygon panels' times (default the scenario's `snapshot_times`)."""
    from .. import viz

    sc = load_scenario(scenario)
    dt = sc["dt"] if dt is None else float(dt)
    scene = build(sc)
    x0 = np.asarray(scene.x0)
    kx = sc["nominal"]["k_x"] if k_x is None else k_x
    kv = sc["nominal"]["k_v"] if k_v is None else k_v
    drawn = None
    if table_scene is not None:
        specs = {s["scene"]: s for s in sc["table1"]["scenes"]}
        if table_scene not in specs:
            raise ValueError(f"`table_scene` must be one of {sorted(specs)}; got {table_scene}.")
        drawn = sample(specs[table_scene]["ranges"], 1, seed, table_scene)[0]
        x0 = x0.copy()
        x0[[0, 1, 3]] = drawn[:3]
        kx, kv = drawn[3], drawn[4]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    goal = np.asarray(sc["goal"], float)
    trajs, summary = (
        {},
        {
            "scenario": sc["name"],
            "dt": dt,
            "horizon": sc["horizon"],
            "start": x0.tolist(),
            "k_x": float(kx),
            "k_v": float(kv),
            "k_omega": sc["nominal"]["k_omega"],
            "table_scene": table_scene,
            "seed": seed if table_scene is not None else None,
            "controllers": {},
        },
    )
    for name in controllers:
        ctrl = controller(scene, name, alpha_v=alpha_v, method=method)
        t0 = time.perf_counter()
        tr = simulate(scene, ctrl, dt=dt, x0=x0, k_x=kx, k_v=kv)
        tr.x.block_until_ready()
        d = _describe(tr, goal, sc["horizon"])
        d["wall_s_incl_compile"] = time.perf_counter() - t0
        if isinstance(ctrl, FSCBFQP):
            d.update(method=ctrl.method, alpha_v=float(ctrl.alpha_v))
        summary["controllers"][name] = d
        trajs[name] = _np(tr)
    zones = [(c, sc["obstacles"]["safe_distance"]) for c in sc["obstacles"]["centers"]]
    figs = {
        "paths": out / "paths.png",
        "polygons": out / "polygons.png",
        "volume": out / "volume.png",
    }
    viz.plot_crowd_paths(
        str(figs["paths"]),
        trajs,
        zones,
        goal,
        title=f"k_v = {float(kv):.2f}, k_x = {float(kx):.2f}",
    )
    viz.plot_polygon_grid(str(figs["polygons"]), trajs, times or sc["snapshot_times"])
    series = []
    for name, tr in trajs.items():
        k = int(tr.steps_run)
        t = np.asarray(tr.t)[:k]
        series.append((name, "exact", t, _exact_area(tr)[:k]))
        if CONTROLLERS[name] is FSCBFQP:
            est = f"{method or sc['fs']['method']} estimate"
            series.append((name, est, t, np.asarray(tr.fs.volume)[:k]))
    viz.plot_volume_series(str(figs["volume"]), series)
    if animate:
        for name, tr in trajs.items():
            path = out / f"crowd_{name}.gif"
            label = CONTROLLERS[name].label
            viz.animate_crowd(
                str(path), tr, zones, goal, title=label, safe_distance=sc["humans"]["safe_distance"]
            )
            figs[f"animation {label}"] = path
    summary["figures"] = {k: str(v) for k, v in figs.items()}
    write_all({out / "summary.json": json.dumps(summary, indent=2)})
    return summary


def kv_sweep(
    out: str | os.PathLike,
    *,
    k_vs: Sequence[float] = (1.0, 1.5, 2.5),
    method: str | None = None,
    dt: float | None = None,
    scenario: str | os.PathLike = SCENARIO,
) -> dict[str, Any]:
    """Fig. 5 a-b: both controllers for each `k_v`; writes `kv_sweep.png` and
    `kv_sweep.json` under `out`."""
    from .. import viz

    sc = load_scenario(scenario)
    dt = sc["dt"] if dt is None else float(dt)
    scene = build(sc)
    goal = np.asarray(sc["goal"], float)
    res: dict[str, Any] = {"dt": dt, "k_v": list(k_vs), "runs": []}
    paths: dict[str, dict[str, Any]] = {"cbf-qp": {}, "fs-cbf-qp": {}}
    for name in paths:
        ctrl = controller(scene, name, method=method, compute_radius=False)
        for kv in k_vs:
            tr = _np(simulate(scene, ctrl, dt=dt, k_v=kv))
            paths[name][f"k_v = {kv:g}"] = tr
            res["runs"].append(
                {"controller": name, "k_v": kv, **_describe(tr, goal, sc["horizon"])}
            )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    zones = [(c, sc["obstacles"]["safe_distance"]) for c in sc["obstacles"]["centers"]]
    png = out / "kv_sweep.png"
    viz.plot_kv_sweep(str(png), paths, zones, goal)
    res["figure"] = str(png)
    write_all({out / "kv_sweep.json": json.dumps(res, indent=2)})
    return res
