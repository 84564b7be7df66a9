// The live map page: rovers and their tracks, LTM landmarks, and the answer to a question
// (heatmap and numbered targets), refreshed from the views' event stream where the service has
// views, otherwise by polling. Same-origin requests only: a browser that was asked for the token
// (HTTP Basic) sends it again with each of them.
import {View, draw, heatmapImage, tileZoom, viridisCss, visibleTiles} from "./mapview.js";

const params = new URLSearchParams(location.search);
const ROVERS_MS = Number(params.get("refresh_ms")) || 1000;
const LANDMARKS_MS = 5 * ROVERS_MS;
const ANSWER_POLL_MS = 3 * ROVERS_MS;
const ANSWER_WITH_EVENTS_MS = 10 * ROVERS_MS;
const TOP_K = 5;
/** From this many stored cells (STM + LTM, GET /api/v1/map) the heatmap comes as XYZ tiles
 * instead of one JSON value per cell (`?tile_cells=0`: always tiles). */
const TILE_MIN_CELLS = params.has("tile_cells") ? Number(params.get("tile_cells")) : 200000;
const MAX_TILES = 256;  // tiles kept per answer: a few screens' worth (256 KiB each decoded)

const $ = id => document.getElementById(id);
const canvas = $("map");
const ctx = canvas.getContext("2d");
const view = new View();
const state = {
  answer: null,        // the last good answer: {text, memory, result, heat, received_ms}
  asking: null,        // the question being answered: {text, memory}
  failed: false,       // the question asked could not be answered
  stale: false,        // the answer could not be refreshed
  rovers: [], roversAt: 0, roversStale: false,
  landmarks: null, map: null,
  tiles: null,         // the tiles of one question, memory and map: see tilesFor
  live: "none",        // "events" | "polling" | "none"
  autoFit: true, drawn: null, errors: [], requests: 0,
};
let events = null, viewId = null, answerTimer = null, inFlight = false;

// ------------------------------------------------------------------------------ errors

/** A failed response in words, for an operator. */
async function explain(response) {
  let body = null;
  try { body = await response.json(); } catch (e) { /* not JSON */ }
  const detail = body && typeof body.detail === "string" ? body.detail : "";
  if (response.status === 422 && body && Array.isArray(body.detail)) {
    const why = body.detail.map(d => {
      const where = (d.loc || []).filter(p => p !== "body" && p !== "query").join(".");
      return where ? `${where}: ${d.msg}` : d.msg;
    }).join("; ");
    return `The question was not accepted: ${why}.`;
  }
  const code = body && body.error;
  if (response.status === 401) return "This server needs its access token: reload the page and give it.";
  if (code === "upstream_unavailable")
    return `The map cannot answer right now: no mapper or encoder is reachable (${detail}).`;
  if (code === "upstream_timeout") return `The map did not answer in time (${detail}).`;
  if (code === "upstream_error") return `The map answered with an error: ${detail}.`;
  if (code === "empty") return `Nothing is mapped in this memory yet (${detail}).`;
  return `The request failed with HTTP ${response.status}${detail ? ": " + detail : ""}.`;
}

/** An error about the question (#alert) or a warning about the live data (#notice). */
function showAlert(text, kind = "error") {
  const box = $(kind === "error" ? "alert" : "notice");
  box.textContent = text;
  box.hidden = false;
  state.errors.push({kind, text, at_ms: Date.now()});
}

function clearAlert(kind = "error") { $(kind === "error" ? "alert" : "notice").hidden = true; }

async function getJson(url, init) {
  state.requests += 1;
  let response;
  try {
    response = await fetch(url, init);
  } catch (e) {
    throw new Error(`The query service cannot be reached (${e.message}).`);
  }
  if (!response.ok) throw new Error(await explain(response));
  return response.json();
}

// ------------------------------------------------------------------------------ drawing

function resize() {
  const ratio = window.devicePixelRatio || 1;
  const box = canvas.getBoundingClientRect();
  view.width = Math.max(1, box.width); view.height = Math.max(1, box.height);
  canvas.width = Math.round(view.width * ratio); canvas.height = Math.round(view.height * ratio);
  ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
  if (state.autoFit) fitView();
  render();
}

function extent() {
  const boxes = [];
  const heat = state.answer && state.answer.heat;
  if (heat) boxes.push([heat.origin_m[0], heat.origin_m[1], heat.origin_m[0] + heat.width *
                        heat.resolution_m, heat.origin_m[1] + heat.height * heat.resolution_m]);
  if (state.map && state.map.extent) {
    const e = state.map.extent;
    boxes.push([e.x_min_m, e.y_min_m, e.x_max_m, e.y_max_m]);
  }
  for (const r of state.rovers) for (const [x, y] of r.trajectory) boxes.push([x, y, x, y]);
  if (!boxes.length) return null;
  return boxes.reduce((a, b) => [Math.min(a[0], b[0]), Math.min(a[1], b[1]),
                                 Math.max(a[2], b[2]), Math.max(a[3], b[3])]);
}

function fitView() {
  const box = extent();
  if (box) view.fit(box); else view.fit([-5, -5, 5, 5]);
}

// ------------------------------------------------------------------------------ tiles

function mapCells(map) { return (map.cells.stm ?? 0) + (map.cells.ltm ?? 0); }

function tileUrl(tiles, z, x, y, scaled = true) {
  const query = {text: tiles.text, memory: tiles.memory};
  if (scaled) Object.assign(query, {vmin: tiles.range.lo, vspan: tiles.range.span});
  return `api/v1/heatmap/${z}/${x}/${y}.png?${new URLSearchParams(query)}`;
}

async function fetchTile(url) {
  state.requests += 1;
  const response = await fetch(url);
  if (!response.ok) throw new Error(await explain(response));
  return {response, image: await createImageBitmap(await response.blob())};
}

/** The tiles of this answer: one cache per question, memory and map stamp (a new map is a
 * new picture), the earlier one kept to draw from until the new tiles arrive. The colour
 * scale of every tile is the range of tile (0, 0, 0), the whole square (X-Heatmap-Min/Max),
 * so neighbouring tiles and zooms agree; that tile is the first fetched and is cached as it
 * is, its own range being the scale. */
function tilesFor(answer) {
  const key = JSON.stringify([answer.text, answer.memory, answer.result.map_stamp_s]);
  if (state.tiles && state.tiles.key === key) return;
  const same = state.tiles && state.tiles.text === answer.text &&
    state.tiles.memory === answer.memory && state.tiles.range;
  const previous = same ? state.tiles.images : new Map();  // another question: none of its tiles
  const tiles = {key, text: answer.text, memory: answer.memory, square: state.map.tiles,
                 range: null, images: new Map(), previous, requested: [], failed: 0};
  state.tiles = tiles;
  const url = tileUrl(tiles, 0, 0, 0, false);
  tiles.requested.push(url);
  fetchTile(url).then(({response, image}) => {
    const lo = Number(response.headers.get("X-Heatmap-Min"));
    const hi = Number(response.headers.get("X-Heatmap-Max"));
    const ok = Number.isFinite(lo) && Number.isFinite(hi);
    tiles.range = {lo: ok ? lo : 0, hi: ok ? hi : 1, span: ok && hi > lo ? hi - lo : 1};
    tiles.images.set("0/0/0", image);
    if (state.tiles === tiles) { renderLegend(); render(); }
  }).catch(e => tileFailed(tiles, e));
}

function tileFailed(tiles, error) {
  tiles.failed += 1;
  if (tiles.failed === 1 && state.tiles === tiles)
    showAlert(`Heatmap tiles could not be loaded. ${error.message}`, "warning");
}

function loadTile(tiles, z, x, y) {
  const key = `${z}/${x}/${y}`;
  if (tiles.images.has(key)) return;
  for (const [old, image] of tiles.images) {  // the oldest first; the scale's tile stays
    if (tiles.images.size < MAX_TILES) break;
    if (old === "0/0/0") continue;
    if (image) image.close();
    tiles.images.delete(old);
  }
  tiles.images.set(key, null);  // in flight (or failed: not asked again for this answer)
  const url = tileUrl(tiles, z, x, y);
  tiles.requested.push(url);
  fetchTile(url).then(({image}) => {
    tiles.images.set(key, image);
    if (state.tiles === tiles) render();
  }).catch(e => tileFailed(tiles, e));
}

/** What to draw for the visible tiles at the zoom of the screen's pixel: each tile's image,
 * else the earlier map's, else the part of its nearest loaded ancestor. */
function tileLayer() {
  const tiles = state.tiles;
  if (!tiles || !tiles.range) return null;
  const square = tiles.square;
  const z = tileZoom(square, view.pxPerM, window.devicePixelRatio || 1);
  return visibleTiles(square, z, view).map(t => {
    const key = `${t.z}/${t.x}/${t.y}`;
    loadTile(tiles, t.z, t.x, t.y);
    const url = tileUrl(tiles, t.z, t.x, t.y);
    const image = tiles.images.get(key) || tiles.previous.get(key);
    if (image) return {...t, image, sx: 0, sy: 0, sw: square.tile_px, exact: true, url};
    for (let d = 1; d <= t.z; d++) {
      const parent = tiles.images.get(`${t.z - d}/${t.x >> d}/${t.y >> d}`);
      if (!parent) continue;
      const sw = square.tile_px / 2 ** d;
      return {...t, image: parent, sx: (t.x - ((t.x >> d) << d)) * sw,
              sy: (t.y - ((t.y >> d) << d)) * sw, sw, exact: false, url};
    }
    return {...t, image: null, exact: false, url};
  });
}

function render() {
  if (state.autoFit) fitView();
  const answer = state.answer;
  state.drawn = draw(ctx, view, {
    heat: answer && answer.heat, tiles: answer && answer.tiled ? tileLayer() : null,
    landmarks: state.landmarks, rovers: state.rovers,
    targets: answer ? answer.result.targets : [], stale: state.stale,
    roversStale: state.roversStale,
  });
}

function renderLegend() {
  const answer = state.answer;
  const range = answer && answer.tiled && state.tiles ? state.tiles.range : null;
  const heat = answer && (answer.heat ? answer.heat.image : range);
  const ticks = $("legend-ticks");
  ticks.replaceChildren();
  $("legend").classList.toggle("empty", !heat);
  $("legend-bar").style.background = "linear-gradient(to right, " +
    Array.from({length: 9}, (_, i) => viridisCss(i * 255 / 8)).join(", ") + ")";
  if (!heat) {
    const span = document.createElement("span");
    span.className = "legend-empty";
    span.textContent = "no question yet: ask one to colour the map by its score";
    ticks.appendChild(span);
    return;
  }
  const {lo, hi} = heat;
  for (let i = 0; i <= 4; i++) {
    const span = document.createElement("span");
    span.style.left = `${i * 25}%`;
    span.textContent = (lo + (hi - lo) * i / 4).toFixed(3);
    ticks.appendChild(span);
  }
}

function ago(ms) {
  const s = ms / 1000;
  return s < 1 ? "just now" : s < 120 ? `${s.toFixed(0)} s ago` : `${(s / 60).toFixed(0)} min ago`;
}

function describeAnswer() {
  const line = $("question");
  line.replaceChildren();
  const answer = state.answer;
  if (!answer) {
    line.textContent = !state.asking ? "No question yet."
      : state.failed ? `\u201c${state.asking.text}\u201d could not be answered: see the error above.`
      : `Asking \u201c${state.asking.text}\u201d\u2026`;
    return;
  }
  const r = answer.result;
  const parts = [`\u201c${answer.text}\u201d in the ${answer.memory.toUpperCase()} memory`,
                 `${r.targets.length} target${r.targets.length === 1 ? "" : "s"}`,
                 `${r.cells_scored} map cells scored`,
                 `answered ${ago(Date.now() - answer.received_ms)}`];
  if (r.map_stamp_s !== null) parts.push(`map at sensor time ${r.map_stamp_s.toFixed(1)} s`);
  parts.push(state.live === "events" ? "live: pushed by a view"
             : state.live === "polling" ? `live: refreshed every ${ANSWER_POLL_MS / 1000} s`
             : "not refreshed");
  line.append(document.createTextNode(parts.join(" \u00b7 ")));
  if (state.stale) {
    const stale = document.createElement("span");
    stale.className = "stale";
    stale.textContent = " \u00b7 stale: the last refresh failed";
    line.append(stale);
  }
}

function listTargets() {
  const body = $("targets");
  body.replaceChildren();
  const targets = state.answer ? state.answer.result.targets : [];
  if (!targets.length) {
    const row = body.insertRow(); row.className = "empty";
    const cell = row.insertCell(); cell.colSpan = 6;
    cell.textContent = state.answer ? "No target: nothing scored in this memory."
                                    : "Ask a question to list its targets.";
    return;
  }
  targets.forEach((t, i) => {
    const row = body.insertRow();
    row.dataset.xM = t.x_m; row.dataset.yM = t.y_m;
    [i + 1, t.x_m.toFixed(2), t.y_m.toFixed(2), t.score.toFixed(3), t.confidence.toFixed(2),
     t.probability.toFixed(2)]
      .forEach(v => { row.insertCell().textContent = v; });
  });
}

function listRovers() {
  const body = $("rovers");
  body.replaceChildren();
  if (!state.rovers.length) {
    const row = body.insertRow(); row.className = "empty";
    const cell = row.insertCell(); cell.colSpan = 6;
    cell.textContent = "No rover has reached the map yet.";
    return;
  }
  const frames = new Map(((state.map && state.map.rovers) || []).map(r => [r.rover_id,
                                                                          r.frames_fused]));
  const since = Date.now() - state.roversAt;
  for (const r of state.rovers) {
    const row = body.insertRow();
    const age = r.update_age_s === null ? "\u2013" : ago(r.update_age_s * 1000 + since);
    const heading = ((90 - r.yaw_rad * 180 / Math.PI) % 360 + 360) % 360;  // compass, N = +y
    [r.rover_id, r.x_m.toFixed(2), r.y_m.toFixed(2), `${heading.toFixed(0)}\u00b0`,
     frames.get(r.rover_id) ?? "\u2013", age].forEach(v => { row.insertCell().textContent = v; });
  }
}

function describeMap() {
  const map = state.map;
  if (!map) return;
  const rovers = map.rovers.length;
  $("mapinfo").textContent =
    `Stored cells: STM ${map.cells.stm ?? 0}, LTM ${map.cells.ltm ?? 0}, summed over ` +
    `${rovers} rover layer${rovers === 1 ? "" : "s"}; an answer scores each map cell once, so ` +
    `where rovers saw the same place its count is lower. Landmarks drawn: ` +
    `${state.landmarks ? state.landmarks.cells : 0} LTM cells.`;
}

function refreshText() { describeAnswer(); listRovers(); }

// ------------------------------------------------------------------------------ data

async function pollRovers() {
  try {
    const body = await getJson(`api/v1/rovers?points=400`);
    state.rovers = body.rovers; state.roversAt = Date.now();
    if (state.roversStale) { state.roversStale = false; clearAlert("warning"); }
  } catch (e) {
    if (!state.roversStale) showAlert(`Rover positions are not updating. ${e.message}`, "warning");
    state.roversStale = true;
  }
  listRovers(); render();
}

async function pollLandmarks() {
  try {
    const [body, map] = await Promise.all([getJson("api/v1/landmarks"), getJson("api/v1/map")]);
    state.map = map;
    const grid = body.confidence;
    const centres = [];
    if (grid) grid.values.forEach((row, r) => row.forEach((v, c) => {
      if (v !== null) centres.push([grid.origin_m[0] + (c + 0.5) * grid.resolution_m,
                                    grid.origin_m[1] + (r + 0.5) * grid.resolution_m]);
    }));
    state.landmarks = {cells: body.cells, centres,
                       resolution_m: grid ? grid.resolution_m : 0.1};
    describeMap(); render();
  } catch (e) {
    /* the rovers' poll reports an unreachable service */
  }
}

/** Ask (or re-ask) the current question: one answer carries both the targets and the heatmap,
 * so the rings drawn are the targets of the heatmap drawn. */
async function fetchAnswer(question, asked) {
  if (inFlight && !asked) return;  // a refresh waits for the answer in flight
  inFlight = true;
  try {
    if (!state.map) state.map = await getJson("api/v1/map");  // big or small: tiles or JSON
    const tiled = mapCells(state.map) >= TILE_MIN_CELLS;
    const result = await getJson("api/v1/query", {
      method: "POST", headers: {"Content-Type": "application/json"},
      body: JSON.stringify({text: question.text, memory: question.memory, top_k: TOP_K,
                            include_heatmap: !tiled})});
    if (state.asking !== question) return;  // another question was asked meanwhile
    const heat = result.heatmap ? {...result.heatmap, image: heatmapImage(result.heatmap)} : null;
    state.answer = {text: question.text, memory: question.memory, result, heat, tiled,
                    received_ms: Date.now()};
    if (tiled) tilesFor(state.answer);
    state.stale = false;
    clearAlert();
    if (asked) state.autoFit = true;
  } catch (e) {
    if (state.asking !== question) return;
    if (asked) {
      state.answer = null;  // a failed question leaves no earlier answer on screen
      state.failed = true;
      showAlert(e.message);
    } else {
      state.stale = true;
      showAlert(`The answer could not be refreshed; what is drawn may be out of date. ${e.message}`);
    }
  } finally {
    inFlight = false;
    describeAnswer(); listTargets(); renderLegend(); render();
    $("hint").hidden = state.answer !== null || state.asking !== null;
  }
}

function stopLive() {
  if (events) { events.close(); events = null; }
  if (viewId) { fetch(`api/v1/views/${viewId}`, {method: "DELETE"}).catch(() => {}); viewId = null; }
  if (answerTimer) { clearInterval(answerTimer); answerTimer = null; }
  state.live = "none";
}

/** Follow the question live: a view's events where the service has views, else a poll. */
async function followLive(question) {
  stopLive();
  let response = null;
  try {
    response = await fetch("api/v1/views", {
      method: "POST", headers: {"Content-Type": "application/json"},
      body: JSON.stringify({texts: [question.text], memory: question.memory, top_k: TOP_K,
                            intent: "inspect", min_interval_s: 1})});
  } catch (e) { response = null; }
  if (state.asking !== question) return;
  if (response && response.ok) {
    viewId = (await response.json()).id;
    events = new EventSource(`api/v1/views/${encodeURIComponent(viewId)}/events`);
    events.addEventListener("answer", () => fetchAnswer(question, false));
    events.onerror = () => {
      if (state.asking === question && state.live === "events") {
        events.close(); events = null; state.live = "polling";
        answerTimer = setInterval(() => fetchAnswer(question, false), ANSWER_POLL_MS);
      }
    };
    state.live = "events";
    answerTimer = setInterval(() => fetchAnswer(question, false), ANSWER_WITH_EVENTS_MS);
  } else {
    state.live = "polling";  // 404: this service has no views (or it refused this one)
    answerTimer = setInterval(() => fetchAnswer(question, false), ANSWER_POLL_MS);
  }
  describeAnswer();
}

async function ask(event) {
  if (event) event.preventDefault();
  const text = $("text").value;
  if (!text.trim()) {
    showAlert("Type what to look for first, for example \u201ca chair\u201d.");
    return;
  }
  const memory = document.querySelector("input[name=memory]:checked").value;
  const question = {text, memory};
  state.asking = question; state.answer = null; state.stale = false; state.failed = false;
  state.tiles = null;
  clearAlert();  // an earlier question's error is not this one's
  stopLive();
  describeAnswer(); listTargets(); renderLegend(); render();
  $("hint").hidden = true;
  await fetchAnswer(question, true);
  if (state.answer && state.asking === question) followLive(question);
}

// ------------------------------------------------------------------------------ pan, zoom, hover

const pointers = new Map();
let pinch = null;

canvas.addEventListener("pointerdown", e => {
  canvas.setPointerCapture(e.pointerId);
  pointers.set(e.pointerId, [e.offsetX, e.offsetY]);
  canvas.classList.add("panning");
});
canvas.addEventListener("pointermove", e => {
  const last = pointers.get(e.pointerId);
  if (last) {
    if (pointers.size === 2) {
      const [a, b] = [...pointers.values()];
      const distance = Math.hypot(a[0] - b[0], a[1] - b[1]);
      pointers.set(e.pointerId, [e.offsetX, e.offsetY]);
      const [c, d] = [...pointers.values()];
      const now = Math.hypot(c[0] - d[0], c[1] - d[1]);
      if (pinch !== null && distance > 0) {
        view.zoomAt(now / distance, (c[0] + d[0]) / 2, (c[1] + d[1]) / 2);
      }
      pinch = now;
    } else {
      view.pan(e.offsetX - last[0], e.offsetY - last[1]);
      pointers.set(e.pointerId, [e.offsetX, e.offsetY]);
    }
    state.autoFit = false;
    render();
  }
  hover(e.offsetX, e.offsetY);
});
function release(e) {
  pointers.delete(e.pointerId); pinch = null;
  if (!pointers.size) canvas.classList.remove("panning");
}
canvas.addEventListener("pointerup", release);
canvas.addEventListener("pointercancel", release);
canvas.addEventListener("pointerleave", () => { $("hover").hidden = true; });
canvas.addEventListener("wheel", e => {
  e.preventDefault();
  view.zoomAt(Math.exp(-e.deltaY / 500), e.offsetX, e.offsetY);
  state.autoFit = false; render();
}, {passive: false});
$("zoom-in").addEventListener("click", () => {
  view.zoomAt(1.5, view.width / 2, view.height / 2); state.autoFit = false; render();
});
$("zoom-out").addEventListener("click", () => {
  view.zoomAt(1 / 1.5, view.width / 2, view.height / 2); state.autoFit = false; render();
});
$("fit").addEventListener("click", () => { state.autoFit = true; render(); });

function hover(px, py) {
  const [x, y] = view.toMap(px, py);
  let text = `x ${x.toFixed(2)} m, y ${y.toFixed(2)} m`;
  const heat = state.answer && state.answer.heat;
  if (heat) {
    const c = Math.floor((x - heat.origin_m[0]) / heat.resolution_m);
    const r = Math.floor((y - heat.origin_m[1]) / heat.resolution_m);
    const v = r >= 0 && r < heat.height && c >= 0 && c < heat.width ? heat.values[r][c] : null;
    text += v === null ? " \u00b7 not observed" : ` \u00b7 score ${v.toFixed(3)}`;
  }
  const near = (state.drawn ? [...state.drawn.targets, ...state.drawn.rovers] : [])
    .find(d => Math.hypot(d.x_px - px, d.y_px - py) < 14);
  if (near) text += near.rank ? ` \u00b7 target ${near.rank}` : ` \u00b7 ${near.rover_id}`;
  const box = $("hover");
  box.textContent = text; box.hidden = false;
}

// ------------------------------------------------------------------------------ start

$("ask").addEventListener("submit", ask);
document.querySelectorAll("input[name=memory]").forEach(radio => radio.addEventListener(
  "change", () => { if ($("text").value.trim()) ask(); }));
window.addEventListener("resize", resize);
window.addEventListener("beforeunload", stopLive);
// For tests and the curious: what is drawn where (CSS pixels of the canvas).
window.crossmaps = {
  state: () => ({answer: state.answer && {text: state.answer.text, memory: state.answer.memory,
                                          targets: state.answer.result.targets,
                                          cells_scored: state.answer.result.cells_scored},
                 drawn: state.drawn, live: state.live, stale: state.stale,
                 rovers: state.rovers, errors: state.errors,
                 landmarks: state.landmarks ? state.landmarks.cells : null,
                 tiled: !!(state.answer && state.answer.tiled),
                 tiles: state.tiles && {range: state.tiles.range, requested: state.tiles.requested,
                                        failed: state.tiles.failed}}),
  answeredAt: () => (state.answer ? state.answer.received_ms : null),
};
resize();
renderLegend(); listTargets(); listRovers();
pollRovers(); pollLandmarks();
setInterval(pollRovers, ROVERS_MS);
setInterval(pollLandmarks, LANDMARKS_MS);
setInterval(refreshText, 1000);
