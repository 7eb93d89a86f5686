"""Every Zenoh key expression of the system, built in one place (docs/architecture.md, "Zenoh contract")."""

from __future__ import annotations

import re
from dataclasses import dataclass

_SEGMENT = re.compile(r"^[A-Za-z0-9_\-.]+$")


def check_segment(value: str, what: str) -> str:
    """A key segment may not be empty or hold Zenoh's special characters (/ * $ ? # [ ])."""
    if not _SEGMENT.match(value or ""):
        raise ValueError(f"{what} {value!r} must be non-empty letters, digits, '_', '-' or '.'")
    return value


@dataclass(frozen=True)
class Keys:
    """Key expressions of one robot: ``<ns>/<robot>/...``."""

    namespace: str = "agentvln"
    robot: str = "robot0"

    def __post_init__(self) -> None:
        check_segment(self.namespace, "namespace")
        check_segment(self.robot, "robot")

    @property
    def prefix(self) -> str:
        return f"{self.namespace}/{self.robot}"

    def skill(self, service: str, skill: str) -> str:
        return f"{self.prefix}/skill/{service}/{skill}"

    def alive(self, service: str, skill: str, zid: str) -> str:
        """A skill's liveliness token, held by the session serving it: ``zid`` is that session's zenoh
        id, so a caller can tell the skill's own replies from anyone else's (zenoh names a reply's
        sender but not a token's)."""
        return f"{self.prefix}/alive/{service}/{skill}/{check_segment(zid, 'zid')}"

    def alive_holders(self, service: str, skill: str) -> str:
        return f"{self.prefix}/alive/{service}/{skill}/*"

    def progress(self, service: str, skill: str, call_id: str) -> str:
        """Progress of one call of a planning skill (pub/sub)."""
        return f"{self.prefix}/progress/{service}/{skill}/{call_id}"

    @property
    def all_skills(self) -> str:
        return f"{self.prefix}/skill/**"

    @property
    def all_alive(self) -> str:
        return f"{self.prefix}/alive/**"

    @property
    def rgbd(self) -> str:
        return f"{self.prefix}/sensor/rgbd"

    @property
    def body_state(self) -> str:
        return f"{self.prefix}/body/state"

    @property
    def body_command(self) -> str:
        """Motion commands the body executed (JSON ``BodyCommand``): what recordings log."""
        return f"{self.prefix}/body/command"

    @property
    def body_velocity(self) -> str:
        """Velocity commands as a stream (JSON ``VelocityCommand``): each put holds until the next, or the
        body's deadman stops it. The `drive` skill is the same command as an answered query."""
        return f"{self.prefix}/body/velocity"

    @property
    def estop(self) -> str:
        return f"{self.prefix}/safety/estop"

    @property
    def estop_state(self) -> str:
        """The e-stop authority's latched state (queryable, ``EstopState``): what a release is checked against."""
        return f"{self.prefix}/safety/estop/state"

    def commander(self, commander_id: str) -> str:
        """The liveliness token of a caller that commands motion (a ``SkillClient``): motion stops when it goes."""
        return f"{self.prefix}/commander/{check_segment(commander_id, 'commander id')}"

    @property
    def all_commanders(self) -> str:
        return f"{self.prefix}/commander/*"

    def parse_commander(self, key: str) -> str | None:
        head = f"{self.prefix}/commander/"
        rest = key[len(head):] if key.startswith(head) else ""
        return rest if rest and "/" not in rest else None

    @property
    def candidates(self) -> str:
        """Each perceive's candidates with their frame number (for recordings and dashboards)."""
        return f"{self.prefix}/perception/candidates"

    def task_event(self, task_id: str) -> str:
        return f"{self.prefix}/task/{check_segment(task_id, 'task id')}/event"

    @property
    def all_task_events(self) -> str:
        return f"{self.prefix}/task/*/event"

    def parse_alive(self, key: str) -> tuple[str, str, str] | None:
        """``<prefix>/alive/<service>/<skill>/<zid>`` -> (service, skill, zid), else None."""
        head = f"{self.prefix}/alive/"
        if not key.startswith(head):
            return None
        parts = key[len(head):].split("/")
        return (parts[0], parts[1], parts[2]) if len(parts) == 3 else None

    def parse_skill(self, key: str) -> tuple[str, str] | None:
        head = f"{self.prefix}/skill/"
        if not key.startswith(head):
            return None
        parts = key[len(head):].split("/")
        return (parts[0], parts[1]) if len(parts) == 2 else None
