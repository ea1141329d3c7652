"""Image checks before any feature work: a bad image gives a named reason, never a pose.

Each check is a cheap statistic of the grey image or the depth image (a few milliseconds at
640 x 480). Failure reasons are short strings, the same ones :class:`~frontend.vo.KeyframeVO`
counts in ``KeyframeVO.counts``.

Blur and texture are told apart by band-pass energies at two scales: the std of the Laplacian
and of the second differences along x and along y, each at 1/2 resolution (one ``pyrDown``,
which also averages away most sensor noise: "fine") and at 1/8 resolution (three: "coarse").
A texture-less image (flat wall, smooth gradient) has little energy even at the coarse scale;
a blurred image keeps its coarse structure but loses the fine one, so ``fine / coarse`` drops,
isotropically (defocus: the Laplacian) or along the motion (motion blur: x or y differences).
The camera's pixel-noise energy (``image_noise_std``) is removed from the fine energies first.
"""

from __future__ import annotations

import cv2
import numpy as np

from frontend.vo_config import VoConfig

__all__ = [
    "DARK", "OVEREXPOSED", "BLANK", "TEXTURELESS", "BLURRED", "MISSING_DEPTH", "FEW_FEATURES",
    "FEW_MATCHES", "FEW_INLIERS", "DEGENERATE", "IMPLAUSIBLE", "OUT_OF_ORDER", "REASONS",
    "image_stats", "check_image",
]

DARK = "dark"  # mean grey level too low
OVEREXPOSED = "overexposed"  # mean grey level too high (e.g. all white)
BLANK = "blank"  # almost uniform image
TEXTURELESS = "textureless"  # no structure to track, even at coarse scale
BLURRED = "blurred"  # coarse structure without fine detail
MISSING_DEPTH = "missing_depth"  # too few valid depth pixels, or too few features with depth
FEW_FEATURES = "few_features"  # the detector found too few corners
FEW_MATCHES = "few_matches"  # too few matches to the keyframe
FEW_INLIERS = "few_inliers"  # PnP/refinement kept too few consistent matches
DEGENERATE = "degenerate"  # geometry too weak: the covariance would be huge
IMPLAUSIBLE = "implausible"  # the pose jump from the keyframe is beyond max_translation
OUT_OF_ORDER = "out_of_order"  # image time not after the previous image's time

REASONS = (DARK, OVEREXPOSED, BLANK, TEXTURELESS, BLURRED, MISSING_DEPTH, FEW_FEATURES,
           FEW_MATCHES, FEW_INLIERS, DEGENERATE, IMPLAUSIBLE, OUT_OF_ORDER)


def _std(img) -> float:
    return float(cv2.meanStdDev(img)[1][0, 0])


_OPS = (lambda g: cv2.Laplacian(g, cv2.CV_32F),
        lambda g: cv2.Sobel(g, cv2.CV_32F, 2, 0, ksize=1),
        lambda g: cv2.Sobel(g, cv2.CV_32F, 0, 2, ksize=1))


def _noise_gains() -> np.ndarray:
    """Std of each fine-scale operator's output per unit std of white pixel noise (measured once
    on a fixed-seed noise image: pyrDown then the operator)."""
    noise = np.random.default_rng(12345).normal(0.0, 1.0, (480, 640)).astype(np.float32)
    g2 = cv2.pyrDown(noise)
    return np.array([_std(op(g2)) for op in _OPS])


_NOISE_GAINS = _noise_gains()


def image_stats(gray: np.ndarray, depth_m: np.ndarray, depth_min: float, depth_max: float,
                noise_std: float = 0.0) -> dict:
    """Statistics the checks use.

    gray: HxW uint8. depth_m: HxW float32 metres, NaN (or <= 0) for holes. noise_std: the
    camera's pixel noise (grey levels), whose share of the fine-scale energy is removed first.
    Returns mean and std of grey (0-255); ``lap_coarse``, the Laplacian std at 1/8 resolution;
    ``sharpness``, the smallest fine / coarse energy ratio of the Laplacian and of the x and y
    second differences; and ``depth_fraction``, the share of depth pixels in [depth_min, depth_max].
    """
    g2 = cv2.pyrDown(gray)
    g8 = cv2.pyrDown(cv2.pyrDown(g2))
    mean, std = cv2.meanStdDev(g2)
    ratios = []
    lap_coarse = 0.0
    for op, gain in zip(_OPS, _NOISE_GAINS):
        fine, coarse = _std(op(g2)), _std(op(g8))
        fine = np.sqrt(max(fine * fine - (gain * noise_std) ** 2, 0.0))
        if not ratios:
            lap_coarse = coarse
        ratios.append(fine / max(coarse, 1e-6))
    d = depth_m[::4, ::4]
    with np.errstate(invalid="ignore"):
        valid = np.count_nonzero((d >= depth_min) & (d <= depth_max))
    return {
        "mean": float(mean[0, 0]), "std": float(std[0, 0]), "lap_coarse": lap_coarse,
        "sharpness": float(min(ratios)), "depth_fraction": valid / d.size,
    }


def check_image(gray: np.ndarray, depth_m: np.ndarray, cfg: VoConfig) -> str | None:
    """The first failed check's reason, or None when the image is usable.

    Order: dark, overexposed, blank, textureless, blurred, missing depth (an all-black image is
    "dark", an all-white one "overexposed", a flat grey one "blank").
    """
    s = image_stats(gray, depth_m, cfg.depth_min, cfg.depth_max, cfg.image_noise_std)
    if s["mean"] < cfg.dark_mean:
        return DARK
    if s["mean"] > cfg.bright_mean:
        return OVEREXPOSED
    if s["std"] < cfg.blank_std:
        return BLANK
    if s["lap_coarse"] < cfg.texture_min:
        return TEXTURELESS
    if s["sharpness"] < cfg.blur_ratio_min:
        return BLURRED
    if s["depth_fraction"] < cfg.min_depth_fraction:
        return MISSING_DEPTH
    return None
