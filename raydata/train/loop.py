"""The training loop, top to bottom (in the spirit of nanoGPT's train.py).

Single process: ``raydata train rayvit --store S``. Many GPUs / nodes: ``torchrun --nproc_per_node N
$(which raydata) train rayvit --store S``; torchrun's RANK / WORLD_SIZE / LOCAL_RANK select DDP.
``batch_size`` is the global batch per optimiser step (split over ranks and accumulation steps).

Reproducibility: the frame order comes from :class:`BatchIndexSampler` (seed, position) and the
diffusion noise / sigmas / augmentation of step ``s`` from a generator seeded by ``(seed, s)``,
drawn for the whole global batch and sliced per rank. So a resumed run continues the same loss
curve, and N ranks compute the same losses as one process with the same global batch.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import logging
import math
import os
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel as DDP
from torch.utils.data import DataLoader

from raydata.dataset import open_store
from raydata.store import StoreReader
from raydata.store import format as fmt
from raydata.train.checkpoint import load_checkpoint, save_checkpoint
from raydata.train.config import ConfigError, TrainConfig
from raydata.train.data import (
    BatchIndexSampler,
    BatchRing,
    StoreDataset,
    anchor_camera,
    color_jitter,
    load_arrays,
    pick_cameras,
    resolve_cache,
    ring_batches,
)
from raydata.train.device import resolve_device
from raydata.train.diffusion import sample_training_sigmas
from raydata.train.errors import TrainingError as TrainingError
from raydata.train.meta import CheckpointCamera, CheckpointMeta
from raydata.train.policy import RayViTPolicy
from raydata.train.preflight import check_store

log = logging.getLogger(__name__)

CHECKPOINT_DIR = "checkpoints"
LAST = "last.pt"
METRICS = ["step", "epoch", "loss", "loss_il", "loss_cos", "lr", "samples_per_s"]


@dataclass
class TrainResult:
    out: Path
    step: int
    losses: list[float] = field(default_factory=list)   # per optimiser step, mean over ranks
    checkpoint: Path | None = None


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: torch.device) -> Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return Dist()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def _ray_quantum(reader: StoreReader, camera: str) -> float | None:
    path = fmt.camera_array(camera, "rays")
    return fmt.ray_quantum(reader.array(path)) if reader.has_array(path) else None


def build_model(cfg: TrainConfig, reader: StoreReader) -> tuple[RayViTPolicy, CheckpointMeta]:
    """The policy for a store, and the metadata a rollout needs to rebuild it without the store.

    Args:
        cfg: the validated training config.
        reader: the training store (or dataset).

    Returns:
        ``(model, meta)``; ``meta.task_embedding`` is None until the training data is loaded.
    """
    cameras = pick_cameras(reader, cfg.data.cameras)
    anchor = anchor_camera(reader, cameras, cfg.encoder.anchor_camera)
    if anchor is None and cfg.encoder.resolved_cos_weight() > 0 and len(cameras) > 1:
        log.warning("no eye-in-hand camera among %s: cross-view cosine loss disabled (pass --anchor-camera)", cameras)
    stats = reader.stats("action")
    first = reader.cameras[cameras[0]]
    image_size, action_dim = (first.height, first.width), int(np.asarray(stats.mean).size)
    model = RayViTPolicy(cfg, image_size, cameras, action_dim, anchor,
                         torch.as_tensor(np.asarray(stats.mean)), torch.as_tensor(np.asarray(stats.std)))
    patch = getattr(model.encoder, "patch_size", None)  # rays are fed at the backbone's, whatever the store pooled
    camera_info = {c: CheckpointCamera(patch_size=reader.cameras[c].patch_size if patch is None else patch,
                                       distortion=reader.cameras[c].distortion, ray_quantum=_ray_quantum(reader, c))
                   for c in cameras}
    meta = CheckpointMeta(cameras=tuple(cameras), anchor=anchor, image_size=image_size, action_dim=action_dim,
                          camera_info=camera_info, tasks=tuple(reader.tasks), store=reader.url,
                          world_frame=reader.info.world_frame, weights_info=model.encoder.weights_info)
    check_language(cfg, reader)
    return model, meta


def check_language(cfg: TrainConfig, reader: StoreReader) -> None:
    """Refuse placeholder language embeddings (none stored, or ``embed-tasks`` without ``--clip``)
    unless ``allow_placeholder_language``: the paper conditions on frozen CLIP text embeddings."""
    if cfg.policy.allow_placeholder_language:
        return
    stored = reader.info.task_embedding or {}
    if reader.task_embeddings() is None or stored.get("placeholder", False):
        what = "placeholder task embeddings" if stored.get("placeholder") else "no meta/task_embedding"
        raise ConfigError(f"{reader.url}: {what}; run `raydata embed-tasks {reader.url} --clip WEIGHTS` for CLIP "
                          "text embeddings, or pass --allow-placeholder-language")


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW; weight decay on weight matrices / kernels only, not on biases, norms, class / register
    tokens, the ray query or position embeddings (which are tensors too, but not named ``weight``)."""
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    decay = [p for n, p in named if n.endswith("weight") and p.dim() >= 2]
    rest = [p for n, p in named if not (n.endswith("weight") and p.dim() >= 2)]
    o = cfg.optim
    return torch.optim.AdamW([{"params": decay, "weight_decay": o.weight_decay}, {"params": rest, "weight_decay": 0.0}],
                             lr=o.lr, betas=(o.betas[0], o.betas[1]))


@torch.no_grad()
def update_ema(ema: torch.nn.Module, model: torch.nn.Module, decay: float, step: int) -> None:
    """EMA with warm-up (timm ModelEmaV3): the decay ramps as (1 + step) / (10 + step) up to ``decay``."""
    decay = min(decay, (1 + step) / (10 + step))
    for e, p in zip(ema.parameters(), model.parameters(), strict=True):
        e.lerp_(p.detach(), 1 - decay)
    for eb, b in zip(ema.buffers(), model.buffers(), strict=True):
        eb.copy_(b)


def use_bf16(cfg: TrainConfig, device: torch.device) -> bool:
    """``run.bf16``: True / False force bfloat16 autocast on or off; None (auto) means on CUDA only."""
    return device.type == "cuda" if cfg.run.bf16 is None else cfg.run.bf16


def step_noise(seed: int, step: int, micro: int, batch: int, horizon: int, action_dim: int, views: int,
               cfg: TrainConfig) -> dict[str, torch.Tensor]:
    """Sigmas, noise and jitter parameters of one global micro-batch, a pure function of (seed, step, micro)."""
    g = torch.Generator().manual_seed((seed * 1_000_003 + step) * 1024 + micro)
    p = cfg.policy
    return {
        "sigma": sample_training_sigmas(batch, p.sigma_loc, p.sigma_scale, p.sigma_min, p.sigma_max, generator=g),
        "noise": torch.randn((batch, horizon, action_dim), generator=g),
        "jitter": torch.rand((batch, views, 3), generator=g) * 2 - 1,
    }


def rng_state() -> dict[str, Any]:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _model_sections(cfg: TrainConfig) -> dict[str, Any]:
    d = cfg.to_dict()
    enc = {k: v for k, v in d["encoder"].items() if k not in ("weights", "cos_weight")}
    return {"encoder": enc, "policy": d["policy"], "cameras": d["data"]["cameras"]}


def epoch_checkpoint_name(epoch: int) -> str:
    return f"epoch_{epoch:03d}.pt"


def train(cfg: TrainConfig, resume: bool = False,
          progress: Callable[[int, int, float | None], None] | bool | None = None) -> TrainResult:
    """Train ``cfg``; ``progress(step, total_steps, loss or None)`` is called on the main rank after
    every optimiser step (the CLI draws a bar with it; the library never imports the CLI)."""
    cfg.validate()
    # -- devices and processes ---------------------------------------------------------------------
    device, ddp = setup_devices(cfg)
    torch.manual_seed(cfg.optim.seed)  # same init on every rank, so each rank's EMA copy starts equal too
    out = Path(cfg.run.out)
    ckpt_dir, last = out / CHECKPOINT_DIR, out / CHECKPOINT_DIR / LAST
    if ddp.main:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        cfg.save(out / "config.json")

    # -- data --------------------------------------------------------------------------------------
    reader = open_store(cfg.data.store, cfg.data.storage_options or None, split=cfg.data.split)  # a store or a dataset
    check_store(cfg, reader)  # seconds of model set-up come next: a store that cannot train fails first
    model, meta = build_model(cfg, reader)
    o, p = cfg.optim, cfg.policy
    micro_global = o.batch_size // o.grad_accum               # frames per micro-step, all ranks
    if micro_global % ddp.world:
        raise ConfigError(f"batch {o.batch_size} / grad_accum {o.grad_accum} is not divisible by {ddp.world} ranks")
    local = micro_global // ddp.world
    data = load_training_data(cfg, reader, model, meta.cameras, out, ddp)
    workers, prefetch = cfg.data.num_workers, 4
    # workers reuse their batches' shared memory (a fresh block per batch costs them ~5 ms at 128x128)
    ring = BatchRing(workers, prefetch * workers + 2) if workers > 0 else None
    dataset = StoreDataset(data, ring=ring)
    meta = meta.replace(task_embedding=data.lang)

    # -- model, optimiser, EMA ---------------------------------------------------------------------
    model.to(device)
    ema = copy.deepcopy(model).requires_grad_(False).eval()
    optimizer = make_optimizer(model, cfg)
    step = resume_from(last, cfg, model, ema, optimizer) if resume else 0
    sampler = BatchIndexSampler(len(dataset), micro_global, o.seed, ddp.rank, ddp.world, start=step * o.grad_accum)
    steps_per_epoch = max(1, sampler.batches_per_epoch // o.grad_accum)
    total_steps = count_steps(cfg, steps_per_epoch)
    loader = DataLoader(dataset, batch_size=None, sampler=sampler, num_workers=workers,
                        pin_memory=device.type == "cuda", persistent_workers=workers > 0,
                        prefetch_factor=prefetch if workers > 0 else None)
    train_model = wrap_model(model, cfg, ddp, device)
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_bf16(cfg, device))

    # -- logging -----------------------------------------------------------------------------------
    metrics = MetricsLog(out, step, cfg.run.tensorboard) if ddp.main else None
    report = progress if callable(progress) and ddp.main else None
    if report is not None:
        report(step, total_steps, None)
    keep = kept_epochs(cfg, steps_per_epoch, total_steps)

    # -- the loop ----------------------------------------------------------------------------------
    result = TrainResult(out=out, step=step)
    batches = ring_batches(loader, ring)
    model.train()
    t0, samples = time.perf_counter(), 0
    while step < total_steps:
        sums = torch.zeros(3, device=device)   # loss, L_IL, L_cos; on the device: no sync per micro-step
        for micro in range(o.grad_accum):
            batch = {k: v.to(device, non_blocking=True) for k, v in next(batches).items()}
            noise = step_noise(o.seed, step, micro, micro_global, p.horizon, model.action_mean.numel(),
                               len(meta.cameras), cfg)
            noise = {k: v[ddp.rank * local : (ddp.rank + 1) * local].to(device) for k, v in noise.items()}
            images = color_jitter(batch["images"], noise["jitter"]) if cfg.data.augment else batch["images"]
            sync = micro == o.grad_accum - 1 or ddp.world == 1
            ctx = train_model.no_sync() if not sync and isinstance(train_model, DDP) else contextlib.nullcontext()
            with ctx, autocast:
                loss = train_model(images, batch.get("rays"), batch["lang"], batch["actions"], noise["sigma"],
                                   noise["noise"])
            (loss.loss / o.grad_accum).backward()
            sums += torch.stack([loss.loss.detach(), loss.il, loss.cos]).float() / o.grad_accum
            samples += local * ddp.world
        if o.grad_clip:
            torch.nn.utils.clip_grad_norm_(model.parameters(), o.grad_clip)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        update_ema(ema, model, o.ema_decay, step)
        step += 1

        loss_, loss_il, loss_cos = mean_losses(sums, ddp, step, cfg.data.store)
        result.losses.append(loss_)
        if report is not None:
            report(step, total_steps, loss_)
        if metrics is not None and (step % cfg.run.log_every == 0 or step == total_steps):
            rate = samples / max(time.perf_counter() - t0, 1e-9)
            metrics.write({"step": step, "epoch": step / steps_per_epoch, "loss": loss_, "loss_il": loss_il,
                           "loss_cos": loss_cos, "lr": optimizer.param_groups[0]["lr"], "samples_per_s": rate})
            t0, samples = time.perf_counter(), 0
        latest = step % cfg.run.ckpt_every == 0 or step == total_steps
        if ddp.main and (latest or step in keep):
            payload = {"model": model.state_dict(), "ema": ema.state_dict(), "optimizer": optimizer.state_dict(),
                       "step": step, "epoch": step / steps_per_epoch, "rng": rng_state(), "config": cfg.to_dict(),
                       "meta": meta.to_plain()}
            if step in keep:
                save_checkpoint(ckpt_dir / epoch_checkpoint_name(keep[step]), payload)
            if latest:
                save_checkpoint(last, payload)
        if ddp.world > 1 and step % cfg.run.ckpt_every == 0:
            dist.barrier()

    if metrics is not None:
        metrics.close()
    result.step = step
    result.checkpoint = last if last.exists() else None
    if ddp.world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return result


# -- the steps of train(), in the order it takes them ------------------------------------------------
def setup_devices(cfg: TrainConfig) -> tuple[torch.device, Dist]:
    """The device of this rank and the process group (a CUDA rank uses its ``LOCAL_RANK``'s GPU)."""
    device = resolve_device(cfg.run.device)
    ddp = setup_distributed(device)
    if device.type == "cuda":
        device = torch.device("cuda", ddp.local_rank)
        torch.cuda.set_device(device)
    return device, ddp


def load_training_data(cfg: TrainConfig, reader: StoreReader, model: RayViTPolicy, cameras: Sequence[str],
                       out: Path, ddp: Dist) -> Any:
    """The frames, rays, language and normalised actions of ``cameras``, from a decoded cache or
    streamed from the store (``--cache off``, or auto when the decoded frames exceed the budget)."""
    with_rays = model.encoder.uses_rays
    cache_dir = resolve_cache(reader, list(cameras), with_rays, cfg.data.cache,
                              cfg.data.cache_dir or str(out / "cache"), cfg.data.cache_budget_gb)

    def arrays() -> Any:
        return load_arrays(reader, list(cameras), cfg.policy.horizon, with_rays, cfg.policy.lang_dim, cache_dir,
                           model.action_mean.numpy(), model.action_std.numpy(), stream=cache_dir is None,
                           patch_size=getattr(model.encoder, "patch_size", None))

    if ddp.world == 1 or cache_dir is None:
        return arrays()
    # The cache is per node (local disk): each node's LOCAL_RANK 0 decodes it, the node's other
    # ranks then open it. Every rank reaches the barrier, so no rank waits on another node's disk.
    data = arrays() if ddp.local_rank == 0 else None
    dist.barrier()
    return data if ddp.local_rank == 0 else arrays()


def resume_from(last: Path, cfg: TrainConfig, model: torch.nn.Module, ema: torch.nn.Module,
                optimizer: torch.optim.Optimizer) -> int:
    """Load model, EMA, optimiser and RNG states from ``last``; returns its step (0 with no checkpoint)."""
    if not last.exists():
        log.warning("--resume: no checkpoint at %s, starting from scratch", last)
        return 0
    ckpt = load_checkpoint(last)
    if _model_sections(TrainConfig.from_dict(ckpt["config"])) != _model_sections(cfg):
        raise ConfigError(f"{last}: checkpoint was trained with a different model config; use another --out")
    model.load_state_dict(ckpt["model"])
    ema.load_state_dict(ckpt["ema"])
    optimizer.load_state_dict(ckpt["optimizer"])
    step = int(ckpt["step"])
    set_rng_state(ckpt["rng"])
    log.info("resumed from %s at step %d", last, step)
    return step


def count_steps(cfg: TrainConfig, steps_per_epoch: int) -> int:
    """The optimiser steps of the run: ``--steps``, else ``--epochs`` rounded up to whole steps."""
    if cfg.optim.steps is not None:
        return cfg.optim.steps
    if cfg.optim.epochs is not None:
        return math.ceil(cfg.optim.epochs * steps_per_epoch)
    raise ConfigError("give --steps or --epochs")


def wrap_model(model: RayViTPolicy, cfg: TrainConfig, ddp: Dist,
               device: torch.device) -> torch.nn.Module | Callable[..., Any]:
    """``model`` as the loop calls it: under DDP with several ranks, compiled with ``run.compile``."""
    # torch.compile's stubs return a plain callable (an OptimizedModule, at run time)
    train_model: torch.nn.Module | Callable[..., Any] = model
    if ddp.world > 1:
        train_model = DDP(model, device_ids=[device.index] if device.type == "cuda" else None)
    if cfg.run.compile:
        train_model = torch.compile(train_model)
    return train_model


def kept_epochs(cfg: TrainConfig, steps_per_epoch: int, total_steps: int) -> dict[int, int]:
    """``{step: epoch}`` of ``run.keep_epochs``: checkpoints/epoch_NNN.pt is written at the end of
    each (the paper evaluates the best of 30/40/50)."""
    return {round(e * steps_per_epoch): int(e) for e in cfg.run.keep_epochs
            if 0 < round(e * steps_per_epoch) <= total_steps}


def mean_losses(sums: torch.Tensor, ddp: Dist, step: int, store: str) -> tuple[float, float, float]:
    """The step's loss, L_IL and L_cos averaged over ranks; a non-finite loss stops the run."""
    if ddp.world > 1:
        dist.all_reduce(sums)                # NCCL needs the tensor on the GPU, gloo takes either
        sums /= ddp.world
    loss, loss_il, loss_cos = sums.tolist()
    if not math.isfinite(loss):
        # NaN/inf in the data (a damaged store: rays, K, poses, actions) or a diverged run. Stop
        # before the checkpoint is overwritten with non-finite weights.
        raise TrainingError(f"step {step}: loss is {loss} (L_IL {loss_il}, L_cos {loss_cos}); check the store "
                            f"with `raydata validate {store}` or lower --lr")
    return loss, loss_il, loss_cos


class MetricsLog:
    """``metrics.csv`` (rows after the resumed step dropped) and, with ``run.tensorboard``, TensorBoard scalars."""

    def __init__(self, out: Path, step: int, tensorboard: bool) -> None:
        self.path = out / "metrics.csv"
        _truncate_metrics(self.path, step)
        self.tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter
            self.tb = SummaryWriter(str(out / "tensorboard"))

    def write(self, row: dict[str, float]) -> None:
        _append_metrics(self.path, row)
        if self.tb is not None:
            for k, v in row.items():
                if k != "step":
                    self.tb.add_scalar(f"train/{k}", v, row["step"])

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def _append_metrics(path: Path, row: dict[str, float]) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=METRICS)
        if new:
            writer.writeheader()
        writer.writerow(row)


def _logged_step(row: dict[str, str | None]) -> float:
    """A row's step; a torn last line (a kill mid-append: fields missing or cut) counts as after any
    checkpoint, so it is dropped."""
    try:
        values = [float(row[k] or "") for k in METRICS]
    except (KeyError, ValueError):
        return math.inf
    return values[0]


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop rows logged after the checkpoint we resume from (or all rows for a fresh run).

    Kept rows are copied as text (a float round trip once turned ``50`` into ``50.0``, which the
    next resume could not parse), into a temporary file renamed over the old one: a run killed
    here keeps its log.
    """
    if not path.exists():
        return
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if _logged_step(r) <= step]
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=METRICS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)
