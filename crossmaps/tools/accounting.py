"""Where every frame went: fused, or lost once, by reason, by the service that lost it.

A frame crosses the router twice: whole to the mapper (depth, pose) and to an encoder, whose
tile embeddings then go to the mapper too. The mapper alone decides a frame's fate, so the
account is the mapper's: a frame that reached it was joined (and then fused or dropped) or
counted once in its join (an orphan waiting for tiles that never came, evicted from a full
join, late after its tiles expired); a joined frame was fused or dropped (invalid, a full
queue, a model of another map), counted once; a frame that never reached it was
lost in transport. An encoder's drops are the causes of the mapper's orphans, reported beside
the account (`causes`), never added to it: counting both counted one frame twice.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

MAPPER_RECEIVED = ("join.joined", "join.orphan_frame", "join.evicted_frame", "join.late_frame")
"""Mapper counters that together count each frame that reached it once (after it settled)."""
MAPPER_JOINED_LOSSES = ("drop.queue_full", "drop.fusion_error", "drop.model_mismatch",
                        "drop.store_mismatch", "drop.frame_invalid")
"""Joined frames (frame and tiles) that were not fused, each counted once."""
MAPPER_FRAME_LOSSES = ("join.orphan_frame", "join.evicted_frame", "join.late_frame",
                       *MAPPER_JOINED_LOSSES)
"""Every mapper counter that stands for one frame that reached it and was not fused."""
ENCODER_CAUSES = ("drop.superseded", "drop.stale", "drop.overloaded", "drop.queue_full",
                  "drop.encode_error")
"""Encoder drops: each is why a mapper orphan (or, without a frame, nothing) happened."""


@dataclass(frozen=True)
class FrameAccount:
    """sent = fused + sum(dropped) + unaccounted, with `unaccounted` 0 when every frame is
    counted exactly once (negative: counted twice; positive: lost without a count)."""

    sent: int
    fused: int
    dropped: dict[str, int]
    """Frames lost, by "service.reason" (transport.not_received: never reached the mapper)."""
    causes: dict[str, int] = field(default_factory=dict)
    """The encoders' drops behind the mapper's orphans (not added to the account)."""

    @property
    def unaccounted(self) -> int:
        return self.sent - self.fused - sum(self.dropped.values())

    def line(self) -> str:
        """The account in one line, for people."""
        drops = ", ".join(f"{k} {v}" for k, v in sorted(self.dropped.items())) or "none"
        causes = ", ".join(f"{k} {v}" for k, v in sorted(self.causes.items()))
        return (f"frames: {self.sent} sent = {self.fused} fused + {sum(self.dropped.values())} "
                f"dropped ({drops}) + {self.unaccounted} unaccounted"
                + (f"; encoder drops behind them: {causes}" if causes else ""))


def account_frames(sent: int, fused: int, mapper: dict[str, int],
                   encoders: list[dict[str, int]]) -> FrameAccount:
    """The account of `sent` frames of which `fused` were seen fused (each map update once),
    from the mapper's counters and the encoders' (read after `settle`)."""
    received = sum(mapper.get(k, 0) for k in MAPPER_RECEIVED)
    dropped = {f"mapper.{k}": mapper[k] for k in MAPPER_FRAME_LOSSES if mapper.get(k)}
    if sent > received:
        dropped["transport.not_received"] = sent - received
    causes: dict[str, int] = {}
    for counters in encoders:
        for key in ENCODER_CAUSES:
            if counters.get(key):
                causes[f"encoder.{key}"] = causes.get(f"encoder.{key}", 0) + counters[key]
    return FrameAccount(sent=sent, fused=fused, dropped=dropped, causes=causes)


def settle(mapper_counters: Callable[[], dict[str, int]], timeout_s: float = 30.0,
           period_s: float = 0.25) -> dict[str, int]:
    """Wait until the mapper holds nothing (join and queue empty: the parts still waiting have
    joined or expired as orphans) and return its counters; after `timeout_s`, the last ones."""
    deadline = time.monotonic() + timeout_s
    counters = mapper_counters()
    while time.monotonic() < deadline:
        if counters and not counters.get("join_pending", 0) and not counters.get("queue", 0):
            return counters
        time.sleep(period_s)
        counters = mapper_counters()
    return counters
