"""Optimiser-step time of the ``tiny`` preset with 1 vs 2 (or more) torch intra-op threads.

Runs the real training step (encoder + xLSTM denoiser forward, backward, AdamW) on a synthetic
store's batches, alternating thread counts round by round so both see the same machine load, and
prints one JSON line per thread count with the median step time, next to the 1-minute load average
(a busy machine makes extra threads wait for cores).

    python benchmarks/bench_train_threads.py [--threads 1,2] [--rounds 5] [--steps 10] [--size 32] [--batch 16]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

from raydata.store import StoreReader
from raydata.train.config import preset
from raydata.train.data import StoreDataset, load_arrays
from raydata.train.loop import build_model, make_optimizer, step_noise
from raydata.train.synthetic import make_store


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=10, help="steps per round and thread count")
    ap.add_argument("--size", type=int, default=32)
    ap.add_argument("--batch", type=int, default=16)
    a = ap.parse_args()
    counts = [int(t) for t in a.threads.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        url = make_store(Path(tmp) / "s.zarr", episodes=2, frames=48, size=a.size)
        cfg = preset("tiny")
        cfg.data.store = url
        cfg.validate()
        reader = StoreReader(url)
        torch.manual_seed(0)
        model, meta = build_model(cfg, reader)
        data = StoreDataset(load_arrays(reader, list(meta.cameras), cfg.policy.horizon, True, cfg.policy.lang_dim, None,
                                        model.action_mean.numpy(), model.action_std.numpy(),
                                        patch_size=model.encoder.patch_size))
        opt = make_optimizer(model, cfg)
        batch = data[list(range(a.batch))]
        times: dict[int, list[float]] = {t: [] for t in counts}
        loads = []

        def step(s: int) -> None:
            noise = step_noise(0, s, 0, a.batch, cfg.policy.horizon, model.action_mean.numel(), len(meta.cameras),
                               cfg)
            loss = model(batch["images"], batch["rays"], batch["lang"], batch["actions"], noise["sigma"],
                         noise["noise"])
            loss.loss.backward()
            opt.step()
            opt.zero_grad(set_to_none=True)

        step(0)  # warm-up: allocator, kernels
        for _ in range(a.rounds):
            for t in counts:
                torch.set_num_threads(t)
                for s in range(a.steps):
                    t0 = time.perf_counter()
                    step(s)
                    times[t].append(time.perf_counter() - t0)
            loads.append(os.getloadavg()[0])
        for t in counts:
            print(json.dumps({"bench": "train_threads", "preset": "tiny", "threads": t, "batch": a.batch,
                              "size": a.size,
                              "median_step_s": round(statistics.median(times[t]), 4),
                              "p10_step_s": round(sorted(times[t])[len(times[t]) // 10], 4),
                              "loadavg_1min": round(statistics.mean(loads), 2), "cores": os.cpu_count()}))


if __name__ == "__main__":
    main()
