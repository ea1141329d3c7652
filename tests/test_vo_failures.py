"""Keyframe VO failure handling: bad images give no pose and a counted reason; recovery after loss.

Images are the simulator's renders (tools.sim.render) and simple manipulations of them (blacked
out, whited out, Gaussian-blurred, depth removed) or synthetic flat/ramp images.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from frontend.vo import KeyframeVO, check_image
from frontend.vo_config import VoConfig
from shared.geometry import R_B_OPTICAL_FORWARD, rot_z, se3, se3_inv
from tools.bench.vo import make_renderer, pose_error

cv2.setNumThreads(1)


@pytest.fixture(scope="module")
def renderer():
    return make_renderer(seed=0)


@pytest.fixture(scope="module")
def views(renderer):
    """Two nearby sensor images (5 cm apart) in the room, looking north."""
    rng = np.random.default_rng(0)
    T0 = se3(R_B_OPTICAL_FORWARD, [0.0, -1.0, -1.2])
    T1 = T0 @ se3(np.eye(3), [0.05, 0.0, 0.0])
    return (T0, *renderer.render_sensor(T0, rng)), (T1, *renderer.render_sensor(T1, rng))


def _noisy(img, rng):
    return np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)


def _bad_images(rgb, depth):
    rng = np.random.default_rng(4)
    h, w = depth.shape
    ramp = np.tile(np.linspace(60, 200, w), (h, 1))[..., None].repeat(3, axis=2)
    return {
        "dark": (np.zeros_like(rgb), depth),
        "overexposed": (np.full_like(rgb, 255), depth),
        "blank": (_noisy(np.full(rgb.shape, 128.0), rng), depth),
        "textureless": (_noisy(ramp, rng), depth),
        "blurred": (_noisy(cv2.GaussianBlur(rgb, (0, 0), 5.0).astype(float), rng), depth),
        "missing_depth": (rgb, np.full_like(depth, np.nan)),
    }


@pytest.mark.parametrize("reason", ["dark", "overexposed", "blank", "textureless", "blurred", "missing_depth"])
def test_bad_image_gives_no_pose_and_its_reason(views, renderer, reason):
    (T0, rgb0, d0), (T1, rgb1, d1) = views
    vo = KeyframeVO(renderer.camera)
    assert vo.process_arrays(0.0, rgb0, d0).new_keyframe
    rgb_bad, d_bad = _bad_images(rgb1, d1)[reason]
    res = vo.process_arrays(0.1, rgb_bad, d_bad)
    assert res.T_CrC is None and res.cov is None and not res.ok
    assert res.failure == reason and not res.new_keyframe
    assert vo.counts[reason] == 1
    # the keyframe survives a bad image: the next good image is measured against it
    res = vo.process_arrays(0.2, rgb1, d1)
    assert res.ok and res.keyframe_seq == 0
    e = pose_error(se3_inv(T0) @ T1, res.T_CrC)
    assert np.linalg.norm(e[3:]) < 0.01


def test_bad_first_image_makes_no_keyframe(views, renderer):
    (_, rgb0, d0), _ = views
    vo = KeyframeVO(renderer.camera)
    res = vo.process_arrays(0.0, np.zeros_like(rgb0), d0)
    assert res.failure == "dark" and not res.new_keyframe and vo.keyframe is None
    res = vo.process_arrays(0.1, rgb0, d0)
    assert res.new_keyframe and res.failure is None and vo.keyframe is not None


def test_the_checks_pass_the_benchmark_images(renderer):
    """Noise and the benchmark's motion blur are not failures (they are what VO must handle)."""
    from tools.bench.vo import sample_pairs

    cfg = VoConfig()
    for p in sample_pairs(renderer, 4, 1.0, np.random.default_rng(9)):
        for rgb, d in ((p.rgb_r, p.depth_r), (p.rgb_c, p.depth_c)):
            assert check_image(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), d, cfg) is None


def test_out_of_order_frame_is_dropped(views, renderer):
    (_, rgb0, d0), (_, rgb1, d1) = views
    vo = KeyframeVO(renderer.camera)
    vo.process_arrays(1.0, rgb0, d0)
    for t in (1.0, 0.5):
        res = vo.process_arrays(t, rgb1, d1)
        assert res.failure == "out_of_order" and res.T_CrC is None
    assert vo.counts["out_of_order"] == 2
    assert vo.process_arrays(1.1, rgb1, d1).ok


def test_loss_recovers_with_a_new_keyframe(renderer):
    """Turning 180 deg between images: no common features -> no pose, the image becomes the new
    keyframe at once, and the next image is measured from it correctly."""
    rng = np.random.default_rng(7)
    T0 = se3(R_B_OPTICAL_FORWARD, [0.0, -1.0, -1.2])
    T1 = se3(rot_z(np.pi) @ R_B_OPTICAL_FORWARD, [0.0, -1.0, -1.2])
    T2 = T1 @ se3(np.eye(3), [0.08, 0.0, 0.02])
    vo = KeyframeVO(renderer.camera)
    vo.process_arrays(0.0, *renderer.render_sensor(T0, rng))
    lost = vo.process_arrays(0.1, *renderer.render_sensor(T1, rng))
    assert lost.T_CrC is None and lost.new_keyframe
    assert lost.failure in ("few_matches", "few_inliers")
    assert vo.counts[lost.failure] == 1 and vo.counts["keyframe"] == 2
    res = vo.process_arrays(0.2, *renderer.render_sensor(T2, rng))
    assert res.ok and res.keyframe_seq == 1
    e = pose_error(se3_inv(T1) @ T2, res.T_CrC)
    assert np.linalg.norm(e[3:]) < 0.01 and np.degrees(np.linalg.norm(e[:3])) < 0.3


def test_bad_input_is_a_clear_error(renderer):
    vo = KeyframeVO(renderer.camera)
    with pytest.raises(ValueError, match=r"rgb must be a \(480, 640, 3\) uint8"):
        vo.process_arrays(0.0, np.zeros((10, 10, 3), np.uint8), np.zeros((480, 640), np.float32))
    with pytest.raises(ValueError, match="depth must be"):
        vo.process_arrays(0.0, np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), np.uint16))
    with pytest.raises(ValueError, match="T_CrC_prior"):
        vo.process_arrays(0.0, np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), np.float32),
                          T_CrC_prior=np.eye(3))
