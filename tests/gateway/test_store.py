"""The gateway's SQLite store and settings, without processes."""

from __future__ import annotations

import base64
from pathlib import Path

import pytest
from pydantic import ValidationError

from agentvln.services.gateway.hub import _contiguous_end
from agentvln.services.gateway.settings import GatewaySettings
from agentvln.services.gateway.store import TaskStore
from agentvln.shared.contracts.brain import DecisionRecord, TaskEvent
from agentvln.shared.messages import Task, TaskState


def event(seq: int, kind: str = "decision", state: TaskState = TaskState.RUNNING, message: str = "",
          **data: object) -> TaskEvent:
    return TaskEvent(task_id="t1", seq=seq, kind=kind, state=state, message=message, data=data)


def test_events_fold_into_the_record_and_duplicates_are_ignored(tmp_path: Path) -> None:
    store = TaskStore(tmp_path / "db.sqlite3")
    store.upsert_task(Task(task_id="t1", instruction="go to the sofa"), "r0")
    assert store.add_event(event(0, "state", message="started"), "r0")
    jpeg = base64.b64encode(b"\xff\xd8fake").decode()
    assert store.add_event(event(1, decision=1, stage="global", steps=4, frame_jpeg=jpeg), "r0")
    assert not store.add_event(event(1, decision=1, stage="global", steps=4), "r0")  # a replayed duplicate
    with pytest.raises(ValidationError, match="steps"):  # not a DecisionRecord: no such event reaches the store
        event(2, decision=10**6, steps="many")
    assert store.add_event(event(2, decision=2, stage="correction", steps=6, frame_jpeg="not base64!"), "r0")
    row = store.get("t1")
    assert row is not None and row.task.state is TaskState.RUNNING and row.task.started is not None
    assert (row.task.decisions, row.task.steps, row.last_seq) == (2, 6, 2)
    stored = store.events_after("t1", -1)
    assert [e.seq for e in stored] == [0, 1, 2] and all(isinstance(e.data, DecisionRecord) for e in stored[1:])
    assert stored[1].data.frame_url == "/v1/tasks/t1/frames/1.jpg" and stored[1].data.frame_jpeg is None
    assert store.frame("t1", 1) == b"\xff\xd8fake"
    assert stored[2].data.frame_url is None and store.frame("t1", 2) is None  # an undecodable frame is not linked
    store.add_event(event(3, "state", TaskState.SUCCEEDED, "stop", steps=4, decisions=1), "r0")
    # a late snapshot from the brain does not move the task back
    store.upsert_task(Task(task_id="t1", instruction="go to the sofa", state=TaskState.RUNNING), "r0")
    row = store.get("t1")
    assert row is not None and (row.task.state, row.task.reason) == (TaskState.SUCCEEDED, "stop")
    store.close()
    reopened = TaskStore(tmp_path / "db.sqlite3")  # it is all on disk
    assert reopened.event_seqs("t1") == [0, 1, 2, 3] and reopened.counts() == {"succeeded": 1}
    reopened.db.execute("UPDATE events SET data = ? WHERE seq = 2", ('{"decision": "x"}',))  # an unreadable row
    assert [e.seq for e in reopened.events_after("t1", -1)] == [0, 1, 3]  # skipped, the others still served


def test_an_event_for_an_unknown_task_makes_a_placeholder(tmp_path: Path) -> None:
    store = TaskStore(tmp_path / "db.sqlite3")
    store.add_event(event(3, decision=1, stage="global"), "r9")
    row = store.get("t1")
    assert row is not None and row.robot == "r9" and row.task.instruction == "" and row.last_seq == 3
    store.upsert_task(Task(task_id="t1", instruction="later filled", state=TaskState.RUNNING, decisions=5), "r9")
    assert store.get("t1").task.instruction == "later filled"  # type: ignore[union-attr]


def test_listing_pages_newest_first_and_filters(tmp_path: Path) -> None:
    store = TaskStore(tmp_path / "db.sqlite3")
    for i in range(5):
        store.upsert_task(Task(task_id=f"t{i}", instruction="x", created=100.0 + i,
                               state=TaskState.FAILED if i % 2 else TaskState.QUEUED), "a" if i < 3 else "b")
    rows, total = store.list(limit=2, offset=1)
    assert total == 5 and [r.task.task_id for r in rows] == ["t3", "t2"]
    rows, total = store.list(limit=10, offset=0, state=TaskState.FAILED, robot="a")
    assert total == 1 and rows[0].task.task_id == "t1"
    assert {r.task.task_id for r in store.unfinished()} == {"t0", "t2", "t4"}


def test_estop_latch_is_recorded(tmp_path: Path) -> None:
    store = TaskStore(tmp_path / "db.sqlite3")
    store.set_estop("r0", True, "button")
    store.set_estop("r0", False, "released")
    assert [(r.robot, r.engaged, r.reason) for r in store.estops()] == [("r0", False, "released")]


def test_contiguous_end() -> None:
    assert _contiguous_end([]) == -1 and _contiguous_end([1, 2]) == -1
    assert _contiguous_end([0, 1, 2, 5]) == 2


def test_tokens(tmp_path: Path) -> None:
    local = GatewaySettings(data_dir=tmp_path, token=None)
    first = local.resolve_token()
    assert len(first) >= 24 and local.resolve_token() == first  # generated once, then kept
    assert (tmp_path / "gateway.token").stat().st_mode & 0o777 == 0o600
    assert GatewaySettings(data_dir=tmp_path, token="chosen").resolve_token() == "chosen"
    with pytest.raises(ValueError, match="without a token"):
        GatewaySettings(data_dir=tmp_path, host="0.0.0.0", token=None).resolve_token()
    assert GatewaySettings(data_dir=tmp_path, host="0.0.0.0", token="t").resolve_token() == "t"
    assert GatewaySettings(host="::1").loopback and not GatewaySettings(host="192.168.1.4").loopback


def test_settings_from_the_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("AGENTVLN_GATEWAY_PORT", "9090")
    monkeypatch.setenv("AGENTVLN_GATEWAY_CORS_ORIGINS", "http://a.example, http://b.example")
    monkeypatch.setenv("AGENTVLN_GATEWAY_DATA_DIR", str(tmp_path))
    s = GatewaySettings()
    assert s.port == 9090 and s.cors_origins == ["http://a.example", "http://b.example"]
    assert s.database == tmp_path / "gateway.sqlite3"


def test_reads_need_the_token_beyond_loopback(tmp_path: Path) -> None:
    from fastapi import HTTPException
    from starlette.requests import Request

    from agentvln.services.gateway.deps import GatewayState, require_read

    def request(headers: dict[str, str], query: str = "") -> Request:
        return Request({"type": "http", "method": "GET", "path": "/v1/tasks", "query_string": query.encode(),
                        "headers": [(k.lower().encode(), v.encode()) for k, v in headers.items()]})

    public = GatewayState(GatewaySettings(host="0.0.0.0", token="s3cret", data_dir=tmp_path), None, None, None, None,  # type: ignore[arg-type]
                          "s3cret")
    with pytest.raises(HTTPException) as refused:
        require_read(request({}), public)
    assert refused.value.status_code == 401
    require_read(request({"Authorization": "Bearer s3cret"}), public)
    require_read(request({}, "access_token=s3cret"), public)  # EventSource cannot set headers
    local = GatewayState(GatewaySettings(token="s3cret", data_dir=tmp_path), None, None, None, None, "s3cret")  # type: ignore[arg-type]
    require_read(request({}), local)
