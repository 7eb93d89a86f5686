"""Opening Zenoh sessions the way every AgentVLN process needs them (docs/skill-protocol.md).

Client mode to a router by default, multicast scouting off, a short lease so a hung peer is
noticed in about two seconds, and connect retry so start order does not matter. ``outgoing``
turns an encoded message into the payload to send (large ones staged in shared memory).
"""

from __future__ import annotations

import functools
import json
import logging
import resource
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh
from agentvln.shared.config import ZenohSettings
from agentvln.shared.msgpack_fast import Packed

log = logging.getLogger(__name__)

_logging_ready = False


TLS_FILES = ("root_ca_certificate", "listen_certificate", "listen_private_key", "connect_certificate",
             "connect_private_key")
"""The ``transport/link/tls`` settings that name files: relative ones are read beside the config file."""


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """Build a ``zenoh.Config`` from settings (a JSON5 file, if given, is the starting point).

    A file's own endpoints stand unless ``zenoh_connect`` / ``zenoh_listen`` were set explicitly
    (by variable, YAML or code): a TLS endpoint in the file is not replaced by the tcp default.
    """
    from_file = settings.zenoh_config_file is not None
    if settings.zenoh_config_file is not None:
        try:
            config = zenoh.Config.from_file(str(settings.zenoh_config_file))
        except Exception as exc:  # zenoh raises ZError with the parser's message
            raise ValueError(f"cannot load zenoh config {settings.zenoh_config_file}: {exc}") from None
        _resolve_tls_files(config, settings.zenoh_config_file.parent)
    else:
        config = zenoh.Config()
    config.insert_json5("mode", json.dumps(settings.zenoh_mode))
    connect = settings.zenoh_connect if not from_file or "zenoh_connect" in settings.model_fields_set else None
    listen = settings.zenoh_listen if not from_file or "zenoh_listen" in settings.model_fields_set else None
    if settings.zenoh_mode == "router":
        if listen or connect is not None:
            config.insert_json5("listen/endpoints", json.dumps(listen or connect))
        # a router connects only to other routers: the file's list, unless they were set explicitly
        if not from_file or "zenoh_router_connect" in settings.model_fields_set:
            config.insert_json5("connect/endpoints", json.dumps(settings.zenoh_router_connect))
    else:
        if connect is not None:
            config.insert_json5("connect/endpoints", json.dumps(connect))
        if listen is not None:
            config.insert_json5("listen/endpoints", json.dumps(listen))
    config.insert_json5("scouting/multicast/enabled", json.dumps(settings.zenoh_multicast))
    config.insert_json5("transport/link/tx/lease", json.dumps(settings.zenoh_lease_ms))
    # zenoh reassembles a fragmented message up to this size and drops a larger one unread (the
    # session lives on); its default is 1 GiB. Messages through shared memory are not bounded
    # here: the skill server checks their size before it copies them.
    config.insert_json5("transport/link/rx/max_message_size", json.dumps(settings.rx_max_message_bytes))
    if not shm_enabled(settings):
        config.insert_json5("transport/shared_memory/enabled", "false")
    if settings.zenoh_admin:
        config.insert_json5("adminspace/enabled", "true")
    if settings.zenoh_connect_retry and settings.zenoh_mode != "router":
        config.insert_json5("connect/timeout_ms", "-1")
        config.insert_json5("connect/exit_on_failure", "false")
    return config


def _resolve_tls_files(config: zenoh.Config, folder: Path) -> None:
    for name in TLS_FILES:
        value = json.loads(config.get_json(f"transport/link/tls/{name}"))
        if isinstance(value, str) and value and not Path(value).is_absolute():
            config.insert_json5(f"transport/link/tls/{name}", json.dumps(str((folder / value).resolve())))


def endpoints(settings: ZenohSettings) -> list[str]:
    """The endpoints this process connects to (or, a router, listens on), for messages."""
    config = zenoh_config(settings)
    key = "listen/endpoints" if settings.zenoh_mode == "router" else "connect/endpoints"
    value = json.loads(config.get_json(key))
    if isinstance(value, dict):  # zenoh's per-mode form {router: [...], peer: [...], client: [...]}
        value = value.get(settings.zenoh_mode, [])
    return [str(v) for v in value] if isinstance(value, list) else []


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a session; the caller must ``close()`` it (a session left open hangs the process at exit)."""
    global _logging_ready
    if not _logging_ready:
        zenoh.init_log_from_env_or("error")
        _logging_ready = True
    config = zenoh_config(settings)
    _staging.enabled = shm_enabled(settings)
    return zenoh.open(config)


# -- shared memory and the memory-lock limit -------------------------------------------------

SHM_TRANSPORT_POOL_BYTES = 16 * 1024 * 1024
"""zenoh's own pool for large messages (``transport/shared_memory/transport_optimization``)."""
SHM_LOCK_MARGIN_BYTES = 1024 * 1024
"""What zenoh's metadata segments lock besides the pools (12 KiB each, a few per process)."""
_CAP_IPC_LOCK = 14


def memlock_budget_bytes() -> int | None:
    """How much memory this process may lock (None: no limit), after raising the soft limit to the
    hard one. zenoh ``mlock``s every shared-memory segment it creates, so this caps its pools:
    Docker's default limit (8 MiB) is below one pool, and a process over it gets ENOMEM."""
    if _has_capability(_CAP_IPC_LOCK):
        return None
    soft, hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if soft != hard:
        try:
            resource.setrlimit(resource.RLIMIT_MEMLOCK, (hard, hard))
            soft = hard
        except (ValueError, OSError):
            pass
    return None if soft == resource.RLIM_INFINITY else soft


def _has_capability(bit: int) -> bool:
    try:
        for line in open("/proc/self/status", encoding="ascii"):
            if line.startswith("CapEff:"):
                return bool(int(line.split()[1], 16) >> bit & 1)
    except (OSError, ValueError):
        pass
    return False


def shm_enabled(settings: ZenohSettings) -> bool:
    """Whether this process uses zenoh shared memory (``zenoh_shm``: on, off, or auto by the lock
    limit). Auto turns it off, with one warning, instead of letting zenoh fail to create its
    pools (an ERROR per connection, and no shared memory anyway)."""
    if settings.zenoh_shm != "auto":
        return settings.zenoh_shm == "on"
    return _shm_fits()


@functools.cache
def _shm_fits() -> bool:
    """Decided once a process: the limit does not change under it."""
    budget = memlock_budget_bytes()
    needed = SHM_TRANSPORT_POOL_BYTES + SHM_POOL_BYTES + SHM_LOCK_MARGIN_BYTES
    if budget is not None and budget < needed:
        log.warning(
            "zenoh shared memory off: this process may lock %.0f MiB of memory (RLIMIT_MEMLOCK) and "
            "zenoh's pools need %.0f MiB; large messages are copied through the network stack. "
            "Raise the memlock limit (compose: AGENTVLN_MEMLOCK=-1; systemd: LimitMEMLOCK=infinity) "
            "or set AGENTVLN_ZENOH_SHM=off to silence this", budget / 2**20, needed / 2**20)
        return False
    return True


def subscribe_velocity(session: zenoh.Session, key: str, on_command: Callable[[Any], None]) -> zenoh.Subscriber:
    """Call ``on_command(VelocityCommand)`` for each valid velocity command on ``key``, on zenoh's thread.

    Anyone on the network can put there: a malformed or non-finite command is dropped with a
    warning (at most one a second, so a flood cannot fill the log) and never reaches the body.
    """
    from pydantic import ValidationError

    from agentvln.shared.contracts.body import VelocityCommand

    warned = [0.0]

    def on_sample(sample: zenoh.Sample) -> None:
        try:
            command = VelocityCommand.model_validate_json(sample.payload.to_bytes())
        except (ValidationError, ValueError) as exc:
            if time.monotonic() - warned[0] >= 1.0:
                warned[0] = time.monotonic()
                log.warning("ignoring a malformed velocity command on %s: %s", sample.key_expr, str(exc)[:200])
            return
        on_command(command)

    return session.declare_subscriber(key, zenoh.handlers.Callback(on_sample, indirect=False))


# -- outgoing payloads -----------------------------------------------------------------------

SHM_MIN_BYTES = 64 * 1024
"""Payloads at least this large are staged in shared memory by the sender (see ``outgoing``)."""
SHM_POOL_BYTES = 16 * 1024 * 1024
"""Size of the process's staging pool; a payload that does not fit goes as plain bytes."""
_SCRATCH_MAX_BYTES = 16 * 1024 * 1024  # larger messages use a one-off buffer, not a kept one


class _Staging:
    """A process-wide zenoh shared-memory pool and a per-thread scratch buffer.

    zenoh-python 1.10 copies a ``bytes`` payload into a ``ZBytes`` and then, for large messages to
    a peer on the same host, once more into its own shared memory. Writing the message once into a
    reused scratch buffer and once into a shared-memory buffer we allocate saves one copy of the
    payload and the fresh allocations, and zenoh sends the buffer as it is (to a remote peer it
    copies it onto the wire, as it would any payload).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._provider: Any = None
        self._broken = False
        self._local = threading.local()
        self.enabled = True

    def provider(self) -> Any:
        if not self.enabled:
            return None
        if self._provider is None and not self._broken:
            with self._lock:
                if self._provider is None and not self._broken:
                    try:
                        from zenoh import shm

                        self._policy = shm.GarbageCollect()  # never blocks: a full pool means plain bytes
                        self._provider = shm.ShmProvider.default_backend(SHM_POOL_BYTES)
                    except Exception as exc:  # no /dev/shm, a build without SHM, ...
                        self._broken = True
                        log.warning("no shared memory for large payloads (%s): sending them as bytes", exc)
        return self._provider

    def scratch(self, nbytes: int) -> bytearray:
        """This thread's scratch buffer, exactly ``nbytes`` long (ZShmMut takes whole bytearrays only)."""
        if nbytes > _SCRATCH_MAX_BYTES:
            return bytearray(nbytes)
        buf: bytearray | None = getattr(self._local, "buf", None)
        if buf is None or not nbytes // 2 < len(buf) < nbytes * 2:
            buf = self._local.buf = bytearray(nbytes)
        elif len(buf) > nbytes:
            del buf[nbytes:]  # keeps its allocation: messages of one kind differ by a few bytes
        elif len(buf) < nbytes:
            buf.extend(bytes(nbytes - len(buf)))
        return buf

    def stage(self, message: Packed) -> zenoh.ZBytes | None:
        provider = self.provider()
        if provider is None:
            return None
        try:
            shm_buf = provider.alloc(message.nbytes, self._policy)
        except Exception:  # the pool is full (receivers still hold buffers): zenoh copies instead
            return None
        scratch = self.scratch(message.nbytes)
        message.write_into(scratch)
        shm_buf[0:message.nbytes] = scratch  # ZShmMut only takes bytes / bytearray in zenoh-python 1.10
        return zenoh.ZBytes(shm_buf)


_staging = _Staging()


def outgoing(message: Packed | bytes) -> bytes | bytearray | zenoh.ZBytes:
    """The payload to hand zenoh for an encoded message: small ones as bytes, large ones staged
    in shared memory when there is room (fewer copies on the same host)."""
    if isinstance(message, (bytes, bytearray)):
        return message
    if message.nbytes >= SHM_MIN_BYTES:
        staged = _staging.stage(message)
        if staged is not None:
            return staged
    return message.join()
