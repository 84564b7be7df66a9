"""Progress bars of the long commands (tqdm on stderr): shown only where stderr is a terminal
and `--quiet` (the environment variable CROSSMAPS_QUIET=1, which child processes inherit) is not
given, so logs, pipes and CI stay clean."""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Iterable
from typing import Any

from tqdm import tqdm

QUIET_ENV = "CROSSMAPS_QUIET"


def progress_enabled() -> bool:
    """Whether bars are drawn: stderr is a terminal and quiet is not asked for."""
    return os.environ.get(QUIET_ENV, "") not in ("1", "true") and sys.stderr.isatty()


def quiet_library_bars() -> None:
    """Where our bars are off, the Hugging Face libraries' too ("Loading weights" bars that
    would otherwise land in a service's log); call before they are imported."""
    if not progress_enabled():
        os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")


def progress(iterable: Iterable[Any] | None = None, *, total: float | None = None,
             desc: str = "", unit: str = "it", enabled: bool | None = None,
             **options: Any) -> tqdm:
    """A tqdm bar on stderr (a no-op one when `enabled` is False; by default, as
    `progress_enabled` says). Use it as tqdm: iterate it, or `update()` it in a `with`;
    `options` go to tqdm."""
    options = {"dynamic_ncols": True, "mininterval": 0.5, "leave": False, **options}
    return tqdm(iterable, total=total, desc=desc, unit=unit, file=sys.stderr,
                disable=not (progress_enabled() if enabled is None else enabled), **options)


class ElapsedBar:
    """A bar that counts the seconds of a task whose progress nobody reports (a bench that
    drives a stack of processes), on a thread of its own; a context manager."""

    def __init__(self, desc: str, expected_s: float | None = None) -> None:
        self.bar = progress(total=expected_s, desc=desc, unit="s",
                            bar_format="{desc}: {elapsed}" if expected_s is None else None)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._tick, daemon=True, name="elapsed-bar")

    def _tick(self) -> None:
        while not self._stop.wait(1.0):
            self.bar.update(1)

    def __enter__(self) -> ElapsedBar:
        if not self.bar.disable:
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        self.bar.close()
