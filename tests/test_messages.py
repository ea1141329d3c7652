"""shared.messages: strict decoding; a malformed message raises, never yields half a message."""

import math

import msgspec
import numpy as np
import pytest

from shared import messages as m


def edge(**kw):
    base = dict(from_node=0, to_node=1, t=1.5, translation=[0.2, -0.1, 0.0], yaw=0.1,
                covariance=np.diag([1e-4, 1e-4, 4e-4, 1e-5]).ravel().tolist())
    base.update(kw)
    return m.Edge(**base)


def all_examples():
    rng = np.random.default_rng(0)
    P = np.diag(rng.uniform(1e-6, 1e-2, 14))
    color = rng.integers(0, 255, (4, 5, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 4.0, (4, 5)).astype(np.float32)
    return [
        m.ImuSample(t=0.01, gyro=[0.0, 0.1, 0.2], accel=[0.0, 0.0, -9.81]),
        m.SonarSample(t=0.025, range=1.02),
        m.RgbdFrame.from_arrays(0.0667, color, depth, seq=3),
        m.FilterState(t=1.0, node=2, p_NB=[0.1, 0.2, 0.0], q_NB_xyzw=[0, 0, 0, 1], v_B=[0.1, 0, 0],
                      b_g=[0, 0, 0], b_a=[0, 0], P=P.ravel().tolist()),
        edge(),
        m.Keyframe(node=1, t=1.5, roll=0.01, pitch=-0.02, fx=525, fy=525, cx=319.5, cy=239.5,
                   width=5, height=4, T_BC=np.eye(4).ravel().tolist(), keypoints=[1, 2, 1.5],
                   descriptors=bytes(32)),
        m.LoopClosure(from_node=5, to_node=1, translation=[0.0, 0.1, 0.0], yaw=0.0,
                      covariance=np.eye(4).ravel().tolist(), source="operator", id=7),
        m.Goal(goal_id=1, frame="global", position=[2.0, 1.0, -1.0], yaw=0.5),
        m.Ack(kind="edge", key=1),
        m.Ack(kind="keyframe", key=4, session=(1 << 62) + 5, digest=123, backend=(1 << 63) - 1, mac=bytes(16)),
        m.Reject(kind="edge", key=2, code="covariance", reason="covariance is singular", session=7, digest=9,
                 backend=11),
        m.MapUpdate(version=3, nodes=[0, 1, 2], poses=[0, 0, 0, 0, 1, 0, 0, 0.1, 2, 0, 0, 0.2],
                    odometry=[0, 1, 1, 2], loops=[2, 0], parts=[0, 0, 1]),
        m.NodeGuess(node=1_000_000, pose=[0.0, 0.0, 0.0, 0.5], anchor=True),
        edge(session=(1 << 63) - 1),
    ]


@pytest.mark.parametrize("msg", all_examples(), ids=lambda x: type(x).__name__)
def test_round_trip(msg):
    data = m.encode(msg)
    back = m.decode(data)
    assert type(back) is type(msg) and back == msg
    assert m.decode_as(data, type(msg)) == msg


def test_every_truncation_is_an_error():
    for msg in all_examples():
        data = m.encode(msg)
        for cut in range(len(data) - 1, 0, -max(1, len(data) // 40)):
            with pytest.raises(m.MessageError):
                m.decode(data[:cut])


def test_rgbd_arrays_round_trip():
    rng = np.random.default_rng(1)
    color = rng.integers(0, 255, (6, 7, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 4.0, (6, 7)).astype(np.float32)
    depth[0, 0] = np.nan
    f = m.decode(m.encode(m.RgbdFrame.from_arrays(0.0, color, depth)))
    assert np.array_equal(f.color_array(), color)
    d = f.depth_m()
    assert math.isnan(d[0, 0])
    assert np.allclose(d[1:], depth[1:], atol=5e-4)


@pytest.mark.parametrize("bad, why", [
    (dict(yaw=float("nan")), "yaw must be finite"),
    (dict(translation=[0.0, 1.0]), "Expected `array` of length >= 3"),
    (dict(covariance=(np.eye(4) + np.triu(np.ones((4, 4)), 1)).ravel().tolist()), "symmetric"),
    (dict(covariance=(-np.eye(4)).ravel().tolist()), "negative variance"),
    (dict(to_node=0), "different nodes"),
    (dict(from_node=-1), "Expected `int` >= 0"),
])
def test_invalid_edges_are_rejected_on_decode(bad, why):
    raw = msgspec.to_builtins(edge())
    raw.update(bad)
    raw["type"] = "Edge"
    with pytest.raises(m.MessageError, match=why):
        m.decode(msgspec.msgpack.encode(raw))


def test_wrong_sizes_and_unknown_types():
    raw = msgspec.to_builtins(all_examples()[2], builtin_types=(bytes,))
    raw["color"] = raw["color"][:-1]
    raw["type"] = "RgbdFrame"
    with pytest.raises(m.MessageError, match="color has"):
        m.decode(msgspec.msgpack.encode(raw))
    with pytest.raises(m.MessageError):
        m.decode(msgspec.msgpack.encode({"type": "Teleport", "t": 1.0}))
    with pytest.raises(m.MessageError):
        m.decode(b"\xff\x00garbage")
    with pytest.raises(m.MessageError, match="expected Edge"):
        m.decode_as(m.encode(m.Ack(kind="edge", key=1)), m.Edge)


def test_random_bytes_never_half_decode():
    rng = np.random.default_rng(2)
    good = m.encode(edge())
    for _ in range(500):
        data = bytearray(good)
        for _ in range(rng.integers(1, 4)):
            data[rng.integers(len(data))] = rng.integers(256)
        try:
            msg = m.decode(bytes(data))
        except m.MessageError:
            continue
        # whatever decodes is a complete, valid message (validators ran)
        assert isinstance(msg, m.Message.__args__)
        if isinstance(msg, m.Edge):
            assert len(msg.translation) == 3 and len(msg.covariance) == 16


def test_messages_of_older_senders_decode_with_the_new_fields_at_their_defaults():
    raw = msgspec.to_builtins(edge())
    del raw["session"], raw["cross_covariance"]
    raw["type"] = "Edge"
    e = m.decode(msgspec.msgpack.encode(raw))
    assert e.session == 0 and e == edge()
    a = m.decode(msgspec.msgpack.encode({"type": "Ack", "kind": "edge", "key": 3}))
    assert (a.session, a.digest, a.backend, a.mac) == (0, 0, 0, b"")
    with pytest.raises(m.MessageError, match="<= 9223372036854775807"):
        m.decode(msgspec.msgpack.encode({**raw, "session": 1 << 63}))


def test_digest_names_one_message_whatever_the_number_types():
    g1 = m.Goal(goal_id=3, frame="node", position=[1, 0, 0])
    g2 = m.Goal(goal_id=3, frame="node", position=[1.0, 0.0, 0.0])
    assert m.digest(g1) == m.digest(g2) == m.digest(m.decode(m.encode(g1)))
    assert 0 < m.digest(edge()) < (1 << 63) and m.digest(edge()) != m.digest(edge(yaw=0.1 + 1e-12))
    assert m.digest(edge()) != m.digest(edge(session=1))


def test_error_kinds_for_counting():
    for data, kind in ((b"\xc1", "malformed"), (msgspec.msgpack.encode({"type": "Edge"}), "invalid")):
        with pytest.raises(m.MessageError) as e:
            m.decode(data)
        assert e.value.kind == kind
    with pytest.raises(m.MessageError) as e:
        m.decode_as(m.encode(m.Ack(kind="edge", key=1)), m.Edge)
    assert e.value.kind == "unexpected"


def test_map_update_validation():
    with pytest.raises(ValueError, match="4 numbers per node"):
        m.MapUpdate(version=0, nodes=[0, 1], poses=[0.0] * 4)
    with pytest.raises(ValueError, match="not in the map"):
        m.MapUpdate(version=0, nodes=[0], poses=[0.0] * 4, odometry=[0, 1])
    with pytest.raises(ValueError, match="one number per node"):
        m.MapUpdate(version=0, nodes=[0, 1], poses=[0.0] * 8, parts=[0])
