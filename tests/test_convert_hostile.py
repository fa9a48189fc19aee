"""Hostile and broken inputs through the real ``raydata convert`` CLI, one class of failure per case.

Every case runs the command with a timeout (a FIFO must not hang it) and checks
what a user sees: exit status 1 (2 for a usage error), one error line per failing source naming it,
no traceback, and nothing changed outside the output path (the inputs' bytes and times, the
directory's listing).
"""

from __future__ import annotations

import os
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import ros_fixtures as F

TIMEOUT_S = 60

GOOD = "cameras:\n  front: {topic: /front/image/compressed, camera_info: /front/camera_info}\n"


@dataclass
class Case:
    """``make(dir) -> argv tail`` builds the hostile inputs inside ``dir``; ``want`` must be in the error line."""

    make: Callable[[Path], list[str]]
    want: str
    exit_code: int = 1
    errors: int = 1  # error lines expected (one per failing source)


def _rec(d: Path, name: str = "rec", **scene: object) -> Path:
    return F.write_recording("ros2_mcap", d, name, **scene)


def _recipe(text: str | bytes) -> Callable[[Path], list[str]]:
    def make(d: Path) -> list[str]:
        path = d / "recipe.yaml"
        path.write_bytes(text if isinstance(text, bytes) else text.encode())
        return [str(_rec(d)), "--recipe", str(path)]
    return make


def _events_rec(edit: Callable[[list[F.Event]], list[F.Event]], **scene: object) -> Callable[[Path], list[str]]:
    def make(d: Path) -> list[str]:
        return [str(F.write_ros2_mcap(d / "rec.mcap", edit(F.scene_events(**scene))))]
    return make


def _fifo(d: Path) -> list[str]:
    os.mkfifo(d / "pipe.mcap")
    return [str(d / "pipe.mcap")]


def _fifo_recipe(d: Path) -> list[str]:
    os.mkfifo(d / "recipe.yaml")
    return [str(_rec(d)), "--recipe", str(d / "recipe.yaml")]


def _fifo_calibration(d: Path) -> list[str]:
    os.mkfifo(d / "calib.yaml")
    return _recipe("cameras:\n  front: {topic: /front/image/compressed, calibration_file: calib.yaml}\n")(d)


def _loop(d: Path) -> list[str]:
    (d / "loop.mcap").symlink_to(d / "loop.mcap")
    return [str(d / "loop.mcap")]


def _loop_in_folder(d: Path) -> list[str]:
    folder = d / "recs"
    folder.mkdir()
    _rec(folder, "good")
    (folder / "loop.mcap").symlink_to(folder / "loop.mcap")
    os.mkfifo(folder / "pipe.bag")
    return [str(folder)]


def _bad_record_length(d: Path) -> list[str]:
    data = bytearray(_rec(d).read_bytes())
    os.remove(d / "rec.mcap")
    # Cut before the summary so the reader must walk the records, and give the first one an absurd length.
    cut = data[: len(data) // 2]
    cut[9:17] = struct.pack("<Q", 6793597239231019756)
    (d / "bad.mcap").write_bytes(bytes(cut))
    return [str(d / "bad.mcap")]


def _truncated_bag(d: Path) -> list[str]:
    bag = F.write_recording("ros1_bag", d, "whole")
    (d / "cut.bag").write_bytes(bag.read_bytes()[: bag.stat().st_size // 2])
    bag.unlink()
    return [str(d / "cut.bag")]


def _truncated_bag_dir(d: Path) -> list[str]:
    bag = F.write_recording("ros2_bag_sqlite3", d, "bag")
    db3 = next(bag.glob("*.db3"))
    db3.write_bytes(db3.read_bytes()[:1000])
    return [str(bag)]


def _bag_part(name: str) -> Callable[[Path], list[str]]:
    def make(d: Path) -> list[str]:
        bag = F.write_recording("ros2_bag_sqlite3", d, "bag")
        return [str(bag / name) if name != "db3" else str(next(bag.glob("*.db3")))]
    return make


def _stray_db3(d: Path) -> list[str]:
    folder = d / "recs"
    folder.mkdir()
    _rec(folder, "good")
    bag = F.write_recording("ros2_bag_sqlite3", d, "bag")
    db3 = next(bag.glob("*.db3"))
    (folder / db3.name).write_bytes(db3.read_bytes())  # without its metadata.yaml
    return [str(folder)]


def _named_topics(topic: str) -> Callable[[list[F.Event]], list[F.Event]]:
    def edit(events: list[F.Event]) -> list[F.Event]:
        return [F.Event(topic, e.kind, e.t_ns, e.data) if e.topic == "/front/image/compressed" else e
                for e in events if e.topic != "/wrist/image_raw"]
    return edit


def _one_stamp(events: list[F.Event]) -> list[F.Event]:
    return [F.Event(e.topic, e.kind, e.t_ns, {**e.data, "stamp": F.T0}) if e.kind == "png" else e
            for e in events if e.topic != "/wrist/image_raw"]


def _joints_change(events: list[F.Event]) -> list[F.Event]:
    out, seen = [], 0
    for e in events:
        if e.topic == "/leader/joint_states":
            seen += 1
            if seen == 30:
                e = F.Event(e.topic, e.kind, e.t_ns, {"names": ("j1", "j2"), "position": e.data["position"][:2]})
        out.append(e)
    return out


ALIAS_BOMB = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{chr(98 + i)}: &{chr(98 + i)} [*{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, "
    f"*{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}]\n"
    for i in range(8)) + "task: *i\n"

CASES = {
    # recipe values
    "recipe_fps_inf": Case(_recipe("fps: .inf\n"), "recipe key fps"),
    "recipe_fps_huge": Case(_recipe("fps: 1e300\n"), "recipe key fps"),
    "recipe_fps_bool": Case(_recipe("fps: true\n"), "recipe key fps"),
    "recipe_fps_float_huge": Case(_recipe("fps: 1.0e+300\n"), "recipe key fps"),
    "recipe_list_for_time_source": Case(_recipe("time_source: [log]\n"), "recipe key time_source: expected a string"),
    "recipe_tolerance_inf": Case(_recipe("sync_tolerance_ms: .inf\n"), "recipe key sync_tolerance_ms"),
    "recipe_gap_nan": Case(_recipe("episodes: {split_gap_s: .nan}\n"), "recipe key episodes.split_gap_s"),
    "recipe_list_for_world": Case(_recipe("world_frame: [a, b]\n"), "recipe key world_frame: expected a string"),
    "recipe_list_for_topic": Case(_recipe("cameras:\n  front: {topic: [/front/image/compressed]}\n"),
                                  "recipe key cameras.front.topic: expected a string"),
    "recipe_map_for_task": Case(_recipe("task: {a: 1}\n"), "recipe key task: expected a string"),
    "recipe_joints_not_list": Case(_recipe("action: [{topic: /leader/joint_states, joints: j1}]\n"),
                                   "recipe key action[0].joints"),
    "recipe_extrinsics_inf": Case(_recipe(GOOD.rstrip("}\n") + ", extrinsics: {parent: base, xyz: [.inf, 0, 0], "
                                          "quat_xyzw: [0, 0, 0, 1]}}\n"), "extrinsics.xyz: expected finite numbers"),
    "recipe_binary": Case(_recipe(b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe" + bytes(range(256))), "binary"),
    "recipe_alias_bomb": Case(_recipe(ALIAS_BOMB), "expands to more than"),
    "recipe_deep_nesting": Case(_recipe("[" * 5000 + "]" * 5000), "recipe"),
    "recipe_too_large": Case(_recipe("# " + "x" * (2 << 20) + "\n"), "larger than"),
    "recipe_python_tag": Case(_recipe("task: !!python/object/apply:os.system ['touch pwned']\n"), "cannot read recipe"),
    "recipe_fifo": Case(_fifo_recipe, "FIFO"),
    "calibration_file_fifo": Case(_fifo_calibration, "calibration_file"),
    # names that would become array paths
    "recipe_camera_dotdot": Case(_recipe("cameras:\n  '..': {topic: /front/image/compressed}\n"),
                                 "cannot name store arrays"),
    "recipe_camera_slash": Case(_recipe("cameras:\n  a/b: {topic: /front/image/compressed}\n"),
                                "cannot name store arrays"),
    "recipe_camera_empty": Case(_recipe("cameras:\n  '': {topic: /front/image/compressed}\n"),
                                "cannot name store arrays"),
    "recipe_camera_dot": Case(_recipe("cameras:\n  '.': {topic: /front/image/compressed}\n"),
                              "cannot name store arrays"),
    "recipe_state_slash": Case(_recipe(GOOD + "state:\n  x/y: /follower/joint_states\n"), "cannot name store arrays"),
    "topic_dotdot": Case(_events_rec(_named_topics("/..")), "cannot name store arrays"),
    "topic_dot_image": Case(_events_rec(_named_topics("/./image")), "cannot name store arrays"),
    # CLI values
    "fps_nan": Case(lambda d: [str(_rec(d)), "--fps", "nan"], "frame rate"),
    "fps_inf": Case(lambda d: [str(_rec(d)), "--fps", "inf"], "frame rate"),
    "fps_1e12": Case(lambda d: [str(_rec(d)), "--fps", "1e12"], "frame rate"),
    "size_huge": Case(lambda d: [str(_rec(d)), "--size", "100000x100000"], "image size"),
    # recordings
    "one_stamp": Case(_events_rec(_one_stamp), "share one timestamp"),
    "joints_change": Case(_events_rec(_joints_change), "/leader/joint_states: the joints changed at"),
    "bad_record_length": Case(_bad_record_length, "truncated or corrupt near byte"),
    "truncated_bag": Case(_truncated_bag, "truncated or corrupt"),
    "truncated_bag_directory": Case(_truncated_bag_dir, "truncated or corrupt"),
    "reference_not_converted": Case(lambda d: _recipe(RECIPE_TWO)(d) + ["--cameras", "wrist"],
                                    "reference_camera 'front' is not among the cameras converted"),
    # paths
    "fifo": Case(_fifo, "FIFO"),
    "symlink_loop": Case(_loop, "symlink loop"),
    "missing": Case(lambda d: [str(d / "absent.mcap")], "no such file or directory"),
    "folder_with_loop_and_fifo": Case(_loop_in_folder, "", errors=2),
    "db3_file": Case(_bag_part("db3"), "pass the bag directory"),
    "metadata_yaml": Case(_bag_part("metadata.yaml"), "pass the bag directory"),
    "folder_with_stray_db3": Case(_stray_db3, "has no metadata.yaml"),
}

RECIPE_TWO = ("reference_camera: front\ncameras:\n  front: {topic: /front/image/compressed}\n"
              "  wrist: {topic: /wrist/image_raw}\n")


def _snapshot(d: Path, out: Path) -> dict[str, tuple[int, int, bytes]]:
    """Every entry under ``d`` but the output store: size, mtime and (for files) the bytes."""
    snap = {}
    for root, dirs, files in os.walk(d, followlinks=False):
        for name in dirs + files:
            p = Path(root) / name
            if p == out or out in p.parents:
                continue
            st = p.lstat()
            data = p.read_bytes() if p.is_file() and not p.is_symlink() and not p.is_fifo() else b""
            snap[str(p)] = (st.st_size, st.st_mtime_ns, data)
    return snap


@dataclass
class _Result:
    returncode: int
    stdout: str
    stderr: str


def _run(args: list[str], cwd: Path) -> _Result:
    """The CLI in this process (a child interpreter per case would cost seconds of imports each);
    a hang is caught by the test's timeout (pytest-timeout's signal method interrupts a blocked open)."""
    from click.testing import CliRunner

    from raydata.cli import main

    old = Path.cwd()
    os.chdir(cwd)
    try:
        res = CliRunner().invoke(main, args, env={"COLUMNS": "200"})
    finally:
        os.chdir(old)
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        import traceback

        raise AssertionError("".join(traceback.format_exception(res.exception)))
    return _Result(res.exit_code, res.stdout, res.stderr)


@pytest.mark.timeout(TIMEOUT_S)
@pytest.mark.parametrize("name", sorted(CASES))
def test_hostile_input_is_one_line_and_touches_nothing(tmp_path: Path, name: str) -> None:
    case = CASES[name]
    inputs = tmp_path / "in"
    inputs.mkdir()
    tail = case.make(inputs)
    if "--size" not in tail:
        tail += ["--size", "32x32"]
    out = tmp_path / "out" / "o.zarr"
    before = _snapshot(inputs, out)
    res = _run(["convert", *tail, "-o", str(out)], tmp_path)
    text = res.stdout + res.stderr
    assert res.returncode == case.exit_code, text
    assert "Traceback" not in text and "Error:" not in text.replace("error:", ""), text
    lines = [line for line in res.stderr.splitlines() if line.startswith(("failed ", "error: "))]
    assert len(lines) == case.errors, text
    assert all(case.want in line for line in lines[:1]), text
    assert _snapshot(inputs, out) == before  # the pwned file of the python tag would show here too
    assert not (tmp_path / "pwned").exists()


def test_error_line_names_the_source_once(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 64)
    res = _run(["convert", str(bad), "-o", str(tmp_path / "o.zarr")], tmp_path)
    line = next(line for line in res.stderr.splitlines() if line.startswith("failed "))
    assert line.count(str(bad)) == 1, line


def test_static_tf_over_dynamic_edge_keeps_the_motion(tmp_path: Path) -> None:
    """A /tf_static message for an edge /tf also publishes (same parent) used to replace its samples
    and drop every frame; the dynamic samples win and the wrist camera moves as recorded."""
    def edit(events: list[F.Event]) -> list[F.Event]:
        extra = F.Event("/tf_static", "tf", F.T0 + 1, {"transforms": [("base", "ee", F.T0, F.base_from_ee(0.0))]})
        return sorted([*events, extra], key=lambda e: e.t_ns)

    rec = F.write_ros2_mcap(tmp_path / "r.mcap", edit(F.scene_events()))
    from converters import ConvertOptions
    from raydata.convert import convert
    from raydata.store import StoreReader
    from raydata.store import format as fmt

    out = str(tmp_path / "o.zarr")
    summary = convert([rec], out, ConvertOptions(size=(32, 32)))
    assert not summary.failed, summary.failed[0].error
    r = StoreReader(out)
    assert r.num_frames == F.N_IMAGES
    t_s = (r.lowdim(fmt.TIMESTAMP) - F.T0) / 1e9
    np.testing.assert_allclose(r.lowdim(fmt.camera_array("wrist", "cam_from_world")),
                               F.wrist_cam_from_world(t_s + 0.002),
                               atol=1e-6)


def test_wide_image_crop_warns(tmp_path: Path) -> None:
    """64x2048 images centre-cropped to 256x256 keep 3 % of their width: the run says so."""
    def edit(events: list[F.Event]) -> list[F.Event]:
        wide = np.zeros((64, 2048, 3), np.uint8)
        return [F.Event(e.topic, e.kind, e.t_ns, {**e.data, "rgb": wide}) for e in events
                if e.kind == "png" or e.kind not in ("raw", "info")]

    rec = F.write_ros2_mcap(tmp_path / "r.mcap", edit(F.scene_events()))
    res = _run(["convert", str(rec), "-o", str(tmp_path / "o.zarr"), "--size", "256x256"], tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    warning = next(line for line in res.stderr.splitlines() if line.startswith("warning "))
    assert "keeps 3% of the width" in warning and "enlarged 4.0x" in warning, warning


@pytest.mark.timeout(TIMEOUT_S)
@pytest.mark.parametrize("name,exit_code,want", [
    ("fifo", 1, "FIFO"), ("symlink_loop", 1, "symlink loop"), ("missing", 1, "no such file or directory"),
    ("bad_record_length", 1, "truncated or corrupt"),
    ("db3_file", 1, "pass the bag directory"), ("truncated_bag", 1, "truncated or corrupt"),
])
def test_inspect_of_hostile_input_is_one_line(tmp_path: Path, name: str, exit_code: int, want: str) -> None:
    inputs = tmp_path / "in"
    inputs.mkdir()
    path = CASES[name].make(inputs)[0]
    before = _snapshot(inputs, tmp_path / "none")
    res = _run(["inspect", path], tmp_path)
    assert res.returncode == exit_code, res.stdout + res.stderr
    errors = [line for line in res.stderr.splitlines() if line.lower().startswith("error")]
    assert len(errors) == 1 and want in res.stderr, res.stderr
    assert "Traceback" not in res.stdout + res.stderr
    assert _snapshot(inputs, tmp_path / "none") == before
