"""The bus plumbing's exceptions."""

from __future__ import annotations

__all__ = ["BusError"]


class BusError(RuntimeError):
    """The bus cannot be used: no router at the endpoint, or a session that could not be opened.

    The message is one plain line a person can act on (the endpoint and Zenoh's reason)."""
