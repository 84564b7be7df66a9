"""A lossy radio link between a rover and its base station, built from two network namespaces.

netem is not available here (no `tc qdisc`), so the link is a userspace forwarder: the rover and
the base each get a network namespace holding one TUN device (10.77.0.1/30 on the rover, .2 on
the base), and one process holds both TUN file descriptors and moves whole IP packets between
them with a fixed one-way delay, seeded random loss per direction, and a blackout switch that
drops everything. TCP over it sees real packet loss, delay (never reordering) and retransmissions,
as it would over a radio; the forwarder counts packets and bytes per direction.

`run_lossy_link` drives the real services through it: the router runs in the base namespace and
listens on the base TUN address for the rover and on a Unix socket for the base-station
services (mapper, oracle encoder) and the test's own session, which run beside it (a Unix socket
crosses network namespaces; the base station's services share its host). The bridge runs in the
rover namespace with Zenoh's shared memory off: namespaces share /dev/shm, and a frame handed
over in shared memory would not cross the link at all. The link is lossy from the start, then
blacked out (15 s by default, past Zenoh's 10 s lease, so the rover's session is closed and must
reconnect), then lossy again until the stream ends. Every frame the rover sent is then either
fused (its map-update event seen), dropped on the rover side of the link (it never reached the
base: Zenoh's DROP congestion control discards a frame the link cannot take, silently, so these
are counted from the sequence numbers that reached the base), or counted by the mapper; and the
mapper's stored map must equal the map rebuilt offline, with the same core and the oracle
encoder, from exactly the frames it fused, in the order it fused them.

`python -m crossmaps.tools.lossylink forward ...` is the forwarder process (started by `LossyLink`).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import ctypes
import fcntl
import json
import logging
import math
import os
import random
import re
import selectors
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from crossmaps.tools.faults import (
    STARTUP_TIMEOUT_S,
    FaultScenarioError,
    alive_client,
    health_counters,
    mapper_frame_losses,
    wait_until,
)
from crossmaps.tools.procs import Services, child_options

logger = logging.getLogger(__name__)

NETNS_PREFIX = "cm-"
"""Namespaces are named cm-rover-<pid>-<n> and cm-base-<pid>-<n> (pid of the harness)."""
TUN_NAME = "cmtun0"
ROVER_IP = "10.77.0.1"
BASE_IP = "10.77.0.2"
PREFIX_LEN = 30
ROUTER_PORT = 7447
DIRECTIONS = ("rover_to_base", "base_to_rover")

_CLONE_NEWNET = 0x40000000
_PR_SET_PDEATHSIG = 1
_TUNSETIFF = 0x400454CA
_IFF_TUN = 0x0001
_IFF_NO_PI = 0x1000
_READS_PER_WAKEUP = 64
"""Packets read from one TUN per wake-up before the other side gets its turn."""
_START_TIMEOUT_S = 10.0


class LinkUnavailableError(OSError):
    """This machine cannot build the link (not root, no /dev/net/tun, no `ip`)."""


def unavailable_reason() -> str | None:
    """Why a lossy link cannot be built here, or None when it can."""
    if os.geteuid() != 0:
        return "network namespaces and TUN devices need root"
    if not os.path.exists("/dev/net/tun"):
        return "no /dev/net/tun"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    return None


@dataclass(frozen=True)
class LinkConfig:
    """What the link does to every packet, the same in both directions."""

    one_way_delay_s: float = 0.100
    loss_fraction: float = 0.10
    """Probability that a packet is dropped, drawn independently per packet and direction."""
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.one_way_delay_s) and self.one_way_delay_s >= 0):
            raise ValueError("one_way_delay_s must be finite and >= 0")
        if not 0.0 <= self.loss_fraction < 1.0:
            raise ValueError("loss_fraction must lie in [0, 1)")

    def rng(self, direction: str) -> random.Random:
        """The loss draws of one direction: one `random()` per packet, in arrival order."""
        if direction not in DIRECTIONS:
            raise ValueError(f"unknown direction {direction!r}")
        return random.Random(f"{self.seed}/{direction}")


def loss_pattern(config: LinkConfig, direction: str, packets: int) -> list[bool]:
    """Which of the first `packets` packets of `direction` the forwarder drops (no blackout)."""
    rng = config.rng(direction)
    return [rng.random() < config.loss_fraction for _ in range(packets)]


@dataclass
class DirectionStats:
    """Counts of one direction of the link (bytes are whole IP packets, headers included)."""

    packets_in: int = 0
    bytes_in: int = 0
    packets_delivered: int = 0
    bytes_delivered: int = 0
    packets_lost: int = 0
    """Dropped by the random loss."""
    bytes_lost: int = 0
    packets_blacked_out: int = 0
    """Dropped because the link was blacked out when they arrived or were due."""
    bytes_blacked_out: int = 0
    write_errors: int = 0
    """Due packets the far TUN refused (its interface not up yet)."""


@dataclass(frozen=True)
class LinkStats:
    blackout: bool
    rover_to_base: DirectionStats
    base_to_rover: DirectionStats

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LinkStats:
        return cls(blackout=bool(data["blackout"]),
                   rover_to_base=DirectionStats(**data["rover_to_base"]),
                   base_to_rover=DirectionStats(**data["base_to_rover"]))


# --------------------------------------------------------------------------------------------
# The forwarder


class _Pipe:
    """One direction: packets read from `src` wait `delay` and are written to `dst`."""

    def __init__(self, src: int, dst: int, config: LinkConfig, direction: str) -> None:
        self.src, self.dst = src, dst
        self.delay_s = config.one_way_delay_s
        self.loss = config.loss_fraction
        self.rng = config.rng(direction)
        self.queue: collections.deque[tuple[float, bytes]] = collections.deque()
        self.stats = DirectionStats()

    def ingest(self, blackout: bool) -> None:
        s = self.stats
        for _ in range(_READS_PER_WAKEUP):
            try:
                packet = os.read(self.src, 65536)
            except BlockingIOError:
                return
            # Each packet's own arrival: one read in a burst may be ms after the wakeup.
            now_s = time.monotonic()
            s.packets_in += 1
            s.bytes_in += len(packet)
            lost = self.rng.random() < self.loss  # drawn for every packet: the pattern is fixed
            if blackout:
                s.packets_blacked_out += 1
                s.bytes_blacked_out += len(packet)
            elif lost:
                s.packets_lost += 1
                s.bytes_lost += len(packet)
            else:
                self.queue.append((now_s + self.delay_s, packet))

    def deliver(self, now_s: float, blackout: bool) -> None:
        s = self.stats
        while self.queue and self.queue[0][0] <= now_s:
            _, packet = self.queue.popleft()
            if blackout:
                s.packets_blacked_out += 1
                s.bytes_blacked_out += len(packet)
                continue
            try:
                os.write(self.dst, packet)
            except OSError:
                s.write_errors += 1
                continue
            s.packets_delivered += 1
            s.bytes_delivered += len(packet)

    def next_due_s(self) -> float | None:
        return self.queue[0][0] if self.queue else None


class Forwarder:
    """Moves packets between a rover TUN and a base TUN until `stop` is set, answering control
    commands on a Unix socket: `blackout on`, `blackout off`, `stats` (each replies with the
    stats as one JSON line)."""

    def __init__(self, rover_fd: int, base_fd: int, config: LinkConfig,
                 control_path: str | Path) -> None:
        self.pipes = {"rover_to_base": _Pipe(rover_fd, base_fd, config, "rover_to_base"),
                      "base_to_rover": _Pipe(base_fd, rover_fd, config, "base_to_rover")}
        self.blackout = False
        self.control_path = str(control_path)

    def stats(self) -> dict[str, Any]:
        return {"blackout": self.blackout,
                **{name: asdict(pipe.stats) for name, pipe in self.pipes.items()}}

    def serve(self, stop: threading.Event) -> None:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.control_path)
        server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        server.bind(self.control_path)
        server.listen(4)
        server.setblocking(False)
        selector = selectors.DefaultSelector()
        for pipe in self.pipes.values():
            selector.register(pipe.src, selectors.EVENT_READ, pipe)
        selector.register(server, selectors.EVENT_READ, None)
        try:
            while not stop.is_set():
                now = time.monotonic()
                dues = [d for p in self.pipes.values() if (d := p.next_due_s()) is not None]
                timeout = min([0.2, *(max(0.0, d - now) for d in dues)])
                for key, _ in selector.select(timeout):
                    if key.data is None:
                        self._answer(server)
                    else:
                        key.data.ingest(self.blackout)
                now = time.monotonic()
                for pipe in self.pipes.values():
                    pipe.deliver(now, self.blackout)
        finally:
            selector.close()
            server.close()
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.control_path)

    def _answer(self, server: socket.socket) -> None:
        try:
            conn, _ = server.accept()
        except BlockingIOError:
            return
        with conn:
            conn.settimeout(1.0)
            try:
                command = conn.makefile("r").readline().strip()
            except OSError:
                return
            if command in ("blackout on", "blackout off"):
                self.blackout = command == "blackout on"
                logger.info("blackout %s", "on" if self.blackout else "off")
            elif command != "stats":
                logger.warning("unknown control command %r", command)
            with contextlib.suppress(OSError):
                conn.sendall((json.dumps(self.stats()) + "\n").encode())


class LinkControl:
    """The harness's side of the forwarder's control socket."""

    def __init__(self, path: str | Path) -> None:
        self.path = str(path)

    def _ask(self, command: str, timeout_s: float = 2.0) -> LinkStats:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as conn:
            conn.settimeout(timeout_s)
            conn.connect(self.path)
            conn.sendall(command.encode() + b"\n")
            reply = conn.makefile("r").readline()
        return LinkStats.from_dict(json.loads(reply))

    def blackout(self, on: bool) -> LinkStats:
        return self._ask("blackout on" if on else "blackout off")

    def stats(self) -> LinkStats:
        return self._ask("stats")


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


@contextmanager
def in_netns(netns: str) -> Iterator[None]:
    """Run the calling thread in network namespace `netns` (setns: Python 3.11 has no
    os.setns); sockets and TUN devices created inside stay in it after the block."""
    libc = _libc()
    original = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
    target = os.open(f"/var/run/netns/{netns}", os.O_RDONLY)
    try:
        if libc.setns(target, _CLONE_NEWNET) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"setns({netns}): {os.strerror(err)}")
        try:
            yield
        finally:
            if libc.setns(original, _CLONE_NEWNET) != 0:
                err = ctypes.get_errno()
                raise OSError(err, f"setns back: {os.strerror(err)}")
    finally:
        os.close(target)
        os.close(original)


def open_tun(netns: str, name: str = TUN_NAME) -> int:
    """A non-blocking TUN device `name` created in `netns` (IP packets, no packet info)."""
    with in_netns(netns):
        fd = os.open("/dev/net/tun", os.O_RDWR | os.O_NONBLOCK)
        try:
            fcntl.ioctl(fd, _TUNSETIFF, struct.pack("16sH", name.encode(), _IFF_TUN | _IFF_NO_PI))
        except OSError:
            os.close(fd)
            raise
    return fd


def socket_in(netns: str, family: int = socket.AF_INET,
              kind: int = socket.SOCK_DGRAM) -> socket.socket:
    """A socket of network namespace `netns`, made on a short-lived thread so that the caller's
    own namespace never changes (a socket keeps the namespace it was created in)."""
    made: list[socket.socket | BaseException] = []

    def make() -> None:
        try:
            with in_netns(netns):
                made.append(socket.socket(family, kind))
        except BaseException as exc:  # handed to the caller
            made.append(exc)

    thread = threading.Thread(target=make, name=f"socket-in-{netns}")
    thread.start()
    thread.join()
    if isinstance(made[0], BaseException):
        raise made[0]
    return made[0]


def forward_main(argv: list[str] | None = None) -> int:
    """The forwarder process: create both TUNs, announce readiness, forward until SIGTERM."""
    parser = argparse.ArgumentParser(prog="python -m crossmaps.tools.lossylink forward")
    parser.add_argument("--rover-netns", required=True)
    parser.add_argument("--base-netns", required=True)
    parser.add_argument("--control", required=True, help="Unix socket path for commands")
    parser.add_argument("--tun", default=TUN_NAME)
    parser.add_argument("--delay-s", type=float, default=LinkConfig.one_way_delay_s)
    parser.add_argument("--loss", type=float, default=LinkConfig.loss_fraction)
    parser.add_argument("--seed", type=int, default=LinkConfig.seed)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: "
                                                   "%(message)s")
    config = LinkConfig(one_way_delay_s=args.delay_s, loss_fraction=args.loss, seed=args.seed)
    # Die with the harness (a SIGKILLed test must not leave a forwarder holding the TUNs).
    _libc().prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    rover_fd = open_tun(args.rover_netns, args.tun)
    base_fd = open_tun(args.base_netns, args.tun)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    forwarder = Forwarder(rover_fd, base_fd, config, args.control)
    logger.info("forwarding %s <-> %s (%s)", args.rover_netns, args.base_netns, config)
    forwarder.serve(stop)
    logger.info("stopped: %s", json.dumps(forwarder.stats()))
    return 0


# --------------------------------------------------------------------------------------------
# Namespaces


def _ip(*args: str) -> str:
    done = subprocess.run(["ip", *args], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise LinkUnavailableError(f"ip {' '.join(args)}: {done.stderr.strip()}")
    return done.stdout


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_namespaces() -> list[str]:
    """Delete cm-rover-<pid>-* and cm-base-<pid>-* namespaces whose pid is dead (a harness that
    was killed before its clean-up); returns the names removed."""
    removed = []
    for line in _ip("netns", "list").splitlines():
        name = line.split()[0] if line.strip() else ""
        match = re.fullmatch(rf"{NETNS_PREFIX}(?:rover|base)-(\d+)(?:-\d+)?", name)
        if match and not _pid_alive(int(match.group(1))):
            with contextlib.suppress(LinkUnavailableError):
                _ip("netns", "del", name)
                removed.append(name)
    return removed


class LossyLink:
    """Two namespaces joined by a forwarder process (a context manager that removes both).

    `rover_netns` holds `rover_ip`, `base_netns` holds `base_ip`; `exec_argv(netns)` prefixes a
    command so that it runs in one; `control` switches the blackout and reads the counts.
    `tcp_congestion_control` sets both namespaces' TCP algorithm (None: the kernel's default for
    a new namespace); it matters here: BBR ignores random loss, CUBIC backs off at each one.
    """

    _count = 0

    def __init__(self, config: LinkConfig | None = None, log_dir: str | Path | None = None,
                 tcp_congestion_control: str | None = None) -> None:
        reason = unavailable_reason()
        if reason:
            raise LinkUnavailableError(reason)
        self.config = config or LinkConfig()
        LossyLink._count += 1
        suffix = f"{os.getpid()}-{LossyLink._count}"
        self.rover_netns = f"{NETNS_PREFIX}rover-{suffix}"
        self.base_netns = f"{NETNS_PREFIX}base-{suffix}"
        self.rover_ip, self.base_ip = ROVER_IP, BASE_IP
        self._tmp = tempfile.TemporaryDirectory(prefix="crossmaps-link-")
        self.log_dir = Path(log_dir or self._tmp.name)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.control = LinkControl(Path(self._tmp.name) / "control.sock")
        self.tcp_congestion_control = tcp_congestion_control or ""
        """The algorithm in use in the namespaces (read back once they exist)."""
        self._forwarder: subprocess.Popen | None = None
        self._made: list[str] = []

    @staticmethod
    def exec_argv(netns: str) -> list[str]:
        return ["ip", "netns", "exec", netns]

    def _sysctl(self, netns: str, setting: str) -> None:
        done = subprocess.run([*self.exec_argv(netns), "sysctl", "-q", "-w", setting],
                              capture_output=True, text=True, check=False)
        if done.returncode != 0:
            raise LinkUnavailableError(f"sysctl {setting} in {netns}: {done.stderr.strip()}")

    def __enter__(self) -> LossyLink:
        try:
            self._start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _start(self) -> None:
        removed = remove_stale_namespaces()
        if removed:
            logger.info("removed stale namespaces %s", removed)
        for netns in (self.rover_netns, self.base_netns):
            _ip("netns", "add", netns)
            self._made.append(netns)
            _ip("-n", netns, "link", "set", "lo", "up")
            if Path("/proc/sys/net/ipv6").exists():
                # No IPv6 on the TUNs: no router solicitations or MLD reports on the link, so
                # only the traffic under test draws from the loss generator.
                for key in ("default", "all"):
                    self._sysctl(netns, f"net.ipv6.conf.{key}.disable_ipv6=1")
            if self.tcp_congestion_control:
                self._sysctl(netns, f"net.ipv4.tcp_congestion_control="
                                    f"{self.tcp_congestion_control}")
        self.tcp_congestion_control = subprocess.run(
            [*self.exec_argv(self.rover_netns), "sysctl", "-n",
             "net.ipv4.tcp_congestion_control"], capture_output=True, text=True,
            check=True).stdout.strip()
        cfg = self.config
        with (self.log_dir / "forwarder.log").open("ab") as log:
            self._forwarder = subprocess.Popen(
                [sys.executable, "-m", "crossmaps.tools.lossylink", "forward",
                 "--rover-netns", self.rover_netns, "--base-netns", self.base_netns,
                 "--control", self.control.path, "--delay-s", repr(cfg.one_way_delay_s),
                 "--loss", repr(cfg.loss_fraction), "--seed", str(cfg.seed)],
                stdout=log, stderr=subprocess.STDOUT, **child_options())
        deadline = time.monotonic() + _START_TIMEOUT_S
        while True:
            try:
                self.control.stats()
                break
            except OSError:
                if self._forwarder.poll() is not None or time.monotonic() > deadline:
                    log_text = (self.log_dir / "forwarder.log").read_text(errors="replace")
                    raise LinkUnavailableError(f"the forwarder did not start:\n{log_text}")\
                        from None
                time.sleep(0.05)
        for netns, address in ((self.rover_netns, self.rover_ip),
                               (self.base_netns, self.base_ip)):
            _ip("-n", netns, "addr", "add", f"{address}/{PREFIX_LEN}", "dev", TUN_NAME)
            _ip("-n", netns, "link", "set", TUN_NAME, "up")
        logger.info("lossy link %s (%s) <-> %s (%s): %s", self.rover_netns, self.rover_ip,
                    self.base_netns, self.base_ip, cfg)

    def close(self) -> None:
        if self._forwarder is not None and self._forwarder.poll() is None:
            self._forwarder.send_signal(signal.SIGTERM)
            try:
                self._forwarder.wait(5.0)
            except subprocess.TimeoutExpired:
                self._forwarder.kill()
                self._forwarder.wait()
        for netns in reversed(self._made):
            with contextlib.suppress(LinkUnavailableError):
                _ip("netns", "del", netns)
        self._made.clear()
        self._tmp.cleanup()


# --------------------------------------------------------------------------------------------
# The scenario


@dataclass
class _NetnsServices(Services):
    """`Services` whose processes may run in a network namespace."""

    def spawn_in(self, netns: str | None, name: str, *argv: str) -> subprocess.Popen:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
        prefix = LossyLink.exec_argv(netns) if netns else []
        with (self.log_dir / f"{name}.log").open("ab") as log:
            self.running[name] = subprocess.Popen(
                [*prefix, sys.executable, "-m", "crossmaps.cli", *argv], stdout=log,
                stderr=subprocess.STDOUT, env=env, **child_options())
        return self.running[name]


class _Recorder:
    """What reaches the base station, as the harness's own subscribers see it: the rover's
    frames and tile embeddings (payloads kept for the offline rebuild), its corrections, and
    the mapper's update events in the order they came."""

    def __init__(self, rover_id: str) -> None:
        self.rover_id = rover_id
        self.frames: dict[int, bytes] = {}
        self.tiles: dict[int, bytes] = {}
        self.corrections: list[bytes] = []
        self.fused: dict[int, tuple[float, float]] = {}
        """seq -> (sensor stamp, mapper wall time at fusion), in arrival order."""
        self.duplicate_updates = 0
        self.missed_updates = 0
        self.presence: list[tuple[float, bool]] = []
        """(wall time, alive) each time the rover's liveliness token appeared or vanished."""
        self._lock = threading.Lock()

    def _seq(self, payload: bytes, kind: type) -> int | None:
        from crossmaps.shared import wire

        try:
            message = wire.decode(payload, kind)
        except wire.WireError:
            return None
        return message.seq if message.rover_id == self.rover_id else None

    def on_frame(self, sample: Any) -> None:
        from crossmaps.shared import wire

        payload = sample.payload.to_bytes()
        seq = self._seq(payload, wire.Frame)
        if seq is not None:
            with self._lock:
                self.frames.setdefault(seq, payload)

    def on_tiles(self, sample: Any) -> None:
        from crossmaps.shared import wire

        payload = sample.payload.to_bytes()
        seq = self._seq(payload, wire.TileEmbeddings)
        if seq is not None:
            with self._lock:
                self.tiles.setdefault(seq, payload)

    def on_correction(self, sample: Any) -> None:
        with self._lock:
            self.corrections.append(sample.payload.to_bytes())

    def on_update(self, sample: Any) -> None:
        from crossmaps.shared import wire

        try:
            update = wire.decode(sample.payload.to_bytes(), wire.MapUpdate)
        except wire.WireError:
            return
        if update.rover_id != self.rover_id:
            return
        with self._lock:
            if update.seq in self.fused:
                self.duplicate_updates += 1
            else:
                self.fused[update.seq] = (update.stamp_s, update.fused_wall_s)

    def on_miss(self, miss: Any) -> None:
        with self._lock:
            self.missed_updates += int(miss.nb)

    def on_presence(self, sample: Any) -> None:
        import zenoh

        with self._lock:
            self.presence.append((time.time(), sample.kind != zenoh.SampleKind.DELETE))

    def presence_change(self, alive: bool, after_wall_s: float) -> float | None:
        """Wall time at which the rover's token first became `alive` after `after_wall_s`."""
        with self._lock:
            return next((w for w, a in self.presence if a == alive and w > after_wall_s), None)

    def first_fused_after(self, wall_s: float) -> tuple[int, float] | None:
        """(seq, wall) of the first fusion after `wall_s`."""
        with self._lock:
            later = [(w, seq) for seq, (_, w) in self.fused.items() if w > wall_s]
        if not later:
            return None
        wall, seq = min(later)
        return seq, wall

    def fused_count(self) -> int:
        with self._lock:
            return len(self.fused)


@dataclass
class LossyLinkReport:
    """What `run_lossy_link` measured (frames by sequence number, wall times in seconds)."""

    link: LinkConfig
    tcp_congestion_control: str
    speed: float
    blackout_s: float
    frames_sent: int
    """Frames the bridge put (its own count)."""
    frames_arrived: int
    """Frames that reached the base station (the router forwarded them to the harness)."""
    frames_fused: int
    """Frames whose map-update event the harness saw (once each)."""
    frames_dropped_bridge: int
    """Sent but never reached the base: dropped on the rover's side of the link (Zenoh's
    congestion control DROP while the link could not take them, or queued in a session that the
    blackout closed)."""
    frames_dropped_in_blackout: int
    """Of those, frames captured while the link was blacked out."""
    frames_counted_lost: int
    """Reached the base but not fused, each counted once by the mapper (join orphans,
    evictions, a full queue, invalid frames)."""
    frames_unexplained: int
    """sent - fused - dropped_bridge - counted_lost: frames nobody accounts for (0)."""
    half_fused: int
    """Frames fused without both parts having reached the base, plus the difference between
    the mapper's own fused count and the distinct update events (0)."""
    encoder_drops: dict[str, int]
    """Why the encoder made no tiles for frames that reached it (these frames are the mapper's
    join orphans)."""
    mapper_counters: dict[str, int]
    map_equal: bool
    map_cells: int
    """Cells (STM + LTM) compared."""
    map_max_abs_diff: float
    tiles_reencoded_equal: int
    """Fused frames whose received tiles equal the oracle's offline encoding of the frame."""
    max_put_ms: float
    """The bridge's longest `put()` of a frame (its own measurement)."""
    resume_after_blackout_s: float
    """Link healed -> first frame fused after it."""
    fresh_after_blackout_s: float
    """Link healed -> first fusion of a frame captured after the heal."""
    session_lost_after_blackout_s: float
    """Blackout start -> the router dropped the rover's session (its liveliness token vanished:
    Zenoh's lease expired); nan where the session survived the blackout."""
    session_back_after_heal_s: float
    """Link healed -> the rover's session was back (its token reappeared); nan if never lost."""
    service_exits: dict[str, int]
    """Router, mapper or encoder processes that exited during the stream (none may)."""
    bridge_exit: int
    link_stats: LinkStats
    lossy_seconds: float
    """Wall time the link was up (lossy) while the rover streamed."""
    lossy_bytes_rover_to_base: int
    """Bytes the forwarder delivered rover -> base while the link was up and the rover
    streamed."""
    frame_payload_bytes_mean: float
    frames_per_s_offered: float
    link_kbps_capacity: float
    """Rover -> base goodput of one bulk TCP stream over the same link after the scenario
    (kbit/s); nan when not probed."""
    log_dir: str

    @property
    def bytes_per_frame(self) -> float:
        """Wire bytes delivered rover -> base (IP packets: TCP/IP and Zenoh framing,
        retransmissions and keep-alives included) per frame that reached the base."""
        delivered = self.link_stats.rover_to_base.bytes_delivered
        return delivered / self.frames_arrived if self.frames_arrived else float("nan")

    @property
    def link_kbps_sustained(self) -> float:
        """Rover -> base throughput the lossy link carried while up (kbit/s, wire bytes)."""
        return 8e-3 * self.lossy_bytes_rover_to_base / self.lossy_seconds

    @property
    def offered_kbps(self) -> float:
        """What the rover's stream asked of the link (frame payloads only, kbit/s)."""
        return 8e-3 * self.frame_payload_bytes_mean * self.frames_per_s_offered


def _settle(recorder: _Recorder, client: Any, quiet_s: float) -> None:
    """Wait until nothing new is fused for `quiet_s` (past the mapper's join timeout) and the
    mapper's join buffer and queue are empty."""
    previous, since = -1, time.monotonic()
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        fused = recorder.fused_count()
        if fused != previous:
            previous, since = fused, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            counters = health_counters(client, "mapper")
            if counters.get("join_pending", 0) == 0 and counters.get("queue", 0) == 0:
                return
        time.sleep(0.2)
    raise FaultScenarioError("the mapper did not settle")


def _bridge_counts(log_path: Path) -> tuple[int, float]:
    """(frames sent, longest put in ms): the bridge's own counts, from its closing log line."""
    match = re.search(r"done, (\d+) frames sent\b.*?put_ms_max ([0-9.]+)",
                      log_path.read_text(errors="replace"))
    if match is None:
        raise FaultScenarioError(f"the bridge logged no closing counts ({log_path})")
    return int(match.group(1)), float(match.group(2))


PROBE_PORT = 7448


def tcp_goodput_kbps(net: LossyLink, seconds: float) -> float:
    """Rover -> base goodput (kbit/s) of one bulk TCP stream over `net` for `seconds`: what the
    link can carry, as opposed to what a stream asked of it."""
    server = socket_in(net.base_netns, kind=socket.SOCK_STREAM)
    client = socket_in(net.rover_netns, kind=socket.SOCK_STREAM)
    received = [0]
    with server, client:
        server.bind((net.base_ip, PROBE_PORT))
        server.listen(1)
        server.settimeout(30.0)

        def sink() -> None:
            conn, _ = server.accept()
            with conn:
                conn.settimeout(5.0)
                with contextlib.suppress(OSError):
                    while data := conn.recv(65536):
                        received[0] += len(data)

        thread = threading.Thread(target=sink, name="goodput-sink", daemon=True)
        thread.start()
        client.settimeout(30.0)
        client.connect((net.base_ip, PROBE_PORT))
        client.settimeout(0.2)
        chunk = bytes(16384)
        start = time.monotonic()
        while time.monotonic() - start < seconds:
            with contextlib.suppress(TimeoutError):
                client.send(chunk)
        got = received[0]
        client.shutdown(socket.SHUT_RDWR)
        thread.join(10.0)
    return 8e-3 * got / seconds


def run_lossy_link(speed: float = 1.0, lossy_s: float = 10.0, blackout_s: float = 15.0,
                   link: LinkConfig | None = None, scenario: str = "small-clean",
                   capacity_probe_s: float = 0.0, tcp_congestion_control: str | None = None,
                   log_dir: str | Path | None = None) -> LossyLinkReport:
    """Stream one simulated rover at `speed` over a lossy link: lossy for `lossy_s` after the
    first fused frame, blacked out for `blackout_s`, lossy again until the stream ends; then
    account for every frame and compare the mapper's stored map with an offline rebuild.
    With `capacity_probe_s` > 0, a bulk TCP stream then measures what the link can carry."""
    from crossmaps.services.bridge.node import declare_update_subscriber
    from crossmaps.shared.sim.world import SimWorld
    from crossmaps.shared.transport import ZenohFlags, open_session

    link = link or LinkConfig()
    world = SimWorld(scenario)
    fps = world.scenario.camera.fps
    stream_s = world.frame_count / fps / speed
    if lossy_s + blackout_s >= stream_s:
        raise ValueError(f"the stream lasts {stream_s:.1f} s: too short for {lossy_s} s lossy "
                         f"+ {blackout_s} s blackout")
    rover = "rover0"
    recorder = _Recorder(rover)
    oracle: dict[str, Any] = {}
    loader = threading.Thread(target=lambda: oracle.update(embedder=_load_oracle()),
                              name="oracle-loader", daemon=True)
    with contextlib.ExitStack() as stack:
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="crossmaps-lossy-")))
        logs = Path(log_dir or tmp)
        logs.mkdir(parents=True, exist_ok=True)
        net = stack.enter_context(LossyLink(link, logs, tcp_congestion_control))
        procs = _NetnsServices(logs)
        stack.callback(procs.stop)
        local = f"unixsock-stream/{tmp / 'router.sock'}"
        remote = f"tcp/{net.base_ip}:{ROUTER_PORT}"
        store = tmp / "map.sqlite"
        procs.spawn_in(net.base_netns, "router", "router", "--listen", remote, "--listen", local)
        wait_until(lambda: (tmp / "router.sock").exists(), 30.0, period_s=0.02,
                   what="router socket")
        procs.spawn_in(None, "mapper", "mapper", "--connect", local, "--store", str(store))
        procs.spawn_in(None, "encoder", "encoder", "--connect", local, "--encoder", "oracle")
        loader.start()
        session = stack.enter_context(open_session(ZenohFlags(connect=(local,))))
        client = alive_client(session, procs)
        keys = client.keys
        entities = [session.declare_subscriber(keys.frame(rover), recorder.on_frame),
                    session.declare_subscriber(keys.tiles(rover), recorder.on_tiles),
                    session.declare_subscriber(keys.correction(rover), recorder.on_correction),
                    session.liveliness().declare_subscriber(keys.rover_alive(rover),
                                                            recorder.on_presence, history=True),
                    *declare_update_subscriber(session, keys, recorder.on_update,
                                               recorder.on_miss)]
        stack.callback(lambda: [e.undeclare() for e in reversed(entities)])
        time.sleep(0.5)  # the harness's subscribers are known to the router
        procs.spawn_in(net.rover_netns, "bridge", "bridge", "--connect", remote, "--no-shm",
                       "--source", f"sim:{scenario}", "--rover-id", rover,
                       "--speed", repr(speed))
        wait_until(recorder.fused_count, 60.0, period_s=0.02, what="first fused frame")
        lossy_started, at_first = time.time(), net.control.stats()
        time.sleep(lossy_s)
        at_blackout = net.control.blackout(True)
        blackout_started = time.time()
        time.sleep(blackout_s)
        at_heal = net.control.blackout(False)
        healed = time.time()
        logger.info("link healed after %.1f s blackout", healed - blackout_started)
        resumed = wait_until(lambda: recorder.first_fused_after(healed), stream_s + 30.0,
                             period_s=0.02, what="first fused frame after the blackout")
        bridge_code = procs.running["bridge"].wait(stream_s + 60.0)
        if bridge_code != 0:
            raise FaultScenarioError(f"bridge exited with {bridge_code}\n{procs.logs()}")
        bridge_done, at_end = time.time(), net.control.stats()
        _settle(recorder, client, quiet_s=2.0)
        mapper = health_counters(client, "mapper")
        encoder = health_counters(client, "encoder")
        mapper_fused = next((r.frames_fused for r in client.stats().rovers
                             if r.rover_id == rover), 0)
        exits = procs.exited("router", "mapper", "encoder")
        final_stats = net.control.stats()
        mapper_proc = procs.running["mapper"]
        mapper_proc.send_signal(signal.SIGTERM)
        mapper_proc.wait(30.0)  # the store is closed: its last commit is on disk
        frames_sent, put_ms_max = _bridge_counts(logs / "bridge.log")
        capacity = tcp_goodput_kbps(net, capacity_probe_s) if capacity_probe_s > 0 else math.nan
        loader.join(STARTUP_TIMEOUT_S)
        if "embedder" not in oracle:
            raise FaultScenarioError("the offline oracle encoder did not load")
        comparison = _compare_with_rebuild(store, recorder, rover, oracle["embedder"])
        oracle["embedder"].close()

    sent = frames_sent
    arrived, encoded, fused = set(recorder.frames), set(recorder.tiles), set(recorder.fused)
    dropped_bridge = sent - len(arrived)
    counted = mapper_frame_losses(mapper)
    # Capture wall time of frame `seq` ~ offset + stamp / speed; the offset is set by the
    # quickest frame (a lower bound on every frame's latency).
    offset = min(wall - stamp / speed for stamp, wall in recorder.fused.values())
    fresh_wall = min((w for stamp, w in recorder.fused.values()
                      if offset + stamp / speed >= healed), default=math.nan)
    dark = {seq for seq in range(sent) if seq not in arrived
            and blackout_started <= offset + world.stamp_of(seq) / speed <= healed}
    lost_at = recorder.presence_change(False, blackout_started)
    back_at = recorder.presence_change(True, lost_at) if lost_at is not None else None
    up_rover_to_base = (at_blackout.rover_to_base.bytes_delivered
                        - at_first.rover_to_base.bytes_delivered
                        + at_end.rover_to_base.bytes_delivered
                        - at_heal.rover_to_base.bytes_delivered)
    frames = list(recorder.frames.values())
    return LossyLinkReport(
        link=link, tcp_congestion_control=net.tcp_congestion_control, speed=speed,
        blackout_s=healed - blackout_started, frames_sent=sent,
        frames_arrived=len(arrived), frames_fused=len(fused),
        frames_dropped_bridge=dropped_bridge, frames_dropped_in_blackout=len(dark),
        frames_counted_lost=counted,
        frames_unexplained=sent - len(fused) - dropped_bridge - counted,
        half_fused=len(fused - (arrived & encoded)) + abs(mapper_fused - len(fused)),
        encoder_drops={k: v for k, v in encoder.items() if k.startswith("drop.")},
        mapper_counters={k: v for k, v in mapper.items()
                         if k.startswith(("join.", "drop.", "missed."))},
        map_equal=comparison.equal, map_cells=comparison.cells,
        map_max_abs_diff=comparison.max_abs_diff,
        tiles_reencoded_equal=comparison.tiles_equal, max_put_ms=put_ms_max,
        resume_after_blackout_s=resumed[1] - healed,
        fresh_after_blackout_s=fresh_wall - healed,
        session_lost_after_blackout_s=math.nan if lost_at is None else lost_at - blackout_started,
        session_back_after_heal_s=math.nan if back_at is None else back_at - healed,
        service_exits=exits,
        bridge_exit=bridge_code, link_stats=final_stats,
        lossy_seconds=(blackout_started - lossy_started) + (bridge_done - healed),
        lossy_bytes_rover_to_base=up_rover_to_base,
        frame_payload_bytes_mean=sum(map(len, frames)) / len(frames) if frames else math.nan,
        frames_per_s_offered=fps * speed, link_kbps_capacity=capacity,
        log_dir=str(logs) if log_dir else "")


# --------------------------------------------------------------------------------------------
# The offline rebuild


def _load_oracle() -> Any:
    """The oracle encoder with its text model loaded (the slow part, done while streaming)."""
    from crossmaps.services.encoder.embedder import make_embedder
    from crossmaps.services.encoder.oracle import class_embeddings

    embedder = make_embedder("oracle")
    class_embeddings(("chair",))
    return embedder


@dataclass(frozen=True)
class _Comparison:
    equal: bool
    cells: int
    max_abs_diff: float
    tiles_equal: int


def _compare_with_rebuild(store: Path, recorder: _Recorder, rover_id: str,
                          embedder: Any) -> _Comparison:
    """Rebuild the rover's map from the frames the mapper fused, in its fusion order, with the
    mapper's core and config and the oracle's encoding of each received frame, and compare it
    cell by cell with the mapper's stored map (read-only, after the mapper stopped)."""
    import numpy as np

    from crossmaps.services.encoder.embedder import FrameForEncoding
    from crossmaps.services.mapper.config import load_mapper_config
    from crossmaps.services.mapper.fleet import FleetMap
    from crossmaps.services.mapper.store import MapStore, read_map_meta
    from crossmaps.shared import wire

    config = load_mapper_config(None).mapping
    meta = read_map_meta(store)
    if meta is None:
        raise FaultScenarioError(f"the mapper wrote no map file at {store}")
    dim, model_id = int(meta["dim"]), meta["model_id"]
    stored = FleetMap(config, dim)
    with MapStore(store, config, dim, model_id, read_only=True) as reader:
        reader.load_into(stored)

    rebuilt = FleetMap(config, dim)
    for payload in recorder.corrections:
        correction = wire.decode(payload, wire.MapCorrection)
        rebuilt.set_map_T_odom(correction.rover_id, correction.map_T_odom_matrix())
    order = sorted(recorder.fused.items(), key=lambda item: item[1][1])
    tiles_equal = 0
    for seq, _ in order:
        if seq not in recorder.frames or seq not in recorder.tiles:
            continue  # fused without both parts seen: half_fused counts it; the maps differ
        frame = wire.decode(recorder.frames[seq], wire.Frame)
        received = wire.decode(recorder.tiles[seq], wire.TileEmbeddings)
        item = FrameForEncoding(rgb=frame.decode_rgb(), class_image=frame.decode_class_image(),
                                class_names=frame.class_names, stamp_s=frame.stamp_s)
        vectors = embedder.embed_tiles([item], received.layout)[0]
        tiles = wire.TileEmbeddings.build(
            rover_id=frame.rover_id, seq=frame.seq, stamp_s=frame.stamp_s,
            model_id=embedder.model_id, layout=received.layout, embeddings=vectors,
            encoder_id="offline", encode_ms=0.0)
        tiles_equal += bool(np.array_equal(tiles.embeddings_array(),
                                           received.embeddings_array()))
        rebuilt.integrate(frame.rover_id, frame.stamp_s, frame.decode_depth_m(),
                          frame.intrinsics, frame.odom_T_camera_matrix(),
                          tiles.embeddings_array(), tiles.layout)

    equal, cells, worst = True, 0, 0.0
    if set(stored.rovers) != set(rebuilt.rovers):
        return _Comparison(False, 0, math.inf, tiles_equal)
    for rid, mine in rebuilt.rovers.items():
        theirs = stored.rovers[rid]
        equal &= mine.frames_fused == theirs.frames_fused
        equal &= bool(np.allclose(mine.map_T_odom, theirs.map_T_odom))
        for memory in ("stm", "ltm"):
            a, b = getattr(theirs, memory).gather(), getattr(mine, memory).gather()
            ia = np.lexsort(a["cells"].T[::-1])
            ib = np.lexsort(b["cells"].T[::-1])
            if not np.array_equal(a["cells"][ia], b["cells"][ib]):
                return _Comparison(False, cells, math.inf, tiles_equal)
            cells += len(ia)
            for name in a:
                x = np.asarray(a[name][ia], np.float64)
                y = np.asarray(b[name][ib], np.float64)
                if x.size:
                    worst = max(worst, float(np.max(np.abs(x - y))))
                equal &= bool(np.allclose(x, y, rtol=1e-5, atol=1e-6))
    return _Comparison(bool(equal), cells, worst, tiles_equal)


# --------------------------------------------------------------------------------------------
# The benchmark


def _figure(value: float, digits: int) -> float | None:
    """A rounded figure for JSON (None for nan or inf: JSON has neither)."""
    return round(value, digits) if math.isfinite(value) else None


def bench_lossy_link(speed: float = 1.0, lossy_s: float = 10.0, blackout_s: float = 15.0,
                     one_way_delay_s: float = 0.100, loss_fraction: float = 0.10,
                     seed: int = 0, scenario: str = "small-clean",
                     capacity_probe_s: float = 10.0,
                     tcp_congestion_control: str | None = None) -> dict:
    """`crossmaps bench lossy-link --json`: the lossy-link scenario once, its figures."""
    r = run_lossy_link(speed=speed, lossy_s=lossy_s, blackout_s=blackout_s,
                       link=LinkConfig(one_way_delay_s, loss_fraction, seed), scenario=scenario,
                       capacity_probe_s=capacity_probe_s,
                       tcp_congestion_control=tcp_congestion_control)
    up, down = r.link_stats.rover_to_base, r.link_stats.base_to_rover
    return {
        "one_way_delay_ms": round(1e3 * r.link.one_way_delay_s, 1),
        "loss_fraction": r.link.loss_fraction,
        "tcp_congestion_control": r.tcp_congestion_control,
        "blackout_s": _figure(r.blackout_s, 2),
        "frames_sent": r.frames_sent,
        "frames_arrived": r.frames_arrived,
        "frames_fused": r.frames_fused,
        "frames_dropped_bridge": r.frames_dropped_bridge,
        "frames_dropped_in_blackout": r.frames_dropped_in_blackout,
        "frames_counted_lost": r.frames_counted_lost,
        "frames_unexplained": r.frames_unexplained,
        "half_fused": r.half_fused,
        "encoder_drops": r.encoder_drops,
        "map_equal": r.map_equal,
        "map_cells": r.map_cells,
        "map_max_abs_diff": _figure(r.map_max_abs_diff, 9),
        "max_put_ms": _figure(r.max_put_ms, 3),
        "resume_after_blackout_s": _figure(r.resume_after_blackout_s, 2),
        "fresh_after_blackout_s": _figure(r.fresh_after_blackout_s, 2),
        "session_lost_after_blackout_s": _figure(r.session_lost_after_blackout_s, 2),
        "session_back_after_heal_s": _figure(r.session_back_after_heal_s, 2),
        "service_exits": r.service_exits,
        "frame_payload_bytes": _figure(r.frame_payload_bytes_mean, 0),
        "bytes_per_frame": _figure(r.bytes_per_frame, 0),
        "offered_kbps": _figure(r.offered_kbps, 1),
        "link_kbps_sustained": _figure(r.link_kbps_sustained, 1),
        "link_kbps_capacity": _figure(r.link_kbps_capacity, 1),
        "frames_per_s_offered": r.frames_per_s_offered,
        "frames_per_s_sustained": round(r.frames_arrived / r.lossy_seconds, 2),
        **{f"{name}_{what}": getattr(stats, what) for name, stats in
           (("rover_to_base", up), ("base_to_rover", down))
           for what in ("packets_in", "packets_delivered", "packets_lost",
                        "packets_blacked_out", "bytes_delivered")},
    }


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] != "forward":
        print("usage: python -m crossmaps.tools.lossylink forward --rover-netns NS --base-netns NS "
              "--control PATH [--delay-s S] [--loss P] [--seed N]", file=sys.stderr)
        return 2
    return forward_main(argv[1:])


if __name__ == "__main__":
    sys.exit(main())

