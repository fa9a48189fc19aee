"""Errors of the trainer (one module for the package, as ``raydata.errors`` is for the library)."""

from __future__ import annotations

from raydata.errors import RaydataError


class ConfigError(RaydataError, ValueError):
    """A training option is missing, unknown or inconsistent."""


class TrainingError(RaydataError):
    """Training cannot go on (a non-finite loss)."""


class LanguageError(RaydataError):
    """CLIP weights missing, unreadable, or no CLIP library installed."""


class CheckpointError(RaydataError):
    """A checkpoint file that is missing, unreadable, hostile or not a raydata checkpoint."""
