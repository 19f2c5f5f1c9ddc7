"""The coordinator's exceptions, one module for the package."""

from __future__ import annotations

__all__ = ["LedgerError", "SolveError"]


class SolveError(ValueError):
    """Bad solver input (unknown method, inconsistent problem)."""


class LedgerError(RuntimeError):
    """The SQLite ledger cannot be opened (bad path, not a database, no permission)."""
