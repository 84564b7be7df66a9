"""Configuration of the query service: where it listens, who may ask, how long it waits."""

from __future__ import annotations

import logging
import os
import re
import socket
import stat
from dataclasses import dataclass, field
from pathlib import Path

from crossmaps.shared.config import ConfigError, FusionConfig
from crossmaps.shared.config import parse_http_address as parse_http_address  # re-exported
from crossmaps.shared.shards import ShardConfig
from crossmaps.shared.transport import ZenohFlags
from crossmaps.shared.wire import DEFAULT_PREFIX, Keys

logger = logging.getLogger(__name__)

DEFAULT_HTTP = "127.0.0.1:8000"
MIN_TOKEN_CHARS = 16


def default_instance_id() -> str:
    host = re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname())[:40] or "host"
    return f"query-{host}-{os.getpid()}"


@dataclass(frozen=True)
class QuerySettings:
    """Everything `create_app` needs; units in the names."""

    zenoh: ZenohFlags = field(default_factory=ZenohFlags)
    http_host: str = "127.0.0.1"
    """Loopback by default: exposing the API is a deliberate choice (`--http 0.0.0.0:8000`)."""
    http_port: int = 8000
    token_file: str | None = None
    """A file holding the bearer token; None leaves the API open (to whoever reaches the port)."""
    key_prefix: str = DEFAULT_PREFIX
    upstream_timeout_s: float = 5.0
    """How long one encoder or mapper query may take before the answer is 504."""
    text_cache_entries: int = 1024
    """Text embeddings kept (LRU), so a repeated question costs the encoder nothing."""
    upstream_concurrency: int = 64
    """Zenoh queries in flight at once (each holds a worker thread while it waits)."""
    zenoh_queryable: bool = True
    """Also answer `TextQueryRequest`s on the Zenoh key `keys.query()`."""
    zenoh_query_threads: int = 8
    max_body_bytes: int = 64 * 1024
    """Larger request bodies are refused (413) before they are read."""
    events_keepalive_s: float = 15.0
    """A view's event stream sends a comment after this long without an event, so proxies
    keep it open (and a client that went away is noticed)."""
    instance_id: str = field(default_factory=default_instance_id)
    """This instance's id on `crossmaps/health/query/<id>`."""
    shards: ShardConfig = field(default_factory=ShardConfig)
    """The mapper shards to ask (`--shards a,b,c`); one (the default): the one mapper on
    `map/score`, as without shards."""
    shard_chunk_cells: int = FusionConfig().chunk_cells
    """The mappers' chunk side in cells (regions are squares of chunks)."""
    tile_world_origin_m: tuple[float, float] = (-204.8, -204.8)
    """The lower-left corner of the square that XYZ tile z = 0 covers (map frame)."""
    tile_world_side_m: float = 409.6
    """The side of that square: 409.6 m is 4,096 cells of 0.1 m, so a 256-pixel tile at z = 4
    shows one pixel per cell, and the square holds a 100,000 m2 site around the origin."""
    tile_cell_m: float = FusionConfig().resolution_m
    """The map's cell (the mapper's `resolution_m`): clients ask no tile whose pixel is finer
    (a pixel holds the cells whose centres fall in it, so a finer one shows dots), and draw the
    tile of one pixel per cell larger instead."""

    def __post_init__(self) -> None:
        if not 0 <= self.http_port <= 65535:
            raise ConfigError(f"http_port must lie in [0, 65535], got {self.http_port}")
        if not self.http_host:
            raise ConfigError("http_host must not be empty")
        if not self.upstream_timeout_s > 0 or not self.events_keepalive_s > 0:
            raise ConfigError("upstream_timeout_s and events_keepalive_s must be > 0")
        if (self.text_cache_entries < 0 or self.upstream_concurrency < 1
                or self.zenoh_query_threads < 1 or self.max_body_bytes < 1024):
            raise ConfigError("text_cache_entries >= 0, upstream_concurrency >= 1, "
                              "zenoh_query_threads >= 1 and max_body_bytes >= 1024 required")
        if not self.tile_world_side_m > 0:
            raise ConfigError("tile_world_side_m must be > 0")
        if not self.tile_cell_m > 0:
            raise ConfigError("tile_cell_m must be > 0")
        Keys(self.key_prefix).health("query", self.instance_id)  # validates prefix and id


def load_token(path: str | os.PathLike[str]) -> str:
    """The bearer token in a file (surrounding whitespace stripped).

    Refuses an empty or short token (a guessable one is worse than none, since it looks safe)
    and warns when other users may read the file.
    """
    file = Path(path)
    try:
        token = file.read_text(encoding="utf-8").strip()
        mode = file.stat().st_mode
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read token file {file}: {exc}") from exc
    if len(token) < MIN_TOKEN_CHARS or any(c.isspace() for c in token):
        raise ConfigError(f"token in {file} must be at least {MIN_TOKEN_CHARS} characters "
                          "without whitespace")
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        logger.warning("token file %s is readable by other users (chmod 600 it)", file)
    return token
