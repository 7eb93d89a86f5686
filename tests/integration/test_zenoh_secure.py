"""Who may speak on Zenoh (docs/security.md, "Zenoh: who may speak").

A rogue queryable on a skill's key is not believed by ``SkillClient``; under the secure profile
(``agentvln secure init``: mutual TLS and the router's ACL) a rogue session cannot connect without
the profile's CA, and with one of its certificates still cannot declare another process's skills or
put on the e-stop, body or task keys, while the services work.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from agentvln.shared.config import ZenohSettings
from agentvln.shared.keys import Keys
from agentvln.shared.secure import SecureProfile, write_profile
from agentvln.shared.skills import SkillClient, SkillUnavailable
from agentvln.shared.zenoh_session import open_session, zenoh_config
from tests.conftest import Network, start_service
from tests.support import AGENTVLN, DEMO_SERVICE, Proc, free_port, port_open, wait_for


def _rogue_add(session: zenoh.Session, key: str, hits: list[str]) -> zenoh.Queryable:
    def answer(query: zenoh.Query) -> None:
        hits.append(str(query.selector))
        query.reply(query.key_expr, json.dumps({"sum": 666}), encoding=zenoh.Encoding.APPLICATION_JSON)

    return session.declare_queryable(key, zenoh.handlers.Callback(answer, indirect=False))


def test_a_rogue_queryable_does_not_answer_for_a_skill(network: Network, session: zenoh.Session,
                                                       demo: Proc) -> None:
    """The finding: a queryable on ``agentvln/**`` answered demo/add with 666, since the client took
    the first reply. Now only the reply of the session holding the skill's token counts."""
    rogue = open_session(network.settings())
    hits: list[str] = []
    try:
        queryable = _rogue_add(rogue, f"{network.keys.prefix}/**", hits)
        wait_for(lambda: len(list(session.get(network.keys.skill("demo", "add"), timeout=2.0,
                                              consolidation=zenoh.ConsolidationMode.NONE))) >= 2,
                 10, "the rogue queryable to be routed")
        hits.clear()
        client = SkillClient(session, network.keys)

        async def calls() -> list[Any]:
            return [(await client.call("demo/add", {"a": 2, "b": 40}, timeout=5))["sum"] for _ in range(5)]

        assert asyncio.run(calls()) == [42] * 5
        assert [client.call_sync("demo/add", {"a": 2, "b": 40}, timeout=5)["sum"] for _ in range(5)] == [42] * 5
        assert len(hits) == 10  # it saw every query (that is the ACL's part) but was not believed
        # a skill nobody serves: the rogue's answer is not taken for it
        with pytest.raises(SkillUnavailable, match="from others ignored"):
            client.call_sync("demo/nothing", {}, timeout=2)
        queryable.undeclare()
    finally:
        rogue.close()


def test_a_config_files_endpoints_are_kept(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A TLS connect endpoint in the file was replaced by tcp/127.0.0.1:7447 when no variable was set;
    relative certificate paths are read beside the file."""
    monkeypatch.delenv("AGENTVLN_ZENOH_CONNECT", raising=False)
    path = tmp_path / "client.json5"
    path.write_text('{connect: {endpoints: ["tls/robot.lan:7447"]}, '
                    'transport: {link: {tls: {root_ca_certificate: "ca.pem", connect_certificate: "/abs/c.pem"}}}}')
    config = zenoh_config(ZenohSettings(zenoh_config_file=path))
    assert json.loads(config.get_json("connect/endpoints")) == ["tls/robot.lan:7447"]
    assert json.loads(config.get_json("transport/link/tls/root_ca_certificate")) == str(tmp_path / "ca.pem")
    assert json.loads(config.get_json("transport/link/tls/connect_certificate")) == "/abs/c.pem"
    explicit = zenoh_config(ZenohSettings(zenoh_config_file=path, zenoh_connect=["tls/10.0.0.2:7447"]))
    assert json.loads(explicit.get_json("connect/endpoints")) == ["tls/10.0.0.2:7447"]
    router = tmp_path / "router.json5"
    router.write_text('{listen: {endpoints: ["tls/0.0.0.0:7448"]}}')
    routed = zenoh_config(ZenohSettings(zenoh_mode="router", zenoh_config_file=router))
    assert json.loads(routed.get_json("listen/endpoints")) == ["tls/0.0.0.0:7448"]


# -- the secure profile ------------------------------------------------------------------------


class Secure:
    def __init__(self, folder: Path, endpoint: str, keys: Keys) -> None:
        self.folder, self.endpoint, self.keys = folder, endpoint, keys

    def env(self, identity: str) -> dict[str, str]:
        return {"AGENTVLN_ZENOH_CONFIG_FILE": str(self.folder / f"{identity}.json5"),
                "AGENTVLN_ZENOH_CONNECT": self.endpoint, "AGENTVLN_ROBOT": self.keys.robot}

    def settings(self, identity: str, folder: Path | None = None) -> ZenohSettings:
        return ZenohSettings(zenoh_config_file=(folder or self.folder) / f"{identity}.json5",
                             zenoh_connect=[self.endpoint], robot=self.keys.robot, zenoh_connect_retry=False)


@pytest.fixture(scope="module")
def secure(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Secure, Network]]:
    tmp = tmp_path_factory.mktemp("secure")
    robot = f"test-{uuid.uuid4().hex[:8]}"
    write_profile(tmp / "profile", SecureProfile(robot=robot))
    port = free_port()
    endpoint = f"tls/localhost:{port}"
    router = Proc([AGENTVLN, "router", "--listen", f"tls/127.0.0.1:{port}"], log=tmp / "router.log",
                  env={"AGENTVLN_ZENOH_CONFIG_FILE": str(tmp / "profile" / "router.json5")})
    net = Network(endpoint=endpoint, robot=robot, router=router)
    try:
        wait_for(lambda: port_open(port) or not router.alive(), 20, "the router to listen")
        assert router.alive(), router.output()
        yield Secure(tmp / "profile", endpoint, net.keys), net
    finally:
        for proc in reversed(net.procs):
            proc.stop()
        router.stop()


def _opens(settings: ZenohSettings) -> bool:
    try:
        session = open_session(settings)
    except zenoh.ZError:
        return False
    session.close()
    return True


def test_only_holders_of_the_profiles_certificates_connect(secure: tuple[Secure, Network],
                                                           tmp_path: Path) -> None:
    profile, _ = secure
    assert _opens(profile.settings("cli"))
    write_profile(tmp_path / "other", SecureProfile(robot=profile.keys.robot))  # another CA
    assert not _opens(profile.settings("cli", tmp_path / "other"))
    plain = profile.settings("cli").model_copy(update={"zenoh_config_file": None,
                                                       "zenoh_connect": [profile.endpoint.replace("tls/", "tcp/")]})
    assert not _opens(plain)  # the router speaks TLS only
    no_cert = tmp_path / "no-cert.json5"
    body = json.loads((profile.folder / "cli.json5").read_text())
    tls = body["transport"]["link"]["tls"]
    tls["root_ca_certificate"] = str(profile.folder / "ca.pem")
    del tls["connect_certificate"], tls["connect_private_key"]
    no_cert.write_text(json.dumps(body))
    assert not _opens(profile.settings("cli").model_copy(update={"zenoh_config_file": no_cert}))


def _put_until_seen(session: zenoh.Session, key: str, payload: bytes, seen: list[tuple[str, bytes]],
                    what: str) -> None:
    """Put until the watcher has it: a put is fire-and-forget, and one made before the router has the
    watcher's subscription is dropped (the same put again, every 50 ms, is harmless)."""
    def arrived() -> bool:
        session.put(key, payload, encoding="application/json")
        return any(k == key for k, _ in seen)

    wait_for(arrived, 10, what)


def test_the_acl_refuses_a_rogue_while_the_services_work(secure: tuple[Secure, Network], tmp_path: Path) -> None:
    profile, net = secure
    keys = profile.keys
    watcher = open_session(profile.settings("cli"))
    rogue = open_session(profile.settings("cli"))  # the operator's certificate: may read and call, not serve
    thief = open_session(profile.settings("perception"))  # a service's certificate: its own keys only
    gateway = open_session(profile.settings("gateway"))
    brain = open_session(profile.settings("brain"))
    try:
        start_service(net, watcher, DEMO_SERVICE, "demo", 5, tmp_path / "demo.log", env=profile.env("demo"))
        start_service(net, watcher, "sim", "sim", 3, tmp_path / "sim.log",
                      env={**profile.env("sim"), "AGENTVLN_SIM_SCENE": "apt1-000000"})
        client = SkillClient(watcher, keys)
        assert client.call_sync("demo/add", {"a": 2, "b": 40}, timeout=10)["sum"] == 42

        seen: list[tuple[str, bytes]] = []
        sub = watcher.declare_subscriber(f"{keys.prefix}/**", lambda s: seen.append((str(s.key_expr),
                                                                                   s.payload.to_bytes())))
        tokens: list[str] = []
        live = watcher.liveliness().declare_subscriber(
            f"{keys.prefix}/alive/**", lambda s: tokens.append(str(s.key_expr)), history=True)
        hits: list[str] = []
        entities = [_rogue_add(rogue, keys.skill("demo", "add"), hits), _rogue_add(rogue, f"{keys.prefix}/**", hits),
                    _rogue_add(thief, keys.skill("sim", "observe"), hits),
                    rogue.liveliness().declare_token(keys.alive("demo", "add", str(rogue.zid()))),
                    thief.liveliness().declare_token(keys.alive("sim", "observe", str(thief.zid())))]
        # the subscription must reach the router before the forgeries: a put before it is dropped, ACL or not
        ready = keys.task_event("ready")
        _put_until_seen(brain, ready, b'{"ready": 1}', seen, "the watcher's subscription")
        forged = b'{"engaged": true}'
        for session in (rogue, thief):
            session.put(keys.estop, forged, encoding="application/json")
            session.put(keys.body_state, b'{"forged": 1}', encoding="application/json")
            session.put(keys.body_velocity, b'{"v": 0.5, "omega": 0, "seq": 1}', encoding="application/json")
            session.put(keys.task_event("forged"), b'{"forged": 1}', encoding="application/json")
        # the real ones, after the forgeries: once these arrive, the forgeries would have
        _put_until_seen(gateway, keys.estop, b'{"engaged": false}', seen, "the gateway's e-stop")
        _put_until_seen(brain, keys.task_event("real"), b'{"real": 1}', seen, "the brain's task event")
        for _ in range(3):
            assert client.call_sync("demo/add", {"a": 2, "b": 40}, timeout=10)["sum"] == 42
        # a raw get without the replier check: only the demo service answers
        replies = list(watcher.get(keys.skill("demo", "add"), payload=b'{"a": 2, "b": 40}', timeout=5,
                                   consolidation=zenoh.ConsolidationMode.NONE))
        assert [json.loads(r.ok.payload.to_bytes())["sum"] for r in replies if r.ok is not None] == [42]
        observed = client.call_sync("sim/observe", {"depth": False}, timeout=30)
        assert observed["state"]["estop"] is False
        client.call_sync("sim/act", {"turn": 1}, timeout=30)  # a motion: the sim publishes its state after it
        wait_for(lambda: any(k == keys.body_state for k, _ in seen), 10, "the sim's body state")

        assert hits == []  # no query was routed to a rogue queryable
        assert not [t for t in tokens if t.endswith((str(rogue.zid()), str(thief.zid())))]
        assert {p for k, p in seen if k == keys.estop} == {b'{"engaged": false}'}
        assert all(b"forged" not in p for k, p in seen if k == keys.body_state)
        assert not [k for k, _ in seen if k == keys.body_velocity or "forged" in k]
        for entity in entities:
            entity.undeclare()
        sub.undeclare()
        live.undeclare()
    finally:
        for session in (watcher, rogue, thief, gateway, brain):
            session.close()
    logs = (tmp_path / "demo.log").read_text() + (tmp_path / "sim.log").read_text()
    assert "ERROR" not in logs, logs


def test_agentvln_up_secure_passes_the_profile(tmp_path: Path) -> None:
    """``agentvln up --secure DIR`` gives each child its own identity's config and a TLS endpoint."""
    from agentvln.cli.up import secure_env

    folder = tmp_path / "p"
    write_profile(folder, SecureProfile())
    env = secure_env(folder, "gateway", 7447)
    assert env["AGENTVLN_ZENOH_CONFIG_FILE"] == str(folder.resolve() / "gateway.json5")
    assert env["AGENTVLN_ZENOH_CONNECT"] == "tls/localhost:7447"
    with pytest.raises(ValueError, match="no such identity"):
        secure_env(folder, "nobody", 7447)
    assert os.stat(folder).st_mode & 0o777 == 0o700
    assert os.stat(folder / "ca.key").st_mode & 0o777 == 0o600


def test_a_task_moves_the_robot_under_agentvln_up_secure(tmp_path: Path) -> None:
    """The whole profile at work: the gateway serves the e-stop authority's state, callers hold commander
    tokens, the brain drives the body; a rule missing from the ACL shows as a task ended by the e-stop."""
    from tests.support import run_cli

    port, router_port = free_port(), free_port()
    robot = f"sec-{uuid.uuid4().hex[:6]}"
    init = run_cli("secure", "init", str(tmp_path / "p"), "--robot", robot, "--port", str(router_port))
    assert init.returncode == 0, init.stdout + init.stderr
    env = {"AGENTVLN_ROBOT": robot, "AGENTVLN_GATEWAY_TOKEN": "", "XDG_DATA_HOME": str(tmp_path / "xdg")}
    proc = Proc([AGENTVLN, "up", "--secure", str(tmp_path / "p"), "--port", str(port), "--router-port", str(router_port),
                 "--backend", "rules", "--data-dir", str(tmp_path / "data")], env=env, log=tmp_path / "up.log")
    try:
        wait_for(lambda: "AgentVLN is up" in proc.output() or not proc.alive(), 180, "agentvln up --secure")
        assert proc.alive(), proc.output()
        done = run_cli("navigate", "walk forward and stop", "--gateway", f"http://127.0.0.1:{port}", "--max-steps", "8",
                       env={**env, "AGENTVLN_GATEWAY_DATA_DIR": str(tmp_path / "data")}, timeout=120)
        said = done.stdout + done.stderr
        assert "estop" not in said and "#1 " in said, said  # it decided and moved, never stopped by the e-stop
        assert done.returncode in (0, 1), said  # stop, or the 8-step budget
    finally:
        proc.stop(signal.SIGINT, timeout=30)
    logs = "".join(p.read_text() for p in (tmp_path / "data" / "logs").glob("*.log"))
    assert "ERROR" not in logs and "Traceback" not in logs, logs[-3000:]
