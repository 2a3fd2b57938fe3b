r"""Where the FS-CBF-QP's volume $V(t, x, \mathrm{env})$ comes from (paper eq. (12)): an
estimator of the registry (:func:`fscbf.estimator`: :class:`EstimatedVolume`), or a given
valid FS-CBF $\mathcal V_c$ (paper Theorem 1: :class:`GivenVolume`), behind one call
:class:`AbstractVolumeSource` that :class:`fscbf.FSCBFQP` differentiates."""

from __future__ import annotations

import abc
from collections.abc import Callable, Mapping
from typing import Any, ClassVar, NamedTuple

import equinox as eqx
import jax.numpy as jnp
from jax import Array

from .barriers import AbstractBarrier, Barrier
from .dynamics import AbstractDynamics
from .geometry import (
    ChebyshevBall,
    GeometryStatus,
    VolumeResult,
    chebyshev_ball,
    estimator,
    volume_result,
)
from .polytope import Polytope

__all__ = ["AbstractVolumeSource", "At", "ChebyshevMargin", "EstimatedVolume", "GivenVolume"]


class At(NamedTuple):
    """Where a volume source is evaluated: the robot, time `t: ()`, state `x: (n,)`, scene."""

    dynamics: AbstractDynamics
    t: Array
    x: Array
    env: Any


class AbstractVolumeSource(eqx.Module):
    r"""Where the FS-CBF-QP's $V(t, x, \mathrm{env})$ comes from: one call
    `source(P, At(dynamics, t, x, env), ball=None) -> VolumeResult`, which the filter
    differentiates in `t`, `x` and `env` (`P = U_c(t, x)` is itself a function of them).

    - `name`: its spelling in results and messages (the estimator's `method`, or
      `"fs_cbf"`);
    - `differentiable`: whether its gradient is informative (the FS row needs one);
    - `takes_ball`: whether it uses `ball`, a warm-start :class:`~fscbf.ChebyshevBall` of
      `P` (the filter's margin LP, when it solves one), in place of its own start;
    - `signed`: whether its row acts at any sign of its value (a valid FS-CBF: then
      `barrier="linear"` only); an estimated volume's row needs `V > 0`;
    - `check(dynamics)`: eager checks against the robot, before anything is traced.

    Implementations: :class:`EstimatedVolume` (an estimator of the registry
    :func:`fscbf.estimator`) and :class:`GivenVolume` (a given $\mathcal V_c$).
    """

    name: eqx.AbstractVar[str]
    differentiable: eqx.AbstractVar[bool]
    takes_ball: eqx.AbstractVar[bool]
    signed: eqx.AbstractVar[bool]

    @abc.abstractmethod
    def check(self, dynamics: AbstractDynamics) -> None:
        """Raise `ValueError` where the source cannot serve `dynamics`."""

    @abc.abstractmethod
    def __call__(self, P: Polytope, at: At, ball: ChebyshevBall | None = None) -> VolumeResult:
        """`V` and its int32 :class:`~fscbf.GeometryStatus` at `at = (dynamics, t, x: (n,),
        env)`, where `P = U_c(t, x)` has `A: (N, m)`."""


class EstimatedVolume(AbstractVolumeSource):
    r"""$V = \mathrm{vol}\,U_c$ by the registry's estimator `method` (see
    :func:`fscbf.volume`), with its keyword `options` (kept static: hashable values). An
    estimator that `takes_ball` (the ellipsoid) starts from a given ball in place of its
    phase I."""

    method: str = eqx.field(static=True)
    options: tuple[tuple[str, Any], ...] = eqx.field(static=True)
    differentiable: bool = eqx.field(static=True)
    takes_ball: bool = eqx.field(static=True)
    signed: ClassVar[bool] = False

    def __init__(self, method: str = "ellipsoid", options: Mapping[str, Any] | None = None):
        est = estimator(method)  # an unknown name raises, listing the estimators
        self.method = method
        self.options = tuple(sorted((options or {}).items()))
        self.differentiable, self.takes_ball = est.differentiable, est.takes_ball

    @property
    def name(self) -> str:
        return self.method

    def check(self, dynamics: AbstractDynamics) -> None:
        estimator(self.method).check(dict(self.options), m=dynamics.m)

    def __call__(self, P: Polytope, at: At, ball: ChebyshevBall | None = None) -> VolumeResult:
        if ball is not None and self.takes_ball:  # unjitted: inlined in the caller's trace
            return estimator(self.method)(P.padded(1), ball=ball, **dict(self.options))
        return volume_result(P, self.method, **dict(self.options))


class GivenVolume(AbstractVolumeSource):
    r"""A given valid FS-CBF $\mathcal V_c(t, x, \mathrm{env})$ in place of an estimated
    volume (paper Theorem 1): a one-member :class:`~fscbf.barriers.AbstractBarrier` (e.g.
    a :class:`~fscbf.reachability.TableBarrier`) or a callable `V_c(t, x, env) -> ()`.
    Its status is `OK` where $\mathcal V_c$ is finite, else `BAD_INPUT`; it ignores `P`
    and `ball`."""

    barrier: AbstractBarrier
    name: ClassVar[str] = "fs_cbf"
    differentiable: ClassVar[bool] = True
    takes_ball: ClassVar[bool] = False
    signed: ClassVar[bool] = True

    def __init__(self, barrier: AbstractBarrier | Callable[[Array, Array, Any], Array]):
        if not isinstance(barrier, AbstractBarrier):
            if not callable(barrier):
                raise TypeError(
                    "`fs_cbf` must be a barrier or a callable V_c(t, x, env) -> (); "
                    f"got {type(barrier).__name__}."
                )
            barrier = Barrier(barrier)
        self.barrier = barrier

    def check(self, dynamics: AbstractDynamics) -> None:
        try:  # a family whose members come from the scene is checked at its first step
            size = self.barrier.size(None)
        except (TypeError, KeyError, AttributeError, IndexError):
            size = 1
        if size != 1:
            raise ValueError(
                f"`fs_cbf` must be one barrier (one member); {type(self.barrier).__name__} "
                f"has {size}."
            )

    def __call__(self, P: Polytope, at: At, ball: ChebyshevBall | None = None) -> VolumeResult:
        vals = self.barrier.values(*at)
        if vals.shape != (1,):
            raise ValueError(
                f"`fs_cbf` must be one barrier (one member); "
                f"{type(self.barrier).__name__} has {vals.shape[0]}."
            )
        Vc = vals[0]
        status = jnp.where(jnp.isfinite(Vc), GeometryStatus.OK, GeometryStatus.BAD_INPUT)
        return VolumeResult(Vc, status.astype(jnp.int32))


class ChebyshevMargin(AbstractVolumeSource):
    r"""The signed Chebyshev radius of $U_c$ (:func:`fscbf.chebyshev_ball`) in place of a
    volume: the largest ball's radius where $U_c$ is nonempty and, where it is empty,
    minus how far its rows conflict (in units of `u`), so a row on it acts at any sign
    (the FS-CBF-MPC's `method="margin"`). Its status is `OK` where the LP found a finite
    radius of either sign (its own `OK` or `EMPTY`), else the LP's status (`UNBOUNDED`,
    `NOT_CONVERGED`, `BAD_INPUT`)."""

    name: ClassVar[str] = "margin"
    differentiable: ClassVar[bool] = True
    takes_ball: ClassVar[bool] = False
    signed: ClassVar[bool] = True

    def check(self, dynamics: AbstractDynamics) -> None:
        pass

    def __call__(self, P: Polytope, at: At, ball: ChebyshevBall | None = None) -> VolumeResult:
        b = chebyshev_ball(P)
        signed = (b.status == GeometryStatus.OK) | (b.status == GeometryStatus.EMPTY)
        ok = signed & jnp.isfinite(b.radius)
        status = jnp.where(
            ok, GeometryStatus.OK, jnp.where(signed, GeometryStatus.BAD_INPUT, b.status)
        )
        return VolumeResult(b.radius, status.astype(jnp.int32))
