"""``agentvln secure init DIR``: the secure Zenoh profile (mutual TLS and the router's ACL) in one folder.

docs/security.md ("Zenoh: who may speak") says what it allows; ``agentvln up --secure DIR``,
``docker-compose.secure.yml`` and the Go2 deployment use the folder it writes.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from agentvln.cli.common import err_console, fail, out_console

app = typer.Typer(help="The secure Zenoh profile: certificates, the router's access control, client configs.",
                  no_args_is_help=True)


@app.command("init")
def init(
    folder: Annotated[Path, typer.Argument(help="where to write it (created 0700)")],
    robot: Annotated[str | None, typer.Option(help="robot id [env AGENTVLN_ROBOT, default robot0]")] = None,
    namespace: Annotated[str | None, typer.Option(help="key namespace [env AGENTVLN_NAMESPACE, default agentvln]")]
    = None,
    host: Annotated[list[str] | None, typer.Option(
        "--host", help="a name or address clients reach the router by, for its certificate (repeat; "
                       "localhost, 127.0.0.1 and router are always in)")] = None,
    port: Annotated[int, typer.Option(min=1, max=65535, help="the router's TLS port")] = 7447,
    ros_namespace: Annotated[str, typer.Option(help="the ROS bridge's namespace (-n), if it has one")] = "",
    days: Annotated[int, typer.Option(min=1, max=3650, help="how long the certificates are valid")] = 825,
    force: Annotated[bool, typer.Option(help="replace a profile already in the folder (new CA: "
                                              "every process needs the new files)")] = False,
) -> None:
    """Write a CA, a certificate per process, the router's config with its ACL, and one client config each."""
    from pydantic import ValidationError

    from agentvln.shared.secure import BridgeTopics, SecureProfile, write_profile

    hosts = ["localhost", "127.0.0.1", "router", *(h for h in host or [] if h)]
    try:
        profile = SecureProfile(namespace=namespace or os.environ.get("AGENTVLN_NAMESPACE", "agentvln"),
                                robot=robot or os.environ.get("AGENTVLN_ROBOT", "robot0"),
                                hosts=list(dict.fromkeys(hosts)), listen=f"tls/0.0.0.0:{port}",
                                connect=f"tls/localhost:{port}", days=days,
                                bridge=BridgeTopics(namespace=ros_namespace))
        profile.keys  # noqa: B018 - checks the namespace and robot as key segments
        written = write_profile(folder, profile, force=force)
    except (ValueError, ValidationError) as exc:
        fail(f"bad profile: {exc}", code=2)
    except FileExistsError as exc:
        fail(str(exc), code=2)
    except OSError as exc:
        fail(f"cannot write {folder}: {exc.strerror or exc}", code=1)
    err_console.print(f"wrote {len(written)} files to {folder} (keys 0600; keep ca.key offline once every "
                      "certificate you need is issued)", highlight=False)
    out_console.print(f"router:   AGENTVLN_ZENOH_CONFIG_FILE={folder}/router.json5 agentvln router", soft_wrap=True)
    out_console.print(f"services: AGENTVLN_ZENOH_CONFIG_FILE={folder}/<service>.json5 agentvln serve <service>",
                      soft_wrap=True)
    out_console.print(f"CLIs:     AGENTVLN_ZENOH_CONFIG_FILE={folder}/cli.json5 agentvln skills list", soft_wrap=True)
    out_console.print(f"all:      agentvln up --secure {folder}", soft_wrap=True)
