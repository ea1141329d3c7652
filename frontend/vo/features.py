"""ORB features (FAST corners + rotated BRIEF, OpenCV) spread over the image, and their matching.

Pixel coordinates follow OpenCV: ``(u, v)`` with the centre of the top-left pixel at (0, 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from frontend.vo_config import VoConfig

__all__ = ["Features", "make_detector", "detect", "match", "track_klt"]

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 10, 0.03)


@dataclass(frozen=True)
class Features:
    """N features of one image.

    uv: (N, 2) float32 raw pixels (where the detector found them in the image); desc: (N, 32) uint8
    ORB descriptors; scale: (N,) float32 pyramid scale of each keypoint (1 at full resolution,
    ``scale_factor**octave`` above), which sets its localisation uncertainty. uv_ideal: (N, 2)
    the same features in ideal (undistorted pinhole) pixels (:mod:`.camera`), or None when the
    camera has no distortion (then :attr:`ideal` is ``uv``).
    """

    uv: np.ndarray
    desc: np.ndarray
    scale: np.ndarray
    uv_ideal: np.ndarray | None = None

    @property
    def ideal(self) -> np.ndarray:
        """(N, 2) float64 ideal pixels."""
        return np.asarray(self.uv if self.uv_ideal is None else self.uv_ideal, np.float64)

    def __len__(self) -> int:
        return int(self.uv.shape[0])


def make_detector(cfg: VoConfig):
    """An ``cv2.ORB`` detecting twice the wanted number (the grid keeps the best per cell)."""
    return cv2.ORB_create(
        nfeatures=2 * cfg.n_features, scaleFactor=cfg.scale_factor, nlevels=cfg.n_levels,
        edgeThreshold=19, patchSize=19, fastThreshold=cfg.fast_threshold,
    )


def _grid_select(uv: np.ndarray, response: np.ndarray, shape: tuple[int, int], cfg: VoConfig) -> np.ndarray:
    """Indices of the strongest keypoints, at most ``n_features / cells`` per grid cell."""
    h, w = shape
    per_cell = max(1, int(np.ceil(cfg.n_features / (cfg.grid_cols * cfg.grid_rows))))
    col = np.minimum((uv[:, 0] * cfg.grid_cols / w).astype(np.int64), cfg.grid_cols - 1)
    row = np.minimum((uv[:, 1] * cfg.grid_rows / h).astype(np.int64), cfg.grid_rows - 1)
    cell = row * cfg.grid_cols + col
    order = np.lexsort((-response, cell))  # by cell, strongest first within a cell
    cell_sorted = cell[order]
    first = np.searchsorted(cell_sorted, cell_sorted, side="left")
    rank = np.arange(order.size) - first
    return order[rank < per_cell]


def detect(gray: np.ndarray, orb, cfg: VoConfig) -> Features:
    """ORB keypoints and descriptors of a grey HxW uint8 image, spread over a grid."""
    kps, desc = orb.detectAndCompute(gray, None)
    if desc is None or len(kps) == 0:
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8), np.zeros(0, np.float32))
    uv = np.array([k.pt for k in kps], dtype=np.float32)
    response = np.array([k.response for k in kps], dtype=np.float32)
    octave = np.array([k.octave & 0xFF for k in kps], dtype=np.float32)
    keep = _grid_select(uv, response, gray.shape, cfg)
    uv, desc, octave = uv[keep], desc[keep], octave[keep]
    if cfg.subpixel and uv.shape[0] > 0:
        uv = cv2.cornerSubPix(gray, uv.reshape(-1, 1, 2).copy(), (3, 3), (-1, -1), _SUBPIX_CRITERIA).reshape(-1, 2)
    scale = np.power(np.float32(cfg.scale_factor), octave).astype(np.float32)
    return Features(uv=np.ascontiguousarray(uv, np.float32), desc=np.ascontiguousarray(desc), scale=scale)


def match(desc_ref: np.ndarray, desc_cur: np.ndarray, cfg: VoConfig, matcher,
          uv_pred: np.ndarray | None = None, uv_cur: np.ndarray | None = None) -> np.ndarray:
    """Matches reference -> current as an (M, 2) int array of ``[i_ref, i_cur]``.

    Best of two nearest neighbours (Hamming) with Lowe's ratio test and a distance ceiling;
    each current feature is used at most once (the closest wins). With ``uv_pred`` (the
    reference features' predicted pixels in the current image, (N_ref, 2), NaN when not
    predicted) and ``uv_cur``, matches landing farther than ``prior_gate_px`` are dropped.
    """
    if len(desc_ref) < 2 or len(desc_cur) < 2:
        return np.zeros((0, 2), np.int64)
    knn = matcher.knnMatch(desc_ref, desc_cur, k=2)
    rows = [(m[0].queryIdx, m[0].trainIdx, m[0].distance, m[1].distance) for m in knn if len(m) == 2]
    if not rows:
        return np.zeros((0, 2), np.int64)
    a = np.array(rows, dtype=np.float64)
    ok = (a[:, 2] <= cfg.max_hamming) & (a[:, 2] < cfg.ratio_test * a[:, 3])
    a = a[ok]
    pairs = a[:, :2].astype(np.int64)
    if uv_pred is not None and uv_cur is not None and pairs.shape[0] > 0:
        d = np.linalg.norm(uv_pred[pairs[:, 0]] - uv_cur[pairs[:, 1]], axis=1)
        keep = ~(d > cfg.prior_gate_px)  # NaN predictions are kept
        pairs, a = pairs[keep], a[keep]
    # one reference feature per current feature: keep the smallest distance
    order = np.lexsort((a[:, 2], pairs[:, 1]))
    pairs = pairs[order]
    first = np.ones(pairs.shape[0], bool)
    first[1:] = pairs[1:, 1] != pairs[:-1, 1]
    return pairs[first]


def track_klt(gray_ref: np.ndarray, gray_cur: np.ndarray, uv_ref: np.ndarray, uv_init: np.ndarray,
              cfg: VoConfig, levels: int | None = None, max_shift: float | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel positions in ``gray_cur`` of the patches at ``uv_ref`` in ``gray_ref`` (pyramidal
    Lucas-Kanade started at ``uv_init``, e.g. the pixels predicted by a pose).

    uv_ref, uv_init: (N, 2) px. Returns ``(uv_cur (N, 2) float64, ok (N,) bool)``; ``ok`` is False
    where LK failed or moved more than ``max_shift`` (default ``klt_max_shift_px``) from ``uv_init``.
    ``levels`` overrides ``klt_levels`` (pyramid levels above full resolution).
    """
    n = uv_ref.shape[0]
    if n == 0:
        return np.zeros((0, 2)), np.zeros(0, bool)
    p0 = np.ascontiguousarray(uv_ref, np.float32).reshape(-1, 1, 2)
    p1 = np.ascontiguousarray(uv_init, np.float32).reshape(-1, 1, 2).copy()
    win = (cfg.klt_window, cfg.klt_window)
    p1, status, _ = cv2.calcOpticalFlowPyrLK(
        gray_ref, gray_cur, p0, p1, winSize=win, maxLevel=cfg.klt_levels if levels is None else levels,
        criteria=(cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.01),
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    uv = p1.reshape(-1, 2).astype(np.float64)
    gate = cfg.klt_max_shift_px if max_shift is None else max_shift
    ok = status.reshape(-1).astype(bool) & (np.linalg.norm(uv - uv_init, axis=1) <= gate)
    return uv, ok
