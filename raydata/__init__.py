"""raydata: robot demonstrations to geometry-annotated Zarr datasets, and the RayViT trainer."""

from __future__ import annotations

__version__ = "0.1.0"
