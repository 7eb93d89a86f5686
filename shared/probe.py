"""A light health probe: does a skill answer ``?describe``? Exit 0 if it does, 1 if not, 2 on misuse.

    python3 -m agentvln.shared.probe perception/perceive

The compose healthchecks run this every 10 s in every container. ``agentvln skills describe`` asks
the same question but loads the whole CLI first (about 1 s of CPU a run: five services would keep
a quarter of a 2-core robot busy); this imports zenoh and the key builder only. The skill server
answers ``?describe`` on zenoh's own thread, so both probes see the same thing: the service's
session is up and its queryable declared.

The connection comes from the environment, as the containers set it: ``AGENTVLN_ZENOH_CONNECT``
(comma separated), ``AGENTVLN_ZENOH_CONFIG_FILE`` (a zenoh JSON5 file applied first: TLS, ACLs),
``AGENTVLN_NAMESPACE`` and ``AGENTVLN_ROBOT``; a YAML file (``AGENTVLN_CONFIG``) is not read.
"""

from __future__ import annotations

import json
import os
import sys

import zenoh

from agentvln.shared.keys import Keys, check_segment

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"  # the same default as shared/config.py (a test keeps them equal)
USAGE = "usage: python -m agentvln.shared.probe SERVICE/SKILL [TIMEOUT_S]"


def probe_config() -> zenoh.Config:
    """A client session to the configured routers that locks no shared memory (it sends nothing large)."""
    path = os.environ.get("AGENTVLN_ZENOH_CONFIG_FILE")
    config = zenoh.Config.from_file(path) if path else zenoh.Config()
    endpoints = [e.strip() for e in os.environ.get("AGENTVLN_ZENOH_CONNECT", DEFAULT_ROUTER).split(",") if e.strip()]
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps(endpoints))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("transport/shared_memory/enabled", "false")
    return config


def answers_describe(service: str, skill: str, timeout: float) -> bool:
    keys = Keys(os.environ.get("AGENTVLN_NAMESPACE", "agentvln"), os.environ.get("AGENTVLN_ROBOT", "robot0"))
    key = keys.skill(check_segment(service, "service"), check_segment(skill, "skill"))
    session = zenoh.open(probe_config())
    try:
        for reply in session.get(f"{key}?describe", timeout=timeout):
            if reply.ok is not None and json.loads(reply.ok.payload.to_bytes()).get("name") == skill:
                return True
        return False
    finally:
        session.close()


def main(argv: list[str]) -> int:
    if len(argv) not in (1, 2) or argv[0].count("/") != 1:
        print(USAGE, file=sys.stderr)
        return 2
    service, skill = argv[0].split("/")
    try:
        timeout = float(argv[1]) if len(argv) == 2 else 5.0
        ok = answers_describe(service, skill, timeout)
    except (ValueError, zenoh.ZError) as exc:  # a bad key segment or timeout, an unreachable router
        print(f"{argv[0]}: {exc}", file=sys.stderr)
        return 1
    if not ok:
        print(f"{argv[0]}: no describe reply", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    zenoh.init_log_from_env_or("error")
    sys.exit(main(sys.argv[1:]))
