"""robosuite converter on real files and bad input; the other scripted experts."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
pytest.importorskip("robosuite")
h5py = pytest.importorskip("h5py")

from click.testing import CliRunner  # noqa: E402
from conftest import corpus_path  # noqa: E402

from converters import ConvertOptions, converter_for  # noqa: E402
from converters.robosuite import RobosuiteConverter  # noqa: E402
from raydata.cli import main  # noqa: E402
from raydata.errors import ConversionError  # noqa: E402
from raydata.sim import SimError  # noqa: E402
from raydata.sim.collect import collect  # noqa: E402
from raydata.sim.env import default_model_xml  # noqa: E402
from raydata.sim.tasks import get_task  # noqa: E402
from raydata.store import StoreWriter, validate_store  # noqa: E402

V10_LIFT = "robosuite_hdf5/StanfordVL_robosuite/robosuite/models/assets/demonstrations/lift/panda/demo.hdf5"


@pytest.mark.parametrize("module", ["converters.robosuite", "raydata.evaluate", "raydata.sim.cameras"])
def test_importing_sim_code_first_selects_headless_gl(module: str) -> None:
    """mujoco picks its GL backend when first imported; ``raydata convert demo.hdf5`` (which imports
    the converter before any rendering) used to get GLFW and fail with "gladLoadGL error"."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    code = f"import {module}, mujoco; print(mujoco.GLContext.__module__)"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split()[-1] == "mujoco.egl", out.stderr


def _demo_file(path, states=True, model_file=None):
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {"robots": "Panda", "control_freq": 20}})
        g = data.create_group("demo_0")
        if states:
            g.create_dataset("states", data=np.zeros((3, 32)))
        g.create_dataset("actions", data=np.zeros((3, 7)))
        if model_file is not None:
            g.attrs["model_file"] = model_file
    return path


def _assert_convert_fails(path, match, **options):
    """Converting the file's one demo raises one ConversionError matching ``match``."""
    conv = RobosuiteConverter()
    (source,) = conv.sources(path, ConvertOptions())
    with pytest.raises(ConversionError, match=match):
        conv.convert(source, ConvertOptions(**options))


@pytest.mark.corpus
@pytest.mark.slow
def test_robosuite_v10_lift_demo_converts(tmp_path):
    path = corpus_path(V10_LIFT)
    conv = converter_for(path)
    assert isinstance(conv, RobosuiteConverter)
    (source,) = conv.sources(path, ConvertOptions())
    assert source.id.endswith("demo.hdf5#demo_1")
    episode = conv.convert(source, ConvertOptions(size=(32, 32), cameras=["agentview"]))
    frames = episode.frames
    assert len(frames) == 412 and frames.action.shape == (412, 7)
    assert "rebuilt by the installed robosuite" in episode.report["model"]
    rgb = frames.cameras["agentview"].rgb
    assert rgb.std() > 10
    # The human lifted the cube: the end effector ends higher than its lowest point.
    eef = frames.state["robot0_eef_pos"]
    assert eef[-1, 2] - eef[:, 2].min() > 0.03
    with StoreWriter(tmp_path / "s.zarr", fps=20) as w:
        w.append_episode(episode)
    assert validate_store(tmp_path / "s.zarr") == []
    assert conv.inspect(path)["env"] == "Lift"


def test_unknown_camera_lists_the_models_cameras(tmp_path):
    path = _demo_file(tmp_path / "d.hdf5", model_file=default_model_xml("Lift"))
    _assert_convert_fails(path, r"unknown camera 'nope'.*agentview.*robot0_eye_in_hand", cameras=["nope"], size=(32, 32))


def test_file_without_states(tmp_path):
    _assert_convert_fails(_demo_file(tmp_path / "d.hdf5", states=False), r"d\.hdf5#demo_0: no 'states' dataset")


def test_unrepairable_model_xml(tmp_path):
    xml = default_model_xml("Lift").replace("robosuite/models/assets/robots/panda", "elsewhere/panda_meshes", 1)
    _assert_convert_fails(_demo_file(tmp_path / "d.hdf5", model_file=xml),
                          r"model XML cannot be repaired.*elsewhere/panda_meshes")


def test_state_size_mismatch(tmp_path):
    path = tmp_path / "d.hdf5"
    _demo_file(path, model_file=default_model_xml("Lift"))
    with h5py.File(path, "a") as f:
        del f["data/demo_0/states"]
        f["data/demo_0/states"] = np.zeros((3, 30))
    _assert_convert_fails(path, r"states have shape \(3, 30\).*\(T, 32\)")


def test_unknown_task():
    with pytest.raises(SimError, match="unknown task 'Juggle'.*Lift, Stack, PickPlaceCan"):
        get_task("Juggle")
    result = CliRunner().invoke(main, ["sim", "collect", "Juggle", "-o", "x.zarr"])
    assert result.exit_code == 1 and "unknown task 'Juggle'" in result.output


@pytest.mark.slow
def test_stack_expert_succeeds(tmp_path):
    summary = collect("Stack", 1, tmp_path / "stack.zarr", cameras=["agentview"], size=(32, 32), seed=0, max_attempts=2)
    assert summary.successes == 1
    assert validate_store(tmp_path / "stack.zarr") == []


@pytest.mark.slow
def test_pickplacecan_expert_succeeds(tmp_path):
    summary = collect("PickPlaceCan", 1, tmp_path / "can.zarr", cameras=["agentview"], size=(32, 32), seed=0,
                      max_attempts=1)
    assert summary.successes == 1
    assert validate_store(tmp_path / "can.zarr") == []
