"""Helpers of the dataset and parallel-conversion tests: recordings, a converter that kills its worker
once, and an episode-for-episode comparison of two readers (stores or datasets)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import ros_fixtures as F

from raydata.store import StoreReader
from raydata.store import format as fmt

SIZE = (32, 32)
BROKEN = 2  # index of the random-bytes recording: a failure in the middle, so order and isolation are tested


def write_recordings(directory: Path, n: int = 4, broken: int | None = BROKEN) -> list[Path]:
    """``n`` small recordings in several formats; the one at index ``broken`` is random bytes."""
    kinds = ["ros1_bag", "ros2_mcap", "ros1_mcap", "ros2_mcap"]
    recs = []
    for i in range(n):
        name = f"r{i:02d}"
        if i == broken:
            path = directory / f"{name}.mcap"
            path.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 64)
        else:
            path = F.write_recording(kinds[i % len(kinds)], directory, name)
        recs.append(path)
    return recs


def expected_statuses(n: int, broken: int | None = BROKEN) -> list[str]:
    """The per-source statuses of converting ``write_recordings(..., n, broken)``."""
    return ["failed" if i == broken else "converted" for i in range(n)]


def frame_arrays(reader: StoreReader) -> list[str]:
    paths = [fmt.TIMESTAMP, fmt.ACTION] + [fmt.state_array(k) for k in reader.state_keys]
    for cam in reader.cameras:
        paths += [fmt.camera_array(cam, n) for n in fmt.CAMERA_ARRAYS if reader.has_array(fmt.camera_array(cam, n))]
    return paths


def assert_same_episodes(a: StoreReader, b: StoreReader, sources: bool = True) -> None:
    """Same episodes in the same order: sources, tasks, boundaries, every per-frame array, cameras, stats."""
    if sources:
        assert a.episode_sources == b.episode_sources
    assert a.num_episodes == b.num_episodes
    np.testing.assert_array_equal(a.episode_ends, b.episode_ends)
    assert [a.episode_task(e) for e in range(a.num_episodes)] == [b.episode_task(e) for e in range(b.num_episodes)]
    assert a.cameras == b.cameras
    assert frame_arrays(a) == frame_arrays(b)
    for path in frame_arrays(a):
        np.testing.assert_array_equal(a.read(path, 0, a.num_frames), b.read(path, 0, b.num_frames), err_msg=path)
    for key in ["action"] + [f"state/{k}" for k in a.state_keys]:
        sa, sb = a.stats(key), b.stats(key)
        assert sa.count == sb.count
        for x, y in ((sa.mean, sb.mean), (sa.std, sb.std), (sa.minimum, sb.minimum), (sa.maximum, sb.maximum)):
            np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12, err_msg=key)


CRASH_PLUGIN = '''
"""A converter for ``*.crashonce`` files (text: the path of a real recording) whose first conversion
of each file kills its own process, as an out-of-memory kill would; later tries convert the recording."""
import dataclasses
import os
import signal
from pathlib import Path

from converters import Source, converter_named


class CrashOnce:
    name = "crashonce"
    description = "test plugin: kills its worker once per file"

    def claims(self, path):
        return Path(path).suffix == ".crashonce"

    def sources(self, path, options):
        real = Path(Path(path).read_text().strip())
        inner = converter_named("ros").sources(real, options)[0]
        return [Source(inner.id, inner.path, self.name, key=str(Path(path).resolve()))]

    def convert(self, source, options):
        marker = Path(source.key + ".crashed")
        if not marker.exists():
            marker.write_text("killed once")
            os.kill(os.getpid(), signal.SIGKILL)
        return converter_named("ros").convert(dataclasses.replace(source, converter="ros", key=None), options)

    def inspect(self, path):
        return {}


def make():
    return CrashOnce()
'''


def install_crash_plugin(directory: Path) -> Path:
    """A real installed distribution (module + dist-info) registering ``crashonce``; put ``directory``
    on sys.path (and PYTHONPATH for Ray workers) to use it."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "crashonce_plugin.py").write_text(CRASH_PLUGIN)
    dist = directory / "crashonce_plugin-1.0.dist-info"
    dist.mkdir(exist_ok=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: crashonce-plugin\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[raydata.converters]\ncrashonce = crashonce_plugin:make\n")
    return directory


def crash_once_file(directory: Path, recording: Path) -> Path:
    path = directory / (recording.stem + ".crashonce")
    path.write_text(str(recording.resolve()))
    return path
