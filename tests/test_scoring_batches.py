"""The mapper's scorer thread: how score requests are gathered into batches.

The scorer runs alone here (no Zenoh session): `_score_batch` is replaced by a recorder, and
the test plays the clients by putting requests on the scorer's queue. The last test asks over
real Zenoh sessions on 127.0.0.1.
"""

import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from crossmaps.services.mapper import node as mapper_node
from crossmaps.services.mapper.config import MapperConfig
from crossmaps.services.mapper.node import MapperNode
from crossmaps.shared.client import MapClient, ServiceError
from crossmaps.shared.transport import ZenohFlags, open_session
from crossmaps.tools.procs import free_port

WAIT_S = 10.0
"""How long a test waits for the scorer: far longer than any batch should take."""


class Recorder:
    """Stands in for `_score_batch`: records each batch, runs a hook, signals; sends nothing."""

    def __init__(self) -> None:
        self.batches: queue.Queue[list[object]] = queue.Queue()
        self.hooks: list = []

    def __call__(self, batch: list[object], executor: object = None) -> list:
        if self.hooks:
            self.hooks.pop(0)()
        self.batches.put(list(batch))
        return []

    def next(self) -> list[object]:
        return self.batches.get(timeout=WAIT_S)


@pytest.fixture
def scorer(monkeypatch: pytest.MonkeyPatch):
    # A long gathering window, so that a batch formed early shows it did not wait for it.
    monkeypatch.setattr(mapper_node, "SCORE_GATHER_S", 30.0)
    node = MapperNode(None, MapperConfig())  # type: ignore[arg-type]  # no session needed
    recorder = Recorder()
    node._score_batch = recorder  # type: ignore[method-assign]
    yield node, recorder
    node._stop.set()
    for _ in range(mapper_node.SCORE_BATCH):  # fill a batch that may be gathering
        node._score_queue.put(None)
    node._scorer.join(WAIT_S)
    assert not node._scorer.is_alive()


def test_a_lone_client_never_waits(scorer) -> None:
    node, recorder = scorer
    node._scorer.start()
    for i in range(3):
        node._score_queue.put(i)
        assert recorder.next() == [i]


def test_a_batch_waits_for_the_clients_in_flight(scorer) -> None:
    node, recorder = scorer
    for i in range(3):  # three clients asked at once
        node._score_queue.put(i)
    # While their batch is scored, two more clients queue: five are in flight.
    recorder.hooks.append(lambda: [node._score_queue.put(i) for i in (3, 4)])
    node._scorer.start()
    assert recorder.next() == [0, 1, 2]
    # The queued two start the next batch, which waits for the first three to come back.
    for i in (5, 6, 7):
        threading.Timer(0.05 * (i - 4), node._score_queue.put, (i,)).start()
    assert recorder.next() == [3, 4, 5, 6, 7]
    # Five in flight and none queued: a batch still gathers five.
    for i in range(8, 13):
        threading.Timer(0.05 * (i - 7), node._score_queue.put, (i,)).start()
    assert recorder.next() == list(range(8, 13))


def test_a_batch_takes_at_most_score_batch(scorer) -> None:
    node, recorder = scorer
    cap = mapper_node.SCORE_BATCH
    for i in range(cap + 3):
        node._score_queue.put(i)
    node._scorer.start()
    assert recorder.next() == list(range(cap))
    # The first batch's clients come back: the next batch is full again, not larger.
    for i in range(cap + 3, 2 * cap + 3):
        node._score_queue.put(i)
    assert recorder.next() == list(range(cap, 2 * cap))


def test_questions_queued_when_the_mapper_closes_hear_so_at_once() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"

    def slow_batch(batch: list, executor: object = None) -> list:
        time.sleep(1.0)  # a long pass: the next questions queue meanwhile
        return [lambda q=q: q.reply_err("scored") for q in batch]

    with open_session(ZenohFlags(connect=(), listen=(endpoint,), mode="peer")) as server, \
            open_session(ZenohFlags(connect=(endpoint,))) as session:
        node = MapperNode(server, MapperConfig())
        node._score_batch = slow_batch  # type: ignore[method-assign]
        node.start()
        client = MapClient(session, timeout_s=10.0)

        def error_of(_: int) -> str:
            try:
                client.score(np.ones(8, np.float32), memory="ltm")
            except ServiceError as exc:
                return str(exc)
            return "answered"

        with ThreadPoolExecutor(3) as pool:
            scored = pool.submit(error_of, 0)
            time.sleep(0.3)
            queued = [pool.submit(error_of, i) for i in (1, 2)]
            time.sleep(0.3)
            started = time.monotonic()
            node.close()  # waits for the pass in progress, then refuses the rest
            outcomes = [future.result() for future in queued]
            waited_s = time.monotonic() - started
            assert "scored" in scored.result(), "the pass in progress still answers"
    assert all("unavailable: the mapper is closing" in o for o in outcomes), outcomes
    assert waited_s < 5.0, "refused at close, not left to time out"


def _answers(prune_from_cells: int | None, requests: list) -> tuple[list, int]:
    """The mapper's replies to `requests` on one random map, where questions for targets
    alone take the pruned pass from `prune_from_cells` stored cells, and how many did."""
    from crossmaps.services.mapper.fleet import FleetMap
    from tests.helpers import random_frame, small_config

    config = small_config().replace(query={"pruned_targets_min_cells": prune_from_cells})
    node = MapperNode(None, MapperConfig())  # type: ignore[arg-type]  # no session needed
    node.fleet = FleetMap(config, 16)
    rng = np.random.default_rng(21)
    for i in range(5):
        node.fleet.integrate("a", float(i), *random_frame(rng, config, 16))
    calls = []
    pruned_targets = node.fleet.pruned_targets
    node.fleet.pruned_targets = lambda *a, **k: calls.append(a) or pruned_targets(*a, **k)
    return list(node.score_many(requests)), len(calls)


@pytest.mark.parametrize("memory", ["stm", "fused"])
def test_a_big_maps_questions_for_targets_alone_take_the_pruned_pass(memory) -> None:
    """From `pruned_targets_min_cells`, targets alone come from the pruned pass, identical to
    the full pass's; heatmaps and regions keep the full pass, and a
    mixed batch answers in request order. The fused memory always takes the full pass."""
    from crossmaps.shared import wire

    rng = np.random.default_rng(3)
    questions = [wire.ScoreRequest.build(rng.normal(size=16), memory=memory, top_k=k)
                 for k in (1, 3, 5)]
    drawn = wire.ScoreRequest.build(rng.normal(size=16), memory=memory, include_heatmap=True)
    batch = [questions[0], drawn, questions[1]]
    (full, none), (pruned, taken) = _answers(None, batch), _answers(1, batch)
    assert (none, taken) == (0, 2 if memory == "stm" else 0)
    for a, b in zip(full, pruned, strict=True):
        assert a.targets == b.targets and a.targets
    assert pruned[1].heatmap is not None and pruned[1].cells_scored == full[1].cells_scored
    # More than PRUNED_BATCH_MAX such questions: one full pass for all.
    many, taken = _answers(1, questions)
    assert taken == 0
    assert [r.targets for r in many] == [r.targets for r in _answers(None, questions)[0]]


def test_an_idle_scorer_makes_the_pruned_pass_bounds(monkeypatch) -> None:
    """Each idle tick makes BOUND_WARM_CHUNKS bounds until none is left, then looks again
    only every tenth tick; a question then takes the pruned pass."""
    from crossmaps.services.mapper.fleet import FleetMap
    from tests.helpers import random_frame, small_config

    monkeypatch.setattr(mapper_node, "BOUND_WARM_CHUNKS", 1)
    config = small_config().replace(query={"pruned_targets_min_cells": 1})
    node = MapperNode(None, MapperConfig())  # type: ignore[arg-type]  # no session needed
    node.fleet = FleetMap(config, 16)
    rng = np.random.default_rng(2)
    for i in range(3):
        node.fleet.integrate("a", float(i), *random_frame(rng, config, 16))
    stm = node.fleet._bound_indexes["stm"]
    chunks = [c for p in node.fleet.placed_layers("stm") for c in p.layer if c.size]
    for made in range(1, len(chunks) + 1):
        node._warm_bounds()
        assert stm.built == made
    node._warm_bounds()  # nothing left: the next ten ticks skip
    assert node._idle_ticks_to_skip == 10 and stm.built == len(chunks)
    assert node.fleet.prunes("stm")
