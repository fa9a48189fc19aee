"""Errors of the simulator tools (unknown task or camera, a model that cannot be built)."""

from __future__ import annotations

from raydata.errors import RaydataError


class SimError(RaydataError):
    """A simulation request that cannot be served; the message names the task, camera or model."""
