"""Pose from 3-D keyframe points and their 2-D matches: PnP inside RANSAC (cv2.solvePnPRansac)."""

from __future__ import annotations

import cv2
import numpy as np

from shared.geometry import se3, se3_inv
from frontend.vo_config import VoConfig

__all__ = ["pnp_ransac"]


def pnp_ransac(P_Cr: np.ndarray, uv_C: np.ndarray, K: np.ndarray, cfg: VoConfig,
               T_CrC_guess: np.ndarray | None = None) -> tuple[np.ndarray | None, np.ndarray]:
    """RANSAC PnP (EPnP minimal sets, then OpenCV's iterative Levenberg-Marquardt fit on the inliers).

    P_Cr: (N, 3) points in the keyframe camera Cr (m). uv_C: (N, 2) their pixels in the current
    image. K: 3x3. T_CrC_guess: optional 4x4 initial pose (current camera in Cr).
    Returns ``(T_CrC, inlier_mask)``; T_CrC is None when RANSAC found no model.
    OpenCV's (rvec, tvec) map Cr points into C: ``p_C = R_CCr P_Cr + t``, i.e. T_CCr = T_CrC^-1.
    """
    n = P_Cr.shape[0]
    mask = np.zeros(n, bool)
    if n < 6:
        return None, mask
    obj = np.ascontiguousarray(P_Cr, dtype=np.float64)
    img = np.ascontiguousarray(uv_C, dtype=np.float64)
    kwargs = dict(iterationsCount=cfg.ransac_iterations, reprojectionError=cfg.ransac_reproj_px,
                  confidence=cfg.ransac_confidence, flags=cv2.SOLVEPNP_ITERATIVE)
    if T_CrC_guess is not None:
        T_CCr = se3_inv(T_CrC_guess)
        rvec0, _ = cv2.Rodrigues(T_CCr[:3, :3])
        tvec0 = T_CCr[:3, 3].reshape(3, 1).copy()
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, rvec0, tvec0, True, **kwargs)
    else:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, **kwargs)
    if not ok or inl is None or len(inl) < 6:
        return None, mask
    mask[inl.reshape(-1)] = True
    R_CCr, _ = cv2.Rodrigues(rvec)
    T_CCr = se3(R_CCr, tvec.reshape(3))
    if not np.all(np.isfinite(T_CCr)):
        return None, np.zeros(n, bool)
    return se3_inv(T_CCr), mask
