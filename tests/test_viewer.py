"""The viser map viewer, driven in a real headless Chromium."""

import shutil
import socket
import time

import numpy as np
import pytest

from tools.viewer import MapView, Viewer, load_map_view, read_tum

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--enable-unsafe-swiftshader", "--disable-quic"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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


def test_browser_shows_map_and_sends_goal(tmp_path):
    from playwright import sync_api as playwright

    goals = []
    viewer = Viewer(port=free_port(), on_goal=goals.append)
    viewer.show(square_map())
    try:
        with playwright.sync_playwright() as pw:
            # a fresh user-data dir each time (playwright passes it as --user-data-dir)
            browser = pw.chromium.launch_persistent_context(str(tmp_path / "profile"), executable_path=CHROMIUM,
                                                            args=ARGS, viewport={"width": 1000, "height": 700})
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{viewer.port}/")
            page.wait_for_selector("canvas", timeout=30000)
            page.get_by_text("40 nodes, 39 edges, 1 loop closures").wait_for(timeout=30000)
            page.get_by_role("button", name="Send goal").click()
            deadline = time.monotonic() + 10
            while not goals and time.monotonic() < deadline:
                time.sleep(0.05)
            page.get_by_text("goal 1 sent").wait_for(timeout=10000)
            shot = tmp_path / "viewer.png"
            time.sleep(1.0)
            page.screenshot(path=str(shot))
            browser.close()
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
