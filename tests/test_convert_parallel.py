"""Parallel conversion (process workers writing shards) equals a serial run, episode for episode."""

from __future__ import annotations

from pathlib import Path

import dataset_fixtures as DF

from converters import ConvertOptions
from raydata.convert import convert
from raydata.dataset import open_store, validate_dataset
from raydata.store import StoreReader

SIZE = DF.SIZE
# `recordings` (several formats, a failing one in the middle: order and failure isolation must hold too)
# and `serial`, the reference store, are conftest.py's module fixtures.


def test_two_workers_equal_serial_and_leave_nothing_else(recordings: list[Path], serial: str, tmp_path: Path) -> None:
    out = tmp_path / "p"
    progress: dict[str, list[tuple[int, int | None]]] = {}
    summary = convert(recordings, str(out), ConvertOptions(size=SIZE), workers=2,
                      on_frames=lambda source, frames, total: progress.setdefault(source.id, []).append(
                          (frames, total)))
    assert [r.status for r in summary.results] == ["converted", "converted", "failed", "converted"]
    # Each converted source is reported, 0 then its stored frames, when its shard task returns.
    assert {r.source.id: [(0, r.frames), (r.frames, r.frames)]
            for r in summary.results if r.status == "converted"} == progress
    assert "r02.mcap" in (summary.failed[0].error or "")
    assert validate_dataset(str(out)) == []
    DF.assert_same_episodes(StoreReader(serial), open_store(str(out)))
    # The dataset holds its manifest and shards only: no staging copies, no store of the failed source.
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == ["dataset.json", "shards"]
    assert len([p for p in (out / "shards").iterdir() if p.suffix == ".zarr"]) == summary.shards == 3
    again = convert(recordings, str(out), ConvertOptions(size=SIZE), workers=2)
    assert {Path(r.source.id).name: r.status for r in again.results} == {
        "r00.bag": "skipped", "r01.mcap": "skipped", "r02.mcap": "failed", "r03.mcap": "skipped"}
