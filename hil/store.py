"""Trial records in SQLite (stdlib sqlite3, WAL): trials, events, per-tick
metrics and calibration jobs, written as they happen.

Every write commits at once (WAL + ``synchronous=NORMAL``: a commit is one
append to the WAL file, no fsync), so a killed process (SIGKILL) keeps every
row committed before the kill; only a power loss could lose the last
transactions.  One connection shared by the server's threads, behind a lock.
"""
from __future__ import annotations

import errno
import json
import os
import sqlite3
import threading
import time
from pathlib import Path

TRIALS_SCHEMA = """
CREATE TABLE IF NOT EXISTS trials (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    mode TEXT NOT NULL,
    state TEXT NOT NULL,
    request TEXT NOT NULL,
    created_at REAL NOT NULL,
    started_at REAL,
    ended_at REAL,
    ended_by TEXT,
    summary TEXT,
    error TEXT,
    campaign_id INTEGER,
    campaign_run INTEGER
);
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    trial_id INTEGER NOT NULL,
    wall_time REAL NOT NULL,
    t REAL,
    text TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS events_trial ON events(trial_id);
CREATE TABLE IF NOT EXISTS metrics (
    trial_id INTEGER NOT NULL,
    tick INTEGER NOT NULL,
    t REAL NOT NULL,
    wall_time REAL NOT NULL,
    distance_to_goal_m REAL,
    object_x REAL, object_y REAL, object_yaw REAL,
    object_speed_mps REAL,
    robots_touching INTEGER,
    goal_x REAL, goal_y REAL,
    delivered INTEGER,
    robots TEXT,
    states TEXT,
    PRIMARY KEY (trial_id, tick)
);
CREATE TABLE IF NOT EXISTS jobs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    kind TEXT NOT NULL,
    state TEXT NOT NULL,
    params TEXT NOT NULL,
    progress REAL NOT NULL DEFAULT 0,
    message TEXT,
    result TEXT,
    created_at REAL NOT NULL,
    ended_at REAL
);
"""

ACTIVE_STATES = ("created", "starting", "running")
METRIC_COLS = ("tick", "t", "wall_time", "distance_to_goal_m", "object_x", "object_y", "object_yaw",
               "object_speed_mps", "robots_touching", "goal_x", "goal_y", "delivered", "robots", "states")


def _num(x):
    """JSON/SQLite-friendly float (NaN -> None)."""
    if x is None:
        return None
    x = float(x)
    return x if x == x and abs(x) != float("inf") else None


class StoreError(Exception):
    """The trial records cannot be written (or read); the message names the
    real cause ("disk full", "read-only", ...), never a follow-on error."""


def describe_storage_error(e: BaseException) -> str:
    """The cause of a storage error in words, then the system's message."""
    msg = str(e)
    low = msg.lower()
    code = getattr(e, "errno", None)
    if code in (errno.ENOSPC, errno.EDQUOT) or "disk is full" in low:
        cause = "disk full"
    elif code == errno.EFBIG or "file too large" in low:
        cause = "file size limit reached"
    elif code in (errno.EROFS, errno.EACCES, errno.EPERM) or "readonly" in low or "read-only" in low:
        cause = "read-only"
    else:
        return msg
    return f"{cause} ({msg})"


def public_storage_error(e: OSError) -> str:
    """:func:`describe_storage_error` without any file name (for answers to
    clients: no server path in an error)."""
    return describe_storage_error(OSError(e.errno, e.strerror)) if e.errno else "storage error"


PRIVATE_ENTRIES = ("trials.sqlite", "trials.sqlite-wal", "trials.sqlite-shm", "access.log", "lab_config.json",
                   "lab_config.json.bak",
                   ".lock", "trials", "uploads", "calibrations")


def private_data_folder(folder: str | Path) -> None:
    """Trial data for this user only: from now on this process creates files
    0600 and folders 0700 (umask 077), and the data folder and what it
    already holds at its top are made so (another user cannot reach a trial
    file through a 0700 folder whatever the file's own mode)."""
    os.umask(0o077)
    folder = Path(folder)
    for p in (folder, *(folder / n for n in PRIVATE_ENTRIES)):
        try:
            st = os.lstat(p)
            if st.st_uid == os.geteuid() and not os.path.islink(p):
                os.chmod(p, 0o700 if p.is_dir() else 0o600)
        except OSError:
            pass


def check_writable(folder: Path, probe_bytes: int = 64 << 10) -> None:
    """Raise :class:`StoreError` unless ``folder`` takes a small file (a full
    or read-only data folder is refused at start, not mid-trial)."""
    p = folder / f".write-probe-{os.getpid()}"
    try:
        with open(p, "wb") as f:
            f.write(b"\0" * probe_bytes)
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:
        raise StoreError(f"data folder {folder}: cannot write: {describe_storage_error(e)}") from None
    finally:
        try:
            p.unlink()
        except OSError:
            pass


class Store:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock = threading.Lock()
        self._db = None
        existed = self.path.exists()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            check_writable(self.path.parent)
            self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None)
            self._db.row_factory = sqlite3.Row
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.execute("PRAGMA busy_timeout=2000")
            self._db.executescript(TRIALS_SCHEMA)
            self._add_missing_columns()
        except (sqlite3.Error, OSError, StoreError) as e:
            if self._db is not None:
                self._db.close()
            if not existed:             # leave no empty trials.sqlite behind
                for suffix in ("", "-wal", "-shm"):
                    try:
                        Path(str(self.path) + suffix).unlink()
                    except OSError:
                        pass
            if isinstance(e, StoreError):
                raise
            raise StoreError(f"{self.path}: cannot open the trial store: {describe_storage_error(e)}") from None

    def _add_missing_columns(self) -> None:
        """A data folder from before a column was added gets it (NULL in its old rows)."""
        have = {r[1] for r in self._db.execute("PRAGMA table_info(trials)")}
        for col in ("campaign_id", "campaign_run"):
            if col not in have:
                self._db.execute(f"ALTER TABLE trials ADD COLUMN {col} INTEGER")

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def _error(self, e: sqlite3.Error) -> StoreError:
        return StoreError(f"trial store {self.path.name}: {describe_storage_error(e)}")

    def _rollback(self) -> None:
        # a failed COMMIT may have rolled back already: a second ROLLBACK would
        # raise "no transaction is active" and hide the real cause
        if self._db.in_transaction:
            try:
                self._db.execute("ROLLBACK")
            except sqlite3.Error:
                pass

    def _exec(self, sql, args=()):
        with self._lock:
            try:
                cur = self._db.execute(sql, args)
                return cur.lastrowid
            except sqlite3.Error as e:
                self._rollback()
                raise self._error(e) from None

    def _all(self, sql, args=()):
        with self._lock:
            try:
                return [dict(r) for r in self._db.execute(sql, args).fetchall()]
            except sqlite3.Error as e:
                raise self._error(e) from None

    # ---------------------------------------------------------------- trials
    def delete_trial(self, trial_id: int) -> None:
        """Remove a trial that never ran (a refused start) with its events."""
        with self._lock:
            try:
                self._db.execute("BEGIN")
                self._db.execute("DELETE FROM events WHERE trial_id=?", (trial_id,))
                self._db.execute("DELETE FROM metrics WHERE trial_id=?", (trial_id,))
                self._db.execute("DELETE FROM trials WHERE id=?", (trial_id,))
                self._db.execute("COMMIT")
            except sqlite3.Error as e:
                self._rollback()
                raise self._error(e) from None

    def create_trial(self, mode: str, request: dict, campaign_id: int | None = None,
                     campaign_run: int | None = None) -> int:
        """A new trial row; a campaign's run (:mod:`hil.campaign_trials`) gives its campaign and run index."""
        return int(self._exec("INSERT INTO trials(mode, state, request, created_at, campaign_id, campaign_run) "
                              "VALUES (?,?,?,?,?,?)",
                              (mode, "created", json.dumps(request), time.time(), campaign_id, campaign_run)))

    def set_state(self, trial_id: int, state: str, **fields) -> None:
        cols, args = ["state=?"], [state]
        for k in ("started_at", "ended_at", "ended_by", "error"):
            if k in fields:
                cols.append(f"{k}=?")
                args.append(fields[k])
        if "summary" in fields:
            cols.append("summary=?")
            args.append(json.dumps(fields["summary"], default=_num))
        args.append(trial_id)
        self._exec(f"UPDATE trials SET {', '.join(cols)} WHERE id=?", args)

    def trial(self, trial_id: int) -> dict | None:
        rows = self._all("SELECT * FROM trials WHERE id=?", (trial_id,))
        return self._decode_trial(rows[0]) if rows else None

    def trials(self, limit: int = 100) -> list[dict]:
        return [self._decode_trial(r) for r in
                self._all("SELECT * FROM trials ORDER BY id DESC LIMIT ?", (limit,))]

    @staticmethod
    def _decode_trial(r: dict) -> dict:
        r["request"] = json.loads(r["request"])
        r["summary"] = json.loads(r["summary"]) if r["summary"] else None
        return r

    def active_trials(self) -> list[dict]:
        q = ",".join("?" * len(ACTIVE_STATES))
        return [self._decode_trial(r) for r in
                self._all(f"SELECT * FROM trials WHERE state IN ({q})", ACTIVE_STATES)]

    # ---------------------------------------------------------------- events
    def event(self, trial_id: int, text: str, t: float | None = None) -> None:
        self._exec("INSERT INTO events(trial_id, wall_time, t, text) VALUES (?,?,?,?)",
                   (trial_id, time.time(), _num(t), text))

    def events(self, trial_id: int) -> list[dict]:
        return self._all("SELECT wall_time, t, text FROM events WHERE trial_id=? ORDER BY id", (trial_id,))

    # --------------------------------------------------------------- metrics
    @staticmethod
    def metric_row(trial_id: int, tick: int, status: dict, speed: float | None) -> tuple:
        ob = status.get("object") or [None, None, None]
        goal = status.get("goal") or [None, None]
        states = status.get("states") or []
        return (trial_id, tick, float(status["t"]), time.time(), _num(status.get("distance_to_goal_m")),
                _num(ob[0]), _num(ob[1]), _num(ob[2]), _num(speed),
                sum(1 for s in states if s == "touching"), _num(goal[0]), _num(goal[1]),
                int(bool(status.get("delivered"))), json.dumps(status.get("robots")), json.dumps(states))

    def add_metrics(self, rows: list[tuple]) -> None:
        """Insert tick rows in one transaction (committed on return)."""
        if not rows:
            return
        q = ",".join("?" * (len(METRIC_COLS) + 1))
        with self._lock:
            try:
                self._db.execute("BEGIN")
                self._db.executemany(f"INSERT OR REPLACE INTO metrics(trial_id, {', '.join(METRIC_COLS)}) "
                                     f"VALUES ({q})", rows)
                self._db.execute("COMMIT")
            except sqlite3.Error as e:
                self._rollback()
                raise self._error(e) from None
            except BaseException:
                self._rollback()
                raise

    def metrics(self, trial_id: int, after: int = -1, limit: int = 1000) -> list[dict]:
        rows = self._all(f"SELECT {', '.join(METRIC_COLS)} FROM metrics WHERE trial_id=? AND tick>? "
                         "ORDER BY tick LIMIT ?", (trial_id, after, limit))
        for r in rows:
            r["robots"] = json.loads(r["robots"]) if r["robots"] else None
            r["states"] = json.loads(r["states"]) if r["states"] else None
            r["delivered"] = bool(r["delivered"])
        return rows

    def tick_count(self, trial_id: int) -> int:
        return int(self._all("SELECT COUNT(*) AS n FROM metrics WHERE trial_id=?", (trial_id,))[0]["n"])

    # ------------------------------------------------------------------ jobs
    def create_job(self, kind: str, params: dict) -> int:
        return int(self._exec("INSERT INTO jobs(kind, state, params, created_at) VALUES (?,?,?,?)",
                              (kind, "running", json.dumps(params), time.time())))

    def update_job(self, job_id: int, **f) -> None:
        cols, args = [], []
        for k in ("state", "progress", "message", "ended_at"):
            if k in f:
                cols.append(f"{k}=?")
                args.append(f[k])
        if "result" in f:
            cols.append("result=?")
            args.append(json.dumps(f["result"], default=str))
        if cols:
            args.append(job_id)
            self._exec(f"UPDATE jobs SET {', '.join(cols)} WHERE id=?", args)

    def job(self, job_id: int) -> dict | None:
        rows = self._all("SELECT * FROM jobs WHERE id=?", (job_id,))
        return self._decode_job(rows[0]) if rows else None

    def jobs(self, limit: int = 100) -> list[dict]:
        return [self._decode_job(r) for r in self._all("SELECT * FROM jobs ORDER BY id DESC LIMIT ?", (limit,))]

    @staticmethod
    def _decode_job(r):
        r["params"] = json.loads(r["params"])
        r["result"] = json.loads(r["result"]) if r["result"] else None
        return r

    def active_jobs(self) -> list[dict]:
        """Jobs recorded as running (after a crash: left running), oldest first."""
        return self._all("SELECT id, kind FROM jobs WHERE state='running' ORDER BY id")

    def abort_left_running(self) -> list[dict]:
        """Mark trials and jobs left active by a crash as aborted; return the trials."""
        left = self.active_trials()
        now = time.time()
        for tr in left:
            self.set_state(tr["id"], "aborted", ended_at=now, ended_by="aborted (server restarted)")
            self.event(tr["id"], "server restarted: trial aborted")
        self._exec("UPDATE jobs SET state='aborted', ended_at=? WHERE state='running'", (now,))
        return left
