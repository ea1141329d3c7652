"""The colour camera's projection: pinhole K with OpenCV radial-tangential distortion.

Two pixel spaces: *raw* pixels are those of the image as recorded (features are detected and
tracked there, and a registered depth image is looked up there); *ideal* pixels are where a
distortion-free pinhole camera with the same K would see the point (``u = fx x/z + cx``), in
which the pose geometry (PnP, refinement residuals, back-projection) works. Without distortion
(``CameraConfig.distortion`` all zero, e.g. the simulator) the two are the same and nothing is
computed.

Distortion (OpenCV, ``D = [k1, k2, p1, p2, k3]``), of normalised coordinates ``(x, y)``:
``r2 = x^2 + y^2``, ``x_d = x (1 + k1 r2 + k2 r2^2 + k3 r2^3) + 2 p1 x y + p2 (r2 + 2 x^2)``,
``y_d = y (...) + p1 (r2 + 2 y^2) + 2 p2 x y``; raw pixel ``= K [x_d, y_d, 1]``.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["CameraModel"]

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 30, 1e-9)


class CameraModel:
    """``CameraModel(camera_config)``: K (3x3), D (5,), ``distorted`` (any D != 0)."""

    def __init__(self, camera):
        self.K = np.asarray(camera.K, float)
        self.D = np.asarray(getattr(camera, "distortion", np.zeros(5)), float).reshape(5)
        self.distorted = bool(np.any(self.D != 0.0))

    def distort_normalised(self, xn: np.ndarray) -> np.ndarray:
        """(N, 2) normalised ideal coordinates -> (N, 2) normalised distorted coordinates."""
        k1, k2, p1, p2, k3 = self.D
        x, y = xn[:, 0], xn[:, 1]
        r2 = x * x + y * y
        rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def distort(self, uv_ideal: np.ndarray) -> np.ndarray:
        """Ideal pixels (N, 2) -> raw pixels (N, 2); NaN stays NaN."""
        uv_ideal = np.asarray(uv_ideal, float)
        if not self.distorted or uv_ideal.shape[0] == 0:
            return uv_ideal
        K = self.K
        xn = np.stack([(uv_ideal[:, 0] - K[0, 2]) / K[0, 0], (uv_ideal[:, 1] - K[1, 2]) / K[1, 1]], axis=1)
        xd = self.distort_normalised(xn)
        return np.stack([K[0, 0] * xd[:, 0] + K[0, 2], K[1, 1] * xd[:, 1] + K[1, 2]], axis=1)

    def undistort(self, uv_raw: np.ndarray) -> np.ndarray:
        """Raw pixels (N, 2) -> ideal pixels (N, 2) (OpenCV's iterative inverse, 30 iterations)."""
        uv_raw = np.asarray(uv_raw, float)
        if not self.distorted or uv_raw.shape[0] == 0:
            return uv_raw
        src = np.ascontiguousarray(uv_raw, np.float64).reshape(-1, 1, 2)
        if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4
            out = cv2.undistortPointsIter(src, self.K, self.D, None, self.K, _UNDISTORT_CRITERIA)
        else:  # OpenCV 5: undistortPoints takes the criteria
            out = cv2.undistortPoints(src, self.K, self.D, R=None, P=self.K, criteria=_UNDISTORT_CRITERIA)
        return out.reshape(-1, 2)

    def project(self, p_C: np.ndarray, min_z: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
        """Points p_C (N, 3) in the camera frame (m) -> (ideal (N, 2), raw (N, 2)) pixels; NaN
        where ``z <= min_z``."""
        p_C = np.asarray(p_C, float)
        K = self.K
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([K[0, 0] * p_C[:, 0] / p_C[:, 2] + K[0, 2], K[1, 1] * p_C[:, 1] / p_C[:, 2] + K[1, 2]],
                          axis=1)
        uv[p_C[:, 2] <= min_z] = np.nan
        return uv, self.distort(uv)

    def ray(self, uv_ideal: np.ndarray) -> np.ndarray:
        """Ideal pixels (N, 2) -> rays (N, 3) with z = 1."""
        K = self.K
        return np.stack([(uv_ideal[:, 0] - K[0, 2]) / K[0, 0], (uv_ideal[:, 1] - K[1, 2]) / K[1, 1],
                         np.ones(uv_ideal.shape[0])], axis=1)
