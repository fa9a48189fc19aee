"""Bytes per camera frame per store codec, against the raw pixels and the source's own JPEG bytes.

Prints one JSON line per (dataset, camera, codec): stored ``rgb`` bytes per frame, the ratio against
the raw pixels (H x W x 3, the baseline, measured in the same run) and against the store's ``raw``
codec (Blosc lz4), PSNR of lossy codecs against the raw frames, and for ROS bags the source bag's
own compressed-image bytes per frame (at the source resolution, and scaled to the stored pixel
count). Datasets:

- the corpus ROS bags (../shared/corpus/rosbag/UbiquityRobotics_fiducials, skipped when absent),
  converted at ``--size`` (centre crop + resize, as ``raydata convert --size``);
- robosuite Lift frames (``--sim``, one scripted demo rendered at ``--size``; skipped without the
  ``sim`` extra).

    python benchmarks/bench_storage.py [--size 256] [--qualities 85 90 95] [--sim] [--store URL]

``--store URL`` measures an existing store instead (its frames re-encoded with each codec).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from raydata.store import StoreLayout, StoreReader, StoreWriter
from raydata.store import format as fmt

ROOT = Path(__file__).resolve().parents[1]
CORPUS_BAGS = ROOT / ".." / "shared" / "corpus" / "rosbag" / "UbiquityRobotics_fiducials"


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def source_jpeg_bytes(bag: Path) -> dict[str, list[tuple[int, int]]]:
    """Per camera name (as the ROS converter names them): the source's CompressedImage payload sizes
    and pixel counts."""
    import cv2
    from rosbags.highlevel import AnyReader

    from converters import converter_for

    described = converter_for(bag).inspect(bag)
    by_topic = {c["topic"]: c["name"] for c in described.get("cameras", [])}
    out: dict[str, list[int]] = {}
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic in by_topic and c.msgtype.endswith("CompressedImage")]
        for conn, _, raw in reader.messages(connections=conns):
            data = np.asarray(reader.deserialize(raw, conn.msgtype).data, dtype=np.uint8)
            image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
            out.setdefault(by_topic[conn.topic], []).append((len(data), image.shape[0] * image.shape[1]))
    return out


def convert_raw(paths: list[Path], url: Path, size: int) -> str:
    """The recordings converted into one exact-pixel store (one episode per source)."""
    from converters import ConvertOptions, converter_for

    options = ConvertOptions(size=(size, size), image_codec="raw")
    with StoreWriter(url, layout=options.store_layout()) as writer:
        for path in paths:
            conv = converter_for(path)
            for source in conv.sources(path, options):
                episode = conv.convert(source, options)
                writer.append_episode(episode)
    return str(url)


def reencode(raw_url: str, url: Path, layout: StoreLayout) -> str:
    """``raw_url``'s episodes written again with ``layout``."""
    reader = StoreReader(raw_url)
    with StoreWriter(url, fps=reader.fps, world_frame=reader.info.get("world_frame"), layout=layout) as writer:
        for e in range(reader.num_episodes):
            writer.append_episode(reader.load_episode(e))
    return str(url)


def measure(name: str, raw_url: str, tmp: Path, qualities: list[int],
            source: dict[str, list[int]] | None = None) -> list[dict]:
    raw = StoreReader(raw_url)
    n = raw.num_frames
    variants = [("raw", None), ("png", None)] + [("jpeg", q) for q in qualities]
    rows = []
    pixels = {cam: raw.read(fmt.camera_array(cam, "rgb"), 0, n) for cam in raw.cameras}
    for codec, q in variants:
        url = raw_url if codec == "raw" else reencode(
            raw_url, tmp / f"{name.replace(':', '-')}-{codec}{q or ''}.zarr",
            StoreLayout(rgb_codec=codec, jpeg_quality=q or 90))
        r = StoreReader(url)
        for cam, c in sorted(r.cameras.items()):
            stored = r.array(fmt.camera_array(cam, "rgb")).nbytes_stored() / n
            raw_stored = raw.array(fmt.camera_array(cam, "rgb")).nbytes_stored() / n
            px = c["height"] * c["width"] * 3
            row = {"bench": "storage", "dataset": name, "camera": cam, "size": f"{c['height']}x{c['width']}",
                   "frames": n, "codec": codec, "jpeg_quality": q, "bytes_per_frame": round(stored),
                   "raw_pixels_bytes": px, "baseline": "raw_pixels", "ratio_vs_raw_pixels": round(px / stored, 2),
                   "ratio_vs_raw_codec": round(raw_stored / stored, 2)}
            if codec == "jpeg":
                row["psnr_db"] = round(psnr(r.read(fmt.camera_array(cam, "rgb"), 0, n), pixels[cam]), 2)
            elif codec == "png":
                row["exact"] = bool(np.array_equal(r.read(fmt.camera_array(cam, "rgb"), 0, n), pixels[cam]))
            if source and cam in source:
                # the source's frames are larger (e.g. 1280x720): also compare bytes per stored pixel count
                src = float(np.mean([b for b, _ in source[cam]]))
                scaled = float(np.mean([b * c["height"] * c["width"] / p for b, p in source[cam]]))
                row["source_jpeg_bytes_per_frame"] = round(src)
                row["source_jpeg_bytes_scaled_to_stored_pixels"] = round(scaled)
                row["ratio_vs_source_jpeg"] = round(stored / src, 3)
                row["ratio_vs_source_jpeg_per_pixel"] = round(stored / scaled, 3)
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def sim_raw_store(url: Path, size: int) -> str | None:
    try:
        from raydata.sim.collect import collect
    except ImportError:
        return None
    try:
        collect("Lift", 1, url, size=(size, size), seed=0, image_codec="raw")
    except Exception as exc:  # robosuite or GL missing: not this benchmark's subject
        print(json.dumps({"bench": "storage", "dataset": "sim_lift", "skipped": f"{type(exc).__name__}: {exc}"}))
        return None
    return str(url)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--qualities", type=int, nargs="+", default=[85, 90, 95])
    ap.add_argument("--sim", action="store_true", help="also render one robosuite Lift demo")
    ap.add_argument("--store", help="measure this store's frames instead of the corpus")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        if args.store:
            raw = reencode(args.store, tmp / "given-raw.zarr", StoreLayout(rgb_codec="raw"))
            measure("store", raw, tmp, args.qualities)
            return
        bags = sorted(CORPUS_BAGS.rglob("*.bag")) if CORPUS_BAGS.exists() else []
        if not bags:
            print(json.dumps({"bench": "storage", "dataset": "corpus_rosbag", "skipped": f"{CORPUS_BAGS} not found"}))
        for bag in bags:
            # one store per bag: the three bags name their camera differently
            raw = convert_raw([bag], tmp / f"{bag.stem}-raw.zarr", args.size)
            measure(f"rosbag:{bag.name}", raw, tmp, args.qualities, source_jpeg_bytes(bag))
        if args.sim:
            raw = sim_raw_store(tmp / "sim-raw.zarr", args.size)
            if raw:
                measure("sim_lift", raw, tmp, args.qualities)


if __name__ == "__main__":
    sys.exit(main())
