"""Convert throughput: `raydata convert` vs the decode-only limit vs a naive rosbags+zarr loop.

Generates ROS 1 bags of N frames x 3 JPEG cameras (640x480 by default) and prints JSON lines:
frames/s of each (best of --repeat), the ratios, CPU seconds, and scaling with --workers across
recordings. ``convert`` decodes on 2 threads (``decode_threads``); the decode-only limit is one
thread, so on a loaded 2-core machine the CPU ratio is the steadier measure of overhead. The issue's full size
is ``--frames 2000 --recordings 4``; the default is small enough for a couple of minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import zarr


def write_bag(path: Path, frames: int, hw: tuple[int, int], cams: int = 3) -> list[bytes]:
    """A ROS 1 bag with ``cams`` CompressedImage topics at 30 Hz; returns the JPEG payloads."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 255, (hw[0], hw[1], 3), dtype=np.uint8), (0, 0), 3)
    payloads = []
    with Writer(path) as w:
        conns = [w.add_connection(f"/cam{c}/image_raw/compressed", "sensor_msgs/msg/CompressedImage",
                                  typestore=ts) for c in range(cams)]
        for i in range(frames):
            t = 1_700_000_000_000_000_000 + int(i * 1e9 / 30)
            for c, conn in enumerate(conns):
                jpg = cv2.imencode(".jpg", np.roll(base, i + 7 * c, axis=1),
                                   [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
                payloads.append(jpg)
                msg = T["sensor_msgs/msg/CompressedImage"](
                    header=T["std_msgs/msg/Header"](
                        seq=i, stamp=T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9),
                        frame_id=f"cam{c}"),
                    format="jpeg", data=np.frombuffer(jpg, np.uint8))
                w.write(conn, t + c * 1000, ts.serialize_ros1(msg, "sensor_msgs/msg/CompressedImage"))
    return payloads


def decode_only(payloads: list[bytes], size: tuple[int, int]) -> float:
    from raydata.imageops import crop_resize

    t = time.perf_counter()
    for p in payloads:
        # Colour conversion after the resize, as convert does: the cheapest correct order.
        cv2.cvtColor(crop_resize(cv2.imdecode(np.frombuffer(p, np.uint8), cv2.IMREAD_COLOR), size), cv2.COLOR_BGR2RGB)
    return time.perf_counter() - t


def naive(bag: Path, out: Path, size: tuple[int, int]) -> float:
    """What one writes without raydata: AnyReader loop, cv2, zarr append per frame."""
    from rosbags.highlevel import AnyReader

    t = time.perf_counter()
    root = zarr.open_group(str(out), mode="w")
    arrays: dict[str, zarr.Array] = {}
    with AnyReader([bag]) as r:
        for conn, _, raw in r.messages():
            msg = r.deserialize(raw, conn.msgtype)
            img = cv2.resize(cv2.imdecode(msg.data, cv2.IMREAD_COLOR), size[::-1], interpolation=cv2.INTER_AREA)
            a = arrays.get(conn.topic)
            if a is None:
                a = arrays[conn.topic] = root.create_array(conn.topic.strip("/").replace("/", "_"), shape=(0, *size, 3),
                                                           chunks=(1, *size, 3), dtype="uint8")
            a.append(img[None])
    return time.perf_counter() - t


def raydata_convert(bags: list[Path], out: Path, size: tuple[int, int], workers: int) -> float:
    from converters import ConvertOptions
    from raydata.convert import convert

    t = time.perf_counter()
    summary = convert(bags, str(out), ConvertOptions(size=size), workers=workers)
    if summary.failed:
        raise SystemExit(summary.failed[0].error)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=300, help="frames per recording (issue: 2000)")
    ap.add_argument("--recordings", type=int, default=2, help="recordings for the --workers scaling run")
    ap.add_argument("--src", default="480x640", help="source image HxW")
    ap.add_argument("--size", default="256x256", help="stored HxW")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeat", type=int, default=2, help="best of N runs (the machine may be shared)")
    a = ap.parse_args()
    src = tuple(int(x) for x in a.src.split("x"))
    size = tuple(int(x) for x in a.size.split("x"))
    tmp = Path(tempfile.mkdtemp(prefix="bench_convert_"))
    try:
        bags = [tmp / f"rec{i}.bag" for i in range(a.recordings)]
        payloads = write_bag(bags[0], a.frames, src)  # type: ignore[arg-type]
        for b in bags[1:]:
            shutil.copy(bags[0], b)
        n = a.frames
        # Best of --repeat, interleaved, because the machine is shared; CPU seconds (all threads of
        # this process) alongside wall time show the overhead independently of contention.
        best: dict[str, tuple[float, float]] = {}
        for rep in range(a.repeat):
            for name, run in (("decode_only", lambda: decode_only(payloads, size)),  # type: ignore[arg-type]
                              ("naive", lambda: naive(bags[0], tmp / "naive.zarr", size)),  # type: ignore[arg-type]
                              ("convert",
                               lambda rep=rep: raydata_convert(bags[:1], tmp / f"one{rep}.zarr", size, 1))):  # type: ignore[arg-type]
                cpu = time.process_time()
                wall = run()
                cpu = time.process_time() - cpu
                best[name] = min(best.get(name, (wall, cpu)), (wall, cpu))
            shutil.rmtree(tmp / f"one{rep}.zarr", ignore_errors=True)
        (t_dec, c_dec), (t_naive, _), (t_conv, c_conv) = best["decode_only"], best["naive"], best["convert"]
        print(json.dumps({"bench": "convert_1_worker", "frames": n, "cameras": 3, "src": a.src, "size": a.size,
                          "repeat": a.repeat, "convert_fps": n / t_conv, "decode_only_fps": n / t_dec,
                          "naive_fps": n / t_naive,
                          "ratio_vs_decode_only": t_dec / t_conv, "ratio_vs_naive": t_naive / t_conv,
                          "cpu_s_convert": c_conv, "cpu_s_decode_only": c_dec,
                          "cpu_ratio_vs_decode_only": c_dec / c_conv}))
        base = None
        for w in a.workers:
            shutil.rmtree(tmp / "multi.zarr", ignore_errors=True)
            t = raydata_convert(bags, tmp / "multi.zarr", size, w)  # type: ignore[arg-type]
            fps = n * len(bags) / t
            base = base or fps
            print(json.dumps({"bench": "convert_workers", "workers": w, "recordings": len(bags), "frames_per_s": fps,
                              "speedup_vs_1": fps / base}))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
