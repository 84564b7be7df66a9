"""`python -m tests.slow_encoder DELAY_S encoder ...`: the encoder service as `crossmaps encoder`
runs it, its open_clip backend made slow: every batch sleeps DELAY_S inside the embedder before
the real model runs, as a CPU CLIP (seconds a frame) or a busy GPU does. Tests of a slow encoder
start it as a process of its own."""

from __future__ import annotations

import sys
import time

from crossmaps.services.encoder.clip import OpenClipEmbedder


def main(argv: list[str]) -> int:
    delay_s = float(argv[0])
    real = OpenClipEmbedder.embed_tiles

    def slow(self: OpenClipEmbedder, frames: list, layout: object) -> list:
        time.sleep(delay_s)
        return real(self, frames, layout)

    OpenClipEmbedder.embed_tiles = slow  # type: ignore[method-assign]
    from crossmaps.cli import main as crossmaps_main

    return crossmaps_main(argv[1:])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
