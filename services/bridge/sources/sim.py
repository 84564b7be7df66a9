"""`sim:SCENARIO`: frames of the CrossMaps simulator (shared/sim), for tests and evaluation.

SCENARIO is a scenario TOML path or the name of a shipped one (crossmaps/scenarios/<name>.toml).
Frames carry the simulator's class image and class names (the oracle encoder reads them), the
odometry the simulated rover believes (drift and jitter included) and, on loop-closure frames,
the true map <- odom as `map_T_odom` valid from the closure's stamp on, or (a `trajectory`
scenario) the true map <- odom at keyframes since the last closure as `trajectory`. The first
frame also carries the rover's configured initial map <- odom for all of its evidence (what a
deployment config would hold) unless `initial_correction` is off, so a fleet's odom frames land
where they belong in the map.

The simulator is imported only when this source opens.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from crossmaps.services.bridge.sources.base import (
    FrameSource,
    SourceError,
    SourceFrame,
    register_source,
)

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimSourceConfig:
    """Options of `sim:SCENARIO`."""

    rover_index: int = 0
    rover_count: int = 1
    depth_units_per_m: float = 1000.0
    """Wire depth scale (millimetres: 65.5 m range)."""
    initial_correction: bool = True
    """Attach the configured initial map <- odom to the first frame."""
    preload: bool = False
    """Render every frame before the first is yielded, so that rendering does not compete
    with the pipeline for CPU while it streams (benchmarks)."""
    frames: int | None = None
    """Only the lap's first this many frames (None: all): a bench preloads no more than it
    streams (16 rovers rendering whole laps took minutes on a busy 2-core host)."""

    def __post_init__(self) -> None:
        if self.frames is not None and self.frames < 1:
            raise SourceError("sim source: frames must be >= 1")
        if not (math.isfinite(self.depth_units_per_m) and self.depth_units_per_m > 0):
            raise SourceError("sim source: depth_units_per_m must be positive")


@register_source("sim")
class SimSource(FrameSource):
    """Frames of one simulated rover of a fleet."""

    config_type = SimSourceConfig

    def __init__(self, target: str, config: SimSourceConfig) -> None:
        try:
            from crossmaps.shared.sim.world import SimWorld
        except ImportError as exc:
            raise SourceError(f"the simulator is not available: {exc}") from exc
        self.config = config
        try:
            self.world: Any = SimWorld(target, rover_index=config.rover_index,
                                       rover_count=config.rover_count)
        except ValueError as exc:  # ScenarioError and bad rover indices
            raise SourceError(f"sim source {target!r}: {exc}") from exc
        self._frames = 0
        self._corrections = 0
        self._preloaded = list(self._lap()) if config.preload else None

    def _lap(self) -> Iterator[Any]:
        return itertools.islice(self.world, self.config.frames)

    def __len__(self) -> int:
        """Frames of the lap (a progress bar's total)."""
        return min(len(self.world), self.config.frames or len(self.world))

    def __iter__(self) -> Iterator[SourceFrame]:
        self._frames = self._corrections = 0
        for frame in self._preloaded if self._preloaded is not None else self._lap():
            correction, applies_from = frame.correction, frame.stamp_s
            if correction is None and frame.seq == 0 and self.config.initial_correction:
                correction, applies_from = self.world.initial_map_T_odom, None
            self._corrections += correction is not None or frame.trajectory is not None
            self._frames += 1
            yield SourceFrame(
                seq=frame.seq, stamp_s=frame.stamp_s, rgb=frame.rgb, depth_m=frame.depth_m,
                intrinsics=frame.intrinsics, odom_T_camera=frame.odom_T_camera,
                depth_units_per_m=self.config.depth_units_per_m,
                class_image=frame.class_image, class_names=tuple(frame.class_names),
                map_T_odom=correction, applies_from_s=applies_from,
                trajectory=frame.trajectory,
            )

    def stats(self) -> dict[str, int]:
        """frames (yielded), corrections (frames carrying a map <- odom or a trajectory), total
        (in the run)."""
        return {"frames": self._frames, "corrections": self._corrections,
                "total": len(self.world)}
