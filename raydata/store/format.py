"""Store format v1: array paths, chunking, codecs and the conventions recorded in the attrs.

The layout is documented for readers without raydata in docs/format.md; keep both in step.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
from zarr.abc.codec import BytesBytesCodec
from zarr.codecs import BloscCname, BloscCodec, Crc32cCodec, ZstdCodec

from raydata.store.codecs import DEFAULT_AVIF_QUALITY, DEFAULT_JPEG_QUALITY
from raydata.store.output import DEFAULT_FRAMES_PER_SHARD, StoreOutput

FORMAT_NAME = "raydata"
FORMAT_VERSION = 1
ATTRS_KEY = "raydata"

TIMESTAMP = "data/timestamp"
ACTION = "data/action"
STATE_GROUP = "data/state"
CAMERAS_GROUP = "data/cameras"
EPISODE_ENDS = "meta/episode_ends"
EPISODE_TASK = "meta/episode_task"
EPISODE_SOURCE = "meta/episode_source"
TASK_EMBEDDING = "meta/task_embedding"

CAMERA_ARRAYS = ("rgb", "intrinsics", "cam_from_world", "rays")

CONVENTIONS = {
    "camera_axes": "opencv: x right, y down, z forward",
    "extrinsics": "cam_from_world: 4x4, maps world points (metres) to camera coordinates",
    "transform_names": "a_from_b maps points in frame b to frame a",
    "pixel_centres": "pixel (u, v) = column u, row v, centred at continuous (u, v)",
    "intrinsics": "K of the stored image (after any crop/resize)",
    "rays": "Plücker [d, m], d = normalize(R^T K^-1 [u, v, 1]) after undistortion, m = o x d, "
    "o = -R^T t; mean over p x p patches, not renormalised",
    "units": "metres, seconds; timestamps in integer nanoseconds",
    "rgb": "uint8, row 0 is the top of the image",
}


#: Step compact rays are rounded to (a power of two, so the rounded values are exact float32): an
#: error of at most half of it, 3.05e-5, against :func:`raydata.geometry.patch_rays`. Recorded in each
#: rays array's own attributes (``attributes["raydata"]["quantum"]``); absent there: exact rays.
RAY_QUANTUM = 2.0**-14
RAY_ATTRS_KEY = "raydata"
#: Largest ray component a compact rays array holds: its frames are stored as int32 multiples of
#: RAY_QUANTUM (2^31 q = 131,072; float32 itself keeps q's precision only below 2^17).
RAY_LIMIT = 2.0**31 * RAY_QUANTUM

# Compact rays use numcodecs' Delta and FixedScaleOffset inside the zarr v3 pipeline on purpose (a
# moving camera's rays then cost about half); zarr warns on every such array that other zarr
# implementations may lack them. docs/format.md says which readers can read them.
warnings.filterwarnings("ignore", message="Numcodecs codecs are not in the Zarr version 3 specification")


def ray_range_problem(rays: np.ndarray) -> str | None:
    """Why ``rays`` do not fit a compact rays array (a component beyond :data:`RAY_LIMIT`), or None."""
    top = float(np.max(np.abs(rays))) if np.size(rays) else 0.0
    if top < RAY_LIMIT:
        return None
    return (f"ray components up to {top:.3g} exceed the stored range ±{RAY_LIMIT:.0f} (the camera is "
            f"{top:.3g} m from the world origin); choose a world frame near the scene")


def quantize_rays(rays: np.ndarray, quantum: float | None) -> np.ndarray:
    """``rays`` rounded to multiples of ``quantum`` (float32), or unchanged for ``None``/0 (exact rays)."""
    if not quantum:
        return rays
    return (np.round(np.asarray(rays, dtype=np.float64) / quantum) * quantum).astype(np.float32)


def ray_quantum(array: Any) -> float | None:
    """The rounding step recorded in a rays array's attributes, or None (exact float32 rays)."""
    try:
        q = dict(array.attrs).get(RAY_ATTRS_KEY, {}).get("quantum")
    except (AttributeError, TypeError):  # not a zarr array, or attributes that are not a mapping
        return None
    return float(q) if isinstance(q, (int, float)) and not isinstance(q, bool) and q > 0 else None


def camera_array(camera: str, name: str) -> str:
    return f"{CAMERAS_GROUP}/{camera}/{name}"


def state_array(key: str) -> str:
    return f"{STATE_GROUP}/{key}"


#: Camera names and state keys become array paths (``data/cameras/<cam>/``, ``data/state/<key>``), so
#: they are one path component that zarr and every filesystem accept: a letter or digit, then
#: letters, digits, ``_``, ``-`` or ``.``, at most 128 characters (no ``/``, ``.``, ``..`` or ``""``).
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")


def name_problem(name: object) -> str | None:
    """Why ``name`` cannot be a camera name or state key, or ``None`` when it can.

    >>> name_problem("agentview"), name_problem("robot0_eef.pos")
    (None, None)
    >>> name_problem("../x")
    "'../x' is not a valid name (a letter or digit, then letters, digits, '_', '-', '.'; at most 128)"
    """
    if isinstance(name, str) and NAME_PATTERN.fullmatch(name):
        return None
    return f"{name!r} is not a valid name (a letter or digit, then letters, digits, '_', '-', '.'; at most 128)"


def uncalibrated_reason(has_intrinsics: bool, has_extrinsics: bool) -> str | None:
    """``None`` for a calibrated camera (K and a pose: it has rays), else what it lacks, e.g.
    ``"uncalibrated (no pose)"``. The one decision behind every "calibrated" a command prints.

    >>> uncalibrated_reason(True, True), uncalibrated_reason(True, False), uncalibrated_reason(False, False)
    (None, 'uncalibrated (no pose)', 'uncalibrated (no K, no pose)')
    """
    missing = [what for what, have in (("no K", has_intrinsics), ("no pose", has_extrinsics)) if not have]
    return f"uncalibrated ({', '.join(missing)})" if missing else None


@dataclass(frozen=True)
class StoreLayout:
    """Chunking and compression. Chosen so that one training sample reads one chunk per camera array.

    Images and rays are chunked one frame at a time (a random frame decodes one chunk) and grouped
    into shards of ``frames_per_shard`` so a large store is not millions of files. Low-dimensional
    arrays are small enough to live in one large chunk each; readers keep them in memory.
    """

    frames_per_shard: int = DEFAULT_FRAMES_PER_SHARD
    lowdim_chunk_frames: int = 65536
    meta_chunk: int = 4096
    #: Codec of camera ``rgb`` arrays (raydata.store.codec_registry): ``raw`` keeps exact
    #: pixels (Blosc); writers of camera recordings pass a :class:`StoreOutput`'s (``jpeg``). Rays never change codec.
    rgb_codec: str = "raw"
    jpeg_quality: int = DEFAULT_JPEG_QUALITY
    #: Quality of ``avif`` camera arrays (libavif's 0..100; its scale is not JPEG's).
    avif_quality: int = DEFAULT_AVIF_QUALITY
    #: Per-camera overrides of ``rgb_codec``: ``(("wrist", "png"), ...)``.
    camera_codecs: tuple[tuple[str, str], ...] = ()
    blosc_cname: str = "lz4"
    blosc_clevel: int = 5
    #: Rays in inner chunks of a whole shard, rounded to multiples of :data:`RAY_QUANTUM`, Blosc zstd
    #: with byte shuffle: a static camera's repeated maps then cost next to nothing and a moving one's
    #: ~4x less (docs/format.md). False: the layout of stores written before (one frame per inner
    #: chunk, exact float32, Blosc lz4 without shuffle), which readers still read.
    compact_rays: bool = True
    #: A crc32c after every chunk's codecs, so `raydata validate` tells a flipped bit from data.
    checksum: bool = True

    @classmethod
    def from_output(cls, output: StoreOutput) -> StoreLayout:
        """The layout of a store written to ``output``'s spec: its image codecs and shard length, the rest default."""
        return cls(frames_per_shard=output.frames_per_shard, rgb_codec=output.image_codec,
                   jpeg_quality=output.jpeg_quality, avif_quality=output.avif_quality,
                   camera_codecs=output.camera_codecs)

    def with_checksum(self, *codecs: BytesBytesCodec) -> tuple[BytesBytesCodec, ...]:
        """The ``compressors`` of every array the writer creates: ``codecs``, then a crc32c of their output.

        Whatever serializer an array uses (raw bytes, an image codec), its bytes-to-bytes codecs end
        here, so each chunk carries a checksum; in sharded arrays these are the inner chunks' codecs
        (zarr gives the shard index its own crc32c).
        """
        return (*codecs, Crc32cCodec()) if self.checksum else tuple(codecs)

    def meta_compressors(self) -> tuple[BytesBytesCodec, ...]:
        return self.with_checksum(ZstdCodec(level=0))

    def image_compressor(self) -> BloscCodec:
        return BloscCodec(cname=BloscCname(self.blosc_cname), clevel=self.blosc_clevel, shuffle="noshuffle")

    def codec_of(self, camera: str) -> str:
        return dict(self.camera_codecs).get(camera, self.rgb_codec)

    def frame_codecs(self, path: str) -> dict[str, Any]:
        """``serializer`` and ``compressors`` of the inner (one-frame) chunks of per-frame array ``path``.

        The one place the pipeline of ``rgb`` and ``rays`` arrays is built: a camera's ``rgb`` gets its
        image codec, everything else (rays) exact Blosc bytes; both end with :meth:`with_checksum`.
        """
        from raydata.store.codecs import image_serializer

        parts = path.split("/")
        serializer = None
        if path.startswith(CAMERAS_GROUP + "/") and parts[-1] == "rgb":
            serializer = image_serializer(self.codec_of(parts[-2]), self.jpeg_quality, self.avif_quality)
        if serializer is None:
            return {"serializer": "auto", "compressors": self.with_checksum(self.image_compressor())}
        return {"serializer": serializer, "compressors": self.with_checksum()}

    def ray_frames_per_chunk(self) -> int:
        return self.frames_per_shard if self.compact_rays else 1

    def ray_codecs(self, frame_shape: tuple[int, ...]) -> dict[str, Any]:
        """``filters``, ``serializer`` and ``compressors`` of the inner chunks of ``rays`` arrays of
        frames of ``frame_shape`` (``(rows, cols, 6)``).

        Compact rays (docs/format.md): frames made the fastest axis, stored as int32 multiples of
        :data:`RAY_QUANTUM` (exact: the writer has rounded them to it), differenced frame to frame
        within the 64-frame chunk, byte-shuffled and zstd'd. A static camera's chunk is then one map
        and zeros; a moving camera's, small steps.
        """
        if not self.compact_rays:
            return {"serializer": "auto", "compressors": self.with_checksum(self.image_compressor())}
        compressors = self.with_checksum(BloscCodec(cname="zstd", clevel=9, shuffle="shuffle"))
        if frame_shape[0] * frame_shape[1] == 1:
            # One patch per frame: the transposed (1, 1, 6, 64) chunk is a Fortran-contiguous view, which
            # numcodecs flattens in memory order (order="A") and zarr reshapes as C: scrambled rays. Such
            # tiny maps cost little anyway, so they keep the unfiltered compact layout.
            return {"serializer": "auto", "compressors": compressors}
        from zarr.codecs import TransposeCodec
        from zarr.codecs.numcodecs import Delta, FixedScaleOffset

        # (frames, rows, cols, 6): frames last, so the delta runs along time
        filters = [TransposeCodec(order=(1, 2, 3, 0)),
                   FixedScaleOffset(offset=0, scale=1 / RAY_QUANTUM, dtype="<f4", astype="<i4"),
                   Delta(dtype="<i4")]
        return {"filters": filters, "serializer": "auto", "compressors": compressors}

    def float_compressor(self) -> BloscCodec:
        return BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")
