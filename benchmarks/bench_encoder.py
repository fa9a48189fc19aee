"""Forward + backward time of the ``rayvit`` and ``rayvit-cls`` encoders vs ``rgb`` (same batch, size).

Prints one JSON line per encoder with the median step time and its overhead over ``rgb`` measured in
the same run (goal: <= 15 %). Defaults fit a shared CPU; on a GPU pass ``--device cuda --batch 64``.

    python benchmarks/bench_encoder.py [--backbone vit_small_patch16_dinov3] [--size 128] [--batch 4] [--views 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from raydata.train.config import EncoderConfig
from raydata.train.encoder import ViewEncoder


def step_time(enc: ViewEncoder, images: torch.Tensor, rays: torch.Tensor, reps: int, device: torch.device) -> float:
    times = []
    for i in range(reps + 1):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
            out = enc(images, rays)
            loss = out.tokens.float().square().mean() + out.mid_cls.float().square().mean()
        loss.backward()
        if device.type == "cuda":
            torch.cuda.synchronize()
        if i:  # the first call warms up kernels and allocators
            times.append(time.perf_counter() - t)
        enc.zero_grad(set_to_none=True)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backbone", default="vit_small_patch16_dinov3")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (args.batch, args.views, args.size, args.size, 3), generator=g, dtype=torch.uint8)
    grid = args.size // 16
    rays = torch.randn(args.batch, args.views, grid, grid, 6, generator=g)
    images, rays = images.to(device), rays.to(device)
    encoders = {name: ViewEncoder(EncoderConfig(name=name, backbone=args.backbone, allow_random_init=True),
                                  (args.size, args.size), args.views).to(device)
                for name in ("rgb", "rayvit-cls", "rayvit")}
    # interleave the measurements so that load changes on a shared machine hit all encoders alike
    samples: dict[str, list[float]] = {n: [] for n in encoders}
    for _ in range(args.reps):
        for name, enc in encoders.items():
            samples[name].append(step_time(enc, images, rays, 1, device))
    base = statistics.median(samples["rgb"])
    for name in encoders:
        t = statistics.median(samples[name])
        print(json.dumps({
            "bench": "encoder_fwd_bwd", "encoder": name, "backbone": args.backbone, "device": str(device),
            "batch": args.batch, "views": args.views, "size": args.size, "seconds": round(t, 4),
            "baseline": "rgb", "ratio_vs_rgb": round(t / base, 3), "overhead_pct": round(100 * (t / base - 1), 1),
        }), flush=True)


if __name__ == "__main__":
    main()
