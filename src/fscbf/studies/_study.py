"""What every case study shares: the :class:`Study` protocol, the typed result sets'
base :class:`Result`, and the few pieces two studies would otherwise write twice (the
exact area of recorded polytopes, JSON-ready numbers, the FS-CBF-QP's settings in a
result, the volume-over-time series).

A study module (:mod:`~fscbf.studies.crowd`, :mod:`~fscbf.studies.hospital`,
:mod:`~fscbf.studies.three_circles`, :mod:`~fscbf.studies.dubins`) is a :class:`Study`:
``build(scenario) -> model`` makes the library objects of a typed scenario,
``batch(model, filter, ...)`` the pytree one run needs (one compilation serves every
filter of the same structure), ``one_run(batch, params) -> Trajectory`` one rollout with a
sweep row's parameters, and ``measure(batch, trajectory)`` its metrics by true geometry;
:func:`fscbf.sim.sweep` vmaps ``one_run`` and ``measure`` over a
:class:`~fscbf.sim.ParameterTable`. Its commands (``run``, ``table1``, ...) take the typed
scenario (``Scenario.load(path).replace(**overrides)``) and return a :class:`Result`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, ClassVar, Protocol, Self

import jax
import numpy as np

from .. import schema
from .._interrupt import checkpoint
from ..controllers import CONTROLLERS, FSCBFQP, AbstractFilter
from ..geometry import volume
from ..mpc import FSCBFMPC
from ..polytope import Polytope
from ..sim import Trajectory
from ._results import result_set, write_text
from ._scenario import FSParams

__all__ = [
    "CHUNKS",
    "Result",
    "Study",
    "animate_each",
    "animation_files",
    "cell",
    "count",
    "draw_volumes",
    "exact_areas",
    "fs_settings",
    "json_value",
    "not_in_json",
    "optional",
    "scalars",
    "to_numpy",
]

#: the folder inside `out` that keeps the finished batches of an unfinished result set
CHUNKS = ".chunks"


class Study(Protocol):
    """A case study: a typed scenario in, the library objects and one run's pieces out
    (see the module docstring)."""

    def build(self, sc: Any, /) -> Any: ...

    def batch(self, model: Any, ctrl: AbstractFilter, /, *args: Any, **kwargs: Any) -> Any: ...

    def one_run(self, m: Any, p: Mapping[str, jax.Array], /) -> Trajectory: ...

    def measure(self, m: Any, tr: Trajectory, /) -> dict[str, jax.Array]: ...


# ---------------------------------------------------------------- result sets


def _plain(value: Any) -> Any:
    """`value` as JSON data: dataclasses as tables (their `omit_none` fields left out when
    None), tuples as arrays."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        out = {}
        for f in dataclasses.fields(value):
            v = getattr(value, f.name)
            if (v is None and f.metadata.get("omit_none")) or not f.metadata.get("json", True):
                continue
            out[f.name] = _plain(v)
        return out
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    return value


def optional(default: Any = None) -> Any:
    """A result field that the JSON leaves out when it is None."""
    return dataclasses.field(default=default, metadata={"omit_none": True})


def not_in_json(factory: Callable[[], Any]) -> Any:
    """A result field kept beside the JSON (a table written as CSV, the paper's values for
    the Markdown): :meth:`Result.load` leaves it at `factory()` unless the subclass reads
    it."""
    return dataclasses.field(default_factory=factory, metadata={"json": False}, compare=False)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Result:
    """A study's result set: typed fields, written as `JSON` (and `MARKDOWN` where the set
    has one) into an output folder whole or not at all.

    - :meth:`to_json`: the JSON file's content (NaN is `None`, written as `null`);
    - :meth:`to_markdown`: a table for people (the set's `.md` file where it has one);
    - :meth:`write`: every file of the set (with the figures a study draws) through
      :func:`~fscbf.studies._results.result_set`;
    - :meth:`load`: the result back from a folder (or its JSON file), checked against the
      field types (a :class:`fscbf.schema.SchemaError` naming the key otherwise)."""

    JSON: ClassVar[str]
    MARKDOWN: ClassVar[str | None] = None

    def to_json(self) -> dict[str, Any]:
        return _plain(self)

    def to_markdown(self) -> str:
        """The result's numbers as Markdown: its scalar fields as a table."""
        rows = [(k, v) for k, v in self.to_json().items() if not isinstance(v, dict | list)]
        lines = [f"# {type(self).__name__}", "", "| quantity | value |", "|---|---|"]
        lines += [f"| {k} | {cell(v)} |" for k, v in rows]
        return "\n".join(lines) + "\n"

    def files(self) -> dict[str, str]:
        """The set's text files by name (JSON, Markdown where the set has one, more in
        subclasses)."""
        out = {self.JSON: json.dumps(self.to_json(), indent=2)}
        if self.MARKDOWN is not None:
            out[self.MARKDOWN] = self.to_markdown()
        return out

    def write(self, out: str | os.PathLike, figures: Callable[[Path], None] | None = None) -> Path:
        """Write the set into `out`: `figures(stage)` draws its figures into the staging
        folder first, then the text files; all of them or none (a failure or Ctrl-C before
        the end leaves `out` as it was). Returns `out`."""
        with result_set(out) as stage:
            if figures is not None:
                figures(stage)
            for name, text in self.files().items():
                write_text(stage / name, text)
        return Path(out)

    @classmethod
    def load(cls, path: str | os.PathLike) -> Self:
        """The result written in folder `path` (or the JSON file `path`)."""
        p = Path(path)
        if p.is_dir():
            p = p / cls.JSON
        with open(p) as f:
            return schema.parse(json.load(f), cls, str(p))


def cell(v: Any) -> str:
    """A Markdown table cell: floats to 4 digits, None as `-`."""
    return f"{v:.4g}" if isinstance(v, float) else ("-" if v is None else str(v))


# ---------------------------------------------------------------- shared pieces


@jax.jit
@jax.vmap
def _areas(A: jax.Array, b: jax.Array, mask: jax.Array) -> jax.Array:
    return volume(Polytope(A, b, mask), "exact")


def exact_areas(tr: Trajectory) -> np.ndarray:
    """The exact area of each recorded `U_c` of a trajectory (`record_polytope`): `(T,)`."""
    return np.asarray(_areas(tr.A, tr.b, tr.mask))


def to_numpy(tree: Any) -> Any:
    """Every leaf of `tree` as a numpy array (a trajectory for drawing)."""
    return jax.tree_util.tree_map(np.asarray, tree)


def json_value(v: Any) -> float | None:
    """A float, or `None` (JSON null) for NaN (e.g. no intrusion, no time)."""
    v = float(v)
    return v if math.isfinite(v) else None


def scalars(d: Mapping[str, Any]) -> dict[str, Any]:
    """JSON-ready metrics: bools, ints, floats (NaN as None)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        a = np.asarray(v)
        if a.dtype == bool:
            out[k] = bool(a)
        elif np.issubdtype(a.dtype, np.integer):
            out[k] = int(a)
        else:
            f = float(a)
            out[k] = None if math.isnan(f) else f
    return out


def fs_settings(ctrl: AbstractFilter) -> dict[str, Any]:
    """The FS filters' `method` and `alpha_v` for a result (nothing for other filters)."""
    if isinstance(ctrl, FSCBFQP | FSCBFMPC):
        return {"method": ctrl.method, "alpha_v": float(ctrl.alpha_v)}
    return {}


def draw_volumes(
    path: Path,
    series: list[tuple[str, str, np.ndarray, np.ndarray]],
    fs: FSParams,
    controllers: Iterable[str],
    failures: dict[str, float],
) -> None:
    """The volume-over-time figure of a run (:func:`fscbf.viz.plot_volume_series`), with
    the FS barrier's level `fs.epsilon` when one of `controllers` is an FS-CBF-QP."""
    from .. import viz

    has_fs = any(CONTROLLERS[n] in (FSCBFQP, FSCBFMPC) for n in controllers)
    epsilon = float(fs.epsilon) if has_fs else None
    viz.plot_volume_series(str(path), series, epsilon=epsilon, failures=failures)


def animation_files(prefix: str, names: Iterable[str]) -> dict[str, str]:
    """The animations of a result set by figure key: `{"animation <name>":
    "<prefix>_<name>.gif"}` per filter `name`."""
    return {f"animation {n}": f"{prefix}_{n}.gif" for n in names}


def animate_each(
    stage: Path, files: Mapping[str, str], trajs: Mapping[str, Any], draw: Callable[..., None]
) -> None:
    """`draw(path, name, trajectory)` for each filter's trajectory, into its file of
    `files` (:func:`animation_files`) in `stage`; a Ctrl-C under the CLI stops between
    them."""
    for name, tr in trajs.items():
        checkpoint()
        draw(str(stage / files[f"animation {name}"]), name, tr)


def count(name: str, value: Any, least: int) -> int:
    """`value` as an int >= `least`, or a `ValueError` naming `name`."""
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= least):
        raise ValueError(f"`{name}` must be an int >= {least}; got {value!r}.")
    return value
