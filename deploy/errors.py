"""The launcher's and the command-line clients' exceptions."""

from __future__ import annotations

__all__ = ["ConfigError", "NoAnswer"]


class ConfigError(Exception):
    """A fleet config or scenario file with errors; `errors` lists each one, naming its field."""

    def __init__(self, errors: list[str]) -> None:
        super().__init__("; ".join(errors))
        self.errors = errors


class NoAnswer(RuntimeError):
    """No coordinator (or no router) answered a client in time; the message says where it asked."""
