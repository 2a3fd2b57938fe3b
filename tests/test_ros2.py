"""fscbf.ros2: the safety filter node and the simulator node (issue 14).

The logic (:class:`CommandFilter`) is checked against the library's own controllers,
built here from the documented model, and brute-force references; the nodes run on a
real ROS 2 graph (rclpy from PyPI) on this host only
(`ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`, a per-process `ROS_DOMAIN_ID`).
"""

import math
import os
import time

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import requires, run_in_child
from scipy.spatial import ConvexHull, HalfspaceIntersection

import fscbf
from fscbf.barriers import GroupCircle, StateBounds
from fscbf.dynamics import DynamicUnicycle
from fscbf.navigation import RangeSensor, floor_plan
from fscbf.ros2 import (
    CommandFilter,
    FilterParams,
    ParameterError,
    SimParams,
    polygon_vertices,
    scan_sectors,
)

# a ROS graph of this process only: nodes of other test workers or machines never meet
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ["ROS_DOMAIN_ID"] = str(1 + os.getpid() % 100)

BASE = dict(obstacle_source="scan", precision="float64")
# the test scans' first beam: off the sectors' 15-deg boundaries, where a beam's sector
# would be decided by round-off (a node and a reference may each choose either side)
AMIN = 0.004
# the watchdog's stop comes within one timer period after the timeout; on a loaded 2-core
# test machine the executor and the test's own polling add up to ~0.1 s of scheduling
# (0.68 s was measured once against 0.5 s + 1/rate + 0.05 s), so the bound allows 0.25 s
JITTER = 0.25


# ---------------------------------------------------------------- references


def library_filter(p: FilterParams):
    """The controller the node documents, built from the library's public API."""
    dyn = DynamicUnicycle(input_set=fscbf.Box(jnp.asarray(p.input_lo), jnp.asarray(p.input_hi)))
    r = p.robot_radius
    cbfs = (
        fscbf.HOCBF(GroupCircle("hits", r + p.obstacle_margin), p.obstacle_alphas),
        fscbf.HOCBF(GroupCircle("humans", r + p.human_radius + p.human_margin), p.human_alphas),
        fscbf.HOCBF(StateBounds(3, -p.max_speed, p.max_speed), (p.speed_alpha,)),
    )
    if p.controller == "cbf-qp":
        return fscbf.CBFQP(dyn, cbfs)
    return fscbf.FSCBFQP(
        dyn, cbfs, method=p.method, alpha_v=p.alpha_v, epsilon=p.epsilon, penalty=p.penalty
    )


def sectors_reference(ranges, angle_min, inc, rmin, rmax, S, offset=(0.0, 0.0, 0.0)):
    """Nearest return per sector by brute force: each beam's point in the robot's frame,
    its bearing's angular distance to each sector's centre (REP 117: -inf is range_min)."""
    ox, oy, oyaw = offset
    best = [(math.inf, None)] * S
    for i, r in enumerate(ranges):
        r = rmin if r == -math.inf else r
        if not (math.isfinite(r) and rmin <= r <= rmax):
            continue
        th = angle_min + i * inc + oyaw
        q = (ox + r * math.cos(th), oy + r * math.sin(th))
        bearing, d = math.atan2(q[1], q[0]), math.hypot(*q)
        for k in range(S):
            c = 2 * math.pi * k / S
            gap = (bearing - c + math.pi) % (2 * math.pi) - math.pi
            if -math.pi / S <= gap < math.pi / S and d < best[k][0]:
                best[k] = (d, q)
    pts = np.array([q if q is not None else (0.0, 0.0) for _, q in best])
    return pts, np.array([q is not None for _, q in best])


def scene_inputs(rng, n_humans=4):
    """A random scan (NaN, inf, out-of-range beams included), pose and humans."""
    ranges = rng.uniform(0.3, 4.0, 360)
    ranges[rng.random(360) < 0.2] = np.inf
    ranges[rng.random(360) < 0.05] = np.nan
    x = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-np.pi, np.pi), 0.1])
    humans = x[None, :2] + rng.uniform(-3, 3, (n_humans, 2))
    vel = rng.uniform(-0.5, 0.5, (n_humans, 2))
    return ranges, x, humans, vel


def feed(cf: CommandFilter, now, ranges, x, humans, vel, v_ref, omega_ref):
    assert cf.odometry(now, "odom", "base_link", *x) is None
    assert cf.scan(now, "base_link", ranges, AMIN, np.deg2rad(1.0), 0.12, 3.5) is None
    assert cf.humans(now, "odom", humans) is None
    assert cf.human_velocities(now, vel.reshape(-1)) is None
    assert cf.nominal(now, v_ref, omega_ref) is None


def expected_env(p, ranges, x, humans, vel, f32=False):
    """The scene the node should build; `f32`: from a LaserScan's float32 fields."""
    inc, rmin = np.deg2rad(1.0), 0.12
    if f32:
        ranges = np.asarray(ranges, np.float32).astype(float)
        inc, rmin = float(np.float32(inc)), float(np.float32(rmin))
    amin = float(np.float32(AMIN)) if f32 else AMIN
    body, seen = sectors_reference(ranges, amin, inc, rmin, min(3.5, p.max_range), p.sectors)
    c, s = math.cos(x[2]), math.sin(x[2])
    R = np.array([[c, -s], [s, c]])
    hits = x[:2] + body @ R.T
    K = p.max_humans
    d = np.linalg.norm(humans - x[:2], axis=1)
    order = [i for i in np.argsort(d) if d[i] <= p.sensing_range][:K]
    pos, hv, act = np.zeros((K, 2)), np.zeros((K, 2)), np.zeros(K, bool)
    pos[: len(order)], hv[: len(order)], act[: len(order)] = humans[order], vel[order], True
    return fscbf.Env(0.0, hits=fscbf.Group(hits, None, seen), humans=fscbf.Group(pos, hv, act))


# ---------------------------------------------------------------- parameters


def test_parameters_round_trip_through_a_ros_parameter_file(tmp_path):
    assert list(FilterParams().validate()) == [] and list(SimParams().validate()) == []
    f = tmp_path / "p.yaml"
    f.write_text(FilterParams(controller="cbf-qp", sectors=8).to_yaml())
    assert FilterParams.from_yaml(f) == FilterParams(controller="cbf-qp", sectors=8)
    # `/**` applies to every node; the node's own section wins
    f.write_text(
        "/**:\n  ros__parameters:\n    rate: 50\n    sectors: 6\n"
        "fscbf_filter:\n  ros__parameters:\n    sectors: 24\n    obstacle_alphas: [1, 3]\n"
    )
    p = FilterParams.from_yaml(f)
    assert (p.rate, p.sectors, p.obstacle_alphas) == (50.0, 24, (1.0, 3.0))
    # ROS's own parameters (nav2's files set use_sim_time in every section) are left to ROS
    f.write_text("fscbf_filter:\n  ros__parameters:\n    use_sim_time: false\n    rate: 10\n")
    assert FilterParams.from_yaml(f).rate == 10.0


@pytest.mark.parametrize(
    "text, name",
    [
        ("robot_radiuss: 0.2", "robot_radiuss"),  # a typo ROS itself would ignore
        ("controller: 3", "controller"),
        ("controller: mpc", "controller"),
        ("source_timeout: -1.0", "source_timeout"),
        ("obstacle_alphas: [2.0]", "obstacle_alphas"),
        ("method: monte_carlo", "method"),
        ("input_lo: [1.0, -3.0]", "input_lo"),
        ("cmd_vel_out_topic: cmd_vel_smoothed", "cmd_vel_out_topic"),
        ("enable_stamped_cmd_vel: 1", "enable_stamped_cmd_vel"),
        ("min_speed: 0.1", "min_speed"),
        ("barrier: exp", "barrier"),
        ("scan_offset: [0.1, 0.0]", "scan_offset"),
    ],
)
def test_a_bad_parameter_is_refused_by_name(tmp_path, text, name):
    f = tmp_path / "p.yaml"
    f.write_text(f"fscbf_filter:\n  ros__parameters:\n    {text}\n")
    # the file, then the parameter (an element of an array as `'input_lo[0]'`)
    with pytest.raises(ParameterError, match=rf"p\.yaml: parameter '{name}['\[]"):
        FilterParams.from_yaml(f)


def test_cli_prints_loadable_defaults_and_refuses_a_bad_file(tmp_path):
    from typer.testing import CliRunner

    from fscbf.cli import app

    runner = CliRunner()
    for node, schema in (("filter", FilterParams), ("sim", SimParams)):
        res = runner.invoke(app, ["ros2", "params", node])
        assert res.exit_code == 0, res.output
        f = tmp_path / f"{node}.yaml"
        f.write_text(res.output)
        assert schema.from_yaml(f) == schema()
    bad = tmp_path / "bad.yaml"
    bad.write_text("fscbf_filter:\n  ros__parameters:\n    rate: 0\n")
    res = runner.invoke(app, ["ros2", "filter", "--params", str(bad)])
    assert res.exit_code == 2 and "'rate'" in res.output


# ---------------------------------------------------------------- geometry of the inputs


def test_scan_sectors_match_a_brute_force_reference():
    rng = np.random.default_rng(0)
    for S in (12, 7):
        ranges = rng.uniform(0.05, 5.0, 500)
        ranges[rng.random(500) < 0.3] = np.inf
        ranges[rng.random(500) < 0.1] = np.nan
        amin, inc = -2.9, 5.7 / 499
        pts, seen = scan_sectors(ranges, amin, inc, 0.1, 3.5, S)
        ref_pts, ref_seen = sectors_reference(ranges, amin, inc, 0.1, 3.5, S)
        np.testing.assert_array_equal(seen, ref_seen)
        np.testing.assert_allclose(pts, ref_pts, atol=1e-12)
    # a laser mounted backwards and off-centre, with -inf (too close) beams
    ranges[::37] = -np.inf
    off = (-0.064, 0.02, math.pi)
    pts, seen = scan_sectors(ranges, amin, inc, 0.1, 3.5, 12, off)
    ref_pts, ref_seen = sectors_reference(ranges, amin, inc, 0.1, 3.5, 12, off)
    np.testing.assert_array_equal(seen, ref_seen)
    np.testing.assert_allclose(pts, ref_pts, atol=1e-12)
    # -inf is an obstacle at range_min, never free space
    pts, seen = scan_sectors(np.array([-np.inf]), 0.0, 0.1, 0.12, 3.5, 12)
    assert seen[0] and np.allclose(pts[0], [0.12, 0.0])
    # nothing valid: no sector seen
    _, seen = scan_sectors(np.full(10, np.nan), 0.0, 0.1, 0.1, 3.5, 12)
    assert not seen.any()


def test_yaw_of_a_quaternion_and_refusal_of_non_unit_ones():
    from fscbf.ros2._core import yaw_of_quaternion

    for yaw in (-3.1, -1.0, 0.0, 0.5, 3.0):
        q = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
        assert math.isclose(yaw_of_quaternion(*q), yaw, abs_tol=1e-12)
    # a roll of 0.1 about x, then the yaw: the yaw is still read off
    c, s = math.cos(0.05), math.sin(0.05)
    cz, sz = math.cos(0.4), math.sin(0.4)
    q = (s * cz, s * sz, c * sz, c * cz)  # q_z(0.8) * q_x(0.1)
    assert math.isclose(yaw_of_quaternion(*q), 0.8, abs_tol=1e-12)
    assert yaw_of_quaternion(0.0, 0.0, 2 * math.sin(0.5), 2 * math.cos(0.5)) is None  # scaled
    assert yaw_of_quaternion(0.0, 0.0, 0.0, 0.0) is None
    assert yaw_of_quaternion(0.0, 0.0, math.nan, 1.0) is None


def test_polygon_vertices_match_scipy():
    rng = np.random.default_rng(1)
    for _ in range(20):
        k = int(rng.integers(1, 6))
        A = np.concatenate([np.eye(2), -np.eye(2), rng.normal(size=(k, 2))])
        b = np.concatenate([np.full(4, 2.0), rng.uniform(0.2, 1.5, k)])
        mask = np.ones(len(b), bool)
        mask[4 + int(rng.integers(0, k))] = rng.random() < 0.5
        V = polygon_vertices(A, b, mask)
        hs = HalfspaceIntersection(np.c_[A[mask], -b[mask]], np.zeros(2))
        hull = ConvexHull(hs.intersections)
        assert len(V) == len(hull.vertices)
        x, y = V[:, 0], V[:, 1]
        area = 0.5 * (x @ np.roll(y, -1) - y @ np.roll(x, -1))
        assert area > 0  # counter-clockwise
        np.testing.assert_allclose(area, hull.volume, rtol=1e-10)
    # an empty polygon has no vertices
    A = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    assert polygon_vertices(A, np.array([-1.0, -1.0, 1.0, 1.0]), np.ones(4, bool)).shape == (0, 2)


# ---------------------------------------------------------------- the node's logic


@pytest.mark.slow  # the node's step against the library's, ~15-20 s of compiling each
@pytest.mark.parametrize("controller", ["fs-cbf-qp", "cbf-qp"])
def test_command_equals_the_library_controller(controller):
    p = FilterParams(controller=controller, **BASE)
    cf = CommandFilter(p)
    ctrl = library_filter(p)
    step = eqx.filter_jit(ctrl.step)
    state = ctrl.init(0.0, jnp.zeros(4), expected_env(p, *scene_inputs(np.random.default_rng(9))))
    rng = np.random.default_rng(2)
    v_pub, solved = None, 0
    for k in range(4):
        ranges, x, humans, vel = scene_inputs(rng)
        v_ref, omega_ref = rng.uniform(-0.3, 0.3), rng.uniform(-1, 1)
        feed(cf, float(k), ranges, x, humans, vel, v_ref, omega_ref)
        cmd = cf.command(float(k))
        # open loop: the speed is the last published one, odometry's before the first
        xs = x.copy()
        if v_pub is not None:
            xs[3] = v_pub
        np.testing.assert_array_equal(cmd.x, xs)
        env = expected_env(p, ranges, xs, humans, vel)
        u_ref = np.array([p.nominal_gain * (v_ref - xs[3]), omega_ref])
        res, state = step(state, 0.0, jnp.asarray(xs), env, jnp.asarray(u_ref))
        assert cmd.status == fscbf.StepStatus(int(res.status)).name
        if cmd.status == "SOLVED":
            solved += 1
            u = np.asarray(res.u)
            assert cmd.applied == "filter"
            np.testing.assert_allclose([cmd.a, cmd.omega], u, rtol=1e-12, atol=1e-12)
            v = np.clip(xs[3] + u[0] / p.rate, -p.max_speed, p.max_speed)
            np.testing.assert_allclose(cmd.v, v, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(cmd.A, np.asarray(res.polytope.A), atol=1e-12)
        v_pub = cmd.v
        cmd = cf.measure(cmd)
        P = res.polytope
        np.testing.assert_allclose(cmd.volume, float(fscbf.volume(P, "exact")), rtol=1e-9)
        np.testing.assert_allclose(cmd.margin, float(fscbf.chebyshev_ball(P).radius), rtol=1e-9)
    assert solved >= 3  # the comparisons above ran


def _infeasible(cf, now=0.0):
    # at 1 m/s, 0.30 m from a wall with a 0.25 m safe distance: braking at 3 m/s^2
    # cannot keep the second-order wall condition (see the row names below)
    ranges = np.full(360, np.inf)
    ranges[0] = 0.30
    cf.odometry(now, "odom", "base_link", 0.0, 0.0, 0.0, 1.0)
    cf.scan(now, "base_link", ranges, 0.0, np.deg2rad(1.0), 0.12, 3.5)
    cf.humans(now, "odom", np.zeros((0, 2)))
    cf.human_velocities(now, [])
    cf.nominal(now, 1.0, 0.3)
    return cf.command(now)


def test_an_infeasible_step_brakes_and_names_the_conflicting_rows():
    # the CBF-QP: the same rows, conflict and fallback as the FS-CBF-QP's, compiled faster
    kw = dict(controller="cbf-qp", max_speed=1.5, min_speed=-1.5, velocity_feedback="closed_loop",
              **BASE)  # fmt: skip
    p = FilterParams(**kw)
    cf = CommandFilter(p)
    cmd = _infeasible(cf)
    assert cmd.status == "INFEASIBLE" and cmd.applied == "brake"
    assert "wall 0deg" in cmd.conflicts and "a >= min" in cmd.conflicts
    np.testing.assert_allclose([cmd.a, cmd.v, cmd.omega], [-3.0, 1.0 - 3.0 / p.rate, 0.0])
    assert "INFEASIBLE" in cmd.reason and cmd.level == 2
    # measured after: the polygon is empty, its Chebyshev margin negative
    cmd = cf.measure(cmd)
    assert cmd.margin < 0 and cmd.margin_status == "EMPTY" and cmd.volume == 0
    # "hold": the last solved command again
    cf = CommandFilter(FilterParams(**{**kw, "on_infeasible": "hold"}))
    ranges = np.full(360, np.inf)
    cf.odometry(0.0, "odom", "base_link", 0.0, 0.0, 0.0, 0.2)
    cf.scan(0.0, "base_link", ranges, 0.0, np.deg2rad(1.0), 0.12, 3.5)
    cf.humans(0.0, "odom", np.zeros((0, 2)))
    cf.nominal(0.0, 0.25, 0.1)
    ok = cf.command(0.0)
    assert ok.applied == "filter"
    # a command 10 ms after the last integrates the speed over 10 ms, not 1 / rate
    ok = cf.command(0.01)
    assert ok.applied == "filter" and math.isclose(ok.v, 0.2 + ok.a * 0.01, abs_tol=1e-12)
    held = _infeasible(cf, now=0.1)
    # the held speed is approached within the input bounds, the turn rate kept
    assert held.applied == "hold" and held.omega == ok.omega
    np.testing.assert_allclose(held.v, 1.0 - 3.0 / p.rate, atol=1e-12)
    # for cmd_timeout after the last solved command at most, then brake
    late = _infeasible(cf, now=0.01 + p.cmd_timeout + 0.05)
    assert late.applied == "brake" and late.omega == 0.0
    # a stop forgets: nothing to hold after it
    cf.command(0.6)
    assert cf.watchdog(5.0).applied == "stop"
    assert _infeasible(cf, now=5.1).applied == "brake"


def test_malformed_input_is_rejected_and_stale_input_stops():
    p = FilterParams(controller="cbf-qp", **BASE)
    cf = CommandFilter(p)
    assert cf.watchdog(0.0).reason.startswith("no odometry received yet")
    assert "not finite" in cf.odometry(0.0, "odom", "base_link", np.nan, 0, 0, 0)
    assert "expected 'odom'" in cf.odometry(0.0, "map", "base_link", 0, 0, 0, 0)
    ok = np.full(360, 2.0)
    assert cf.scan(0.0, "base_link", [], 0.0, 0.1, 0.1, 3.5) == "empty scan (no ranges)"
    assert "negative" in cf.scan(0.0, "base_link", [-1.0, 2.0], 0.0, 0.1, 0.1, 3.5)
    assert "scan_frame" in cf.scan(0.0, "laser", ok, 0.0, 0.1, 0.1, 3.5)
    assert "all NaN" in cf.scan(0.0, "base_link", [np.nan] * 4, 0.0, 0.1, 0.1, 3.5)
    assert cf.scan(0.0, "base_link", [-np.inf, 2.0], 0.0, 0.1, 0.1, 3.5) is None  # too close
    assert "not finite" in cf.humans(0.0, "odom", [[np.nan, 0.0]])
    assert "not finite" in cf.nominal(0.0, np.inf, 0.0)
    # a rejected message leaves the previous one in use
    feed(cf, 0.0, ok, np.zeros(4), np.ones((1, 2)) * 5, np.zeros((1, 2)), 0.2, 0.0)
    cf.odometry(0.1, "odom", "base_link", np.nan, 0, 0, 0)
    assert cf.command(0.1).applied == "filter"
    # stale inputs: a stop with the reason, for each source
    assert cf.watchdog(0.5) is None
    stop = cf.watchdog(0.51)
    assert (stop.v, stop.omega, stop.applied) == (0.0, 0.0, "stop")
    assert "odometry is 0.51 s old (> source_timeout 0.5 s)" in stop.reason
    cf.odometry(0.6, "odom", "base_link", 0, 0, 0, 0)
    cf.humans(0.6, "odom", [[5.0, 5.0]])
    cf.nominal(0.6, 0.2, 0.0)
    assert cf.command(0.6).reason.startswith("scan is 0.60 s old")
    # velocities that do not match the poses: humans taken as standing still, said so
    cf.scan(0.6, "base_link", ok, 0.0, np.deg2rad(1.0), 0.1, 3.5)
    cf.humans(0.6, "odom", [[1.0, 0.0], [0.0, 1.0]])
    cmd = cf.command(0.6)
    assert cmd.applied == "filter" and "velocities missing" in cmd.warnings[0]
    # velocities older than source_timeout count as missing too
    cf.human_velocities(0.6, np.zeros(4))
    assert cf.command(0.61).warnings == []
    cf.odometry(1.2, "odom", "base_link", 0, 0, 0, 0)
    cf.humans(1.2, "odom", [[1.0, 0.0], [0.0, 1.0]])
    cf.nominal(1.2, 0.2, 0.0)
    cf.scan(1.2, "base_link", ok, 0.0, np.deg2rad(1.0), 0.1, 3.5)
    assert "none received within source_timeout 0.5 s" in cf.command(1.2).warnings[0]


def test_map_source_sees_the_walls_the_hospital_sensor_sees():
    grid = floor_plan()
    p = FilterParams(
        controller="cbf-qp", obstacle_source="map", precision="float64", use_humans=False
    )
    cf = CommandFilter(p)
    H, W = grid.shape
    data = np.asarray(grid.values).reshape(-1)
    assert cf.occupancy(0.0, "odom", data, W, H, grid.resolution, grid.origin) is None
    x = np.array([5.0, 3.2, 0.3, 0.0])
    env, points, _, _ = cf.scene(x)
    np.testing.assert_allclose(points, np.asarray(env["hits"].positions)[env["hits"].active])
    sensor = RangeSensor.on(grid, DynamicUnicycle(), num_rays=p.sectors, max_range=p.max_range)
    ref = sensor.hits(jnp.asarray(x))
    np.testing.assert_array_equal(env["hits"].active, ref.active)
    np.testing.assert_allclose(env["hits"].positions, ref.positions, atol=1e-12)
    assert ref.active.sum() >= 2  # walls seen: not a vacuous comparison
    assert "origin yaw" in cf.occupancy(0.0, "odom", data, W, H, grid.resolution, (0, 0, 0.1))
    assert "cells" in cf.occupancy(0.0, "odom", data[:-1], W, H, grid.resolution, grid.origin)


def test_float64_without_x64_is_a_parameter_error(monkeypatch):
    import jax

    monkeypatch.setattr(jax.config, "read", lambda name: False)
    with pytest.raises(ParameterError, match="'precision'"):
        CommandFilter(FilterParams())


# ---------------------------------------------------------------- real ROS 2 nodes


def test_the_ros2_graph_tests_in_a_process_of_their_own():
    """ROS 2's DDS threads stay in the process: the tests on a real graph below run in a
    pytest of their own (tests/helpers.py: run_in_child)."""
    names = [n for n, f in globals().items() if n.startswith("test_") and
             any(m.name == "child_only" for m in getattr(f, "pytestmark", []))]  # fmt: skip
    assert len(names) == 5
    requires("rclpy", "ros2")
    run_in_child(*(f"{__file__}::{n}" for n in names))


@pytest.fixture
def ros():
    """A private rclpy context and executor; every node made with it is destroyed after."""
    rclpy = requires("rclpy", "ros2")
    from rclpy.executors import SingleThreadedExecutor

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    nodes = []

    def add(node):
        nodes.append(node)
        ex.add_node(node)
        return node

    def spin(until, timeout):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.005)
            if until():
                return True
        return until()

    yield ctx, add, spin
    for n in nodes:
        ex.remove_node(n)
        n.destroy_node()
    ex.shutdown()
    rclpy.shutdown(context=ctx)


def _overrides(params: dict):
    from rclpy.parameter import Parameter

    return [Parameter(k, value=list(v) if isinstance(v, tuple) else v) for k, v in params.items()]


def _filter_node(ctx, add, **params):
    from fscbf.ros2 import FilterNode

    node = add(FilterNode(context=ctx, parameter_overrides=_overrides(params)))
    return node


@pytest.mark.child_only
def test_sim_and_filter_nodes_drive_the_hospital_without_a_collision(ros):
    from rclpy.lifecycle import TransitionCallbackReturn

    from fscbf.ros2 import SimNode

    ctx, add, spin = ros
    sim = add(
        SimNode(
            context=ctx,
            start=(5.0, 3.2),
            goal=(5.0, 8.0),
            parameter_overrides=_overrides({"humans": 3, "seed": 1}),
        )
    )
    node = _filter_node(ctx, add, precision="float64")
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    node.trigger_activate()
    cmds = []  # every command the node computes
    command = node.core.command
    node.core.command = lambda now: cmds.append(command(now)) or cmds[-1]
    x0 = sim.world.x.copy()
    spin(lambda: sim.world.t > 5.0, timeout=30.0)
    w = sim.world
    assert sim.commands > 60  # the filter answered nearly every tick (100 ticks)
    assert np.linalg.norm(w.x[:2] - x0[:2]) > 0.5  # it drove
    assert not w.collided, (w.min_clearance, w.min_human_distance)
    assert node.rejected == 0 and node.last_command.applied == "filter"
    # the filter did filter: its rows changed the nominal input on some steps (the walls
    # and the speed limit along this route), it never passed it through blindly
    solved = [c for c in cmds if c.applied == "filter"]
    changed = [c for c in solved if np.abs([c.a, c.omega] - c.u_ref).max() > 1e-3]
    assert len(solved) > 60 and len(changed) >= 5, (len(solved), len(changed))
    # the sim's velocities carry the poses' header: where a step had both, the stamps are
    # one and the same (a step between the two messages has the poses alone, and says so)
    paired = [c for c in solved if c.stamps.get("velocities") is not None]
    assert paired and all(c.stamps["velocities"] == c.stamps["humans"] for c in paired)
    for c in solved:
        if c.stamps.get("velocities") is None:
            assert any(w.startswith("humans' velocities missing") for w in c.warnings)
    node.trigger_deactivate()


class _Driver:
    """A node that publishes the filter's inputs and records what comes back."""

    def __init__(self, ctx, add, stamped=False):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray, Twist, TwistStamped
        from nav_msgs.msg import Odometry
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import LaserScan, MultiDOFJointState

        self.node = n = add(rclpy.create_node("driver", context=ctx))
        self.odom = n.create_publisher(Odometry, "odom", 10)
        self.scan = n.create_publisher(LaserScan, "scan", qos_profile_sensor_data)
        self.humans = n.create_publisher(PoseArray, "humans", qos_profile_sensor_data)
        self.hvel = n.create_publisher(MultiDOFJointState, "humans/velocities", 10)
        twist = TwistStamped if stamped else Twist
        self.cmd = n.create_publisher(twist, "cmd_vel_smoothed", 10)
        self.out, self.state = [], []
        n.create_subscription(twist, "cmd_vel", lambda m: self.out.append((time.monotonic(), m)),
                              10)  # fmt: skip
        n.create_subscription(DiagnosticArray, "fscbf/state", self.state.append, 10)
        from visualization_msgs.msg import MarkerArray

        self.markers = []
        n.create_subscription(MarkerArray, "fscbf/markers", self.markers.append, 10)

    def inputs(self, x, ranges, humans, vel, odom_x=None, stamp=(0, 0), vel_stamp=None):
        """Odometry, a scan, the humans' poses stamped `stamp` (sec, nanosec) and their
        velocities (a MultiDOFJointState stamped `vel_stamp`, default `stamp`)."""
        from geometry_msgs.msg import Pose, PoseArray, Twist
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import LaserScan, MultiDOFJointState

        o = Odometry()
        o.header.frame_id, o.child_frame_id = "odom", "base_link"
        ox = x if odom_x is None else odom_x
        o.pose.pose.position.x, o.pose.pose.position.y = float(ox[0]), float(ox[1])
        o.pose.pose.orientation.z = math.sin(ox[2] / 2)
        o.pose.pose.orientation.w = math.cos(ox[2] / 2)
        o.twist.twist.linear.x = float(ox[3])
        self.odom.publish(o)
        s = LaserScan()
        s.header.frame_id = "base_link"
        s.angle_min, s.angle_increment = AMIN, float(np.deg2rad(1.0))  # float32 fields
        s.range_min, s.range_max = 0.12, 3.5
        s.ranges = [float(r) for r in ranges]
        self.scan.publish(s)
        a = PoseArray()
        a.header.frame_id = "odom"
        a.header.stamp.sec, a.header.stamp.nanosec = stamp
        for hx, hy in humans:
            q = Pose()
            q.position.x, q.position.y = float(hx), float(hy)
            a.poses.append(q)
        self.humans.publish(a)
        m = MultiDOFJointState()
        m.header.frame_id = "odom"
        m.header.stamp.sec, m.header.stamp.nanosec = stamp if vel_stamp is None else vel_stamp
        for vx, vy in vel.reshape(-1, 2):
            t = Twist()
            t.linear.x, t.linear.y = float(vx), float(vy)
            m.twist.append(t)
        self.hvel.publish(m)

    def nominal(self, v, omega):
        from geometry_msgs.msg import Twist

        t = Twist()
        t.linear.x, t.angular.z = float(v), float(omega)
        self.cmd.publish(t)
        return time.monotonic()

    def values(self, k=-1):
        return {kv.key: kv.value for kv in self.state[k].status[0].values}


@pytest.mark.child_only
def test_filter_node_publishes_the_library_controller_and_survives_faults(ros):
    from rclpy.lifecycle import TransitionCallbackReturn

    ctx, add, spin = ros
    node = _filter_node(ctx, add, precision="float64", velocity_feedback="closed_loop")
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    node.trigger_activate()
    drv = _Driver(ctx, add)
    p = node.params
    ctrl = library_filter(p)
    rng = np.random.default_rng(5)
    ranges, x, humans, vel = scene_inputs(rng)
    x[3] = 0.15
    # the yaw as it arrives: through the odometry's quaternion
    x[2] = math.atan2(2 * math.sin(x[2] / 2) * math.cos(x[2] / 2), 1 - 2 * math.sin(x[2] / 2) ** 2)
    step = eqx.filter_jit(ctrl.step)

    def connected():
        drv.inputs(x, ranges, humans, vel)
        spin(lambda: False, 0.02)
        return (
            node.core._odom is not None
            and node.core.obstacles.latest is not None
            and node.core.people.latest is not None
            and node.core.people.latest_velocities is not None
        )

    assert spin(connected, timeout=10.0)
    # the same numbers as the library's controller on the same state (closed loop: v from
    # odometry), warm-started along the steps exactly as the node's
    state = ctrl.init(0.0, jnp.asarray(x), expected_env(p, ranges, x, humans, vel, f32=True))
    for k in range(3):
        v_ref, omega_ref = 0.2 + 0.02 * k, -0.4 + 0.3 * k
        drv.inputs(x, ranges, humans, vel)
        spin(lambda: False, 0.05)
        n_out = len(drv.out)
        drv.nominal(v_ref, omega_ref)

        def answer(n=n_out):  # the filter's answer (the watchdog's zeros come and go before)
            return next((m for _, m in drv.out[n:] if (m.linear.x, m.angular.z) != (0, 0)), None)

        assert spin(lambda: answer() is not None, timeout=5.0)
        got = answer()
        env = expected_env(p, ranges, x, humans, vel, f32=True)
        u_ref = jnp.asarray([p.nominal_gain * (v_ref - x[3]), omega_ref])
        res, state = step(state, 0.0, jnp.asarray(x), env, u_ref)
        assert int(res.status) == 0
        u = np.asarray(res.u)
        v = np.clip(x[3] + u[0] / p.rate, -p.max_speed, p.max_speed)
        np.testing.assert_allclose([got.linear.x, got.angular.z], [v, u[1]], rtol=1e-12, atol=1e-12)
    spin(lambda: drv.values()["step_status"] == "SOLVED", timeout=2.0)
    vals = drv.values()
    assert vals["applied"] == "filter" and float(vals["volume"]) > 0
    assert float(vals["chebyshev_margin"]) > 0 and float(vals["step_time_us"]) > 0
    # the markers: the feasible polygon (closed, its area the state's volume, at
    # marker_scale m per unit), the two inputs, the live obstacle and human centres
    assert spin(lambda: len(drv.markers) >= len(drv.state), timeout=2.0)
    poly, inputs, points = drv.markers[-1].markers
    V = np.array([[q.x, q.y] for q in poly.points]) / p.marker_scale
    assert poly.header.frame_id == "base_link" and np.allclose(V[0], V[-1])
    area = 0.5 * np.sum(V[:-1, 0] * V[1:, 1] - V[1:, 0] * V[:-1, 1])
    np.testing.assert_allclose(area, float(vals["volume"]), rtol=1e-6)
    assert np.allclose([inputs.points[0].x / p.marker_scale, inputs.points[0].y / p.marker_scale],
                       [float(vals["a"]), float(vals["omega"])], atol=1e-9)  # fmt: skip
    env = expected_env(p, ranges, x, humans, vel, f32=True)
    live = np.concatenate([np.asarray(env[g].positions)[np.asarray(env[g].active)]
                           for g in ("hits", "humans")])  # fmt: skip
    np.testing.assert_allclose([[q.x, q.y] for q in points.points], live, atol=1e-9)
    assert points.header.frame_id == "odom"
    # NaN odometry and an empty scan: rejected, counted, the node keeps filtering
    bad = x.copy()
    bad[0] = np.nan
    drv.inputs(x, ranges, humans, vel, odom_x=bad)
    assert spin(lambda: node.rejected >= 1, timeout=5.0)
    drv.scan.publish(_empty_scan())
    assert spin(lambda: node.rejected >= 2, timeout=5.0)
    assert "empty scan" in node.last_rejection
    drv.inputs(x, ranges, humans, vel)
    t_last = time.monotonic()  # the last odometry, scan and humans
    spin(lambda: False, 0.05)
    n_out = len(drv.out)
    drv.nominal(0.2, 0.0)
    assert spin(lambda: len(drv.out) > n_out, timeout=5.0)
    assert drv.out[-1][1].linear.x > 0 and node.last_command.applied == "filter"
    # the watchdog: no more odometry -> zero velocity within one period after the timeout
    drv.scan.publish(_empty_scan())  # (still rejected; the last good scan ages as well)

    def stopped():
        drv.nominal(0.2, 0.0)  # the planner keeps commanding
        return bool(drv.state) and "odometry is" in drv.values()["reason"]

    assert spin(stopped, timeout=5.0)
    first_zero = next(t for t, m in drv.out if t > t_last
                      and m.linear.x == 0.0 and m.angular.z == 0.0)  # fmt: skip
    # (the filter received the odometry after t_last, so "late" is measured generously)
    assert p.source_timeout <= first_zero - t_last <= p.source_timeout + 1.0 / p.rate + JITTER
    assert node.last_command.applied == "stop"
    assert drv.state[-1].status[0].level == b"\x02"
    # the watchdog timer alone: every input stops (the planner too), and zero velocity
    # comes from the timer within one period after the timeout
    drv.inputs(x, ranges, humans, vel)
    drv.nominal(0.2, 0.0)
    spin(lambda: False, 0.1)
    drv.inputs(x, ranges, humans, vel)
    t_last = time.monotonic()
    drv.nominal(0.2, 0.0)
    assert spin(lambda: node.last_command.applied == "filter", timeout=2.0)
    n_out = len(drv.out)
    assert spin(lambda: any(t > t_last + p.source_timeout for t, _ in drv.out[n_out:]),
                timeout=3.0)  # fmt: skip
    t_zero = next(t for t, m in drv.out[n_out:] if t > t_last + p.source_timeout - 0.05
                  and (m.linear.x, m.angular.z) == (0.0, 0.0))  # fmt: skip
    assert t_zero - t_last <= p.source_timeout + 1.0 / p.rate + JITTER
    assert "old" in node.last_command.reason
    # deactivating publishes a last zero command
    n_out = len(drv.out)
    node.trigger_deactivate()
    spin(lambda: len(drv.out) > n_out, timeout=2.0)
    assert drv.out[-1][1].linear.x == 0.0


def _empty_scan():
    from sensor_msgs.msg import LaserScan

    s = LaserScan()
    s.header.frame_id = "base_link"
    s.angle_increment, s.range_max = 0.1, 3.5
    return s


@pytest.mark.child_only
def test_configure_fails_on_a_bad_parameter_and_the_node_lives_on(ros):
    from rclpy.lifecycle import TransitionCallbackReturn

    ctx, add, _ = ros
    node = _filter_node(ctx, add, controller="mpc")
    assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
    assert node.core is None


@pytest.mark.child_only
def test_stamped_commands_answer_with_the_nominal_stamp(ros):
    from geometry_msgs.msg import TwistStamped

    ctx, add, spin = ros
    node = _filter_node(ctx, add, controller="cbf-qp", enable_stamped_cmd_vel=True,
                        use_humans=False)  # fmt: skip
    node.trigger_configure()
    node.trigger_activate()
    drv = _Driver(ctx, add, stamped=True)
    x = np.array([0.0, 0.0, 0.0, 0.1])

    def answered():
        drv.inputs(x, np.full(360, np.inf), np.zeros((0, 2)), np.zeros((0, 2)))
        msg = TwistStamped()
        msg.header.stamp.sec, msg.header.stamp.nanosec = 7, 42
        msg.twist.linear.x = 0.2
        drv.cmd.publish(msg)
        spin(lambda: False, 0.02)
        return any(m.header.stamp.sec == 7 and m.twist.linear.x > 0 for _, m in drv.out)

    assert spin(answered, timeout=10.0)
    m = next(m for _, m in drv.out if m.header.stamp.sec == 7 and m.twist.linear.x > 0)
    assert m.header.stamp.nanosec == 42 and m.header.frame_id == "base_link"


@pytest.mark.child_only
def test_the_node_pairs_velocities_by_stamp_and_reports_its_inputs(ros):
    """On a real graph: a `MultiDOFJointState` with the poses' stamp is used, one of
    another stamp is missing (said in the state), one in another frame or with a name per
    twist wrong is rejected by reason; a replayed odometry message is refused; with
    `report_inputs` the state carries what each step used, exactly."""
    import json

    from fscbf.ros2._filter_node import INPUT_KEYS, STATE_KEYS

    ctx, add, spin = ros
    node = _filter_node(ctx, add, controller="cbf-qp", precision="float64", report_inputs=True)
    node.trigger_configure()
    node.trigger_activate()
    drv = _Driver(ctx, add)
    ranges, x, humans, vel = scene_inputs(np.random.default_rng(3))

    stamps = iter(range(1, 10**6))  # the humans' stamps (s): each one new

    def connected():
        drv.inputs(x, ranges, humans, vel, stamp=(next(stamps), 0))
        spin(lambda: False, 0.02)
        return node.core._odom is not None and node.core.people.latest_velocities is not None

    def answer(stamp, vel_stamp=None):
        """The state of the step after inputs stamped `stamp` (sec, 0)."""
        n = len(drv.state)
        drv.inputs(x, ranges, humans, vel, stamp=(stamp, 0), vel_stamp=vel_stamp)
        spin(lambda: False, 0.05)
        drv.nominal(0.2, 0.0)

        def done():
            return [v for k in range(n, len(drv.state))
                    if (v := drv.values(k))["applied"] == "filter"]  # fmt: skip

        assert spin(lambda: bool(done()), timeout=5.0)
        return done()[0]

    assert spin(connected, timeout=10.0)
    next(stamps)
    vals = answer(next(stamps))
    assert list(vals) == [*STATE_KEYS, *INPUT_KEYS]
    used = json.loads(vals["input_stamps"])
    assert used["humans"] == used["velocities"] > 0 and vals["warnings"] == ""
    got_x = json.loads(vals["x"])
    assert got_x[:2] == [float(x[0]), float(x[1])] and json.loads(vals["dt"]) > 0
    warm = json.loads(vals["warm_start"])
    assert set(warm) == {"u", "active", "fs_active", "basis", "status", "steps"}
    seq = int(vals["seq"])
    # velocities of another instant: missing, the humans standing still, said so
    sec = next(stamps)
    vals = answer(sec, vel_stamp=(sec, 500_000_000))
    assert json.loads(vals["input_stamps"])["velocities"] is None
    missing = "humans' velocities missing (none stamped within humans_stamp_tolerance"
    assert missing in vals["warnings"]
    assert int(vals["seq"]) > seq
    # rejected by reason: another frame, a name per twist wrong, a replayed odometry
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import MultiDOFJointState

    m = MultiDOFJointState()
    m.header.frame_id = "map"
    m.twist = [Twist()]
    drv.hvel.publish(m)
    m = MultiDOFJointState()
    m.header.frame_id = "odom"
    m.joint_names, m.twist = ["a", "b"], [Twist()]
    drv.hvel.publish(m)
    for sec in (9, 8):
        o = Odometry()
        o.header.frame_id, o.child_frame_id = "odom", "base_link"
        o.header.stamp.sec = sec
        o.pose.pose.orientation.w = 1.0
        drv.odom.publish(o)
        spin(lambda: False, 0.05)
    drv.nominal(0.2, 0.0)
    assert spin(lambda: len(json.loads(drv.values()["rejections"])) >= 3, timeout=5.0)
    assert json.loads(drv.values()["rejections"]) == {
        "velocities: humans' velocities in frame '…', expected world_frame '…'": 1,
        "velocities: humans' velocities: # twists for # joint_names (one twist per name, "
        "or no names)": 1,
        "odometry: odometry stamped #, not after the last accepted # (late, out of order or "
        "repeated)": 1,
    }
    assert node.rejected == 3
