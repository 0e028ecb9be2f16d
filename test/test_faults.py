"""Fault channels: spec validation, seeded determinism, each fault's effect."""

import numpy as np
import pytest

from carry_follower.simulation.faults import (Channel, DeliveryQueue, FaultChannels,
                                   FaultSpec, FaultSpecError, State,
                                   StreamFaults, input_overrides, load_faults,
                                   spec_from_mapping)
from carry_follower.control.inputs import InputConditioner
from carry_follower.params import load_config

MS = 1_000_000


def _states(n, period_ns=5 * MS):
    return [State(i * period_ns, np.array([0.01 * i, 0.0, 0.0]),
                  np.array([0.5, 0.0])) for i in range(n)]


def _run(ch, msgs):
    out = []
    for m in msgs:
        out += ch.send(m.stamp_ns, m, m.stamp_ns)
    return out


# -- spec ---------------------------------------------------------------------

def test_spec_from_yaml_file(tmp_path):
    p = tmp_path / "f.yaml"
    p.write_text("seed: 7\nleader_odom: {drop: 0.1, delay: 0.05, "
                 "pose_bias: [0.01, 0, 0]}\nwheel_torques: {delay: 0.05}\n")
    spec = load_faults(p)
    assert spec.seed == 7
    assert spec.leader_odom.drop == 0.1 and spec.leader_odom.delay == 0.05
    assert spec.leader_odom.pose_bias == (0.01, 0.0, 0.0)
    assert spec.wheel_torques.delay == 0.05
    assert spec.follower_odom == StreamFaults()
    assert spec.active and not FaultSpec().active
    assert spec_from_mapping(spec.to_mapping()) == spec


@pytest.mark.parametrize("data, needle", [
    ({"leader_odom": {"drop": 1.5}}, "leader_odom.drop = 1.5: must be <= 1"),
    ({"leader_odom": {"delay": -0.1}}, "leader_odom.delay = -0.1: must be >= 0"),
    ({"leader_odom": {"drop": "x"}}, "leader_odom.drop = 'x': must be a finite"),
    ({"leader_odom": {"pose_noise": float("nan")}}, "must be a finite number"),
    ({"leader_odom": {"pose_bias": [0, 0]}}, "leader_odom.pose_bias = [0, 0]"),
    ({"leader_odom": {"jitter": 0.1}}, "leader_odom.jitter: unknown fault"),
    ({"wheel_torques": {"pose_noise": 0.1}}, "wheel_torques.pose_noise: "
                                             "unknown fault"),
    ({"leader": {}}, "leader: unknown key"),
    ({"seed": -1}, "seed = -1: must be an integer >= 0"),
    ({"follower_odom": 3}, "follower_odom = 3: must be a mapping"),
])
def test_bad_spec_names_key_value_and_rule(data, needle):
    with pytest.raises(FaultSpecError, match=None) as exc:
        spec_from_mapping(data)
    assert needle in str(exc.value)


def test_bad_spec_file_named(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("leader_odom: {drop: 2}\n")
    with pytest.raises(FaultSpecError) as exc:
        load_faults(p)
    assert str(p) in str(exc.value) and "leader_odom.drop = 2" in str(exc.value)


def test_input_overrides_declare_the_noise():
    spec = spec_from_mapping({"leader_odom": {"pose_noise": 0.005},
                              "follower_odom": {"yaw_noise": 0.01}})
    over = input_overrides(spec)
    assert over["inputs.pose_noise"] == 0.005
    assert over["inputs.yaw_noise"] == 0.01
    assert over["inputs.v_noise"] == 0.0


# -- channels -------------------------------------------------------------------

def test_untouched_stream_delivers_every_message_at_once():
    ch = Channel(StreamFaults(), 0, "leader_odom")
    msgs = _states(50)
    out = _run(ch, msgs)
    assert [t for t, _ in out] == [m.stamp_ns for m in msgs]
    assert all(a is b for (_, a), b in zip(out, msgs))


def test_seeded_and_deterministic():
    f = StreamFaults(drop=0.2, delay=0.01, delay_jitter=0.02, reorder=0.1,
                     duplicate=0.1, pose_noise=0.01, v_noise=0.01)

    def deliveries(seed):
        out = _run(Channel(f, seed, "leader_odom"), _states(500))
        return [(t, m.stamp_ns, tuple(m.pose), tuple(m.twist))
                for t, m in out]
    assert deliveries(3) == deliveries(3)
    assert deliveries(3) != deliveries(4)
    # Streams of one spec have independent generators.
    a = _run(Channel(f, 3, "leader_odom"), _states(200))
    b = _run(Channel(f, 3, "follower_odom"), _states(200))
    assert [m.stamp_ns for _, m in a] != [m.stamp_ns for _, m in b]


def test_drop_rate():
    ch = Channel(StreamFaults(drop=0.1), 1, "leader_odom")
    n = 20000
    out = _run(ch, _states(n))
    # Binomial(20000, 0.1): sd 42; 5 sd either side.
    assert abs(ch.dropped - 0.1 * n) < 5 * 42
    assert len(out) == n - ch.dropped


def test_fixed_and_random_delay():
    ch = Channel(StreamFaults(delay=0.05), 1, "leader_odom")
    out = _run(ch, _states(100))
    assert all(t - m.stamp_ns == 50 * MS for t, m in out)
    ch = Channel(StreamFaults(delay=0.01, delay_jitter=0.02), 1,
                 "leader_odom")
    lags = np.array([t - m.stamp_ns for t, m in _run(ch, _states(2000))])
    assert lags.min() >= 10 * MS and lags.max() <= 30 * MS
    assert lags.std() > 4 * MS  # uniform on 20 ms: sd 5.8 ms


def test_rate_reduction_with_offset():
    ch = Channel(StreamFaults(rate=20.0), 0, "leader_odom")
    out = _run(ch, _states(200))  # 200 Hz for 1 s
    assert [m.stamp_ns for _, m in out] == [k * 50 * MS for k in range(20)]
    assert ch.thinned == 180
    ch = Channel(StreamFaults(rate=20.0, rate_offset=0.025), 0,
                 "leader_odom")
    out = _run(ch, _states(200))
    assert [m.stamp_ns for _, m in out] == [25 * MS + k * 50 * MS
                                           for k in range(20)]


def test_noise_and_bias_statistics():
    f = StreamFaults(pose_noise=0.005, yaw_noise=0.01, v_noise=0.02,
                     pose_bias=(0.1, 0.0, 0.0), twist_bias=(0.0, -0.05))
    msgs = _states(5000)
    out = _run(Channel(f, 2, "follower_odom"), msgs)
    err_p = np.array([m.pose for _, m in out]) - np.array(
        [m.pose for m in msgs])
    err_t = np.array([m.twist for _, m in out]) - np.array(
        [m.twist for m in msgs])
    np.testing.assert_allclose(err_p.mean(axis=0), [0.1, 0, 0], atol=5e-4)
    np.testing.assert_allclose(err_p.std(axis=0), [0.005, 0.005, 0.01],
                               rtol=0.05)
    np.testing.assert_allclose(err_t.mean(axis=0), [0, -0.05], atol=1e-3)
    np.testing.assert_allclose(err_t.std(axis=0), [0.02, 0.0], atol=1e-3)
    assert all(m.perturbed for _, m in out)
    # The originals are not modified.
    assert msgs[3].pose[0] == 0.03


def _condition(out):
    """Feed deliveries in delivery order to a conditioner, as the
    controller receives them."""
    cond = InputConditioner.from_config(load_config())
    q = DeliveryQueue()
    q.push(out)
    for _, m in q.pop_due(10 ** 18):
        cond.ingest("leader", m.stamp_ns, m.pose, m.twist)
    return cond


def test_reorder_detected_and_counted():
    ch = Channel(StreamFaults(reorder=0.2), 5, "leader_odom")
    out = _run(ch, _states(1000))
    stamps = [m.stamp_ns for _, m in out]
    assert ch.reordered > 100
    inversions = sum(b < a for a, b in zip(stamps, stamps[1:]))
    delivered = ch.reordered - ch.holding  # the last may still wait
    assert inversions == delivered
    cond = _condition(out)
    assert cond.discarded == {"leader_out_of_order": delivered}
    assert cond.accepted["leader"] == len(out) - delivered


def test_duplicates_detected_and_counted():
    ch = Channel(StreamFaults(duplicate=0.3), 5, "leader_odom")
    out = _run(ch, _states(1000))
    assert len(out) == 1000 + ch.duplicated and ch.duplicated > 200
    cond = _condition(out)
    assert cond.discarded == {"leader_duplicate": ch.duplicated}
    assert cond.accepted["leader"] == 1000


def test_torque_stream_drop_and_delay():
    spec = spec_from_mapping({"seed": 1, "wheel_torques": {"drop": 0.5,
                                                          "delay": 0.05}})
    ch = FaultChannels(spec)["wheel_torques"]
    out = []
    for k in range(400):
        out += ch.send(k * 50 * MS, np.array([k, -k], float))
    assert 150 < len(out) < 250 and ch.dropped == 400 - len(out)
    assert all(t == int(u[0]) * 50 * MS + 50 * MS for t, u in out)


def test_delivery_queue_orders_by_time_then_send_order():
    q = DeliveryQueue()
    q.push([(20, "a"), (10, "b")])
    q.push([(10, "c")])
    assert q.pop_due(15) == [(10, "b"), (10, "c")]
    assert q.next_due() == 20 and len(q) == 1


def test_shipped_example_specs_are_valid():
    from pathlib import Path
    files = sorted((Path(__file__).parent.parent / "config" / "faults")
                   .glob("*.yaml"))
    assert len(files) >= 2
    for f in files:
        assert load_faults(f).active, f
