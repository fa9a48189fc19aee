"""Training configuration: one dataclass tree, two presets (``paper`` and ``tiny``).

The ``paper`` preset is the RayViT paper's Tables (policy hyper-parameters and RayViT
hyper-parameters); ``tiny`` shrinks every width and depth so a CPU smoke run takes seconds.
The resolved config is saved beside every checkpoint as ``config.json``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from raydata.errors import RaydataError
from raydata.train.errors import ConfigError as ConfigError


@dataclass(frozen=True)
class Flag:
    """The ``raydata train rayvit`` option of one config field: the CLI builds its click option from the
    field's type and this (raydata.cli.train_cmd), and sets the field when the option is given.

    ``option``: the option name ("": ``--`` and the field name with dashes); ``dest``: the command's
    parameter ("": the field name); ``choices``: allowed values; ``minimum``: the smallest number
    allowed; ``negatable``: a bool as ``--x/--no-x`` (unset when neither), else a bool only turns on;
    ``kind``: ``encoder`` (a registered encoder name), ``path`` (a file), ``epochs`` (comma-separated
    whole epochs), "" (from the type: numbers, text, comma-separated names); ``clears``: a field of
    the same section set to None when this flag is given; ``unless``: the flag is ignored when that
    field's flag is given too (``--epochs`` yields to ``--steps``).
    """

    help: str = ""
    option: str = ""
    dest: str = ""
    choices: tuple[str, ...] = ()
    metavar: str | None = None
    minimum: float | None = None
    negatable: bool = False
    required: bool = False
    kind: str = ""
    clears: str = ""
    unless: str = ""


def flag(default: Any = dataclasses.MISSING, *, default_factory: Any = dataclasses.MISSING, **flag_kw: Any) -> Any:
    """A dataclass field with a :class:`Flag` (its keyword arguments) in its metadata."""
    meta = {"flag": Flag(**flag_kw)}
    if default_factory is not dataclasses.MISSING:
        return field(default_factory=default_factory, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class EncoderConfig:
    """``encoder``: the per-view image encoder (timm backbone + ray modules) and the cross-view loss.

    Flags: ``--encoder`` (``name``, checked against :mod:`raydata.train.registry`), ``--backbone``,
    ``--weights``, ``--allow-random-init``, ``--anchor-camera``, ``--cos-weight``, ``--cos-layer``;
    every field also ``--set encoder.FIELD=VALUE`` (e.g. ``--set encoder.ray_blocks=1``) or the
    ``encoder:`` section of ``--config``. ``--backbone`` with the ``tiny`` preset drops its
    ``backbone_kwargs`` (sizes that belong to the default backbone).

    The paper's values (the defaults): ``rayvit`` on ViT-S/16 DINOv3 pretrained weights, one
    backbone shared by all views, a ray class token through 2 gated cross-attention blocks with
    4 heads and MLP ratio 4, and the cosine loss ``L = L_IL + 0.01 L_cos`` on the class tokens
    after block 10, anchored on the eye-in-hand camera.
    """

    name: str = flag("rayvit", option="--encoder", dest="encoder", kind="encoder")  # raydata.train.registry
    backbone: str = flag("vit_small_patch16_dinov3",  # any timm Eva or VisionTransformer name
                         help="timm model name [default: vit_small_patch16_dinov3].")
    backbone_kwargs: dict[str, Any] = field(default_factory=dict)  # e.g. depth/embed_dim for tiny
    weights: str | None = flag(None, kind="path",  # None: hub cache or random
                               help="Backbone state dict (.safetensors/.pt).")
    allow_random_init: bool = flag(False, help="Train without pretrained backbone weights (the paper's scratch "
                                               "ablation).")
    ray_heads: int = 4                              # gated cross-attention heads
    ray_blocks: int = 2                             # gated cross-attention blocks
    ray_mlp_ratio: float = 4.0
    shared_backbone: bool = True                    # one backbone for all views
    cos_layer: int = flag(10, help="1-based block for the cosine loss [default: 10].")
    cos_weight: float | None = flag(None,  # lambda in L = L_IL + lambda L_cos; None: resolved_cos_weight
                                    help="Cross-view cosine loss weight (0 disables) [default: paper preset 0.01, "
                                         "but 0 for rgb (the paper's recipe, not a matched comparison); tiny "
                                         "preset 0 for every encoder].")
    anchor_camera: str | None = flag(None, help="Cross-view loss anchor [default: the eye-in-hand camera].")

    def resolved_cos_weight(self) -> float:
        """``cos_weight``, or the encoder's registered default (``EncoderSpec.default_cos_weight``): 0.01 for
        the ray encoders, 0 for ``rgb`` (the paper's RGB row trains without the cross-view loss; with it the
        paper reports 41.9/27.8 instead of 42.5/24.0).

        The default is the paper's per-encoder recipe, so it is *not* a matched comparison: to compare
        encoders, give every run the same ``cos_weight`` and ``cos_layer``. The ``tiny`` preset sets 0
        for every encoder."""
        if self.cos_weight is not None:
            return float(self.cos_weight)
        from raydata.train.registry import get_encoder_spec

        return get_encoder_spec(self.name).default_cos_weight


@dataclass
class PolicyConfig:
    """``policy``: the diffusion policy: xLSTM denoiser sizes, action chunk, EDM noise schedule, language.

    Flags: ``--decoder``, ``--allow-placeholder-language``; every field also
    ``--set policy.FIELD=VALUE`` (e.g. ``--set policy.num_blocks=4``) or ``--config``.

    The paper's values (the defaults): xLSTM-large decoder, 8 blocks, 8 heads, width 768; chunks of
    10 actions; EDM preconditioning with ``sigma_data`` 0.5, training sigmas truncated
    log-logistic (loc log 0.5, scale 0.5) on [0.001, 80], 4 DDIM sampling steps; 512-d CLIP task
    embeddings (``raydata embed-tasks`` writes them from CLIP weights; hash-seeded placeholders
    only with ``--allow-placeholder-language``).
    """

    decoder: str = flag("xlstm-large", choices=("xlstm-large", "mlstm"),
                        help="xLSTM decoder block [default: xlstm-large, the paper's; mlstm: the original block].")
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
    allow_placeholder_language: bool = flag(False, help="Train on placeholder task embeddings instead of CLIP's "
                                                        "(see `raydata embed-tasks --clip`).")


@dataclass
class DataConfig:
    """``data``: which store and cameras are read, and how frames reach the model (cache, workers).

    Flags: ``--store`` (``store``: a store or a dataset of shards), ``--storage-option KEY=VALUE``
    (``storage_options``), ``--cameras a,b``, ``--cache auto|off|DIR``, ``--cache-budget GB``
    (``cache_budget_gb``), ``--cache-dir``, ``--workers`` (``num_workers``), ``--augment/--no-augment``,
    ``--split train|val``; every field also ``--set data.FIELD=VALUE`` (e.g.
    ``--set data.cameras=[agentview,robot0_eye_in_hand]``) or ``--config``.

    The paper preset reads every camera of the store with 2 DataLoader workers and no augmentation;
    ``cache=auto`` decodes frames into a memmap cache when they fit the 32 GB budget and the
    free disk, and streams them from the store otherwise (docs/train.md, "Data loading").
    """

    store: str = flag("", required=True, help="Store URL (local path or fsspec URL).")
    cameras: list[str] | None = flag(None, help="Comma-separated cameras [default: all].")  # None: all, sorted
    cache: str = flag("auto", metavar="auto|off|DIR",
                      help="Decoded frame cache: auto (only when it fits --cache-budget and the free disk), off "
                           "(decode JPEG/PNG frames from the store in the DataLoader workers), or a folder (always) "
                           "[default: auto].")
    cache_budget_gb: float = flag(32.0, option="--cache-budget", dest="cache_budget", minimum=0, metavar="GB",
                                  help="Largest decoded cache --cache auto builds [default: 32].")
    cache_dir: str | None = flag(None,  # None: <out>/cache
                                 help="Where --cache auto puts the decoded cache [default: OUT/cache].")
    num_workers: int = flag(2, option="--workers", dest="workers", help="DataLoader workers.")
    augment: bool = flag(False, negatable=True, help="Colour jitter.")  # geometry-preserving
    storage_options: dict[str, Any] = field(default_factory=dict)  # fsspec options of an s3:// store (saved redacted)
    split: str | None = flag(None, dest="data_split", choices=("train", "val"),  # None: all episodes
                             help="Train on one side of the dataset's recorded split (`raydata split DATASET --val "
                                  "0.1`) [default: all episodes].")


@dataclass
class OptimConfig:
    """``optim``: AdamW, the batch, the training length, EMA, gradient clipping and the seed.

    Flags: ``--lr``, ``--batch-size`` (the global batch of one optimiser step, split over ranks and
    ``--grad-accum`` micro-steps), ``--grad-accum``, ``--steps`` / ``--epochs`` (each clears the
    other), ``--seed``; every field also ``--set optim.FIELD=VALUE`` (e.g.
    ``--set optim.weight_decay=0``) or ``--config``.

    The paper's values (the defaults): AdamW lr 1e-4, betas (0.9, 0.95), weight decay 0.05 (on
    weight matrices and conv kernels, not biases, norms or tokens), batch 256, 50 epochs, EMA
    0.999, gradient-norm clip 1.0.
    """

    lr: float = flag(1e-4, help="AdamW learning rate [default: 1e-4; tiny preset 1e-3].")
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 0.05
    batch_size: int = flag(256, help="Global batch per optimiser step.")  # all ranks, all accumulation steps
    grad_accum: int = flag(1, help="Micro-batches per optimiser step.")
    steps: int | None = flag(None, clears="epochs", help="Optimiser steps (overrides --epochs).")
    epochs: float | None = flag(50, clears="steps", unless="steps", help="Epochs over the store's frames.")
    ema_decay: float = 0.999
    grad_clip: float | None = 1.0
    seed: int = flag(0, help="Random seed [default: 0].")


@dataclass
class RunConfig:
    """``run``: where the run goes, how often it logs and checkpoints, and how it executes.

    Flags: ``--out``, ``--log-every``, ``--ckpt-every``, ``--keep-epochs 30,40,50``,
    ``--compile/--no-compile``, ``--bf16/--no-bf16``, ``--device``; every field also
    ``--set run.FIELD=VALUE`` (e.g. ``--set run.tensorboard=false``) or ``--config``.

    The paper preset keeps the checkpoints of epochs 30, 40 and 50 (``raydata eval`` can pick the
    best of them, docs/eval.md), uses bfloat16 autocast on CUDA only, and writes TensorBoard logs.
    """

    out: str = flag("runs/rayvit", help="Run folder [default: runs/rayvit].")
    log_every: int = flag(10, help="Steps between metrics rows.")
    ckpt_every: int = flag(1000, help="Steps between checkpoints.")
    compile: bool = flag(False, negatable=True, dest="compile_", help="torch.compile the model.")
    bf16: bool | None = flag(None, negatable=True,  # None: on CUDA only, True: on CPU too
                             help="bfloat16 autocast [default: on CUDA only; --bf16 also on CPU].")
    tensorboard: bool = True
    device: str | None = flag(None, help="cpu, cuda, cuda:1 [default: cuda when available].")
    keep_epochs: list[int] = flag(default_factory=lambda: [30, 40, 50], kind="epochs",  # epoch_NNN.pt kept (best-of)
                                  help="Also keep checkpoints/epoch_NNN.pt at these epochs [default: 30,40,50 "
                                       "(paper), none (tiny)].")


@dataclass
class TrainConfig:
    """The whole training configuration of ``raydata train rayvit``: five sections and the preset.

    Built by :func:`preset` (``--preset paper|tiny``), then changed in this order: the YAML file
    of ``--config`` (:func:`apply_config_file`), the named options (``--lr``, ``--encoder``...),
    and ``--set SECTION.FIELD=VALUE`` (:func:`apply_overrides`, applied last); each value of a
    file or ``--set`` is type-checked against its field, and an unknown section or field is one
    line naming the valid ones. :meth:`validate` checks the whole before training. The resolved config is saved as
    ``config.json`` in the run folder and in each checkpoint (``storage_options`` redacted).

    Raises:
        ConfigError: from :meth:`from_dict`, :meth:`validate` and the helpers above, one line
            naming the field.

    >>> cfg = preset("paper")
    >>> cfg.encoder.backbone, cfg.optim.lr, cfg.optim.batch_size, cfg.policy.num_blocks
    ('vit_small_patch16_dinov3', 0.0001, 256, 8)
    >>> apply_overrides(cfg, ["policy.num_blocks=4", "data.cameras=[agentview,robot0_eye_in_hand]"])
    >>> cfg.policy.num_blocks, cfg.data.cameras
    (4, ['agentview', 'robot0_eye_in_hand'])
    >>> apply_overrides(cfg, ["optim.learning_rate=1e-3"])  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    raydata.train.errors.ConfigError: 'optim.learning_rate': optim has no field 'learning_rate'; fields: lr, betas, ...
    >>> TrainConfig.from_dict(cfg.to_dict()) == cfg
    True
    """

    preset: str = "paper"
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    run: RunConfig = field(default_factory=RunConfig)

    def to_dict(self) -> dict[str, Any]:
        from raydata.store.group import redacted

        d = dataclasses.asdict(self)
        d["data"]["storage_options"] = redacted(d["data"]["storage_options"])  # configs and checkpoints hold no secrets
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        sections = {f.name: f.type for f in dataclasses.fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key not in sections:
                raise ConfigError(f"unknown config section {key!r}")
            kwargs[key] = value if key == "preset" else _section(key, value)
        cfg = cls(**kwargs)
        betas = tuple(cfg.optim.betas)  # JSON turns tuples into lists
        if len(betas) != 2:
            raise ConfigError(f"optim.betas must be two numbers, got {list(betas)}")
        cfg.optim.betas = (betas[0], betas[1])
        return cfg

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> TrainConfig:
        return cls.from_dict(json.loads(Path(path).read_text()))

    def validate(self) -> None:
        from raydata.train.registry import get_encoder_spec

        get_encoder_spec(self.encoder.name)  # the registry is the one list of names
        if self.optim.steps is None and self.optim.epochs is None:
            raise ConfigError("give --steps or --epochs")
        if self.optim.grad_accum < 1 or self.optim.batch_size % self.optim.grad_accum:
            raise ConfigError(f"batch size {self.optim.batch_size} is not divisible by grad_accum "
                              f"{self.optim.grad_accum}")
        if self.encoder.cos_weight is not None and self.encoder.cos_weight < 0:
            raise ConfigError("cos_weight must be >= 0")
        self.encoder.cos_weight = self.encoder.resolved_cos_weight()
        if self.policy.decoder not in ("xlstm-large", "mlstm"):
            raise ConfigError(f"decoder {self.policy.decoder!r}: choose xlstm-large or mlstm")
        o, r = self.optim, self.run
        positive = {"optim.batch_size": o.batch_size, "optim.grad_accum": o.grad_accum, "optim.steps": o.steps,
                    "optim.epochs": o.epochs, "optim.lr": o.lr, "run.log_every": r.log_every,
                    "run.ckpt_every": r.ckpt_every, "policy.horizon": self.policy.horizon,
                    "policy.num_blocks": self.policy.num_blocks, "policy.embed_dim": self.policy.embed_dim,
                    "policy.sampling_steps": self.policy.sampling_steps}
        for name, value in positive.items():
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a finite number above 0, got {value}")
        if self.data.num_workers < 0:
            raise ConfigError(f"data.num_workers must be >= 0, got {self.data.num_workers}")
        if len(o.betas) != 2:
            raise ConfigError(f"optim.betas must be two numbers, got {list(o.betas)}")
        if not 0 <= o.ema_decay < 1:
            raise ConfigError(f"optim.ema_decay must be in [0, 1), got {o.ema_decay}")
        if any(not (math.isfinite(e) and e > 0) for e in r.keep_epochs):
            raise ConfigError(f"run.keep_epochs must be positive epochs, got {r.keep_epochs}")


_SECTIONS = {"encoder": EncoderConfig, "policy": PolicyConfig, "data": DataConfig, "optim": OptimConfig,
             "run": RunConfig}


def flags() -> list[tuple[str, str, Any, Flag]]:
    """``(section, field, type hint, Flag)`` of every config field that has a ``raydata train rayvit`` option,
    in section order: the one definition the CLI builds its options from."""
    out = []
    for section, cls in _SECTIONS.items():
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if "flag" in f.metadata:
                out.append((section, f.name, hints[f.name], f.metadata["flag"]))
    return out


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
                # No cosine loss for any encoder: on tiny random-init encoders it dominates learning
                # (rgb + 0.01 at the last block: nMSE 0.0014 -> 0.65 on a two-view synthetic task),
                # so the paper's unmatched default (ray encoders only) would skew every comparison.
                ray_heads=2, cos_layer=1, cos_weight=0.0, allow_random_init=True,
            ),
            policy=PolicyConfig(embed_dim=64, num_blocks=2, num_heads=2, allow_placeholder_language=True),
            data=DataConfig(num_workers=0),
            optim=OptimConfig(lr=1e-3,  # measured: xLSTM-large overfits 7x in 500 steps at 1e-3, 3x at 3e-3
                               batch_size=16, steps=500, epochs=None, ema_decay=0.99, weight_decay=0.0),
            run=RunConfig(log_every=10, ckpt_every=100, tensorboard=False, keep_epochs=[]),
        )
    raise ConfigError(f"unknown preset {name!r}: choose paper or tiny")


# -- config files and dotted overrides ------------------------------------------------------------
MAX_CONFIG_BYTES = 1 << 20


def _field_hints(section: str) -> dict[str, Any]:
    return typing.get_type_hints(_SECTIONS[section])


# What a step of :func:`_coerce` returns for a value that does not fit its hint.
_NO_MATCH = object()


def _coerce_union(value: Any, args: tuple[Any, ...], where: str) -> Any:
    """``value`` as the first member of ``Optional``/``Union`` ``args`` it fits, else the first member's error."""
    if value is None and type(None) in args:
        return None
    errors = []
    for arg in (a for a in args if a is not type(None)):
        try:
            return _coerce(value, arg, where)
        except ConfigError as exc:
            errors.append(str(exc))
    raise ConfigError(errors[0] if errors else f"{where}: {value!r} is not allowed")


def _coerce_scalar(value: Any, hint: Any) -> Any:
    """``value`` as ``bool``, ``int``, ``float`` or ``str`` (``hint``), else :data:`_NO_MATCH`."""
    if hint is bool:
        return value if isinstance(value, bool) else _NO_MATCH
    if hint is int:
        return value if isinstance(value, int) and not isinstance(value, bool) else _NO_MATCH
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # YAML 1.1 reads "2e-4" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
        return _NO_MATCH
    if hint is str:
        return value if isinstance(value, str) else _NO_MATCH
    return _NO_MATCH


def _coerce_sequence(value: list[Any] | tuple[Any, ...], origin: Any, args: tuple[Any, ...], where: str) -> Any:
    """``value`` as ``list[X]``, ``tuple[X, ...]`` or a fixed-length ``tuple[X, Y]``, item by item."""
    if origin is tuple and args and args[-1] is not Ellipsis:
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    item = args[0] if args else Any
    out = [_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
    return tuple(out) if origin is tuple else out


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """``value`` checked against the dataclass field type ``hint`` (ints are accepted as floats)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        return _coerce_union(value, args, where)
    if hint is Any:
        return value
    out: Any = _NO_MATCH
    if hint is bool or hint is int or hint is float or hint is str:
        out = _coerce_scalar(value, hint)
    elif origin in (list, tuple) and isinstance(value, (list, tuple)):
        out = _coerce_sequence(value, origin, args, where)
    elif origin is dict and isinstance(value, dict):
        out = dict(value)
    if out is not _NO_MATCH:
        return out
    name = getattr(hint, "__name__", str(hint))
    raise ConfigError(f"{where}: expected {name}, got {value!r}")


def set_field(cfg: TrainConfig, dotted: str, value: Any) -> None:
    """Set ``section.field`` of ``cfg`` to ``value`` after checking it against the field's type."""
    section, _, name = dotted.partition(".")
    if section not in _SECTIONS or not name:
        raise ConfigError(f"{dotted!r}: expected SECTION.FIELD with SECTION one of {', '.join(_SECTIONS)}")
    hints = _field_hints(section)
    if name not in hints:
        raise ConfigError(f"{dotted!r}: {section} has no field {name!r}; fields: {', '.join(hints)}")
    setattr(getattr(cfg, section), name, _coerce(value, hints[name], dotted))


def apply_overrides(cfg: TrainConfig, overrides: list[str] | tuple[str, ...]) -> None:
    """``--set policy.num_blocks=4 --set data.cameras=[a,b]``: values are YAML scalars or lists."""
    import yaml

    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {item!r}: expected SECTION.FIELD=VALUE")
        try:
            value = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError as exc:
            raise ConfigError(f"--set {item!r}: cannot parse the value: {str(exc).splitlines()[0]}") from None
        set_field(cfg, key.strip(), value)


def apply_config_file(cfg: TrainConfig, path: str | Path) -> None:
    """Merge a YAML (or JSON) file of ``{section: {field: value}}`` onto ``cfg``, checking every field.

    The file is read with :func:`raydata.inputs.read_yaml` (safe loader, bounded size and alias
    expansion), so a hostile file
    is one clear line.
    """
    from raydata.inputs import read_yaml

    path = Path(path)
    try:
        data = read_yaml(path, MAX_CONFIG_BYTES, "config file")
    except RaydataError as exc:
        raise ConfigError(str(exc)) from None
    if data is None:
        return
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of sections, got {type(data).__name__}")
    for section, values in data.items():
        if section == "preset":
            continue
        if section not in _SECTIONS or not isinstance(values, dict):
            raise ConfigError(f"{path}: {section!r} is not a config section (sections: {', '.join(_SECTIONS)})")
        for name, value in values.items():
            set_field(cfg, f"{section}.{name}", value)
