"""`raydata info`, `raydata validate`, `raydata rays` through the real CLI entry point."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import zarr
from click.testing import CliRunner
from store_fixtures import synthetic_episode

from raydata.cli import main
from raydata.store import CameraFrames, CameraInfo, StoreReader, StoreWriter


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
    # A new calibration written through the store's writer (a bare zarr write would also break the chunk
    # bindings, which no rays recompute may repair): the rays are now stale.
    with StoreWriter(store_url, create=False) as writer:
        K = writer.root["data/cameras/front/intrinsics"][:]
        K[:, 0, 0] *= 1.05
        writer.root["data/cameras/front/intrinsics"][:] = K
        writer.write_attrs()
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


def _one_store(url: str) -> None:
    """One episode: ``front`` calibrated, ``konly`` with K but no pose (a camera_info without TF), ``raw`` neither."""
    ep = synthetic_episode(0)
    ep.frames.cameras["konly"] = CameraFrames(rgb=ep.frames.cameras["raw"].rgb,
                                              intrinsics=ep.frames.cameras["front"].intrinsics)
    # Provenance without a "method" key: info used to call such a camera "calibrated".
    ep.cameras["konly"] = CameraInfo(32, 48, calibration={"intrinsics": "camera_info /konly/info",
                                                          "extrinsics": "none"})
    with StoreWriter(url, fps=20) as w:
        w.append_episode(ep)


def test_calibration_labels_and_counts_agree_everywhere(tmp_path: Path) -> None:
    """info said `calibrated` for a camera with no pose while --json, convert, sheet and train said
    uncalibrated; one function (CameraMeta.calibration_label) now decides. Counts of one are singular."""
    url = str(tmp_path / "one.zarr")
    _one_store(url)
    d = json.loads(CliRunner().invoke(main, ["info", url, "--json"]).output)
    labels = {cam: c["calibration_status"] for cam, c in d["cameras"].items()}
    assert labels == {"front": "simulation", "wrist": "calibrated", "konly": "uncalibrated (no pose)",
                      "raw": "uncalibrated (no K, no pose)"}
    reader = StoreReader(url)
    assert {cam for cam, c in reader.cameras.items() if c["calibrated"]} == {"front", "wrist"}
    human = CliRunner().invoke(main, ["info", url])
    assert human.exit_code == 0, human.output
    rows = {line.split()[0]: line for line in human.output.splitlines() if line.split()[:1] in (["konly"], ["raw"])}
    assert "uncalibrated (no pose)" in rows["konly"] and "uncalibrated (no K, no pose)" in rows["raw"]
    assert "1 episode ·" in human.output and "episodes" not in human.output.splitlines()[1]
    with StoreWriter(url, create=False) as writer:  # one problem: a bad pose, its chunk bindings kept
        poses = writer.root["data/cameras/wrist/cam_from_world"][:]
        poses[3, :3, :3] *= 1.1
        writer.root["data/cameras/wrist/cam_from_world"][:] = poses
        writer.write_attrs()
    bad = CliRunner().invoke(main, ["validate", url, "--no-rays"])
    assert bad.exit_code == 1 and bad.output.strip().splitlines()[-1].endswith(": 1 error"), bad.output


def test_user_text_in_brackets_is_printed_verbatim(tmp_path: Path) -> None:
    """rich read `[binomial standard error of the pooled rate]` (eval --compare's table.md) and paths
    like `runs/[a]/x` as markup and printed nothing of them."""
    from raydata.cli.common import console

    with console.capture() as captured:
        console.print("Cells: mean [binomial standard error of the pooled rate].")
    assert captured.get().strip() == "Cells: mean [binomial standard error of the pooled rate]."
    url = str(tmp_path / "[run 1]" / "ds.zarr")
    _one_store(url)
    result = CliRunner().invoke(main, ["info", url])
    assert result.exit_code == 0 and result.output.splitlines()[0] == url, result.output


def test_narrow_terminal_and_pipes_name_a_failed_file_whole(tmp_path: Path) -> None:
    """At 80 columns the summary table cut source paths to `.../s...`, so a failed file could not be named."""
    deep = tmp_path / ("a_rather_long_folder_name_of_recordings_" * 3) / "session_2024_with_a_long_name"
    deep.mkdir(parents=True)
    bad = deep / "broken_recording.mcap"
    bad.write_bytes(b"not an mcap")
    # a narrow terminal, and a pipe (no terminal width at all: COLUMNS unset, which pytest-xdist sets to 80)
    for env in ({"COLUMNS": "80"}, {"COLUMNS": None}):
        result = CliRunner(env=env).invoke(main, ["convert", str(deep), "-o", str(tmp_path / "o.zarr")])
        assert result.exit_code == 1
        failed = [line for line in result.output.splitlines() if line.startswith("failed ")]
        assert failed and failed[0].startswith(f"failed {bad.resolve()}: "), result.output
        if env["COLUMNS"] is None:
            assert any(str(bad.resolve()) in line and "│ failed" in line for line in result.output.splitlines())
