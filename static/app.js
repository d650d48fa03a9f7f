// Locus dashboard: picks a site and floor, keeps the latest fix per tag from REST and the
// websocket stream, and paints it with requestAnimationFrame. Fixes never touch the DOM
// directly; the side panel is refreshed a few times a second from the same state.
// Three modes share the map: Live, Replay (replay.js) and Edit (editor.js, admin keys only).

import { FloorView, methodColor, knownMethods } from "/static/render.js";
import { apiFetch, enc, getJSON, getKey, imageObjectUrl, setKey } from "/static/api.js";
import { createReplay } from "/static/replay.js";
import { createEditor } from "/static/editor.js";
import { createStatus } from "/static/status.js";

const TRAIL_LENGTH = 20;
const EVENT_LOG_LENGTH = 20;
const STALE_AFTER_S = 10;
const PANEL_REFRESH_MS = 250;
const SITES_POLL_MS = 5000;
const OCCUPANCY_POLL_MS = 3000; // the server's count (debounced like the zone events)
const BACKOFF_MIN_MS = 500;
const BACKOFF_MAX_MS = 10000;
const EASE_TAU_MS = 90;     // display smoothing between fixes
const SNAP_DISTANCE_M = 3;  // jumps longer than this are drawn at once, not eased
const CATCH_UP_DELAY_MS = 300;
const MAX_FLOOR_TABS = 4;   // more floors (or several buildings) get a drop-down instead

const $ = (id) => document.getElementById(id);

// ---------------------------------------------------------------- state

/** The testing hook: what the page knows, in plain data. */
const locus = {
  state: {},          // tag_id -> latest fix (CONTRACT §4 shape)
  connected: false,
  framesReceived: 0,
  fixesReceived: 0,
  reconnects: 0,
  missedZoneEvents: 0, // zone events the server had to shed for us (slow client)
  zoneEvents: [],     // newest first, at most EVENT_LOG_LENGTH
  occupancy: {},      // zone_id -> [tag ids], from the server's debounced state and events
  siteId: null,
  floorId: null,
  mode: "live",
  scope: null,        // the key's scope: read or admin ("admin" when the server is open)
  following: null,
  stats: { drawMs: 0, panelMs: 0 },
  dropConnection: () => socket?.close(4000, "dropped by client"),
};
window.locus = locus;

const tracks = new Map(); // tag_id -> {id, fix, trail, dispX, dispY, refTimeS}
let deployment = null;
let deploymentEtag = null;
let zonesById = new Map();
let tagNames = new Map();
let selectedId = null;
let generation = 0;  // bumps on site change; late answers for an old site are dropped
let socket = null;
let backoffAttempt = 0;
let reconnectTimer = null;
let countdownTimer = null;
let stableTimer = null;
let catchUpTimer = null;
let occupancyTimer = null;
const shed = { frames: 0, events: 0 }; // counters as last reported on this connection
let dirty = true;
let panelUrgent = true; // a click or a floor change: refresh the panel on the next frame
let eventsDirty = false;
let eventSeq = 0;
let occupancy = new Map(); // zone_id -> Set of tag ids

const view = new FloorView($("floor-canvas"));
view.onNeedsRedraw = () => { dirty = true; };
Object.defineProperty(locus, "floorplan", { get: () => view.imageState, enumerable: true });
Object.defineProperty(locus, "view", {
  get: () => ({ zoom: view.zoom, centerX: view.centerX, centerY: view.centerY, tagLabels: view.tagLabelsShown }),
  enumerable: true,
});
/** Testing hook: where a site point (metres) is drawn, in page CSS pixels. */
locus.toPage = (x, y) => {
  const rect = $("floor-canvas").getBoundingClientRect();
  return [rect.left + view.sx(x), rect.top + view.sy(y)];
};
// The legend floats over the map's bottom edge; the floor is fitted above it.
new ResizeObserver(() => {
  const legend = $("legend");
  view.setInsets({ bottom: legend.childElementCount ? legend.offsetHeight + 10 : 0 });
}).observe($("legend"));

// ---------------------------------------------------------------- helpers

function toEpochS(ts) {
  if (typeof ts === "number") return ts;
  if (typeof ts === "string") {
    const n = Number(ts);
    if (Number.isFinite(n)) return n;
    const ms = Date.parse(ts);
    if (Number.isFinite(ms)) return ms / 1000;
  }
  return NaN;
}

/** Age reference: the fix's own time when it looks like wall-clock time, else arrival. */
function referenceTimeS(fix) {
  const nowS = Date.now() / 1000;
  const ts = toEpochS(fix.timestamp);
  return Number.isFinite(ts) && Math.abs(nowS - ts) < 86400 ? Math.min(ts, nowS) : nowS;
}

function formatAge(ageS) {
  if (ageS < 10) return `${ageS.toFixed(1)} s`;
  if (ageS < 90) return `${Math.round(ageS)} s`;
  if (ageS < 5400) return `${Math.round(ageS / 60)} min`;
  if (ageS < 172800) return `${Math.round(ageS / 3600)} h`;
  return `${Math.round(ageS / 86400)} d`;
}

function formatClock(ts) {
  const s = toEpochS(ts);
  const d = Number.isFinite(s) && s > 1e9 ? new Date(s * 1000) : new Date();
  return d.toLocaleTimeString([], { hour12: false, hour: "2-digit", minute: "2-digit", second: "2-digit" });
}

export function el(tag, props = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(props)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") node.className = v;
    else if (k === "dataset") Object.assign(node.dataset, v);
    else if (k === "style") Object.assign(node.style, v);
    else node.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children) if (c !== null && c !== undefined) node.append(c);
  return node;
}

// ---------------------------------------------------------------- API key (servers with LOCUS_AUTH on)

/** Ask for a key (the server answered 401); `refused` when the key given was not accepted. */
function showSignIn({ refused = false, message = "" } = {}) {
  disconnect();
  const box = $("sign-in");
  const error = $("sign-in-error");
  error.textContent = message || (refused ? "That key was refused (unknown or revoked). Check it and try again." : "");
  error.hidden = !error.textContent;
  $("sign-in-key").setAttribute("aria-invalid", String(Boolean(error.textContent)));
  setStatus("connecting", "Sign in needed");
  box.hidden = false;
  // Everything behind the dialog is out of reach of the keyboard and screen readers.
  for (const node of [document.querySelector(".topbar"), document.querySelector(".layout")]) node.inert = true;
  $("sign-in-key").focus();
}

function hideSignIn() {
  $("sign-in").hidden = true;
  for (const node of [document.querySelector(".topbar"), document.querySelector(".layout")]) node.inert = false;
}

$("sign-in-form").addEventListener("submit", (event) => {
  event.preventDefault();
  const value = $("sign-in-key").value.trim();
  if (!value) return;
  setKey(value);
  $("sign-in-key").value = "";
  hideSignIn();
  $("sign-out").hidden = false;
  loadSites();
});

$("sign-out").addEventListener("click", () => {
  setKey(null);
  location.reload();
});
$("sign-out").hidden = !getKey();

/** What this key may do: read keys watch and replay; admin keys also edit. */
async function loadScope() {
  try {
    const me = await getJSON("/api/v1/keys/me");
    locus.scope = me.scope;
    const role = $("role");
    role.hidden = me.auth === "off";
    role.textContent = me.scope === "admin" ? "admin" : "read only";
    role.dataset.scope = me.scope;
    role.title = me.name ? `Signed in with key “${me.name}” (${me.scope}${me.site_id ? `, site ${me.site_id}` : ""})` : "";
  } catch (error) {
    locus.scope = "read"; // when in doubt, offer no edits: the server would refuse them anyway
  }
  $("mode-edit").hidden = false; // an operator sees the tab and learns why it is read-only
  $("mode-edit").textContent = locus.scope === "admin" ? "Edit" : "Edit (read only)";
  editor.setReadOnly(locus.scope !== "admin");
}

function setParam(name, value) {
  const url = new URL(location.href);
  if (value == null) url.searchParams.delete(name);
  else url.searchParams.set(name, value);
  history.replaceState(null, "", url);
}

function showMessage(title, detail = "") {
  const box = $("map-message");
  if (!title) { box.hidden = true; box.replaceChildren(); return; }
  box.replaceChildren(el("strong", {}, title));
  if (detail) box.append(detail);
  box.hidden = false;
}

// ---------------------------------------------------------------- connection status

function setStatus(state, text) {
  const node = $("status");
  node.dataset.state = state;
  node.querySelector(".status-text").textContent = text;
}

// ---------------------------------------------------------------- fixes and events

function applyFix(fix) {
  if (!fix || typeof fix.tag_id !== "string") return;
  if (locus.siteId && fix.site_id && fix.site_id !== locus.siteId) return;
  const x = Number(fix.x_m), y = Number(fix.y_m);
  if (!Number.isFinite(x) || !Number.isFinite(y)) return;
  locus.fixesReceived++;
  let track = tracks.get(fix.tag_id);
  if (track) {
    // REST and the stream can overlap after a reconnect; never step back in time.
    const prev = toEpochS(track.fix.timestamp), next = toEpochS(fix.timestamp);
    if (Number.isFinite(prev) && Number.isFinite(next) && next < prev) return;
    if (Number.isFinite(prev) && next === prev && track.fix.x_m === fix.x_m && track.fix.y_m === fix.y_m) return;
    if (track.fix.floor !== fix.floor) { track.trail.length = 0; track.dispX = x; track.dispY = y; }
    const dx = x - track.dispX, dy = y - track.dispY;
    if (dx * dx + dy * dy > SNAP_DISTANCE_M * SNAP_DISTANCE_M) { track.dispX = x; track.dispY = y; }
  } else {
    track = { id: fix.tag_id, fix, trail: [], dispX: x, dispY: y, refTimeS: 0 };
    tracks.set(fix.tag_id, track);
  }
  track.fix = fix;
  track.refTimeS = referenceTimeS(fix);
  // Each point keeps its fix's method, so a trail shows where the method changed.
  track.trail.push([x, y, fix.method]);
  if (track.trail.length > TRAIL_LENGTH) track.trail.shift();
  locus.state[fix.tag_id] = fix;
  status.noteFix(fix);
  dirty = true;
}

function applyZoneEvent(event) {
  if (locus.siteId && event.site_id && event.site_id !== locus.siteId) return;
  eventSeq++;
  locus.zoneEvents.unshift({ ...event, seq: eventSeq });
  if (locus.zoneEvents.length > EVENT_LOG_LENGTH) locus.zoneEvents.length = EVENT_LOG_LENGTH;
  eventsDirty = true;
  // Occupancy follows the events between polls of the server's own count.
  if (event.zone_id) {
    if (event.event === "enter") {
      for (const set of occupancy.values()) set.delete(event.tag_id);
      if (!occupancy.has(event.zone_id)) occupancy.set(event.zone_id, new Set());
      occupancy.get(event.zone_id).add(event.tag_id);
    } else if (event.event === "exit") {
      occupancy.get(event.zone_id)?.delete(event.tag_id);
    }
    occupancyChanged();
  }
}

function occupancyChanged() {
  locus.occupancy = Object.fromEntries([...occupancy].map(([z, s]) => [z, [...s].sort()]));
  panelUrgent = dirty = true;
}

async function fetchOccupancy(gen) {
  clearTimeout(occupancyTimer);
  try {
    const body = await getJSON(`/api/v1/sites/${enc(locus.siteId)}/occupancy`);
    if (gen !== generation) return;
    occupancy = new Map((body.zones ?? []).map((z) => [z.zone_id, new Set(z.tags ?? [])]));
    occupancyChanged();
  } catch (error) {
    console.warn("occupancy:", error.message);
  }
  if (gen === generation) occupancyTimer = setTimeout(() => fetchOccupancy(gen), OCCUPANCY_POLL_MS);
}

/** Sync the log's DOM with locus.zoneEvents: new rows on top, old ones dropped. */
function refreshEventLog() {
  const log = $("event-log");
  const shown = new Set();
  for (const li of [...log.children]) shown.add(Number(li.dataset.seq));
  const wanted = new Set(locus.zoneEvents.map((e) => e.seq));
  for (const li of [...log.children]) if (!wanted.has(Number(li.dataset.seq))) li.remove();
  const fresh = [];
  for (const event of locus.zoneEvents) {
    if (shown.has(event.seq)) break; // everything below is already on the page
    fresh.push(eventRow(event));
  }
  log.prepend(...fresh);
  $("events-empty").hidden = locus.zoneEvents.length > 0;
}

function eventRow(event) {
  const zoneName = event.zone_name || zonesById.get(event.zone_id)?.name || event.zone_id || "?";
  const entered = event.event === "enter";
  const li = el(
    "li",
    {
      class: "fresh",
      "data-testid": "zone-event",
      dataset: { seq: String(event.seq), event: event.event, tagId: event.tag_id, zoneId: event.zone_id ?? "" },
    },
    el("time", {}, formatClock(event.timestamp)),
    el("span", { class: "arrow", "aria-hidden": "true" }, entered ? "→" : "←"),
    el("span", { class: "what" }, el("b", {}, event.tag_id), entered ? " entered " : " left ", zoneName),
  );
  li.title = `${event.tag_id} ${entered ? "entered" : "left"} ${zoneName} (${event.zone_id})`;
  return li;
}

function handleFrame(raw) {
  let message;
  try { message = JSON.parse(raw); } catch { return; }
  locus.framesReceived++;
  noteShedding(message);
  if (message.type === "positions" && Array.isArray(message.positions)) {
    for (const fix of message.positions) applyFix(fix);
  } else if (message.type === "zone_event") {
    applyZoneEvent(message);
  } else if (message.type === "position" && message.position) {
    applyFix(message.position);
  }
}

/**
 * A client that falls behind gets less than everything, and the frames say how much:
 * `dropped_frames` (whole frames lost: the latest positions fill the gap, fetched at most
 * every 300 ms) or `dropped_events` (zone events lost for good: the log says so).
 * Superseded fixes need nothing, as the newest fix per tag still arrives.
 */
function noteShedding(message) {
  const droppedFrames = Number(message.dropped_frames);
  if (droppedFrames > shed.frames) {
    shed.frames = droppedFrames;
    const gen = generation;
    catchUpTimer ??= setTimeout(() => { catchUpTimer = null; fetchLatest(gen); }, CATCH_UP_DELAY_MS);
  }
  const droppedEvents = Number(message.dropped_events);
  if (droppedEvents > shed.events) {
    locus.missedZoneEvents += droppedEvents - shed.events;
    shed.events = droppedEvents;
    const note = $("events-missed");
    note.textContent = `${locus.missedZoneEvents} missed`;
    note.hidden = false;
    fetchOccupancy(generation); // the counts may have moved with the lost events
  }
}

async function fetchLatest(gen) {
  try {
    const body = await getJSON(`/api/v1/sites/${enc(locus.siteId)}/positions/latest`);
    if (gen !== generation) return;
    const fixes = Array.isArray(body) ? body : body.positions ?? [];
    for (const fix of fixes) applyFix(fix);
    panelUrgent = true;
  } catch (error) {
    console.warn("latest positions:", error.message);
  }
}

// ---------------------------------------------------------------- websocket

function connect({ retry = false } = {}) {
  clearTimeout(reconnectTimer);
  clearInterval(countdownTimer);
  const gen = generation;
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  shed.frames = shed.events = 0;
  const ws = new WebSocket(`${proto}//${location.host}/api/v1/stream?site_id=${enc(locus.siteId)}`);
  socket = ws;
  setStatus(retry ? "reconnecting" : "connecting", retry ? "Reconnecting…" : "Connecting…");

  ws.onopen = () => {
    if (ws !== socket) return;
    // The key goes in the first message, not the URL, so it never lands in an access log.
    const key = getKey();
    if (key) ws.send(JSON.stringify({ type: "auth", token: key }));
    // Backoff resets once the link proves itself (a frame, or a few quiet seconds),
    // so a server that accepts and drops at once is not hammered.
    stableTimer = setTimeout(() => { if (ws === socket) backoffAttempt = 0; }, 5000);
    locus.connected = true;
    setStatus("connected", "Connected");
    // Anything that moved while we were away arrives via the latest positions.
    fetchLatest(gen);
    if (retry) fetchOccupancy(gen);
  };
  ws.onmessage = (event) => {
    if (ws !== socket) return;
    backoffAttempt = 0;
    handleFrame(event.data);
  };
  ws.onclose = (event) => {
    clearTimeout(stableTimer);
    if (ws !== socket) return;
    locus.connected = false;
    socket = null;
    if (event.code === 4401) { showSignIn({ refused: Boolean(getKey()) }); return; }
    if (event.code === 4403) {
      setStatus("reconnecting", "Not allowed");
      showMessage("This key cannot watch this site", event.reason || "Sign out and use a key for this site.");
      return;
    }
    scheduleReconnect();
  };
  ws.onerror = () => {}; // onclose follows and does the work
}

function scheduleReconnect() {
  const base = Math.min(BACKOFF_MAX_MS, BACKOFF_MIN_MS * 2 ** backoffAttempt);
  const delayMs = base * (0.75 + Math.random() * 0.5);
  backoffAttempt++;
  locus.reconnects++;
  let remaining = Math.ceil(delayMs / 1000);
  setStatus("reconnecting", `Offline · retry in ${remaining} s`);
  const started = performance.now();
  const tick = () => {
    const left = Math.ceil((delayMs - (performance.now() - started)) / 1000);
    if (left !== remaining && left > 0) { remaining = left; setStatus("reconnecting", `Offline · retry in ${left} s`); }
  };
  clearInterval(countdownTimer);
  countdownTimer = setInterval(tick, 250);
  reconnectTimer = setTimeout(() => { clearInterval(countdownTimer); connect({ retry: true }); }, delayMs);
}

function disconnect() {
  clearTimeout(reconnectTimer);
  clearInterval(countdownTimer);
  const ws = socket;
  socket = null;
  locus.connected = false;
  if (ws) ws.close(1000, "site changed");
}

// ---------------------------------------------------------------- sites and floors

/** The site to open when the URL names none: the one with the newest fix, else the first. */
function siteInUse(sites) {
  let best = null;
  for (const s of sites) {
    if (s.last_fix_at != null && (best == null || s.last_fix_at > best.last_fix_at)) best = s;
  }
  return (best ?? sites[0])?.id;
}

async function loadSites() {
  let sites;
  try {
    sites = await getJSON("/api/v1/sites");
  } catch (error) {
    if (error.status === 401) { showSignIn({ refused: Boolean(getKey()) }); return; }
    if (error.status === 403) { showSignIn({ message: "That key may not read this server's sites." }); return; }
    setStatus("reconnecting", "Server unreachable");
    showMessage("Cannot reach the server", `Retrying… (${error.message})`);
    setTimeout(loadSites, SITES_POLL_MS);
    return;
  }
  await loadScope();
  const select = $("site-select");
  fillSiteOptions(sites);
  const wanted = new URL(location.href).searchParams.get("site");
  if (!sites.length && !wanted) {
    setStatus("connecting", "No sites");
    showMessage("No sites yet", "Import a deployment with locus deploy import FILE or PUT /api/v1/sites/{id}/deployment.");
    setTimeout(loadSites, SITES_POLL_MS);
    return;
  }
  let siteId = wanted && (sites.some((s) => s.id === wanted) || !sites.length) ? wanted : siteInUse(sites);
  if (wanted && !sites.some((s) => s.id === wanted)) {
    // Keep an unknown ?site= selectable so the error below names it.
    select.append(el("option", { value: wanted }, wanted));
    siteId = wanted;
  }
  select.value = siteId;
  select.onchange = () => {
    setParam("floor", null); // floor ids belong to the old site
    selectSite(select.value);
  };
  // Sites created after the page loaded show up when the picker is next opened.
  select.addEventListener("focus", refreshSiteOptions);
  selectSite(siteId);
}

function fillSiteOptions(sites) {
  const select = $("site-select");
  const current = select.value;
  const options = sites.map((s) => el("option", { value: s.id }, s.name || s.id));
  if (current && !sites.some((s) => s.id === current)) options.push(el("option", { value: current }, current));
  select.replaceChildren(...options);
  if (current) select.value = current;
}

async function refreshSiteOptions() {
  try {
    fillSiteOptions(await getJSON("/api/v1/sites"));
  } catch {
    // The picker keeps what it had; the connection status already tells the story.
  }
}

async function selectSite(siteId) {
  document.getElementById("site-link").href = `/static/site.html?site=${enc(siteId)}`;
  generation++;
  const gen = generation;
  disconnect();
  backoffAttempt = 0;
  tracks.clear();
  for (const k of Object.keys(locus.state)) delete locus.state[k];
  locus.zoneEvents.length = 0;
  locus.missedZoneEvents = 0;
  occupancy = new Map();
  occupancyChanged();
  $("events-missed").hidden = true;
  $("event-log").replaceChildren();
  $("events-empty").hidden = false;
  selectedId = null;
  setFollow(null);
  locus.siteId = siteId;
  setParam("site", siteId);
  panelUrgent = dirty = true;

  try {
    await loadDeployment(siteId);
  } catch (error) {
    if (gen !== generation) return;
    deployment = null;
    view.setFloor({ floor: null, anchors: [], zones: [] });
    showMessage(error.status === 404 ? `Unknown site “${siteId}”` : "Could not load the deployment", error.message);
    setStatus("reconnecting", "No deployment");
    if (error.status !== 404) setTimeout(() => gen === generation && selectSite(siteId), SITES_POLL_MS);
    return;
  }
  if (gen !== generation) return;
  document.title = `Locus · ${deployment.site?.name ?? siteId}`;
  const floors = deployment.floors ?? [];
  const wantedFloor = new URL(location.href).searchParams.get("floor");
  renderFloorSwitch(floors);
  selectFloor(floors.some((f) => f.id === wantedFloor) ? wantedFloor : floors[0]?.id ?? null);
  replay.siteChanged();
  editor.siteChanged();
  status.siteChanged();
  fetchLatest(gen);
  fetchOccupancy(gen);
  connect();
}

async function loadDeployment(siteId) {
  const response = await apiFetch(`/api/v1/sites/${enc(siteId)}/deployment`);
  deploymentEtag = response.headers.get("ETag");
  deployment = await response.json();
  zonesById = new Map((deployment.zones ?? []).map((z) => [z.id, z]));
  tagNames = new Map((deployment.tags ?? []).map((t) => [t.id, t.name ?? t.id]));
}

/** Reload the deployment after an edit (or to resolve a conflict), staying on the floor. */
async function reloadDeployment() {
  await loadDeployment(locus.siteId);
  const floors = deployment.floors ?? [];
  renderFloorSwitch(floors);
  const floorId = floors.some((f) => f.id === locus.floorId) ? locus.floorId : floors[0]?.id ?? null;
  selectFloor(floorId, { keepView: floorId === locus.floorId });
}

function floorLabel(f) {
  return f.name || f.id;
}

/** Tabs for a few floors of one building; a drop-down grouped by building for more. */
function renderFloorSwitch(floors) {
  const nav = $("floor-tabs");
  const picker = $("floor-picker");
  const buildings = new Set(floors.map((f) => f.building ?? ""));
  const useTabs = floors.length >= 2 && floors.length <= MAX_FLOOR_TABS && buildings.size === 1;
  nav.hidden = !useTabs;
  picker.hidden = useTabs || floors.length < 2;
  nav.replaceChildren(
    ...(useTabs ? floors : []).map((f) =>
      el(
        "button",
        { class: "floor-tab", role: "tab", type: "button", "data-testid": "floor-tab", dataset: { floorId: f.id } },
        el("span", { class: "floor-name" }, floorLabel(f)),
        el("span", { class: "count", "aria-label": "tags on this floor" }, ""),
      ),
    ),
  );
  for (const button of nav.children) button.onclick = () => selectFloor(button.dataset.floorId);
  // Arrow keys move between tabs, as a tab list should.
  nav.onkeydown = (event) => {
    const tabs = [...nav.children];
    const i = tabs.indexOf(document.activeElement);
    if (i < 0 || !["ArrowLeft", "ArrowRight"].includes(event.key)) return;
    const next = tabs[(i + (event.key === "ArrowRight" ? 1 : tabs.length - 1)) % tabs.length];
    next.focus();
    next.click();
  };
  const select = $("floor-select");
  const sorted = [...floors].sort((a, b) => String(a.building ?? "").localeCompare(String(b.building ?? ""))
    || (b.level ?? 0) - (a.level ?? 0));
  const groups = new Map();
  for (const f of sorted) {
    const key = f.building ?? "";
    if (!groups.has(key)) groups.set(key, []);
    groups.get(key).push(f);
  }
  const options = [];
  for (const [building, list] of groups) {
    const opts = list.map((f) => el("option", { value: f.id, dataset: { name: floorLabel(f) } }, floorLabel(f)));
    options.push(...(buildings.size > 1 ? [el("optgroup", { label: building || "No building" }, ...opts)] : opts));
  }
  select.replaceChildren(...(useTabs ? [] : options));
  select.onchange = () => selectFloor(select.value);
}

function selectFloor(floorId, { keepView = false } = {}) {
  const changed = floorId !== locus.floorId;
  locus.floorId = floorId;
  const floors = deployment?.floors ?? [];
  const floor = floors.find((f) => f.id === floorId) ?? null;
  if (floors.length > 1) setParam("floor", floorId);
  for (const button of $("floor-tabs").children) {
    button.setAttribute("aria-selected", String(button.dataset.floorId === floorId));
    button.tabIndex = button.dataset.floorId === floorId ? 0 : -1;
  }
  if (floorId) $("floor-select").value = floorId;
  const anchors = (deployment?.anchors ?? []).filter((a) => a.floor === floorId);
  const zones = (deployment?.zones ?? []).filter((z) => z.floor === floorId);
  const imageUrl = floor?.floorplan?.image
    ? imageObjectUrl(`/api/v1/sites/${enc(locus.siteId)}/floors/${enc(floorId)}/floorplan`)
    : null;
  view.setFloor({ floor, anchors, zones, imageUrl, keepView: keepView && !changed });
  if (!floor) showMessage("This site has no floors", "Add a floor to the deployment file to see a floorplan.");
  else showMessage(null);
  if (changed && locus.following && tracks.get(locus.following)?.fix.floor !== floorId) setFollow(null);
  editor.floorChanged();
  panelUrgent = dirty = true;
}

// ---------------------------------------------------------------- side panel (throttled)

const rows = new Map(); // tag_id -> {tr, cells}

function makeRow(id) {
  const swatch = el("span", { class: "swatch", "aria-hidden": "true" });
  const name = el("span", { class: "tag-name" }, id);
  const select = el("button", { type: "button", class: "row-button", "aria-label": `Show ${id} on the map` });
  const cells = {
    swatch,
    tag: el("td", {}, el("div", { class: "tag-id" }, swatch, name)),
    zone: el("td", { class: "zone-cell" }),
    method: el("span", { class: "method-pill" }),
    acc: el("td", { class: "num" }),
    age: el("td", { class: "num" }),
  };
  cells.tag.prepend(select);
  const tr = el(
    "tr",
    { "data-testid": "tag-row", dataset: { tagId: id } },
    cells.tag, cells.zone, el("td", {}, cells.method), cells.acc, cells.age,
  );
  tr.title = tagNames.get(id) && tagNames.get(id) !== id ? `${tagNames.get(id)} (${id})` : id;
  const choose = () => {
    const track = tracks.get(id);
    if (track && track.fix.floor !== locus.floorId && deployment?.floors?.some((f) => f.id === track.fix.floor)) {
      selectFloor(track.fix.floor);
    }
    selectedId = selectedId === id ? null : id;
    if (selectedId !== locus.following) setFollow(null);
    panelUrgent = dirty = true;
  };
  tr.onclick = choose;
  select.onclick = (event) => { event.stopPropagation(); choose(); };
  return { tr, cells, last: {} };
}

function setText(row, key, node, text) {
  if (row.last[key] !== text) { node.textContent = text; row.last[key] = text; }
}

function refreshPanel(nowS) {
  const body = $("tag-rows");
  const ids = [...tracks.keys()].sort((a, b) => a.localeCompare(b, undefined, { numeric: true }));
  for (const [id, row] of rows) if (!tracks.has(id)) { row.tr.remove(); rows.delete(id); }
  let order = 0;
  const methodCounts = new Map();
  const floorCounts = new Map();
  for (const id of ids) {
    const { fix, refTimeS } = tracks.get(id);
    let row = rows.get(id);
    if (!row) { row = makeRow(id); rows.set(id, row); }
    if (body.children[order] !== row.tr) body.insertBefore(row.tr, body.children[order] ?? null);
    order++;
    const colour = methodColor(fix.method);
    const ageS = Math.max(0, nowS - refTimeS);
    const zone = fix.zone_id ? zonesById.get(fix.zone_id)?.name ?? fix.zone_id : "—";
    const acc = Number(fix.accuracy_m);
    if (row.last.zone !== zone) row.cells.zone.title = zone;
    setText(row, "zone", row.cells.zone, zone);
    setText(row, "method", row.cells.method, fix.method ?? "?");
    setText(row, "acc", row.cells.acc, Number.isFinite(acc) ? acc.toFixed(2) : "—");
    setText(row, "age", row.cells.age, formatAge(ageS));
    if (row.last.colour !== colour) {
      row.cells.swatch.style.background = colour;
      row.cells.method.style.color = colour;
      row.last.colour = colour;
    }
    row.tr.classList.toggle("stale", ageS > STALE_AFTER_S);
    row.tr.classList.toggle("selected", id === selectedId);
    row.tr.setAttribute("aria-selected", String(id === selectedId));
    row.tr.classList.toggle("other-floor", fix.floor !== locus.floorId);
    row.tr.dataset.floor = fix.floor ?? "";
    row.tr.dataset.zoneId = fix.zone_id ?? "";
    row.tr.dataset.method = fix.method ?? "";
    methodCounts.set(fix.method, (methodCounts.get(fix.method) ?? 0) + 1);
    floorCounts.set(fix.floor, (floorCounts.get(fix.floor) ?? 0) + 1);
  }
  refreshDetail(nowS);
  $("tag-count").textContent = String(ids.length);
  // Bound to the same tracks the map draws: never "no fixes" beside a map with tags.
  $("tags-empty").hidden = ids.length > 0;
  for (const button of $("floor-tabs").children) {
    const n = floorCounts.get(button.dataset.floorId) ?? 0;
    button.querySelector(".count").textContent = n ? String(n) : "";
  }
  for (const option of $("floor-select").querySelectorAll("option")) {
    const n = floorCounts.get(option.value) ?? 0;
    const text = n ? `${option.dataset.name} · ${n} tag${n === 1 ? "" : "s"}` : option.dataset.name;
    if (option.textContent !== text) option.textContent = text;
  }
  refreshZones();
  if (locus.mode === "live" || locus.mode === "status") refreshLegend(methodCounts);
}

let zonesKey = "";
function refreshZones() {
  const zones = (deployment?.zones ?? []).filter((z) => z.floor === locus.floorId);
  const items = zones.map((z) => [z.id, z.name || z.id, occupancy.get(z.id)?.size ?? 0]);
  const key = JSON.stringify(items);
  if (key === zonesKey) return;
  zonesKey = key;
  $("zone-list").replaceChildren(...items.map(([id, name, n], i) => el(
    "li",
    { "data-testid": "zone-count", dataset: { zoneId: id, count: String(n) } },
    el("span", { class: "swatch square", style: { background: view.zoneColour(zones.indexOf(zones[i])) }, "aria-hidden": "true" }),
    el("span", { class: "zone-name" }, name),
    el("span", { class: n ? "badge" : "badge zero" }, `${n}`, el("span", { class: "visually-hidden" }, n === 1 ? " tag" : " tags")),
  )));
  $("zones-empty").hidden = zones.length > 0;
}

let detailKey = "";
/** The card for the selected tag: where, how, and from which anchors; with Follow. */
function refreshDetail(nowS) {
  const box = $("tag-detail");
  const track = selectedId && (locus.mode === "live" || locus.mode === "status") ? tracks.get(selectedId) : null;
  if (!track) { box.hidden = true; detailKey = ""; return; }
  const f = track.fix;
  const zone = f.zone_id ? zonesById.get(f.zone_id)?.name ?? f.zone_id : "—";
  const fmt = (v) => (Number.isFinite(Number(v)) ? Number(v).toFixed(2) : "—");
  const items = [
    ["Position", `${fmt(f.x_m)}, ${fmt(f.y_m)}, ${fmt(f.z_m)} m`],
    ["Floor", f.floor ?? "—"],
    ["Zone", zone],
    ["Method", f.method ?? "?"],
    ["Accuracy", `± ${fmt(f.accuracy_m)} m`],
    ["Anchors", (f.anchors_used ?? []).join(" ") || "—"],
    ["NLOS", (f.nlos_anchors ?? []).join(" ") || "—"],
    ["Age", formatAge(Math.max(0, nowS - track.refTimeS))],
  ];
  const following = locus.following === selectedId;
  const key = JSON.stringify([selectedId, items, following]);
  if (key === detailKey) return;
  detailKey = key;
  const name = tagNames.get(selectedId);
  const title = el("h3", {}, el("span", { class: "swatch", style: { background: methodColor(f.method) } }), selectedId);
  if (name && name !== selectedId) title.append(el("span", { class: "sub" }, name));
  const follow = el("button", { type: "button", class: "link-button follow", "data-testid": "follow",
    "aria-pressed": String(following) }, following ? "Stop following" : "Follow");
  const id = selectedId;
  follow.onclick = () => setFollow(following ? null : id);
  const dl = el("dl");
  for (const [k, v] of items) dl.append(el("dt", {}, k), el("dd", k === "NLOS" && v !== "—" ? { class: "nlos" } : {}, v));
  const hadFocus = box.contains(document.activeElement);
  box.replaceChildren(title, dl, follow);
  if (hadFocus) follow.focus();
  box.hidden = false;
}

/** Keep the map centred on a tag (null: stop). Panning by hand stops it too. */
function setFollow(tagId) {
  locus.following = tagId;
  const note = $("follow-note");
  note.hidden = !tagId;
  note.textContent = tagId ? `Following ${tagId}` : "";
  if (tagId && view.zoom < 2) view.zoomAt(view.midX, view.midY, 2 / view.zoom);
  detailKey = "";
  panelUrgent = dirty = true;
}

let legendKey = "";
function refreshLegend(methodCounts) {
  const anchors = (deployment?.anchors ?? []).filter((a) => a.floor === locus.floorId);
  const roles = new Set(anchors.map((a) => (a.role === "secondary" ? "secondary" : "primary")));
  const methods = [...methodCounts.keys()].sort((a, b) => {
    const ia = knownMethods.indexOf(a), ib = knownMethods.indexOf(b);
    return (ia < 0 ? 99 : ia) - (ib < 0 ? 99 : ib) || String(a).localeCompare(String(b));
  });
  const key = JSON.stringify([methods.map((m) => [m, methodCounts.get(m)]), [...roles].sort()]);
  if (key === legendKey) return;
  legendKey = key;
  setLegend(methods.map((m) => [m, methodCounts.get(m)]), roles);
}

/** The legend: fix methods (with counts) and anchor roles. Replay shows its own methods. */
function setLegend(methods, roles = new Set()) {
  const items = [];
  if (methods.length) {
    items.push(el("div", { class: "legend-title" }, "Fix method"));
    for (const [m, n] of methods) {
      items.push(
        el(
          "div",
          { class: "legend-item", "data-testid": "legend-item", dataset: { method: m } },
          el("span", { class: "swatch", style: { background: methodColor(m) } }),
          String(m),
          n != null ? el("span", { class: "n" }, String(n)) : null,
        ),
      );
    }
  }
  if (roles.size) {
    if (items.length) items.push(el("div", { class: "legend-sep" }));
    items.push(el("div", { class: "legend-title" }, "Anchors"));
    if (roles.has("primary")) items.push(el("div", { class: "legend-item" }, el("span", { class: "swatch square" }), "primary"));
    if (roles.has("secondary")) items.push(el("div", { class: "legend-item" }, el("span", { class: "swatch square hollow" }), "secondary"));
  }
  $("legend").replaceChildren(...items);
}

// ---------------------------------------------------------------- modes

const context = {
  view,
  get siteId() { return locus.siteId; },
  get floorId() { return locus.floorId; },
  get deployment() { return deployment; },
  get etag() { return deploymentEtag; },
  get tagIds() {
    return [...new Set([...(deployment?.tags ?? []).map((t) => t.id), ...tracks.keys()])].sort();
  },
  redraw() { dirty = true; },
  el,
  selectFloor,
  reloadDeployment,
  setLegend,
  showSignIn,
};
const replay = createReplay(context);
const editor = createEditor(context);
const status = createStatus(context);

function setMode(mode) {
  if (!["live", "replay", "edit", "status"].includes(mode)) mode = "live";
  if (mode === locus.mode && document.body.dataset.mode === mode) return;
  const previous = locus.mode;
  if (previous === "replay") replay.leave();
  if (previous === "edit") editor.leave();
  if (previous === "status") status.leave();
  locus.mode = mode;
  document.body.dataset.mode = mode;
  for (const b of document.querySelectorAll(".modes .mode")) b.setAttribute("aria-pressed", String(b.dataset.mode === mode));
  for (const section of document.querySelectorAll("[data-panel]")) section.hidden = section.dataset.panel !== mode;
  setParam("mode", mode === "live" ? null : mode);
  legendKey = "";
  $("legend").replaceChildren();
  if (mode === "replay") replay.enter();
  if (mode === "edit") editor.enter();
  if (mode === "status") status.enter();
  if (mode === "replay" || mode === "edit") setFollow(null);
  panelUrgent = dirty = true;
}
for (const b of document.querySelectorAll(".modes .mode")) b.onclick = () => setMode(b.dataset.mode);

// ---------------------------------------------------------------- map interaction

const canvas = $("floor-canvas");
const pointers = new Map(); // pointerId -> {x, y}
let drag = null;            // {x, y, moved, pinch, handled}

function localPoint(event) {
  const rect = canvas.getBoundingClientRect();
  return [event.clientX - rect.left, event.clientY - rect.top];
}

canvas.addEventListener("focus", () => { dirty = true; });
canvas.addEventListener("blur", () => { dirty = true; });
canvas.addEventListener("pointerdown", (event) => {
  const [px, py] = localPoint(event);
  pointers.set(event.pointerId, { x: px, y: py });
  canvas.setPointerCapture(event.pointerId);
  if (pointers.size === 2) {
    const [a, b] = [...pointers.values()];
    drag = { pinch: Math.hypot(a.x - b.x, a.y - b.y), moved: true };
    return;
  }
  // The editor takes the pointer when it grabs something (an anchor, a vertex) or draws.
  const handled = locus.mode === "edit" && editor.pointerDown(px, py, event);
  drag = { x: px, y: py, moved: false, handled };
});

canvas.addEventListener("pointermove", (event) => {
  const [px, py] = localPoint(event);
  if (locus.mode === "edit") editor.pointerHover(px, py);
  if (!pointers.has(event.pointerId) || !drag) return;
  pointers.set(event.pointerId, { x: px, y: py });
  if (drag.pinch != null && pointers.size === 2) {
    const [a, b] = [...pointers.values()];
    const d = Math.hypot(a.x - b.x, a.y - b.y);
    if (drag.pinch > 0) view.zoomAt((a.x + b.x) / 2, (a.y + b.y) / 2, d / drag.pinch);
    drag.pinch = d;
    return;
  }
  if (drag.handled) { editor.pointerMove(px, py, event); return; }
  const dx = px - drag.x, dy = py - drag.y;
  if (!drag.moved && Math.hypot(dx, dy) < 4) return;
  drag.moved = true;
  if (locus.following) setFollow(null);
  view.panBy(dx, dy);
  drag.x = px;
  drag.y = py;
});

function endPointer(event) {
  const [px, py] = localPoint(event);
  pointers.delete(event.pointerId);
  const d = drag;
  if (pointers.size === 0) drag = null;
  if (!d || d.pinch != null) return;
  if (d.handled) { editor.pointerUp(px, py, event); return; }
  if (d.moved) return;
  // A click, not a drag.
  if (locus.mode === "edit") { editor.click(px, py, event); return; }
  if (locus.mode === "live" || locus.mode === "status") {
    const visible = [...tracks.values()].filter((t) => t.fix.floor === locus.floorId);
    selectedId = view.pick(visible, px, py);
    if (selectedId !== locus.following) setFollow(null);
    panelUrgent = dirty = true;
  }
}
canvas.addEventListener("pointerup", endPointer);
canvas.addEventListener("pointercancel", (event) => { pointers.delete(event.pointerId); drag = null; });
canvas.addEventListener("dblclick", (event) => {
  if (locus.mode === "edit" && editor.doubleClick(...localPoint(event))) return;
  view.zoomAt(...localPoint(event), 2);
});
canvas.addEventListener("wheel", (event) => {
  event.preventDefault();
  const [px, py] = localPoint(event);
  view.zoomAt(px, py, Math.exp(-event.deltaY * (event.deltaMode === 1 ? 0.05 : 0.0015)));
}, { passive: false });
canvas.addEventListener("keydown", (event) => {
  // Keyboard drawing: the arrows bring the spot to the middle (the crosshair), Space places there.
  if (event.key === " " && locus.mode === "edit" && editor.placesPoints()) {
    event.preventDefault();
    editor.click(view.midX, view.midY);
    return;
  }
  const step = 60;
  const moves = { ArrowLeft: [step, 0], ArrowRight: [-step, 0], ArrowUp: [0, step], ArrowDown: [0, -step] };
  if (event.key === "+" || event.key === "=") view.zoomAt(view.midX, view.midY, 1.4);
  else if (event.key === "-") view.zoomAt(view.midX, view.midY, 1 / 1.4);
  else if (event.key === "0") view.resetView();
  else if (moves[event.key]) { setFollow(null); view.panBy(...moves[event.key]); }
  else return;
  event.preventDefault();
});
$("zoom-in").onclick = () => view.zoomAt(view.midX, view.midY, 1.4);
$("zoom-out").onclick = () => view.zoomAt(view.midX, view.midY, 1 / 1.4);
$("zoom-fit").onclick = () => { setFollow(null); view.resetView(); };

document.addEventListener("keydown", (event) => {
  if (event.key === "Enter" && locus.mode === "edit" && event.target === canvas && editor.keyEnter()) {
    event.preventDefault();
    return;
  }
  if (event.key !== "Escape") return;
  if (locus.mode === "edit" && editor.escape()) return;
  if (selectedId) { selectedId = null; setFollow(null); panelUrgent = dirty = true; }
});

// ---------------------------------------------------------------- render loop

let lastFrameMs = performance.now();
let lastPanelMs = 0;
let rateWindowStartMs = performance.now();
let rateWindowFixes = 0;
let reportedError = false;

function frame(nowMs) {
  requestAnimationFrame(frame); // first, so that one bad frame never stops the loop
  try {
    paint(nowMs);
  } catch (error) {
    if (!reportedError) { reportedError = true; console.error("dashboard frame:", error); }
    throw error;
  }
}

function paint(nowMs) {
  const dtMs = Math.min(250, nowMs - lastFrameMs);
  lastFrameMs = nowMs;
  const nowS = Date.now() / 1000;
  const k = 1 - Math.exp(-dtMs / EASE_TAU_MS);
  let moving = false;
  const visible = [];
  for (const t of tracks.values()) {
    if (t.fix.floor !== locus.floorId) continue;
    const x = Number(t.fix.x_m), y = Number(t.fix.y_m);
    const dx = x - t.dispX, dy = y - t.dispY;
    if (dx * dx + dy * dy > 1e-6) { t.dispX += dx * k; t.dispY += dy * k; moving = true; }
    else { t.dispX = x; t.dispY = y; }
    const stale = nowS - t.refTimeS > STALE_AFTER_S;
    if (t.stale !== stale) { t.stale = stale; dirty = true; }
    visible.push(t);
  }
  const liveLike = locus.mode === "live" || locus.mode === "status";
  if (liveLike && locus.following) {
    const t = tracks.get(locus.following);
    if (t && t.fix.floor === locus.floorId) view.centerOn(t.dispX, t.dispY);
  }
  if (locus.mode === "replay") {
    if (replay.tick(nowMs) || dirty) {
      view.draw(replay.visibleTracks(), { occupancy: new Map() });
      dirty = false;
    }
  } else if (locus.mode === "edit") {
    if (dirty) {
      view.draw([], { overlay: editor.overlay });
      dirty = false;
    }
  } else if (dirty || moving) {
    const t0 = performance.now();
    const counts = new Map([...occupancy].map(([z, s]) => [z, s.size]));
    view.draw(visible, { selectedId, occupancy: counts });
    // Exponential average of paint time, for the curious (and the perf check).
    locus.stats.drawMs = 0.9 * locus.stats.drawMs + 0.1 * (performance.now() - t0);
    dirty = false;
  }
  if (panelUrgent || nowMs - lastPanelMs >= PANEL_REFRESH_MS) {
    // Ages tick even without new fixes, so the panel refreshes on a clock, not on data.
    const t0 = performance.now();
    panelUrgent = false;
    lastPanelMs = nowMs;
    refreshPanel(nowS);
    if (eventsDirty) { refreshEventLog(); eventsDirty = false; }
    locus.stats.panelMs = 0.8 * locus.stats.panelMs + 0.2 * (performance.now() - t0);
  }
  if (nowMs - rateWindowStartMs >= 1000) {
    const rate = ((locus.fixesReceived - rateWindowFixes) * 1000) / (nowMs - rateWindowStartMs);
    $("fix-rate").textContent = rate >= 10 ? String(Math.round(rate)) : rate.toFixed(1);
    rateWindowFixes = locus.fixesReceived;
    rateWindowStartMs = nowMs;
    status.tick();
  }
}

setMode(new URL(location.href).searchParams.get("mode") ?? "live");
requestAnimationFrame(frame);
loadSites();
