"""RGB-D renderer: projection against analytic planes and the pinhole model, image orientation,
texture contrast for a VO, sensor noise statistics, holes and range limits, determinism and blur."""

from __future__ import annotations

import cv2
import msgspec
import numpy as np
import pytest
from scipy.stats import norm

from shared.config import CameraConfig
from shared.geometry import R_B_OPTICAL_FORWARD, rot_from_euler_zyx, se3, se3_inv
from tools.sim.layouts import Box, Layout
from tools.sim.render import GRAZING_DEG, Renderer, depth_sigma
from tools.sim.world import build_world

CAM = CameraConfig()
CAM_CENTRED = msgspec.structs.replace(CAM, cx=320.0, cy=240.0)  # pixel (320, 240) on the optical axis


def T_look(p_W, yaw=0.0, pitch=0.0, roll=0.0):
    """Pose of a forward-looking optical camera at ``p_W`` with body Euler angles (rad)."""
    return se3(rot_from_euler_zyx(roll, pitch, yaw) @ R_B_OPTICAL_FORWARD, p_W)


def backproject(depth, cam, T_WC):
    """(H, W, 3) W points of a z-depth image, by the pinhole model."""
    H, W = depth.shape
    c, r = np.meshgrid(np.arange(W), np.arange(H))
    P_C = np.stack([(c - cam.cx) / cam.fx * depth, (r - cam.cy) / cam.fy * depth, depth], axis=-1)
    return P_C @ T_WC[:3, :3].T + T_WC[:3, 3]


def project(p_W, cam, T_WC):
    """Pixel (col, row) of a W point by the pinhole model."""
    p_C = se3_inv(T_WC)[:3, :3] @ p_W + se3_inv(T_WC)[:3, 3]
    return cam.fx * p_C[0] / p_C[2] + cam.cx, cam.fy * p_C[1] / p_C[2] + cam.cy


@pytest.fixture(scope="module")
def bare():
    return build_world("room", seed=0, decorations=False)


@pytest.fixture(scope="module")
def room():
    return build_world("room", seed=0)


def test_fronto_parallel_wall_depth_is_exact(bare):
    r = Renderer(bare, CAM_CENTRED)
    # 1 m from the north wall (x = 4) at 1 m height: only the bare wall is in view
    T = T_look([3.0, 0.0, -1.0])
    rgb, depth = r.render(T)
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    np.testing.assert_allclose(depth, 1.0, rtol=0, atol=1e-6)
    P = backproject(depth.astype(float), CAM_CENTRED, T)
    np.testing.assert_allclose(P[..., 0], 4.0, atol=2e-6)


def test_oblique_views_lie_on_known_planes(bare):
    r = Renderer(bare, CAM)
    lay = bare.layout
    rng = np.random.default_rng(2)
    for k in range(6):
        p = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), -rng.uniform(1.0, 2.0)])
        T = T_look(p, yaw=rng.uniform(-np.pi, np.pi), pitch=rng.uniform(-0.4, 0.4), roll=rng.uniform(-0.3, 0.3))
        _, depth = r.render(T)
        assert np.all(np.isfinite(depth))
        P = backproject(depth.astype(np.float64), CAM, T)
        # distance of every point to the nearest room plane or box face (an independent model)
        dist = np.full(depth.shape, np.inf)
        planes = [(0, lay.x_range[0]), (0, lay.x_range[1]), (1, lay.y_range[0]), (1, lay.y_range[1]),
                  (2, 0.0), (2, -lay.height)]
        for ax, val in planes:
            dist = np.minimum(dist, np.abs(P[..., ax] - val))
        for b in lay.boxes:
            lo, hi = np.array(b.min_xyz), np.array(b.max_xyz)
            for ax in range(3):
                others = [a for a in range(3) if a != ax]
                within = np.all([(P[..., a] >= lo[a] - 1e-6) & (P[..., a] <= hi[a] + 1e-6) for a in others], axis=0)
                for val in (lo[ax], hi[ax]):
                    dist = np.where(within, np.minimum(dist, np.abs(P[..., ax] - val)), dist)
        # z-depth float32 rounding (~2.4e-7 per metre) and back-projection: well under 1e-5 m
        assert dist.max() < 1e-5 * max(1.0, float(np.nanmax(depth)))


def test_tilted_wall_depth_matches_analytic(bare):
    r = Renderer(bare, CAM)
    T = T_look([2.5, -0.5, -1.3], yaw=np.radians(25), pitch=np.radians(5))
    _, depth = r.render(T)
    H, W = depth.shape
    c, rr = np.meshgrid(np.arange(W), np.arange(H))
    d_C = np.stack([(c - CAM.cx) / CAM.fx, (rr - CAM.cy) / CAM.fy, np.ones_like(c, float)], -1)
    d_W = d_C @ T[:3, :3].T
    t_wall = (4.0 - T[0, 3]) / d_W[..., 0]  # z-depth to the plane x = 4 (d_C has unit z)
    hit = T[:3, 3] + t_wall[..., None] * d_W
    on_wall = (np.abs(hit[..., 1]) < 0.95) & (hit[..., 2] < -0.05) & (hit[..., 2] > -2.95) & (t_wall > 0)
    on_wall &= hit[..., 1] < 0.95  # clear of the cabinet (y >= 1.0)
    assert on_wall.mean() > 0.5
    np.testing.assert_allclose(depth[on_wall], t_wall[on_wall], rtol=0, atol=1e-6)


def test_looking_north_image_right_is_east():
    # A marker box east of the optical axis on the north wall's side of a tiny room.
    marker = Box("marker", "plastic", (2.5, 0.3, -1.4), (2.7, 0.6, -0.9))
    lay = Layout("probe", (-1.0, 4.0), (-2.0, 2.0), 3.0, (marker,))
    world = build_world(lay, seed=1, decorations=False)
    r = Renderer(world, CAM_CENTRED)
    T = T_look([0.0, 0.0, -1.0])  # level, optical z = W north
    _, depth = r.render(T)
    assert depth[240, 320] == pytest.approx(4.0, abs=1e-6)  # centre: the north wall at 4 m
    P = backproject(depth.astype(float), CAM_CENTRED, T)
    near = (depth < 2.7 + 1e-6) & (P[..., 2] < -0.5)  # the marker, not the floor
    rows, cols = np.nonzero(near)
    # the marker's silhouette is the bounding box of its corners projected by the pinhole model
    corners = np.array([[x, y, z] for x in (2.5, 2.7) for y in (0.3, 0.6) for z in (-1.4, -0.9)])
    px = np.array([project(q, CAM_CENTRED, T) for q in corners])
    assert px[:, 0].min() > 320 and cols.min() > 320  # east of the axis is right of centre
    assert abs(cols.min() - px[:, 0].min()) <= 1.0 and abs(cols.max() + 1 - px[:, 0].max()) <= 1.0
    assert abs(rows.min() - px[:, 1].min()) <= 1.0 and abs(rows.max() + 1 - px[:, 1].max()) <= 1.0
    assert rows.min() < 240 < rows.max()  # 1.4 m high is above the 1 m high camera's centre row
    front = depth[near] < 2.5 + 1e-6
    np.testing.assert_allclose(depth[near][front], 2.5, atol=1e-6)
    assert front.mean() > 0.8  # mostly the front face, a sliver of the west face


def _random_poses(layout, n, rng, margin=0.5):
    out = []
    while len(out) < n:
        p = np.array([rng.uniform(*layout.x_range), rng.uniform(*layout.y_range),
                      -rng.uniform(0.5, layout.height - 0.5)])
        if layout.is_free(p, margin):
            out.append(T_look(p, yaw=rng.uniform(-np.pi, np.pi), pitch=np.radians(rng.uniform(-10, 10)),
                              roll=np.radians(rng.uniform(-5, 5))))
    return out


@pytest.mark.parametrize("layout,seed", [("room", 0), ("lab", 4)])
def test_texture_contrast_for_vo(layout, seed, room):
    world = room if layout == "room" else build_world(layout, seed=seed)
    r = Renderer(world, CAM)
    rng = np.random.default_rng(100 + seed)
    orb = cv2.ORB_create(1000)
    stds, kps = [], []
    for T in _random_poses(world.layout, 20, rng):
        rgb, _ = r.render_sensor(T, rng)
        g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        stds.append(g.std())
        kps.append(len(orb.detect(g, None)))
    assert min(stds) >= 30.0, stds
    assert min(kps) >= 300, kps


def test_depth_noise_statistics(bare):
    cam = msgspec.structs.replace(CAM, image_noise_std=0.0)
    r = Renderer(bare, cam)
    T = T_look([2.0, -0.3, -1.5])  # north wall at 2 m, fronto-parallel: ideal depth is exactly 2 m
    _, ideal = r.render(T)
    np.testing.assert_allclose(ideal, 2.0, atol=1e-6)
    _, z = r.render_sensor(T, np.random.default_rng(0))
    ok = np.isfinite(z)
    # holes: random ones only (no grazing, all in range)
    n = z.size
    assert abs((1 - ok.mean()) - cam.depth_hole_prob) < 4 * np.sqrt(cam.depth_hole_prob / n) + 1e-4
    e = (z[ok] - ideal[ok]).astype(np.float64)
    sigma = depth_sigma(cam, 2.0)
    assert sigma == pytest.approx(0.0012 + 0.0019 * 1.6 ** 2)
    expected = np.sqrt(sigma ** 2 + 0.001 ** 2 / 12)  # plus millimetre quantisation
    assert abs(e.std() / expected - 1) < 0.10
    assert abs(e.mean()) < 3 * expected / np.sqrt(e.size) + 1e-6
    np.testing.assert_allclose(np.round(z[ok] * 1000), z[ok] * 1000, atol=1e-3)  # millimetres
    # Gaussian shape: |e| <= k mm  <=>  |noise| < (k + 0.5) mm (the ideal depth is a whole number of mm)
    for k in (2, 6, 12):
        p_ref = 2 * norm.cdf((k + 0.5) * 1e-3 / sigma) - 1
        assert abs(np.mean(np.abs(e) < (k + 0.01) * 1e-3) - p_ref) < 0.005, k
    # a different model: constant 5 mm noise
    cam5 = msgspec.structs.replace(cam, depth_noise_a=0.005, depth_noise_b=0.0, depth_hole_prob=0.1)
    _, z5 = Renderer(bare, cam5).render_sensor(T, np.random.default_rng(1))
    ok5 = np.isfinite(z5)
    assert abs((1 - ok5.mean()) - 0.1) < 0.003
    assert abs((z5[ok5] - 2.0).std() / np.sqrt(0.005 ** 2 + 0.001 ** 2 / 12) - 1) < 0.10


def test_depth_range_limits_and_grazing_holes(bare):
    cam = msgspec.structs.replace(CAM, depth_hole_prob=0.0, image_noise_std=0.0)
    r = Renderer(bare, cam)
    # 0.3 m from the north wall: everything nearer than depth_min -> NaN
    _, z = r.render_sensor(T_look([3.7, 0.0, -1.5]), np.random.default_rng(0))
    assert np.all(np.isnan(z))
    # looking along the room: far returns beyond depth_max are holes, the rest within range
    cam_far = msgspec.structs.replace(cam, depth_max=5.0)
    T = T_look([-3.5, 0.0, -1.5])
    _, ideal = Renderer(bare, cam_far).render(T)
    _, z = Renderer(bare, cam_far).render_sensor(T, np.random.default_rng(0))
    fin = np.isfinite(z)
    assert np.all((z[fin] >= cam_far.depth_min) & (z[fin] <= cam_far.depth_max))
    far = ideal > 5.4  # 8 sigma(5.4 m) beyond depth_max
    assert far.sum() > 1000 and np.all(np.isnan(z[far]))
    # grazing: the floor seen from low height at a shallow angle
    T = T_look([-3.0, 0.0, -0.5], pitch=np.radians(-5))
    _, ideal = r.render(T)
    _, z = r.render_sensor(T, np.random.default_rng(0))
    H, W = ideal.shape
    c, rr = np.meshgrid(np.arange(W), np.arange(H))
    d_W = np.stack([(c - cam.cx) / cam.fx, (rr - cam.cy) / cam.fy, np.ones((H, W))], -1) @ T[:3, :3].T
    P = backproject(ideal.astype(float), cam, T)
    floor = np.abs(P[..., 2]) < 1e-5
    # angle between the ray and the floor plane, from the ray direction alone
    elev = np.degrees(np.arcsin(np.abs(d_W[..., 2]) / np.linalg.norm(d_W, axis=-1)))
    in_range = (ideal > cam.depth_min + 0.05) & (ideal < cam.depth_max - 0.05)
    grazing = floor & (elev < GRAZING_DEG - 0.1) & in_range
    steep = floor & (elev > GRAZING_DEG + 0.1) & in_range
    assert grazing.sum() > 1000 and steep.sum() > 1000
    assert np.all(np.isnan(z[grazing]))
    assert np.all(np.isfinite(z[steep]))


def test_image_noise_statistics(bare):
    r = Renderer(bare, CAM)
    T = T_look([2.0, -0.3, -1.5])
    ideal, _ = r.render(T)
    rgb, _ = r.render_sensor(T, np.random.default_rng(3))
    mid = (ideal > 10) & (ideal < 245)
    e = rgb.astype(float)[mid] - ideal.astype(float)[mid]
    assert abs(e.mean()) < 0.02
    assert abs(e.std() / np.sqrt(CAM.image_noise_std ** 2 + 1 / 12) - 1) < 0.05


def test_determinism(room):
    r = Renderer(room, CAM)
    T = T_look([0.5, -1.0, -1.2], yaw=0.7)
    a = r.render_sensor(T, np.random.default_rng(42))
    b = r.render_sensor(T, np.random.default_rng(42))
    c = r.render_sensor(T, np.random.default_rng(43))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1], equal_nan=True)
    assert not np.array_equal(a[0], c[0])
    assert not np.array_equal(a[1], c[1], equal_nan=True)
    i1, d1 = r.render(T)
    i2, d2 = Renderer(build_world("room", seed=0), CAM).render(T)
    assert np.array_equal(i1, i2) and np.array_equal(d1, d2)


def _gradient_energy(rgb):
    g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float64)
    return float((cv2.Sobel(g, cv2.CV_64F, 1, 0) ** 2 + cv2.Sobel(g, cv2.CV_64F, 0, 1) ** 2).mean())


def test_motion_blur_reduces_gradient_energy(room):
    cam = msgspec.structs.replace(CAM, exposure_s=0.02, image_noise_std=0.0)
    r = Renderer(room, cam)
    T0 = T_look([0.0, 0.0, -1.2], yaw=0.3)
    T1 = T_look([0.0, 0.05, -1.2], yaw=0.3 + np.radians(2.0))  # 2 deg yaw and 5 cm in 20 ms
    rng = np.random.default_rng(0)
    sharp, _ = r.render_sensor(T0, rng)
    blurred, z_blur = r.render_sensor(T0, rng, T_WC_end=T1)
    assert r.blur_subframes(T0, T1) > 5
    assert _gradient_energy(blurred) < 0.7 * _gradient_energy(sharp)
    # depth of a blurred frame comes from the mid-exposure pose
    T_mid = T_look([0.0, 0.025, -1.2], yaw=0.3 + np.radians(1.0))
    _, z_mid = Renderer(room, msgspec.structs.replace(cam, depth_hole_prob=0.0)).render(T_mid)
    both = np.isfinite(z_blur) & np.isfinite(z_mid)
    assert np.median(np.abs(z_blur[both] - z_mid[both])) < 0.01
    # no motion, or no exposure: the sharp image
    same, _ = r.render_sensor(T0, np.random.default_rng(0), T_WC_end=T0)
    assert np.array_equal(same, sharp)
    r0 = Renderer(room, msgspec.structs.replace(cam, exposure_s=0.0))
    s0, _ = r0.render_sensor(T0, np.random.default_rng(0), T_WC_end=T1)
    assert np.array_equal(s0, sharp)


def test_smaller_camera_and_bad_input(bare):
    cam = msgspec.structs.replace(CAM, width=320, height=240, fx=262.5, fy=262.5, cx=159.5, cy=119.5)
    r = Renderer(bare, cam)
    rgb, depth = r.render(T_look([2.0, -0.3, -1.5]))
    assert rgb.shape == (240, 320, 3) and depth.shape == (240, 320)
    np.testing.assert_allclose(depth, 2.0, atol=1e-6)
    with pytest.raises(ValueError, match="4x4"):
        r.render(np.eye(3))
    with pytest.raises(ValueError, match="orthonormal"):
        r.render(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(TypeError, match="CameraConfig"):
        Renderer(bare, {"width": 640})


@pytest.mark.parametrize("layout", ["room", "lab"])
def test_shell_shortcut_gives_the_embree_image(layout, room):
    """Casting only the object pixels with Embree (the rest analytically on the shell) changes nothing,
    including close to furniture, looking up/down, and from outside the room (Embree fallback)."""
    world = room if layout == "room" else build_world(layout, seed=2)
    fast = Renderer(world, CAM)
    full = Renderer(world, CAM, shell_shortcut=False)
    rng = np.random.default_rng(9)
    poses = _random_poses(world.layout, 8, rng, margin=0.05)
    poses += [T_look([0.0, 0.0, -1.0], pitch=np.radians(80)), T_look([0.0, 0.0, -1.0], pitch=np.radians(-85)),
              T_look([world.layout.x_range[0] - 0.5, 0.0, -1.0])]  # the last one outside the room
    b = world.layout.boxes[0]
    poses.append(T_look([b.min_xyz[0] - 0.02, (b.min_xyz[1] + b.max_xyz[1]) / 2, b.min_xyz[2] - 0.01],
                        yaw=0.3, pitch=-0.5))  # almost touching a box, its corners behind the camera
    for T in poses:
        a_rgb, a_z = fast.render(T)
        b_rgb, b_z = full.render(T)
        assert np.array_equal(a_rgb, b_rgb)
        assert np.array_equal(a_z, b_z, equal_nan=True)


def test_colour_is_the_wall_texture_upright(bare):
    """Fronto-parallel at the distance where one pixel is one texel: the image is the wall's
    texture (sampled independently with cv2.remap), times a smooth light, not mirrored or flipped."""
    i = next(k for k, s in enumerate(bare.surfaces) if s.name == "wall-north")
    s, tex = bare.surfaces[i], bare.atlas.images[i].astype(np.float32)
    texel = bare.atlas.texel_m[i]
    d = texel * CAM_CENTRED.fx  # metres per pixel == texel at this distance
    p = np.array([4.0 - d, -0.4, -1.5])
    rgb, _ = Renderer(bare, CAM_CENTRED).render(T_look(p))
    H, W = rgb.shape[:2]
    c, r = np.meshgrid(np.arange(W), np.arange(H))
    y = p[1] + (c - CAM_CENTRED.cx) / CAM_CENTRED.fx * d  # W east of each pixel's wall point
    z = p[2] + (r - CAM_CENTRED.cy) / CAM_CENTRED.fy * d  # W down
    u, v = y - s.o[1], z - s.o[2]  # the wall's right axis is east, its down axis is W down
    ref = cv2.remap(tex, (u / texel - 0.5).astype(np.float32), (v / texel - 0.5).astype(np.float32),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float64)
    g_ref = cv2.cvtColor(ref, cv2.COLOR_RGB2GRAY).astype(np.float64)
    ratio = np.median(g / np.maximum(g_ref, 1.0))
    assert 0.6 < ratio < 1.3  # the light factor
    assert np.corrcoef(g.ravel(), g_ref.ravel())[0, 1] > 0.97
    assert np.corrcoef(g.ravel(), g_ref[:, ::-1].ravel())[0, 1] < 0.5
    assert np.corrcoef(g.ravel(), g_ref[::-1, :].ravel())[0, 1] < 0.5


def test_lighting_does_not_depend_on_the_viewer(bare):
    """The same wall point seen from two mirror-image poses (same distance and incidence, so the
    same mip level) has the same colour: Lambertian shading, no view-dependent terms."""
    r = Renderer(bare, CAM_CENTRED)
    q = np.array([4.0, 0.2, -1.3])  # a point on the north wall
    for ang in (20.0, 35.0):
        cols = []
        for sgn in (1.0, -1.0):
            yaw = np.radians(sgn * ang)
            p = q - 1.8 * np.array([np.cos(yaw), np.sin(yaw), 0.0])
            rgb, depth = r.render(T_look(p, yaw=yaw))
            assert depth[240, 320] == pytest.approx(1.8, abs=1e-6)  # the optical axis hits q
            cols.append(rgb[240, 320].astype(int))
        assert np.abs(cols[0] - cols[1]).max() <= 1, cols
