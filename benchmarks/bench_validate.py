"""`raydata validate`: full and --quick against the same-run baseline of reading every array with zarr.

Prints one JSON line per method (seconds, frames/s, MB/s of decoded data), all on one store written
in this process:

    python benchmarks/bench_validate.py [--frames 4000] [--size 128] [--cameras 2] [--episodes 20]

``zarr_read_all`` (decode every committed frame of every array, nothing checked) is the floor a full
validation cannot beat; ``validate_full`` adds the key listing, shard indexes, per-chunk fallbacks,
finiteness, the content checks and the ray recomputation; ``validate_no_rays`` leaves out the last.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import zarr
from scipy.spatial.transform import Rotation

from raydata.geometry import intrinsics_from_fovy, make_transform
from raydata.store import CameraFrames, CameraInfo, Episode, Frames, StoreWriter, validate_store
from raydata.store.group import walk_arrays


def write_store(url: str, frames: int, size: int, cameras: int, episodes: int) -> int:
    rng = np.random.default_rng(0)
    per = frames // episodes
    with StoreWriter(url, fps=20) as writer:
        for e in range(episodes):
            cams, infos = {}, {}
            for c in range(cameras):
                poses = make_transform(Rotation.random(per, random_state=e * cameras + c).as_matrix(),
                                       rng.normal(size=(per, 3)))
                # Smooth images compress like camera frames, unlike noise.
                base = np.linspace(0, 255, size * size * 3).reshape(size, size, 3)
                rgb = ((base[None] + rng.integers(0, 8, (per, 1, 1, 1))) % 256).astype(np.uint8)
                K = intrinsics_from_fovy(60, size, size)
                cams[f"cam{c}"] = CameraFrames(rgb=rgb, intrinsics=K, cam_from_world=poses)
                infos[f"cam{c}"] = CameraInfo(size, size, patch_size=16)
            writer.append_episode(Episode(f"ep{e}", Frames(
                timestamp=np.arange(per, dtype=np.int64) * 50_000_000,
                action=rng.normal(size=(per, 7)).astype(np.float32),
                state={"qpos": rng.normal(size=(per, 9)).astype(np.float32)}, cameras=cams), infos))
    return per * episodes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=4000)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--cameras", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=20)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        url = str(Path(tmp) / "bench.zarr")
        n = write_store(url, args.frames, args.size, args.cameras, args.episodes)
        root = zarr.open_group(url, mode="r")
        decoded = sum(a.nbytes for a in walk_arrays(root))
        common = {"frames": n, "size": args.size, "cameras": args.cameras, "decoded_mb": round(decoded / 1e6, 1)}

        def timed(method: str, run) -> None:  # type: ignore[no-untyped-def]
            t0 = time.perf_counter()
            out = run()
            s = time.perf_counter() - t0
            print(json.dumps({"bench": "validate", "method": method, "seconds": round(s, 3),
                              "frames_per_s": round(n / s, 1), "mb_per_s": round(decoded / 1e6 / s, 1),
                              **common, **({"problems": len(out)} if isinstance(out, list) else {})}))

        for a in walk_arrays(root):  # warm the page cache, so no method pays for the first read
            a[:]
        timed("zarr_read_all", lambda: [a[:] for a in walk_arrays(root)] and None)
        timed("validate_full", lambda: validate_store(url))
        timed("validate_no_rays", lambda: validate_store(url, check_rays=False))
        timed("validate_quick", lambda: validate_store(url, quick=True))


if __name__ == "__main__":
    main()
