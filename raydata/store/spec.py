"""The store's ``attrs["raydata"]`` document as typed records: :class:`StoreInfo` and :class:`CameraMeta`.

The keys of the document (docs/format.md) are spelled here and nowhere else in raydata: readers get
the records from :meth:`StoreInfo.from_attrs`, writers build a record and store :meth:`StoreInfo.to_attrs`.
``from_attrs`` reads every layout raydata has written (a key added later gets the default older
stores imply) and keeps keys it does not know in ``extra``, so a rewrite loses nothing.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

from raydata.errors import StoreError
from raydata.geometry import DEFAULT_PATCH_SIZE, Distortion, GeometryError
from raydata.store import format as fmt

#: Keys of one camera's entry, in the order the writer records them.
_CAMERA_KEYS = ("height", "width", "patch_size", "distortion", "distortion_model", "has_intrinsics",
                "has_extrinsics", "calibrated", "calibration", "frame_id", "mount")
#: The codec record (``image_codec`` and what that codec records) is the one
#: :func:`raydata.store.codecs.array_codec` reads from the rgb array's metadata, kept verbatim.
_CODEC_KEYS = ("image_codec", "jpeg_quality", "avif_quality")
_STORE_KEYS = ("format", "version", "fps", "world_frame", "tasks", "cameras", "action", "state", "conventions",
               "stats", "source", "created", "writer", "binding", "task_embedding")
#: Keys whose absence ``raydata validate`` reports (the reader fills in defaults).
_REQUIRED_STORE_KEYS = ("fps", "world_frame", "tasks", "cameras", "conventions")
_REQUIRED_CAMERA_KEYS = ("height", "width", "patch_size", "has_intrinsics", "has_extrinsics")


class AttrsError(StoreError):
    """Camera entries of ``attrs["raydata"]`` that no reader can use; ``problems`` holds every
    ``(where, message)`` pair (the message is the first of them)."""

    def __init__(self, message: str, problems: list[tuple[str, str]]) -> None:
        super().__init__(message)
        self.problems = problems


def _positive_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value > 0


@dataclass(frozen=True)
class CameraMeta:
    """One camera's entry of the store attrs: image size, patch size, lens, calibration and codec.

    ``has_intrinsics`` / ``has_extrinsics`` say which of K and the pose are stored (the camera has
    rays when both are); stores written before those flags have only ``calibrated``, which then
    stands for both. ``calibration`` is provenance (``method``, ``reprojection_rms_px``, ...);
    ``codec`` is the rgb array's codec record (``{"image_codec": "jpeg", "jpeg_quality": 90}``).
    """

    height: int
    width: int
    patch_size: int = DEFAULT_PATCH_SIZE
    distortion: Distortion | None = None
    has_intrinsics: bool = False
    has_extrinsics: bool = False
    calibration: Mapping[str, Any] = field(default_factory=dict)
    frame_id: str | None = None
    mount: str | None = None
    codec: Mapping[str, Any] = field(default_factory=dict)
    extra: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def from_attrs(cls, attrs: object, where: str = "attrs cameras") -> CameraMeta:
        """The camera entry ``attrs``; raises :class:`AttrsError` (one line, every problem attached)
        when it is not a mapping, lacks or garbles a size, or records a lens raydata does not know.

        >>> CameraMeta.from_attrs({"height": 32, "width": 48, "patch_size": 8, "calibrated": True}).has_extrinsics
        True
        """
        problems = camera_problems(attrs, where, fatal_only=True)
        if problems:
            raise AttrsError(f"{problems[0][0]}: {problems[0][1]}", problems)
        assert isinstance(attrs, Mapping)
        flag = bool(attrs.get("calibrated"))
        has_k, has_pose = attrs.get("has_intrinsics"), attrs.get("has_extrinsics")
        known = set(_CAMERA_KEYS) | set(_CODEC_KEYS)
        return cls(
            height=attrs["height"], width=attrs["width"], patch_size=attrs["patch_size"],
            distortion=Distortion.from_dict(dict(attrs.get("distortion") or {})),
            has_intrinsics=flag if has_k is None else bool(has_k),
            has_extrinsics=flag if has_pose is None else bool(has_pose),
            calibration=dict(calib) if isinstance(calib := attrs.get("calibration"), Mapping) else {},
            frame_id=attrs.get("frame_id"), mount=attrs.get("mount"),
            codec={k: attrs[k] for k in _CODEC_KEYS if k in attrs},
            extra={k: v for k, v in attrs.items() if k not in known},
        )

    def to_attrs(self) -> dict[str, Any]:
        """The entry as stored (JSON types), unknown keys of the entry it was read from included."""
        return {
            **self.extra,
            "height": self.height,
            "width": self.width,
            "patch_size": self.patch_size,
            "distortion": self.distortion.to_dict() if self.distortion else None,
            "distortion_model": self.distortion.model if self.distortion else "none",
            "has_intrinsics": self.has_intrinsics,
            "has_extrinsics": self.has_extrinsics,
            "calibrated": self.calibrated,
            "calibration": dict(self.calibration),
            "frame_id": self.frame_id,
            "mount": self.mount,
            **self.codec,
        }

    def describe(self) -> dict[str, Any]:
        """The camera as ``raydata info --json`` shows it: the record's keys (codec ``raw`` and null
        qualities where the store records none) and ``calibration_status`` (:meth:`calibration_label`)."""
        attrs = self.to_attrs()
        shown = {k: attrs[k] for k in ("height", "width", "patch_size", "distortion_model", "calibrated")}
        shown["calibration_status"] = self.calibration_label()
        shown.update({k: attrs[k] for k in ("has_intrinsics", "has_extrinsics", "mount", "frame_id", "calibration")})
        return {**shown, "image_codec": self.image_codec or "raw",
                **{k: self.codec.get(k) for k in _CODEC_KEYS[1:]}}

    def geometry(self) -> dict[str, Any]:
        """The camera model every shard of a dataset shares (the manifest's ``geometry.cameras.<cam>``)."""
        attrs = self.to_attrs()
        return {k: attrs[k] for k in ("height", "width", "patch_size", "distortion_model", "has_intrinsics",
                                      "has_extrinsics")}

    def model_differs(self, stored: CameraMeta) -> str | None:
        """What of the camera model (size, patch size, lens) differs from ``stored``'s, e.g.
        ``"patch_size 8, but the store's is 16"``; None when they agree."""
        mine, theirs = self.to_attrs(), stored.to_attrs()
        for key in ("height", "width", "patch_size", "distortion"):
            if mine[key] != theirs[key]:
                return f"{key} {mine[key]}, but the store's is {theirs[key]}"
        return None

    def replace(self, **changes: Any) -> CameraMeta:
        """A copy with ``changes`` (field names)."""
        return dataclasses.replace(self, **changes)

    @property
    def calibrated(self) -> bool:
        """Both K and a pose are stored, so the camera has rays."""
        return self.has_intrinsics and self.has_extrinsics

    @property
    def image_codec(self) -> str | None:
        """The rgb array's codec name (``jpeg``, ``png``, ``avif``, ``raw``), None in stores before codecs."""
        name = self.codec.get("image_codec")
        return None if name is None else str(name)

    @property
    def divisible(self) -> bool:
        """Whether the image splits into whole patches (only ray maps need it)."""
        return not (self.height % self.patch_size or self.width % self.patch_size)

    def uncalibrated(self) -> str | None:
        """``None`` for a calibrated camera, else what it lacks (``"uncalibrated (no pose)"``):
        :func:`raydata.store.format.uncalibrated_reason` of the flags."""
        return fmt.uncalibrated_reason(self.has_intrinsics, self.has_extrinsics)

    def calibration_label(self) -> str:
        """The calibration in a few words: ``uncalibrated (no pose)``, else the method and residual
        of the provenance (``apriltag 0.31px``), else ``calibrated``.

        >>> CameraMeta(32, 32, has_intrinsics=True, calibration={"intrinsics": "x"}).calibration_label()
        'uncalibrated (no pose)'
        >>> CameraMeta(32, 32, has_intrinsics=True, has_extrinsics=True,
        ...            calibration={"method": "apriltag", "reprojection_rms_px": 0.314}).calibration_label()
        'apriltag 0.31px'
        """
        reason = self.uncalibrated()
        if reason:
            return reason
        calib = self.calibration if isinstance(self.calibration, Mapping) else {}
        rms = calib.get("reprojection_rms_px")
        rms_text = f" {rms:.2g}px" if isinstance(rms, (int, float)) and not isinstance(rms, bool) else ""
        return str(calib.get("method", "calibrated")) + rms_text

    # Read-only mapping access by attrs key, for callers (tests, scripts) written against the raw
    # document; raydata itself uses the fields.
    def __getitem__(self, key: str) -> Any:
        return self.to_attrs()[key]

    def get(self, key: str, default: Any = None) -> Any:
        return self.to_attrs().get(key, default)


def camera_problems(attrs: object, where: str, fatal_only: bool = False) -> list[tuple[str, str]]:
    """``(where, message)`` for each problem of a camera entry; ``fatal_only``: only those no reader
    can use (not a mapping, a missing or bad size, an unknown lens), not the missing ``has_*`` flags
    or a size not divisible by the patch size, which ``raydata validate`` reports as well."""
    if not isinstance(attrs, Mapping):
        return [(where, f"is {type(attrs).__name__}, not a mapping")]
    required = _REQUIRED_CAMERA_KEYS[:3] if fatal_only else _REQUIRED_CAMERA_KEYS
    missing = [k for k in required if k not in attrs]
    if missing:
        return [(where, f"lacks {missing}")]
    sizes = [attrs[k] for k in ("height", "width", "patch_size")]
    if not all(_positive_int(v) for v in sizes):
        return [(where, f"height, width, patch_size {sizes} must be positive integers")]
    lens = attrs.get("distortion")
    if lens is not None and not isinstance(lens, Mapping):
        return [(f"{where}.distortion", f"is {type(lens).__name__}, not a mapping")]
    try:
        Distortion.from_dict(dict(lens or {}))
    except GeometryError as exc:
        return [(f"{where}.distortion", str(exc))]
    if fatal_only:
        return []
    height, width, patch = sizes
    if attrs["has_intrinsics"] and attrs["has_extrinsics"] and (height % patch or width % patch):
        return [(where, f"{height}x{width} is not divisible by patch size {patch}")]
    return []


def attrs_problems(attrs: Mapping[str, Any]) -> Iterator[tuple[str, str]]:
    """Every ``(where, message)`` that ``raydata validate`` reports about a store's attrs document
    (one :meth:`StoreInfo.from_attrs` accepted): missing keys, unusable camera entries."""
    for key in _REQUIRED_STORE_KEYS:
        if key not in attrs:
            yield "attrs", f"attrs['{fmt.ATTRS_KEY}'] lacks {key!r}"
    for cam, entry in dict(attrs.get("cameras") or {}).items():
        yield from camera_problems(entry, f"attrs cameras.{cam}")


@dataclass(frozen=True)
class StoreInfo:
    """The store's ``attrs["raydata"]`` (docs/format.md): format, clock, frames, tasks and cameras.

    ``action`` / ``state`` hold ``dim`` and optional ``names`` (per state key); ``stats`` the
    normalisation statistics with the episode count they cover; ``source`` what produced the store
    (converter options, simulator provenance); ``task_embedding`` the ``meta/task_embedding``
    provenance, if any; ``binding`` the chunk binding (None in stores written before bindings).
    """

    fps: float | None = None
    world_frame: str | None = None
    tasks: tuple[str, ...] = ()
    cameras: Mapping[str, CameraMeta] = field(default_factory=dict)
    action: Mapping[str, Any] = field(default_factory=dict)
    state: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    stats: Mapping[str, Any] = field(default_factory=dict)
    source: Mapping[str, Any] = field(default_factory=dict)
    conventions: Mapping[str, Any] = field(default_factory=dict)
    task_embedding: Mapping[str, Any] | None = None
    #: The chunk binding record as stored (``raydata validate`` judges it); None: an unbound store.
    binding: Any = None
    created: str | None = None
    writer: str | None = None
    version: int = fmt.FORMAT_VERSION
    extra: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def from_attrs(cls, attrs: object, where: str = "attrs") -> StoreInfo:
        """The document ``attrs`` (``root.attrs["raydata"]``); ``where`` (the store's URL) starts each error.

        Raises:
            StoreError: one line: not a raydata document, an unsupported format version, ``cameras``
                not a mapping or ``tasks`` not a list; :class:`AttrsError` for an unusable camera entry.
        """
        if not isinstance(attrs, Mapping) or attrs.get("format") != fmt.FORMAT_NAME:
            raise StoreError(f"{where}: not a raydata store (no attrs['{fmt.ATTRS_KEY}'] with format "
                             f"'{fmt.FORMAT_NAME}')")
        if attrs.get("version") != fmt.FORMAT_VERSION:
            raise StoreError(f"{where}: format version {attrs.get('version')} is not supported (expected "
                             f"{fmt.FORMAT_VERSION})")
        for key, kind in (("cameras", dict), ("tasks", list)):
            if not isinstance(attrs.get(key), kind):
                raise StoreError(f"{where}: attrs['{fmt.ATTRS_KEY}'][{key!r}] is {type(attrs.get(key)).__name__}, "
                                 f"not a {kind.__name__}")
        problems = [p for cam, entry in attrs["cameras"].items()
                    for p in camera_problems(entry, f"attrs cameras.{cam}", fatal_only=True)]
        if problems:
            raise AttrsError(f"{where}: {problems[0][0]}: {problems[0][1]}", problems)
        return cls(
            fps=attrs.get("fps"), world_frame=attrs.get("world_frame"), tasks=tuple(attrs["tasks"]),
            cameras={cam: CameraMeta.from_attrs(entry) for cam, entry in attrs["cameras"].items()},
            action=attrs.get("action") or {}, state=attrs.get("state") or {}, stats=attrs.get("stats") or {},
            source=attrs.get("source") or {}, conventions=attrs.get("conventions") or {},
            task_embedding=attrs.get("task_embedding"), binding=attrs.get("binding"),
            created=attrs.get("created"), writer=attrs.get("writer"), version=attrs["version"],
            extra={k: v for k, v in attrs.items() if k not in _STORE_KEYS},
        )

    @classmethod
    def new(cls, *, fps: float | None, world_frame: str | None, source: Mapping[str, Any], created: str,
            writer: str, binding: Any) -> StoreInfo:
        """The document of a store with no episode yet."""
        return cls(fps=fps, world_frame=world_frame, source=source, conventions=dict(fmt.CONVENTIONS),
                   created=created, writer=writer, binding=binding)

    def to_attrs(self) -> dict[str, Any]:
        """The document as stored, unknown keys of the one it was read from included.

        ``task_embedding`` and ``binding`` appear only when set (stores without them never had the key).
        """
        attrs: dict[str, Any] = {
            "format": fmt.FORMAT_NAME, "version": self.version, "fps": self.fps, "world_frame": self.world_frame,
            "tasks": list(self.tasks), "cameras": {cam: c.to_attrs() for cam, c in self.cameras.items()},
            "action": self.action, "state": self.state, "conventions": self.conventions, "stats": self.stats,
            "source": self.source, "created": self.created, "writer": self.writer,
        }
        if self.binding is not None:
            attrs["binding"] = self.binding
        if self.task_embedding is not None:
            attrs["task_embedding"] = self.task_embedding
        return {**self.extra, **attrs}

    def replace(self, **changes: Any) -> StoreInfo:
        """A copy with ``changes`` (field names)."""
        return dataclasses.replace(self, **changes)

    @property
    def state_keys(self) -> list[str]:
        """The state arrays' keys (``data/state/<key>``), sorted."""
        return sorted(self.state)

    @property
    def action_names(self) -> list[str] | None:
        names = self.action.get("names")
        return None if names is None else list(names)

    @property
    def action_dim(self) -> int | None:
        dim = self.action.get("dim")
        return None if dim is None else int(dim)

    def state_dims(self) -> dict[str, int | None]:
        """Each state key's dimension (sorted by key), None where the attrs do not record it."""
        return {k: v.get("dim") for k, v in sorted(self.state.items())}

    def state_names(self, key: str) -> list[str] | None:
        names = self.state.get(key, {}).get("names")
        return None if names is None else list(names)

    def stats_of(self, key: str, episodes: int) -> Mapping[str, Any] | None:
        """The stored statistics of ``key`` (``"action"`` or ``"state/<key>"``) when they cover exactly
        ``episodes`` committed episodes, else None (a writer died between writing stats and committing)."""
        arrays = self.stats_arrays(episodes)
        return None if arrays is None else arrays.get(key)

    def stats_arrays(self, episodes: int) -> Mapping[str, Any] | None:
        """Every key's stored statistics (:meth:`stats_of`) when they cover exactly ``episodes`` committed
        episodes, else None."""
        if self.stats.get("episodes") != episodes:
            return None
        arrays: Mapping[str, Any] = self.stats.get("arrays", {})
        return arrays

    def with_stats(self, episodes: int, arrays: Mapping[str, Any]) -> StoreInfo:
        """A copy whose statistics are ``arrays`` (key -> ``RunningStats.to_dict()``), covering ``episodes``."""
        return self.replace(stats={"episodes": episodes, "arrays": dict(arrays)})

    def with_dims(self, action_dim: int, state_dims: Mapping[str, int]) -> StoreInfo:
        """A copy recording the action's and each state key's dimension (names already recorded stay)."""
        state = dict(self.state)
        for key, dim in state_dims.items():
            state[key] = {**state.get(key, {}), "dim": dim}
        return self.replace(action={**self.action, "dim": action_dim}, state=state)

    def with_names(self, action_names: list[str] | None = None,
                   state_names: Mapping[str, list[str]] | None = None) -> StoreInfo:
        """A copy recording human-readable names of the action's (unless None) and state keys' dimensions."""
        action = self.action if action_names is None else {**self.action, "names": list(action_names)}
        state = dict(self.state)
        for key, names in (state_names or {}).items():
            state[key] = {**state.get(key, {}), "names": list(names)}
        return self.replace(action=action, state=state)

    def __getitem__(self, key: str) -> Any:
        """Read-only access by attrs key to :meth:`to_attrs` (see :meth:`CameraMeta.__getitem__`)."""
        return self.to_attrs()[key]

    def get(self, key: str, default: Any = None) -> Any:
        try:
            return self[key]
        except KeyError:
            return default

    def __contains__(self, key: str) -> bool:
        return key in self.to_attrs()


def format_version(attrs: Mapping[str, Any]) -> Any:
    """The format version a raw ``attrs["raydata"]`` document records (None if it records none)."""
    return attrs.get("version")


def provenance_record(attrs: dict[str, Any]) -> dict[str, Any]:
    """The ``source`` record of the raw document ``attrs`` itself (added empty if missing), for a writer's
    caller to record provenance into in place (see :attr:`raydata.store.StoreWriter.provenance`)."""
    record: dict[str, Any] = attrs.setdefault("source", {})
    return record


def set_camera_entry(attrs: dict[str, Any], camera: str, meta: CameraMeta) -> None:
    """Replace ``camera``'s entry of the raw document ``attrs`` with ``meta`` (the other entries stay as
    stored)."""
    attrs["cameras"][camera] = meta.to_attrs()


def apply_info(attrs: dict[str, Any], info: StoreInfo) -> None:
    """Make the raw document ``attrs`` hold ``info``, in place, touching only what differs.

    A top-level key whose value is unchanged keeps its stored form and object (callers hold references
    into it, e.g. :func:`provenance_record`), a key older stores lack stays absent while ``info`` keeps its
    default, and changed camera entries are replaced one by one; a new key goes last, so a store's
    attrs keep the writer's key order.
    """
    before, after = StoreInfo.from_attrs(attrs).to_attrs(), info.to_attrs()
    for key in before.keys() - after.keys():
        attrs.pop(key, None)
    for key, value in after.items():
        if key in before and before[key] == value:
            continue
        entries = attrs.get(key)
        if key == "cameras" and isinstance(entries, dict):
            for cam in [c for c in entries if c not in value]:
                del entries[cam]
            for cam, entry in value.items():
                if before[key].get(cam) != entry:
                    entries[cam] = entry
        else:
            attrs[key] = value
