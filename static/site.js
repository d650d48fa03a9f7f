// Commissioning and status of one site (issue 13 items 4-6): the anchors' health and the
// rates (GET .../status), survey sessions with their live counts and the coverage plots
// (.../surveys, .../efficacy), model versions with restore (.../models/versions), and the
// survey's accuracy (.../efficacy). Read keys see everything; admin keys also act.

import { ApiError, apiFetch, enc, getJSON, imageObjectUrl, setKey } from "/static/api.js";

const REFRESH_MS = 3000;
const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
let siteId = params.get("site");
let canEdit = false;
let doc = null;
let timer = null;
const plotUrls = {};

function cell(text, className) {
  const td = document.createElement("td");
  td.textContent = text ?? "–";
  if (className) td.className = className;
  return td;
}

function fmtTime(iso) {
  if (!iso) return "never";
  const seconds = (Date.now() - Date.parse(iso)) / 1000;
  if (seconds < 90) return `${Math.max(0, Math.round(seconds))} s ago`;
  if (seconds < 5400) return `${Math.round(seconds / 60)} min ago`;
  return new Date(iso).toLocaleString();
}

function showError(id, error) {
  const el = $(id);
  if (!error) { el.textContent = ""; return; }
  const fields = (error.errors || []).map((e) => `${e.field}: ${e.message}`).join("; ");
  el.textContent = error instanceof ApiError ? `${error.detail || error.message}${fields ? ` (${fields})` : ""}` : String(error);
}

// ------------------------------------------------------------------ sign-in and site

async function signIn() {
  try {
    const me = await getJSON("/api/v1/keys/me");
    canEdit = me.scope === "admin";
    $("who").textContent = me.auth === "off" ? "open server (no keys)" : `${me.name} · ${me.scope}`;
    if (me.site_id) siteId = me.site_id;
    return true;
  } catch (error) {
    if (error instanceof ApiError && (error.status === 401 || error.status === 403)) {
      $("sign-in").hidden = false;
      $("main").hidden = true;
      return false;
    }
    throw error;
  }
}

$("sign-in").addEventListener("submit", async (event) => {
  event.preventDefault();
  setKey($("key-input").value.trim());
  if (await signIn()) { $("sign-in").hidden = true; start(); }
  else $("sign-in-error").textContent = "That key was refused.";
});

async function chooseSite() {
  const sites = await getJSON("/api/v1/sites");
  const list = Array.isArray(sites) ? sites : sites.sites || [];
  const select = $("site-select");
  select.replaceChildren(...list.map((s) => new Option(s.name ? `${s.name} (${s.id})` : s.id, s.id)));
  if (!siteId && list.length) {
    const latest = [...list].sort((a, b) => (b.last_fix_at || 0) - (a.last_fix_at || 0))[0];
    siteId = latest.id;
  }
  select.value = siteId || "";
  select.onchange = () => { location.search = `?site=${enc(select.value)}`; };
}

// ------------------------------------------------------------------ status

async function refreshStatus() {
  const status = await getJSON(`/api/v1/sites/${enc(siteId)}/status`);
  $("status-at").textContent = `at ${new Date(status.at).toLocaleTimeString()}`;
  const figures = [
    ["UWB reports/s", status.ingestion.uwb_reports_per_s],
    ["WiFi scans/s", status.ingestion.wifi_scans_per_s],
    ["fixes/s", status.fixes.per_s],
    ["by method", Object.entries(status.fixes.by_method).map(([m, n]) => `${m} ${n}`).join(", ") || "none"],
    ["websocket clients", status.websocket_clients],
    ["models", status.models ? `${status.models.status}${status.models.model_version ? ` (v${status.models.model_version})` : ""}` : "–"],
    ["silent anchors", status.anchors_silent.join(", ") || "none"],
  ];
  $("status-figures").replaceChildren(...figures.flatMap(([k, v]) => {
    const dt = document.createElement("dt"); dt.textContent = k;
    const dd = document.createElement("dd"); dd.textContent = v;
    return [dt, dd];
  }));
  $("anchor-rows").replaceChildren(...status.anchors.map((a) => {
    const tr = document.createElement("tr");
    tr.dataset.anchor = a.id;
    tr.append(cell(a.id), cell(a.floor), cell(a.health, `health ${a.health}`), cell(String(a.ranges_in_window)),
      cell(a.median_distance_m == null ? null : `${a.median_distance_m.toFixed(2)} m`),
      cell(a.nlos_share_in_window == null ? null : `${Math.round(a.nlos_share_in_window * 100)} %`),
      cell(fmtTime(a.last_range_at)));
    return tr;
  }));
  const ranging = status.models?.ranging || {};
  const items = Object.entries(ranging).map(([floor, r]) => {
    const li = document.createElement("li");
    const sigma = r?.sigma_m ?? r?.range_sigma_m;
    li.textContent = `${floor}: ${sigma == null ? "not fitted yet" : `${(sigma * 100).toFixed(1)} cm`}`;
    return li;
  });
  $("ranging").replaceChildren(...(items.length ? items : [Object.assign(document.createElement("li"),
    { textContent: "no fitted ranging sigma reported" })]));
}

// ------------------------------------------------------------------ surveys

function where(s) {
  if (s.zone_id) return s.zone_id;
  if (s.rp_id) return s.rp_id;
  return s.x_m == null ? "–" : `(${s.x_m}, ${s.y_m})`;
}

async function act(session, action) {
  try {
    await apiFetch(`/api/v1/sites/${enc(siteId)}/surveys/${session.id}/${action}`, { method: "POST" });
    showError("survey-error", null);
  } catch (error) { showError("survey-error", error); }
  await refreshSurveys();
}

async function refreshSurveys() {
  const sessions = await getJSON(`/api/v1/sites/${enc(siteId)}/surveys`);
  $("survey-rows").replaceChildren(...sessions.map((s) => {
    const tr = document.createElement("tr");
    tr.dataset.session = s.id;
    const target = s.target_count ? `${s.count}/${s.target_count}` : String(s.count);
    const actions = document.createElement("td");
    if (canEdit && s.state !== "stopped") {
      for (const action of [s.state === "active" ? "pause" : "resume", "stop"]) {
        const b = document.createElement("button");
        b.type = "button"; b.textContent = action; b.dataset.action = action;
        b.setAttribute("aria-label", `${action} session ${s.id}`);
        b.addEventListener("click", () => act(s, action));
        actions.append(b);
      }
    }
    tr.append(cell(String(s.id)), cell(s.kind), cell(where(s)), cell(s.tag_id),
      cell(s.state + (s.stop_reason && s.stop_reason !== s.state ? ` (${s.stop_reason})` : ""), `state ${s.state}`), cell(target),
      cell(s.density_per_m2 == null ? null : String(s.density_per_m2)), actions);
    return tr;
  }));
}

function syncKind() {
  const zone = $("survey-kind").value === "zone";
  for (const el of document.querySelectorAll(".for-zone")) el.hidden = !zone;
  for (const el of document.querySelectorAll(".for-point")) el.hidden = zone;
}

$("survey-kind").addEventListener("change", syncKind);
$("survey-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const kind = $("survey-kind").value;
  const body = { kind, tag_id: $("survey-tag").value.trim() };
  if (kind === "zone") {
    body.zone_id = $("survey-zone").value;
    const aux = $("survey-aux").value.split(",").map((a) => a.trim()).filter(Boolean);
    if (aux.length) body.auxiliary_anchors = aux;
  } else {
    body.rp_id = $("survey-rp").value;
  }
  if ($("survey-count").value) body.count = Number($("survey-count").value);
  if ($("survey-duration").value) body.duration_s = Number($("survey-duration").value);
  try {
    await apiFetch(`/api/v1/sites/${enc(siteId)}/surveys`, { method: "POST", json: body });
    showError("survey-error", null);
  } catch (error) { showError("survey-error", error); }
  await refreshSurveys();
});

// ------------------------------------------------------------------ models

async function refreshVersions() {
  const rows = await getJSON(`/api/v1/sites/${enc(siteId)}/models/versions`);
  $("version-rows").replaceChildren(...rows.map((v) => {
    const tr = document.createElement("tr");
    tr.dataset.version = v.number;
    if (v.live) tr.classList.add("live");
    const wifi = v.figures?.wifi?.selection;
    const faul = Object.entries(v.figures || {}).find(([k]) => k.startsWith("faul@"))?.[1];
    const headline = [
      wifi?.mde_m != null ? `WiFi cross-validated ${wifi.mde_m.toFixed(2)} m` : null,
      faul?.distance_fingerprints != null ? `FAUL ${faul.distance_fingerprints} fingerprints` : null,
    ].filter(Boolean).join("; ");
    const lines = v.survey_lines || {};
    const actions = document.createElement("td");
    if (v.live) actions.textContent = "live";
    else if (canEdit && v.restorable) {
      const b = document.createElement("button");
      b.type = "button"; b.textContent = "Restore"; b.dataset.action = "restore";
      b.setAttribute("aria-label", `restore version ${v.number}`);
      b.addEventListener("click", async () => {
        try {
          await apiFetch(`/api/v1/sites/${enc(siteId)}/models/versions/${v.number}/restore`, { method: "POST" });
          showError("model-error", null);
        } catch (error) { showError("model-error", error); }
        await refreshVersions();
      });
      actions.append(b);
    }
    tr.append(cell(`v${v.number}`), cell(new Date(v.fitted_at).toLocaleString()),
      cell(`${lines.wifi ?? 0} WiFi, ${lines.uwb ?? 0} UWB${lines.uwb_online ? ` (${lines.uwb_online} online)` : ""}`),
      cell(headline || "–"), actions);
    return tr;
  }));
}

// ------------------------------------------------------------------ efficacy

async function refreshEfficacy() {
  const figures = await getJSON(`/api/v1/sites/${enc(siteId)}/efficacy`);
  $("efficacy-warnings").replaceChildren(...figures.warnings.map((w) => {
    const li = document.createElement("li"); li.textContent = w; return li;
  }));
  const h = figures.wifi_holdout;
  const rows = [
    ["survey lines", `${figures.survey_lines.wifi} WiFi, ${figures.survey_lines.uwb} UWB`],
    ["WiFi hold-out: positions kept out", h ? `${h.positions_held_out} of ${h.positions}` : "fewer than 10 positions"],
    ["WiFi hold-out: mean / median / p90", h ? `${h.mean_error_m} / ${h.median_error_m} / ${h.p90_error_m} m` : "–"],
    ["WiFi hold-out: floors right", h && h.floor_hit_rate != null ? `${Math.round(h.floor_hit_rate * 1000) / 10} %` : "–"],
    ["accuracy per reference point (mean)", figures.rp_accuracy.mean ?? "–"],
    ...figures.zone_identification.map((c) => [`zone identification at ${c.density_per_m2}/m²`, c.accuracy]),
  ];
  const pct = (v) => (v == null ? null : `${Math.round(v * 1000) / 10} %`);
  const metres = (v) => (v == null ? null : `${v} m`);
  $("method-rows").replaceChildren(...(figures.methods || []).map((m) => {
    const tr = document.createElement("tr");
    tr.dataset.method = m.method;
    tr.append(cell(m.method), cell(m.tested_on === "wifi" ? "WiFi scans" : "labelled UWB"), cell(`${m.n_fixed}/${m.n}`),
      cell(metres(m.mean_error_m)), cell(metres(m.median_error_m)), cell(metres(m.p90_error_m)),
      cell(pct(m.floor_hit_rate)), cell(pct(m.accuracy_coverage)));
    return tr;
  }));
  $("accuracy-rows").replaceChildren(...rows.map(([k, v]) => {
    const tr = document.createElement("tr"); tr.append(cell(k), cell(String(v))); return tr;
  }));
  await Promise.all(["zone_density", "zone_identification", "holdout_cdf", "rp_accuracy"].map(async (name) => {
    const url = await imageObjectUrl(`/api/v1/sites/${enc(siteId)}/efficacy/${name}.png`);
    if (plotUrls[name]) URL.revokeObjectURL(plotUrls[name]);
    plotUrls[name] = url;
    $(`plot-${name}`).src = url;
  }));
}

// ------------------------------------------------------------------ tabs and refresh

const TABS = ["status", "survey", "models", "accuracy"];
let current = "status";

function select(name) {
  current = name;
  for (const tab of TABS) {
    $(`tab-${tab}`).setAttribute("aria-selected", String(tab === name));
    $(`tab-${tab}`).tabIndex = tab === name ? 0 : -1;
    $(`panel-${tab}`).hidden = tab !== name;
  }
  refresh(true);
}

for (const [i, tab] of TABS.entries()) {
  $(`tab-${tab}`).addEventListener("click", () => select(tab));
  $(`tab-${tab}`).addEventListener("keydown", (event) => {
    const step = { ArrowRight: 1, ArrowLeft: -1 }[event.key];
    if (!step) return;
    const next = TABS[(i + step + TABS.length) % TABS.length];
    select(next);
    $(`tab-${next}`).focus();
  });
}

async function refresh(switched = false) {
  try {
    if (current === "status") await refreshStatus();
    if (current === "survey") { await refreshSurveys(); if (switched) await refreshEfficacy(); }
    if (current === "models") await refreshVersions();
    if (current === "accuracy" && switched) await refreshEfficacy();
  } catch (error) {
    console.warn("refresh failed", error);
  }
}

async function start() {
  await chooseSite();
  if (!siteId) { $("site-title").textContent = "No sites yet"; return; }
  doc = await getJSON(`/api/v1/sites/${enc(siteId)}/deployment`);
  $("site-title").textContent = doc.site.name || siteId;
  document.title = `Locus — ${doc.site.name || siteId}`;
  $("survey-zone").replaceChildren(...doc.zones.map((z) => new Option(z.name ? `${z.id} · ${z.name}` : z.id, z.id)));
  $("survey-rp").replaceChildren(...(doc.reference_points || []).map((p) => new Option(p.id, p.id)));
  $("survey-form").hidden = !canEdit;
  syncKind();
  $("main").hidden = false;
  select(current);
  clearInterval(timer);
  timer = setInterval(() => refresh(false), REFRESH_MS);
}

if (await signIn()) start();
