// The map canvas: a view transform (pan and zoom over map metres, north up) and the layers
// drawn on it: heatmap, metre grid and axis numbers, landmarks, rover tracks and headings,
// numbered targets, scale bar. Plain ES module, no dependencies.

// OpenCV's COLORMAP_VIRIDIS, 256 RGB entries: the same colours as /api/v1/heatmap.png.
const VIRIDIS_HEX = "44015444025645045745055946075a46085c460a5d460b5e470d60470e6147106347116447136548146748166848176948186a481a6c481b6d481c6e481d6f481f70482071482173482374482475482576482677482878482979472a7a472c7a472d7b472e7c472f7d46307e46327e46337f463480453581453781453882443983443a83443b84433d84433e85423f854240864241864142874144874045884046883f47883f48893e49893e4a893e4c8a3d4d8a3d4e8a3c4f8a3c508b3b518b3b528b3a538b3a548c39558c39568c38588c38598c375a8c375b8d365c8d365d8d355e8d355f8d34608d34618d33628d33638d32648e32658e31668e31678e31688e30698e306a8e2f6b8e2f6c8e2e6d8e2e6e8e2e6f8e2d708e2d718e2c718e2c728e2c738e2b748e2b758e2a768e2a778e2a788e29798e297a8e297b8e287c8e287d8e277e8e277f8e27808e26818e26828e26828e25838e25848e25858e24868e24878e23888e23898e238a8d228b8d228c8d228d8d218e8d218f8d21908d21918c20928c20928c20938c1f948c1f958b1f968b1f978b1f988b1f998a1f9a8a1e9b8a1e9c891e9d891f9e891f9f881fa0881fa1881fa1871fa28720a38620a48621a58521a68522a78522a88423a98324aa8325ab8225ac8226ad8127ad8128ae8029af7f2ab07f2cb17e2db27d2eb37c2fb47c31b57b32b67a34b67935b77937b87838b9773aba763bbb753dbc743fbc7340bd7242be7144bf7046c06f48c16e4ac16d4cc26c4ec36b50c46a52c56954c56856c66758c7655ac8645cc8635ec96260ca6063cb5f65cb5e67cc5c69cd5b6ccd5a6ece5870cf5773d05675d05477d1537ad1517cd2507fd34e81d34d84d44b86d54989d5488bd6468ed64590d74393d74195d84098d83e9bd93c9dd93ba0da39a2da37a5db36a8db34aadc32addc30b0dd2fb2dd2db5de2bb8de29bade28bddf26c0df25c2df23c5e021c8e020cae11fcde11dd0e11cd2e21bd5e21ad8e219dae319dde318dfe318e2e418e5e419e7e419eae51aece51befe51cf1e51df4e61ef6e620f8e621fbe723fde725";
export const VIRIDIS = Array.from({length: 256}, (_, i) =>
  [0, 2, 4].map(k => parseInt(VIRIDIS_HEX.substr(i * 6 + k, 2), 16)));
export const ROVER_COLOURS = ["#4fc3f7", "#ffb74d", "#ba68c8", "#81c784", "#f06292",
                              "#fff176", "#90a4ae", "#e57373"];
const NICE_STEPS = [0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000];

export function viridisCss(level) {
  const [r, g, b] = VIRIDIS[Math.max(0, Math.min(255, Math.round(level)))];
  return `rgb(${r}, ${g}, ${b})`;
}

/** The smallest step of NICE_STEPS that is at least minPx on screen at this zoom. */
export function niceStep(pxPerM, minPx) {
  return NICE_STEPS.find(step => step * pxPerM >= minPx) ?? NICE_STEPS[NICE_STEPS.length - 1];
}

/** Pan and zoom: the map point at the canvas centre and the pixels per metre. */
export class View {
  constructor() { this.cx = 0; this.cy = 0; this.pxPerM = 40; this.width = 1; this.height = 1; }
  toScreen(x, y) {
    return [this.width / 2 + (x - this.cx) * this.pxPerM,
            this.height / 2 - (y - this.cy) * this.pxPerM];
  }
  toMap(px, py) {
    return [this.cx + (px - this.width / 2) / this.pxPerM,
            this.cy - (py - this.height / 2) / this.pxPerM];
  }
  /** Show the box [x0, y0, x1, y1] (metres) whole, with a margin. */
  fit(box) {
    const [x0, y0, x1, y1] = box;
    const w = Math.max(x1 - x0, 1), h = Math.max(y1 - y0, 1);
    this.cx = (x0 + x1) / 2; this.cy = (y0 + y1) / 2;
    this.pxPerM = Math.max(2, Math.min(400, 0.9 * Math.min(this.width / w, this.height / h)));
  }
  /** Zoom by factor, keeping the map point under (px, py) where it is. */
  zoomAt(factor, px, py) {
    const [x, y] = this.toMap(px, py);
    this.pxPerM = Math.max(2, Math.min(400, this.pxPerM * factor));
    const [nx, ny] = this.toMap(px, py);
    this.cx += x - nx; this.cy += y - ny;
  }
  pan(dxPx, dyPx) { this.cx -= dxPx / this.pxPerM; this.cy += dyPx / this.pxPerM; }
}

/** An offscreen canvas of a heatmap grid (row 0 = south), one pixel per cell, and its range. */
export function heatmapImage(heat) {
  let lo = Infinity, hi = -Infinity;
  for (const row of heat.values) for (const v of row) {
    if (v !== null) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  }
  const canvas = document.createElement("canvas");
  canvas.width = heat.width; canvas.height = heat.height;
  const ctx = canvas.getContext("2d");
  const image = ctx.createImageData(heat.width, heat.height);
  const span = hi - lo;
  heat.values.forEach((row, r) => {
    const y = heat.height - 1 - r;  // north up
    row.forEach((v, c) => {
      if (v === null) return;
      const [red, green, blue] = VIRIDIS[Math.round(span > 0 ? (v - lo) / span * 255 : 127.5)];
      const at = (y * heat.width + c) * 4;
      image.data[at] = red; image.data[at + 1] = green; image.data[at + 2] = blue;
      image.data[at + 3] = 255;
    });
  });
  ctx.putImageData(image, 0, 0);
  return {canvas, lo, hi};
}

/** The XYZ zoom whose pixel is closest to a device pixel (nearest in log scale): a tile pixel
 * of zoom z is side_m / (tile_px 2^z) metres, a device pixel 1 / (pxPerM ratio) metres. No
 * deeper than the zoom of one pixel per map cell (`cell_zoom`): closer, its tiles are drawn
 * larger. */
export function tileZoom(square, pxPerM, ratio = 1) {
  const z = Math.round(Math.log2(square.side_m * pxPerM * ratio / square.tile_px));
  return Math.max(0, Math.min(square.cell_zoom, z));
}

/** The tiles of zoom z that meet the view, x east and y south from the square's north-west
 * corner: [{z, x, y, west_m, north_m, side_m}]. */
export function visibleTiles(square, z, view) {
  const count = 2 ** z, side = square.side_m / count;
  const west = square.origin_m[0], north = square.origin_m[1] + square.side_m;
  const [mx0, my1] = view.toMap(0, 0), [mx1, my0] = view.toMap(view.width, view.height);
  const x0 = Math.max(0, Math.floor((mx0 - west) / side));
  const x1 = Math.min(count - 1, Math.floor((mx1 - west) / side));
  const y0 = Math.max(0, Math.floor((north - my1) / side));
  const y1 = Math.min(count - 1, Math.floor((north - my0) / side));
  const tiles = [];
  for (let y = y0; y <= y1; y++) for (let x = x0; x <= x1; x++) {
    tiles.push({z, x, y, west_m: west + x * side, north_m: north - y * side, side_m: side});
  }
  return tiles;
}

function label(ctx, text, x, y, align, colour = "#e6e6e6") {
  ctx.font = "12px system-ui, sans-serif";
  ctx.textAlign = align; ctx.textBaseline = "middle";
  const w = ctx.measureText(text).width;
  const left = align === "left" ? x : align === "right" ? x - w : x - w / 2;
  ctx.fillStyle = "rgba(13, 14, 16, 0.8)";
  ctx.fillRect(left - 3, y - 8, w + 6, 16);
  ctx.fillStyle = colour;
  ctx.fillText(text, x, y);
}

function fmt(value, step) {
  const digits = step >= 1 ? 0 : step >= 0.1 ? 1 : 2;
  return value.toFixed(digits);
}

/** Everything drawn, in draw order; returns what was drawn where (for hover and tests). */
export function draw(ctx, view, layers) {
  const {heat, tiles, landmarks, rovers, targets, stale, roversStale} = layers;
  const drawn = {targets: [], rovers: [], grid_step_m: null, scale_bar_m: null, heatmap: null,
                 tiles: null, px_per_m: view.pxPerM};
  ctx.fillStyle = "#0d0e10";
  ctx.fillRect(0, 0, view.width, view.height);
  if (tiles) {
    // Each tile's image, or the part of a coarser one (sx, sy, sw) while it loads.
    ctx.save();
    ctx.imageSmoothingEnabled = false;
    ctx.globalAlpha = stale ? 0.35 : 1;
    drawn.tiles = [];
    for (const t of tiles) {
      const [x, y] = view.toScreen(t.west_m, t.north_m);
      const size = t.side_m * view.pxPerM;
      if (t.image) ctx.drawImage(t.image, t.sx, t.sy, t.sw, t.sw, x, y, size, size);
      drawn.tiles.push({z: t.z, x: t.x, y: t.y, x_px: x, y_px: y, size_px: size,
                        exact: t.exact, url: t.url});
    }
    ctx.restore();
  }
  if (heat) {
    const [x0, y1] = view.toScreen(heat.origin_m[0], heat.origin_m[1] + heat.height * heat.resolution_m);
    const size = heat.resolution_m * view.pxPerM;
    ctx.save();
    ctx.imageSmoothingEnabled = false;
    ctx.globalAlpha = stale ? 0.35 : 1;
    ctx.drawImage(heat.image.canvas, x0, y1, heat.width * size, heat.height * size);
    ctx.restore();
    drawn.heatmap = {x_px: x0, y_px: y1, cell_px: size};
  }
  if (landmarks) {
    // Over a heatmap the landmarks are small marks that leave its colours readable.
    const size = Math.max(1.5, landmarks.resolution_m * view.pxPerM * (heat ? 0.22 : 0.5));
    ctx.fillStyle = heat ? "rgba(255, 255, 255, 0.5)" : "rgba(235, 235, 235, 0.6)";
    for (const [x, y] of landmarks.centres) {
      const [px, py] = view.toScreen(x, y);
      if (px < -size || py < -size || px > view.width + size || py > view.height + size) continue;
      ctx.fillRect(px - size / 2, py - size / 2, size, size);
    }
  }
  // The metre grid over everything mapped, then its numbers along the left and bottom edges.
  const step = niceStep(view.pxPerM, 48);
  drawn.grid_step_m = step;
  const [mx0, my1] = view.toMap(0, 0), [mx1, my0] = view.toMap(view.width, view.height);
  ctx.strokeStyle = "rgba(255, 255, 255, 0.22)";
  ctx.lineWidth = 1;
  ctx.beginPath();
  for (let x = Math.ceil(mx0 / step) * step; x <= mx1; x += step) {
    const px = Math.round(view.toScreen(x, 0)[0]) + 0.5;
    ctx.moveTo(px, 0); ctx.lineTo(px, view.height);
  }
  for (let y = Math.ceil(my0 / step) * step; y <= my1; y += step) {
    const py = Math.round(view.toScreen(0, y)[1]) + 0.5;
    ctx.moveTo(0, py); ctx.lineTo(view.width, py);
  }
  ctx.stroke();
  for (let x = Math.ceil(mx0 / step) * step; x <= mx1; x += step) {
    const px = view.toScreen(x, 0)[0];
    if (px > 40 && px < view.width - 56) label(ctx, fmt(x, step), px, view.height - 10, "center");
  }
  for (let y = Math.ceil(my0 / step) * step; y <= my1; y += step) {
    const py = view.toScreen(0, y)[1];
    if (py > 20 && py < view.height - 28) label(ctx, fmt(y, step), 4, py, "left");
  }
  label(ctx, "x (m)", view.width - 6, view.height - 10, "right", "#9aa3ad");
  label(ctx, "y (m)", 4, 12, "left", "#9aa3ad");
  const ids = (rovers || []).map(r => r.rover_id).sort();
  (rovers || []).forEach(rover => {
    const i = ids.indexOf(rover.rover_id);  // a rover keeps its colour whatever the order
    const colour = roversStale ? "#757575" : ROVER_COLOURS[i % ROVER_COLOURS.length];
    if (rover.trajectory.length > 1) {
      ctx.strokeStyle = colour; ctx.globalAlpha = 0.8; ctx.lineWidth = 2;
      ctx.beginPath();
      rover.trajectory.forEach(([x, y], k) => {
        const [px, py] = view.toScreen(x, y);
        if (k === 0) ctx.moveTo(px, py); else ctx.lineTo(px, py);
      });
      ctx.stroke();
      ctx.globalAlpha = 1;
    }
    const [px, py] = view.toScreen(rover.x_m, rover.y_m);
    ctx.save();
    ctx.translate(px, py);
    ctx.rotate(-rover.yaw_rad);  // screen y points down
    ctx.beginPath();
    ctx.moveTo(13, 0); ctx.lineTo(-8, 7.5); ctx.lineTo(-4, 0); ctx.lineTo(-8, -7.5);
    ctx.closePath();
    ctx.fillStyle = colour; ctx.fill();
    ctx.lineWidth = 1.5; ctx.strokeStyle = "#000"; ctx.stroke();
    ctx.restore();
    label(ctx, rover.rover_id, px + 12, py + 14, "left", colour);
    drawn.rovers.push({rover_id: rover.rover_id, x_m: rover.x_m, y_m: rover.y_m,
                       yaw_rad: rover.yaw_rad, x_px: px, y_px: py, colour});
  });
  // Targets, worst first so that number 1 is on top.
  (targets || []).map((t, i) => [t, i]).reverse().forEach(([t, i]) => {
    const [px, py] = view.toScreen(t.x_m, t.y_m);
    const colour = i === 0 ? "#ff5252" : "#ffffff";
    ctx.beginPath(); ctx.arc(px, py, 10, 0, 2 * Math.PI);
    ctx.lineWidth = 5; ctx.strokeStyle = "#000"; ctx.stroke();
    ctx.lineWidth = 3; ctx.strokeStyle = colour; ctx.stroke();
    ctx.beginPath(); ctx.arc(px + 13, py - 13, 8.5, 0, 2 * Math.PI);
    ctx.fillStyle = colour; ctx.fill();
    ctx.lineWidth = 1.5; ctx.strokeStyle = "#000"; ctx.stroke();
    ctx.font = "bold 11px system-ui, sans-serif"; ctx.textAlign = "center";
    ctx.textBaseline = "middle"; ctx.fillStyle = "#000";
    ctx.fillText(String(i + 1), px + 13, py - 12.5);
    drawn.targets.unshift({rank: i + 1, x_m: t.x_m, y_m: t.y_m, x_px: px, y_px: py, colour});
  });
  // Scale bar, bottom right.
  const barM = niceStep(view.pxPerM, 80);
  const barPx = barM * view.pxPerM;
  const right = view.width - 16, base = view.height - 34;
  ctx.fillStyle = "rgba(13, 14, 16, 0.8)";
  ctx.fillRect(right - barPx - 8, base - 22, barPx + 16, 30);
  ctx.strokeStyle = "#e6e6e6"; ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.moveTo(right - barPx, base - 5); ctx.lineTo(right - barPx, base); ctx.lineTo(right, base);
  ctx.lineTo(right, base - 5);
  ctx.stroke();
  ctx.font = "12px system-ui, sans-serif"; ctx.textAlign = "center"; ctx.fillStyle = "#e6e6e6";
  ctx.textBaseline = "alphabetic";
  ctx.fillText(`${barM} m`, right - barPx / 2, base - 9);
  drawn.scale_bar_m = barM;
  if (stale) label(ctx, "STALE: the last answer could not be refreshed", view.width / 2, 14,
                   "center", "#ffcc80");
  return drawn;
}
