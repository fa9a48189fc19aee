"""robosuite converter on real files and bad input; the other scripted experts."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("robosuite")
h5py = pytest.importorskip("h5py")

from click.testing import CliRunner  # noqa: E402

from converters import ConvertOptions, converter_for  # noqa: E402
from converters.robosuite import RobosuiteConverter  # noqa: E402
from raydata.cli import main  # noqa: E402
from raydata.errors import ConversionError  # noqa: E402
from raydata.sim import SimError  # noqa: E402
from raydata.sim.collect import collect  # noqa: E402
from raydata.sim.env import default_model_xml  # noqa: E402
from raydata.sim.tasks import get_task  # noqa: E402
from raydata.store import StoreReader, StoreWriter, validate_store  # noqa: E402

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
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1,
                                             "env_kwargs": {"robots": "Panda", "control_freq": 20}})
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
def test_robosuite_v10_lift_demo_converts(tmp_path, corpus_path: Callable[[str], Path]):
    path = corpus_path(V10_LIFT)
    conv = converter_for(path)
    assert isinstance(conv, RobosuiteConverter)
    (source,) = conv.sources(path, ConvertOptions())
    assert source.id.endswith("demo.hdf5#demo_1")
    episode = conv.convert(source, ConvertOptions(size=(32, 32), cameras=["agentview"]))
    frames = episode.frames
    assert len(frames) == 412 and frames.action.shape == (412, 7)
    assert "rebuilt by the installed robosuite" in episode.report["model"]
    # robosuite's own v1.0 demo replays consistently through today's model: soft contacts overlap by
    # millimetres (3.3 mm at most; the cube size is drawn per build), no joint beyond its limits.
    replay = episode.report["replay"]
    assert replay["consistent"] and replay["max_penetration_m"] < 0.005, replay
    assert episode.report["calibration"]["agentview"] == "simulator (exact)"
    rgb = frames.cameras["agentview"].rgb
    assert rgb.std() > 10
    # The human lifted the cube: the end effector ends higher than its lowest point.
    eef = frames.state["robot0_eef_pos"]
    assert eef[-1, 2] - eef[:, 2].min() > 0.03
    assert episode.fps == 20  # v1.0 records no control_freq: robosuite's default, as docs/sim.md says
    with StoreWriter(tmp_path / "s.zarr") as w:  # no fps given: the episode's is stored
        w.append_episode(episode)
    assert validate_store(tmp_path / "s.zarr") == []
    assert StoreReader(tmp_path / "s.zarr").fps == 20
    assert conv.inspect(path)["env"] == "Lift"


def test_unknown_camera_lists_the_models_cameras(tmp_path):
    path = _demo_file(tmp_path / "d.hdf5", model_file=default_model_xml("Lift"))
    _assert_convert_fails(path, r"unknown camera 'nope'.*agentview.*robot0_eye_in_hand", cameras=["nope"],
                          size=(32, 32))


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


@pytest.mark.parametrize("env_args, match", [
    ("{not json", r"attrs\['env_args'\] is not JSON"),
    ('["Lift"]', r"attrs\['env_args'\] is JSON list, expected an object"),
    ('{"env_name": "Lift", "env_kwargs": [1]}', r"env_kwargs is list"),
    ('{"env_name": 7}', r"env_name is 7"),
    ('{"env_name": "Lift", "env_kwargs": {"control_freq": "fast"}}', r"control_freq is 'fast'"),
    ('{"env_name": "Lift", "env_kwargs": {"robots": {"a": 1}}}', r"robots is"),
])
def test_malformed_env_args_is_one_line_for_inspect_and_convert(tmp_path, env_args, match):
    path = _demo_file(tmp_path / "d.hdf5")
    with h5py.File(path, "a") as f:
        f["data"].attrs["env_args"] = env_args
    with pytest.raises(ConversionError, match=match):
        RobosuiteConverter().sources(path, ConvertOptions())
    result = CliRunner().invoke(main, ["inspect", str(path)])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1 and "d.hdf5" in result.output


def test_one_malformed_file_in_a_folder_fails_alone(tmp_path):
    """Every input is listed inside its own error boundary: the bad file is reported, the good one converts."""
    folder = tmp_path / "demos"
    folder.mkdir()
    _demo_file(folder / "good.hdf5", model_file=default_model_xml("Lift"))
    bad = _demo_file(folder / "bad.hdf5")
    with h5py.File(bad, "a") as f:
        f["data"].attrs["env_args"] = "{truncated"
    result = CliRunner().invoke(main, ["convert", str(folder), "-o", str(tmp_path / "s.zarr"), "--size", "32x32",
                                       "--cameras", "agentview", "--json"])
    assert result.exit_code == 1, result.output
    summary = json.loads(result.stdout)
    status = {s["id"].rsplit("/", 1)[-1]: s["status"] for s in summary["sources"]}
    assert status == {"bad.hdf5": "failed", "good.hdf5#demo_0": "converted"}, status
    (failed,) = [s for s in summary["sources"] if s["status"] == "failed"]
    assert "not JSON" in failed["error"]


@pytest.fixture(scope="module")
def lift_state_and_xml():
    """A real Lift start state (robosuite's reset: arm at its home pose, cube on the table) and its model."""
    import robosuite

    env = robosuite.make("Lift", robots="Panda", has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False)
    try:
        env.reset()
        return env.sim.get_state().flatten(), env.sim.model.get_xml()
    finally:
        env.close()


def test_inconsistent_replay_is_reported_with_numbers_and_not_exact(tmp_path, lift_state_and_xml):
    """A state that puts the cube 3 cm into the table, and one with a non-unit quaternion, replay as
    what they are: the report says where and by how much, and no camera is called exact."""
    import mujoco

    from raydata.sim.modelxml import compile_model

    state, xml = lift_state_and_xml
    model = compile_model(xml)
    adr = 1 + int(model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "cube_joint0")])
    sunk, stretched = state.copy(), state.copy()
    sunk[adr + 2] -= 0.03
    stretched[adr + 3:adr + 7] *= 1.5
    path = tmp_path / "d.hdf5"
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "env_kwargs": {"robots": "Panda", "control_freq": 20}})
        g = data.create_group("demo_0")
        g.create_dataset("states", data=np.stack([state, sunk, stretched]))
        g.create_dataset("actions", data=np.zeros((3, 7)))
        g.attrs["model_file"] = xml
    conv = RobosuiteConverter()
    (source,) = conv.sources(path, ConvertOptions())
    episode = conv.convert(source, ConvertOptions(size=(16, 16), cameras=["agentview"]))
    replay = episode.report["replay"]
    assert not replay["consistent"] and replay["penetration_frame"] == 1 and replay["state_error_frame"] == 2
    # robosuite's reset leaves the cube up to 1 cm above the table (its sampler's z offset), so 3 cm down is 2-3 cm in.
    assert 0.015 < replay["max_penetration_m"] < 0.035 and "cube_main" in replay["penetration_bodies"]
    assert replay["max_state_error"] > 0.2  # half of the largest quaternion component
    label = episode.report["calibration"]["agentview"]
    assert "exact" not in label and "cm inside" in label and "frame 1" in label
    assert episode.cameras["agentview"].calibration["exact"] is False
    assert len(episode.report["warnings"]) == 2


def test_consistent_replay_is_exact(tmp_path, lift_state_and_xml):
    state, xml = lift_state_and_xml
    path = _demo_file(tmp_path / "d.hdf5", model_file=xml)
    with h5py.File(path, "a") as f:
        del f["data/demo_0/states"]
        f["data/demo_0/states"] = np.stack([state] * 3)
    conv = RobosuiteConverter()
    (source,) = conv.sources(path, ConvertOptions())
    episode = conv.convert(source, ConvertOptions(size=(16, 16), cameras=["agentview"]))
    assert episode.report["replay"]["consistent"] and episode.report["calibration"]["agentview"] == "simulator (exact)"
    assert episode.cameras["agentview"].calibration["exact"] is True and "warnings" not in episode.report
