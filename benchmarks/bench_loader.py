"""DataLoader throughput: streaming frames (JPEG or AVIF) from the store vs the decoded cache vs the decode limit.

Prints JSON lines: samples/s (and per worker) of
- ``stream_jpeg``: StoreDataset streaming frames from a JPEG store (``raydata train --cache off``):
  one index read per shard and one ranged read per frame, decoded in the worker into the batch;
- ``stream_jpeg_no_rays``: the same without the rays (what the ``rgb`` encoder reads; compare this
  one with the decode limit, which decodes only the JPEG frames);
- ``cached``: StoreDataset over the decoded memmap cache (``--cache auto`` on a small store);
- ``decode_limit`` (the baseline, measured in the same run): the same stored image bytes, already in
  RAM, decoded by the store's own codec (simplejpeg, or imagecodecs' libavif) on one core, divided by
  the cameras per sample;
- ``zarr_per_sample`` (``--naive``): one zarr ``a[i]`` per camera array per sample (context);
- with workers, ``stream_jpeg_no_ring``: the streaming loader with a fresh shared-memory block per
  batch instead of ``raydata train``'s reused ring blocks (``raydata.train.data.BatchRing``);
  worker lines also give ``main_cpu_ms_per_batch`` (receiving batches, copying them out of the
  ring) and ``ratio_per_cpu_s_all_processes_vs_in_process`` (workers' and main CPU together),
for 3 cameras, action chunk 10, batch 32, at 128x128 and 256x256, with 0 and 2 workers. Streaming
and cached samples include the rays (Blosc float32), as training the RayViT encoder reads them.

    python benchmarks/bench_loader.py [--frames 640] [--sizes 128 256] [--codec jpeg|avif] [--batches 60] [--store URL]
                                      [--lerobot-python PY [--lerobot-source URL]]

``--lerobot-python PY`` (a Python with ``lerobot`` installed, e.g. its own virtual environment) also
measures LeRobotDataset on the same frames in the same run: the store (or ``--lerobot-source``, e.g.
the raw store the measured one was re-encoded from) is exported with ``raydata export --format
lerobot-v3`` (LeRobot's AV1 defaults), and ``benchmarks/lerobot_loader.py`` reads it in that Python
with the same cameras, action chunk, batch and worker counts (``lerobot_pyav`` lines, with the
``stream_*`` line's ratio to them).

The ``stream_*`` lines are named by the store's codec (``stream_jpeg``, ``stream_avif``).

Without ``--store`` a synthetic JPEG store is generated per size (simple images decode faster than
camera frames; ``--store`` measures a given store, e.g. a ``raydata sim collect`` one, at its size).
The machine's cores may be shared: compare each line with its ``decode_limit`` of the same run.
Each worker count is measured in ``--repeats`` rounds (default 3), each with its own decode limit
measured just before it; a line reports the median round, and the per-round ratios.
Besides wall-clock samples/s, each line has ``samples_per_cpu_s``: samples per CPU second of the
process that produced them (the worker's own ``__getitem__`` CPU time with workers), which other
jobs on the machine disturb much less than wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, get_worker_info

from raydata.store import StoreLayout, StoreReader
from raydata.store import format as fmt
from raydata.store.codecs import FrameBatchReader, ImageCodec
from raydata.train.data import BatchIndexSampler, BatchRing, StoreArrays, StoreDataset, load_arrays, ring_batches
from raydata.train.synthetic import make_store


class ZarrPerSample(Dataset):
    """One zarr read per camera array per sample, default collation: what a naive loader does."""

    def __init__(self, url: str, cameras: list[str], horizon: int) -> None:
        self.url, self.cameras, self.horizon = url, cameras, horizon
        self.reader: StoreReader | None = None

    def __len__(self) -> int:
        return StoreReader(self.url).num_frames

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        if self.reader is None:
            self.reader = StoreReader(self.url)
        r = self.reader
        return {
            "images": np.stack([r.array(fmt.camera_array(c, "rgb"))[i] for c in self.cameras]),
            "rays": np.stack([r.array(fmt.camera_array(c, "rays"))[i] for c in self.cameras]),
            "actions": r.action_window(i, self.horizon),
        }


class CpuTimed(Dataset):
    """A batched dataset whose items also carry, from whichever process ran ``__getitem__`` (the
    main one, or a worker): its id (-1: main), the CPU seconds the call took, and the process's
    whole CPU time so far, which also counts what a worker spends outside the call (its queue's
    feeder thread pickling and sending the previous batch, freeing its shared memory)."""

    def __init__(self, inner: Dataset) -> None:
        self.inner = inner

    def __len__(self) -> int:
        return len(self.inner)

    def __getitem__(self, index: list[int]) -> dict[str, torch.Tensor]:
        c = time.process_time()
        batch = self.inner[index]
        info = get_worker_info()
        # plain floats, not a tensor: a tensor would be one more shared-memory segment to send per batch,
        # a cost of the measurement, not of the loader
        batch["cpu_s"] = (float(info.id if info else -1), time.process_time() - c, time.process_time())
        return batch


def rate(loader: Iterable[Any], batches: int, batch: int, workers: int = 0) -> tuple[float, float, float]:
    """Samples per wall second, and per CPU second of the processes that loaded them: on a machine
    whose cores other jobs share, CPU time is what the loader itself costs. For :class:`CpuTimed`
    datasets, a worker's CPU is its whole process's between its first and last timed batch (so what
    it spends sending batches counts too), over the batches in between; in the main process, the
    ``__getitem__`` calls'. Other datasets are timed from this process. Third: this (main) process's
    CPU milliseconds per batch (with workers: receiving batches, and copying them out of a ring)."""
    it = iter(loader)
    for _ in range(3 * max(1, workers)):  # warm-up: every worker started, page cache
        next(it)
    t, c = time.perf_counter(), time.process_time()
    marks: dict[int, list[float]] = {}
    own_cpu = 0.0
    for _ in range(batches):
        item = next(it)
        if isinstance(item, dict) and "cpu_s" in item:
            worker, call_cpu, total = (float(x) for x in item["cpu_s"])
            marks.setdefault(int(worker), []).append(total)
            own_cpu += call_cpu if worker < 0 else 0.0
    wall, main_ms = time.perf_counter() - t, (time.process_time() - c) / batches * 1e3
    if not marks:
        return batches * batch / wall, batches * batch / max(time.process_time() - c, 1e-9), main_ms
    if -1 in marks:
        return batches * batch / wall, batches * batch / max(own_cpu, 1e-9), main_ms
    counted = sum(len(m) - 1 for m in marks.values())  # the batches made between each worker's marks
    worker_cpu = sum(m[-1] - m[0] for m in marks.values())
    return batches * batch / wall, counted * batch / max(worker_cpu, 1e-9), main_ms


def image_chunks(reader: StoreReader, camera: str, frames: np.ndarray
                 ) -> tuple[list[bytes], ImageCodec, tuple[int, ...]]:
    """The stored image files of ``frames`` (what the loader decodes), read into RAM."""
    array = reader.array(fmt.camera_array(camera, "rgb"))
    fast = FrameBatchReader(array)
    if not isinstance(fast.serializer, ImageCodec):
        raise SystemExit(f"{reader.url}: camera {camera} is not a sharded image-codec array (jpeg, avif, png)")
    strip = 4 if fast.checksummed else 0
    return [d[: len(d) - strip] for d in fast.encoded(frames)], fast.serializer, tuple(array.shape[1:])


def decode_limit(reader: StoreReader, cameras: list[str], n: int, seconds: float = 1.5) -> tuple[float, float]:
    """Samples/s of decoding the cameras' stored image bytes (in RAM) on this core, one frame per camera
    per sample, for ``n`` frames drawn across the store as the loader draws them (frames differ in how
    fast they decode: a store's first episodes are not its average)."""
    frames = np.sort(np.random.default_rng(0).choice(reader.num_frames, min(n, reader.num_frames), replace=False))
    chunks, frame_shape, codec = [], None, None
    for cam in cameras:
        data, codec, frame_shape = image_chunks(reader, cam, frames)
        chunks.extend(data)
    out = np.empty(frame_shape, np.uint8)
    done, t, c = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - t < seconds:
        for data in chunks:
            codec.decode_into(data, out)
        done += len(chunks)
    samples = done / len(cameras)
    return samples / (time.perf_counter() - t), samples / max(time.process_time() - c, 1e-9)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=640, help="frames in each generated store")
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--batches", type=int, default=60)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=3, help="rounds per worker count (median reported)")
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    ap.add_argument("--codec", default="jpeg", help="image codec of the generated stores (jpeg, avif)")
    ap.add_argument("--store", help="measure this store (jpeg or avif cameras) instead of generated ones")
    ap.add_argument("--naive", action="store_true", help="also time a per-sample zarr loop (slow)")
    ap.add_argument("--lerobot-python", help="a Python with lerobot installed: also time LeRobotDataset (pyav)")
    ap.add_argument("--lerobot-source", help="the store to export for LeRobot (default: the measured one)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        runs = [(StoreReader(args.store).cameras[sorted(StoreReader(args.store).cameras)[0]]["height"], args.store)] \
            if args.store else [(size, None) for size in args.sizes]
        for size, url in runs:
            if url is None:
                url = make_store(Path(tmp) / f"s{size}.zarr", episodes=max(1, args.frames // 64), frames=64, size=size,
                                 layout=StoreLayout(rgb_codec=args.codec))
            reader = StoreReader(url)
            cams = sorted(reader.cameras)[:3]
            A = reader.lowdim(fmt.ACTION).shape[1]
            zeros, ones = np.zeros(A, np.float32), np.ones(A, np.float32)
            streamed = load_arrays(reader, cams, 10, True, 512, None, zeros, ones, stream=True)
            streamed_rgb = load_arrays(reader, cams, 10, False, 512, None, zeros, ones, stream=True)
            cached = load_arrays(reader, cams, 10, True, 512, Path(tmp) / "cache", zeros, ones)
            in_process: dict[str, float] = {}  # 0 workers: samples per CPU second / decode limit, this run
            streaming: dict[int, tuple[float, float]] = {}  # workers -> the stream_* line's rates
            for workers in args.workers:
                def timed(arrays: StoreArrays, ring: bool = True, w: int = workers,
                          n: int = reader.num_frames) -> tuple[float, float, float]:
                    """``rate`` of a loader over ``arrays`` as ``raydata train`` reads it: with workers,
                    their batches in reused ring blocks (``ring=False``: a fresh block per batch)."""
                    batch_ring = BatchRing(w, 2 * w + 2) if w > 0 and ring else None  # 2 = DataLoader's prefetch
                    loader = DataLoader(CpuTimed(StoreDataset(arrays, ring=batch_ring)), batch_size=None,
                                        num_workers=w, persistent_workers=False,
                                        sampler=BatchIndexSampler(n, args.batch, seed=0))
                    return rate(ring_batches(loader, batch_ring), args.batches, args.batch, w)
                # the stored codec's zarr name, "raydata.jpeg" -> "jpeg"
                codec = image_chunks(reader, cams[0], np.arange(1))[1].to_dict()["name"].rsplit(".", 1)[-1]
                # Rounds, each with its own decode limit measured just before: the machine's speed drifts
                # (+-15 % between minutes on shared cores), so a ratio is taken within a round and the
                # line reports the median round.
                rounds: dict[str, list[tuple[float, float, float, float, float]]] = {}
                for _ in range(args.repeats):
                    limit_run = decode_limit(reader, cams, 256)
                    results = {f"stream_{codec}": timed(streamed), f"stream_{codec}_no_rays": timed(streamed_rgb),
                               "cached": timed(cached), "decode_limit": (*limit_run, 0.0)}
                    if workers:
                        results[f"stream_{codec}_no_ring"] = timed(streamed, ring=False)
                    if args.naive and workers == 0:
                        naive = DataLoader(ZarrPerSample(url, cams, 10), batch_size=args.batch, shuffle=True,
                                           num_workers=0)
                        results["zarr_per_sample"] = rate(naive, max(5, args.batches // 6), args.batch)
                    for name, (value, per_cpu, main_ms) in results.items():
                        rounds.setdefault(name, []).append((value, per_cpu, *limit_run, main_ms))
                per = max(workers, 1)
                for name, runs in rounds.items():
                    value, per_cpu = (float(np.median([r[k] for r in runs])) for k in (0, 1))
                    limit = float(np.median([r[2] for r in runs]))
                    if name == f"stream_{codec}":
                        streaming[workers] = (value, per_cpu)
                    per_worker = value if name == "decode_limit" else value / per
                    cpu = cpu_fields(name, runs, workers, args.batch, in_process)
                    print(json.dumps({
                        "bench": "loader", "impl": name, "store": "synthetic" if not args.store else args.store,
                        "size": size, "cameras": len(cams), "chunk": 10, "batch": args.batch, "workers": workers,
                        "rounds": len(runs), "samples_per_s": round(value, 1),
                        "samples_per_s_per_worker": round(per_worker, 1), "baseline": "decode_limit",
                        "ratio_per_worker_vs_decode_limit": round(per_worker / limit, 3),
                        **cpu, "loadavg_1min": round(os.getloadavg()[0], 2), "cpus": os.cpu_count(),
                    }), flush=True)
            if args.lerobot_python:
                lerobot_lines(args, args.lerobot_source or url, Path(tmp) / f"lerobot{size}", streaming, codec)


def cpu_fields(name: str, runs: list[tuple[float, float, float, float, float]], workers: int, batch: int,
               in_process: dict[str, float]) -> dict[str, Any]:
    """A line's per-CPU-second fields from its rounds ``(samples/s, per CPU s, limit/s, limit per CPU s,
    main ms per batch)``; with 0 workers also records ``in_process[name]``, which lines with workers
    (``*_no_ring`` too) are compared with, each as a share of its own rounds' decode limit (the drift)."""
    if name == "zarr_per_sample":
        return {}
    vs_limit = [r[1] / r[3] for r in runs]  # per CPU second, each round against its own limit
    cpu: dict[str, Any] = {"samples_per_cpu_s": round(float(np.median([r[1] for r in runs])), 1),
                           "ratio_per_cpu_s_vs_decode_limit": round(float(np.median(vs_limit)), 3),
                           "ratio_per_cpu_s_vs_decode_limit_rounds": [round(x, 3) for x in vs_limit]}
    key = name.replace("_no_ring", "")
    if workers == 0:
        in_process[name] = float(np.median(vs_limit))
    elif name != "decode_limit":
        cpu["main_cpu_ms_per_batch"] = round(float(np.median([r[4] for r in runs])), 2)  # receiving, copying out
        if key in in_process:
            cpu["ratio_per_cpu_s_vs_in_process"] = round(float(np.median(vs_limit)) / in_process[key], 3)
            # the workers' CPU and this process's together: what the whole loader costs per sample
            every = [batch / (batch / r[1] + r[4] / 1e3) / r[3] for r in runs]
            cpu["ratio_per_cpu_s_all_processes_vs_in_process"] = round(float(np.median(every)) / in_process[key], 3)
    return cpu


def lerobot_lines(args: argparse.Namespace, source: str, out: Path, streaming: dict[int, tuple[float, float]],
                  codec: str) -> None:
    """LeRobotDataset (pyav) on a LeRobot v3 export of ``source``, run in ``--lerobot-python``; each line
    with raydata's ``stream_<codec>`` rates of the same worker count as the ratio's numerator."""
    from raydata.interop.lerobot import export_lerobot

    fps = StoreReader(source).fps
    export_lerobot(source, out, fps=int(round(fps)) if fps else 30)
    script = Path(__file__).with_name("lerobot_loader.py")
    cmd = [args.lerobot_python, str(script), str(out), "--batch", str(args.batch),
           "--batches", str(max(10, args.batches // 2)), "--workers", *map(str, args.workers)]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"{script.name} failed ({done.returncode}): {done.stderr.strip().splitlines()[-1:]}")
    for line in done.stdout.splitlines():
        row = json.loads(line)
        ours = streaming.get(row["workers"])
        if ours:
            row[f"ratio_stream_{codec}_vs_this"] = round(ours[0] / row["samples_per_s"], 2)
            row[f"ratio_stream_{codec}_vs_this_per_cpu_s"] = round(ours[1] / row["samples_per_cpu_s"], 2)
        print(json.dumps({**row, "store": source}), flush=True)


if __name__ == "__main__":
    main()
