"""shared.memory: the heap's freed pages given back."""

from __future__ import annotations

import platform

import pytest

from crossmaps.shared import memory


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="malloc_trim is glibc's")
def test_freed_holes_in_the_heap_are_given_back():
    """Blocks below the mmap threshold come from the heap; freeing every other one leaves
    holes that only a trim gives back (the last block kept pins the heap's top)."""
    blocks = [bytearray(64 * 1024) for _ in range(512)]
    del blocks[::2]
    assert memory.give_back_freed()
    assert len(blocks) == 256
