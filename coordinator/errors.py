"""The coordinator's exceptions."""

from __future__ import annotations

__all__ = ["LedgerError"]


class LedgerError(RuntimeError):
    """The SQLite ledger cannot be opened (bad path, not a database, no permission)."""
