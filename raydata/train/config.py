"""Training configuration: one dataclass tree, two presets (``paper`` and ``tiny``).

The ``paper`` preset is the RayViT paper's Tables (policy hyper-parameters and RayViT
hyper-parameters); ``tiny`` shrinks every width and depth so a CPU smoke run takes seconds.
The resolved config is saved beside every checkpoint as ``config.json``.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from raydata.errors import RaydataError

ENCODERS = ("rayvit", "rayvit-cls", "rgb")


class ConfigError(RaydataError, ValueError):
    """A training option is missing, unknown or inconsistent."""


@dataclass
class EncoderConfig:
    name: str = "rayvit"                            # rayvit | rayvit-cls | rgb
    backbone: str = "vit_small_patch16_dinov3"      # any timm Eva or VisionTransformer name
    backbone_kwargs: dict[str, Any] = field(default_factory=dict)  # e.g. depth/embed_dim for tiny
    weights: str | None = None                      # safetensors / .pt state dict; None: hub cache or random
    ray_heads: int = 4                              # gated cross-attention heads
    ray_blocks: int = 2                             # gated cross-attention blocks
    ray_mlp_ratio: float = 4.0
    shared_backbone: bool = True                    # one backbone for all views
    cos_layer: int = 10                             # 1-based block whose class tokens the cosine loss aligns
    cos_weight: float = 0.01                        # lambda in L = L_IL + lambda L_cos; 0 disables
    anchor_camera: str | None = None                # None: the store's eye-in-hand camera


@dataclass
class PolicyConfig:
    embed_dim: int = 768
    num_blocks: int = 8
    num_heads: int = 8
    horizon: int = 10                               # action chunk length
    sigma_data: float = 0.5
    sigma_min: float = 0.001
    sigma_max: float = 80.0
    sigma_loc: float = -0.6931471805599453          # log 0.5: truncated log-logistic training sigmas
    sigma_scale: float = 0.5
    sampling_steps: int = 4
    lang_dim: int = 512


@dataclass
class DataConfig:
    store: str = ""
    cameras: list[str] | None = None                # None: every camera of the store, sorted
    cache_dir: str | None = None                    # decoded memmap cache; None: <out>/cache
    num_workers: int = 2
    augment: bool = False                           # colour jitter (geometry-preserving)


@dataclass
class OptimConfig:
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 0.05
    batch_size: int = 256                           # global batch (all ranks, all accumulation steps)
    grad_accum: int = 1
    steps: int | None = None
    epochs: float | None = 50
    ema_decay: float = 0.999
    grad_clip: float | None = 1.0
    seed: int = 0


@dataclass
class RunConfig:
    out: str = "runs/rayvit"
    log_every: int = 10
    ckpt_every: int = 1000
    compile: bool = False
    bf16: bool | None = None                        # bfloat16 autocast; None: on CUDA only, True: on CPU too
    tensorboard: bool = True
    device: str | None = None                       # None: cuda when available


@dataclass
class TrainConfig:
    preset: str = "paper"
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    run: RunConfig = field(default_factory=RunConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        sections = {f.name: f.type for f in dataclasses.fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key not in sections:
                raise ConfigError(f"unknown config section {key!r}")
            kwargs[key] = value if key == "preset" else _section(key, value)
        cfg = cls(**kwargs)
        cfg.optim.betas = tuple(cfg.optim.betas)  # JSON turns tuples into lists
        return cfg

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> TrainConfig:
        return cls.from_dict(json.loads(Path(path).read_text()))

    def validate(self) -> None:
        if self.encoder.name not in ENCODERS:
            raise ConfigError(f"encoder {self.encoder.name!r}: choose one of {', '.join(ENCODERS)}")
        if self.optim.steps is None and self.optim.epochs is None:
            raise ConfigError("give --steps or --epochs")
        if self.optim.grad_accum < 1 or self.optim.batch_size % self.optim.grad_accum:
            raise ConfigError(f"batch size {self.optim.batch_size} is not divisible by grad_accum {self.optim.grad_accum}")
        if self.encoder.cos_weight < 0:
            raise ConfigError("cos_weight must be >= 0")


_SECTIONS = {"encoder": EncoderConfig, "policy": PolicyConfig, "data": DataConfig, "optim": OptimConfig, "run": RunConfig}


def _section(name: str, values: dict[str, Any]) -> Any:
    cls = _SECTIONS[name]
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(values) - known
    if unknown:
        raise ConfigError(f"config section {name!r}: unknown keys {sorted(unknown)}")
    return cls(**values)


def preset(name: str) -> TrainConfig:
    """``paper``: the paper's hyper-parameters. ``tiny``: same architecture, CPU-sized."""
    if name == "paper":
        return TrainConfig(preset="paper")
    if name == "tiny":
        return TrainConfig(
            preset="tiny",
            encoder=EncoderConfig(
                backbone_kwargs={"embed_dim": 64, "depth": 2, "num_heads": 2},
                ray_heads=2, cos_layer=1,
            ),
            policy=PolicyConfig(embed_dim=64, num_blocks=2, num_heads=2),
            data=DataConfig(num_workers=0),
            optim=OptimConfig(lr=3e-3, batch_size=16, steps=500, epochs=None, ema_decay=0.99, weight_decay=0.0),
            run=RunConfig(log_every=10, ckpt_every=100, tensorboard=False),
        )
    raise ConfigError(f"unknown preset {name!r}: choose paper or tiny")
