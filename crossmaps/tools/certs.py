"""`crossmaps certs`: the certificates and the router access-control rules of a secure deployment.

Zenoh's mutual TLS names every connection by its certificate's common name (CN), and the router's
access-control rules grant key expressions per CN. So a rover's identity *is* its certificate:
CN = rover id, signed by the fleet's CA, and the rules let that CN put only under its own key
chunk (`crossmaps/rover/<id>/**`) and read only the map's update events. Services (mapper,
encoder, query service, operators' tools) get CNs of their own (`SERVICE_NAMES`) and the whole
`crossmaps/**` space.

Zenoh 1.10's rules are static (no per-connection placeholder such as `${cert_common_name}`), so
each rover has one rule and one subject, generated here from the fleet's rover ids:
`router_access_control(rover_ids)` is the `access_control` section of deploy/secure/router.json5,
and `write_router_config` writes a whole router config for another fleet.

`crossmaps/tools/acl.py` probes these rules against a real TLS router.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from crossmaps.shared import wire

logger = logging.getLogger(__name__)

CA_COMMON_NAME = "crossmaps-ca"
ROUTER_COMMON_NAME = "crossmaps-router"
SERVICE_NAMES = ("crossmaps-mapper", "crossmaps-encoder", "crossmaps-query", "crossmaps-services")
"""CNs the rules treat as services: one per service, or one shared "services" certificate."""
CA_VALID_DAYS = 3650
LEAF_VALID_DAYS = 825
KEY_EXPR_PREFIX = wire.DEFAULT_PREFIX

_ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                 "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")


class CertificateError(ValueError):
    """A certificate request that cannot be honoured (bad common name, missing CA files)."""


@dataclass(frozen=True)
class Identity:
    """A PEM certificate and its private key on disk."""

    certificate: Path
    private_key: Path
    common_name: str


# --------------------------------------------------------------------------------------------
# Issuing


def _crypto() -> tuple:
    """The cryptography modules, imported lazily: the rover's bridge runs without them."""
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError as exc:  # pragma: no cover - depends on the installation
        raise ImportError("`crossmaps certs` needs the cryptography package: "
                          "pip install cryptography") from exc
    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _write_pair(out_dir: Path, stem: str, certificate: object, key: object) -> tuple[Path, Path]:
    _, _, serialization, _, _, _ = _crypto()
    out_dir.mkdir(parents=True, exist_ok=True)
    cert_path, key_path = out_dir / f"{stem}.crt", out_dir / f"{stem}.key"
    cert_path.write_bytes(certificate.public_bytes(serialization.Encoding.PEM))  # type: ignore[attr-defined]
    key_bytes = key.private_bytes(  # type: ignore[attr-defined]
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption())
    # The private key is readable by its owner only, before a byte of it is written.
    fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key_bytes)
    return cert_path, key_path


def issue_ca(out_dir: str | Path, common_name: str = CA_COMMON_NAME,
             valid_days: int = CA_VALID_DAYS) -> Identity:
    """A self-signed CA (`ca.crt`, `ca.key` in `out_dir`) that signs every certificate of a
    fleet; keep `ca.key` off the rovers."""
    x509, hashes, _, ec, _, NameOID = _crypto()
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
    now = datetime.datetime.now(datetime.UTC)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=valid_days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True,
                                         crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                           critical=False)
            .sign(key, hashes.SHA256()))
    cert_path, key_path = _write_pair(Path(out_dir), "ca", cert, key)
    return Identity(cert_path, key_path, common_name)


def load_ca(ca_dir: str | Path) -> Identity:
    """The CA that `issue_ca` wrote to `ca_dir`."""
    ca_dir = Path(ca_dir)
    cert, key = ca_dir / "ca.crt", ca_dir / "ca.key"
    if not cert.is_file() or not key.is_file():
        raise CertificateError(f"no CA in {ca_dir} (run `crossmaps certs ca --out {ca_dir}`)")
    x509, _, _, _, _, NameOID = _crypto()
    loaded = x509.load_pem_x509_certificate(cert.read_bytes())
    cn = loaded.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
    return Identity(cert, key, str(cn))


def issue_certificate(ca: Identity, out_dir: str | Path, common_name: str,
                      hosts: Sequence[str] = (), valid_days: int = LEAF_VALID_DAYS,
                      stem: str | None = None) -> Identity:
    """A leaf certificate signed by `ca`, with CN = `common_name`, usable as a TLS server
    (for `hosts`: DNS names or IP addresses, checked by `verify_name_on_connect`) and as a
    TLS client (mutual TLS); written as `<stem or CN>.crt/.key` in `out_dir`."""
    x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID = _crypto()
    if not common_name or len(common_name) > 64:
        raise CertificateError(f"common name must have 1..64 characters: {common_name!r:.80}")
    ca_cert = x509.load_pem_x509_certificate(Path(ca.certificate).read_bytes())
    ca_key = serialization.load_pem_private_key(Path(ca.private_key).read_bytes(), None)
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    names: list[object] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    builder = (x509.CertificateBuilder()
               .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
               .issuer_name(ca_cert.subject).public_key(key.public_key())
               .serial_number(x509.random_serial_number())
               .not_valid_before(now - datetime.timedelta(minutes=5))
               .not_valid_after(now + datetime.timedelta(days=valid_days))
               .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
               .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                     ExtendedKeyUsageOID.CLIENT_AUTH]),
                              critical=False)
               .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                   ca_cert.public_key()), critical=False))
    if names:
        builder = builder.add_extension(x509.SubjectAlternativeName(names), critical=False)
    cert = builder.sign(ca_key, hashes.SHA256())
    cert_path, key_path = _write_pair(Path(out_dir), stem or common_name, cert, key)
    return Identity(cert_path, key_path, common_name)


def issue_router_certificate(ca: Identity, out_dir: str | Path,
                             hosts: Sequence[str] = ("localhost", "127.0.0.1")) -> Identity:
    """The router's certificate (`router.crt/.key`), valid for the names clients connect to."""
    return issue_certificate(ca, out_dir, ROUTER_COMMON_NAME, hosts=hosts, stem="router")


def issue_rover_certificate(ca: Identity, out_dir: str | Path, rover_id: str) -> Identity:
    """A rover's certificate (`<rover_id>.crt/.key`): CN = the rover id, which the router's
    rules bind to `crossmaps/rover/<rover_id>/**`."""
    try:
        wire.validate_rover_id(rover_id)
    except wire.WireError as exc:
        raise CertificateError(str(exc)) from None
    if rover_id in SERVICE_NAMES or rover_id == ROUTER_COMMON_NAME:
        raise CertificateError(f"{rover_id!r} is a service's name, not a rover id")
    return issue_certificate(ca, out_dir, rover_id)


def issue_service_certificate(ca: Identity, out_dir: str | Path,
                              name: str = "crossmaps-services") -> Identity:
    """A service's certificate (`<name>.crt/.key`); `name` is one of `SERVICE_NAMES`."""
    if name not in SERVICE_NAMES:
        raise CertificateError(f"service name must be one of {', '.join(SERVICE_NAMES)}")
    return issue_certificate(ca, out_dir, name)


# --------------------------------------------------------------------------------------------
# Access-control rules


def router_access_control(rover_ids: Sequence[str], prefix: str = KEY_EXPR_PREFIX) -> dict:
    """The router's `access_control` section for a fleet of `rover_ids`.

    Flows are the router's: ingress = what a client sends, egress = what the router forwards to
    it. Anything not allowed is denied, including every CN not named here. Key expressions
    spell `@adv` explicitly because wildcards never match a verbatim chunk, and the advanced
    publisher/subscriber (corrections, map updates) keep their caches, heartbeats and presence
    tokens under `<key>/@adv/...`.

    A rover may:
    - put, delete, hold liveliness tokens, declare queryables and reply under its own
      `<prefix>/rover/<id>/**` (frames, corrections and their cache, its `alive` token) and on
      its health key `<prefix>/health/bridge/<id>`, and be asked queries there;
    - subscribe to and receive `<prefix>/map/update` (the acknowledgements of its frames) and
      recover missed ones from the mapper's cache.
    - hear of the services' subscriber and queryable declarations under `<prefix>/rover/**`
      (a client puts only where it knows of a subscriber; declarations carry no data);
    - watch the pipeline its replay waits on: the encoders' and the mapper's liveliness tokens
      and their health counters (what they have in hand: `bridge.PipelineWatch`).
    Nothing else: not another rover's keys, not the map's queryables, not the tiles of others.
    """
    for rover_id in rover_ids:
        wire.validate_rover_id(rover_id)
    updates = f"{prefix}/map/update"
    rules: list[dict] = [
        {"id": "services-all", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": list(_ALL_MESSAGES),
         "key_exprs": [f"{prefix}/**", f"{prefix}/**/@adv/**"]},
        {"id": "rovers-read-map-updates", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query",
                      "query"],
         "key_exprs": [updates, f"{updates}/@adv/**"]},
        {"id": "rovers-receive-map-updates", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "liveliness_token", "reply"],
         "key_exprs": [updates, f"{updates}/@adv/**"]},
        # A client sends a put only where it knows of a subscriber, and the services subscribe
        # to every rover at once (`rover/*/frame`): a rover must hear of those declarations.
        # They carry no data; what the rover may then put is still its own keys only.
        {"id": "rovers-see-subscribers", "permission": "allow", "flows": ["egress"],
         "messages": ["declare_subscriber", "declare_queryable", "declare_liveliness_subscriber"],
         "key_exprs": [f"{prefix}/rover/**", f"{prefix}/rover/**/@adv/**"]},
    ]
    pipeline = [f"{prefix}/encoder/*/alive", f"{prefix}/mapper/alive",
                f"{prefix}/health/encoder/*", f"{prefix}/health/mapper/*"]
    rules += [
        {"id": "rovers-watch-pipeline", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_liveliness_subscriber", "liveliness_query", "query"],
         "key_exprs": pipeline},
        {"id": "rovers-hear-pipeline", "permission": "allow", "flows": ["egress"],
         "messages": ["liveliness_token", "reply"], "key_exprs": pipeline},
    ]
    subjects: list[dict] = [{"id": "services", "cert_common_names": list(SERVICE_NAMES)}]
    policies: list[dict] = [{"id": "services", "rules": ["services-all"],
                             "subjects": ["services"]}]
    for rover_id in rover_ids:
        own = [f"{prefix}/rover/{rover_id}/**", f"{prefix}/rover/{rover_id}/**/@adv/**",
               f"{prefix}/health/bridge/{rover_id}"]
        rules += [
            {"id": f"{rover_id}-write-own", "permission": "allow", "flows": ["ingress"],
             "messages": ["put", "delete", "liveliness_token", "declare_queryable", "reply"],
             "key_exprs": own},
            {"id": f"{rover_id}-answer-own", "permission": "allow", "flows": ["egress"],
             "messages": ["query"], "key_exprs": own},
        ]
        subjects.append({"id": rover_id, "cert_common_names": [rover_id]})
        policies.append({"id": rover_id,
                         "rules": [f"{rover_id}-write-own", f"{rover_id}-answer-own",
                                   "rovers-read-map-updates", "rovers-receive-map-updates",
                                   "rovers-see-subscribers", "rovers-watch-pipeline",
                                   "rovers-hear-pipeline"],
                         "subjects": [rover_id]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def tls_section(tls_dir: str | Path, name: str, listen: bool) -> dict:
    """`transport/link/tls` for a router (`listen`: its own key pair, clients' certificates
    required) or a client (`connect`: its key pair presented to the router)."""
    tls_dir = Path(tls_dir)
    section: dict[str, object] = {"root_ca_certificate": str(tls_dir / "ca.crt"),
                                  "enable_mtls": True, "verify_name_on_connect": True}
    side = "listen" if listen else "connect"
    section[f"{side}_private_key"] = str(tls_dir / f"{name}.key")
    section[f"{side}_certificate"] = str(tls_dir / f"{name}.crt")
    return section


def router_config(rover_ids: Sequence[str], tls_dir: str | Path,
                  listen: Sequence[str] = ("tls/0.0.0.0:7447",)) -> dict:
    """A whole router config (what deploy/secure/router.json5 holds, for another fleet)."""
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls_section(tls_dir, "router", listen=True)}},
        "access_control": router_access_control(rover_ids),
    }


def client_config(tls_dir: str | Path, name: str,
                  connect: Sequence[str] = ("tls/map-host.lan:7447",)) -> dict:
    """A rover's or a service's config: its key pair, the CA, the router's TLS endpoint."""
    return {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls_section(tls_dir, name, listen=False)}},
    }


def write_config(path: str | Path, config: dict) -> Path:
    """Write a config as JSON (which is JSON5) that `--config` accepts."""
    path = Path(path)
    path.write_text(json.dumps(config, indent=2) + "\n")
    return path


# --------------------------------------------------------------------------------------------
# The faults bench's probe


# --------------------------------------------------------------------------------------------
# CLI


def add_certs_arguments(parser: argparse.ArgumentParser) -> None:
    """`crossmaps certs {ca,router,rover,service,router-config}` arguments."""
    sub = parser.add_subparsers(dest="certs_command", required=True)
    ca = sub.add_parser("ca", help="issue the fleet's CA (ca.crt, ca.key)")
    ca.add_argument("--out", required=True, metavar="DIR")
    router = sub.add_parser("router", help="issue the router's certificate (router.crt/.key)")
    router.add_argument("--host", action="append", default=None, metavar="NAME_OR_IP",
                        help="a name clients connect to (repeatable; default localhost, "
                             "127.0.0.1)")
    rover = sub.add_parser("rover", help="issue a rover's certificate (CN = rover id)")
    rover.add_argument("--rover-id", required=True)
    service = sub.add_parser("service", help="issue a service's certificate")
    service.add_argument("--name", default="crossmaps-services", choices=SERVICE_NAMES)
    for p in (router, rover, service):
        p.add_argument("--ca", required=True, metavar="DIR", help="where ca.crt/ca.key are")
        p.add_argument("--out", required=True, metavar="DIR")
    config = sub.add_parser("router-config",
                            help="write a router config with the rules for these rovers")
    config.add_argument("--rovers", required=True, help="comma-separated rover ids")
    config.add_argument("--tls-dir", default="/etc/crossmaps/tls", metavar="DIR")
    config.add_argument("--listen", action="append", default=None, metavar="ENDPOINT")
    config.add_argument("--out", required=True, metavar="FILE")


def certs_main(args: argparse.Namespace) -> int:
    """Run a `crossmaps certs` command; prints what it wrote."""
    command = args.certs_command
    if command == "router-config":
        rovers = [r.strip() for r in args.rovers.split(",") if r.strip()]
        path = write_config(args.out, router_config(rovers, args.tls_dir,
                                                    args.listen or ("tls/0.0.0.0:7447",)))
        print(path)
        return 0
    if command == "ca":
        identity = issue_ca(args.out)
    else:
        ca = load_ca(args.ca)
        if command == "router":
            identity = issue_router_certificate(ca, args.out,
                                                args.host or ("localhost", "127.0.0.1"))
        elif command == "rover":
            identity = issue_rover_certificate(ca, args.out, args.rover_id)
        else:
            identity = issue_service_certificate(ca, args.out, args.name)
    print(f"{identity.certificate}\n{identity.private_key}")
    return 0
