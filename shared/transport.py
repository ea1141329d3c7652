"""Messages between processes (and machines) over zenoh.

A :class:`Bus` is one zenoh session with relnav's defaults: peer mode, **no multicast scouting**
(peers are named explicitly), listening only on 127.0.0.1 unless the configuration names other
endpoints. Every payload is a :mod:`shared.messages` message encoded with msgpack; a subscriber
decodes strictly, and anything malformed is dropped and counted in :attr:`Bus.stats` -- it never
reaches the callback and never kills the process. The first drop of each kind (topic and class:
malformed, invalid, unexpected type) is logged as ``dropped a message on <topic>: <reason>``; the
rest are counted, with at most one summary line per minute (:class:`LogOnce`).

Liveliness: each process declares a token ``<prefix>/alive/<name>`` (``<prefix>/alive/<name>/<id>``
when it has an instance id: the back end's is its random session id in hex); :meth:`Bus.watch_peers`
calls back when a peer appears or disappears (a crashed peer's token vanishes when its session
times out or its socket closes), so a front end knows when its back end has gone away and which
back end it is talking to.

:class:`ReliableSender` keeps every edge / keyframe until the back end acknowledges it
(shared.messages.Ack, sent only after the back end's journal is flushed) or refuses it
(shared.messages.Reject), and re-sends the unacknowledged ones periodically, so a back-end restart
loses nothing. It believes an Ack or Reject only when it is **authentic**: it names a back end whose
liveliness token is alive (:meth:`ReliableSender.backend_seen`), the sender's own flight
(``session``), the digest of the very message pending, and -- when a shared secret is configured
(environment variable ``RELNAV_ACK_SECRET``, the same on both sides) -- carries a valid HMAC-SHA256
(:func:`stamp`, :func:`verify`). Anything else is dropped and counted.

What this protects, and what not (the README's "Transport security"): the session id keeps a peer
that is not a back end (a test tool, a bridge, a stale back end) from acknowledging; the HMAC keeps
a peer without the secret from forging acks or goals even if it declares a back-end token. Neither
encrypts anything nor stops a peer from publishing edges or reading the traffic: on a network you
do not trust, use zenoh's TLS (mutual, with your own CA) and access control, given as a zenoh
configuration file (``TransportConfig.zenoh_config`` / ``--zenoh-config`` / ``RELNAV_ZENOH_CONFIG``).

Topics (relative to the prefix, default ``relnav``):
``frontend/state``, ``frontend/edge``, ``frontend/keyframe``, ``backend/ack``, ``backend/reject``,
``backend/goal``, ``operator/goal``, ``operator/loop_closure``, ``backend/map``.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import os
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Callable

import msgspec

from shared.config import Section
from shared.messages import Ack, Message, MessageError, Reject, decode, digest, encode

__all__ = ["TransportConfig", "Bus", "ReliableSender", "TOPICS", "LogOnce", "ack_key", "stamp", "verify",
           "secret_from_env", "SECRET_ENV", "ZENOH_CONFIG_ENV"]

log = logging.getLogger("relnav.transport")

TOPICS = (
    "frontend/state", "frontend/edge", "frontend/keyframe", "backend/ack", "backend/reject", "backend/goal",
    "operator/goal", "operator/loop_closure", "backend/map",
)
#: Environment variable with the shared secret for signed acks / rejects / goals (optional).
SECRET_ENV = "RELNAV_ACK_SECRET"
#: Environment variable naming a zenoh configuration file (TLS, access control), like ``zenoh_config``.
ZENOH_CONFIG_ENV = "RELNAV_ZENOH_CONFIG"


class TransportConfig(Section):
    """Where a process listens and whom it connects to (zenoh endpoint strings).

    ``zenoh_config``: a zenoh JSON5 configuration file used as the base (its TLS, access control,
    ... sections apply; relnav sets mode, scouting and the endpoints over it). Empty: the
    environment variable ``RELNAV_ZENOH_CONFIG`` if set, else none."""

    prefix: str = "relnav"
    listen: list[str] = msgspec.field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: list[str] = msgspec.field(default_factory=list)
    mode: str = "peer"  # "peer" or "client"
    multicast_scouting: bool = False
    resend_period_s: float = 1.0
    zenoh_config: str = ""

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client"):
            raise ValueError(f"transport.mode must be 'peer' or 'client', got {self.mode!r}")
        for ep in self.listen + self.connect:
            if "/" not in ep:
                raise ValueError(f"transport endpoint {ep!r} is not of the form proto/address:port")


def _zenoh_config(cfg: TransportConfig):
    import zenoh

    path = cfg.zenoh_config or os.environ.get(ZENOH_CONFIG_ENV, "")
    if path:
        if not Path(path).is_file():
            raise RuntimeError(f"{path}: zenoh configuration file not found")
        try:
            z = zenoh.Config.from_file(path)
        except Exception as e:  # zenoh raises its own ZError with the parser's message
            raise RuntimeError(f"{path}: not a valid zenoh configuration: {e}") from None
    else:
        z = zenoh.Config()
    z.insert_json5("mode", json.dumps(cfg.mode))
    z.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    z.insert_json5("listen/endpoints", json.dumps(cfg.listen if cfg.mode == "peer" else []))
    z.insert_json5("connect/endpoints", json.dumps(cfg.connect))
    return z


class LogOnce:
    """Log the first event of each kind, count every one; at most one summary line per ``period_s``.

    ``note(kind, line)``: ``kind`` is any hashable (e.g. ``(topic, "malformed")``); the first event
    of a kind is logged as ``line`` plus a note that more are only counted. A later event logs one
    line summing up what was counted since the last line, if ``period_s`` has passed. Thread-safe."""

    def __init__(self, logger: logging.Logger, period_s: float = 60.0, clock: Callable[[], float] = time.monotonic,
                 level: int = logging.WARNING, what: str = "messages"):
        self.logger, self.period_s, self.clock, self.level, self.what = logger, period_s, clock, level, what
        self.counts: Counter = Counter()
        self._unreported: Counter = Counter()
        self._last = clock()
        self._lock = threading.Lock()

    def note(self, kind, line: str, exc_info=None) -> bool:
        """Count one event; returns True if a line was logged for it."""
        with self._lock:
            first = kind not in self.counts
            self.counts[kind] += 1
            if first:
                self.logger.log(self.level, "%s (more of this kind are counted, not logged)", line, exc_info=exc_info)
                return True
            self._unreported[kind] += 1
            if self.clock() - self._last < self.period_s:
                return False
            text = self._summary_locked()
        self.logger.log(self.level, "%s", text)
        return True

    def _summary_locked(self) -> str:
        parts = ", ".join(f"{_kind_text(k)} {n}" for k, n in sorted(self._unreported.items(), key=str))
        total = sum(self._unreported.values())
        self._unreported.clear()
        self._last = self.clock()
        return f"{total} more {self.what} since the last report ({parts})"

    def summary(self) -> dict[str, int]:
        """Every count so far, keyed by kind as text."""
        with self._lock:
            return {_kind_text(k): n for k, n in self.counts.items()}

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())


def _kind_text(kind) -> str:
    return " ".join(map(str, kind)) if isinstance(kind, tuple) else str(kind)


class Bus:
    """A zenoh session speaking relnav messages. Thread-safe; callbacks run on zenoh's threads.

    ``instance``: appended to the liveliness token (``alive/<name>/<instance>``), e.g. the back
    end's session id in hex, so that peers can tell one run of a process from the next."""

    def __init__(self, cfg: TransportConfig | None = None, name: str = "relnav", instance: str | None = None):
        import zenoh

        self.cfg = cfg or TransportConfig()
        self.name = name
        self.instance = instance
        self.stats: Counter[str] = Counter()
        self.drops = LogOnce(log, what="dropped messages")
        self._lock = threading.Lock()
        try:
            self._session = zenoh.open(_zenoh_config(self.cfg))
        except zenoh.ZError as e:
            raise RuntimeError(f"cannot open the zenoh session (listen={self.cfg.listen}, "
                               f"connect={self.cfg.connect}): {e}") from None
        self._keep: list = []
        token = f"alive/{name}" if not instance else f"alive/{name}/{instance}"
        self._token = self._session.liveliness().declare_token(self._key(token))

    def _key(self, topic: str) -> str:
        return f"{self.cfg.prefix}/{topic}"

    def publish(self, topic: str, msg: Message) -> None:
        self._session.put(self._key(topic), encode(msg))
        with self._lock:
            self.stats[f"sent:{topic}"] += 1

    def publish_raw(self, topic: str, data: bytes, block: bool = False) -> None:
        """Send bytes as they are (for tests of malformed input and for bridges). ``block``: wait
        rather than drop when the link is congested (zenoh's default for a put is to drop)."""
        if block:
            import zenoh

            self._session.put(self._key(topic), data, congestion_control=zenoh.CongestionControl.BLOCK)
        else:
            self._session.put(self._key(topic), data)

    def subscribe(self, topic: str, callback: Callable[[Message], None], kind: type | tuple | None = None) -> None:
        """Call ``callback(msg)`` for every valid message on ``topic`` (of type ``kind`` if given)."""

        def on_sample(sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes())
                if kind is not None and not isinstance(msg, kind):
                    raise MessageError(f"unexpected {type(msg).__name__} on {topic}", "unexpected")
            except MessageError as e:
                with self._lock:
                    self.stats[f"dropped:{topic}"] += 1
                self.drops.note((topic, e.kind), f"dropped a message on {topic}: {e}")
                return
            with self._lock:
                self.stats[f"received:{topic}"] += 1
            try:
                callback(msg)
            except Exception as e:  # a bug in a handler must not take the session down
                with self._lock:
                    self.stats[f"handler_errors:{topic}"] += 1
                self.drops.note(("handler", topic, type(e).__name__), f"handler for {topic} failed", exc_info=True)

        self._keep.append(self._session.declare_subscriber(self._key(topic), on_sample))

    def watch_peers(self, name: str, on_change: Callable[[str, bool], None]) -> None:
        """``on_change(instance, alive)`` whenever a process ``name`` appears (now or later) or goes;
        ``instance`` is its token's instance id (``""`` for a token without one)."""
        import zenoh

        base = self._key(f"alive/{name}")

        def on_sample(sample) -> None:
            key = str(sample.key_expr)
            if key != base and not key.startswith(base + "/"):
                return
            on_change(key[len(base) + 1:], sample.kind == zenoh.SampleKind.PUT)

        self._keep.append(self._session.liveliness().declare_subscriber(f"{base}/**", on_sample, history=True))

    def watch_peer(self, name: str, on_change: Callable[[bool], None]) -> None:
        """``on_change(True)`` when process ``name`` is alive (now or later), ``False`` when it goes."""
        self.watch_peers(name, lambda _instance, alive: on_change(alive))

    def close(self) -> None:
        try:
            self._token.undeclare()
        except Exception:
            pass
        self._session.close()

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# Authenticated answers
# ---------------------------------------------------------------------------------------------
def secret_from_env() -> bytes | None:
    """The shared secret of ``RELNAV_ACK_SECRET`` (None when unset); ValueError when too short."""
    s = os.environ.get(SECRET_ENV, "")
    if not s:
        return None
    if len(s) < 16:
        raise ValueError(f"{SECRET_ENV} must be at least 16 characters (got {len(s)})")
    return s.encode()


def _mac(msg, secret: bytes) -> bytes:
    body = encode(msgspec.structs.replace(msg, mac=b""))
    return hmac.new(secret, body, hashlib.sha256).digest()[:16]


def stamp(msg, backend: int, secret: bytes | None = None):
    """``msg`` (an Ack, Reject or Goal) with the back end's id, and its HMAC when ``secret``."""
    m = msgspec.structs.replace(msg, backend=int(backend), mac=b"")
    return msgspec.structs.replace(m, mac=_mac(m, secret)) if secret else m


def verify(msg, secret: bytes | None) -> bool:
    """True when ``msg``'s HMAC is right (always True without a secret)."""
    return secret is None or hmac.compare_digest(msg.mac, _mac(msg, secret))


def ack_key(msg: Message) -> tuple[str, int, int] | None:
    """The (kind, session, key) an :class:`Ack` for ``msg`` will carry, or None if it is not acknowledged."""
    from shared.messages import Edge, Goal, Keyframe, LoopClosure

    if isinstance(msg, Edge):
        return ("edge", msg.session, msg.to_node)
    if isinstance(msg, Keyframe):
        return ("keyframe", msg.session, msg.node)
    if isinstance(msg, LoopClosure):
        return ("loop_closure", 0, msg.id)
    if isinstance(msg, Goal):
        return ("goal", 0, msg.goal_id)
    return None


class ReliableSender:
    """Keeps messages until acknowledged (or refused); :meth:`resend_due` re-publishes the old unacked ones.

    No I/O of its own: ``publish(topic, msg)`` is injected (a :meth:`Bus.publish` in deployment,
    a list's append in tests) and ``clock`` gives seconds. ``session``: this sender's flight (what
    its acks must name); ``secret``: the shared secret, if any (acks must then carry its HMAC).
    Feed it the back ends' liveliness (:meth:`backend_seen`); only acks of a live back end count.
    """

    def __init__(self, publish: Callable[[str, Message], None], period_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic, session: int = 0, secret: bytes | None = None):
        self._publish = publish
        self.period_s = period_s
        self._clock = clock
        self.session = session
        self.secret = secret
        self._pending: dict[tuple[str, int, int], tuple[str, Message, float, int]] = {}
        self._lock = threading.Lock()
        self._backends: set[int] = set()
        self.resent = 0
        self.acked = 0
        self.duplicate_acks = 0
        self.rejected: list[Reject] = []
        self.dropped: Counter[str] = Counter()  # answers not believed, by reason

    # ------------------------------------------------------------------ back ends
    def backend_seen(self, instance: str | int, alive: bool) -> None:
        """A back end's liveliness token appeared / vanished (``instance``: its id, hex or int)."""
        try:
            bid = instance if isinstance(instance, int) else int(instance, 16)
        except ValueError:
            return  # a token without an id (an older back end, or not a back end): never believed
        with self._lock:
            (self._backends.add if alive else self._backends.discard)(bid)

    @property
    def backends(self) -> set[int]:
        with self._lock:
            return set(self._backends)

    def authentic(self, msg) -> str | None:
        """Why ``msg`` (Ack, Reject or Goal from a back end) is not to be believed, or None."""
        with self._lock:
            alive = msg.backend in self._backends
        if not msg.backend or not alive:
            return "unknown back end"
        if not verify(msg, self.secret):
            return "bad signature"
        if msg.session != self.session and getattr(msg, "kind", "goal") in ("edge", "keyframe", "goal"):
            return "another flight"
        return None

    # ------------------------------------------------------------------ messages
    def send(self, topic: str, msg: Message) -> None:
        key = ack_key(msg)
        if key is not None:
            with self._lock:
                self._pending[key] = (topic, msg, self._clock(), digest(msg))
        self._publish(topic, msg)

    def _match(self, answer) -> str | None:
        # An answer about nothing pending here (another flight's, an operator's goal, the ack of a
        # re-send) is no one's business: ignored quietly. One that would release a pending message
        # must be authentic and name that very message.
        key = (answer.kind, answer.session, answer.key)
        with self._lock:
            if key not in self._pending:
                return "not pending"
        why = self.authentic(answer)
        if why is not None:
            return why
        with self._lock:
            p = self._pending.get(key)
            if p is None:
                return "not pending"
            if p[3] != answer.digest:
                return "different message"
            del self._pending[key]
        return None

    def on_ack(self, ack: Ack) -> bool:
        """Take an Ack; returns True if it released a pending message."""
        why = self._match(ack)
        if why == "not pending":
            self.duplicate_acks += 1  # a second ack of a re-sent message: normal
            return False
        if why is not None:
            self.dropped[f"ack: {why}"] += 1
            return False
        self.acked += 1
        return True

    def on_reject(self, rej: Reject) -> bool:
        """Take a Reject; returns True if it was about a pending message (now given up, in ``rejected``)."""
        why = self._match(rej)
        if why == "not pending":
            return False
        if why is not None:
            self.dropped[f"reject: {why}"] += 1
            return False
        with self._lock:
            self.rejected.append(rej)
        return True

    def resend_due(self) -> int:
        now = self._clock()
        with self._lock:
            due = [(k, v) for k, v in self._pending.items() if now - v[2] >= self.period_s]
            for k, (topic, msg, _, d) in due:
                self._pending[k] = (topic, msg, now, d)
        for _, (topic, msg, _, _) in due:
            self._publish(topic, msg)
        self.resent += len(due)
        return len(due)

    @property
    def pending(self) -> int:
        with self._lock:
            return len(self._pending)
