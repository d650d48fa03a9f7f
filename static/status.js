// System status: is the server ready, how much comes in and goes out (from /metrics, as
// rates between two polls), the site's method and models, and each anchor's health as the
// fixes this page receives show it (when an anchor was last used, how often judged NLOS).

import { apiFetch, enc, getJSON } from "/static/api.js";
import { methodColor } from "/static/render.js";

const POLL_MS = 5000;
const ANCHOR_SILENT_S = 30; // an anchor no fix has used for this long is flagged

const $ = (id) => document.getElementById(id);

/** Prometheus text format to [{name, labels, value}] (samples only; comments skipped). */
export function parseMetrics(text) {
  const out = [];
  for (const line of text.split("\n")) {
    if (!line || line.startsWith("#")) continue;
    const m = /^([a-zA-Z_:][\w:]*)(\{(.*)\})?\s+(\S+)/.exec(line);
    if (!m) continue;
    const labels = {};
    for (const [, k, v] of (m[3] ?? "").matchAll(/(\w+)="((?:[^"\\]|\\.)*)"/g)) labels[k] = v;
    out.push({ name: m[1], labels, value: Number(m[4]) });
  }
  return out;
}

function sum(samples, name, by) {
  const totals = new Map();
  for (const s of samples) {
    if (s.name !== name) continue;
    const key = by ? s.labels[by] ?? "" : "";
    totals.set(key, (totals.get(key) ?? 0) + s.value);
  }
  return totals;
}

export function createStatus(ctx) {
  const { el } = ctx;
  let timer = null;
  let previous = null; // {atS, reports: Map, fixes: Map}
  let active = false;
  const anchors = new Map(); // id -> {lastS, seen, nlos}: fixes that used it or judged it NLOS
  const state = { ready: null, clients: null, reportRates: {}, fixRates: {}, model: null, settings: null };
  window.locus.status = state;
  state.refresh = () => poll(); // the testing hook: poll now rather than in up to 5 s

  function row(label, value, testid) {
    return el("div", { class: "stat", "data-testid": testid }, el("dt", {}, label), el("dd", {}, value));
  }

  function rate(now, before, dtS) {
    const out = {};
    for (const [k, v] of now) out[k] = before && dtS > 0 ? Math.max(0, (v - (before.get(k) ?? 0)) / dtS) : null;
    return out;
  }

  const fmtRate = (r) => (r == null ? "…" : r >= 10 ? `${Math.round(r)}/s` : `${r.toFixed(1)}/s`);

  async function poll() {
    clearTimeout(timer);
    const siteId = ctx.siteId;
    const results = await Promise.allSettled([
      fetch("/api/v1/ready", { cache: "no-store" }).then(async (r) => ({ code: r.status, body: await r.json() })),
      apiFetch("/metrics", { headers: { Accept: "text/plain" } }).then((r) => r.text()),
      siteId ? getJSON(`/api/v1/sites/${enc(siteId)}/models`) : Promise.resolve(null),
      siteId ? getJSON(`/api/v1/sites/${enc(siteId)}/settings`) : Promise.resolve(null),
    ]);
    if (!active) return;
    const [ready, metrics, model, settings] = results.map((r) => (r.status === "fulfilled" ? r.value : { error: r.reason }));
    state.ready = ready?.body?.status ?? (ready?.error ? "unreachable" : null);
    state.readyReasons = ready?.body?.reasons ?? [];
    if (typeof metrics === "string") {
      const samples = parseMetrics(metrics);
      const atS = performance.now() / 1000;
      const reports = sum(samples, "locus_reports_received_total", "kind");
      const fixes = sum(samples, "locus_fixes_total", "method");
      const dtS = previous ? atS - previous.atS : 0;
      state.reportRates = rate(reports, previous?.reports, dtS);
      state.fixRates = rate(fixes, previous?.fixes, dtS);
      state.reportTotals = Object.fromEntries(reports);
      state.fixTotals = Object.fromEntries(fixes);
      state.clients = sum(samples, "locus_stream_clients").get("") ?? null;
      state.lagS = sum(samples, "locus_locator_lag_seconds").get("") ?? null;
      state.metricsError = null;
      previous = { atS, reports, fixes };
    } else {
      state.metricsError = metrics?.error?.message ?? "no metrics";
    }
    state.model = model?.error ? { status: "unknown", reason: model.error.message } : model;
    state.settings = settings?.error ? null : settings;
    render();
    timer = setTimeout(poll, POLL_MS);
  }

  function render() {
    const server = $("status-server");
    const readyText = state.ready === "ready" ? "Ready" : state.ready ? `${state.ready}: ${state.readyReasons.join("; ")}` : "…";
    server.replaceChildren(
      row("Server", el("span", { class: state.ready === "ready" ? "good" : "bad" }, readyText), "status-ready"),
      row("Websocket clients", state.clients == null ? "…" : String(state.clients), "status-clients"),
      row("Locator lag", state.lagS == null ? "…" : `${state.lagS.toFixed(2)} s`, "status-lag"),
    );
    const traffic = $("status-traffic");
    if (state.metricsError) {
      traffic.replaceChildren(el("p", { class: "muted small" }, `Metrics unavailable: ${state.metricsError}`));
    } else {
      const kinds = Object.keys(state.reportTotals ?? {}).sort();
      const methods = Object.keys(state.fixTotals ?? {}).sort();
      traffic.replaceChildren(
        ...kinds.map((k) => row(`Reports in · ${k}`, `${fmtRate(state.reportRates[k])} (${state.reportTotals[k]} in all)`, "status-reports")),
        ...methods.map((m) => row(el("span", {}, el("span", { class: "swatch", style: { background: methodColor(m) } }), ` Fixes · ${m}`),
          `${fmtRate(state.fixRates[m])} (${state.fixTotals[m]} in all)`, "status-fixes")),
        ...(kinds.length || methods.length ? [] : [el("p", { class: "muted small" }, "Nothing received since the server started.")]),
      );
    }
    const site = $("status-site");
    const m = state.model;
    site.replaceChildren(
      row("Method", state.settings ? `${state.settings.effective_method}${state.settings.method ? "" : " (server default)"}` : "…", "status-method"),
      row("NLOS classifier", state.settings?.effective_nlos_classifier ?? "…", "status-classifier"),
      row("Models", m ? modelText(m) : "…", "status-models"),
    );
    renderAnchors();
  }

  function modelText(m) {
    const fitted = m.fitted_at ? new Date(typeof m.fitted_at === "number" ? m.fitted_at * 1000 : m.fitted_at) : null;
    const parts = [m.status === "none" ? "none (no survey yet)" : m.status];
    if (m.methods?.length) parts.push(m.methods.join(", "));
    if (fitted && !Number.isNaN(fitted.getTime())) parts.push(`fitted ${fitted.toLocaleString()}`);
    if (m.reason) parts.push(m.reason);
    return parts.join(" · ");
  }

  function renderAnchors() {
    const nowS = Date.now() / 1000;
    const list = (ctx.deployment?.anchors ?? []).slice().sort((a, b) => a.index - b.index);
    $("status-anchors").replaceChildren(...list.map((a) => {
      const s = anchors.get(a.id);
      const ageS = s ? nowS - s.lastS : null;
      const health = !s ? "unseen" : ageS > ANCHOR_SILENT_S ? "silent" : s.nlos / s.seen > 0.5 ? "mostly NLOS" : "ok";
      return el("tr", { "data-testid": "status-anchor", dataset: { anchorId: a.id, health } },
        el("td", {}, a.id, a.role === "secondary" ? el("span", { class: "muted small" }, " (secondary)") : ""),
        el("td", { class: "num" }, ageS == null ? "—" : `${ageS < 10 ? ageS.toFixed(1) : Math.round(ageS)} s ago`),
        el("td", { class: "num" }, s ? String(s.seen) : "0"),
        el("td", { class: "num" }, s && s.seen ? `${Math.round((100 * s.nlos) / s.seen)} %` : "—"),
        el("td", {}, el("span", { class: `health ${health.replace(" ", "-")}` }, health)));
    }));
  }

  return {
    /** Every fix this page receives: which anchors it used, which it judged NLOS. */
    noteFix(fix) {
      // The fix's own time when it looks like wall-clock time (a fix fetched on load may be old).
      const nowS = Date.now() / 1000;
      const ts = Number(fix.timestamp);
      const atS = Number.isFinite(ts) && ts <= nowS + 5 && nowS - ts < 86400 * 30 ? Math.min(ts, nowS) : nowS;
      const nlos = new Set(fix.nlos_anchors ?? []);
      for (const id of new Set([...(fix.anchors_used ?? []), ...nlos])) {
        const s = anchors.get(id) ?? { lastS: 0, seen: 0, nlos: 0 };
        s.lastS = Math.max(s.lastS, atS);
        s.seen++;
        if (nlos.has(id)) s.nlos++;
        anchors.set(id, s);
      }
    },
    siteChanged() { anchors.clear(); previous = null; if (active) poll(); },
    enter() { active = true; poll(); },
    leave() { active = false; clearTimeout(timer); },
    tick() { if (active) renderAnchors(); },
  };
}
