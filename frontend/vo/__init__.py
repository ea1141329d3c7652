"""Keyframe RGB-D visual odometry: each image against the current keyframe (paper Sec. II-B).

Public surface: :class:`KeyframeVO` (the stateful odometry), :class:`VoResult` (one image's
answer), :func:`check_image` (the image checks) and the failure reasons in :mod:`.quality`.
Configuration is :class:`frontend.vo_config.VoConfig`.
"""

from frontend.vo.odometry import KeyframeVO, VoResult
from frontend.vo.quality import REASONS, check_image

__all__ = ["KeyframeVO", "VoResult", "check_image", "REASONS"]
