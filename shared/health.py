"""Every service answers `crossmaps/health/<service>/<id>` with its counters and memory, so tests,
benchmarks and operators can see what was processed and what was dropped, and why."""

from __future__ import annotations

import logging
import os
import resource
import time
from collections.abc import Callable

import zenoh

from crossmaps.shared import wire

logger = logging.getLogger(__name__)


def rss_mb() -> float:
    """Resident memory of this process (Linux /proc, else the peak from getrusage)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class HealthResponder:
    """A queryable answering ServiceHealth with the counters `counters()` returns."""

    def __init__(self, session: zenoh.Session, keys: wire.Keys, service: str, instance_id: str,
                 counters: Callable[[], dict[str, int]]) -> None:
        self.service, self.instance_id, self._counters = service, instance_id, counters
        self._started = time.monotonic()
        self._key = keys.health(service, instance_id)
        self._queryable = session.declare_queryable(self._key, self._answer)

    def health(self) -> wire.ServiceHealth:
        counters = {k: int(v) for k, v in sorted(self._counters().items())[:wire.MAX_COUNTERS]}
        return wire.ServiceHealth(service=self.service, instance_id=self.instance_id,
                                  uptime_s=time.monotonic() - self._started, rss_mb=rss_mb(),
                                  counters=counters)

    def _answer(self, query: zenoh.Query) -> None:
        try:
            # Reply on our own key: replies to a wildcard query that share a key are consolidated.
            query.reply(self._key, wire.encode(self.health()))
        except Exception as exc:  # a health probe must never take a service down
            logger.exception("health reply failed")
            query.reply_err(f"internal: {type(exc).__name__}")

    def close(self) -> None:
        self._queryable.undeclare()


def with_prefix(prefix: str, counts: dict[str, int]) -> dict[str, int]:
    return {f"{prefix}.{k}": v for k, v in counts.items()}
