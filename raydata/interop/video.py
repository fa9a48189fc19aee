"""MP4 video in and out with PyAV, with LeRobot's encoder defaults.

LeRobot (``lerobot.configs.video.VideoEncoderConfig``) encodes RGB cameras with ``libsvtav1``,
``yuv420p``, GOP ``g=2``, ``crf=30``, SVT preset 12 and ``fast-decode=0``. Frame ``i`` of a file gets
``pts = i`` in a ``1/fps`` time base, so its timestamp is exactly ``i / fps`` up to the container's
rounding (MP4 stores 1/10240 s ticks at 20 fps: at most 5e-5 s, inside LeRobot's 1e-4 s tolerance).
"""

from __future__ import annotations

import os
from collections.abc import Generator
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from raydata.errors import one_line
from raydata.interop import InteropError
from raydata.optional import require_package

DEFAULT_VCODEC = "libsvtav1"
DEFAULT_CRF = 30
DEFAULT_GOP = 2
DEFAULT_PIX_FMT = "yuv420p"
SVTAV1_PRESET = 12
#: Tried in order when the default encoder is not in this PyAV build (PyAV wheels may lack SVT-AV1).
FALLBACK_VCODECS = ("libsvtav1", "libaom-av1", "h264")
VCODECS = ("libsvtav1", "libaom-av1", "h264", "hevc")


def av_module() -> Any:
    require_package("av", "lerobot", "LeRobot video encoding and decoding")  # one line naming the extra if absent
    import av

    return av


def has_encoder(name: str) -> bool:
    av = av_module()
    try:
        av.codec.Codec(name, "w")
    except (av.error.FFmpegError, ValueError):  # UnknownCodecError is a ValueError
        return False
    return True


def pick_encoder(requested: str | None) -> tuple[str, str | None]:
    """The encoder to use and a note when it is not the one asked for.

    With no explicit request the default falls back through :data:`FALLBACK_VCODECS`; an encoder
    the user named and this PyAV lacks is refused, since a silent substitute would surprise them.
    """
    if requested is not None:
        if not has_encoder(requested):
            raise InteropError(f"video encoder {requested!r} is not in this PyAV build; "
                               f"available here: {', '.join(c for c in VCODECS if has_encoder(c)) or 'none'}")
        return requested, None
    for name in FALLBACK_VCODECS:
        if has_encoder(name):
            note = (None if name == DEFAULT_VCODEC
                    else f"{DEFAULT_VCODEC} is not in this PyAV build; encoded with {name}")
            return name, note
    raise InteropError(f"none of the video encoders {', '.join(FALLBACK_VCODECS)} is in this PyAV build")


def codec_options(vcodec: str, crf: int, gop: int = DEFAULT_GOP) -> dict[str, str]:
    """LeRobot's ``VideoEncoderConfig.get_codec_options`` for the software encoders."""
    opts = {"g": str(gop), "crf": str(crf)}
    if vcodec == "libsvtav1":
        opts.update(preset=str(SVTAV1_PRESET), **{"svtav1-params": "fast-decode=0"})
    return opts


def even_size(height: int, width: int) -> tuple[int, int]:
    """The frame size yuv420p can hold: odd sizes grow by one row/column (4:2:0 halves both axes)."""
    return height + height % 2, width + width % 2


def pad_even(rgb: np.ndarray) -> np.ndarray:
    """Frames ``(T, H, W, 3)`` padded at the bottom/right by edge replication to even sizes.

    Padding there leaves every pixel's coordinates, hence K, unchanged; importing crops it off.
    """
    h, w = rgb.shape[1:3]
    ph, pw = even_size(h, w)
    if (ph, pw) == (h, w):
        return rgb
    return np.pad(rgb, ((0, 0), (0, ph - h), (0, pw - w), (0, 0)), mode="edge")


class VideoWriter:
    """Appends RGB frames to one MP4 file; frame ``i`` of the file is shown at ``i / fps``."""

    def __init__(self, path: Path, fps: int, height: int, width: int, vcodec: str, crf: int) -> None:
        av = av_module()
        # SVT-AV1 prints its banner and per-stream settings to stderr unless told otherwise.
        os.environ.setdefault("SVT_LOG", "1")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.frames = 0
        self._container = av.open(str(self.path), "w")
        try:
            self._stream = self._container.add_stream(vcodec, rate=fps, options=codec_options(vcodec, crf))
            self._stream.pix_fmt = DEFAULT_PIX_FMT
            self._stream.width, self._stream.height = width, height
            # Kept apart from the stream's: the muxer rewrites stream.time_base (to 1/10240 in MP4)
            # once it opens, while frame pts count frames.
            self._frame_time_base = Fraction(1, fps)
            self._stream.time_base = self._frame_time_base
        except (av.error.FFmpegError, ValueError, TypeError) as exc:
            self._container.close()
            raise InteropError(f"{self.path}: cannot set up encoder {vcodec} at {width}x{height}: {exc}") from None
        self._av = av

    def write(self, rgb: np.ndarray) -> None:
        for image in rgb:
            frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts = self.frames
            frame.time_base = self._frame_time_base
            try:
                packets = self._stream.encode(frame)
            except self._av.error.FFmpegError as exc:
                # The encoder opens at its first frame: that is where it refuses a rate or size.
                # Named from videos/ on: the rest is the export's temporary directory, removed on failure.
                parts = self.path.parts
                name = "/".join(parts[parts.index("videos"):]) if "videos" in parts else str(self.path)
                raise InteropError(f"{name}: encoder {self._stream.codec_context.name} refused "
                                   f"{self._stream.width}x{self._stream.height} video at "
                                   f"{self._frame_time_base.denominator} fps "
                                   f"({getattr(exc, 'strerror', None) or one_line(str(exc))}); "
                                   "try a lower --fps or another --vcodec") from None
            for packet in packets:
                self._container.mux(packet)
            self.frames += 1

    def close(self, flush: bool = True) -> None:
        """Finish the file; ``flush=False`` (after an error elsewhere) only releases it."""
        try:
            if flush:
                for packet in self._stream.encode():
                    self._container.mux(packet)
        finally:
            self._container.close()

    def size_bytes(self) -> int:
        return self.path.stat().st_size if self.path.exists() else 0


def video_info(path: Path) -> dict[str, Any]:
    """Stream facts as LeRobot's ``get_video_info`` records them, plus the decoded frame count."""
    av = av_module()
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise InteropError(f"{path}: holds no video stream")
            stream = container.streams.video[0]
            frames = sum(1 for _ in container.demux(stream) if _.size)
            return {
                "video.height": stream.height, "video.width": stream.width,
                "video.codec": getattr(stream.codec_context.codec, "canonical_name", None) or stream.codec_context.name,
                "video.pix_fmt": stream.pix_fmt, "video.fps": int(stream.base_rate) if stream.base_rate else None,
                "video.channels": 3, "frames": frames,
            }
    except (av.error.FFmpegError, ValueError, OSError) as exc:
        raise InteropError(f"{path}: not a readable video ({exc})") from None


def decode_range(path: Path, start_s: float, stop_s: float,
                 tolerance_s: float = 1e-4) -> Generator[tuple[float, np.ndarray], None, None]:
    """``(timestamp, rgb HxWx3 uint8)`` of the frames shown in ``[start_s, stop_s)`` of a file."""
    av = av_module()
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, ValueError, OSError) as exc:
        raise InteropError(f"{path}: not a readable video ({exc})") from None
    try:
        stream = container.streams.video[0]
        if start_s > 0:
            container.seek(int(max(start_s - 1.0, 0) / stream.time_base), stream=stream, backward=True, any_frame=False)
        for frame in container.decode(stream):
            ts = float(frame.pts * stream.time_base)
            if ts < start_s - tolerance_s:
                continue
            if ts >= stop_s - tolerance_s:
                break
            yield ts, frame.to_ndarray(format="rgb24")
    except (av.error.FFmpegError, ValueError, OSError) as exc:
        raise InteropError(f"{path}: cannot decode frames in [{start_s:.4f}, {stop_s:.4f}) s ({exc})") from None
    finally:
        container.close()
