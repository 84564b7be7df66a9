"""Shared fixtures for integration tests: the real services as separate processes on 127.0.0.1.

`pipeline` starts a Zenoh router (`crossmaps router`), the mapper and an oracle encoder, each a
process of its own as in a deployment, and waits for their liveliness tokens; `two_rover_map`
then drives two simulated rovers of small-clean through it (`crossmaps bridge --speed max`) and
waits until the map holds both. Both are session-scoped: the stack takes ~10 s to start (the
oracle's text model loads in ~8 s) and is shared by every integration test that asks for it.

Zenoh runs on loopback with multicast scouting off (shared/transport.py does that for every
session), so concurrent test runs on one machine do not find each other. Each process logs to
a file; a failure to start shows the tail of the logs.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from crossmaps.tools.procs import free_port

STARTUP_TIMEOUT_S = 90.0
SCENARIO = "small-clean"


@dataclass
class Processes:
    """Service processes started with `python -m crossmaps.cli`, logging to files."""

    log_dir: Path
    running: dict[str, subprocess.Popen] = field(default_factory=dict)

    def spawn(self, name: str, *argv: str, module: str = "crossmaps.cli") -> subprocess.Popen:
        log = (self.log_dir / f"{name}.log").open("wb")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.running[name] = subprocess.Popen([sys.executable, "-m", module, *argv],
                                              stdout=log, stderr=subprocess.STDOUT, env=env)
        log.close()
        return self.running[name]

    def logs(self, lines: int = 15) -> str:
        out = []
        for name in self.running:
            text = (self.log_dir / f"{name}.log").read_text(errors="replace").splitlines()
            out.append(f"--- {name} (last {lines} lines)\n" + "\n".join(text[-lines:]))
        return "\n".join(out)

    def check_running(self, *names: str) -> None:
        for name in names or tuple(self.running):
            code = self.running[name].poll()
            if code is not None:
                raise RuntimeError(f"{name} exited with {code}\n{self.logs()}")

    def wait(self, name: str, timeout_s: float) -> int:
        try:
            return self.running[name].wait(timeout_s)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"{name} still running after {timeout_s} s\n{self.logs()}") \
                from None

    def stop(self, name: str | None = None, timeout_s: float = 10.0) -> None:
        """SIGTERM, then SIGKILL after `timeout_s` (all processes, newest first, by default)."""
        names = [name] if name else list(reversed(self.running))
        for n in names:
            if self.running[n].poll() is None:
                self.running[n].send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for n in names:
            proc = self.running[n]
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@dataclass(frozen=True)
class Pipeline:
    """A running router, mapper and encoder."""

    endpoint: str
    processes: Processes

    def bridge_argv(self, rover_index: int, rover_count: int, scenario: str = SCENARIO,
                    speed: str = "max") -> list[str]:
        return ["bridge", "--connect", self.endpoint, "--source", f"sim:{scenario}",
                "--source-option", f"rover_index={rover_index}",
                "--source-option", f"rover_count={rover_count}",
                "--speed", speed, "--rover-id", f"rover{rover_index}"]


@pytest.fixture(scope="session")
def pipeline(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Pipeline]:
    """Router, mapper and oracle encoder as separate processes, alive."""
    from crossmaps.shared.client import MapClient, ServiceError
    from crossmaps.shared.transport import ZenohFlags, open_session

    processes = Processes(tmp_path_factory.mktemp("services"))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    try:
        processes.spawn("router", "router", "--listen", endpoint)
        processes.spawn("encoder", "encoder", "--connect", endpoint, "--encoder", "oracle")
        processes.spawn("mapper", "mapper", "--connect", endpoint)
        with open_session(ZenohFlags(connect=(endpoint,))) as session:
            client = MapClient(session)
            deadline = time.monotonic() + STARTUP_TIMEOUT_S
            while not all(client.alive().values()):
                processes.check_running()
                if time.monotonic() > deadline:
                    raise ServiceError(f"services not alive\n{processes.logs()}")
                time.sleep(0.2)
        yield Pipeline(endpoint, processes)
    finally:
        processes.stop()


@pytest.fixture(scope="session")
def two_rover_map(pipeline: Pipeline) -> Pipeline:
    """Two simulated small-clean rovers driven through the pipeline to the end of their lap."""
    from crossmaps.shared.client import MapClient
    from crossmaps.shared.transport import ZenohFlags, open_session

    names = [f"bridge{i}" for i in range(2)]
    for i, name in enumerate(names):
        pipeline.processes.spawn(name, *pipeline.bridge_argv(i, 2))
    for name in names:
        try:
            code = pipeline.processes.wait(name, STARTUP_TIMEOUT_S)
        except RuntimeError as exc:
            raise RuntimeError(f"{exc}\n--- health\n{_health_report(pipeline.endpoint)}") \
                from None
        if code != 0:
            raise RuntimeError(f"{name} exited with {code}\n{pipeline.processes.logs()}")
    # The last frames may still be in the encoder or the mapper: wait until fusion settles.
    with open_session(ZenohFlags(connect=(pipeline.endpoint,))) as session:
        client = MapClient(session)
        previous, deadline = -1, time.monotonic() + 20.0
        while time.monotonic() < deadline:
            stats = client.stats()
            fused = sum(r.frames_fused for r in stats.rovers)
            if len(stats.rovers) == 2 and fused == previous:
                break
            previous = fused
            time.sleep(0.5)
    pipeline.processes.check_running("router", "mapper", "encoder")
    return pipeline


def _health_report(endpoint: str) -> str:
    """Every service's health counters, one line each (for failure messages)."""
    from crossmaps.shared.client import MapClient
    from crossmaps.shared.transport import ZenohFlags, open_session

    with open_session(ZenohFlags(connect=(endpoint,))) as session:
        return "\n".join(f"{h.service}/{h.instance_id}: {h.counters}"
                         for h in MapClient(session).health())
