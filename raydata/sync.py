"""Putting streams that tick at their own rates onto one frame clock (format-agnostic).

All times are integer nanoseconds. A frame clock is either fixed-rate or a reference stream's own
timestamps; images are matched to the nearest sample within a tolerance; low-dimensional signals
(joint states, actions) are linearly interpolated. Every function returns a validity mask rather
than guessing: frames a stream cannot serve are dropped by the caller and counted.
"""

from __future__ import annotations

import numpy as np

from raydata.errors import ConversionError


def check_monotonic(times_ns: np.ndarray, what: str) -> None:
    """Raise ``ConversionError`` naming ``what`` and the first sample where time goes backwards."""
    t = np.asarray(times_ns, dtype=np.int64)
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        i = int(back[0]) + 1
        raise ConversionError(f"{what}: timestamps go backwards at message {i} "
                              f"({t[i]} ns after {t[i - 1]} ns)")


#: The fastest frame clock: cameras of teleoperation rigs run far below it; above it is a unit mistake.
MAX_FPS = 1000.0
#: The most frames one episode's clock may have (an hour at 1 kHz is 3.6 million).
MAX_CLOCK_TICKS = 10_000_000


def fps_problem(fps: object) -> str | None:
    """Why ``fps`` cannot be a frame rate (``None`` if it can): it must be finite, > 0 and <= :data:`MAX_FPS`."""
    if isinstance(fps, bool) or not isinstance(fps, (int, float, np.floating, np.integer)):
        return f"frame rate must be a number, got {fps!r}"
    if not (0 < fps <= MAX_FPS):  # NaN fails too
        return f"frame rate must be a number in (0, {MAX_FPS:g}] Hz, got {fps}"
    return None


def fixed_rate_clock(start_ns: int, end_ns: int, fps: float) -> np.ndarray:
    """Frame times ``start, start + 1/fps, ...`` up to and including ``end`` (ns).

    Raises ``ConversionError`` for a frame rate :func:`fps_problem` refuses, or a clock of more
    than :data:`MAX_CLOCK_TICKS` frames (timestamps spanning years are a time-source mistake).
    """
    problem = fps_problem(fps)
    if problem:
        raise ConversionError(problem)
    period = 1e9 / fps
    n = int(np.floor((end_ns - start_ns) / period + 1e-9)) + 1
    if n > MAX_CLOCK_TICKS:
        raise ConversionError(f"a {fps:g} Hz clock over {(end_ns - start_ns) / 1e9:.6g} s has {n} frames, more than "
                              f"{MAX_CLOCK_TICKS}; are the timestamps right (try time_source: log)?")
    return (start_ns + np.round(np.arange(max(n, 0)) * period)).astype(np.int64)


def nearest(sample_times_ns: np.ndarray, query_ns: np.ndarray, tolerance_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Index of the sample nearest each query (ties go to the earlier one) and whether it is within tolerance.

    ``sample_times_ns`` must be sorted ascending.
    """
    s = np.asarray(sample_times_ns, dtype=np.int64)
    q = np.asarray(query_ns, dtype=np.int64)
    if s.size == 0:
        return np.zeros(q.shape, dtype=np.int64), np.zeros(q.shape, dtype=bool)
    right = np.clip(np.searchsorted(s, q, side="left"), 0, s.size - 1)
    left = np.clip(right - 1, 0, s.size - 1)
    pick = np.where(np.abs(s[left] - q) <= np.abs(s[right] - q), left, right)
    return pick, np.abs(s[pick] - q) <= tolerance_ns


def interpolate(sample_times_ns: np.ndarray, values: np.ndarray, query_ns: np.ndarray,
                tolerance_ns: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Values ``(N, D)`` linearly interpolated at the queries, and a mask of queries inside the samples' span.

    Queries up to ``tolerance_ns`` outside the span take the end value. Duplicate sample times keep
    the last sample.
    """
    s = np.asarray(sample_times_ns, dtype=np.int64)
    v = np.asarray(values, dtype=np.float64).reshape(len(s), -1)
    q = np.asarray(query_ns, dtype=np.int64)
    if s.size == 0:
        return np.zeros(q.shape + (v.shape[1],)), np.zeros(q.shape, dtype=bool)
    keep = np.append(np.diff(s) > 0, True)
    s, v = s[keep], v[keep]
    # Relative times keep float64 exact to the ns over days of recording.
    x, xq = (s - s[0]).astype(np.float64), (q - s[0]).astype(np.float64)
    out = np.stack([np.interp(xq, x, v[:, d]) for d in range(v.shape[1])],
                   axis=-1) if v.shape[1] else np.zeros(q.shape + (0,))
    ok = (q >= s[0] - tolerance_ns) & (q <= s[-1] + tolerance_ns)
    return out, ok
