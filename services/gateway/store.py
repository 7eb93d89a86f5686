"""Task records, their events and decision frames, and the e-stop latch, in one SQLite file.

Every call runs on the gateway's event loop: statements are small, WAL mode keeps commits cheap
(no fsync per event), and one connection means no locking between writers.
"""

from __future__ import annotations

import base64
import binascii
import json
import logging
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from agentvln.services.gateway.settings import private_dir, private_file
from agentvln.shared.contracts.brain import DecisionRecord, TaskEvent
from agentvln.shared.messages import Task, TaskOptions, TaskState

log = logging.getLogger(__name__)
JPEG_START = b"\xff\xd8\xff"  # SOI and the first marker: every JPEG begins so, no HTML page does

SCHEMA = """
CREATE TABLE IF NOT EXISTS tasks (
    task_id TEXT PRIMARY KEY,
    robot TEXT NOT NULL,
    instruction TEXT NOT NULL DEFAULT '',
    state TEXT NOT NULL,
    reason TEXT,
    created REAL NOT NULL,
    started REAL,
    finished REAL,
    steps INTEGER NOT NULL DEFAULT 0,
    decisions INTEGER NOT NULL DEFAULT 0,
    options TEXT NOT NULL DEFAULT '{}',
    episode_id TEXT,
    last_seq INTEGER NOT NULL DEFAULT -1,
    updated REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS tasks_by_created ON tasks (created);
CREATE INDEX IF NOT EXISTS tasks_by_state ON tasks (state);
CREATE TABLE IF NOT EXISTS events (
    task_id TEXT NOT NULL,
    seq INTEGER NOT NULL,
    stamp REAL NOT NULL,
    received REAL NOT NULL,
    kind TEXT NOT NULL,
    state TEXT,
    message TEXT NOT NULL,
    data TEXT NOT NULL,
    PRIMARY KEY (task_id, seq)
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS frames (
    task_id TEXT NOT NULL,
    seq INTEGER NOT NULL,
    jpeg BLOB NOT NULL,
    PRIMARY KEY (task_id, seq)
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS estop (
    robot TEXT PRIMARY KEY,
    engaged INTEGER NOT NULL,
    changed REAL NOT NULL,
    reason TEXT NOT NULL DEFAULT ''
);
"""

_RANK = {TaskState.QUEUED: 0, TaskState.RUNNING: 1}  # terminal states rank 2


def _rank(state: TaskState) -> int:
    return _RANK.get(state, 2)


@dataclass
class TaskRow:
    task: Task
    robot: str
    last_seq: int
    updated: float


@dataclass
class EstopRow:
    robot: str
    engaged: bool
    changed: float
    reason: str


class TaskStore:
    def __init__(self, path: Path) -> None:
        private_dir(path.parent)
        for part in ("", "-wal", "-shm"):  # SQLite creates the last two with the database's mode; older ones may not be
            if part == "" or path.with_name(path.name + part).exists():
                private_file(path.with_name(path.name + part))
        self.path = path
        self._unreadable: set[str] = set()  # task ids whose row was reported unreadable (once each)
        self.db = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
        self.db.row_factory = sqlite3.Row
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=NORMAL")
        self.db.executescript(SCHEMA)

    def close(self) -> None:
        self.db.close()

    # -- tasks ---------------------------------------------------------------------------------

    def upsert_task(self, task: Task, robot: str) -> None:
        """Record a snapshot from the brain without moving a task back (events may be newer)."""
        row = self.get(task.task_id)
        now = time.time()
        if row is None:
            self.db.execute(
                "INSERT OR REPLACE INTO tasks (task_id, robot, instruction, state, reason, created, started, finished, steps,"
                " decisions, options, episode_id, updated) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
                (task.task_id, robot, task.instruction, task.state.value, task.reason, task.created, task.started,
                 task.finished, task.steps, task.decisions, task.options.model_dump_json(exclude_none=True),
                 task.episode_id, now))
            return
        old = row.task
        newer = (_rank(task.state), task.decisions) >= (_rank(old.state), old.decisions) and not old.state.terminal
        merged = task if newer else old.model_copy(update={"instruction": task.instruction or old.instruction})
        self.db.execute(
            "UPDATE tasks SET instruction=?, state=?, reason=?, created=?, started=?, finished=?, steps=?, decisions=?,"
            " options=?, episode_id=?, updated=? WHERE task_id=?",
            (task.instruction or old.instruction, merged.state.value, merged.reason, task.created,
             merged.started or old.started, merged.finished, max(merged.steps, old.steps),
             max(merged.decisions, old.decisions), task.options.model_dump_json(exclude_none=True),
             task.episode_id, now, task.task_id))

    def placeholder(self, task_id: str, robot: str, stamp: float) -> None:
        """A task first seen through an event (submitted elsewhere); the brain fills in the rest."""
        self.db.execute("INSERT OR IGNORE INTO tasks (task_id, robot, state, created, updated) VALUES (?,?,?,?,?)",
                        (task_id, robot, TaskState.QUEUED.value, stamp, time.time()))

    def get(self, task_id: str) -> TaskRow | None:
        found = self.db.execute("SELECT * FROM tasks WHERE task_id=?", (task_id,)).fetchone()
        rows = [] if found is None else _readable(self._unreadable, [found])
        return rows[0] if rows else None

    def list(self, *, limit: int, offset: int, state: TaskState | None = None,
             robot: str | None = None) -> tuple[list[TaskRow], int]:
        where, args = _filters(state, robot)
        total = self.db.execute(f"SELECT COUNT(*) FROM tasks{where}", args).fetchone()[0]
        rows = self.db.execute(f"SELECT * FROM tasks{where} ORDER BY created DESC, task_id LIMIT ? OFFSET ?",
                               (*args, limit, offset)).fetchall()
        return _readable(self._unreadable, rows), int(total)

    def unfinished(self) -> list[TaskRow]:
        rows = self.db.execute("SELECT * FROM tasks WHERE state IN ('queued', 'running')").fetchall()
        return _readable(self._unreadable, rows)

    def end_task(self, task_id: str, state: TaskState, reason: str) -> None:
        """End a task without an event: for a row whose ``last_seq`` leaves no room for one (an older release's)."""
        now = time.time()
        self.db.execute("UPDATE tasks SET state=?, reason=?, finished=?, updated=? WHERE task_id=?",
                        (state.value, reason, now, now, task_id))

    def counts(self) -> dict[str, int]:
        return {r[0]: r[1] for r in self.db.execute("SELECT state, COUNT(*) FROM tasks GROUP BY state")}

    # -- events --------------------------------------------------------------------------------

    def add_event(self, event: TaskEvent, robot: str) -> bool:
        """Store an event once (a replayed duplicate is ignored) and fold it into the task record."""
        record, image = event.data, None
        if isinstance(record, DecisionRecord) and record.frame_jpeg:  # stored apart; the event row keeps its URL
            image = _jpeg(record.frame_jpeg)
            url = f"/v1/tasks/{event.task_id}/frames/{event.seq}.jpg" if image else None
            record = record.model_copy(update={"frame_jpeg": None, "frame_url": url})
        self.placeholder(event.task_id, robot, event.stamp)
        cur = self.db.execute(
            "INSERT OR IGNORE INTO events (task_id, seq, stamp, received, kind, state, message, data)"
            " VALUES (?,?,?,?,?,?,?,?)",
            (event.task_id, event.seq, event.stamp, time.time(), event.kind,
             event.state.value if event.state else None, event.message,
             record.model_dump_json(exclude_none=True)))
        if cur.rowcount == 0:
            return False
        if image:
            self.db.execute("INSERT OR IGNORE INTO frames VALUES (?,?,?)", (event.task_id, event.seq, image))
        self._fold(event)
        return True

    def _fold(self, event: TaskEvent) -> None:
        sets, args = ["last_seq = MAX(last_seq, ?)", "updated = ?"], [event.seq, time.time()]
        if event.state is not None:
            row = self.get(event.task_id)
            if row is not None and not row.task.state.terminal and row.last_seq < event.seq:
                sets.append("state = ?")
                args.append(event.state.value)
                if event.state.terminal:
                    sets += ["reason = ?", "finished = ?"]
                    args += [event.message, event.stamp]
            if event.kind == "state" and event.message == "started":
                sets.append("started = COALESCE(started, ?)")
                args.append(event.stamp)
        for field, value in _counts(event).items():
            if value is not None:
                sets.append(f"{field} = MAX({field}, ?)")
                args.append(value)
        self.db.execute(f"UPDATE tasks SET {', '.join(sets)} WHERE task_id = ?", (*args, event.task_id))

    def events_after(self, task_id: str, after: int, limit: int = 500) -> list[TaskEvent]:
        rows = self.db.execute("SELECT * FROM events WHERE task_id=? AND seq>? ORDER BY seq LIMIT ?",
                               (task_id, after, limit)).fetchall()
        return [event for r in rows if (event := _event(r)) is not None]

    def end_seq(self, task_id: str) -> int | None:
        """The seq of the task's first stored terminal state event (nothing follows it), if any."""
        found = self.db.execute("SELECT MIN(seq) FROM events WHERE task_id=? AND kind='state' AND state IN"
                                " ('succeeded', 'failed', 'cancelled')", (task_id,)).fetchone()
        return None if found is None or found[0] is None else int(found[0])

    def event_seqs(self, task_id: str) -> list[int]:
        return [r[0] for r in self.db.execute("SELECT seq FROM events WHERE task_id=? ORDER BY seq", (task_id,))]

    def frame(self, task_id: str, seq: int) -> bytes | None:
        """A stored JPEG; a row that is not one (kept by a release that did not check) is not served."""
        found = self.db.execute("SELECT jpeg FROM frames WHERE task_id=? AND seq=?", (task_id, seq)).fetchone()
        jpeg = None if found is None else bytes(found[0])
        return jpeg if jpeg is not None and jpeg.startswith(JPEG_START) else None

    # -- e-stop --------------------------------------------------------------------------------

    def set_estop(self, robot: str, engaged: bool, reason: str) -> EstopRow:
        row = EstopRow(robot, engaged, time.time(), reason)
        self.db.execute("INSERT OR REPLACE INTO estop VALUES (?,?,?,?)", (robot, int(engaged), row.changed, reason))
        return row

    def estops(self) -> list[EstopRow]:
        return [EstopRow(r["robot"], bool(r["engaged"]), r["changed"], r["reason"])
                for r in self.db.execute("SELECT * FROM estop ORDER BY robot")]


def _readable(reported: set[str], rows: list[sqlite3.Row]) -> list[TaskRow]:
    """The rows that read as tasks; one that does not (another release's, or edited) is skipped,
    reported once, so it neither fails a listing nor stops the reconciliation of the others."""
    out: list[TaskRow] = []
    for r in rows:
        try:
            out.append(_task_row(r))
        except (ValidationError, ValueError, TypeError) as exc:
            if r["task_id"] not in reported:
                reported.add(r["task_id"])
                log.warning("task %s: its stored record is skipped, it does not read: %s", r["task_id"],
                            str(exc).splitlines()[0])
    return out


def _event(r: sqlite3.Row) -> TaskEvent | None:
    """A stored event; a row this version cannot read (written by an incompatible release) is skipped, not fatal."""
    try:
        return TaskEvent(task_id=r["task_id"], seq=r["seq"], stamp=r["stamp"], kind=r["kind"],
                         state=TaskState(r["state"]) if r["state"] else None, message=r["message"],
                         data=json.loads(r["data"]))
    except (ValidationError, ValueError) as exc:
        log.warning("task %s: stored event %d is skipped, it does not read as a %s event: %s", r["task_id"],
                    r["seq"], r["kind"], exc)
        return None


def _jpeg(text: str) -> bytes | None:
    """The frame's bytes when they are base64 of a JPEG; anything else is not stored (it would be
    served as image/jpeg from the gateway's origin)."""
    try:
        data = base64.b64decode(text, validate=True)
    except (ValueError, binascii.Error):
        return None
    return data if data.startswith(JPEG_START) else None


def _filters(state: TaskState | None, robot: str | None) -> tuple[str, tuple[Any, ...]]:
    clauses, args = [], []
    if state is not None:
        clauses.append("state = ?")
        args.append(state.value)
    if robot is not None:
        clauses.append("robot = ?")
        args.append(robot)
    return (" WHERE " + " AND ".join(clauses) if clauses else ""), tuple(args)


def _task_row(r: sqlite3.Row) -> TaskRow:
    task = Task(task_id=r["task_id"], instruction=r["instruction"], state=TaskState(r["state"]), reason=r["reason"],
                created=r["created"], started=r["started"], finished=r["finished"], steps=r["steps"],
                decisions=r["decisions"], options=TaskOptions.model_validate_json(r["options"]),
                episode_id=r["episode_id"])
    return TaskRow(task=task, robot=r["robot"], last_seq=r["last_seq"], updated=r["updated"])


def _counts(event: TaskEvent) -> dict[str, int | None]:
    """The steps and decisions an event tells of: a decision's, or a finished task's totals (state)."""
    if isinstance(event.data, DecisionRecord):
        return {"steps": event.data.steps, "decisions": event.data.decision}
    return {"steps": event.data.steps, "decisions": event.data.decisions}
