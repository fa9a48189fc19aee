"""Store format v1: array paths, chunking, codecs and the conventions recorded in the attrs.

The layout is documented for readers without raydata in docs/format.md; keep both in step.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import numpy as np
from zarr.abc.codec import BytesBytesCodec
from zarr.codecs import BloscCname, BloscCodec, Crc32cCodec, ZstdCodec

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


def camera_uncalibrated(camera: dict[str, Any]) -> str | None:
    """:func:`uncalibrated_reason` of a camera's entry of the store attrs (``has_intrinsics``,
    ``has_extrinsics``; a store without those flags falls back to its ``calibrated`` flag).

    >>> camera_uncalibrated({"calibrated": True}), camera_uncalibrated({"has_intrinsics": True})
    (None, 'uncalibrated (no pose)')
    """
    flag = bool(camera.get("calibrated"))
    has_k, has_pose = camera.get("has_intrinsics"), camera.get("has_extrinsics")
    return uncalibrated_reason(flag if has_k is None else bool(has_k), flag if has_pose is None else bool(has_pose))


def calibration_label(camera: dict[str, Any]) -> str:
    """A stored camera's calibration in a few words: ``uncalibrated (no pose)``, else its method and
    residual from the provenance (``apriltag 0.31px``), else ``calibrated``.

    ``camera`` is the camera's entry of the store attrs (``has_intrinsics``, ``has_extrinsics``,
    ``calibration``); a store without the ``has_*`` flags falls back to its ``calibrated`` flag.

    >>> calibration_label({"has_intrinsics": True, "has_extrinsics": False, "calibration": {"intrinsics": "x"}})
    'uncalibrated (no pose)'
    >>> calibration_label({"has_intrinsics": True, "has_extrinsics": True,
    ...                    "calibration": {"method": "apriltag", "reprojection_rms_px": 0.314}})
    'apriltag 0.31px'
    """
    reason = camera_uncalibrated(camera)
    if reason:
        return reason
    calib = camera.get("calibration")
    calib = calib if isinstance(calib, dict) else {}
    rms = calib.get("reprojection_rms_px")
    rms_text = f" {rms:.2g}px" if isinstance(rms, (int, float)) and not isinstance(rms, bool) else ""
    return str(calib.get("method", "calibrated")) + rms_text


@dataclass(frozen=True)
class StoreLayout:
    """Chunking and compression. Chosen so that one training sample reads one chunk per camera array.

    Images and rays are chunked one frame at a time (a random frame decodes one chunk) and grouped
    into shards of ``frames_per_shard`` so a large store is not millions of files. Low-dimensional
    arrays are small enough to live in one large chunk each; readers keep them in memory.
    """

    frames_per_shard: int = 64
    lowdim_chunk_frames: int = 65536
    meta_chunk: int = 4096
    #: Codec of camera ``rgb`` arrays (raydata.store.codecs.IMAGE_CODECS): ``raw`` keeps exact
    #: pixels (Blosc); converters of camera recordings pass ``jpeg``. Rays never change codec.
    rgb_codec: str = "raw"
    jpeg_quality: int = 90
    #: Quality of ``avif`` camera arrays (libavif's 0..100; its scale is not JPEG's).
    avif_quality: int = 60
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

    def ray_codecs(self) -> dict[str, Any]:
        """``serializer`` and ``compressors`` of the inner chunks of ``rays`` arrays."""
        if not self.compact_rays:
            return {"serializer": "auto", "compressors": self.with_checksum(self.image_compressor())}
        return {"serializer": "auto",
                "compressors": self.with_checksum(BloscCodec(cname="zstd", clevel=9, shuffle="shuffle"))}

    def float_compressor(self) -> BloscCodec:
        return BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")
