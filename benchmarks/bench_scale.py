"""Scale check (simulated): a dataset of many small shards, local or on a local S3 server.

One tiny real shard (1 episode, 4 frames, 1 camera at 16x16) is written once and copied ``--shards``
times into the dataset folder (real, distinct stores: the manifest refuses a shard listed twice),
then the manifest is built from per-shard entries. Timed, each with the growth of the process's
resident memory: ``open_store``, ``info`` (``raydata info --json``), ``validate`` (``quick``), the
first training batch (streaming loader, rays included) and ``merge`` of two such datasets.

    python benchmarks/bench_scale.py [--shards 10000] [--ops open info validate batch merge] [--s3]

``--s3`` puts the datasets (every shard, every file) on moto's S3 server, started on 127.0.0.1, and
runs the operations on the ``s3://`` URLs through s3fs and HTTP, as against AWS or MinIO, in a child
process (so the times, CPU and memory are the client's, not the server's). The files are written
into the server's store directly rather than uploaded (moto takes ~15 ms a PUT: 660,000 files would
take hours); every read of the timed operations is a real request. The child imports s3fs and
opens its session before the first timed operation, so the times are of the operations.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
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


def timed(name: str, shards: int, fn: Any, where: str = "local") -> Any:
    before, t, cpu = rss_mb(), time.perf_counter(), time.process_time()
    out = fn()
    dt, dcpu = time.perf_counter() - t, time.process_time() - cpu
    print(json.dumps({"op": name, "where": where, "shards": shards, "seconds": round(dt, 3),
                      "cpu_seconds": round(dcpu, 3), "rss_growth_mb": round(rss_mb() - before, 1),
                      "ms_per_shard": round(dt / shards * 1e3, 3), "load": round(os.getloadavg()[0], 1)}),
          flush=True)
    return out


class S3:
    """moto's S3 server on a free port of 127.0.0.1 in this process, with one bucket, filled directly."""

    bucket = "raydata-scale"
    options = {"key": "bench-key", "secret": "bench-secret"}

    def __init__(self) -> None:
        import logging

        from moto.server import ThreadedMotoServer

        logging.getLogger("werkzeug").setLevel(logging.ERROR)  # a log line per request otherwise
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
        self.server.start()
        self.endpoint = f"http://127.0.0.1:{port}"
        from moto.core import DEFAULT_ACCOUNT_ID
        from moto.s3.models import s3_backends

        self.backend = s3_backends[DEFAULT_ACCOUNT_ID]["global"]
        self.backend.create_bucket(self.bucket, "us-east-1")

    def put(self, folder: Path) -> str:
        """Every file under ``folder`` as an object under ``s3://bucket/<folder name>/``."""
        for path in sorted(folder.rglob("*")):
            if path.is_file():
                key = f"{folder.name}/{path.relative_to(folder).as_posix()}"
                self.backend.put_object(self.bucket, key, path.read_bytes())
        return f"s3://{self.bucket}/{folder.name}"

    def stop(self) -> None:
        self.server.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shards", type=int, default=10_000)
    parser.add_argument("--ops", nargs="+", default=["open", "info", "validate", "batch", "merge"])
    parser.add_argument("--workdir", default=None, help="folder for the datasets (default: a temporary one)")
    parser.add_argument("--s3", action="store_true", help="run the operations on a local S3 server (moto)")
    parser.add_argument("--client", help=argparse.SUPPRESS)  # the S3 mode's child: a JSON spec
    args = parser.parse_args()
    if args.client:
        return client(json.loads(args.client))
    from raydata.train.synthetic import make_store

    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench_scale_"))
    tiny = work / "tiny.zarr"
    if not tiny.exists():
        make_store(tiny, episodes=1, frames=4, size=16, cameras=("agentview",))
    a = generate(work / "a", args.shards, tiny)
    b = generate(work / "b", args.shards, tiny) if "merge" in args.ops else None
    if not args.s3:
        run_ops(args.ops, args.shards, str(a), str(b) if b else None, str(work / "merged"), None, "local")
    else:
        s3 = S3()
        try:
            t = time.perf_counter()
            urls = [s3.put(a)] + ([s3.put(b)] if b is not None else [])
            print(json.dumps({"op": "fill_s3", "shards": args.shards * len(urls),
                              "seconds": round(time.perf_counter() - t, 1)}), flush=True)
            spec = {"ops": args.ops, "shards": args.shards, "a": urls[0], "b": urls[1] if b is not None else None,
                      "merged": f"s3://{s3.bucket}/merged", "options": {**s3.options, "endpoint_url": s3.endpoint}}
            subprocess.run([sys.executable, __file__, "--client", json.dumps(spec)], check=True)
        finally:
            s3.stop()
    if not args.workdir:
        shutil.rmtree(work, ignore_errors=True)
    os._exit(0)  # skip the teardown of thousands of readers


def client(spec: dict[str, Any]) -> None:
    """The timed operations on a server's URLs, in this (child) process."""
    import s3fs

    s3fs.S3FileSystem(**spec["options"]).ls(spec["a"])  # s3fs imported, its session open
    run_ops(spec["ops"], spec["shards"], spec["a"], spec["b"], spec["merged"], spec["options"], "s3")
    os._exit(0)


def generate(root: Path, shards: int, tiny: Path) -> Path:
    """The dataset at ``root``, reused from an earlier run of the same size (generating 10,000 shards
    takes minutes)."""
    manifest = root / "dataset.json"
    if manifest.exists() and len(json.loads(manifest.read_text())["shards"]) == shards:
        return root
    shutil.rmtree(root, ignore_errors=True)
    t = time.perf_counter()
    make_dataset(root, shards, tiny)
    print(json.dumps({"op": "generate", "shards": shards, "seconds": round(time.perf_counter() - t, 1)}), flush=True)
    return root


def run_ops(ops: list[str], shards: int, a: str, b: str | None, merged: str,
            options: dict[str, Any] | None, where: str) -> None:
    from raydata.dataset import merge, open_store, validate_dataset

    cli_options = [x for k, v in (options or {}).items() for x in ("--storage-option", f"{k}={v}")]
    reader = None
    if "open" in ops:
        reader = timed("open_store", shards, lambda: open_store(a, storage_options=options), where)
    if "info" in ops:
        from click.testing import CliRunner

        from raydata.cli import main as cli

        def info() -> Any:
            result = CliRunner().invoke(cli, ["info", a, "--json", *cli_options], catch_exceptions=False)
            if result.exit_code != 0:  # a failed command would time only its error
                raise SystemExit(f"info failed ({result.exit_code}): {result.output.strip()}")
            return result
        timed("info", shards, info, where)
    if "validate" in ops:
        def validate() -> Any:
            errors = [p for p in validate_dataset(a, storage_options=options, quick=True) if p.severity == "error"]
            if errors:
                raise SystemExit(f"validate found {len(errors)} errors, e.g. {errors[0]}")
            return errors
        timed("validate_quick", shards, validate, where)
    if "batch" in ops:
        from raydata.train.data import StoreDataset, load_arrays

        def first_batch() -> Any:
            r = reader or open_store(a, storage_options=options)
            arrays = load_arrays(r, ["agentview"], 10, True, 8, None, np.zeros(4, np.float32),
                                 np.ones(4, np.float32), stream=True)
            return StoreDataset(arrays)[np.sort(np.random.default_rng(0).choice(r.num_frames, 32, replace=False))]
        timed("first_batch", shards, first_batch, where)
        opened = len(getattr(reader, "_open", ()))
        print(json.dumps({"op": "shards_open_after_first_batch", "where": where, "shards": shards, "open": opened}))
    if "merge" in ops and b is not None:
        timed("merge", 2 * shards, lambda: merge([a, b], merged, storage_options=options), where)


if __name__ == "__main__":
    main()
