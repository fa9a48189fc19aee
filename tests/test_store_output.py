"""One store output spec (StoreOutput) behind convert, sim collect, demo and the synthetic generator."""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from converters import ConvertOptions
from converters.ros import RosOptions
from raydata.cli import main
from raydata.convert import ExecutorOptions, convert
from raydata.errors import ConversionError, StoreInputError
from raydata.sim.errors import SimError
from raydata.sim.options import DEFAULT_RENDER_SIZE, collection_output
from raydata.store import StoreLayout, StoreReader
from raydata.store import format as fmt
from raydata.store.codecs import array_codec
from raydata.store.output import DEFAULT_PATCH_SIZE, StoreOutput
from raydata.train.synthetic import HAND_CAMERA, make_store


def test_layout_derives_from_the_output_and_shares_its_defaults() -> None:
    output = StoreOutput(size=(64, 64), image_codec="png", jpeg_quality=80, camera_codecs={"wrist": "raw", "a": "jpeg"},
                         frames_per_shard=8)
    layout = StoreLayout.from_output(output)
    assert (layout.rgb_codec, layout.jpeg_quality, layout.frames_per_shard) == ("png", 80, 8)
    assert layout.camera_codecs == (("a", "jpeg"), ("wrist", "raw")) == output.camera_codecs
    assert layout.codec_of("wrist") == output.codec_of("wrist") == "raw"
    bare, spec = StoreLayout(), StoreOutput()
    assert (bare.jpeg_quality, bare.avif_quality, bare.frames_per_shard) == (
        spec.jpeg_quality, spec.avif_quality, spec.frames_per_shard)
    assert bare.rgb_codec == "raw" and spec.image_codec == "jpeg"  # the bare writer keeps pixels; commands encode


@pytest.mark.parametrize("kwargs,match", [
    ({"size": (60, 64)}, "not divisible by patch size 16"),
    ({"patch_size": 0}, "patch_size must be a positive integer"),
    ({"image_codec": "gif"}, "unknown image codec 'gif'"),
    ({"camera_codecs": {"wrist": "gif"}}, "camera wrist: unknown image codec 'gif'"),
    ({"jpeg_quality": 101}, "JPEG quality must be an integer in 1..100"),
    ({"camera_codecs": "wrist=png"}, "camera_codecs must map camera names to codecs"),
])
def test_bad_output_is_one_line(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(StoreInputError, match=match):
        StoreOutput(**kwargs)  # type: ignore[arg-type]


def test_convert_options_compose_the_output_and_the_formats_options(tmp_path: Path) -> None:
    old = ConvertOptions(size=(32, 32), patch_size=8, image_codec="png", camera_codecs={"wrist": "raw"},
                         recipe=str(tmp_path / "r.yaml"), cameras=["wrist"])
    assert old.output == StoreOutput(size=(32, 32), patch_size=8, image_codec="png", camera_codecs=(("wrist", "raw"),))
    assert (old.size, old.patch_size, old.recipe) == ((32, 32), 8, tmp_path / "r.yaml")
    assert old.format_options(RosOptions) == RosOptions(recipe=tmp_path / "r.yaml")
    assert old.store_layout() == StoreLayout.from_output(old.output)
    assert pickle.loads(pickle.dumps(old)) == old  # options travel to worker processes
    new = ConvertOptions(output=old.output, cameras=["wrist"], formats=[RosOptions(recipe=tmp_path / "r.yaml")])
    assert new == old
    assert ConvertOptions().format_options(RosOptions) == RosOptions() and ConvertOptions().recipe is None
    with pytest.raises(ConversionError, match="as output= or as size=, not both"):
        ConvertOptions(output=StoreOutput(), size=(32, 32))
    with pytest.raises(ConversionError, match="RosOptions given twice"):
        ConvertOptions(recipe="r.yaml", formats=[RosOptions()])
    with pytest.raises(ConversionError, match="not divisible by patch size 16"):  # still a ConversionError
        ConvertOptions(size=(20, 20))
    with pytest.raises(ConversionError, match="--camera-codec front: not one of the cameras chosen"):
        ConvertOptions(output=StoreOutput(camera_codecs={"front": "png"}), cameras=["wrist"])


def test_the_converter_interface_imports_no_simulator_options() -> None:
    code = "import sys, converters.base; assert not [m for m in sys.modules if m.startswith('raydata.sim')], 'sim'"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_executor_options_are_checked_once() -> None:
    with pytest.raises(ConversionError, match="unknown executor 'dask'"):
        ExecutorOptions("dask")
    assert ExecutorOptions(workers=2).parallel and not ExecutorOptions().parallel
    with pytest.raises(ConversionError, match="in the ExecutorOptions, not beside it"):
        convert([], "x.zarr", ConvertOptions(), executor=ExecutorOptions(), workers=2)


def test_collection_output_takes_a_spec_or_the_old_keywords() -> None:
    cams = ("agentview", HAND_CAMERA)
    assert collection_output(None, cams) == StoreOutput(size=DEFAULT_RENDER_SIZE)
    assert collection_output(StoreOutput(patch_size=8), cams).size == DEFAULT_RENDER_SIZE
    assert collection_output(None, cams, size=(64, 64), image_codec="png") == StoreOutput(size=(64, 64),
                                                                                          image_codec="png")
    with pytest.raises(SimError, match="not both"):
        collection_output(StoreOutput(), cams, size=(64, 64))
    with pytest.raises(SimError, match="not divisible by patch size 16"):  # a SimError, as collect always raised
        collection_output(None, cams, size=(60, 60))
    with pytest.raises(SimError, match="--camera-codec wrist: not one of the cameras rendered"):
        collection_output(StoreOutput(camera_codecs={"wrist": "png"}), cams)


def test_synthetic_stores_take_the_output_spec(tmp_path: Path) -> None:
    output = StoreOutput(size=(32, 32), patch_size=8, image_codec="png", camera_codecs={HAND_CAMERA: "raw"})
    r = StoreReader(make_store(tmp_path / "s.zarr", episodes=1, frames=4, output=output))
    assert {c: array_codec(r.array(fmt.camera_array(c, "rgb")))["image_codec"] for c in ("agentview", HAND_CAMERA)} \
        == {"agentview": "png", HAND_CAMERA: "raw"}
    assert r.rays("agentview", 0, 1).shape[1:3] == (4, 4)
    with pytest.raises(StoreInputError, match="not both"):
        make_store(tmp_path / "t.zarr", output=output, size=32)
    assert DEFAULT_PATCH_SIZE == 16


@pytest.mark.parametrize("command", [["sim", "collect", "Lift"], ["demo"]])
def test_sim_commands_take_a_per_camera_codec(command: list[str], tmp_path: Path) -> None:
    assert "--camera-codec" in CliRunner().invoke(main, [*command, "--help"]).output
    result = CliRunner().invoke(main, [*command, "-o", str(tmp_path / "x"), "--camera-codec", "wrist=png"])
    assert result.exit_code == 1, result.output
    assert "--camera-codec wrist: not one of the cameras rendered (agentview, sideview, robot0_eye_in_hand)" \
        in result.output
    assert not (tmp_path / "x").exists()  # refused before anything was written
    bad = CliRunner().invoke(main, [*command, "-o", str(tmp_path / "x"), "--camera-codec", "wrist=gif"])
    assert bad.exit_code == 2 and "wrist=gif" in bad.output


@pytest.mark.slow
def test_sim_collect_stores_each_cameras_codec(tmp_path: Path) -> None:
    pytest.importorskip("mujoco")
    pytest.importorskip("robosuite")
    out = tmp_path / "lift.zarr"
    result = CliRunner().invoke(main, ["sim", "collect", "Lift", "--episodes", "1", "-o", str(out), "--size", "32x32",
                                       "--cameras", f"agentview,{HAND_CAMERA}", "--camera-codec", f"{HAND_CAMERA}=png",
                                       "--max-attempts", "2"])
    assert result.exit_code == 0, result.output
    r = StoreReader(out)
    assert {c: array_codec(r.array(fmt.camera_array(c, "rgb")))["image_codec"] for c in ("agentview", HAND_CAMERA)} \
        == {"agentview": "jpeg", HAND_CAMERA: "png"}
