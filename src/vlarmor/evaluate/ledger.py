"""The episode ledger: one SQLite row per finished episode, committed as it finishes.

A killed run loses only the episodes in flight; started again it skips every episode already
in the ledger, and the primary key keeps any episode from being counted twice.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

SCHEMA = """
CREATE TABLE IF NOT EXISTS episodes (
    seed INTEGER NOT NULL,
    task_id INTEGER NOT NULL,
    episode INTEGER NOT NULL,
    init_state_id INTEGER NOT NULL,
    success INTEGER NOT NULL,
    steps INTEGER NOT NULL,
    PRIMARY KEY (seed, task_id, episode)
)
"""


class Ledger:
    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.db = sqlite3.connect(self.path)
        self.db.execute("PRAGMA synchronous=FULL")
        self.db.execute(SCHEMA)
        self.db.commit()

    def done(self) -> set[tuple[int, int, int]]:
        return {tuple(r) for r in self.db.execute("SELECT seed, task_id, episode FROM episodes")}

    def record(self, rows: list[tuple[int, int, int, int, bool, int]]) -> None:
        """(seed, task_id, episode, init_state_id, success, steps) rows, in one transaction."""
        with self.db:
            self.db.executemany(
                "INSERT OR IGNORE INTO episodes VALUES (?, ?, ?, ?, ?, ?)",
                [(s, t, e, i, int(ok), n) for s, t, e, i, ok, n in rows],
            )

    def rows(self) -> list[tuple[int, int, int, int, int, int]]:
        return list(self.db.execute("SELECT * FROM episodes ORDER BY seed, task_id, episode"))

    def close(self) -> None:
        self.db.close()
