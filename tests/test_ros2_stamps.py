"""fscbf.ros2: the humans' velocities paired with their poses by header stamp, and every
input ordered by its stamps (issue 27, item 4).

A tracker publishes the humans' poses (`PoseArray`) and their velocities (a
`MultiDOFJointState`) as two messages; pairing them by index across the two mislabels
velocities when the tracker reorders its humans between them. The filter takes velocities
only with the poses' stamp (within `humans_stamp_tolerance`) and count, otherwise the
humans are standing still and the report says why. These tests need no ROS graph: the
source (:class:`HumansSource`) and the node's logic (:class:`CommandFilter`) directly.
"""

import math

import numpy as np
import pytest

from fscbf.ros2 import CommandFilter, FilterParams, ParameterError
from fscbf.ros2._sources import HumansSource, out_of_order, stamp_text

S = 1_700_000_000 * 10**9 + 250_000_000  # a header stamp (ns)
MS = 10**6
X = np.array([0.0, 0.0, 0.0, 0.0])  # the robot at the origin
# three humans nearer and nearer the robot, so the reading's order (nearest first) is the
# reverse of the message's
POS = np.array([[3.0, 0.0], [0.0, 2.0], [-1.0, 0.0]])
VEL = np.array([[0.1, 0.2], [0.3, -0.4], [-0.5, 0.6]])


def _source(**kw) -> HumansSource:
    return HumansSource(FilterParams(**kw))


def _velocities(src: HumansSource, x=X, now=0.0):
    """The reading's velocities in the message's order, the stamp used, and the notes."""
    r = src.reading(x, now)
    vel = np.full((len(POS), 2), np.nan)
    for k, i in enumerate(r.members):
        if i >= 0:
            vel[i] = r.velocities[k]
    return vel, dict(r.used)["velocities"], r.notes


def test_velocities_with_the_poses_stamp_and_count_are_used():
    src = _source()
    assert src.accept(0.0, "odom", POS, S) is None
    assert src.accept_velocities(0.0, VEL, S, "odom") is None
    vel, used, notes = _velocities(src)
    np.testing.assert_array_equal(vel, VEL)
    assert used == S and notes == ()
    # within the tolerance (1 ms) either side, the boundary included
    for d in (-MS, MS // 2, MS):
        src = _source()
        src.accept(0.0, "odom", POS, S)
        src.accept_velocities(0.0, VEL, S + d, "odom")
        vel, used, notes = _velocities(src)
        np.testing.assert_array_equal(vel, VEL)
        assert used == S + d and notes == ()


@pytest.mark.parametrize("offset", [MS + 1, -MS - 1, 20 * MS])
def test_velocities_of_another_stamp_are_missing_and_the_report_says_why(offset):
    src = _source()
    src.accept(0.0, "odom", POS, S)
    src.accept_velocities(0.0, VEL, S + offset, "odom")
    vel, used, notes = _velocities(src)
    np.testing.assert_array_equal(vel, 0.0)  # standing still
    assert used is None
    assert notes == (
        "humans' velocities missing (none stamped within humans_stamp_tolerance 0.001 s "
        f"of the poses' {stamp_text(S)}; nearest {stamp_text(S + offset)}): taken as "
        "standing still",
    )


def test_a_tolerance_of_zero_takes_the_exact_stamp_only():
    src = _source(humans_stamp_tolerance=0.0)
    src.accept(0.0, "odom", POS, S)
    src.accept_velocities(0.0, VEL, S + 1, "odom")
    assert _velocities(src)[1] is None
    src.accept_velocities(0.0, VEL, S, "odom")
    assert _velocities(src)[1] == S


def test_velocities_of_another_count_are_missing_unless_one_of_the_stamp_fits():
    src = _source()
    src.accept(0.0, "odom", POS, S)
    src.accept_velocities(0.0, VEL[:2], S, "odom")
    vel, used, notes = _velocities(src)
    assert used is None and np.all(vel == 0.0)
    assert notes[0].startswith(f"humans' velocities missing (2 stamped {stamp_text(S)} for 3")
    # a second message of the same stamp with the poses' count: that one is theirs,
    # whichever came last
    src.accept_velocities(0.0, VEL, S, "odom")
    src.accept_velocities(0.0, VEL[:1], S, "odom")
    vel, used, notes = _velocities(src)
    np.testing.assert_array_equal(vel, VEL)
    assert used == S and notes == ()


def test_velocities_in_another_frame_are_rejected_and_so_missing():
    src = _source()
    src.accept(0.0, "odom", POS, S)
    why = src.accept_velocities(0.0, VEL, S, "map")
    assert why == "humans' velocities in frame 'map', expected world_frame 'odom'"
    _vel, used, notes = _velocities(src)
    assert used is None and "none received within source_timeout" in notes[0]
    # non-finite velocities are rejected too
    bad = VEL.copy()
    bad[1, 0] = math.nan
    assert "finite" in src.accept_velocities(0.0, bad, S, "odom")
    assert _velocities(src)[1] is None


def test_a_tracker_that_reorders_between_messages_is_paired_by_stamp_not_by_index():
    """The tracker publishes S's velocities, then the next instant's in a new order, then
    S's poses (late). By index the latest velocities would label the wrong humans; by
    stamp every human gets its own."""
    perm = [2, 0, 1]
    src = _source()
    assert src.accept_velocities(0.00, VEL, S, "odom") is None
    assert src.accept_velocities(0.01, VEL[perm], S + 10 * MS, "odom") is None
    assert src.accept(0.02, "odom", POS, S) is None
    vel, used, notes = _velocities(src, now=0.02)
    np.testing.assert_array_equal(vel, VEL)
    assert used == S and notes == ()
    # the poses of the next instant (in the new order) then find theirs
    assert src.accept(0.03, "odom", POS[perm], S + 10 * MS) is None
    r = src.reading(X, 0.03)
    for k, i in enumerate(r.members):
        if i >= 0:
            np.testing.assert_array_equal(r.velocities[k], VEL[perm][i])
    # the legacy pairing by arrival mislabels exactly this case
    old = _source(humans_velocity_format="unstamped")
    old.accept_velocities(0.00, VEL.reshape(-1), 0, None)
    old.accept_velocities(0.01, VEL[perm].reshape(-1), 0, None)
    old.accept(0.02, "odom", POS, S)
    vel, _, notes = _velocities(old, now=0.02)
    np.testing.assert_array_equal(vel, VEL[perm])  # human 0 got human 2's velocity
    assert notes == ()


def test_poses_before_their_velocities_pair_once_these_arrive():
    src = _source()
    src.accept_velocities(0.0, VEL, S - 10 * MS, "odom")  # the previous instant's
    src.accept(0.01, "odom", POS, S)
    vel, used, notes = _velocities(src, now=0.01)
    assert used is None and "nearest " + stamp_text(S - 10 * MS) in notes[0]
    src.accept_velocities(0.011, VEL, S, "odom")
    vel, used, notes = _velocities(src, now=0.011)
    np.testing.assert_array_equal(vel, VEL)
    assert used == S


def test_velocities_older_than_source_timeout_are_forgotten():
    src = _source()
    src.accept_velocities(0.0, VEL, S, "odom")
    src.accept(0.4, "odom", POS, S)
    assert _velocities(src, now=0.5)[1] == S
    _vel, used, notes = _velocities(src, now=0.51)
    assert used is None and "none received within source_timeout 0.5 s" in notes[0]
    # and the buffer keeps at most KEEP messages
    for k in range(HumansSource.KEEP + 10):
        src.accept_velocities(0.6, VEL, S + k, "odom")
    assert len(src.velocities) == HumansSource.KEEP


def test_unstamped_velocities_pair_by_arrival_with_the_poses_count():
    src = _source(humans_velocity_format="unstamped")
    src.accept(0.0, "odom", POS, S)
    assert src.accept_velocities(0.0, VEL.reshape(-1)) is None  # no header: frame None
    vel, used, notes = _velocities(src)
    np.testing.assert_array_equal(vel, VEL)
    assert used == 0 and notes == ()
    assert "(vx, vy) pairs; got 5 numbers" in src.accept_velocities(0.0, np.zeros(5))
    src.accept_velocities(0.0, VEL[:2].reshape(-1))  # the latest: of another count
    vel, used, notes = _velocities(src)
    assert used is None and notes[0].startswith("humans' velocities missing (2 for 3 humans)")


def test_out_of_order_refuses_late_and_repeated_stamps_while_the_last_is_fresh():
    last = (10.0, S)
    assert out_of_order("scan", 10.1, S + 1, last, 0.5) is None
    why = out_of_order("scan", 10.1, S, last, 0.5)
    assert why == (
        f"scan stamped {stamp_text(S)}, not after the last accepted {stamp_text(S)} "
        "(late, out of order or repeated)"
    )
    assert out_of_order("scan", 10.1, S - MS, last, 0.5) is not None
    # no stamp, nothing before, or the last one stale: taken
    assert out_of_order("scan", 10.1, 0, last, 0.5) is None
    assert out_of_order("scan", 10.1, S - MS, None, 0.5) is None
    assert out_of_order("scan", 10.6, S - MS, last, 0.5) is None
    assert out_of_order("scan", 10.1, S - MS, (10.0, 0), 0.5) is None


@pytest.mark.parametrize(
    "text, name",
    [
        ("humans_stamp_tolerance: -0.001", "humans_stamp_tolerance"),
        # pairs are looked for among the velocities of the last source_timeout
        ("humans_stamp_tolerance: 0.6", "humans_stamp_tolerance"),
        ("humans_stamp_tolerance: .nan", "humans_stamp_tolerance"),
        ("humans_velocity_format: by_index", "humans_velocity_format"),
        ("report_inputs: 1", "report_inputs"),
    ],
)
def test_a_bad_stamp_parameter_is_refused_by_name(tmp_path, text, name):
    f = tmp_path / "p.yaml"
    f.write_text(f"fscbf_filter:\n  ros__parameters:\n    {text}\n")
    with pytest.raises(ParameterError, match=rf"p\.yaml: parameter '{name}'"):
        FilterParams.from_yaml(f)
    for ok in ("humans_stamp_tolerance: 0.0", "humans_stamp_tolerance: 0.5"):
        f.write_text(f"fscbf_filter:\n  ros__parameters:\n    {ok}\n")
        FilterParams.from_yaml(f)


# ---------------------------------------------------------------- the node's logic


@pytest.fixture(scope="module")
def shared():
    # the CBF-QP: the same inputs as the FS-CBF-QP's, compiled faster; one filter for the
    # module, each test on its own stretch of time (receive clock and stamps), later than
    # any other test's, so that none sees another's inputs as fresh
    return CommandFilter(FilterParams(controller="cbf-qp", precision="float64")), [0.0]


@pytest.fixture
def cf(shared):
    f, clock = shared
    clock[0] += 100.0
    return f, clock[0], S + round(clock[0] * 1e9)


def _feed(f, now, stamp, vel_stamp, vel=VEL):
    ranges = np.full(360, 2.0)
    assert f.odometry(now, "odom", "base_link", *X, stamp=stamp) is None
    assert f.scan(now, "base_link", ranges, 0.004, np.deg2rad(1.0), 0.12, 3.5, stamp=stamp) is None
    assert f.humans(now, "odom", POS, stamp) is None
    assert f.human_velocities(now, vel, vel_stamp, "odom") is None
    assert f.nominal(now, 0.2, 0.1, stamp) is None


@pytest.mark.slow  # a compiled CommandFilter (~12 s); the source logic above is default
def test_a_command_names_the_messages_it_used_and_what_was_missing(cf):
    f, t0, s0 = cf
    _feed(f, t0, s0, s0)
    cmd = f.command(t0)
    assert cmd.applied == "filter" and cmd.warnings == []
    assert cmd.stamps == dict(odom=s0, scan=s0, humans=s0, velocities=s0, nominal=s0)
    env, _, _, slots = f.scene(cmd.x)
    live = np.asarray(env["humans"].active)
    got = np.asarray(env["humans"].velocities)[live]
    np.testing.assert_array_equal(got, VEL[np.asarray(slots)[live]])
    assert live.sum() == 3 and np.abs(got).min() > 0  # not a vacuous comparison
    assert cmd.dt == 1.0 / f.params.rate and cmd.warm is not None
    steps = int(cmd.warm.steps)
    # the velocities of another instant: the humans stand still, the report says so
    _feed(f, t0 + 0.01, s0 + 10 * MS, s0 + 5 * MS)
    cmd = f.command(t0 + 0.01)
    assert cmd.applied == "filter" and cmd.level == 1
    assert cmd.stamps["velocities"] is None and cmd.stamps["humans"] == s0 + 10 * MS
    assert cmd.warnings[0].startswith("humans' velocities missing (none stamped within")
    env, _, _, _ = f.scene(cmd.x)
    assert not np.asarray(env["humans"].velocities).any()
    # the step started from the previous one's state (its warm start)
    assert int(cmd.warm.steps) == steps + 1


@pytest.mark.slow  # a compiled CommandFilter (~12 s); the source logic above is default
def test_replayed_inputs_are_rejected_and_do_not_keep_the_robot_going(cf):
    f, t0, s0 = cf
    _feed(f, t0, s0 + 100 * MS, s0 + 100 * MS)
    assert f.command(t0).applied == "filter"
    # a replay of an older instant, 0.4 s later: refused, so the inputs age as they are
    t, old = t0 + 0.4, s0 + 50 * MS
    assert "odometry stamped" in f.odometry(t, "odom", "base_link", *X, stamp=old)
    scan = (np.full(360, 2.0), 0.004, np.deg2rad(1.0), 0.12, 3.5)
    assert "scan stamped" in f.scan(t, "base_link", *scan, stamp=old)
    assert "humans stamped" in f.humans(t, "odom", POS, old)
    assert "nominal command stamped" in f.nominal(t, 0.2, 0.1, old)
    assert "late, out of order or repeated" in f.nominal(t, 0.2, 0.1, s0 + 100 * MS)
    assert f.watchdog(t0 + 0.5) is None
    stop = f.watchdog(t0 + 0.51)
    assert stop is not None and "odometry is 0.51 s old" in stop.reason
    # once the last accepted ones are stale, a source that restarted is taken again
    _feed(f, t0 + 0.6, s0, s0)
    assert f.command(t0 + 0.6).applied == "filter"


def test_rejection_kinds_drop_numbers_and_quoted_names_not_apostrophes():
    from fscbf.ros2._sources import rejection_kind

    assert rejection_kind("humans' velocities in frame 'map', expected world_frame 'odom'") == (
        "humans' velocities in frame '…', expected world_frame '…'"
    )
    why = (
        "odometry stamped 12.000000500, not after the last accepted 12.000000600 (late, "
        "out of order or repeated)"
    )
    assert rejection_kind(why) == (
        "odometry stamped #, not after the last accepted # (late, out of order or repeated)"
    )
    assert rejection_kind("scan in frame 'a b', expected \"x\"; float32 nan") == (
        "scan in frame '…', expected '…'; float32 #"
    )
    # signed numbers, inf and nan alike (one kind, whatever the values' signs)
    assert rejection_kind("(v, omega) = (-inf, 1e+300)") == rejection_kind("(v, omega) = (nan, -2)")
