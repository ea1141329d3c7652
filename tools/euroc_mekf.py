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
velocity and the roll/pitch). Also: the IMU's lever arm from the drag centre (``[filter] drag_p_BM``,
:func:`tools.euroc_drag.fit_drag_lever`) with the coloured-noise model refitted on its residual,
and that drag update with the x/y accelerometer as a propagation input (``[filter]
accel_xy_input``, numpy kernels), with and without the drag update. Every constant is fitted on
the first ``fit_fraction`` (default half) of the samples used and the metrics are over the rest:
RMS body-velocity and roll/pitch errors, the mean velocity NEES and the fraction of samples inside
its 95% interval (and, for comparison only, the velocity RMS over the whole flight).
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


def load(folder: Path, trim_s: float = 2.0, duration_s: float | None = None, u_S: np.ndarray | None = None):
    """IMU in B and truth in W (NED, floor 0.1 m below the lowest truth point), over the IMU
    samples used: ``trim_s`` inside the truth's span, the first ``duration_s`` of them (all: None).
    Everything (the body frame, the floor) comes from those samples only, so a longer recording of
    the same flight gives the same answer. ``u_S``: the thrust axis in S (B's -z; None: the
    accelerometer's mean over the samples used)."""
    t_imu, gyro_S, acc_S = read_euroc_imu(folder / "imu0.csv")
    t_gt, p_E, q_ES = read_tum(folder / "groundtruth-200hz.tum")
    keep = (t_imu > t_gt[0] + trim_s) & (t_imu < t_gt[-1] - trim_s)
    if duration_s is not None and keep.any():
        keep &= t_imu < t_imu[keep][0] + duration_s
    if keep.sum() < 2:
        raise ValueError(f"{folder}: the IMU and the truth overlap by less than {2 * trim_s:g} s")
    R_SB = body_frame(acc_S[keep]) if u_S is None else body_frame(np.asarray(u_S, float)[None, :])
    t_imu, gyro_B, acc_B = t_imu[keep], gyro_S[keep] @ R_SB, acc_S[keep] @ R_SB
    used = (t_gt >= t_imu[0] - trim_s) & (t_gt <= t_imu[-1] + trim_s)
    t_gt, p_E, q_ES = t_gt[used], p_E[used], q_ES[used]
    floor = p_E[:, 2].min() - 0.1
    p_W = (p_E - [0.0, 0.0, floor]) @ R_ENU_NED.T  # E is z-up: map to a z-down world
    R_WB = np.einsum("ij,kjl,lm->kim", R_ENU_NED, np.array([quat_to_rot(q) for q in q_ES]), R_SB)
    v_W = np.gradient(p_W, t_gt, axis=0)
    v_B = np.einsum("kji,kj->ki", R_WB, v_W)
    truth = {"t": t_gt, "p_W": p_W, "q_WB_xyzw": np.array([quat_from_rot(R) for R in R_WB]), "v_B": v_B,
             "b_g": np.full((t_gt.size, 3), np.nan), "b_a": np.full((t_gt.size, 3), np.nan), "R_SB": R_SB}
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


#: The table's rows: name -> (VO, drag update, drag model). Drag models: "white" (every IMU
#: sample, the vibration's variance), "coloured" (decimated means with the fitted long-run std),
#: "lever" (the IMU referred to the fitted drag centre, then the coloured model refitted on that
#: residual, decimations up to LEVER_DECIMATIONS), "input" (that drag update, and the x/y
#: accelerometer as a propagation input instead of the drag term of the dynamics, numpy kernels).
VARIANTS = {
    "VO + sonar + drag, accelerometer input + lever arm + coloured noise": (True, True, "input"),
    "VO + sonar, accelerometer input, no drag update": (True, False, "input"),
    "VO + sonar + drag, lever arm + coloured noise": (True, True, "lever"),
    "VO + sonar + drag, coloured-noise model": (True, True, "coloured"),
    "VO + sonar + drag": (True, True, "white"),
    "VO + sonar, no drag": (True, False, None),
    "sonar + drag, accelerometer input + lever arm + coloured noise (no VO)": (False, True, "input"),
    "sonar + drag, lever arm + coloured noise (no VO)": (False, True, "lever"),
    "sonar + drag, coloured-noise model (no VO)": (False, True, "coloured"),
    "sonar + drag (no VO)": (False, True, "white"),
    # neither VO nor drag: nothing observes roll/pitch or the vertical channel but the sonar; the
    # paper's dead reckoning, without b_az
    "sonar only (no VO, no drag)": (False, False, None),
}
LEVER_DECIMATIONS = (1, 2, 5, 10, 20, 40, 80, 160, 320)


def run_variants(folder: Path = DEFAULT_DIR, seed: int = 0, duration_s: float | None = None,
                 fit_fraction: float = 0.5, names=None, overrides: dict | None = None,
                 thrust: str = "accel") -> dict:
    """Each row of :data:`VARIANTS` (or those in ``names``) over the flight. Every constant
    (mu/m, the noise densities, the drag noise model, the lever arm) is fitted on the first
    ``fit_fraction`` of the samples used; the metrics are over the rest (the filter runs the whole
    flight). Per row: RMS body-velocity and roll/pitch errors, the mean velocity NEES (3 for a
    consistent filter) and the fraction of samples whose NEES is inside its 95% interval.
    ``thrust``: B's z axis (the drag model's thrust axis) from the accelerometer's mean over the
    samples used ("accel", :func:`load`) or from the motion capture's true specific force over the
    fit span ("truth", :func:`tools.euroc_drag.true_thrust_axis`)."""
    from scipy.stats import chi2

    from frontend.config import FilterConfig, FrontendConfig
    from tools.replay import interp_poses, replay_filter
    from tools.synthetic.vo import SyntheticVoConfig, draw_vo
    from shared.geometry import rot_z, se3
    from tools.euroc_drag import (euroc_drag_table, euroc_signals, fit_drag_lever, recommended_noise,
                                  true_thrust_axis, vibration_noise_table)
    from tools.evaluate import errors, nees_series

    if not 0.0 < fit_fraction < 1.0:
        raise ValueError(f"the fit fraction must be in (0, 1), got {fit_fraction:g}")
    if thrust not in ("accel", "truth"):
        raise ValueError(f'thrust must be "accel" or "truth", got {thrust!r}')
    t_imu, gyro_B, acc_B, truth = load(folder, duration_s=duration_s)
    t_fit = t_imu[0] + fit_fraction * (t_imu[-1] - t_imu[0])  # constants from [t_imu[0], t_fit]
    fit = t_imu <= t_fit
    span = (t_imu[0], t_fit)
    u_S = None
    if thrust == "truth":
        u_S = true_thrust_axis(folder, span)
        t_imu, gyro_B, acc_B, truth = load(folder, duration_s=duration_s, u_S=u_S)
    # else B's z from the accelerometer's mean over the samples used (load), and the drag fits'
    # lateral plane from its mean over the fit span (u_S None)
    mu = euroc_drag_table(folder, windows_s=(0.5,), t_range=span, u_S=u_S)[0].mu_over_m
    noise = recommended_noise(vibration_noise_table(folder, t_range=span, u_S=u_S))
    lever = fit_drag_lever(euroc_signals(folder, t_range=span, u_S=u_S), window_s=0.5)
    lever_noise = recommended_noise(vibration_noise_table(folder, LEVER_DECIMATIONS, t_range=span, lever=True, u_S=u_S))
    p_BM = truth["R_SB"].T @ np.array(lever.p_SM)  # the drag centre in B (m)
    veh = euroc_vehicle(acc_B[fit], 200.0, mu, gyro_vibration_density(t_imu[fit], gyro_B[fit], truth, 200.0))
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
           "fit_s": float(t_fit - t_imu[0]), "thrust": thrust, "u_S": (-truth["R_SB"][:, 2]).tolist(),
           "drag_decimation": noise.decimation, "drag_noise_std": noise.update_std,
           "p_BM": p_BM.tolist(), "lever_mu_over_m": lever.mu_over_m,
           "lever_decimation": lever_noise.decimation, "lever_noise_std": lever_noise.update_std}

    def coloured(n):
        return dict(drag_decimation=n.decimation, drag_noise_std=n.update_std,
                    history_s=max(0.5, 1.5 * n.decimation / veh.imu.rate_hz))

    models = {"white": {}, None: {}, "coloured": coloured(noise),
              "lever": dict(coloured(lever_noise), drag_p_BM=p_BM.tolist())}
    models["input"] = dict(models["lever"], accel_xy_input=True, kernels="numpy")
    lo, hi = chi2.ppf(0.025, 3), chi2.ppf(0.975, 3)
    for name in (VARIANTS if names is None else names):
        use_vo, drag, model = VARIANTS[name]
        kw = dict(models[model], **(overrides or {}))
        if not use_vo and not drag:
            kw["accel_bias_z"] = False  # b_az: the ADIS16448's z bias after its factory calibration is ~1 mg
        cfg = FrontendConfig(filter=FilterConfig(use_accel_drag=drag, init_std_gyro_bias=0.1,
                                                 init_std_accel_bias=0.3, init_std_accel_bias_z=0.01,
                                                 init_std_vel=0.1, **kw))
        out = replay_filter(msgs, veh, cfg, vo_events if use_vo else [], T_WN0=T_WN0, x0=x0)
        err = errors(out, truth)
        ev = out.t > t_fit
        nees = nees_series(err, out.P)["velocity"][ev]
        res[name] = {
            "velocity u/v/w (m/s)": np.sqrt(np.mean(err["velocity"][ev] ** 2, axis=0)).tolist(),
            "roll/pitch (rad)": np.sqrt(np.mean(err["euler"][ev, :2] ** 2, axis=0)).tolist(),
            "velocity whole flight (m/s)": np.sqrt(np.mean(err["velocity"] ** 2, axis=0)).tolist(),
            "velocity NEES": float(np.mean(nees)),
            "NEES in 95%": float(np.mean((nees > lo) & (nees < hi))),
            "nodes": int(out.node_id.size - 1),
        }
    return res


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("folder", nargs="?", default=str(DEFAULT_DIR), help="EuRoC folder (imu0.csv, groundtruth-200hz.tum)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, metavar="S", help="only the first S seconds")
    p.add_argument("--fit-fraction", type=float, default=0.5, metavar="F",
                   help="fit every constant on the first F of the samples, report errors on the rest (default 0.5)")


def main(args: argparse.Namespace) -> int:
    def error(msg) -> int:
        print(f"relnav euroc-mekf: error: {msg}", file=sys.stderr)
        return 2

    if args.seed < 0:
        return error(f"--seed must be >= 0, got {args.seed}")
    if args.duration is not None and not args.duration >= 5.0:
        return error(f"--duration must be at least 5 s, got {args.duration}")
    if not 0.1 <= args.fit_fraction <= 0.9:
        return error(f"--fit-fraction must be in [0.1, 0.9], got {args.fit_fraction}")
    try:
        check_folder(Path(args.folder))
        res = run_variants(Path(args.folder), args.seed, args.duration, args.fit_fraction)
    except (OSError, ValueError) as e:
        print(f"relnav euroc-mekf: error: {e}", file=sys.stderr)
        return 2
    print(f"EuRoC V1_01, {res['duration_s']:.0f} s of real IMU at 200 Hz; sonar and VO synthesised from mocap; "
          f"mu/m = {res['mu_over_m']:.3f} 1/s; in-flight noise (vibration) gyro {res['gyro_density']:.3g} rad/s/sqrt(Hz), "
          f"lateral accel {res['accel_density']:.3g} m/s^2/sqrt(Hz); coloured-noise drag model: one update per "
          f"{res['drag_decimation']} samples, std {res['drag_noise_std']:.3f} m/s^2 (relnav euroc-drag); "
          f"lever arm p_BM = ({', '.join(f'{c:.3f}' for c in res['p_BM'])}) m, then one update per "
          f"{res['lever_decimation']} samples, std {res['lever_noise_std']:.3f} m/s^2. Constants fitted on the first "
          f"{res['fit_s']:.0f} s, errors over the remaining {res['duration_s'] - res['fit_s']:.0f} s")
    print("| filter | body velocity RMS u/v/w (m/s) | roll/pitch RMS (rad) | velocity NEES mean (3 if consistent) "
          "| NEES inside its 95% interval | nodes | whole flight u/v/w (m/s, includes the fit span) |")
    print("|---|---|---|---|---|---|---|")
    for k, v in res.items():
        if isinstance(v, dict):
            print(f"| {k} | {' / '.join(f'{a:.3f}' for a in v['velocity u/v/w (m/s)'])} | "
                  f"{' / '.join(f'{a:.4f}' for a in v['roll/pitch (rad)'])} | {v['velocity NEES']:.2f} | "
                  f"{100 * v['NEES in 95%']:.0f}% | {v['nodes']} | "
                  f"{' / '.join(f'{a:.3f}' for a in v['velocity whole flight (m/s)'])} |")
    return 0
