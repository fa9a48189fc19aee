"""A checkpoint written by an older trainer (tests/fixtures/checkpoint_r3, raw-dict metadata) still
loads through the public rollout and evaluation paths, with the fields it was trained with."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from raydata.train.checkpoint import load_checkpoint  # noqa: E402
from raydata.train.rollout import Policy  # noqa: E402

RUN = Path(__file__).parent / "fixtures" / "checkpoint_r3"
LAST = RUN / "checkpoints" / "last.pt"
CAMERAS = ["agentview", "robot0_eye_in_hand", "sideview"]
TASKS = ["lift the ball", "push the ball"]


def _observation() -> tuple[dict, dict, dict]:
    rng = np.random.default_rng(0)
    K = np.array([[32.0, 0, 16], [0, 32.0, 16], [0, 0, 1]])
    pose = np.eye(4)
    pose[2, 3] = 0.5
    images = {c: rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for c in CAMERAS}
    return images, {c: K for c in CAMERAS}, {c: pose for c in CAMERAS}


def test_fixture_is_small_and_plain_data():
    assert LAST.stat().st_size < 2 * 1024 * 1024 and (RUN / "config.json").is_file()
    meta = load_checkpoint(LAST)["meta"]
    assert isinstance(meta, dict)  # the stored form stays plain data, whatever type the loader builds from it
    assert meta["cameras"] == CAMERAS and meta["image_size"] == [32, 32] and meta["action_dim"] == 4


def test_old_checkpoint_loads_with_its_metadata_and_acts():
    policy = Policy.load(LAST, device="cpu")
    assert policy.cameras == CAMERAS and policy.tasks == TASKS
    assert policy.task_embedding.shape == (2, 32) and policy.task_embedding.dtype == np.float32
    assert policy.model.encoder.uses_rays
    images, K, T = _observation()
    rays = policy.rays(K, T)
    assert rays.shape == (3, 2, 2, 6) and rays.dtype == np.float32
    actions = policy(images, K, T, "push the ball", generator=torch.Generator().manual_seed(0))
    assert actions.shape == (10, 4) and np.isfinite(actions).all()
    again = policy(images, K, T, "push the ball", generator=torch.Generator().manual_seed(0))
    np.testing.assert_array_equal(actions, again)
    two = lambda d: {c: np.stack([v, v]) for c, v in d.items()}  # noqa: E731
    batched = policy(two(images), two(K), two(T), "lift the ball")
    assert batched.shape == (2, 10, 4)


def test_old_checkpoint_loads_for_evaluation_without_its_store():
    pytest.importorskip("mujoco")
    from raydata.evaluate import TrainedPolicy

    # The store it names was a temporary folder: the world frame must come from the checkpoint itself.
    loaded = TrainedPolicy.load(RUN, device="cpu")
    assert loaded.world_frame == "table" and list(loaded.cameras) == CAMERAS and loaded.image_size == (32, 32)
    assert loaded.name == str(LAST)


def test_typed_metadata_reads_the_old_layout_and_writes_it_back_unchanged():
    from raydata.train.meta import CheckpointCamera, CheckpointMeta

    stored = load_checkpoint(LAST)["meta"]
    meta = CheckpointMeta.from_plain(stored, LAST)
    assert meta.cameras == tuple(CAMERAS) and meta.anchor == "robot0_eye_in_hand" and meta.image_size == (32, 32)
    assert meta.action_dim == 4 and meta.tasks == tuple(TASKS) and meta.world_frame == "table"
    assert meta.camera_info["sideview"] == CheckpointCamera(patch_size=16, distortion=None, ray_quantum=2.0 ** -14)
    assert meta.weights_info is not None and meta.weights_info.startswith("RANDOM INIT")
    plain = meta.to_plain()
    assert list(plain) == list(stored)  # the same keys, in the order the old trainer wrote them
    np.testing.assert_array_equal(plain.pop("task_embedding"), stored.pop("task_embedding"))
    assert plain == stored
    assert CheckpointMeta.from_plain(meta.to_plain()) == meta


def test_typed_metadata_fills_in_keys_older_checkpoints_lack():
    from raydata.train.meta import CheckpointMeta

    stored = load_checkpoint(LAST)["meta"]
    for key in ("store", "world_frame", "weights_info"):
        del stored[key]
    for entry in stored["camera_info"].values():
        del entry["ray_quantum"]  # before compact rays: exact rays
    meta = CheckpointMeta.from_plain(stored, LAST)
    assert meta.store is None and meta.world_frame is None and meta.weights_info is None
    assert all(info.ray_quantum is None for info in meta.camera_info.values())


def test_typed_metadata_refuses_a_garbled_lens_in_one_line():
    from raydata.train.checkpoint import CheckpointError
    from raydata.train.meta import CheckpointMeta

    stored = load_checkpoint(LAST)["meta"]
    stored["camera_info"]["agentview"]["distortion"] = {"model": "fisheye9", "coeffs": [0.1]}
    with pytest.raises(CheckpointError, match=r"last.pt: checkpoint field meta.camera_info.agentview.distortion: "
                                              r"unknown distortion model 'fisheye9'"):
        CheckpointMeta.from_plain(stored, LAST)


def test_best_of_selection_keeps_the_highest_default_rate_and_reports_every_candidate(tmp_path):
    pytest.importorskip("mujoco")
    from raydata.evaluate import Candidate, EpisodeRecord, EvalResult, Selection, TrainedPolicy, best_of
    from raydata.sim.perturb import PerturbRanges

    policy = TrainedPolicy.load(RUN, device="cpu")

    def candidate(name: str, successes: list[bool]) -> Candidate:
        result = EvalResult(task="Lift", policy=name, episodes=len(successes), conditions=["default"],
                            ranges=PerturbRanges(), seed=0, max_steps=10, world_frame="table",
                            records=[EpisodeRecord("default", i, i, ok, 10, 1, 0.1)
                                     for i, ok in enumerate(successes)])
        return Candidate(tmp_path / name, policy, result)

    candidates = [candidate("epoch_001.pt", [True, False]), candidate("epoch_002.pt", [True, True]),
                  candidate("epoch_003.pt", [True, True])]
    best = best_of({c.checkpoint: c.result.success_rate("default") for c in candidates})
    assert best.name == "epoch_003.pt"  # a tie goes to the later epoch
    report = Selection(candidates, candidates[2]).to_dict()
    assert report["policy"] == "epoch_003.pt" and report["selection"]["selected"].endswith("epoch_003.pt")
    assert [c["default"] for c in report["selection"]["candidates"]] == [0.5, 1.0, 1.0]
    assert "selection" not in Selection(candidates[:1], candidates[0]).to_dict()
    assert policy.patch_size == 16


def test_best_of_without_the_default_condition_is_refused_before_any_rollout(tmp_path):
    pytest.importorskip("mujoco")
    import shutil

    from raydata.evaluate import EvalError, evaluate_selected

    ckpts = tmp_path / "run" / "checkpoints"
    ckpts.mkdir(parents=True)
    for e in (1, 2):
        shutil.copy(LAST, ckpts / f"epoch_{e:03d}.pt")
    with pytest.raises(EvalError, match="include default in --conditions"):
        evaluate_selected(tmp_path / "run", "Lift", "best-of", conditions=["variant"])
