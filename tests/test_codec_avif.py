"""The ``raydata.avif`` camera codec: one AV1 intra frame (an AVIF file) per inner chunk."""

from __future__ import annotations

import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr
from click.testing import CliRunner

from raydata.cli import main
from raydata.errors import ConversionError, StoreInputError
from raydata.store import StoreLayout, StoreReader, validate_store
from raydata.store import format as fmt
from raydata.store.codecs import AvifCodec, FrameBatchReader, array_codec
from raydata.train.synthetic import make_store

pytest.importorskip("imagecodecs")

CAM = "agentview"
RGB = fmt.camera_array(CAM, "rgb")


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


@pytest.fixture(scope="module")
def stores(tmp_path_factory) -> dict[str, str]:
    """The same synthetic frames (64x64, 2 x 40 frames: a full shard and a partial one), raw and avif
    at the default quality (60) and at 90."""
    root = tmp_path_factory.mktemp("avif")

    def store(name: str, layout: StoreLayout) -> str:
        return make_store(root / f"{name}.zarr", episodes=2, frames=40, size=64, cameras=(CAM,), layout=layout)

    return {"raw": store("raw", StoreLayout()), "avif": store("avif", StoreLayout(rgb_codec="avif")),
            "avif90": store("avif90", StoreLayout(rgb_codec="avif", avif_quality=90))}


def frames(url: str) -> np.ndarray:
    r = StoreReader(url)
    return r.read(RGB, 0, r.num_frames)


def test_round_trip_store_and_plain_zarr(stores: dict[str, str]) -> None:
    """Lossy within a PSNR bound through the store; a fresh interpreter importing only zarr reads the
    same pixels (the ``zarr.codecs`` entry point registers ``raydata.avif``)."""
    raw, got = frames(stores["raw"]), frames(stores["avif"])
    assert got.shape == raw.shape and got.dtype == np.uint8
    assert not np.array_equal(got, raw)  # really AV1, not silently raw
    assert psnr(got, raw) >= 35
    r = StoreReader(stores["avif"])
    assert r.cameras[CAM]["image_codec"] == "avif" and r.cameras[CAM]["avif_quality"] == 60
    assert array_codec(r.array(RGB)) == {"image_codec": "avif", "avif_quality": 60}
    code = ("import sys, zarr; a = zarr.open_group(sys.argv[1], mode='r')['data/cameras/agentview/rgb'];"
            "import numpy as np; print(int(a[0:80].astype(np.int64).sum()))")
    out = subprocess.run([sys.executable, "-c", code, stores["avif"]], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout) == int(got.astype(np.int64).sum())


def test_quality_option(stores: dict[str, str], tmp_path: Path) -> None:
    """Quality is recorded per array and trades bytes for PSNR; a quality out of 0..100 is one line."""
    raw = frames(stores["raw"])
    nbytes = {k: StoreReader(stores[k]).array(RGB).nbytes_stored() for k in ("avif", "avif90")}
    assert nbytes["avif"] < nbytes["avif90"]
    assert psnr(frames(stores["avif"]), raw) < psnr(frames(stores["avif90"]), raw)
    assert StoreReader(stores["avif90"]).cameras[CAM]["avif_quality"] == 90
    low, default, out = AvifCodec(quality=30), AvifCodec(), np.empty_like(raw[0])
    low.decode_into(low.encode_frame(raw[5]), out)
    assert len(low.encode_frame(raw[5])) < len(default.encode_frame(raw[5]))
    assert psnr(out, raw[5]) < psnr(frames(stores["avif"])[5], raw[5])
    with pytest.raises(StoreInputError, match=r"AVIF quality must be an integer in 0\.\.100, got 101"):
        StoreLayout(rgb_codec="avif", avif_quality=101).frame_codecs(RGB)
    from converters import ConvertOptions

    with pytest.raises(ConversionError, match=r"AVIF quality must be an integer in 0\.\.100, got -1"):
        ConvertOptions(image_codec="avif", avif_quality=-1)
    out = tmp_path / "never.zarr"
    result = CliRunner().invoke(main, ["convert", str(tmp_path), "-o", str(out), "--image-codec", "avif",
                                       "--avif-quality", "101"])
    assert result.exit_code == 2 and "--avif-quality" in result.output and "Traceback" not in result.output
    assert not out.exists()


def test_one_frame_reads_alone(stores: dict[str, str]) -> None:
    """Any single frame decodes from its own chunk (no neighbour, no seek): the batch reader's one-frame
    reads match the full decode, and the chunk bytes alone are an AVIF file any decoder reads."""
    import imagecodecs

    full = frames(stores["avif"])
    fast = FrameBatchReader(StoreReader(stores["avif"]).array(RGB))
    assert fast.fast and isinstance(fast.serializer, AvifCodec)
    for k in (79, 0, 63, 64, 17):  # across the full shard and the partial one, out of order
        np.testing.assert_array_equal(fast.read(np.array([k]))[0], full[k])
        chunk = fast.encoded(np.array([k]))[0][:-4]  # without its crc32c
        assert chunk[4:12] == b"ftypavif"
        np.testing.assert_array_equal(imagecodecs.avif_decode(chunk), full[k])


def test_missing_library_is_one_line(stores: dict[str, str]) -> None:
    """Without imagecodecs: reading names the array and the extra; writing fails before any array exists."""
    code = ("import sys; sys.modules['imagecodecs'] = None\n"
            "from raydata.errors import RaydataError\nfrom raydata.store import StoreReader, StoreLayout\n"
            "for step in ('read', 'write'):\n"
            "    try:\n"
            "        if step == 'read':\n"
            "            StoreReader(sys.argv[1]).read('data/cameras/agentview/rgb', 0, 2)\n"
            "        else:\n"
            "            StoreLayout(rgb_codec='avif').frame_codecs('data/cameras/agentview/rgb')\n"
            "    except RaydataError as exc:\n        print(exc)\n")
    out = subprocess.run([sys.executable, "-c", code, stores["avif"]], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    read, write = out.stdout.strip().splitlines()
    assert "data/cameras/agentview/rgb" in read and "install the raydata[avif] extra" in read
    assert write == "an avif camera array needs imagecodecs (with AVIF): install the raydata[avif] extra"


def test_validate_clean(stores: dict[str, str]) -> None:
    assert validate_store(stores["avif"]) == []


def _set_ispe(chunk: bytes, width: int, height: int) -> bytes:
    """``chunk`` with its ``ispe`` (image size) property rewritten: the header of a decompression bomb."""
    at = chunk.index(b"ispe") + 8  # box type, then 4 bytes of version and flags
    return chunk[:at] + struct.pack(">II", width, height) + chunk[at + 8:]


def test_corrupted_chunk_is_one_line(stores: dict[str, str], tmp_path: Path) -> None:
    """A flipped byte in a stored frame: validate names the frame, exit 1. A chunk whose header declares
    another size (a bomb) or that is not AVIF at all is refused before decoding, naming the codec."""
    url = tmp_path / "damaged.zarr"
    shutil.copytree(stores["avif"], url)
    fast = FrameBatchReader(StoreReader(str(url)).array(RGB))
    offset, nbytes = (int(v) for v in fast._indexes([0])[0][3])
    shard = url / "data/cameras/agentview/rgb/c/0/0/0/0"
    data = bytearray(shard.read_bytes())
    data[offset + nbytes // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    result = CliRunner().invoke(main, ["validate", str(url)])
    assert result.exit_code == 1 and "Traceback" not in result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "frame 3" in errors[0] and "rgb" in errors[0], result.output

    codec, out = AvifCodec(), np.empty((64, 64, 3), np.uint8)
    good = FrameBatchReader(StoreReader(stores["avif"]).array(RGB)).encoded(np.array([3]))[0][:-4]
    with pytest.raises(ValueError, match=r"raydata\.avif: chunk declares a 20000x20000x3 image.*64x64x3"):
        codec.decode_into(_set_ispe(good, 20000, 20000), out)
    for junk in (b"\x00" * 64, good[:40], b"\x00\x00\x00\x10ftypheic" + good[16:]):
        with pytest.raises(ValueError, match=r"^raydata\.avif: chunk is not"):
            codec.decode_into(junk, out)


def test_codec_options_round_trip() -> None:
    """The configuration in zarr.json rebuilds the same codec; bad options are refused by name."""
    c = AvifCodec(quality=45, speed=8, subsampling="444")
    assert AvifCodec.from_dict(c.to_dict()) == c
    assert zarr.registry.get_codec_class("raydata.avif") is AvifCodec
    for bad, message in (({"speed": 11}, "speed"), ({"subsampling": "422"}, "subsampling"),
                         ({"quality": 1.5}, "quality")):
        with pytest.raises(ValueError, match=message):
            AvifCodec(**bad)
    grey = np.tile(np.arange(64, dtype=np.uint8)[:, None, None] * 4, (1, 64, 1))
    back = np.empty_like(grey)
    c.decode_into(c.encode_frame(grey), back)
    assert psnr(back, grey) >= 35


def test_docs_snippet_reads_without_raydata(stores: dict[str, str]) -> None:
    """The avif reader in docs/format.md decodes an avif array with zarr + imagecodecs alone."""
    import re

    doc = (Path(__file__).resolve().parents[1] / "docs" / "format.md").read_text()
    start = doc.index("**Reading avif arrays without raydata.**")
    snippet = re.search(r"```python\n(.*?)```", doc[start:], re.S).group(1).replace('"dataset.zarr"', "sys.argv[1]")
    forget = ("import sys, zarr.registry as reg\n"
              "r = getattr(reg, '__codec_registries')['raydata.avif']; r.clear(); r.lazy_load_list.clear()\n")
    check = "\nassert not [m for m in sys.modules if m.startswith('raydata')]\nprint(rgb.astype(int).sum())\n"
    out = subprocess.run([sys.executable, "-c", forget + snippet + check, stores["avif"]],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.strip()) == int(frames(stores["avif"])[0:10].astype(int).sum())
