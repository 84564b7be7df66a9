"""Views end to end: router, oracle encoder, mapper (with a map file) and rovers as processes,
the query service under uvicorn, all on 127.0.0.1; a view made over HTTP and over Zenoh,
followed as server-sent events and on its Zenoh key, kept across restarts of both services."""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import zenoh.ext as zext

from crossmaps.services.query.node import UpstreamError
from crossmaps.shared import wire
from crossmaps.shared.transport import ZenohFlags, open_session
from crossmaps.tools.procs import free_port
from tests.conftest import STARTUP_TIMEOUT_S, Processes
from tests.test_query_service import LiveServer, _settings

CHAIR_M = (2.4, 2.6)
"""small-clean's chair (its `[[objects]]`)."""
WAIT_S = 60.0


class Events:
    """A server-sent-event client on a thread: each event's (fields, receive wall time) on a
    queue, comments counted."""

    def __init__(self, url: str, headers: dict[str, str] | None = None) -> None:
        self.url, self.headers = url, headers or {}
        self.events: queue.Queue[tuple[dict[str, str], float]] = queue.Queue()
        self.comments = 0
        self.status: int | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Events:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)

    def _run(self) -> None:
        with httpx.Client(timeout=httpx.Timeout(5.0, read=None)) as client, \
                client.stream("GET", self.url, headers=self.headers) as response:
            self.status = response.status_code
            fields: dict[str, str] = {}
            for line in response.iter_lines():
                if self._stop.is_set():
                    return
                if line.startswith(":"):
                    self.comments += 1
                elif not line:
                    if "data" in fields:
                        self.events.put((fields, time.time()))
                    fields = {}
                else:
                    name, _, value = line.partition(":")
                    fields[name] = value.removeprefix(" ")

    def next(self, timeout_s: float = WAIT_S) -> dict:
        fields, _ = self.events.get(timeout=timeout_s)
        assert fields["event"] == "answer"
        data = json.loads(fields["data"])
        assert fields["id"] == str(data["seq"])
        return data

    def drain(self, quiet_s: float) -> list[dict]:
        """Every event until none came for `quiet_s`."""
        out = []
        while True:
            try:
                out.append(self.next(quiet_s))
            except queue.Empty:
                return out


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Processes, str, Path]]:
    processes = Processes(tmp_path_factory.mktemp("views"))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    store = processes.log_dir / "map.sqlite"
    try:
        processes.spawn("router", "router", "--listen", endpoint)
        processes.spawn("encoder", "encoder", "--connect", endpoint, "--encoder", "oracle")
        processes.spawn("mapper", "mapper", "--connect", endpoint, "--store", str(store))
        yield processes, endpoint, store
    finally:
        processes.stop()


@pytest.fixture(scope="module")
def server(stack) -> Iterator[LiveServer]:
    _, endpoint, _ = stack
    with LiveServer(_settings(endpoint, events_keepalive_s=0.5)) as live:
        _ready(live)
        yield live


def _ready(live: LiveServer) -> None:
    """Until the mapper and an encoder answer (their tokens come before their queryables)."""
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while True:
        try:
            if all(live.service.readiness().values()):
                live.service.embed("a chair")
                live.service.stats()
                return
        except UpstreamError:
            pass
        assert time.monotonic() < deadline, "the services did not come up"
        time.sleep(0.2)


def _chair_error_m(data: dict) -> float:
    targets = data["answers"][0]["targets"]
    return math.dist((targets[0]["x_m"], targets[0]["y_m"]), CHAIR_M) if targets else math.inf


def test_a_view_is_pushed_as_the_map_changes_and_only_then(stack, server) -> None:
    processes, endpoint, _ = stack
    with httpx.Client(base_url=server.url, timeout=30.0) as http:
        made = http.post("/api/v1/views", json={
            "texts": ["a chair"], "memory": "stm", "top_k": 2, "min_interval_s": 0.2})
        assert made.status_code == 201, made.text
        view_id = made.json()["id"]
        assert made.json()["seq"] == 0 and made.json()["intent"] == "inspect"
        with Events(f"{server.url}/api/v1/views/{view_id}/events") as events:
            first = events.next(10.0)  # the current answer, at once: the map is empty
            assert events.status == 200
            assert first == {"view": view_id, "seq": 1, "stamp_s": None,
                             "answers": [{"text": "a chair", "targets": []}]}
            processes.spawn("bridge0", "bridge", "--connect", endpoint, "--source",
                            "sim:small-clean", "--speed", "max", "--rover-id", "rover0")
            assert processes.wait("bridge0", STARTUP_TIMEOUT_S) == 0
            pushed = events.drain(quiet_s=3.0)
            assert len(pushed) >= 2, pushed
            seqs = [e["seq"] for e in pushed]
            assert seqs == list(range(2, 2 + len(seqs)))  # every answer, in order
            # The last event answers the question: the chair, within a cell's diagonal
            # and a half-target of it.
            assert _chair_error_m(pushed[-1]) < 0.35, pushed[-1]
            # Nothing changes now: keep-alive comments, no event.
            comments = events.comments
            assert events.drain(quiet_s=2.0) == []
            assert events.comments > comments
        listed = http.get("/api/v1/views").json()["views"]
        assert [v["id"] for v in listed] == [view_id]
        assert listed[0]["seq"] == seqs[-1]
        # Last-Event-ID resumes after what the client had: the current answer is not sent
        # again; one behind, it is.
        url = f"{server.url}/api/v1/views/{view_id}/events"
        with Events(url, {"Last-Event-ID": str(seqs[-1])}) as resumed:
            assert resumed.drain(quiet_s=1.5) == [] and resumed.comments > 0
        with Events(url, {"Last-Event-ID": str(seqs[-1] - 1)}) as behind:
            assert behind.next(10.0)["seq"] == seqs[-1]
        assert http.delete(f"/api/v1/views/{view_id}").status_code == 204
        assert http.get(f"/api/v1/views/{view_id}").status_code == 404
        assert http.delete(f"/api/v1/views/{view_id}").status_code == 404
        assert http.get(f"/api/v1/views/{view_id}/events").status_code == 404


@pytest.mark.parametrize(("body", "reason"), [
    ({"texts": []}, "an inspect view needs at least one text"),
    ({"texts": ["a chair"], "min_interval_s": 0}, "min_interval_s"),
    ({"texts": ["a chair"], "region": {"x_min_m": 1, "y_min_m": 0, "x_max_m": 0,
                                      "y_max_m": 1}}, "x_min_m < x_max_m"),
    ({"texts": ["a chair"], "intent": "wander"}, "intent"),
    ({"texts": ["a chair"], "lease_s": 0.5}, "lease_s"),
    ({"texts": ["a chair"] * 9}, "texts"),
    ({"texts": ["a chair"], "colour": "red"}, "colour"),
])
def test_a_bad_view_is_refused_with_its_reason(server, body, reason) -> None:
    with httpx.Client(base_url=server.url, timeout=30.0) as http:
        refused = http.post("/api/v1/views", json=body)
        assert refused.status_code == 422
        assert reason in json.dumps(refused.json()["detail"])


def test_views_survive_restarts_of_the_mapper_and_of_the_query_service(stack) -> None:
    processes, endpoint, store = stack
    with LiveServer(_settings(endpoint)) as live:
        _ready(live)
        with httpx.Client(base_url=live.url, timeout=30.0) as http:
            made = http.post("/api/v1/views", json={"texts": ["a table", "a plant"],
                                                    "memory": "fused", "top_k": 3,
                                                    "lease_s": 600})
            assert made.status_code == 201
            view_id = made.json()["id"]
            with Events(f"{live.url}/api/v1/views/{view_id}/events") as events:
                before = events.next(10.0)
    # The query service is gone; the mapper goes too, and comes back on its file.
    processes.stop("mapper")
    assert Path(str(store) + ".views.json").exists()
    processes.spawn("mapper", "mapper", "--connect", endpoint, "--store", str(store))
    with LiveServer(_settings(endpoint)) as live:
        _ready(live)
        with httpx.Client(base_url=live.url, timeout=30.0) as http:
            again = http.get(f"/api/v1/views/{view_id}")
            assert again.status_code == 200, again.text
            assert again.json()["texts"] == ["a table", "a plant"]
            with Events(f"{live.url}/api/v1/views/{view_id}/events") as events:
                after = events.next(20.0)
            # Answered again at once after the restart, numbered on from before.
            assert after["seq"] > before["seq"]
            assert [a["text"] for a in after["answers"]] == ["a table", "a plant"]
            assert http.delete(f"/api/v1/views/{view_id}").status_code == 204


def test_a_view_over_zenoh_gives_a_late_subscriber_the_last_answer(stack, server) -> None:
    _, endpoint, _ = stack
    keys = wire.Keys()
    with open_session(ZenohFlags(connect=(endpoint,))) as session:
        request = wire.ViewRequest(op="create", spec=wire.ViewSpec(
            texts=("a chair",), memory="fused", top_k=1, region_m=(0.0, 0.0, 6.0, 5.0),
            intent="inspect", min_interval_s=0.5, lease_s=60.0))
        replies = list(session.get(keys.views(), payload=wire.encode(request), timeout=20.0))
        assert replies and replies[0].ok is not None, replies[0].err.payload.to_string()
        view = wire.decode(replies[0].ok.payload.to_bytes(), wire.ViewReply).views[0]
        time.sleep(1.0)  # the first answer is out before we subscribe
        got: queue.Queue[wire.ViewAnswer] = queue.Queue()
        subscriber = zext.declare_advanced_subscriber(
            session, keys.view_answer(view.view_id),
            lambda s: got.put(wire.decode(s.payload.to_bytes(), wire.ViewAnswer)),
            history=zext.HistoryConfig(detect_late_publishers=True, max_samples=1))
        try:
            answer = got.get(timeout=10.0)
        finally:
            subscriber.undeclare()
        assert answer.view_id == view.view_id and answer.seq >= 1
        assert [a.text for a in answer.answers] == ["a chair"]
        # A bad request over Zenoh is refused with its reason.
        bad = wire.ViewRequest(op="get", view_id="nobody")
        reply = next(iter(session.get(keys.views(), payload=wire.encode(bad), timeout=10.0)))
        assert reply.ok is not None
        assert wire.decode(reply.ok.payload.to_bytes(), wire.ViewReply).views == ()
        junk = next(iter(session.get(keys.views(), payload=b"\x01", timeout=10.0)))
        assert junk.err is not None and junk.err.payload.to_string().startswith("msgpack")
        delete = wire.ViewRequest(op="delete", view_id=view.view_id)
        assert list(session.get(keys.views(), payload=wire.encode(delete), timeout=10.0))


def test_an_explorers_view_names_its_targets_reasons(stack, server) -> None:
    """After the first test's rover, the map has edges and weak places: the explorer's view
    (no text) answers at once with ranked targets, each with its reason."""
    with httpx.Client(base_url=server.url, timeout=30.0) as http:
        made = http.post("/api/v1/views", json={"intent": "explore", "top_k": 6,
                                                "memory": "stm"})
        assert made.status_code == 201, made.text
        view_id = made.json()["id"]
        with Events(f"{server.url}/api/v1/views/{view_id}/events") as events:
            first = events.next(10.0)
        assert first["answers"] == []
        explore = first["explore"]
        assert 1 <= len(explore) <= 6
        assert {t["reason"] for t in explore} <= {"frontier", "low_confidence", "single_view"}
        priorities = [t["priority"] for t in explore]
        assert priorities == sorted(priorities, reverse=True)
        assert http.delete(f"/api/v1/views/{view_id}").status_code == 204
