r"""One robot safety filter for two hosts: the hospital study and the ROS 2 filter node.

A :class:`SafetyFilterSpec` says, as data, which filter a turtlebot-like robot runs
among walls and humans (paper V-C): the dynamic unicycle `x = (p_x, p_y, psi, v)`,
`u = (a, omega)` in an input box; three barrier families,

- walls: `HOCBF(GroupCircle("hits", robot_radius + wall_margin), wall_alphas)`, one row
  per ray or scan sector (the scene group `"hits"`),
- humans: `HOCBF(GroupCircle("humans", robot_radius + human_radius + human_margin),
  human_alphas)`, one row per tracked human (the scene group `"humans"`),
- the speed limits: `HOCBF(StateBounds(3, min_speed, max_speed), (speed_alpha,),
  name="speed")`,

plus any `extra` families; the filter registered under `controller`
(:data:`fscbf.CONTROLLERS`) with the FS-CBF-QP's settings; and the `on_infeasible`
fallback (:class:`fscbf.sim.Fallback`). :func:`fscbf.studies.hospital.build` and
:class:`fscbf.ros2.CommandFilter` both build their filter from one, so the study and the
node run the same rows, and every row of `U_c` carries the label of the family that
produced it (:meth:`SafetyFilterSpec.row_labels`).
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax.numpy as jnp

from ..barriers import HOCBF, GroupCircle, StateBounds
from ..constraints import feasible_row_labels
from ..controllers import AbstractFilter, controller_class
from ..dynamics import AbstractDynamics, DynamicUnicycle
from ..polytope import Box, RowLabel
from ..sim import POLICIES, Fallback

__all__ = ["FILTER_OPTIONS", "HITS", "HUMANS", "SafetyFilterSpec", "safety_filter"]

#: the scene groups of the walls' and the humans' families
HITS, HUMANS = "hits", "humans"
#: the dynamic unicycle's inputs, as the input box's rows are labelled
INPUT_NAMES = ("a", "omega")
#: the options :func:`safety_filter` passes on to a registered filter that takes them
FILTER_OPTIONS = (
    "method",
    "alpha_v",
    "epsilon",
    "penalty",
    "barrier",
    "env_rate",
    "compute_radius",
    "warm_start",
    # the MPC filters' (fscbf.CBFMPC, fscbf.FSCBFMPC)
    "horizon",
    "dt_mpc",
    "cbf_rows",
    "gamma",
    "iterations",
    "slack_weight",
    "slack_penalty",
    "env_step",
    "nominal",
)


def safety_filter(
    name: str, dynamics: AbstractDynamics, cbfs: Sequence[HOCBF], **options: Any
) -> AbstractFilter:
    """The filter registered as `name` in :data:`fscbf.CONTROLLERS` over `dynamics` and
    `cbfs`, given those of `options` (:data:`FILTER_OPTIONS`) its constructor takes: the
    CBF-QP takes `warm_start` only, the FS-CBF-QP the volume's, the MPC filters also
    their horizon's.

    Raises `ValueError` listing the registered names for an unknown `name`, and
    `TypeError` for an option not in :data:`FILTER_OPTIONS`.
    """
    cls = controller_class(name)
    unknown = sorted(set(options) - set(FILTER_OPTIONS))
    if unknown:
        raise TypeError(
            f"safety_filter(..., {unknown[0]}=...) is not a filter option; "
            f"choose from {list(FILTER_OPTIONS)}."
        )
    takes = inspect.signature(cls).parameters
    return cls(dynamics, tuple(cbfs), **{k: v for k, v in options.items() if k in takes})


@dataclasses.dataclass(frozen=True, kw_only=True)
class SafetyFilterSpec:
    """A robot's safety filter as data (see the module docstring).

    **Arguments** (m, s, rad; the input box's `a` in m/s^2, `omega` in rad/s):

    - `robot_radius`; `input_lo`, `input_hi`: `(a, omega)` bounds;
    - `max_speed`, `min_speed < max_speed` (m/s), `speed_alpha` (1/s): the speed limits;
    - `wall_margin`, `wall_alphas` (two gains: relative degree 2): the walls' family;
    - `human_radius`, `human_margin`, `human_alphas` (two gains): the humans' family;
    - `controller`: a name of :data:`fscbf.CONTROLLERS` (`"cbf-qp"`, `"fs-cbf-qp"`);
    - `method`, `alpha_v`, `epsilon`, `penalty`, `barrier`: the FS-CBF-QP's settings
      (:class:`fscbf.FSCBFQP`; unused by the CBF-QP);
    - `on_infeasible`: the fallback policy (:data:`fscbf.sim.POLICIES` but `"relax"`,
      which is for simulations: a robot brakes or holds);
    - `extra`: more HOCBF families, after the speed limits' rows.
    """

    robot_radius: float
    input_lo: tuple[float, ...]
    input_hi: tuple[float, ...]
    max_speed: float
    min_speed: float
    speed_alpha: float
    wall_margin: float
    wall_alphas: tuple[Any, ...]
    human_radius: float
    human_margin: float
    human_alphas: tuple[Any, ...]
    controller: str = "fs-cbf-qp"
    method: str = "ellipsoid"
    alpha_v: float = 1.0
    epsilon: float = 1e-2
    penalty: float = 1e3
    barrier: str = "linear"
    on_infeasible: str = "brake"
    extra: tuple[HOCBF, ...] = ()

    def __post_init__(self) -> None:
        controller_class(self.controller)  # an unknown name raises, listing the registry
        robot = tuple(p for p in POLICIES if p != "relax")
        if self.on_infeasible not in robot:
            raise ValueError(
                f"`on_infeasible` must be one of {robot}; got {self.on_infeasible!r}"
                + (
                    " (a simulation-only policy of `fscbf.rollout`)."
                    if self.on_infeasible == "relax"
                    else "."
                )
            )
        if len(self.input_lo) != 2 or len(self.input_hi) != 2:
            raise ValueError(
                f"`input_lo`, `input_hi` must be (a, omega) pairs; got {self.input_lo!r}, "
                f"{self.input_hi!r}."
            )
        if not self.min_speed < self.max_speed:
            raise ValueError(
                f"need `min_speed` < `max_speed`; got {self.min_speed!r}, {self.max_speed!r}."
            )
        for k, c in enumerate(self.extra):
            if not isinstance(c, HOCBF):
                raise TypeError(f"`extra[{k}]` must be a fscbf.HOCBF; got {type(c).__name__}.")

    def dynamics(self, dtype: Any = None) -> DynamicUnicycle:
        """The dynamic unicycle in the input box `[input_lo, input_hi]` (rows labelled
        `"a <= max"`, ...; `dtype` of the bounds, default JAX's float)."""
        box = Box(jnp.asarray(self.input_lo, dtype), jnp.asarray(self.input_hi, dtype), INPUT_NAMES)
        return DynamicUnicycle(input_set=box)

    def barriers(self) -> tuple[HOCBF, ...]:
        """The HOCBF families in row order: walls (`"hits"`), humans (`"humans"`), the
        speed limits (`"speed"`), then `extra`."""
        r = self.robot_radius
        return (
            HOCBF(GroupCircle(HITS, r + self.wall_margin), tuple(self.wall_alphas)),
            HOCBF(
                GroupCircle(HUMANS, r + self.human_radius + self.human_margin),
                tuple(self.human_alphas),
            ),
            HOCBF(StateBounds(3, self.min_speed, self.max_speed), (self.speed_alpha,), "speed"),
            *self.extra,
        )

    def filter(
        self,
        dynamics: AbstractDynamics | None = None,
        cbfs: Sequence[HOCBF] | None = None,
        *,
        env_rate: Callable[..., Any] | None = None,
        compute_radius: bool = True,
        warm_start: bool = True,
        traced_gains: bool = False,
        mpc: Mapping[str, Any] | None = None,
    ) -> AbstractFilter:
        """The filter `controller` (:func:`safety_filter`).

        **Arguments:**

        - `dynamics`, `cbfs`: default :meth:`dynamics` and :meth:`barriers`; pass the
          ones already built (a study's `Setup`) to share them.
        - `env_rate`: the scene's `d env / dt` for the FS-CBF-QP (None: the scene's own
          time dependence, constant-velocity humans).
        - `compute_radius`, `warm_start`: as :class:`fscbf.FSCBFQP`'s.
        - `traced_gains`: pass `alpha_v`, `epsilon`, `penalty` as strongly typed float
          arrays (JAX's default float); default the spec's Python floats, which the
          filter stores as weakly typed 0-d arrays. Either way they are pytree leaves (one
          compiled rollout serves every value); :func:`fscbf.compile_step` compiles them
          in as constants (the node).
        - `mpc`: the MPC filters' options (:class:`fscbf.CBFMPC`'s `horizon`, `dt_mpc`,
          `cbf_rows`, `gamma`, `iterations`, `slack_weight`, `slack_penalty`, `env_step`,
          `nominal`); unused by the QP filters.
        """
        gain = (lambda v: jnp.asarray(v, dtype=float)) if traced_gains else (lambda v: v)
        return safety_filter(
            self.controller,
            self.dynamics() if dynamics is None else dynamics,
            self.barriers() if cbfs is None else cbfs,
            method=self.method,
            alpha_v=gain(self.alpha_v),
            epsilon=gain(self.epsilon),
            penalty=gain(self.penalty),
            barrier=self.barrier,
            env_rate=env_rate,
            compute_radius=compute_radius,
            warm_start=warm_start,
            **dict(mpc or {}),
        )

    def row_labels(self, env: Any) -> tuple[RowLabel, ...]:
        """The label of every row of the filter's `U_c` in scene `env` (its groups size
        the walls' and humans' families): :func:`fscbf.constraints.feasible_row_labels`."""
        return feasible_row_labels(self.dynamics(), self.barriers(), env)

    def fallback(self, hold_timeout: float = math.inf) -> Fallback:
        """The `on_infeasible` policy as a :class:`fscbf.sim.Fallback` (`hold_timeout`:
        how long `"hold"` may re-apply a solved command; default for ever)."""
        return Fallback(self.on_infeasible, hold_timeout)
