"""The relative MEKF on real IMU data: EuRoC V1_01 (``relnav euroc-mekf [DIR]``).

The EuRoC IMU (ADIS16448 at 200 Hz on an AscTec Firefly hexacopter) drives the filter; the sonar
(40 Hz, 1 cm) and VO (15 Hz, 50-150 ms delay, the synthetic VO's covariance) are synthesised from
the motion-capture truth, since the data set here has neither. The body frame B (FRD) is built
from the IMU frame S: ``z_B`` opposite the mean specific force (the thrust axis), ``x_B``, ``y_B``
in the lateral plane (the drag model is isotropic there). The accelerometer's lateral white-noise
density is set from the measured lateral vibration and the gyro's from its residual against the
mocap body rate (both ~10-20x the datasheet in flight), ``mu/m`` from the rotor-drag fit
(:mod:`tools.euroc_drag`), all over the samples used (the first ``--duration`` seconds). Compared: the full filter with the drag update at the IMU rate as white
noise (the vibration's variance), with the coloured-noise model fitted on the same flight
(:func:`tools.euroc_drag.vibration_noise_table`: one update per ``drag_decimation`` samples with the
mean of those samples and ``drag_noise_std``), the filter without the x/y accelerometer (drag)
updates, and the same without VO (IMU + sonar only, where the drag model is what bounds the body
velocity and the roll/pitch). Metrics: RMS body-velocity and roll/pitch errors.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from shared.config import VehicleConfig, merge_overrides
from shared.datasets import read_euroc_imu, read_tum
from shared.geometry import R_ENU_NED, quat_from_rot, quat_to_rot
from shared.messages import ImuSample, SonarSample

from tools.euroc_drag import DEFAULT_DIR, check_folder  # one default folder, one check


def body_frame(accel_S: np.ndarray) -> np.ndarray:
    """``R_SB`` (3x3): columns are B's FRD axes in S; z_B = -(mean specific force direction)."""
    from tools.euroc_drag import lateral_basis, thrust_axis

    u = thrust_axis(accel_S)
    e = lateral_basis(u)
    z = -u
    x = e[0]
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def load(folder: Path, trim_s: float = 2.0, duration_s: float | None = None):
    """IMU in B and truth in W (NED, floor 0.1 m below the lowest truth point), over the IMU
    samples used: ``trim_s`` inside the truth's span, the first ``duration_s`` of them (all: None).
    Everything (the body frame, the floor) comes from those samples only, so a longer recording of
    the same flight gives the same answer."""
    t_imu, gyro_S, acc_S = read_euroc_imu(folder / "imu0.csv")
    t_gt, p_E, q_ES = read_tum(folder / "groundtruth-200hz.tum")
    keep = (t_imu > t_gt[0] + trim_s) & (t_imu < t_gt[-1] - trim_s)
    if duration_s is not None and keep.any():
        keep &= t_imu < t_imu[keep][0] + duration_s
    if keep.sum() < 2:
        raise ValueError(f"{folder}: the IMU and the truth overlap by less than {2 * trim_s:g} s")
    R_SB = body_frame(acc_S[keep])
    t_imu, gyro_B, acc_B = t_imu[keep], gyro_S[keep] @ R_SB, acc_S[keep] @ R_SB
    used = (t_gt >= t_imu[0] - trim_s) & (t_gt <= t_imu[-1] + trim_s)
    t_gt, p_E, q_ES = t_gt[used], p_E[used], q_ES[used]
    floor = p_E[:, 2].min() - 0.1
    p_W = (p_E - [0.0, 0.0, floor]) @ R_ENU_NED.T  # E is z-up: map to a z-down world
    R_WB = np.einsum("ij,kjl,lm->kim", R_ENU_NED, np.array([quat_to_rot(q) for q in q_ES]), R_SB)
    v_W = np.gradient(p_W, t_gt, axis=0)
    v_B = np.einsum("kji,kj->ki", R_WB, v_W)
    truth = {"t": t_gt, "p_W": p_W, "q_WB_xyzw": np.array([quat_from_rot(R) for R in R_WB]), "v_B": v_B,
             "b_g": np.full((t_gt.size, 3), np.nan), "b_a": np.full((t_gt.size, 3), np.nan)}
    return t_imu, gyro_B, acc_B, truth


def gyro_vibration_density(t_imu, gyro_B, truth, rate_hz: float) -> float:
    """White-noise density equivalent to the gyro's in-flight vibration: RMS of gyro minus the
    mocap body rate (bias removed), largest axis, over sqrt(rate)."""
    tt = truth["t"]
    R = np.array([quat_to_rot(q) for q in truth["q_WB_xyzw"]])
    from shared.geometry import so3_log

    w = np.array([so3_log(R[k].T @ R[k + 1]) / (tt[k + 1] - tt[k]) for k in range(len(tt) - 1)])
    tm = 0.5 * (tt[1:] + tt[:-1])
    r = gyro_B - np.column_stack([np.interp(t_imu, tm, w[:, i]) for i in range(3)])
    r -= r.mean(axis=0)
    return float(np.max(np.sqrt(np.mean(r ** 2, axis=0))) / np.sqrt(rate_hz))


def euroc_vehicle(acc_B: np.ndarray, rate_hz: float, mu_over_m: float, gyro_density: float) -> VehicleConfig:
    lat = acc_B[:, :2] - acc_B[:, :2].mean(axis=0)
    density = float(np.sqrt(np.mean(lat ** 2)) / np.sqrt(rate_hz))  # vibration as white noise
    return merge_overrides(VehicleConfig(), {
        "imu.rate_hz": rate_hz, "imu.gyro_noise_density": gyro_density, "imu.gyro_bias_walk": 1.9393e-5,
        "imu.accel_noise_density": density, "imu.accel_bias_walk": 3.0e-3,
        "airframe.mu_over_m": mu_over_m, "airframe.gravity": 9.81})


def run_variants(folder: Path = DEFAULT_DIR, seed: int = 0, duration_s: float | None = None) -> dict:
    from frontend.config import FilterConfig, FrontendConfig
    from tools.replay import interp_poses, replay_filter
    from tools.synthetic.vo import SyntheticVoConfig, draw_vo
    from shared.geometry import rot_z, se3
    from tools.euroc_drag import euroc_drag_table
    from tools.evaluate import errors

    from tools.euroc_drag import recommended_noise, vibration_noise_table

    t_imu, gyro_B, acc_B, truth = load(folder, duration_s=duration_s)
    mu = euroc_drag_table(folder, windows_s=(0.5,), t_range=(t_imu[0], t_imu[-1]))[0].mu_over_m  # same span
    noise = recommended_noise(vibration_noise_table(folder, t_range=(t_imu[0], t_imu[-1])))
    veh = euroc_vehicle(acc_B, 200.0, mu, gyro_vibration_density(t_imu, gyro_B, truth, 200.0))
    rng = np.random.default_rng(seed)
    imu = [ImuSample(t=float(t), gyro=g.tolist(), accel=a.tolist()) for t, g, a in zip(t_imu, gyro_B, acc_B)]
    t_son = t_imu[::5]
    T_son = interp_poses(truth["t"], truth["p_W"], truth["q_WB_xyzw"], t_son)
    rng_son = -T_son[:, 2, 3] / T_son[:, 2, 2] + rng.normal(size=t_son.size) * veh.sonar.noise_std
    sonar = [SonarSample(t=float(t), range=float(r)) for t, r in zip(t_son, rng_son)]
    msgs = sorted(imu + sonar, key=lambda m: (m.t, isinstance(m, SonarSample)))
    t_img = np.arange(t_imu[0] + 0.01, t_imu[-1], 1.0 / 15.0)
    T_img = interp_poses(truth["t"], truth["p_W"], truth["q_WB_xyzw"], t_img)
    svo = draw_vo(t_img, T_img, veh.camera.T_BC, SyntheticVoConfig(), rng)
    vo_events = sorted(zip(svo.arrivals.tolist(), svo.results), key=lambda e: e[0])
    T0 = interp_poses(truth["t"], truth["p_W"], truth["q_WB_xyzw"], [t_imu[0]])[0]
    T_WN0 = se3(rot_z(np.arctan2(T0[1, 0], T0[0, 0])), T0[:3, 3])
    i0 = int(np.searchsorted(truth["t"], t_imu[0]))
    from frontend.mekf.state import make_state

    R_rel = T_WN0[:3, :3].T @ T0[:3, :3]
    x0 = make_state(q_NB_xyzw=quat_from_rot(R_rel), v_B=truth["v_B"][i0])
    res = {"mu_over_m": mu, "accel_density": veh.imu.accel_noise_density,
           "gyro_density": veh.imu.gyro_noise_density, "duration_s": float(t_imu[-1] - t_imu[0]),
           "drag_decimation": noise.decimation, "drag_noise_std": noise.update_std}
    coloured = dict(drag_decimation=noise.decimation, drag_noise_std=noise.update_std,
                    history_s=max(0.5, 1.5 * noise.decimation / veh.imu.rate_hz))
    for name, use_vo, drag, kw in (("VO + sonar + drag, coloured-noise model", True, True, coloured),
                                   ("VO + sonar + drag", True, True, {}),  # white at the IMU rate
                                   ("VO + sonar, no drag", True, False, {}),
                                   ("sonar + drag, coloured-noise model (no VO)", False, True, coloured),
                                   ("sonar + drag (no VO)", False, True, {}),
                                   # neither VO nor drag: nothing observes roll/pitch or the vertical
                                   # channel but the sonar; the paper's dead reckoning, without b_az
                                   ("sonar only (no VO, no drag)", False, False, {"accel_bias_z": False})):
        # b_az: the ADIS16448's z bias after its factory calibration is of the order of 1 mg
        cfg = FrontendConfig(filter=FilterConfig(use_accel_drag=drag, init_std_gyro_bias=0.1,
                                                 init_std_accel_bias=0.3, init_std_accel_bias_z=0.01,
                                                 init_std_vel=0.1, **kw))
        out = replay_filter(msgs, veh, cfg, vo_events if use_vo else [], T_WN0=T_WN0, x0=x0)
        err = errors(out, truth)
        res[name] = {
            "velocity u/v/w (m/s)": np.sqrt(np.mean(err["velocity"] ** 2, axis=0)).tolist(),
            "roll/pitch (rad)": np.sqrt(np.mean(err["euler"][:, :2] ** 2, axis=0)).tolist(),
            "nodes": int(out.node_id.size - 1),
        }
    return res


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("folder", nargs="?", default=str(DEFAULT_DIR), help="EuRoC folder (imu0.csv, groundtruth-200hz.tum)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, metavar="S", help="only the first S seconds")


def main(args: argparse.Namespace) -> int:
    def error(msg) -> int:
        print(f"relnav euroc-mekf: error: {msg}", file=sys.stderr)
        return 2

    if args.seed < 0:
        return error(f"--seed must be >= 0, got {args.seed}")
    if args.duration is not None and not args.duration >= 5.0:
        return error(f"--duration must be at least 5 s, got {args.duration}")
    try:
        check_folder(Path(args.folder))
        res = run_variants(Path(args.folder), args.seed, args.duration)
    except (OSError, ValueError) as e:
        print(f"relnav euroc-mekf: error: {e}", file=sys.stderr)
        return 2
    print(f"EuRoC V1_01, {res['duration_s']:.0f} s of real IMU at 200 Hz; sonar and VO synthesised from mocap; "
          f"mu/m = {res['mu_over_m']:.3f} 1/s; in-flight noise (vibration) gyro {res['gyro_density']:.3g} rad/s/sqrt(Hz), "
          f"lateral accel {res['accel_density']:.3g} m/s^2/sqrt(Hz); coloured-noise drag model: one update per "
          f"{res['drag_decimation']} samples, std {res['drag_noise_std']:.3f} m/s^2 (relnav euroc-drag)")
    print("| filter | body velocity RMS u/v/w (m/s) | roll/pitch RMS (rad) | nodes |")
    print("|---|---|---|---|")
    for k, v in res.items():
        if isinstance(v, dict):
            print(f"| {k} | {' / '.join(f'{a:.3f}' for a in v['velocity u/v/w (m/s)'])} | "
                  f"{' / '.join(f'{a:.4f}' for a in v['roll/pitch (rad)'])} | {v['nodes']} |")
    return 0
