"""The map page at `/` in a real browser (Debian's chromium through chromedriver) against a real
stack: router, mapper, oracle encoder, query service and two simulated rovers, each a process.

It asks through the page's own controls and checks what the page drew against what the API
answers: the numbered rings sit on the API's targets (their positions and their pixels), the
table lists them in order, the legend spans the heatmap's scores, rovers appear and move while
they stream, and an error (the mapper stopped) shows in the error style with the stale answer
cleared. Screenshots go to $CROSSMAPS_SCREENSHOTS (CI sets it) or the test's temporary folder.
The test skips, saying why, only where chromium, chromedriver or selenium cannot be had.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from crossmaps.tools.procs import free_port
from tests.conftest import STARTUP_TIMEOUT_S, Processes

pytestmark = pytest.mark.integration

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
SCENARIO = "small-clean"
SPEED = "3"
REFRESH_MS = 400
RING_RED = (0x52, 0x52, 0xFF)  # BGR of the best target's ring (#ff5252)


def _browser_missing() -> str | None:
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install .[test])"
    if CHROMIUM is None or CHROMEDRIVER is None:
        return "no chromium/chromedriver (apt-get install chromium chromium-driver)"
    return None


@pytest.fixture(scope="module")
def screenshots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = Path(os.environ.get("CROSSMAPS_SCREENSHOTS") or tmp_path_factory.mktemp("shots"))
    folder.mkdir(parents=True, exist_ok=True)
    return folder


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Processes, str, str]]:
    """Router, mapper, oracle encoder and the query service (a process of its own), ready."""
    from crossmaps.shared.sim.scenario import load_scenario

    processes = Processes(tmp_path_factory.mktemp("page-services"))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    url = f"http://127.0.0.1:{free_port()}"
    noise = load_scenario(SCENARIO).noise.label_noise
    try:
        processes.spawn("router", "router", "--listen", endpoint)
        processes.spawn("encoder", "encoder", "--connect", endpoint, "--encoder", "oracle",
                        "--embedder-option", f"label_noise={noise}")
        processes.spawn("mapper", "mapper", "--connect", endpoint)
        processes.spawn("query", "query", "--connect", endpoint, "--http", url[7:])
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        with httpx.Client(base_url=url, timeout=5.0) as client:
            while True:
                processes.check_running()
                try:
                    if client.get("/readyz").status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the query service is not ready\n{processes.logs()}")
                time.sleep(0.3)
        yield processes, endpoint, url
    finally:
        processes.stop()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    reason = _browser_missing()
    if reason:
        pytest.skip(reason)
    from selenium import webdriver

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage",
                 "--window-size=1280,900", "--force-device-scale-factor=1"):
        options.add_argument(flag)
    driver = webdriver.Chrome(options=options,
                              service=webdriver.ChromeService(executable_path=CHROMEDRIVER))
    driver.set_script_timeout(30)
    try:
        yield driver
    finally:
        driver.quit()


def _until(what: str, check: Callable[[], Any], timeout_s: float = 30.0,
           period_s: float = 0.2) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        value = check()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(period_s)


def _page_state(driver: Any) -> dict:
    return driver.execute_script("return window.crossmaps.state()")


def _screenshot(driver: Any, folder: Path, name: str) -> np.ndarray:
    path = folder / name
    png = driver.get_screenshot_as_png()
    path.write_bytes(png)
    print(f"screenshot: {path}")
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)


def _canvas_offset(driver: Any) -> tuple[float, float]:
    rect = driver.execute_script(
        "const r = document.getElementById('map').getBoundingClientRect();"
        "return [r.left, r.top];")
    return float(rect[0]), float(rect[1])


def test_the_page_follows_a_views_events(stack, browser) -> None:
    """The page follows the service's view of its question (issue 17): the view it made is
    the service's, and an event (a rover changed the map) brings a new answer at once, long
    before the slow poll it keeps beside the events would."""
    from selenium.webdriver.common.by import By

    processes, endpoint, url = stack
    try:
        browser.get(f"{url}/?refresh_ms=3000")  # the poll beside the events: every 30 s
        _until("the page's script", lambda: browser.execute_script("return !!window.crossmaps"))
        browser.find_element(By.ID, "text").send_keys("a chair")
        browser.find_element(By.ID, "ask-button").click()
        _until("the view followed", lambda: _page_state(browser)["live"] == "events",
               timeout_s=30.0)
        assert "pushed by a view" in browser.find_element(By.ID, "question").text
        with httpx.Client(base_url=url, timeout=30.0) as http:
            views = [v for v in http.get("/api/v1/views").json()["views"]
                     if v["texts"] == ["a chair"]]
        assert len(views) == 1 and views[0]["intent"] == "inspect"
        assert views[0]["min_interval_s"] == 1.0
        _until("the first answer", lambda: browser.execute_script(
            "return window.crossmaps.answeredAt()"))
        time.sleep(1.0)
        answered = browser.execute_script("return window.crossmaps.answeredAt()")
        processes.spawn("bridge-views", "bridge", "--connect", endpoint, "--source",
                        f"sim:{SCENARIO}", "--source-option", "rover_index=0",
                        "--source-option", "rover_count=2", "--speed", SPEED,
                        "--rover-id", "rover0")  # the rover0 of the test below
        _until("the answer fetched again after the event", lambda: browser.execute_script(
            "return window.crossmaps.answeredAt()") > answered, timeout_s=15.0)
        assert _page_state(browser)["answer"]["text"] == "a chair"
    finally:
        if "bridge-views" in processes.running:
            processes.stop("bridge-views")
        browser.get("about:blank")  # closes the event stream


SQUARE = {"origin_m": [-204.8, -204.8], "side_m": 409.6, "tile_px": 256, "max_zoom": 22,
          "cell_zoom": 22}  # a map of cells so fine that the zoom follows the screen
TILE_URL = re.compile(r"api/v1/heatmap/(\d+)/(\d+)/(\d+)\.png\?text=a\+chair&memory=stm"
                      r"(&vmin=[-+.e\d]+&vspan=[-+.e\d]+)?")


def test_tile_zoom_and_visible_tiles(stack, browser) -> None:
    """The page's tile arithmetic against hand-computed values, on the default square (409.6 m,
    256-pixel tiles): at 10 px/m a tile pixel of z = 4 (0.1 m) is a screen pixel; at 15 px/m
    log2(409.6 * 15 / 256) = 4.58 rounds to 5, as does 10 px/m at device ratio 2; zooms clamp
    to [0, cell_zoom] (4 for 0.1 m cells). A 512 x 256 px view at 10 px/m centred on (1, 1)
    spans x -24.6..26.6 and y -11.8..13.8 m: tiles x = floor((x + 204.8) / 25.6) = 7..9 and
    y = floor((204.8 - y) / 25.6) = 7..8, row by row; tile (7, 7) has its north-west corner
    at (-25.6, 25.6)."""
    _, _, url = stack
    browser.get(f"{url}/?refresh_ms=3000")
    _until("the page's script", lambda: browser.execute_script("return !!window.crossmaps"))
    got = browser.execute_async_script("""
        const [square, done] = arguments;
        import(new URL("static/mapview.js", location.href).href).then(m => {
          const view = new m.View();
          Object.assign(view, {width: 512, height: 256, cx: 1, cy: 1, pxPerM: 10});
          done({zooms: [10, 15, 0.1, 1e9].map(p => m.tileZoom(square, p))
                         .concat([m.tileZoom(square, 10, 2),
                                  m.tileZoom({...square, cell_zoom: 4}, 15)]),
                tiles: m.visibleTiles(square, 4, view)
                         .map(t => [t.z, t.x, t.y, t.west_m, t.north_m, t.side_m])});
        });""", SQUARE)
    assert got["zooms"] == [4, 5, 0, 22, 5, 4]
    assert [t[:3] for t in got["tiles"]] == [[4, 7, 7], [4, 8, 7], [4, 9, 7], [4, 7, 8],
                                             [4, 8, 8], [4, 9, 8]]
    assert got["tiles"][0][3:] == pytest.approx([-25.6, 25.6, 25.6])
    assert got["tiles"][-1][3:] == pytest.approx([25.6, 0.0, 25.6])
    browser.get("about:blank")


def test_a_big_map_draws_its_heatmap_from_tiles(stack, browser, screenshots) -> None:
    """With the threshold forced to 0 cells (`?tile_cells=0`) the page asks for no JSON
    heatmap and draws XYZ tiles: at the zoom whose pixel is the screen's, the visible ones, on
    the scale of tile (0, 0, 0); and the canvas shows each tile's own pixels where they fall
    (heat where the map is observed, the background where it is not)."""
    from selenium.webdriver.common.by import By

    _, _, url = stack
    driver = browser
    with httpx.Client(base_url=url, timeout=30.0) as http:
        _settle(http)  # the tiles fetched below are the ones drawn
        assert http.get("/api/v1/map").json()["cells"]["stm"] > 0  # the test above mapped
        before = http.get("/api/v1/map").json()["last_update_s"]
        driver.get(f"{url}/?refresh_ms=3000&tile_cells=0")
        _until("the page's script", lambda: driver.execute_script("return !!window.crossmaps"))
        driver.find_element(By.CSS_SELECTOR, "input[name=memory][value=stm]").click()
        driver.find_element(By.ID, "text").send_keys("a chair")
        driver.find_element(By.ID, "ask-button").click()
        state = _until("the tiles drawn", lambda: (
            (s := _page_state(driver))["tiled"] and s["drawn"]["tiles"]
            and all(t["exact"] for t in s["drawn"]["tiles"]) and s), timeout_s=60.0)
        image = _screenshot(driver, screenshots, "page-tiles.png")
        assert _page_state(driver)["drawn"]["tiles"] == state["drawn"]["tiles"]  # unmoved
        assert state["answer"]["targets"] and state["tiles"]["failed"] == 0
        # The scale is the whole square's (tile 0/0/0, fetched first, as it is).
        requested = state["tiles"]["requested"]
        assert all(TILE_URL.fullmatch(u) for u in requested), requested
        assert TILE_URL.fullmatch(requested[0]).groups() == ("0", "0", "0", None)
        whole = http.get(f"/{requested[0]}")
        low, high = (float(whole.headers[f"x-heatmap-{k}"]) for k in ("min", "max"))
        assert state["tiles"]["range"] == {"lo": low, "hi": high, "span": high - low}
        # The zoom whose pixel is the screen's, log2(side * px/m / 256) rounded, and no finer
        # than the map's 0.1 m cell (z = 4).
        zoom = min(4, round(math.log2(409.6 * state["drawn"]["px_per_m"] / 256)))
        drawn = state["drawn"]["tiles"]
        assert {t["z"] for t in drawn} == {zoom} and zoom > 0
        assert all(t["url"] in requested for t in drawn)
        left, top = _canvas_offset(driver)
        heat = background = heat_match = background_match = 0
        for tile in drawn:
            png = http.get(f"/{tile['url']}").content
            pixels = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
            step = tile["size_px"] / 256
            for row in range(1, 255):
                for column in range(1, 255):
                    block = pixels[row - 1:row + 2, column - 1:column + 2].reshape(-1, 4)
                    centre = pixels[row, column]
                    if step < 3 and not (block == centre).all():
                        continue  # an edge: the screen may show its neighbour
                    px = round(left + tile["x_px"] + (column + 0.5) * step)
                    py = round(top + tile["y_px"] + (row + 0.5) * step)
                    if not (0 <= px < image.shape[1] and 0 <= py < image.shape[0]):
                        continue
                    screen = image[py, px].astype(int)
                    if centre[3] == 255:
                        heat += 1
                        heat_match += np.abs(screen - centre[:3]).max() <= 24
                    elif centre[3] == 0:
                        background += 1
                        background_match += np.abs(screen - (16, 14, 13)).max() <= 24
        assert http.get("/api/v1/map").json()["last_update_s"] == before  # the map drawn
        # Grid lines, landmarks, rings and labels cover a few of them.
        assert heat > 50 and heat_match >= 0.8 * heat, (heat, heat_match)
        assert background > 50 and background_match >= 0.8 * background
    driver.get("about:blank")


def test_live_page_in_a_real_browser(stack, browser, screenshots) -> None:
    from selenium.webdriver.common.by import By

    processes, endpoint, url = stack
    driver = browser
    driver.get(f"{url}/?refresh_ms={REFRESH_MS}")
    _until("the page's script", lambda: driver.execute_script("return !!window.crossmaps"))
    # Before the first question: a hint, an empty legend, no target, the favicon served.
    assert driver.find_element(By.ID, "hint").is_displayed()
    assert "no question yet" in driver.find_element(By.ID, "legend-ticks").text
    assert driver.find_element(By.ID, "alert").is_displayed() is False
    with httpx.Client(base_url=url, timeout=30.0) as http:
        assert http.get("/favicon.ico").status_code == 200
        _screenshot(driver, screenshots, "page-before-question.png")

        # Rovers appear and move while they stream.
        for i in range(2):
            processes.spawn(f"bridge{i}", "bridge", "--connect", endpoint, "--source",
                            f"sim:{SCENARIO}", "--source-option", f"rover_index={i}",
                            "--source-option", "rover_count=2", "--speed", SPEED,
                            "--rover-id", f"rover{i}")
        first = _until("two rovers drawn", lambda: (
            (s := _page_state(driver))["drawn"] and len(s["drawn"]["rovers"]) == 2 and s),
            timeout_s=60.0)
        time.sleep(2.5)
        later = _page_state(driver)
        moved = [math.dist((a["x_m"], a["y_m"]), (b["x_m"], b["y_m"]))
                 for a, b in zip(first["drawn"]["rovers"], later["drawn"]["rovers"], strict=True)]
        assert max(moved) > 0.2, moved
        api_rovers = http.get("/api/v1/rovers").json()["rovers"]
        assert sorted(r["rover_id"] for r in api_rovers) == \
            sorted(r["rover_id"] for r in later["drawn"]["rovers"]) == ["rover0", "rover1"]
        assert all(len(r["trajectory"]) > 2 for r in later["rovers"])
        _screenshot(driver, screenshots, "page-rovers-streaming.png")

        # When the rovers are done the map stands still: ask through the page's controls.
        for i in range(2):
            assert processes.wait(f"bridge{i}", 120.0) == 0
        _settle(http)
        driver.find_element(By.CSS_SELECTOR, "input[name=memory][value=ltm]").click()
        box = driver.find_element(By.ID, "text")
        box.clear()
        box.send_keys("a chair")
        driver.find_element(By.ID, "ask-button").click()
        state = _until("the answer drawn", lambda: (
            (s := _page_state(driver))["answer"] and s["answer"]["text"] == "a chair"
            and s["drawn"]["targets"] and s), timeout_s=30.0)
        api = http.post("/api/v1/query", json={"text": "a chair", "memory": "ltm",
                                               "top_k": 5, "include_heatmap": True}).json()
        assert api["targets"], api
        assert state["answer"]["targets"] == api["targets"]
        drawn = state["drawn"]["targets"]
        assert [(d["rank"], d["x_m"], d["y_m"]) for d in drawn] == \
            [(i + 1, t["x_m"], t["y_m"]) for i, t in enumerate(api["targets"])]
        # Read at once: the view's events may redraw the table between two WebDriver calls.
        assert driver.execute_script(
            "return [...document.querySelectorAll('#targets tr')]"
            ".map(r => r.querySelectorAll('td')[1].textContent)") == \
            [f"{t['x_m']:.2f}" for t in api["targets"]]
        # The legend spans the heatmap's scores; grid, scale bar and landmarks are drawn.
        values = [v for row in api["heatmap"]["values"] for v in row if v is not None]
        labels = driver.execute_script(
            "return [...document.querySelectorAll('#legend-ticks span')].map(t => t.innerText)")
        assert len(labels) == 5
        assert (labels[0], labels[-1]) == (f"{min(values):.3f}", f"{max(values):.3f}")
        assert state["drawn"]["grid_step_m"] and state["drawn"]["scale_bar_m"]
        assert state["landmarks"] and state["landmarks"] > 0
        assert state["live"] in ("polling", "events")
        assert "a chair" in driver.find_element(By.ID, "question").text
        image = _screenshot(driver, screenshots, "page-answer.png")
        assert _overflowing(driver) == []
        # The best target's ring is where its map position falls on the canvas.
        left, top = _canvas_offset(driver)
        best = drawn[0]
        px, py = round(left + best["x_px"] + 10), round(top + best["y_px"])
        ring = image[py - 1:py + 2, px - 1:px + 2].reshape(-1, 3).astype(int)
        assert any(np.abs(p - RING_RED).max() <= 40 for p in ring), ring

        # At phone width the page still shows the map and the table.
        driver.set_window_size(390, 844)
        time.sleep(0.5)
        _screenshot(driver, screenshots, "page-phone.png")
        assert driver.find_element(By.ID, "map").size["width"] <= 390
        assert _overflowing(driver) == []
        driver.set_window_size(1280, 900)

        # An error shows as an error, in words, and the stale answer is not left on screen.
        processes.stop("mapper")
        box = driver.find_element(By.ID, "text")
        box.clear()
        box.send_keys("a table")
        driver.find_element(By.ID, "ask-button").click()
        _until("the question's failure", lambda: "could not be answered" in driver.find_element(
            By.ID, "question").text, timeout_s=40.0)
        alert = driver.find_element(By.ID, "alert")
        assert alert.is_displayed() and "error" in alert.get_attribute("class").split()
        assert "refreshed" not in alert.text  # the question's own error, not a refresh's
        assert "map cannot answer" in alert.text or "did not answer" in alert.text, alert.text
        assert alert.value_of_css_property("background-color") == "rgba(59, 18, 20, 1)"
        failed = _page_state(driver)
        assert failed["answer"] is None and failed["drawn"]["targets"] == []
        assert "No target" in driver.find_element(By.ID, "targets").text or \
            "Ask a question" in driver.find_element(By.ID, "targets").text
        _screenshot(driver, screenshots, "page-error.png")


def _overflowing(driver: Any) -> list[str]:
    """With a horizontal scroll bar on the page, the elements that stick out on the right."""
    return driver.execute_script("""
        const root = document.documentElement, out = [];
        if (root.scrollWidth <= root.clientWidth) return out;
        for (const e of document.body.querySelectorAll('*')) {
          const r = e.getBoundingClientRect();
          if (r.width && r.right > root.clientWidth + 1) out.push(`${e.tagName}#${e.id}`);
        }
        return out;""")


def _settle(http: httpx.Client) -> None:
    """Wait until the map stops changing (the last frames leave the encoder and the mapper)."""
    previous = -1
    for _ in range(40):
        fused = sum(r["frames_fused"] for r in http.get("/api/v1/map").json()["rovers"])
        if fused == previous:
            return
        previous = fused
        time.sleep(0.5)
