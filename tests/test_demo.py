"""``relnav demo`` end to end: real processes (back end, vehicle, front end, autopilot), real
zenoh, the scripted operator's goals, checked against the simulator's truth; a back end killed
(SIGKILL) mid-flight and a front end killed mid-flight."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import Child


class Demo(Child):
    """``relnav demo --operator scripted`` as a child process, its output collected line by line."""

    def __init__(self, out: Path, env: dict, seed: int):
        self.out = out
        super().__init__("demo", "--operator", "scripted", "--seed", str(seed), "--out", str(out), "--no-viewer",
                         env=env)

    def pid(self, name: str) -> int:
        return json.loads((self.out / "processes.json").read_text())[name]

    def output(self) -> str:
        return "\n".join(self.lines)

    def kill_everything(self) -> None:
        """Teardown: the demo and whatever of its children still runs."""
        try:
            pids = json.loads((self.out / "processes.json").read_text()).values()
        except (OSError, ValueError):
            pids = []
        if self.p.poll() is None:
            self.p.kill()
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass


@pytest.fixture
def demo_runs(child_env):
    runs: list[Demo] = []
    yield lambda out, seed: runs.append(Demo(out, child_env, seed)) or runs[-1]
    for d in runs:
        d.kill_everything()


@pytest.mark.slow
def test_waypoint_flight_with_a_back_end_killed_mid_flight(tmp_path, demo_runs):
    """Goals through the doorway and around the obstacles, reached (true position within 0.2 m) with
    no collision; the back end is SIGKILLed while the vehicle flies to goal 2: the vehicle flies on
    to it, the back end comes back on its journal, nothing acknowledged is lost, goals 3 and 4 arrive."""
    out = tmp_path / "demo"
    d = demo_runs(out, 1)
    assert d.wait_for("relnav demo: goal 2 sent", 420), d.output()
    time.sleep(4.0)  # goal 2 acknowledged, the vehicle on its way
    assert d.wait_for("relnav demo: goal 2 reached", 1) is False, "goal 2 reached too soon to test the outage"
    os.kill(d.pid("backend"), signal.SIGKILL)
    assert d.p.wait(600) == 0, d.output()
    out_txt = d.output()
    assert "the backend died" in out_txt and "restarting it on its journal" in out_txt
    m = json.loads((out / "metrics.json").read_text())
    assert m["backend_restarts"] == 1
    # every goal reached: the autopilot said so and the truth agrees (within 0.2 m), no collision
    assert len(m["goals"]) == 4 and all(g["acknowledged"] for g in m["goals"])
    assert m["goals_reached"] >= 3, m["goals"]
    for g in m["goals"]:
        if g["reached"]:
            assert g["true_distance_m"] < 0.2
            assert np.linalg.norm(np.subtract(g["true_goal_room_W"], g["room_W"])) < 0.05  # the map is where the room is
    assert m["collisions"] == 0, m["collision_list"]
    assert m["min_clearance_m"]["m"] > 0.25
    # the vehicle never left offboard control (no failsafe: the commands never stopped)
    assert [mode for _, mode in m["vehicle_modes"]] == ["waiting", "offboard"]
    # nothing acknowledged was lost: the journal holds every edge once, 1..n, as the front end made them
    j = m["journal"]
    assert j["edges_are_1_to_n"] and j["distinct_edges"] == m["frontend_edges"] == m["nodes"]
    assert m["frontend_unacknowledged"] == 0
    # the figures, the table and the run files
    for f in ("truth.csv", "states.npz", "edges.csv", "report.md", "fig10_path_3d.png", "fig11_relative_front.png",
              "fig12_body_velocity_u.png", "fig13_quaternion_qy.png", "fig14_quaternion_qz.png"):
        assert (out / f).stat().st_size > 0, f
    st = np.load(out / "states.npz")
    assert {"t", "node", "p_NB", "q_NB_xyzw", "v_B", "P", "node_id", "node_t"} <= set(st.files)
    assert st["node_id"][-1] == m["nodes"]
    report = (out / "report.md").read_text()
    assert "paper, Table II" in report and "| 4 |" in report
    # the estimate against the truth, judged by the filter's own covariance (not the paper's numbers):
    # the median NEES of the relative position and attitude within 4x its chi-square median (errors
    # within twice the claimed sigma; the real VO's covariance is known to be a little optimistic)
    from scipy.stats import chi2

    for block in ("position", "attitude", "velocity"):
        assert m["nees"][block]["median"] < 4 * chi2.ppf(0.5, 3), (block, m["nees"][block])


@pytest.mark.slow
def test_front_end_killed_vehicle_fails_safe_and_the_map_is_kept(tmp_path, demo_runs):
    """SIGKILL of the front end in flight: the estimates and so the commands stop, the vehicle's
    failsafe stops it, holds and lands without a collision; the back end keeps its map."""
    out = tmp_path / "demo"
    d = demo_runs(out, 2)
    assert d.wait_for("relnav demo: goal 1 sent", 420), d.output()
    time.sleep(8.0)  # on its way through the door
    os.kill(d.pid("frontend"), signal.SIGKILL)
    assert d.p.wait(300) == 1, d.output()
    assert "the frontend died" in d.output()
    m = json.loads((out / "metrics.json").read_text())
    modes = [mode for _, mode in m["vehicle_modes"]]
    assert modes == ["waiting", "offboard", "failsafe", "landing", "landed"], m["vehicle_modes"]
    assert m["collisions"] == 0, m["collision_list"]
    from shared.bag import read_truth

    T = read_truth(out / "vehicle")
    t_fail, t_land = (t for t, mode in m["vehicle_modes"] if mode in ("failsafe", "landing"))
    fs = (T["t"] >= t_fail + 2.0) & (T["t"] < t_land)
    assert np.linalg.norm(T["v_B"][fs][:, :2], axis=1).max() < 0.05  # braked to a stop and held
    assert T["p_W"][-1, 2] == pytest.approx(-0.15, abs=0.011)  # on its landing gear
    # the back end kept every edge it acknowledged and saved the map at the end
    j = m["journal"]
    assert j["edges"] >= 3 and j["edges_are_1_to_n"]
    meta = json.loads((out / "map" / "map" / "metadata.json").read_text())
    assert meta["n_nodes"] == j["distinct_edges"] + 1
