// Canvas view of one floor: a cached static layer (floorplan, zones, walls, anchors,
// scale bar) and a per-frame dynamic layer (trails, accuracy circles, tag dots, labels).
// Site frame: metres, x east, y north. Screen: CSS pixels, y down, so y is flipped.
// The view pans and zooms: `centerX/centerY` (site metres) sit at the middle of the
// drawing area and `zoom` multiplies the scale that fits the whole floor.

const KNOWN_METHODS = {
  uwb: "#4cc2ff",
  uwb_nlos: "#ff8a3d",
  uwb_vdm: "#b48cff",
  wifi: "#3ddc97",
  fused: "#f4d35e",
  tracked: "#ff6fae",
};
const ZONE_HUES = ["#5b8def", "#45c4b0", "#c58af9", "#f2a65a", "#e8708b", "#9ccc65", "#6fd3f2", "#e0c35c"];

const methodColorCache = new Map(Object.entries(KNOWN_METHODS));

/** A stable colour for any method string; unknown ones get a hue from a string hash. */
export function methodColor(method) {
  const key = String(method ?? "unknown");
  let colour = methodColorCache.get(key);
  if (!colour) {
    let h = 2166136261;
    for (let i = 0; i < key.length; i++) h = Math.imul(h ^ key.charCodeAt(i), 16777619);
    colour = `hsl(${(h >>> 0) % 360}, 65%, 64%)`;
    methodColorCache.set(key, colour);
  }
  return colour;
}

export const knownMethods = Object.keys(KNOWN_METHODS);

/** 1, 2 or 5 times a power of ten, the smallest such at least `x`. */
function niceStep(x) {
  const p = 10 ** Math.floor(Math.log10(x));
  for (const m of [1, 2, 5, 10]) if (m * p >= x) return m * p;
  return 10 * p;
}

export function withAlpha(colour, alpha) {
  if (colour.startsWith("#")) {
    const n = parseInt(colour.slice(1), 16);
    return `rgba(${(n >> 16) & 255}, ${(n >> 8) & 255}, ${n & 255}, ${alpha})`;
  }
  if (colour.startsWith("hsl(")) return colour.replace("hsl(", "hsla(").replace(")", `, ${alpha})`);
  return colour;
}

export function polygonCentroid(points) {
  let a = 0, cx = 0, cy = 0;
  for (let i = 0; i < points.length; i++) {
    const [x1, y1] = points[i];
    const [x2, y2] = points[(i + 1) % points.length];
    const k = x1 * y2 - x2 * y1;
    a += k; cx += (x1 + x2) * k; cy += (y1 + y2) * k;
  }
  if (Math.abs(a) < 1e-9) {
    const n = points.length || 1;
    return [points.reduce((s, p) => s + p[0], 0) / n, points.reduce((s, p) => s + p[1], 0) / n];
  }
  return [cx / (3 * a), cy / (3 * a)];
}

/** Distance from point p to segment ab, all [x, y]. */
export function segmentDistance(p, a, b) {
  const dx = b[0] - a[0], dy = b[1] - a[1];
  const len2 = dx * dx + dy * dy;
  const t = len2 ? Math.max(0, Math.min(1, ((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2)) : 0;
  return Math.hypot(p[0] - (a[0] + t * dx), p[1] - (a[1] + t * dy));
}

const overlap = (q, p) => q.x < p.x + p.w && p.x < q.x + q.w && q.y < p.y + p.h && p.y < q.y + q.h;

/** Does segment (x1, y1)-(x2, y2) cross rectangle r? (Liang-Barsky clipping.) */
function segmentHitsRect(x1, y1, x2, y2, r) {
  let t0 = 0, t1 = 1;
  const dx = x2 - x1, dy = y2 - y1;
  for (const [p, q] of [[-dx, x1 - r.x], [dx, r.x + r.w - x1], [-dy, y1 - r.y], [dy, r.y + r.h - y1]]) {
    if (p === 0) { if (q < 0) return false; continue; }
    const t = q / p;
    if (p < 0) { if (t > t1) return false; if (t > t0) t0 = t; }
    else { if (t < t0) return false; if (t < t1) t1 = t; }
  }
  return true;
}

/**
 * Greedy label placement: each label takes the first of its candidate boxes that overlaps
 * nothing placed so far (and no obstacle segment), else the one with the least overlap,
 * or is dropped when `optional` and nothing is free. Boxes are CSS pixels {x, y, w, h}.
 * Everything placed is filed in a grid of `cellPx` cells, so a query looks at its neighbours
 * only and a frame with hundreds of labels stays cheap.
 */
export class LabelPlacer {
  /** `width`, `height`: the canvas, CSS pixels; a box reaching past its edge costs as much as
   * two walls, so labels at the edge turn inwards. */
  constructor(width = Infinity, height = Infinity, cellPx = 48) {
    this.boxes = [];
    this.width = width;
    this.height = height;
    this.cell = cellPx;
    this.grid = new Map();
    this.stamp = 0;
  }

  *cells(x0, y0, x1, y1) {
    const c = this.cell;
    for (let gx = Math.floor(x0 / c); gx <= Math.floor(x1 / c); gx++) {
      for (let gy = Math.floor(y0 / c); gy <= Math.floor(y1 / c); gy++) yield gx * 100003 + gy;
    }
  }

  file(item, x0, y0, x1, y1) {
    item.seen = 0;
    for (const key of this.cells(x0, y0, x1, y1)) {
      let list = this.grid.get(key);
      if (!list) { list = []; this.grid.set(key, list); }
      list.push(item);
    }
  }

  addBox(box) {
    this.boxes.push(box);
    this.file({ box }, box.x, box.y, box.x + box.w, box.y + box.h);
  }

  addSegment(x1, y1, x2, y2) {
    // Off-canvas parts of a long wall need no cells.
    const clamp = (v, hi) => Math.max(-100, Math.min(hi + 100, v));
    const w = Number.isFinite(this.width) ? this.width : 1e4, h = Number.isFinite(this.height) ? this.height : 1e4;
    this.file({ seg: [x1, y1, x2, y2] }, clamp(Math.min(x1, x2), w), clamp(Math.min(y1, y2), h),
      clamp(Math.max(x1, x2), w), clamp(Math.max(y1, y2), h));
  }

  /** What covering box `q` would cost; `ignore` (a box) does not count. */
  cost(q, ignore = null) {
    const stamp = ++this.stamp, c0 = this.cell;
    let c = 0;
    const gx1 = Math.floor((q.x + q.w) / c0), gy0 = Math.floor(q.y / c0), gy1 = Math.floor((q.y + q.h) / c0);
    for (let gx = Math.floor(q.x / c0); gx <= gx1; gx++) {
      for (let gy = gy0; gy <= gy1; gy++) {
        const list = this.grid.get(gx * 100003 + gy);
        if (!list) continue;
        for (const item of list) {
          if (item.seen === stamp) continue;
          item.seen = stamp;
          if (item.box) { if (item.box !== ignore && overlap(q, item.box)) c += 10; }
          else if (segmentHitsRect(item.seg[0], item.seg[1], item.seg[2], item.seg[3], q)) c += 1;
        }
      }
    }
    if (q.x < 0 || q.y < 0 || q.x + q.w > this.width || q.y + q.h > this.height) c += 2;
    return c;
  }

  place(candidates, { optional = false, ignore = null } = {}) {
    let best = null, bestCost = Infinity;
    for (const q of candidates) {
      const c = this.cost(q, ignore);
      if (c === 0) { best = q; bestCost = 0; break; }
      if (c < bestCost) { best = q; bestCost = c; }
    }
    if (optional && bestCost >= 10) return null;
    if (best) this.addBox(best);
    return best;
  }
}

const TRAIL_BUCKETS = 5;
const CROWDED_TAGS = 40;
const FEW_TAGS = 12;
export const MIN_ZOOM = 0.5;
export const MAX_ZOOM = 40;

/** A label in one line, else two (split at a space), else one shortened with an ellipsis. */
function fitLabel(ctx, text, widthPx) {
  if (ctx.measureText(text).width <= widthPx) return [text];
  const words = text.split(" ");
  if (words.length > 1) {
    const k = Math.ceil(words.length / 2);
    const a = words.slice(0, k).join(" "), b = words.slice(k).join(" ");
    if (ctx.measureText(a).width <= widthPx && ctx.measureText(b).width <= widthPx) return [a, b];
  }
  let cut = text;
  while (cut.length > 1 && ctx.measureText(cut + "…").width > widthPx) cut = cut.slice(0, -1);
  return [cut.length < text.length ? cut + "…" : cut];
}

const PAD = { left: 40, right: 40, top: 36, bottom: 64 };
const FONT = 'system-ui, -apple-system, "Segoe UI", Roboto, Arial, sans-serif';
const MONO = 'ui-monospace, SFMono-Regular, Menlo, Consolas, "Liberation Mono", monospace';

export class FloorView {
  constructor(canvas) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.layer = document.createElement("canvas");
    this.dpr = 1;
    this.cssW = 0;
    this.cssH = 0;
    this.floor = null;
    this.anchors = [];
    this.zones = [];
    this.image = null;       // the plan as drawn: an inverted copy for the dark theme
    this.imageSize = null;   // natural size of the uploaded image, pixels
    this.imageState = "none"; // none | loading | loaded | error
    this.staticDirty = true;
    this.bottomInset = 0;
    this.topInset = 0;
    this.bounds = { minX: 0, minY: 0, maxX: 10, maxY: 10 };
    this.zoom = 1;
    this.centerX = 5;
    this.centerY = 5;
    this.baseScale = 1;
    this.staticLabels = []; // boxes of anchor labels, which tag labels keep clear of
    this.onNeedsRedraw = () => {};
    this.onViewChange = () => {};
    new ResizeObserver(() => this.resize()).observe(canvas.parentElement);
    this.resize();
  }

  get scale() { return this.baseScale * this.zoom; }

  resize() {
    const rect = this.canvas.parentElement.getBoundingClientRect();
    this.dpr = window.devicePixelRatio || 1;
    this.cssW = Math.max(1, Math.floor(rect.width));
    this.cssH = Math.max(1, Math.floor(rect.height));
    for (const c of [this.canvas, this.layer]) {
      c.width = Math.round(this.cssW * this.dpr);
      c.height = Math.round(this.cssH * this.dpr);
    }
    this.fit();
    this.invalidate();
  }

  invalidate() {
    this.staticDirty = true;
    this.onNeedsRedraw();
  }

  /** Keep the floor clear of overlays this many CSS pixels tall at the bottom (top) edge. */
  setInsets({ bottom = this.bottomInset, top = this.topInset } = {}) {
    if (Math.abs(bottom - this.bottomInset) < 1 && Math.abs(top - this.topInset) < 1) return;
    this.bottomInset = bottom;
    this.topInset = top;
    this.fit();
    this.invalidate();
  }

  /** Show a floor; `imageUrl` (a URL, or a promise of one) is loaded only when the deployment
   * names an image. `keepView` keeps pan and zoom (the same floor, edited). */
  setFloor({ floor, anchors, zones, imageUrl, keepView = false }) {
    const sameImage = keepView && this.floor?.id === floor?.id && this.imageUrlKey === (floor?.floorplan?.image ?? null);
    this.floor = floor;
    this.anchors = anchors;
    this.zones = zones;
    this.bounds = this.computeBounds();
    if (!keepView) this.resetView();
    else this.fit();
    if (!sameImage) {
      this.image = null;
      this.imageSize = null;
      this.imageState = imageUrl ? "loading" : "none";
      this.imageUrlKey = floor?.floorplan?.image ?? null;
      if (imageUrl) this.loadImage(floor, imageUrl);
    }
    this.invalidate();
  }

  loadImage(floor, imageUrl) {
    const img = new Image();
    img.decoding = "async";
    img.onload = () => {
      if (this.floor?.id !== floor?.id) return;
      this.imageSize = { width: img.naturalWidth, height: img.naturalHeight };
      this.image = darkCopy(img);
      this.imageState = "loaded";
      this.invalidate();
    };
    // A missing image falls back to drawing walls and zones, which is the default.
    img.onerror = () => {
      if (this.floor?.id === floor?.id) this.imageState = "error";
    };
    Promise.resolve(imageUrl).then((src) => { img.src = src; }, () => img.onerror());
  }

  computeBounds() {
    const xs = [], ys = [];
    const add = (x, y) => {
      if (Number.isFinite(x) && Number.isFinite(y)) { xs.push(x); ys.push(y); }
    };
    const plan = this.floor?.floorplan;
    if (plan && plan.width_m > 0 && plan.height_m > 0) { add(0, 0); add(plan.width_m, plan.height_m); }
    for (const w of this.floor?.walls ?? []) { add(w.from[0], w.from[1]); add(w.to[0], w.to[1]); }
    for (const z of this.zones) for (const p of z.polygon ?? []) add(p[0], p[1]);
    for (const a of this.anchors) add(a.x_m, a.y_m);
    if (!xs.length) return { minX: 0, minY: 0, maxX: 10, maxY: 10 };
    const b = { minX: Math.min(...xs), minY: Math.min(...ys), maxX: Math.max(...xs), maxY: Math.max(...ys) };
    // Give a degenerate extent (one anchor, a straight wall) some room.
    if (b.maxX - b.minX < 1) { b.minX -= 0.5; b.maxX += 0.5; }
    if (b.maxY - b.minY < 1) { b.minY -= 0.5; b.maxY += 0.5; }
    return b;
  }

  /** The scale at which the whole floor fits, and the middle of the drawing area. */
  fit() {
    const b = this.bounds;
    const w = b.maxX - b.minX, h = b.maxY - b.minY;
    const narrow = this.cssW < 520;
    const pad = narrow ? { left: 16, right: 16, top: 40, bottom: 44 } : PAD;
    const top = Math.max(pad.top, this.topInset + 8);
    const bottom = Math.max(pad.bottom, this.bottomInset + 12);
    const availW = Math.max(10, this.cssW - pad.left - pad.right);
    const availH = Math.max(10, this.cssH - top - bottom);
    this.baseScale = Math.min(availW / w, availH / h);
    this.midX = pad.left + availW / 2;
    this.midY = top + availH / 2;
  }

  resetView() {
    const b = this.bounds;
    this.zoom = 1;
    this.centerX = (b.minX + b.maxX) / 2;
    this.centerY = (b.minY + b.maxY) / 2;
    this.fit();
    this.invalidate();
    this.onViewChange();
  }

  /** Site metres to CSS pixels (y flipped: north is up). */
  sx(x) { return this.midX + (x - this.centerX) * this.scale; }
  sy(y) { return this.midY - (y - this.centerY) * this.scale; }
  /** CSS pixels to site metres. */
  toSite(px, py) {
    return [this.centerX + (px - this.midX) / this.scale, this.centerY - (py - this.midY) / this.scale];
  }

  /** Zoom by `factor` keeping the site point under (px, py) where it is. */
  zoomAt(px, py, factor) {
    const zoom = Math.min(MAX_ZOOM, Math.max(MIN_ZOOM, this.zoom * factor));
    if (zoom === this.zoom) return;
    const [x, y] = this.toSite(px, py);
    this.zoom = zoom;
    this.centerX = x - (px - this.midX) / this.scale;
    this.centerY = y + (py - this.midY) / this.scale;
    this.invalidate();
    this.onViewChange();
  }

  panBy(dxPx, dyPx) {
    this.centerX -= dxPx / this.scale;
    this.centerY += dyPx / this.scale;
    this.invalidate();
    this.onViewChange();
  }

  /** Keep a site point (a followed tag) in the middle. */
  centerOn(x, y) {
    if (Math.abs(x - this.centerX) * this.scale < 0.25 && Math.abs(y - this.centerY) * this.scale < 0.25) return;
    this.centerX = x;
    this.centerY = y;
    this.invalidate();
  }

  drawStatic() {
    const ctx = this.layer.getContext("2d");
    ctx.setTransform(this.dpr, 0, 0, this.dpr, 0, 0);
    ctx.clearRect(0, 0, this.cssW, this.cssH);
    this.staticLabels = [];
    this.wallSegments = [];
    if (!this.floor) return;
    const b = this.bounds, s = this.scale;
    const x0 = this.sx(b.minX), y0 = this.sy(b.maxY);
    const fw = (b.maxX - b.minX) * s, fh = (b.maxY - b.minY) * s;
    const plan = this.floor.floorplan;
    const hasImage = !!(this.image && plan && plan.width_m > 0 && plan.height_m > 0);

    // Floor slab with a metric grid (only the visible part is stroked).
    ctx.fillStyle = "#131a25";
    ctx.fillRect(x0, y0, fw, fh);
    const grid = niceStep(28 / s);
    ctx.strokeStyle = "rgba(140, 160, 190, 0.07)";
    ctx.lineWidth = 1;
    ctx.beginPath();
    const [vx0, vy1] = this.toSite(0, 0), [vx1, vy0] = this.toSite(this.cssW, this.cssH);
    const gx0 = Math.max(b.minX, vx0), gx1 = Math.min(b.maxX, vx1);
    const gy0 = Math.max(b.minY, vy0), gy1 = Math.min(b.maxY, vy1);
    for (let gx = Math.ceil(gx0 / grid) * grid; gx <= gx1 + 1e-9; gx += grid) {
      const px = Math.round(this.sx(gx)) + 0.5;
      ctx.moveTo(px, Math.max(0, y0)); ctx.lineTo(px, Math.min(this.cssH, y0 + fh));
    }
    for (let gy = Math.ceil(gy0 / grid) * grid; gy <= gy1 + 1e-9; gy += grid) {
      const py = Math.round(this.sy(gy)) + 0.5;
      ctx.moveTo(Math.max(0, x0), py); ctx.lineTo(Math.min(this.cssW, x0 + fw), py);
    }
    ctx.stroke();

    if (hasImage) {
      ctx.save();
      ctx.imageSmoothingQuality = "high";
      ctx.globalAlpha = 0.9;
      ctx.drawImage(this.image, this.sx(0), this.sy(plan.height_m), plan.width_m * s, plan.height_m * s);
      ctx.restore();
    }

    // Zones: translucent fills with dashed edges (names go on the dynamic layer, with counts).
    this.zones.forEach((z, i) => {
      const pts = z.polygon ?? [];
      if (pts.length < 3) return;
      const colour = this.zoneColour(i);
      this.tracePolygon(ctx, pts);
      ctx.fillStyle = withAlpha(colour, hasImage ? 0.10 : 0.09);
      ctx.fill();
      ctx.strokeStyle = withAlpha(colour, 0.35);
      ctx.lineWidth = 1;
      ctx.setLineDash([4, 4]);
      ctx.stroke();
      ctx.setLineDash([]);
    });

    ctx.strokeStyle = hasImage ? "rgba(154, 171, 194, 0.55)" : "#9aabc2";
    ctx.lineCap = "round";
    ctx.lineWidth = Math.max(2, Math.min(6, 0.1 * s));
    ctx.beginPath();
    for (const w of this.floor.walls ?? []) {
      const seg = [this.sx(w.from[0]), this.sy(w.from[1]), this.sx(w.to[0]), this.sy(w.to[1])];
      this.wallSegments.push(seg);
      ctx.moveTo(seg[0], seg[1]);
      ctx.lineTo(seg[2], seg[3]);
    }
    ctx.stroke();

    // Anchors: primary filled squares, secondary hollow; id beside.
    const r = 5;
    for (const a of this.anchors) {
      const px = this.sx(a.x_m), py = this.sy(a.y_m);
      if (a.role === "secondary") {
        ctx.fillStyle = "#0d1117";
        ctx.fillRect(px - r, py - r, 2 * r, 2 * r);
        ctx.strokeStyle = "#dbe3ee";
        ctx.lineWidth = 1.5;
        ctx.strokeRect(px - r + 0.75, py - r + 0.75, 2 * r - 1.5, 2 * r - 1.5);
      } else {
        ctx.fillStyle = "#dbe3ee";
        ctx.fillRect(px - r, py - r, 2 * r, 2 * r);
        ctx.strokeStyle = "#0d1117";
        ctx.lineWidth = 1.5;
        ctx.strokeRect(px - r, py - r, 2 * r, 2 * r);
      }
    }
    this.drawAnchorLabels(ctx, r);
    this.drawScaleBar(ctx);
    this.drawNorth(ctx);
  }

  /**
   * Anchor ids in the first of eight spots around the mark that covers no other mark, label
   * or wall, trying those facing the middle of the floor first.
   */
  drawAnchorLabels(ctx, r) {
    const b = this.bounds;
    const midX = (b.minX + b.maxX) / 2, midY = (b.minY + b.maxY) / 2;
    ctx.font = `500 10.5px ${MONO}`;
    ctx.textAlign = "left";
    ctx.textBaseline = "top";
    const h = 12, gap = 3;
    this.anchorLabelBoxes = [];
    const placer = new LabelPlacer(this.cssW, this.cssH);
    for (const a of this.anchors) placer.addBox({ x: this.sx(a.x_m) - r, y: this.sy(a.y_m) - r, w: 2 * r, h: 2 * r });
    for (const seg of this.wallSegments) placer.addSegment(...seg);
    for (const a of this.anchors) {
      const px = this.sx(a.x_m), py = this.sy(a.y_m);
      if (px < -40 || py < -40 || px > this.cssW + 40 || py > this.cssH + 40) continue;
      const w = ctx.measureText(a.id).width;
      const east = a.x_m <= midX, south = a.y_m >= midY; // toward the middle
      const spots = [];
      const ex = (e) => (e ? px + r + gap : px - r - gap - w);
      const ny = (so) => (so ? py + r + 1 : py - r - 1 - h);
      for (const [e, so] of [[east, south], [!east, south], [east, !south], [!east, !south]]) {
        spots.push({ x: ex(e), y: ny(so), w, h });
      }
      for (const e of [east, !east]) spots.push({ x: ex(e), y: py - h / 2, w, h });
      for (const so of [south, !south]) spots.push({ x: px - w / 2, y: so ? py + r + 2 : py - r - 2 - h, w, h });
      const spot = placer.place(spots);
      this.staticLabels.push(spot);
      this.anchorLabelBoxes.push({ ...spot, id: a.id });
      this.haloText(ctx, a.id, spot.x, spot.y, "#b4c0cf", 3);
    }
  }

  drawScaleBar(ctx) {
    const lengthM = niceStep(90 / this.scale);
    const lengthPx = lengthM * this.scale;
    const x = 16, y = this.cssH - 18;
    ctx.save();
    ctx.strokeStyle = "#cfd8e3";
    ctx.fillStyle = "#cfd8e3";
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.moveTo(x, y - 5); ctx.lineTo(x, y); ctx.lineTo(x + lengthPx, y); ctx.lineTo(x + lengthPx, y - 5);
    ctx.stroke();
    // Alternating fill shows halves on longer bars.
    ctx.fillRect(x, y - 3, lengthPx / 2, 3);
    ctx.font = `500 11.5px ${FONT}`;
    ctx.textAlign = "left";
    ctx.textBaseline = "bottom";
    const label = lengthM >= 1 ? `${lengthM} m` : `${Math.round(lengthM * 100)} cm`;
    ctx.fillText(label, x + lengthPx + 8, y + 2);
    ctx.restore();
    this.staticLabels.push({ x, y: y - 14, w: lengthPx + 50, h: 18 });
  }

  drawNorth(ctx) {
    const x = 22, y = 26;
    ctx.save();
    ctx.fillStyle = "#8b97a8";
    ctx.beginPath();
    ctx.moveTo(x, y - 10); ctx.lineTo(x + 5, y + 4); ctx.lineTo(x, y + 1); ctx.lineTo(x - 5, y + 4);
    ctx.closePath();
    ctx.fill();
    ctx.font = `600 10px ${FONT}`;
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    ctx.fillText("N", x, y + 7);
    ctx.restore();
  }

  zoneColour(i) {
    return ZONE_HUES[i % ZONE_HUES.length];
  }

  tracePolygon(ctx, pts) {
    ctx.beginPath();
    pts.forEach(([x, y], i) => (i ? ctx.lineTo(this.sx(x), this.sy(y)) : ctx.moveTo(this.sx(x), this.sy(y))));
    ctx.closePath();
  }

  haloText(ctx, text, x, y, colour, width) {
    ctx.lineWidth = width;
    ctx.strokeStyle = "rgba(13, 17, 23, 0.85)";
    ctx.strokeText(text, x, y);
    ctx.fillStyle = colour;
    ctx.fillText(text, x, y);
  }

  /**
   * Zone names at their centroids with the number of tags in each (a pill beside the name);
   * their boxes go into `placer` so tag labels keep off them.
   */
  drawZoneLabels(ctx, occupancy, placer, dots = []) {
    this.zoneLabelBoxes = [];
    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    ctx.lineJoin = "round";
    const lineH = 13;
    this.zones.forEach((z, i) => {
      const pts = z.polygon ?? [];
      if (pts.length < 3) return;
      const [cx, cy] = polygonCentroid(pts);
      const px = this.sx(cx);
      let py = this.sy(cy);
      if (px < -100 || py < -40 || px > this.cssW + 100 || py > this.cssH + 40) return;
      const xs = pts.map((p) => this.sx(p[0]));
      const room = Math.max(...xs) - Math.min(...xs) - 10;
      if (room < 24) return;
      ctx.font = `600 11px ${FONT}`;
      const count = occupancy?.get(z.id) ?? 0;
      const pillW = count ? ctx.measureText(String(count)).width + 12 : 0;
      const lines = fitLabel(ctx, (z.name || z.id).toUpperCase(), room - (pillW ? pillW + 6 : 0));
      const colour = withAlpha(this.zoneColour(i), 0.9);
      const widest = Math.max(...lines.map((l) => ctx.measureText(l).width));
      const totalW = widest + (pillW ? pillW + 6 : 0);
      const left = px - totalW / 2;
      // A tag standing on the name pushes it a line up or down (within the zone's height).
      const boxH0 = lines.length * lineH;
      const ys = pts.map((p) => this.sy(p[1]));
      const yRange = [Math.min(...ys) + boxH0 / 2 + 2, Math.max(...ys) - boxH0 / 2 - 2];
      const covered = (y) => dots.some((d) => overlap({ x: left - 2, y: y - boxH0 / 2 - 1, w: totalW + 4, h: boxH0 + 2 }, d));
      if (covered(py)) {
        const free = [-1, 1, -2, 2].map((k) => py + k * (boxH0 + 6)).find((y) => y >= yRange[0] && y <= yRange[1] && !covered(y));
        if (free !== undefined) py = free;
      }
      lines.forEach((line, k) => {
        const y = py + (k - (lines.length - 1) / 2) * lineH;
        this.haloText(ctx, line, left + widest / 2, y, colour, 3);
      });
      const boxH = lines.length * lineH;
      const box = { x: left - 2, y: py - boxH / 2 - 1, w: totalW + 4, h: boxH + 2 };
      placer.addBox(box);
      this.zoneLabelBoxes.push(box);
      if (count) {
        const x = left + widest + 6, y = py - 8;
        ctx.fillStyle = withAlpha(this.zoneColour(i), 0.85);
        ctx.beginPath();
        ctx.roundRect(x, y, pillW, 16, 8);
        ctx.fill();
        ctx.fillStyle = "#0d1117";
        ctx.font = `700 11px ${FONT}`;
        ctx.fillText(String(count), x + pillW / 2, py + 0.5);
      }
    });
  }

  /**
   * Paint one frame.
   * tags: array of {id, fix, trail: [[x, y, method], ...], dispX, dispY, stale}
   * occupancy: Map zone id -> number of tags in it (tints the zone, counted by its name).
   * overlay: (ctx, view) => void, drawn last (the editor's handles).
   */
  draw(tags, { selectedId = null, occupancy = new Map(), overlay = null } = {}) {
    if (this.staticDirty) { this.drawStatic(); this.staticDirty = false; }
    const ctx = this.ctx;
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.clearRect(0, 0, this.canvas.width, this.canvas.height);
    ctx.drawImage(this.layer, 0, 0);
    ctx.setTransform(this.dpr, 0, 0, this.dpr, 0, 0);
    if (!this.floor) return;
    const s = this.scale;

    this.zones.forEach((z, i) => {
      if (!(occupancy.get(z.id) > 0) || (z.polygon ?? []).length < 3) return;
      this.tracePolygon(ctx, z.polygon);
      ctx.fillStyle = withAlpha(this.zoneColour(i), 0.09);
      ctx.fill();
    });

    // Zone names under the tags (a dot on a name hides a letter, not the tag); their boxes
    // keep tag labels off them.
    const placer = new LabelPlacer(this.cssW, this.cssH);
    for (const box of this.staticLabels) placer.addBox(box);
    const dots = tags.map((t) => ({ x: this.sx(t.dispX) - 7, y: this.sy(t.dispY) - 7, w: 14, h: 14 }));
    this.drawZoneLabels(ctx, occupancy, placer, dots);

    this.drawTrails(ctx, tags);

    // Batched by colour so that hundreds of tags cost a few dozen fills, not thousands.
    const groups = new Map(); // colour -> {fresh: [], stale: []}
    for (const t of tags) {
      const colour = methodColor(t.fix.method);
      let g = groups.get(colour);
      if (!g) { g = { fresh: [], stale: [] }; groups.set(colour, g); }
      (t.stale ? g.stale : g.fresh).push(t);
    }

    for (const [colour, g] of groups) {
      for (const [list, fill, line] of [[g.stale, 0.05, 0.15], [g.fresh, 0.13, 0.4]]) {
        ctx.beginPath();
        let any = false;
        for (const t of list) {
          const r = Number(t.fix.accuracy_m) * s;
          if (!(r > 0.5)) continue;
          const px = this.sx(t.dispX), py = this.sy(t.dispY);
          ctx.moveTo(px + r, py);
          ctx.arc(px, py, r, 0, Math.PI * 2);
          any = true;
        }
        if (!any) continue;
        ctx.fillStyle = withAlpha(colour, fill);
        ctx.fill();
        ctx.strokeStyle = withAlpha(colour, line);
        ctx.lineWidth = 1;
        ctx.stroke();
      }
    }

    const selected = tags.find((t) => t.id === selectedId) ?? null;
    if (selected) this.drawRangeLines(ctx, selected);
    if (selected) {
      ctx.beginPath();
      ctx.arc(this.sx(selected.dispX), this.sy(selected.dispY), 11, 0, Math.PI * 2);
      ctx.strokeStyle = "#ffffff";
      ctx.lineWidth = 2;
      ctx.stroke();
    }
    ctx.strokeStyle = "#0d1117";
    ctx.lineWidth = 2;
    for (const [colour, g] of groups) {
      for (const [list, alpha] of [[g.stale, 0.45], [g.fresh, 1]]) {
        if (!list.length) continue;
        ctx.beginPath();
        for (const t of list) {
          const px = this.sx(t.dispX), py = this.sy(t.dispY);
          ctx.moveTo(px + 6, py);
          ctx.arc(px, py, 6, 0, Math.PI * 2);
        }
        ctx.globalAlpha = alpha;
        ctx.fillStyle = colour;
        ctx.fill();
        ctx.stroke();
      }
    }
    ctx.globalAlpha = 1;

    this.drawTagLabels(ctx, tags, selected, placer);
    this.labelsDrawn = placer.boxes.length;
    if (overlay) overlay(ctx, this);
  }

  /**
   * Trails, each segment in the colour of the method of the fix it leads to, fading with age;
   * batched by colour and age bucket into a few strokes.
   */
  drawTrails(ctx, tags) {
    ctx.lineCap = "round";
    ctx.lineJoin = "round";
    // Wide translucent strokes are the costliest thing here without a GPU; a crowded
    // floor gets 1 px trails, which rasterise several times faster (and clutter less).
    ctx.lineWidth = tags.length > CROWDED_TAGS ? 1 : 2;
    const paths = new Map(); // "colour|bucket|stale" -> Path2D
    for (const t of tags) {
      const trail = t.trail, n = trail.length;
      if (n < 2) continue;
      let lastMethod, lastBucket = -1, path = null;
      for (let i = 1; i < n; i++) {
        const bucket = Math.floor(((i - 1) * TRAIL_BUCKETS) / (n - 1));
        const method = trail[i][2];
        if (method !== lastMethod || bucket !== lastBucket) {
          const key = `${methodColor(method)}|${bucket}|${t.stale ? 1 : 0}`;
          path = paths.get(key);
          if (!path) { path = new Path2D(); paths.set(key, path); }
          path.moveTo(this.sx(trail[i - 1][0]), this.sy(trail[i - 1][1]));
          lastMethod = method;
          lastBucket = bucket;
        }
        path.lineTo(this.sx(trail[i][0]), this.sy(trail[i][1]));
      }
    }
    for (const [key, path] of paths) {
      const [colour, bucket, stale] = key.split("|");
      const fade = stale === "1" ? 0.25 : 0.75;
      ctx.strokeStyle = withAlpha(colour, (fade * (Number(bucket) + 1)) / TRAIL_BUCKETS);
      ctx.stroke(path);
    }
  }

  /**
   * Tag ids beside their dots in the first free of six spots; a label with no free spot is
   * left out (the selected tag's never is), so labels never pile on each other, on zone
   * names or on anchor ids.
   */
  drawTagLabels(ctx, tags, selected, placer) {
    ctx.font = `600 12px ${FONT}`;
    ctx.textAlign = "left";
    ctx.textBaseline = "middle";
    const h = 15;
    const order = selected ? [selected, ...tags.filter((t) => t !== selected)] : tags;
    // Dots are obstacles for every label but their own.
    const dotOf = new Map();
    for (const t of tags) {
      const box = { x: this.sx(t.dispX) - 6, y: this.sy(t.dispY) - 6, w: 12, h: 12 };
      dotOf.set(t, box);
      placer.addBox(box);
    }
    let shown = 0;
    this.tagLabelBoxes = [];
    for (const t of order) {
      const px = this.sx(t.dispX), py = this.sy(t.dispY);
      if (px < -60 || py < -20 || px > this.cssW + 10 || py > this.cssH + 20) continue;
      const w = (t.labelW ??= ctx.measureText(t.id).width) + 2;
      const spots = [
        { x: px + 9, y: py - 10 - h / 2, w, h }, { x: px + 9, y: py + 10 - h / 2, w, h },
        { x: px - 9 - w, y: py - 10 - h / 2, w, h }, { x: px - 9 - w, y: py + 10 - h / 2, w, h },
        { x: px + 10, y: py - h / 2, w, h }, { x: px - 10 - w, y: py - h / 2, w, h },
        { x: px - w / 2, y: py - 10 - h, w, h }, { x: px - w / 2, y: py + 10, w, h },
        { x: px + 9, y: py - 26 - h / 2, w, h }, { x: px + 9, y: py + 26 - h / 2, w, h },
      ];
      // A few tags always get their labels (in the least crowded spot); a crowd only where free.
      const crowd = t !== selected && tags.length > FEW_TAGS;
      // In a crowd the four nearest spots will do: the labels that fit nowhere near are left out.
      const spot = placer.place(crowd ? spots.slice(0, 4) : spots, { optional: crowd, ignore: dotOf.get(t) });
      if (!spot) continue;
      shown++;
      this.tagLabelBoxes.push({ ...spot, id: t.id });
      ctx.globalAlpha = t.stale ? 0.45 : 1;
      this.haloText(ctx, t.id, spot.x + 1, spot.y + h / 2, "#e6edf3", 4);
    }
    ctx.globalAlpha = 1;
    this.tagLabelsShown = shown;
  }

  /** Lines from the selected tag to the anchors its fix used (solid) and judged NLOS (dashed). */
  drawRangeLines(ctx, t) {
    const byId = new Map(this.anchors.map((a) => [a.id, a]));
    const px = this.sx(t.dispX), py = this.sy(t.dispY);
    ctx.save();
    ctx.lineWidth = 1;
    for (const [ids, colour, dash] of [
      [t.fix.anchors_used ?? [], "rgba(220, 230, 245, 0.45)", []],
      [t.fix.nlos_anchors ?? [], "rgba(255, 138, 61, 0.75)", [4, 4]],
    ]) {
      ctx.beginPath();
      for (const id of ids) {
        const a = byId.get(id);
        if (!a) continue;
        ctx.moveTo(px, py);
        ctx.lineTo(this.sx(a.x_m), this.sy(a.y_m));
      }
      ctx.setLineDash(dash);
      ctx.strokeStyle = colour;
      ctx.stroke();
    }
    ctx.restore();
  }

  /** The id of the tag drawn nearest to a CSS-pixel point, within `radiusPx`. */
  pick(tags, px, py, radiusPx = 14) {
    let best = null, bestD = radiusPx * radiusPx;
    for (const t of tags) {
      const dx = this.sx(t.dispX) - px, dy = this.sy(t.dispY) - py;
      const d = dx * dx + dy * dy;
      if (d <= bestD) { bestD = d; best = t.id; }
    }
    return best;
  }
}

/**
 * Plans are mostly dark lines on white: a copy with the lightness inverted (hues kept) sits in
 * the dark theme instead of glaring. Done once per image, as canvas filters are slow to
 * repeat on every pan.
 */
function darkCopy(img) {
  const maxSide = 4096;
  const k = Math.min(1, maxSide / Math.max(img.naturalWidth, img.naturalHeight));
  const c = document.createElement("canvas");
  c.width = Math.max(1, Math.round(img.naturalWidth * k));
  c.height = Math.max(1, Math.round(img.naturalHeight * k));
  const ctx = c.getContext("2d");
  if ("filter" in ctx) ctx.filter = "invert(1) hue-rotate(180deg) brightness(0.9) contrast(0.9)";
  ctx.drawImage(img, 0, 0, c.width, c.height);
  return c;
}
