"""The ray pathway end to end (benchmarks/ray_pathway.py, reduced): a task only camera geometry solves.

Guards what a success table cannot see: the writer's rays (frames, patch order, pooling), the
encoders' ray injection and the rollout's recomputed rays. The ray model must beat the best
pose-blind predictor by a wide margin, rgb must not, and feeding broken rays at evaluation (zeros,
or rays in the camera's frame) must lose the advantage.
"""

from __future__ import annotations

import importlib.util
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "ray_pathway.py"
# rayvit carries both injection paths (ray class token and ray patch features); rayvit-cls alone is
# left to the full benchmark, so the two arms train side by side on 2 cores in about 2 minutes.
ARMS = ("rgb", "rayvit")


def _bench():
    spec = importlib.util.spec_from_file_location("ray_pathway", BENCH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["ray_pathway"] = module  # dataclasses resolve their module by name
    if str(BENCH.parent) not in sys.path:  # spawned trainers import it by name (they inherit sys.path)
        sys.path.append(str(BENCH.parent))
    spec.loader.exec_module(module)
    return module


rp = _bench()


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("ray_pathway")
    return out, rp.run(out, rp.SIZES["quick"], workers=2, threads=1, encoders=ARMS)


@pytest.mark.slow
def test_ray_models_beat_the_pose_blind_bound_and_rgb_does_not(report):
    _, r = report
    b = r["bounds"]["in_range"]
    assert b["bound"] == pytest.approx(b["bound_expected"], abs=0.08)  # the analytic optimum, on this sample
    for enc in set(rp.RAY_ENCODERS) & set(ARMS):
        arm = r["arms"][enc]
        # measured 0.11x at the quick size; the full benchmark holds the 0.2x
        assert arm["in_range"] <= 0.4 * b["bound"], (enc, arm)
        assert arm["in_range_wrong_rays"] >= 0.8 * b["bound"], (enc, arm)
    assert r["arms"]["rgb"]["in_range"] >= 0.9 * b["bound"], r["arms"]["rgb"]


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["zero", "camera frame"])
def test_broken_rays_at_evaluation_lose_the_advantage(report, monkeypatch, damage):
    """Rays that reach the encoder wrong (zeroed, or in the camera's own frame instead of the world's)
    must show: the trained ray model loses its advantage over the pose-blind bound.

    Not tested: the patch order. The task needs only the camera's global pose, which every patch's
    ray carries, so a transposed and flipped 2x2 ray grid left the quick model's nMSE unchanged
    (0.030 vs 0.031): this task cannot see it."""
    import raydata.train.rollout as rollout

    out, r = report
    original = rollout.patch_rays

    def broken(K, cam_from_world, *args, **kwargs):
        if damage == "zero":
            return np.zeros_like(original(K, cam_from_world, *args, **kwargs))
        return original(K, np.broadcast_to(np.eye(4), np.shape(cam_from_world)), *args, **kwargs)

    monkeypatch.setattr(rollout, "patch_rays", broken)
    size = rp.SIZES["quick"]
    rng = np.random.default_rng(123)
    split = rp.make_split(rng, rng.uniform(-60, 60, size.eval_episodes), size.eval_frames, size.image)
    good = r["arms"]["rayvit"]["in_range"]
    scores = rp.evaluate_arm(out / "runs" / "rayvit", "rayvit", {"s": split}, replace(size, samples=2))
    assert scores["s"] > max(3 * good, 0.5 * r["bounds"]["in_range"]["bound"]), (damage, scores, good)


@pytest.mark.slow  # 65 s measured on the loaded shared 2-core box
def test_rollout_policy_predicts_what_the_trained_model_samples_on_training_frames(tmp_path):
    """The evaluation path (rollout Policy: its own image stacking, rays recomputed from K and pose,
    language lookup, un-normalisation) gives bit for bit the training model's sample on the loader's
    batch. A mismatch between the two preprocessing paths would read as "the policy learned nothing"."""
    from raydata.store import StoreReader
    from raydata.store import format as fmt
    from raydata.train.data import StoreDataset, load_arrays
    from raydata.train.rollout import Policy

    torch.set_num_threads(1)
    size = replace(rp.SIZES["quick"], episodes=4, frames=2, steps=2, batch=4)
    rng = np.random.default_rng(0)
    split = rp.make_split(rng, rng.uniform(-60, 60, size.episodes), size.frames, size.image)
    store = rp.write_store(tmp_path / "pose.zarr", split, size.frames, size.image)
    rp.train_arm((store, tmp_path / "run", "rayvit", size, 1))
    policy = Policy.load(tmp_path / "run" / "checkpoints" / "last.pt", device="cpu")
    model, reader = policy.model, StoreReader(str(store))
    arrays = load_arrays(reader, policy.cameras, 1, True, model.cfg.policy.lang_dim, None,
                         model.action_mean.numpy(), model.action_std.numpy(), patch_size=16)
    idx = np.arange(reader.num_frames)
    batch = StoreDataset(arrays)[idx]
    K = reader.lowdim(fmt.camera_array(rp.CAMERA, "intrinsics"))[idx]
    T = reader.lowdim(fmt.camera_array(rp.CAMERA, "cam_from_world"))[idx]
    np.testing.assert_allclose(np.moveaxis(policy.rays({rp.CAMERA: K}, {rp.CAMERA: T}), 0, 1),
                               batch["rays"].numpy(), atol=1e-4)
    rollout = policy({rp.CAMERA: split.images}, {rp.CAMERA: K}, {rp.CAMERA: T}, rp.TASK,
                     generator=torch.Generator().manual_seed(0))
    trained = model.unnormalize(model.sample(batch["images"], batch["rays"], batch["lang"],
                                             generator=torch.Generator().manual_seed(0))).numpy()
    np.testing.assert_allclose(rollout, trained, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(batch["images"].numpy()[:, 0], split.images)
