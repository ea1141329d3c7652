"""The adversary's probes of issue 9 against a real back end, and what comes back.

    python -m tools.bench.hardening_probe [--out DIR] [--port 7461]

Starts ``relnav backend --map DIR/lab`` as a subprocess on a loopback zenoh endpoint, sends a flight
of 11 good edges and keyframes, then each probe (tests/test_hardening.py's list), then 20,000
malformed messages and the next good edge; SIGTERMs it and restarts it on the same folder; starts
a second back end on the folder while the first runs; and prints, per probe, the answer and whether
it reached the journal or the saved map, then the exit times, the log lines of the flood and the
lock message. Everything printed is measured in this run.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


class _Proc:
    def __init__(self, *args: str):
        env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
        self.p = subprocess.Popen([sys.executable, "-m", "tools.cli", *args], stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT)
        self.lines: list[str] = []
        threading.Thread(target=lambda: [self.lines.append(x.rstrip()) for x in self.p.stdout], daemon=True).start()

    def wait_for(self, text: str, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end and self.p.poll() is None:
            if any(text in x for x in self.lines):
                return True
            time.sleep(0.05)
        return any(text in x for x in self.lines)

    def stop(self) -> tuple[int, float]:
        t0 = time.monotonic()
        self.p.send_signal(signal.SIGTERM)
        rc = self.p.wait(120)
        time.sleep(0.2)
        return rc, time.monotonic() - t0


def main(argv=None) -> int:
    sys.path.insert(0, str(ROOT / "tests"))
    from test_hardening import PROBES, E, _good_flight  # the probes, one list for tests and this probe

    from backend.store import load_map, read_journal
    from shared.messages import Ack, Reject, digest
    from shared.transport import Bus, TransportConfig

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="folder for the map (default: a temporary one)")
    ap.add_argument("--port", type=int, default=7461)
    a = ap.parse_args(argv)
    out = a.out or Path(tempfile.mkdtemp(prefix="relnav-probe-"))
    lab = out / "lab"
    shutil.rmtree(lab, ignore_errors=True)
    ep = f"tcp/127.0.0.1:{a.port}"
    t0 = time.monotonic()
    b = _Proc("backend", "--map", str(lab), "--listen", ep)
    if not b.wait_for("listening", 120):
        print("\n".join(b.lines))
        return 1
    t_up = time.monotonic() - t0
    t0 = time.monotonic()
    second = _Proc("backend", "--map", str(lab), "--listen", f"tcp/127.0.0.1:{a.port + 1}")
    rc2 = second.p.wait(120)
    t_second = time.monotonic() - t0
    time.sleep(0.2)

    bus = Bus(TransportConfig(listen=[], connect=[ep]), name="probe")
    answers: dict[int, object] = {}
    bus.subscribe("backend/ack", lambda m: answers.__setitem__(m.digest, m), kind=Ack)
    bus.subscribe("backend/reject", lambda m: answers.__setitem__(m.digest, m), kind=Reject)
    time.sleep(1.0)
    topic = {"Edge": "frontend/edge", "Keyframe": "frontend/keyframe", "LoopClosure": "operator/loop_closure",
             "Goal": "operator/goal"}

    def send(m, timeout=30.0):
        d = digest(m)
        bus.publish(topic[type(m).__name__], m)
        end = time.monotonic() + timeout
        while d not in answers and time.monotonic() < end:
            time.sleep(0.01)
        return answers.get(d)

    edges, kfs = _good_flight()
    good = [*edges, *kfs]
    n_acked = sum(isinstance(send(m), Ack) for m in good)
    results = [(name, send(bad), bad) for name, bad, _ in PROBES]
    n_lines = len(b.lines)
    t_flood = time.monotonic()
    for i in range(20_000):
        bus.publish_raw("frontend/edge", (b"\xc1garbage", b"\x81\xa4type\xa4Edge")[i % 2], block=True)
    nxt = E(11, 12)
    nxt_ok = isinstance(send(nxt, 120), Ack)
    t_flood = time.monotonic() - t_flood
    flood_lines = b.lines[n_lines:]
    bus.close()
    rc, t_exit = b.stop()
    stored = read_journal(lab / "journal.bin")
    pg, keyframes, meta = load_map(lab / "map")
    b2 = _Proc("backend", "--map", str(lab), "--listen", ep)
    up2 = b2.wait_for("listening", 120)
    restored = next((x for x in b2.lines if "listening" in x), "")
    rc_b, t_exit2 = b2.stop()

    print(f"map folder {lab}")
    print(f"good messages acknowledged: {n_acked} of {len(good)}; the next edge after the probes "
          f"{'acknowledged' if nxt_ok else 'NOT acknowledged'}")
    print(f"{'probe':<50s} {'answer':<28s} journal  map")
    for name, ans, bad in results:
        what = (f"Reject {ans.code}" if isinstance(ans, Reject) else "Ack" if ans is not None else "no answer")
        kind = type(bad).__name__
        if kind == "Edge":
            in_map = any(r is not None and (r.i, r.j) == (bad.from_node, bad.to_node)
                         and np.allclose(r.translation, bad.translation) and np.allclose(r.cov4, bad.matrix())
                         for r in pg.records)
        elif kind == "LoopClosure":
            in_map = any(r is not None and r.kind == "loop_closure" and r.lc_id == bad.id for r in pg.records)
        elif kind == "Keyframe":
            in_map = bad.node in keyframes and keyframes[bad.node].fx == bad.fx
        else:
            in_map = False
        print(f"{name:<50s} {what:<28s} {'yes' if bad in stored else 'no':<8s} {'yes' if in_map else 'no'}")
    edges_in = sorted(m.to_node for m in stored if m.__class__.__name__ == "Edge")
    print(f"journal: {len(edges_in)} edges, each once: {edges_in == list(range(1, 13))}; saved map: "
          f"{len(pg.nodes())} nodes, {meta['n_parts']} part(s), {meta['loop_closures']} loop closures, "
          f"keyframes {sorted(keyframes) == list(range(1, 12))} (fx all 100: "
          f"{all(k.fx == 100.0 for k in keyframes.values())})")
    m = re.search(r"dropped (\d+) malformed", "\n".join(b.lines))
    print(f"20,000 malformed messages: {len([x for x in flood_lines if 'dropped a message' in x])} log lines "
          f"({len(flood_lines)} lines in all), {m.group(1) if m else '?'} counted, {t_flood:.1f} s")
    print(f"SIGTERM: exit code {rc} after {t_exit:.2f} s; restart: {'up' if up2 else 'NOT up'} "
          f"({re.sub(r'.*map [^ ]+ ', '', restored)}); exit code {rc_b} after {t_exit2:.2f} s")
    print(f"start-up {t_up:.1f} s; a second back end on the folder: exit code {rc2} after {t_second:.1f} s:")
    print("  " + (second.lines[0] if second.lines else "(no output)"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
