// Canvas view of one floor: a cached static layer (floorplan, zones, walls, anchors,
// scale bar) and a per-frame dynamic layer (trails, accuracy circles, tag dots).
// Site frame: metres, x east, y north. Screen: pixels, y down, so y is flipped.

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

function withAlpha(colour, alpha) {
  if (colour.startsWith("#")) {
    const n = parseInt(colour.slice(1), 16);
    return `rgba(${(n >> 16) & 255}, ${(n >> 8) & 255}, ${n & 255}, ${alpha})`;
  }
  if (colour.startsWith("hsl(")) return colour.replace("hsl(", "hsla(").replace(")", `, ${alpha})`);
  return colour;
}

function polygonCentroid(points) {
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

const TRAIL_BUCKETS = 5;
const CROWDED_TAGS = 40;
/** A label in one line, else two (split at a space), else one shortened with an ellipsis. */
function fitLabel(ctx, text, widthPx) {
  if (ctx.measureText(text).width <= widthPx) return [text];
  const words = text.split(" ");
  for (let k = Math.ceil(words.length / 2); words.length > 1 && k >= 1 && k < words.length; ) {
    const a = words.slice(0, k).join(" "), b = words.slice(k).join(" ");
    if (ctx.measureText(a).width <= widthPx && ctx.measureText(b).width <= widthPx) return [a, b];
    break;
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
    this.image = null;
    this.imageState = "none"; // none | loading | loaded | error
    this.staticDirty = true;
    this.darkPlan = true;
    this.bottomInset = 0;
    this.bounds = { minX: 0, minY: 0, maxX: 10, maxY: 10 };
    this.onNeedsRedraw = () => {};
    new ResizeObserver(() => this.resize()).observe(canvas.parentElement);
    this.resize();
  }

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
    this.staticDirty = true;
    this.onNeedsRedraw();
  }

  /** Keep the floor clear of an overlay this many CSS pixels tall at the bottom edge. */
  setBottomInset(px) {
    if (Math.abs(px - this.bottomInset) < 1) return;
    this.bottomInset = px;
    this.fit();
    this.staticDirty = true;
    this.onNeedsRedraw();
  }

  /** Show a floor; `imageUrl` (a URL, or a promise of one) is loaded only when the deployment
   * names an image. */
  setFloor({ floor, anchors, zones, imageUrl }) {
    this.floor = floor;
    this.anchors = anchors;
    this.zones = zones;
    this.image = null;
    this.imageState = imageUrl ? "loading" : "none";
    this.bounds = this.computeBounds();
    this.fit();
    this.staticDirty = true;
    if (imageUrl) {
      const img = new Image();
      img.decoding = "async";
      img.onload = () => {
        if (this.floor !== floor) return;
        this.image = img;
        this.imageState = "loaded";
        this.staticDirty = true;
        this.onNeedsRedraw();
      };
      // A missing image falls back to drawing walls and zones, which is the default.
      img.onerror = () => {
        if (this.floor === floor) this.imageState = "error";
      };
      Promise.resolve(imageUrl).then((src) => { img.src = src; }, () => img.onerror());
    }
    this.onNeedsRedraw();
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
    let b = { minX: Math.min(...xs), minY: Math.min(...ys), maxX: Math.max(...xs), maxY: Math.max(...ys) };
    // Give a degenerate extent (one anchor, a straight wall) some room.
    if (b.maxX - b.minX < 1) { b.minX -= 0.5; b.maxX += 0.5; }
    if (b.maxY - b.minY < 1) { b.minY -= 0.5; b.maxY += 0.5; }
    return b;
  }

  fit() {
    const b = this.bounds;
    const w = b.maxX - b.minX, h = b.maxY - b.minY;
    const bottom = Math.max(PAD.bottom, this.bottomInset + 12);
    const availW = Math.max(10, this.cssW - PAD.left - PAD.right);
    const availH = Math.max(10, this.cssH - PAD.top - bottom);
    this.scale = Math.min(availW / w, availH / h);
    this.offX = PAD.left + (availW - w * this.scale) / 2;
    this.offY = PAD.top + (availH - h * this.scale) / 2;
  }

  /** Site metres to CSS pixels (y flipped: north is up). */
  sx(x) { return this.offX + (x - this.bounds.minX) * this.scale; }
  sy(y) { return this.offY + (this.bounds.maxY - y) * this.scale; }
  /** CSS pixels to site metres. */
  toSite(px, py) {
    return [(px - this.offX) / this.scale + this.bounds.minX, this.bounds.maxY - (py - this.offY) / this.scale];
  }

  drawStatic() {
    const ctx = this.layer.getContext("2d");
    ctx.setTransform(this.dpr, 0, 0, this.dpr, 0, 0);
    ctx.clearRect(0, 0, this.cssW, this.cssH);
    if (!this.floor) return;
    const b = this.bounds, s = this.scale;
    const x0 = this.sx(b.minX), y0 = this.sy(b.maxY);
    const fw = (b.maxX - b.minX) * s, fh = (b.maxY - b.minY) * s;
    const plan = this.floor.floorplan;
    const hasImage = !!(this.image && plan && plan.width_m > 0 && plan.height_m > 0);

    // Floor slab with a metric grid.
    ctx.fillStyle = "#131a25";
    ctx.fillRect(x0, y0, fw, fh);
    const grid = niceStep(28 / s);
    ctx.strokeStyle = "rgba(140, 160, 190, 0.07)";
    ctx.lineWidth = 1;
    ctx.beginPath();
    for (let gx = Math.ceil(b.minX / grid) * grid; gx <= b.maxX + 1e-9; gx += grid) {
      const px = Math.round(this.sx(gx)) + 0.5;
      ctx.moveTo(px, y0); ctx.lineTo(px, y0 + fh);
    }
    for (let gy = Math.ceil(b.minY / grid) * grid; gy <= b.maxY + 1e-9; gy += grid) {
      const py = Math.round(this.sy(gy)) + 0.5;
      ctx.moveTo(x0, py); ctx.lineTo(x0 + fw, py);
    }
    ctx.stroke();

    if (hasImage) {
      ctx.save();
      ctx.imageSmoothingQuality = "high";
      if (this.darkPlan && "filter" in ctx) {
        // Plans are mostly dark lines on white: invert the lightness (keeping hues) so
        // they sit in the dark theme instead of glaring.
        ctx.filter = "invert(1) hue-rotate(180deg) brightness(0.9) contrast(0.9)";
        ctx.globalAlpha = 0.9;
      }
      ctx.drawImage(this.image, this.sx(0), this.sy(plan.height_m), plan.width_m * s, plan.height_m * s);
      ctx.restore();
    }

    // Zones: translucent fills; names at their centroids.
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

    if (!hasImage) {
      ctx.strokeStyle = "#9aabc2";
      ctx.lineCap = "round";
      ctx.lineWidth = Math.max(2, Math.min(6, 0.1 * s));
      ctx.beginPath();
      for (const w of this.floor.walls ?? []) {
        ctx.moveTo(this.sx(w.from[0]), this.sy(w.from[1]));
        ctx.lineTo(this.sx(w.to[0]), this.sy(w.to[1]));
      }
      ctx.stroke();
    }

    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    ctx.font = `600 11px ${FONT}`;
    ctx.lineJoin = "round";
    for (const z of this.zones) {
      const pts = z.polygon ?? [];
      if (pts.length < 3) continue;
      const [cx, cy] = polygonCentroid(pts);
      const xs = pts.map((p) => this.sx(p[0]));
      const room = Math.max(...xs) - Math.min(...xs) - 10;
      const lines = fitLabel(ctx, (z.name || z.id).toUpperCase(), room);
      const colour = withAlpha(this.zoneColour(this.zones.indexOf(z)), 0.85);
      const lineH = 13;
      lines.forEach((line, i) => {
        const y = this.sy(cy) + (i - (lines.length - 1) / 2) * lineH;
        this.haloText(ctx, line, this.sx(cx), y, colour, 3);
      });
    }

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
   * Anchor ids in the first free spot of the four diagonal ones, trying the corner that
   * faces the middle of the floor first; anchors a hand apart then keep legible labels.
   */
  drawAnchorLabels(ctx, r) {
    const b = this.bounds;
    const midX = (b.minX + b.maxX) / 2, midY = (b.minY + b.maxY) / 2;
    ctx.font = `500 10.5px ${MONO}`;
    ctx.textAlign = "left";
    ctx.textBaseline = "top";
    const h = 12, gap = 3;
    const placed = this.anchors.map((a) => ({ x: this.sx(a.x_m) - r, y: this.sy(a.y_m) - r, w: 2 * r, h: 2 * r }));
    const overlaps = (q) => placed.some((p) => q.x < p.x + p.w && p.x < q.x + q.w && q.y < p.y + p.h && p.y < q.y + q.h);
    for (const a of this.anchors) {
      const px = this.sx(a.x_m), py = this.sy(a.y_m);
      const w = ctx.measureText(a.id).width;
      const east = a.x_m <= midX, south = a.y_m >= midY; // toward the middle
      const spots = [];
      for (const [e, so] of [[east, south], [!east, south], [east, !south], [!east, !south]]) {
        spots.push({ x: e ? px + r + gap : px - r - gap - w, y: so ? py + r + 1 : py - r - 1 - h, w, h });
      }
      const spot = spots.find((q) => !overlaps(q)) ?? spots[0];
      placed.push(spot);
      this.haloText(ctx, a.id, spot.x, spot.y, "#aab6c6", 3);
    }
  }

  drawScaleBar(ctx) {
    const lengthM = niceStep(90 / this.scale);
    const lengthPx = lengthM * this.scale;
    const x = 20, y = this.cssH - 24;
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
  }

  drawNorth(ctx) {
    const x = 26, y = 30;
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
   * Paint one frame.
   * tags: iterable of {id, fix, trail: [[x, y], ...], dispX, dispY, stale}
   * occupied: Set of zone ids with a tag in them.
   */
  draw(tags, { selectedId = null, occupied = new Set() } = {}) {
    if (this.staticDirty) { this.drawStatic(); this.staticDirty = false; }
    const ctx = this.ctx;
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.clearRect(0, 0, this.canvas.width, this.canvas.height);
    ctx.drawImage(this.layer, 0, 0);
    ctx.setTransform(this.dpr, 0, 0, this.dpr, 0, 0);
    if (!this.floor) return;
    const s = this.scale;

    this.zones.forEach((z, i) => {
      if (!occupied.has(z.id) || (z.polygon ?? []).length < 3) return;
      this.tracePolygon(ctx, z.polygon);
      ctx.fillStyle = withAlpha(this.zoneColour(i), 0.09);
      ctx.fill();
    });

    // Batched by colour (and, for trails, by age bucket) so that hundreds of tags cost a
    // few dozen fills and strokes rather than thousands.
    const groups = new Map(); // colour -> {fresh: [], stale: []}
    for (const t of tags) {
      const colour = methodColor(t.fix.method);
      let g = groups.get(colour);
      if (!g) { g = { fresh: [], stale: [] }; groups.set(colour, g); }
      (t.stale ? g.stale : g.fresh).push(t);
    }

    ctx.lineCap = "round";
    ctx.lineJoin = "round";
    // Wide translucent strokes are the costliest thing here without a GPU; a crowded
    // floor gets 1 px trails, which rasterise several times faster (and clutter less).
    ctx.lineWidth = tags.length > CROWDED_TAGS ? 1 : 2;
    for (const [colour, g] of groups) {
      for (const [list, fade] of [[g.stale, 0.25], [g.fresh, 0.7]]) {
        if (!list.length) continue;
        for (let b = 0; b < TRAIL_BUCKETS; b++) {
          ctx.beginPath();
          let any = false;
          for (const t of list) {
            const n = t.trail.length;
            if (n < 2) continue;
            // Segment i (1..n-1) falls in bucket floor((i - 1) * B / (n - 1)): oldest first.
            const from = 1 + Math.ceil((b * (n - 1)) / TRAIL_BUCKETS);
            const to = Math.ceil(((b + 1) * (n - 1)) / TRAIL_BUCKETS);
            if (to < from) continue;
            ctx.moveTo(this.sx(t.trail[from - 1][0]), this.sy(t.trail[from - 1][1]));
            for (let i = from; i <= to; i++) ctx.lineTo(this.sx(t.trail[i][0]), this.sy(t.trail[i][1]));
            any = true;
          }
          if (!any) continue;
          ctx.strokeStyle = withAlpha(colour, (fade * (b + 1)) / TRAIL_BUCKETS);
          ctx.stroke();
        }
      }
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

    // Labels where they fit: a coarse occupancy grid keeps them from piling up (and
    // bounds the text work) when many tags crowd together. The selected tag goes first.
    ctx.font = `600 12px ${FONT}`;
    ctx.textAlign = "left";
    ctx.textBaseline = "middle";
    const taken = new Set();
    const cellW = 64, cellH = 16;
    const order = selected ? [selected, ...tags.filter((t) => t !== selected)] : tags;
    for (const t of order) {
      const lx = this.sx(t.dispX) + 10, ly = this.sy(t.dispY) - 10;
      const w = Math.ceil((t.labelW ??= ctx.measureText(t.id).width) / cellW);
      const cx = Math.floor(lx / cellW), cy = Math.floor(ly / cellH);
      let free = true;
      for (let i = 0; i <= w && free; i++) if (taken.has(cy * 4096 + cx + i)) free = false;
      if (!free && t !== selected) continue;
      for (let i = 0; i <= w; i++) taken.add(cy * 4096 + cx + i);
      ctx.globalAlpha = t.stale ? 0.45 : 1;
      this.haloText(ctx, t.id, lx, ly, "#e6edf3", 4);
    }
    ctx.globalAlpha = 1;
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
