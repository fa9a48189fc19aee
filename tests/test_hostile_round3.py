"""A hostile user's third pass: damaged stores, checkpoints and options, full disks, silent commands.

Each test builds the bad input and checks one error line naming the file, array, frame, field or
option; exit status 1; no traceback; no partial output left behind.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr
from click.testing import CliRunner

from raydata.cli import main
from raydata.errors import StoreError
from raydata.store import StoreLayout, StoreReader
from raydata.store import format as fmt
from raydata.train.synthetic import make_store


def _invoke(args: list[str]) -> tuple[int, str]:
    result = CliRunner().invoke(main, args)
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    return result.exit_code, result.output


def _one_error_line(output: str) -> str:
    lines = [line for line in output.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in output, output
    return lines[0]


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """2 episodes x 8 frames, 3 cameras at 32x32, raw pixels."""
    return Path(make_store(tmp_path_factory.mktemp("s") / "s.zarr", episodes=2, frames=8, size=32))


@pytest.fixture(scope="module")
def jpeg(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return Path(make_store(tmp_path_factory.mktemp("j") / "j.zarr", episodes=2, frames=8, size=32,
                           layout=StoreLayout(rgb_codec="jpeg")))


def _copy(store: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(store, tmp_path / store.name))


# -- the streaming loader ------------------------------------------------------------------------
SHARD = "data/cameras/sideview/rgb/c/0/0/0/0"


def _undecodable_frame(store: Path, frame: int) -> None:
    """Garble frame ``frame``'s JPEG bytes and re-seal its crc32c, so only the decoder can tell."""
    import google_crc32c

    meta = json.loads((store / "data/cameras/sideview/rgb/zarr.json").read_text())
    per_shard = meta["chunk_grid"]["configuration"]["chunk_shape"][0]
    path = store / SHARD
    data = bytearray(path.read_bytes())
    index = np.frombuffer(bytes(data[-(per_shard * 16 + 4):-4]), "<u8").reshape(-1, 2)
    off, n = map(int, index[frame])
    body = bytearray(data[off:off + n - 4])
    body[2:6] = b"\xff\x00\x00\x00"
    body[len(body) // 3:len(body) // 3 + 40] = bytes(40)
    data[off:off + n] = bytes(body) + np.uint32(google_crc32c.value(bytes(body))).tobytes()
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("damage", ["undecodable-chunk", "zero-length-shard"])
def test_streaming_loader_names_array_and_frame(jpeg: Path, tmp_path: Path, damage: str) -> None:
    from raydata.train.data import StoreDataset, load_arrays

    store = _copy(jpeg, tmp_path)
    if damage == "undecodable-chunk":
        _undecodable_frame(store, 3)
    else:
        (store / SHARD).write_bytes(b"")
    reader = StoreReader(str(store))
    arrays = load_arrays(reader, sorted(reader.cameras), 4, True, 16, None, np.zeros(4, np.float32),
                         np.ones(4, np.float32), stream=True)
    with pytest.raises(StoreError) as info:
        StoreDataset(arrays)[[0, 3, 5]]
    message = str(info.value)
    assert "\n" not in message and "data/cameras/sideview/rgb" in message, message
    assert ("frame 3" in message) if damage == "undecodable-chunk" else "shorter than its own index" in message


# -- train checks the store first ----------------------------------------------------------------
def _missing_rays(store: Path) -> None:
    shutil.rmtree(store / "data/cameras/agentview/rays")


def _k_shape(store: Path) -> None:
    meta_path = store / "data/cameras/agentview/intrinsics/zarr.json"
    meta = json.loads(meta_path.read_text())
    meta["shape"][-1] = 4
    meta["chunk_grid"]["configuration"]["chunk_shape"][-1] = 4
    meta_path.write_text(json.dumps(meta))


def _task_index(store: Path) -> None:
    zarr.open_array(str(store / fmt.EPISODE_TASK), mode="r+")[1] = 7


def _uncalibrated(store: Path) -> None:
    root = zarr.open_group(str(store), mode="r+")
    info = dict(root.attrs[fmt.ATTRS_KEY])
    info["cameras"]["sideview"]["has_extrinsics"] = False
    root.attrs[fmt.ATTRS_KEY] = info


DEFECTS = {  # defect -> (damage, words of the error line)
    "missing-array": (_missing_rays, "data/cameras/agentview/rays is missing"),
    "K-shape": (_k_shape, "data/cameras/agentview/intrinsics is (3, 4) per frame, expected (3, 3)"),
    "episode-index": (_task_index, "episode 1 has task index 7"),
    "uncalibrated": (_uncalibrated, "['sideview'] are uncalibrated"),
    "smaller-than-a-batch": (lambda s: None, "16 frames, fewer than one batch of 32"),
}


@pytest.mark.parametrize("defect", list(DEFECTS))
def test_train_refuses_a_bad_store_before_building_the_model(small: Path, tmp_path: Path, defect: str,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    import raydata.train.loop as loop

    def never(*args: object, **kwargs: object) -> None:
        raise AssertionError("the model was built before the store was checked")

    monkeypatch.setattr(loop, "build_model", never)
    store = _copy(small, tmp_path)
    damage, words = DEFECTS[defect]
    damage(store)
    batch = "32" if defect == "smaller-than-a-batch" else "8"
    for extra in (["--dry-run"], ["--steps", "1", "--out", str(tmp_path / "run")]):
        code, out = _invoke(["train", "rayvit", "--store", str(store), "--preset", "tiny", "--batch-size", batch,
                             *extra])
        assert code == 1 and words in _one_error_line(out), out


# -- checkpoints, devices, storage options -------------------------------------------------------
def _checkpoint(tmp_path: Path, breaks: str) -> Path:
    import torch

    from raydata.train.checkpoint import save_checkpoint
    from raydata.train.config import preset

    meta = {"cameras": ["agentview"], "anchor": None, "image_size": [32, 32], "action_dim": 4,
            "camera_info": {"agentview": {"patch_size": 16, "distortion": None}}, "tasks": ["lift"],
            "task_embedding": np.zeros((1, 16), np.float32), "world_frame": "table"}
    config = preset("tiny").to_dict()
    if breaks == "missing-cameras":
        del meta["cameras"]
    elif breaks == "image-size-type":
        meta["image_size"] = "32x32"
    elif breaks == "config-field-type":
        config["policy"]["num_blocks"] = "two"
    elif breaks == "ray-quantum-type":
        meta["camera_info"]["agentview"]["ray_quantum"] = "0.001"  # type: ignore[index]
    elif breaks == "weights":
        pass  # an empty state dict: the model's every key is missing
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, {"model": {}, "ema": {"w": torch.zeros(1)} if breaks == "weights" else {},
                           "config": config, "meta": meta, "step": 1})
    return path


@pytest.mark.parametrize("breaks, words", [("missing-cameras", "lacks meta.cameras"),
                                           ("image-size-type", "meta.image_size must be [height, width]"),
                                           ("config-field-type", "policy.num_blocks: expected int"),
                                           ("ray-quantum-type", "meta.camera_info.agentview.ray_quantum must be"),
                                           ("weights", "ema weights do not fit")])
def test_eval_checkpoint_fields(tmp_path: Path, breaks: str, words: str) -> None:
    from raydata.train.checkpoint import CheckpointError
    from raydata.train.rollout import Policy

    path = _checkpoint(tmp_path, breaks)
    with pytest.raises(CheckpointError, match=str(path)) as info:
        Policy.load(path, device="cpu")
    assert words in str(info.value) and "\n" not in str(info.value)
    if breaks == "missing-cameras":  # and through the command line
        code, out = _invoke(["eval", "--checkpoint", str(path), "--episodes", "1", "--device", "cpu"])
        assert code == 1 and words in _one_error_line(out)


@pytest.mark.parametrize("command", ["train", "eval"])
def test_unknown_device(small: Path, tmp_path: Path, command: str) -> None:
    args = (["train", "rayvit", "--store", str(small), "--preset", "tiny", "--dry-run"] if command == "train"
            else ["eval", "--checkpoint", str(tmp_path), "--episodes", "1"])
    code, out = _invoke([*args, "--device", "gpu0"])
    assert code == 1 and "--device 'gpu0': not a torch device" in _one_error_line(out)


@pytest.mark.parametrize("option, words", [("bogus=1", "unknown storage option 'bogus'"),
                                           ("client_kwargs=eu-west-1", "client_kwargs='eu-west-1' must be a JSON"),
                                           ("endpoint_url", "expected KEY=VALUE")])
def test_bad_storage_option(option: str, words: str) -> None:
    pytest.importorskip("s3fs")
    # refused before any connection: the endpoint is a closed port
    code, out = _invoke(["info", "s3://bucket/s.zarr", "--storage-option", option,
                         "--storage-option", "endpoint_url=http://127.0.0.1:9"])
    assert code in (1, 2) and words in out and "Traceback" not in out, out


@pytest.mark.parametrize("where, name", [("top", 5), ("top", "bloscx"), ("sharding", 7)])
def test_wrong_codec_name_in_zarr_json(small: Path, tmp_path: Path, where: str, name: object) -> None:
    store = _copy(small, tmp_path)
    array = "data/action" if where == "top" else "data/cameras/agentview/rgb"
    meta_path = store / array / "zarr.json"
    meta = json.loads(meta_path.read_text())
    codecs = meta["codecs"] if where == "top" else meta["codecs"][0]["configuration"]["codecs"]
    codecs[1 if where == "top" else 0]["name"] = name
    meta_path.write_text(json.dumps(meta))
    code, out = _invoke(["validate", str(store)])
    line = next(line for line in out.splitlines() if line.startswith("error:"))
    assert code == 1 and array in line and "TypeError" not in line, out
    assert (json.dumps(name) if isinstance(name, int) else repr(name)) in line


# -- full disks and unwritable folders -----------------------------------------------------------
WRITERS = {
    "rays": lambda s, o: ["rays", s, "--patch-size", "8"],
    "export-lerobot": lambda s, o: ["export", s, "--format", "lerobot-v3", "-o", o],
    "export-dp": lambda s, o: ["export", s, "--format", "diffusion-policy", "-o", o],
    "view": lambda s, o: ["view", s, "-o", o + ".rrd"],
    "sheet": lambda s, o: ["sheet", s, "-o", o + ".png"],
    "merge": lambda s, o: ["merge", s, "-o", o],
}


def _file_size_limit() -> None:
    # every write past 2 kB fails with EFBIG, as on a full disk (SIGXFSZ ignored: no kill)
    resource.setrlimit(resource.RLIMIT_FSIZE, (2048, 2048))
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)


@pytest.mark.slow
@pytest.mark.parametrize("command", list(WRITERS))
def test_full_disk_is_one_line_and_leaves_nothing(small: Path, tmp_path: Path, command: str) -> None:
    store = _copy(small, tmp_path)
    out = tmp_path / "out"
    before = sorted(p.name for p in tmp_path.iterdir())
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONDONTWRITEBYTECODE": "1"}
    result = subprocess.run([sys.executable, "-m", "raydata", *WRITERS[command](str(store), str(out))],
                            capture_output=True, text=True, preexec_fn=_file_size_limit, env=env, timeout=120)
    line = _one_error_line(result.stderr)
    assert result.returncode == 1, result.stderr
    assert "cannot write" in line and (str(store) if command == "rays" else str(out)) in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no output, no .partial


def test_view_into_an_unwritable_system_folder(small: Path) -> None:
    code, out = _invoke(["view", str(small), "-o", "/proc/x.rrd"])
    assert code == 1 and "/proc/x.rrd" in _one_error_line(out)
    assert not Path("/proc/.x.rrd.partial").exists()


# -- issue 20 item 7: silent or demanding commands -----------------------------------------------
def test_rays_on_a_store_without_poses_says_so(small: Path, tmp_path: Path) -> None:
    store = _copy(small, tmp_path)
    root = zarr.open_group(str(store), mode="r+")
    info = dict(root.attrs[fmt.ATTRS_KEY])
    for c in info["cameras"].values():
        c["has_extrinsics"] = c["calibrated"] = False
    root.attrs[fmt.ATTRS_KEY] = info
    code, out = _invoke(["rays", str(store)])
    assert code == 1 and "no camera has both K and a pose" in _one_error_line(out) and "agentview (no pose)" in out


def test_calibrate_store_uses_the_store_k(small: Path) -> None:
    from raydata.calib.workflow import resolve_intrinsics

    K, _, source = resolve_intrinsics(None, "agentview", None, str(small))
    stored = StoreReader(str(small)).lowdim(fmt.camera_array("agentview", "intrinsics"))[0]
    assert np.allclose(K, stored) and "the store's K" in source


def test_calibrate_from_droid_names_a_yaml_file(tmp_path: Path) -> None:
    from raydata.calibration_files import CameraCalibration, save_calibration_file

    path = tmp_path / "cam.yaml"
    save_calibration_file(path, [CameraCalibration(name="cam", height=32, width=32, K=np.eye(3))], format="ros")
    code, out = _invoke(["calibrate", "--from", "droid", str(path)])
    assert code == 1 and "is a ros calibration file, not droid" in _one_error_line(out)


@pytest.mark.parametrize("flags, refused", [({"calibrated": True}, False),     # an older store: no has_* flags
                                            ({"calibrated": False}, True),
                                            ({"has_intrinsics": True, "has_extrinsics": False}, True)])
def test_train_preflight_and_info_agree_on_calibration(small: Path, tmp_path: Path, flags: dict[str, bool],
                                                       refused: bool) -> None:
    """One rule (``CameraMeta.uncalibrated``) decides: train refuses exactly the cameras info calls uncalibrated."""
    from raydata.store import StoreReader
    from raydata.train.config import preset
    from raydata.train.preflight import check_store

    store = _copy(small, tmp_path)
    root = zarr.open_group(str(store), mode="r+")
    info = dict(root.attrs[fmt.ATTRS_KEY])
    cam = info["cameras"]["sideview"]
    for key in ("calibrated", "has_intrinsics", "has_extrinsics"):
        cam.pop(key, None)
    cam.update(flags)
    root.attrs[fmt.ATTRS_KEY] = info
    cfg = preset("tiny")
    cfg.data.store, cfg.optim.batch_size = str(store), 8
    label = StoreReader(str(store)).cameras["sideview"].calibration_label()
    assert label.startswith("uncalibrated") == refused
    if refused:
        with pytest.raises(Exception, match=r"\['sideview'\] are uncalibrated"):
            check_store(cfg, StoreReader(str(store)))
    else:
        check_store(cfg, StoreReader(str(store)))
