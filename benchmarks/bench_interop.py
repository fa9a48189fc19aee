"""Export speed and size: LeRobot v3 (libsvtav1 / h264) and diffusion_policy, against reading the
store's frames alone (the same-run baseline every export pays).

    python benchmarks/bench_interop.py [--store ds.zarr] [--episodes 4] [--frames 100] [--size 128]

Without ``--store`` a smooth synthetic scene (two calibrated cameras) is written first. Prints one
JSON line per method: frames/s (frames of all cameras), output MB, and for the LeRobot exports the
PSNR of the decoded video against the stored frames.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from raydata.geometry import intrinsics_from_fovy, invert_transform, make_transform
from raydata.store import CameraFrames, CameraInfo, Episode, Frames, StoreReader, StoreWriter
from raydata.store import format as fmt


def synthetic_store(path: Path, episodes: int, frames: int, size: int) -> None:
    v, u = np.mgrid[0:size, 0:size]
    K = intrinsics_from_fovy(60, size, size)
    pose = invert_transform(make_transform(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 1.0]))
    with StoreWriter(str(path), fps=20, world_frame="base") as w:
        for e in range(episodes):
            t = np.arange(frames)[:, None, None]
            base = 100 + 60 * np.sin((u[None] + 2 * t) / 17.0) + 40 * np.cos((v[None] - t) / 11.0)
            rgb = np.clip(np.stack([base, base[:, ::-1], 0.5 * base + 60], -1), 0, 255).astype(np.uint8)
            cams = {c: CameraFrames(rgb if c == "front" else rgb[:, ::-1].copy(), K, pose) for c in ("front", "side")}
            w.append_episode(Episode(f"synthetic-{e}", Frames(
                timestamp=(50_000_000 * np.arange(frames)).astype(np.int64),
                action=np.zeros((frames, 7), np.float32), state={"eef_pos": np.zeros((frames, 3), np.float32)},
                cameras=cams), {c: CameraInfo(size, size) for c in cams}, task="bench"))


def mb(path: Path) -> float:
    files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]
    return round(sum(p.stat().st_size for p in files) / 1e6, 3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--size", type=int, default=128)
    args = ap.parse_args()
    from raydata.interop.lerobot import export_lerobot
    from raydata.interop.replay import export_diffusion_policy
    from raydata.interop.video import decode_range

    tmp = Path(tempfile.mkdtemp(prefix="bench_interop_"))
    try:
        store = Path(args.store) if args.store else tmp / "store.zarr"
        if not args.store:
            synthetic_store(store, args.episodes, args.frames, args.size)
        r = StoreReader(str(store))
        n = r.num_frames * len(r.cameras)
        common = {"bench": "interop", "frames": n, "store_mb": mb(store)}
        t0 = time.perf_counter()
        for cam in r.cameras:
            for a in range(0, r.num_frames, 64):
                r.read(fmt.camera_array(cam, "rgb"), a, min(a + 64, r.num_frames))
        s = time.perf_counter() - t0
        print(json.dumps({**common, "method": "read_store_frames (baseline)", "seconds": round(s, 3),
                          "frames_per_s": round(n / s, 1)}))
        for vcodec in ("libsvtav1", "h264"):
            out = tmp / f"lerobot_{vcodec}"
            t0 = time.perf_counter()
            export_lerobot(store, out, vcodec=vcodec)
            s = time.perf_counter() - t0
            cam = next(iter(r.cameras))
            video = next((out / "videos" / f"observation.images.{cam}").rglob("*.mp4"))
            decoded = np.stack([f for _, f in decode_range(video, 0.0, 1e9)])[: r.num_frames]
            stored = r.read(fmt.camera_array(cam, "rgb"), 0, r.num_frames)
            psnr = 10 * np.log10(255**2 / np.mean((decoded.astype(float) - stored) ** 2))
            print(json.dumps({**common, "method": f"lerobot-v3 {vcodec} crf 30", "seconds": round(s, 3),
                              "frames_per_s": round(n / s, 1), "out_mb": mb(out), "psnr_db": round(float(psnr), 2)}))
        out = tmp / "replay.zarr"
        t0 = time.perf_counter()
        export_diffusion_policy(store, out)
        s = time.perf_counter() - t0
        print(json.dumps({**common, "method": "diffusion-policy zarr v2", "seconds": round(s, 3),
                          "frames_per_s": round(n / s, 1), "out_mb": mb(out)}))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
