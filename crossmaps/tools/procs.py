"""Child processes of the tools and benches: free ports, `python -m crossmaps.cli` services that
log to files of their own, and waiting for a port to accept connections.

Every child is started with ``child_options()`: on Linux it asks the kernel
(prctl PR_SET_PDEATHSIG, through ctypes: no dependency for one system call) to send it SIGTERM
when the thread that started it dies, so a bench or tool stopped by SIGTERM, SIGKILL or a crash
leaves no orphan behind; a stop by SIGINT or SIGTERM that runs the tool's clean-up stops its
children first anyway."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path


class ServiceStartError(RuntimeError):
    """A child service did not reach a start-up milestone."""


_PR_SET_PDEATHSIG = 1


def _die_with(parent_pid: int) -> None:
    """In the child, before exec: SIGTERM when the parent dies (and at once if it already
    did, between the fork and here)."""
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        return  # not Linux: the tools' own clean-up is all there is
    if os.getppid() != parent_pid:
        os.kill(os.getpid(), signal.SIGTERM)


def child_options() -> dict:
    """Keyword arguments for subprocess.Popen so that the child dies with this process."""
    if sys.platform != "linux":
        return {}
    parent = os.getpid()
    return {"preexec_fn": lambda: _die_with(parent)}


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a running process so far (Linux /proc), or None."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def sim_bridge_argv(zenoh_argv: list[str], scenario: str, rover: int, rovers: int,
                    speed: str, *options: str) -> list[str]:
    """`crossmaps bridge` arguments for simulated rover `rover` of `rovers` in `scenario`, named
    rover<N>, with `zenoh_argv` (--connect ...) and further `options` (--source-option ...)."""
    return ["bridge", *zenoh_argv, "--source", f"sim:{scenario}", "--rover-id", f"rover{rover}",
            "--speed", speed, "--source-option", f"rover_index={rover}",
            "--source-option", f"rover_count={rovers}", *options]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Services:
    """`python -m crossmaps.cli` processes, each logging to a file of its own."""

    log_dir: Path
    running: dict[str, subprocess.Popen] = field(default_factory=dict)

    def spawn(self, name: str, *argv: str) -> subprocess.Popen:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
        with (self.log_dir / f"{name}.log").open("ab") as log:
            self.running[name] = subprocess.Popen(
                [sys.executable, "-m", "crossmaps.cli", *argv], stdout=log,
                stderr=subprocess.STDOUT, env=env, **child_options())
        return self.running[name]

    def kill(self, name: str) -> None:
        """SIGKILL (no clean-up at all: what a crash or a power cut does to a process)."""
        proc = self.running[name]
        proc.send_signal(signal.SIGKILL)
        proc.wait()

    def exited(self, *names: str) -> dict[str, int]:
        """Exit codes of the named processes (all by default) that are no longer running."""
        return {n: code for n in names or tuple(self.running)
                if (code := self.running[n].poll()) is not None}

    def wait_log(self, name: str, text: str, timeout_s: float) -> None:
        """Wait until `name`'s log holds `text` (a start-up milestone)."""
        deadline = time.monotonic() + timeout_s
        path = self.log_dir / f"{name}.log"
        while text not in path.read_text(errors="replace"):
            if time.monotonic() > deadline or self.exited(name):
                raise ServiceStartError(f"{name} never logged {text!r}\n{self.logs()}")
            time.sleep(0.1)

    def logs(self, lines: int = 12) -> str:
        out = []
        for name in self.running:
            text = (self.log_dir / f"{name}.log").read_text(errors="replace").splitlines()
            out.append(f"--- {name}\n" + "\n".join(text[-lines:]))
        return "\n".join(out)

    def stop(self, timeout_s: float = 10.0) -> None:
        """SIGTERM to every service (the last started first), then to the router once they
        are gone, so that none closes its session on a router that is going too; each group
        gets `timeout_s`, then SIGKILL."""
        order = list(reversed(self.running.items()))
        for group in ([p for n, p in order if n != "router"],
                      [p for n, p in order if n == "router"]):
            for proc in group:
                if proc.poll() is None:
                    proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + timeout_s
            for proc in group:
                try:
                    proc.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


@contextmanager
def services(log_dir: str | Path | None = None) -> Iterator[Services]:
    with tempfile.TemporaryDirectory(prefix="crossmaps-faults-") as tmp:
        procs = Services(Path(log_dir or tmp))
        procs.log_dir.mkdir(parents=True, exist_ok=True)
        try:
            yield procs
        finally:
            procs.stop()


def wait_port(port: int, timeout_s: float = 30.0) -> float:
    """Wall time (time.time()) at which 127.0.0.1:`port` first accepts a TCP connection."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.1):
                return time.time()
        except OSError:
            time.sleep(0.005)
    raise ServiceStartError(f"nothing listens on port {port} after {timeout_s} s")
