"""Train the ORB vocabulary that relnav ships (backend/data/orb_vocab.npz).

    python -m tools.train_vocabulary [--out backend/data/orb_vocab.npz] [--images 60] [--k 256]

Training images are rendered by the simulator (tools/sim) at random free poses in the ``lab``
layout and in ``room`` worlds with texture seeds 101.. (not the seed-0 room the tests fly in), so
the place-recognition test does not see its own training data.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np


def random_free_poses(layout, n: int, rng) -> list[np.ndarray]:
    """Camera poses T_WC at free positions, looking roughly horizontally in random directions."""
    from shared.config import CameraConfig
    from shared.geometry import pose_from_quat, rot_from_euler_zyx, se3

    cam = CameraConfig()
    T_BC = pose_from_quat(cam.p_BC, cam.q_BC_xyzw)
    out = []
    while len(out) < n:
        p = np.array([rng.uniform(*layout.x_range), rng.uniform(*layout.y_range), -rng.uniform(0.8, 2.0)])
        if not layout.is_free(p, margin=0.6):
            continue
        R = rot_from_euler_zyx(rng.normal(0, 0.05), rng.normal(0, 0.05), rng.uniform(-np.pi, np.pi))
        out.append(se3(R, p) @ T_BC)
    return out


def camera_small():
    from shared.config import CameraConfig

    return CameraConfig(width=320, height=240, fx=262.5, fy=262.5, cx=159.5, cy=119.5)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).parents[1] / "backend" / "data" / "orb_vocab.npz")
    ap.add_argument("--images", type=int, default=60)
    ap.add_argument("--k", type=int, default=256)
    args = ap.parse_args(argv)
    from backend.place_recognition import orb, train_vocabulary
    from tools.sim.layouts import get_layout
    from tools.sim.render import Renderer
    from tools.sim.world import build_world

    rng = np.random.default_rng(0)
    cam = camera_small()
    descs = []
    for k, (name, seed) in enumerate([("lab", 101), ("room", 102), ("lab", 103)]):
        world = build_world(name, seed=seed)
        r = Renderer(world, cam)
        for T in random_free_poses(get_layout(name), args.images // 3, rng):
            rgb, _ = r.render(T)
            _, d = orb(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
            if len(d):
                descs.append(d)
        print(f"{name} seed {seed}: {len(descs)} images so far", flush=True)
    vocab = train_vocabulary(descs, k=args.k)
    vocab.save(args.out)
    print(f"wrote {args.out}: {args.k} words from {sum(len(d) for d in descs)} descriptors of {len(descs)} images")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
