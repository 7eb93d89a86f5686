"""Configuration shared by every service: the Zenoh connection and the robot's key space.

Each service's settings model subclasses ``ServiceSettings`` with its own env prefix
(``AGENTVLN_<SERVICE>_``). The connection fields are read from the common ``AGENTVLN_`` variables
(``AGENTVLN_ZENOH_CONNECT``, ``AGENTVLN_NAMESPACE``, ``AGENTVLN_ROBOT``) so one environment
configures every process, and a YAML file named by ``AGENTVLN_CONFIG`` (or passed explicitly)
may hold any field; environment variables win over the file.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import AliasChoices, Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, PydanticBaseSettingsSource, SettingsConfigDict

from agentvln.shared.codec import DEFAULT_MAX_DEPTH, DEFAULT_MAX_ITEMS, DEFAULT_MAX_PAYLOAD_BYTES
from agentvln.shared.keys import Keys, check_segment

CONFIG_FILE_ENV = "AGENTVLN_CONFIG"
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
MESSAGE_HEADROOM_BYTES = 1024 * 1024
"""What a zenoh message may carry beyond its payload (key, selector, attachments, framing)."""


def _common(name: str) -> AliasChoices:
    """Accept the shared ``AGENTVLN_<NAME>`` variable as well as the field name itself."""
    return AliasChoices(f"AGENTVLN_{name.upper()}", name)


def _split_endpoints(value: Any) -> Any:
    if isinstance(value, str):
        return [part.strip() for part in value.split(",") if part.strip()]
    return value


class ZenohSettings(BaseSettings):
    """How a process joins the Zenoh network."""

    model_config = SettingsConfigDict(env_prefix="AGENTVLN_", extra="ignore", populate_by_name=True)

    zenoh_mode: Literal["client", "peer", "router"] = Field(default="client", validation_alias=_common("zenoh_mode"))
    zenoh_connect: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: [DEFAULT_ROUTER], validation_alias=_common("zenoh_connect"),
        description="router endpoints, comma separated in the environment",
    )
    zenoh_listen: Annotated[list[str], NoDecode] = Field(default_factory=list, validation_alias=_common("zenoh_listen"))
    zenoh_router_connect: Annotated[list[str], NoDecode] = Field(
        default_factory=list, validation_alias=_common("zenoh_router_connect"),
        description="router mode only: the other routers this one connects to (one per host of a multi-host "
                    "deployment, docs/deployment.md), comma separated in the environment; kept retrying")
    zenoh_multicast: bool = Field(default=False, validation_alias=_common("zenoh_multicast"),
                                  description="multicast scouting (off: LANs with many robots stay quiet)")
    zenoh_lease_ms: int = Field(default=2000, ge=500, le=60000, validation_alias=_common("zenoh_lease_ms"),
                                description="link lease: a hung peer is noticed after about this long")
    zenoh_connect_retry: bool = Field(default=True, validation_alias=_common("zenoh_connect_retry"),
                                      description="keep retrying the router instead of failing at start")
    zenoh_config_file: Path | None = Field(default=None, validation_alias=_common("zenoh_config_file"),
                                           description="a zenoh JSON5 config applied first (TLS, ACLs, ...)")
    zenoh_admin: bool = Field(default=False, validation_alias=_common("zenoh_admin"),
                              description="answer admin-space queries (@/<zid>/router, ...)")
    zenoh_shm: Literal["auto", "on", "off"] = Field(
        default="auto", validation_alias=_common("zenoh_shm"),
        description="zenoh shared memory for large messages between processes of one host; auto: on "
                    "when this process may lock the memory zenoh's pools need (RLIMIT_MEMLOCK or "
                    "CAP_IPC_LOCK), off with a warning otherwise",
    )
    zenoh_max_message_bytes: int | None = Field(
        default=None, ge=65536, validation_alias=_common("zenoh_max_message_bytes"),
        description="largest message this process takes in (zenoh's transport/link/rx/max_message_size; "
                    "zenoh drops larger ones unread); default: a skill server's payload limit plus 1 MiB, "
                    "or the default payload limit plus 1 MiB in other processes",
    )
    namespace: str = Field(default="agentvln", validation_alias=_common("namespace"))
    robot: str = Field(default="robot0", validation_alias=_common("robot"))

    _split_connect = field_validator("zenoh_connect", "zenoh_listen", "zenoh_router_connect", mode="before")(_split_endpoints)

    @field_validator("namespace", "robot")
    @classmethod
    def _key_segment(cls, value: str) -> str:
        return check_segment(value, "key segment")

    @property
    def keys(self) -> Keys:
        return Keys(self.namespace, self.robot)

    @property
    def rx_max_message_bytes(self) -> int:
        """What ``zenoh_config`` sets as zenoh's receive limit."""
        return self.zenoh_max_message_bytes or DEFAULT_MAX_PAYLOAD_BYTES + MESSAGE_HEADROOM_BYTES


def estop_authority_field(service: str) -> Any:
    """``estop_authority`` of a service that moves the body: ``AGENTVLN_<SERVICE>_ESTOP_AUTHORITY`` or, for a
    whole stack at once, ``AGENTVLN_ESTOP_AUTHORITY`` (docs/security.md, "E-stop authority")."""
    return Field(default="gateway", validation_alias=AliasChoices(
        f"AGENTVLN_{service.upper()}_ESTOP_AUTHORITY", "AGENTVLN_ESTOP_AUTHORITY", "estop_authority"),
        description="gateway: start latched until the gateway's e-stop state is heard, and release only when it "
                    "says so; none: standalone (no gateway), start released, a release on the topic is honoured")


class ServiceSettings(ZenohSettings):
    """Base of every service's settings: the connection plus limits every skill server honours."""

    max_payload_bytes: int = Field(default=DEFAULT_MAX_PAYLOAD_BYTES, ge=1024, description="largest request decoded")
    max_items: int = Field(default=DEFAULT_MAX_ITEMS, ge=100, description="most items (array elements and map entries, "
                                                                "summed) a request may hold")
    max_depth: int = Field(default=DEFAULT_MAX_DEPTH, ge=4, le=512, description="deepest nesting of arrays and maps in a request")
    max_concurrency: int = Field(default=64, ge=1, description="skill calls (async or def) handled at once")
    max_queued: int = Field(default=64, ge=0, description="calls waiting for a slot; more are answered overloaded")
    worker_threads: int = Field(default=4, ge=1, description="threads for blocking (def) skill handlers")

    @property
    def rx_max_message_bytes(self) -> int:
        return self.zenoh_max_message_bytes or self.max_payload_bytes + MESSAGE_HEADROOM_BYTES

    @classmethod
    def settings_customise_sources(
        cls, settings_cls: type[BaseSettings], init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource, dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        yaml_path = os.environ.get(CONFIG_FILE_ENV)
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        if yaml_path:
            sources.append(_YamlSource(settings_cls, Path(yaml_path)))
        return tuple(sources)


class _YamlSource(PydanticBaseSettingsSource):
    """Fields from a YAML file: top-level keys, or a section named after the service's env prefix."""

    def __init__(self, settings_cls: type[BaseSettings], path: Path) -> None:
        super().__init__(settings_cls)
        self.data = load_yaml_config(path)
        prefix = str(settings_cls.model_config.get("env_prefix", "")).lower()
        section = prefix.removeprefix("agentvln_").rstrip("_")
        if section and isinstance(self.data.get(section), dict):
            self.data = {**self.data, **self.data[section]}

    def get_field_value(self, field: Any, field_name: str) -> tuple[Any, str, bool]:
        return self.data.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return {k: v for k, v in self.data.items() if k in self.settings_cls.model_fields}


def load_yaml_config(path: Path) -> dict[str, Any]:
    """Read a config file with a clear error for a missing, unreadable or non-mapping file."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise ValueError(f"cannot read config file {path}: {exc.strerror}") from None
    try:
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise ValueError(f"config file {path} is not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"config file {path} must hold a mapping at the top level")
    return data

