"""Consistency Monte Carlo of the relative MEKF: ``relnav consistency --seeds 50 --out DIR``.

For each seed: ``relnav simulate`` (``--scenario``, default ``manual``; ``manual-hard`` has the
realism of a real camera: time offset, extrinsic error, exposure changes) and ``relnav run`` over it
with that seed, the filter started from the truth perturbed by a draw from its initial covariance.

- ``--vo synthetic`` (default): VO results drawn from the truth with exactly their reported
  covariance (images of 32 x 24, not looked at); with ``[realism]`` they are drawn at the images'
  true exposure times (stamp minus the time offset) through the TRUE camera mounting, while the
  filter has the stamps and ``vehicle.toml``'s mounting: the realism's calibration errors, not its
  exposure changes (the synthetic VO does not look at pixels).
- ``--vo real``: the keyframe VO on rendered images (``--width``/``--height``, default 320 x 240).

NEES of each block (relative position, attitude, velocity, gyro bias, accel bias (3 with the z
bias state), the time offset and the camera extrinsics when they are states (``--calibration``
turns both on), and the chained global position) at every filter output. Averaged over the N runs
at each time, a consistent filter stays inside the two-sided 95% chi-square interval
``[chi2(0.025, N d) / N, chi2(0.975, N d) / N]``. Writes ``nees.png`` (curves with bounds),
``calibration.png`` (with calibration states: t_d and the extrinsic errors against time, with
their 1-sigma), ``nees.npz`` and ``consistency.json`` into DIR.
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
             size: tuple[int, int] | None = None) -> tuple[np.ndarray, dict, dict, dict]:
    """One flight: ``(t (T,), nees {block: (T,)}, dof {block: d}, calibration {name: (T,)})``."""
    from tools.evaluate import dof_of, errors, nees_series
    from tools.replay import run_recording
    from tools.sim.simulate import simulate

    d = workdir / f"seed{seed:03d}"
    if d.exists():
        shutil.rmtree(d)
    w, h = size or ((32, 24) if vo == "synthetic" else (320, 240))
    simulate(scenario, d, duration_s=duration_s, seed=seed, width=w, height=h, progress=False)
    try:
        out, truth, _ = run_recording(d, cfg, seed=seed, vo=vo, progress=False, init="truth-sampled")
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
    return out.t - out.t[0], nees, dof, cal


def monte_carlo(seeds, duration_s: float, cfg=None, workdir: str | Path | None = None, progress: bool = True,
                scenario: str = "manual", vo: str = "synthetic", size: tuple[int, int] | None = None) -> dict:
    """Run the seeds; returns ``{"t": (T,), "nees": {block: (N, T)}, "bounds": {block: (lo, hi)},
    "mean": {block: time average of the N-run mean}, "inside": {block: fraction of times inside},
    "dof": {block: d}, "calibration": {name: (N, T)}}`` (blocks that are not states are left out)."""
    from tools.evaluate import chi2_bounds
    from tools.replay import RunConfig

    cfg = cfg or RunConfig()
    seeds = list(seeds)
    tmp = tempfile.mkdtemp(prefix="relnav-mc-") if workdir is None else str(workdir)
    Path(tmp).mkdir(parents=True, exist_ok=True)
    series: dict[str, list] = {}
    calib: dict[str, list] = {}
    dof = None
    t_ref = None
    it = seeds
    if progress:
        from tqdm import tqdm

        it = tqdm(seeds, desc="consistency", unit="run")
    try:
        for s in it:
            t, nees, dof, cal = run_seed(s, duration_s, cfg, Path(tmp), scenario, vo, size)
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
           "duration_s": float(duration_s)}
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
    parser.add_argument("--width", type=int, metavar="W", help="image width (default 32 synthetic, 320 real)")
    parser.add_argument("--height", type=int, metavar="H", help="image height (default 24 synthetic, 240 real)")
    parser.add_argument("--calibration", action="store_true",
                        help="estimate the camera extrinsics and the time offset ([filter] use_extrinsics, "
                             "estimate_time_offset)")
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
        res = monte_carlo(range(1, args.seeds + 1), args.duration, cfg, progress=not args.quiet,
                          scenario=args.scenario, vo=args.vo, size=size)
        with staged_out_dir(out, force) as stage:
            plot(res, stage / "nees.png")
            cal_png = plot_calibration(res, stage / "calibration.png")
            np.savez_compressed(stage / "nees.npz", t=res["t"],
                                **{b.replace(" ", "_"): v for b, v in res["nees"].items()},
                                **{"cal_" + k.split(" (")[0].replace(" ", "_"): v for k, v in res["calibration"].items()})
            summary = {k: res[k] for k in ("n_runs", "mean", "bounds", "inside", "dof", "scenario", "vo", "duration_s")}
            summary["calibration_last_10s"] = final_calibration(res)
            (stage / "consistency.json").write_text(json.dumps(summary, indent=2))
    except (ConfigError, OutputError, ValueError, OSError) as e:
        return error(e)
    print(f"{args.scenario}, {args.vo} VO, {res['n_runs']} runs of {args.duration:.0f} s")
    print(f"{'block':>20} {'dof':>4} {'mean NEES':>10} {'95% interval':>16} {'time inside':>12}")
    for b in res["nees"]:
        lo, hi = res["bounds"][b]
        print(f"{b:>20} {res['dof'][b]:4d} {res['mean'][b]:10.2f} {f'[{lo:.2f}, {hi:.2f}]':>16} "
              f"{100 * res['inside'][b]:11.0f}%")
    for name, v in summary["calibration_last_10s"].items():
        print(f"{name} over the last 10 s: median over runs {v['median']:.3f}, worst run {v['max']:.3f}")
    print(f"plot: {out / 'nees.png'}" + (f", {out / 'calibration.png'}" if cal_png else ""))
    return 0
