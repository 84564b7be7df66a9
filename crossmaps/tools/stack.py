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
import collections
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

from crossmaps.tools.procs import child_options, free_port, sim_bridge_argv

ERROR_LINES = 20
"""Lines of a service's stderr kept to say why it failed."""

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
    parser.add_argument("--ros2-out", action="append", default=None, metavar="TEXT",
                        help="also run `crossmaps ros2-out` for a view of these texts "
                             "(repeat it), on the stack's router (needs --http)")
    parser.add_argument("--shards", type=int, default=1, metavar="N",
                        help="split the map across N mapper shards (shard0..shardN-1, each "
                             "its own process and store: FILE.shardK.EXT); the query service "
                             "asks them all (default 1: one mapper)")
    parser.add_argument("--rerun", default=None, metavar="FILE|spawn",
                        help="record the live map for Rerun: into an .rrd file, or to a viewer "
                             "it spawns")


@dataclass
class Stack:
    """The processes of a running stack. Each one's stderr is copied to ours line by line, and
    its last `ERROR_LINES` lines kept, so that a service that fails can be reported with its
    reason (`last_lines`)."""

    router_endpoint: str
    processes: dict[str, subprocess.Popen] = field(default_factory=dict)
    _stderr: dict[str, collections.deque[str]] = field(default_factory=dict)
    _copiers: list[threading.Thread] = field(default_factory=list)

    def spawn(self, name: str, argv: list[str], module: str = "crossmaps.cli"
              ) -> subprocess.Popen:
        """Start `python -m module argv` (the crossmaps command by default) as `name`."""
        command = [sys.executable, "-m", module, *argv]
        logger.info("starting %s: %s", name, " ".join(argv))
        proc = subprocess.Popen(command, stderr=subprocess.PIPE, **child_options())
        self.processes[name] = proc
        kept = self._stderr[name] = collections.deque(maxlen=ERROR_LINES)
        copier = threading.Thread(target=_copy_lines, args=(proc, kept), daemon=True,
                                  name=f"stderr-{name}")
        copier.start()
        self._copiers.append(copier)
        return proc

    def last_lines(self, name: str) -> str:
        """The last lines `name` wrote to stderr (what it said before it failed)."""
        proc = self.processes[name]
        if proc.poll() is not None and proc.stderr is not None:
            # The copier reads to the end of the pipe once the process is gone: wait for it.
            for copier in self._copiers:
                if copier.name == f"stderr-{name}":
                    copier.join(timeout=2.0)
        return "\n".join(self._stderr.get(name, ()))

    def failed(self, names: tuple[str, ...] | None = None) -> str | None:
        """The first of `names` (all by default) that is no longer running, or None."""
        for name in names or tuple(self.processes):
            if self.processes[name].poll() is not None:
                return name
        return None

    def failure_report(self, name: str) -> str:
        """What to tell the user about a service that exited: its status and last lines."""
        return (f"{name} exited with status {self.processes[name].returncode}; its last "
                f"lines:\n{self.last_lines(name)}")

    def stop(self, timeout_s: float = 10.0) -> None:
        """SIGTERM to every service, then to the router once they are gone: a service that
        closes its session while the router goes too may wait on it (ros2-out took over 10 s
        in a clean-clone CI run). Each group gets `timeout_s`, then SIGKILL."""
        services = {n: p for n, p in self.processes.items() if n != "router"}
        router = {n: p for n, p in self.processes.items() if n == "router"}
        for group in (services, router):
            self._stop_group(group, timeout_s)
        for copier in self._copiers:
            copier.join(timeout=1.0)

    @staticmethod
    def _stop_group(group: dict[str, subprocess.Popen], timeout_s: float) -> None:
        for proc in group.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for name, proc in group.items():
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                logger.warning("%s did not stop; killing it", name)
                proc.kill()
                proc.wait()
                continue
            if proc.returncode != 0:
                logger.warning("%s stopped with exit status %s", name, proc.returncode)


def _copy_lines(proc: subprocess.Popen, kept: collections.deque[str]) -> None:
    """Copy a child's stderr to ours as it comes, keeping its last lines."""
    assert proc.stderr is not None
    with proc.stderr:
        for line in iter(proc.stderr.readline, b""):
            try:
                sys.stderr.buffer.write(line)
                sys.stderr.flush()
            except (AttributeError, ValueError, OSError):
                pass  # our stderr is gone or not a byte stream (a test's capture): keep reading
            kept.append(line.decode(errors="replace").rstrip("\n"))


UP_REGION_CHUNKS = 1
"""`up`'s scenarios are rooms of about 10 m: regions of one chunk (3.2 m) split them between
the shards (the default 12.8 m would put most of a room in one)."""


def shard_ids(count: int) -> list[str]:
    return [f"shard{i}" for i in range(count)]


def shard_argvs(zenoh_argv: list[str], count: int, store: str | None, config_dir: Path,
                settings: str) -> list[tuple[str, list[str]]]:
    """(name, argv) of each of `count` mapper shards: its shard id, the stack's mapper
    settings with the shard set, and a store of its own beside `store` (FILE.shardK.EXT)."""
    config = config_dir / "shards.toml"
    ids = shard_ids(count)
    config.write_text(settings + "[shards]\nshard_ids = [" + ", ".join(f'"{i}"' for i in ids)
                      + f"]\nregion_chunks = {UP_REGION_CHUNKS}\n")
    out = []
    for shard in ids:
        argv = ["mapper", *zenoh_argv, "--shard-id", shard, "--mapper-config", str(config)]
        if store:
            path = Path(store)
            argv += ["--store", str(path.with_name(f"{path.stem}.{shard}{path.suffix}"))]
        out.append((shard, argv))
    return out


def up(args: argparse.Namespace) -> int:
    if args.shards < 1:
        logger.error("--shards must be at least 1")
        return 2
    if args.shards > 1 and (args.rerun or args.ros2_out or not args.http):
        logger.error("--shards N > 1 needs the query service (--http) and takes neither "
                     "--rerun nor --ros2-out yet (views and recordings ask one mapper)")
        return 2
    endpoint = args.router or f"tcp/127.0.0.1:{free_port()}"
    zenoh_argv = ["--connect", endpoint] + (["--no-shm"] if args.no_shm else [])
    stack = Stack(endpoint)
    stop = threading.Event()
    from crossmaps.shared.progress import QUIET_ENV, progress_enabled
    from crossmaps.shared.transport import SessionAbandonedError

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
        settings = _mapper_settings(args.encoder, args.source is not None)
        if settings:
            config = Path(placement.name) / "mapper.toml"
            config.write_text(settings)
            mapper_argv += ["--mapper-config", str(config)]
        if args.shards == 1:
            stack.spawn("mapper", mapper_argv)
        else:
            for shard, argv in shard_argvs(zenoh_argv, args.shards, args.store,
                                           Path(placement.name), settings):
                stack.spawn(shard, argv)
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
        if args.ros2_out and not args.http:
            logger.error("--ros2-out needs the query service (--http)")
            return 2
        query_argv = ["query", *zenoh_argv, "--http", args.http]
        if args.shards > 1:
            query_argv += ["--shards", ",".join(shard_ids(args.shards)),
                           "--shards-config", str(Path(placement.name) / "shards.toml")]
        if args.http:
            stack.spawn("query", query_argv)
        try:
            _wait_for_services(endpoint, stop, stack)
        except ServiceFailedError as exc:
            logger.error("%s; stopping the stack", exc)
            return 1
        except SessionAbandonedError:
            pass
        if stop.is_set():
            logger.info("stopped while the services were starting")
            return 0
        if args.ros2_out:  # it makes its view once the query service answers
            stack.spawn("ros2-out", ["ros2-out", *zenoh_argv,
                                     *(a for text in args.ros2_out for a in ("--text", text))])
        from crossmaps.tools.watch import StackWatcher

        watcher = StackWatcher(endpoint, _frame_total(scenario, args.rovers), args.rerun,
                               show_progress)
        bridges = []
        if scenario is not None:
            for i in range(args.rovers):
                bridges.append(stack.spawn(f"bridge{i}", sim_bridge_argv(
                    zenoh_argv, scenario, i, args.rovers, args.speed)))
        else:
            bridges.append(stack.spawn("bridge0", ["bridge", *zenoh_argv, "--source",
                                                   args.source, "--rover-id", "rover0",
                                                   "--speed", args.speed]))
        while not stop.is_set() and any(b.poll() is None for b in bridges):
            stop.wait(0.5)
            watcher.step()
            failed = stack.failed(tuple(n for n in stack.processes if not n.startswith("bridge")))
            if failed is not None:
                logger.error("%s; stopping the stack", stack.failure_report(failed))
                return 1
        if not stop.is_set():
            watcher.bar.close()
            print(watcher.account())  # waits for the last frames through the mapper
            _report(endpoint, scenario, sharded=args.shards > 1)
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


SLOW_ENCODER_JOIN_S = 60.0
"""The mapper's join timeout beside an encoder that may take seconds a frame (a CLIP on a CPU
takes 5-8 s; the mapper's default of 5 s would orphan every frame)."""


def _mapper_settings(encoder: str, recorded: bool) -> str:
    """The mapper's TOML for this stack: a longer join beside a model encoder, and a recorded
    source's rover0 placed at the identity."""
    lines = [] if encoder == "oracle" else [f"join_timeout_s = {SLOW_ENCODER_JOIN_S}"]
    if recorded:
        lines += ["[rovers.rover0]", "xy_yaw = [0.0, 0.0, 0.0]"]
    return "\n".join(lines) + "\n" if lines else ""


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


class ServiceFailedError(RuntimeError):
    """A service of the stack exited while it was starting (the message says why)."""


START_TIMEOUT_S = 120.0
"""How long the mapper and the encoder may take to come up (a model may load for a while)."""


def _wait_for_services(endpoint: str, stop: threading.Event, stack: Stack,
                       timeout_s: float = START_TIMEOUT_S) -> None:
    """Wait until the mapper and an encoder are alive; a service that exits meanwhile ends
    the wait at once, with its reason (ServiceFailedError)."""
    from crossmaps.shared.client import MapClient
    from crossmaps.shared.transport import ZenohFlags, open_session

    with open_session(ZenohFlags(connect=(endpoint,)), stop) as session:
        client = MapClient(session)
        deadline = time.monotonic() + timeout_s
        while not stop.is_set() and time.monotonic() < deadline:
            failed = stack.failed()
            if failed is not None:
                raise ServiceFailedError(stack.failure_report(failed))
            if all(client.alive().values()):
                return
            stop.wait(0.3)
    if not stop.is_set():
        raise ServiceFailedError(f"the mapper and the encoder did not come up within "
                                 f"{timeout_s:.0f} s")


def _report(endpoint: str, scenario: str | None, sharded: bool = False) -> None:
    """Print the map's statistics and the answers to the scenario's questions (a split map's
    through the query service, which asks every shard)."""
    from crossmaps.shared.client import MapClient
    from crossmaps.shared.transport import ZenohFlags, open_session

    with open_session(ZenohFlags(connect=(endpoint,))) as session:
        client = MapClient(session)
        stats = client.stats()
        if sharded:  # each shard's stats are its own part: count the cells of all
            parts = {h.instance_id: h.counters for h in client.health("mapper")}
            print("shards: " + ", ".join(
                f"{shard} {c.get('cells_stm', 0)} stm + {c.get('cells_ltm', 0)} ltm cells"
                for shard, c in sorted(parts.items())))
        print(f"map{' (a shard)' if sharded else ''}: {stats.cells} cells, extent "
              f"{stats.extent_m}, rovers "
              + ", ".join(f"{r.rover_id} ({r.frames_fused} frames"
                          f"{'' if r.placed else ', not placed yet'})" for r in stats.rovers))
        if scenario is None:
            return
        from crossmaps.shared.sim.scenario import load_scenario

        for spec in load_scenario(scenario).queries:
            if sharded:
                reply = client.ask(spec.text, memory="ltm", top_k=1)
            else:
                _, vectors = client.embed_text([spec.text])
                reply = client.score(vectors[0], memory="ltm", top_k=1)
            best = reply.targets[0] if reply.targets else None
            where = ("nothing scored" if best is None else
                     f"({best.x_m:.2f}, {best.y_m:.2f}) m, p {best.probability:.2f}"
                     + ("" if reply.found else ", not found"))
            truth = "absent" if spec.absent else spec.class_name
            print(f"  {spec.text!r:32} -> {where}   [truth: {truth}]")
