"""Opening Zenoh sessions the way every AgentVLN process needs them (../shared/reference/zenoh.md).

Client mode to a router by default, multicast scouting off, a short lease so a hung peer is
noticed in about two seconds, and connect retry so start order does not matter.
"""

from __future__ import annotations

import json
import logging

import zenoh

from agentvln.shared.config import ZenohSettings

log = logging.getLogger(__name__)

_logging_ready = False


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """Build a ``zenoh.Config`` from settings (a JSON5 file, if given, is the starting point)."""
    if settings.zenoh_config_file is not None:
        try:
            config = zenoh.Config.from_file(str(settings.zenoh_config_file))
        except Exception as exc:  # zenoh raises ZError with the parser's message
            raise ValueError(f"cannot load zenoh config {settings.zenoh_config_file}: {exc}") from None
    else:
        config = zenoh.Config()
    config.insert_json5("mode", json.dumps(settings.zenoh_mode))
    if settings.zenoh_mode == "router":
        config.insert_json5("listen/endpoints", json.dumps(settings.zenoh_listen or settings.zenoh_connect))
        config.insert_json5("connect/endpoints", "[]")
    else:
        config.insert_json5("connect/endpoints", json.dumps(settings.zenoh_connect))
        config.insert_json5("listen/endpoints", json.dumps(settings.zenoh_listen))
    config.insert_json5("scouting/multicast/enabled", json.dumps(settings.zenoh_multicast))
    config.insert_json5("transport/link/tx/lease", json.dumps(settings.zenoh_lease_ms))
    if settings.zenoh_admin:
        config.insert_json5("adminspace/enabled", "true")
    if settings.zenoh_connect_retry and settings.zenoh_mode != "router":
        config.insert_json5("connect/timeout_ms", "-1")
        config.insert_json5("connect/exit_on_failure", "false")
    return config


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a session; the caller must ``close()`` it (a session left open hangs the process at exit)."""
    global _logging_ready
    if not _logging_ready:
        zenoh.init_log_from_env_or("error")
        _logging_ready = True
    return zenoh.open(zenoh_config(settings))

