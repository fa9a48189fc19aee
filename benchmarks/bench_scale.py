"""Scale check (simulated): a dataset of many small shards, local.

One tiny real shard (1 episode, 4 frames, 1 camera at 16x16) is written once and copied ``--shards``
times into the dataset folder (real, distinct stores: the manifest refuses a shard listed twice),
then the manifest is built from per-shard entries. Timed, each with the growth of the process's
resident memory: ``open_store``, ``info`` (``raydata info --json``), ``validate`` (``quick``), the
first training batch (streaming loader, rays included) and ``merge`` of two such datasets.

    python benchmarks/bench_scale.py [--shards 10000] [--ops open info validate batch merge]

Prints one JSON line per operation: seconds, MB of RSS growth, and per-shard milliseconds. The target
of issue 19 is ``open_store`` of 10,000 shards in < 2 s and < 200 MB (docs/convert.md, Scale).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

torch.set_num_threads(1)


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def make_dataset(root: Path, shards: int, tiny: Path) -> Path:
    import zarr

    from raydata.dataset import build_manifest, shard_entry, store_digest, write_manifest
    from raydata.store import StoreReader
    from raydata.store import format as fmt

    root.mkdir(parents=True)
    reader = StoreReader(str(tiny))
    entry = shard_entry(reader, "x")
    entries = []
    for i in range(shards):
        name, source = f"shards/s{i:06d}.zarr", f"{root.name}-src{i}"
        # Hard links (fast on a small machine), but a real copy of the array each shard rewrites.
        shutil.copytree(tiny, root / name, copy_function=os.link)
        shutil.rmtree(root / name / fmt.EPISODE_SOURCE)
        shutil.copytree(tiny / fmt.EPISODE_SOURCE, root / name / fmt.EPISODE_SOURCE)
        # Each copy its own episode source: merge refuses an episode in two shards.
        zarr.open_array(str(root / name / fmt.EPISODE_SOURCE), mode="r+")[0] = source
        marker = type("Marker", (), {"episode_ends": reader.episode_ends, "episode_sources": [source]})()
        entries.append({**entry, "path": name, "sources": [source], "digest": store_digest(marker, 1)})
    write_manifest(str(root), build_manifest(entries))
    return root


def timed(name: str, shards: int, fn: Any) -> Any:
    before, t = rss_mb(), time.perf_counter()
    out = fn()
    dt = time.perf_counter() - t
    print(json.dumps({"op": name, "shards": shards, "seconds": round(dt, 3),
                      "rss_growth_mb": round(rss_mb() - before, 1), "ms_per_shard": round(dt / shards * 1e3, 3)}),
          flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shards", type=int, default=10_000)
    parser.add_argument("--ops", nargs="+", default=["open", "info", "validate", "batch", "merge"])
    parser.add_argument("--workdir", default=None, help="folder for the datasets (default: a temporary one)")
    args = parser.parse_args()
    from raydata.dataset import merge, open_store, validate_dataset
    from raydata.train.synthetic import make_store

    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench_scale_"))
    tiny = Path(make_store(work / "tiny.zarr", episodes=1, frames=4, size=16, cameras=("agentview",)))
    t = time.perf_counter()
    a = make_dataset(work / "a", args.shards, tiny)
    print(json.dumps({"op": "generate", "shards": args.shards, "seconds": round(time.perf_counter() - t, 1)}))
    reader = None
    if "open" in args.ops:
        reader = timed("open_store", args.shards, lambda: open_store(str(a)))
    if "info" in args.ops:
        from click.testing import CliRunner

        from raydata.cli import main as cli

        def info() -> Any:
            result = CliRunner().invoke(cli, ["info", str(a), "--json"], catch_exceptions=False)
            if result.exit_code != 0:  # a failed command would time only its error
                raise SystemExit(f"info failed ({result.exit_code}): {result.output.strip()}")
            return result
        timed("info", args.shards, info)
    if "validate" in args.ops:
        def validate() -> Any:
            errors = [p for p in validate_dataset(str(a), quick=True) if p.severity == "error"]
            if errors:
                raise SystemExit(f"validate found {len(errors)} errors, e.g. {errors[0]}")
            return errors
        timed("validate_quick", args.shards, validate)
    if "batch" in args.ops:
        from raydata.train.data import StoreDataset, load_arrays

        def first_batch() -> Any:
            r = reader or open_store(str(a))
            arrays = load_arrays(r, ["agentview"], 10, True, 8, None, np.zeros(4, np.float32),
                                 np.ones(4, np.float32), stream=True)
            return StoreDataset(arrays)[np.sort(np.random.default_rng(0).choice(r.num_frames, 32, replace=False))]
        timed("first_batch", args.shards, first_batch)
        opened = len(getattr(reader, "_open", ()))
        print(json.dumps({"op": "shards_open_after_first_batch", "shards": args.shards, "open": opened}))
    if "merge" in args.ops:
        b = make_dataset(work / "b", args.shards, tiny)
        timed("merge", 2 * args.shards, lambda: merge([str(a), str(b)], str(work / "merged")))
    if not args.workdir:
        shutil.rmtree(work, ignore_errors=True)
    os._exit(0)  # skip the teardown of thousands of readers


if __name__ == "__main__":
    main()
