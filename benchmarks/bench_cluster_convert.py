"""Parallel conversion into a dataset of shards: throughput vs workers and the driver's cost per frame.

Generates ROS 1 bags (N frames x 3 JPEG cameras, as bench_convert.py) and converts them serially
into one store (the baseline, same run), then into a dataset with ``--executor ray`` on a local Ray
cluster (``ray.init(num_cpus=max workers)``) and with ``--executor process``, for each worker
count. JSON lines, one per run: wall time, frames/s, speed-up over serial, the driver's CPU seconds
(its own process: Ray's client threads included) and the workers' CPU seconds (summed over shard
tasks) per frame, their ratio, the driver's CPU per shard, and bytes written per frame. A last line
holds the inputs of the cluster model in docs/convert.md.

    python benchmarks/bench_cluster_convert.py [--frames 200 --recordings 4 --workers 1,2]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from bench_convert import write_bag  # noqa: E402


def du(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def run(plan, out: Path, options, **kw) -> dict:  # type: ignore[no-untyped-def]
    from raydata.convert import convert

    wall0, cpu0 = time.perf_counter(), time.process_time()
    summary = convert(plan, str(out), options, **kw)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    frames = sum(r.frames for r in summary.results)
    assert not summary.failed, summary.failed
    return {"frames": frames, "wall_s": round(wall, 3), "fps": round(frames / wall, 1), "driver_cpu_s": round(cpu, 4),
            "worker_cpu_s": round(summary.worker_cpu_s, 3), "shards": summary.shards,
            "bytes_per_frame": du(out) // max(frames, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200, help="frames per recording")
    ap.add_argument("--recordings", type=int, default=4)
    ap.add_argument("--hw", default="480x640", help="source image size HxW")
    ap.add_argument("--size", default="256x256", help="stored image size HxW")
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    ap.add_argument("--executors", default="ray,process")
    args = ap.parse_args()
    from converters import ConvertOptions
    from raydata.cli.common import parse_size
    from raydata.convert import plan_sources

    hw = tuple(int(x) for x in args.hw.split("x"))
    workers = [int(w) for w in args.workers.split(",")]
    tmp = Path(tempfile.mkdtemp(prefix="bench_cluster_"))
    try:
        bags = [tmp / f"rec{i}.bag" for i in range(args.recordings)]
        for bag in bags:
            write_bag(bag, args.frames, hw)  # type: ignore[arg-type]
        options = ConvertOptions(size=parse_size(args.size))
        plan = plan_sources(bags, options)
        base = run(plan, tmp / "serial.zarr", options)
        print(json.dumps({"run": "serial", "workers": 1, **base}), flush=True)
        ray_runs = []
        for executor in args.executors.split(","):
            if executor == "ray":
                import ray

                ray.init(num_cpus=max(workers), include_dashboard=False, log_to_driver=False)
            for w in workers:
                out = tmp / f"{executor}{w}"
                r = run(plan, out, options, workers=w, executor=executor, shard_episodes=1)
                shutil.rmtree(out)
                r.update(speedup=round(r["fps"] / base["fps"], 2),
                         driver_cpu_per_frame_us=round(1e6 * r["driver_cpu_s"] / r["frames"], 1),
                         worker_cpu_per_frame_ms=round(1e3 * r["worker_cpu_s"] / r["frames"], 2),
                         driver_over_worker=round(r["driver_cpu_s"] / max(r["worker_cpu_s"], 1e-9), 4),
                         driver_cpu_per_shard_ms=round(1e3 * r["driver_cpu_s"] / max(r["shards"] or 1, 1), 1))
                print(json.dumps({"run": executor, "workers": w, **r}), flush=True)
                if executor == "ray":
                    ray_runs.append(r)
            if executor == "ray":
                ray.shutdown()
        if ray_runs:
            # The cluster model's inputs: per-frame worker CPU, driver CPU per shard, bytes per frame.
            print(json.dumps({"model_inputs": True,
                              "worker_cpu_per_frame_ms": min(r["worker_cpu_per_frame_ms"] for r in ray_runs),
                              "driver_cpu_per_shard_ms": max(r["driver_cpu_per_shard_ms"] for r in ray_runs),
                              "bytes_per_frame": ray_runs[0]["bytes_per_frame"],
                              "frames_per_shard": args.frames}), flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
