"""The typed store attrs (raydata.store.spec): round trips, older layouts, one-line errors."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_store_fixtures import V1_R3, V1_R3_CAMERAS, _copy, _edit_attrs

from raydata.store import StoreReader, validate_store
from raydata.store.spec import AttrsError, CameraMeta, StoreInfo


def _raw_attrs(store: Path) -> dict[str, Any]:
    return json.loads((store / "zarr.json").read_text())["attributes"]["raydata"]


def test_v1_r3_attrs_round_trip_unchanged() -> None:
    """``from_attrs`` then ``to_attrs`` gives the stored document back: a rewrite loses and adds nothing."""
    raw = _raw_attrs(V1_R3)
    assert StoreInfo.from_attrs(raw).to_attrs() == raw
    assert list(StoreInfo.from_attrs(raw).to_attrs()) == list(raw)  # key order too (the writer's)


def test_older_store_without_has_flags_and_newer_keys(tmp_path: Path) -> None:
    """A store from before ``has_intrinsics``/``has_extrinsics``, codecs, lens records, mounts and bindings
    reads with today's defaults (``calibrated`` stands for both flags)."""
    store = _copy(tmp_path)
    dropped = ("has_intrinsics", "has_extrinsics", "distortion_model", "image_codec", "jpeg_quality", "frame_id",
               "mount")

    def old(info: dict[str, Any]) -> None:
        for c in info["cameras"].values():
            for key in dropped:
                c.pop(key)
        for key in ("binding", "fps", "world_frame"):
            info.pop(key)
        info["later_key"] = {"kept": True}
        info["cameras"]["wrist"]["lens_note"] = "kept"
    _edit_attrs(store, old)
    r = StoreReader(store)
    assert (r.fps, r.info.world_frame, r.info.binding) == (None, None, None)
    assert [(c.has_intrinsics, c.has_extrinsics, c.image_codec, c.mount) for c in r.cameras.values()] == [
        (True, True, None, None), (True, True, None, None), (False, False, None, None)]
    assert r.camera_info("front").distortion == V1_R3_CAMERAS["front"].distortion
    assert r.info.extra == {"later_key": {"kept": True}} and r.cameras["wrist"].extra == {"lens_note": "kept"}
    again = r.info.to_attrs()
    assert again["later_key"] == {"kept": True} and again["cameras"]["wrist"]["lens_note"] == "kept"
    assert np.array_equal(r.rays("wrist", 0, 6), StoreReader(V1_R3).rays("wrist", 0, 6))
    problems = [str(p) for p in validate_store(store) if p.severity == "error"]
    assert "error: attrs: attrs['raydata'] lacks 'fps'" in problems
    assert "error: attrs cameras.front: lacks ['has_intrinsics', 'has_extrinsics']" in problems


def test_unusable_camera_entry_is_one_line_per_camera(tmp_path: Path) -> None:
    store = _copy(tmp_path)

    def garble(info: dict[str, Any]) -> None:
        info["cameras"]["front"]["height"] = "32"
        info["cameras"]["raw"] = 7
    _edit_attrs(store, garble)
    with pytest.raises(AttrsError, match=r"attrs cameras.front: height, width, patch_size \['32', 32, 16\] must be"):
        StoreReader(store)
    assert [str(p) for p in validate_store(store)] == [
        "error: attrs cameras.front: height, width, patch_size ['32', 32, 16] must be positive integers",
        "error: attrs cameras.raw: is int, not a mapping"]


def test_camera_meta_defaults() -> None:
    meta = CameraMeta.from_attrs({"height": 4, "width": 6, "patch_size": 2})
    assert (meta.has_intrinsics, meta.calibrated, meta.distortion, dict(meta.calibration)) == (False, False, None, {})
    assert meta.to_attrs()["distortion_model"] == "none"


#: Keys of ``attrs["raydata"]`` that only raydata/store/spec.py may spell (as string constants).
#: Left off: ``tasks``, ``cameras``, ``fps``, ``world_frame``, ``action``, ``state`` and ``format`` are
#: also keys of a dozen other documents (the dataset manifest, ``--json`` outputs, ROS recipes, converter
#: metadata, calibration files), so an allowlist of them would be longer than it is useful; raydata
#: reads and writes them in the store's attrs through :class:`StoreInfo` fields all the same.
SPEC_ONLY_KEYS = {"has_intrinsics", "has_extrinsics", "calibrated", "binding", "conventions", "created",
                  "task_embedding", "stats", "source", "version", "writer"}
#: Files where one of those words is another document's key, with the reason.
OTHER_DOCUMENTS = {
    ("raydata/train/meta.py", "task_embedding"): "the checkpoint's own task_embedding table, not the store's",
    ("raydata/cli/store_cmds.py", "task_embedding"): "`raydata info --json`: whether meta/task_embedding exists",
    ("raydata/cli/store_cmds.py", "source"): "`raydata info --json`'s source entry (filled from StoreInfo.source)",
    ("raydata/cli/convert_cmd.py", "source"): "a column title of the conversion report table",
    ("raydata/sim/record.py", "source"): "a simulator camera's calibration provenance (where K and the pose come from)",
    ("raydata/dataset.py", "stats"): "the dataset manifest's per-shard and merged statistics",
    ("raydata/dataset.py", "version"): "the dataset manifest's version",
    ("raydata/train/checkpoint.py", "version"): "the checkpoint's format version",
    ("raydata/interop/lerobot.py", "version"): "the pyarrow version in LeRobot's parquet metadata",
    ("raydata/interop/rerun_view.py", "writer"): "matching rerun's error message about its writer",
}
ROOT = Path(__file__).resolve().parent.parent


def test_store_attr_keys_are_spelled_only_in_the_spec() -> None:
    import ast

    found = []
    for folder in ("raydata", "converters"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if rel == "raydata/store/spec.py":
                continue
            for node in ast.walk(ast.parse(path.read_text(), rel)):
                if (isinstance(node, ast.Constant) and node.value in SPEC_ONLY_KEYS
                        and (rel, node.value) not in OTHER_DOCUMENTS):
                    found.append(f"{rel}:{node.lineno}: {node.value!r}")
    assert not found, "store attr keys outside raydata/store/spec.py (use StoreInfo / CameraMeta):\n" + "\n".join(found)


def test_the_allowlist_is_still_needed() -> None:
    """An allowlist entry whose file no longer spells the key goes (so the list stays short)."""
    for rel, key in OTHER_DOCUMENTS:
        assert f'"{key}"' in (ROOT / rel).read_text(), (rel, key)


def test_v1_r3_typed_records() -> None:
    r = StoreReader(V1_R3)
    assert (r.info.world_frame, r.info.writer) == ("table", "raydata 0.1.0")
    assert r.info.binding["scheme"] == "blake2b64-key/1"
    assert r.info.action_names == ["x", "y", "z", "grip"] and r.info.state_names("qpos") == ["j0", "j1"]
    assert r.info.action_dim == 4 and r.info.state_dims() == {"qpos": 2}
    assert [c.calibration_label() for c in r.cameras.values()] == ["apriltag 0.31px", "synthetic",
                                                                   "uncalibrated (no K, no pose)"]
    assert [(c.image_codec, c.codec.get("jpeg_quality")) for c in r.cameras.values()] == [("jpeg", 90)] * 3
    assert r.camera("wrist").patch_size == 8 and r.camera("wrist").mount == "eye_in_hand"


def test_writer_changes_only_what_it_means_to_in_an_older_store(tmp_path: Path) -> None:
    """Provenance, a dropped episode and a typed update leave the rest of an older store's attrs as stored
    (keys it lacks stay absent, camera entries keep their layout, key order holds)."""
    from raydata.store import StoreWriter

    store = _copy(tmp_path)

    def old(info: dict[str, Any]) -> None:
        for c in info["cameras"].values():
            c.pop("has_intrinsics")
        info.pop("fps")
        info["later_key"] = 1
    _edit_attrs(store, old)
    before = _raw_attrs(store)
    with StoreWriter(store) as writer:
        record = writer.provenance
        record["attempts"] = {"a": {"success": False}}
        with pytest.raises(RuntimeError), writer.episode("dropped", "a new task"):
            raise RuntimeError("the episode fails")
        writer.update_info(writer.store_info.with_names(state_names={"qpos": ["a", "b"]}))
        assert writer.provenance is record  # the live record survives typed updates
        writer.write_attrs()
    after = _raw_attrs(store)
    assert list(after) == list(before) and "fps" not in after
    assert after["cameras"] == before["cameras"]
    assert after["source"] == {**before["source"], "attempts": {"a": {"success": False}}}
    assert after["state"] == {"qpos": {"names": ["a", "b"], "dim": 2}}
    assert {k: v for k, v in after.items() if k not in ("source", "state")} == {
        k: v for k, v in before.items() if k not in ("source", "state")}
