"""Messages between processes (and machines) over zenoh.

A :class:`Bus` is one zenoh session with relnav's defaults: peer mode, **no multicast scouting**
(peers are named explicitly), listening only on 127.0.0.1 unless the configuration names other
endpoints. Every payload is a :mod:`shared.messages` message encoded with msgpack; a subscriber
decodes strictly, and anything malformed is dropped with one log line and counted in
:attr:`Bus.stats` -- it never reaches the callback and never kills the process.

Liveliness: each process declares a token ``<prefix>/alive/<name>``; :meth:`Bus.watch_peer`
calls back when a peer appears or disappears (a crashed peer's token vanishes when its session
times out or its socket closes), so a front end knows when its back end has gone away.

:class:`ReliableSender` keeps every edge / keyframe / loop closure until the back end
acknowledges it (shared.messages.Ack, sent only after the back end's journal is flushed) and
re-sends the unacknowledged ones periodically, so a back-end restart loses nothing.

Topics (relative to the prefix, default ``relnav``):
``frontend/state``, ``frontend/edge``, ``frontend/keyframe``, ``backend/ack``, ``backend/goal``,
``operator/goal``, ``operator/loop_closure``, ``backend/map``.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import Counter
from typing import Callable

import msgspec

from shared.messages import Ack, Message, MessageError, decode, encode

__all__ = ["TransportConfig", "Bus", "ReliableSender", "TOPICS"]

log = logging.getLogger("relnav.transport")

TOPICS = (
    "frontend/state", "frontend/edge", "frontend/keyframe", "backend/ack", "backend/goal",
    "operator/goal", "operator/loop_closure", "backend/map",
)


class TransportConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Where a process listens and whom it connects to (zenoh endpoint strings)."""

    prefix: str = "relnav"
    listen: list[str] = msgspec.field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: list[str] = msgspec.field(default_factory=list)
    mode: str = "peer"  # "peer" or "client"
    multicast_scouting: bool = False
    resend_period_s: float = 1.0

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client"):
            raise ValueError(f"transport.mode must be 'peer' or 'client', got {self.mode!r}")
        for ep in self.listen + self.connect:
            if "/" not in ep:
                raise ValueError(f"transport endpoint {ep!r} is not of the form proto/address:port")


def _zenoh_config(cfg: TransportConfig):
    import zenoh

    z = zenoh.Config()
    z.insert_json5("mode", json.dumps(cfg.mode))
    z.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    z.insert_json5("listen/endpoints", json.dumps(cfg.listen if cfg.mode == "peer" else []))
    z.insert_json5("connect/endpoints", json.dumps(cfg.connect))
    return z


class Bus:
    """A zenoh session speaking relnav messages. Thread-safe; callbacks run on zenoh's threads."""

    def __init__(self, cfg: TransportConfig | None = None, name: str = "relnav"):
        import zenoh

        self.cfg = cfg or TransportConfig()
        self.name = name
        self.stats: Counter[str] = Counter()
        self._lock = threading.Lock()
        try:
            self._session = zenoh.open(_zenoh_config(self.cfg))
        except zenoh.ZError as e:
            raise RuntimeError(f"cannot open the zenoh session (listen={self.cfg.listen}, "
                               f"connect={self.cfg.connect}): {e}") from None
        self._keep: list = []
        self._token = self._session.liveliness().declare_token(self._key(f"alive/{name}"))

    def _key(self, topic: str) -> str:
        return f"{self.cfg.prefix}/{topic}"

    def publish(self, topic: str, msg: Message) -> None:
        self._session.put(self._key(topic), encode(msg))
        with self._lock:
            self.stats[f"sent:{topic}"] += 1

    def publish_raw(self, topic: str, data: bytes) -> None:
        """Send bytes as they are (for tests of malformed input and for bridges)."""
        self._session.put(self._key(topic), data)

    def subscribe(self, topic: str, callback: Callable[[Message], None], kind: type | tuple | None = None) -> None:
        """Call ``callback(msg)`` for every valid message on ``topic`` (of type ``kind`` if given)."""

        def on_sample(sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes())
                if kind is not None and not isinstance(msg, kind):
                    raise MessageError(f"unexpected {type(msg).__name__} on {topic}")
            except MessageError as e:
                with self._lock:
                    self.stats[f"dropped:{topic}"] += 1
                log.warning("dropped a message on %s: %s", topic, e)
                return
            with self._lock:
                self.stats[f"received:{topic}"] += 1
            try:
                callback(msg)
            except Exception:  # a bug in a handler must not take the session down
                with self._lock:
                    self.stats[f"handler_errors:{topic}"] += 1
                log.exception("handler for %s failed", topic)

        self._keep.append(self._session.declare_subscriber(self._key(topic), on_sample))

    def watch_peer(self, name: str, on_change: Callable[[bool], None]) -> None:
        """``on_change(True)`` when process ``name`` is alive (now or later), ``False`` when it goes."""
        import zenoh

        def on_sample(sample) -> None:
            on_change(sample.kind == zenoh.SampleKind.PUT)

        self._keep.append(self._session.liveliness().declare_subscriber(
            self._key(f"alive/{name}"), on_sample, history=True))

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


def ack_key(msg: Message) -> tuple[str, int] | None:
    """The (kind, key) an :class:`Ack` for ``msg`` will carry, or None if it is not acknowledged."""
    from shared.messages import Edge, Goal, Keyframe, LoopClosure

    if isinstance(msg, Edge):
        return ("edge", msg.to_node)
    if isinstance(msg, Keyframe):
        return ("keyframe", msg.node)
    if isinstance(msg, LoopClosure):
        return ("loop_closure", msg.id)
    if isinstance(msg, Goal):
        return ("goal", msg.goal_id)
    return None


class ReliableSender:
    """Keeps messages until acknowledged; :meth:`resend_due` re-publishes the old unacked ones.

    No I/O of its own: ``publish(topic, msg)`` is injected (a :meth:`Bus.publish` in deployment,
    a list's append in tests) and ``clock`` gives seconds.
    """

    def __init__(self, publish: Callable[[str, Message], None], period_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic):
        self._publish = publish
        self.period_s = period_s
        self._clock = clock
        self._pending: dict[tuple[str, int], tuple[str, Message, float]] = {}
        self._lock = threading.Lock()
        self.resent = 0

    def send(self, topic: str, msg: Message) -> None:
        key = ack_key(msg)
        if key is not None:
            with self._lock:
                self._pending[key] = (topic, msg, self._clock())
        self._publish(topic, msg)

    def on_ack(self, ack: Ack) -> None:
        with self._lock:
            self._pending.pop((ack.kind, ack.key), None)

    def resend_due(self) -> int:
        now = self._clock()
        with self._lock:
            due = [(k, v) for k, v in self._pending.items() if now - v[2] >= self.period_s]
            for k, (topic, msg, _) in due:
                self._pending[k] = (topic, msg, now)
        for _, (topic, msg, _) in due:
            self._publish(topic, msg)
        self.resent += len(due)
        return len(due)

    @property
    def pending(self) -> int:
        with self._lock:
            return len(self._pending)
