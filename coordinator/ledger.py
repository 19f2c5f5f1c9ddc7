"""The coordinator's SQLite ledger: every accepted (or rejected) task and each of its state changes.

Tables: `tasks` (the current record of each task), `history` (one row per state change, append-only),
`meta` (key/value: the last plan id, so plan ids keep growing across restarts; the decommissioned robots),
`controls` (one row per operator control request: cancel, decommission, ..., done or refused). On restart
`load_tasks()` gives every task back, so nothing accepted is lost. Writes are committed at once
(autocommit): a crash loses at most the change being written. `":memory:"` is allowed (tests).
"""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path

from coordinator.errors import LedgerError
from coordinator.records import TaskRec, TaskState
from shared.model import Task

__all__ = ["DEFAULT_PATH", "Ledger", "LedgerError"]

DEFAULT_PATH = Path("runs") / "coordinator-ledger.sqlite"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS tasks (
    id TEXT PRIMARY KEY,
    task TEXT NOT NULL,
    state TEXT NOT NULL,
    robot TEXT,
    planned TEXT NOT NULL DEFAULT '{}',
    actual REAL,
    reason TEXT NOT NULL DEFAULT '',
    code TEXT NOT NULL DEFAULT '',
    accepted_at REAL NOT NULL DEFAULT 0,
    plan_id INTEGER NOT NULL DEFAULT 0,
    updated REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS history (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL,
    state TEXT NOT NULL,
    robot TEXT,
    reason TEXT NOT NULL DEFAULT '',
    wall REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS controls (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    action TEXT NOT NULL,
    target TEXT NOT NULL,
    ok INTEGER NOT NULL,
    code TEXT NOT NULL DEFAULT '',
    reason TEXT NOT NULL DEFAULT '',
    t REAL NOT NULL,
    wall REAL NOT NULL
);
"""


class Ledger:
    def __init__(self, path: str | Path = DEFAULT_PATH) -> None:
        self.path = str(path)
        if self.path != ":memory:":
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        try:
            self.db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            self.db.executescript(_SCHEMA)
        except sqlite3.Error as e:
            raise LedgerError(f"cannot open the ledger {self.path}: {e}") from None

    def save(self, recs: list[TaskRec]) -> None:
        """Upsert the current records; a history row for each whose state (or robot) changed."""
        now = time.time()
        cur = self.db.cursor()
        cur.execute("BEGIN")
        try:
            for rec in recs:
                row = cur.execute("SELECT state, robot FROM tasks WHERE id = ?", (rec.task.id,)).fetchone()
                cur.execute(
                    "INSERT INTO tasks (id, task, state, robot, planned, actual, reason, code, accepted_at, "
                    "plan_id, updated) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT(id) DO UPDATE SET "
                    "task=excluded.task, state=excluded.state, robot=excluded.robot, planned=excluded.planned, "
                    "actual=excluded.actual, reason=excluded.reason, code=excluded.code, "
                    "accepted_at=excluded.accepted_at, plan_id=excluded.plan_id, updated=excluded.updated",
                    (rec.task.id, json.dumps(rec.task.to_dict()), rec.state.value, rec.robot,
                     json.dumps(rec.planned), rec.actual, rec.reason, rec.code, rec.accepted_at, rec.plan_id, now))
                if row is None or row[0] != rec.state.value or row[1] != rec.robot:
                    cur.execute("INSERT INTO history (id, state, robot, reason, wall) VALUES (?, ?, ?, ?, ?)",
                                (rec.task.id, rec.state.value, rec.robot, rec.reason, now))
            cur.execute("COMMIT")
        except Exception:
            cur.execute("ROLLBACK")
            raise

    def load_tasks(self) -> list[TaskRec]:
        out = []
        for (task, state, robot, planned, actual, reason, code, accepted_at, plan_id) in self.db.execute(
                "SELECT task, state, robot, planned, actual, reason, code, accepted_at, plan_id FROM tasks "
                "ORDER BY accepted_at, id"):
            out.append(TaskRec(Task.from_dict(json.loads(task)), TaskState(state), robot, json.loads(planned),
                               actual, reason, code, accepted_at, plan_id))
        return out

    def history(self, task_id: str) -> list[tuple[str, str | None, str]]:
        return [tuple(r) for r in self.db.execute(
            "SELECT state, robot, reason FROM history WHERE id = ? ORDER BY seq", (task_id,))]

    def get_meta(self, key: str, default: str | None = None) -> str | None:
        row = self.db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return default if row is None else row[0]

    def set_meta(self, key: str, value: object) -> None:
        self.db.execute("INSERT INTO meta (key, value) VALUES (?, ?) ON CONFLICT(key) DO UPDATE SET "
                        "value=excluded.value", (key, str(value)))

    def record_control(self, action: str, target: str, ok: bool, code: str, reason: str, t: float) -> None:
        """Append one operator control request and its outcome (fleet time `t`)."""
        self.db.execute("INSERT INTO controls (action, target, ok, code, reason, t, wall) VALUES (?, ?, ?, ?, ?, ?, ?)",
                        (action, target, int(ok), code, reason, t, time.time()))

    def controls(self) -> list[tuple[str, str, bool, str, str]]:
        """Every recorded control request as (action, target, ok, code, reason), oldest first."""
        return [(a, tg, bool(ok), c, r) for a, tg, ok, c, r in self.db.execute(
            "SELECT action, target, ok, code, reason FROM controls ORDER BY seq")]

    def close(self) -> None:
        self.db.close()
