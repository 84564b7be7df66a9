"""Configuration of the mapper service."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from crossmaps.services.mapper.views import ViewsConfig
from crossmaps.shared.config import ConfigError, MappingConfig
from crossmaps.shared.geometry import pose_matrix, se2_matrix, validate_pose
from crossmaps.shared.shards import ShardConfig, ShardError
from crossmaps.shared.wire import DEFAULT_PREFIX, validate_rover_id


@dataclass(frozen=True)
class MapperConfig:
    mapping: MappingConfig = field(default_factory=MappingConfig)
    key_prefix: str = DEFAULT_PREFIX
    join_timeout_s: float = 5.0
    """How long a frame waits for its tile embeddings (and vice versa), in wall time."""
    join_max_entries: int = 1024
    """Frames and tile sets waiting for their other half; past this the oldest is evicted (and
    counted). At least rovers x fps x join_timeout_s (16 x 10 x 5 = 800), so that a full
    fleet's frames can wait their whole timeout while the encoder is behind: at 256 a 16-rover
    fleet's frames were evicted before their tiles came, and none was fused. A waiting 320 x
    240 frame holds ~140 kB (colour and depth), so 1,024 cost at most ~150 MB."""
    queue_max_frames: int = 64
    """Joined frames waiting for fusion; past this the oldest is dropped (and counted)."""
    shard_history_frames: int = 128
    """Frames a shard asks of each rover's frame publisher, and tile sets of each encoder's
    publisher for a rover, when it starts or meets a publisher (the bridge's
    `frame_cache_samples` and the encoder's `tiles_cache_samples` bound what there is): a
    shard restarted from its map file fuses those after the file's stamp, so that its last
    commit interval and its time down are not lost (`sharding.MissedFrames`). 128 is 12.8 s
    of a 10 Hz rover. At most `join_max_entries`: a history's frames may all wait in the join
    for their tiles."""
    shard_replay_frames: int = 512
    """Room a shard's fusion queue has beyond `queue_max_frames`, for the frames a history
    replays at once (faster than fusion takes them): 4 rovers' histories of 128. A waiting
    frame and its tiles hold ~300 kB (a 320 x 240 frame ~140 kB, 160 tiles of 512 float16
    164 kB), so 512 cost at most ~150 MB."""
    store_path: str | None = None
    """SQLite map file; None keeps the map in memory only."""
    commit_interval_s: float = 0.5
    """Wall time between incremental commits: the most fused evidence a crash can lose."""
    map_T_odom: dict[str, tuple[float, ...]] = field(default_factory=dict)
    """Configured placement of rovers' odom frames in the map (16 floats row-major), until a
    correction message arrives."""
    query_threads: int = 2
    views: ViewsConfig = field(default_factory=ViewsConfig)
    views_path: str | None = None
    """Where the views are saved (JSON); None: beside the map file (`<store>.views.json`),
    or nowhere when the map is in memory only."""
    shard_id: str | None = None
    """This mapper's shard (`--shard-id`); None: the whole map, as without shards."""
    shards: ShardConfig = field(default_factory=ShardConfig)
    """The deployment's shards, region size and static table (`[shards]`)."""

    def views_file(self) -> Path | None:
        """The file the views are kept in, if any."""
        if self.views_path:
            return Path(self.views_path)
        return Path(self.store_path + ".views.json") if self.store_path else None

    def __post_init__(self) -> None:
        if self.join_timeout_s <= 0 or self.commit_interval_s <= 0:
            raise ConfigError("join_timeout_s and commit_interval_s must be > 0")
        if self.join_max_entries < 1 or self.queue_max_frames < 1 or self.query_threads < 1:
            raise ConfigError("join_max_entries, queue_max_frames and query_threads must be >= 1")
        if not 1 <= self.shard_history_frames <= self.join_max_entries:
            raise ConfigError("shard_history_frames must be in 1..join_max_entries")
        if self.shard_replay_frames < 0:
            raise ConfigError("shard_replay_frames must be >= 0")
        if self.shard_id is not None and self.shard_id not in self.shards.shard_ids:
            raise ConfigError(f"shard {self.shard_id!r} is not one of "
                              f"{self.shards.shard_ids} ([shards] shard_ids)")
        for rover_id, pose in self.map_T_odom.items():
            validate_rover_id(rover_id)
            validate_pose(np.asarray(pose, float).reshape(4, 4))


def load_mapper_config(path: str | Path | None, **overrides: object) -> MapperConfig:
    """From a TOML file with optional sections [mapping.*] and [rovers.<id>] (map_T_odom given
    as `xy_yaw = [x, y, yaw_deg]` or `translation_m` + `q_xyzw`), then keyword overrides."""
    data: dict = tomllib.loads(Path(path).read_text()) if path else {}
    mapping = MappingConfig.from_dict(data.pop("mapping", {}))
    if "views" in data:
        data["views"] = ViewsConfig(**data["views"])
    if "shards" in data or "shards" in overrides:
        entry = overrides.pop("shards", None) or data.get("shards")
        if isinstance(entry, dict) and isinstance(data.get("shards"), dict):
            entry = {**data["shards"], **entry}  # --shards names the ids, the file the rest
        if isinstance(entry, dict):
            try:
                entry = ShardConfig(**{k: tuple(v) if k == "shard_ids" else v
                                       for k, v in entry.items()})
            except (TypeError, ShardError) as exc:
                raise ConfigError(f"mapper config [shards]: {exc}") from exc
        data["shards"] = entry
    poses: dict[str, tuple[float, ...]] = {}
    for rover_id, entry in data.pop("rovers", {}).items():
        if "xy_yaw" in entry:
            x, y, yaw_deg = entry["xy_yaw"]
            pose = se2_matrix(x, y, np.radians(yaw_deg))
        else:
            pose = pose_matrix(entry["translation_m"], entry["q_xyzw"])
        poses[rover_id] = tuple(pose.reshape(-1))
    values = {"mapping": mapping, "map_T_odom": poses, **data, **overrides}
    try:
        return MapperConfig(**values)
    except TypeError as exc:
        raise ConfigError(f"mapper config: {exc}") from exc
