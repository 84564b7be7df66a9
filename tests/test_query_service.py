"""The query service: its parts on their own, then over HTTP and Zenoh in front of the real
pipeline (router, mapper, oracle encoder and two simulated rovers, each a process).

The HTTP server is a real uvicorn on 127.0.0.1 (a thread of this process, or a process of its
own for the token and SIGTERM test); nothing is mocked behind it.
"""

from __future__ import annotations

import base64
import concurrent.futures
import json
import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import httpx
import numpy as np
import pytest
import schemathesis
import yaml
import zenoh
from hypothesis import HealthCheck, given, settings

from crossmaps.services.query.app import _authorized, create_app
from crossmaps.services.query.config import QuerySettings, load_token, parse_http_address
from crossmaps.services.query.metrics import QueryMetrics
from crossmaps.services.query.node import QueryService, TextEmbeddingCache
from crossmaps.services.query.routes import (
    LEGEND_MIN_WIDTH_PX,
    LEGEND_PX,
    render_heatmap_png,
)
from crossmaps.services.query.schemas import QueryResponse
from crossmaps.services.query.tiles import cell_zoom
from crossmaps.shared import wire
from crossmaps.shared.calibration import load_calibration
from crossmaps.shared.client import MapClient
from crossmaps.shared.config import ConfigError
from crossmaps.shared.negatives import NEGATIVE_PHRASES, agreement
from crossmaps.shared.sim.scenario import load_scenario
from crossmaps.shared.sim.world import SimWorld
from crossmaps.shared.transport import ZenohFlags, open_session
from crossmaps.tools.procs import free_port

if TYPE_CHECKING:
    from tests.conftest import Pipeline

TOKEN = "s3cret-token-for-tests-0123456789"

# ------------------------------------------------------------------------------------ parts


def test_text_query_request_round_trip_and_refusals() -> None:
    for message in (wire.TextQueryRequest("a chair"),
                    wire.TextQueryRequest("une chaise ✓", memory="ltm", top_k=100,
                                          region_m=(-1.0, -2.0, 3.0, 4.0), include_heatmap=True),
                    wire.TextQueryRequest("x" * wire.MAX_TEXT_CHARS)):
        assert wire.decode(wire.encode(message), wire.TextQueryRequest) == message
    for bad, reason in (({"text": ""}, "range"), ({"text": "x" * 1001}, "range"),
                        ({"text": "a", "memory": "all"}, "range"),
                        ({"text": "a", "top_k": 0}, "range"),
                        ({"text": "a", "top_k": 101}, "range"),
                        ({"text": "a", "region_m": (1.0, 0.0, 0.0, 1.0)}, "range"),
                        ({"text": 5}, "type")):
        with pytest.raises(wire.WireError) as info:
            wire.TextQueryRequest(**bad)
        assert info.value.reason == reason, bad
    payload = wire.encode(wire.TextQueryRequest("a chair"))
    with pytest.raises(wire.WireError) as info:
        wire.decode(payload, wire.ScoreRequest)
    assert info.value.reason == "message_type"


def test_cache_is_lru_and_computes_once_for_concurrent_misses() -> None:
    calls: list[str] = []
    gate = threading.Event()

    def compute(text: str) -> np.ndarray:
        calls.append(text)
        gate.wait(5)
        return np.full(4, len(text), np.float32)

    cache = TextEmbeddingCache(capacity=2)
    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        futures = [pool.submit(cache.get, "same", compute) for _ in range(8)]
        time.sleep(0.2)
        gate.set()
        results = [f.result() for f in futures]
    assert calls == ["same"]
    assert sum(not hit for _, hit in results) == 1
    cache.get("b", compute)
    cache.get("same", compute)  # refreshes "same"
    cache.get("c", compute)  # evicts "b"
    assert cache.get("same", compute)[1] and not cache.get("b", compute)[1]

    def failing(text: str) -> np.ndarray:
        raise RuntimeError("encoder down")

    with pytest.raises(RuntimeError):
        cache.get("x", failing)
    assert not cache.get("x", compute)[1]  # a failure is not cached


def test_heatmap_png_is_north_up_and_transparent_where_unobserved() -> None:
    values = np.full((3, 4), np.nan, np.float32)
    values[0, 0] = -0.5  # south-west corner: lowest score
    values[2, 3] = 0.9  # north-east corner: highest score
    values[1, 1] = 0.2
    png, lo, hi = render_heatmap_png(wire.Heatmap.build((1.0, 2.0), 0.1, values))
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert image.shape == (3, 4, 4) and (lo, hi) == pytest.approx((-0.5, 0.9))
    alpha = image[..., 3]
    assert np.array_equal(alpha > 0, ~np.isnan(values)[::-1])
    viridis = cv2.applyColorMap(np.array([[0, 255]], np.uint8), cv2.COLORMAP_VIRIDIS)[0]
    assert np.array_equal(image[2, 0, :3], viridis[0])  # bottom-left of the image: south-west
    assert np.array_equal(image[0, 3, :3], viridis[1])  # top-right of the image: north-east


def test_heatmap_png_scale_and_legend() -> None:
    values = np.full((3, 4), np.nan, np.float32)
    values[0, 0], values[2, 3], values[1, 1] = -0.5, 0.9, 0.2
    heat = wire.Heatmap.build((1.0, 2.0), 0.1, values)
    plain = cv2.imdecode(np.frombuffer(render_heatmap_png(heat)[0], np.uint8),
                         cv2.IMREAD_UNCHANGED)
    png, lo, hi = render_heatmap_png(heat, scale=5)
    scaled = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert scaled.shape == (15, 20, 4) and (lo, hi) == pytest.approx((-0.5, 0.9))
    assert np.array_equal(scaled, np.repeat(np.repeat(plain, 5, axis=0), 5, axis=1))
    png, _, _ = render_heatmap_png(heat, scale=5, legend=True)
    legend = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    # The map keeps the top-left corner; the strip under it is as wide as its numbers need.
    assert legend.shape == (15 + LEGEND_PX, LEGEND_MIN_WIDTH_PX, 4)
    assert np.array_equal(legend[:15, :20], scaled) and not legend[:15, 20:].any()
    strip = legend[15:]
    assert (strip[..., 3] == 255).all()
    viridis = cv2.applyColorMap(np.array([[0, 255]], np.uint8), cv2.COLORMAP_VIRIDIS)[0]
    bar = strip[12, 12:LEGEND_MIN_WIDTH_PX - 12, :3]
    assert np.array_equal(bar[0], viridis[0]) and np.array_equal(bar[-1], viridis[1])
    assert (strip[24:40, :, :3] > 200).any()  # the numbers, drawn in light grey


def test_metrics_text_format() -> None:
    from prometheus_client.parser import text_string_to_metric_families

    metrics = QueryMetrics()
    metrics.queries.labels("ltm", "http", "200").inc()
    metrics.queries.labels("ltm", "http", "200").inc()
    metrics.latency.labels("ltm").observe(0.03)
    metrics.latency.labels("ltm").observe(20.0)
    body, content_type = metrics.render()
    assert content_type.startswith("text/plain; version=0.0.4")
    text = body.decode()
    assert "# TYPE crossmaps_query_latency_seconds histogram" in text
    samples = {(s.name, tuple(sorted(s.labels.items()))): s.value
               for family in text_string_to_metric_families(text) for s in family.samples}
    ltm = ("memory", "ltm")
    assert samples["crossmaps_query_queries_total", (
        ("interface", "http"), ltm, ("status", "200"))] == 2
    assert samples["crossmaps_query_latency_seconds_bucket", (("le", "0.025"), ltm)] == 0
    assert samples["crossmaps_query_latency_seconds_bucket", (("le", "0.05"), ltm)] == 1
    assert samples["crossmaps_query_latency_seconds_bucket", (("le", "+Inf"), ltm)] == 2
    assert samples["crossmaps_query_latency_seconds_count", (ltm,)] == 2
    assert samples["crossmaps_query_latency_seconds_sum", (ltm,)] == pytest.approx(20.03)
    assert not any(name.endswith("_created") for name, _ in samples)
    with pytest.raises(ValueError):
        metrics.queries.labels("ltm")
    body, content_type = metrics.render("application/openmetrics-text; version=1.0.0")
    assert content_type.startswith("application/openmetrics-text")
    assert body.decode().endswith("# EOF\n")


def test_token_file_and_authorization_header(tmp_path: Path) -> None:
    path = tmp_path / "token"
    path.write_text(TOKEN + "\n")
    path.chmod(0o600)
    assert load_token(path) == TOKEN
    for bad in ("", "short", "has space in the middle of it"):
        path.write_text(bad)
        with pytest.raises(ConfigError):
            load_token(path)
    with pytest.raises(ConfigError):
        load_token(tmp_path / "missing")
    basic = base64.b64encode(f"anyone:{TOKEN}".encode()).decode()
    assert _authorized(f"Bearer {TOKEN}", TOKEN) and _authorized(f"bearer {TOKEN}", TOKEN)
    assert _authorized(f"Basic {basic}", TOKEN)
    for header in (None, "", TOKEN, f"Bearer {TOKEN}x", f"Bearer {TOKEN[:-1]}", "Basic !!",
                   f"Token {TOKEN}", "Bearer \udcff"):
        assert not _authorized(header, TOKEN), header
    assert parse_http_address("0.0.0.0:8000") == ("0.0.0.0", 8000)
    assert parse_http_address("[::1]:80") == ("::1", 80)
    for bad in ("8000", "host:", "host:99999", ":80"):
        with pytest.raises(ConfigError):
            parse_http_address(bad)


DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
UNIT_HOSTS = {"router": "map-host", "mapper": "map-host", "query": "map-host",
              "encoder": "gpu-box", "bridge": "rover"}


def _env_file(path: Path) -> dict[str, str]:
    pairs = (line.split("=", 1) for line in path.read_text().splitlines()
             if line.strip() and not line.lstrip().startswith("#"))
    return {key.strip(): value.strip() for key, value in pairs}


def _exec_argv(unit: Path, env: dict[str, str]) -> list[str]:
    """ExecStart as systemd expands it: ${VAR} one word, $VAR split on white space, %d the
    credentials directory."""
    line = next(ln for ln in unit.read_text().splitlines() if ln.startswith("ExecStart="))
    argv: list[str] = []
    for word in line.removeprefix("ExecStart=").split():
        if word.startswith("${"):
            argv.append(env[word[2:-1]])
        elif word.startswith("$"):
            argv += env[word[1:]].split()
        else:
            argv.append(word.replace("%d", "/run/credentials/unit"))
    return argv


@pytest.mark.parametrize("service", sorted(UNIT_HOSTS))
def test_systemd_units_run_valid_commands(service: str) -> None:
    from crossmaps.cli import build_parser
    from crossmaps.services.query.main import build_parser as query_parser

    unit = DEPLOY / "systemd" / f"crossmaps-{service}.service"
    env = _env_file(DEPLOY / "hosts" / f"{UNIT_HOSTS[service]}.env")
    argv = _exec_argv(unit, env)
    assert argv[0] == "/opt/crossmaps/.venv/bin/crossmaps" and argv[1] == service
    args = (query_parser().parse_args(argv[2:]) if service == "query"
            else build_parser().parse_args(argv[1:]))
    if service == "router":
        assert args.listen == [env["CROSSMAPS_ROUTER_LISTEN"]]
        zenoh.Config.from_file(str(DEPLOY / "zenoh-router.json5"))
    else:
        assert args.connect == [env["CROSSMAPS_CONNECT"]]
    if service == "query":
        _, port = parse_http_address(args.http)
        targets = yaml.safe_load((DEPLOY / "prometheus.yml").read_text())[
            "scrape_configs"][0]["static_configs"][0]["targets"]
        assert args.token_file and targets == [f"map-host.lan:{port}"]
    if service == "mapper":
        from crossmaps.services.mapper.config import load_mapper_config

        assert set(load_mapper_config(DEPLOY / "hosts" / "mapper.toml").map_T_odom) == {
            "rover0", "rover1"}


def test_prometheus_scrapes_every_service() -> None:
    """deploy/prometheus.yml has a job per service, at the port its unit serves metrics on."""
    from crossmaps.cli import build_parser
    from crossmaps.services.query.main import build_parser as query_parser

    jobs = {job["job_name"]: job for job in
            yaml.safe_load((DEPLOY / "prometheus.yml").read_text())["scrape_configs"]}
    services = ("query", "mapper", "encoder", "bridge")
    assert set(jobs) == {f"crossmaps-{service}" for service in services}
    for service in services:
        env = _env_file(DEPLOY / "hosts" / f"{UNIT_HOSTS[service]}.env")
        argv = _exec_argv(DEPLOY / "systemd" / f"crossmaps-{service}.service", env)
        args = (query_parser().parse_args(argv[2:]) if service == "query"
                else build_parser().parse_args(argv[1:]))
        _, port = parse_http_address(args.http if service == "query" else args.metrics)
        job = jobs[f"crossmaps-{service}"]
        targets = [t for config in job["static_configs"] for t in config["targets"]]
        assert targets and all(t.endswith(f":{port}") for t in targets), (service, targets)
        assert job.get("metrics_path", "/metrics") == "/metrics"
        if UNIT_HOSTS[service] == "map-host":
            assert targets == [f"map-host.lan:{port}"], service


# ------------------------------------------------------------------------------ live server


class LiveServer:
    """`create_app(settings)` served by uvicorn on a thread, on a free 127.0.0.1 port."""

    def __init__(self, settings: QuerySettings) -> None:
        import uvicorn

        self.settings = settings
        self.url = f"http://127.0.0.1:{settings.http_port}"
        self.app = create_app(settings)
        self.server = uvicorn.Server(uvicorn.Config(
            self.app, host="127.0.0.1", port=settings.http_port, log_config=None,
            access_log=False, lifespan="on"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.05)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(15)

    @property
    def service(self) -> QueryService:
        """The service the app's lifespan made."""
        return self.app.state.service


def _settings(endpoint: str, **options: object) -> QuerySettings:
    return QuerySettings(zenoh=ZenohFlags(connect=(endpoint,)), http_port=free_port(),
                         **options)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def live(two_rover_map: Pipeline) -> Iterator[LiveServer]:
    with LiveServer(_settings(two_rover_map.endpoint)) as server:
        assert server.service.wait_open(20)
        deadline = time.monotonic() + 20
        while not all(server.service.readiness().values()):
            assert time.monotonic() < deadline, server.service.readiness()
            time.sleep(0.1)
        yield server


@pytest.fixture(scope="module")
def http(live: LiveServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=live.url, timeout=30.0) as client:
        yield client


def _distance_to_footprint(obj, x: float, y: float) -> float:
    """Metres from (x, y) to the nearest point under the object (0 inside), on a 1 cm grid."""
    if obj.footprint_contains(x, y):
        return 0.0
    x0, y0, x1, y1 = obj.footprint_bounds()
    gx, gy = np.meshgrid(np.arange(x0, x1 + 0.01, 0.01), np.arange(y0, y1 + 0.01, 0.01))
    inside = obj.footprint_contains(gx, gy)
    return float(np.min(np.hypot(gx[inside] - x, gy[inside] - y)))


@pytest.mark.integration
def test_health_ready_and_map(live: LiveServer, http: httpx.Client) -> None:
    assert http.get("/healthz").json() == {"status": "ok"}
    ready = http.get("/readyz")
    assert ready.status_code == 200 and ready.json()["ready"] is True
    stats = http.get("/api/v1/map").json()
    assert sorted(r["rover_id"] for r in stats["rovers"]) == ["rover0", "rover1"]
    assert all(r["frames_fused"] > 50 for r in stats["rovers"])
    # The simulated rovers are placed (by their first frame's correction), in one submap each
    # or more.
    assert all(r["placed"] is True and r["submaps"] >= 1 for r in stats["rovers"])
    assert stats["cells"]["ltm"] > 0 and stats["cells"]["stm"] > 0
    extent = stats["extent"]
    assert extent["x_min_m"] < extent["x_max_m"] and extent["y_min_m"] < extent["y_max_m"]
    assert stats["last_update_s"] is not None and stats["dim"] == 384
    # the default square of the XYZ tiles, for a client to place them
    assert stats["tiles"] == {"origin_m": [-204.8, -204.8], "side_m": 409.6, "tile_px": 256,
                              "max_zoom": 22, "cell_zoom": 4}


@pytest.mark.integration
def test_rovers_are_where_the_simulator_put_their_cameras(http: httpx.Client) -> None:
    from crossmaps.services.mapper.overview import camera_heading

    rovers = http.get("/api/v1/rovers", params={"points": 50}).json()["rovers"]
    assert sorted(r["rover_id"] for r in rovers) == ["rover0", "rover1"]
    for rover in rovers:
        index = int(rover["rover_id"][-1])
        world = SimWorld("small-clean", rover_index=index, rover_count=2)
        seq = round(rover["stamp_s"] * world.scenario.camera.fps)
        truth = world.map_T_camera_true(seq)
        assert math.dist((rover["x_m"], rover["y_m"]), truth[:2, 3]) < 0.05, (rover, seq)
        turn = math.remainder(rover["yaw_rad"] - camera_heading(truth), 2 * math.pi)
        assert abs(turn) < math.radians(2)
        track = rover["trajectory"]
        assert 2 < len(track) <= 50 and track[-1] == pytest.approx([rover["x_m"], rover["y_m"]],
                                                                   abs=1e-3)
        assert rover["update_age_s"] is None or rover["update_age_s"] >= 0
    assert http.get("/api/v1/rovers", params={"points": 0}).status_code == 422


@pytest.mark.integration
def test_landmarks_are_the_ltm_cells_a_query_scores(http: httpx.Client) -> None:
    body = http.get("/api/v1/landmarks").json()
    grid = body["confidence"]
    stored = http.get("/api/v1/map").json()["cells"]["ltm"]
    assert 0 < body["cells"] <= stored  # overlaps of the two rovers' LTMs are one cell
    answer = http.post("/api/v1/query", json={"text": "a chair", "memory": "ltm"}).json()
    heat = answer["heatmap"]
    assert answer["cells_scored"] == body["cells"]
    assert (grid["origin_m"], grid["width"], grid["height"]) == \
        (heat["origin_m"], heat["width"], heat["height"])
    assert [[v is None for v in row] for row in grid["values"]] == \
        [[v is None for v in row] for row in heat["values"]]
    confidence = [v for row in grid["values"] for v in row if v is not None]
    assert len(confidence) == body["cells"] and all(0 < c <= 1 for c in confidence)


@pytest.mark.integration
def test_heatmap_png_scale_and_legend_over_http(http: httpx.Client) -> None:
    params = {"text": "a plant", "memory": "ltm"}
    plain = http.get("/api/v1/heatmap.png", params=params)
    big = http.get("/api/v1/heatmap.png", params={**params, "scale": 4, "legend": "true"})
    assert big.status_code == 200
    small = cv2.imdecode(np.frombuffer(plain.content, np.uint8), cv2.IMREAD_UNCHANGED)
    image = cv2.imdecode(np.frombuffer(big.content, np.uint8), cv2.IMREAD_UNCHANGED)
    h, w = small.shape[:2]
    assert image.shape[0] == 4 * h + LEGEND_PX == 4 * h + int(big.headers["x-heatmap-legend-px"])
    assert np.array_equal(image[:4 * h, :4 * w], np.repeat(np.repeat(small, 4, 0), 4, 1))
    assert big.headers["x-heatmap-scale-px"] == "4"
    assert float(big.headers["x-heatmap-resolution-m"]) == pytest.approx(0.1 / 4)
    assert big.headers["x-heatmap-min"] == plain.headers["x-heatmap-min"]
    for scale in (0, 33, "x"):
        assert http.get("/api/v1/heatmap.png", params={**params, "scale": scale}).status_code \
            == 422


@pytest.mark.integration
def test_an_xyz_tile_shows_the_cells_under_it(http: httpx.Client) -> None:
    """Tile (4, 8, 7) of the default square (409.6 m from (-204.8, -204.8)) covers [0, 25.6] m
    in x and y at 0.1 m a pixel: one pixel per map cell, so it must show the query's own
    heatmap, placed and coloured on the same scale."""
    params = {"text": "a plant", "memory": "ltm"}
    scale = {"vmin": 0.0, "vspan": 1.0}
    tile = http.get("/api/v1/heatmap/4/8/7.png", params={**params, **scale})
    assert tile.status_code == 200 and tile.headers["content-type"] == "image/png"
    assert tile.headers["x-heatmap-origin-m"] == "0.0,0.0"
    assert float(tile.headers["x-heatmap-resolution-m"]) == pytest.approx(0.1)
    answer = http.post("/api/v1/query", json={**params, "top_k": 1, "include_heatmap": True})
    heat = answer.json()["heatmap"]
    column0, row0 = (round(v / 0.1) for v in heat["origin_m"])
    expected = np.full((256, 256), np.nan, np.float32)
    for row, values in enumerate(heat["values"]):
        for column, value in enumerate(values):
            inside = 0 <= row0 + row < 256 and 0 <= column0 + column < 256
            if value is not None and inside:  # the map reaches below 0: not in this tile
                expected[row0 + row, column0 + column] = value
    png, _, _ = render_heatmap_png(wire.Heatmap.build((0.0, 0.0), 0.1, expected),
                                   value_range=(0.0, 1.0))
    want = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    got = cv2.imdecode(np.frombuffer(tile.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert got.shape == (256, 256, 4)
    assert np.array_equal(got[..., 3], want[..., 3]) and (got[..., 3] > 0).sum() > 100
    # the JSON heatmap is rounded: a score may fall one colour level apart
    assert np.abs(got.astype(int) - want.astype(int)).max() <= 4


@pytest.mark.integration
def test_tiles_outside_the_map_or_the_tiling(http: httpx.Client) -> None:
    params = {"text": "a plant"}
    empty = http.get("/api/v1/heatmap/4/0/0.png", params=params)
    assert empty.status_code == 200
    image = cv2.imdecode(np.frombuffer(empty.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert image.shape == (256, 256, 4) and not image[..., 3].any()
    assert http.get("/api/v1/heatmap/2/4/0.png", params=params).status_code == 404
    assert http.get("/api/v1/heatmap/1/0/0.png",
                    params={**params, "vmin": 1, "vspan": 0}).status_code == 422
    assert http.get("/api/v1/heatmap/23/0/0.png", params=params).status_code == 422


@pytest.mark.integration
def test_top_ltm_target_is_the_right_object(http: httpx.Client) -> None:
    scenario = load_scenario("small-clean")
    objects = SimWorld(scenario).objects_at(0.0)
    for question in scenario.queries:
        answer = http.post("/api/v1/query", json={"text": question.text, "memory": "ltm",
                                                  "top_k": 3})
        assert answer.status_code == 200, answer.text
        body = answer.json()
        assert body["memory"] == "ltm" and 1 <= len(body["targets"]) <= 3
        best = body["targets"][0]
        distance = min(_distance_to_footprint(o, best["x_m"], best["y_m"])
                       for o in objects if o.class_name == question.class_name)
        assert distance <= 0.5, (question.text, best, distance)
        assert body["found"] and best["probability"] >= load_calibration().threshold
        others = [o for o in objects if o.class_name != question.class_name]
        assert min(_distance_to_footprint(o, best["x_m"], best["y_m"]) for o in others) > 0.3
        heat = body["heatmap"]
        assert len(heat["values"]) == heat["height"]
        assert all(len(row) == heat["width"] for row in heat["values"])
        observed = sum(v is not None for row in heat["values"] for v in row)
        assert observed == body["cells_scored"]


@pytest.mark.integration
def test_found_says_whether_the_best_probability_reaches_the_threshold(
        http: httpx.Client, live: LiveServer) -> None:
    """Each target's probability is the calibration's with its agreement, from the mapper's
    direction of its cell and the phrases the query service embedded (shared/negatives.py);
    the mapper's own reply carries the directions and the probability of score and
    confidence alone. Asked for a unicorn in the office, nothing is found; a chair is."""
    calibration = load_calibration()
    assert calibration.uses_agreement
    service = live.service
    with open_session(live.settings.zenoh) as session:
        mapper = MapClient(session)
        for text, found in (("a unicorn", False), ("a chair", True)):
            body = http.post("/api/v1/query", json={"text": text, "memory": "ltm",
                                                    "top_k": 3}).json()
            assert body["found"] is found, (text, body["targets"][0])
            assert body["found"] == (body["targets"][0]["probability"] >= calibration.threshold)
            embedding = service.embed(text)
            raw = mapper.score(embedding, memory="ltm", top_k=3)
            assert raw.directions is not None and raw.directions.dim == embedding.shape[0]
            for got, plain, direction in zip(body["targets"], raw.targets,
                                             raw.directions.array(), strict=True):
                assert (got["x_m"], got["y_m"]) == (plain.x_m, plain.y_m)
                assert plain.probability == pytest.approx(
                    calibration.without_agreement().probability(plain.score, plain.confidence))
                assert got["probability"] == pytest.approx(calibration.probability(
                    plain.score, plain.confidence,
                    agreement(embedding, direction, service.phrases())), abs=1e-6)


@pytest.mark.integration
def test_the_phrases_are_embedded_as_soon_as_an_encoder_comes(two_rover_map: Pipeline) -> None:
    """A query service that has been asked nothing embeds the negative phrases once it sees an
    encoder, so that its first question does not wait for their batches (on a busy host they
    took longer than the question's deadline)."""
    with LiveServer(_settings(two_rover_map.endpoint)) as server:
        assert server.service.wait_open(20)
        deadline = time.monotonic() + 60
        while not server.service.phrases_ready:
            assert time.monotonic() < deadline, "the phrases were not embedded ahead"
            time.sleep(0.1)
        assert server.service.phrases().shape[0] == len(NEGATIVE_PHRASES)


@pytest.mark.integration
def test_region_restricts_the_targets(http: httpx.Client) -> None:
    region = {"x_min_m": 3.0, "y_min_m": 0.0, "x_max_m": 6.0, "y_max_m": 5.0}
    body = http.post("/api/v1/query", json={"text": "a chair", "memory": "fused", "top_k": 5,
                                            "region": region}).json()
    assert body["targets"]
    assert all(3.0 <= t["x_m"] <= 6.0 for t in body["targets"])
    whole = http.post("/api/v1/query", json={"text": "a chair", "memory": "fused",
                                             "include_heatmap": False}).json()
    assert whole["heatmap"] is None and body["cells_scored"] < whole["cells_scored"]


@pytest.mark.integration
def test_heatmap_png_matches_the_grid(http: httpx.Client) -> None:
    grid = http.post("/api/v1/query", json={"text": "a plant", "memory": "ltm"}).json()
    heat = grid["heatmap"]
    response = http.get("/api/v1/heatmap.png", params={"text": "a plant", "memory": "ltm"})
    assert response.status_code == 200 and response.headers["content-type"] == "image/png"
    image = cv2.imdecode(np.frombuffer(response.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert image.shape == (heat["height"], heat["width"], 4)
    observed = np.array([[v is not None for v in row] for row in heat["values"]])
    assert np.array_equal(image[..., 3] > 0, observed[::-1])  # north up
    origin = [float(v) for v in response.headers["x-heatmap-origin-m"].split(",")]
    assert origin == pytest.approx(heat["origin_m"])
    assert float(response.headers["x-heatmap-resolution-m"]) == heat["resolution_m"]
    # The brightest pixel is the best cell of the grid.
    values = np.array([[np.nan if v is None else v for v in row] for row in heat["values"]])
    row, col = np.unravel_index(np.nanargmax(values), values.shape)
    assert float(response.headers["x-heatmap-max"]) == pytest.approx(values[row, col], abs=1e-5)
    viridis_top = cv2.applyColorMap(np.array([[255]], np.uint8), cv2.COLORMAP_VIRIDIS)[0, 0]
    assert np.array_equal(image[heat["height"] - 1 - row, col, :3], viridis_top)


@pytest.mark.integration
@pytest.mark.parametrize("body", [
    {"text": ""}, {"text": "   "}, {"text": "x" * 1001}, {"text": "x" * 10_000},
    {"text": "a chair", "memory": "everything"}, {"text": "a chair", "top_k": 0},
    {"text": "a chair", "top_k": 101}, {"text": "a chair", "top_k": "5"},
    {"text": "a chair", "region": {"x_min_m": 2, "y_min_m": 0, "x_max_m": 1, "y_max_m": 1}},
    {"text": "a chair", "region": {"x_min_m": 0, "y_min_m": 0, "x_max_m": 1}},
    {"text": "a chair", "colour": "red"}, {"memory": "ltm"},
], ids=lambda b: json.dumps(b)[:40])
def test_bad_queries_are_422(http: httpx.Client, body: dict) -> None:
    response = http.post("/api/v1/query", json=body)
    assert response.status_code == 422, response.text
    assert response.json()["detail"]


@pytest.mark.integration
def test_other_client_errors(http: httpx.Client) -> None:
    assert http.get("/api/v1/heatmap.png", params={"text": "a", "memory": "x"}).status_code == 422
    assert http.get("/api/v1/heatmap.png", params={"text": ""}).status_code == 422
    assert http.get("/api/v1/heatmap.png").status_code == 422
    big = http.post("/api/v1/query", content=b"{" + b" " * 100_000 + b"}",
                    headers={"content-type": "application/json"})
    assert big.status_code == 413 and big.json()["error"] == "too_large"
    broken = http.post("/api/v1/query", content=b'{"text": ',
                       headers={"content-type": "application/json"})
    assert broken.status_code == 422
    assert http.delete("/api/v1/query").status_code == 405
    assert http.get("/api/v1/nothing").status_code == 404


@pytest.mark.integration
def test_fifty_concurrent_queries_answer_and_leave_the_map_unchanged(
        live: LiveServer, http: httpx.Client) -> None:
    question = {"text": "a table", "memory": "fused", "top_k": 5}
    map_before = http.get("/api/v1/map").json()
    answer_before = http.post("/api/v1/query", json=question).json()
    texts = ["a table", "a chair", "a plant", "a cabinet", "a seat"]

    def ask(i: int) -> httpx.Response:
        with httpx.Client(base_url=live.url, timeout=60.0) as client:
            return client.post("/api/v1/query", json={**question, "text": texts[i % 5],
                                                      "memory": ("stm", "ltm", "fused")[i % 3]})

    with concurrent.futures.ThreadPoolExecutor(50) as pool:
        responses = list(pool.map(ask, range(50)))
    assert [r.status_code for r in responses] == [200] * 50
    assert all(r.json()["targets"] for r in responses)
    assert http.get("/api/v1/map").json() == map_before
    assert http.post("/api/v1/query", json=question).json() == answer_before


@pytest.mark.integration
def test_zenoh_queryable_answers_as_http_does(live: LiveServer, http: httpx.Client) -> None:
    keys = wire.Keys()
    with open_session(ZenohFlags(connect=live.settings.zenoh.connect)) as session:
        for memory, region, heatmap in (("ltm", None, True), ("stm", (0.0, 0.0, 3.0, 5.0), False),
                                        ("fused", None, False)):
            request = wire.TextQueryRequest("a cabinet", memory=memory, top_k=4,
                                            region_m=region, include_heatmap=heatmap)
            replies = list(session.get(keys.query(), payload=wire.encode(request), timeout=10))
            assert len(replies) == 1 and replies[0].ok is not None, replies
            reply = wire.decode(replies[0].ok.payload.to_bytes(), wire.ScoreReply)
            body = {"text": "a cabinet", "memory": memory, "top_k": 4,
                    "include_heatmap": heatmap, "region": None if region is None else dict(
                        zip(("x_min_m", "y_min_m", "x_max_m", "y_max_m"), region, strict=True))}
            over_http = http.post("/api/v1/query", json=body).json()
            assert reply.targets
            assert QueryResponse.from_wire(reply).model_dump(mode="json") == over_http
        bad = list(session.get(keys.query(), payload=b"\x93junk", timeout=10))
        assert len(bad) == 1 and bad[0].err is not None
        assert bad[0].err.payload.to_string().startswith("msgpack")
        health = MapClient(session).health("query")
        assert [h.instance_id for h in health] == [live.settings.instance_id]
        assert health[0].counters["queries.200"] >= 3
        assert health[0].counters["drop.msgpack"] >= 1
    metrics = http.get("/metrics").text
    # prometheus_client writes labels in alphabetical order
    assert 'interface="zenoh",memory="ltm",status="200"' in metrics
    assert 'interface="zenoh",memory="invalid",status="422"' in metrics


@pytest.mark.integration
def test_metrics_count_queries_without_their_text(live: LiveServer, http: httpx.Client) -> None:
    marker = "a very particular lamp"
    before = http.get("/metrics").text
    assert http.post("/api/v1/query", json={"text": marker, "memory": "stm"}).status_code == 200
    assert http.post("/api/v1/query", json={"text": marker, "memory": "no"}).status_code == 422
    text = http.get("/metrics")
    assert text.headers["content-type"].startswith("text/plain; version=0.0.4")
    after = text.text
    assert marker not in after and "particular" not in after

    def value(metrics: str, line: str) -> float:
        found = [ln for ln in metrics.splitlines() if ln.startswith(line + " ")]
        return float(found[0].split()[-1]) if found else 0.0

    ok = 'crossmaps_query_queries_total{interface="http",memory="stm",status="200"}'
    invalid = 'crossmaps_query_queries_total{interface="http",memory="invalid",status="422"}'
    assert value(after, ok) == value(before, ok) + 1
    assert value(after, invalid) == value(before, invalid) + 1
    assert value(after, 'crossmaps_query_latency_seconds_count{memory="stm"}') >= 1
    assert 'crossmaps_query_upstream_alive{service="mapper"} 1' in after
    assert 'crossmaps_query_text_cache_total{result="miss"}' in after


@pytest.mark.integration
def test_metrics_follow_the_map_updates(live: LiveServer, http: httpx.Client) -> None:
    update = wire.MapUpdate(rover_id="rover-probe", seq=1, stamp_s=1.7e9, cells_updated=0,
                            cells_stm=123, cells_ltm=45, fused_wall_s=1.7e9 + 0.08,
                            latency_ms=80.0)
    with open_session(ZenohFlags(connect=live.settings.zenoh.connect)) as session:
        time.sleep(0.5)  # let the router learn of this session before it publishes
        session.put(wire.Keys().map_update(), wire.encode(update))
        session.put(wire.Keys().map_update(), b"\xc1junk")
        deadline = time.monotonic() + 10
        while 'crossmaps_map_updates_total{rover_id="rover-probe"} 1' not in (
                text := http.get("/metrics").text):
            assert time.monotonic() < deadline, text
            time.sleep(0.1)
    assert 'crossmaps_map_cells{memory="stm"} 123' in text
    assert 'crossmaps_map_cells{memory="ltm"} 45' in text
    assert 'crossmaps_map_fusion_latency_seconds_bucket{le="0.1"} 1' in text
    assert 'crossmaps_query_dropped_total{reason="msgpack"}' in text
    assert "crossmaps_map_update_age_seconds " in text


@pytest.mark.integration
def test_page_and_openapi_document(http: httpx.Client) -> None:
    page = http.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    for needle in ("<canvas", 'src="static/page.js"', 'value="stm"', 'value="ltm"',
                   'value="fused"', 'id="text"', 'rel="icon"'):
        assert needle in page.text
    assert "script-src 'self';" in page.headers["content-security-policy"]
    for name in ("page.js", "mapview.js", "page.css", "favicon.svg"):
        asset = http.get(f"/static/{name}")
        assert asset.status_code == 200 and asset.content, name
        text = asset.text.replace('xmlns="http://www.w3.org/2000/svg"', "")  # a name, no fetch
        assert "http://" not in text and "https://" not in text and "//cdn" not in text, name
    assert "api/v1/query" in http.get("/static/page.js").text
    assert http.get("/static/page.js").headers["content-type"].startswith("text/javascript")
    for missing in ("nothing.js", ".hidden.js", "page.html", "..%2Fapp.py"):
        assert http.get(f"/static/{missing}").status_code == 404, missing
    assert http.get("/favicon.ico").headers["content-type"] == "image/svg+xml"
    assert "http://" not in page.text and "https://" not in page.text and "//cdn" not in page.text
    document = http.get("/openapi.json").json()
    paths = document["paths"]
    assert {"/api/v1/query", "/api/v1/heatmap.png", "/api/v1/map", "/healthz", "/readyz",
            "/metrics", "/"} <= set(paths)
    png = paths["/api/v1/heatmap.png"]["get"]["responses"]["200"]["content"]
    assert list(png) == ["image/png"]
    post = paths["/api/v1/query"]["post"]
    assert {"422", "503", "504"} <= set(post["responses"]) and post["tags"] == ["query"]
    assert "security" not in document  # no token on this server


@pytest.mark.integration
def test_upstream_unavailable_is_503_and_timeout_is_504(two_rover_map: Pipeline) -> None:
    prefix = "crossmaps-qtest"
    settings = _settings(two_rover_map.endpoint, key_prefix=prefix, upstream_timeout_s=0.5)
    question = {"text": "a chair", "memory": "ltm"}
    with LiveServer(settings) as server, httpx.Client(base_url=server.url, timeout=10) as client:
        assert server.service.wait_open(20)
        ready = client.get("/readyz")
        assert ready.status_code == 503 and ready.json() == {
            "ready": False, "zenoh": True, "mapper": False, "encoder": False}
        gone = client.post("/api/v1/query", json=question)
        assert gone.status_code == 503 and gone.json()["error"] == "upstream_unavailable"
        assert client.get("/api/v1/map").status_code == 503
        held: list[zenoh.Query] = []
        seen_by = server.service._session  # the service's own view of the network
        with open_session(ZenohFlags(connect=(two_rover_map.endpoint,))) as session:
            queryable = session.declare_queryable(wire.Keys(prefix).encoder_text(), held.append)
            _wait_matching(seen_by, wire.Keys(prefix).encoder_text(), True)
            slow = client.post("/api/v1/query", json=question)
            queryable.undeclare()
        assert slow.status_code == 504 and slow.json()["error"] == "upstream_timeout"
        assert held
        # The same outcomes from the mapper: a stand-in encoder answers at once, and then no
        # mapper, a failing one, a silent one.
        keys = wire.Keys(prefix)

        def embed(query: zenoh.Query) -> None:
            with query:
                reply = wire.TextEmbeddingReply.build("stand-in", np.ones((1, 8), np.float32))
                query.reply(query.key_expr, wire.encode(reply))

        def fail(query: zenoh.Query) -> None:
            with query:
                query.reply_err("mapper broke")

        with open_session(ZenohFlags(connect=(two_rover_map.endpoint,))) as session:
            encoder = session.declare_queryable(keys.encoder_text(), embed)
            _wait_matching(seen_by, keys.encoder_text(), True)
            no_mapper = client.post("/api/v1/query", json=question)
            failing = session.declare_queryable(keys.map_score(), fail)
            _wait_matching(seen_by, keys.map_score(), True)
            broken = client.post("/api/v1/query", json=question)
            failing.undeclare()
            _wait_matching(seen_by, keys.map_score(), False)
            silent = session.declare_queryable(keys.map_score(), held.append)
            _wait_matching(seen_by, keys.map_score(), True)
            mute = client.post("/api/v1/query", json=question)
            silent.undeclare()
            encoder.undeclare()
        assert no_mapper.status_code == 503 and "mapper" in no_mapper.json()["detail"]
        assert broken.status_code == 502 and "mapper broke" in broken.json()["detail"]
        assert mute.status_code == 504 and "mapper" in mute.json()["detail"]
        metrics = client.get("/metrics").text
        expected = {("encoder", "unavailable"): 1, ("encoder", "timeout"): 1,
                    ("mapper", "unavailable"): 2,  # the map statistics, then the question
                    ("mapper", "error"): 1, ("mapper", "timeout"): 1}
        for (service, kind), count in expected.items():
            assert (f'crossmaps_query_upstream_errors_total{{kind="{kind}",service="{service}"}}'
                    f' {count}') in metrics, (service, kind)


def _wait_matching(session: zenoh.Session, key: str, matching: bool) -> None:
    """Until `session` sees a queryable on `key` (or, for False, none): the router passes
    declarations on asynchronously, and a fixed sleep loses that race on a loaded machine."""
    querier = session.declare_querier(key)
    try:
        deadline = time.monotonic() + 10.0
        while querier.matching_status.matching != matching:
            assert time.monotonic() < deadline, f"{key}: matching never became {matching}"
            time.sleep(0.02)
    finally:
        querier.undeclare()


@pytest.mark.integration
def test_token_is_enforced_and_sigterm_stops_the_service(two_rover_map: Pipeline,
                                                         tmp_path: Path) -> None:
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN)
    token_file.chmod(0o600)
    port = free_port()
    processes = two_rover_map.processes
    processes.spawn("query", "--connect", two_rover_map.endpoint, "--http", f"127.0.0.1:{port}",
                    "--token-file", str(token_file), module="crossmaps.services.query.main")
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    with httpx.Client(base_url=url, timeout=30) as client:
        while True:
            processes.check_running("query")
            try:
                if client.get("/healthz").status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, processes.logs()
            time.sleep(0.1)
        auth = {"Authorization": f"Bearer {TOKEN}"}
        question = {"text": "a chair", "memory": "ltm", "include_heatmap": False}
        for method, path in (("GET", "/readyz"), ("GET", "/api/v1/map"), ("GET", "/metrics"),
                             ("GET", "/"), ("GET", "/openapi.json"),
                             ("GET", "/api/v1/heatmap.png?text=a+chair")):
            refused = client.request(method, path)
            assert refused.status_code == 401, path
            assert refused.json()["error"] == "unauthorized"
            assert "Bearer" in refused.headers.get_list("www-authenticate")[0]
            assert client.request(method, path,
                                  headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert client.post("/api/v1/query", json=question).status_code == 401
        while client.get("/readyz", headers=auth).status_code != 200:
            assert time.monotonic() < deadline
            time.sleep(0.1)
        answer = client.post("/api/v1/query", json=question, headers=auth)
        assert answer.status_code == 200 and answer.json()["targets"]
        assert client.get("/api/v1/map", auth=("browser", TOKEN)).status_code == 200
        assert client.get("/healthz").status_code == 200
        document = client.get("/openapi.json", headers=auth).json()
        assert document["security"] == [{"bearer": []}, {"basic": []}]
        assert document["paths"]["/healthz"]["get"]["security"] == []
        assert "401" in document["paths"]["/api/v1/query"]["post"]["responses"]
    processes.stop("query")
    assert processes.running["query"].returncode == 0, processes.logs()


# ------------------------------------------------------------------------------ schemathesis

SCHEMATHESIS_EXAMPLES = 15
"""Cases per operation and generation mode, drawn deterministically (derandomize=True)."""


def _ordered_region(context: schemathesis.HookContext, body: object) -> object:
    """JSON Schema cannot say x_min_m < x_max_m (an unordered region is a 422): order the
    generated bounds, so that positive cases are valid. It changes no out-of-range value."""
    if isinstance(body, dict) and "text" not in body \
            and body.get("intent", "inspect") == "inspect" and not body.get("texts"):
        body["texts"] = ["a chair"]  # nor that an inspect view needs a text (a 422 too)
    region = body.get("region") if isinstance(body, dict) else None
    if not isinstance(region, dict):
        return body
    for lo, hi in (("x_min_m", "x_max_m"), ("y_min_m", "y_max_m")):
        a, b = region.get(lo), region.get(hi)
        if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in (a, b)):
            continue
        a, b = min(a, b), max(a, b)
        if a == b:
            a, b = (a - 1.0, b) if a > -wire.MAX_COORD_M + 1.0 else (a, b + 1.0)
        region[lo], region[hi] = a, b
    return body


@pytest.mark.integration
@pytest.mark.parametrize("mode", list(schemathesis.GenerationMode), ids=str)
def test_api_against_its_openapi_document(live: LiveServer, mode: schemathesis.GenerationMode
                                          ) -> None:
    """Every operation of the live OpenAPI document, schemathesis's default checks (no 5xx,
    status codes, content types, headers and bodies as documented, invalid data refused)."""
    schema = schemathesis.openapi.from_url(f"{live.url}/openapi.json")
    schema.hook("map_body")(_ordered_region)
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) == 17
    # A view's event stream never ends: tests/test_view_service.py follows it.
    operations = [op for op in operations if op.label != "GET /api/v1/views/{view_id}/events"]
    assert len(operations) == 16
    if mode is schemathesis.GenerationMode.NEGATIVE:  # nothing to get wrong without inputs
        operations = [op for op in operations if len(op.query) + len(op.body) > 0]
        assert len(operations) == 5
    failures: list[str] = []
    for operation in operations:
        @given(case=operation.as_strategy(generation_mode=mode))
        @settings(max_examples=SCHEMATHESIS_EXAMPLES, derandomize=True, deadline=None,
                  database=None, suppress_health_check=list(HealthCheck))
        def check(case: schemathesis.Case) -> None:
            # A hang fails by the timeout; how fast answers come is `bench query-http`'s to
            # say (a response-time bound here failed on a loaded machine, not on a fault).
            response = case.call_and_validate(timeout=30)
            assert response.status_code < 500

        try:
            check()
        except Exception as exc:  # collect every operation's failure, not just the first
            failures.append(f"{operation.label}: {exc}")
    assert not failures, "\n\n".join(failures)


def test_tile_cell_zoom() -> None:
    """floor(log2(side / (256 cell))): 409.6 m of 0.1 m cells is 4,096 cells, 256 px at z = 4;
    0.15 m cells give log2(10.67) = 3.4 -> 3; 0.05 m cells 5; clamped to [0, 22]."""
    assert cell_zoom(409.6, 0.1) == 4
    assert cell_zoom(409.6, 0.15) == 3
    assert cell_zoom(409.6, 0.05) == 5
    assert cell_zoom(409.6, 100.0) == 0
    assert cell_zoom(409.6, 1e-12) == 22
