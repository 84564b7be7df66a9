"""`crossmaps bench wire`: what the wire's decoder costs, message by message and under attack.

Three figures per message type, from the fuzzer's valid seed of that type (small messages:
`crossmaps/tools/faults.py` `sample_messages`): decode p50 and p99 and encode p50, in
microseconds; then the same for full-size messages (a 640 x 480 frame, a reply with 100 targets
and a 200 x 200 heatmap, the statistics of 1,000 rovers); then the decode p50 and p99 of hostile
payloads (`run_fuzz`, the figures `crossmaps bench faults` prints). Each figure is the best of
`rounds` rounds, since this machine's speed drifts from one minute to the next.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from crossmaps.bench.probe import machine_probe_ms
from crossmaps.shared import wire
from crossmaps.shared.geometry import Intrinsics
from crossmaps.tools.faults import run_fuzz, sample_messages


def _percentiles_us(operation: Callable[[], Any], repeats: int) -> tuple[float, float]:
    """(p50, p99) of `repeats` timed calls, in microseconds."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        operation()
        times.append(time.perf_counter() - start)
    times.sort()
    return times[len(times) // 2] * 1e6, times[min(len(times) - 1, int(0.99 * len(times)))] * 1e6


def large_messages() -> dict[str, wire.Message]:
    """Messages at the size they have in service."""
    rng = np.random.default_rng(0)
    ramp = np.linspace(0, 255, 640, dtype=np.float32)[None, :] + np.zeros((480, 1), np.float32)
    rgb = np.stack([ramp, ramp[::-1], ramp / 2], axis=2).astype(np.uint8)
    images = wire.encode_frame_images(rgb, rng.uniform(0.5, 4.0, (480, 640)), 1000.0)
    frame = wire.Frame(rover_id="r1", seq=1, stamp_s=1.0,
                       intrinsics=Intrinsics.from_fov(640, 480, 70.0), depth_units_per_m=1000.0,
                       odom_T_camera=np.eye(4), rgb_jpeg=images.rgb_jpeg,
                       depth_png=images.depth_png)
    reply = wire.ScoreReply(
        memory="ltm", targets=tuple(wire.Target(float(i), 1.0, 0.5, 0.5, "ltm", 0.5)
                                    for i in range(wire.MAX_TOP_K)),
        heatmap=wire.Heatmap.build((0.0, 0.0), 0.1, rng.normal(size=(200, 200))),
        cells_scored=40_000, map_stamp_s=1.0, found=True)
    stats = wire.MapStats(extent_m=(0.0, 0.0, 1.0, 1.0), cells={"stm": 1, "ltm": 2},
                          rovers=tuple(wire.RoverStats(f"r{i}", i, 1.0) for i in range(1000)),
                          last_update_s=1.0, model_id="m", dim=8)
    return {"frame_640x480": frame, "score_reply_100_targets": reply,
            "map_stats_1000_rovers": stats}


def _round(messages: dict[str, wire.Message], repeats: int) -> dict[str, dict[str, float]]:
    out = {}
    for name, message in messages.items():
        kind = type(message)
        payload = wire.encode(message)
        p50, p99 = _percentiles_us(lambda p=payload, k=kind: wire.decode(p, k), repeats)
        encode_p50, _ = _percentiles_us(lambda m=message: wire.encode(m), repeats)
        out[name] = {"decode_us_p50": p50, "decode_us_p99": p99, "encode_us_p50": encode_p50}
    return out


def _best(rounds: list[dict[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
    return {name: {key: round(min(r[name][key] for r in rounds), 1) for key in rounds[0][name]}
            for name in rounds[0]}


def bench_wire(repeats: int = 500, large_repeats: int = 30, fuzz_payloads: int = 20_000,
               timing_samples: int = 2_000, rounds: int = 3) -> dict:
    """The figures `crossmaps bench wire --json` prints."""
    probe = machine_probe_ms()
    small = {m.TYPE: m for m in sample_messages()}
    large = large_messages()
    small_rounds, large_rounds, fuzz_rounds = [], [], []
    for _ in range(rounds):
        small_rounds.append(_round(small, repeats))
        large_rounds.append(_round(large, large_repeats))
        fuzz_rounds.append(run_fuzz(count=fuzz_payloads, seed=0, timing_samples=timing_samples))
    per_type = _best(small_rounds)
    return {
        "decode_us_p99_worst_type": max(v["decode_us_p99"] for v in per_type.values()),
        "per_type": per_type,
        "large": _best(large_rounds),
        "fuzz_payloads": fuzz_payloads,
        "fuzz_crashes": sum(f.crashes for f in fuzz_rounds),
        "fuzz_decode_us_p50": round(min(f.decode_us_p50 for f in fuzz_rounds), 1),
        "fuzz_decode_us_p99": round(min(f.decode_us_p99 for f in fuzz_rounds), 1),
        "rounds": rounds,
        "machine_probe_ms": probe,
    }
