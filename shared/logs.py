"""Logging set-up shared by every service process and the command line."""

from __future__ import annotations

import logging


def init_logging(level: str) -> None:
    """Root logging at `level` (a name such as "info"), one line a record with its logger."""
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
