"""A trained policy for rollouts: checkpoint in, observation in, action chunk out.

Cameras at evaluation time may differ from training (the paper's *Variant* cameras), so patch
rays are computed on the fly from the K and ``cam_from_world`` given with each observation, with
the same geometry code the store writer uses (:func:`raydata.geometry.patch_rays`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from raydata.errors import RaydataError
from raydata.geometry import patch_rays
from raydata.store.format import quantize_rays
from raydata.train.checkpoint import CheckpointError, load_checkpoint, policy_fields
from raydata.train.device import resolve_device
from raydata.train.meta import CheckpointMeta
from raydata.train.policy import RayViTPolicy


class Policy:
    """``Policy.load("runs/x/checkpoints/last.pt")(images, intrinsics, cam_from_world, task)`` -> (H, A).

    ``images[cam]`` is (H, W, 3) uint8 (or batched (B, H, W, 3)), ``intrinsics[cam]`` the K of that
    image, ``cam_from_world[cam]`` the OpenCV-convention pose in the training world frame.
    Returns actions in the store's units (un-normalised), executed open-loop then re-planned.
    """

    def __init__(self, model: RayViTPolicy, meta: CheckpointMeta, device: torch.device | str = "cpu") -> None:
        self.model = model.to(device).eval()
        self.meta = meta
        self.device = torch.device(device)
        self.cameras: list[str] = list(meta.cameras)
        self.tasks: list[str] = list(meta.tasks)
        self.task_embedding = np.asarray(meta.task_embedding, dtype=np.float32)

    @classmethod
    def load(cls, checkpoint: str | Path, device: torch.device | str | None = None, ema: bool = True) -> Policy:
        target = resolve_device(device)  # a wrong --device fails before the checkpoint is read
        ckpt = load_checkpoint(checkpoint)
        weights = "ema" if ema else "model"
        cfg, meta = policy_fields(ckpt, checkpoint, weights)
        cfg.encoder.weights = None  # the checkpoint holds the trained backbone
        model = RayViTPolicy(cfg, meta.image_size, list(meta.cameras), meta.action_dim, meta.anchor)
        try:
            model.load_state_dict(ckpt[weights])
        except RuntimeError as exc:  # torch lists every missing / unexpected key over many lines
            first = str(exc).strip().splitlines()
            raise CheckpointError(f"{checkpoint}: {weights} weights do not fit the model its config describes: "
                                  f"{' '.join(first[1:2] or first)[:200]}") from None
        return cls(model, meta, target)

    def language(self, task: str | np.ndarray) -> np.ndarray:
        if isinstance(task, str):
            if task not in self.tasks:
                raise RaydataError(f"task {task!r} was not in the training store; tasks are {self.tasks}")
            return self.task_embedding[self.tasks.index(task)]
        return np.asarray(task, dtype=np.float32)

    def rays(self, intrinsics: Mapping[str, np.ndarray], cam_from_world: Mapping[str, np.ndarray]) -> np.ndarray:
        """Patch rays (V, [B,] h, w, 6) float32 for the given cameras."""
        H, W = self.meta.image_size
        info = self.meta.camera_info
        return np.stack([
            # rounded as the training store's compact rays were (absent in older checkpoints: exact)
            quantize_rays(patch_rays(intrinsics[c], cam_from_world[c], H, W, info[c].patch_size, info[c].distortion),
                          info[c].ray_quantum)
            for c in self.cameras
        ])

    @torch.no_grad()
    def __call__(self, images: Mapping[str, np.ndarray], intrinsics: Mapping[str, np.ndarray],
                 cam_from_world: Mapping[str, np.ndarray], task: str | np.ndarray,
                 generator: torch.Generator | None = None) -> np.ndarray:
        missing = [c for c in self.cameras if c not in images or c not in intrinsics or c not in cam_from_world]
        if missing:
            raise RaydataError(f"observation lacks image, intrinsics or cam_from_world for camera(s) {missing}")
        batched = np.ndim(images[self.cameras[0]]) == 4
        imgs = np.stack([np.asarray(images[c]) for c in self.cameras], axis=-4)       # ([B,] V, H, W, 3)
        rays = self.rays(intrinsics, cam_from_world)                                   # (V, [B,] h, w, 6)
        if batched:
            rays = np.moveaxis(rays, 0, 1)
        else:
            imgs, rays = imgs[None], rays[None]
        B = imgs.shape[0]
        lang = np.broadcast_to(self.language(task), (B, self.task_embedding.shape[1]))
        t = lambda a: torch.tensor(np.asarray(a), device=self.device)  # noqa: E731  (copies read-only arrays)
        use_rays = self.model.encoder.uses_rays
        z = self.model.sample(t(imgs), t(rays).float() if use_rays else None, t(lang).float(), generator)
        actions = self.model.unnormalize(z).cpu().numpy()
        return actions if batched else actions[0]
