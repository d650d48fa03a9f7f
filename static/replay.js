// History replay: fixes of some tags over a time range, from GET /api/v1/positions (paged),
// played back on the map with a time slider and a speed control.

import { enc, getJSON } from "/static/api.js";
import { methodColor } from "/static/render.js";

const PAGE_LIMIT = 10000;
const MAX_FIXES = 100000;     // a bound on what one replay holds in the page
const TRAIL_FIXES = 40;
const INTERPOLATE_GAP_S = 5;  // fixes further apart than this are not blended between
const STALE_AFTER_S = 10;
const SLIDER_STEPS = 1000;

const $ = (id) => document.getElementById(id);
const pad = (n) => String(n).padStart(2, "0");

/** A Date as the value of an <input type="datetime-local"> (local time, seconds). */
function localInputValue(date) {
  return `${date.getFullYear()}-${pad(date.getMonth() + 1)}-${pad(date.getDate())}T${pad(date.getHours())}:${pad(date.getMinutes())}:${pad(date.getSeconds())}`;
}

function formatTime(epochS) {
  const d = new Date(epochS * 1000);
  return `${d.toLocaleDateString([], { month: "short", day: "numeric" })} ${d.toLocaleTimeString([], { hour12: false })}`;
}

/** Index of the last fix at or before t (fixes sorted by timestamp), -1 if none. */
function lastAtOrBefore(fixes, t) {
  let lo = 0, hi = fixes.length - 1, found = -1;
  while (lo <= hi) {
    const mid = (lo + hi) >> 1;
    if (fixes[mid].timestamp <= t) { found = mid; lo = mid + 1; } else hi = mid - 1;
  }
  return found;
}

export function createReplay(ctx) {
  const state = {
    byTag: new Map(), // tag_id -> fixes, oldest first
    t0: 0, t1: 0, t: 0,
    playing: false,
    speed: 10,
    loaded: false,
    fixes: 0,
    lastTickMs: null,
    tagsShown: [],
    shown: [],   // [{id, x, y}] as drawn at the replay's time
  };
  // The testing hook: what the replay holds and shows.
  window.locus.replay = {
    get loaded() { return state.loaded; },
    get fixes() { return state.fixes; },
    get t() { return state.t; },
    get t0() { return state.t0; },
    get t1() { return state.t1; },
    get playing() { return state.playing; },
    get tagsShown() { return state.tagsShown; },
    get shown() { return state.shown; },
  };
  let generation = 0;

  function fillTags() {
    const box = $("replay-tags");
    const ticked = new Set([...box.querySelectorAll("input:checked")].map((i) => i.value));
    const ids = ctx.tagIds;
    box.replaceChildren(...ids.map((id) => ctx.el(
      "label", { class: "check" },
      ctx.el("input", { type: "checkbox", value: id, checked: ticked.has(id), "data-testid": "replay-tag" }),
      ctx.el("span", {}, id),
    )));
    if (!ids.length) box.append(ctx.el("p", { class: "muted small" }, "No tags on this site yet."));
  }

  function setRange(minutes) {
    const now = new Date();
    $("replay-to").value = localInputValue(now);
    $("replay-from").value = localInputValue(new Date(now.getTime() - minutes * 60000));
  }

  function status(text, kind = "") {
    const node = $("replay-status");
    node.textContent = text;
    node.dataset.kind = kind;
  }

  async function load() {
    const gen = ++generation;
    const fromS = new Date($("replay-from").value).getTime() / 1000;
    const toS = new Date($("replay-to").value).getTime() / 1000;
    for (const id of ["replay-from", "replay-to"]) $(id).removeAttribute("aria-invalid");
    if (!Number.isFinite(fromS)) { $("replay-from").setAttribute("aria-invalid", "true"); status("Give a start time.", "error"); return; }
    if (!Number.isFinite(toS)) { $("replay-to").setAttribute("aria-invalid", "true"); status("Give an end time.", "error"); return; }
    if (toS <= fromS) { $("replay-to").setAttribute("aria-invalid", "true"); status("The end must come after the start.", "error"); return; }
    const tags = [...$("replay-tags").querySelectorAll("input:checked")].map((i) => i.value);
    pause();
    status("Loading…");
    const byTag = new Map();
    let total = 0, truncated = false;
    try {
      for (const tagId of tags.length ? tags : [null]) {
        let cursor = null;
        do {
          // The fields hold whole seconds: "to 12:00:05" means through the end of that second.
          const q = new URLSearchParams({ site_id: ctx.siteId, from: String(fromS), to: String(toS + 0.999999), limit: String(PAGE_LIMIT) });
          if (tagId) q.set("tag_id", tagId);
          if (cursor) q.set("cursor", cursor);
          const page = await getJSON(`/api/v1/positions?${q}`);
          if (gen !== generation) return;
          for (const fix of page.positions ?? []) {
            if (!byTag.has(fix.tag_id)) byTag.set(fix.tag_id, []);
            byTag.get(fix.tag_id).push(fix);
          }
          total += (page.positions ?? []).length;
          cursor = page.next_cursor;
          status(`Loading… ${total} fixes`);
          if (total >= MAX_FIXES && cursor) { truncated = true; cursor = null; }
        } while (cursor);
        if (truncated) break;
      }
    } catch (error) {
      if (gen !== generation) return;
      if (error.status === 401) { ctx.showSignIn({ refused: true }); return; }
      status(`Could not load the history: ${error.message}`, "error");
      return;
    }
    for (const list of byTag.values()) list.sort((a, b) => a.timestamp - b.timestamp);
    state.byTag = byTag;
    state.fixes = total;
    if (!total) {
      state.loaded = false;
      $("replay-player").hidden = true;
      status("No fixes in that range. Try a longer one, or other tags.", "warn");
      ctx.redraw();
      return;
    }
    let t0 = Infinity, t1 = -Infinity;
    for (const list of byTag.values()) { t0 = Math.min(t0, list[0].timestamp); t1 = Math.max(t1, list.at(-1).timestamp); }
    Object.assign(state, { t0, t1, t: t0, loaded: true });
    status(`${total} fixes of ${byTag.size} tag${byTag.size === 1 ? "" : "s"}, ${formatTime(t0)} – ${formatTime(t1)}` +
      (truncated ? ` (the first ${MAX_FIXES} only: narrow the range for the rest)` : ""), "ok");
    $("replay-player").hidden = false;
    summarise();
    // Show the floor the first fix is on when the current one has none of them.
    const floors = new Set([...byTag.values()].flatMap((l) => l.map((f) => f.floor)));
    if (!floors.has(ctx.floorId)) {
      const first = [...byTag.values()].map((l) => l[0]).sort((a, b) => a.timestamp - b.timestamp)[0];
      if (first?.floor && ctx.deployment?.floors?.some((f) => f.id === first.floor)) ctx.selectFloor(first.floor);
    }
    seek(t0);
  }

  function summarise() {
    const methods = new Map();
    const items = [];
    for (const [tagId, list] of [...state.byTag].sort()) {
      const own = new Map();
      for (const f of list) { own.set(f.method, (own.get(f.method) ?? 0) + 1); methods.set(f.method, (methods.get(f.method) ?? 0) + 1); }
      items.push(ctx.el("li", { "data-testid": "replay-track", dataset: { tagId } },
        ctx.el("b", {}, tagId), ` ${list.length} fixes · `,
        ...[...own].flatMap(([m, n], i) => [i ? ", " : "", ctx.el("span", { style: { color: methodColor(m) } }, m), ` ${n}`])));
    }
    $("replay-summary").replaceChildren(...items);
    ctx.setLegend([...methods].sort((a, b) => b[1] - a[1]));
  }

  function seek(t) {
    state.t = Math.min(state.t1, Math.max(state.t0, t));
    const span = state.t1 - state.t0;
    $("replay-slider").value = String(span > 0 ? Math.round(((state.t - state.t0) / span) * SLIDER_STEPS) : 0);
    $("replay-slider").setAttribute("aria-valuetext", formatTime(state.t));
    $("replay-clock").textContent = formatTime(state.t);
    ctx.redraw();
  }

  function play() {
    if (!state.loaded) return;
    if (state.t >= state.t1) seek(state.t0);
    state.playing = true;
    state.lastTickMs = null;
    $("replay-play").textContent = "Pause";
    $("replay-play").setAttribute("aria-pressed", "true");
  }

  function pause() {
    state.playing = false;
    $("replay-play").textContent = "Play";
    $("replay-play").setAttribute("aria-pressed", "false");
  }

  $("replay-form").addEventListener("submit", (event) => { event.preventDefault(); load(); });
  for (const chip of document.querySelectorAll("#replay-form .chip")) chip.onclick = () => setRange(Number(chip.dataset.minutes));
  $("replay-slider").addEventListener("input", () => {
    const span = state.t1 - state.t0;
    seek(state.t0 + (Number($("replay-slider").value) / SLIDER_STEPS) * span);
  });
  $("replay-play").onclick = () => (state.playing ? pause() : play());
  $("replay-speed").onchange = () => { state.speed = Number($("replay-speed").value); };
  state.speed = Number($("replay-speed").value);

  return {
    enter() {
      fillTags();
      if (!$("replay-from").value) setRange(15);
      if (state.loaded) summarise();
    },
    leave() { pause(); },
    siteChanged() {
      generation++;
      pause();
      Object.assign(state, { byTag: new Map(), loaded: false, fixes: 0, tagsShown: [] });
      $("replay-player").hidden = true;
      $("replay-summary").replaceChildren();
      $("replay-tags").replaceChildren();
      status("");
      fillTags();
    },
    /** Advance the clock while playing; true when the map must be redrawn. */
    tick(nowMs) {
      if (!state.playing) { state.lastTickMs = nowMs; return false; }
      const dtS = state.lastTickMs == null ? 0 : Math.min(0.25, (nowMs - state.lastTickMs) / 1000);
      state.lastTickMs = nowMs;
      seek(state.t + dtS * state.speed);
      if (state.t >= state.t1) pause();
      return true;
    },
    /** Tracks as the map draws them, at the replay's time, on the shown floor. */
    visibleTracks() {
      const out = [];
      if (!state.loaded) { state.tagsShown = []; state.shown = []; return out; }
      const t = state.t;
      for (const [tagId, list] of state.byTag) {
        const i = lastAtOrBefore(list, t);
        if (i < 0) continue;
        const fix = list[i];
        if (fix.floor !== ctx.floorId) continue;
        let x = fix.x_m, y = fix.y_m;
        const next = list[i + 1];
        if (next && next.floor === fix.floor && next.timestamp - fix.timestamp <= INTERPOLATE_GAP_S && next.timestamp > fix.timestamp) {
          const f = (t - fix.timestamp) / (next.timestamp - fix.timestamp);
          x += f * (next.x_m - x);
          y += f * (next.y_m - y);
        }
        const trail = [];
        for (let j = Math.max(0, i - TRAIL_FIXES + 1); j <= i; j++) {
          if (list[j].floor === fix.floor) trail.push([list[j].x_m, list[j].y_m, list[j].method]);
        }
        trail.push([x, y, fix.method]);
        out.push({ id: tagId, fix, trail, dispX: x, dispY: y, stale: t - fix.timestamp > STALE_AFTER_S });
      }
      state.tagsShown = out.map((o) => o.id);
      state.shown = out.map((o) => ({ id: o.id, x: o.dispX, y: o.dispY }));
      return out;
    },
  };
}
