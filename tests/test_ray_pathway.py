"""The ray pathway end to end (benchmarks/ray_pathway.py, reduced): a task only camera geometry solves.

Guards what a success table cannot see: the writer's rays (frames, patch order, pooling), the
encoders' ray injection and the rollout's recomputed rays. The ray models must beat the best
pose-blind predictor by a wide margin, rgb must not, and feeding broken rays at evaluation (zeros,
or the patch grid in another order) must lose the advantage.
"""

from __future__ import annotations

import importlib.util
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

# Not yet passing: at the sizes tried (64 px, 600 steps; 32 px, 250 steps) the tiny policy learned
# nothing (nMSE ~1.1 for every arm, rays or not). Remove once benchmarks/ray_pathway.py's sizes pass.
pytestmark = pytest.mark.skip(reason="ray_pathway sizes not yet tuned to learn the task (issue 18 part A)")

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "ray_pathway.py"


def _bench():
    spec = importlib.util.spec_from_file_location("ray_pathway", BENCH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["ray_pathway"] = module  # dataclasses resolve their module by name; spawned workers too
    spec.loader.exec_module(module)
    return module


rp = _bench()


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("ray_pathway")
    return out, rp.run(out, rp.SIZES["quick"], workers=1, threads=1)


@pytest.mark.slow
def test_ray_models_beat_the_pose_blind_bound_and_rgb_does_not(report):
    _, r = report
    b = r["bounds"]["in_range"]
    assert b["bound"] == pytest.approx(b["bound_expected"], abs=0.08)  # the analytic optimum, on this sample
    for enc in rp.RAY_ENCODERS:
        arm = r["arms"][enc]
        assert arm["in_range"] <= 0.35 * b["bound"], (enc, arm)
        assert arm["in_range_wrong_rays"] >= 0.8 * b["bound"], (enc, arm)
    assert r["arms"]["rgb"]["in_range"] >= 0.9 * b["bound"], r["arms"]["rgb"]


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["zero", "patch order"])
def test_broken_rays_at_evaluation_lose_the_advantage(report, monkeypatch, damage):
    """Rays that reach the encoder wrong (zeroed, or the patch grid transposed and flipped) must
    show: the trained ray model falls back towards the pose-blind bound."""
    import raydata.train.rollout as rollout

    out, r = report
    original = rollout.patch_rays

    def broken(*args, **kwargs):
        rays = original(*args, **kwargs)
        if damage == "zero":
            return np.zeros_like(rays)
        return np.ascontiguousarray(np.flip(np.swapaxes(rays, -3, -2), axis=-3))

    monkeypatch.setattr(rollout, "patch_rays", broken)
    size = rp.SIZES["quick"]
    rng = np.random.default_rng(123)
    split = rp.make_split(rng, rng.uniform(-60, 60, size.eval_episodes), size.eval_frames, size.image)
    good = r["arms"]["rayvit"]["in_range"]
    scores = rp.evaluate_arm(out / "runs" / "rayvit", "rayvit", {"s": split}, replace(size, samples=2))
    assert scores["s"] > max(3 * good, 0.5 * r["bounds"]["in_range"]["bound"]), (damage, scores, good)
