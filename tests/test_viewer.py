"""The viser map viewer, driven in a real headless Chromium."""

import shutil
import time

import numpy as np
import pytest

from conftest import browser_page
from shared.datasets import read_tum
from tools.viewer import MapView, Viewer, load_map_view



def square_map() -> MapView:
    k = np.arange(40)
    p = np.stack([2 * np.cos(k / 40 * 2 * np.pi), 2 * np.sin(k / 40 * 2 * np.pi), -np.ones(40)], axis=1)
    edges = np.stack([k[:-1], k[1:]], axis=1)
    return MapView(p, np.zeros(40), edges, loops=np.array([[39, 0]]), trajectory_p_W=p)


def test_map_view_validation():
    with pytest.raises(ValueError, match="do not exist"):
        MapView(np.zeros((2, 3)), np.zeros(2), edges=np.array([[0, 5]]))


def test_run_folder_loading(tmp_path):
    (tmp_path / "edges.csv").write_text("from,to,t,x,y,z,yaw\n0,1,1.0,1.0,0,0,1.5707963267948966\n1,2,2.0,1.0,0,0,0\n")
    (tmp_path / "global.tum").write_text("# t x y z qx qy qz qw\n0 0 0 0 0 0 0 1\n1 1 0 0 0 0 0 1\n")
    v = load_map_view(tmp_path)
    # second edge goes 1 m along the yawed (east-facing) node's x axis: ends at (1, 1, 0)
    assert np.allclose(v.node_p_W[-1], [1, 1, 0], atol=1e-12)
    assert v.edges.tolist() == [[0, 1], [1, 2]]
    (tmp_path / "global.tum").write_text("0 0 0\n")
    with pytest.raises(ValueError, match=r"global.tum:1: a TUM line has 8 numbers"):
        read_tum(tmp_path / "global.tum")
    with pytest.raises(FileNotFoundError):
        load_map_view(tmp_path / "nope")


def test_browser_shows_map_and_sends_goal(tmp_path, free_port):
    goals = []
    viewer = Viewer(port=free_port(), on_goal=goals.append)
    viewer.show(square_map())
    try:
        with browser_page(tmp_path / "profile", f"http://127.0.0.1:{viewer.port}/") as page:
            page.get_by_text("40 nodes, 39 edges, 1 loop closures").wait_for(timeout=30000)
            page.get_by_role("button", name="Send goal").click()
            deadline = time.monotonic() + 10
            while not goals and time.monotonic() < deadline:
                time.sleep(0.05)
            # (software WebGL on a loaded 2-core machine can take over 10 s to draw the next frame)
            page.get_by_text("goal 1 sent").wait_for(timeout=45000)
            shot = tmp_path / "viewer.png"
            time.sleep(1.0)
            page.screenshot(path=str(shot))
    finally:
        viewer.close()
    assert len(goals) == 1
    g = goals[0]
    assert g.frame == "global" and np.allclose(g.position, [1.0, 0.0, -1.0])
    # the page rendered something: the screenshot is not one flat colour
    import cv2

    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (700, 1000)
    assert img.reshape(-1, 3).std(axis=0).max() > 10


def test_saved_map_and_g2o_views(tmp_path):
    from backend.graph import PoseGraph
    from backend.store import save_map
    from shared.config import CameraConfig
    from shared.messages import Edge, Keyframe, LoopClosure

    cov = np.diag([1e-4, 1e-4, 1e-4, 1e-5]).ravel().tolist()
    pg = PoseGraph()
    for k in range(1, 5):
        pg.add_edge(Edge(from_node=k - 1, to_node=k, t=float(k), translation=[1.0, 0.0, 0.0], yaw=np.pi / 2,
                         covariance=cov))
    pg.add_loop_closure(LoopClosure(from_node=4, to_node=0, translation=[0.0, 0.0, 0.0], yaw=0.0, covariance=cov, id=1))
    pg.optimize()
    cam = CameraConfig(width=32, height=24, fx=20.0, fy=20.0, cx=15.5, cy=11.5, p_BC=[0.0, 0.0, 0.0])
    depth = np.full((24, 32), 2000, "<u2")  # a wall 2 m in front of the camera
    kf = Keyframe(node=0, t=0.0, roll=0.0, pitch=0.0, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, width=32,
                  height=24, T_BC=cam.T_BC.ravel().tolist(), color=bytes(32 * 24 * 3), depth=depth.tobytes())
    save_map(tmp_path / "map", pg, {0: kf})
    v = load_map_view(tmp_path)  # the folder the back end was given: finds map/ inside
    assert len(v.node_p_W) == 5 and len(v.edges) == 4 and v.loops.tolist() == [[4, 0]]
    # a square of 1 m sides: node 2 is one metre north and one east of node 0
    assert np.allclose(v.node_p_W[2], [1.0, 1.0, 0.0], atol=1e-6)
    # node 0 looks north (forward camera): its wall is the plane x = 2 m
    assert len(v.points_W) == 32 * 24 and np.allclose(v.points_W[:, 0], 2.0, atol=1e-9)
    from backend.g2o import read_g2o

    g = load_map_view(tmp_path / "map" / "graph.g2o")
    assert len(g.node_p_W) == 5 and len(g.edges) + len(g.loops) == len(read_g2o(tmp_path / "map" / "graph.g2o").edges)


def test_live_map_update_to_view():
    from shared.messages import MapUpdate
    from tools.viewer import map_view_from_update

    u = MapUpdate(version=2, nodes=[5, 6, 7], poses=[0, 0, 0, 0, 1, 0, -1, 0.5, 1, 1, -1, 1.0],
                  odometry=[5, 6, 6, 7], loops=[7, 5])
    v = map_view_from_update(u)
    assert np.allclose(v.node_p_W[1], [1, 0, -1]) and np.allclose(v.node_yaw, [0, 0.5, 1.0])
    assert v.edges.tolist() == [[0, 1], [1, 2]] and v.loops.tolist() == [[2, 0]]


def test_bad_maps_and_arguments_are_one_line_errors(tmp_path, capsys):
    """A saved map whose metadata edges lack `kind`, a bad port or host, a bad endpoint: the
    viewer says what is wrong and exits with code 2 before serving anything."""
    import argparse
    import json

    from tools import viewer

    src = __import__("conftest").DATA / "relnav_map"
    m = tmp_path / "map"
    shutil.copytree(src, m)
    meta = json.loads((m / "metadata.json").read_text())
    del meta["edges"][3]["kind"]
    (m / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"metadata.json: corrupt map metadata: an entry has no 'kind'"):
        load_map_view(m)

    def run(**kw):
        a = dict(path=str(m), host="127.0.0.1", port=8080, connect=None)
        a.update(kw)
        rc = viewer.main(argparse.Namespace(**a))
        return rc, capsys.readouterr().err.strip()

    for kw, msg in ((dict(path=str(m)), "no 'kind'"), (dict(port=99999), "--port 99999"),
                    (dict(host="999.0.0.1"), "--host 999.0.0.1"), (dict(connect="garbage"), "--connect 'garbage'"),
                    (dict(path=None), "give a PATH")):
        rc, err = run(**kw)
        assert rc == 2 and err.startswith("relnav view: error: ") and msg in err and "\n" not in err, (kw, err)
