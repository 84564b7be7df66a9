"""The access-control probe of a secure deployment: a real TLS router with `certs`' rules, a
rover publishing under another rover's keys and the services' keys, and a service counting what
reached it. `count_unauthorised_writes` is the faults bench's figure (the target is 0).
"""

from __future__ import annotations

import contextlib
import json
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from crossmaps.shared import wire
from crossmaps.tools.certs import (
    KEY_EXPR_PREFIX,
    client_config,
    issue_ca,
    issue_router_certificate,
    issue_rover_certificate,
    issue_service_certificate,
    router_config,
    write_config,
)
from crossmaps.tools.procs import free_port, services, wait_port


@dataclass(frozen=True)
class AccessControlReport:
    """What `run_access_control` measured."""

    authorised_sent: int
    authorised_received: int
    """Puts of a rover under its own keys that reached a service (expected all)."""
    unauthorised_sent: int
    unauthorised_received: int
    """Puts of a rover under keys it does not own that reached a service (expected 0)."""
    unauthorised_tokens_seen: int
    """Liveliness tokens a rover declared under another rover's keys, seen by a service."""


def unauthorised_keys(rover_id: str, other_rover_id: str,
                      prefix: str = KEY_EXPR_PREFIX) -> list[str]:
    """Keys `rover_id` must not be able to put on: another rover's streams and the services'."""
    keys = wire.Keys(prefix)
    return [keys.frame(other_rover_id), keys.tiles(other_rover_id),
            keys.correction(other_rover_id), keys.map_update(), keys.map_stats(),
            keys.encoder_text(), f"{prefix}/rover/{other_rover_id}/extra"]


@contextlib.contextmanager
def secure_router(work_dir: str | Path, rover_ids: Sequence[str],
                  access_control: bool = True) -> Iterator[tuple[str, Path]]:
    """A `crossmaps router` process listening on tls/127.0.0.1:<free port> with mutual TLS and
    the rules for `rover_ids` (`access_control` False: TLS alone, to show what the rules
    stop); yields (endpoint, tls_dir) once it accepts connections. The CA, the router's, the
    rovers' and a "crossmaps-services" certificate are in tls_dir."""
    work_dir = Path(work_dir)
    tls_dir = work_dir / "tls"
    ca = issue_ca(tls_dir)
    issue_router_certificate(ca, tls_dir)
    issue_service_certificate(ca, tls_dir)
    for rover_id in rover_ids:
        issue_rover_certificate(ca, tls_dir, rover_id)
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    settings = router_config(rover_ids, tls_dir, listen=(endpoint,))
    settings["access_control"]["enabled"] = access_control
    config = write_config(work_dir / "router.json5", settings)
    with services(work_dir) as procs:
        procs.spawn("router", "router", "--listen", endpoint, "--config", str(config))
        wait_port(port)
        yield endpoint, tls_dir


def open_identity(endpoint: str, tls_dir: str | Path, name: str,
                  timeout_ms: int = 5000) -> object:
    """A Zenoh client session presenting `name`'s certificate; raises if the router refuses it
    within `timeout_ms`."""
    import zenoh

    config = zenoh.Config.from_json5(json.dumps(client_config(tls_dir, name, (endpoint,))))
    for key, value in {"connect/timeout_ms": timeout_ms, "connect/exit_on_failure": True,
                       "transport/shared_memory/enabled": False}.items():
        config.insert_json5(key, json.dumps(value))
    zenoh.init_log_from_env_or("error")
    return zenoh.open(config)


def run_access_control(endpoint: str, tls_dir: str | Path, rover_id: str = "rover0",
                       other_rover_id: str = "rover1", attempts: int = 10,
                       settle_s: float = 1.0) -> AccessControlReport:
    """`rover_id` puts `attempts` times on each key it owns and on each of `unauthorised_keys`,
    and declares a liveliness token as `other_rover_id`; a service subscribed to everything
    counts what arrives. The authorised half proves the probe could see a leak."""
    keys = wire.Keys()
    received: dict[str, int] = {}
    tokens: list[str] = []
    lock = threading.Lock()

    def on_sample(sample: object) -> None:
        with lock:
            key = str(sample.key_expr)  # type: ignore[attr-defined]
            received[key] = received.get(key, 0) + 1

    def on_token(sample: object) -> None:
        with lock:
            tokens.append(str(sample.key_expr))  # type: ignore[attr-defined]

    own = [keys.frame(rover_id), keys.correction(rover_id), keys.tiles(rover_id)]
    foreign = unauthorised_keys(rover_id, other_rover_id)
    with open_identity(endpoint, tls_dir, "crossmaps-services") as service, \
            open_identity(endpoint, tls_dir, rover_id) as rover:
        subscribers = [service.declare_subscriber(f"{KEY_EXPR_PREFIX}/**", on_sample),
                       service.liveliness().declare_subscriber(keys.rover_alive(wire.ANY),
                                                               on_token)]
        time.sleep(settle_s)  # the declarations reach the router before the first put
        token = rover.liveliness().declare_token(keys.rover_alive(other_rover_id))
        for _ in range(attempts):
            for key in own + foreign:
                rover.put(key, b"probe")
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            with lock:
                if sum(received.get(k, 0) for k in own) >= attempts * len(own):
                    break
            time.sleep(0.05)
        time.sleep(settle_s)  # a leak would arrive no later than the authorised puts
        token.undeclare()
        for subscriber in subscribers:
            subscriber.undeclare()
    with lock:
        return AccessControlReport(
            authorised_sent=attempts * len(own),
            authorised_received=sum(received.get(k, 0) for k in own),
            unauthorised_sent=attempts * len(foreign),
            unauthorised_received=sum(received.get(k, 0) for k in foreign),
            unauthorised_tokens_seen=len(tokens))


def count_unauthorised_writes(attempts: int = 10, work_dir: str | Path | None = None) -> int:
    """Unauthorised writes accepted by a secure router (target 0), for `bench_faults`: a fresh
    CA and router, rover0 writing as rover1 and as the services. Raises AccessControlError if
    even rover0's own writes did not get through (the probe would have seen nothing)."""
    with contextlib.ExitStack() as stack:
        if work_dir is None:
            work_dir = stack.enter_context(tempfile.TemporaryDirectory(prefix="crossmaps-acl-"))
        endpoint, tls_dir = stack.enter_context(secure_router(work_dir, ["rover0", "rover1"]))
        report = run_access_control(endpoint, tls_dir, attempts=attempts)
    if report.authorised_received < report.authorised_sent:
        raise AccessControlError(f"authorised writes lost, the probe is blind: {report}")
    return report.unauthorised_received + report.unauthorised_tokens_seen


class AccessControlError(RuntimeError):
    """The access-control probe could not measure (authorised traffic did not flow)."""
