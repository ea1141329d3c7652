"""shared.transport between real processes over a real zenoh session on loopback."""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from shared.messages import Ack, Edge
from shared.transport import Bus, ReliableSender, TransportConfig

PEER = Path(__file__).with_name("_peer_ack.py")


def edge(k: int) -> Edge:
    return Edge(from_node=k - 1, to_node=k, t=float(k), translation=[0.25, 0.0, 0.0], yaw=0.01 * k,
                covariance=np.diag([1e-4, 1e-4, 1e-4, 1e-5]).ravel().tolist())


class Peer:
    def __init__(self, endpoint: str, *extra: str):
        env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
        self.proc = subprocess.Popen([sys.executable, str(PEER), endpoint, *extra], stdout=subprocess.PIPE,
                                     text=True, env=env)
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()
        self.wait_for("ready", 20)

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.strip())

    def wait_for(self, text: str, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(line.startswith(text) for line in self.lines):
                return True
            time.sleep(0.02)
        return False

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)


def wait_until(pred, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_config_validation():
    with pytest.raises(ValueError, match="mode"):
        TransportConfig(mode="router")
    with pytest.raises(ValueError, match="endpoint"):
        TransportConfig(connect=["localhost"])


def test_edges_acked_malformed_dropped_and_peer_death_seen(endpoint):
    peer = Peer(endpoint)
    alive = []
    acks: list[Ack] = []
    with Bus(TransportConfig(listen=[], connect=[endpoint]), name="frontend") as bus:
        bus.watch_peer("backend", alive.append)
        bus.subscribe("backend/ack", acks.append, kind=Ack)
        assert wait_until(lambda: alive and alive[-1] is True, 10), "back end never seen alive"
        time.sleep(0.3)  # let the subscription propagate to the peer
        for k in range(1, 21):
            bus.publish("frontend/edge", edge(k))
        bus.publish_raw("frontend/edge", b"\x93garbage")
        bus.publish("frontend/edge", Ack(kind="edge", key=99))  # valid message, wrong type
        assert wait_until(lambda: len(acks) == 20, 10), f"got {len(acks)} acks"
        assert sorted(a.key for a in acks) == list(range(1, 21))
        assert peer.wait_for("dropped", 5), "the peer did not count the malformed messages"
        assert peer.proc.poll() is None, "a malformed message killed the peer"
        dropped = sum(int(line.split()[1]) for line in peer.lines if line.startswith("dropped"))
        assert dropped == 2
        peer.kill()
        assert wait_until(lambda: alive[-1] is False, 20), "peer death not noticed"


def test_reliable_sender_survives_a_backend_restart(endpoint):
    # The first back end ignores everything and is killed; a second one acks what was re-sent.
    peer = Peer(endpoint, "--ignore", "1000")
    acks: list[Ack] = []
    with Bus(TransportConfig(listen=[], connect=[endpoint]), name="frontend") as bus:
        sender = ReliableSender(bus.publish, period_s=0.3)
        bus.subscribe("backend/ack", lambda a: (acks.append(a), sender.on_ack(a)), kind=Ack)
        time.sleep(0.5)
        for k in range(1, 11):
            sender.send("frontend/edge", edge(k))
        time.sleep(0.5)
        assert sender.pending == 10 and not acks
        peer.kill()
        peer2 = Peer(endpoint)
        try:
            assert wait_until(lambda: (sender.resend_due(), sender.pending == 0)[1], 20), \
                f"{sender.pending} edges never acknowledged"
            assert sorted({a.key for a in acks}) == list(range(1, 11))
            assert sender.resent >= 10
        finally:
            peer2.kill()


def test_reliable_sender_logic_without_network():
    now = [0.0]
    sent = []
    s = ReliableSender(lambda topic, m: sent.append(m), period_s=1.0, clock=lambda: now[0])
    for k in (1, 2, 3):
        s.send("frontend/edge", edge(k))
    s.on_ack(Ack(kind="edge", key=2))
    assert s.resend_due() == 0
    now[0] = 1.5
    assert s.resend_due() == 2 and [m.to_node for m in sent[3:]] == [1, 3]
    s.on_ack(Ack(kind="edge", key=1))
    s.on_ack(Ack(kind="keyframe", key=3))  # a different kind does not clear the edge
    assert s.pending == 1
