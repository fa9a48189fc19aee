"""robomimic HDF5 and diffusion_policy ReplayBuffer exports, read back the way those projects read them."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import zarr
from click.testing import CliRunner
from interop_fixtures import write_sim_like_store

from raydata.cli import main
from raydata.interop import InteropError
from raydata.interop.replay import export_diffusion_policy, export_robomimic
from raydata.store import StoreReader
from raydata.store import format as fmt


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_sim_like_store(tmp_path_factory.mktemp("replay") / "sim.zarr", episodes=3, T=70)


def test_robomimic_layout_as_sequence_dataset_loads_it(store: Path, tmp_path: Path) -> None:
    out = tmp_path / "demo.hdf5"
    export_robomimic(store, out, episodes="0,2")
    r = StoreReader(store)
    with h5py.File(out, "r") as f:
        # robomimic.utils.dataset.SequenceDataset.load_demo_info
        demos = list(f["data"].keys())
        demos = [demos[i] for i in np.argsort([int(d[5:]) for d in demos])]
        assert demos == ["demo_0", "demo_1"]
        assert [d.decode() for d in f["mask/train"][:]] == demos
        assert json.loads(f["data"].attrs["env_args"])["env_kwargs"] == {}
        assert f["data"].attrs["total"] == sum(f[f"data/{d}"].attrs["num_samples"] for d in demos)
        for demo, e in zip(demos, (0, 2), strict=True):
            start, stop = r.episode_range(e)
            g = f[f"data/{demo}"]
            n = g.attrs["num_samples"]
            assert n == stop - start and g.attrs["task"] == r.episode_task(e)
            np.testing.assert_array_equal(g["actions"][:], r.lowdim(fmt.ACTION)[start:stop])
            assert g["dones"][-1] == 1 and g["dones"][:-1].sum() == 0
            np.testing.assert_array_equal(g["obs/robot0_eef_pos"][:],
                                          r.lowdim(fmt.state_array("robot0_eef_pos"))[start:stop])
            rgb = r.read(fmt.camera_array("wrist", "rgb"), start, stop)
            np.testing.assert_array_equal(g["obs/wrist_image"][:], rgb)  # lossless
            np.testing.assert_array_equal(g["next_obs/wrist_image"][:], np.concatenate([rgb[1:], rgb[-1:]]))
            np.testing.assert_array_equal(g["obs/wrist_cam_from_world"][:],
                                          r.lowdim(fmt.camera_array("wrist", "cam_from_world"))[start:stop])
            np.testing.assert_array_equal(g["next_obs/robot0_eef_pos"][-1], g["obs/robot0_eef_pos"][-1])
        assert json.loads(f["data"].attrs["raydata"])["cameras"].keys() == r.cameras.keys()


def test_diffusion_policy_replay_buffer_layout(store: Path, tmp_path: Path) -> None:
    out = tmp_path / "replay.zarr"
    export_diffusion_policy(store, out)
    r = StoreReader(store)
    # ReplayBuffer.create_from_path: zarr.open(path), root['data'], root['meta']['episode_ends']
    assert json.loads((out / ".zgroup").read_text())["zarr_format"] == 2
    root = zarr.open_group(str(out), mode="r")
    ends = root["meta"]["episode_ends"][:]
    assert ends.dtype == np.int64
    np.testing.assert_array_equal(ends, r.episode_ends)
    data = root["data"]
    assert all(data[k].shape[0] == ends[-1] for k in data.array_keys())
    meta = json.loads((out / "data/agentview_image/.zarray").read_text())
    assert meta["compressor"]["id"] == "blosc" and meta["chunks"][0] == 1
    np.testing.assert_array_equal(data["action"][:], r.lowdim(fmt.ACTION))
    np.testing.assert_array_equal(data["qpos"][:], r.lowdim(fmt.state_array("qpos")))
    # ReplayBuffer.get_episode(1): the slice [ends[0], ends[1])
    start, stop = int(ends[0]), int(ends[1])
    np.testing.assert_array_equal(data["agentview_image"][start:stop],
                                  r.read(fmt.camera_array("agentview", "rgb"), start, stop))
    np.testing.assert_allclose(data["wrist_intrinsics"][start],
                               r.lowdim(fmt.camera_array("wrist", "intrinsics"))[start])
    assert data["timestamp"][start] == 0.0


def test_exports_refuse_existing_targets(store: Path, tmp_path: Path) -> None:
    (tmp_path / "x.hdf5").write_text("mine")
    with pytest.raises(InteropError, match="exists"):
        export_robomimic(store, tmp_path / "x.hdf5")
    assert (tmp_path / "x.hdf5").read_text() == "mine"
    result = CliRunner().invoke(main, ["export", str(store), "--format", "diffusion-policy", "-o",
                                       str(tmp_path / "d.zarr"), "--episodes", "1", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output[result.output.index("{"):])["frames"] == 70
    assert not [p for p in tmp_path.iterdir() if "partial" in p.name]
