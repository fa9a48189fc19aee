"""Patch-pooled Plücker rays: raydata.geometry.patch_rays vs the naive full-map-then-pool path.

Prints one JSON line per method and one with the speed-up, all from the same process:

    python benchmarks/bench_rays.py [--poses 10000] [--cameras 3] [--size 256] [--patch 16] [--naive-poses 200]

The naive path (per-pixel rays for every frame, then average pooling) is timed on a subset of poses
because it is slow; frames/s are comparable, and both outputs are checked to agree to 1e-6.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from scipy.spatial.transform import Rotation

from raydata.geometry import intrinsics_from_fovy, make_transform, patch_rays, plucker_rays


def naive_patch_rays(K: np.ndarray, poses: np.ndarray, size: int, patch: int) -> np.ndarray:
    full = plucker_rays(K, poses, size, size)
    g = size // patch
    return full.reshape(len(poses), g, patch, g, patch, 6).mean(axis=(2, 4)).astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=10_000)
    ap.add_argument("--cameras", type=int, default=3)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--patch", type=int, default=16)
    ap.add_argument("--naive-poses", type=int, default=200)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    cams = [intrinsics_from_fovy(fovy, args.size, args.size) for fovy in np.linspace(40, 80, args.cameras)]
    poses = [make_transform(Rotation.random(args.poses, random_state=i).as_matrix(), rng.normal(size=(args.poses, 3)))
             for i in range(args.cameras)]
    frames = args.poses * args.cameras

    patch_rays(cams[0], poses[0][:2], args.size, args.size, args.patch)  # warm the per-K cache like a real run
    t0 = time.perf_counter()
    fast = [patch_rays(K, T, args.size, args.size, args.patch) for K, T in zip(cams, poses, strict=True)]
    fast_s = time.perf_counter() - t0

    n = min(args.naive_poses, args.poses)
    t0 = time.perf_counter()
    naive = [naive_patch_rays(K, T[:n], args.size, args.patch) for K, T in zip(cams, poses, strict=True)]
    naive_s = time.perf_counter() - t0
    max_diff = max(float(np.abs(f[:n] - s).max()) for f, s in zip(fast, naive, strict=True))

    common = {"size": args.size, "patch": args.patch, "cameras": args.cameras}
    fast_fps = frames / fast_s
    naive_fps = n * args.cameras / naive_s
    print(json.dumps({"bench": "rays", "method": "patch_rays", "frames": frames, "seconds": round(fast_s, 4),
                      "frames_per_s": round(fast_fps, 1), **common}))
    print(json.dumps({"bench": "rays", "method": "naive_full_then_pool", "frames": n * args.cameras,
                      "seconds": round(naive_s, 4), "frames_per_s": round(naive_fps, 1), **common}))
    print(json.dumps({"bench": "rays", "speedup": round(fast_fps / naive_fps, 1), "max_abs_diff": max_diff,
                      "identical_to_1e-6": max_diff <= 1e-6, **common}))


if __name__ == "__main__":
    main()
