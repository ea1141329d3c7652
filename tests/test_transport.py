"""shared.transport between real processes over a real zenoh session on loopback: acks, re-sends,
authenticated answers (a rogue peer's acks are not believed), each kind of drop logged once, TLS."""

import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from shared.messages import Ack, Edge, Goal, Reject, digest
from shared.transport import Bus, LogOnce, ReliableSender, TransportConfig, stamp, verify

PEER = Path(__file__).with_name("_peer_ack.py")


def edge(k: int, session: int = 0) -> Edge:
    return Edge(from_node=k - 1, to_node=k, t=float(k), translation=[0.25, 0.0, 0.0], yaw=0.01 * k,
                covariance=np.diag([1e-4, 1e-4, 1e-4, 1e-5]).ravel().tolist(), session=session)


class Peer:
    def __init__(self, endpoint: str, *extra: str, env: dict | None = None):
        env = dict(os.environ if env is None else env, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
        self.proc = subprocess.Popen([sys.executable, str(PEER), endpoint, *extra], stdout=subprocess.PIPE,
                                     text=True, env=env)
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()
        assert self.wait_for("ready", 20), "the peer did not start"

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
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)


@pytest.fixture
def peers():
    started: list[Peer] = []
    yield started
    for p in started:
        p.kill()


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


def test_edges_acked_malformed_dropped_and_peer_death_seen(endpoint, peers):
    peers.append(peer := Peer(endpoint))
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
        assert all(a.digest == digest(edge(a.key)) for a in acks)
        assert peer.wait_for("dropped", 5), "the peer did not count the malformed messages"
        assert peer.proc.poll() is None, "a malformed message killed the peer"
        dropped = sum(int(line.split()[1]) for line in peer.lines if line.startswith("dropped"))
        assert dropped == 2
        peer.kill()
        assert wait_until(lambda: alive[-1] is False, 20), "peer death not noticed"


def test_reliable_sender_survives_a_backend_restart(endpoint, peers):
    # The first back end ignores everything and is killed; a second one (a new id) acks what was re-sent.
    peers.append(peer := Peer(endpoint, "--ignore", "1000"))
    acks: list[Ack] = []
    with Bus(TransportConfig(listen=[], connect=[endpoint]), name="frontend") as bus:
        sender = ReliableSender(bus.publish, period_s=0.3, session=77)
        bus.watch_peers("backend", sender.backend_seen)
        bus.subscribe("backend/ack", lambda a: (acks.append(a), sender.on_ack(a)), kind=Ack)
        assert wait_until(lambda: len(sender.backends) == 1, 10)
        first = sender.backends
        time.sleep(0.3)
        for k in range(1, 11):
            sender.send("frontend/edge", edge(k, session=77))
        time.sleep(0.5)
        assert sender.pending == 10 and not acks
        peer.kill()
        assert wait_until(lambda: not sender.backends, 20), "the dead back end's token did not vanish"
        peers.append(Peer(endpoint))
        assert wait_until(lambda: (sender.resend_due(), sender.pending == 0)[1], 20), \
            f"{sender.pending} edges never acknowledged"
        assert sorted({a.key for a in acks}) == list(range(1, 11)) and sender.acked == 10
        assert sender.resent >= 10 and sender.backends.isdisjoint(first)


def test_a_rogue_peer_that_acks_everything_is_not_believed(endpoint, peers):
    """A peer that is not a back end sees the edges and acks each one with the right flight, key and
    digest: without a back-end token of that id nothing it says releases an edge. Then an honest
    back end joins: everything is acknowledged by it, and only by it."""
    with Bus(TransportConfig(listen=[endpoint]), name="frontend") as bus:  # both peers connect to it
        peers.append(Peer(endpoint, "--mode", "rogue", "--connect"))
        sender = ReliableSender(bus.publish, period_s=0.3, session=5)
        bus.watch_peers("backend", sender.backend_seen)
        bus.subscribe("backend/ack", sender.on_ack, kind=Ack)
        time.sleep(0.5)
        for k in range(1, 11):
            sender.send("frontend/edge", edge(k, session=5))
        assert wait_until(lambda: sender.dropped["ack: unknown back end"] >= 10, 10), sender.dropped
        assert sender.pending == 10 and sender.acked == 0
        peers.append(Peer(endpoint, "--mode", "honest", "--connect"))
        assert wait_until(lambda: (sender.resend_due(), sender.pending == 0)[1], 20), sender.pending
        assert sender.acked == 10 and sender.dropped["ack: unknown back end"] >= 10


def test_with_a_shared_secret_an_impersonator_is_not_believed(endpoint, peers):
    """The impersonator declares a back-end token and acks everything, but cannot sign its acks."""
    env = dict(os.environ, RELNAV_ACK_SECRET="correct horse battery staple")
    with Bus(TransportConfig(listen=[endpoint]), name="frontend") as bus:
        peers.append(Peer(endpoint, "--mode", "impersonate", "--connect", env=env))
        sender = ReliableSender(bus.publish, period_s=0.3, session=9, secret=env["RELNAV_ACK_SECRET"].encode())
        bus.watch_peers("backend", sender.backend_seen)
        bus.subscribe("backend/ack", sender.on_ack, kind=Ack)
        assert wait_until(lambda: len(sender.backends) == 1, 10)
        time.sleep(0.3)
        for k in range(1, 6):
            sender.send("frontend/edge", edge(k, session=9))
        assert wait_until(lambda: sender.dropped["ack: bad signature"] >= 5, 10), sender.dropped
        assert sender.pending == 5
        peers.append(Peer(endpoint, "--mode", "honest", "--connect", env=env))  # knows the secret
        assert wait_until(lambda: (sender.resend_due(), sender.pending == 0)[1], 20), sender.pending
        assert sender.acked == 5


def test_a_refusal_reaches_the_sender_and_stops_the_resending(endpoint, peers):
    peers.append(Peer(endpoint, "--mode", "reject"))
    sent = []
    with Bus(TransportConfig(listen=[], connect=[endpoint]), name="frontend") as bus:
        sender = ReliableSender(lambda t, m: (sent.append(m), bus.publish(t, m)), period_s=0.2, session=3)
        bus.watch_peers("backend", sender.backend_seen)
        bus.subscribe("backend/reject", sender.on_reject, kind=Reject)
        assert wait_until(lambda: len(sender.backends) == 1, 10)
        time.sleep(0.3)
        sender.send("frontend/edge", edge(1, session=3))
        assert wait_until(lambda: sender.rejected, 10)
        assert sender.pending == 0 and sender.rejected[0].code == "covariance"
        n = len(sent)
        time.sleep(0.6)
        assert sender.resend_due() == 0 and len(sent) == n  # given up: never sent again


def test_reliable_sender_logic_without_network():
    now = [0.0]
    sent = []
    s = ReliableSender(lambda topic, m: sent.append(m), period_s=1.0, clock=lambda: now[0], session=4)
    s.backend_seen(f"{0xABC:016x}", True)
    e1, e2, e3 = (edge(k, session=4) for k in (1, 2, 3))
    for e in (e1, e2, e3):
        s.send("frontend/edge", e)

    def ack(e, **kw):
        a = dict(kind="edge", key=e.to_node, session=e.session, digest=digest(e), backend=0xABC)
        a.update(kw)
        return Ack(**a)

    assert s.on_ack(ack(e2))
    assert s.resend_due() == 0
    now[0] = 1.5
    assert s.resend_due() == 2 and [m.to_node for m in sent[3:]] == [1, 3]
    # not believed: unknown back end, another message under the same key, no id at all
    assert not s.on_ack(ack(e1, backend=0x123))
    assert not s.on_ack(ack(e1, digest=digest(edge(1, session=4)) ^ 1))
    assert not s.on_ack(ack(e1, backend=0))
    assert s.dropped == {"ack: unknown back end": 2, "ack: different message": 1}
    # another flight's ack, an operator's goal ack: nothing pending here, ignored quietly
    assert not s.on_ack(ack(e1, session=5)) and not s.on_ack(Ack(kind="goal", key=7, backend=0xABC))
    assert s.duplicate_acks == 2 and sum(s.dropped.values()) == 3
    assert s.pending == 2
    assert s.on_ack(ack(e1))
    assert not s.on_ack(ack(e1)) and s.duplicate_acks == 3  # the ack of a re-send: normal, not suspicious
    assert not s.on_ack(Ack(kind="keyframe", key=3, session=4, backend=0xABC))  # a different kind
    assert s.pending == 1
    # a token without an id (an older back end, or not a back end) is never believed
    s.backend_seen("", True)
    assert s.backends == {0xABC}
    s.backend_seen(f"{0xABC:016x}", False)
    assert not s.on_ack(ack(e3)) and s.pending == 1


def test_signed_answers():
    secret = b"0123456789abcdef0123"
    a = stamp(Ack(kind="edge", key=3, session=2, digest=11), backend=99, secret=secret)
    assert a.backend == 99 and len(a.mac) == 16 and verify(a, secret)
    assert not verify(a, b"another secret of some length")
    import msgspec

    for field, value in (("key", 4), ("session", 3), ("digest", 12), ("backend", 98)):
        assert not verify(msgspec.structs.replace(a, **{field: value}), secret), field
    g = stamp(Goal(goal_id=1, frame="node", position=[1.0, 0.0, 0.0], session=2), backend=99, secret=secret)
    assert verify(g, secret) and not verify(msgspec.structs.replace(g, position=[1.0, 0.0, 0.5]), secret)
    s = ReliableSender(lambda *_: None, session=2, secret=secret)
    s.backend_seen(99, True)
    assert s.authentic(g) is None
    assert s.authentic(stamp(g, 99, None)) == "bad signature"


def test_log_once_counts_and_summarises():
    records = []
    logger = logging.getLogger("test.logonce")
    logger.propagate = False
    h = logging.Handler()
    h.emit = records.append
    logger.addHandler(h)
    now = [0.0]
    lo = LogOnce(logger, period_s=60.0, clock=lambda: now[0])
    for i in range(20_000):
        now[0] = i * 0.01  # 200 s of drops
        lo.note(("frontend/edge", "malformed" if i % 3 else "invalid"), f"dropped a message on frontend/edge: {i}")
    assert lo.total == 20_000 and lo.summary() == {"frontend/edge malformed": 13333, "frontend/edge invalid": 6667}
    # two first lines, then at most one summary per 60 s of the 200 s
    assert 2 <= len(records) <= 2 + 4, [r.getMessage() for r in records]
    assert "more of this kind are counted" in records[0].getMessage()
    assert sum(int(r.getMessage().split()[0]) for r in records[2:]) <= 20_000 - 2
    logger.removeHandler(h)


def test_twenty_thousand_malformed_messages_give_a_handful_of_log_lines(endpoint, caplog):
    kinds = [b"\xc1garbage", b"\x81\xa4type\xa4Edge"]  # not msgpack; an Edge without its fields
    with Bus(TransportConfig(listen=[endpoint]), name="backend") as rx, \
            Bus(TransportConfig(listen=[], connect=[endpoint]), name="frontend") as tx:
        got = []
        rx.subscribe("frontend/edge", got.append, kind=Edge)
        time.sleep(0.5)
        with caplog.at_level(logging.WARNING, logger="relnav.transport"):
            for i in range(20_000):
                tx.publish_raw("frontend/edge", kinds[i % 2], block=True)
            tx.publish("frontend/edge", edge(1))
            assert wait_until(lambda: got, 30)
            assert wait_until(lambda: rx.stats["dropped:frontend/edge"] == 20_000, 30), rx.stats
        lines = [r for r in caplog.records if r.name == "relnav.transport"]
        assert len(lines) <= 3, [r.getMessage() for r in lines]
        assert any("dropped a message on frontend/edge: malformed" in r.getMessage() for r in lines)
        assert any("dropped a message on frontend/edge: invalid" in r.getMessage() for r in lines)
        assert got == [edge(1)]


def _tls_files(tmp: Path) -> dict[str, Path]:
    """A throw-away CA and one peer certificate (CN localhost, for server and client use)."""
    def run(*args):
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=tmp)

    run("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout", "ca.key",
        "-out", "ca.pem", "-days", "2", "-subj", "/CN=relnav test CA")
    run("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout", "peer.key",
        "-out", "peer.csr", "-subj", "/CN=localhost")
    (tmp / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n"
                                 "extendedKeyUsage=serverAuth,clientAuth\nbasicConstraints=CA:FALSE\n")
    run("x509", "-req", "-in", "peer.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out",
        "peer.pem", "-days", "2", "-extfile", "ext.cnf")
    return {k: tmp / f for k, f in (("ca", "ca.pem"), ("cert", "peer.pem"), ("key", "peer.key"))}


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
def test_mutual_tls_keeps_out_a_peer_without_a_certificate(tmp_path, free_port):
    f = _tls_files(tmp_path)
    # the README's snippet: mutual TLS with your own CA
    mtls = {"transport": {"link": {"tls": {
        "root_ca_certificate": str(f["ca"]), "enable_mtls": True,
        "listen_certificate": str(f["cert"]), "listen_private_key": str(f["key"]),
        "connect_certificate": str(f["cert"]), "connect_private_key": str(f["key"])}}}}
    (tmp_path / "mtls.json5").write_text(json.dumps(mtls, indent=1))
    (tmp_path / "no-cert.json5").write_text(json.dumps({"transport": {"link": {"tls": {
        "root_ca_certificate": str(f["ca"])}}}}))
    ep = f"tls/localhost:{free_port()}"
    got: list[Ack] = []
    with Bus(TransportConfig(listen=[ep], zenoh_config=str(tmp_path / "mtls.json5")), name="backend") as a:
        a.subscribe("backend/ack", got.append, kind=Ack)
        with Bus(TransportConfig(listen=[], connect=[ep], zenoh_config=str(tmp_path / "mtls.json5")),
                 name="frontend") as b, \
                Bus(TransportConfig(listen=[], connect=[ep], zenoh_config=str(tmp_path / "no-cert.json5")),
                    name="intruder") as c, \
                Bus(TransportConfig(listen=[], connect=[f"tcp/127.0.0.1:{ep.rsplit(':', 1)[1]}"]),
                    name="plain") as d:
            time.sleep(1.5)
            for k, bus in ((1, b), (2, c), (3, d)):
                bus.publish("backend/ack", Ack(kind="edge", key=k))
            assert wait_until(lambda: got, 10)
            time.sleep(1.0)
    assert [x.key for x in got] == [1]


def test_bad_zenoh_config_is_one_clear_error(tmp_path):
    with pytest.raises(RuntimeError, match="not found"):
        Bus(TransportConfig(listen=[], zenoh_config=str(tmp_path / "missing.json5")))
    (tmp_path / "bad.json5").write_text("{ transport: ")
    with pytest.raises(RuntimeError, match="bad.json5: not a valid zenoh configuration"):
        Bus(TransportConfig(listen=[], zenoh_config=str(tmp_path / "bad.json5")))
