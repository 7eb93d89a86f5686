"""Task events and body commands are typed by their kind: what a subscriber reads is a model, never a dict."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError

from agentvln.shared.contracts.body import ActMotion, ActRequest, BodyCommand, DriveOutcome, DrivenVelocity
from agentvln.shared.contracts.brain import (DecisionRecord, MoveCall, NavigateCall, OfficialOutput, PolicyCallInfo,
                                             Refusal, StateRecord, StopCall, TaskEvent)
from agentvln.shared.contracts.planner import MoveRequest, MoveResult, NavigateResult, StopResult
from agentvln.shared.messages import SkillCall

NAVIGATED = {"reason": "reached", "steps": 4, "path_length": 1.0, "final_distance": 0.1, "collisions": 0,
             "replans": 0, "goal": [1.0, 2.0]}


def decision(**fields: object) -> dict[str, object]:
    return {"task_id": "t1", "seq": 1, "kind": "decision", "data": {"decision": 1, "stage": "global", **fields}}


def test_an_events_record_is_chosen_by_its_kind() -> None:
    state = TaskEvent.model_validate({"task_id": "t1", "seq": 0, "kind": "state", "data": {"backend": "rules"}})
    assert state.data == StateRecord(backend="rules")
    made = TaskEvent.model_validate(decision())
    assert isinstance(made.data, DecisionRecord) and made.data.stage == "global"
    with pytest.raises(ValidationError, match="stage"):  # a decision's data must be a DecisionRecord
        TaskEvent.model_validate({**decision(), "data": {"backend": "rules"}})
    with pytest.raises(ValidationError, match="instance of DecisionRecord"):
        TaskEvent(task_id="t1", seq=1, kind="decision", data=StateRecord())
    with pytest.raises(ValidationError, match="a decision event's data is a DecisionRecord"):
        TaskEvent(task_id="t1", seq=1, kind="decision")  # the default record is a state event's
    with pytest.raises(ValidationError, match="kind"):
        TaskEvent.model_validate({"task_id": "t1", "seq": 0, "kind": "skill_call", "data": {}})


@pytest.mark.parametrize(("result", "model"), [
    (NAVIGATED, NavigateResult),
    ({"executed": 2, "collisions": 0, "moved": 0.5, "turned": 0.0, "reason": "done"}, MoveResult),
    ({"stopped": True, "estop": False}, StopResult),
    ({"error": "goal_in_obstacle", "detail": "refused"}, Refusal),
])
def test_a_planner_result_reads_as_its_own_model(result: dict[str, object], model: type) -> None:
    record = TaskEvent.model_validate_json(json.dumps(decision(result=result))).data
    assert isinstance(record, DecisionRecord) and type(record.result) is model


def test_a_result_of_no_known_shape_is_refused() -> None:
    with pytest.raises(ValidationError, match="result"):
        TaskEvent.model_validate(decision(result={"reason": "reached"}))


@pytest.mark.parametrize(("skill", "arguments", "model"), [
    ("planner/navigate", {"point": [1.0, 2.0]}, NavigateCall),
    ("planner-2/move", {"action": "left", "count": 2}, MoveCall),  # the planner's service name is a setting
    ("planner/stop", {}, StopCall),
])
def test_a_planner_call_is_read_by_the_skill_it_names(skill: str, arguments: dict[str, object], model: type) -> None:
    record = TaskEvent.model_validate(decision(call={"skill": skill, "arguments": arguments})).data
    assert isinstance(record, DecisionRecord) and type(record.call) is model
    if model is MoveCall:
        assert record.call.arguments == MoveRequest(action="left", count=2)  # type: ignore[union-attr]
    with pytest.raises(ValidationError):
        TaskEvent.model_validate(decision(call={"skill": "planner/fly", "arguments": arguments}))


def test_parsed_outputs_of_both_dialects() -> None:
    official = TaskEvent.model_validate(decision(parsed={"kind": "actions", "actions": ["left", "forward"]})).data
    assert isinstance(official, DecisionRecord) and official.parsed == OfficialOutput(kind="actions",
                                                                                      actions=["left", "forward"])
    tool = TaskEvent.model_validate(decision(parsed={"skill": "planner/navigate", "arguments": {"candidate": 2}})).data
    assert isinstance(tool, DecisionRecord) and tool.parsed == SkillCall(skill="planner/navigate",
                                                                        arguments={"candidate": 2})


def test_the_wire_leaves_nulls_out_and_reads_back_the_same() -> None:
    event = TaskEvent.model_validate(decision(result=NAVIGATED, policy_call={"images": 3, "tokens_per_s": 41.5}))
    wire = json.loads(event.wire())
    assert "queries" not in wire["data"] and "state" not in wire and wire["data"]["policy_call"] == {
        "images": 3, "tokens_per_s": 41.5}  # a backend's own field is kept
    assert TaskEvent.model_validate_json(event.wire()) == event


def test_policy_call_extras_must_be_json() -> None:
    assert PolicyCallInfo(images=1, mine={"a": [1, 2]}).model_extra == {"mine": {"a": [1, 2]}}
    with pytest.raises(ValidationError, match="not a JSON value"):
        PolicyCallInfo(handle=object())


def test_a_body_command_carries_its_kinds_request_and_result() -> None:
    act = BodyCommand.model_validate_json(json.dumps({"seq": 1, "kind": "act", "request": {"action": "left"},
                                                      "result": {"moved": 0, "turned": 15, "collided": False}}))
    assert act.request == ActRequest(action="left") and act.result == ActMotion(moved=0, turned=15, collided=False)
    drive = BodyCommand.model_validate({"seq": 2, "kind": "drive", "request": {"v": 0.2, "omega": 0.0, "seq": 7},
                                        "result": {"v": 0.2, "omega": 0.0, "clamped": False}})
    assert drive.request == DrivenVelocity(v=0.2, omega=0.0, seq=7) and isinstance(drive.result, DriveOutcome)
    with pytest.raises(ValidationError, match="exactly one"):  # an act request as the act skill validates it
        BodyCommand.model_validate({"seq": 1, "kind": "act", "request": {}, "result": act.result.model_dump()})
    with pytest.raises(ValidationError, match="instance of ActRequest"):
        BodyCommand(seq=3, kind="act", request=DrivenVelocity(v=0.1, omega=0.0), result=act.result)
    assert BodyCommand.model_validate_json(drive.model_dump_json()) == drive
