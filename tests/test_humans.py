"""The JAX social force model against `pysocialforce` (test-only reference)."""

from __future__ import annotations

import logging
import tempfile

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fscbf import Env, Group
from fscbf.dynamics import DynamicUnicycle
from fscbf.humans import Crowd, SocialForce

psf = pytest.importorskip("pysocialforce")
from pysocialforce import forces as psf_forces  # noqa: E402
from pysocialforce import potentials as psf_potentials  # noqa: E402
from pysocialforce.utils import stateutils as psf_state  # noqa: E402

# pysocialforce's PedState reads step_width / max_speed_multiplier / tau from the top level
# of the config (its forces read their own sections), so both are set.
_CONFIG = """
step_width = {dt}
max_speed_multiplier = 1.3
tau = 0.5
[scene]
enable_group = false
step_width = {dt}
max_speed_multiplier = 1.3
tau = 0.5
[goal_attractive_force]
factor = 1.0
[ped_repulsive_force]
factor = 1.0
v0 = 2.1
sigma = 0.3
fov_phi = 100.0
fov_factor = 0.5
"""


class _States:
    """pysocialforce 1.1.2's `PedPedPotential` passes the `(directions, distances)` tuple
    of `desired_directions` where it means the directions; this shim fixes that call."""

    speeds = staticmethod(psf_state.speeds)
    vec_diff = staticmethod(psf_state.vec_diff)
    desired_directions = staticmethod(lambda s: psf_state.desired_directions(s)[0])


@pytest.fixture
def reference(monkeypatch: pytest.MonkeyPatch):
    """A pysocialforce simulator with the Helbing-Molnar forces only (goal attraction at the
    initial speed + elliptic pedestrian repulsion with field of view), the reference's
    forward difference step shrunk from 1e-3 to 1e-7 so that it measures the model, not
    its differencing error."""
    for name in list(logging.Logger.manager.loggerDict):
        logging.getLogger(name).setLevel(logging.WARNING)
    monkeypatch.setattr(psf_potentials, "stateutils", _States)
    monkeypatch.setattr(psf_potentials.PedPedPotential.grad_r_ab, "__defaults__", (1e-7,))

    def make(state: np.ndarray, dt: float):
        with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
            f.write(_CONFIG.format(dt=dt))
        sim = psf.Simulator(state.copy(), config_file=f.name)
        sim.forces = [psf_forces.GoalAttractiveForce(), psf_forces.PedRepulsiveForce()]
        for force in sim.forces:
            force.init(sim, sim.config)
        return sim

    return make


def _random_scene(rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    k = int(rng.integers(2, 9))
    pos = rng.uniform(-2, 2, (k, 2))
    goals = rng.uniform(-4, 4, (k, 2))
    goals[0] = pos[0] + 0.1  # one agent arrived (the reference stops it within 0.5 m)
    vel = rng.normal(size=(k, 2)) * 0.8
    return pos, vel, goals


# jitted once per crowd size (eager JAX dispatches op by op)
_forces = eqx.filter_jit(lambda model, *a: model.forces(*a))
_step = eqx.filter_jit(lambda model, *a: model.step(*a))


@pytest.mark.slow  # pysocialforce's own run and ours per dt, ~7-20 s each
@pytest.mark.parametrize("dt", [0.4, 0.03])
def test_forces_and_step_match_pysocialforce(reference, dt: float) -> None:
    rng = np.random.default_rng(7)
    worst_f, worst_x = 0.0, 0.0
    capped = 0
    for _ in range(40):
        pos, vel, goals = _random_scene(rng)
        sim = reference(np.concatenate([pos, vel, goals], 1), dt)
        f_ref = sim.compute_forces()
        speeds = np.linalg.norm(vel, axis=1)
        args = (jnp.asarray(pos), jnp.asarray(vel), jnp.asarray(goals), jnp.asarray(speeds))
        f = np.asarray(_forces(SocialForce(step_width=dt), *args))
        worst_f = max(worst_f, np.abs(f - f_ref).max() / np.abs(f_ref).max())
        p_new, v_new = _step(SocialForce(step_width=dt), *args, jnp.asarray(dt))
        capped += int(np.sum(np.linalg.norm(vel + dt * f, axis=1) > 1.3 * speeds))
        sim.step_once()
        worst_x = max(worst_x, np.abs(np.asarray(p_new) - sim.peds.pos()).max())
        np.testing.assert_allclose(np.asarray(v_new), sim.peds.vel(), atol=1e-5)
        assert np.all(np.asarray(v_new)[0] == 0)  # arrived agent stops
    assert worst_f < 1e-5, worst_f
    assert worst_x < 1e-6, worst_x
    if dt > 0.1:
        assert capped > 0  # the speed cap was exercised


def test_potential_gradient_is_central_difference() -> None:
    model = SocialForce()
    rng = np.random.default_rng(3)
    for _ in range(20):
        r, e = rng.normal(size=2), rng.normal(size=2)
        e /= np.linalg.norm(e)
        s = rng.uniform(0.1, 1.5)
        g = np.asarray(jax.grad(model.potential)(jnp.asarray(r), s, jnp.asarray(e)))
        h = 1e-6
        fd = [
            (model.potential(r + h * d, s, e) - model.potential(r - h * d, s, e)) / (2 * h)
            for d in np.eye(2)
        ]
        np.testing.assert_allclose(g, np.asarray(fd), rtol=1e-6, atol=1e-9)


def _crowd() -> tuple[Crowd, Env, jnp.ndarray]:
    dyn = DynamicUnicycle()
    crowd = Crowd(jnp.array([[4.0, 0.5], [4.0, -0.4]]), dyn, jnp.array([-3.0, -1.0]))
    env = crowd.initial_env(jnp.array([[-1.7, 0.5], [-1.7, 1.3]]))
    return crowd, env, jnp.array([-1.0, 0.8, np.pi, 1.3])


def test_crowd_treats_the_robot_as_an_agent() -> None:
    crowd, env, x = _crowd()
    acc = crowd.accelerations(env, x)
    pos = jnp.concatenate([env["humans"].positions, x[None, :2]])
    vel = jnp.concatenate(
        [env["humans"].velocities, 1.3 * jnp.array([[np.cos(np.pi), np.sin(np.pi)]])]
    )
    goals = jnp.concatenate([crowd.goals, crowd.robot_goal[None]])
    full = crowd.model.forces(pos, vel, goals, jnp.array([1.0, 1.0, 1.0]))
    np.testing.assert_allclose(np.asarray(acc), np.asarray(full[:2]), rtol=1e-12)
    far = crowd.accelerations(env, x.at[:2].set(50.0))
    assert np.abs(np.asarray(acc - far)).max() > 1e-2  # the robot repels
    nxt = crowd.step(0.0, env, x, jnp.zeros(2), 0.01)
    assert float(nxt.time) == pytest.approx(0.01)
    np.testing.assert_allclose(
        np.asarray(nxt["humans"].velocities),
        np.asarray(env["humans"].velocities + 0.01 * acc),
        rtol=1e-12,
    )
    rate = crowd.rate(0.0, env, x)
    np.testing.assert_allclose(
        np.asarray(rate["humans"].positions), np.asarray(env["humans"].velocities)
    )
    np.testing.assert_allclose(np.asarray(rate["humans"].velocities), np.asarray(acc))


def test_other_scene_groups_pass_through_the_crowd() -> None:
    """Static points in another group (e.g. ray hits) are not moved by the social force
    and have a zero rate; the humans move as they would alone."""
    crowd, env, x = _crowd()
    hits = Group(jnp.array([[0.0, 3.0], [1.0, 3.0], [2.0, 3.0]]))
    both = Env(env.time, humans=env["humans"], hits=hits)
    nxt, alone = (
        crowd.step(0.0, both, x, jnp.zeros(2), 0.01),
        crowd.step(0.0, env, x, jnp.zeros(2), 0.01),
    )
    np.testing.assert_array_equal(np.asarray(nxt["hits"].positions), np.asarray(hits.positions))
    np.testing.assert_allclose(
        np.asarray(nxt["humans"].positions), np.asarray(alone["humans"].positions), rtol=1e-14
    )
    rate = crowd.rate(0.0, both, x)
    assert float(jnp.abs(rate["hits"].positions).max()) == 0.0
    assert float(rate.time) == 1.0
    # a moving group goes on at its constant velocity, in the step and in the rate
    carts = Group(jnp.array([[1.0, 1.0]]), jnp.array([[1.0, -0.5]]))
    scene = Env(env.time, humans=env["humans"], carts=carts)
    moved = crowd.step(0.0, scene, x, jnp.zeros(2), 0.1)
    np.testing.assert_allclose(np.asarray(moved["carts"].positions), [[1.1, 0.95]], rtol=1e-14)
    np.testing.assert_allclose(
        np.asarray(crowd.rate(0.0, scene, x)["carts"].positions), [[1.0, -0.5]]
    )


def test_bad_parameters_are_named() -> None:
    with pytest.raises(ValueError, match="tau"):
        SocialForce(tau=0.0)
    with pytest.raises(ValueError, match="fov_deg"):
        SocialForce(fov_deg=400.0)
    # built inside an outer `jit` (a scene made in a traced function): the Python numbers
    # are concrete leaves, so the checks run, and pass or name the field, there too
    assert jax.jit(lambda: SocialForce(fov_deg=200.0).fov_deg)() == 200.0
    with pytest.raises(ValueError, match="fov_deg"):
        jax.jit(lambda: SocialForce(fov_deg=400.0).fov_deg)()
    with pytest.raises(ValueError, match="goals"):
        Crowd(jnp.zeros((3,)), DynamicUnicycle(), jnp.zeros(2))
    crowd, _, _ = _crowd()
    with pytest.raises(ValueError, match="positions"):
        crowd.initial_env(jnp.zeros((3, 2)))
