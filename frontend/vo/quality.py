"""Image checks before any feature work: a bad image gives a named reason, never a pose.

Each check is a cheap statistic of the grey image or the depth image (a few milliseconds at
640 x 480). Failure reasons are short strings, the same ones :class:`~frontend.vo.KeyframeVO`
counts in ``KeyframeVO.counts``.

Blur and texture are told apart by band-pass energies (std of the Laplacian) at two scales:
- coarse ``L8``: at 1/8 resolution (three ``pyrDown``), the image's large-scale structure;
- fine ``L2``: at 1/2 resolution (one ``pyrDown``, which also averages away most sensor noise).
A texture-less image (flat wall, smooth gradient) has little energy even at the coarse scale;
a blurred image keeps its coarse structure but loses the fine one, so ``L2 / L8`` drops.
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


def image_stats(gray: np.ndarray, depth_m: np.ndarray, depth_min: float, depth_max: float) -> dict:
    """Statistics the checks use.

    gray: HxW uint8. depth_m: HxW float32 metres, NaN (or <= 0) for holes.
    Returns mean and std of grey (0-255), Laplacian std at 1/2 (``lap_fine``) and 1/8
    (``lap_coarse``) resolution, and the fraction of depth pixels in [depth_min, depth_max].
    """
    g2 = cv2.pyrDown(gray)
    g8 = cv2.pyrDown(cv2.pyrDown(g2))
    mean, std = cv2.meanStdDev(g2)
    lap_fine = float(cv2.meanStdDev(cv2.Laplacian(g2, cv2.CV_16S))[1][0, 0])
    lap_coarse = float(cv2.meanStdDev(cv2.Laplacian(g8, cv2.CV_16S))[1][0, 0])
    d = depth_m[::4, ::4]
    with np.errstate(invalid="ignore"):
        valid = np.count_nonzero((d >= depth_min) & (d <= depth_max))
    return {
        "mean": float(mean[0, 0]), "std": float(std[0, 0]),
        "lap_fine": lap_fine, "lap_coarse": lap_coarse,
        "depth_fraction": valid / d.size,
    }


def check_image(gray: np.ndarray, depth_m: np.ndarray, cfg: VoConfig) -> str | None:
    """The first failed check's reason, or None when the image is usable.

    Order: dark, overexposed, blank, textureless, blurred, missing depth (an all-black image is
    "dark", an all-white one "overexposed", a flat grey one "blank").
    """
    s = image_stats(gray, depth_m, cfg.depth_min, cfg.depth_max)
    if s["mean"] < cfg.dark_mean:
        return DARK
    if s["mean"] > cfg.bright_mean:
        return OVEREXPOSED
    if s["std"] < cfg.blank_std:
        return BLANK
    if s["lap_coarse"] < cfg.texture_min:
        return TEXTURELESS
    if s["lap_fine"] < cfg.blur_ratio_min * s["lap_coarse"]:
        return BLURRED
    if s["depth_fraction"] < cfg.min_depth_fraction:
        return MISSING_DEPTH
    return None
