"""Two real processes over a real zenoh session: `relnav backend` and `relnav frontend`.

The back end is killed (SIGKILL) in the middle of the flight and restarted on the same map folder:
the front end keeps flying, re-sends what was not acknowledged, and at the end the journal holds
every edge exactly once. An operator goal given in global coordinates reaches the front end only
in current-node coordinates, and lands where the operator asked.
"""

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from backend.store import read_journal
from conftest import Child
from shared.geometry import rot_z, se3
from shared.messages import Ack, Edge, Goal, Keyframe, MapUpdate
from shared.transport import Bus, TransportConfig
from tools.sim.simulate import simulate


def summary_edges(proc) -> int:
    line = next((x for x in proc.lines if x.startswith("{")), None)
    return json.loads(line)["edges"] if line else -1


Proc = Child  # a relnav command as a child process (tests/conftest.py)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    out = tmp_path_factory.mktemp("proc") / "flight"
    simulate("manual", out, duration_s=16.0, seed=11, width=320, height=240, progress=False)
    return out


def test_backend_killed_and_restarted_mid_flight(flight, tmp_path, endpoint):
    map_dir = tmp_path / "map"
    backend = Proc("backend", "--map", str(map_dir), "--listen", endpoint)
    assert backend.wait_for("listening", 60), backend.output()

    acked: list[Ack] = []
    goals_out: list[Goal] = []
    maps: list[MapUpdate] = []
    with Bus(TransportConfig(listen=[], connect=[endpoint]), name="operator") as op:
        # (a peer does not forward between two other peers: the operator hears the back end's acks)
        op.subscribe("backend/ack", acked.append, kind=Ack)
        op.subscribe("backend/goal", goals_out.append, kind=Goal)
        op.subscribe("backend/map", maps.append, kind=MapUpdate)
        time.sleep(0.5)
        # real time (the deployment case): faster playback makes the VO thread drop frames on a loaded
        # machine, and a flight with few keyframes can end before the back end is killed
        frontend = Proc("frontend", str(flight), "--connect", endpoint, "--rate", "1", "--linger", "20")
        try:
            end = time.monotonic() + 90
            edges_acked = lambda: {a.key for a in acked if a.kind == "edge"}  # noqa: E731
            while len(edges_acked()) < 4 and time.monotonic() < end:
                time.sleep(0.05)
            assert len(edges_acked()) >= 4, frontend.output()
            # the operator sets a goal in the map (global) frame
            goal_W = np.array([1.5, -0.5, -1.2])
            op.publish("operator/goal", Goal(goal_id=7, frame="global", position=goal_W.tolist()))
            # a malformed message must not hurt the back end
            op.publish_raw("frontend/edge", b"\x81\xa4type\xa4Edge")
            end = time.monotonic() + 30
            while not goals_out and time.monotonic() < end:
                time.sleep(0.05)
            assert goals_out and all(g.frame == "node" for g in goals_out)
            # kill the back end for real, mid-flight, and bring it back on the same map
            backend.p.send_signal(signal.SIGKILL)
            backend.p.wait(10)
            n_at_kill = len(edges_acked())
            time.sleep(1.0)
            backend = Proc("backend", "--map", str(map_dir), "--listen", endpoint)
            assert backend.wait_for("listening", 60), backend.output()
            assert frontend.p.wait(180) == 0, frontend.output() + "\n--- back end:\n" + backend.output()
            end = time.monotonic() + 10  # the restarted back end's map reaches the viewer side too
            while not (maps and len(maps[-1].nodes) == summary_edges(frontend) + 1) and time.monotonic() < end:
                time.sleep(0.05)
        finally:
            if frontend.p.poll() is None:
                frontend.p.kill()
        summary = json.loads(next(line for line in frontend.lines if line.startswith("{")))
        assert "back end gone" in frontend.output() and frontend.output().count("back end connected") >= 2
    backend.p.send_signal(signal.SIGTERM)
    assert backend.p.wait(60) == 0, backend.output()
    assert "map saved" in backend.output()

    # every edge the front end made is in the journal exactly once, also those made while it was down
    records = read_journal(map_dir / "journal.bin")
    edges = [r for r in records if isinstance(r, Edge)]
    n = summary["edges"]
    assert n > n_at_kill >= 4 and summary["unacknowledged"] == 0
    assert sorted(e.to_node for e in edges) == list(range(1, n + 1))
    assert sorted(r.node for r in records if isinstance(r, Keyframe)) == list(range(1, n + 1))

    # the live map (what a viewer draws) is the chain of the journal's edges (no loop closures here)
    last = maps[-1]
    assert last.nodes == list(range(n + 1)) and len(last.odometry) == 2 * n and not last.loops
    T = np.eye(4)
    for e in sorted(edges, key=lambda e: e.to_node):
        T = T @ se3(rot_z(e.yaw), e.translation)
    assert np.allclose(np.asarray(last.poses).reshape(-1, 4)[-1, :3], T[:3, 3], atol=1e-3)

    # the goal the front end holds, in its final node's frame, is where the operator put it in the map
    T = np.eye(4)
    for e in sorted(edges, key=lambda e: e.to_node):
        T = T @ se3(rot_z(e.yaw), e.translation)
    p_node = np.array(summary["goals_held"]["7"][0])
    assert summary["final_node"] == n
    assert np.allclose((T @ np.r_[p_node, 1.0])[:3], goal_W, atol=1e-3)


def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU time (s) of a process so far, from /proc (None where there is no /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _wait_until_idle(proc: "Proc", quiet_s: float = 4.0, busy_fraction: float = 0.2, timeout: float = 600.0) -> bool:
    """Wait until ``proc`` has used less than ``busy_fraction`` of a core over ``quiet_s`` seconds
    (the back end's place recognition has searched every keyframe it was sent). Without /proc,
    waits ``quiet_s`` x 10."""
    if _cpu_seconds(proc.p.pid) is None:
        time.sleep(10 * quiet_s)
        return True
    end = time.monotonic() + timeout
    hist: list[tuple[float, float]] = []
    while time.monotonic() < end and proc.p.poll() is None:
        c = _cpu_seconds(proc.p.pid)
        now = time.monotonic()
        if c is None:
            return False
        hist.append((now, c))
        old = [h for h in hist if now - h[0] >= quiet_s]
        if old and (c - old[-1][1]) < busy_fraction * (now - old[-1][0]):
            return True
        time.sleep(0.25)
    return False


@pytest.mark.slow
def test_live_place_recognition_on_a_loop_flight(tmp_path, endpoint):
    """`loop` flight through both processes with --place-recognition: the back end finds loop
    closures on its own, each one a true revisit whose covariance tells the truth (against the
    simulator's truth), and the optimised map is accurate.

    Inputs are deterministic: the flight is simulated with a fixed seed, the front end plays it
    with ``--rate 0`` (VO inline: the same keyframes and edges on every run), and the back end is
    stopped only once it has gone idle (its place recognition has searched every keyframe). The
    bounds are statistical, so that an honest covariance fails them by chance at most 1% of the
    time: each closure's NEES (4 dof) is below the chi-square quantile at 1% false-alarm
    probability for the whole flight (Bonferroni over the closures), and their mean is not far
    below 4 (a covariance inflated to hide errors fails)."""
    from scipy.stats import chi2

    from backend.store import load_map
    from tools.replay import interp_poses
    from shared.bag import read_truth
    from shared.geometry import se3_inv, yaw_of
    from shared.messages import LoopClosure

    flight = tmp_path / "loop"
    simulate("loop", flight, seed=2, width=320, height=240, progress=False)
    backend = Proc("backend", "--map", str(tmp_path / "map"), "--listen", endpoint, "--place-recognition")
    assert backend.wait_for("listening", 60), backend.output()
    frontend = Proc("frontend", str(flight), "--connect", endpoint, "--rate", "0", "--linger", "30")
    assert frontend.p.wait(600) == 0, frontend.output()
    assert _wait_until_idle(backend), "the back end did not go idle\n" + backend.output()
    backend.p.send_signal(signal.SIGINT)
    assert backend.p.wait(120) == 0, backend.output()

    records = read_journal(tmp_path / "map" / "journal.bin")
    edges = sorted((r for r in records if isinstance(r, Edge)), key=lambda e: e.to_node)
    loops = [r for r in records if isinstance(r, LoopClosure)]
    assert len(loops) >= 5, backend.output()
    truth = read_truth(flight)
    t_nodes = np.array([truth["t"][0]] + [e.t for e in edges])
    T = interp_poses(truth["t"], truth["p_W"], truth["q_WB_xyzw"], t_nodes)
    T0 = se3(rot_z(yaw_of(T[0][:3, :3])), T[0][:3, 3])
    # true node frames: gravity-aligned, yaw of the body at the keyframe
    N = [se3_inv(T0) @ se3(rot_z(yaw_of(Ti[:3, :3])), Ti[:3, 3]) for Ti in T]
    nees = []
    for lc in loops:
        rel = se3_inv(N[lc.from_node]) @ N[lc.to_node]
        d = np.r_[rel[:3, 3] - lc.translation, (yaw_of(rel[:3, :3]) - lc.yaw + np.pi) % (2 * np.pi) - np.pi]
        nees.append(float(d @ np.linalg.solve(lc.matrix(), d)))
    n = len(nees)
    per_closure = chi2.ppf(1 - 0.01 / n, 4)
    mean_low = chi2.ppf(0.001, 4 * n) / n / 2  # half the 0.1% quantile of an honest mean
    report = "\n".join(f"{lc.from_node} -> {lc.to_node}: NEES {v:.2f}" for lc, v in zip(loops, nees))
    assert max(nees) < per_closure, f"bound {per_closure:.1f}\n{report}"
    assert np.mean(nees) > mean_low, f"mean {np.mean(nees):.2f} < {mean_low:.2f}\n{report}"
    pg, _, meta = load_map(tmp_path / "map" / "map")
    assert meta["loop_closures"] >= 1
    err = np.array([np.linalg.norm(pg.T_WN(k)[:3, 3] - N[k][:3, 3]) for k in range(len(edges) + 1)])
    assert np.sqrt(np.mean(err ** 2)) < 0.03
    print(f"\n{n} loop closures, NEES mean {np.mean(nees):.2f} max {max(nees):.2f} (bound {per_closure:.1f}); "
          f"map RMS {np.sqrt(np.mean(err ** 2)):.4f} m\n{report}")
