"""Configuration of the gateway (env prefix ``AGENTVLN_GATEWAY_``, or a ``gateway:`` YAML section)."""

from __future__ import annotations

import ipaddress
import os
import secrets
from pathlib import Path
from typing import Annotated

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import NoDecode, SettingsConfigDict

from agentvln.shared.config import ServiceSettings, _split_endpoints
from agentvln.shared.keys import check_segment


def default_data_dir() -> Path:
    """Where the task database lives unless configured: ``$XDG_DATA_HOME/agentvln``."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "agentvln"


class GatewaySettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="AGENTVLN_GATEWAY_", extra="ignore", populate_by_name=True)

    host: str = Field(default="127.0.0.1", description="bind address; anything but loopback needs a token")
    port: int = Field(default=8080, ge=0, le=65535)
    token: SecretStr | None = Field(default=None, description="bearer token for mutating endpoints")
    data_dir: Path = Field(default_factory=default_data_dir, description="holds the database and the token file")
    db_path: Path | None = Field(default=None, description="SQLite file (default <data_dir>/gateway.sqlite3)")
    cors_origins: Annotated[list[str], NoDecode] = Field(default_factory=list,
                                                         description="allowed browser origins; none: CORS off")
    max_body_bytes: int = Field(default=256 * 1024, ge=1024, description="largest request body accepted")
    max_instruction_chars: int = Field(default=2000, ge=1, le=4000)
    body: str = Field(default="sim", description="the body service whose liveness /readyz requires")
    planner: str = Field(default="planner", description="the service told to stop when a brain with a task "
                                                        "under way vanishes")
    required_services: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["brain", "perception", "planner"], description="besides the body")
    skill_timeout_s: float = Field(default=10.0, gt=0, description="for the gateway's own skill calls")
    sync_interval_s: float = Field(default=2.0, gt=0, description="how often unfinished tasks are reconciled")
    brain_grace_s: float = Field(default=5.0, ge=0, description="a brain gone this long fails its tasks")
    estop_repeat_s: float = Field(default=1.0, gt=0, description="an engaged e-stop is re-sent this often")
    keep_frames: bool = Field(default=True, description="store the decision frames (dashboard, review)")

    _split_lists = field_validator("cors_origins", "required_services", mode="before")(_split_endpoints)

    @field_validator("body", "planner")
    @classmethod
    def _segment(cls, value: str) -> str:
        return check_segment(value, "service name")

    @property
    def database(self) -> Path:
        return self.db_path or self.data_dir / "gateway.sqlite3"

    @property
    def token_file(self) -> Path:
        return self.data_dir / "gateway.token"

    @property
    def loopback(self) -> bool:
        if self.host == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False

    def resolve_token(self) -> str:
        """The token in force: configured, else (loopback only) the one kept in ``token_file``.

        A gateway reachable from the network must have a token someone chose; on loopback one is
        generated once and kept beside the database, where `agentvln navigate` finds it.
        """
        if self.token is not None and self.token.get_secret_value():
            return self.token.get_secret_value()
        if not self.loopback:
            raise ValueError(f"refusing to listen on {self.host} without a token: set AGENTVLN_GATEWAY_TOKEN")
        path = self.token_file
        if path.is_file() and path.read_text().strip():
            return path.read_text().strip()
        path.parent.mkdir(parents=True, exist_ok=True)
        token = secrets.token_urlsafe(24)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as fh:
            fh.write(token + "\n")
        return token
