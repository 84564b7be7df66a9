"""The `crossmaps` command: services, the whole stack, evaluation, export and benchmarks.

Subcommands import their modules lazily, so `crossmaps bridge` on a rover never imports torch.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Callable

logger = logging.getLogger(__name__)


def init_logging(level: str) -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def _limit_threads(threads: int) -> None:
    """Pin BLAS and torch to `threads` threads (before numpy/torch are imported)."""
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = str(threads)


def _print_json(result: dict) -> None:
    print(json.dumps(result, indent=None, sort_keys=True))


# ---------------------------------------------------------------------------------------------
# bench


def _bench_fusion(args: argparse.Namespace) -> dict:
    from crossmaps.services.mapper.bench import bench_fusion

    return bench_fusion(dim=args.dim, frames=args.frames, reference_frames=args.reference_frames,
                        tum_dir=args.tum, threads=args.threads)


def _bench_query(args: argparse.Namespace) -> dict:
    from crossmaps.services.mapper.bench import bench_query

    return bench_query(cells=args.cells, dim=args.dim, queries=args.queries, threads=args.threads)


BENCHES: dict[str, tuple[Callable[[argparse.ArgumentParser], None],
                         Callable[[argparse.Namespace], dict]]] = {}


def _register_benches() -> None:
    def fusion_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--dim", type=int, default=768)
        p.add_argument("--frames", type=int, default=30)
        p.add_argument("--reference-frames", type=int, default=3)
        p.add_argument("--tum", default=None, help="TUM RGB-D folder (default ../shared/data)")

    def query_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--cells", type=int, default=100_000)
        p.add_argument("--dim", type=int, default=768)
        p.add_argument("--queries", type=int, default=30)

    BENCHES["fusion"] = (fusion_args, _bench_fusion)
    BENCHES["query"] = (query_args, _bench_query)


def _add_bench(sub: argparse._SubParsersAction) -> None:
    _register_benches()
    bench = sub.add_parser("bench", help="benchmarks; each prints one JSON object")
    kinds = bench.add_subparsers(dest="bench", required=True)
    for name, (add_args, _) in BENCHES.items():
        p = kinds.add_parser(name)
        add_args(p)
        p.add_argument("--threads", type=int, default=1, help="CPU threads (default 1)")
        p.add_argument("--json", action="store_true", help="print JSON (the only output format)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="crossmaps", description=__doc__)
    parser.add_argument("--log-level", default=os.environ.get("CROSSMAPS_LOG", "info"))
    sub = parser.add_subparsers(dest="command", required=True)
    _add_bench(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    init_logging(args.log_level)
    if args.command == "bench":
        _limit_threads(args.threads)
        _print_json(BENCHES[args.bench][1](args))
        return 0
    parser.error(f"unknown command {args.command}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
