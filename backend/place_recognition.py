"""Place recognition over keyframes, offline: ORB bag of words, then geometric verification with depth.

1. Appearance. ORB features (OpenCV) of each keyframe's colour image are quantised against a binary
   vocabulary that relnav trains and ships (``backend/data/orb_vocab.npz``, see
   :func:`train_vocabulary`: k-majority clustering of ORB descriptors under the Hamming distance,
   Grana et al. 2013) into a tf-idf bag-of-words vector; candidates are the earlier keyframes with
   the highest cosine similarity.
2. Geometry. Descriptor matches (ratio test) between the two keyframes; 3D points of the candidate
   from its depth image; PnP with RANSAC (OpenCV) gives ``T_CiCj``; point-to-plane ICP (Open3D) on
   the two depth point clouds refines it.
3. Covariance. The Gauss-Newton information of the point-to-plane residuals at the ICP solution,
   ``sum J^T J / sigma^2`` with ``J = n^T R [-[p]x, I]`` (right perturbation, ``[omega, v]``),
   multiplied by :data:`COV_INFLATION` (depth errors are correlated across pixels; the factor is
   calibrated on the simulator so that the normalised error squared averages its 6 dof, see the
   test), then mapped to the 4-DoF node frames.

Frames: camera C (OpenCV optical), body B, gravity-aligned node N with ``T_NB = (R(roll, pitch, 0), 0)``
(shared/MODEL.md). The loop closure is ``T_{N_i N_j} = T_{N_i B_i} T_BC T_{C_i C_j} T_CB T_{B_j N_j}``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from shared.geometry import rot_from_euler_zyx, se3, se3_exp, se3_inv, yaw_of
from shared.messages import Keyframe, LoopClosure

__all__ = ["VOCAB_PATH", "COV_INFLATION", "PlaceFeatures", "Vocabulary", "train_vocabulary", "keyframe_features",
           "PlaceDatabase", "verify_pair", "loop_closure_from_camera", "PlaceRecognizer", "hamming"]

VOCAB_PATH = Path(__file__).with_name("data") / "orb_vocab.npz"
#: Covariance inflation of the ICP information. Calibrated on simulated room flights (noisy depth):
#: mean NEES 3.8 for 4 dof (1.0 median, 7% beyond the 99% chi-square bound: the errors are
#: heavy-tailed), checked in tests/test_backend_place_recognition.py.
COV_INFLATION = 40.0
_POP = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise Hamming distances between rows of packed binary descriptors: (n, 32) x (m, 32) -> (n, m)."""
    out = np.empty((len(a), len(b)), dtype=np.int32)
    for s in range(0, len(a), 512):
        x = np.bitwise_xor(a[s:s + 512, None, :], b[None, :, :])
        out[s:s + 512] = _POP[x].sum(axis=2, dtype=np.int32)
    return out


@dataclass
class PlaceFeatures:
    """ORB keypoints ``uv`` (n, 2) px, descriptors (n, 32) uint8, z-depth at each keypoint (m, NaN if none)."""

    uv: np.ndarray
    desc: np.ndarray
    depth: np.ndarray
    bow: np.ndarray | None = None


def orb(gray: np.ndarray, n_features: int = 800) -> tuple[np.ndarray, np.ndarray]:
    det = cv2.ORB_create(nfeatures=n_features, scaleFactor=1.2, nlevels=8, fastThreshold=10)
    kps, desc = det.detectAndCompute(gray, None)
    if desc is None:
        return np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8)
    return np.array([k.pt for k in kps], np.float32), desc


def keyframe_images(kf: Keyframe) -> tuple[np.ndarray, np.ndarray]:
    """(rgb uint8 HxWx3, z-depth float32 m with NaN holes) of a keyframe that carries images."""
    if not kf.color or not kf.depth:
        raise ValueError(f"keyframe {kf.node} carries no colour and depth images")
    rgb = np.frombuffer(kf.color, np.uint8).reshape(kf.height, kf.width, 3)
    d = np.frombuffer(kf.depth, "<u2").reshape(kf.height, kf.width).astype(np.float32) * 1e-3
    d[d == 0] = np.nan
    return rgb, d


def keyframe_features(kf: Keyframe, vocab: "Vocabulary | None" = None) -> PlaceFeatures:
    rgb, depth = keyframe_images(kf)
    uv, desc = orb(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    r = np.clip(np.round(uv[:, 1]).astype(int), 0, kf.height - 1)
    c = np.clip(np.round(uv[:, 0]).astype(int), 0, kf.width - 1)
    f = PlaceFeatures(uv, desc, depth[r, c] if len(uv) else np.zeros(0, np.float32))
    if vocab is not None:
        f.bow = vocab.bow(desc)
    return f


class Vocabulary:
    """Binary visual words (k, 32) uint8 with inverse document frequencies (k,)."""

    def __init__(self, words: np.ndarray, idf: np.ndarray):
        self.words = np.ascontiguousarray(words, dtype=np.uint8)
        self.idf = np.asarray(idf, float)

    @classmethod
    def load(cls, path=VOCAB_PATH) -> "Vocabulary":
        try:
            with np.load(path) as z:
                return cls(z["words"], z["idf"])
        except (OSError, KeyError, ValueError) as e:
            raise ValueError(f"{path}: not a relnav ORB vocabulary: {e}") from None

    def save(self, path) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, words=self.words, idf=self.idf)

    def quantize(self, desc: np.ndarray) -> np.ndarray:
        if len(desc) == 0:
            return np.zeros(0, int)
        return np.argmin(hamming(desc, self.words), axis=1)

    def bow(self, desc: np.ndarray) -> np.ndarray:
        """L2-normalised tf-idf histogram (k,)."""
        h = np.bincount(self.quantize(desc), minlength=len(self.words)).astype(float)
        v = h / max(1.0, h.sum()) * self.idf
        n = np.linalg.norm(v)
        return v / n if n > 0 else v


def train_vocabulary(descriptor_sets: list[np.ndarray], k: int = 256, iterations: int = 8, seed: int = 0) -> Vocabulary:
    """k-majority clustering of binary descriptors (one array per training image) and idf weights
    ``log(N_images / n_images_with_word)``."""
    rng = np.random.default_rng(seed)
    D = np.concatenate(descriptor_sets)
    words = D[rng.choice(len(D), k, replace=False)].copy()
    bits = np.unpackbits(D, axis=1)
    for _ in range(iterations):
        a = np.argmin(hamming(D, words), axis=1)
        for w in range(k):
            m = a == w
            if m.any():
                words[w] = np.packbits(bits[m].mean(axis=0) >= 0.5)
            else:
                words[w] = D[rng.integers(len(D))]
    tmp = Vocabulary(words, np.ones(k))
    df = np.zeros(k)
    for d in descriptor_sets:
        df[np.unique(tmp.quantize(d))] += 1
    idf = np.log(len(descriptor_sets) / np.maximum(df, 1.0))
    return Vocabulary(words, idf)


class PlaceDatabase:
    """Bag-of-words vectors of the keyframes seen so far; query by cosine similarity."""

    def __init__(self):
        self.nodes: list[int] = []
        self.vecs: list[np.ndarray] = []

    def add(self, node: int, bow: np.ndarray) -> None:
        self.nodes.append(int(node))
        self.vecs.append(bow)

    def query(self, bow: np.ndarray, exclude_after: int, top_k: int = 3, min_score: float = 0.1) -> list[tuple[int, float]]:
        """Best matches among nodes ``<= exclude_after`` (skip the recent past: it always looks alike)."""
        if not self.nodes:
            return []
        nodes = np.array(self.nodes)
        s = np.array(self.vecs) @ bow
        s[nodes > exclude_after] = -1
        order = np.argsort(-s)[:top_k]
        return [(int(nodes[k]), float(s[k])) for k in order if s[k] >= min_score]


# ---------------------------------------------------------------------------------------------
# Geometric verification
# ---------------------------------------------------------------------------------------------
def _K(kf: Keyframe) -> np.ndarray:
    return np.array([[kf.fx, 0.0, kf.cx], [0.0, kf.fy, kf.cy], [0.0, 0.0, 1.0]])


def _backproject(uv, z, K) -> np.ndarray:
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * z
    return np.column_stack([x, y, z])


def _cloud(depth: np.ndarray, K: np.ndarray, step: int = 4, zmax: float = 4.0) -> np.ndarray:
    r, c = np.mgrid[0:depth.shape[0]:step, 0:depth.shape[1]:step]
    z = depth[r, c]
    ok = np.isfinite(z) & (z < zmax)
    uv = np.column_stack([c[ok], r[ok]]).astype(float)
    return _backproject(uv, z[ok], K)


def _icp_information(P_src: np.ndarray, Q: np.ndarray, N: np.ndarray, T: np.ndarray, max_dist: float):
    """Point-to-plane residuals of source points ``P_src`` mapped by ``T`` (source -> target) against
    target points ``Q`` with normals ``N``; returns (information 6x6 in [omega, v] right-perturbed,
    residual sigma, number of correspondences)."""
    from scipy.spatial import cKDTree

    R, t = T[:3, :3], T[:3, 3]
    Pw = P_src @ R.T + t
    d, idx = cKDTree(Q).query(Pw, distance_upper_bound=max_dist)
    ok = np.isfinite(d)
    if ok.sum() < 50:
        return None, np.inf, int(ok.sum())
    p, q, n = P_src[ok], Q[idx[ok]], N[idx[ok]]
    r = np.einsum("ij,ij->i", n, Pw[ok] - q)
    nR = n @ R  # n^T R
    J = np.column_stack([np.cross(p, nR), nR])  # d r / d[omega, v]: n^T R (-[p]x omega + v)
    sigma2 = float(np.mean(r**2))
    return J.T @ J / max(sigma2, 1e-8), np.sqrt(sigma2), int(ok.sum())


@dataclass
class Verification:
    T_CiCj: np.ndarray  # pose of the current camera (j) in the candidate camera (i)
    cov6: np.ndarray  # [omega, v], right-perturbed
    n_pnp_inliers: int
    icp_fitness: float
    icp_rmse: float
    notes: list[str] = field(default_factory=list)


def verify_pair(kf_i: Keyframe, f_i: PlaceFeatures, kf_j: Keyframe, f_j: PlaceFeatures, min_inliers: int = 25,
                ratio: float = 0.8, icp_max_dist: float = 0.08) -> Verification | None:
    """Geometric check of candidate keyframe i against current keyframe j. None when it fails."""
    import open3d as o3d

    if len(f_i.desc) < min_inliers or len(f_j.desc) < min_inliers:
        return None
    m = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(f_j.desc, f_i.desc, k=2)
    pairs = [(a.queryIdx, a.trainIdx) for a, *b in m if b and a.distance < ratio * b[0].distance]
    pairs = [(qj, ti) for qj, ti in pairs if np.isfinite(f_i.depth[ti])]
    if len(pairs) < min_inliers:
        return None
    qj, ti = np.array(pairs).T
    K_i, K_j = _K(kf_i), _K(kf_j)
    X_i = _backproject(f_i.uv[ti], f_i.depth[ti], K_i)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(X_i, f_j.uv[qj].astype(np.float64), K_j, None, iterationsCount=300,
                                            reprojectionError=3.0, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < min_inliers:
        return None
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(X_i[inl], f_j.uv[qj][inl].astype(np.float64), K_j, None, rvec, tvec)
    T_CjCi = se3(cv2.Rodrigues(rvec)[0], tvec.ravel())
    T = se3_inv(T_CjCi)  # T_CiCj: maps points of camera j into camera i
    # ICP (point to plane): source = cloud of j, target = cloud of i.
    _, d_i = keyframe_images(kf_i)
    _, d_j = keyframe_images(kf_j)
    P_j, P_i = _cloud(d_j, K_j), _cloud(d_i, K_i)
    if len(P_j) < 100 or len(P_i) < 100:
        return None
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P_j))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P_i))
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.1, max_nn=30))
    reg = o3d.pipelines.registration.registration_icp(
        src, tgt, icp_max_dist, T, o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=30))
    notes = []
    if reg.fitness < 0.3:
        return None
    T_icp = np.asarray(reg.transformation)
    # The ICP correction should be small: PnP and ICP must agree.
    d = se3_inv(T) @ T_icp
    if np.linalg.norm(d[:3, 3]) > 0.15 or np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))) > 5:
        return None
    info, sig, n_corr = _icp_information(P_j, P_i, np.asarray(tgt.normals), T_icp, icp_max_dist)
    if info is None:
        return None
    try:
        cov = np.linalg.inv(info) * COV_INFLATION
    except np.linalg.LinAlgError:
        return None
    if np.linalg.cond(info) > 1e10:
        notes.append("ICP degenerate in some direction (covariance large there)")
    return Verification(T_icp, 0.5 * (cov + cov.T), len(inl), float(reg.fitness), float(reg.inlier_rmse), notes)


def _T_NB(roll: float, pitch: float) -> np.ndarray:
    return se3(rot_from_euler_zyx(roll, pitch, 0.0), np.zeros(3))


def _node_relative4(T_CiCj, kf_i: Keyframe, kf_j: Keyframe) -> tuple[np.ndarray, np.ndarray]:
    T_BC = np.asarray(kf_i.T_BC, float).reshape(4, 4)
    T = _T_NB(kf_i.roll, kf_i.pitch) @ T_BC @ T_CiCj @ se3_inv(T_BC) @ se3_inv(_T_NB(kf_j.roll, kf_j.pitch))
    return np.array([*T[:3, 3], yaw_of(T[:3, :3])]), T


def loop_closure_from_camera(v: Verification, kf_i: Keyframe, kf_j: Keyframe, lc_id: int,
                             max_tilt_deg: float = 5.0) -> LoopClosure | None:
    """The 4-DoF loop closure ``i -> j`` from a verified camera pose, with its covariance mapped by
    a numerical Jacobian of the 6-DoF camera tangent to ``[x, y, z, yaw]``. None if the relative
    pose has roll or pitch (gravity-aligned nodes cannot)."""
    p4, T = _node_relative4(v.T_CiCj, kf_i, kf_j)
    Rz = T[:3, :3]
    tilt = np.degrees(np.arccos(np.clip(Rz[2, 2], -1, 1)))
    if tilt > max_tilt_deg:
        return None
    J = np.zeros((4, 6))
    h = 1e-6
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = h
        p, _ = _node_relative4(v.T_CiCj @ se3_exp(xi), kf_i, kf_j)
        d = p - p4
        d[3] = (d[3] + np.pi) % (2 * np.pi) - np.pi
        J[:, k] = d / h
    C4 = J @ v.cov6 @ J.T
    C4 = 0.5 * (C4 + C4.T) + np.eye(4) * 1e-10
    return LoopClosure(from_node=kf_i.node, to_node=kf_j.node, translation=p4[:3].tolist(), yaw=float(p4[3]),
                       covariance=C4.ravel().tolist(), source="place-recognition", id=int(lc_id))


class PlaceRecognizer:
    """Keyframes in, loop closures out: ``add(kf)`` returns verified loop closures to earlier nodes."""

    def __init__(self, vocab: Vocabulary | None = None, min_gap: int = 20, top_k: int = 3, min_score: float = 0.1):
        self.vocab = vocab if vocab is not None else Vocabulary.load()
        self.db = PlaceDatabase()
        self.kfs: dict[int, Keyframe] = {}
        self.feats: dict[int, PlaceFeatures] = {}
        self.min_gap, self.top_k, self.min_score = min_gap, top_k, min_score

    @staticmethod
    def loop_closure_id(i: int, j: int) -> int:
        """Deterministic id of the loop closure i -> j (kept apart from operator / robot ids, and the
        same after a restart, so a re-found loop closure is recognised as a duplicate)."""
        return (1 << 50) + (int(j) << 24) + int(i)

    def index(self, kf: Keyframe) -> PlaceFeatures:
        """Add a keyframe to the database without searching (rebuilding after a restart)."""
        f = keyframe_features(kf, self.vocab)
        self.db.add(kf.node, f.bow)
        self.kfs[kf.node] = kf
        self.feats[kf.node] = f
        return f

    def add(self, kf: Keyframe, extra_candidates=()) -> list[LoopClosure]:
        f = keyframe_features(kf, self.vocab)
        cands = [n for n, _ in self.db.query(f.bow, kf.node - self.min_gap, self.top_k, self.min_score)]
        cands += [n for n in extra_candidates if n in self.kfs and n not in cands]
        out = []
        for n in cands:
            v = verify_pair(self.kfs[n], self.feats[n], kf, f)
            if v is None:
                continue
            lc = loop_closure_from_camera(v, self.kfs[n], kf, self.loop_closure_id(n, kf.node))
            if lc is not None:
                out.append(lc)
        self.db.add(kf.node, f.bow)
        self.kfs[kf.node] = kf
        self.feats[kf.node] = f
        return out


__all__ += ["Verification", "keyframe_images", "orb"]
