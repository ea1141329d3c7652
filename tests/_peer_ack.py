"""A stand-in back end for the transport tests: a real process that answers every edge and keyframe.

    python tests/_peer_ack.py ENDPOINT [--ignore N] [--mode honest|rogue|impersonate|reject] [--connect]

Listens on ENDPOINT (or connects to it with ``--connect``), prints 'ready' and then one line per
answer ('ack 5', 'reject 5'); every 0.2 s 'dropped N' when malformed messages were dropped.

- ``honest`` (default): like a real back end, announces a back-end id in its liveliness token
  (``alive/backend/<id hex>``) and acks with that id, the edge's flight and digest, signed with
  ``RELNAV_ACK_SECRET`` when it is set. ``--ignore N`` ignores (does not ack) the first N edges,
  to exercise re-sending.
- ``rogue``: a peer that is not a back end: acks everything it sees (right flight, key and digest,
  which anyone on the session can compute) under a back-end id it never announces.
- ``impersonate``: like rogue, but declares a back-end token for its id too (only the shared
  secret stops it: it does not know it).
- ``reject``: an honest back end that refuses every edge (Reject, code "covariance").
"""
import argparse
import os
import secrets
import threading
import time

from shared.messages import Ack, Edge, Keyframe, Reject, digest
from shared.transport import Bus, TransportConfig, secret_from_env, stamp


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("endpoint")
    ap.add_argument("--ignore", type=int, default=0)
    ap.add_argument("--mode", choices=["honest", "rogue", "impersonate", "reject"], default="honest")
    ap.add_argument("--connect", action="store_true", help="connect to ENDPOINT instead of listening on it")
    a = ap.parse_args()
    bid = secrets.randbits(62) | 1
    announce = a.mode in ("honest", "impersonate", "reject")
    tc = TransportConfig(listen=[], connect=[a.endpoint]) if a.connect else TransportConfig(listen=[a.endpoint])
    bus = Bus(tc, name="backend" if announce else "stranger", instance=f"{bid:016x}" if announce else None)
    secret = secret_from_env() if a.mode in ("honest", "reject") else None
    if a.mode == "impersonate" and os.environ.get("RELNAV_ACK_SECRET"):
        secret = b"a guess at the secret that is wrong"
    seen = {"n": 0}
    lock = threading.Lock()

    def answer(msg) -> None:
        kind, key = ("edge", msg.to_node) if isinstance(msg, Edge) else ("keyframe", msg.node)
        with lock:
            seen["n"] += 1
            if isinstance(msg, Edge) and seen["n"] <= a.ignore:
                return
        if a.mode == "reject" and kind == "edge":
            r = Reject(kind=kind, key=key, code="covariance", reason="edge covariance is singular (test peer)",
                       session=msg.session, digest=digest(msg))
            bus.publish("backend/reject", stamp(r, bid, secret))
            print(f"reject {key}", flush=True)
            return
        ack = Ack(kind=kind, key=key, session=msg.session, digest=digest(msg))
        bus.publish("backend/ack", stamp(ack, bid, secret))
        if kind == "edge":
            print(f"ack {key}", flush=True)

    bus.subscribe("frontend/edge", answer, kind=Edge)
    bus.subscribe("frontend/keyframe", answer, kind=Keyframe)
    print("ready", flush=True)
    try:
        while True:
            time.sleep(0.2)
            if bus.stats.get("dropped:frontend/edge"):
                print(f"dropped {bus.stats['dropped:frontend/edge']}", flush=True)
                bus.stats["dropped:frontend/edge"] = 0
    finally:
        bus.close()


if __name__ == "__main__":
    main()
