"""Map store: journal durability (a real SIGKILL mid-write), torn tails, corruption, map directories."""

import logging
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from tools.synthetic import graph as S
from backend.graph import PoseGraph
from backend.store import Journal, StoreError, load_map, read_journal, save_map
from shared.messages import Ack, Keyframe, digest

ROOT = Path(__file__).parents[1]


def _edges(n=50, seed=0):
    rng = np.random.default_rng(seed)
    truth = S.loop_trajectory(n)
    return S.noisy_edges(truth, rng), S.loop_closures(truth, [(0, n - 1)], rng), truth


def test_journal_round_trip_and_acks(tmp_path):
    edges, lcs, _ = _edges()
    with Journal(tmp_path / "j.bin") as j:
        acks = [j.append(e) for e in edges] + [j.append(lc) for lc in lcs]
    # each ack names the message it acknowledges by its digest (so a sender drops exactly that one)
    assert acks[0] == Ack(kind="edge", key=1, digest=digest(edges[0]))
    assert acks[-1] == Ack(kind="loop_closure", key=lcs[0].id, digest=digest(lcs[0]))
    assert len({a.digest for a in acks}) == len(acks)
    again = Journal(tmp_path / "j.bin")
    assert again.messages == [*edges, *lcs]
    assert again.dropped_tail is None
    again.append(edges[0])
    again.close()
    assert len(read_journal(tmp_path / "j.bin")) == len(edges) + 2


@pytest.mark.parametrize("cut", [1, 5, 8, 20, -1])
def test_truncated_tail_is_dropped_with_a_warning(tmp_path, caplog, cut):
    edges, _, _ = _edges(10)
    p = tmp_path / "j.bin"
    with Journal(p) as j:
        for e in edges:
            j.append(e)
    size_9 = len(b"RELNAVJ1") + sum(8 + len(__import__("shared.messages").messages.encode(e)) for e in edges[:8])
    data = p.read_bytes()
    cut_at = size_9 + cut if cut > 0 else len(data) - 1
    p.write_bytes(data[:cut_at])
    with caplog.at_level(logging.WARNING):
        j = Journal(p)
    assert j.messages == edges[: 8 if cut > 0 else 8]  # the torn 9th record is gone
    assert j.dropped_tail and "never acknowledged" in caplog.text and str(p) in caplog.text
    j.append(edges[8])  # appending after the repair gives a clean journal
    j.close()
    assert read_journal(p) == edges[:9]


def test_corruption_in_the_middle_is_an_error_naming_the_file(tmp_path):
    edges, _, _ = _edges(10)
    p = tmp_path / "j.bin"
    with Journal(p) as j:
        for e in edges:
            j.append(e)
    data = bytearray(p.read_bytes())
    data[40] ^= 0xFF  # inside the first record's payload
    p.write_bytes(bytes(data))
    before = p.read_bytes()
    with pytest.raises(StoreError, match=rf"{p}: corrupt record at byte 8"):
        Journal(p)
    assert p.read_bytes() == before  # nothing repaired or overwritten
    (tmp_path / "x.bin").write_bytes(b"NOTAJOURNAL")
    with pytest.raises(StoreError, match="bad magic"):
        Journal(tmp_path / "x.bin")


CHILD = textwrap.dedent("""
    import sys, time
    import numpy as np
    from tools.synthetic import graph as S
    from backend.store import Journal

    class SlowJournal(Journal):
        # Each record is written in two system calls with a pause between: a SIGKILL has a good
        # chance of landing in the middle of a record, as a crash during a large write would.
        def _write(self, record):
            h = len(record) // 2
            super()._write(record[:h])
            time.sleep(0.002)
            super()._write(record[h:])

    edges = S.noisy_edges(S.loop_trajectory(100000 // 50), np.random.default_rng(int(sys.argv[2])))
    j = SlowJournal(sys.argv[1])
    start = len(j.messages)
    for e in edges[start:]:
        ack = j.append(e)
        print("ACK", ack.key, flush=True)
    time.sleep(60)
""")


def test_crash_mid_write_loses_no_acknowledged_edge(tmp_path):
    p = tmp_path / "journal.bin"
    acked: list[int] = []
    torn = 0
    rng = np.random.default_rng(0)
    for round_ in range(4):
        child = subprocess.Popen([sys.executable, "-c", CHILD, str(p), "7"], cwd=ROOT, stdout=subprocess.PIPE,
                                 text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
        want = int(rng.integers(20, 60))
        got = 0
        while got < want:
            line = child.stdout.readline()
            assert line.startswith("ACK"), line
            acked.append(int(line.split()[1]))
            got += 1
        time.sleep(float(rng.uniform(0.0, 0.004)))
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
        # Acks printed before the kill but not yet read by us still count as acknowledged.
        acked += [int(l.split()[1]) for l in child.stdout.read().splitlines() if l.startswith("ACK")]
        j = Journal(p)  # the restarted back end
        torn += j.dropped_tail is not None
        stored = [m.to_node for m in j.messages]
        assert set(acked) <= set(stored)
        assert stored == list(range(1, len(stored) + 1))  # in order, no holes, nothing duplicated
        # Rebuild the graph from the journal: same as building it from the same edges directly.
        pg = PoseGraph()
        for m in j.messages:
            pg.add_edge(m)
        assert pg.nodes() == list(range(len(stored) + 1))
        j.close()
    assert torn >= 1  # at least one kill really landed mid-record


def test_map_directory_round_trip_and_corruption(tmp_path):
    edges, lcs, truth = _edges(60)
    pg = PoseGraph()
    for e in edges:
        pg.add_edge(e)
    for lc in lcs:
        pg.add_loop_closure(lc)
    pg.optimize()
    color = (np.arange(8 * 6 * 3) % 255).astype(np.uint8).reshape(6, 8, 3)
    kf = Keyframe(node=3, t=1.0, roll=0.01, pitch=-0.02, fx=5.0, fy=5.0, cx=4.0, cy=3.0, width=8, height=6,
                  T_BC=np.eye(4).ravel().tolist(), color=color.tobytes(), depth=b"\x01\x00" * 48)
    d = tmp_path / "map"
    save_map(d, pg, {3: kf})
    assert sorted(x.name for x in d.iterdir()) == ["graph.g2o", "keyframes", "metadata.json"]
    pg2, kfs, meta = load_map(d)
    assert kfs == {3: kf} and meta["format_version"] == 1 and "gtsam_version" in meta
    assert pg2.nodes() == pg.nodes()
    assert pg2.error() == pytest.approx(pg.error(), rel=1e-6, abs=1e-9)
    assert [r.kind for r in pg2.records[1:]] == [r.kind for r in pg.records[1:]]
    for r1, r2 in zip(pg.records[1:], pg2.records[1:]):
        np.testing.assert_allclose(r2.cov4, r1.cov4, rtol=1e-6, atol=1e-15)
    # Saving again over the existing map replaces it atomically.
    save_map(d, pg2, kfs)
    assert load_map(d)[0].nodes() == pg.nodes()
    # Truncated graph.g2o: a clear error naming the file; nothing is written.
    g = d / "graph.g2o"
    text = g.read_text()
    g.write_text(text[: len(text) // 2])
    listing = sorted(str(x) for x in tmp_path.rglob("*"))
    with pytest.raises(StoreError, match=str(g)):
        load_map(d)
    assert sorted(str(x) for x in tmp_path.rglob("*")) == listing
    g.write_text(text)
    (d / "metadata.json").write_text('{"format": "relnav-map", ')
    with pytest.raises(StoreError, match="metadata.json"):
        load_map(d)


def test_an_intact_record_this_version_cannot_read_is_skipped_not_fatal(tmp_path, caplog):
    """A record with a right checksum that does not decode (another version's message type): the
    journal opens, the record is skipped and counted with its byte offset, the rest is kept."""
    import struct
    import zlib

    import msgspec

    edges, _, _ = _edges(4)
    p = tmp_path / "j.bin"
    with Journal(p) as j:
        j.append(edges[0])
    alien = msgspec.msgpack.encode({"type": "EdgeV9", "from_node": 1, "to_node": 2})
    off = p.stat().st_size
    with open(p, "ab") as f:
        f.write(struct.pack("<II", len(alien), zlib.crc32(alien)) + alien)
    with Journal(p) as j:
        j.append(edges[1])
    with caplog.at_level(logging.WARNING):
        j = Journal(p)
    assert j.messages == edges[:2] and len(j.skipped) == 1 and f"record at byte {off}" in j.skipped[0]
    assert "cannot read were skipped" in caplog.text
    j.close()
    assert read_journal(p) == edges[:2]


def test_a_map_of_two_parts_round_trips(tmp_path):
    """Two chains that nothing joins: each anchored at its first node; saved with a FIX line per
    part and each part alone; loaded back with the same parts, estimate and error."""
    from backend.parts import apply_items, components
    from shared.messages import NodeGuess

    edges, _, truth = _edges(30, seed=3)
    second = [type(e)(from_node=e.from_node + 1000, to_node=e.to_node + 1000, t=e.t, translation=e.translation,
                      yaw=e.yaw, covariance=e.covariance) for e in edges[:12]]
    pg = apply_items(PoseGraph(), [NodeGuess(node=0, pose=[0, 0, 0, 0], anchor=True), *edges,
                                   NodeGuess(node=1000, pose=[0, 0, 0, 0], anchor=True), *second])
    pg.optimize()
    assert components(pg.nodes(), [(r.i, r.j) for r in pg.records if r]) == [list(range(30)),
                                                                               list(range(1000, 1013))]
    d = tmp_path / "map"
    save_map(d, pg)
    pg2, _, meta = load_map(d)
    assert meta["n_parts"] == 2 and [(q["anchor"], q["n_nodes"]) for q in meta["parts"]] == [(0, 30), (1000, 13)]
    assert sorted(x.name for x in (d / "parts").iterdir()) == ["part-1.g2o", "part-2.g2o"]
    assert pg2.nodes() == pg.nodes() and pg2.error() == pytest.approx(pg.error(), rel=1e-6, abs=1e-9)
    for n in (5, 1007):
        np.testing.assert_allclose(pg2.T_WN(n), pg.T_WN(n), atol=1e-9)
    # the second part starts at the identity: its node poses are its own dead reckoning
    np.testing.assert_allclose(pg2.T_WN(1000), np.eye(4), atol=1e-5)
    pg2.optimize()  # the loaded graph is well posed (one anchor per part)
    assert pg2.error() == pytest.approx(pg.error(), rel=1e-3, abs=1e-6)
