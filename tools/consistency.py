"""Consistency Monte Carlo of the relative MEKF: ``relnav consistency --seeds 50 --out DIR``.

For each seed: ``relnav simulate`` (``--scenario``, default ``manual``; ``manual-hard`` has the
realism of a real camera: time offset, extrinsic error, exposure changes) and ``relnav run`` over it
with that seed, the filter started from the truth perturbed by a draw from its initial covariance.

- ``--vo synthetic`` (default): VO results drawn from the truth with exactly their reported
  covariance (images of 32 x 24, not looked at); with ``[realism]`` they are drawn at the images'
  true exposure times (stamp minus the time offset) through the TRUE camera mounting, while the
  filter has the stamps and ``vehicle.toml``'s mounting: the realism's calibration errors, not its
  exposure changes (the synthetic VO does not look at pixels).
- ``--vo real``: the keyframe VO on rendered images (``--width``/``--height``, default 320 x 240),
  with ``relnav run``'s VO settings for the recording's camera; ``--camera-profile kinect``
  renders them like a Kinect v1 (the realistic camera: depth noise and holes, rolling shutter,
  blur, distortion with a slightly wrong declared calibration; the default is the scenario's
  camera, else the ideal one).

NEES of each block (relative position, attitude, velocity, gyro bias, accel bias (3 with the z
bias state), the time offset and the camera extrinsics when they are states (``--calibration``
turns both on), and the chained global position) at every filter output. Averaged over the N runs
at each time, a consistent filter stays inside the two-sided 95% chi-square interval
``[chi2(0.025, N d) / N, chi2(0.975, N d) / N]``.

The back end (``--no-backend`` leaves it out): each flight's edges go through the back end as in
``relnav run`` (synthetic VO: the filter's edges, no keyframes, so no loop closures), and each node
of its batch map, placed in W by node 0's pose exactly as ``nodes.csv`` is, is compared with the
true node frame: NEES over ``[x, y, z, yaw]`` against the node's 4x4 marginal (4 dof; node 0 is the
gauge, at the true start, and left out). Over the runs it is averaged by node index (the runs are
independent, so index k's mean over its n_k runs has the exact interval ``chi2(., 4 n_k) / n_k``);
the table gives the average over the indices every run has and the last node's.

Writes ``nees.png`` (curves with bounds), ``nodes.png`` (the node NEES per node, with bounds),
``calibration.png`` (with calibration states: t_d and the extrinsic errors against time, with
their 1-sigma), ``nees.npz`` (with ``node_nees`` / ``node_t`` (N, K), NaN past a run's last node)
and ``consistency.json`` (``backend_nodes``) into DIR.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

BLOCKS = ["position", "attitude", "velocity", "gyro bias", "accel bias", "time offset", "extrinsic rotation",
          "extrinsic position", "global position"]


def run_seed(seed: int, duration_s: float, cfg, workdir: Path, scenario: str = "manual", vo: str = "synthetic",
             size: tuple[int, int] | None = None, backend: bool = True, camera_profile: str | None = None
             ) -> tuple[np.ndarray, dict, dict, dict, dict | None]:
    """One flight: ``(t (T,), nees {block: (T,)}, dof {block: d}, calibration {name: (T,)}, nodes)``.

    ``nodes`` (None without ``backend``): the back end's node NEES, by the path ``relnav run``
    takes (:func:`tools.replay.run_recording` with ``backend=True``: the flight's edges into a
    :class:`backend.service.BackEnd`, its batch map placed in W by node 0's pose exactly as
    ``nodes.csv`` is, :func:`tools.outputs.node_marginals_w`), each node's ``[x, y, z, yaw]`` error
    against the true node frame and its 4x4 marginal (:func:`tools.evaluate.node_nees`; node 0, the
    gauge, is left out): ``{"nees": (K,), "t": (K,) node image times from the start (s),
    "node": (K,) ids}``."""
    from tools.evaluate import dof_of, errors, nees_series, node_nees
    from tools.outputs import node_marginals_w
    from tools.replay import run_recording
    from tools.sim.simulate import simulate

    d = workdir / f"seed{seed:03d}"
    if d.exists():
        shutil.rmtree(d)
    w, h = size or ((32, 24) if vo == "synthetic" else (320, 240))
    simulate(scenario, d, duration_s=duration_s, seed=seed, width=w, height=h, progress=False,
             camera_profile=camera_profile)
    try:
        out, truth, _ = run_recording(d, cfg, seed=seed, vo=vo, progress=False, init="truth-sampled",
                                      backend=backend)
    finally:
        shutil.rmtree(d, ignore_errors=True)
    err = errors(out, truth)
    nees = nees_series(err, out.P, out)
    dof = dof_of(out)
    cal = {}
    if "time offset" in err:
        j = len(out.P_relnav_idx) - 1
        cal["time offset error (ms)"] = 1e3 * err["time offset"][:, 0]
        cal["time offset sigma (ms)"] = 1e3 * np.sqrt(out.P_relnav[:, j, j])
    if "extrinsic rotation" in err:
        cal["extrinsic rotation error (deg)"] = np.degrees(np.linalg.norm(err["extrinsic rotation"], axis=1))
        cal["extrinsic rotation sigma (deg)"] = np.degrees(np.sqrt(np.trace(out.P[:, 14:17, 14:17], axis1=1, axis2=2)))
        cal["extrinsic position error (mm)"] = 1e3 * np.linalg.norm(err["extrinsic position"], axis=1)
        cal["extrinsic position sigma (mm)"] = 1e3 * np.sqrt(np.trace(out.P[:, 17:20, 17:20], axis1=1, axis2=2))
    nodes = None
    be = out.backend
    pg = be.batch_graph() if be is not None else None
    if pg is not None:
        t_of = dict(zip(out.node_id.tolist(), out.node_t.tolist()))
        nn = node_nees(out, truth, node_marginals_w(be, pg, out.T_WN0, t_of, out.edges))
        ids = np.asarray(nn.get("node_ids", []), dtype=np.int64)
        nodes = {"nees": np.asarray(nn.get("per_node", []), float), "node": ids,
                 "t": np.array([t_of[int(n)] for n in ids]) - out.t[0], "loop_closures": len(be.in_graph)}
    return out.t - out.t[0], nees, dof, cal, nodes


def node_summary(node_nees: list[np.ndarray], node_t: list[np.ndarray], dof: int = 4) -> dict:
    """The back end's node NEES over N runs (``node_nees[r]``: run r's NEES of nodes 1..K_r in order,
    ``node_t[r]`` their times). Runs of one scenario have about the same nodes, so they are averaged
    by node index: ``mean_k`` over the runs that have node k (n_k of them), whose 95% interval is
    exact, ``chi2_bounds(dof, n_k)`` (the runs are independent). Returns ``{"nees": (N, Kmax)``
    (NaN past a run's last node), ``"t"``: (N, Kmax), ``"per_index"``: (Kmax,) mean_k, ``"count"``:
    (Kmax,) n_k, ``"lo"``/``"hi"``: (Kmax,) the intervals, ``"mean"``: the average of mean_k over the
    indices every run has (with the interval of N runs: the nodes of a chain are correlated, so
    this average is not chi-square with more dof; its interval is at most that of one index),
    ``"mean_per_dof"``, ``"last"``: the mean over runs of each run's last node (exactly
    chi-square(N dof) / N), ``"inside"``: fraction of indices inside their interval, ``"bounds"``,
    ``"dof"``, ``"nodes"``: (min, max) K_r}``."""
    from tools.evaluate import chi2_bounds

    N = len(node_nees)
    K = [len(a) for a in node_nees]
    Kmax = max(K) if K else 0
    E = np.full((N, Kmax), np.nan)
    T = np.full((N, Kmax), np.nan)
    for r, (a, t) in enumerate(zip(node_nees, node_t)):
        E[r, :len(a)] = a
        T[r, :len(t)] = t
    cnt = np.sum(np.isfinite(E), axis=0)
    with np.errstate(invalid="ignore"):
        per = np.nansum(E, axis=0) / np.maximum(cnt, 1)
    lo = np.array([chi2_bounds(dof, int(n))[0] for n in cnt]) if Kmax else np.zeros(0)
    hi = np.array([chi2_bounds(dof, int(n))[1] for n in cnt]) if Kmax else np.zeros(0)
    Kmin = min(K) if K else 0
    blo, bhi = chi2_bounds(dof, N)
    res = {"nees": E, "t": T, "per_index": per, "count": cnt, "lo": lo, "hi": hi, "dof": dof, "n_runs": N,
           "bounds": (float(blo), float(bhi)), "nodes": (int(Kmin), int(Kmax))}
    if Kmin == 0:
        res.update(mean=float("nan"), mean_per_dof=float("nan"), last=float("nan"), inside=float("nan"))
        return res
    res["mean"] = float(per[:Kmin].mean())
    res["mean_per_dof"] = res["mean"] / dof
    res["last"] = float(np.mean([a[-1] for a in node_nees]))
    res["inside"] = float(np.mean((per >= lo) & (per <= hi)))
    return res


def monte_carlo(seeds, duration_s: float, cfg=None, workdir: str | Path | None = None, progress: bool = True,
                scenario: str = "manual", vo: str = "synthetic", size: tuple[int, int] | None = None,
                backend: bool = True, camera_profile: str | None = None) -> dict:
    """Run the seeds (``camera_profile``: the simulated camera; None: the scenario's, else ideal);
    returns ``{"t": (T,), "nees": {block: (N, T)}, "bounds": {block: (lo, hi)},
    "mean": {block: time average of the N-run mean}, "inside": {block: fraction of times inside},
    "dof": {block: d}, "calibration": {name: (N, T)}, "nodes": node_summary(...) or None}`` (blocks
    that are not states are left out; ``nodes``: the back end's node NEES, :func:`node_summary`)."""
    from tools.evaluate import chi2_bounds
    from tools.replay import RunConfig

    cfg = cfg or RunConfig()
    seeds = list(seeds)
    tmp = tempfile.mkdtemp(prefix="relnav-mc-") if workdir is None else str(workdir)
    Path(tmp).mkdir(parents=True, exist_ok=True)
    series: dict[str, list] = {}
    calib: dict[str, list] = {}
    node_e: list[np.ndarray] = []
    node_t: list[np.ndarray] = []
    dof = None
    t_ref = None
    it = seeds
    if progress:
        from tqdm import tqdm

        it = tqdm(seeds, desc="consistency", unit="run")
    try:
        for s in it:
            t, nees, dof, cal, nodes = run_seed(s, duration_s, cfg, Path(tmp), scenario, vo, size, backend, camera_profile)
            if nodes is not None:
                node_e.append(nodes["nees"])
                node_t.append(nodes["t"])
            if t_ref is None:
                t_ref = t
            n = min(t_ref.size, t.size)
            t_ref = t_ref[:n]
            for store, new in ((series, nees), (calib, cal)):
                for b, v in new.items():
                    store[b] = [a[:n] for a in store.get(b, [])] + [v[:n]]
    finally:
        if workdir is None:
            shutil.rmtree(tmp, ignore_errors=True)
    N = len(seeds)
    blocks = [b for b in BLOCKS if b in series]
    res = {"t": t_ref, "nees": {b: np.asarray(series[b]) for b in blocks}, "bounds": {}, "mean": {},
           "inside": {}, "n_runs": N, "dof": {b: dof[b] for b in blocks},
           "calibration": {k: np.asarray(v) for k, v in calib.items()}, "scenario": scenario, "vo": vo,
           "camera_profile": camera_profile,
           "duration_s": float(duration_s),
           "nodes": node_summary(node_e, node_t) if backend and len(node_e) == N else None}
    for b in blocks:
        lo, hi = chi2_bounds(dof[b], N)
        avg = res["nees"][b].mean(axis=0)
        res["bounds"][b] = (float(lo), float(hi))
        res["mean"][b] = float(avg.mean())
        res["inside"][b] = float(np.mean((avg >= lo) & (avg <= hi)))
    return res


def plot(res: dict, path: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    blocks = list(res["nees"])
    fig, axes = plt.subplots(len(blocks), 1, figsize=(9, 1.9 * len(blocks)), sharex=True)
    for ax, b in zip(np.atleast_1d(axes), blocks):
        avg = res["nees"][b].mean(axis=0)
        lo, hi = res["bounds"][b]
        ax.plot(res["t"], avg, lw=0.8, label=f"mean NEES over {res['n_runs']} runs")
        ax.axhline(res["dof"][b], color="k", lw=0.6, ls=":")
        ax.axhspan(lo, hi, color="g", alpha=0.15, label="95% chi-square interval")
        ax.set_ylabel(f"{b}\n(dof {res['dof'][b]})", fontsize=8)
        ax.set_ylim(0, max(3 * res["dof"][b], float(np.percentile(avg, 99)) * 1.1))
    np.atleast_1d(axes)[0].legend(loc="upper right", fontsize=8)
    np.atleast_1d(axes)[-1].set_xlabel("time (s)")
    fig.suptitle(f"relative MEKF consistency ({res.get('scenario', 'manual')}, {res.get('vo', 'synthetic')} VO)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def plot_calibration(res: dict, path: str | Path) -> Path | None:
    """Convergence of the calibration states: per run, the error of t_d (ms), of the extrinsic
    rotation (deg) and position (mm) against time, with the filter's 1-sigma (mean over runs)."""
    cal = res.get("calibration") or {}
    names = [n[:-len(" error (ms)")] if n.endswith("(ms)") else n for n in cal if " error " in n]
    rows = [n for n in cal if " error " in n]
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), 1, figsize=(9, 2.4 * len(rows)), sharex=True)
    for ax, name in zip(np.atleast_1d(axes), rows):
        e = cal[name]
        sig = cal.get(name.replace(" error ", " sigma "))
        signed = name.startswith("time offset")
        for k in range(min(e.shape[0], 20)):
            ax.plot(res["t"], e[k], lw=0.5, alpha=0.6)
        if sig is not None:
            s = sig.mean(axis=0)
            ax.plot(res["t"], s, "k--", lw=1.0, label="filter 1-sigma (mean over runs)")
            if signed:
                ax.plot(res["t"], -s, "k--", lw=1.0)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel(name, fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    del names
    np.atleast_1d(axes)[-1].set_xlabel("time (s)")
    fig.suptitle(f"calibration states: truth minus estimate ({res.get('scenario')}, {res.get('vo')} VO, "
                 f"{res['n_runs']} runs)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def plot_nodes(res: dict, path: str | Path) -> Path | None:
    """``nodes.png``: the back end's node NEES (4 dof) per node index, mean over the runs (against the
    mean node time), with each index's 95% chi-square interval; the runs themselves faint."""
    nd = res.get("nodes")
    if not nd or nd["nodes"][1] == 0:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with np.errstate(invalid="ignore"):
        t = np.nanmean(nd["t"], axis=0)
    fig, ax = plt.subplots(figsize=(9, 3.4))
    for r in range(min(nd["nees"].shape[0], 20)):
        ax.plot(nd["t"][r], nd["nees"][r], lw=0.4, alpha=0.35, color="0.5")
    ax.plot(t, nd["per_index"], lw=1.0, label=f"mean node NEES over {nd['n_runs']} runs")
    ax.fill_between(t, nd["lo"], nd["hi"], color="g", alpha=0.15, step="mid", label="95% chi-square interval")
    ax.axhline(nd["dof"], color="k", lw=0.6, ls=":")
    ax.axhline(1.5 * nd["dof"], color="r", lw=0.6, ls="--", label="1.5 per dof (issue 11)")
    ax.set_ylim(0, max(3 * nd["dof"], float(np.nanpercentile(nd["per_index"], 99)) * 1.1))
    ax.set_xlabel("node time (s)")
    ax.set_ylabel("node NEES (x, y, z, yaw in W; 4 dof)", fontsize=8)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"back end's node NEES from nodes.csv against the truth ({res.get('scenario')}, "
                 f"{res.get('vo')} VO): mean {nd['mean_per_dof']:.2f} per dof, last node {nd['last'] / nd['dof']:.2f}",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def final_calibration(res: dict, last_s: float = 10.0) -> dict:
    """Per calibration error: the median over runs of |error| averaged over the last ``last_s``
    seconds, and the largest run's value."""
    out = {}
    sel = res["t"] >= res["t"][-1] - last_s
    for name, e in (res.get("calibration") or {}).items():
        if " error " not in name:
            continue
        per_run = np.abs(e[:, sel]).mean(axis=1)
        out[name] = {"median": float(np.median(per_run)), "max": float(per_run.max())}
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory (new or empty)")
    parser.add_argument("--force", action="store_true", help="replace a non-empty --out (as a whole, at the end)")
    parser.add_argument("--seeds", type=int, default=50, metavar="N", help="number of runs (seeds 1..N)")
    parser.add_argument("--duration", type=float, default=10.0, metavar="S", help="flight length per run")
    parser.add_argument("--scenario", default="manual", metavar="NAME",
                        help="simulator scenario (manual, manual-hard: time offset, extrinsic error, exposure)")
    parser.add_argument("--vo", default="synthetic", choices=["synthetic", "real"],
                        help="VO drawn from the truth (default) or the keyframe VO on rendered images")
    parser.add_argument("--camera-profile", metavar="NAME",
                        help="simulated camera (ideal, kinect: the realistic Kinect-like one; default: the "
                             "scenario's, else ideal); with --vo real, relnav run's VO settings for that camera")
    parser.add_argument("--width", type=int, metavar="W", help="image width (default 32 synthetic, 320 real)")
    parser.add_argument("--height", type=int, metavar="H", help="image height (default 24 synthetic, 240 real)")
    parser.add_argument("--calibration", action="store_true",
                        help="estimate the camera extrinsics and the time offset ([filter] use_extrinsics, "
                             "estimate_time_offset)")
    parser.add_argument("--no-backend", action="store_true",
                        help="the filter's blocks only (no back end, no node NEES)")
    parser.add_argument("--config", metavar="FILE", help="run TOML ([filter], [synthetic_vo], ...; see relnav run)")
    parser.add_argument("--quiet", action="store_true")


def main(args: argparse.Namespace) -> int:
    import msgspec

    from shared.config import ConfigError, load
    from tools.outputs import OutputError, check_out_dir, staged_out_dir
    from tools.replay import RunConfig

    def error(msg) -> int:
        print(f"relnav consistency: error: {msg}", file=sys.stderr)
        return 2

    if not 1 <= args.seeds <= 10000:
        return error(f"--seeds must be in [1, 10000], got {args.seeds}")
    if not 0 < args.duration <= 3600:
        return error(f"--duration must be in (0, 3600] s, got {args.duration}")
    out = Path(args.out)
    force = getattr(args, "force", False)
    size = (args.width, args.height) if args.width and args.height else None
    try:
        check_out_dir(out, force)
        cfg = load(args.config, RunConfig) if args.config else RunConfig()
        if args.calibration:
            cfg = msgspec.structs.replace(cfg, filter=msgspec.structs.replace(
                cfg.filter, use_extrinsics=True, estimate_time_offset=True))
        from tools.sim.scenarios import load_scenario

        load_scenario(args.scenario)
        cam = getattr(args, "camera_profile", None)
        if cam is not None:
            from tools.sim.render import CAMERA_PROFILES

            if cam not in CAMERA_PROFILES:
                raise ValueError(f"unknown --camera-profile {cam!r}; known: {', '.join(CAMERA_PROFILES)}")
        res = monte_carlo(range(1, args.seeds + 1), args.duration, cfg, progress=not args.quiet,
                          scenario=args.scenario, vo=args.vo, size=size,
                          backend=not getattr(args, "no_backend", False), camera_profile=cam)
        nd = res.get("nodes")
        with staged_out_dir(out, force) as stage:
            plot(res, stage / "nees.png")
            cal_png = plot_calibration(res, stage / "calibration.png")
            nodes_png = plot_nodes(res, stage / "nodes.png")
            node_arrays = {} if nd is None else {"node_nees": nd["nees"], "node_t": nd["t"],
                                                 "node_nees_mean_per_index": nd["per_index"],
                                                 "node_nees_lo": nd["lo"], "node_nees_hi": nd["hi"]}
            np.savez_compressed(stage / "nees.npz", t=res["t"], **node_arrays,
                                **{b.replace(" ", "_"): v for b, v in res["nees"].items()},
                                **{"cal_" + k.split(" (")[0].replace(" ", "_"): v for k, v in res["calibration"].items()})
            summary = {k: res[k] for k in ("n_runs", "mean", "bounds", "inside", "dof", "scenario", "vo", "duration_s",
                                            "camera_profile")}
            summary["calibration_last_10s"] = final_calibration(res)
            if nd is not None:
                summary["backend_nodes"] = {k: nd[k] for k in ("dof", "n_runs", "mean", "mean_per_dof", "last",
                                                               "bounds", "inside", "nodes")}
            (stage / "consistency.json").write_text(json.dumps(summary, indent=2))
    except (ConfigError, OutputError, ValueError, OSError) as e:
        return error(e)
    print(f"{args.scenario}, {args.vo} VO, {res['n_runs']} runs of {args.duration:.0f} s"
          + (f", {cam} camera" if cam else ""))
    print(f"{'block':>20} {'dof':>4} {'mean NEES':>10} {'95% interval':>16} {'time inside':>12}")
    for b in res["nees"]:
        lo, hi = res["bounds"][b]
        print(f"{b:>20} {res['dof'][b]:4d} {res['mean'][b]:10.2f} {f'[{lo:.2f}, {hi:.2f}]':>16} "
              f"{100 * res['inside'][b]:11.0f}%")
    if nd is not None and nd["nodes"][1]:
        lo, hi = nd["bounds"]
        print(f"{'backend nodes':>20} {nd['dof']:4d} {nd['mean']:10.2f} {f'[{lo:.2f}, {hi:.2f}]':>16} "
              f"{100 * nd['inside']:11.0f}%")
        print(f"{'backend last node':>20} {nd['dof']:4d} {nd['last']:10.2f} {f'[{lo:.2f}, {hi:.2f}]':>16} "
              f"{'':>12}")
        print(f"back end's node NEES per dof (x, y, z, yaw in W, node 0 the gauge; {nd['nodes'][0]}-{nd['nodes'][1]} "
              f"nodes per run): mean {nd['mean_per_dof']:.2f}, last node {nd['last'] / nd['dof']:.2f} "
              f"(95% interval per dof [{lo / nd['dof']:.2f}, {hi / nd['dof']:.2f}]; issue 11 asks at most 1.5)")
    for name, v in summary["calibration_last_10s"].items():
        print(f"{name} over the last 10 s: median over runs {v['median']:.3f}, worst run {v['max']:.3f}")
    print(f"plot: {out / 'nees.png'}" + (f", {out / 'calibration.png'}" if cal_png else "")
          + (f", {out / 'nodes.png'}" if nodes_png else ""))
    return 0
