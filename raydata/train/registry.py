"""The one list of encoder names (timm's ``register_model`` / ``list_models`` style).

Config validation, the ``--encoder`` choices and :func:`raydata.train.encoder.build_encoder` all read
this registry. Built-in encoders are switches of :class:`raydata.train.encoder.ViewEncoder`; a third
party registers either another combination of switches or its own module::

    from raydata.train.registry import register_encoder

    @register_encoder("my-encoder", uses_rays=True, description="...")
    def build(cfg, image_size, num_views):      # -> nn.Module, see EncoderSpec.build
        ...

or through the ``raydata.encoders`` entry-point group (the entry point is imported, and registers
itself, the first time the registry is listed). This module imports no torch.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any

from raydata.train.errors import ConfigError


@dataclass(frozen=True)
class EncoderSpec:
    """What an encoder name switches on.

    ``ray_cls``: the class token is replaced by a ray-conditioned one (gated cross-attention over ray
    patch features). ``ray_patches``: ray patch features are added to the patch tokens before block 1.
    ``late_rays``: a ray token (ray patch features, mean-pooled) is concatenated with the final class
    token and projected back to the width (CamPose's late fusion). ``build(cfg, image_size,
    num_views)``, when given, builds a custom module instead of :class:`ViewEncoder`; it must take
    ``(images (B, V, H, W, 3) uint8, rays (B, V, h, w, 6) | None)`` and return an
    :class:`raydata.train.encoder.EncoderOutput`, and expose ``dim``, ``uses_rays``, ``weights_info``
    and ``param_counts()``.
    """

    ray_cls: bool = False
    ray_patches: bool = False
    late_rays: bool = False
    description: str = ""
    build: Callable[..., Any] | None = None
    custom_uses_rays: bool = False
    #: The cross-view cosine loss weight when the config leaves ``cos_weight`` unset (the paper's
    #: per-encoder recipe: 0.01, but 0 for ``rgb``).
    default_cos_weight: float = 0.01

    @property
    def uses_rays(self) -> bool:
        return self.ray_cls or self.ray_patches or self.late_rays or self.custom_uses_rays


#: Entry point group of encoders from other packages (each registers itself when imported).
ENTRY_POINT_GROUP = "raydata.encoders"
_REGISTRY: dict[str, EncoderSpec] = {}
_plugins_loaded = False
#: One line per ``raydata.encoders`` entry point that did not import (named when a choice is refused).
_PLUGIN_ERRORS: list[str] = []


def register_encoder(name: str, spec: EncoderSpec | None = None, *, uses_rays: bool = False,
                     description: str = "", default_cos_weight: float = 0.01) -> Any:
    """Register ``spec`` under ``name``; without ``spec``, a decorator registering a builder function.

    The built-ins are registered here the same way. Re-registering a name replaces it (a plugin may
    override a built-in deliberately).

    Args:
        name: the ``--encoder`` / ``encoder.name`` value.
        spec: the encoder's switches (or its own builder); None: decorate a builder
            ``build(cfg, image_size, num_views) -> nn.Module``.
        uses_rays, description, default_cos_weight: the decorated builder's :class:`EncoderSpec` fields.

    Returns:
        ``spec``, or the decorator.
    """
    if spec is not None:
        _REGISTRY[name] = spec
        return spec

    def decorator(build: Callable[..., Any]) -> Callable[..., Any]:
        _REGISTRY[name] = EncoderSpec(description=description or (build.__doc__ or "").strip().split("\n")[0],
                                      build=build, custom_uses_rays=uses_rays, default_cos_weight=default_cos_weight)
        return build

    return decorator


def _load_plugins() -> None:
    global _plugins_loaded
    if _plugins_loaded:
        return
    _plugins_loaded = True
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            ep.load()
        except Exception as exc:  # anything a third-party import raises: one line, the other encoders still work
            text = str(exc).splitlines()[0][:160] if str(exc) else ""
            _PLUGIN_ERRORS.append(f"encoder plugin {ep.name!r} (entry point {ENTRY_POINT_GROUP}: {ep.value}) does "
                                  f"not load: {type(exc).__name__}" + (f": {text}" if text else ""))


def list_encoders() -> list[str]:
    """Registered encoder names, built-ins first."""
    _load_plugins()
    return list(_REGISTRY)


def get_encoder_spec(name: str) -> EncoderSpec:
    """The spec registered as ``name``.

    Raises:
        ConfigError: one line listing the registered names (and a plugin that did not load, if any).
    """
    _load_plugins()
    if name not in _REGISTRY:
        broken = f"; {_PLUGIN_ERRORS[0]}" if _PLUGIN_ERRORS else ""
        raise ConfigError(f"encoder {name!r}: choose one of {', '.join(_REGISTRY)}{broken}")
    return _REGISTRY[name]


register_encoder("rayvit", EncoderSpec(ray_cls=True, ray_patches=True,
                                       description="ray class token + ray patch features added before block 1"))
register_encoder("rayvit-cls", EncoderSpec(ray_cls=True, description="ray-conditioned class token only"))
register_encoder("rgb", EncoderSpec(description="plain backbone, no rays", default_cos_weight=0.0))
register_encoder("campose", EncoderSpec(late_rays=True, description=(
    "CamPose baseline (Jiang et al. 2025): plain backbone; a ray token fused late with its class token")))

__all__ = ["ENTRY_POINT_GROUP", "EncoderSpec", "get_encoder_spec", "list_encoders", "register_encoder"]
