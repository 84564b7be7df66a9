"""The `crossmaps` command: services, the whole stack, evaluation, export and benchmarks.

Subcommands import their modules lazily, so `crossmaps bridge` on a rover never imports torch.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from crossmaps.shared.config import TilingConfig

logger = logging.getLogger(__name__)


def _limit_threads(threads: int) -> None:
    """Pin BLAS and torch to `threads` threads (before numpy/torch are imported)."""
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = str(threads)


def _print_json(result: dict) -> None:
    print(json.dumps(result, indent=None, sort_keys=True))


# ---------------------------------------------------------------------------------------------
# bench


def _bench_fusion(args: argparse.Namespace) -> dict:
    from crossmaps.bench.mapping import bench_fusion

    return bench_fusion(dim=args.dim, frames=args.frames, reference_frames=args.reference_frames,
                        tum_dir=args.tum, threads=args.threads, rounds=args.rounds)


def _bench_query(args: argparse.Namespace) -> dict:
    from crossmaps.bench.mapping import bench_query

    return bench_query(cells=args.cells, dim=args.dim, queries=args.queries, threads=args.threads,
                       submaps=args.submaps)


def _bench_bigmap(args: argparse.Namespace) -> dict:
    from crossmaps.bench.bigmap import bench_bigmap

    return bench_bigmap(cells=args.cells, dim=args.dim, queries=args.queries,
                        uniform_queries=args.uniform_queries,
                        embedding_dtype=args.embedding_dtype, threads=args.threads)


def _bench_shards(args: argparse.Namespace) -> dict:
    from crossmaps.bench.shards import bench_shards

    return bench_shards(cells=args.cells, shards=args.shards, dim=args.dim,
                        queries=args.queries, region_chunks=args.region_chunks,
                        embedding_dtype=args.embedding_dtype)


def _bench_int8(args: argparse.Namespace) -> dict:
    from crossmaps.bench.bigmap import bench_int8

    return bench_int8(frames=args.frames or None, scenarios=tuple(args.scenario) or None)


def _bench_pipeline(args: argparse.Namespace) -> dict:
    from crossmaps.bench.pipeline import bench_pipeline

    return bench_pipeline(rovers=args.rovers, fps=args.fps, seconds=args.seconds,
                          shared_memory=not args.no_shm)


def _bench_ros2_ingest(args: argparse.Namespace) -> dict:
    from crossmaps.bench.ros2_ingest import bench_ros2_ingest

    return bench_ros2_ingest(frames=args.frames, width=args.width, height=args.height)


def _bench_query_http(args: argparse.Namespace) -> dict:
    from crossmaps.bench.query_http import bench_query_http

    return bench_query_http(cells=args.cells, clients=args.clients, seconds=args.seconds,
                            rovers=args.rovers, memory=args.memory, include_heatmap=args.heatmap,
                            unique_texts=args.unique_texts)


def _bench_views(args: argparse.Namespace) -> dict:
    from crossmaps.bench.views import bench_views

    return bench_views(views=args.views, rovers=args.rovers, seconds=args.seconds,
                       min_interval_s=args.min_interval_s)


def _bench_views_pass(args: argparse.Namespace) -> dict:
    from crossmaps.bench.views_pass import bench_views_pass

    return bench_views_pass(views=args.views, rovers=args.rovers, frames=args.frames,
                            passes=args.passes)


def _bench_soak(args: argparse.Namespace) -> dict:
    from crossmaps.bench.soak import bench_soak

    return bench_soak(minutes=args.minutes, rovers=args.rovers,
                      shared_memory=not args.no_shm, scenario=args.scenario, speed=args.speed)


def _bench_faults(args: argparse.Namespace) -> dict:
    from crossmaps.tools.faults import bench_faults

    return bench_faults(fuzz_payloads=args.fuzz_payloads, power_losses=args.power_losses,
                        router_restarts=args.router_restarts)


def _bench_wire(args: argparse.Namespace) -> dict:
    from crossmaps.bench.wire import bench_wire

    return bench_wire(fuzz_payloads=args.fuzz_payloads, rounds=args.rounds)


def _bench_lossy_link(args: argparse.Namespace) -> dict:
    from crossmaps.tools.lossylink import bench_lossy_link, unavailable_reason

    reason = unavailable_reason()
    if reason is not None:
        raise BenchUnavailableError(f"the lossy link cannot be built here: {reason}")
    return bench_lossy_link(speed=args.speed, lossy_s=args.lossy_s, blackout_s=args.blackout_s,
                            one_way_delay_s=args.delay_ms / 1e3, loss_fraction=args.loss,
                            seed=args.seed, capacity_probe_s=args.capacity_probe_s,
                            tcp_congestion_control=args.tcp_cc)


def _bench_persistence(args: argparse.Namespace) -> dict:
    from crossmaps.bench.mapping import bench_persistence

    return bench_persistence(cells=args.cells, kills=args.kills, frames=args.frames,
                             tum_dir=args.tum)


def _bench_encoder(args: argparse.Namespace) -> dict:
    os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")  # fewer page faults on tile tensors
    from crossmaps.bench.encoder import bench_encoder

    return bench_encoder(model=args.model, pretrained=args.pretrained, batch=args.batch,
                         frames=args.frames, device=args.device, threads=args.threads)


def _bench_render(args: argparse.Namespace) -> dict:
    from crossmaps.bench.components import bench_render

    return bench_render(args.scenario, frames=args.frames)


def _bench_oracle(args: argparse.Namespace) -> dict:
    from crossmaps.bench.components import benchmark_oracle

    return benchmark_oracle(frames=args.frames)


BENCHES: dict[str, tuple[Callable[[argparse.ArgumentParser], None],
                         Callable[[argparse.Namespace], dict]]] = {}


def _register_benches() -> None:
    def fusion_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--dim", type=int, default=768)
        p.add_argument("--frames", type=int, default=30)
        p.add_argument("--reference-frames", type=int, default=None,
                       help="frames the per-point reference fuses too (default all)")
        p.add_argument("--tum", default=None, help="TUM RGB-D folder (default: the 30 frames "
                       "shipped in crossmaps/bench/data)")
        p.add_argument("--rounds", type=int, default=3,
                       help="rounds of both passes; each side's best round counts (default 3)")

    def query_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--cells", type=int, default=100_000)
        p.add_argument("--dim", type=int, default=768)
        p.add_argument("--queries", type=int, default=30)
        p.add_argument("--submaps", type=int, default=0,
                       help="also the same cells spread over this many overlapping submaps, "
                            "beside the single layer in the same run")

    def bigmap_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--cells", type=int, default=10_000_000)
        p.add_argument("--dim", type=int, default=768)
        p.add_argument("--queries", type=int, default=20)
        p.add_argument("--uniform-queries", type=int, default=3,
                       help="questions in random directions, which no bound prunes")
        p.add_argument("--embedding-dtype", default="int8",
                       help="int8 (default: what a big map is stored in) | float16 | float32")

    def shards_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--cells", type=int, default=2_000_000)
        p.add_argument("--shards", type=int, default=2, help="mapper shards (processes)")
        p.add_argument("--dim", type=int, default=768)
        p.add_argument("--queries", type=int, default=9)
        p.add_argument("--region-chunks", type=int, default=4,
                       help="a region's side in chunks (default 4: 12.8 m)")
        p.add_argument("--embedding-dtype", default="int8")

    def int8_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--frames", type=int, default=120,
                       help="frames of each scenario fused (default 120; 0: all of them)")
        p.add_argument("--scenario", action="append", default=[],
                       help="a shipped scenario (repeatable; default all)")

    def persistence_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--cells", type=int, default=100_000)
        p.add_argument("--kills", type=int, default=5, help="SIGKILL trials of a real mapper")
        p.add_argument("--frames", type=int, default=30, help="TUM frames fused and committed")
        p.add_argument("--tum", default=None, help="TUM RGB-D folder (default: the 30 frames "
                       "shipped in crossmaps/bench/data)")

    def encoder_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--model", default="ViT-L-14")
        p.add_argument("--pretrained", default="openai", help="a tag, a checkpoint, or none")
        p.add_argument("--batch", type=int, default=160)
        p.add_argument("--frames", type=int, default=2)
        p.add_argument("--device", default=None)

    def render_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--scenario", default=None)
        p.add_argument("--frames", type=int, default=100)

    def oracle_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--frames", type=int, default=200)

    def pipeline_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--rovers", type=int, default=4)
        p.add_argument("--fps", type=float, default=10.0)
        p.add_argument("--seconds", type=float, default=30.0)
        p.add_argument("--no-shm", action="store_true", help="Zenoh shared memory off")

    def ros2_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--frames", type=int, default=150)
        p.add_argument("--width", type=int, default=640)
        p.add_argument("--height", type=int, default=480)

    def faults_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--fuzz-payloads", type=int, default=100_000)
        p.add_argument("--power-losses", type=int, default=30)
        p.add_argument("--router-restarts", type=int, default=5)

    def wire_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--fuzz-payloads", type=int, default=20_000)
        p.add_argument("--rounds", type=int, default=3, help="rounds; each figure is the best")

    def lossy_link_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--speed", type=float, default=1.0, help="replay speed of the rover")
        p.add_argument("--lossy-s", type=float, default=10.0, help="lossy link before the blackout")
        p.add_argument("--blackout-s", type=float, default=15.0)
        p.add_argument("--delay-ms", type=float, default=100.0, help="one-way delay")
        p.add_argument("--loss", type=float, default=0.10, help="packet loss each way")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--capacity-probe-s", type=float, default=10.0,
                       help="bulk TCP probe of the link afterwards (0: none)")
        p.add_argument("--tcp-cc", default=None,
                       help="TCP congestion control on both ends (e.g. reno; one of "
                            "net.ipv4.tcp_allowed_congestion_control; default: the kernel's)")

    def query_http_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--cells", type=int, default=100_000)
        p.add_argument("--clients", type=int, default=8)
        p.add_argument("--seconds", type=float, default=10.0)
        p.add_argument("--rovers", type=int, default=4)
        p.add_argument("--memory", default="ltm", choices=("stm", "ltm", "fused"))
        p.add_argument("--heatmap", action="store_true")
        p.add_argument("--unique-texts", action="store_true",
                       help="every question new: embedded, then multiplied with every cell")

    BENCHES["query-http"] = (query_http_args, _bench_query_http)
    def soak_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--minutes", type=float, default=10.0)
        p.add_argument("--rovers", type=int, default=4)
        p.add_argument("--no-shm", action="store_true", help="Zenoh shared memory off")
        p.add_argument("--scenario", default="fleet-bench",
                       help="what the rovers drive (their laps are rendered before the clock "
                            "starts)")
        p.add_argument("--speed", type=float, default=1.0, help="replay speed over sensor time")

    def views_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--views", type=int, default=100)
        p.add_argument("--rovers", type=int, default=4)
        p.add_argument("--seconds", type=float, default=15.0,
                       help="length of each phase (without views, then with them)")
        p.add_argument("--min-interval-s", type=float, default=0.1,
                       help="each view's min_interval_s")

    BENCHES["views"] = (views_args, _bench_views)

    def views_pass_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--views", type=int, default=100)
        p.add_argument("--rovers", type=int, default=4)
        p.add_argument("--frames", type=int, default=120, help="frames fused per rover first")
        p.add_argument("--passes", type=int, default=12,
                       help="passes timed, one rover frame fused before each")

    BENCHES["views-pass"] = (views_pass_args, _bench_views_pass)
    BENCHES["faults"] = (faults_args, _bench_faults)
    BENCHES["wire"] = (wire_args, _bench_wire)
    BENCHES["lossy-link"] = (lossy_link_args, _bench_lossy_link)
    BENCHES["soak"] = (soak_args, _bench_soak)
    BENCHES["pipeline"] = (pipeline_args, _bench_pipeline)
    BENCHES["ros2-ingest"] = (ros2_args, _bench_ros2_ingest)
    BENCHES["fusion"] = (fusion_args, _bench_fusion)
    BENCHES["query"] = (query_args, _bench_query)
    BENCHES["bigmap"] = (bigmap_args, _bench_bigmap)
    BENCHES["int8"] = (int8_args, _bench_int8)
    BENCHES["shards"] = (shards_args, _bench_shards)
    BENCHES["persistence"] = (persistence_args, _bench_persistence)
    BENCHES["encoder"] = (encoder_args, _bench_encoder)
    BENCHES["render"] = (render_args, _bench_render)
    BENCHES["oracle"] = (oracle_args, _bench_oracle)


def _add_bench(sub: argparse._SubParsersAction) -> None:
    _register_benches()
    bench = sub.add_parser("bench", help="benchmarks; each prints one JSON object")
    kinds = bench.add_subparsers(dest="bench", required=True)
    for name, (add_args, _) in BENCHES.items():
        p = kinds.add_parser(name)
        add_args(p)
        p.add_argument("--threads", type=int, default=1, help="CPU threads (default 1)")
        p.add_argument("--json", action="store_true", help="print JSON (the only output format)")
        p.add_argument("--quick", action="store_true",
                       help="a small run that only shows the bench works (CI): its figures are "
                            "not worth quoting")


class BenchUnavailableError(RuntimeError):
    """A bench that this machine cannot run (its reason says why); exit status BENCH_SKIPPED."""


BENCH_SKIPPED = 77
"""Exit status of a bench that cannot run here (automake's "skipped")."""

BENCH_QUICK: dict[str, dict[str, object]] = {
    "fusion": {"frames": 3, "reference_frames": 2, "rounds": 1},
    "query": {"cells": 5000, "queries": 4},
    "bigmap": {"cells": 20_000, "dim": 64, "queries": 3, "uniform_queries": 1},
    "shards": {"cells": 20_000, "dim": 64, "queries": 3, "region_chunks": 1},
    "int8": {"frames": 8, "scenario": ["small-clean"]},
    "persistence": {"cells": 5000, "kills": 1, "frames": 10},
    "pipeline": {"rovers": 1, "seconds": 3.0},
    "encoder": {"batch": 16, "frames": 1},
    "ros2-ingest": {"frames": 10},
    "query-http": {"cells": 5000, "clients": 2, "seconds": 2.0, "rovers": 1},
    "views": {"views": 5, "rovers": 1, "seconds": 3.0},
    "views-pass": {"views": 10, "rovers": 2, "frames": 10, "passes": 2},
    "faults": {"fuzz_payloads": 500, "power_losses": 2, "router_restarts": 1},
    "lossy-link": {"speed": 4.0, "lossy_s": 2.0, "blackout_s": 2.0, "capacity_probe_s": 1.0},
    "soak": {"minutes": 0.1, "rovers": 1, "scenario": "small-clean", "speed": 4.0},
    "render": {"frames": 5},
    "oracle": {"frames": 5},
    "wire": {"fuzz_payloads": 500, "rounds": 1},
}
"""What `--quick` sets, per bench: the README's commands run with it in CI
(`.ci/readme_benches.py`)."""


# ---------------------------------------------------------------------------------------------
# services


SHUTDOWN_GRACE_S = 20.0
"""How long a service may take to stop once told to before it leaves at once: a clean stop
takes about a second, and one stuck on a peer that has gone (a router, a model's thread) must
not outlive the tool that started it (`tests/test_orphans.py`)."""
MAPPER_SHUTDOWN_GRACE_S = 60.0
"""The mapper's last commit of a big map may take a while: it has longer."""


ALARM_AFTER_GRACE_S = 5
"""After the grace, the kernel ends the process by SIGALRM if it is still there: the grace's
thread needs the GIL, which a native call stuck on a peer that has gone may hold (a mapper
outlived its bench's SIGKILL by more than its grace in a clean-clone CI run)."""


def _stop_on_signals(grace_s: float = SHUTDOWN_GRACE_S) -> threading.Event:
    """An event set by SIGINT or SIGTERM; `grace_s` after it, the process exits regardless: by
    a thread of its own (status 1, a warning), and failing that by an alarm whose default
    action, taken by the kernel, ends it (`ALARM_AFTER_GRACE_S` later)."""
    stop = threading.Event()

    def on_signal(*_: object) -> None:
        if not stop.is_set():
            signal.alarm(math.ceil(grace_s) + ALARM_AFTER_GRACE_S)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)

    def leave_when_stuck() -> None:
        stop.wait()
        time.sleep(grace_s)
        logger.warning("not stopped %.0f s after the signal: leaving now", grace_s)
        logging.shutdown()
        os._exit(1)

    threading.Thread(target=leave_when_stuck, daemon=True, name="shutdown-grace").start()
    return stop


def _parse_option(text: str) -> tuple[str, object]:
    """KEY=VALUE with VALUE read as JSON where it parses (numbers, booleans, lists), else text."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def _cmd_router(args: argparse.Namespace) -> int:
    from crossmaps.shared.transport import run_router

    # The grace and the alarm of every service: a router whose close hangs in zenoh's native
    # code (its clients gone under load) outlived a bench's SIGKILL by minutes in CI.
    run_router(args.listen or [], args.zenoh_config, stop=_stop_on_signals(),
               shared_memory=not args.no_shm)
    return 0


def _cmd_mapper(args: argparse.Namespace) -> int:
    from crossmaps.services.mapper.config import load_mapper_config
    from crossmaps.services.mapper.node import serve
    from crossmaps.shared.transport import flags_from_args, open_session

    overrides: dict[str, object] = {"store_path": args.store} if args.store else {}
    if args.shard_id:
        overrides["shard_id"] = args.shard_id
    if args.shards:
        overrides["shards"] = {"shard_ids": args.shards.split(",")}
    config = load_mapper_config(args.mapper_config, **overrides)
    stop = _stop_on_signals(MAPPER_SHUTDOWN_GRACE_S)
    with open_session(flags_from_args(args), stop) as session:
        serve(session, config, stop, metrics_address=args.metrics)
    return 0


def _cmd_encoder(args: argparse.Namespace) -> int:
    from crossmaps.services.encoder.batching import BatcherConfig
    from crossmaps.services.encoder.embedder import EmbedderError, make_embedder
    from crossmaps.services.encoder.node import EncoderConfig, EncoderNode
    from crossmaps.shared.metrics import metrics_server
    from crossmaps.shared.transport import flags_from_args, open_session

    options = dict(args.embedder_option or [])
    extra = {"encoder_id": args.encoder_id} if args.encoder_id else {}
    if args.tile_grids:
        extra["tiling"] = _tiling(args.tile_grids)
    config = EncoderConfig(**extra, tiles_cache_samples=args.tiles_cache, batch=BatcherConfig(
        max_batch_tiles=args.max_batch_tiles, max_wait_ms=args.max_wait_ms,
        max_queue_wait_ms=args.max_queue_wait_ms))
    stop = _stop_on_signals()
    try:
        embedder = make_embedder(args.encoder, **options)
    except EmbedderError as exc:
        logger.error("cannot build the %s encoder: %s", args.encoder, exc)
        return 2
    with embedder, \
            open_session(flags_from_args(args), stop) as session, \
            EncoderNode(session, embedder, config) as node, \
            metrics_server(args.metrics, node.metrics_registry):
        stop.wait()
    if node.batch_abandoned:
        # A thread inside the model cannot be interrupted, and finalising the interpreter
        # around it takes seconds: everything is closed, so leave at once.
        logging.shutdown()
        sys.stdout.flush()
        os._exit(0)
    return 0


def _tiling(text: str) -> TilingConfig:
    """'8x4,16x8' -> coarse and fine grids (the default boosts and coarse weight)."""
    from crossmaps.shared.config import TileScale, TilingConfig

    try:
        (cc, cr), (fc, fr) = ([int(v) for v in grid.split("x")] for grid in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected COLSxROWS,COLSxROWS, got {text!r}") from None
    base = TilingConfig()
    return TilingConfig(coarse=TileScale("coarse", cc, cr, base.coarse.boost),
                        fine=TileScale("fine", fc, fr, base.fine.boost))


def _speed(text: str) -> float:
    if text == "max":
        return math.inf
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError("speed must be > 0 or 'max'")
    return value


def _cmd_bridge(args: argparse.Namespace) -> int:
    from crossmaps.services.bridge.node import Bridge, BridgeConfig
    from crossmaps.services.bridge.sources import open_source
    from crossmaps.shared.metrics import metrics_server
    from crossmaps.shared.transport import flags_from_args, open_session

    options = dict(args.source_option or [])
    if args.list:
        return _list_ros2_topics(args.source, options, args.list_timeout_s)
    stop = _stop_on_signals()
    config = BridgeConfig(rover_id=args.rover_id, speed=args.speed, max_frames=args.max_frames,
                          frame_cache_samples=args.frame_cache)
    go = threading.Event()
    if args.hold:
        signal.signal(signal.SIGUSR1, lambda *_: go.set())
    with open_source(args.source, **options) as source, \
            open_session(flags_from_args(args), stop) as session:
        if args.hold:
            logger.info("%s: source ready", args.rover_id)
            while not (go.is_set() or stop.is_set()):
                go.wait(0.2)
        bridge = Bridge(session, config)
        # A live source may block waiting for data: closing it from here ends its iteration.
        threading.Thread(target=lambda: (stop.wait(), source.close()), daemon=True).start()
        with metrics_server(args.metrics, lambda: bridge.metrics_registry(source)):
            bridge.run(source, stop)
    return 0


def _cmd_ros2_out(args: argparse.Namespace) -> int:
    from crossmaps.shared.transport import flags_from_args
    from crossmaps.tools.ros2_out import run

    return run(args, flags_from_args(args), _stop_on_signals())


def _list_ros2_topics(source: str, options: dict, timeout_s: float) -> int:
    from crossmaps.services.bridge.sources.ros2 import list_topics

    scheme, _, target = source.partition(":")
    if scheme != "ros2":
        raise SystemExit("--list lists the ROS 2 topics of a ros2 source")
    connect = options.get("connect") or (target if target not in ("", "-") else
                                         "tcp/127.0.0.1:7447")
    for topic, kind in list_topics(connect, int(options.get("domain_id", 0)),
                                   options.get("flavour", "rmw_zenoh"), timeout_s):
        print(f"{topic} [{kind}]")
    return 0


def _cmd_query(args: argparse.Namespace) -> int:
    from crossmaps.services.query.main import run_from_args

    return run_from_args(args)


def _cmd_certs(args: argparse.Namespace) -> int:
    from crossmaps.tools.certs import certs_main

    return certs_main(args)


def _cmd_eval(args: argparse.Namespace) -> int:
    if any(a == "--suite" or a.startswith("--suite=") for a in args.extra):
        from crossmaps.tools.suite import main as suite_main

        return suite_main(args.extra)
    from crossmaps.tools.evaluation import main as evaluation_main

    return evaluation_main(args.extra)


def _cmd_scenarios_generate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from crossmaps.shared.sim.generate import GENERATOR_VERSION, scenario_toml, world_data
    from crossmaps.shared.sim.scenario import ScenarioError, parse_scenario

    if args.seed < 0 or args.count < 1:
        print("crossmaps scenarios generate: --seed must be >= 0 and --count >= 1",
              file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for index in range(args.count):
        try:
            data = world_data(args.seed, index)
            parse_scenario(data)
        except ScenarioError as exc:
            print(f"crossmaps scenarios generate: {exc}", file=sys.stderr)
            return 1
        path = out / f"{data['name']}.toml"
        path.write_text(scenario_toml(data, f"generated: crossmaps scenarios generate --seed "
                                            f"{args.seed} (world {index}, generator "
                                            f"v{GENERATOR_VERSION})"), "utf-8")
        print(path)
    return 0


def _cmd_map_export(args: argparse.Namespace) -> int:
    from crossmaps.tools.export import run_export

    return run_export(args, dict(_parse_option(o) for o in args.embedder_option or []))


def _cmd_up(args: argparse.Namespace) -> int:
    from crossmaps.tools.stack import up

    return up(args)


def _add_services(sub: argparse._SubParsersAction) -> None:
    from crossmaps.shared.metrics import (
        BRIDGE_METRICS_PORT,
        ENCODER_METRICS_PORT,
        MAPPER_METRICS_PORT,
        add_metrics_argument,
    )
    from crossmaps.shared.transport import add_zenoh_arguments

    router = sub.add_parser("router", help="a Zenoh router (no zenohd binary is needed)")
    router.add_argument("--listen", action="append", default=None, metavar="ENDPOINT")
    router.add_argument("--config", dest="zenoh_config", default=None, metavar="FILE")
    router.add_argument("--no-shm", action="store_true")
    router.set_defaults(func=_cmd_router)

    mapper = sub.add_parser("mapper", help="the mapper service (the shared STM/LTM map)")
    add_zenoh_arguments(mapper)
    mapper.add_argument("--mapper-config", default=None, metavar="TOML",
                        help="mapper settings: [mapping.*] sections and [rovers.<id>] placements")
    mapper.add_argument("--store", default=None, metavar="FILE",
                        help="SQLite map file (restored at start, committed incrementally)")
    mapper.add_argument("--shard-id", default=None, metavar="ID",
                        help="run as this shard of a map split across mappers: fuse only the "
                             "points in its regions, answer on crossmaps/mapper/ID/score")
    mapper.add_argument("--shards", default=None, metavar="ID,ID,...",
                        help="every shard of the deployment (else [shards] shard_ids of "
                             "--mapper-config)")
    add_metrics_argument(mapper, MAPPER_METRICS_PORT)
    mapper.set_defaults(func=_cmd_mapper)

    encoder = sub.add_parser("encoder", help="the encoder service (tile and text embeddings)")
    add_zenoh_arguments(encoder)
    encoder.add_argument("--encoder", default="open_clip", help="embedder backend: open_clip "
                         "(CLIP ViT-L/14 by default) or oracle (simulator evaluation device)")
    encoder.add_argument("--embedder-option", action="append", type=_parse_option,
                         metavar="KEY=VALUE", help="backend option, e.g. model=ViT-B-32, "
                         "pretrained=/path/ckpt.pt, device=cuda, label_noise=0.3")
    encoder.add_argument("--encoder-id", default=None)
    encoder.add_argument("--tile-grids", default=None, metavar="CxR,CxR",
                         help="coarse and fine tile grids (default 8x4,16x8)")
    encoder.add_argument("--max-batch-tiles", type=int, default=640)
    encoder.add_argument("--max-wait-ms", type=float, default=10.0)
    encoder.add_argument("--max-queue-wait-ms", type=float, default=None,
                         help="give up frames that waited longer (below the mapper's join "
                              "timeout; default: never)")
    encoder.add_argument("--tiles-cache", type=int, default=128, metavar="N",
                         help="tile sets kept per rover for a restarted mapper shard "
                              "(~164 kB each at 160 tiles of 512)")
    add_metrics_argument(encoder, ENCODER_METRICS_PORT)
    encoder.set_defaults(func=_cmd_encoder)

    bridge = sub.add_parser("bridge", help="the rover-side bridge (no torch)")
    add_zenoh_arguments(bridge, shared_memory_default=False)
    bridge.add_argument("--source", required=True,
                        help="sim:SCENARIO, tum:DIR, rosbag:PATH or ros2[:ENDPOINT]")
    bridge.add_argument("--source-option", action="append", type=_parse_option,
                        metavar="KEY=VALUE", help="source option, e.g. rover_index=1, fx=525")
    bridge.add_argument("--rover-id", default="rover0")
    bridge.add_argument("--speed", type=_speed, default=1.0,
                        help="replay speed over sensor time, or 'max' (as fast as the "
                             "pipeline takes it)")
    bridge.add_argument("--max-frames", type=int, default=None, help="stop after N frames")
    bridge.add_argument("--frame-cache", type=int, default=128, metavar="N",
                        help="frames kept for a restarted mapper shard (12.8 s at 10 Hz)")
    bridge.add_argument("--hold", action="store_true",
                        help="once the source is open, log 'source ready' and stream only on "
                             "SIGUSR1 (a bench starts a fleet together, after every rover's "
                             "frames are rendered)")
    bridge.add_argument("--list", action="store_true",
                        help="with --source ros2: print the rover's ROS 2 topics and types")
    bridge.add_argument("--list-timeout-s", type=float, default=2.0)
    add_metrics_argument(bridge, BRIDGE_METRICS_PORT)
    bridge.set_defaults(func=_cmd_bridge)

    from crossmaps.services.query.main import add_query_arguments

    query = sub.add_parser("query", help="the query service: heatmaps and targets over HTTP "
                           "(FastAPI) and Zenoh")
    add_zenoh_arguments(query)
    add_query_arguments(query)
    query.set_defaults(func=_cmd_query)

    ros2_out = sub.add_parser("ros2-out", help="a view of the map as ROS 2 topics over "
                              "rmw_zenoh (OccupancyGrid heatmap and confidence, PoseArray "
                              "targets, PoseStamped goal) for RViz and Nav2")
    add_zenoh_arguments(ros2_out)
    ros2_out.add_argument("--ros-connect", action="append", default=None, metavar="ENDPOINT",
                          help="the ROS side's Zenoh router (an rmw_zenohd, tcp/HOST:7447); "
                               "default: CrossMaps' own (--connect)")
    ros2_out.add_argument("--text", action="append", required=True,
                          help="what the view looks for (repeat it: one set of topics per text)")
    ros2_out.add_argument("--memory", choices=("stm", "ltm", "fused"), default="fused")
    ros2_out.add_argument("--top-k", type=int, default=5)
    ros2_out.add_argument("--min-interval-s", type=float, default=1.0)
    ros2_out.add_argument("--name", default=None,
                          help="the topics' namespace under /crossmaps (default: the text)")
    ros2_out.add_argument("--release", default="jazzy",
                          help="the ROS 2 release whose type hashes to use (default jazzy)")
    ros2_out.add_argument("--domain-id", type=int, default=0)
    ros2_out.set_defaults(func=_cmd_ros2_out)

    evaluation = sub.add_parser(
        "eval", add_help=False, help="measure the mapping on simulated scenarios against "
        "baselines (`crossmaps eval --help` for its options)")
    evaluation.set_defaults(func=_cmd_eval)

    scenarios = sub.add_parser("scenarios", help="simulated worlds: generate random ones")
    scenario_commands = scenarios.add_subparsers(dest="scenarios_command", required=True)
    generate = scenario_commands.add_parser(
        "generate", help="random rooms, objects, paths, noise and events as scenario TOML files "
        "(deterministic from the seed; the eval suites' splits are seeds 1 and 2)")
    generate.add_argument("--seed", type=int, required=True)
    generate.add_argument("--count", type=int, default=1)
    generate.add_argument("--out", required=True, help="directory for the TOML files")
    generate.set_defaults(func=_cmd_scenarios_generate)

    map_parser = sub.add_parser("map", help="work with a map file offline")
    map_commands = map_parser.add_subparsers(dest="map_command", required=True)
    export = map_commands.add_parser("export", help="heatmap and confidence grids of a query "
                                     "(npz, png, a nav2 map_server YAML + image, or a Rerun "
                                     "recording)")
    export.add_argument("--store", required=True, help="the mapper's SQLite map file")
    export.add_argument("--memory", choices=("stm", "ltm", "fused"), default="ltm")
    export.add_argument("--text", required=True, action="append",
                        help="what to look for (rrd: repeat it for several questions)")
    export.add_argument("--format", choices=("npz", "png", "nav2", "rrd"), default="npz")
    export.add_argument("--out", required=True, help="output path (its suffix is set)")
    export.add_argument("--embedder-option", action="append", default=None,
                        metavar="KEY=VALUE")
    export.set_defaults(func=_cmd_map_export)

    from crossmaps.tools.certs import add_certs_arguments

    certs = sub.add_parser("certs", help="a fleet CA, router, service and rover certificates "
                           "for mutual TLS, and the router's access-control config")
    add_certs_arguments(certs)
    certs.set_defaults(func=_cmd_certs)

    from crossmaps.tools.stack import add_up_arguments

    up = sub.add_parser("up", help="the whole stack on this machine, as separate processes")
    add_up_arguments(up)
    up.set_defaults(func=_cmd_up)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="crossmaps", description=__doc__)
    parser.add_argument("--log-level", default=os.environ.get("CROSSMAPS_LOG", "info"))
    parser.add_argument("--quiet", action="store_true",
                        help="no progress bars (they are drawn only where stderr is a terminal)")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_bench(sub)
    _add_services(sub)
    _accept_quiet_anywhere(parser)
    return parser


def _accept_quiet_anywhere(parser: argparse.ArgumentParser) -> None:
    """--quiet after the subcommand too (`crossmaps up --quiet`), not only before it."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                if name != "eval":  # eval parses its own options (and has --quiet)
                    child.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS,
                                       help="no progress bars")
                    _accept_quiet_anywhere(child)


def _run_bench(args: argparse.Namespace) -> int:
    """One bench, its JSON on stdout; with --quick, its small settings over the command's."""
    if args.quick:
        vars(args).update(BENCH_QUICK.get(args.bench, {}))
    _limit_threads(args.threads)
    from crossmaps.shared.progress import ElapsedBar

    try:
        with ElapsedBar(f"bench {args.bench}"):
            result = BENCHES[args.bench][1](args)
    except BenchUnavailableError as exc:
        print(f"crossmaps bench {args.bench}: skipped: {exc}", file=sys.stderr)
        return BENCH_SKIPPED
    except FileNotFoundError as exc:
        print(f"crossmaps bench {args.bench}: {exc}", file=sys.stderr)
        return 2
    if "machine_probe_ms" not in result:
        # Every timing figure is read beside the machine's speed (bench/probe.py); benches
        # that time a part of their run probe just before it, the others right after.
        from crossmaps.bench.probe import machine_probe_ms

        result["machine_probe_ms"] = machine_probe_ms()
    _print_json({**result, "quick": True} if args.quick else result)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if args.command == "eval":
        args.extra = extra  # `crossmaps eval` has its own parser
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    from crossmaps.shared.logs import init_logging
    from crossmaps.shared.progress import QUIET_ENV

    if args.quiet:
        os.environ[QUIET_ENV] = "1"  # child processes (up's services, benches' stacks) too
    init_logging(args.log_level)
    if args.command == "bench":
        return _run_bench(args)
    from crossmaps.shared.transport import SessionAbandonedError

    try:
        return int(args.func(args) or 0)
    except SessionAbandonedError as exc:
        logger.info("%s: %s", args.command, exc)
        return 0


if __name__ == "__main__":
    sys.exit(main())
