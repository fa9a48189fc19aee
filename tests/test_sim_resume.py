"""``raydata sim collect`` resumes: reruns skip finished attempts, a SIGKILL at any moment loses nothing."""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zarr

pytest.importorskip("mujoco")
pytest.importorskip("robosuite")
h5py = pytest.importorskip("h5py")

from click.testing import CliRunner  # noqa: E402

from raydata.cli import main  # noqa: E402
from raydata.sim.collect import collect  # noqa: E402
from raydata.store import StoreReader, validate_store  # noqa: E402
from raydata.store import format as fmt  # noqa: E402

ARGS = ["--cameras", "agentview", "--size", "32x32", "--seed", "0"]


def _collect_cmd(store, hdf5, episodes: int) -> list[str]:
    code = "import sys; from raydata.cli import main; sys.exit(main())"
    return [sys.executable, "-c", code, "sim", "collect", "Lift", "--episodes", str(episodes), "-o", str(store),
            "--hdf5", str(hdf5), *ARGS, "--json"]


def _assert_consistent(store, hdf5, episodes: int) -> None:
    """Exactly ``episodes`` demos, no duplicates, a valid store, and the HDF5 holding the same demos."""
    assert validate_store(store) == []
    r = StoreReader(store)
    sources = r.episode_sources
    assert len(sources) == episodes and len(set(sources)) == episodes, sources
    actions = r.lowdim(fmt.ACTION)
    with h5py.File(hdf5, "r") as f:
        data = f["data"]
        names = sorted(data, key=lambda k: int(k.split("_")[1]))
        assert names == [f"demo_{i}" for i in range(episodes)] and "_partial" not in f
        assert [data[n].attrs["source_id"] for n in names] == sources
        for e, n in enumerate(names):
            a, b = r.episode_range(e)
            np.testing.assert_array_equal(data[n]["actions"][:].astype(np.float32), actions[a:b], err_msg=n)
            assert data[n]["obs/agentview_image"].shape == (b - a, 32, 32, 3)
        assert data.attrs["total"] == r.num_frames


def _snapshot(store) -> tuple:
    g = zarr.open_group(str(store), mode="r")
    return (json.dumps(dict(g.attrs), sort_keys=True), g[fmt.EPISODE_ENDS][:].tolist(), g[fmt.ACTION][:].tobytes())


@pytest.mark.slow
def test_killed_collection_resumes_to_exactly_n_demos(tmp_path):
    """SIGKILL at random moments (rendering, the HDF5 write, the store commit), then rerun to the end."""
    store, hdf5 = tmp_path / "lift.zarr", tmp_path / "lift.hdf5"
    rng = random.Random()
    delays = [rng.uniform(4.0, 9.0) for _ in range(2)]  # startup is about 4 s, one 32x32 attempt about 2 s
    for delay in delays:
        proc = subprocess.Popen(_collect_cmd(store, hdf5, 2), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    done = subprocess.run(_collect_cmd(store, hdf5, 2), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, (delays, done.stderr[-2000:])
    summary = json.loads(done.stdout[done.stdout.index("{"):])
    assert summary["episodes"] == 2 and summary["already_stored"] + summary["collected"] == 2, (delays, summary)
    # Lift's expert solves every attempt of seed 0: attempts over all runs equal the demos.
    assert summary["attempts"] == 2 and summary["expert_success_rate"] == 1.0, (delays, summary)
    _assert_consistent(store, hdf5, 2)

    # A rerun of the finished collection changes nothing and exits 0.
    before = _snapshot(store)
    again = CliRunner().invoke(main, ["sim", "collect", "Lift", "--episodes", "2", "-o", str(store), "--hdf5",
                                      str(hdf5), *ARGS, "--json"])
    assert again.exit_code == 0, again.output
    out = json.loads(again.stdout[again.stdout.index("{"):])
    assert out["already_stored"] == 2 and out["collected"] == 0 and out["run_attempts"] == 0
    assert _snapshot(store) == before
    _assert_consistent(store, hdf5, 2)

    # More episodes on rerun: only the missing one is collected, as attempt 2.
    more = CliRunner().invoke(main, ["sim", "collect", "Lift", "--episodes", "3", "-o", str(store), "--hdf5", str(hdf5),
                                     *ARGS, "--json"])
    assert more.exit_code == 0, more.output
    out = json.loads(more.stdout[more.stdout.index("{"):])
    assert out["already_stored"] == 2 and out["collected"] == 1 and out["run_attempts"] == 1 and out["attempts"] == 3
    _assert_consistent(store, hdf5, 3)
    assert StoreReader(store).episode_sources[-1] == "sim:Lift:seed0:attempt2"


def test_attempts_are_deterministic_and_failures_are_remembered(tmp_path):
    """Failed attempts are recorded, not retried, and count in the success rate of later runs."""
    store = tmp_path / "fail.zarr"
    first = collect("Lift", 1, store, cameras=["agentview"], size=(32, 32), max_steps=3, max_attempts=2)
    assert first.successes == 0 and [a.index for a in first.attempts] == [0, 1]
    attempts = zarr.open_group(str(store), mode="r").attrs["raydata"]["source"]["attempts"]
    assert attempts == {f"sim:Lift:seed0:attempt{k}": {"success": False, "steps": 3} for k in (0, 1)}
    again = collect("Lift", 1, store, cameras=["agentview"], size=(32, 32), max_steps=3, max_attempts=2)
    assert again.attempts == [] and again.series_attempts == 2 and again.success_rate == 0.0


def test_rerun_with_other_settings_is_refused(tmp_path):
    store = tmp_path / "s.zarr"
    collect("Lift", 1, store, cameras=["agentview"], size=(32, 32), max_steps=2, max_attempts=1)
    result = CliRunner().invoke(main, ["sim", "collect", "Lift", "--episodes", "1", "-o", str(store),
                                       "--cameras", "agentview", "--size", "48x48"])
    assert result.exit_code == 1 and "sim:Lift:seed0 was collected with" in result.output, result.output


def test_hdf5_drops_demos_the_store_lacks_and_partial_writes(tmp_path):
    """What a kill between the HDF5 write and the store commit, or inside the HDF5 write, leaves behind."""
    from raydata.sim.hdf5 import PARTIAL, RobomimicWriter

    path = tmp_path / "d.hdf5"
    env_args = {"env_name": "Lift", "type": 1, "env_kwargs": {}}
    T = 4
    with RobomimicWriter(path, env_args) as w:
        for k in range(3):
            w.add_demo(np.zeros((T, 5)), np.full((T, 7), k), {"x": np.zeros((T, 2))}, "<mujoco/>", np.zeros(T), f"s{k}")
    with h5py.File(path, "a") as f:
        f.create_group(f"{PARTIAL}/demo_3").create_dataset("states", data=np.zeros((2, 5)))
    with RobomimicWriter(path, env_args, keep=lambda s: s in {"s0", "s1"}) as w:
        assert w.dropped == ["demo_2"] and w.total == 2 * T
        assert w.add_demo(np.zeros((T, 5)), np.zeros((T, 7)), {}, "<mujoco/>", np.zeros(T), "s3") == "demo_2"
    with h5py.File(path, "r") as f:
        assert list(f) == ["data"] and sorted(f["data"]) == ["demo_0", "demo_1", "demo_2"]
        assert f["data/demo_1/actions"][0, 0] == 1 and f["data"].attrs["total"] == 3 * T
    with pytest.raises(Exception, match="env_args"):
        RobomimicWriter(path, {**env_args, "env_name": "Stack"})
