"""Property tests of shared.geometry, and a known 90-degree rotation at every library boundary."""

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from shared import geometry as g

vec3 = arrays(np.float64, 3, elements=st.floats(-3.0, 3.0, allow_nan=False))
small3 = arrays(np.float64, 3, elements=st.floats(-1e-7, 1e-7, allow_nan=False))
angle = st.floats(-np.pi, np.pi, allow_nan=False)


def random_rot(rng):
    q = rng.normal(size=4)
    return g.quat_to_rot(q / np.linalg.norm(q))


def is_rotation(R, tol=1e-12):
    return np.allclose(R.T @ R, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1) < tol


# --------------------------------------------------------------------------------- SO(3)
@given(vec3)
def test_skew_is_cross_product_and_vee_inverts(v):
    w = np.array([0.3, -1.2, 2.0])
    assert np.allclose(g.skew(v) @ w, np.cross(v, w))
    assert np.allclose(g.vee(g.skew(v)), v)


@given(vec3)
def test_exp_is_rotation_and_log_inverts(phi):
    R = g.so3_exp(phi)
    assert is_rotation(R, 1e-10)
    th = np.linalg.norm(phi)
    if th < np.pi - 1e-6:
        assert np.allclose(g.so3_log(R), phi, atol=1e-9)
    else:  # angle wraps: the log gives the same rotation
        assert np.allclose(g.so3_exp(g.so3_log(R)), R, atol=1e-9)


def test_exp_matches_scipy_rotvec():
    rng = np.random.default_rng(1)
    from scipy.spatial.transform import Rotation

    for _ in range(200):
        phi = rng.normal(size=3)
        assert np.allclose(g.so3_exp(phi), Rotation.from_rotvec(phi).as_matrix(), atol=1e-12)


@given(small3)
def test_near_identity_exp_log_series(phi):
    R = g.so3_exp(phi)
    # first order: R = I + [phi]x, exact to O(|phi|^2)
    assert np.allclose(R, np.eye(3) + g.skew(phi), atol=1e-13)
    assert np.allclose(g.so3_log(R), phi, atol=1e-15 + 1e-9 * np.linalg.norm(phi))
    assert np.allclose(g.quat_log(g.quat_exp(phi)), phi, atol=1e-18 + 1e-9 * np.linalg.norm(phi))


def test_log_near_pi():
    for axis in np.eye(3):
        for th in (np.pi - 1e-9, np.pi):
            R = g.so3_exp(th * axis)
            assert np.allclose(g.so3_exp(g.so3_log(R)), R, atol=1e-9)
            assert abs(np.linalg.norm(g.so3_log(R)) - th) < 1e-6


def test_right_jacobian_against_finite_differences():
    rng = np.random.default_rng(2)
    for _ in range(100):
        phi = rng.normal(size=3)
        Jr = g.so3_right_jacobian(phi)
        num = np.zeros((3, 3))
        h = 1e-6
        for i in range(3):
            d = np.zeros(3)
            d[i] = h
            # Exp(phi + d) = Exp(phi) Exp(Jr d)  =>  Jr e_i = Log(Exp(phi)^T Exp(phi + h e_i)) / h
            num[:, i] = (g.so3_log(g.so3_exp(phi).T @ g.so3_exp(phi + d))
                         - g.so3_log(g.so3_exp(phi).T @ g.so3_exp(phi - d))) / (2 * h)
        assert np.allclose(Jr, num, atol=1e-8)
        assert np.allclose(g.so3_right_jacobian_inv(phi) @ Jr, np.eye(3), atol=1e-10)


# --------------------------------------------------------------------------------- quaternions
def test_quaternion_group_laws():
    rng = np.random.default_rng(3)
    for _ in range(200):
        q1, q2, q3 = (g.quat_from_rot(random_rot(rng)) for _ in range(3))
        # homomorphism: R(q1 q2) = R(q1) R(q2) -- this pins the Hamilton convention
        assert np.allclose(g.quat_to_rot(g.quat_mul(q1, q2)), g.quat_to_rot(q1) @ g.quat_to_rot(q2), atol=1e-12)
        # associativity, inverse, identity
        assert np.allclose(g.quat_mul(g.quat_mul(q1, q2), q3), g.quat_mul(q1, g.quat_mul(q2, q3)), atol=1e-12)
        assert np.allclose(g.quat_normalize(g.quat_mul(q1, g.quat_conj(q1))), [0, 0, 0, 1], atol=1e-12)
        assert np.allclose(g.quat_mul(q1, [0, 0, 0, 1]), q1)
        # round trip matrix <-> quaternion (sign-canonical)
        assert np.allclose(g.quat_from_rot(g.quat_to_rot(q1)), q1, atol=1e-12)


def test_quat_exp_matches_so3_exp():
    rng = np.random.default_rng(4)
    for _ in range(100):
        phi = rng.normal(size=3)
        assert np.allclose(g.quat_to_rot(g.quat_exp(phi)), g.so3_exp(phi), atol=1e-12)


def test_quat_from_rot_all_branches():
    # 180-degree rotations about each axis exercise the non-trace branches of Shepperd's method
    for axis in np.eye(3):
        R = g.so3_exp(np.pi * axis)
        assert np.allclose(g.quat_to_rot(g.quat_from_rot(R)), R, atol=1e-12)


def test_known_90_degree_yaw_quaternion_xyzw():
    q = g.quat_from_rot(g.rot_z(np.pi / 2))
    s = np.sqrt(0.5)
    assert np.allclose(q, [0, 0, s, s])  # scalar last
    # rotating north (x) by +90 deg yaw in NED gives east (y)
    assert np.allclose(g.quat_to_rot(q) @ [1, 0, 0], [0, 1, 0])


# --------------------------------------------------------------------------------- Euler ZYX
@given(angle, st.floats(-1.5, 1.5), angle)
def test_euler_round_trip(roll, pitch, yaw):
    R = g.rot_from_euler_zyx(roll, pitch, yaw)
    assert is_rotation(R, 1e-12)
    assert np.allclose(g.euler_zyx_from_rot(R), [roll, pitch, yaw], atol=1e-9) or np.allclose(
        g.rot_from_euler_zyx(*g.euler_zyx_from_rot(R)), R, atol=1e-9)


def test_euler_zyx_order_matches_scipy():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(5)
    for _ in range(100):
        r, p, y = rng.uniform(-1, 1, 3)
        # intrinsic Z-Y'-X'' == Rz(yaw) Ry(pitch) Rx(roll)
        ref = Rotation.from_euler("ZYX", [y, p, r]).as_matrix()
        assert np.allclose(g.rot_from_euler_zyx(r, p, y), ref, atol=1e-12)


# --------------------------------------------------------------------------------- SE(3)
def test_se3_group_laws_and_exp_log():
    rng = np.random.default_rng(6)
    for _ in range(200):
        xi = rng.normal(size=6)
        xi[:3] *= 0.9
        T = g.se3_exp(xi)
        assert np.allclose(g.se3_log(T), xi, atol=1e-9)
        assert np.allclose(T @ g.se3_inv(T), np.eye(4), atol=1e-12)
        A = g.se3_exp(rng.normal(size=6))
        eta = 1e-3 * rng.normal(size=6)
        assert np.allclose(A @ g.se3_exp(eta) @ g.se3_inv(A), g.se3_exp(g.se3_adjoint(A) @ eta), atol=1e-12)


def test_se3_exp_matches_gtsam_expmap():
    import gtsam

    rng = np.random.default_rng(7)
    for _ in range(100):
        xi = rng.normal(size=6)
        assert np.allclose(g.se3_exp(xi), gtsam.Pose3.Expmap(xi).matrix(), atol=1e-12)
        T = g.se3_exp(xi)
        assert np.allclose(g.se3_log(T), gtsam.Pose3.Logmap(g.to_gtsam_pose3(T)), atol=1e-9)


def test_se3_adjoint_matches_gtsam():

    rng = np.random.default_rng(8)
    for _ in range(20):
        T = g.se3_exp(rng.normal(size=6))
        assert np.allclose(g.se3_adjoint(T), g.to_gtsam_pose3(T).AdjointMap(), atol=1e-12)


# --------------------------------------------------------------------------------- frames
def test_ned_enu_and_frd_flu():
    # north in NED is y in ENU; down is -z
    assert np.allclose(g.vec_enu_from_ned([1, 0, 0]), [0, 1, 0])
    assert np.allclose(g.vec_enu_from_ned([0, 0, 1]), [0, 0, -1])
    assert np.allclose(g.vec_ned_from_enu(g.vec_enu_from_ned([1, 2, 3])), [1, 2, 3])
    # an IMU at rest: specific force is +g up in FLU, -g along FRD z
    assert np.allclose(g.R_FLU_FRD @ [0, 0, -9.81], [0, 0, 9.81])
    # body facing north in NED (identity) = body facing north in ENU: its FLU x axis is ENU y
    T = g.pose_enu_flu_from_ned_frd(np.eye(4))
    assert np.allclose(T[:3, 0], [0, 1, 0])  # forward = north
    assert np.allclose(T[:3, 1], [-1, 0, 0])  # left = west
    assert np.allclose(T[:3, 2], [0, 0, 1])  # up
    rng = np.random.default_rng(9)
    for _ in range(50):
        Tn = g.se3(random_rot(rng), rng.normal(size=3))
        assert np.allclose(g.pose_ned_frd_from_enu_flu(g.pose_enu_flu_from_ned_frd(Tn)), Tn, atol=1e-12)
        assert is_rotation(g.pose_enu_flu_from_ned_frd(Tn)[:3, :3], 1e-12)


def test_optical_forward_camera():
    R = g.R_B_OPTICAL_FORWARD
    assert is_rotation(R)
    assert np.allclose(R @ [0, 0, 1], [1, 0, 0])  # optical z = body forward
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0])  # image right = body right
    assert np.allclose(R @ [0, 1, 0], [0, 0, 1])  # image down = body down
    from shared.config import CameraConfig

    assert np.allclose(CameraConfig().T_BC[:3, :3], R, atol=1e-12)


# --------------------------------------------------------------------------------- boundaries
def test_gtsam_boundary_known_90_degrees():
    import gtsam

    Rz = g.rot_z(np.pi / 2)
    r3 = g.to_gtsam_rot3(Rz)
    assert np.allclose(r3.matrix(), Rz)
    assert np.allclose(r3.yaw(), np.pi / 2)
    s = np.sqrt(0.5)
    q = r3.toQuaternion()  # GTSAM's quaternion is w, x, y, z
    assert np.allclose([q.w(), q.x(), q.y(), q.z()], [s, 0, 0, s])
    # Rot3.Quaternion takes (w, x, y, z): our helper converts from xyzw and normalises
    assert np.allclose(g.gtsam_rot3_from_quat([0, 0, 2 * s, 2 * s]).matrix(), Rz)
    assert np.allclose(g.from_gtsam_rot3(r3), Rz)
    T = g.se3(Rz, [1, 2, 3])
    assert np.allclose(g.from_gtsam_pose3(g.to_gtsam_pose3(T)), T)
    # tangent order: rotation first
    assert np.allclose(gtsam.Pose3.Logmap(g.to_gtsam_pose3(g.se3(np.eye(3), [1, 0, 0]))), [0, 0, 0, 1, 0, 0])


def test_scipy_boundary_known_90_degrees():
    Rz = g.rot_z(np.pi / 2)
    r = g.to_scipy(Rz)
    s = np.sqrt(0.5)
    assert np.allclose(r.as_quat(), [0, 0, s, s])  # scipy is xyzw like us
    assert np.allclose(g.from_scipy(r), Rz)


def test_viser_boundary_known_90_degrees():
    # viser wants wxyz in a z-up scene: a body yawed +90 deg in NED (facing east) faces ENU x.
    wxyz, pos = g.to_viser_pose(g.se3(g.rot_z(np.pi / 2), [1, 2, 3]))
    R_enu = g.quat_to_rot(g.xyzw_from_wxyz(wxyz))
    assert np.allclose(R_enu @ [1, 0, 0], [1, 0, 0])  # body x -> east
    assert np.allclose(pos, [2, 1, -3])
    assert np.allclose(g.wxyz_from_xyzw([1, 2, 3, 4]), [4, 1, 2, 3])
    assert np.allclose(g.xyzw_from_wxyz(g.wxyz_from_xyzw([1, 2, 3, 4])), [1, 2, 3, 4])


def test_batched_slerp_matches_the_exp_log_form():
    rng = np.random.default_rng(10)
    q0 = np.array([g.quat_from_rot(random_rot(rng)) for _ in range(200)])
    q1 = np.array([g.quat_from_rot(random_rot(rng)) for _ in range(200)])
    q1[::3] *= -1.0  # the sign must not matter: the short way is taken
    s = rng.uniform(0, 1, 200)
    R = g.quat_to_rot_batch(g.quat_slerp(q0, q1, s))
    for k in range(200):
        ref = g.quat_mul(q0[k], g.quat_exp(s[k] * g.quat_log(g.quat_mul(g.quat_conj(q0[k]), q1[k]))))
        assert np.allclose(R[k], g.quat_to_rot(ref), atol=1e-12)
    # end points and near-identical quaternions
    assert np.allclose(g.quat_slerp(q0, q0, s), q0, atol=1e-12)
    assert np.allclose(g.quat_to_rot_batch(g.quat_slerp(q0, q1, np.ones(200))), g.quat_to_rot_batch(q1), atol=1e-12)
