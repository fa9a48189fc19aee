"""Normalisation statistics as LeRobot computes them (``lerobot.datasets.compute_stats``).

Per episode and feature: ``min, max, mean, std, count`` and quantiles ``q01 q10 q50 q90 q99``
estimated from a 5000-bin histogram spanning ``[min - 1e-10, max + 1e-10]`` with linear
interpolation inside the bin. Images are sampled (``estimate_num_samples`` frames, evenly spaced),
strided down when larger than 300 px, reduced per channel and divided by 255, giving ``(3, 1, 1)``
arrays. The dataset's ``stats.json`` aggregates the episodes: count-weighted mean, pooled variance,
min of mins, max of maxes, and for quantiles the min (q <= 50) or max (q > 50) over episodes,
LeRobot's conservative envelope.
"""

from __future__ import annotations

from typing import Any

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{int(q * 100):02d}" for q in QUANTILES)
BINS = 5000


def num_samples(n: int, lo: int = 100, hi: int = 10_000, power: float = 0.75) -> int:
    lo = min(lo, n)
    return max(lo, min(int(n**power), hi))


def sample_indices(n: int) -> np.ndarray:
    return np.round(np.linspace(0, n - 1, num_samples(n))).astype(int)


def _quantile(hist: np.ndarray, edges: np.ndarray, target: float) -> float:
    cumsum = np.cumsum(hist)
    idx = int(np.searchsorted(cumsum, target))
    if idx == 0:
        return float(edges[0])
    if idx >= len(cumsum):
        return float(edges[-1])
    before = cumsum[idx - 1]
    inside = cumsum[idx] - before
    if inside == 0:
        return float(edges[idx])
    return float(edges[idx] + (target - before) / inside * (edges[idx + 1] - edges[idx]))


def vector_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of ``(N, D)`` rows (or ``(N,)``, treated as ``D = 1``), each array of shape ``(D,)``."""
    x = np.asarray(values)
    x = x.reshape(len(x), -1)
    x = x.astype(np.result_type(x.dtype, np.float32), copy=False)
    out: dict[str, np.ndarray] = {
        "min": x.min(0), "max": x.max(0), "mean": x.mean(0),
        "std": np.sqrt(np.maximum(0, (x**2).mean(0) - x.mean(0) ** 2)), "count": np.array([len(x)]),
    }
    if len(x) < 2:
        out["std"] = x.std(0)
        for key in QUANTILE_KEYS:
            out[key] = out["mean"].copy()
        return out
    per_dim = []
    for d in range(x.shape[1]):
        edges = np.linspace(out["min"][d] - 1e-10, out["max"][d] + 1e-10, BINS + 1)
        hist, _ = np.histogram(x[:, d], bins=edges)
        per_dim.append([_quantile(hist, edges, q * len(x)) for q in QUANTILES])
    # (Q, D); reshape keeps the Q rows when D = 0 (a recording without actions)
    qs = np.asarray(per_dim, dtype=x.dtype).reshape(x.shape[1], len(QUANTILES)).T
    for key, q in zip(QUANTILE_KEYS, qs, strict=True):
        out[key] = q
    return out


def image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of sampled ``(N, H, W, 3)`` uint8 frames per channel in [0, 1], arrays ``(3, 1, 1)``."""
    imgs = np.asarray(frames)
    h, w = imgs.shape[1:3]
    if max(h, w) >= 300:
        step = int(w / 150) if w > h else int(h / 150)
        imgs = imgs[:, ::step, ::step]
    stats = vector_stats(imgs.reshape(-1, imgs.shape[-1]))
    stats = {**stats, "count": np.array([len(frames)])}
    return {k: v if k == "count" else (v / 255.0).reshape(-1, 1, 1) for k, v in stats.items()}


def aggregate(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    means = np.stack([s["mean"] for s in per_episode])
    variances = np.stack([s["std"] ** 2 for s in per_episode])
    counts = np.stack([s["count"] for s in per_episode]).astype(np.float64)
    total = counts.sum(0)
    while counts.ndim < means.ndim:
        counts = counts[..., None]
    mean = (means * counts).sum(0) / total.reshape((-1,) + (1,) * (means.ndim - 2))
    var = ((variances + (means - mean) ** 2) * counts).sum(0) / total.reshape((-1,) + (1,) * (means.ndim - 2))
    out = {
        "min": np.min(np.stack([s["min"] for s in per_episode]), 0),
        "max": np.max(np.stack([s["max"] for s in per_episode]), 0),
        "mean": mean, "std": np.sqrt(var), "count": total.astype(np.int64),
    }
    for key in QUANTILE_KEYS:
        values = np.stack([s[key] for s in per_episode])
        out[key] = values.min(0) if int(key[1:]) <= 50 else values.max(0)
    return out


def jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {feat: {k: np.asarray(v).tolist() for k, v in s.items()} for feat, s in stats.items()}
