"""`raydata info`, `raydata validate`, `raydata rays` through the real CLI entry point."""

from __future__ import annotations

import json
import subprocess
import sys

import zarr
from click.testing import CliRunner
from store_fixtures import synthetic_episode

from raydata.cli import main
from raydata.store import StoreReader, StoreWriter


def _store(url: str) -> None:
    with StoreWriter(url, fps=20, world_frame="robot_base") as w:
        for i in range(2):
            w.append_episode(synthetic_episode(i))


def test_info_json(store_url: str) -> None:
    _store(store_url)
    result = CliRunner().invoke(main, ["info", store_url, "--json"])
    assert result.exit_code == 0, result.output
    d = json.loads(result.output)
    assert d["episodes"] == 2 and d["frames"] == StoreReader(store_url).num_frames
    assert d["cameras"]["front"]["calibration"] == {"method": "simulation"}
    assert d["cameras"]["raw"]["calibrated"] is False and d["cameras"]["raw"]["rays"] is None
    assert d["cameras"]["wrist"]["rays"] == [2, 3, 6]
    assert d["bytes_stored"] > 0 and d["tasks"] == ["lift", "stack"]
    human = CliRunner().invoke(main, ["info", store_url])
    assert human.exit_code == 0 and "uncalibr" in human.output


def test_validate_exit_codes_and_one_line_per_problem(store_url: str) -> None:
    _store(store_url)
    ok = CliRunner().invoke(main, ["validate", store_url])
    assert ok.exit_code == 0 and "valid" in ok.output
    root = zarr.open_group(store_url, mode="r+")
    poses = root["data/cameras/wrist/cam_from_world"][:]
    poses[3, :3, :3] *= 1.1
    root["data/cameras/wrist/cam_from_world"][:] = poses
    bad = CliRunner().invoke(main, ["validate", store_url, "--json"])
    assert bad.exit_code == 1
    problems = json.loads(bad.output)["problems"]
    assert any("cam_from_world: episode 0, frame 3" in p["where"] and "orthonormal" in p["message"] for p in problems)


def test_rays_recomputes_after_calibration_change(store_url: str) -> None:
    _store(store_url)
    root = zarr.open_group(store_url, mode="r+")
    K = root["data/cameras/front/intrinsics"][:]
    K[:, 0, 0] *= 1.05  # a new calibration: rays are now stale
    root["data/cameras/front/intrinsics"][:] = K
    assert CliRunner().invoke(main, ["validate", store_url]).exit_code == 1
    result = CliRunner().invoke(main, ["rays", store_url, "--patch-size", "8", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["frames_recomputed"] == {"front": StoreReader(store_url).num_frames,
                                                              "wrist": StoreReader(store_url).num_frames}
    assert CliRunner().invoke(main, ["validate", store_url]).exit_code == 0
    assert StoreReader(store_url).rays("wrist", 0, 1).shape == (1, 4, 6, 6)


def test_errors_are_one_line_without_traceback(tmp_path) -> None:
    proc = subprocess.run([sys.executable, "-m", "raydata", "info", str(tmp_path / "nope.zarr")],
                          capture_output=True, text=True)
    assert proc.returncode == 1
    assert proc.stderr.strip().count("\n") == 0 and "no zarr store here" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_help_everywhere() -> None:
    for cmd in (["--help"], ["info", "--help"], ["validate", "--help"], ["rays", "--help"], ["convert", "--help"]):
        result = CliRunner().invoke(main, cmd)
        assert result.exit_code == 0 and "Usage" in result.output
