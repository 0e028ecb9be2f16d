"""The marker geometry (ROS-free) and its message form."""

from __future__ import annotations

import math

import numpy as np
import pytest

from carry_follower.io import markers as mk


BAND = (0.45, 0.5, 0.55)


def _specs(**kw):
    args = dict(leader_xy=(1.0, 2.0), follower_xy=(1.0, 1.5), band=BAND,
                distance=0.5,
                follower_pred=np.array([[1.0, 1.6], [1.0, 1.7]]),
                leader_pred=np.array([[1.0, 2.1], [1.0, 2.2]]))
    args.update(kw)
    return mk.step_markers(**args)


def test_three_kinds_rings_at_the_band_around_the_leader():
    specs = _specs()
    assert {s.ns for s in specs} == set(mk.KINDS)
    rings = [s for s in specs if s.ns == mk.NS_BAND]
    assert [s.id for s in rings] == [0, 1, 2]
    for s, r in zip(rings, BAND):
        assert s.position[:2] == (1.0, 2.0)
        radii = np.hypot(s.points[:, 0], s.points[:, 1])
        np.testing.assert_allclose(radii, r, rtol=0, atol=1e-12)
        assert np.array_equal(s.points[0], s.points[-1])  # closed
        assert s.kind == "line_strip"


def test_paths_start_at_the_robots_and_follow_the_predictions():
    specs = {(s.ns, s.id): s for s in _specs()}
    f, lead = specs[(mk.NS_PREDICTED, 0)], specs[(mk.NS_PREDICTED, 1)]
    np.testing.assert_array_equal(f.points[:, :2],
                                  [[1.0, 1.5], [1.0, 1.6], [1.0, 1.7]])
    np.testing.assert_array_equal(lead.points[:, :2],
                                  [[1.0, 2.0], [1.0, 2.1], [1.0, 2.2]])
    assert not f.delete and not lead.delete


def test_a_failed_plan_deletes_the_follower_path():
    specs = {(s.ns, s.id): s for s in _specs(
        follower_pred=np.full((2, 2), math.nan))}
    assert specs[(mk.NS_PREDICTED, 0)].delete
    assert not specs[(mk.NS_PREDICTED, 1)].delete
    specs = {(s.ns, s.id): s for s in _specs(follower_pred=None)}
    assert specs[(mk.NS_PREDICTED, 0)].delete


@pytest.mark.parametrize("d, color", [
    (0.5, mk.GOOD), (0.52, mk.GOOD), (0.53, mk.TIGHT), (0.54, mk.TIGHT), (0.46, mk.TIGHT),
    (0.56, mk.OUTSIDE), (0.44, mk.OUTSIDE), (math.nan, mk.OUTSIDE)])
def test_distance_text_is_coloured_by_margin(d, color):
    text = [s for s in _specs(distance=d) if s.ns == mk.NS_DISTANCE][0]
    assert text.color == color
    assert text.kind == "text"
    if math.isfinite(d):
        assert f"{d:.3f}" in text.text
    # above the midpoint between the robots
    assert text.position[:2] == (1.0, 1.75)


def test_ring_points_are_cached_and_frozen():
    a = mk.ring_points(0.5)
    assert a is mk.ring_points(0.5)
    with pytest.raises(ValueError):
        a[0, 0] = 1.0


@pytest.mark.parametrize("rate, ts, every", [(10.0, 0.05, 2), (20.0, 0.05, 1),
                                             (10.0, 0.01, 10),
                                             (100.0, 0.05, 1), (4.0, 0.05, 5)])
def test_throttle_marks_every_nth_step(rate, ts, every):
    th = mk.MarkerThrottle(rate, ts)
    ts_ns = int(round(ts * 1e9))
    marked = [k for k in range(40) if th.due(k * ts_ns)]
    assert marked == list(range(0, 40, every))


def test_throttle_off_and_bad_rate():
    assert not mk.MarkerThrottle(0.0, 0.05).due(0)
    with pytest.raises(ValueError, match="markers_rate"):
        mk.MarkerThrottle(-1.0, 0.05)


def test_message_form():
    from visualization_msgs.msg import Marker

    from carry_follower.ros.markers import MarkerConverter
    conv = MarkerConverter("map")
    specs = _specs(follower_pred=None)
    msg = conv.to_msg(specs, 1_500_000_000)
    assert len(msg.markers) == len(specs)
    for m, s in zip(msg.markers, specs):
        assert m.header.frame_id == "map"
        assert (m.header.stamp.sec, m.header.stamp.nanosec) == (1, 500000000)
        assert (m.ns, m.id) == (s.ns, s.id)
        if s.delete:
            assert m.action == Marker.DELETE
        elif s.kind == "text":
            assert m.type == Marker.TEXT_VIEW_FACING and m.text == s.text
        else:
            assert m.type == Marker.LINE_STRIP
            assert len(m.points) == len(s.points)
            assert m.points[1].x == pytest.approx(s.points[1, 0])
    # the ring's points are built once and reused
    again = conv.to_msg(specs, 2_000_000_000)
    assert again.markers[0].points[3] == msg.markers[0].points[3]
    assert conv.delete_all(0).markers[0].action == Marker.DELETEALL


@pytest.mark.parametrize("seed", range(12))
def test_cdr_form_is_what_rclpy_sends(seed):
    """``to_cdr`` against rclpy's serialization of ``to_msg``: the same
    length and the same message read back (rclpy leaves its alignment
    padding unset, so the padding bytes alone may differ)."""
    from rclpy.serialization import deserialize_message, serialize_message
    from visualization_msgs.msg import MarkerArray

    from carry_follower.ros.markers import MarkerConverter
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 60))
    fpred = rng.normal(size=(n, 2)) if seed % 3 else None
    lpred = rng.normal(size=(n, 2)) if seed % 4 else \
        np.full((n, 2), np.nan)
    dist = float(rng.uniform(0.3, 0.7)) if seed % 5 else float("nan")
    specs = mk.step_markers(rng.normal(size=2), rng.normal(size=2),
                            (0.45, 0.5, 0.55), dist, fpred, lpred,
                            segments=int(rng.integers(3, 80)))
    conv = MarkerConverter("odom" if seed % 2 else "a_longer_frame")
    stamp = int(rng.integers(0, 2 ** 40))
    ours = conv.to_cdr(specs, stamp)
    theirs = serialize_message(conv.to_msg(specs, stamp))
    assert len(ours) == len(theirs)
    assert deserialize_message(ours, MarkerArray) == \
        deserialize_message(theirs, MarkerArray)
