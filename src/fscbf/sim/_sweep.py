r"""Sweeps: a table of parameters (seeded draws or a grid) -> a batch of rollouts -> a typed
result.

```python
table = ParameterTable.uniform({"k_v": (1.5, 1.6), "v": (1.2, 1.4)}, n=100, seed=0)
res = sweep(one_run, model, table, horizon=7.0)     # one_run(model, params) -> Trajectory
res.T, res.end, res.metrics["min_h"]                # (S,) each
res.stats("T")                                      # mean, std, n
```

`one_run(model, params)` maps one row of the table (`params`: a dict of scalars, traced)
to a :class:`~fscbf.sim.Trajectory`; `model` is any pytree (the filter, the scene), passed
through `equinox.filter_jit`, so two sweeps over models of one structure (e.g. the
FS-CBF-QP for several `alpha_V` stored as arrays) share one compilation. The table runs in
chunks of `chunk` rows, each one vmapped call of one compiled function (the last chunk is
padded to the same shape and its padding dropped), so memory stays bounded and every chunk
is a unit a parallel backend or a resumed run can take on its own.

A caution on knife-edge runs: XLA may round a vmapped computation differently for another
batch shape, so a run whose outcome flips under a 1e-13 change of its start (a crowd run that
fails or survives the step where `U_c` nearly vanishes) can come out differently with
another `chunk` or table size. The same table and `chunk` give the same results, whatever
the backend.

**Backends.** `backend="local"` runs the chunks in this process, one after another;
`backend="ray"` runs each chunk as one Ray task (`ray.init(address=...)`: an existing
cluster, or a local instance when `address` is None; the optional extra `fscbf[ray]`),
the model, `one_run` and the metrics shipped with cloudpickle; the JAX settings that
decide the numbers (`jax_enable_x64`, the matmul precision) are set in the worker before
the model is unpickled. Where the driver keeps a persistent compilation cache, each worker
keeps one in its own node's directory (its `JAX_COMPILATION_CACHE_DIR`, else fscbf's
default resolved on that node: `$FSCBF_CACHE_DIR`, `$XDG_CACHE_HOME/fscbf/jax`,
`~/.cache/fscbf/jax`, capped at the node's `$FSCBF_CACHE_MAX_SIZE`, default 1 GiB), never
the driver's path, which a remote node may not have.

**Checkpoints.** With `checkpoint_dir`, every finished chunk is written there as it
finishes (`chunk-00000.npz`, ...; temp file + `os.replace`), beside `sweep.json`, the
fingerprint of everything that decides the results (:func:`fingerprint`). `resume=True`
loads the chunks of a matching fingerprint and runs only the missing ones; a folder of
another sweep is a `ValueError` naming what differs, never mixed in. The result is
assembled from complete chunks only.

**Failures.** Only a failure of the machine is retried: an XLA runtime error
(`jax.errors.JaxRuntimeError`, e.g. a host callback that raised, memory exhausted, also
where XLA's compiler raises one) or a Ray worker or node that died. Such a chunk is run
once more; if it fails again its rows get `end = CHUNK_FAILED` (-2), `T` NaN,
`steps_run` -1, float metrics NaN, integer ones -1 and boolean ones False, the first
failure is kept in `SweepResult.errors` (a :class:`ChunkError`: type, message, traceback
text) and a `RuntimeWarning` says so; the other chunks go on. Such a chunk is not
checkpointed, so a resumed sweep runs it again. Anything else, which is a bug of the
program (a Python error raised while tracing `one_run`: a `KeyError`, a shape error), is
raised at once with its own traceback and the sweep stops (the chunks finished by then
stay in `checkpoint_dir`). A row whose own numbers fail (a NaN parameter) is no chunk
failure: its rollout ends with the step's status (`BAD_INPUT`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import re
import sys
import tempfile
import time
import traceback
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .. import _cache
from .._interrupt import checkpoint
from ..controllers import StepStatus
from ._rollout import Trajectory

__all__ = [
    "BACKENDS",
    "CHUNK_FAILED",
    "ChunkError",
    "ParameterTable",
    "SweepResult",
    "check_backend",
    "fingerprint",
    "sweep",
]

#: where the chunks of a sweep run: in this process, or as Ray tasks
BACKENDS = ("local", "ray")
#: `SweepResult.end` of a row whose chunk raised twice (not a :class:`~fscbf.StepStatus`)
CHUNK_FAILED = -2  # NOT_RUN is -1

Metric = Callable[[Trajectory], Array]
Measure = Callable[[Any, Trajectory], dict[str, Array]]


@dataclasses.dataclass(frozen=True)
class ParameterTable:
    """`S` rows of named parameters, and how they were drawn.

    - `names: (P,)` column names; `values: (S, P)` float64;
    - `seed`: the seed of the draw (`None` for a grid or a given table); `stream`: the
      extra integers of the random stream (e.g. the scene number), recorded with it.
    """

    names: tuple[str, ...]
    values: np.ndarray
    seed: int | None = None
    stream: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        v = np.asarray(self.values, dtype=float)
        if v.ndim != 2 or v.shape[1] != len(self.names):
            raise ValueError(
                f"`values` must have shape (S, {len(self.names)}) for names {self.names}; "
                f"got {v.shape}."
            )
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"`names` must be distinct; got {self.names}.")
        object.__setattr__(self, "values", v)

    @classmethod
    def uniform(
        cls,
        ranges: Mapping[str, Sequence[float]],
        n: int,
        seed: int,
        stream: Sequence[int] = (),
    ) -> ParameterTable:
        """`n` independent uniform draws in `ranges` (`{name: (lo, hi)}`, in that column
        order) from `numpy.random.default_rng([seed, *stream])`."""
        if not isinstance(n, int | np.integer) or n < 1:
            raise ValueError(f"`n` (samples) must be an int >= 1; got {n!r}.")
        if not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"`seed` must be an int >= 0; got {seed!r}.")
        names = tuple(ranges)
        lo = np.array([ranges[p][0] for p in names], float)
        hi = np.array([ranges[p][1] for p in names], float)
        bad = [
            p
            for p, a, b in zip(names, lo, hi, strict=True)
            if not (np.isfinite(a) and np.isfinite(b) and a <= b)
        ]
        if bad:
            raise ValueError(f"`ranges` must have finite lower <= upper; not so for {bad}.")
        rng = np.random.default_rng([int(seed), *map(int, stream)])
        return cls(names, lo + (hi - lo) * rng.random((n, len(names))), int(seed), tuple(stream))

    @classmethod
    def grid(cls, **axes: Sequence[float]) -> ParameterTable:
        """Every combination of the given values, the last name varying fastest."""
        names = tuple(axes)
        mesh = np.meshgrid(*(np.asarray(axes[p], float) for p in names), indexing="ij")
        return cls(names, np.stack([m.ravel() for m in mesh], axis=1))

    def __len__(self) -> int:
        return self.values.shape[0]

    def column(self, name: str) -> np.ndarray:
        """The values of one parameter: `(S,)`."""
        if name not in self.names:
            raise KeyError(f"no parameter `{name}`; the table has {self.names}.")
        return self.values[:, self.names.index(name)]

    def row(self, i: int) -> dict[str, float]:
        return dict(zip(self.names, map(float, self.values[i]), strict=True))


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """One entry per table row (numpy arrays, `S` rows):

    - `table`: the :class:`ParameterTable` that was run (with its seed);
    - `T: (S,)` run time (s): the time of the first failed step, or the horizon;
    - `end: (S,)` int32 :class:`~fscbf.StepStatus` of the first failed step (`NOT_RUN`
      when the run reached the horizon);
    - `steps_run: (S,)` leading solved steps;
    - `metrics`: `{name: (S, ...)}`; `min_h` (the smallest active barrier value met over
      the solved steps and the state they led to) always, plus the caller's;
    - `wall_s`: wall time of the batches run here, compilation included (chunks loaded
      from a checkpoint take none);
    - `loaded`: how many chunks came from the checkpoint folder;
    - `errors`: `{first row of the chunk: ChunkError}` of the chunks that failed twice
      (their rows have `end == CHUNK_FAILED`): the first failure's type, message and
      traceback.
    """

    table: ParameterTable
    T: np.ndarray
    end: np.ndarray
    steps_run: np.ndarray
    metrics: dict[str, np.ndarray]
    wall_s: float
    loaded: int = 0
    errors: Mapping[int, ChunkError] = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.T)

    @property
    def failed(self) -> np.ndarray:
        """`(S,)` bool: the rows of chunks that failed (no result)."""
        return np.asarray(self.end) == CHUNK_FAILED

    def end_names(self) -> list[str]:
        """`end` as words: `"horizon"`, the status name (`"INFEASIBLE"`, ...) or
        `"CHUNK_FAILED"`."""
        names = {int(StepStatus.NOT_RUN): "horizon", CHUNK_FAILED: "CHUNK_FAILED"}
        return [names.get(int(e)) or StepStatus(int(e)).name for e in self.end]

    def stats(self, name: str = "T") -> dict[str, float | int]:
        """Mean, sample standard deviation and count of `T` or a scalar metric over the
        rows that have a result; `failed` (the count of the others) only where some did
        not."""
        v = np.asarray(self.T if name == "T" else self.metrics[name])[~self.failed]
        out: dict[str, float | int] = {
            "mean": float(np.mean(v)) if len(v) else math.nan,
            "std": float(np.std(v, ddof=1)) if len(v) > 1 else 0.0,
            "n": len(v),
        }
        if len(v) < len(self):
            out["failed"] = len(self) - len(v)
        return out


def min_barrier(tr: Trajectory) -> Array:
    """The smallest active barrier value over the solved steps and the state they led to."""
    k = tr.steps_run
    upto = jnp.arange(tr.h.shape[0]) <= k
    return jnp.min(jnp.where(tr.h_mask & upto[:, None], tr.h, jnp.inf))


def _summary(
    tr: Trajectory, horizon: Array | None, metrics: tuple, measured: dict[str, Array]
) -> tuple[Any, ...]:
    steps = tr.status.shape[0]
    k = tr.steps_run
    end = jnp.where(k < steps, tr.status[jnp.minimum(k, steps - 1)], StepStatus.NOT_RUN)
    T = tr.run_time if horizon is None else jnp.minimum(tr.run_time, horizon)
    return T, end.astype(jnp.int32), k, {**measured, **{name: fn(tr) for name, fn in metrics}}


@eqx.filter_jit
def _chunk(
    one_run: Callable[[Any, dict[str, Array]], Trajectory],
    model: Any,
    names: tuple[str, ...],
    values: Array,
    horizon: Array | None,
    metrics: tuple[tuple[str, Metric], ...],
    measure: Measure | None,
) -> tuple[Any, ...]:
    def one(row: Array) -> tuple[Any, ...]:
        params = {p: row[i] for i, p in enumerate(names)}
        tr = one_run(model, params)
        return _summary(tr, horizon, metrics, {} if measure is None else measure(model, tr))

    return jax.vmap(one)(values)


def _chunks(n: int, size: int) -> Iterator[tuple[int, int]]:
    for start in range(0, n, size):
        yield start, min(n, start + size)


def _run_block(
    one_run: Callable[[Any, dict[str, Array]], Trajectory],
    model: Any,
    names: tuple[str, ...],
    block: np.ndarray,
    size: int,
    horizon: float | None,
    metrics: tuple[tuple[str, Metric], ...],
    measure: Measure | None,
) -> tuple[Any, ...]:
    """One chunk, `block: (B, P)` rows with `B <= size`, padded to `size` rows (the
    compiled shape; the padding dropped) -> `(T, end, steps_run, metrics)`, numpy `(B,
    ...)`. The one code path of every backend, so they compute the same numbers."""
    b = block.shape[0]
    if b < size:
        block = np.concatenate([block, np.repeat(block[-1:], size - b, axis=0)])
    dtype = jnp.result_type(float)
    vals = jnp.asarray(block, dtype=dtype)
    hz = None if horizon is None else jnp.asarray(horizon, dtype=dtype)
    args = (one_run, model, names, vals, hz, metrics, measure)
    # tracing and compiling apart (cached after the first chunk): their errors are the
    # program's and propagate as they are; only running it can fail transiently
    compiled = _chunk.lower(*args).compile()
    try:
        out = jax.device_get(compiled(*args))
    except Exception as err:
        raise _RunFailure(ChunkError.of(err)) from err
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[:b], out)


# ------------------------------------------------------------------ fingerprints

_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")  # object addresses differ from process to process


def _qualname(fn: Any) -> str:
    if fn is None:
        return "None"
    mod = getattr(fn, "__module__", None) or type(fn).__module__
    name = getattr(fn, "__qualname__", None) or type(fn).__qualname__
    return f"{mod}.{name}"


def _tree_digest(tree: Any) -> str:
    """sha256 of a pytree: its structure (static fields included, object addresses
    removed) and every leaf (arrays by dtype, shape and bytes; scalars and strings by
    `repr`; functions by qualified name)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    h = hashlib.sha256(_ADDRESS.sub("", str(treedef)).encode())
    for leaf in leaves:
        if isinstance(leaf, jax.Array | np.ndarray | np.generic):
            a = np.ascontiguousarray(jax.device_get(leaf))
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        elif callable(leaf):
            h.update(_qualname(leaf).encode())
        else:
            h.update(_ADDRESS.sub("", repr(leaf)).encode())
    return h.hexdigest()


def fingerprint(
    one_run: Callable[[Any, dict[str, Array]], Trajectory],
    model: Any,
    table: ParameterTable,
    *,
    chunk: int,
    horizon: float | None = None,
    metrics: Mapping[str, Metric] | None = None,
    measure: Measure | None = None,
) -> dict[str, str]:
    """What decides a sweep's results, part by part (hex digests or values): `table` (its
    names, values, seed and stream), `chunk` (the compiled batch shape), `horizon`,
    `model` (:func:`_tree_digest`: structure and leaves), `functions` (the qualified names
    of `one_run`, the metrics and `measure`) and `versions` (fscbf, jax, jaxlib, x64);
    `"fingerprint"` is the digest of them all. Code changes within one fscbf version are
    not seen: clear the checkpoint folder after editing a model's code."""
    import jaxlib

    from .. import __version__

    v = np.ascontiguousarray(table.values, dtype=float)
    t = hashlib.sha256(repr((table.names, v.shape, table.seed, table.stream)).encode())
    t.update(v.tobytes())
    funcs = [_qualname(one_run), _qualname(measure)]
    funcs += [f"{k}={_qualname(f)}" for k, f in sorted((metrics or {}).items())]
    parts = {
        "table": t.hexdigest(),
        "chunk": str(int(chunk)),
        "horizon": repr(None if horizon is None else float(horizon)),
        "model": _tree_digest(model),
        "functions": ",".join(funcs),
        "versions": f"fscbf {__version__}, jax {jax.__version__}, jaxlib {jaxlib.__version__},"
        f" x64 {bool(jax.config.jax_enable_x64)}",
    }
    parts["fingerprint"] = hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()
    return parts


# ------------------------------------------------------------------ checkpoint folder

_MANIFEST = "sweep.json"


def _chunk_path(folder: Path, index: int) -> Path:
    return folder / f"chunk-{index:05d}.npz"


def _atomic_write(path: Path, write: Callable[[Any], None]) -> None:
    """`write(file)` into a temporary file beside `path`, flushed to disk, then renamed onto
    it: a reader (a resumed run) sees the whole file or none."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=path.suffix)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _open_folder(
    folder: Path, parts: dict[str, str], n_chunks: int, resume: bool
) -> dict[int, tuple[Any, ...]]:
    """Prepare `folder` for a sweep with fingerprint `parts`; with `resume`, the finished
    chunks `{index: result}` found there. A folder of another sweep is a `ValueError`
    (with `resume`) or cleared (without)."""
    folder.mkdir(parents=True, exist_ok=True)
    manifest = folder / _MANIFEST
    old: dict[str, str] | None = None
    if manifest.exists():
        try:
            old = json.loads(manifest.read_text())["parts"]
        except (OSError, ValueError, KeyError, TypeError):
            old = None
    if resume and old is not None and old.get("fingerprint") != parts["fingerprint"]:
        differ = sorted(k for k in parts if k != "fingerprint" and old.get(k) != parts[k])
        raise ValueError(
            f"`checkpoint_dir` {str(folder)!r} holds the chunks of another sweep (it differs"
            f" in: {', '.join(differ) or 'fingerprint'}); remove the folder or run without"
            " `resume` to start afresh."
        )
    if not resume or old is None:
        for f in folder.glob("chunk-*.npz"):
            f.unlink()
        body = json.dumps({"parts": parts, "chunks": n_chunks}, indent=2).encode()
        _atomic_write(manifest, lambda f: f.write(body))
        return {}
    done = {}
    for i in range(n_chunks):
        path = _chunk_path(folder, i)
        if not path.exists():
            continue
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["fingerprint"]) != parts["fingerprint"]:
                    raise ValueError(
                        f"checkpoint chunk {str(path)!r} has another fingerprint than"
                        f" {str(manifest)!r}; remove the folder to start afresh."
                    )
                mets = {k[2:]: z[k] for k in z.files if k.startswith("m.")}
                done[i] = (z["T"], z["end"], z["steps_run"], mets)
        except (OSError, KeyError, EOFError) as err:  # unreadable: run it again
            warnings.warn(
                f"sweep: checkpoint chunk {str(path)!r} is unreadable ({err}); running it again",
                RuntimeWarning,
                stacklevel=3,
            )
    return done


def _save_chunk(folder: Path, index: int, fp: str, lo: int, out: tuple[Any, ...]) -> None:
    T, end, k, mets = out
    arrays = {"fingerprint": np.str_(fp), "lo": np.int64(lo), "T": T, "end": end}
    arrays.update(steps_run=k, **{f"m.{name}": v for name, v in mets.items()})
    _atomic_write(_chunk_path(folder, index), lambda f: np.savez(f, **arrays))


# ------------------------------------------------------------------ backends


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ImportError(
            "backend='ray' needs Ray, an optional dependency: pip install 'fscbf[ray]'"
        ) from None
    return ray


def check_backend(backend: str, address: str | None = None) -> None:
    """A `ValueError` naming `backend` or `address` unless they name a usable backend (an
    `ImportError` naming the extra `fscbf[ray]` if Ray is missing); nothing is started."""
    if backend not in BACKENDS:
        raise ValueError(f"`backend` must be one of {', '.join(BACKENDS)}; got {backend!r}.")
    if address is not None and backend != "ray":
        raise ValueError(f"`address` is for backend='ray' only; got backend={backend!r}.")
    if backend == "ray":
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            _import_ray()


#: the JAX settings a Ray worker takes from the driver before it unpickles the model
#: (unpickling makes the arrays, in float32 unless x64 is on); the cache's directory and
#: cap are not among them: they belong to the worker's node (:func:`_worker_cache`)
_SHIPPED_CONFIG = (
    "jax_enable_x64",
    "jax_default_matmul_precision",
    "jax_persistent_cache_min_compile_time_secs",
    "jax_persistent_cache_min_entry_size_bytes",
)


def _driver_config() -> dict[str, Any]:
    """The settings a Ray task takes to its worker: :data:`_SHIPPED_CONFIG`'s values and
    `cache`, whether the driver keeps a persistent compilation cache."""
    config = {name: getattr(jax.config, name) for name in _SHIPPED_CONFIG}
    return {**config, "cache": bool(jax.config.jax_compilation_cache_dir)}


def _worker_cache(cache: bool) -> None:
    """Where the driver keeps a compilation cache, the worker keeps one in its own node's
    directory: the `JAX_COMPILATION_CACHE_DIR` of its environment, else fscbf's
    :func:`fscbf._cache.cache_dir` resolved there (`$FSCBF_CACHE_DIR`, `$XDG_CACHE_HOME`,
    the worker's home), capped at its `$FSCBF_CACHE_MAX_SIZE`; never the driver's path,
    which another node may not have. `FSCBF_NO_CACHE` on the node turns it off there; a
    bad `FSCBF_CACHE_MAX_SIZE` there is the task's `ValueError` (raised in the driver)."""
    if cache:
        _cache.enable()  # a JAX_COMPILATION_CACHE_DIR of the node's is kept as it is


def _ray_task(
    config: dict[str, Any], payload: bytes, block: np.ndarray, size: int
) -> tuple[Any, ...]:
    """One chunk in a Ray worker: the driver's JAX settings and the node's own cache, then
    the job, then :func:`_run_block`."""
    from ray import cloudpickle

    config = dict(config)
    _worker_cache(config.pop("cache", False))
    for name, value in config.items():
        if getattr(jax.config, name) != value:
            jax.config.update(name, value)
    one_run, model, names, horizon, metrics, measure = cloudpickle.loads(payload)
    return _run_block(one_run, model, names, block, size, horizon, metrics, measure)


@dataclasses.dataclass(frozen=True)
class ChunkError:
    """Why a chunk failed (:attr:`SweepResult.errors`): its first failure's `type`
    (qualified name), `message` and `traceback` (the formatted text), after `attempts`
    runs."""

    type: str
    message: str
    traceback: str
    attempts: int = 2

    @classmethod
    def of(cls, err: BaseException, attempts: int = 2) -> ChunkError:
        t = type(err)
        return cls(
            f"{t.__module__}.{t.__qualname__}",
            str(err),
            "".join(traceback.format_exception(err)),
            attempts,
        )

    def __str__(self) -> str:
        return f"{self.type}: {self.message}"


class _RunFailure(Exception):
    """A chunk's compiled program failed while it ran (its :class:`ChunkError` the one
    argument: it travels from a Ray worker as text)."""


def _failure(err: BaseException) -> ChunkError:
    """The :class:`ChunkError` of a transient failure (a Ray task's: of its cause)."""
    cause = getattr(err, "cause", err)  # a Ray task's error carries the worker's
    if isinstance(cause, _RunFailure) and cause.args and isinstance(cause.args[0], ChunkError):
        return cause.args[0]
    return ChunkError.of(err)


def _transient(err: BaseException) -> bool:
    """Whether a chunk's failure is the machine's (worth one more run): its compiled program
    failed while running (an XLA runtime error, a host callback that raised), or Ray
    failed (a worker or node that died, an object lost). Never an error raised while
    tracing or compiling: the program's own (a Ray task's error is judged by its cause)."""
    if isinstance(err, _RunFailure | jax.errors.JaxRuntimeError):
        return True
    ray_exceptions = sys.modules.get("ray.exceptions")
    if ray_exceptions is None or not isinstance(err, ray_exceptions.RayError):
        return False
    if isinstance(err, ray_exceptions.RayTaskError):  # the worker's own error decides
        cause = getattr(err, "cause", None)
        return cause is not None and cause is not err and _transient(cause)
    return True


Done = Callable[[int, "tuple[Any, ...] | ChunkError"], None]


def _attempts(run: Callable[[], tuple[Any, ...]]) -> tuple[Any, ...] | ChunkError:
    """`run()`, once more if it fails transiently; the first failure if both do. A failure
    that is not :func:`_transient` is raised as it is."""
    try:
        return run()
    except Exception as err:
        if not _transient(err):
            raise
        first = _failure(err)  # the text now: the frames are not kept alive
    try:
        return run()
    except Exception as err:
        if not _transient(err):
            raise
        return first


def _local(job: tuple[Any, ...], blocks: dict[int, np.ndarray], size: int, done: Done) -> None:
    one_run, model, names, horizon, metrics, measure = job
    for i, block in blocks.items():
        checkpoint(model)  # a Ctrl-C under the CLI stops here, with no chunk in flight
        done(
            i,
            _attempts(
                lambda b=block: _run_block(
                    one_run, model, names, b, size, horizon, metrics, measure
                )
            ),
        )


def _ray(
    job: tuple[Any, ...],
    blocks: dict[int, np.ndarray],
    size: int,
    done: Done,
    address: str | None,
) -> None:
    ray = _import_ray()
    from ray import cloudpickle

    if not ray.is_initialized():
        with warnings.catch_warnings():
            # Ray starts its processes by fork + exec: nothing of JAX's runs in the child
            warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
            ray.init(address=address, log_to_driver=False)
    config = _driver_config()
    payload = ray.put(cloudpickle.dumps(job))
    # our own retry (once), not Ray's: a chunk that kills its worker twice is recorded
    task = ray.remote(num_cpus=1, max_retries=0)(_ray_task)
    refs: dict[Any, tuple[int, ChunkError | None]] = {
        task.remote(config, payload, b, size): (i, None) for i, b in blocks.items()
    }
    try:
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1, timeout=0.25)
            checkpoint()  # only waiting here, nothing of ours runs in XLA
            for ref in ready:
                i, first = refs.pop(ref)
                try:
                    out: tuple[Any, ...] | ChunkError = ray.get(ref)
                except Exception as err:
                    if not _transient(err):
                        raise  # the program's error (Ray's is an instance of its type)
                    if first is None:
                        retry = task.remote(config, payload, blocks[i], size)
                        refs[retry] = (i, _failure(err))
                        continue
                    out = first
                done(i, out)
    finally:
        for ref in refs:  # interrupted: the finished chunks are on disk, drop the rest
            ray.cancel(ref, force=True)


def _failed_rows(template: tuple[Any, ...], rows: int) -> tuple[Any, ...]:
    """The result of `rows` rows of a failed chunk, shaped as a finished chunk's."""

    def fill(a: np.ndarray) -> np.ndarray:
        value = np.nan if a.dtype.kind in "fc" else (False if a.dtype.kind == "b" else -1)
        return np.full((rows, *a.shape[1:]), value, dtype=a.dtype)

    T, end, k, mets = jax.tree_util.tree_map(fill, template)
    return T, np.full_like(end, CHUNK_FAILED), k, mets


def sweep(
    one_run: Callable[[Any, dict[str, Array]], Trajectory],
    model: Any,
    table: ParameterTable,
    *,
    horizon: float | None = None,
    metrics: Mapping[str, Metric] | None = None,
    chunk: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    measure: Measure | None = None,
    backend: str = "local",
    address: str | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
    resume: bool = False,
) -> SweepResult:
    """Run `one_run(model, params)` for every row of `table`, as chunked vmapped batches.

    **Arguments:**

    - `one_run`: a module-level function (it keys the compilation cache) from `model` and a
      row `{name: scalar}` to a :class:`~fscbf.sim.Trajectory`; it is vmapped, so it must
      be traceable (build `x0` and gains from `params` with `jnp` ops).
    - `model`: a pytree passed through to `one_run` (the filter, the scene).
    - `table`: the :class:`ParameterTable`.
    - `horizon`: clip `T` to it (s); default: no clip.
    - `metrics`: `{name: fn(Trajectory) -> array}` (module-level functions), each stacked
      to `(S, ...)`; `min_h` is always added.
    - `measure`: a module-level `measure(model, trajectory) -> {name: array}` for metrics
      that need the model too (e.g. true-geometry collisions against a map); merged into
      `metrics` (a name in `metrics` wins).
    - `chunk`: rows per vmapped call (default: all rows in one call).
    - `progress`: called as `progress(rows_done, rows_total)` after each chunk (loaded ones
      first, on a resume).
    - `backend`: `"local"` (this process, chunk after chunk) or `"ray"` (one Ray task per
      chunk; `model`, `one_run` and the metrics must pickle with cloudpickle).
    - `address`: the Ray cluster (`ray.init(address=...)`; default a local instance, or the
      one this process is already connected to).
    - `checkpoint_dir`: a folder for this sweep's finished chunks (one `.npz` each, written
      as they finish, and `sweep.json` with the :func:`fingerprint`); cleared first unless
      `resume`.
    - `resume`: take the chunks already in `checkpoint_dir` (same fingerprint, else a
      `ValueError`) and run only the missing ones.

    Between chunks, once a chunk's results are on the host, it calls
    :func:`fscbf._interrupt.checkpoint`: under :func:`~fscbf._interrupt.defer_sigint` (as in
    the CLI) a Ctrl-C stops the sweep there with :class:`~fscbf._interrupt.Interrupted`, so a
    smaller `chunk` stops sooner; the chunks finished by then stay in `checkpoint_dir`.

    **Returns:** a :class:`SweepResult`, assembled only when every chunk has run (or failed
    twice: see the module's notes; if every chunk failed, the last error is raised).
    """
    if not isinstance(table, ParameterTable):
        raise TypeError(f"`table` must be a ParameterTable; got {type(table).__name__}.")
    n = len(table)
    if n < 1:
        raise ValueError("`table` has no rows: a sweep needs at least one parameter row.")
    size = n if chunk is None else chunk
    if not isinstance(size, int | np.integer) or isinstance(size, bool) or size < 1:
        raise ValueError(f"`chunk` must be an int >= 1; got {chunk!r}.")
    size = int(min(size, n))  # no padding beyond the table (as with chunk=None)
    if horizon is not None and not (math.isfinite(horizon) and horizon > 0):
        raise ValueError(f"`horizon` must be a positive finite number of seconds; got {horizon}.")
    check_backend(backend, address)
    if resume and checkpoint_dir is None:
        raise ValueError("`resume` needs a `checkpoint_dir` to resume from.")
    all_metrics = (("min_h", min_barrier), *sorted((metrics or {}).items()))
    hz = None if horizon is None else float(horizon)
    spans = list(_chunks(n, size))
    results: dict[int, tuple[Any, ...]] = {}
    folder = None if checkpoint_dir is None else Path(checkpoint_dir)
    if folder is not None:
        parts = fingerprint(
            one_run,
            model,
            table,
            chunk=size,
            horizon=horizon,
            metrics=metrics,
            measure=measure,
        )
        results = _open_folder(folder, parts, len(spans), resume)
    loaded = len(results)
    rows_done = [sum(spans[i][1] - spans[i][0] for i in results)]
    if progress is not None and results:
        progress(rows_done[0], n)
    errors: dict[int, ChunkError] = {}

    def done(i: int, out: tuple[Any, ...] | ChunkError) -> None:
        lo, hi = spans[i]
        if isinstance(out, ChunkError):
            errors[i] = out
            warnings.warn(
                f"sweep: the chunk of rows {lo}..{hi - 1} failed twice (first: {out}); its"
                " rows are recorded as CHUNK_FAILED (SweepResult.errors has the traceback)",
                RuntimeWarning,
                stacklevel=4,
            )
        else:
            results[i] = out
            if folder is not None:
                _save_chunk(folder, i, parts["fingerprint"], lo, out)
        rows_done[0] += hi - lo
        if progress is not None:
            progress(rows_done[0], n)

    blocks = {i: table.values[lo:hi] for i, (lo, hi) in enumerate(spans) if i not in results}
    job = (one_run, model, table.names, hz, all_metrics, measure)
    start = time.perf_counter()
    if backend == "ray" and blocks:
        _ray(job, blocks, size, done, address)
    else:
        _local(job, blocks, size, done)
    checkpoint()
    if not results:
        last = errors[max(errors)]
        raise RuntimeError(
            f"sweep: every chunk failed; the last chunk's first failure: {last}\n{last.traceback}"
        )
    template = next(iter(results.values()))
    parts_in_order = [
        results[i] if i in results else _failed_rows(template, hi - lo)
        for i, (lo, hi) in enumerate(spans)
    ]
    T, end, k, mets = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *parts_in_order)
    return SweepResult(
        table,
        T,
        end,
        k,
        mets,
        time.perf_counter() - start,
        loaded=loaded,
        errors={spans[i][0]: e for i, e in sorted(errors.items())},
    )
