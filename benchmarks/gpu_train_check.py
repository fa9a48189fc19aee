"""Prepared GPU check: train the paper preset a few hundred steps on a generated store.

Reports, as JSON lines: the device, samples/s, peak GPU memory and the bf16 step time (median over
the timed steps), plus the loss at the start and the end. Run on a GPU machine:

    python benchmarks/gpu_train_check.py --steps 300 --batch-size 256 --size 256

``--tiny`` runs the same code path on CPU in seconds (tiny preset, small store) to check the script.
Not part of the test suite.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from raydata.train.config import preset
from raydata.train.loop import train, use_bf16
from raydata.train.synthetic import make_store


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true", help="CPU smoke run of this script")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--encoder", default="rayvit")
    ap.add_argument("--workers", type=int, default=4)
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.tiny:
        args.steps, args.batch_size, args.size, args.episodes, args.frames, args.workers = 20, 8, 32, 2, 24, 0
    cuda = torch.cuda.is_available()
    print(json.dumps({"check": "device", "cuda": cuda,
                      "name": torch.cuda.get_device_name() if cuda else "cpu", "torch": torch.__version__}), flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out or tmp)
        t = time.perf_counter()
        store = make_store(out / "store.zarr", episodes=args.episodes, frames=args.frames, size=args.size)
        print(json.dumps({"check": "store", "frames": args.episodes * args.frames, "size": args.size,
                          "seconds": round(time.perf_counter() - t, 1)}), flush=True)
        cfg = preset("tiny" if args.tiny else "paper")
        cfg.data.store = store
        cfg.data.num_workers = args.workers
        # a synthetic store: no DINOv3 weights or CLIP embeddings to be had; this measures speed only
        cfg.encoder.allow_random_init = cfg.policy.allow_placeholder_language = True
        cfg.encoder.name = args.encoder
        cfg.optim.steps, cfg.optim.epochs, cfg.optim.batch_size = args.steps, None, args.batch_size
        cfg.run.out, cfg.run.log_every, cfg.run.ckpt_every = str(out / "run"), 10, args.steps
        cfg.run.compile, cfg.run.tensorboard = args.compile, False
        if cuda:
            torch.cuda.reset_peak_memory_stats()
        t = time.perf_counter()
        result = train(cfg, progress=False)
        total = time.perf_counter() - t
        # the loop's own metrics rows give samples/s per logging window; skip the first (warm-up, compile)
        with open(out / "run" / "metrics.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        rates = [float(r["samples_per_s"]) for r in rows[1:]] or [float(rows[-1]["samples_per_s"])]
        step_times = [args.batch_size / r for r in rates]
        report = {
            "check": "train", "preset": cfg.preset, "encoder": args.encoder, "steps": result.step,
            "batch_size": args.batch_size, "size": args.size,
            "bf16": use_bf16(cfg, torch.device("cuda" if cuda else "cpu")),
            "samples_per_s": round(statistics.median(rates), 1),
            "step_time_s": round(statistics.median(step_times), 4),
            "wall_s": round(total, 1),
            "peak_gpu_mem_gib": round(torch.cuda.max_memory_allocated() / 2**30, 2) if cuda else None,
            "loss_first10": round(float(np.mean(result.losses[:10])), 4),
            "loss_last10": round(float(np.mean(result.losses[-10:])), 4),
        }
        print(json.dumps(report), flush=True)


if __name__ == "__main__":
    main()
