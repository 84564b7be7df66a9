"""What `crossmaps up` shows while its rovers stream: a progress bar of the frames fused, at the
end where every frame went (sent = fused + dropped by reason), and,
with `--rerun FILE|spawn`, a Rerun recording of the live map (rover tracks and poses, the LTM's
landmarks, at every poll; the scenario's questions' heatmaps and targets when the rovers are done).
"""

from __future__ import annotations

import logging
import time
from types import TracebackType

import numpy as np

from crossmaps.shared import wire
from crossmaps.shared.client import MapClient, ServiceError
from crossmaps.shared.progress import progress
from crossmaps.shared.transport import ZenohFlags, open_session

logger = logging.getLogger(__name__)

POLL_S = 1.0
"""How often the map is asked for its frames, poses and landmarks."""


class StackWatcher:
    """Polls a running stack's mapper (its own Zenoh session) for the bar and the recording."""

    def __init__(self, endpoint: str, total_frames: int | None, rerun: str | None,
                 show_progress: bool) -> None:
        self._session = open_session(ZenohFlags(connect=(endpoint,)))
        self.client = MapClient(self._session, timeout_s=5.0)
        self.bar = progress(total=total_frames, desc="frames fused", unit="frame",
                            enabled=show_progress)
        self.recording = None
        if rerun:
            from crossmaps.tools.recording import MapRecording

            self.recording = MapRecording(rerun, recording_name="crossmaps up")
        self._last_poll = 0.0
        self._stamp = 0.0
        self.frames_seen = 0
        """Frames the rovers published, as the router delivered them to us (counted, not
        decoded): what `account` starts from."""
        self._frames = self._session.declare_subscriber(
            self.client.keys.frame(wire.ANY), self._on_frame)

    def _on_frame(self, _sample: object) -> None:
        self.frames_seen += 1

    def account(self) -> str:
        """Where the rovers' frames went, once the mapper has settled (`tools/accounting.py`)."""
        from crossmaps.tools.accounting import account_frames, settle

        mapper = settle(lambda: next((h.counters for h in self.client.health("mapper")), {}))
        encoders = [h.counters for h in self.client.health("encoder")]
        return account_frames(self.frames_seen, mapper.get("frames_fused", 0), mapper,
                              encoders).line()

    def step(self) -> None:
        """Poll the map, at most every POLL_S."""
        now = time.monotonic()
        if now - self._last_poll < POLL_S:
            return
        self._last_poll = now
        try:
            stats = self.client.stats()
            self.bar.update(sum(r.frames_fused for r in stats.rovers) - self.bar.n)
            if self.recording is not None:
                self._record_live(stats)
        except ServiceError as exc:  # a slow or restarting mapper: the next poll tries again
            logger.debug("watching the map: %s", exc)

    def _record_live(self, stats: wire.MapStats) -> None:
        self._stamp = stats.last_update_s or self._stamp
        self.recording.at(self._stamp)
        for track in self.client.poses(max_points=wire.MAX_TRACK_POINTS).rovers:
            self.recording.rover(track.rover_id, track.x_m, track.y_m, track.yaw_rad,
                                 track.points_array())
        landmarks = self.client.landmarks()
        if landmarks.confidence is not None:
            grid = landmarks.confidence
            values = grid.array()
            rows, cols = np.nonzero(np.isfinite(values))
            centres = np.stack([grid.origin_m[0] + (cols + 0.5) * grid.resolution_m,
                                grid.origin_m[1] + (rows + 0.5) * grid.resolution_m], axis=1)
            self.recording.landmarks(centres, values[rows, cols], grid.resolution_m)

    def record_answers(self, texts: list[str], memory: str = "ltm") -> None:
        """The questions' heatmaps and targets, now (the rovers are done)."""
        if self.recording is None or not texts:
            return
        self._last_poll = 0.0
        self.step()
        _, vectors = self.client.embed_text(texts)
        for text, vector in zip(texts, vectors, strict=True):
            reply = self.client.score(vector, memory=memory, top_k=5, include_heatmap=True)
            if reply.heatmap is not None:
                heat = reply.heatmap
                self.recording.heatmap(memory, text, heat.array(), heat.origin_m,
                                       heat.resolution_m)
            self.recording.targets(memory, text, np.array([(t.x_m, t.y_m)
                                                           for t in reply.targets]))

    def close(self) -> None:
        self._frames.undeclare()
        self.bar.close()
        if self.recording is not None:
            self.recording.close()
        self._session.close()

    def __enter__(self) -> StackWatcher:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
