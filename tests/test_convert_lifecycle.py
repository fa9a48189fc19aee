"""What a conversion run holds and reads: open recordings, repeated reads, converter instances, plans."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import ros_fixtures as F

import converters.registry as registry
import converters.ros.converter as ros_converter
from converters import ConvertOptions, Source, available_converters, converter_for, converter_named
from converters.ros.sources import McapRecording, RosbagsRecording
from raydata.convert import Plan, convert, plan_sources
from raydata.store import StoreReader

SIZE = (32, 32)
WRIST_ONLY = "cameras:\n  wrist: {topic: /wrist/image_raw}\n"

pytestmark = pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc/self/fd to count open files")


def open_fds(path: Path) -> int:
    """File descriptors of this process open on ``path`` or on a file inside it (a bag directory)."""
    target = str(path.resolve())
    n = 0
    for fd in os.listdir("/proc/self/fd"):
        try:
            link = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:  # the descriptor listdir itself used, closed meanwhile
            continue
        n += link == target or link.startswith(target + os.sep)
    return n


# -- the recording's lifetime ------------------------------------------------------------------------------


@pytest.fixture(params=["ros2_mcap", "ros1_bag", "ros2_bag_sqlite3"])
def rec(request: pytest.FixtureRequest, tmp_path: Path) -> Path:
    return F.write_recording(request.param, tmp_path)


def _source(path: Path) -> Source:
    return converter_for(path).sources(path, ConvertOptions(size=SIZE))[0]


def test_stream_owns_the_recording_until_closed(rec: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("converters.ros.converter.BATCH_FRAMES", 5)
    conv, source = converter_for(rec), _source(rec)
    assert open_fds(rec) == 0
    never_read = conv.convert(source, ConvertOptions(size=SIZE)).frames
    assert open_fds(rec) >= 1  # planned, pass 2 still to come: the file stays open for it
    never_read.close()  # the generator never started: closing must still close the file
    assert open_fds(rec) == 0
    partly_read = conv.convert(source, ConvertOptions(size=SIZE)).frames
    batches = iter(partly_read)
    assert len(next(batches)) == 5
    partly_read.close()
    assert open_fds(rec) == 0
    partly_read.close()  # idempotent
    fully_read = conv.convert(source, ConvertOptions(size=SIZE)).frames
    assert sum(len(b) for b in fully_read) == F.N_IMAGES
    fully_read.close()
    assert open_fds(rec) == 0


def test_failed_planning_closes_the_recording(tmp_path: Path) -> None:
    rec = F.write_ros2_mcap(tmp_path / "r.mcap", [e for e in F.scene_events() if e.topic != "/tf_static"])
    summary = convert([rec], str(tmp_path / "o.zarr"), ConvertOptions(size=SIZE, world_frame="base"))
    assert summary.failed and "front_optical" in (summary.failed[0].error or "")
    assert open_fds(rec) == 0


@pytest.mark.parametrize("fail_at", [0, 5], ids=["before-first-batch", "mid-stream"])
def test_runner_closes_recordings_whatever_happens(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                   fail_at: int) -> None:
    """A consumer failing after ``fail_at`` frames (here the progress callback: the episode was
    planned but never read, or read partly) still leaves no recording open; the next one converts."""
    monkeypatch.setattr("converters.ros.converter.BATCH_FRAMES", 5)
    recs = [F.write_recording("ros2_mcap", tmp_path, "a"), F.write_recording("ros1_bag", tmp_path, "b")]

    def on_frames(source: Source, frames: int, total: int | None) -> None:
        if Path(source.id).name == "a.mcap" and frames == fail_at:
            raise RuntimeError("display went away")

    summary = convert(recs, str(tmp_path / "o.zarr"), ConvertOptions(size=SIZE), on_frames=on_frames)
    assert [r.status for r in summary.results] == ["failed", "converted"]
    assert "display went away" in (summary.failed[0].error or "")
    assert [open_fds(r) for r in recs] == [0, 0]


def test_parallel_workers_close_recordings(tmp_path: Path) -> None:
    recs = [F.write_recording("ros2_mcap", tmp_path, n) for n in "ab"]
    summary = convert(recs, str(tmp_path / "o.zarr"), ConvertOptions(size=SIZE), workers=2)
    assert [r.status for r in summary.results] == ["converted", "converted"]
    assert [open_fds(r) for r in recs] == [0, 0]


# -- split recordings: pass 1 and the recipe read once -------------------------------------------------------


@pytest.fixture
def reads(monkeypatch: pytest.MonkeyPatch) -> dict[str, int]:
    """Counts of real message reads (per ``messages()`` call) and recipe parses, from a cold cache."""
    counts = {"messages": 0, "recipes": 0}
    ros_converter._PASS_ONE.clear()
    ros_converter._parsed_recipe.cache_clear()
    for cls in (McapRecording, RosbagsRecording):
        real_messages = cls.messages

        def counted(self: Any, topics: Any, real: Any = real_messages) -> Iterator[Any]:
            counts["messages"] += 1
            return real(self, topics)

        monkeypatch.setattr(cls, "messages", counted)
    real_load = ros_converter.load_recipe

    def load(path: Path) -> Any:
        counts["recipes"] += 1
        return real_load(path)

    monkeypatch.setattr(ros_converter, "load_recipe", load)
    yield counts
    ros_converter._PASS_ONE.clear()
    ros_converter._parsed_recipe.cache_clear()


def _two_takes(tmp_path: Path, name: str = "two_takes") -> Path:
    gap_ns = 5_000_000_000
    events = F.scene_events()
    second = [e for e in F.shifted(events, gap_ns) if e.topic != "/tf_static"]
    return F.write_ros2_mcap(tmp_path / f"{name}.mcap", sorted(events + second, key=lambda e: e.t_ns))


def test_split_recording_pass_one_and_recipe_read_once(tmp_path: Path, reads: dict[str, int]) -> None:
    rec = _two_takes(tmp_path)
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(WRIST_ONLY + "episodes: {split_gap_s: 1.0}\n")
    options = ConvertOptions(size=SIZE, recipe=recipe)
    summary = convert([rec], str(tmp_path / "o.zarr"), options)
    assert [r.status for r in summary.results] == ["converted", "converted"]
    assert StoreReader(str(tmp_path / "o.zarr")).num_frames == 2 * F.N_IMAGES
    # One pass 1 (listing the sources) and one pass 2 per episode; before: 1 + 2 x (pass 1 + pass 2).
    assert reads == {"messages": 3, "recipes": 1}
    # A rewritten recording (new contents) is read again; a rewritten recipe is parsed again.
    os.utime(rec, ns=(rec.stat().st_atime_ns, rec.stat().st_mtime_ns + 1_000_000_000))  # as if rewritten
    recipe.write_text(WRIST_ONLY + "episodes: {split_gap_s: 2.0}\n")
    assert len(plan_sources([rec], options).sources) == 2
    assert reads == {"messages": 4, "recipes": 2}


def test_unsplit_recordings_are_not_kept(tmp_path: Path, reads: dict[str, int]) -> None:
    rec = F.write_recording("ros2_mcap", tmp_path)
    for _ in range(2):
        assert not convert([rec], str(tmp_path / "o.zarr"), ConvertOptions(size=SIZE)).failed
    assert not ros_converter._PASS_ONE  # one episode per recording: nothing to share, nothing held


# -- converter instances ------------------------------------------------------------------------------------

PLUGIN = '''
from pathlib import Path

BUILT = []


class XyzConverter:
    name = "xyz"
    description = "test plugin"

    def claims(self, path):
        return Path(path).suffix == ".xyz"

    def sources(self, path, options):
        raise NotImplementedError

    def convert(self, source, options):
        raise NotImplementedError

    def inspect(self, path):
        return {}


def make():
    BUILT.append(1)
    return XyzConverter()
'''


def test_converters_are_built_once_entry_points_included(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A real installed distribution (a dist-info on sys.path) registering an entry-point converter.
    (tmp_path / "xyz_plugin.py").write_text(PLUGIN)
    dist = tmp_path / "xyz_plugin-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: xyz-plugin\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[raydata.converters]\nxyz = xyz_plugin:make\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    registry._instances.cache_clear()
    try:
        first = available_converters()
        assert [c.name for c in first][:2] == ["ros", "robosuite"] and "xyz" in [c.name for c in first]
        (tmp_path / "a.xyz").write_bytes(b"")
        assert [id(c) for c in available_converters()] == [id(c) for c in first]
        xyz = first[[c.name for c in first].index("xyz")]
        assert converter_for(tmp_path / "a.xyz") is converter_named("xyz") is xyz
        assert converter_for(F.write_recording("ros2_mcap", tmp_path)) is first[0]
        import xyz_plugin

        assert xyz_plugin.BUILT == [1]
    finally:
        registry._instances.cache_clear()
        sys.modules.pop("xyz_plugin", None)


def test_converter_named_unknown_lists_known() -> None:
    with pytest.raises(Exception, match="no converter named 'nope'.*ros"):
        converter_named("nope")


# -- plans: the number of sources before converting ---------------------------------------------------------


def test_convert_accepts_a_plan_and_lists_nothing_again(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    recs = [F.write_recording("ros2_mcap", tmp_path, "a"), tmp_path / "b.txt"]
    recs[1].write_bytes(b"not a recording")
    plan = plan_sources(recs, ConvertOptions(size=SIZE))
    assert isinstance(plan, Plan) and len(plan) == 2 and len(plan.sources) == 1 and len(plan.failures) == 1

    def no_listing(*args: Any) -> None:
        raise AssertionError("convert(plan) listed sources again")

    monkeypatch.setattr(ros_converter.RosConverter, "sources", no_listing)
    seen: list[str] = []
    summary = convert(plan, str(tmp_path / "o.zarr"), ConvertOptions(size=SIZE),
                      on_source=lambda r: seen.append(r.status))
    assert sorted(seen) == ["converted", "failed"] and len(summary.results) == len(plan)


def test_cli_sources_bar_has_a_total(tmp_path: Path) -> None:
    """The CLI lists sources before converting, so the bar reads "2/2", not "2/?"."""
    from click.testing import CliRunner
    from rich.progress import Progress

    from raydata.cli import main

    totals: list[float | None] = []
    real_update = Progress.update

    def update(self: Progress, task_id: Any, **kw: Any) -> None:
        if "total" in kw:
            totals.append(kw["total"])
        real_update(self, task_id, **kw)

    recs = [F.write_recording("ros2_mcap", tmp_path, n) for n in "ab"]
    mp = pytest.MonkeyPatch()
    mp.setattr(Progress, "update", update)
    try:
        result = CliRunner().invoke(main,
                                    ["convert", *map(str, recs), "-o", str(tmp_path / "o.zarr"), "--size", "32x32"])
    finally:
        mp.undo()
    assert result.exit_code == 0, result.output
    assert totals[0] == 2

