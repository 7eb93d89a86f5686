"""The gateway's SQLite store and settings, without processes."""

from __future__ import annotations

import base64
import os
import stat
from pathlib import Path

import pytest
from pydantic import ValidationError

from agentvln.services.gateway.deps import StreamSlots, require_read_media
from agentvln.services.gateway.hub import _contiguous_end
from agentvln.services.gateway.settings import GatewaySettings
from agentvln.services.gateway.store import TaskStore
from agentvln.shared.contracts.brain import MAX_SEQ, DecisionRecord, TaskEvent
from agentvln.shared.messages import Task, TaskState


def event(seq: int, kind: str = "decision", state: TaskState = TaskState.RUNNING, message: str = "",
          **data: object) -> TaskEvent:
    return TaskEvent(task_id="t1", seq=seq, kind=kind, state=state, message=message, data=data)


def test_events_fold_into_the_record_and_duplicates_are_ignored(tmp_path: Path) -> None:
    store = TaskStore(tmp_path / "db.sqlite3")
    store.upsert_task(Task(task_id="t1", instruction="go to the sofa"), "r0")
    assert store.add_event(event(0, "state", message="started"), "r0")
    jpeg = base64.b64encode(b"\xff\xd8\xfffake").decode()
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
    assert store.frame("t1", 1) == b"\xff\xd8\xfffake"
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
    require_read_media(request({}, "access_token=s3cret"), public)  # EventSource and <img> cannot set headers
    local = GatewayState(GatewaySettings(token="s3cret", data_dir=tmp_path), None, None, None, None, "s3cret")  # type: ignore[arg-type]
    require_read(request({}), local)


def test_a_token_in_the_query_string_opens_only_streams_and_images(tmp_path: Path) -> None:
    from fastapi import HTTPException
    from starlette.requests import Request

    from agentvln.services.gateway.deps import GatewayState, require_read, require_read_media, require_token

    def request(query: str) -> Request:
        return Request({"type": "http", "method": "GET", "path": "/", "query_string": query.encode(), "headers": []})

    public = GatewayState(GatewaySettings(host="0.0.0.0", token="s3cret", data_dir=tmp_path), None, None, None, None,  # type: ignore[arg-type]
                          "s3cret")
    for check in (require_token, require_read):  # a URL lands in logs and histories, and a link can carry it
        with pytest.raises(HTTPException) as refused:
            check(request("access_token=s3cret"), public)
        assert refused.value.status_code == 401
    require_read_media(request("access_token=s3cret"), public)
    with pytest.raises(HTTPException):
        require_read_media(request("access_token=wrong"), public)


def test_html_is_never_kept_or_served_as_a_frame(tmp_path: Path) -> None:
    store = TaskStore(tmp_path / "db.sqlite3")
    store.upsert_task(Task(task_id="t1", instruction="go"), "r0")
    html = base64.b64encode(b"<html><script>alert(document.domain)</script></html>").decode()
    assert store.add_event(event(1, decision=1, stage="global", frame_jpeg=html), "r0")
    assert store.events_after("t1", 0)[0].data.frame_url is None and store.frame("t1", 1) is None
    # a frame an older release stored unchecked is not served either
    store.db.execute("INSERT INTO frames VALUES (?,?,?)", ("t1", 2, b"<html>hi</html>"))
    assert store.frame("t1", 2) is None


def test_the_data_folder_and_the_database_are_private(tmp_path: Path) -> None:
    old = os.umask(0o022)  # the usual umask: without care everything would be world-readable
    try:
        data = tmp_path / "fresh" / "agentvln"
        GatewaySettings(data_dir=data, token=None).resolve_token()
        store = TaskStore(data / "gateway.sqlite3")
        store.upsert_task(Task(task_id="t1", instruction="a private instruction"), "r0")
        assert stat.S_IMODE(data.stat().st_mode) == 0o700
        for name in ("gateway.token", "gateway.sqlite3", "gateway.sqlite3-wal", "gateway.sqlite3-shm"):
            assert stat.S_IMODE((data / name).stat().st_mode) == 0o600, name
        store.close()
        # what an older release left: a 0755 folder with a 0644 database
        legacy = tmp_path / "legacy"
        legacy.mkdir(mode=0o755)
        TaskStore(legacy / "gateway.sqlite3").close()
        (legacy / "gateway.sqlite3").chmod(0o644)
        legacy.chmod(0o755)
        TaskStore(legacy / "gateway.sqlite3").close()
        assert stat.S_IMODE(legacy.stat().st_mode) == 0o700
        assert stat.S_IMODE((legacy / "gateway.sqlite3").stat().st_mode) == 0o600
    finally:
        os.umask(old)


def test_event_numbers_are_bounded_in_the_contract() -> None:
    for data in ({"seq": 10**18}, {"seq": 2**63 - 1}, {"seq": MAX_SEQ + 1}):
        with pytest.raises(ValidationError, match="seq"):
            TaskEvent(task_id="t1", kind="state", **data)  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="steps"):
        TaskEvent(task_id="t1", seq=1, kind="state", data={"steps": 2**70})
    with pytest.raises(ValidationError, match="stamp"):
        TaskEvent(task_id="t1", seq=1, kind="state", stamp=float("nan"))
    assert TaskEvent(task_id="t1", seq=MAX_SEQ, kind="state").seq == MAX_SEQ


def test_a_row_that_does_not_read_is_skipped_not_fatal(tmp_path: Path) -> None:
    store = TaskStore(tmp_path / "db.sqlite3")
    store.upsert_task(Task(task_id="bad", instruction="x", state=TaskState.RUNNING), "r0")
    store.upsert_task(Task(task_id="good", instruction="y", state=TaskState.RUNNING), "r0")
    store.db.execute("UPDATE tasks SET options = '{not json' WHERE task_id = 'bad'")
    assert [r.task.task_id for r in store.unfinished()] == ["good"]
    rows, total = store.list(limit=10, offset=0)
    assert [r.task.task_id for r in rows] == ["good"] and total == 2 and store.get("bad") is None


def test_the_trusted_hosts_are_loopback_the_bind_address_and_the_configured_names(tmp_path: Path) -> None:
    assert GatewaySettings(data_dir=tmp_path).trusted_hosts == ["localhost", "127.0.0.1", "[::1]"]
    public = GatewaySettings(data_dir=tmp_path, host="0.0.0.0", allowed_hosts="robot.lan, *.example.org")
    assert public.trusted_hosts == ["localhost", "127.0.0.1", "[::1]", "robot.lan", "*.example.org"]
    assert GatewaySettings(data_dir=tmp_path, host="192.168.1.4").trusted_hosts[-1] == "192.168.1.4"


def test_stream_slots_cap_everyone_and_each_client() -> None:
    slots = StreamSlots(total=3, per_client=2)
    assert slots.take("a") is None and slots.take("a") is None and slots.take("a") == "client"
    assert slots.take("b") is None and slots.take("c") == "global"
    slots.give("a")
    assert slots.take("c") is None and slots.take("b") == "global"
