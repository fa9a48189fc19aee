"""LeRobotDataset throughput on a LeRobot v3 dataset: the baseline of ``bench_loader.py --lerobot-python``.

Runs in a Python that has ``lerobot`` installed (it imports nothing of raydata, so it can be a
separate virtual environment: lerobot 0.4.x pins torch < 2.11). Reads what a policy trains on, as
``bench_loader.py`` does for raydata: every camera at the sample's frame and a chunk of
``--chunk`` actions (``delta_timestamps``), random order, batch ``--batch``, ``--workers`` workers,
video decoded by ``--backend`` (LeRobot's ``pyav``, or ``torchcodec``). Prints one JSON line per
worker count: samples per wall second and per CPU second of the loading processes (the main one
with 0 workers, else the workers' own, read from ``/proc``).

    python benchmarks/lerobot_loader.py ROOT [--workers 0 2] [--batches 30] [--batch 32] [--backend pyav]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch
from torch.utils.data import DataLoader, RandomSampler


def process_cpu(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (``/proc``: the workers are other processes)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def worker_pids() -> list[int]:
    me = os.getpid()
    pids = []
    for task in os.listdir("/proc"):
        if task.isdigit():
            try:
                with open(f"/proc/{task}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == me:
                        pids.append(int(task))
            except OSError:
                continue
    return pids


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root")
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    ap.add_argument("--batches", type=int, default=30)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--chunk", type=int, default=10)
    ap.add_argument("--backend", default="pyav")
    args = ap.parse_args()
    torch.set_num_threads(1)
    import lerobot
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/bench", root=args.root)
    cameras = list(meta.video_keys)
    delta = {"action": [i / meta.fps for i in range(args.chunk)]}
    ds = LeRobotDataset("local/bench", root=args.root, delta_timestamps=delta, video_backend=args.backend)
    for workers in args.workers:
        # frames drawn at random, as many as the run needs whatever the dataset's size
        sampler = RandomSampler(ds, replacement=True, num_samples=(args.batches + 4 * max(1, workers)) * args.batch,
                                generator=torch.Generator().manual_seed(0))
        loader = DataLoader(ds, batch_size=args.batch, sampler=sampler, num_workers=workers, persistent_workers=False)
        it = iter(loader)
        for _ in range(2 * max(1, workers)):  # warm-up: workers started, files opened
            batch = next(it)
        pids = worker_pids() if workers else [os.getpid()]
        cpu0, t = sum(process_cpu(p) for p in pids), time.perf_counter()
        for _ in range(args.batches):
            batch = next(it)
        wall = time.perf_counter() - t
        cpu = sum(process_cpu(p) for p in pids) - cpu0
        shapes = {k: list(batch[k].shape) for k in [*cameras, "action"]}
        del it
        samples = args.batches * args.batch
        print(json.dumps({
            "bench": "loader", "impl": f"lerobot_{args.backend}", "lerobot": lerobot.__version__,
            "torch": torch.__version__, "cameras": len(cameras), "chunk": args.chunk, "batch": args.batch,
            "workers": workers, "samples_per_s": round(samples / wall, 1),
            "samples_per_cpu_s": round(samples / max(cpu, 1e-9), 1), "shapes": shapes,
            "loadavg_1min": round(os.getloadavg()[0], 2),
        }), flush=True)


if __name__ == "__main__":
    main()
