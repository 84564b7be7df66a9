"""GPU throughput of the CLIP encoder, as JSON: `python -m crossmaps.bench.gpu_check`.

Random weights (nothing to download). Measures, on CUDA:

- `model`: the vision tower alone on ready tiles, per batch size, eager and (with --compile)
  torch.compile'd, in the embedder's precision (bf16 where supported);
- `end_to_end`: `OpenClipEmbedder.embed_tiles` on 640x480 frames of the default 160-tile layout
  (upload, tiling on the GPU, model, normalisation, copy back), per batch size;
- `tiling_max_abs_diff`: GPU float32 tiling against the CPU uint8 path on a smooth frame
  (normalised units; 0.015 is one grey level).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)


def _time(fn: Any, iters: int, device: str) -> float:
    """Seconds per call after one warm-up call, waiting for the device at both ends."""
    import torch

    def synchronise() -> None:
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    fn()
    synchronise()
    started = time.perf_counter()
    for _ in range(iters):
        fn()
    synchronise()
    return (time.perf_counter() - started) / iters


def run_check(model: str = "ViT-L-14", batches: tuple[int, ...] = (160, 320, 640),
              iters: int = 5, compile_model: bool = False, frames: int = 4,
              device: str = "cuda") -> dict[str, Any]:
    """Measure and return the figures described in the module docstring.

    `device` other than CUDA is for trying the script out on a CPU with a small model.
    """
    import torch

    from crossmaps.services.encoder.clip import OpenClipEmbedder
    from crossmaps.services.encoder.embedder import FrameForEncoding
    from crossmaps.services.encoder.tiling import FrameTiler
    from crossmaps.shared.config import TilingConfig
    from crossmaps.shared.tiles import TileLayout

    on_cuda = device.startswith("cuda")
    if on_cuda and not torch.cuda.is_available():
        raise SystemExit("gpu_check needs a CUDA device")
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    result: dict[str, Any] = {"model": model,
                              "device": torch.cuda.get_device_name() if on_cuda else device,
                              "torch": torch.__version__, "iters": iters, "model_tiles_per_s": {},
                              "end_to_end_tiles_per_s": {}, "end_to_end_ms_per_frame": {}}
    embedder = OpenClipEmbedder(model=model, pretrained=None, device=device,
                                max_batch_tiles=max(batches))
    result["dtype"] = embedder.precision
    size = embedder.model_input.size_px
    dtype = embedder.input_dtype
    visual = embedder.torch_model.visual

    def forward(module: Any, x: Any) -> Any:
        with torch.inference_mode():
            return module(x)

    variants = [("eager", visual)]
    if compile_model:
        variants.append(("compiled", torch.compile(visual)))
    for name, module in variants:
        rates = {}
        for batch in batches:
            x = torch.randn(batch, 3, size, size, device=device, dtype=dtype)
            seconds = _time(lambda module=module, x=x: forward(module, x), iters, device)
            rates[str(batch)] = batch / seconds
        result["model_tiles_per_s"][name] = rates
        if on_cuda:
            torch.cuda.empty_cache()

    layout = TileLayout.from_config(TilingConfig(), 640, 480)
    rng = np.random.default_rng(0)
    rgb = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(frames)]
    items = [FrameForEncoding(f) for f in rgb]
    for batch in batches:
        embedder.config = dataclasses.replace(embedder.config, max_batch_tiles=batch)
        seconds = _time(lambda: embedder.embed_tiles(items, layout), iters, device)
        result["end_to_end_tiles_per_s"][str(batch)] = frames * layout.tile_count / seconds
        result["end_to_end_ms_per_frame"][str(batch)] = seconds / frames * 1000.0
    if on_cuda:
        result["peak_memory_gib"] = torch.cuda.max_memory_allocated() / 2**30

    yy, xx = np.mgrid[0:480, 0:640]
    smooth = np.stack([xx * 255 // 639, yy * 255 // 479, (xx + yy) * 255 // 1118], -1)
    smooth = smooth.astype(np.uint8)
    cpu = FrameTiler(layout, embedder.model_input, embedder.tile_fit, "cpu")([smooth])
    gpu = embedder.tiler(layout)([smooth]).cpu()
    result["tiling_max_abs_diff"] = float((cpu - gpu).abs().max())
    embedder.close()
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="ViT-L-14")
    parser.add_argument("--batches", default="160,320,640",
                        help="comma-separated tiles per forward pass")
    parser.add_argument("--iters", type=int, default=5)
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--compile", action="store_true", help="also time torch.compile")
    parser.add_argument("--device", default="cuda", help="cpu only to try the script out")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    batches = tuple(int(b) for b in args.batches.split(","))
    result = run_check(args.model, batches, args.iters, args.compile, args.frames, args.device)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
