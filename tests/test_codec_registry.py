"""The image codec table: a codec registered at run time or by an entry point is written, read, listed by
the CLI and validated like a built-in; a plugin that does not load is one line."""

from __future__ import annotations

from importlib import metadata
from pathlib import Path

import numpy as np
import pytest
import zlib_codec
from click.testing import CliRunner

from raydata.cli import main
from raydata.cli.common import ImageCodecChoice
from raydata.errors import StoreInputError
from raydata.store import StoreLayout, StoreReader, validate_store
from raydata.store import codec_registry as reg
from raydata.store import format as fmt
from raydata.store.codecs import BUILTIN_CODECS, FrameBatchReader, array_codec, check_image_codec
from raydata.train.synthetic import make_store

CAM = "agentview"


@pytest.fixture
def table(monkeypatch: pytest.MonkeyPatch) -> None:
    """A private copy of the table and of the plugin cache, so what a test registers leaves with it."""
    monkeypatch.setattr(reg, "_SPECS", dict(reg._SPECS))
    monkeypatch.setattr(reg, "_PLUGINS", {})
    monkeypatch.setattr(reg, "_LOADED", {})


def _plugins(monkeypatch: pytest.MonkeyPatch, **values: str) -> None:
    monkeypatch.setattr(reg, "_PLUGINS", {name: metadata.EntryPoint(name, value, reg.ENTRY_POINT_GROUP)
                                          for name, value in values.items()})


def test_builtins_are_rows_of_the_table() -> None:
    assert reg.image_codec_names()[:4] == ("jpeg", "png", "avif", "raw")
    assert [s.name for s in BUILTIN_CODECS] == ["jpeg", "png", "avif", "raw"]
    assert all(reg.image_codec_spec(s.name) is s for s in BUILTIN_CODECS)


def test_runtime_codec_writes_reads_validates(table: None, tmp_path: Path) -> None:
    reg.register_image_codec(zlib_codec.SPEC)
    with pytest.raises(StoreInputError, match="already registered"):
        reg.register_image_codec(zlib_codec.SPEC)
    raw = StoreReader(make_store(tmp_path / "raw.zarr", episodes=1, frames=20, size=32))
    url = make_store(tmp_path / "zlib.zarr", episodes=1, frames=20, size=32,
                     layout=StoreLayout(rgb_codec="raw", camera_codecs=((CAM, "zlib"),)))
    r = StoreReader(url)
    rgb = fmt.camera_array(CAM, "rgb")
    np.testing.assert_array_equal(r.read(rgb, 0, r.num_frames), raw.read(rgb, 0, raw.num_frames))
    assert r.cameras[CAM]["image_codec"] == "zlib" and r.cameras[CAM]["zlib_level"] == 6
    assert array_codec(r.array(rgb)) == {"image_codec": "zlib", "zlib_level": 6}
    assert r.cameras["sideview"]["image_codec"] == "raw"
    fast = FrameBatchReader(r.array(rgb))
    assert fast.fast and isinstance(fast.serializer, zlib_codec.ZlibFrameCodec)
    np.testing.assert_array_equal(fast.read(np.array([7, 3])), raw.read(rgb, 0, 20)[[7, 3]])
    # validate finds in it exactly what it finds in the same store written raw (nothing, once bindings settle)
    assert [str(p) for p in validate_store(url)] == [str(p) for p in validate_store(raw.url)]


def test_runtime_codec_in_cli_choices_and_help(table: None, tmp_path: Path) -> None:
    reg.register_image_codec(zlib_codec.SPEC)
    assert ImageCodecChoice().convert("zlib", None, None) == "zlib"
    for cmd in (["convert", "--help"], ["sim", "collect", "--help"]):
        out = CliRunner().invoke(main, cmd).output
        assert "[jpeg|png|avif|raw|zlib]" in out and "zlib (lossless, deflate)" in out, out
    assert check_image_codec("zlib", 90) == ("zlib", 90)
    from converters import ConvertOptions

    assert ConvertOptions(image_codec="jpeg", camera_codecs={CAM: "zlib"}).store_layout().codec_of(CAM) == "zlib"


def test_entry_point_codec_loads_lazily(table: None) -> None:
    _plugins(monkeypatch := pytest.MonkeyPatch(), zlib="zlib_codec:SPEC", zlib2="zlib_codec:plugin_spec")
    try:
        assert reg.image_codec_names() == ("jpeg", "png", "avif", "raw", "zlib", "zlib2")
        assert reg._LOADED == {}  # listed by name, not imported
        assert reg.image_codec_spec("zlib2").zarr_codec is zlib_codec.ZlibFrameCodec
        assert set(reg._LOADED) == {"zlib2"}
        assert ImageCodecChoice().convert("zlib", None, None) == "zlib"
    finally:
        monkeypatch.undo()


def test_broken_entry_point_is_one_line(table: None, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    _plugins(monkeypatch, broken="no_such_codec_package:SPEC", notaspec="zlib_codec:ZARR_NAME",
             misnamed="zlib_codec:SPEC")
    with pytest.raises(StoreInputError) as info:
        check_image_codec("broken", 90, "camera wrist")
    assert str(info.value) == ("camera wrist: image codec 'broken' (entry point raydata.image_codecs: "
                               "no_such_codec_package:SPEC) does not load: ModuleNotFoundError: No module named "
                               "'no_such_codec_package'")
    with pytest.raises(StoreInputError, match=r"^image codec 'notaspec' .* is a str, not an ImageCodecSpec$"):
        reg.image_codec_spec("notaspec")
    with pytest.raises(StoreInputError, match=r"^image codec 'misnamed' .* describes the codec 'zlib', not"):
        reg.image_codec_spec("misnamed")
    # the others still list and load; --help shows the codecs that load
    assert [s.name for s in reg.image_codec_specs()] == ["jpeg", "png", "avif", "raw"]
    assert "[jpeg|png|avif|raw|broken|misnamed|notaspec]" in CliRunner().invoke(main, ["convert", "--help"]).output
    src = tmp_path / "src"
    src.mkdir()
    out = tmp_path / "out.zarr"
    result = CliRunner().invoke(main, ["convert", str(src), "-o", str(out), "--image-codec", "broken"])
    assert result.exit_code != 0 and "Traceback" not in result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "does not load: ModuleNotFoundError" in lines[0], result.output
