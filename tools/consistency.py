"""Consistency Monte Carlo of the relative MEKF: ``relnav consistency --seeds 50 --out DIR``.

For each seed: ``relnav simulate`` (scenario ``manual``, short flight, small images since the
synthetic VO does not look at them) and ``relnav run --vo synthetic`` with that seed, the filter
started from the truth perturbed by a draw from its initial covariance; the NEES of
each block (relative position, attitude, velocity, gyro bias, accel bias, and the chained global
position) at every filter output. Averaged over the N runs at each time, a consistent filter stays
inside the two-sided 95% chi-square interval ``[chi2(0.025, N d) / N, chi2(0.975, N d) / N]``.
Writes ``nees.png`` (curves with bounds), ``nees.npz`` and ``consistency.json`` into DIR.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

BLOCKS = ["position", "attitude", "velocity", "gyro bias", "accel bias", "global position"]


def run_seed(seed: int, duration_s: float, cfg, workdir: Path, scenario: str = "manual") -> tuple[np.ndarray, dict]:
    from tools.replay import run_recording
    from tools.evaluate import errors, nees_series
    from tools.sim.simulate import simulate

    d = workdir / f"seed{seed:03d}"
    if d.exists():
        shutil.rmtree(d)
    simulate(scenario, d, duration_s=duration_s, seed=seed, width=32, height=24, progress=False)
    out, truth, _ = run_recording(d, cfg, seed=seed, progress=False, init="truth-sampled")
    shutil.rmtree(d)
    nees = nees_series(errors(out, truth), out.P)
    return out.t - out.t[0], nees


def monte_carlo(seeds, duration_s: float, cfg=None, workdir: str | Path | None = None, progress: bool = True) -> dict:
    """Run the seeds; returns ``{"t": (T,), "nees": {block: (N, T)}, "bounds": {block: (lo, hi)},
    "mean": {block: time average of the N-run mean}, "inside": {block: fraction of times inside}}``."""
    from tools.evaluate import DOF, chi2_bounds
    from tools.replay import RunConfig

    cfg = cfg or RunConfig()
    seeds = list(seeds)
    tmp = tempfile.mkdtemp(prefix="relnav-mc-") if workdir is None else str(workdir)
    Path(tmp).mkdir(parents=True, exist_ok=True)
    series = {b: [] for b in BLOCKS}
    t_ref = None
    it = seeds
    if progress:
        from tqdm import tqdm

        it = tqdm(seeds, desc="consistency", unit="run")
    try:
        for s in it:
            t, nees = run_seed(s, duration_s, cfg, Path(tmp))
            if t_ref is None:
                t_ref = t
            n = min(t_ref.size, t.size)
            t_ref = t_ref[:n]
            for b in BLOCKS:
                series[b] = [v[:n] for v in series[b]] + [nees[b][:n]]
    finally:
        if workdir is None:
            shutil.rmtree(tmp, ignore_errors=True)
    N = len(seeds)
    res = {"t": t_ref, "nees": {b: np.asarray(v) for b, v in series.items()}, "bounds": {}, "mean": {},
           "inside": {}, "n_runs": N, "dof": DOF}
    for b in BLOCKS:
        lo, hi = chi2_bounds(DOF[b], N)
        avg = res["nees"][b].mean(axis=0)
        res["bounds"][b] = (float(lo), float(hi))
        res["mean"][b] = float(avg.mean())
        res["inside"][b] = float(np.mean((avg >= lo) & (avg <= hi)))
    return res


def plot(res: dict, path: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(BLOCKS), 1, figsize=(9, 2.0 * len(BLOCKS)), sharex=True)
    for ax, b in zip(axes, BLOCKS):
        avg = res["nees"][b].mean(axis=0)
        lo, hi = res["bounds"][b]
        ax.plot(res["t"], avg, lw=0.8, label=f"mean NEES over {res['n_runs']} runs")
        ax.axhline(res["dof"][b], color="k", lw=0.6, ls=":")
        ax.axhspan(lo, hi, color="g", alpha=0.15, label="95% chi-square interval")
        ax.set_ylabel(b)
        ax.set_ylim(0, max(3 * res["dof"][b], float(np.percentile(avg, 99)) * 1.1))
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("relative MEKF consistency (relnav simulate manual, --vo synthetic)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory (new or empty)")
    parser.add_argument("--force", action="store_true", help="replace a non-empty --out (as a whole, at the end)")
    parser.add_argument("--seeds", type=int, default=50, metavar="N", help="number of runs (seeds 1..N)")
    parser.add_argument("--duration", type=float, default=10.0, metavar="S", help="flight length per run")
    parser.add_argument("--config", metavar="FILE", help="run TOML ([filter], [synthetic_vo], ...; see relnav run)")
    parser.add_argument("--quiet", action="store_true")


def main(args: argparse.Namespace) -> int:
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
    try:
        check_out_dir(out, force)
        cfg = load(args.config, RunConfig) if args.config else RunConfig()
        res = monte_carlo(range(1, args.seeds + 1), args.duration, cfg, progress=not args.quiet)
        with staged_out_dir(out, force) as stage:
            plot(res, stage / "nees.png")
            np.savez_compressed(stage / "nees.npz", t=res["t"],
                                **{b.replace(" ", "_"): v for b, v in res["nees"].items()})
            summary = {k: res[k] for k in ("n_runs", "mean", "bounds", "inside", "dof")}
            (stage / "consistency.json").write_text(json.dumps(summary, indent=2))
    except (ConfigError, OutputError, ValueError, OSError) as e:
        return error(e)
    print(f"{'block':>16} {'mean NEES':>10} {'95% interval':>16} {'time inside':>12}")
    for b in BLOCKS:
        lo, hi = res["bounds"][b]
        print(f"{b:>16} {res['mean'][b]:10.2f} {f'[{lo:.2f}, {hi:.2f}]':>16} {100 * res['inside'][b]:11.0f}%")
    print(f"plot: {out / 'nees.png'}")
    return 0
