"""Conversion on Ray: shard tasks on a local ``ray.init(num_cpus=2)`` cluster (one per module).

Ray starts in ~5-10 s, so one cluster serves every test here; drivers in subprocesses join it by
address, so they can be killed (SIGKILL) without taking the cluster down.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'raydata[ray]')")

import dataset_fixtures as DF  # noqa: E402

import converters.registry as registry  # noqa: E402
from converters import ConvertOptions  # noqa: E402
from raydata.convert import convert, plan_sources  # noqa: E402
from raydata.dataset import open_store, validate_dataset  # noqa: E402
from raydata.store import StoreReader  # noqa: E402

pytestmark = pytest.mark.slow  # a Ray cluster per module
OPTIONS = ConvertOptions(size=DF.SIZE)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A local 2-CPU Ray cluster whose workers can import the crash-once test converter; its address."""
    plugin = DF.install_crash_plugin(tmp_path_factory.mktemp("plugin"))
    with pytest.MonkeyPatch.context() as mp:  # undone, sys.path and PYTHONPATH included, when the module ends
        mp.setenv("PYTHONPATH", str(plugin), prepend=os.pathsep)  # inherited by Ray workers
        mp.syspath_prepend(str(plugin))
        registry._instances.cache_clear()
        context = ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        try:
            yield context.address_info["gcs_address"]
        finally:
            ray.shutdown()
            registry._instances.cache_clear()
            sys.modules.pop("crashonce_plugin", None)

# `recordings` and the serial reference store `serial` are conftest.py's module fixtures.


def test_ray_shards_equal_serial_and_validate(cluster: str, recordings: list[Path], serial: str,
                                              tmp_path: Path) -> None:
    out = tmp_path / "ds"
    summary = convert(recordings, str(out), OPTIONS, workers=2, executor="ray")
    assert [r.status for r in summary.results] == ["converted", "converted", "failed", "converted"]
    error = summary.failed[0].error or ""
    assert "r02.mcap" in error and "Traceback" not in error and "\n" not in error
    assert validate_dataset(str(out)) == []
    DF.assert_same_episodes(StoreReader(serial), open_store(str(out)))


def test_ray_retries_a_killed_worker(cluster: str, recordings: list[Path], serial: str, tmp_path: Path) -> None:
    crash = DF.crash_once_file(tmp_path, recordings[1])
    out = tmp_path / "ds"
    summary = convert([recordings[0], crash, *recordings[2:]], str(out), OPTIONS, workers=2, executor="ray",
                      shard_episodes=1)
    assert Path(f"{crash.resolve()}.crashed").exists()  # the worker process really died once
    assert [r.status for r in summary.results] == ["converted", "converted", "failed", "converted"]
    DF.assert_same_episodes(StoreReader(serial), open_store(str(out)))


def test_driver_never_touches_frames(cluster: str, recordings: list[Path], tmp_path: Path,
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """Every zarr read and write of the run happens in the workers: the driver's count is zero, and
    its CPU time per frame is a small fraction of the workers'."""
    import zarr.core.array as zarray

    calls: list[str] = []
    for name in ("_get_selection", "_set_selection"):
        real = getattr(zarray.AsyncArray, name)

        def counted(self: Any, *args: Any, real: Any = real, name: str = name, **kw: Any) -> Any:
            calls.append(f"{name} {self.path}")
            return real(self, *args, **kw)

        monkeypatch.setattr(zarray.AsyncArray, name, counted)
    plan = plan_sources(recordings, OPTIONS)
    convert(plan_sources(recordings[:1], OPTIONS), str(tmp_path / "warm"), OPTIONS,
            executor="ray")  # Ray's one-off costs
    cpu0, thread0 = time.process_time(), time.thread_time()
    summary = convert(plan, str(tmp_path / "ds"), OPTIONS, workers=2, executor="ray", shard_episodes=1)
    driver_cpu, driver_thread = time.process_time() - cpu0, time.thread_time() - thread0
    frames = sum(r.frames for r in summary.results)
    assert frames == 3 * 12 and calls == []
    print(json.dumps({"driver_cpu_s": driver_cpu, "driver_main_thread_cpu_s": driver_thread,
                      "worker_cpu_s": summary.worker_cpu_s, "frames": frames}))
    # Per shard the driver handles one small record; the workers decode and write every frame. (The
    # driver's own work runs on its main thread; Ray's client threads poll in proportion to wall time,
    # which a loaded test machine stretches, so they are printed, not asserted.)
    assert driver_thread / frames < 0.05 * summary.worker_cpu_s / frames


def test_ray_driver_killed_and_rerun(cluster: str, recordings: list[Path], serial: str, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "raydata", "convert", *map(str, recordings), "-o", str(out), "--size", "32x32",
           "--executor", "ray", "--address", cluster, "--workers", "2", "--shard-episodes", "1", "--json"]
    rng = random.Random(5)
    for _ in range(3):
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(rng.uniform(2.0, 6.0))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        if (out / "dataset.json").exists():
            assert [p for p in validate_dataset(str(out)) if p.severity == "error"] == []
    final = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    summary = json.loads(final.stdout)
    assert final.returncode == 1 and summary["failed"] == 1, final.stderr
    reader = open_store(str(out))
    assert len(set(reader.episode_sources)) == reader.num_episodes
    DF.assert_same_episodes(StoreReader(serial), reader)
    assert validate_dataset(str(out)) == []
