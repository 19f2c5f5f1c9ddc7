"""The agent's durable journal: what this robot did (started, picked, delivered at an actual time, failed,
released), one JSON line per entry, fsync'd before the agent reports it.

The agent owns what it did (docs/design.md §4): the coordinator may be down when a report is sent (a
put with no subscriber is dropped silently) and the agent itself may restart. The journal survives both;
the agent replays it (as `AgentReport(..., replay=True)`) when a coordinator (re)appears or after its own
reconnect, and the coordinator reconciles its ledger with it before it plans that robot.

Pure Python (no Zenoh): a file of lines {"kind", "task", "t", "detail", "plan_id"}. A torn last line (a
crash mid-write) is skipped on load. The file is kept short: on open, only the entries of the last
`keep` tasks are kept (rewritten atomically), so a replay stays a handful of messages.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

__all__ = ["JOURNALED", "Entry", "Journal", "default_journal_path"]

# The report kinds that change a task's record: the ones the coordinator must not miss.
JOURNALED = frozenset({"started", "picked", "delivered", "failed", "released"})


@dataclass(slots=True)
class Entry:
    kind: str
    task: str
    t: float  # world time it happened (for a delivery, the actual delivery time)
    detail: str = ""
    plan_id: int = 0
    due: float | None = None  # the task's delivery time (a later task reusing the id is another task)


def default_journal_path(ns: str, robot: str) -> Path:
    """Where an agent keeps its journal unless told otherwise: runs/agents/<ns>/<robot>.journal.jsonl."""
    return Path("runs") / "agents" / ns / f"{robot}.journal.jsonl"


class Journal:
    """Append-only entries in `path` (None: kept in memory only, e.g. tests without a disk)."""

    def __init__(self, path: str | Path | None, keep: int = 64) -> None:
        self.path = Path(path) if path is not None else None
        self.keep = keep
        self.entries: list[Entry] = []
        self._fp = None
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.entries, clean = self._load(self.path)
        self._compact(force=not clean)
        self._fp = open(self.path, "a", encoding="utf-8")

    @staticmethod
    def _load(path: Path) -> tuple[list[Entry], bool]:
        """The entries, and whether the file was clean (no torn or foreign line, ends with a newline)."""
        out: list[Entry] = []
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return out, True
        lines = text.splitlines()
        for line in lines:
            try:
                d = json.loads(line)
                due = d.get("due")
                out.append(Entry(str(d["kind"]), str(d["task"]), float(d["t"]), str(d.get("detail", "")),
                                 int(d.get("plan_id", 0)), None if due is None else float(due)))
            except (ValueError, KeyError, TypeError):
                continue  # a torn or foreign line: skipped (and the file rewritten without it)
        return out, len(out) == len(lines) and (not text or text.endswith("\n"))

    def _compact(self, force: bool = False) -> None:
        """Keep the entries of the last `keep` tasks (by their last entry), rewritten atomically."""
        last: dict[str, int] = {}
        for i, e in enumerate(self.entries):
            last[e.task] = i
        recent = set(sorted(last, key=last.__getitem__)[-self.keep:])
        kept = [e for e in self.entries if e.task in recent]
        if self.path is None or (kept == self.entries and self.path.exists() and not force):
            self.entries = kept
            return
        self.entries = kept
        tmp = self.path.with_suffix(self.path.suffix + ".tmp")
        with open(tmp, "w", encoding="utf-8") as fp:
            for e in kept:
                fp.write(json.dumps(asdict(e)) + "\n")
            fp.flush()
            os.fsync(fp.fileno())
        os.replace(tmp, self.path)

    def append(self, kind: str, task: str, t: float, detail: str = "", plan_id: int = 0,
               due: float | None = None) -> Entry:
        """Record one entry, on disk (fsync'd) before this returns."""
        e = Entry(kind, task, float(t), detail, int(plan_id), None if due is None else float(due))
        self.entries.append(e)
        if self._fp is not None:
            self._fp.write(json.dumps(asdict(e)) + "\n")
            self._fp.flush()
            os.fsync(self._fp.fileno())
        if len(self.entries) > 8 * self.keep:
            self._reopen_compacted()
        return e

    def _reopen_compacted(self) -> None:
        if self._fp is not None:
            self._fp.close()
        self._compact()
        if self.path is not None:
            self._fp = open(self.path, "a", encoding="utf-8")

    def replay(self) -> list[Entry]:
        """The entries to re-send, oldest first."""
        return list(self.entries)

    def close(self) -> None:
        if self._fp is not None:
            self._fp.close()
            self._fp = None
