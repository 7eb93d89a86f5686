"""Configuration of the gateway (env prefix ``AGENTVLN_GATEWAY_``, or a ``gateway:`` YAML section)."""

from __future__ import annotations

import ipaddress
import logging
import os
import secrets
import stat
from pathlib import Path
from typing import Annotated

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import NoDecode, SettingsConfigDict

from agentvln.shared.config import ServiceSettings, _split_endpoints
from agentvln.shared.keys import check_segment

log = logging.getLogger(__name__)
LOOPBACK_HOSTS = ("localhost", "127.0.0.1", "[::1]")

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
    allowed_hosts: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="Host header names accepted besides loopback and the bind address "
                                          "(``*.example.org`` for subdomains, ``*`` for any)")
    max_streams: int = Field(default=64, ge=1, description="SSE and WebSocket streams open at once, all clients")
    max_streams_per_client: int = Field(default=8, ge=1, description="of those, from one client address")
    max_seq_ahead: int = Field(default=1000, ge=1, description="how far a live event's seq may run ahead of the "
                                                               "task's last one; further, only brain/events is believed")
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

    _split_lists = field_validator("cors_origins", "allowed_hosts", "required_services",
                                   mode="before")(_split_endpoints)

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
    def trusted_hosts(self) -> list[str]:
        """What the Host header may name: loopback, the bind address when it is one, and ``allowed_hosts``.

        A browser sends the name it resolved, so a rebinding page (evil.example resolving to
        127.0.0.1) arrives with its own name and is refused.
        """
        names = [*LOOPBACK_HOSTS, *(h.lower() for h in self.allowed_hosts)]
        if self.host not in ("0.0.0.0", "::", ""):
            names.append(f"[{self.host}]" if ":" in self.host else self.host.lower())
        return list(dict.fromkeys(names))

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
        private_dir(path.parent)
        if path.is_file() and path.read_text().strip():
            private_file(path)
            return path.read_text().strip()
        token = secrets.token_urlsafe(24)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as fh:
            fh.write(token + "\n")
        return token


def private_dir(path: Path) -> None:
    """Create ``path`` as 0700, or take group and other access away from a folder of ours.

    The data folder holds the token, every instruction, the decision frames and the map; older
    releases created it 0755. A folder we do not own, or a sticky one (``/tmp``), is left as it is.
    """
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    info = path.stat()
    if info.st_mode & 0o077 and info.st_uid == os.getuid() and not info.st_mode & stat.S_ISVTX:
        path.chmod(0o700)
        log.info("%s: mode %o -> 0700 (the gateway's data is private)", path, stat.S_IMODE(info.st_mode))
    elif info.st_mode & 0o077:
        log.warning("%s is readable by others (mode %o) and not ours to change", path, stat.S_IMODE(info.st_mode))


def private_file(path: Path) -> None:
    """Create ``path`` if absent and make it 0600 (SQLite gives its -wal and -shm files the database's mode)."""
    os.close(os.open(path, os.O_WRONLY | os.O_CREAT, 0o600))
    if path.stat().st_mode & 0o077:
        path.chmod(0o600)
