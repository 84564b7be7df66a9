"""The query service's process: `crossmaps query` (and `python -m crossmaps.services.query.main`)
runs the HTTP API under uvicorn beside the Zenoh queryable until SIGINT or SIGTERM. FastAPI and
uvicorn are imported only to serve, so the CLI's parser stays light (the rover imports it)."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from typing import NoReturn

from crossmaps.services.query.config import QuerySettings, parse_http_address
from crossmaps.shared.shards import ShardConfig, shard_config_from_toml
from crossmaps.shared.transport import ZenohFlags

logger = logging.getLogger(__name__)


def serve(flags: ZenohFlags, http_host: str = "127.0.0.1", http_port: int = 8000,
          token_file: str | None = None, **options: object) -> None:
    """Run the HTTP API (uvicorn) and the Zenoh queryable until SIGINT or SIGTERM.

    `options` are further `QuerySettings` fields (upstream_timeout_s, text_cache_entries, ...).
    """
    import uvicorn

    from crossmaps.services.query.app import create_app


    settings = QuerySettings(zenoh=flags, http_host=http_host, http_port=http_port,
                             token_file=token_file, **options)  # type: ignore[arg-type]
    app = create_app(settings)
    server = uvicorn.Server(uvicorn.Config(
        app, host=http_host, port=http_port, log_config=None, access_log=False, lifespan="on",
        timeout_graceful_shutdown=5, server_header=False))
    if threading.current_thread() is threading.main_thread():
        # uvicorn replaces these while it runs and re-raises the signal it caught once it has
        # shut down; these handlers make that re-raise a clean exit instead of a kill.
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: setattr(server, "should_exit", True))
    logger.info("query service on http://%s:%d (token %s)", http_host, http_port,
                "required" if token_file else "not required")
    server.run()
    logger.info("query service stopped")


def add_query_arguments(parser: argparse.ArgumentParser) -> None:
    """The `crossmaps query` options (the Zenoh flags are added by the caller)."""
    parser.add_argument("--http", default="127.0.0.1:8000", metavar="HOST:PORT",
                        help="where the HTTP API listens (default 127.0.0.1:8000, this host "
                             "only; 0.0.0.0:8000 for every interface)")
    parser.add_argument("--token-file", default=None, metavar="FILE",
                        help="file holding a bearer token that every route but /healthz "
                             "requires (default: no token)")
    parser.add_argument("--upstream-timeout-s", type=float, default=5.0,
                        help="how long to wait for the encoder and the mapper (default 5)")
    parser.add_argument("--shards", default=None, metavar="ID,ID,...",
                        help="the mapper shards of a split map: every question goes to all "
                             "of them and their answers are merged (default: one mapper)")
    parser.add_argument("--shards-config", default=None, metavar="FILE",
                        help="the shards' mapper settings file: its [shards] table (region "
                             "size, static table, rejoin hold) gives the owners the query "
                             "service computes; --shards names the ids over the file's")


def run_from_args(args: argparse.Namespace) -> NoReturn:
    """`crossmaps query`: serve with the parsed flags, then end the process."""
    from crossmaps.shared.transport import flags_from_args

    host, port = parse_http_address(args.http)
    options: dict[str, object] = {"upstream_timeout_s": args.upstream_timeout_s}
    ids = tuple(args.shards.split(",")) if args.shards else None
    if args.shards_config:
        try:
            options["shards"] = shard_config_from_toml(args.shards_config, ids)
        except (OSError, ValueError) as exc:
            raise SystemExit(f"crossmaps query: --shards-config: {exc}") from None
    elif ids:
        options["shards"] = ShardConfig(shard_ids=ids)
    serve(flags_from_args(args), host, port, args.token_file, **options)
    _end_process(0)


def _end_process(code: int) -> NoReturn:
    """Exit without finalizing the interpreter, once everything is closed.

    After the Zenoh session closes, its callback threads may still be releasing Python
    objects. An interpreter that finalizes under them kills such a thread inside Rust code,
    and the process aborts (`FATAL: exception not rethrown`, SIGABRT). That happened in 1 of 4
    stops of `crossmaps up`."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def build_parser() -> argparse.ArgumentParser:
    """The arguments of `crossmaps query` as a parser of its own."""
    from crossmaps.shared.transport import add_zenoh_arguments

    parser = argparse.ArgumentParser(prog="crossmaps query", description="The query service: "
                                     "questions in words over HTTP and Zenoh.")
    parser.add_argument("--log-level", default="info")
    add_zenoh_arguments(parser)
    add_query_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    """`python -m crossmaps.services.query.main`, the same as `crossmaps query`."""
    from crossmaps.shared.logs import init_logging

    args = build_parser().parse_args(argv)
    init_logging(args.log_level)
    return run_from_args(args)


if __name__ == "__main__":
    sys.exit(main())
