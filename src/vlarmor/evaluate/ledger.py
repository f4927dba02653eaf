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
    goals INTEGER,
    goals_reached INTEGER,
    PRIMARY KEY (seed, task_id, episode)
)
"""
# goals: the task's goals; goals_reached: those that held at some step of the episode. NULL
# where the benchmark does not report them (LIBERO) and in ledgers written before they were.
COLUMNS = "seed, task_id, episode, init_state_id, success, steps, goals, goals_reached"


class Ledger:
    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.db = sqlite3.connect(self.path)
        self.db.execute("PRAGMA synchronous=FULL")
        self.db.execute(SCHEMA)
        have = {r[1] for r in self.db.execute("PRAGMA table_info(episodes)")}
        for column in ("goals", "goals_reached"):  # a ledger from before these columns
            if column not in have:
                self.db.execute(f"ALTER TABLE episodes ADD COLUMN {column} INTEGER")
        self.db.commit()

    def done(self) -> set[tuple[int, int, int]]:
        return {tuple(r) for r in self.db.execute("SELECT seed, task_id, episode FROM episodes")}

    def record(self, rows: list[tuple]) -> None:
        """(seed, task_id, episode, init_state_id, success, steps, goals, goals_reached) rows,
        the last two None where unknown, in one transaction."""
        with self.db:
            self.db.executemany(
                f"INSERT OR IGNORE INTO episodes ({COLUMNS}) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                [(s, t, e, i, int(ok), n, g, r) for s, t, e, i, ok, n, g, r in rows],
            )

    def rows(self) -> list[tuple]:
        return list(self.db.execute(
            f"SELECT {COLUMNS} FROM episodes ORDER BY seed, task_id, episode"))

    def close(self) -> None:
        self.db.close()
