"""The differential test of a split map, as deployed: a router, an oracle encoder, one whole
mapper and three mapper shards (a, b, c; regions of one chunk, 3.2 m), each a process of its
own on 127.0.0.1, fed by one simulated rover; a query service process with `--shards a,b,c`
answers over Zenoh and HTTP. The same stream reaches all four mappers, so the shards' merged
answers must equal the whole mapper's: targets exactly, heatmaps within float tolerance, and
still after a correction that moves cells across borders (they migrate between the shards).
Then shard b is killed (SIGKILL): the answer comes back within the deadline, flagged partial, with
b's regions named."""

from __future__ import annotations

import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from crossmaps.shared import wire
from crossmaps.shared.client import MapClient
from crossmaps.shared.config import MappingConfig
from crossmaps.shared.shards import Ownership
from crossmaps.shared.transport import ZenohFlags, open_session
from crossmaps.tools.procs import free_port, wait_port
from tests.conftest import STARTUP_TIMEOUT_S, Processes

SHARDS = ("a", "b", "c")
TEXTS = ("a chair", "a table", "a plant", "a sofa")
DEADLINE_S = 4.0


def _mapper_config(tmp: Path) -> Path:
    path = tmp / "mapper.toml"
    path.write_text('[shards]\nshard_ids = ["a", "b", "c"]\nregion_chunks = 1\n')
    return path


def _shard_argv(endpoint: str, shard: str, tmp: Path, config: Path) -> list[str]:
    return ["mapper", "--connect", endpoint, "--shard-id", shard, "--mapper-config",
            str(config), "--store", str(tmp / f"{shard}.sqlite")]


def _counters(session, shard: str) -> dict[str, int]:
    for health in MapClient(session).health("mapper"):
        if health.instance_id == shard:
            return dict(health.counters)
    return {}


def _ask(session, text: str, memory: str, top_k: int) -> wire.ScoreReply:
    request = wire.TextQueryRequest(text, memory=memory, top_k=top_k, include_heatmap=True)
    for reply in session.get(wire.Keys().query(), payload=wire.encode(request), timeout=10.0):
        if reply.ok is not None:
            return wire.decode(reply.ok.payload.to_bytes(), wire.ScoreReply)
        raise AssertionError(reply.err.payload.to_string())
    raise AssertionError("no answer from the query service")


def _coverage(http_port: int, text: str = "a chair") -> dict:
    with httpx.Client(base_url=f"http://127.0.0.1:{http_port}", timeout=30) as http:
        answer = http.post("/api/v1/query", json={"text": text, "memory": "stm", "top_k": 3,
                                                  "include_heatmap": True})
    assert answer.status_code == 200, answer.text
    return answer.json()


def _wait_unflagged(http_port: int, timeout_s: float = 20.0) -> None:
    """Until the answers hold every shard's part again (a returning shard counts once its
    token has held for `rejoin_hold_s`)."""
    deadline = time.monotonic() + timeout_s
    while (shards := _coverage(http_port)["shards"])["gone_shards"] or shards["partial"]:
        assert time.monotonic() < deadline, shards
        time.sleep(0.3)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory):
    tmp = tmp_path_factory.mktemp("shards")
    processes = Processes(tmp)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    http_port = free_port()
    config = _mapper_config(tmp)
    try:
        processes.spawn("router", "router", "--listen", endpoint)
        processes.spawn("encoder", "encoder", "--connect", endpoint, "--encoder", "oracle")
        processes.spawn("whole", "mapper", "--connect", endpoint, "--store",
                        str(tmp / "whole.sqlite"))
        for shard in SHARDS:
            processes.spawn(f"shard-{shard}", *_shard_argv(endpoint, shard, tmp, config))
        processes.spawn("query", "query", "--connect", endpoint, "--http",
                        f"127.0.0.1:{http_port}", "--shards", ",".join(SHARDS),
                        "--shards-config", str(config),
                        "--upstream-timeout-s", str(DEADLINE_S))
        with open_session(ZenohFlags(connect=(endpoint,))) as session:
            deadline = time.monotonic() + STARTUP_TIMEOUT_S
            while True:
                alive = [s for s in SHARDS
                         if list(session.liveliness().get(wire.Keys().shard_alive(s),
                                                          timeout=1.0))]
                if len(alive) == 3 and all(MapClient(session).alive().values()):
                    break
                processes.check_running()
                assert time.monotonic() < deadline, processes.logs()
                time.sleep(0.3)
            wait_port(http_port, STARTUP_TIMEOUT_S)
            processes.spawn("bridge", "bridge", "--connect", endpoint, "--source",
                            "sim:small-clean", "--rover-id", "rover0", "--speed", "max")
            assert processes.wait("bridge", 300) == 0, processes.logs()
            # Every mapper fuses every frame (each acknowledges; wait for the slowest).
            deadline = time.monotonic() + 60
            while True:
                fused = {s: _counters(session, s).get("frames_fused", -1)
                         for s in ("mapper", *SHARDS)}
                stats = MapClient(session).stats()
                sent = sum(r.frames_fused for r in stats.rovers)
                if len(set(fused.values())) == 1 and fused["mapper"] == sent > 0:
                    break
                assert time.monotonic() < deadline, (fused, sent, processes.logs())
                time.sleep(0.5)
            yield endpoint, http_port, processes, session, tmp, config
    finally:
        processes.stop()


def test_every_shard_fused_every_frame_and_holds_its_part(stack):
    session = stack[3]
    whole = _counters(session, "mapper")
    parts = [_counters(session, s) for s in SHARDS]
    assert whole["frames_fused"] > 20
    assert all(p["frames_fused"] == whole["frames_fused"] for p in parts)
    assert all(p.get("drop.queue_full", 0) == 0 for p in [whole, *parts])
    assert sum(p["cells_stm"] for p in parts) == whole["cells_stm"]
    assert sum(p["cells_ltm"] for p in parts) == whole["cells_ltm"]
    assert all(p["shard.points_kept"] > 0 and p["shard.points_left"] > 0 for p in parts)


@pytest.mark.parametrize("memory", ["stm", "ltm", "fused"])
def test_three_shards_answer_as_one_mapper(stack, memory):
    session = stack[3]
    client = MapClient(session)
    _, vectors = client.embed_text(list(TEXTS))
    found = 0
    for text, vector in zip(TEXTS, vectors, strict=True):
        want = client.score(vector, memory=memory, top_k=5, include_heatmap=True)
        got = _ask(session, text, memory, 5)
        assert [(t.x_m, t.y_m) for t in got.targets] == [(t.x_m, t.y_m) for t in want.targets]
        np.testing.assert_allclose([(t.score, t.confidence) for t in got.targets],
                                   [(t.score, t.confidence) for t in want.targets],
                                   rtol=0, atol=1e-6)
        assert got.cells_scored == want.cells_scored
        found += bool(want.targets)
        if want.heatmap is None:
            assert got.heatmap is None
            continue
        assert got.heatmap.origin_m == pytest.approx(want.heatmap.origin_m)
        np.testing.assert_allclose(got.heatmap.array(), want.heatmap.array(), rtol=0,
                                   atol=1e-6, equal_nan=True)
    assert found >= 2
    # Every answer's targets took their directions from their shards (the third phase).
    query = next(dict(h.counters) for h in MapClient(session).health("query"))
    assert query["shards.directions_short"] == 0 and query["shards.candidates_not_theirs"] == 0
    assert query["shards.region_mismatch"] == 0


def _correct_and_compare(stack, pose: np.ndarray, stamp_s: float) -> int:
    """Publish a correction of all of rover0's evidence to `pose`, wait until every mapper
    applied it and every shard's outbox is empty, then compare the shards' cells and merged
    answers with the whole mapper's; returns the cells the shards received."""
    session = stack[3]
    client = MapClient(session)
    before = {n: _counters(session, n) for n in ("mapper", *SHARDS)}
    correction = wire.MapCorrection(rover_id="rover0", stamp_s=stamp_s, map_T_odom=pose)
    session.put(wire.Keys().correction("rover0"), wire.encode(correction))
    deadline = time.monotonic() + 60
    while True:
        counters = {n: _counters(session, n) for n in ("mapper", *SHARDS)}
        applied = all(counters[n].get("corrections", 0) > before[n].get("corrections", 0)
                      for n in counters)
        if applied and sum(counters[n]["migrations_pending"] for n in SHARDS) == 0:
            break
        assert time.monotonic() < deadline, (counters, stack[2].logs())
        time.sleep(0.2)
    received, sent = (sum(counters[n][f"shard.migrated_cells_{way}"]
                          - before[n].get(f"shard.migrated_cells_{way}", 0) for n in SHARDS)
                      for way in ("in", "out"))
    assert received > 0 and received == sent
    assert sum(counters[n]["shard.migrations_duplicate"] for n in SHARDS) == 0
    assert sum(counters[n]["cells_stm"] for n in SHARDS) == counters["mapper"]["cells_stm"]
    assert sum(counters[n]["cells_ltm"] for n in SHARDS) == counters["mapper"]["cells_ltm"]
    _, vectors = client.embed_text(list(TEXTS))
    found = 0
    for text, vector in zip(TEXTS, vectors, strict=True):
        for memory in ("stm", "fused"):
            want = client.score(vector, memory=memory, top_k=5, include_heatmap=True)
            got = _ask(session, text, memory, 5)
            assert [(t.x_m, t.y_m) for t in got.targets] == \
                [(t.x_m, t.y_m) for t in want.targets]
            np.testing.assert_allclose([(t.score, t.confidence) for t in got.targets],
                                       [(t.score, t.confidence) for t in want.targets],
                                       rtol=0, atol=1e-6)
            assert got.cells_scored == want.cells_scored
            found += bool(want.targets)
            if want.heatmap is not None:
                np.testing.assert_allclose(got.heatmap.array(), want.heatmap.array(), rtol=0,
                                           atol=1e-6, equal_nan=True)
    assert found >= 2
    assert not _coverage(stack[1])["shards"]["handover_regions"]
    return received


def test_a_correction_across_borders_migrates_and_the_answers_stay_the_one_mappers(stack):
    """A correction moves rover0's evidence 2.3 m east, 1.1 m north and 5 degrees: every
    mapper applies it, each shard hands the cells that left its regions over to their owners
    (Zenoh gets, committed by the receiver before it acknowledges), and once every outbox is
    empty the shards hold the whole map's cells between them and answer as it does. A second
    correction puts rover0 back where its bridge placed it (the identity, sim rover 0): the
    cells migrate back, and the map is again the one the later tests expect."""
    rover = next(r for r in MapClient(stack[3]).stats().rovers if r.rover_id == "rover0")
    c, s = np.cos(np.radians(5.0)), np.sin(np.radians(5.0))
    moved = np.array([[c, -s, 0, 2.3], [s, c, 0, 1.1], [0, 0, 1, 0], [0, 0, 0, 1]])
    there = _correct_and_compare(stack, moved, rover.last_stamp_s + 1.0)
    back = _correct_and_compare(stack, np.eye(4), rover.last_stamp_s + 2.0)
    print(f"migrated {there} cells between the shards, and {back} back")


def test_a_killed_shard_makes_the_answer_partial_within_the_deadline(stack):
    http_port, processes = stack[1], stack[2]
    body = {"text": "a chair", "memory": "stm", "top_k": 3}
    with httpx.Client(base_url=f"http://127.0.0.1:{http_port}", timeout=30) as http:
        whole = http.post("/api/v1/query", json=body).json()
        assert whole["shards"] == {"partial": False, "shards_answered": list(SHARDS),
                                   "missing_shards": [], "missing_regions": [],
                                   "gone_shards": [], "taken_regions": [],
                                   "handover_regions": []}
        processes.running["shard-b"].kill()
        processes.running["shard-b"].wait()
        killed = time.monotonic()
        while True:
            started = time.monotonic()
            answer = http.post("/api/v1/query", json=body)
            elapsed = time.monotonic() - started
            assert answer.status_code == 200, answer.text
            assert elapsed < DEADLINE_S + 1.0
            shards = answer.json()["shards"]
            assert shards["shards_answered"] == ["a", "c"]
            if not shards["gone_shards"]:  # b's token not seen gone yet: b is missing
                assert shards["partial"] and shards["missing_shards"] == ["b"]
                assert shards["missing_regions"]
            else:  # gone: a and c answer for b's regions, flagged taken
                break
            assert time.monotonic() - killed < DEADLINE_S, shards
    assert not shards["partial"] and shards["gone_shards"] == ["b"]
    assert shards["taken_regions"] and not shards["missing_regions"]
    # The stream has ended: the takers fused nothing of b's regions since.
    assert answer.json()["cells_scored"] < whole["cells_scored"]


def test_a_shard_restarts_from_its_store_and_answers_as_before(stack):
    """Shard b (killed above, after the stream ended: its store has every frame) restores its
    map file and the merged answers are the whole mapper's again."""
    endpoint, _, processes, session, tmp, config = stack
    if processes.running["shard-b"].poll() is None:  # run alone: kill it here
        processes.running["shard-b"].kill()
        processes.running["shard-b"].wait()
    processes.spawn("shard-b", *_shard_argv(endpoint, "b", tmp, config))
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while not list(session.liveliness().get(wire.Keys().shard_alive("b"), timeout=1.0)):
        processes.check_running("router", "encoder", "whole", "query", "shard-b")
        assert time.monotonic() < deadline, processes.logs()
        time.sleep(0.3)
    whole = _counters(session, "mapper")
    parts = [_counters(session, s) for s in SHARDS]
    assert sum(p["cells_stm"] for p in parts) == whole["cells_stm"]
    assert sum(p["cells_ltm"] for p in parts) == whole["cells_ltm"]
    assert parts[1]["frames_fused"] == 0 and parts[1]["restored_stamp_ms.rover0"] > 0
    _wait_unflagged(stack[1])
    client = MapClient(session)
    _, vectors = client.embed_text(list(TEXTS))
    for text, vector in zip(TEXTS, vectors, strict=True):
        want = client.score(vector, memory="fused", top_k=5, include_heatmap=True)
        got = _ask(session, text, "fused", 5)
        assert [(t.x_m, t.y_m) for t in got.targets] == [(t.x_m, t.y_m) for t in want.targets]


def test_a_shard_killed_under_a_stream_loses_no_frame_and_doubles_none(stack):
    """A second rover streams (in real time); shard c is SIGKILLed in the middle and restarted
    from its file while the stream goes on. The frames of its last commit interval and of its
    time down come back from the bridge's and the encoder's caches: it fuses every frame of
    rover1 the whole mapper fused, none twice, and counts none missed; its map file then
    holds, bit for bit, the whole map's cells in its regions, as shard a's (never killed)
    does."""
    from crossmaps.bench.shards import cells_unlike_whole

    endpoint, _, processes, session, tmp, config = stack
    processes.spawn("bridge1", "bridge", "--connect", endpoint, "--source", "sim:small-clean",
                    "--source-option", "rover_index=1", "--source-option", "rover_count=2",
                    "--rover-id", "rover1", "--speed", "1")  # 47 s: c is back before its end
    deadline = time.monotonic() + 120
    while _counters(session, "mapper").get("rover_frames.rover1", 0) < 20:
        assert time.monotonic() < deadline and processes.running["bridge1"].poll() is None, \
            processes.logs()
        time.sleep(0.1)
    processes.running["shard-c"].kill()
    processes.running["shard-c"].wait()
    killed = time.monotonic()
    killed_at = _counters(session, "mapper")["rover_frames.rover1"]
    # Within the deadline c's regions are answered by a and b, flagged taken; with the rover
    # still streaming, they hold cells there fused since (c's regions by the one rule).
    ownership = Ownership(SHARDS, MappingConfig().fusion.chunk_cells)  # region_chunks 1
    while not (coverage := _coverage(stack[1]))["shards"]["gone_shards"]:
        assert time.monotonic() - killed < DEADLINE_S, coverage["shards"]
    taken_after_s = time.monotonic() - killed
    assert coverage["shards"]["gone_shards"] == ["c"] and coverage["shards"]["taken_regions"]
    assert all(ownership.owner(tuple(r)) == "c" for r in coverage["shards"]["taken_regions"])
    while True:  # what the takers fused there since (at most 3 s more: c's history holds
        heat = _coverage(stack[1])["heatmap"]  # 12.8 s of its time down and start-up)
        values = np.array(heat["values"], dtype=float)
        rows, cols = np.nonzero(~np.isnan(values))
        corner = np.round(np.asarray(heat["origin_m"]) / heat["resolution_m"]).astype(int)
        in_c = ownership.mask(np.stack([corner[0] + cols, corner[1] + rows], axis=1), "c")
        if in_c.any() or time.monotonic() - killed > 3.0:
            break
        time.sleep(0.2)
    print(f"c's regions answered by a and b {taken_after_s:.2f} s after its SIGKILL; "
          f"{int(in_c.sum())} cells there {time.monotonic() - killed:.1f} s after it")
    assert in_c.any()  # fused since by the takers, the one shard down
    processes.spawn("shard-c", *_shard_argv(endpoint, "c", tmp, config))
    assert processes.wait("bridge1", 300) == 0, processes.logs()
    deadline = time.monotonic() + 60
    while True:
        whole, shard = _counters(session, "mapper"), _counters(session, "c")
        frames = whole.get("rover_frames.rover1", 0)
        if frames > killed_at and shard.get("rover_frames.rover1") == frames \
                and shard.get("queue", 1) == 0:
            break
        assert time.monotonic() < deadline, (whole, shard, processes.logs())
        time.sleep(0.5)
    restored = shard["restored_stamp_ms.rover1"] / 1e3
    assert shard["frames_fused"] > 0 and shard["shard.frames_held"] > 0, shard  # replayed
    assert shard["shard.frames_missed"] == 0, shard
    assert shard.get("drop.queue_full", 0) == 0 and shard["rover_frames.rover0"] == \
        whole["rover_frames.rover0"], shard
    print(f"rover1: {frames} frames, killed at {killed_at}, file up to {restored:.1f} s; "
          f"shard c fused {shard['frames_fused']} after its restart, skipped "
          f"{shard['shard.frames_held']} its file held")
    # c back: a and b dropped what they took, and the answers are the whole mapper's again.
    _wait_unflagged(stack[1])
    takers = [_counters(session, s) for s in ("a", "b")]
    assert all(t["shard.departures"] >= 1 and t["shard.returns"] >= 1 for t in takers)
    assert all(t["shard.taken_cells_dropped"] > 0 for t in takers), takers
    print("dropped by the takers:", [t["shard.taken_cells_dropped"] for t in takers])
    client = MapClient(session)
    _, vectors = client.embed_text(list(TEXTS))
    for text, vector in zip(TEXTS, vectors, strict=True):
        want = client.score(vector, memory="fused", top_k=5)
        got = _ask(session, text, "fused", 5)
        assert [(t.x_m, t.y_m) for t in got.targets] == [(t.x_m, t.y_m) for t in want.targets]
        assert got.cells_scored == want.cells_scored
    for name in ("shard-c", "shard-a", "whole"):  # they commit as they stop
        processes.stop(name)
    mapping = MappingConfig()
    for shard_id in ("a", "c"):
        cells, unlike = cells_unlike_whole(tmp / f"{shard_id}.sqlite", tmp / "whole.sqlite",
                                           mapping)
        assert cells > 0 and unlike == 0, (shard_id, cells, unlike)
