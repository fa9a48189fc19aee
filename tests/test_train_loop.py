"""RayViT training end to end on small synthetic stores: data, overfit, resume, DDP, CLI, rollout."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from torch.utils.data import DataLoader
from train_fixtures import read_metrics, tiny_cfg

from raydata.cli import main
from raydata.store import StoreReader
from raydata.store import format as fmt
from raydata.train import data as train_data
from raydata.train.data import BatchIndexSampler, DecodedCache, StoreDataset, load_arrays
from raydata.train.loop import train
from raydata.train.rollout import Policy
from raydata.train.synthetic import HAND_CAMERA


def test_batches_come_from_the_store(store: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    reader = StoreReader(store)
    cams = sorted(reader.cameras)
    mean, std = np.zeros(4, np.float32), np.ones(4, np.float32)
    arrays = load_arrays(reader, cams, 10, True, 512, tmp_path / "cache", mean, std)
    assert all(isinstance(a, np.memmap) for a in arrays.rgb + arrays.rays)
    last = reader.episode_range(0)[1] - 1
    batch = StoreDataset(arrays)[[0, last - 2, 30]]
    assert batch["images"].shape == (3, 3, 32, 32, 3) and batch["images"].dtype == torch.uint8
    assert batch["rays"].shape == (3, 3, 2, 2, 6)
    for v, cam in enumerate(cams):
        np.testing.assert_array_equal(batch["images"][2, v].numpy(),
                                      reader.read(fmt.camera_array(cam, "rgb"), 30, 31)[0])
        np.testing.assert_array_equal(batch["rays"][1, v].numpy(), reader.rays(cam, last - 2, last - 1)[0])
    actions = reader.lowdim(fmt.ACTION)
    np.testing.assert_array_equal(batch["actions"][1, :3].numpy(), actions[last - 2 : last + 1])
    np.testing.assert_array_equal(batch["actions"][1, 3:].numpy(),
                                  np.repeat(actions[last : last + 1], 7, 0))  # end padding
    # a DataLoader worker gathers into shared memory: same batch, and no copy on the way to this process
    loader = DataLoader(StoreDataset(arrays), batch_size=None, sampler=[[0, last - 2, 30]], num_workers=1)
    from_worker = next(iter(loader))
    assert from_worker.keys() == batch.keys() and all(torch.equal(from_worker[k], batch[k]) for k in batch)
    # ... every tensor of a worker's batch a view of one shared block, so sending it passes one descriptor
    monkeypatch.setattr(train_data, "get_worker_info", lambda: object())
    in_worker = StoreDataset(arrays)[[0, last - 2, 30]]
    assert all(torch.equal(in_worker[k], batch[k]) for k in batch) and all(t.is_shared() for t in in_worker.values())
    assert len({t.untyped_storage().data_ptr() for t in in_worker.values()}) == 1
    # the cache is reused, not rebuilt, and keyed by the store contents
    cache = DecodedCache(reader, tmp_path / "cache")
    stamp = cache.path(fmt.camera_array(cams[0], "rgb")).stat().st_mtime_ns
    load_arrays(reader, cams, 10, True, 512, tmp_path / "cache", mean, std)
    assert cache.path(fmt.camera_array(cams[0], "rgb")).stat().st_mtime_ns == stamp
    ram = load_arrays(reader, cams, 10, False, 512, None, mean, std)
    assert ram.rays is None and not isinstance(ram.rgb[0], np.memmap)


@pytest.mark.parametrize("specs", [
    {"a": ((3, 5), np.uint8), "b": ((7,), np.float32), "c": ((2, 3, 4), np.int64)},
    {"one": ((1,), np.uint8)},
    {"empty": ((0, 4), np.float32), "after": ((3,), np.float64), "scalar": ((), np.int32)},
])
def test_shared_tensors_are_disjoint_aligned_views_of_one_block(specs: dict) -> None:
    out = train_data.shared_tensors(specs)
    assert {k: (tuple(t.shape), t.numpy().dtype) for k, t in out.items()} == {k: (s, np.dtype(d))
                                                                                for k, (s, d) in specs.items()}
    assert all(t.is_shared() and t.is_contiguous() and t.data_ptr() % 64 == 0 for t in out.values())
    assert len({t.untyped_storage().data_ptr() for t in out.values()}) == 1
    for n, t in enumerate(out.values()):  # written in turn, each keeps its own values: no two overlap
        t.numpy()[...] = n + 1
    assert all((t.numpy() == n + 1).all() for n, t in enumerate(out.values()))


def test_a_ring_block_is_reused_only_once_released() -> None:
    ring = train_data.BatchRing(workers=1, slots=1)
    slot, block = ring.take(0, 1000)
    assert slot == 0 and block.nbytes() >= 1000
    fresh_slot, fresh = ring.take(0, 1000)            # not released: a fresh block, never the ring's
    assert fresh_slot == -1 and fresh.data_ptr() != block.data_ptr()
    ring.release(0, slot)
    again, reused = ring.take(0, 800)
    assert again == 0 and reused.data_ptr() == block.data_ptr()  # the same memory, no new segment
    bigger_slot, bigger = ring.take(0, 5000)          # taken again, and too small anyway
    assert bigger_slot == -1 and bigger.nbytes() >= 5000
    ring.release(0, again)
    grown_slot, grown = ring.take(0, 5000)            # released but too small: that slot's block replaced
    assert grown_slot == 0 and grown.nbytes() >= 5000


@pytest.mark.parametrize("slots", [6, 1])
def test_ring_batches_equal_in_process_ones_and_outlive_their_blocks(store: str, slots: int) -> None:
    """Workers reuse their ring blocks (6 slots: every block written several times; 1 slot: batches
    that find it taken use a fresh block), yet every batch the caller keeps stays what the in-process
    loader gives for the same frames: it was copied out before its block was released."""
    import itertools

    reader = StoreReader(store)
    arrays = load_arrays(reader, sorted(reader.cameras), 10, True, 512, None, np.zeros(4, np.float32),
                         np.ones(4, np.float32))
    indices = list(itertools.islice(iter(BatchIndexSampler(reader.num_frames, 4, seed=1)), 30))
    ring = train_data.BatchRing(2, slots)
    loader = DataLoader(StoreDataset(arrays, ring=ring), batch_size=None, sampler=indices, num_workers=2,
                        prefetch_factor=2)
    seen = []

    def recorded(batches):  # the slots the workers wrote into, before ring_batches takes them off
        for batch in batches:
            seen.append(tuple(int(x) for x in batch["slot"]))
            yield batch
    kept = list(train_data.ring_batches(recorded(loader), ring))
    expected = [StoreDataset(arrays)[i] for i in indices]
    assert len(kept) == len(expected) == 30
    for got, want in zip(kept, expected, strict=True):
        assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)
    if slots == 6:  # more slots than a worker can have batches in flight (prefetch 2): every batch in
        # one, 15 batches per worker in 6 blocks, so blocks were rewritten while kept batches lived on
        assert all(s[1] >= 0 for s in seen) and len(set(seen)) < len(seen)
    assert bool(ring.free.all())  # every block released once its batch was copied out
    # a ring made for fewer workers than the loader has: the extra worker's batches take fresh blocks
    small = train_data.BatchRing(1, slots)
    loader = DataLoader(StoreDataset(arrays, ring=small), batch_size=None, sampler=indices[:6], num_workers=2)
    assert all(all(torch.equal(g[k], w[k]) for k in w)
               for g, w in zip(train_data.ring_batches(loader, small), expected[:6], strict=True))


def test_sampler_splits_global_batches_and_resumes() -> None:
    one = iter(BatchIndexSampler(48, 8, seed=3))
    two = [iter(BatchIndexSampler(48, 8, seed=3, rank=r, world=2)) for r in range(2)]
    first = [next(one) for _ in range(8)]                   # crosses an epoch boundary (6 per epoch)
    for b in first:
        assert sorted(b) == b and len(set(b)) == 8
        assert next(two[0]) + next(two[1]) == b
    resumed = iter(BatchIndexSampler(48, 8, seed=3, start=5))
    assert [next(resumed) for _ in range(3)] == first[5:8]
    epoch = sum(first[:6], [])
    assert sorted(epoch) == list(range(48))


@pytest.mark.slow
def test_tiny_preset_overfits(store: str, tmp_path: Path) -> None:
    result = train(tiny_cfg(store, tmp_path / "run", 500), progress=False)
    losses = np.array(result.losses)
    assert losses[-50:].mean() < losses[:20].mean() / 4, (losses[:20].mean(), losses[-50:].mean())
    policy = Policy.load(result.checkpoint, "cpu")   # EMA weights
    reader = StoreReader(store)
    frames = np.arange(0, reader.num_frames, 2)
    images = {c: reader.read(fmt.camera_array(c, "rgb"), 0, reader.num_frames)[frames] for c in policy.cameras}
    Ks = {c: reader.lowdim(fmt.camera_array(c, "intrinsics"))[frames] for c in policy.cameras}
    poses = {c: reader.lowdim(fmt.camera_array(c, "cam_from_world"))[frames] for c in policy.cameras}
    lang = policy.task_embedding[reader.episode_task_index[reader.episode_of_frame(frames)]]
    sampled = policy(images, Ks, poses, lang, torch.Generator().manual_seed(0))
    demo = reader.lowdim(fmt.ACTION)[reader.window_indices(frames, 10)]
    std = policy.model.action_std.numpy()
    err = (((sampled - demo) / std) ** 2).mean()
    baseline = (((demo - policy.model.action_mean.numpy()) / std) ** 2).mean()   # predicting the mean action
    assert err < 0.5 * baseline, (err, baseline)


def test_workers_train_the_same_loss_curve_as_the_main_process(store: str, tmp_path: Path) -> None:
    """``--workers 2`` (batches made in workers, sent through the reused ring blocks and copied out)
    trains on exactly the batches ``--workers 0`` makes: the same losses, step for step."""
    main_process = train(tiny_cfg(store, tmp_path / "w0", 8), progress=False)
    cfg = tiny_cfg(store, tmp_path / "w2", 8)
    cfg.data.num_workers = 2
    workers = train(cfg, progress=False)
    np.testing.assert_allclose(workers.losses, main_process.losses, rtol=1e-6)


def test_resume_continues_the_same_loss_curve(store: str, tmp_path: Path) -> None:
    straight = train(tiny_cfg(store, tmp_path / "a", 12, grad_accum=2), progress=False)
    cfg = tiny_cfg(store, tmp_path / "b", 6, grad_accum=2)
    cfg.run.ckpt_every = 6
    first = train(cfg, progress=False)
    cfg.optim.steps = 12
    second = train(cfg, resume=True, progress=False)
    np.testing.assert_allclose(first.losses + second.losses, straight.losses, rtol=1e-5)
    rows = read_metrics(tmp_path / "b" / "metrics.csv")
    assert [r["step"] for r in rows] == list(range(1, 13))
    np.testing.assert_allclose([r["loss"] for r in rows], straight.losses, rtol=1e-5)
    ckpt = torch.load(second.checkpoint, weights_only=False)
    assert ckpt["step"] == 12 and set(ckpt) >= {"model", "ema", "optimizer", "rng", "config", "meta"}
    assert json.loads((tmp_path / "b" / "config.json").read_text())["optim"]["steps"] == 12
    # a rollout policy rebuilds from the checkpoint alone and computes rays from the given cameras
    policy = Policy.load(second.checkpoint, "cpu")
    reader = StoreReader(store)
    Ks = {c: reader.lowdim(fmt.camera_array(c, "intrinsics"))[5] for c in policy.cameras}
    poses = {c: reader.lowdim(fmt.camera_array(c, "cam_from_world"))[5] for c in policy.cameras}
    np.testing.assert_allclose(policy.rays(Ks, poses), np.stack([reader.rays(c, 5, 6)[0] for c in policy.cameras]),
                               atol=1e-6)
    images = {c: reader.read(fmt.camera_array(c, "rgb"), 5, 6)[0] for c in policy.cameras}
    chunk = policy(images, Ks, poses, reader.tasks[0])
    assert chunk.shape == (10, 4) and np.isfinite(chunk).all()
    with pytest.raises(Exception, match="not in the training store"):
        policy(images, Ks, poses, "an unknown task")


@pytest.mark.slow
def test_ddp_two_gloo_processes_match_one(store: str, tmp_path: Path) -> None:
    raydata = shutil.which("raydata", path=str(Path(sys.executable).parent))
    if raydata is None:
        pytest.skip("the raydata console script is not installed in this environment")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    common = ["train", "rayvit", "--store", store, "--preset", "tiny", "--steps", "4", "--batch-size", "8",
              "--log-every", "1", "--device", "cpu"]
    subprocess.run([raydata, *common, "--out", str(tmp_path / "one")], check=True, env=env, capture_output=True)
    run = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                          raydata, *common, "--out", str(tmp_path / "two")], env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-3000:]
    one = [r["loss"] for r in read_metrics(tmp_path / "one" / "metrics.csv")]
    two = [r["loss"] for r in read_metrics(tmp_path / "two" / "metrics.csv")]
    assert len(one) == len(two) == 4
    np.testing.assert_allclose(two, one, rtol=1e-4)


def test_cli_dry_run_json(store: str, tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(main, ["train", "rayvit", "--store", store, "--preset", "tiny", "--encoder", "rayvit-cls",
                               "--steps", "3", "--out", str(tmp_path), "--dry-run", "--json"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout[res.stdout.index("{"):])
    counts = report["parameters"]
    assert set(counts) == {"backbone", "ray_patch_mlp", "ray_cls", "policy", "decoder", "total"}
    assert counts["ray_cls"] > 0 and report["config"]["encoder"]["name"] == "rayvit-cls"
    assert report["anchor_camera"] == HAND_CAMERA and "RANDOM INIT" in report["backbone_weights"]
    res = runner.invoke(main, ["train", "rayvit", "--store", store, "--encoder", "rgb", "--dry-run", "--json",
                               "--allow-random-init", "--allow-placeholder-language",
                               "--batch-size", "16"])  # the paper's 256 exceeds this store: refused up front
    assert res.exit_code == 0, res.output
    paper = json.loads(res.stdout[res.stdout.index("{"):])["parameters"]
    assert paper["ray_cls"] == paper["ray_patch_mlp"] == 0 and abs(paper["backbone"] / 1e6 - 21.6) < 0.2
    bad = runner.invoke(main, ["train", "rayvit", "--store", store, "--cameras", "nope", "--dry-run"])
    assert bad.exit_code == 1 and "nope" in bad.output


def test_embed_tasks_placeholder_and_clip(store: str, tmp_path: Path) -> None:
    target = tmp_path / "copy.zarr"
    shutil.copytree(store, target)
    res = CliRunner().invoke(main, ["embed-tasks", str(target), "--json"])
    assert res.exit_code == 0, res.output
    reader = StoreReader(target)
    emb = reader.task_embeddings()
    assert emb.shape == (len(reader.tasks), 512)
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1, rtol=1e-5)
    assert reader.info["task_embedding"]["placeholder"] is True

    open_clip = pytest.importorskip("open_clip")
    from raydata.train.language import clip_embeddings

    # a real open_clip model, shrunk (same code path as ViT-B-32 weights, which are 600 MB)
    config = {"embed_dim": 512, "vision_cfg": {"image_size": 32, "layers": 1, "width": 64, "patch_size": 16},
              "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 64, "heads": 2, "layers": 1}}
    (tmp_path / "clip-tiny-test.json").write_text(json.dumps(config))
    open_clip.add_model_config(tmp_path / "clip-tiny-test.json")
    torch.manual_seed(0)
    torch.save(open_clip.create_model("clip-tiny-test").state_dict(), tmp_path / "clip.pt")
    res = CliRunner().invoke(main, ["embed-tasks", str(target), "--clip", str(tmp_path / "clip.pt"),
                                    "--model", "clip-tiny-test"])
    assert res.exit_code == 0, res.output
    reader = StoreReader(target)
    clip = reader.task_embeddings()
    np.testing.assert_allclose(clip, clip_embeddings(reader.tasks, tmp_path / "clip.pt", "clip-tiny-test"), rtol=1e-5)
    assert not np.allclose(clip, emb) and not np.allclose(clip[0], clip[1])
    assert reader.info["task_embedding"]["placeholder"] is False


def test_cache_is_rebuilt_when_camera_geometry_changes(store: str, tmp_path: Path) -> None:
    from raydata.store import set_camera_geometry

    target = tmp_path / "copy.zarr"
    shutil.copytree(store, target)
    before = DecodedCache(StoreReader(target), tmp_path / "cache").folder
    reader = StoreReader(target)
    K = reader.lowdim(fmt.camera_array("agentview", "intrinsics"))[0].astype(np.float64)
    K[0, 0] *= 1.1
    poses = reader.lowdim(fmt.camera_array("agentview", "cam_from_world"))
    # the same provenance as before: only the numbers change, the attrs do not
    set_camera_geometry(str(target), "agentview", intrinsics=K, cam_from_world=poses, distortion=None,
                        calibration=reader.cameras["agentview"].get("calibration") or {})
    assert DecodedCache(StoreReader(target), tmp_path / "cache").folder != before


def test_nan_in_the_data_stops_training_with_one_line(tmp_path: Path) -> None:
    """A damaged store (NaN rays written behind the writer's back) must not train to `final_loss: NaN`.
    Exact float32 rays (the layout before compact rays): compact rays are int32 steps, which hold no NaN."""
    import zarr

    from raydata.store import StoreLayout
    from raydata.train.synthetic import make_store

    url = make_store(tmp_path / "nan.zarr", episodes=2, frames=24, size=32, layout=StoreLayout(compact_rays=False))
    reader = StoreReader(url)
    cam = sorted(reader.cameras)[0]
    rays = zarr.open_array(str(Path(url) / fmt.camera_array(cam, "rays")), mode="r+")
    values = rays[:]
    values[:, 0, 0, 0] = np.nan
    rays[:] = values
    res = CliRunner().invoke(main, ["train", "rayvit", "--store", url, "--preset", "tiny", "--steps", "3",
                                    "--out", str(tmp_path / "run"), "--device", "cpu", "--json"])
    assert res.exit_code == 1, res.output
    assert "loss is nan" in res.output and "raydata validate" in res.output and "Traceback" not in res.output


def test_resuming_twice_keeps_the_metrics_log_as_written(store: str, tmp_path: Path) -> None:
    """The second resume used to crash: the first rewrote step ``3`` as ``3.0`` and ``int("3.0")`` fails.
    Also covers logs written that way by older versions."""
    cfg = tiny_cfg(store, tmp_path / "r", 4)
    cfg.run.ckpt_every = 2
    train(cfg, progress=False)
    log = tmp_path / "r" / "metrics.csv"
    for steps in (6, 8):
        cfg.optim.steps = steps
        train(cfg, resume=True, progress=False)
    lines = log.read_text().splitlines()
    assert [line.split(",")[0] for line in lines] == ["step"] + [str(s) for s in range(1, 9)]
    log.write_text("\n".join([lines[0]] + [line.replace(line.split(",")[0], line.split(",")[0] + ".0", 1)
                                           for line in lines[1:]]) + "\n3")   # an older version's rewrite,
    # ending in a line torn by a kill mid-append
    cfg.optim.steps = 10
    train(cfg, resume=True, progress=False)
    assert [r["step"] for r in read_metrics(log)] == list(range(1, 11))
    assert not log.with_name("metrics.csv.tmp").exists()
