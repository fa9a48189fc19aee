"""Parallel conversion (process workers with staging stores, Ray) equals a serial run, array for array."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import ros_fixtures as F  # noqa: E402

from converters import ConvertOptions
from raydata.convert import convert
from raydata.store.group import open_group, walk_arrays
from raydata.store.validate import validate_store

SIZE = (32, 32)


def assert_stores_equal(a: str, b: str) -> None:
    ra, rb = open_group(a, "r"), open_group(b, "r")
    arrays_a = {x.path: x for x in walk_arrays(ra)}
    arrays_b = {x.path: x for x in walk_arrays(rb)}
    assert sorted(arrays_a) == sorted(arrays_b)
    for path, x in arrays_a.items():
        y = arrays_b[path]
        assert (x.shape, x.dtype, x.chunks) == (y.shape, y.dtype, y.chunks), path
        np.testing.assert_array_equal(x[:], y[:], err_msg=path)
    ia, ib = dict(ra.attrs["raydata"]), dict(rb.attrs["raydata"])
    ia.pop("created"), ib.pop("created")
    assert ia == ib


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    d = tmp_path_factory.mktemp("recs")
    # Different formats and a failing one in the middle: order and failure isolation must hold too.
    recs = [F.write_recording("ros1_bag", d, "a"), F.write_recording("ros2_mcap", d, "b"), d / "c.mcap",
            F.write_recording("ros1_mcap", d, "d")]
    recs[2].write_bytes(b"\x89MCAP0\r\n" + b"\0" * 64)
    return recs


@pytest.fixture(scope="module")
def serial(recordings: list[Path], tmp_path_factory: pytest.TempPathFactory) -> str:
    out = str(tmp_path_factory.mktemp("serial") / "s.zarr")
    summary = convert(recordings, out, ConvertOptions(size=SIZE))
    assert [r.status for r in summary.results] == ["converted", "converted", "failed", "converted"]
    return out


def test_two_workers_equal_serial_and_leave_no_staging(recordings: list[Path], serial: str, tmp_path: Path) -> None:
    out = str(tmp_path / "p.zarr")
    progress: dict[str, list[tuple[int, int | None]]] = {}
    summary = convert(recordings, out, ConvertOptions(size=SIZE), workers=2,
                      on_frames=lambda source, frames, total: progress.setdefault(source.id, []).append((frames, total)))
    assert [r.status for r in summary.results] == ["converted", "converted", "failed", "converted"]
    # Each converted source is reported, from 0 to its stored frames, as the parent appends it.
    assert {r.source.id: [(0, r.frames), (r.frames, r.frames)] for r in summary.results if r.status == "converted"} == progress
    assert "c.mcap" in (summary.failed[0].error or "")
    assert validate_store(out) == []
    assert_stores_equal(serial, out)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".p.zarr.raydata-lock", "p.zarr"]  # staging removed
    again = convert(recordings, out, ConvertOptions(size=SIZE), workers=2)
    assert {Path(r.source.id).name: r.status for r in again.results} == {
        "a.bag": "skipped", "b.mcap": "skipped", "c.mcap": "failed", "d.mcap": "skipped"}


@pytest.mark.slow  # starting a local Ray instance takes ~10 s
def test_ray_executor_equals_serial(recordings: list[Path], serial: str, tmp_path: Path) -> None:
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'raydata[ray]')")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        out = str(tmp_path / "r.zarr")
        summary = convert(recordings, out, ConvertOptions(size=SIZE), workers=2, executor="ray")
        assert [r.status for r in summary.results] == ["converted", "converted", "failed", "converted"]
        assert "c.mcap" in (summary.failed[0].error or "") and "Traceback" not in (summary.failed[0].error or "")
        assert_stores_equal(serial, out)
    finally:
        ray.shutdown()
