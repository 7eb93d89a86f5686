"""The secure Zenoh profile: a CA, one certificate per process, and the configs that use them.

``agentvln secure init DIR`` writes it (docs/security.md, "Zenoh: who may speak"). Every link is
mutual TLS to one router; the router's access control names each process by its certificate's
common name and lets it declare, reply and put only on its own keys. Everyone with a certificate of
this CA may subscribe and query (the operator's CLIs included); nobody else can connect at all.

Cert paths in the configs are file names relative to the config file: ``zenoh_config`` resolves them
against the file's folder, and zenohd or the ROS bridge read them from their working directory
(compose sets it to the mounted folder).
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field

from agentvln.shared.keys import Keys, check_segment

ROUTER = "router"
CLI = "cli"
ROS_BRIDGE = "ros-bridge"
SERVING = ("sim", "robot", "replay", "perception", "planner", "brain", "demo")
"""Identities that serve skills: each may declare the queryables and liveliness tokens of its own
service name (``skill/<name>/**``, ``alive/<name>/**``), reply there and publish its progress."""
BODY_TOPICS = ("body/state", "body/command", "sensor/rgbd")
PUTS: dict[str, tuple[str, ...]] = {
    "sim": BODY_TOPICS,
    "robot": BODY_TOPICS,
    "replay": BODY_TOPICS,
    "perception": ("perception/candidates",),
    "planner": ("body/velocity", "safety/estop"),  # planner/stop latches the e-stop
    "brain": ("task/*/event",),
    "gateway": ("safety/estop",),
}
"""Keys under ``<ns>/<robot>/`` each identity may put (and delete) on."""
IDENTITIES = (*SERVING, "gateway", CLI, ROS_BRIDGE)
READ_MESSAGES = ("declare_subscriber", "query", "liveliness_query", "declare_liveliness_subscriber")
ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")
TLS = "transport/link/tls"


class BridgeTopics(BaseModel):
    """What the ROS 2 bridge routes: the robot body's topics and nothing else (services/robot)."""

    namespace: str = Field(default="", description="the bridge's ROS namespace (-n), '' for none")
    into_zenoh: list[str] = Field(default_factory=lambda: [
        "/rtabmap/odom", "/rtabmap/localization_pose", "/camera/camera/color/image_raw",
        "/camera/camera/aligned_depth_to_color/image_raw", "/camera/camera/color/camera_info"],
        description="ROS publishers the body reads (odometry, map pose, camera topics)")
    from_zenoh: list[str] = Field(default_factory=lambda: ["/cmd_vel"],
                                  description="ROS subscribers the body drives (velocity)")

    def key(self, topic: str) -> str:
        """The bridge's key for a topic: the leading '/' dropped, its namespace prefixed."""
        namespace = self.namespace.strip("/")
        name = topic.lstrip("/")
        return f"{namespace}/{name}" if namespace else name


class SecureProfile(BaseModel):
    """Everything ``agentvln secure init`` needs to write a profile."""

    namespace: str = "agentvln"
    robot: str = "robot0"
    hosts: list[str] = Field(default_factory=lambda: ["localhost", "127.0.0.1", "router"],
                             description="names and addresses clients reach the router by (its certificate's)")
    listen: str = "tls/0.0.0.0:7447"
    connect: str = "tls/localhost:7447"
    days: int = Field(default=825, ge=1, le=3650)
    bridge: BridgeTopics = Field(default_factory=BridgeTopics)

    @property
    def keys(self) -> Keys:
        return Keys(self.namespace, self.robot)


def acl(profile: SecureProfile) -> dict[str, Any]:
    """The router's ``access_control``: deny unless a rule allows it (an explicit deny wins)."""
    prefix = profile.keys.prefix
    rules: list[dict[str, Any]] = [
        {"id": "read", "permission": "allow", "flows": ["ingress"], "messages": list(READ_MESSAGES),
         "key_exprs": ["**"]},
        # what the router forwards to a process: only what it subscribed to, queried or declared,
        # and only declarations and data the ingress rules let in
        {"id": "deliver", "permission": "allow", "flows": ["egress"], "messages": list(ALL_MESSAGES),
         "key_exprs": ["**"]},
    ]
    # any caller may hold a commander token: a planning skill it calls stops when that token goes
    # (shared/skills/commanders.py); holding one keeps alive only the motions that name it
    rules.append({"id": "commander", "permission": "allow", "flows": ["ingress"], "messages": ["liveliness_token"],
                  "key_exprs": [f"{prefix}/commander/*"]})
    subjects: list[dict[str, Any]] = [{"id": "anyone", "cert_common_names": list(IDENTITIES)}]
    policies: list[dict[str, Any]] = [{"id": "anyone", "rules": ["read", "deliver", "commander"],
                                       "subjects": ["anyone"]}]
    for name in (*SERVING, "gateway"):
        own: list[str] = []
        if name in SERVING:
            rules.append({"id": f"{name}-serve", "permission": "allow", "flows": ["ingress"],
                          "messages": ["declare_queryable", "liveliness_token", "reply"],
                          "key_exprs": [f"{prefix}/skill/{name}/**", f"{prefix}/alive/{name}/**"]})
            own.append(f"{name}-serve")
        if name == "gateway":  # the e-stop's authority: the latched state bodies and the planner check
            # (one gateway serves every robot of its namespace: it declares the queryable for all of them)
            rules.append({"id": "gateway-authority", "permission": "allow", "flows": ["ingress"],
                          "messages": ["declare_queryable", "reply"],
                          "key_exprs": [f"{profile.namespace}/*/safety/estop/state"]})
            own.append("gateway-authority")
        puts = [f"{prefix}/{topic}" for topic in PUTS.get(name, ())]
        if name in SERVING:
            puts.append(f"{prefix}/progress/{name}/**")
        if name == "robot":
            puts += [profile.bridge.key(topic) for topic in profile.bridge.from_zenoh]  # cmd_vel: the body alone
        if puts:
            rules.append({"id": f"{name}-put", "permission": "allow", "flows": ["ingress"],
                          "messages": ["put", "delete"], "key_exprs": puts})
            own.append(f"{name}-put")
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"id": name, "rules": own, "subjects": [name]})
    # the bridge: the ROS topics the body reads, and its own admin space and discovery tokens
    rules.append({"id": "bridge-put", "permission": "allow", "flows": ["ingress"], "messages": ["put", "delete"],
                  "key_exprs": [profile.bridge.key(topic) for topic in profile.bridge.into_zenoh]})
    rules.append({"id": "bridge-admin", "permission": "allow", "flows": ["ingress"],
                  "messages": ["declare_queryable", "reply", "liveliness_token", "put", "delete"],
                  "key_exprs": ["@/**"]})
    subjects.append({"id": ROS_BRIDGE, "cert_common_names": [ROS_BRIDGE]})
    policies.append({"id": ROS_BRIDGE, "rules": ["bridge-put", "bridge-admin"], "subjects": [ROS_BRIDGE]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def router_config(profile: SecureProfile) -> dict[str, Any]:
    return {
        "mode": "router",
        "listen": {"endpoints": [profile.listen]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"protocols": ["tls"], "tls": {
            "root_ca_certificate": "ca.pem", "listen_certificate": "router.pem",
            "listen_private_key": "router.key", "enable_mtls": True}}},
        "access_control": acl(profile),
    }


def client_config(profile: SecureProfile, name: str) -> dict[str, Any]:
    """A client of the router with ``name``'s certificate; ``AGENTVLN_ZENOH_CONNECT`` may override the endpoint."""
    return {
        "mode": "client",
        "connect": {"endpoints": [profile.connect]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"protocols": ["tls"], "tls": {
            "root_ca_certificate": "ca.pem", "connect_certificate": f"{name}.pem",
            "connect_private_key": f"{name}.key", "enable_mtls": True, "verify_name_on_connect": True}}},
    }


def bridge_config(profile: SecureProfile) -> dict[str, Any]:
    """zenoh-bridge-ros2dds: a client with the bridge's certificate, routing only the body's topics."""
    config = client_config(profile, ROS_BRIDGE)
    ros: dict[str, Any] = {"allow": {
        "publishers": [_exact(t) for t in profile.bridge.into_zenoh],
        "subscribers": [_exact(t) for t in profile.bridge.from_zenoh],
        "service_servers": [], "service_clients": [], "action_servers": [], "action_clients": []}}
    if profile.bridge.namespace:
        ros["namespace"] = profile.bridge.namespace
    config["plugins"] = {"ros2dds": ros}
    return config


def _exact(topic: str) -> str:
    """The bridge's allow lists are regular expressions matching the whole name."""
    return "".join(f"\\{c}" if c in ".^$*+?{}[]|()\\" else c for c in topic)


# -- certificates ----------------------------------------------------------------------------


def _private_write(path: Path, data: bytes) -> None:
    """0600 from the start: a key never exists readable by others, not even for a moment."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as out:
        out.write(data)
    os.chmod(path, 0o600)


def write_profile(folder: Path, profile: SecureProfile, identities: Sequence[str] = IDENTITIES,
                  force: bool = False) -> list[Path]:
    """Write the CA, a key and certificate per identity, and the configs into ``folder`` (0700)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    for name in identities:
        check_segment(name, "identity")
    if (folder / "ca.pem").exists() and not force:
        raise FileExistsError(f"{folder} already holds a profile (ca.pem); --force replaces it")
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    now = datetime.datetime.now(datetime.timezone.utc)
    start = now - datetime.timedelta(minutes=5)  # clocks a little behind still accept them
    written: list[Path] = []

    def key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
        return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                 serialization.NoEncryption())

    def cert_pem(cert: x509.Certificate) -> bytes:
        return cert.public_bytes(serialization.Encoding.PEM)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"{profile.namespace} zenoh CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(start)
          .not_valid_after(now + datetime.timedelta(days=max(profile.days, 3650)))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
          .sign(ca_key, hashes.SHA256()))
    _private_write(folder / "ca.key", key_pem(ca_key))
    (folder / "ca.pem").write_bytes(cert_pem(ca))
    written += [folder / "ca.key", folder / "ca.pem"]

    def issue(name: str, sans: Iterable[str]) -> None:
        key = ec.generate_private_key(ec.SECP256R1())
        names: list[x509.GeneralName] = []
        for host in sans:
            try:
                names.append(x509.IPAddress(ipaddress.ip_address(host)))
            except ValueError:
                names.append(x509.DNSName(host))
        builder = (x509.CertificateBuilder()
                   .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
                   .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
                   .not_valid_before(start).not_valid_after(now + datetime.timedelta(days=profile.days))
                   .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                   .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                         ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                   .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                                  critical=False))
        if names:
            builder = builder.add_extension(x509.SubjectAlternativeName(names), critical=False)
        _private_write(folder / f"{name}.key", key_pem(key))
        (folder / f"{name}.pem").write_bytes(cert_pem(builder.sign(ca_key, hashes.SHA256())))
        written.extend([folder / f"{name}.key", folder / f"{name}.pem"])

    issue(ROUTER, profile.hosts)
    for name in identities:
        issue(name, [name])  # a client's name is its common name; the SAN only keeps strict verifiers happy

    def config(name: str, body: dict[str, Any]) -> None:
        path = folder / f"{name}.json5"
        path.write_text(json.dumps(body, indent=2) + "\n")
        written.append(path)

    config(ROUTER, router_config(profile))
    for name in identities:
        config(name, bridge_config(profile) if name == ROS_BRIDGE else client_config(profile, name))
    (folder / "profile.json").write_text(profile.model_dump_json(indent=2) + "\n")
    written.append(folder / "profile.json")
    return written
