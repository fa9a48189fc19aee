"""Normalisation statistics (mean, std, min, max) merged episode by episode (Chan et al.)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class RunningStats:
    count: int
    mean: np.ndarray
    m2: np.ndarray
    minimum: np.ndarray
    maximum: np.ndarray

    @classmethod
    def of(cls, values: np.ndarray) -> RunningStats:
        x = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
        mean = x.mean(axis=0)
        return cls(len(x), mean, ((x - mean) ** 2).sum(axis=0), x.min(axis=0), x.max(axis=0))

    def merge(self, other: RunningStats) -> RunningStats:
        n = self.count + other.count
        delta = other.mean - self.mean
        mean = self.mean + delta * (other.count / n)
        m2 = self.m2 + other.m2 + delta**2 * (self.count * other.count / n)
        return RunningStats(
            n, mean, m2, np.minimum(self.minimum, other.minimum), np.maximum(self.maximum, other.maximum)
        )

    @property
    def std(self) -> np.ndarray:
        return np.asarray(np.sqrt(self.m2 / max(self.count, 1)))

    def to_dict(self) -> dict[str, Any]:
        return {
            "count": self.count,
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "min": self.minimum.tolist(),
            "max": self.maximum.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunningStats:
        mean = np.asarray(data["mean"], dtype=np.float64)
        std = np.asarray(data["std"], dtype=np.float64)
        return cls(int(data["count"]), mean, std**2 * int(data["count"]),
                   np.asarray(data["min"], dtype=np.float64), np.asarray(data["max"], dtype=np.float64))


def merge_optional(a: RunningStats | None, b: RunningStats) -> RunningStats:
    return b if a is None else a.merge(b)
