"""Per-view image encoders: ``rgb``, ``rayvit-cls`` and ``rayvit`` around one timm ViT backbone.

RayViT (paper Sec. "Method") injects camera geometry in two places, both before block 1:
- ``rayvit-cls``: the backbone's class token is replaced by a ray-conditioned class token
  (a learnable query that cross-attends to ray patch features, :class:`RayClassToken`);
- ``rayvit``: additionally the ray patch features are added to the patch tokens after patch embedding
  (RoPE and register tokens untouched).
The observation token of a view is its final class token after the backbone's final norm.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import timm
import torch
import torch.nn.functional as F
from torch import nn

from raydata.train.checkpoint import CheckpointError, safe_torch_load
from raydata.train.config import ConfigError, EncoderConfig
from raydata.train.gated_attention import RayClassToken, RayPatchMLP
from raydata.train.registry import get_encoder_spec

log = logging.getLogger(__name__)


# -- backbone ------------------------------------------------------------------------------------
def create_backbone(name: str, image_size: tuple[int, int], kwargs: dict[str, Any] | None = None) -> Any:
    """A timm ViT (Eva / DINOv3 or VisionTransformer) without head, built for ``image_size`` (H, W).

    Typed ``Any``: timm returns a bare ``nn.Module``, and the attributes read here (``blocks``,
    ``patch_embed``, ``_pos_embed``...) differ between its ViT classes."""
    try:
        model = timm.create_model(name, pretrained=False, num_classes=0, img_size=tuple(image_size), **(kwargs or {}))
    except RuntimeError as exc:  # timm's "Unknown model"
        raise ConfigError(f"backbone {name!r}: {exc}") from None
    if getattr(model, "cls_token", None) is None or not hasattr(model, "_pos_embed"):
        raise ConfigError(f"backbone {name!r} ({type(model).__name__}) has no class token; RayViT needs a ViT with one")
    if getattr(model, "rope_mixed", False):
        raise ConfigError(f"backbone {name!r} uses depth-dependent (mixed) RoPE, which is not supported")
    return model


def hub_cache_file(model: nn.Module) -> Path | None:
    """The backbone's pretrained safetensors in the user's Hugging Face cache, if already downloaded."""
    hub_id = (getattr(model, "pretrained_cfg", None) or {}).get("hf_hub_id")
    if not hub_id:
        return None
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:
        return None
    for filename in ("model.safetensors", "pytorch_model.bin"):
        found = try_to_load_from_cache(hub_id, filename)  # local lookup only, never downloads
        if isinstance(found, str):
            return Path(found)
    return None


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A state dict from ``.safetensors`` or a torch file (a bare dict or one under ``state_dict``/``model``)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"weights file {path} does not exist")
    if path.suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            return load_file(str(path))
        except (SafetensorError, OSError, ValueError) as exc:
            raise CheckpointError(f"weights file {path}: not a readable safetensors file: {exc}") from None
    obj = safe_torch_load(path, "weights file")
    for key in ("state_dict", "model"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
    if not isinstance(obj, dict):
        raise ConfigError(f"weights file {path}: expected a state dict, got {type(obj).__name__}")
    return obj


def load_backbone_weights(model: nn.Module, path: str | Path) -> None:
    """Load pretrained weights through timm's own checkpoint filter (resamples position embeddings)."""
    state = read_state_dict(path)
    filter_fn: Callable[..., dict[str, torch.Tensor]] | None = getattr(
        sys.modules[type(model).__module__], "checkpoint_filter_fn", None
    )
    if filter_fn is not None:
        state = filter_fn(state, model)
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.startswith("head")]
    if missing:
        raise ConfigError(f"weights file {path}: missing {len(missing)} backbone tensors, e.g. {missing[:3]}")
    if unexpected:
        log.warning("weights file %s: ignored %d unexpected tensors, e.g. %s", path, len(unexpected), unexpected[:3])


def init_backbone_weights(model: nn.Module, weights: str | None) -> str:
    """Load ``weights`` or the hub cache copy; returns a one-line description for the log."""
    if weights:
        load_backbone_weights(model, weights)
        return f"pretrained weights from {weights}"
    cached = hub_cache_file(model)
    if cached is not None:
        load_backbone_weights(model, cached)
        return f"pretrained weights from the hub cache ({cached})"
    hub_id = (getattr(model, "pretrained_cfg", None) or {}).get("hf_hub_id", "?")
    return f"RANDOM INIT: no --weights given and {hub_id} is not in the local hub cache"


# -- encoder -------------------------------------------------------------------------------------
@dataclass
class EncoderOutput:
    tokens: torch.Tensor            # (B, V, D) final class token per view, after the final norm
    mid_cls: torch.Tensor | None    # (B, V, D) class token after block ``cos_layer`` (pre-norm)


class Encoder(Protocol):
    """What the policy needs of a view encoder: a :class:`ViewEncoder`, or the module of a registered
    builder (see :class:`raydata.train.registry.EncoderSpec`)."""

    dim: int
    weights_info: str

    @property
    def uses_rays(self) -> bool: ...

    def param_counts(self) -> dict[str, int]: ...

    def __call__(self, images: torch.Tensor, rays: torch.Tensor | None) -> EncoderOutput: ...


class ViewEncoder(nn.Module):
    """Encodes ``V`` camera views. Images (B, V, H, W, 3) uint8, rays (B, V, H/p, W/p, 6) float."""

    mean: torch.Tensor  # (1, 3, 1, 1) buffers: the backbone's pixel normalisation, in 0..255
    std: torch.Tensor

    def __init__(self, cfg: EncoderConfig, image_size: tuple[int, int], num_views: int) -> None:
        super().__init__()
        self.spec = get_encoder_spec(cfg.name)
        self.cos_layer = cfg.cos_layer
        copies = 1 if cfg.shared_backbone else num_views
        self.backbones = nn.ModuleList(create_backbone(cfg.backbone, image_size,
                                                       cfg.backbone_kwargs) for _ in range(copies))
        self.weights_info = [init_backbone_weights(b, cfg.weights) for b in self.backbones][0]
        if self.weights_info.startswith("RANDOM INIT") and not cfg.allow_random_init:
            raise ConfigError(f"backbone {cfg.backbone}: no pretrained weights (pass --weights FILE with the "
                              "DINOv3 safetensors, see docs/train.md), or --allow-random-init to train the "
                              "paper's scratch ablation")
        log.info("backbone %s: %s", cfg.backbone, self.weights_info)
        first: Any = self.backbones[0]  # a timm ViT, see create_backbone
        depth = len(first.blocks)
        if not 1 <= cfg.cos_layer <= depth:
            raise ConfigError(f"cos_layer {cfg.cos_layer} outside the backbone's blocks 1..{depth}")
        self.dim = int(first.embed_dim)
        self.uses_rope = hasattr(first, "rope")
        data_cfg = first.pretrained_cfg
        self.register_buffer("mean", torch.tensor(data_cfg.get("mean", (0.5, 0.5, 0.5))).view(1, 3, 1, 1) * 255,
                             persistent=False)
        self.register_buffer("std", torch.tensor(data_cfg.get("std", (0.5, 0.5, 0.5))).view(1, 3, 1, 1) * 255,
                             persistent=False)
        self.ray_mlp = RayPatchMLP(self.dim) if self.spec.uses_rays else None
        # CamPose: [class token; mean ray feature] -> width, after the backbone's final norm
        self.late_fuse = nn.Linear(2 * self.dim, self.dim) if self.spec.late_rays else None
        self.ray_cls = RayClassToken(self.dim, cfg.ray_heads, cfg.ray_blocks,
                                     cfg.ray_mlp_ratio) if self.spec.ray_cls else None
        if self.ray_cls is not None:
            # Start the ray query at the (pretrained) class token: a small step from the backbone's stream.
            with torch.no_grad():
                self.ray_cls.query.copy_(first.cls_token)

    @property
    def uses_rays(self) -> bool:
        return self.ray_mlp is not None

    @property
    def patch_size(self) -> int:
        """The backbone's patch size: one ray patch per image token."""
        backbone: Any = self.backbones[0]
        p = backbone.patch_embed.patch_size
        return int(p[0] if isinstance(p, (tuple, list)) else p)

    def param_counts(self) -> dict[str, int]:
        def count(m: nn.Module | None) -> int:
            return sum(p.numel() for p in m.parameters()) if m is not None else 0

        counts = {"backbone": count(self.backbones), "ray_patch_mlp": count(self.ray_mlp),
                  "ray_cls": count(self.ray_cls)}
        if self.late_fuse is not None:
            counts["late_fusion"] = count(self.late_fuse)
        return counts

    def forward(self, images: torch.Tensor, rays: torch.Tensor | None) -> EncoderOutput:
        B, V = images.shape[:2]
        x = images.flatten(0, 1).permute(0, 3, 1, 2).float()                  # (B V, 3, H, W)
        x = (x - self.mean) / self.std
        ray_feat = None
        if self.ray_mlp is not None:
            if rays is None:
                raise ValueError(f"encoder {self.spec.description!r} needs rays")
            ray_feat = self.ray_mlp(rays.flatten(0, 1).flatten(1, 2).to(x.dtype))  # (B V, N, D), row-major patches
        if len(self.backbones) == 1:
            tokens, mid = self._forward_backbone(self.backbones[0], x, ray_feat)
        else:
            per_view = x.view(B, V, *x.shape[1:])
            feats = None if ray_feat is None else ray_feat.view(B, V, *ray_feat.shape[1:])
            outs = [self._forward_backbone(bb, per_view[:, v], None if feats is None else feats[:, v])
                    for v, bb in enumerate(self.backbones)]
            tokens = torch.stack([o[0] for o in outs], 1).flatten(0, 1)
            mid = torch.stack([o[1] for o in outs], 1).flatten(0, 1)
        tokens = tokens.view(B, V, -1)
        if self.late_fuse is not None:
            # CamPose fuses the geometry after the backbone: the image stream never sees the rays.
            assert ray_feat is not None  # late fusion is a ray encoder: ray_mlp ran above
            ray_token = ray_feat.view(B, V, -1, self.dim).mean(dim=2)
            tokens = self.late_fuse(torch.cat([tokens, ray_token], dim=-1))
        return EncoderOutput(tokens, mid.view(B, V, -1))

    def _forward_backbone(
        self, bb: Any, x: torch.Tensor, ray_feat: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        x = bb.patch_embed(x)                                  # (n, N, D), or (n, h, w, D) with dynamic size
        if self.spec.ray_patches:
            assert ray_feat is not None  # ray patches make a ray encoder: forward ran ray_mlp
            x = x + ray_feat.view(x.shape)                     # ray positional features, same row-major order
        out = bb._pos_embed(x)                                                # prepends class + register tokens
        x, rope = out if isinstance(out, tuple) else (out, None)
        if not isinstance(out, tuple):
            x = bb.patch_drop(x)  # timm's VisionTransformer drops patches here; Eva does inside _pos_embed
        if self.ray_cls is not None:
            # Replace the class token value, keeping whatever the backbone added to its slot (a plain
            # ViT's class position embedding; nothing for DINOv3, whose RoPE skips prefix tokens).
            cls = x[:, 0] - bb.cls_token[:, 0] + self.ray_cls(ray_feat)
            x = torch.cat([cls[:, None], x[:, 1:]], dim=1)
        x = bb.norm_pre(x)
        mid = x[:, 0]
        for i, blk in enumerate(bb.blocks):
            x = blk(x, rope=rope) if self.uses_rope else blk(x)
            if i + 1 == self.cos_layer:
                mid = x[:, 0]
        return bb.norm(x)[:, 0], mid


def build_encoder(cfg: EncoderConfig, image_size: tuple[int, int], num_views: int) -> Encoder:
    """The encoder registered as ``cfg.name``: a :class:`ViewEncoder` with its switches, or the
    registered builder's own module."""
    spec = get_encoder_spec(cfg.name)
    if spec.build is not None:
        return spec.build(cfg, image_size, num_views)
    return ViewEncoder(cfg, image_size, num_views)


def cross_view_cosine_loss(cls_tokens: torch.Tensor, anchor: int) -> torch.Tensor:
    """Paper Eq. (L_cos): ``1 - mean_v cos(c_v, c_g)`` over non-anchor views, averaged over the batch."""
    V = cls_tokens.shape[1]
    if V < 2:
        return cls_tokens.new_zeros(())
    others = [v for v in range(V) if v != anchor]
    cos = F.cosine_similarity(cls_tokens[:, others], cls_tokens[:, anchor : anchor + 1], dim=-1)  # (B, V-1)
    return 1 - cos.mean()
