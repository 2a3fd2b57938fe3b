"""The compiled step (`fscbf.compile_step`) against the filter's own step, and its
argument checks."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import cast_floats

import fscbf
from fscbf.studies import crowd

SCENE = crowd.build()

_COMPILES: list[str] = []
jax.monitoring.register_event_duration_secs_listener(
    lambda name, _d, **_kw: (
        _COMPILES.append(name) if name == "/jax/core/compile/backend_compile_duration" else None
    )
)


def compiles() -> int:
    """XLA compilations so far in this process (jit's dispatch cache may hold a second
    entry for numpy leaves, which reuses the compiled program)."""
    return len(_COMPILES)


def _state(k: int = 0):
    t = jnp.asarray(0.1 * k)
    x = SCENE.x0 + jnp.asarray([0.05 * k, 0.02 * k, 0.0, 0.0])
    return t, x, SCENE.env, SCENE.nominal(t, x, SCENE.env)


@pytest.mark.parametrize(
    "name",
    # the FS-CBF-QP's compiled step is also checked step by step in test_warm_start
    ["cbf-qp", pytest.param("fs-cbf-qp", marks=pytest.mark.slow)],
)
def test_compiled_step_equals_the_filter_step(name: str) -> None:
    """Three chained steps: the same result and state leaf by leaf as `filter.step`
    (jit-compiled), and no compilation after the first."""
    ctrl = crowd.controller(SCENE, name)
    t, x, env, u = _state()
    step = fscbf.compile_step(ctrl, t, x, env, u)
    ref = eqx.filter_jit(ctrl.step)
    s_ours, s_ref = step.init, ctrl.init(t, x, env)
    for k in range(3):
        t, x, env, u = _state(k)
        r_ours, s_ours = step(s_ours, t, x, env, u)
        r_ref, s_ref = ref(s_ref, t, x, env, u)
        for a, b in zip(
            jax.tree_util.tree_leaves((r_ours, s_ours)),
            jax.tree_util.tree_leaves((r_ref, s_ref)),
            strict=True,
        ):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-14)
    assert step._fn._cache_size() == 1  # compiled once, at compile_step
    leaves = jax.tree_util.tree_leaves((s_ours, t, x, env, u))
    flat, _ = step.call_flat(leaves)
    np.testing.assert_allclose(flat.u, step(s_ours, t, x, env, u)[0].u, rtol=0, atol=0)


def test_compiled_step_accepts_python_and_numpy_values() -> None:
    ctrl = crowd.controller(SCENE, "cbf-qp")
    t, x, env, u = _state()
    before = compiles()
    step = fscbf.compile_step(ctrl, t, x, env, u)
    assert compiles() > before  # the counter counts: compile_step compiled here
    before = compiles()
    a = step(step.init, 0.0, np.asarray(x), env, np.asarray(u))[0]
    b = step(step.init, t, x, env, u)[0]
    np.testing.assert_array_equal(a.u, b.u)
    assert compiles() == before  # numpy leaves run the program compiled at compile_step


def test_compiled_step_names_a_mismatched_argument() -> None:
    ctrl = crowd.controller(SCENE, "cbf-qp")
    t, x, env, u = _state()
    step = fscbf.compile_step(ctrl, t, x, env, u)
    with pytest.raises(ValueError, match=r"`x` must have shape \(4,\)"):
        step(step.init, t, x[:3], env, u)
    with pytest.raises(ValueError, match="`u_ref` must have shape"):
        step(step.init, t, x, env, jnp.zeros(3))
    with pytest.raises(ValueError, match="structure differs"):
        step(step.init, t, x, None, u)
    with pytest.raises(ValueError, match="`x0` must be finite"):
        fscbf.compile_step(ctrl, t, x.at[0].set(jnp.nan), env, u)
    with pytest.raises(TypeError, match="must be a fscbf filter"):
        fscbf.compile_step(object(), t, x, env, u)  # type: ignore[arg-type]
    assert step._fn._cache_size() == 1  # a refused call compiles nothing


@pytest.mark.slow
def test_compiled_step_in_float32() -> None:
    """A float32 filter compiled for float32 arguments runs in float32 and matches the
    float64 step to float32's tolerance."""
    ctrl = crowd.controller(SCENE, "cbf-qp")
    t, x, env, u = _state(1)
    c32, (t32, x32, env32, u32) = cast_floats((ctrl, (t, x, env, u)), jnp.float32)
    step = fscbf.compile_step(c32, t32, x32, env32, u32)
    r32 = step(step.init, t32, x32, env32, u32)[0]
    r64 = fscbf.compile_step(ctrl, t, x, env, u)(ctrl.init(t, x, env), t, x, env, u)[0]
    assert r32.u.dtype == jnp.float32 and int(r32.status) == int(r64.status) == 0
    np.testing.assert_allclose(r32.u, r64.u, atol=1e-4)


def test_weak_typed_and_integer_example_leaves_compile_once() -> None:
    """Examples with python ints and weak-typed arrays (a hand-made state, an int in the
    scene) compile once: the first live call does not compile again."""
    ctrl = crowd.controller(SCENE, "cbf-qp")
    t, x, env, u = _state()
    state = eqx.tree_at(lambda s: s.steps, ctrl.init(t, x, env), jnp.asarray(0))  # weak int
    step = fscbf.compile_step(ctrl, 0.0, x, env, u, state=state)
    _, s1 = step(state, 0.0, x, env, u)
    step(s1, t, x, env, u)
    assert step._fn._cache_size() == 1
