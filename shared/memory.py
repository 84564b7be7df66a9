"""Freed memory given back to the system, for a process that holds a big map.

glibc's malloc serves an allocation above its mmap threshold with a mapping of its own, given
back when freed, and below it from the heap, which keeps freed holes resident. The threshold
rises to the size of every mapped block freed (up to 32 MB), so once a pass has freed its
working arrays, arrays of a few megabytes come from the heap, and kept arrays made between
them (a map tile's composed state) pin the holes: composing the scoring state of a 1 M-cell
map in batches held 138 MB of freed memory after it (1,806 MB resident, 1,668 trimmed after
each batch). `malloc_trim` gives the free pages inside the heap back (a fixed 128 kB
threshold would too, but maps every working array anew: at 1 M cells the full pass and the
tiles took several times longer).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
from collections.abc import Callable

logger = logging.getLogger(__name__)


def _malloc_trim() -> Callable[[int], int] | None:
    try:
        trim = ctypes.CDLL(ctypes.util.find_library("c")).malloc_trim
    except (OSError, AttributeError, TypeError):
        logger.debug("no malloc_trim (not glibc): freed heap memory stays with the process")
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


_TRIM = _malloc_trim()


def give_back_freed() -> bool:
    """Give the heap's free pages back to the system; whether any were (False where the C
    library has no malloc_trim: nothing changes there)."""
    return bool(_TRIM(0)) if _TRIM is not None else False
