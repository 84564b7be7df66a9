"""The encoder's text queryable: questions that arrive while the model is busy share one call.

Real Zenoh sessions on 127.0.0.1 (a listening peer and a client); the embedder is a stand-in
that records each call, so the batching is seen directly.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from crossmaps.services.encoder.embedder import Embedder
from crossmaps.services.encoder.node import EncoderConfig, EncoderNode
from crossmaps.shared import wire
from crossmaps.shared.client import MapClient, ServiceError
from crossmaps.shared.transport import ZenohFlags, open_session
from crossmaps.tools.procs import free_port

DIM = 8


class SlowTextEmbedder(Embedder):
    """Each text -> a unit vector from its length; each call takes `call_s` and is recorded."""

    def __init__(self, call_s: float) -> None:
        self.call_s = call_s
        self.calls: list[list[str]] = []
        self._busy = threading.Lock()

    @property
    def dim(self) -> int:
        return DIM

    @property
    def model_id(self) -> str:
        return "slow-text"

    def embed_tiles(self, frames: list, layout: object) -> list[np.ndarray]:
        raise NotImplementedError("a text-only stand-in")

    def embed_text(self, texts: list[str]) -> np.ndarray:
        assert self._busy.acquire(blocking=False), "the model is called by one thread at a time"
        try:
            self.calls.append(list(texts))
            time.sleep(self.call_s)
            out = np.zeros((len(texts), DIM), np.float32)
            out[np.arange(len(texts)), [len(t) % DIM for t in texts]] = 1.0
            return out
        finally:
            self._busy.release()


def test_concurrent_questions_share_a_call_and_each_gets_its_own_answer() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    embedder = SlowTextEmbedder(call_s=0.2)
    texts = [f"a thing{'s' * i}" for i in range(12)]
    with open_session(ZenohFlags(connect=(), listen=(endpoint,), mode="peer")) as server, \
            EncoderNode(server, embedder, EncoderConfig(encoder_id="enc-text-test")) as node, \
            open_session(ZenohFlags(connect=(endpoint,))) as session:
        client = MapClient(session, timeout_s=10.0)
        assert client.embed_text(["warm up"])[1].shape == (1, DIM)  # a lone question
        with ThreadPoolExecutor(len(texts)) as pool:
            answers = list(pool.map(lambda t: client.embed_text([t]), texts))
        # A bad request is answered with its error at once, and the worker goes on.
        replies = list(session.get(wire.Keys().encoder_text(), payload=b"\x00garbage",
                                   timeout=5.0))
        assert replies and replies[0].err is not None
        assert client.embed_text(["after"])[1].shape == (1, DIM)
        counters = node.counters()
    for text, (model_id, vectors) in zip(texts, answers, strict=True):
        assert model_id == "slow-text"
        assert vectors.shape == (1, DIM) and vectors[0, len(text) % DIM] == 1.0
    # The first of the concurrent questions finds the model idle; the rest queue behind it and
    # share the next call (or two, if the pool's threads were slow to start).
    assert len(embedder.calls) <= 1 + 3 + 1
    assert max(len(call) for call in embedder.calls) >= 4
    assert counters["texts_embedded"] == len(texts) + 2
    assert counters["text_batches"] == len(embedder.calls)
    assert counters["drop.msgpack"] == 1, "the garbage is counted by why it was refused"


def test_a_failing_model_answers_every_waiting_question_with_an_error() -> None:
    class Broken(SlowTextEmbedder):
        def embed_text(self, texts: list[str]) -> np.ndarray:
            super().embed_text(texts)
            raise RuntimeError("out of memory")

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(ZenohFlags(connect=(), listen=(endpoint,), mode="peer")) as server, \
            EncoderNode(server, Broken(call_s=0.1), EncoderConfig(encoder_id="enc-broken")), \
            open_session(ZenohFlags(connect=(endpoint,))) as session:
        client = MapClient(session, timeout_s=10.0)
        with ThreadPoolExecutor(4) as pool:
            outcomes = list(pool.map(lambda t: _error_of(client, t), ["a", "b", "c", "d"]))
    assert all(outcome is not None and "internal: RuntimeError" in outcome
               for outcome in outcomes), outcomes


def test_questions_queued_when_the_encoder_closes_hear_so_at_once() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(ZenohFlags(connect=(), listen=(endpoint,), mode="peer")) as server, \
            open_session(ZenohFlags(connect=(endpoint,))) as session:
        node = EncoderNode(server, SlowTextEmbedder(call_s=1.0),
                           EncoderConfig(encoder_id="enc-closing")).start()
        client = MapClient(session, timeout_s=10.0)
        with ThreadPoolExecutor(3) as pool:
            busy = pool.submit(client.embed_text, ["keeps the model busy"])
            time.sleep(0.3)
            queued = [pool.submit(_error_of, client, text) for text in ("b", "c")]
            time.sleep(0.3)
            started = time.monotonic()
            node.close()  # waits for the model's call, then refuses the rest
            outcomes = [future.result() for future in queued]
            waited_s = time.monotonic() - started
            assert busy.result()[1].shape == (1, DIM), "the call in progress still answers"
    assert all(o is not None and "unavailable: the encoder is closing" in o for o in outcomes), \
        outcomes
    assert waited_s < 5.0, "refused at close, not left to time out"


def _error_of(client: MapClient, text: str) -> str | None:
    try:
        client.embed_text([text])
    except ServiceError as exc:
        return str(exc)
    return None

