"""Image codecs of camera arrays: round trips, plain-zarr reads, geometry untouched, mixed codecs, bad input."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from raydata.cli import main
from raydata.errors import ConversionError, StoreError, StoreInputError
from raydata.store import StoreLayout, StoreReader, StoreWriter, validate_store
from raydata.store import format as fmt
from raydata.store.codecs import FrameBatchReader, JpegCodec, PngCodec, array_codec, check_image_codec
from raydata.train.synthetic import make_store

CAMS = ("agentview", "sideview", "robot0_eye_in_hand")


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


@pytest.fixture(scope="module")
def stores(tmp_path_factory) -> dict[str, str]:
    """The same synthetic episodes (64x64, 2 x 40 frames: a full shard and a partial one) per codec."""
    root = tmp_path_factory.mktemp("codecs")
    return {c: make_store(root / f"{c}.zarr", episodes=2, frames=40, size=64, layout=StoreLayout(rgb_codec=c))
            for c in ("raw", "png", "jpeg")}


def test_round_trip_per_codec(stores: dict[str, str]) -> None:
    raw = StoreReader(stores["raw"])
    pixels = {cam: raw.read(fmt.camera_array(cam, "rgb"), 0, raw.num_frames) for cam in CAMS}
    for codec, url in stores.items():
        r = StoreReader(url)
        for cam in CAMS:
            got = r.read(fmt.camera_array(cam, "rgb"), 0, r.num_frames)
            assert got.shape == pixels[cam].shape and got.dtype == np.uint8
            if codec == "jpeg":
                assert psnr(got, pixels[cam]) >= 35, cam
                assert not np.array_equal(got, pixels[cam])  # really lossy: not silently raw
            else:
                np.testing.assert_array_equal(got, pixels[cam])
            assert r.cameras[cam]["image_codec"] == codec
            assert array_codec(r.array(fmt.camera_array(cam, "rgb")))["image_codec"] == codec
        if codec == "jpeg":
            assert r.cameras[CAMS[0]]["jpeg_quality"] == 90
    sizes = {c: StoreReader(u).array(fmt.camera_array(CAMS[0], "rgb")).nbytes_stored() for c, u in stores.items()}
    assert sizes["jpeg"] < sizes["raw"]


@settings(max_examples=25, deadline=None)
@given(h=st.integers(1, 40), w=st.integers(1, 40), grey=st.booleans(), seed=st.integers(0, 2**16))
def test_png_exact_and_jpeg_bounded_on_any_frame(h: int, w: int, grey: bool, seed: int) -> None:
    """Any size (odd, 1 pixel), RGB or grey: png is exact, jpeg q95 stays close on smooth content."""
    rng = np.random.default_rng(seed)
    c = 1 if grey else 3
    noise = rng.integers(0, 256, (h, w, c), dtype=np.uint8)
    out = np.empty_like(noise)
    png = PngCodec()
    png.decode_into(png.encode_frame(noise), out)
    np.testing.assert_array_equal(out, noise)
    yy, xx = np.mgrid[0:h, 0:w]
    smooth = np.repeat(((yy * 3 + xx * 2 + seed) % 200 + 20)[..., None], c, -1).astype(np.uint8)
    jpeg = JpegCodec(quality=95)
    jpeg.decode_into(jpeg.encode_frame(smooth), out)
    assert np.abs(out.astype(int) - smooth).mean() < 4


def test_batch_reader_matches_zarr_in_any_order(stores: dict[str, str]) -> None:
    """The streaming loader's reader returns what zarr returns, for frames across full and partial shards."""
    idx = np.array([79, 3, 64, 63, 0, 40, 3])
    for url in stores.values():
        r = StoreReader(url)
        for name in ("rgb", "rays"):
            array = r.array(fmt.camera_array(CAMS[1], name))
            fast = FrameBatchReader(array)
            # compact rays keep a whole shard per inner chunk: the reader falls back to zarr, same values
            assert fast.fast == (name == "rgb")
            np.testing.assert_array_equal(fast.read(idx), array[:][idx])


def test_plain_zarr_reads_after_installing_raydata(stores: dict[str, str]) -> None:
    """The entry points register the codecs: a fresh interpreter whose code imports only zarr reads the frames."""
    code = ("import sys, zarr; a = zarr.open_group(sys.argv[1], mode='r')['data/cameras/agentview/rgb'];"
            "print(a.shape, a[5].mean())")
    for codec in ("jpeg", "png"):
        out = subprocess.run([sys.executable, "-c", code, stores[codec]], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        expected = zarr.open_group(stores[codec], mode="r")["data/cameras/agentview/rgb"][5].mean()
        assert out.stdout.split(")")[-1].strip() == str(expected)


def test_geometry_and_rays_identical_across_codecs(stores: dict[str, str]) -> None:
    raw = StoreReader(stores["raw"])
    for codec in ("png", "jpeg"):
        r = StoreReader(stores[codec])
        for cam in CAMS:
            for name in ("intrinsics", "cam_from_world"):
                path = fmt.camera_array(cam, name)
                np.testing.assert_array_equal(r.lowdim(path), raw.lowdim(path))
            np.testing.assert_array_equal(r.rays(cam, 0, r.num_frames), raw.rays(cam, 0, raw.num_frames))
        np.testing.assert_array_equal(r.lowdim(fmt.ACTION), raw.lowdim(fmt.ACTION))
        assert validate_store(stores[codec]) == []


def test_mixed_codecs_per_camera(tmp_path: Path) -> None:
    layout = StoreLayout(rgb_codec="jpeg", camera_codecs=(("sideview", "png"), ("robot0_eye_in_hand", "raw")))
    url = make_store(tmp_path / "mixed.zarr", episodes=2, frames=20, size=32, layout=layout)
    raw = StoreReader(make_store(tmp_path / "raw.zarr", episodes=2, frames=20, size=32))
    r = StoreReader(url)
    assert {c: r.cameras[c]["image_codec"] for c in CAMS} == {"agentview": "jpeg", "sideview": "png",
                                                              "robot0_eye_in_hand": "raw"}
    for cam in ("sideview", "robot0_eye_in_hand"):
        np.testing.assert_array_equal(r.read(fmt.camera_array(cam, "rgb"), 0, 40),
                                      raw.read(fmt.camera_array(cam, "rgb"), 0, 40))
    assert validate_store(url) == []
    # a resumed store keeps each camera's codec, whatever the next writer's layout says
    episode = dataclasses.replace(raw.load_episode(1), source_id="again")
    with StoreWriter(url, layout=StoreLayout(rgb_codec="png")) as writer:
        writer.append_episode(episode)
    r = StoreReader(url)
    assert r.cameras["agentview"]["image_codec"] == "jpeg" and r.num_episodes == 3
    assert array_codec(r.array(fmt.camera_array("agentview", "rgb")))["image_codec"] == "jpeg"
    np.testing.assert_array_equal(r.read(fmt.camera_array("sideview", "rgb"), 40, 60),
                                  episode.frames.cameras["sideview"].rgb)
    runner = CliRunner()
    info = runner.invoke(main, ["info", url, "--json"])
    assert info.exit_code == 0, info.output
    cams = json.loads(info.output)["cameras"]
    assert cams["agentview"]["rgb_bytes"] < cams["robot0_eye_in_hand"]["rgb_bytes"]
    rays = runner.invoke(main, ["rays", url])
    assert rays.exit_code == 0, rays.output


@pytest.mark.parametrize("codec, quality, message", [
    ("webp", 90, "unknown image codec 'webp'; expected one of jpeg, png, avif, raw"),
    ("jpeg", 0, "JPEG quality must be an integer in 1..100, got 0"),
    ("jpeg", 101, "JPEG quality must be an integer in 1..100, got 101"),
])
def test_bad_codec_options_one_line(codec: str, quality: int, message: str) -> None:
    with pytest.raises(StoreInputError, match="^" + message.replace("(", r"\(").replace(".", r"\.") + "$"):
        check_image_codec(codec, quality)
    from converters import ConvertOptions

    with pytest.raises(ConversionError, match="image codec|JPEG quality"):
        ConvertOptions(image_codec=codec, jpeg_quality=quality)


@pytest.mark.parametrize("args", [["--image-codec", "webp"], ["--jpeg-quality", "0"], ["--jpeg-quality", "101"],
                                  ["--camera-codec", "wrist"], ["--camera-codec", "wrist=gif"]])
def test_convert_cli_refuses_bad_codec_options(args: list[str], tmp_path: Path) -> None:
    out = tmp_path / "never.zarr"
    result = CliRunner().invoke(main, ["convert", str(tmp_path), "-o", str(out), *args])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert not out.exists()


def test_unknown_codec_in_store_is_one_line(stores: dict[str, str], tmp_path: Path) -> None:
    """A store naming a codec this install lacks (a newer writer's) fails with one line, exit 1."""
    import shutil

    url = tmp_path / "future.zarr"
    shutil.copytree(stores["jpeg"], url)
    meta = url / "data/cameras/agentview/rgb/zarr.json"
    meta.write_text(meta.read_text().replace("raydata.jpeg", "raydata.webp"))
    for cmd in (["info", str(url)], ["validate", str(url)]):
        result = CliRunner().invoke(main, cmd)
        assert result.exit_code == (1 if cmd[0] == "validate" else 0), result.output  # info reports what it can
        assert "raydata.webp" in result.output and "upgrade raydata" in result.output
        assert "Traceback" not in result.output


def test_missing_codec_package_names_it(stores: dict[str, str]) -> None:
    """Without simplejpeg a jpeg array fails with one line naming the package to install."""
    code = ("import sys; sys.modules['simplejpeg'] = None\n"
            "from raydata.errors import StoreError\nfrom raydata.store import StoreReader\n"
            "r = StoreReader(sys.argv[1])\n"
            "try:\n    r.read('data/cameras/agentview/rgb', 0, 2)\n"
            "except StoreError as exc:\n    print(exc)\n")
    out = subprocess.run([sys.executable, "-c", code, stores["jpeg"]], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 1 and "jpeg camera array needs simplejpeg: pip install simplejpeg" in lines[0]
    assert "data/cameras/agentview/rgb" in lines[0]


def test_codec_refuses_non_frame_chunks(tmp_path: Path) -> None:
    with pytest.raises((ValueError, TypeError)):
        zarr.create_array(str(tmp_path / "x.zarr"), shape=(4, 8, 8, 3), chunks=(2, 8, 8, 3), dtype="uint8",
                          serializer=JpegCodec())[:] = 1
    with pytest.raises((ValueError, TypeError)):
        zarr.create_array(str(tmp_path / "y.zarr"), shape=(4, 8, 8, 3), chunks=(1, 8, 8, 3), dtype="float32",
                          serializer=JpegCodec())


def test_store_error_for_damaged_shard_index(stores: dict[str, str], tmp_path: Path) -> None:
    import shutil

    url = tmp_path / "damaged.zarr"
    shutil.copytree(stores["jpeg"], url)
    shard = url / "data/cameras/agentview/rgb/c/0/0/0/0"
    data = bytearray(shard.read_bytes())
    data[-10] ^= 0xFF  # inside the index
    shard.write_bytes(bytes(data))
    fast = FrameBatchReader(StoreReader(str(url)).array(fmt.camera_array("agentview", "rgb")))
    with pytest.raises(StoreError, match="damaged index"):
        fast.read(np.array([1, 2]))


def test_docs_snippet_reads_without_raydata(stores: dict[str, str]) -> None:
    """The reader in docs/format.md decodes jpeg and png arrays with zarr + OpenCV alone."""
    import re

    doc = (Path(__file__).resolve().parents[1] / "docs" / "format.md").read_text()
    start = doc.index("**Reading jpeg / png arrays without raydata.**")
    snippet = re.search(r"```python\n(.*?)```", doc[start:], re.S).group(1).replace('"dataset.zarr"', "sys.argv[1]")
    # forget the codecs installed raydata registered, as on a machine without raydata
    forget = ("import sys, zarr.registry as reg\nfor name in ('raydata.jpeg', 'raydata.png'):\n"
              "    r = getattr(reg, '__codec_registries')[name]; r.clear(); r.lazy_load_list.clear()\n")
    check = "\nassert not [m for m in sys.modules if m.startswith('raydata')]\nprint(rgb.astype(int).sum())\n"
    for codec in ("jpeg", "png"):
        out = subprocess.run([sys.executable, "-c", forget + snippet + check, stores[codec]],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        ours = StoreReader(stores[codec]).read(fmt.camera_array("agentview", "rgb"), 0, 10).astype(int)
        theirs = int(out.stdout.strip())
        assert abs(theirs - ours.sum()) <= ours.size * 0.02  # ±1 in a few pixels across decoders
        if codec == "png":
            assert theirs == ours.sum()
