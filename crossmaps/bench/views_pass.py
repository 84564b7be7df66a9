"""Benchmark of one views pass in-process: the mapper's CPU to answer every view after a frame.

`bench views` times the whole stack and is at the mercy of what else the machine runs; this one
counts CPU seconds (`time.process_time`) of the work itself, so its ratios hold on a shared
machine. A fleet of `rovers` simulated rovers (the label-oracle encoder) is fused for `frames`
frames each; `views` views ask the scenario's questions in turn (about the fused memory, top 3,
every fourth within the left half of the world, as `bench views` makes them); then, one rover
frame at a time, the frame is fused and every view answered in one pass (`score_views` under
what would be the map lock, `view_targets` after it), as the mapper's views thread does when
every view is due. The first and the last pass's answers are checked against each text asked
alone (`FleetMap.query`): `answers_match`. The numeric libraries run on one thread, as in the
mapper (`shared/threads.py`): on a shared 2-core machine their pools' spinning would otherwise
count as the pass's CPU several times over.
"""

from __future__ import annotations

import statistics
import time

import numpy as np


def bench_views_pass(views: int = 100, rovers: int = 4, frames: int = 120, passes: int = 12,
                     scenario: str = "office-noisy") -> dict:
    """Per pass (one rover frame fused before each): CPU ms of the scoring, of the targets and
    of the frame's fusion, and whether the answers are each text's alone."""
    from crossmaps.bench.probe import machine_probe_ms
    from crossmaps.services.mapper.fleet import FleetMap
    from crossmaps.services.mapper.views import ViewRegistry, score_views, view_targets
    from crossmaps.shared import wire
    from crossmaps.shared.config import MappingConfig, TilingConfig
    from crossmaps.shared.sim.scenario import load_scenario
    from crossmaps.shared.sim.world import SimWorld
    from crossmaps.shared.threads import one_thread_numerics
    from crossmaps.shared.tiles import TileLayout
    from crossmaps.tools.evaluation import _embedders, encode_stream

    one_thread_numerics()  # as the mapper runs (`node.main`): pools' waits are not the pass's
    spec = load_scenario(scenario)
    texts = [q.text for q in spec.queries] or ["a chair"]
    probe_ms = machine_probe_ms()
    stream = encode_stream(spec, rovers, max_frames=frames)
    vectors = _embedders(spec, 1)[0].embed_text(texts)
    config = MappingConfig()
    layout = TileLayout.from_config(TilingConfig(), spec.camera.width, spec.camera.height)
    fleet = FleetMap(config, stream.steps[0][0].tiles.shape[1])
    for i in range(rovers):
        fleet.set_map_T_odom(f"rover{i}", SimWorld(spec, i, rovers).initial_map_T_odom)

    def fuse(rover: int, frame) -> None:
        fleet.integrate(f"rover{rover}", frame.stamp_s, frame.depth_m, frame.intrinsics,
                        frame.odom_T_camera, frame.tiles, layout)

    tail_steps = -(-(passes + 1) // rovers)
    for step in stream.steps[:-tail_steps]:
        for rover, frame in enumerate(step):
            fuse(rover, frame)
    registry = ViewRegistry()
    width, height = spec.world.size_m
    made = []
    for i in range(views):
        region = None if i % 4 else (0.0, 0.0, width / 2, height)
        made.append(registry.create(wire.ViewSpec(
            texts=(texts[i % len(texts)],), memory="fused", top_k=3, region_m=region,
            intent="inspect", min_interval_s=0.1, lease_s=600.0),
            vectors[i % len(texts)][None], vectors.shape[1], 0.0, view_id=f"v{i}"))
    tail = [(rover, frame) for step in stream.steps[-tail_steps:]
            for rover, frame in enumerate(step)][:passes + 1]
    timings: dict[str, list[float]] = {"fusion": [], "score": [], "targets": []}
    match = True
    for n, (rover, frame) in enumerate(tail):
        began = time.process_time()
        fuse(rover, frame)
        fused = time.process_time()
        scores = score_views(fleet, made)
        scored = time.process_time()
        memo: dict = {}
        answers = {v.view_id: view_targets(fleet, v, scores[v.view_id], memo) for v in made}
        done = time.process_time()
        if n:  # the first pass composes the whole map
            for name, seconds in (("fusion", fused - began), ("score", scored - fused),
                                  ("targets", done - scored)):
                timings[name].append(seconds * 1e3)
        if n in (0, len(tail) - 1):
            match &= all(
                [(t.x_m, t.y_m, t.score, t.confidence) for t in answer.targets]
                == [(t.x_m, t.y_m, t.score, t.confidence) for t in fleet.query(
                    vector, view.spec.memory, view.spec.top_k, view.spec.region_m).targets]
                for view in made for vector, answer in zip(
                    view.embeddings, answers[view.view_id], strict=True))
    p50 = {name: statistics.median(values) for name, values in timings.items()}
    pass_ms = [s + t for s, t in zip(timings["score"], timings["targets"], strict=True)]
    return {
        "pass_cpu_ms_p50": round(statistics.median(pass_ms), 2),
        "pass_cpu_ms_max": round(max(pass_ms), 2),
        "score_cpu_ms_p50": round(p50["score"], 2),
        "targets_cpu_ms_p50": round(p50["targets"], 2),
        "fusion_cpu_ms_p50": round(p50["fusion"], 2),
        "pass_over_fusion": round(statistics.median(pass_ms) / p50["fusion"], 2),
        "questions": len({v.embeddings.tobytes() for v in made}),
        "cells": fleet.cell_counts(),
        "answers_match": bool(match),
        "views": views, "rovers": rovers, "frames": frames, "passes": len(pass_ms),
        "scenario": scenario, "machine_probe_ms": probe_ms,
        "dim": int(np.asarray(vectors).shape[1]),
    }
