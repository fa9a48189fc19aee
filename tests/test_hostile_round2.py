"""A hostile user's second pass over convert / merge / filter / export / sheet / view.

Each class is one failure class: the command must exit non-zero with one line naming the culprit,
no traceback, and leave every file that was there before exactly as it was.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
import ros_fixtures as F
from click.testing import CliRunner
from interop_fixtures import write_sim_like_store

from raydata.cli import main
from raydata.errors import one_line


def _snapshot(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` with its bytes (None for a directory, the target for a link)."""
    out: dict[str, bytes | None] = {}
    for p in sorted(root.rglob("*")):
        key = str(p.relative_to(root))
        if p.is_symlink():
            out[key] = str(p.readlink()).encode()
        elif p.is_dir():
            out[key] = None
        else:
            out[key] = p.read_bytes()
    return out


def _invoke(args: list[str]) -> tuple[int, str, BaseException | None]:
    result = CliRunner().invoke(main, args)
    unexpected = result.exception if not isinstance(result.exception, SystemExit) else None
    return result.exit_code, result.output, unexpected


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_sim_like_store(tmp_path_factory.mktemp("store") / "s.zarr", episodes=1, T=4)


class TestOutputTargets:
    """``-o`` naming a file, a path under a file, a directory of the user's files, or nothing:
    refused before anything is written (merge/filter once wrote dataset.json among the user's
    files, or into the current directory for ``-o ""``; a path under a file was a traceback)."""

    COMMANDS = {
        "merge": lambda s: ["merge", s],
        "filter": lambda s: ["filter", s, "--episodes", "0"],
        "export-lerobot": lambda s: ["export", s, "--format", "lerobot-v3"],
        "export-robomimic": lambda s: ["export", s, "--format", "robomimic"],
        "export-dp": lambda s: ["export", s, "--format", "diffusion-policy"],
        "sheet": lambda s: ["sheet", s],
        "view": lambda s: ["view", s],
    }
    TARGETS = {
        "existing-file": "mine.png",
        "under-a-file": "mine.png/out.png",
        "non-empty-dir": "mydir",
        "empty-string": "",
    }

    @pytest.mark.parametrize("target", list(TARGETS))
    @pytest.mark.parametrize("command", list(COMMANDS))
    def test_refused_in_one_line_and_nothing_changes(self, store: Path, tmp_path: Path, command: str, target: str,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
        if command in ("sheet", "view") and target == "empty-string":
            pytest.skip("click refuses an empty file name itself")
        if command == "filter":
            shutil.copytree(store, tmp_path / "in.zarr")
            src = str(tmp_path / "in.zarr")
            code, out, exc = _invoke(["merge", src, "-o", str(tmp_path / "ds")])
            assert code == 0, out
            src = str(tmp_path / "ds")
        else:
            src = str(store)
        (tmp_path / "mine.png").write_bytes(b"\x89PNG my holiday photo")
        (tmp_path / "mydir").mkdir()
        (tmp_path / "mydir" / "notes.txt").write_text("keep")
        monkeypatch.chdir(tmp_path)
        before = _snapshot(tmp_path)
        code, out, exc = _invoke([*self.COMMANDS[command](src), "-o", self.TARGETS[target]])
        assert exc is None, f"traceback: {exc!r}"
        assert code != 0, out
        assert "Traceback" not in out
        assert _snapshot(tmp_path) == before


class TestSheetFormat:
    """``sheet -o notes.txt`` raised matplotlib's ValueError as a traceback."""

    @pytest.mark.parametrize("name", ["sheet.txt", "sheet", "sheet.mcap"])
    def test_unknown_image_suffix_is_a_usage_error(self, store: Path, tmp_path: Path, name: str) -> None:
        code, out, exc = _invoke(["sheet", str(store), "-o", str(tmp_path / name)])
        assert exc is None and code == 2, out
        assert name in out and ".png" in out
        assert not (tmp_path / name).exists()


class TestMultiLineLibraryErrors:
    """A library's multi-line report (YAML's caret art from a damaged ROS 2 metadata.yaml) printed
    over eight lines; an error is one line."""

    def test_one_line_keeps_the_position(self) -> None:
        text = ("while parsing a flow sequence\n  in \"<unicode string>\", line 1, column 30:\n"
                "    x: [unterminated\n       ^ (line: 1)\nexpected ',' or ']'\n")
        assert one_line(text) == "while parsing a flow sequence (line 1, column 30)"
        assert one_line("plain") == "plain" and one_line("") == ""

    def test_damaged_bag_metadata_is_one_failed_line(self, tmp_path: Path) -> None:
        bag = F.write_recording("ros2_bag_sqlite3", tmp_path, "rec")
        (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [unterminated\n")
        code, out, exc = _invoke(["convert", str(bag), "-o", str(tmp_path / "o.zarr"), "--size", "32x32"])
        assert exc is None and code == 1, out
        failed = [line for line in out.splitlines() if line.startswith("failed ")]
        assert len(failed) == 1 and "metadata.yaml" in failed[0] and "line 1, column 30" in failed[0]
        assert "^" not in out and "<unicode string>" not in out
        assert not (tmp_path / "o.zarr").exists()


class TestEncoderRefusal:
    """An encoder refusing the requested rate (SVT-AV1 stops at 240 fps) raised av.ArgumentError as a
    traceback from inside the export; it is one line naming the video and the rate, and the
    half-written export is removed."""

    def test_rate_the_encoder_refuses(self, store: Path, tmp_path: Path) -> None:
        from raydata.interop.video import has_encoder

        if not has_encoder("libsvtav1"):
            pytest.skip("this PyAV has no libsvtav1")
        code, out, exc = _invoke(["export", str(store), "-o", str(tmp_path / "lr"), "--vcodec", "libsvtav1",
                                  "--fps", "100000"])
        assert exc is None and code == 1, out
        line = next(line for line in out.splitlines() if line.startswith("error:"))
        assert "libsvtav1" in line and "100000 fps" in line and "videos/observation.images." in line
        assert list(tmp_path.iterdir()) == []


class TestLeRobotMetadata:
    """A LeRobot dataset's info.json with a frame rate no clock can have (``1e300``, NaN, Infinity:
    accepted, timestamps from ``frame_index * 1e9 / fps``), or damaged / of another version (reported
    as "directory holds no recording that a converter recognises"): one failed line naming
    info.json and what is wrong, nothing written."""

    @pytest.fixture(scope="class")
    def dataset(self, tmp_path_factory: pytest.TempPathFactory) -> Path:
        pytest.importorskip("pyarrow")
        pytest.importorskip("av")
        from raydata.interop.lerobot import export_lerobot

        root = tmp_path_factory.mktemp("lerobot")
        store = write_sim_like_store(root / "s.zarr", episodes=1, T=4)
        export_lerobot(store, root / "lr", vcodec="h264")
        return root / "lr"

    DAMAGE = {  # name: (top-level key, value or None for "write no JSON", what the line must say)
        "fps-huge": ("fps", 1e300, "frame rate"),
        "fps-nan": ("fps", float("nan"), "frame rate"),
        "fps-inf": ("fps", float("inf"), "frame rate"),
        "version": ("codebase_version", "v9.9", "v9.9"),
        "not-json": ("", None, "JSON"),
    }

    @pytest.mark.parametrize("damage", list(DAMAGE))
    def test_one_failed_line_naming_info_json(self, dataset: Path, tmp_path: Path, damage: str) -> None:
        key, value, want = self.DAMAGE[damage]
        copy = tmp_path / "lr"
        shutil.copytree(dataset, copy)
        info = copy / "meta" / "info.json"
        meta = json.loads(info.read_text())
        if value is None:
            info.write_text("{" + info.read_text())
        else:
            meta[key] = value
            info.write_text(json.dumps(meta))  # NaN / Infinity as Python's json writes (and reads) them
        code, out, exc = _invoke(["convert", str(copy), "-o", str(tmp_path / "o.zarr")])
        assert exc is None and code == 1, out
        failed = [line for line in out.splitlines() if line.startswith("failed ")]
        assert len(failed) == 1 and "meta/info.json" in failed[0] and want in failed[0], out
        assert not (tmp_path / "o.zarr").exists()


class TestKilledExports:
    """A killed export left its ``.NAME.partial-*`` copy beside the output for ever (a rerun made a new
    one and finished): the next export to the same name removes those of ended processes on this
    host, and no other file (a live export's, another host's, the user's)."""

    FORMATS = {"lerobot-v3": ("lr", True), "robomimic": ("x.hdf5", False), "diffusion-policy": ("dp.zarr", True)}

    @pytest.mark.parametrize("fmt_name", list(FORMATS))
    def test_rerun_removes_what_a_killed_export_left(self, store: Path, tmp_path: Path, fmt_name: str) -> None:
        import socket
        import subprocess
        import sys

        if fmt_name == "lerobot-v3":
            pytest.importorskip("av")
        name, directory = self.FORMATS[fmt_name]
        ended = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                               text=True, check=True)
        dead, host = int(ended.stdout), socket.gethostname()
        stale = tmp_path / f".{name}.partial-{dead}@{host}-k1ll3d"
        if directory:
            stale.mkdir()
            (stale / "half.bin").write_bytes(b"\0" * 1000)
        else:
            stale.write_bytes(b"\0" * 1000)
        kept = [tmp_path / f".{name}.partial-{os.getpid()}@{host}-alive",
                tmp_path / f".{name}.partial-{dead}@elsewhere-x",
                tmp_path / f".{name}.partial-mine", tmp_path / f".{name}.partial.notes"]
        for path in kept:
            path.write_text("keep")
        args = ["export", str(store), "--format", fmt_name, "-o", str(tmp_path / name)]
        code, out, exc = _invoke(args + (["--vcodec", "h264"] if fmt_name == "lerobot-v3" else []))
        assert exc is None and code == 0, out
        assert not stale.exists()
        assert all(path.read_text() == "keep" for path in kept)
        assert (tmp_path / name).exists()


class TestCameraCodecNames:
    """``--camera-codec frnt=png`` (a camera no recording has) was ignored without a word: refused
    before anything is read when ``--cameras`` says which cameras exist, else a warning line (and
    an entry in ``--json``'s warnings) after the run."""

    def test_refused_when_cameras_are_named(self, tmp_path: Path) -> None:
        rec = F.write_recording("ros2_mcap", tmp_path, "rec")
        code, out, exc = _invoke(["convert", str(rec), "-o", str(tmp_path / "o.zarr"), "--size", "32x32",
                                  "--cameras", "front", "--camera-codec", "frnt=png"])
        assert exc is None and code == 1, out
        assert "frnt" in out and "--cameras" in out
        assert not (tmp_path / "o.zarr").exists()

    @pytest.mark.parametrize("as_json", [False, True])
    def test_warned_when_no_recording_has_the_camera(self, tmp_path: Path, as_json: bool) -> None:
        rec = F.write_recording("ros2_mcap", tmp_path, "rec")
        result = CliRunner().invoke(main, ["convert", str(rec), "-o", str(tmp_path / "o.zarr"), "--size", "32x32",
                                           "--camera-codec", "frnt=png", "--camera-codec", "wrist=png"]
                                    + (["--json"] if as_json else []))
        assert result.exit_code == 0, result.output
        warned = [line for line in result.output.splitlines() if "frnt" in line]
        assert warned and "not used" in warned[0] and not any("'wrist'" in line for line in warned)
        if as_json:
            summary = json.loads(result.stdout[result.stdout.index("{"):])
            assert any("frnt" in w for w in summary["warnings"])


class TestEpisodeSelections:
    """``--episodes 0-99999999999`` built the whole list (MemoryError traceback after eating the
    machine's memory); ``3-1`` or ``,`` exported an empty robomimic file with exit 0. Ranges are
    checked before they are expanded, and a selection of nothing is refused."""

    CASES = {"huge": "0-99999999999", "reversed": "3-1", "nothing": ",", "past-the-end": "0-7"}

    @pytest.mark.parametrize("spec", list(CASES))
    @pytest.mark.parametrize("command", ["export-robomimic", "export-dp", "filter"])
    def test_refused_in_one_line(self, tmp_path: Path, command: str, spec: str) -> None:
        src = write_sim_like_store(tmp_path / "s.zarr", episodes=2, T=4)
        if command == "filter":
            if spec == "nothing":
                pytest.skip("filter of nothing is refused as 'no episode matches' already")
            args = ["filter", str(src), "-o", str(tmp_path / "out")]
        else:
            fmt_name = "robomimic" if command == "export-robomimic" else "diffusion-policy"
            args = ["export", str(src), "--format", fmt_name, "-o", str(tmp_path / "out")]
        code, out, exc = _invoke([*args, "--episodes", self.CASES[spec]])
        assert exc is None and code == 1, out
        assert self.CASES[spec] in out or "out of range" in out
        assert not (tmp_path / "out").exists()


class TestSeeds:
    """``--seed -1`` (or 2**32) reached numpy's seeding as a ValueError traceback (``sim collect``,
    ``split``); every --seed is a click range now."""

    @pytest.mark.parametrize("seed", ["-1", str(2**32)])
    @pytest.mark.parametrize("command", [["sim", "collect", "Lift", "--episodes", "1", "-o", "x.zarr"],
                                         ["demo", "-o", "demo"], ["split", "ds", "--val", "0.5"],
                                         ["convert", "rec.mcap", "-o", "x.zarr", "--perturb"]])
    def test_out_of_range_seed_is_a_usage_error(self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                command: list[str], seed: str) -> None:
        monkeypatch.chdir(tmp_path)
        code, out, exc = _invoke([*command, "--seed", seed])
        assert exc is None and code == 2, out
        assert "--seed" in out and "4294967295" in out
        assert list(tmp_path.iterdir()) == []


class TestUrlOutputs:
    """``export/sheet/view -o s3://bucket/x`` wrote a local folder named ``s3:`` and said it had
    written the URL; these commands write local files only and say so."""

    @pytest.mark.parametrize("command", ["export-lerobot", "export-robomimic", "export-dp", "sheet", "view"])
    def test_refused_and_no_local_folder(self, store: Path, tmp_path: Path, command: str,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
        monkeypatch.chdir(tmp_path)
        code, out, exc = _invoke([*TestOutputTargets.COMMANDS[command](str(store)), "-o", "s3://bucket/out.png"])
        assert exc is None and code == 1, out
        assert "local" in out
        assert list(tmp_path.iterdir()) == []


class TestSizeAgainstPatch:
    """``--size 33x32`` with patch size 16 failed every recording alike, each after its pass 1 (and
    ``demo`` left ``demo.hdf5`` behind): refused once, before any input is read or output made."""

    @pytest.mark.parametrize("command", ["convert", "sim-collect", "demo"])
    def test_refused_once_before_anything(self, tmp_path: Path, command: str,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
        monkeypatch.chdir(tmp_path)
        if command == "convert":
            (tmp_path / "recs").mkdir()
            for name in ("a", "b"):
                F.write_recording("ros2_mcap", tmp_path / "recs", name)
            args = ["convert", "recs", "-o", "out.zarr"]
        elif command == "sim-collect":
            pytest.importorskip("robosuite")
            args = ["sim", "collect", "Lift", "--episodes", "1", "-o", "out.zarr"]
        else:
            pytest.importorskip("robosuite")
            args = ["demo", "-o", "out", "--episodes", "1"]
        before = _snapshot(tmp_path)
        code, out, exc = _invoke([*args, "--size", "33x32"])
        assert exc is None and code == 1, out
        assert "33x32" in out and "patch size 16" in out
        assert not any(line.startswith("failed ") for line in out.splitlines())
        assert _snapshot(tmp_path) == before
