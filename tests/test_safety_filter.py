"""One robot filter for the hospital study and the ROS 2 node (issue 25): both build it
from one :class:`fscbf.navigation.SafetyFilterSpec`, so at one state and scene they give
the same rows of `U_c` under the same labels; every row is labelled by the family that
produced it, a family new to the library included (a conflict involving it is named);
the fallback policies are defined once (:class:`fscbf.sim.Fallback`).

References: the hand-derived HOCBF rows of the dynamic unicycle (paper V-C), the input
box's rows, and a table of the fallback decisions."""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fscbf
from fscbf.barriers import HOCBF, AbstractBarrier, Circle
from fscbf.constraints import feasible_row_labels, named_rows
from fscbf.controllers import CBFQP, FSCBFQP
from fscbf.navigation import SafetyFilterSpec, safety_filter
from fscbf.polytope import RowLabel
from fscbf.ros2 import CommandFilter, FilterParams
from fscbf.sim import Applied, Fallback
from fscbf.studies import HospitalScenario, hospital

# out of the south-west ward towards the main corridor, as tests/test_hospital.py's
START, GOAL = (5.0, 3.2), (10.0, 9.0)


@functools.cache
def _hospital():
    """The hospital scene with one human, and the robot a little way along."""
    sc = HospitalScenario.load().replace(
        horizon=1.0, humans={"count": 1}, map={"start": list(START), "goal": list(GOAL)}
    )
    setup = hospital.build(sc)
    x = np.array([5.6, 3.5, 0.4, 0.2])
    # the human 1.2 m ahead, walking across: in sensing range, so its row is live
    env = setup.env
    h = env["humans"]
    human = fscbf.Group(jnp.asarray([[6.6, 4.2]]), jnp.asarray([[0.3, -0.2]]), h.active)
    env = setup.scene.observe(env.replace(humans=human), jnp.asarray(x))
    return sc, setup, x, env


def _params(sc: HospitalScenario, **kw) -> FilterParams:
    """The node's parameters of the hospital scenario's robot and filter."""
    r, w, h, fs = sc.robot, sc.walls, sc.humans, sc.fs
    return FilterParams(
        robot_radius=r.radius,
        input_lo=tuple(r.input_lo),
        input_hi=tuple(r.input_hi),
        max_speed=r.max_speed,
        min_speed=-r.max_speed,
        speed_alpha=r.speed_alpha,
        obstacle_source="map",
        sectors=w.num_rays,
        max_range=w.max_range,
        obstacle_margin=w.margin,
        obstacle_alphas=tuple(w.alphas),
        max_humans=1,
        human_radius=h.radius,
        human_margin=h.margin,
        human_alphas=tuple(h.alphas),
        sensing_range=h.sensing_range,
        method=fs.method,
        alpha_v=fs.alpha_v,
        epsilon=fs.epsilon,
        penalty=fs.penalty,
        barrier=fs.barrier,
        on_infeasible=sc.on_infeasible,
        precision="float64",
        velocity_feedback="closed_loop",
        **kw,
    )


@functools.cache
def _node() -> CommandFilter:
    sc, setup, _, _ = _hospital()
    cf = CommandFilter(_params(sc, controller="cbf-qp"))  # the CBF-QP compiles fastest
    grid = setup.map
    H, W = grid.shape
    data = np.asarray(grid.values).reshape(-1)
    assert cf.occupancy(0.0, "odom", data, W, H, grid.resolution, grid.origin) is None
    return cf


def _unicycle_row(x, c, r, a1, a2, v_c=(0.0, 0.0)):
    """The HOCBF row of `h = |p - c(t)|^2 - r^2`, `c(t) = c + v_c t`, at `t = 0` for the
    dynamic unicycle, by hand: `psi_1 = 2 d.(v e - v_c) + a1 h`, and
    `psi_1' = 2 |v e - v_c|^2 + 2 d.(a e + v omega e_perp) + 2 a1 d.(v e - v_c)`."""
    p, psi, v = x[:2], x[2], x[3]
    e, e_perp = np.array([np.cos(psi), np.sin(psi)]), np.array([-np.sin(psi), np.cos(psi)])
    d, rel = p - c, v * e - np.asarray(v_c)
    h = d @ d - r**2
    psi1 = 2 * d @ rel + a1 * h
    A = -np.array([2 * d @ e, 2 * v * d @ e_perp])
    b = 2 * rel @ rel + 2 * a1 * d @ rel + a2 * psi1
    return A, b


@pytest.mark.slow  # ~10-13 s: the hospital's scene and a compiled node; the spec: below
def test_the_hospital_and_the_node_run_the_same_rows_under_the_same_labels():
    sc, setup, x, env = _hospital()
    cf = _node()
    h = env["humans"]
    assert bool(h.active[0])  # the human's row is live: its rows are compared
    # the node, fed what the hospital's robot sees: the map, the human, its pose
    assert cf.odometry(0.0, "odom", "base_link", *x) is None
    assert cf.humans(0.0, "odom", np.asarray(h.positions)) is None
    assert cf.human_velocities(0.0, np.asarray(h.velocities).reshape(-1)) is None
    assert cf.nominal(0.0, 0.2, 0.0) is None
    cmd = cf.command(0.0)
    assert cmd.status == "SOLVED"
    labels = feasible_row_labels(setup.dynamics, setup.cbfs, env)
    assert cf.row_labels == labels
    # the study's FS-CBF-QP and the node's CBF-QP: one U_c (the filters differ after it)
    constraints = eqx.filter_jit(hospital.controller(setup, "fs-cbf-qp").constraints)
    P = constraints(env.time, jnp.asarray(x), env)
    np.testing.assert_array_equal(cmd.mask, P.mask)
    np.testing.assert_allclose(cmd.A, P.A, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(cmd.b, P.b, rtol=1e-12, atol=1e-12)
    # the labels, against the scene: 12 rays, one human, the speed limits, the box
    S = sc.walls.num_rays
    assert [str(lab) for lab in labels] == (
        [f"hits {k}" for k in range(S)]
        + ["humans 0", "speed >= min", "speed <= max"]
        + ["a <= max", "omega <= max", "a >= min", "omega >= min"]
    )
    assert [lab.is_input for lab in labels] == [False] * (S + 3) + [True] * 4
    # and each labelled row is its family's, by the hand-derived rows
    r, w, hp = sc.robot, sc.walls, sc.humans
    hits = env["hits"]
    for i, lab in enumerate(labels):
        if lab.family == "hits" and bool(hits.active[lab.member]):
            c = np.asarray(hits.positions[lab.member])
            A, b = _unicycle_row(x, c, r.radius + w.margin, *w.alphas)
        elif lab.family == "humans":
            c, v_c = np.asarray(h.positions[0]), np.asarray(h.velocities[0])
            A, b = _unicycle_row(x, c, r.radius + hp.radius + hp.margin, *hp.alphas, v_c)
        elif lab.family == "speed":
            lo_hi = -r.max_speed if lab.kind == ">= min" else r.max_speed
            sign = 1.0 if lab.kind == ">= min" else -1.0
            A, b = np.array([-sign, 0.0]), r.speed_alpha * sign * (x[3] - lo_hi)
        elif lab.is_input:
            j, upper = lab.member % 2, lab.member < 2
            A = np.eye(2)[j] * (1.0 if upper else -1.0)
            b = r.input_hi[j] if upper else -r.input_lo[j]
        else:
            assert not bool(cmd.mask[i])  # a wall ray that saw nothing: masked
            continue
        np.testing.assert_allclose(cmd.A[i], A, rtol=1e-10, atol=1e-12, err_msg=str(lab))
        np.testing.assert_allclose(cmd.b[i], b, rtol=1e-10, atol=1e-12, err_msg=str(lab))
    assert np.sum(cmd.mask[:S]) >= 1  # a wall seen: not a vacuous comparison


class Corridor(AbstractBarrier):
    """A family new to the library: stay within `lo <= p_y <= hi` (two members,
    relative degree 2 for the dynamic unicycle); defined here only."""

    lo: float
    hi: float

    def members(self, env):
        return jnp.array([1.0, -1.0]), jnp.array([self.lo, self.hi])

    def value(self, theta, t, x, env, dynamics):
        sign, bound = theta
        return sign * (dynamics.position(x)[1] - bound)


SPEC = SafetyFilterSpec(
    robot_radius=0.18,
    input_lo=(-3.0, -3.0),
    input_hi=(3.0, 3.0),
    max_speed=1.5,
    min_speed=-1.5,
    speed_alpha=2.0,
    wall_margin=0.07,
    wall_alphas=(2.0, 6.0),
    human_radius=0.25,
    human_margin=0.1,
    human_alphas=(2.0, 6.0),
    controller="cbf-qp",
    extra=(HOCBF(Corridor(-1.0, 1.0), (2.0, 6.0)),),
)


def _scene(S: int = 4, K: int = 2) -> fscbf.Env:
    """No wall seen, no human in range."""
    return fscbf.Env(
        0.0,
        hits=fscbf.Group(jnp.zeros((S, 2)), None, jnp.zeros(S, bool)),
        humans=fscbf.Group(jnp.ones((K, 2)), None, jnp.zeros(K, bool)),
    )


def test_a_new_family_is_labelled_at_its_rows_and_named_in_a_conflict():
    env, S, K = _scene(), 4, 2
    labels = SPEC.row_labels(env)
    at = S + K + 2  # after the walls, the humans and the speed limits
    assert labels[at : at + 2] == (RowLabel("corridor", 0), RowLabel("corridor", 1))
    assert [str(lab) for lab in labels[at:]] == [
        "corridor 0", "corridor 1", "a <= max", "omega <= max", "a >= min", "omega >= min",
    ]  # fmt: skip
    ctrl = SPEC.filter()
    constraints = eqx.filter_jit(ctrl.constraints)
    assert isinstance(ctrl, CBFQP) and len(labels) == constraints(0.0, jnp.zeros(4), env).num_rows
    # its rows where the labels say, by hand: h_0 = p_y - lo, h_1 = hi - p_y
    x = np.array([0.3, 0.4, 0.7, 0.5])
    P = constraints(0.0, jnp.asarray(x), env)
    s, c, v = math.sin(x[2]), math.cos(x[2]), x[3]
    for k, (sign, bound) in enumerate(((1.0, -1.0), (-1.0, 1.0))):
        psi1 = sign * v * s + 2.0 * sign * (x[1] - bound)
        A = -sign * np.array([s, v * c])
        b = 2.0 * sign * v * s + 6.0 * psi1
        np.testing.assert_allclose(P.A[at + k], A, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(P.b[at + k], b, rtol=1e-12, atol=1e-12)
    # heading out of the corridor at 1 m/s, 2 m beyond its wall: no acceleration within
    # the bounds keeps h_1 (a <= -32 against a >= -3): the certificate names the corridor
    x = np.array([0.0, 3.0, math.pi / 2, 1.0])
    res = eqx.filter_jit(ctrl)(0.0, jnp.asarray(x), env, jnp.zeros(2))
    assert fscbf.StepStatus(int(res.status)) == fscbf.StepStatus.INFEASIBLE
    names = [str(lab) for lab in named_rows(labels, res.qp.conflict)]
    assert "corridor 1" in names and "a >= min" in names
    # a name given to the family is its label
    named = HOCBF(Corridor(-1.0, 1.0), (2.0, 6.0), name="corridor walls")
    assert named.row_labels(env)[1] == RowLabel("corridor walls", 1)


def test_the_spec_picks_the_registered_filter_and_its_settings():
    fs = SafetyFilterSpec(**{**_fields(SPEC), "controller": "fs-cbf-qp", "alpha_v": 2.5})
    ctrl = fs.filter(compute_radius=False)
    assert isinstance(ctrl, FSCBFQP) and ctrl.alpha_v == 2.5 and not ctrl.compute_radius
    # a leaf either way (one compiled rollout for every value); weakly typed by default
    assert isinstance(ctrl.alpha_v, jax.Array) and ctrl.alpha_v.weak_type
    traced = fs.filter(traced_gains=True)
    assert not traced.alpha_v.weak_type and float(traced.alpha_v) == 2.5
    assert isinstance(SPEC.filter(warm_start=False), CBFQP)
    # the same rows from the dynamics and barriers a host built itself
    dyn, cbfs = SPEC.dynamics(), SPEC.barriers()
    assert SPEC.filter(dyn, cbfs).dynamics is dyn
    with pytest.raises(ValueError, match="unknown controller 'no-such-filter'"):
        SafetyFilterSpec(**{**_fields(SPEC), "controller": "no-such-filter"})
    with pytest.raises(ValueError, match="`on_infeasible`"):
        SafetyFilterSpec(**{**_fields(SPEC), "on_infeasible": "coast"})
    with pytest.raises(TypeError, match="alpha"):
        safety_filter("cbf-qp", dyn, cbfs, alpha=1.0)


def _fields(spec: SafetyFilterSpec) -> dict:
    return {f: getattr(spec, f) for f in spec.__dataclass_fields__}


@pytest.mark.parametrize(
    "policy, timeout, ok, has_held, age, want",
    [
        ("stop", math.inf, True, False, 0.0, Applied.FILTER),
        ("stop", math.inf, False, True, 0.0, Applied.NONE),
        ("brake", math.inf, False, True, 0.0, Applied.BRAKE),
        ("brake", math.inf, True, True, 0.0, Applied.FILTER),
        ("hold", math.inf, False, True, 1e9, Applied.HOLD),  # a rollout holds for ever
        ("hold", math.inf, False, False, 0.0, Applied.BRAKE),  # nothing solved yet
        ("hold", 0.5, False, True, 0.5, Applied.HOLD),  # the node: at most cmd_timeout
        ("hold", 0.5, False, True, 0.51, Applied.BRAKE),
        ("hold", 0.5, True, True, 9.0, Applied.FILTER),
    ],
)
def test_the_fallback_decisions(policy, timeout, ok, has_held, age, want):
    fb = Fallback(policy, timeout)
    u, brake, held = np.array([1.0, 2.0]), np.array([-3.0, 0.0]), np.array([0.5, 0.1])
    for xp in (jnp, np):
        assert Applied(int(fb.choose(ok, has_held, age, xp=xp))) == want
        cmd, how = fb.command(ok, u, brake, held, has_held, age, xp=xp)
        assert Applied(int(how)) == want
        expect = {Applied.FILTER: u, Applied.NONE: u, Applied.BRAKE: brake, Applied.HOLD: held}
        np.testing.assert_array_equal(cmd, expect[want])
    assert SPEC.fallback(0.5) == Fallback("brake", 0.5)
    with pytest.raises(ValueError, match="`on_infeasible`"):
        Fallback("coast")


@pytest.mark.slow  # a rollout of its own, ~8 s cold
def test_the_nodes_brake_is_the_dynamics_brake():
    cf = _node()
    cf.reset()
    cf._last = None  # nothing solved: a hold would brake too
    for v, dt in ((1.0, 0.1), (0.2, 0.1), (-0.26, 0.02), (0.0, 0.05)):
        x = np.array([0.0, 0.0, 0.3, v])
        a, omega, how = cf._fallback(0.0, x, dt)
        want = np.asarray(cf.dynamics.brake(jnp.asarray(x), dt))
        assert how == Applied.BRAKE and [a, omega] == want.tolist()


def test_a_circle_family_is_labelled_by_its_members():
    # a library shape's default label (its class), one label per member
    cbf = HOCBF(Circle(jnp.zeros((3, 2)), 0.5), (1.0, 1.0))
    assert [str(lab) for lab in cbf.row_labels(None)] == ["circle 0", "circle 1", "circle 2"]
