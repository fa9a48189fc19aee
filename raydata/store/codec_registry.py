"""The table of image codecs of camera ``rgb`` arrays: one entry per codec, read by every place that
lists or chooses one (``--image-codec`` choices and help, ``--camera-codec``, :class:`StoreLayout`'s
serializers, the converters' option checks, ``array_codec`` describing an array, ``validate``).

The built-ins (``jpeg``, ``png``, ``avif``, ``raw``) are registered by :mod:`raydata.store.codecs`
through :func:`register_image_codec`, the same call a test or an application uses at run time. Another
package adds one through the entry point group ``raydata.image_codecs`` (the entry point's name is
the codec's ``--image-codec`` name, its object an :class:`ImageCodecSpec` or a function returning one);
those are listed by name without importing them and loaded the first time one is used. A plugin
that does not load is one :class:`StoreInputError` line when it is chosen, never a traceback.
docs/format.md shows how to add a codec.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from importlib import import_module, metadata
from typing import TYPE_CHECKING, Any

from raydata.errors import StoreInputError

if TYPE_CHECKING:
    from zarr.abc.codec import ArrayBytesCodec

#: Entry point group of image codecs from other packages.
ENTRY_POINT_GROUP = "raydata.image_codecs"


@dataclass(frozen=True)
class ImageCodecOptions:
    """The codec knobs a writer carries (``StoreLayout`` and the CLI's flags); None: the codec's default.

    A codec reads the ones that apply to it; ``jpeg_quality`` is JPEG's 1..100, ``avif_quality`` libavif's 0..100.
    """

    jpeg_quality: int | None = None
    avif_quality: int | None = None


def _no_check(options: ImageCodecOptions, where: str) -> None:
    """A codec without options or optional packages: nothing to check."""


def _nothing(codec: Any) -> dict[str, Any]:
    """A codec that records nothing beyond its name in the store's attrs."""
    return {}


@dataclass(frozen=True)
class ImageCodecSpec:
    """One image codec: what the CLI, the writer and the readers need of it.

    Attributes:
        name: the ``--image-codec`` / ``StoreLayout.rgb_codec`` name and ``attrs ... image_codec`` value.
        summary: a few words for ``--help`` (``"lossless"``).
        make: the inner chunk's array-to-bytes codec for these options (validated by ``check``); None for
            zarr's ``bytes`` (then the writer adds Blosc, as for ``raw``).
        zarr_codec: the zarr codec class of the arrays it writes (an ``ImageCodec`` subclass, registered
            with zarr under its ``codec_name``); None when ``make`` returns None.
        check: raises one :class:`StoreInputError` line for options it refuses or a package it lacks
            (``where`` prefixes the line); writers call it before any work.
        describe: the attrs an array's codec instance adds besides ``image_codec`` (``{"jpeg_quality": 90}``).
        extra: the raydata extra its packages come with (``"avif"``), None for a core codec.
    """

    name: str
    summary: str
    make: Callable[[ImageCodecOptions], ArrayBytesCodec | None]
    zarr_codec: type[ArrayBytesCodec] | None = None
    check: Callable[[ImageCodecOptions, str], None] = _no_check
    describe: Callable[[Any], dict[str, Any]] = _nothing
    extra: str | None = None

    def help_phrase(self) -> str:
        """``name (summary; needs raydata[extra])`` for the ``--image-codec`` help."""
        needs = f"; needs raydata[{self.extra}]" if self.extra else ""
        return f"{self.name} ({self.summary}{needs})"


_SPECS: dict[str, ImageCodecSpec] = {}
#: Entry points of ``raydata.image_codecs`` by name (None: not read yet), and what loading them gave:
#: a spec, or the one-line reason it did not load.
_PLUGINS: dict[str, metadata.EntryPoint] | None = None
_LOADED: dict[str, ImageCodecSpec | str] = {}


def register_image_codec(spec: ImageCodecSpec, *, replace: bool = False) -> ImageCodecSpec:
    """Add ``spec`` to the table (and its zarr codec class to zarr's registry, so stores open).

    Args:
        spec: the codec.
        replace: allow a name already in the table (else a :class:`StoreInputError`).

    Returns:
        ``spec``.
    """
    if not replace and spec.name in _SPECS:
        raise StoreInputError(f"image codec {spec.name!r} is already registered")
    if spec.zarr_codec is not None:
        import zarr

        zarr_name = getattr(spec.zarr_codec, "codec_name", "")
        if not zarr_name:
            raise StoreInputError(f"image codec {spec.name!r}: its zarr codec class has no codec_name")
        zarr.registry.register_codec(zarr_name, spec.zarr_codec)
    _SPECS[spec.name] = spec
    return spec


#: The module that registers the built-in codecs when imported. Loaded by name, as a plugin is, so
#: that this table does not import the codecs that import it.
BUILTIN_PROVIDER = "raydata.store.codecs"


def _builtins() -> None:
    import_module(BUILTIN_PROVIDER)


def _plugins() -> dict[str, metadata.EntryPoint]:
    global _PLUGINS
    if _PLUGINS is None:
        _PLUGINS = {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}
    return _PLUGINS


def image_codec_names() -> tuple[str, ...]:
    """Every codec name a writer accepts: the registered ones, then the plugins' (not loaded here)."""
    _builtins()
    return tuple(_SPECS) + tuple(sorted(n for n in _plugins() if n not in _SPECS))


def _load_plugin(name: str, ep: metadata.EntryPoint) -> ImageCodecSpec | str:
    where = f"image codec {name!r} (entry point {ENTRY_POINT_GROUP}: {ep.value})"
    try:
        obj = ep.load()
        spec = obj() if callable(obj) and not isinstance(obj, ImageCodecSpec) else obj
        if not isinstance(spec, ImageCodecSpec):
            return f"{where} is a {type(spec).__name__}, not an ImageCodecSpec"
        if spec.name != name:
            return f"{where} describes the codec {spec.name!r}, not {name!r}"
        return register_image_codec(spec)
    except Exception as exc:  # anything a third-party import may raise: one line, not its traceback
        text = str(exc).splitlines()[0] if str(exc) else ""
        return f"{where} does not load: {type(exc).__name__}" + (f": {text[:160]}" if text else "")


def image_codec_spec(name: str, where: str = "") -> ImageCodecSpec:
    """The spec of codec ``name``, loading a plugin's on first use.

    Raises:
        StoreInputError: one line: the name is unknown (listing the known ones) or its plugin does not load.
    """
    _builtins()
    prefix = f"{where}: " if where else ""
    spec = _SPECS.get(name)
    if spec is not None:
        return spec
    ep = _plugins().get(name) if isinstance(name, str) else None
    if ep is None:
        raise StoreInputError(f"{prefix}unknown image codec {name!r}; expected one of {', '.join(image_codec_names())}")
    loaded = _LOADED.get(name)
    if loaded is None:
        loaded = _LOADED[name] = _load_plugin(name, ep)
    if isinstance(loaded, str):
        raise StoreInputError(prefix + loaded)
    return loaded


def image_codec_specs() -> list[ImageCodecSpec]:
    """Every codec that loads (plugins loaded now; one that does not is left out)."""
    out = []
    for name in image_codec_names():
        try:
            out.append(image_codec_spec(name))
        except StoreInputError:
            continue
    return out


def spec_of_codec(codec: Any) -> ImageCodecSpec | None:
    """The spec whose zarr codec class ``codec`` (an array's serializer instance) is, or None."""
    _builtins()
    found = next((s for s in _SPECS.values() if s.zarr_codec is not None and type(codec) is s.zarr_codec), None)
    if found is None and load_codec_plugins():  # plugins are loaded only for a codec no loaded row knows
        return spec_of_codec(codec)
    return found


def load_codec_plugins() -> bool:
    """Load every plugin codec not loaded yet, registering its zarr codec class with zarr (a store naming a
    plugin codec then opens even where the plugin declares no ``zarr.codecs`` entry point).

    Returns:
        Whether a codec was newly registered (so a failed open is worth retrying).
    """
    before = len(_SPECS)
    image_codec_specs()
    return len(_SPECS) > before


__all__ = [
    "ENTRY_POINT_GROUP",
    "ImageCodecOptions",
    "ImageCodecSpec",
    "image_codec_names",
    "image_codec_spec",
    "image_codec_specs",
    "load_codec_plugins",
    "register_image_codec",
    "spec_of_codec",
]
