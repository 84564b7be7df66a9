"""No orphans: a bench stopped by SIGTERM or killed outright takes its services with it (each
child asks the kernel for SIGTERM when its parent dies: `tools/procs.child_options`)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from crossmaps.cli import MAPPER_SHUTDOWN_GRACE_S

pytestmark = pytest.mark.integration


def _children(pid: int) -> set[int]:
    found = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.add(int(stat.parent.name))
    return found


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:200]
    except OSError:
        return "?"


def _alive(pid: int) -> bool:
    """Running (a zombie waiting for init to reap it is gone)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(sys.platform != "linux", reason="PR_SET_PDEATHSIG is Linux's")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_a_stopped_bench_leaves_no_child(sig: signal.Signals) -> None:
    bench = subprocess.Popen([sys.executable, "-m", "crossmaps.cli", "--quiet", "bench",
                              "pipeline", "--quick", "--json"], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120.0
        children: set[int] = set()
        while len(children) < 4:  # router, mapper, encoder, bridge
            assert time.monotonic() < deadline and bench.poll() is None, "no services started"
            time.sleep(0.2)
            children = _children(bench.pid)
        os.kill(bench.pid, sig)
        bench.wait(30)
        # A clean stop takes a second or two; a stuck one ends by the services' grace
        # (cli.SHUTDOWN_GRACE_S, the mapper's MAPPER_SHUTDOWN_GRACE_S).
        deadline = time.monotonic() + MAPPER_SHUTDOWN_GRACE_S + 15.0
        while any(_alive(pid) for pid in children) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not {pid: _cmdline(pid) for pid in children if _alive(pid)}
    finally:
        if bench.poll() is None:
            bench.kill()
            bench.wait()


@pytest.mark.parametrize("service", [
    ["mapper"],
    ["encoder", "--encoder", "oracle"],
    ["bridge", "--source", "sim:small-clean", "--rover-id", "r0"],
])
def test_a_service_waiting_for_its_router_stops_on_sigterm(service: list[str]) -> None:
    """A client waits for its router inside zenoh's native code, where no signal handler runs:
    a service whose router went first must still stop when told (`open_session`'s `stop`)."""
    from crossmaps.tools.procs import free_port

    proc = subprocess.Popen([sys.executable, "-m", "crossmaps.cli", service[0], "--connect",
                             f"tcp/127.0.0.1:{free_port()}", *service[1:]],
                            stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(4.0)  # imports done, the session waiting for a router that never comes
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


STUCK_SERVICE = """
import threading, time
from crossmaps.cli import _stop_on_signals
stop = _stop_on_signals(grace_s=1.0)
print("ready", flush=True)
threading.Event().wait()  # a shutdown stuck on something that never comes
"""


def test_a_service_stuck_in_its_shutdown_leaves_after_its_grace() -> None:
    proc = subprocess.Popen([sys.executable, "-c", STUCK_SERVICE], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        started = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 1
        assert time.monotonic() - started >= 1.0
        assert "leaving now" in (proc.stderr.read() if proc.stderr else "")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


GIL_HOLDING_SERVICE = """
import ctypes
from crossmaps.cli import _stop_on_signals
stop = _stop_on_signals(grace_s=1.0)
print("ready", flush=True)
stop.wait()
ctypes.PyDLL(None).sleep(120)  # a native call that keeps the GIL: no Python thread runs
"""


def test_a_service_whose_stop_holds_the_gil_is_ended_by_its_alarm() -> None:
    """Its grace thread cannot run; the alarm set by the signal, acted on by the kernel, ends
    it ALARM_AFTER_GRACE_S after its grace."""
    from crossmaps.cli import ALARM_AFTER_GRACE_S

    proc = subprocess.Popen([sys.executable, "-c", GIL_HOLDING_SERVICE],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        started = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == -signal.SIGALRM
        assert time.monotonic() - started >= 1.0 + ALARM_AFTER_GRACE_S - 0.5
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()

