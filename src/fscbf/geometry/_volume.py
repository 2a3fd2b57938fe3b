"""`volume(P, method)`: one entry point for the five estimators, and their registry.

Each estimator is an :class:`Estimator` that knows its name, whether its gradient is
informative, the control dimensions it supports, the options it accepts and whether it
takes a warm-start Chebyshev ball;
:func:`estimator` looks one up by name. :func:`volume_result` checks the method and
its options there, before anything is traced or computed.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import types
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import equinox as eqx
from jax import Array

from ..polytope import Polytope
from ._chebyshev import ChebyshevBall, chebyshev_volume
from ._ellipsoid import ellipsoid_volume
from ._exact import DIMS as EXACT_DIMS
from ._exact import exact_volume
from ._monte_carlo import monte_carlo_volume
from ._smooth import smooth_volume


class VolumeResult(eqx.Module):
    """`volume: ()` and `status: ()` int32 :class:`GeometryStatus` (`stderr: ()` for
    Monte Carlo, else 0)."""

    volume: Array
    status: Array
    stderr: Array | float = 0.0


@dataclasses.dataclass(frozen=True)
class Estimator:
    """A volume estimator and its properties (static: plain Python values).

    - `name`: its `method` string for :func:`volume`;
    - `differentiable`: whether its gradient in `A` and `b` is informative (Monte Carlo's
      is zero almost everywhere, so it is not);
    - `dims`: the control dimensions `m` it supports, `None` for any;
    - `options`: the keyword options it accepts;
    - `required`: those of `options` that must be given, and not as `None`;
    - `takes_ball`: whether it also accepts `ball=`, a :class:`~fscbf.ChebyshevBall` of
      `P`, as its start in place of its own phase I (the ellipsoid; the FS-CBF-QP passes
      the ball of its margin LP). Not one of `options`: :func:`volume` refuses it;
    - `fn`: `fn(P, **options) -> VolumeResult` (and `ball=` where `takes_ball`),
      unchecked (use the estimator itself, `estimator(P, **options)`, or
      :func:`volume_result`).
    """

    name: str
    differentiable: bool
    dims: tuple[int, ...] | None
    options: frozenset[str]
    required: tuple[str, ...]
    takes_ball: bool
    fn: Callable[..., VolumeResult] = dataclasses.field(repr=False, compare=False)

    def supports(self, m: int) -> bool:
        """Whether the estimator works in `m` control dimensions."""
        return self.dims is None or m in self.dims

    def check(self, options: Iterable[str] | Mapping[str, Any] = (), m: int | None = None) -> None:
        """Raise `ValueError` for an unknown option name, a missing (or `None`) required
        option, or an unsupported dimension `m`. `options` are names, or a mapping of
        name -> value (then a required option given as `None` counts as missing)."""
        given = dict(options) if isinstance(options, Mapping) else dict.fromkeys(options, True)
        call = f'volume(..., method="{self.name}")'
        for k in given:
            if k not in self.options:
                accepts = ", ".join(f"`{o}`" for o in sorted(self.options)) or "no options"
                raise ValueError(f"{call} got an unknown option `{k}`; it accepts {accepts}.")
        for k in self.required:
            if given.get(k) is None:
                hint = " (a jax.random key: `key=jax.random.key(seed)`)" if k == "key" else ""
                raise ValueError(f"{call} needs `{k}`{hint}.")
        if m is not None and not self.supports(m):
            assert self.dims is not None
            ms = ", ".join(map(str, self.dims[:-1])) + f" or {self.dims[-1]}"
            others = [e.name for e in ESTIMATORS.values() if e.supports(m)]
            use = ", ".join(f'"{o}"' for o in others[:-1]) + f' or "{others[-1]}"'
            raise ValueError(
                f"{call} supports m = {ms} controls; got m = {m}. Use method={use} for m = {m}."
            )

    def __call__(
        self, P: Polytope, *, ball: ChebyshevBall | None = None, **options: Any
    ) -> VolumeResult:
        """The checked estimate of `P`'s volume (unjitted; :func:`volume_result` jits).

        `ball`: a warm start for an estimator that `takes_ball` (`TypeError` for others).
        """
        self.check(options, P.A.shape[1])
        if ball is None:
            return self.fn(P, **options)
        if not self.takes_ball:
            raise TypeError(f'volume(..., method="{self.name}") takes no warm-start `ball`.')
        return self.fn(P, ball=ball, **options)


def _register(
    name: str,
    raw: Callable[..., tuple[Array, ...]],
    *,
    differentiable: bool = True,
    dims: tuple[int, ...] | None = None,
    required: tuple[str, ...] = (),
) -> Estimator:
    """An :class:`Estimator` around `raw(P, **options)`, which returns `(volume, status)`
    or, with a standard error, `(volume, stderr, status)`; its options are `raw`'s
    keyword parameters but `ball`, whose presence says that it `takes_ball`."""
    params = frozenset(inspect.signature(raw).parameters)
    options = params - {"P", "ball"}

    @functools.wraps(raw)
    def fn(P: Polytope, **opts: Any) -> VolumeResult:
        out = raw(P, **opts)
        if len(out) == 3:
            v, se, st = out
            return VolumeResult(v, st, se)
        return VolumeResult(*out)

    return Estimator(name, differentiable, dims, options, required, "ball" in params, fn)


#: the estimators by name (read-only), in the order of :data:`METHODS`
ESTIMATORS: Mapping[str, Estimator] = types.MappingProxyType(
    {
        e.name: e
        for e in (
            _register("exact", exact_volume, dims=EXACT_DIMS),
            _register("monte_carlo", monte_carlo_volume, differentiable=False, required=("key",)),
            _register("chebyshev", chebyshev_volume),
            _register("ellipsoid", ellipsoid_volume),
            _register("smooth", smooth_volume),
        )
    }
)
METHODS = tuple(ESTIMATORS)


def estimator(name: str) -> Estimator:
    """The :class:`Estimator` called `name` (one of :data:`METHODS`).

    Raises `ValueError`, listing the valid names, for an unknown one. Use it to validate
    a `method` early and to read its properties, e.g.
    `estimator("monte_carlo").differentiable` is `False`.
    """
    if not isinstance(name, str) or name not in ESTIMATORS:
        raise ValueError(f"`method` must be one of {METHODS}; got {name!r}.")
    return ESTIMATORS[name]


@eqx.filter_jit
def _volume_result(P: Polytope, method: str, **options: Any) -> VolumeResult:
    return ESTIMATORS[method].fn(P, **options)


def volume_result(P: Polytope, method: str = "exact", **options: Any) -> VolumeResult:
    """The volume of `P` with its status; see :func:`volume`. Jit-compiled (once per
    shape, method and static option)."""
    if not isinstance(P, Polytope):
        raise TypeError(f"`P` must be a fscbf.Polytope; got {type(P).__name__}.")
    estimator(method).check(options, P.A.shape[1])
    # no rows: the whole space (unbounded), not a crash
    return _volume_result(P.padded(1), method, **options)


def volume(P: Polytope, method: str = "exact", **options: Any) -> Array:
    """The volume of the feasible polytope `P = {u | A u <= b}` (paper section IV-C/D).

    **Arguments:**

    - `P`: a :class:`~fscbf.Polytope`, `A: (N, m)`, `b: (N,)`, `mask: (N,)`.
    - `method` (see :func:`estimator` for each one's properties):
        - `"exact"` (m = 1, 2, 3): the Lebesgue measure, analytic gradient;
        - `"monte_carlo"`: eq. (14), options `key` (required), `samples`, `box`;
        - `"chebyshev"`: volume of the Chebyshev ball, eq. (15);
        - `"ellipsoid"`: volume of the maximum-volume inscribed ellipsoid, eq. (16);
        - `"smooth"`: Theorem 2's `V_s`, options `sharpness`, `resolution`, `box`, `step`.

    **Returns:** a scalar: 0 for an empty polytope, `inf` for an unbounded one, NaN for
    NaN/inf in a live row; :func:`volume_result` also gives the status. Every method is
    jit/vmap-compatible and differentiable in `P.A` and `P.b` (Monte Carlo's gradient
    is zero: use `"smooth"`). An unknown method, an unknown option or a missing required
    one raises `ValueError` before anything is computed.

    Ordering on bounded polytopes: chebyshev <= ellipsoid <= exact <= bounding box, and
    smooth <= exact.
    """
    return volume_result(P, method, **options).volume
