"""The front end run offline over a recording (``relnav run``): sensor messages and VO results in
arrival order through the relative MEKF, the edges chained into a global trajectory.

With ``vo="synthetic"`` the VO is :mod:`frontend.synthetic_vo` drawn from the truth beside the bag
(the images' time stamps are used, their pixels are not). No file I/O here except reading the
recording; :mod:`tools.run` writes the outputs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared.config import VehicleConfig
from shared.geometry import quat_exp, quat_log, quat_mul, quat_conj, quat_to_rot, rot_z, se3
from shared.messages import Edge, ImuSample, RgbdFrame, SonarSample
from frontend.config import FrontendConfig
from frontend.mekf.filter import RelativeMekf
from frontend.mekf.global_chain import GlobalChain
from frontend.synthetic_vo import draw_vo

__all__ = ["RunOutput", "interp_poses", "run_recording", "run_messages"]


@dataclass
class RunOutput:
    t: np.ndarray  # (T,) filter output times (every IMU sample)
    node: np.ndarray  # (T,) current node id
    x: np.ndarray  # (T, nx) state vectors (frontend.mekf.state layout)
    P: np.ndarray  # (T, n, n) MODEL.md error-state covariance (14 or 20)
    node_id: np.ndarray  # (K,)
    node_t: np.ndarray  # (K,) image time of each node's keyframe (node 0: filter start)
    edges: list[Edge]
    T_WN0: np.ndarray  # node 0's global pose used for the chain
    counts: dict = field(default_factory=dict)
    vo_keyframe_T_WB: np.ndarray | None = None  # true body poses at the keyframes (synthetic VO)
    n_vo: int = 0
    P_global_pos: np.ndarray | None = None  # (T, 3, 3) from the filter's global consider states
    config: FrontendConfig | None = None  # the effective configuration

    def global_poses(self) -> tuple[np.ndarray, np.ndarray, GlobalChain]:
        """Chained global body poses ``T_WN(node) T_NB`` (T, 4, 4) and 3x3 position covariances."""
        chain = GlobalChain(T_WN0=self.T_WN0)
        for e in self.edges:
            chain.add_edge(e)
        T = np.empty((self.t.size, 4, 4))
        C = np.empty((self.t.size, 3, 3))
        for i, (j, x, P) in enumerate(zip(self.node, self.x, self.P)):
            T[i] = chain.vehicle_pose(int(j), se3(quat_to_rot(x[3:7]), x[0:3]))
            C[i] = chain.position_cov(int(j), x[0:3], P[0:3, 0:3])
        if self.P_global_pos is not None:
            C = self.P_global_pos
        return T, C, chain


def interp_poses(t_truth, p_W, q_WB_xyzw, t) -> np.ndarray:
    """Body poses (len(t), 4, 4) at times ``t`` from a truth table: linear position, slerp rotation."""
    t = np.asarray(t, float)
    i = np.clip(np.searchsorted(t_truth, t, side="right") - 1, 0, len(t_truth) - 2)
    a = np.clip((t - t_truth[i]) / (t_truth[i + 1] - t_truth[i]), 0.0, 1.0)
    out = np.tile(np.eye(4), (t.size, 1, 1))
    for k in range(t.size):
        q0, q1 = q_WB_xyzw[i[k]], q_WB_xyzw[i[k] + 1]
        q = quat_mul(q0, quat_exp(a[k] * quat_log(quat_mul(quat_conj(q0), q1))))
        out[k, :3, :3] = quat_to_rot(q)
        out[k, :3, 3] = (1 - a[k]) * p_W[i[k]] + a[k] * p_W[i[k] + 1]
    return out


def _sampled_initial_state(truth, t0, T_WN0, cfg, vehicle, rng):
    from shared.geometry import quat_from_rot, so3_exp
    from frontend.mekf.state import make_state

    P0 = RelativeMekf(cfg.filter, vehicle).P[:14, :14]
    e = np.linalg.cholesky(P0) @ rng.normal(size=14)
    T0 = interp_poses(truth["t"], truth["p_W"], truth["q_WB_xyzw"], [t0])[0]
    R_rel = T_WN0[:3, :3].T @ T0[:3, :3]
    i = int(np.clip(np.searchsorted(truth["t"], t0), 0, truth["t"].size - 1))
    ext = {}
    if cfg.filter.use_extrinsics:
        ext = dict(q_BC_xyzw=vehicle.camera.q_BC_xyzw, p_BC=vehicle.camera.p_BC)
    return make_state(q_NB_xyzw=quat_from_rot(R_rel @ so3_exp(-e[3:6])), v_B=truth["v_B"][i] - e[6:9],
                      b_g=truth["b_g"][i] - e[9:12], b_a=truth["b_a"][i][:2] - e[12:14], **ext)


def run_messages(messages, vehicle: VehicleConfig, cfg: FrontendConfig, vo_events, T_WN0=None,
                 progress=None, x0=None) -> RunOutput:
    """Run the filter over time-ordered sensor ``messages`` merged with ``vo_events``
    (``(arrival_time, VoResult)``, sorted). ``progress(t)`` is called with the IMU time. ``x0``:
    initial state (default: level from the first accelerometer sample, at rest, zero biases)."""
    f = RelativeMekf(cfg.filter, vehicle, x0=x0)
    if T_WN0 is not None:
        f.psi_WN = float(np.arctan2(T_WN0[1, 0], T_WN0[0, 0]))
    psi0 = f.psi_WN
    f.record = []
    vo_i = 0
    edges: list[Edge] = []
    for msg in messages:
        t = msg.t
        while vo_i < len(vo_events) and vo_events[vo_i][0] <= t:
            f.on_vo(vo_events[vo_i][1])
            vo_i += 1
        if isinstance(msg, ImuSample):
            f.on_imu(msg)
            if progress is not None:
                progress(t)
        elif isinstance(msg, SonarSample):
            f.on_sonar(msg)
    f.flush()
    edges += f.pop_edges()
    rec = f.record
    f.record = None
    nm = f.n_model
    if T_WN0 is None:
        T_WN0 = se3(np.eye(3), [0.0, 0.0, f.d_node if f.d_node is not None else 0.0])
    Cg = None
    if f.n_consider:
        yaw = {0: psi0}
        for e in edges:
            yaw[e.to_node] = yaw[e.from_node] + e.yaw
        Cg = np.array([f.global_position_cov(r[3], yaw[r[1]], r[2][0:3]) for r in rec])
    return RunOutput(
        P_global_pos=Cg,
        t=np.array([r[0] for r in rec]), node=np.array([r[1] for r in rec], dtype=np.int64),
        x=np.array([r[2] for r in rec]), P=np.array([r[3][:nm, :nm] for r in rec]),
        node_id=np.array([n.node for n in f.nodes], dtype=np.int64), node_t=np.array([n.t for n in f.nodes]),
        edges=edges, T_WN0=T_WN0, counts={**dict(f.counts), "sonar": f.sonar_counts.tolist(),
                                          "accel": f.accel_counts.tolist()}, n_vo=vo_i)


def run_recording(input_dir: str | Path, cfg: FrontendConfig, seed: int = 0, vo: str = "synthetic",
                  progress: bool = True, init: str = "accel",
                  global_covariance: bool = True) -> tuple[RunOutput, dict, VehicleConfig]:
    """Run over a ``relnav simulate`` directory. Returns ``(output, truth, vehicle)``.

    ``global_covariance`` turns on the filter's global consider states (when the configuration has
    the keyframe clones) so that the chained global position has a covariance; the estimate is
    the same either way.

    ``init="accel"``: the filter starts as it would in flight (level from the first accelerometer
    sample, at rest, zero biases). ``init="truth-sampled"`` (Monte Carlo consistency): the truth at
    the first sample perturbed by a draw from the filter's initial covariance, as the NEES test
    assumes."""
    from shared.bag import read_bag, read_truth, read_vehicle

    if vo != "synthetic":
        raise ValueError(f"--vo {vo}: only 'synthetic' is available in this version")
    input_dir = Path(input_dir)
    if global_covariance and cfg.filter.keyframe_clone and not cfg.filter.global_covariance:
        import msgspec

        cfg = msgspec.structs.replace(cfg, filter=msgspec.structs.replace(cfg.filter, global_covariance=True))
    vehicle = read_vehicle(input_dir)
    truth = read_truth(input_dir)
    msgs = []
    img_t = []
    for m in read_bag(input_dir, vehicle, order="record"):
        if isinstance(m, RgbdFrame):
            img_t.append(m.t)  # the synthetic VO uses only the image times
        else:
            msgs.append(m)
    img_t = np.asarray(img_t)
    rng = np.random.default_rng(seed)
    T_WB_img = interp_poses(truth["t"], truth["p_W"], truth["q_WB_xyzw"], img_t)
    svo = draw_vo(img_t, T_WB_img, vehicle.camera.T_BC, cfg.synthetic_vo, rng)
    vo_events = sorted(zip(svo.arrivals.tolist(), svo.results), key=lambda e: e[0])
    t0 = next(m.t for m in msgs if isinstance(m, ImuSample))
    T0 = interp_poses(truth["t"], truth["p_W"], truth["q_WB_xyzw"], [t0])[0]
    yaw0 = np.arctan2(T0[1, 0], T0[0, 0])
    T_WN0 = se3(rot_z(yaw0), T0[:3, 3])  # node 0 in W: the known start pose (gravity-aligned)
    bar = None
    cb = None
    if progress:
        from tqdm import tqdm

        t_end = truth["t"][-1] if truth["t"].size else msgs[-1].t
        bar = tqdm(total=round(t_end - t0, 1), unit="s", desc="relnav run", leave=False)
        state = {"last": t0}

        def cb(t):
            if t - state["last"] >= 0.5:
                bar.update(round(t - state["last"], 1))
                state["last"] = t

    x0 = None
    if init == "truth-sampled":
        x0 = _sampled_initial_state(truth, t0, T_WN0, cfg, vehicle, np.random.default_rng([seed, 1]))
    elif init != "accel":
        raise ValueError(f"init must be 'accel' or 'truth-sampled', got {init!r}")
    out = run_messages(msgs, vehicle, cfg, vo_events, T_WN0=T_WN0, progress=cb, x0=x0)
    if bar is not None:
        bar.close()
    out.vo_keyframe_T_WB = svo.keyframe_T_WB
    out.config = cfg
    return out, truth, vehicle
