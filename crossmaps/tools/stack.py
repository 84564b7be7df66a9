"""`crossmaps up`: the whole stack on one machine, each service a process of its own.

By default it drives a simulated fleet through the label-oracle encoder (an evaluation device
that needs no GPU and no model download): a router on 127.0.0.1, the mapper, an encoder, the
query service and one bridge per rover. When the rovers have finished it prints the map's
statistics and answers the scenario's questions, then keeps serving until Ctrl-C (or exits, with
--exit-when-done). Ctrl-C stops every process cleanly. A recorded source (`--source`) is one
rover whose recording's own frame is the map: the mapper is told so (rover0 placed at the
identity), as a deployment's mapper config would place a rover that no SLAM corrects.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from crossmaps.tools.procs import free_port

logger = logging.getLogger(__name__)

DEFAULT_SCENARIO = "office-noisy"


def add_up_arguments(parser: argparse.ArgumentParser) -> None:
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--scenario", default=None,
                        help=f"simulated scenario (a shipped name or a TOML file; default "
                             f"{DEFAULT_SCENARIO})")
    source.add_argument("--source", default=None,
                        help="a recorded source instead (tum:DIR, rosbag:PATH): one rover")
    parser.add_argument("--encoder", default="oracle",
                        help="oracle (default, simulator only) or open_clip")
    parser.add_argument("--embedder-option", action="append", default=None, metavar="KEY=VALUE")
    parser.add_argument("--rovers", type=int, default=2, help="simulated rovers (default 2)")
    parser.add_argument("--speed", default="1.0", help="replay speed, or 'max'")
    parser.add_argument("--router", default=None, metavar="ENDPOINT",
                        help="router endpoint to serve (default tcp/127.0.0.1:<free port>)")
    parser.add_argument("--http", default="127.0.0.1:8000", metavar="HOST:PORT",
                        help="where the query service listens (default 127.0.0.1:8000)")
    parser.add_argument("--store", default=None, metavar="FILE", help="mapper's map file")
    parser.add_argument("--no-shm", action="store_true", help="disable Zenoh shared memory")
    parser.add_argument("--exit-when-done", action="store_true",
                        help="stop everything once the rovers have finished")
    parser.add_argument("--rerun", default=None, metavar="FILE|spawn",
                        help="record the live map for Rerun: into an .rrd file, or to a viewer "
                             "it spawns")


@dataclass
class Stack:
    """The processes of a running stack."""

    router_endpoint: str
    processes: dict[str, subprocess.Popen] = field(default_factory=dict)

    def spawn(self, name: str, argv: list[str]) -> subprocess.Popen:
        command = [sys.executable, "-m", "crossmaps.cli", *argv]
        logger.info("starting %s: %s", name, " ".join(argv))
        self.processes[name] = subprocess.Popen(command)
        return self.processes[name]

    def stop(self, timeout_s: float = 10.0) -> None:
        for proc in self.processes.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for name, proc in self.processes.items():
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                logger.warning("%s did not stop; killing it", name)
                proc.kill()
                proc.wait()
                continue
            if proc.returncode != 0:
                logger.warning("%s stopped with exit status %s", name, proc.returncode)


def up(args: argparse.Namespace) -> int:
    endpoint = args.router or f"tcp/127.0.0.1:{free_port()}"
    zenoh_argv = ["--connect", endpoint] + (["--no-shm"] if args.no_shm else [])
    stack = Stack(endpoint)
    stop = threading.Event()
    from crossmaps.shared.progress import QUIET_ENV, progress_enabled

    show_progress = progress_enabled()
    os.environ[QUIET_ENV] = "1"  # one bar, up's own, not one per service
    watcher = None
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    placement = tempfile.TemporaryDirectory(prefix="crossmaps-up-")
    try:
        stack.spawn("router", ["router", "--listen", endpoint]
                    + (["--no-shm"] if args.no_shm else []))
        mapper_argv = ["mapper", *zenoh_argv] + (["--store", args.store] if args.store else [])
        if args.source is not None:
            config = Path(placement.name) / "mapper.toml"
            config.write_text("[rovers.rover0]\nxy_yaw = [0.0, 0.0, 0.0]\n")
            mapper_argv += ["--mapper-config", str(config)]
        stack.spawn("mapper", mapper_argv)
        encoder_argv = ["encoder", *zenoh_argv, "--encoder", args.encoder]
        for option in args.embedder_option or []:
            encoder_argv += ["--embedder-option", option]
        scenario = None
        if args.source is None:
            scenario = args.scenario or DEFAULT_SCENARIO
            if args.encoder == "oracle":
                label_noise = _scenario_label_noise(scenario)
                encoder_argv += ["--embedder-option", f"label_noise={label_noise}"]
        stack.spawn("encoder", encoder_argv)
        if args.http:
            stack.spawn("query", ["query", *zenoh_argv, "--http", args.http])
        _wait_for_services(endpoint, stop)
        from crossmaps.tools.watch import StackWatcher

        watcher = StackWatcher(endpoint, _frame_total(scenario, args.rovers), args.rerun,
                               show_progress)
        bridges = []
        if scenario is not None:
            for i in range(args.rovers):
                bridges.append(stack.spawn(f"bridge{i}", [
                    "bridge", *zenoh_argv, "--source", f"sim:{scenario}",
                    "--rover-id", f"rover{i}", "--speed", args.speed,
                    "--source-option", f"rover_index={i}",
                    "--source-option", f"rover_count={args.rovers}"]))
        else:
            bridges.append(stack.spawn("bridge0", ["bridge", *zenoh_argv, "--source",
                                                   args.source, "--rover-id", "rover0",
                                                   "--speed", args.speed]))
        while not stop.is_set() and any(b.poll() is None for b in bridges):
            stop.wait(0.5)
            watcher.step()
            for name, proc in stack.processes.items():
                if not name.startswith("bridge") and proc.poll() is not None:
                    logger.error("%s exited with %s; stopping the stack", name, proc.returncode)
                    return 1
        if not stop.is_set():
            time.sleep(1.0)  # let the last frames through the encoder and the mapper
            watcher.bar.close()
            _report(endpoint, scenario)
            watcher.record_answers(_scenario_texts(scenario))
            watcher.close()
            watcher = None
            if not args.exit_when_done:
                if args.http:
                    logger.info("query service on http://%s (Ctrl-C to stop)", args.http)
                stop.wait()
        return 0
    finally:
        if watcher is not None:
            watcher.close()
        stack.stop()
        placement.cleanup()


def _frame_total(scenario: str | None, rovers: int) -> int | None:
    """Frames the simulated rovers will send (None for a recorded source)."""
    if scenario is None:
        return None
    from crossmaps.shared.sim.world import SimWorld

    return sum(len(SimWorld(scenario, rover_index=i, rover_count=rovers)) for i in range(rovers))


def _scenario_texts(scenario: str | None) -> list[str]:
    if scenario is None:
        return []
    from crossmaps.shared.sim.scenario import load_scenario

    return [spec.text for spec in load_scenario(scenario).queries]


def _scenario_label_noise(scenario: str) -> float:
    from crossmaps.shared.sim.scenario import load_scenario

    return float(load_scenario(scenario).noise.label_noise)


def _wait_for_services(endpoint: str, stop: threading.Event) -> None:
    from crossmaps.shared.client import MapClient
    from crossmaps.shared.transport import ZenohFlags, open_session

    with open_session(ZenohFlags(connect=(endpoint,))) as session:
        client = MapClient(session)
        deadline = time.monotonic() + 120.0
        while not stop.is_set() and time.monotonic() < deadline:
            if all(client.alive().values()):
                return
            stop.wait(0.3)
    if not stop.is_set():
        raise RuntimeError("the mapper and the encoder did not come up within 120 s")


def _report(endpoint: str, scenario: str | None) -> None:
    """Print the map's statistics and the answers to the scenario's questions."""
    from crossmaps.shared.client import MapClient
    from crossmaps.shared.transport import ZenohFlags, open_session

    with open_session(ZenohFlags(connect=(endpoint,))) as session:
        client = MapClient(session)
        stats = client.stats()
        print(f"map: {stats.cells} cells, extent {stats.extent_m}, rovers "
              + ", ".join(f"{r.rover_id} ({r.frames_fused} frames"
                          f"{'' if r.placed else ', not placed yet'})" for r in stats.rovers))
        if scenario is None:
            return
        from crossmaps.shared.sim.scenario import load_scenario

        for spec in load_scenario(scenario).queries:
            _, vectors = client.embed_text([spec.text])
            reply = client.score(vectors[0], memory="ltm", top_k=1)
            best = reply.targets[0] if reply.targets else None
            where = ("nothing scored" if best is None else
                     f"({best.x_m:.2f}, {best.y_m:.2f}) m, p {best.probability:.2f}"
                     + ("" if reply.found else ", not found"))
            truth = "absent" if spec.absent else spec.class_name
            print(f"  {spec.text!r:32} -> {where}   [truth: {truth}]")
