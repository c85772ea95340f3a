"""Campaign records in SQLite: tables ``campaigns``, ``campaign_runs`` and
``campaign_events``, in the server's database file (next to the tables of
:mod:`hil.store`, through a connection of their own) or, for ``hil experiment
--hardware``, in ``campaign.sqlite`` in the results folder.

A run is stored once: ``campaign_runs`` is keyed by (campaign, run index) and
written with ``INSERT OR IGNORE``, so a run recorded before a crash is never
recorded (or counted) twice.  Commits are immediate (WAL), as in
:mod:`hil.store`: what a killed process committed survives it.
"""
from __future__ import annotations

import json
import sqlite3
import threading
import time
from pathlib import Path

SCHEMA = """
CREATE TABLE IF NOT EXISTS campaigns (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    spec TEXT NOT NULL,
    state TEXT NOT NULL,
    reason TEXT,
    phase TEXT,
    waiting_for TEXT,
    current_run INTEGER,
    created_at REAL NOT NULL,
    updated_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS campaign_runs (
    campaign_id INTEGER NOT NULL,
    run INTEGER NOT NULL,
    row TEXT NOT NULL,
    recorded_at REAL NOT NULL,
    PRIMARY KEY (campaign_id, run)
);
CREATE TABLE IF NOT EXISTS campaign_events (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    campaign_id INTEGER NOT NULL,
    wall_time REAL NOT NULL,
    kind TEXT NOT NULL,
    text TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS campaign_events_id ON campaign_events(campaign_id);
"""

STATES = ("created", "running", "paused", "stopped", "finished")
ACTIVE = ("created", "running")


class CampaignStore:
    def __init__(self, path: Path | str):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None,
                                   timeout=10.0)
        self._lock = threading.Lock()
        with self._lock:
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.executescript(SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def _x(self, sql: str, args=()) -> sqlite3.Cursor:
        with self._lock:
            return self._db.execute(sql, args)

    # ------------------------------------------------------------ campaigns
    def create(self, spec: dict) -> int:
        now = time.time()
        cur = self._x("INSERT INTO campaigns (spec, state, created_at, updated_at) VALUES (?, 'created', ?, ?)",
                      (json.dumps(spec, sort_keys=True), now, now))
        return int(cur.lastrowid)

    def find(self, spec: dict) -> int | None:
        """The newest campaign with exactly this spec (the CLI resumes it)."""
        r = self._x("SELECT id FROM campaigns WHERE spec = ? ORDER BY id DESC LIMIT 1",
                    (json.dumps(spec, sort_keys=True),)).fetchone()
        return int(r[0]) if r else None

    def get(self, cid: int) -> dict | None:
        r = self._x("SELECT id, spec, state, reason, phase, waiting_for, current_run, created_at, updated_at "
                    "FROM campaigns WHERE id = ?", (int(cid),)).fetchone()
        if r is None:
            return None
        keys = ("id", "spec", "state", "reason", "phase", "waiting_for", "current_run", "created_at",
                "updated_at")
        out = dict(zip(keys, r))
        out["spec"] = json.loads(out["spec"])
        return out

    def list(self) -> list[dict]:
        return [self.get(r[0]) for r in self._x("SELECT id FROM campaigns ORDER BY id").fetchall()]

    def update(self, cid: int, **fields) -> None:
        allowed = {"state", "reason", "phase", "waiting_for", "current_run"}
        bad = set(fields) - allowed
        if bad:
            raise ValueError(f"unknown campaign fields {sorted(bad)}")
        if "state" in fields and fields["state"] not in STATES:
            raise ValueError(f"unknown campaign state {fields['state']!r}")
        sets = ", ".join(f"{k} = ?" for k in fields)
        self._x(f"UPDATE campaigns SET {sets}, updated_at = ? WHERE id = ?",
                (*fields.values(), time.time(), int(cid)))

    def interrupted(self) -> list[int]:
        """Campaigns left running or created by a process that is gone (after a restart)."""
        return [int(r[0]) for r in self._x("SELECT id FROM campaigns WHERE state IN ('created', 'running') "
                                           "ORDER BY id").fetchall()]

    # ----------------------------------------------------------------- runs
    def put_run(self, cid: int, run: int, row: dict) -> bool:
        """Record run ``run`` once; False when it was already recorded."""
        cur = self._x("INSERT OR IGNORE INTO campaign_runs (campaign_id, run, row, recorded_at) VALUES (?, ?, ?, ?)",
                      (int(cid), int(run), json.dumps(row, sort_keys=True, allow_nan=False), time.time()))
        return cur.rowcount == 1

    def runs(self, cid: int) -> list[dict]:
        return [json.loads(r[0]) for r in
                self._x("SELECT row FROM campaign_runs WHERE campaign_id = ? ORDER BY run", (int(cid),)).fetchall()]

    def done(self, cid: int) -> set[int]:
        return {int(r[0]) for r in
                self._x("SELECT run FROM campaign_runs WHERE campaign_id = ?", (int(cid),)).fetchall()}

    # --------------------------------------------------------------- events
    def event(self, cid: int, kind: str, text: str) -> None:
        self._x("INSERT INTO campaign_events (campaign_id, wall_time, kind, text) VALUES (?, ?, ?, ?)",
                (int(cid), time.time(), str(kind), str(text)))

    def events(self, cid: int, limit: int = 200) -> list[dict]:
        rows = self._x("SELECT wall_time, kind, text FROM campaign_events WHERE campaign_id = ? "
                       "ORDER BY id DESC LIMIT ?", (int(cid), int(limit))).fetchall()
        return [{"wall_time": w, "kind": k, "text": t} for w, k, t in reversed(rows)]
