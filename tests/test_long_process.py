"""A long process: building and rolling out many filters of different gains compiles a
bounded number of XLA programs (the gains are pytree leaves, whether given as Python
numbers or as arrays; no cache keyed on a rebuilt object, no closure jitted per filter),
so the process's memory maps stop growing (each compiled program holds some: before, 40
CBF-QPs that differed in `alpha_1` added ~370 each and recompiled every rollout).

Programs are counted by JAX's monitoring events: every program lowered to MLIR (whether
it is then compiled or loaded from the persistent cache) and every backend compilation.
`benchmarks/bench_long_process.py` prints RSS and maps for 500 filters."""

from __future__ import annotations

import collections
import contextlib
import gc
from collections.abc import Iterator

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fscbf import CBFQP, FSCBFQP, HOCBF, Box, Env, Group, StepStatus, rollout
from fscbf.barriers import Circle, GroupCircle
from fscbf.dynamics import DoubleIntegrator2D, SingleIntegrator2D
from fscbf.nominal import GoToGoal

#: JAX's events for a program lowered (compiled or loaded) and for one compiled
LOWERED = "/jax/core/compile/jaxpr_to_mlir_module_duration"
COMPILED = "/jax/core/compile/backend_compile_duration"


@contextlib.contextmanager
def programs() -> Iterator[collections.Counter]:
    """Count the programs lowered (`LOWERED`) and compiled (`COMPILED`) inside."""
    counts: collections.Counter = collections.Counter()

    def listen(event: str, duration: float, **kwargs: object) -> None:
        if event in (LOWERED, COMPILED):
            counts[event] += 1

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        yield counts
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


def _maps() -> int | None:
    """Lines of /proc/self/maps (None where there is no /proc)."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return None


DYN = SingleIntegrator2D(input_set=Box(-jnp.ones(2), jnp.ones(2)))
CENTERS = jnp.array([[2.0, 0.1], [3.0, -0.3]])
GOAL = jnp.array([5.0, 0.0])


def _filter(kind: str, i: int) -> tuple[object, object, float]:
    """The `i`-th filter of `kind` with gains of its own (`alpha_1`, `alpha_V`, `epsilon`,
    the nominal gain, `dt`): Python floats for even `i`, arrays for odd `i`. Returns
    `(filter, nominal, dt)`."""
    a = 1.0 + 0.013 * i
    gain = a if i % 2 == 0 else jnp.asarray(a)
    cbfs = (HOCBF(Circle(CENTERS, 0.4), gain),)
    if kind == "cbf-qp":
        ctrl = CBFQP(DYN, cbfs)
    else:
        eps = 0.01 + 1e-4 * i
        ctrl = FSCBFQP(DYN, cbfs, alpha_v=gain, epsilon=eps if i % 2 == 0 else jnp.asarray(eps))
    nominal = GoToGoal(GOAL, 1.0 + 0.001 * i)
    return ctrl, nominal, 0.05 + 1e-5 * i


def _roll(kind: str, i: int) -> None:
    ctrl, nominal, dt = _filter(kind, i)
    tr = rollout(ctrl, nominal, jnp.zeros(2), dt=dt, steps=5)
    assert np.all(np.asarray(tr.status) == StepStatus.SOLVED)


@pytest.mark.parametrize(
    "n", [pytest.param(20, marks=pytest.mark.slow), pytest.param(500, marks=pytest.mark.slow)]
)  # ~14 s cold each: both in `make test-all`
def test_many_filters_of_different_gains_compile_a_bounded_number_of_programs(n):
    """After one CBF-QP and one FS-CBF-QP of each kind of gain (Python floats, arrays),
    `n` more of each, every gain new, compile nothing, and the memory maps stay put."""
    one = jnp.ones(1)
    with programs() as seen:
        jax.jit(lambda x: x + 1)(one)  # a fresh program: the counter sees it
    assert seen[LOWERED] == 1
    for kind in ("cbf-qp", "fs-cbf-qp"):  # (compiled here, or by the test before)
        _roll(kind, 0)
        _roll(kind, 1)
    gc.collect()
    before = _maps()
    with programs() as later:
        for i in range(2, n + 2):
            _roll("cbf-qp", i)
            _roll("fs-cbf-qp", i)
    assert later[LOWERED] == 0 and later[COMPILED] == 0, dict(later)
    gc.collect()
    if before is not None:
        # a filter that compiled its own rollout added some 370 maps; allocator noise only
        assert _maps() - before < 100, (before, _maps())


def test_second_order_barriers_and_a_crowd_share_their_programs_too():
    """HOCBFs of degree 2 with both gains Python floats, a `GroupCircle` radius and the
    humans' positions new for every filter: one set of programs for all of them."""
    dyn = DoubleIntegrator2D()

    def roll(i: int) -> None:
        a = 1.0 + 0.1 * i
        humans = Group(jnp.array([[2.0, 0.5 + 0.01 * i], [3.0, -0.4]]), jnp.zeros((2, 2)))
        cbfs = (
            HOCBF(Circle(CENTERS, 0.3), (a, 2.0 * a)),
            HOCBF(GroupCircle("humans", 0.3 + 0.001 * i), (a, 3.0)),
        )
        tr = rollout(CBFQP(dyn, cbfs), GoToGoal(GOAL), jnp.zeros(4), dt=0.05, steps=5,
                     env=Env(0.0, humans=humans))  # fmt: skip
        assert np.all(np.asarray(tr.status) == StepStatus.SOLVED)

    roll(0)
    with programs() as later:
        for i in range(1, 21):
            roll(i)
    assert later[LOWERED] == 0 and later[COMPILED] == 0, dict(later)
