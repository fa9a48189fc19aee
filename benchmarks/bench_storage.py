"""Bytes per camera frame per store codec, against the raw pixels, the source's own JPEG bytes and
a LeRobot v3 export (AV1 video) of the same frames.

Prints one JSON line per (dataset, camera, codec): stored ``rgb`` bytes per frame, the ratio against
the raw pixels (H x W x 3, the baseline, measured in the same run) and against the store's ``raw``
codec (Blosc lz4), PSNR of lossy codecs against the raw frames, decode frames per CPU second
(``FrameBatchReader`` over the stored chunks, all frames in order) and the codec's encode frames per
CPU second, and for ROS bags the source bag's own compressed-image bytes per frame (at the source
resolution, and scaled to the stored pixel count). Codecs: raw, png, jpeg at ``--qualities``, avif at
``--avif-qualities`` (skipped without the ``avif`` extra), and ``lerobot``: ``raydata export
--format lerobot-v3`` of the raw store with LeRobot's encoder defaults, its mp4 bytes per frame,
PSNR and sequential decode rate (a video's best case; one random frame costs a seek and a GOP).
One ``"camera": "all"`` row per (dataset, codec) sums the cameras. Datasets:

- the corpus ROS bags (../shared/corpus/rosbag/UbiquityRobotics_fiducials, skipped when absent),
  converted at ``--size`` (centre crop + resize, as ``raydata convert --size``);
- robosuite Lift frames (``--sim``, one scripted demo rendered at ``--size``; skipped without the
  ``sim`` extra).

    python benchmarks/bench_storage.py [--size 256] [--qualities 85 90 95] [--avif-qualities 50 60 70]
                                       [--sim] [--store URL] [--no-lerobot]

``--store URL`` measures an existing store instead (its frames re-encoded with each codec), e.g. one
written by ``raydata sim collect Lift --episodes 30 --size 128x128 --image-codec raw``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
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


def decode_rate(array, n: int) -> float:
    """Frames per CPU second reading all ``n`` frames of ``array`` in order, 64 at a time (one shard per
    batch), through the training loader's batched reader."""
    from raydata.store.codecs import FrameBatchReader

    reader = FrameBatchReader(array)
    out = np.empty((min(n, 64),) + tuple(array.shape[1:]), np.uint8)
    t = time.process_time()
    for start in range(0, n, 64):
        idx = np.arange(start, min(start + 64, n))
        reader.read_into(idx, out[: len(idx)])
    return n / max(time.process_time() - t, 1e-9)


def encode_rate(layout: StoreLayout, frames: np.ndarray) -> float | None:
    """Frames per CPU second of the camera codec's own encoder (no store), over up to 200 frames."""
    from raydata.store.codecs import image_serializer

    codec = image_serializer(layout.rgb_codec, layout.jpeg_quality, layout.avif_quality)
    if codec is None:
        return None
    sample = frames[:200]
    t = time.process_time()
    for f in sample:
        codec.encode_frame(np.ascontiguousarray(f))
    return len(sample) / max(time.process_time() - t, 1e-9)


def lerobot_rows(name: str, raw_url: str, tmp: Path, pixels: dict[str, np.ndarray]) -> list[dict]:
    """The raw store exported as LeRobot v3 (LeRobot's AV1 defaults): mp4 bytes, PSNR and decode rate per camera."""
    import av

    from raydata.interop.lerobot import export_lerobot

    out = tmp / f"{name.replace(':', '-')}-lerobot"
    fps = StoreReader(raw_url).fps
    # a recording without a frame rate (a few frames of a bag) is exported at 30 fps: bytes depend little on it
    summary = export_lerobot(raw_url, out, fps=int(round(fps)) if fps else 30)
    rows = []
    for cam, ref in sorted(pixels.items()):
        files = sorted((out / "videos").glob(f"*{cam}/**/*.mp4"))
        decoded, cpu = [], 0.0
        for f in files:
            t = time.process_time()
            with av.open(str(f)) as container:
                decoded.extend(fr.to_ndarray(format="rgb24") for fr in container.decode(container.streams.video[0]))
            cpu += time.process_time() - t
        got = np.stack(decoded)[:, : ref.shape[1], : ref.shape[2]]  # the export pads odd sizes to even
        if len(got) != len(ref):
            raise SystemExit(f"{name}: the {cam} videos hold {len(got)} frames, the store {len(ref)}")
        rows.append({"camera": cam, "codec": "lerobot", "encoder": summary.get("encoder"),
                     "bytes": sum(f.stat().st_size for f in files), "frames": len(ref),
                     "psnr_db": round(psnr(got, ref), 2), "decode_fps_per_cpu_s": round(len(ref) / max(cpu, 1e-9))})
    return rows


def measure(name: str, raw_url: str, tmp: Path, qualities: list[int], avif_qualities: list[int] | None = None,
            source: dict[str, list[int]] | None = None, lerobot: bool = True) -> list[dict]:
    from raydata.interop import InteropError
    from raydata.optional import MissingDependencyError
    from raydata.store.codecs import require_avif

    raw = StoreReader(raw_url)
    n = raw.num_frames
    variants: list[tuple[str, int | None]] = [("raw", None), ("png", None)] + [("jpeg", q) for q in qualities]
    try:
        require_avif()
        variants += [("avif", q) for q in avif_qualities or []]
    except MissingDependencyError as exc:
        print(json.dumps({"bench": "storage", "dataset": name, "codec": "avif", "skipped": str(exc)}))
    rows = []
    pixels = {cam: raw.read(fmt.camera_array(cam, "rgb"), 0, n) for cam in raw.cameras}

    def emit(row: dict) -> None:
        rows.append(row)
        print(json.dumps(row), flush=True)

    for codec, q in variants:
        layout = StoreLayout(rgb_codec=codec, jpeg_quality=q if codec == "jpeg" else 90,
                             avif_quality=q if codec == "avif" else 60)
        url = raw_url if codec == "raw" else reencode(
            raw_url, tmp / f"{name.replace(':', '-')}-{codec}{q or ''}.zarr", layout)
        r = StoreReader(url)
        total = {"bytes": 0.0, "px": 0, "sq_err": 0.0, "decode_cpu": 0.0}
        for cam, c in sorted(r.cameras.items()):
            array = r.array(fmt.camera_array(cam, "rgb"))
            stored = array.nbytes_stored() / n
            raw_stored = raw.array(fmt.camera_array(cam, "rgb")).nbytes_stored() / n
            px = c["height"] * c["width"] * 3
            dec = decode_rate(array, n)
            enc = encode_rate(layout, pixels[cam])
            row = {"bench": "storage", "dataset": name, "camera": cam, "size": f"{c['height']}x{c['width']}",
                   "frames": n, "codec": codec, "quality": q, "bytes_per_frame": round(stored),
                   "raw_pixels_bytes": px, "baseline": "raw_pixels", "ratio_vs_raw_pixels": round(px / stored, 2),
                   "ratio_vs_raw_codec": round(raw_stored / stored, 2), "decode_fps_per_cpu_s": round(dec),
                   "encode_fps_per_cpu_s": None if enc is None else round(enc)}
            decoded = r.read(fmt.camera_array(cam, "rgb"), 0, n)
            err = float(np.sum((decoded.astype(np.float64) - pixels[cam]) ** 2))
            if codec in ("jpeg", "avif"):
                row["psnr_db"] = round(psnr(decoded, pixels[cam]), 2)
            elif codec == "png":
                row["exact"] = bool(np.array_equal(decoded, pixels[cam]))
            if source and cam in source:
                # the source's frames are larger (e.g. 1280x720): also compare bytes per stored pixel count
                src = float(np.mean([b for b, _ in source[cam]]))
                scaled = float(np.mean([b * c["height"] * c["width"] / p for b, p in source[cam]]))
                row["source_jpeg_bytes_per_frame"] = round(src)
                row["source_jpeg_bytes_scaled_to_stored_pixels"] = round(scaled)
                row["ratio_vs_source_jpeg"] = round(stored / src, 3)
                row["ratio_vs_source_jpeg_per_pixel"] = round(stored / scaled, 3)
            emit(row)
            total["bytes"] += stored * n
            total["px"] += decoded.size
            total["sq_err"] += err
            total["decode_cpu"] += n / dec
        mse = total["sq_err"] / max(total["px"], 1)
        emit({"bench": "storage", "dataset": name, "camera": "all", "frames": n, "codec": codec, "quality": q,
              "camera_bytes": round(total["bytes"]), "bytes_per_frame_all_cameras": round(total["bytes"] / n),
              "psnr_db": None if mse == 0 else round(10 * np.log10(255.0**2 / mse), 2),
              "decode_fps_per_cpu_s": round(n * len(r.cameras) / max(total["decode_cpu"], 1e-9))})
    if lerobot:
        try:
            cams = lerobot_rows(name, raw_url, tmp, pixels)
        except (ImportError, MissingDependencyError, InteropError, ZeroDivisionError) as exc:
            # ZeroDivisionError: the exporter fails on a store with a 0-wide action (a bag without commands)
            print(json.dumps({"bench": "storage", "dataset": name, "codec": "lerobot",
                              "skipped": f"{type(exc).__name__}: {exc}"}))
            return rows
        # the PSNR of all cameras together: from each camera's mean squared error
        sq = sum(pixels[c["camera"]].size * 255.0**2 / 10 ** (c["psnr_db"] / 10) for c in cams)
        px = sum(pixels[c["camera"]].size for c in cams)
        for c in cams:
            shape = pixels[c["camera"]].shape
            emit({"bench": "storage", "dataset": name, "size": f"{shape[1]}x{shape[2]}", **c,
                  "bytes_per_frame": round(c["bytes"] / n)})
        cpu = sum(c["frames"] / c["decode_fps_per_cpu_s"] for c in cams)
        emit({"bench": "storage", "dataset": name, "camera": "all", "frames": n, "codec": "lerobot",
              "camera_bytes": sum(c["bytes"] for c in cams),
              "bytes_per_frame_all_cameras": round(sum(c["bytes"] for c in cams) / n),
              "psnr_db": round(10 * np.log10(255.0**2 / (sq / px)), 2),
              "decode_fps_per_cpu_s": round(n * len(cams) / max(cpu, 1e-9))})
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
    ap.add_argument("--qualities", type=int, nargs="+", default=[85, 90, 95], help="JPEG qualities")
    ap.add_argument("--avif-qualities", type=int, nargs="*", default=[50, 60, 70], help="AVIF qualities (none: skip)")
    ap.add_argument("--no-lerobot", action="store_true", help="skip the LeRobot v3 export")
    ap.add_argument("--sim", action="store_true", help="also render one robosuite Lift demo")
    ap.add_argument("--store", help="measure this store's frames instead of the corpus")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        if args.store:
            raw = reencode(args.store, tmp / "given-raw.zarr", StoreLayout(rgb_codec="raw"))
            measure("store", raw, tmp, args.qualities, args.avif_qualities, lerobot=not args.no_lerobot)
            return
        bags = sorted(CORPUS_BAGS.rglob("*.bag")) if CORPUS_BAGS.exists() else []
        if not bags:
            print(json.dumps({"bench": "storage", "dataset": "corpus_rosbag", "skipped": f"{CORPUS_BAGS} not found"}))
        for bag in bags:
            # one store per bag: the three bags name their camera differently
            raw = convert_raw([bag], tmp / f"{bag.stem}-raw.zarr", args.size)
            measure(f"rosbag:{bag.name}", raw, tmp, args.qualities, args.avif_qualities, source_jpeg_bytes(bag),
                    lerobot=not args.no_lerobot)
        if args.sim:
            raw = sim_raw_store(tmp / "sim-raw.zarr", args.size)
            if raw:
                measure("sim_lift", raw, tmp, args.qualities, args.avif_qualities, lerobot=not args.no_lerobot)


if __name__ == "__main__":
    sys.exit(main())
