"""The world's exceptions."""

from __future__ import annotations

__all__ = ["WorldError"]


class WorldError(ValueError):
    """A request the world refuses (unknown robot, duplicate id, spawn inside an obstacle, ...)."""
