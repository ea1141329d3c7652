"""Fixtures shared by the tests: free local ports and zenoh endpoints, the environment for child
processes, a child process whose output is collected line by line (``Child``, killed at teardown
when a test leaves it running), and the chromium flags of the browser tests."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

#: The repository root: child processes run from here with it on their PYTHONPATH.
ROOT = Path(__file__).resolve().parents[1]
#: Data files small enough to live in the repository (tests read nothing outside it).
DATA = Path(__file__).resolve().parent / "data"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def free_port():
    """A callable returning a TCP port on 127.0.0.1 that was free a moment ago."""
    return _free_port


class Child:
    """A ``relnav`` command (``Child("backend", "--map", ...)``) or a script (``script=path``) as a
    child process from the repository root, stdout and stderr merged and collected line by line by a
    reader thread. Every one started is killed at the end of its test (``_kill_children``), also
    when the test fails."""

    running: list[subprocess.Popen] = []

    def __init__(self, *args: str, env: dict | None = None, script: str | None = None):
        env = dict(os.environ if env is None else env, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
        cmd = [sys.executable, script, *args] if script else [sys.executable, "-m", "tools.cli", *args]
        self.p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                                  cwd=ROOT)
        Child.running.append(self.p)
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.p.stdout:
            self.lines.append(line.rstrip())

    def wait_for(self, text: str, timeout: float) -> bool:
        """True as soon as a line contains ``text``; False after ``timeout`` s or once the process
        has ended without such a line (its last lines read first)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(text in line for line in self.lines):
                return True
            if self.p.poll() is not None:
                time.sleep(0.2)
                return any(text in line for line in self.lines)
            time.sleep(0.05)
        return False

    def stop(self, timeout: float = 60.0) -> tuple[int, float]:
        """SIGTERM; (exit code, seconds it took to exit)."""
        t0 = time.monotonic()
        self.p.send_signal(signal.SIGTERM)
        rc = self.p.wait(timeout)
        time.sleep(0.2)  # the reader thread takes the last lines
        return rc, time.monotonic() - t0

    def output(self) -> str:
        return "\n".join(self.lines)


@pytest.fixture(autouse=True)
def _kill_children():
    """Whatever ``Child`` a test started and left running is killed when the test ends."""
    yield
    while Child.running:
        p = Child.running.pop()
        if p.poll() is None:
            p.kill()
            p.wait(10)


@pytest.fixture
def endpoint() -> str:
    """A zenoh endpoint on a free local port."""
    return f"tcp/127.0.0.1:{_free_port()}"


@pytest.fixture
def child_env() -> dict[str, str]:
    """The environment of a child process that imports this checkout (unbuffered output)."""
    return dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")


def synthetic_scene(rng, K, n: int = 200, z_range=(1.0, 5.0), motion_sigma: float = 0.1):
    """A random rigid scene for the VO refinement's Monte Carlo tests: ``n`` keyframe pixels
    ``uv_r`` with true depths in ``z_range`` (m), the true motion ``T`` (current camera in the
    keyframe's, ``se3_exp`` of a draw with ``motion_sigma`` per axis), the keyframe's points
    back-projected from depths with the Kinect-like noise ``sigma_z = 0.0012 + 0.0019 (z - 0.4)^2``
    (``P_meas`` and its covariances ``S``), the points in the current camera ``p`` and their exact
    pixels ``uv``. Returns a dict of those arrays."""
    from frontend.vo.keyframe import back_project
    from shared.geometry import se3_exp

    uv_r = np.stack([rng.uniform(20, 620, n), rng.uniform(20, 460, n)], 1)
    z = rng.uniform(z_range[0], z_range[1], n)
    T = se3_exp(np.concatenate([rng.normal(0, motion_sigma, 3), rng.normal(0, motion_sigma, 3)]))
    P_true, _ = back_project(uv_r, z, np.zeros(n), np.zeros(n), K)
    sz_r = 0.0012 + 0.0019 * (z - 0.4) ** 2
    P_meas, S = back_project(uv_r, z + rng.normal(0, 1, n) * sz_r, np.zeros(n), sz_r, K)
    p = (P_true - T[:3, 3]) @ T[:3, :3]
    uv = np.stack([K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]], 1)
    return {"uv_r": uv_r, "z": z, "T": T, "P_true": P_true, "P_meas": P_meas, "S": S, "p": p, "uv": uv}


#: The headless Chromium of the browser tests (Debian's package) and its flags.
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--enable-unsafe-swiftshader", "--disable-quic"]


@contextlib.contextmanager
def browser_page(profile_dir, url: str, size=(1000, 700)):
    """A page of a real headless Chromium (a fresh user-data dir ``profile_dir``, passed by
    playwright as --user-data-dir) at ``url``, once its canvas is there; the browser closes after."""
    from playwright import sync_api as playwright

    with playwright.sync_playwright() as pw:
        browser = pw.chromium.launch_persistent_context(str(profile_dir), executable_path=CHROMIUM, args=CHROMIUM_ARGS,
                                                        viewport={"width": size[0], "height": size[1]})
        try:
            page = browser.new_page()
            page.goto(url)
            page.wait_for_selector("canvas", timeout=30000)
            yield page
        finally:
            browser.close()


# ------------------------------------------------------------------ the MEKF on its own model
def model_flight(seed: int, duration: float, vo_cfg=None, veh=None, **fly):
    """``(flight, vo, rng)``: a flight of the filter's own model (:func:`tools.synthetic.modelsim.simulate_flight`,
    ``fly`` its options) and synthetic VO drawn for its images (``vo_cfg``: a SyntheticVoConfig,
    default the defaults), all from ``default_rng(seed)``; ``veh`` default ``VehicleConfig()``."""
    from shared.config import VehicleConfig
    from tools.synthetic import modelsim
    from tools.synthetic.vo import SyntheticVoConfig, draw_vo

    veh = veh or VehicleConfig()
    rng = np.random.default_rng(seed)
    fl = modelsim.simulate_flight(veh, duration, rng, **fly)
    vo = draw_vo(fl.t[fl.img_idx], fl.T_WB(fl.img_idx), veh.camera.T_BC, vo_cfg or SyntheticVoConfig(), rng)
    return fl, vo, rng


def model_filter(fl, rng=None, recorder=None, veh=None, **kw):
    """A RelativeMekf (``FilterConfig(**kw)``) started at the flight's truth, perturbed by a draw from
    its initial covariance with ``rng`` (None: unperturbed; the extrinsics too when it estimates them)."""
    from shared.config import VehicleConfig
    from frontend.config import FilterConfig
    from frontend.mekf.filter import RelativeMekf
    from tools.synthetic import modelsim

    veh = veh or VehicleConfig()
    f = RelativeMekf(FilterConfig(**kw), veh, d_node0=float(fl.p_W[0, 2]), recorder=recorder)
    f.set_initial_state(modelsim.initial_state(fl, f.P, rng, veh.camera if f.cfg.use_extrinsics else None, L=f.L))
    return f


def num_jac(f, n: int, eps: float = 1e-6) -> np.ndarray:
    """Central-difference Jacobian (m x n) of ``f`` (a function of an n-vector) at 0."""
    cols = []
    for i in range(n):
        e = np.zeros(n)
        e[i] = eps
        cols.append((f(e) - f(-e)) / (2 * eps))
    return np.stack(cols, axis=1)


def rel_err(A, B) -> float:
    """``|A - B| / |B|`` (Frobenius; ``|B|`` at least 1e-6)."""
    return np.linalg.norm(A - B) / max(np.linalg.norm(B), 1e-6)


def random_true_state(rng, L, b_scale: float = 0.0) -> np.ndarray:
    """A random true-state vector in layout ``L`` for the MEKF Jacobian tests, assembled here block
    by block from shared.geometry (not by frontend.mekf.state); roll and pitch kept realistic but
    large, pitch away from +-90 deg (Euler singular). With ``L.kf_error`` the keyframe-image error
    ``b_K`` (``b_scale`` times a standard normal) and its flag (initialised)."""
    from shared.geometry import euler_zyx_from_rot, quat_from_rot, quat_normalize, quat_to_rot, rot_from_euler_zyx

    r, p, y = euler_zyx_from_rot(quat_to_rot(quat_normalize(rng.normal(size=4))))
    q = quat_from_rot(rot_from_euler_zyx(np.clip(r, -1.2, 1.2), np.clip(p, -1.0, 1.0), y))
    x = [rng.normal(size=3), q, rng.normal(size=3), 0.1 * rng.normal(size=3), 0.1 * rng.normal(size=2)]
    if L.ext:
        x += [quat_normalize(rng.normal(size=4)), 0.2 * rng.normal(size=3)]
    if L.baz:
        x += [0.1 * rng.normal(size=1)]
    if L.td:
        x += [0.02 * rng.normal(size=1)]
    if L.kf_error:
        x += [b_scale * rng.normal(size=6), [1.0]]
    # q_NBr (keyframe roll and pitch) and d_node (node down) always end the state
    x += [quat_from_rot(rot_from_euler_zyx(0.3 * rng.normal(), 0.3 * rng.normal(), 0.0)), [rng.normal()]]
    x = np.concatenate(x)
    assert x.size == L.nx
    return x
