"""Settings from env vars and YAML, and the key expressions of docs/architecture.md."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic_settings import SettingsConfigDict

from agentvln.shared.config import ServiceSettings, ZenohSettings
from agentvln.shared.keys import Keys


class DemoSettings(ServiceSettings):
    model_config = SettingsConfigDict(env_prefix="AGENTVLN_DEMO_", extra="ignore", populate_by_name=True)
    k: int = 5


def test_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    for var in ("AGENTVLN_ZENOH_CONNECT", "AGENTVLN_ROBOT", "AGENTVLN_NAMESPACE", "AGENTVLN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    s = ZenohSettings()
    assert s.zenoh_connect == ["tcp/127.0.0.1:7447"] and s.zenoh_mode == "client"
    assert not s.zenoh_multicast and s.keys == Keys("agentvln", "robot0")


def test_env_vars(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("AGENTVLN_ZENOH_CONNECT", "tcp/10.0.0.2:7447, tcp/10.0.0.3:7447")
    monkeypatch.setenv("AGENTVLN_ROBOT", "go2")
    monkeypatch.setenv("AGENTVLN_DEMO_K", "9")
    s = DemoSettings()
    assert s.zenoh_connect == ["tcp/10.0.0.2:7447", "tcp/10.0.0.3:7447"]
    assert s.robot == "go2" and s.k == 9


def test_yaml_file_with_env_override(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    config = tmp_path / "agentvln.yaml"
    config.write_text("robot: from-yaml\nnamespace: lab\ndemo:\n  k: 11\n  max_concurrency: 3\n")
    monkeypatch.setenv("AGENTVLN_CONFIG", str(config))
    monkeypatch.delenv("AGENTVLN_ROBOT", raising=False)
    s = DemoSettings()
    assert (s.robot, s.namespace, s.k, s.max_concurrency) == ("from-yaml", "lab", 11, 3)
    monkeypatch.setenv("AGENTVLN_ROBOT", "from-env")
    assert DemoSettings().robot == "from-env"


@pytest.mark.parametrize(("text", "message"), [("- a\n- b\n", "mapping"), ("a: [", "not valid YAML")])
def test_bad_yaml_is_a_clear_error(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, text: str, message: str) -> None:
    config = tmp_path / "bad.yaml"
    config.write_text(text)
    monkeypatch.setenv("AGENTVLN_CONFIG", str(config))
    with pytest.raises(ValueError, match=message):
        DemoSettings()


def test_missing_yaml_is_a_clear_error(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("AGENTVLN_CONFIG", str(tmp_path / "nope.yaml"))
    with pytest.raises(ValueError, match="cannot read config file"):
        DemoSettings()


@pytest.mark.parametrize("robot", ["", "a/b", "robot*", "r?x", "has space"])
def test_robot_ids_must_be_key_safe(monkeypatch: pytest.MonkeyPatch, robot: str) -> None:
    monkeypatch.setenv("AGENTVLN_ROBOT", robot)
    with pytest.raises(ValueError):
        ZenohSettings()


def test_keys_follow_the_design() -> None:
    keys = Keys("agentvln", "robot0")
    assert keys.skill("perception", "measure") == "agentvln/robot0/skill/perception/measure"
    assert keys.alive("planner", "navigate", "ab12") == "agentvln/robot0/alive/planner/navigate/ab12"
    assert keys.alive_holders("planner", "navigate") == "agentvln/robot0/alive/planner/navigate/*"
    assert keys.rgbd == "agentvln/robot0/sensor/rgbd"
    assert keys.body_state == "agentvln/robot0/body/state"
    assert keys.estop == "agentvln/robot0/safety/estop"
    assert keys.task_event("t-1") == "agentvln/robot0/task/t-1/event"
    assert keys.parse_alive("agentvln/robot0/alive/sim/reset/ab12") == ("sim", "reset", "ab12")
    assert keys.parse_alive("agentvln/robot0/alive/sim/reset") is None  # a token without its holder's zid
    assert keys.parse_alive("agentvln/robot1/alive/sim/reset/ab12") is None
    assert keys.parse_skill("agentvln/robot0/skill/sim/reset") == ("sim", "reset")
    with pytest.raises(ValueError):
        keys.task_event("../x")


def test_a_router_connects_to_the_routers_it_is_given(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """A router connected to nobody before (its connect endpoints were always emptied): a multi-host
    deployment's second router could not join the first (docs/deployment.md, "Two hosts")."""
    import json

    from agentvln.shared.zenoh_session import zenoh_config

    for var in ("AGENTVLN_ZENOH_CONNECT", "AGENTVLN_ZENOH_ROUTER_CONNECT", "AGENTVLN_CONFIG"):
        monkeypatch.delenv(var, raising=False)

    def connects(settings: ZenohSettings) -> list[str]:
        return json.loads(zenoh_config(settings).get_json("connect/endpoints"))

    assert connects(ZenohSettings(zenoh_mode="router")) == []
    monkeypatch.setenv("AGENTVLN_ZENOH_ROUTER_CONNECT", "tcp/10.0.0.2:7447, tcp/10.0.0.3:7447")
    assert connects(ZenohSettings(zenoh_mode="router")) == ["tcp/10.0.0.2:7447", "tcp/10.0.0.3:7447"]
    assert connects(ZenohSettings(zenoh_mode="client")) == ["tcp/127.0.0.1:7447"]  # clients: zenoh_connect only
    monkeypatch.delenv("AGENTVLN_ZENOH_ROUTER_CONNECT")
    path = tmp_path / "router.json5"
    path.write_text('{connect: {endpoints: ["tcp/jetson.lan:7447"]}}')
    assert connects(ZenohSettings(zenoh_mode="router", zenoh_config_file=path)) == ["tcp/jetson.lan:7447"]
    assert connects(ZenohSettings(zenoh_mode="router", zenoh_config_file=path,
                                  zenoh_router_connect=["tcp/10.0.0.9:7447"])) == ["tcp/10.0.0.9:7447"]
