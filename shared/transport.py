"""Zenoh sessions for every service: the common flags, a tuned client config, and the router.

Every service takes `--connect`, `--listen` and `--config` (as zenoh-python's examples do) and
runs as a client of a router by default: two peer-mode sessions without listeners connected to
one router exchange nothing, and clients reconnect and re-declare by themselves. Multicast
scouting is off (deployments name their endpoints), reconnection is fast (100 ms doubling to
500 ms instead of 1 s to 4 s), and `open()` waits for a router that is not up yet, so any start
order converges.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import signal
import threading
from dataclasses import dataclass, field

import zenoh

logger = logging.getLogger(__name__)

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
MAX_MESSAGE_SIZE_BYTES = 16 * 1024 * 1024
"""Zenoh drops larger messages (its own default is 1 GiB); our largest (a frame) is ~1 MB."""


@dataclass(frozen=True)
class ZenohFlags:
    """The Zenoh options every service accepts."""

    connect: tuple[str, ...] = (DEFAULT_ROUTER_ENDPOINT,)
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    mode: str = "client"
    shared_memory: bool = True
    """Zenoh's shared-memory transport between processes on one host (off to measure a link)."""
    extra: dict[str, str] = field(default_factory=dict)
    """More `key=json5` settings, applied last."""


def add_zenoh_arguments(parser: argparse.ArgumentParser,
                        shared_memory_default: bool = True) -> None:
    """The Zenoh flags of a service. `shared_memory_default` is off for processes that restart
    while their receivers live on (the rover bridge): a receiver keeps every SHM segment it
    ever mapped for its whole life (eclipse-zenoh/zenoh#2787), so a mapper that served rebooting
    bridges over SHM would grow by a segment per reboot."""
    group = parser.add_argument_group("zenoh")
    group.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                       help=f"endpoint to connect to (repeatable; default "
                            f"{DEFAULT_ROUTER_ENDPOINT})")
    group.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                       help="endpoint to listen on (repeatable)")
    group.add_argument("--config", dest="zenoh_config", default=None, metavar="FILE",
                       help="a Zenoh JSON5 config file; the flags above override it")
    group.add_argument("--mode", default="client", choices=("client", "peer"),
                       help="Zenoh session mode (default client of a router)")
    group.add_argument("--shm", dest="shared_memory", action=argparse.BooleanOptionalAction,
                       default=shared_memory_default,
                       help="Zenoh's shared-memory transport to processes on this host")


def flags_from_args(args: argparse.Namespace) -> ZenohFlags:
    return ZenohFlags(
        connect=tuple(args.connect) if args.connect else (DEFAULT_ROUTER_ENDPOINT,),
        listen=tuple(args.listen or ()),
        config_file=args.zenoh_config,
        mode=args.mode,
        shared_memory=args.shared_memory,
    )


def flags_to_argv(flags: ZenohFlags) -> list[str]:
    """The command-line form of `flags` (for starting services as processes)."""
    argv: list[str] = []
    for endpoint in flags.connect:
        argv += ["--connect", endpoint]
    for endpoint in flags.listen:
        argv += ["--listen", endpoint]
    if flags.config_file:
        argv += ["--config", flags.config_file]
    argv += ["--mode", flags.mode]
    if not flags.shared_memory:
        argv.append("--no-shm")
    return argv


def zenoh_config(flags: ZenohFlags) -> zenoh.Config:
    """A Zenoh config for a service: the file (if any), then our settings, then the flags."""
    config = zenoh.Config.from_file(flags.config_file) if flags.config_file else zenoh.Config()
    settings: dict[str, object] = {
        "mode": flags.mode,
        "scouting/multicast/enabled": False,
        "transport/link/rx/max_message_size": MAX_MESSAGE_SIZE_BYTES,
        "transport/shared_memory/enabled": flags.shared_memory,
    }
    if flags.mode != "router":
        settings.update({
            "connect/timeout_ms": -1,
            "connect/exit_on_failure": False,
            "connect/retry": {"period_init_ms": 100, "period_max_ms": 500,
                              "period_increase_factor": 2},
        })
    if flags.connect and flags.mode != "router":
        settings["connect/endpoints"] = list(flags.connect)
    if flags.listen:
        settings["listen/endpoints"] = list(flags.listen)
    for key, value in settings.items():
        config.insert_json5(key, json.dumps(value))
    for key, value in flags.extra.items():
        config.insert_json5(key, value)
    return config


def refuse_queued(queries: queue.Queue[zenoh.Query], reason: str) -> None:
    """Answer every query still queued (a service closing) with `unavailable: reason`: its
    client hears at once instead of waiting out its timeout."""
    refused = 0
    while True:
        try:
            query = queries.get_nowait()
        except queue.Empty:
            break
        try:
            with query:
                query.reply_err(f"unavailable: {reason}")
        except zenoh.ZError:  # the client has gone: nobody to tell
            logger.debug("a queued query could not be refused", exc_info=True)
        refused += 1
    if refused:
        logger.info("%d queued queries refused: %s", refused, reason)


class SessionAbandonedError(RuntimeError):
    """`stop` was set while `open_session` still waited for its router."""


def open_session(flags: ZenohFlags, stop: threading.Event | None = None) -> zenoh.Session:
    """Open a Zenoh session (waits for the router when it is not up yet).

    A client waits for its router without end, inside zenoh's native code where no Python
    signal handler runs: a service told to stop then (its router gone first) would hang. With
    `stop`, the wait happens on a helper thread and ends with SessionAbandonedError as soon as
    `stop` is set; a session that opens after that is closed at once."""
    zenoh.init_log_from_env_or("error")
    if stop is None:
        return zenoh.open(zenoh_config(flags))
    config = zenoh_config(flags)
    opened: list[zenoh.Session] = []
    failure: list[BaseException] = []
    lock = threading.Lock()
    abandoned = False

    def open_in_background() -> None:
        try:
            session = zenoh.open(config)
        except Exception as exc:  # handed to the waiting thread
            failure.append(exc)
            return
        with lock:
            if not abandoned:
                opened.append(session)
                return
        session.close()

    opener = threading.Thread(target=open_in_background, daemon=True, name="zenoh-open")
    opener.start()
    while opener.is_alive() and not stop.is_set():
        opener.join(0.1)
    with lock:
        if opened:
            return opened[0]
        if failure:
            raise failure[0]
        abandoned = True
    raise SessionAbandonedError("stopped while waiting for the Zenoh router")


def run_router(listen: list[str], config_file: str | None = None,
               stop: threading.Event | None = None, shared_memory: bool = True) -> None:
    """Serve as a Zenoh router (no zenohd binary is packaged) until `stop` is set (without
    one: until SIGINT/SIGTERM)."""
    flags = ZenohFlags(connect=(), listen=tuple(listen or [DEFAULT_ROUTER_ENDPOINT]),
                       config_file=config_file, mode="router", shared_memory=shared_memory)
    if stop is None:
        stop = threading.Event()
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: stop.set())
    zenoh.init_log_from_env_or("error")
    with zenoh.open(zenoh_config(flags)) as session:
        logger.info("zenoh router %s listening on %s", session.zid(), ", ".join(flags.listen))
        stop.wait()
    logger.info("router stopped")
