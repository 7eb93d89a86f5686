"""What the HTTP API takes and returns (the OpenAPI schema at /docs is generated from these)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator

from agentvln.shared.messages import BodyState, Task, TaskOptions

RobotName = Field(default=None, min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_\-.]+$",
                  description="robot id (default: the gateway's AGENTVLN_ROBOT)")


class TaskCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    instruction: str = Field(min_length=1, max_length=4000, description="what the robot should do")
    robot: str | None = RobotName
    episode_id: str | None = Field(default=None, max_length=128, description="recorded with the task (evaluation)")
    options: TaskOptions = Field(default_factory=TaskOptions)

    @field_validator("instruction")
    @classmethod
    def _not_blank(cls, value: str) -> str:
        """Refused when blank, else passed on verbatim: the model reads the instruction as training gave it."""
        if not value.strip():
            raise ValueError("instruction is blank")
        return value


class TaskLinks(BaseModel):
    self: str
    events: str = Field(description="Server-Sent Events; resumable with Last-Event-ID")
    websocket: str


class TaskPublic(Task):
    robot: str
    last_seq: int = Field(description="sequence number of the latest event recorded (-1: none)")
    links: TaskLinks


class TasksPublic(BaseModel):
    data: list[TaskPublic]
    count: int = Field(description="tasks matching the filters, over all pages")
    limit: int
    offset: int


class EstopRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    robot: str | None = RobotName
    reason: str = Field(default="", max_length=500)


class EstopStatus(BaseModel):
    robot: str
    engaged: bool
    changed: float | None = Field(description="when it last changed (None: never set here)")
    reason: str = ""


class RobotStatus(BaseModel):
    robot: str
    brain: bool = Field(description="a brain is serving this robot")
    estop: bool
    body: BodyState | None = Field(description="the latest body/state sample")


class Health(BaseModel):
    status: str = "ok"
    version: str


class Readiness(BaseModel):
    ready: bool
    router: bool = Field(description="connected to a Zenoh router")
    services: dict[str, bool] = Field(description="required service -> live")


class ErrorBody(BaseModel):
    detail: str


