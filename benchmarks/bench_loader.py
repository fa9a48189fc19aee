"""DataLoader throughput over a raydata store vs the same arrays in RAM (the limit).

Prints JSON lines: samples/s (and per worker) of
- ``raydata``: StoreDataset over the decoded memmap cache (what ``raydata train`` uses),
- ``ram``: the same batched dataset over numpy arrays already in memory (the baseline),
- ``zarr_per_sample``: a naive loader doing one zarr ``a[i]`` per camera per sample (context),
for 3 cameras at 128x128 and 256x256, action chunk 10, batch 32, 0 and 2 workers.

    python benchmarks/bench_loader.py [--frames 400] [--sizes 128 256] [--batches 60]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from raydata.store import StoreReader
from raydata.store import format as fmt
from raydata.train.data import BatchIndexSampler, StoreDataset, load_arrays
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


def rate(loader: DataLoader, batches: int, batch: int) -> float:
    it = iter(loader)
    for _ in range(3):  # warm-up: worker start, page cache
        next(it)
    t = time.perf_counter()
    for _ in range(batches):
        next(it)
    return batches * batch / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=400, help="frames in the generated store")
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--batches", type=int, default=60)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes:
            url = make_store(Path(tmp) / f"s{size}.zarr", episodes=max(1, args.frames // 50), frames=50, size=size)
            reader = StoreReader(url)
            cams = sorted(reader.cameras)
            A = reader.lowdim(fmt.ACTION).shape[1]
            zeros, ones = np.zeros(A, np.float32), np.ones(A, np.float32)
            cached = load_arrays(reader, cams, 10, True, 512, Path(tmp) / "cache", zeros, ones)
            ram = load_arrays(reader, cams, 10, True, 512, None, zeros, ones)
            for workers in args.workers:
                def loader(ds: Dataset, w: int = workers) -> DataLoader:
                    return DataLoader(ds, batch_size=None, num_workers=w, persistent_workers=False,
                                      sampler=BatchIndexSampler(reader.num_frames, args.batch, seed=0))
                base = rate(loader(StoreDataset(ram)), args.batches, args.batch)
                ours = rate(loader(StoreDataset(cached)), args.batches, args.batch)
                naive_loader = DataLoader(ZarrPerSample(url, cams, 10), batch_size=args.batch, shuffle=True,
                                          num_workers=workers)
                naive = rate(naive_loader, max(5, args.batches // 6), args.batch)
                per = max(workers, 1)
                for name, value in (("raydata", ours), ("ram", base), ("zarr_per_sample", naive)):
                    print(json.dumps({
                        "bench": "loader", "impl": name, "size": size, "cameras": len(cams), "chunk": 10,
                        "batch": args.batch, "workers": workers, "samples_per_s": round(value, 1),
                        "samples_per_s_per_worker": round(value / per, 1), "baseline": "ram",
                        "ratio_vs_ram": round(value / base, 3),
                    }), flush=True)


if __name__ == "__main__":
    main()
