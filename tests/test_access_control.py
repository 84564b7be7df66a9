"""Mutual TLS and access-control rules (deploy/secure, crossmaps/certs.py).

A real `crossmaps router` process listens on tls/127.0.0.1 with the rules that
`router_access_control` generates (the same as deploy/secure/router.json5's); the clients are
Zenoh sessions in this process presenting certificates made here by `crossmaps.tools.certs` (a CA,
the router's, rover0's, rover1's and the services'). Multicast scouting is off everywhere.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
import zenoh

from crossmaps.shared import wire
from crossmaps.tools import acl, certs

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parent.parent
SECURE = REPO / "deploy" / "secure"
ROVERS = ["rover0", "rover1"]
KEYS = wire.Keys()


@pytest.fixture(scope="module")
def router(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, Path]:
    with acl.secure_router(tmp_path_factory.mktemp("acl"), ROVERS) as started:
        yield started


class Inbox:
    """Keys of the samples a callback received, thread-safe."""

    def __init__(self) -> None:
        self.keys: list[str] = []
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.keys.append(str(sample.key_expr))

    def count(self, key: str | None = None) -> int:
        with self._lock:
            return len(self.keys) if key is None else self.keys.count(key)


def wait_for(predicate, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return bool(predicate())


def _normalised(config: zenoh.Config, key: str) -> object:
    return json.loads(config.get_json(key))


def test_deploy_configs_load_and_match_the_generated_rules():
    router = zenoh.Config.from_file(str(SECURE / "router.json5"))
    expected = zenoh.Config.from_json5(json.dumps(
        {"access_control": certs.router_access_control([f"rover{i}" for i in range(4)])}))
    assert _normalised(router, "access_control") == _normalised(expected, "access_control")
    assert _normalised(router, "access_control/enabled") is True
    tls = _normalised(router, "transport/link/tls")
    assert tls["enable_mtls"] is True and tls["listen_certificate"].endswith("router.crt")
    for name, stem in (("rover", "rover"), ("service", "crossmaps-services")):
        client = _normalised(zenoh.Config.from_file(str(SECURE / f"{name}.json5")),
                             "transport/link/tls")
        assert client["connect_certificate"].endswith(f"/{stem}.crt")
        assert client["connect_private_key"].endswith(f"/{stem}.key")
        assert client["root_ca_certificate"].endswith("/ca.crt")


def test_certificates_carry_the_identity(tmp_path):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    ca = certs.issue_ca(tmp_path)
    rover = certs.issue_rover_certificate(certs.load_ca(tmp_path), tmp_path, "rover7")
    cert = x509.load_pem_x509_certificate(rover.certificate.read_bytes())
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "rover7"
    assert cert.issuer == x509.load_pem_x509_certificate(ca.certificate.read_bytes()).subject
    assert rover.private_key.stat().st_mode & 0o077 == 0
    for bad in ("rover/7", "crossmaps-mapper", ""):
        with pytest.raises(certs.CertificateError):
            certs.issue_rover_certificate(ca, tmp_path, bad)


def _open_without_certificate(endpoint: str, tls_dir: Path, cert_and_key: tuple[Path, Path]
                              | None) -> zenoh.Session:
    config = certs.client_config(tls_dir, "unused", (endpoint,))
    tls = config["transport"]["link"]["tls"]
    del tls["connect_certificate"], tls["connect_private_key"]
    if cert_and_key is not None:
        tls["connect_certificate"], tls["connect_private_key"] = map(str, cert_and_key)
    conf = zenoh.Config.from_json5(json.dumps(config))
    conf.insert_json5("connect/timeout_ms", "3000")
    conf.insert_json5("connect/exit_on_failure", "true")
    return zenoh.open(conf)


def test_a_client_without_a_fleet_certificate_cannot_connect(router, tmp_path):
    endpoint, tls_dir = router
    with pytest.raises(zenoh.ZError):
        _open_without_certificate(endpoint, tls_dir, None)
    # A certificate with a rover's CN from another CA is refused as well.
    rogue = certs.issue_rover_certificate(certs.issue_ca(tmp_path, "rogue-ca"), tmp_path, "rover0")
    with pytest.raises(zenoh.ZError):
        _open_without_certificate(endpoint, tls_dir, (rogue.certificate, rogue.private_key))
    # The fleet's own certificate opens (the two refusals are the certificates' doing).
    with acl.open_identity(endpoint, tls_dir, "rover0", timeout_ms=3000):
        pass


def test_a_rover_writes_only_under_its_own_key(router):
    report = acl.run_access_control(*router, attempts=10)
    assert report.authorised_sent > 0
    assert report.authorised_received == report.authorised_sent
    assert report.unauthorised_sent > 0
    assert report.unauthorised_received == 0  # unauthorised_writes_accepted
    assert report.unauthorised_tokens_seen == 0


def test_without_rules_the_probe_sees_the_unauthorised_writes(tmp_path):
    with acl.secure_router(tmp_path, ROVERS, access_control=False) as (endpoint, tls_dir):
        report = acl.run_access_control(endpoint, tls_dir, attempts=3)
    assert report.unauthorised_received == report.unauthorised_sent
    assert report.unauthorised_tokens_seen == 1


def test_a_rover_reads_map_updates_but_not_other_rovers_nor_the_map(router):
    endpoint, tls_dir = router
    with acl.open_identity(endpoint, tls_dir, "crossmaps-services") as service, \
            acl.open_identity(endpoint, tls_dir, "rover0") as rover:
        inbox = Inbox()
        subscribers = [rover.declare_subscriber(key, inbox) for key in (
            KEYS.tiles("rover1"), KEYS.frame(wire.ANY), KEYS.map_update())]
        asked = Inbox()
        queryable = service.declare_queryable(
            KEYS.map_score(), lambda query: (asked(query), query.reply(KEYS.map_score(), b"x")))
        time.sleep(1.0)
        for _ in range(5):
            service.put(KEYS.tiles("rover1"), b"tiles of rover1")
            service.put(KEYS.frame("rover1"), b"frame of rover1")
            service.put(KEYS.map_update(), b"update")
        assert wait_for(lambda: inbox.count(KEYS.map_update()) == 5)
        replies = [r for r in rover.get(KEYS.map_score(), timeout=1.0) if r.ok is not None]
        own = list(service.get(KEYS.map_score(), timeout=2.0))
        time.sleep(0.5)
        queryable.undeclare()
        for subscriber in subscribers:
            subscriber.undeclare()
    assert inbox.count() == 5, inbox.keys  # only the map updates, nothing of rover1
    assert replies == []
    assert len([r for r in own if r.ok is not None]) == 1  # the queryable did answer a service
    assert asked.count() == 1  # and was never asked by the rover


def test_advanced_publishers_recover_through_the_rules(router):
    """A correction put before the mapper subscribed reaches it from the rover's cache (a query
    to the rover's @adv queryable), and the rover's update subscriber gets map updates."""
    from crossmaps.services.bridge.node import (
        declare_correction_publisher,
        declare_update_subscriber,
    )
    from crossmaps.services.mapper.node import (
        declare_correction_subscriber,
        declare_update_publisher,
    )

    endpoint, tls_dir = router
    correction = wire.MapCorrection(rover_id="rover0", stamp_s=1.0,
                                    map_T_odom=tuple(float(v) for v in
                                                     (1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0,
                                                      0, 0, 0, 1)))
    with acl.open_identity(endpoint, tls_dir, "crossmaps-services") as service, \
            acl.open_identity(endpoint, tls_dir, "rover0") as rover:
        corrections = declare_correction_publisher(rover, KEYS, "rover0")
        corrections.put(wire.encode(correction))
        time.sleep(0.5)
        got, missed = Inbox(), []
        entities = declare_correction_subscriber(service, KEYS, got, missed.append)
        updates_in, updates_missed = Inbox(), []
        entities += declare_update_subscriber(rover, KEYS, updates_in, updates_missed.append)
        updates = declare_update_publisher(service, KEYS)
        recovered = wait_for(lambda: got.count() == 1)
        time.sleep(0.5)
        updates.put(b"not decoded here")
        delivered = wait_for(lambda: updates_in.count() == 1)
        for entity in (*entities, updates, corrections):
            entity.undeclare()
    assert recovered, "the correction did not come back from the rover's cache"
    assert delivered
    assert missed == [] and updates_missed == []


def test_the_stack_fuses_frames_over_tls_with_rules(router, tmp_path):
    from crossmaps.shared.client import MapClient
    from crossmaps.tools.procs import services

    endpoint, tls_dir = router
    service_conf = certs.write_config(tmp_path / "service.json5", certs.client_config(
        tls_dir, "crossmaps-services", (endpoint,)))
    rover_conf = certs.write_config(tmp_path / "rover0.json5", certs.client_config(
        tls_dir, "rover0", (endpoint,)))
    zenoh_argv = ["--connect", endpoint, "--config", str(service_conf)]
    with services(tmp_path) as procs, \
            acl.open_identity(endpoint, tls_dir, "crossmaps-services") as session:
        procs.spawn("mapper", "mapper", *zenoh_argv)
        procs.spawn("encoder", "encoder", *zenoh_argv, "--encoder", "oracle")
        client = MapClient(session)
        client.wait_until_alive(90.0)
        bridge = procs.spawn("bridge", "bridge", "--connect", endpoint, "--config",
                             str(rover_conf), "--source", "sim:small-clean", "--rover-id",
                             "rover0", "--speed", "max")
        assert bridge.wait(90) == 0, procs.logs()
        sent = _frames_sent(procs.log_dir / "bridge.log")
        # Fusion lags the bridge by at most its one frame in flight.
        assert wait_for(lambda: sum(r.frames_fused for r in client.stats().rovers) >= sent,
                        10.0), procs.logs()
        stats = client.stats()
    assert sent > 100
    assert [(r.rover_id, r.frames_fused) for r in stats.rovers] == [("rover0", sent)]


def _frames_sent(log: Path) -> int:
    for line in reversed(log.read_text().splitlines()):
        if "done," in line:
            return int(line.split("done,")[1].split()[0])
    raise AssertionError(f"the bridge did not finish:\n{log.read_text()[-2000:]}")
