// Deployment editor: place and drag anchors, draw and reshape zones (with their LOS-sets),
// draw walls, upload a floorplan and set its scale from two points a known distance apart.
// Every change goes through the REST item routes with If-Match, so an edit based on an old
// version is refused (412) and explained instead of overwriting someone else's.

import { apiFetch, enc } from "/static/api.js";
import { LabelPlacer, polygonCentroid, segmentDistance } from "/static/render.js";

const $ = (id) => document.getElementById(id);
const HIT_ANCHOR_PX = 11;
const HIT_VERTEX_PX = 9;
const HIT_WALL_PX = 7;
const ID_PATTERN = /^[A-Za-z0-9][A-Za-z0-9._:-]{0,63}$/;

// With the keyboard: arrows pan the map under its middle, Space places a point there.
const HINTS = {
  select: "Click an anchor, zone or wall to edit it; drag anchors and zone corners to move them.",
  anchor: "Click where the new anchor is mounted (or, on the focused map, Space at the crosshair).",
  zone: "Click the zone's corners; click the first corner, double-click or press Enter to close it. Esc cancels.",
  wall: "Click where the wall starts, then where it ends. Esc cancels.",
  scale: "Click two points on the plan a known distance apart, then type that distance.",
};

function pointInPolygon([x, y], pts) {
  let inside = false;
  for (let i = 0, j = pts.length - 1; i < pts.length; j = i++) {
    const [xi, yi] = pts[i], [xj, yj] = pts[j];
    if ((yi > y) !== (yj > y) && x < ((xj - xi) * (y - yi)) / (yj - yi) + xi) inside = !inside;
  }
  return inside;
}

const round2 = (v) => Math.round(v * 100) / 100;
const round3 = (v) => Math.round(v * 1000) / 1000;

function nextId(prefix, taken) {
  for (let n = 1; ; n++) if (!taken.has(`${prefix}${n}`)) return `${prefix}${n}`;
}

export function createEditor(ctx) {
  const { view, el } = ctx;
  let active = false;
  let readOnly = true;
  let tool = "select";
  let selection = null;   // {kind: "anchor"|"zone"|"wall", id | index, draft?: true}
  let draftAnchor = null; // a new anchor before it is saved
  let draftZone = null;   // {points: [[x, y], ...], closed}
  let draftWall = null;   // {from: [x, y]}
  let scalePoints = [];
  let hover = null;       // site point under the pointer
  let dragging = null;    // {kind, id, vertex?, moved}
  let busy = false;
  let proposal = null;    // the server's calibration proposal, shown over the plan
  // The testing hook.
  window.locus.editor = {
    get tool() { return tool; },
    get selection() { return selection && { ...selection }; },
    get busy() { return busy; },
    get readOnly() { return readOnly; },
    get proposal() { return proposal; },
    saves: 0,
  };

  const floor = () => ctx.deployment?.floors?.find((f) => f.id === ctx.floorId) ?? null;
  const anchorsHere = () => (ctx.deployment?.anchors ?? []).filter((a) => a.floor === ctx.floorId);
  const zonesHere = () => (ctx.deployment?.zones ?? []).filter((z) => z.floor === ctx.floorId);

  function hint(text) {
    const node = $("editor-hint");
    node.textContent = text ?? "";
    node.hidden = !active || !text;
  }

  function setTool(name) {
    tool = name;
    for (const b of document.querySelectorAll(".tools .tool")) b.setAttribute("aria-pressed", String(b.dataset.tool === name));
    draftZone = null;
    draftWall = null;
    scalePoints = [];
    $("scale-box").hidden = true;
    if (name !== "select") clearSelection();
    let text = HINTS[name];
    if (name === "scale" && !floor()?.floorplan?.image) text = "Upload a floorplan image first: the scale is set on the plan.";
    hint(text);
    ctx.redraw();
  }
  for (const b of document.querySelectorAll(".tools .tool")) b.onclick = () => setTool(b.dataset.tool);

  // ------------------------------------------------------------ messages

  function message(kind, content, actions = []) {
    const box = $("editor-message");
    if (!content) { box.hidden = true; box.replaceChildren(); return; }
    box.dataset.kind = kind;
    box.replaceChildren(...(Array.isArray(content) ? content : [content]), ...actions);
    box.hidden = false;
  }

  /** A refused save, explained where it applies: each field's message beside its input. */
  function showError(error) {
    const form = $("item-form");
    for (const node of form.querySelectorAll(".field-error")) node.remove();
    for (const node of form.querySelectorAll("[aria-invalid]")) node.removeAttribute("aria-invalid");
    if (error.status === 412) {
      const reload = el("button", { type: "button", class: "primary", "data-testid": "conflict-reload" }, "Load the latest version");
      reload.onclick = async () => { message(); await ctx.reloadDeployment(); rebuildForm(); };
      message("conflict", [
        el("strong", {}, "Someone else changed this site while you were editing."),
        el("p", {}, "Your change was not saved, so theirs is not lost. Load the latest version to see what changed, then make your change again."),
        el("p", { class: "muted small" }, error.detail),
      ], [reload]);
      return;
    }
    if (error.status === 401) { ctx.showSignIn({ refused: true }); return; }
    if (error.status === 403) {
      message("error", [el("strong", {}, "Your key may not edit this site."), el("p", {}, error.detail)]);
      return;
    }
    const general = [];
    for (const e of error.errors.length ? error.errors : [{ field: null, message: error.detail || error.message }]) {
      const name = String(e.field ?? "").split(".").pop().replace(/\[\d+\]$/, "");
      const input = name ? form.querySelector(`[name="${CSS.escape(name)}"]`) : null;
      if (input) {
        input.setAttribute("aria-invalid", "true");
        const id = `err-${name}`;
        const note = el("p", { class: "field-error", id, "data-testid": "field-error", dataset: { field: name } }, e.message);
        input.setAttribute("aria-describedby", id);
        (input.closest(".field") ?? input).after(note);
      } else {
        general.push(el("li", {}, e.field ? `${e.field}: ${e.message}` : e.message));
      }
    }
    message("error", [el("strong", {}, "Not saved: the server refused this change."),
      general.length ? el("ul", {}, ...general) : el("p", {}, "See the marked fields.")]);
  }

  // ------------------------------------------------------------ saving

  /** Send one edit with If-Match; on success reload the deployment (new version). */
  async function save(method, path, json, { okText = "Saved." } = {}) {
    if (readOnly) { message("error", "Your key may not edit this site."); return false; }
    busy = true;
    try {
      await apiFetch(`/api/v1/sites/${enc(ctx.siteId)}/${path}`, { method, json, ifMatch: ctx.etag });
    } catch (error) {
      busy = false;
      showError(error);
      return false;
    }
    window.locus.editor.saves++;
    await ctx.reloadDeployment();
    busy = false;
    message("ok", okText);
    return true;
  }

  async function saveFloor(update, okText) {
    const f = floor();
    if (!f) return false;
    return save("PUT", `floors/${enc(f.id)}`, { ...f, ...update }, { okText });
  }

  // ------------------------------------------------------------ forms

  function field(label, name, input, help) {
    input.name = name;
    input.id = `edit-${name}`;
    const wrap = el("div", { class: "field" }, el("label", { for: input.id }, label), input);
    if (help) wrap.append(el("p", { class: "muted small" }, help));
    return wrap;
  }
  const numberInput = (value, step = "0.01", extra = {}) =>
    el("input", { type: "number", step, value: value ?? "", inputmode: "decimal", required: true, ...extra });

  function buttons(onDelete, saveLabel = "Save") {
    const row = el("div", { class: "form-buttons" });
    const saveButton = el("button", { type: "submit", class: "primary", "data-testid": "item-save" }, saveLabel);
    row.append(saveButton);
    if (onDelete) {
      const del = el("button", { type: "button", class: "danger", "data-testid": "item-delete" }, "Delete");
      del.onclick = onDelete;
      row.append(del);
    }
    const cancel = el("button", { type: "button", "data-testid": "item-cancel" }, "Close");
    cancel.onclick = () => { clearSelection(); };
    row.append(cancel);
    return row;
  }

  function readNumber(form, name, { integer = false } = {}) {
    const input = form.elements[name];
    const value = Number(input.value);
    if (input.value.trim() === "" || !Number.isFinite(value) || (integer && !Number.isInteger(value))) {
      throw { field: name, message: integer ? "a whole number is needed" : "a number is needed" };
    }
    return value;
  }

  function readId(form, name = "id") {
    const value = form.elements[name].value.trim();
    if (!ID_PATTERN.test(value)) throw { field: name, message: "letters, digits and . _ : - only, starting with a letter or digit" };
    return value;
  }

  /** Client-side checks, shown like the server's. */
  function guard(fn) {
    return async (event) => {
      event.preventDefault();
      try {
        await fn(event.currentTarget);
      } catch (problem) {
        if (problem && problem.field) showError({ status: 422, errors: [problem], detail: problem.message });
        else throw problem;
      }
    };
  }

  function anchorForm(anchor, isNew) {
    const form = el("form", { class: "item", "data-testid": "anchor-form", "aria-label": isNew ? "New anchor" : `Anchor ${anchor.id}` });
    const role = el("select", {}, el("option", { value: "primary" }, "primary (permanent)"),
      el("option", { value: "secondary" }, "secondary (survey placeholder)"));
    role.value = anchor.role ?? "primary";
    form.append(
      el("h3", {}, isNew ? "New anchor" : `Anchor ${anchor.id}`),
      field("Id", "id", el("input", { type: "text", value: anchor.id, required: true, readonly: !isNew, autocomplete: "off" })),
      field("Index", "index", numberInput(anchor.index, "1", { min: "0" }), "Its slot in a FAUL distance vector."),
      el("div", { class: "row3" },
        field("x, m", "x_m", numberInput(anchor.x_m)),
        field("y, m", "y_m", numberInput(anchor.y_m)),
        field("z, m", "z_m", numberInput(anchor.z_m ?? 2))),
      field("Role", "role", role),
      buttons(isNew ? null : async () => {
        if (await save("DELETE", `anchors/${enc(anchor.id)}`, undefined, { okText: `Anchor ${anchor.id} deleted.` })) clearSelection();
      }, isNew ? "Add anchor" : "Save"),
    );
    form.onsubmit = guard(async (f) => {
      const body = {
        id: isNew ? readId(f) : anchor.id, index: readNumber(f, "index", { integer: true }), floor: anchor.floor,
        x_m: readNumber(f, "x_m"), y_m: readNumber(f, "y_m"), z_m: readNumber(f, "z_m"), role: f.elements.role.value,
      };
      const ok = isNew
        ? await save("POST", "anchors", body, { okText: `Anchor ${body.id} added.` })
        : await save("PUT", `anchors/${enc(anchor.id)}`, body, { okText: `Anchor ${body.id} saved.` });
      if (ok) { draftAnchor = null; hint(HINTS[tool]); select({ kind: "anchor", id: body.id }); }
    });
    return form;
  }

  function zoneForm(zone, isNew) {
    const form = el("form", { class: "item", "data-testid": "zone-form", "aria-label": isNew ? "New zone" : `Zone ${zone.id}` });
    const los = new Set(zone.los_set ?? []);
    const anchors = ctx.deployment?.anchors ?? [];
    const checks = el("fieldset", { class: "checks-field" }, el("legend", {}, "LOS-set ",
      el("span", { class: "muted small" }, "(anchors in line of sight from anywhere in the zone)")),
    el("div", { class: "checks", id: "edit-los_set" }, ...anchors.map((a) => el("label", { class: "check" },
      el("input", { type: "checkbox", name: "los_set", value: a.id, checked: los.has(a.id) }), el("span", {}, a.id)))));
    form.append(
      el("h3", {}, isNew ? "New zone" : `Zone ${zone.id}`),
      field("Id", "id", el("input", { type: "text", value: zone.id, required: true, readonly: !isNew, autocomplete: "off" })),
      field("Name", "name", el("input", { type: "text", value: zone.name ?? "", autocomplete: "off", maxlength: "200" })),
      checks,
      el("p", { class: "muted small" }, `${zone.polygon.length} corners. ${isNew ? "" : "Drag a corner on the map to move it."}`),
      buttons(isNew ? null : async () => {
        if (await save("DELETE", `zones/${enc(zone.id)}`, undefined, { okText: `Zone ${zone.id} deleted.` })) clearSelection();
      }, isNew ? "Add zone" : "Save"),
    );
    form.onsubmit = guard(async (f) => {
      const ticked = [...f.querySelectorAll('input[name="los_set"]:checked')].map((i) => i.value);
      const body = { id: isNew ? readId(f) : zone.id, floor: zone.floor, name: f.elements.name.value.trim() || null,
        polygon: zone.polygon.map(([x, y]) => [round3(x), round3(y)]), los_set: ticked.length ? ticked : null };
      if (body.name === null) delete body.name;
      if (body.los_set === null) delete body.los_set;
      const ok = isNew
        ? await save("POST", "zones", body, { okText: `Zone ${body.id} added.` })
        : await save("PUT", `zones/${enc(zone.id)}`, body, { okText: `Zone ${body.id} saved.` });
      if (ok) { draftZone = null; hint(HINTS[tool]); select({ kind: "zone", id: body.id }); }
    });
    return form;
  }

  function wallForm(index) {
    const wall = floor().walls[index];
    const form = el("form", { class: "item", "data-testid": "wall-form", "aria-label": `Wall ${index + 1}` });
    const fmt = (p) => `(${round2(p[0])}, ${round2(p[1])})`;
    form.append(
      el("h3", {}, `Wall ${index + 1}`),
      el("p", { class: "muted small" }, `From ${fmt(wall.from)} to ${fmt(wall.to)} m`),
      field("Attenuation, dB", "attenuation_db", numberInput(wall.attenuation_db ?? 5, "0.5", { min: "0", max: "100" })),
      buttons(async () => {
        const walls = floor().walls.filter((_, i) => i !== index);
        if (await saveFloor({ walls }, "Wall deleted.")) clearSelection();
      }),
    );
    form.onsubmit = guard(async (f) => {
      const walls = floor().walls.map((w, i) => (i === index ? { ...w, attenuation_db: readNumber(f, "attenuation_db") } : w));
      await saveFloor({ walls }, "Wall saved.");
    });
    return form;
  }

  function rebuildForm() {
    const box = $("item-form");
    let form = null;
    if (selection?.kind === "anchor") {
      const a = selection.draft ? draftAnchor : anchorsHere().find((x) => x.id === selection.id);
      if (a) form = anchorForm(a, Boolean(selection.draft));
    } else if (selection?.kind === "zone") {
      const z = selection.draft ? draftZone?.zone : zonesHere().find((x) => x.id === selection.id);
      if (z) form = zoneForm(z, Boolean(selection.draft));
    } else if (selection?.kind === "wall" && floor()?.walls?.[selection.index]) {
      form = wallForm(selection.index);
    }
    if (selection && !form) selection = null;
    box.replaceChildren(...(form ? [form] : [el("p", { class: "muted small" },
      readOnly ? "" : "Nothing selected. Pick a tool above, or click something on the map.")]));
    if (form) form.querySelector("input:not([readonly]), select")?.focus({ preventScroll: true });
    ctx.redraw();
  }

  function select(sel) {
    selection = sel;
    rebuildForm();
  }

  function clearSelection() {
    selection = null;
    draftAnchor = null;
    if (draftZone?.zone) draftZone = null;
    resetPreview();
    rebuildForm();
  }

  // ------------------------------------------------------------ hit testing

  function hitAnchor(px, py) {
    let best = null, bestD = HIT_ANCHOR_PX;
    for (const a of view.anchors) {
      const d = Math.hypot(view.sx(a.x_m) - px, view.sy(a.y_m) - py);
      if (d <= bestD) { best = a; bestD = d; }
    }
    return best;
  }

  function hitVertex(px, py) {
    if (selection?.kind !== "zone" || selection.draft) return -1;
    const z = view.zones.find((x) => x.id === selection.id);
    if (!z) return -1;
    return z.polygon.findIndex(([x, y]) => Math.hypot(view.sx(x) - px, view.sy(y) - py) <= HIT_VERTEX_PX);
  }

  function hitWall(px, py) {
    const walls = floor()?.walls ?? [];
    let best = -1, bestD = HIT_WALL_PX;
    walls.forEach((w, i) => {
      const d = segmentDistance([px, py], [view.sx(w.from[0]), view.sy(w.from[1])], [view.sx(w.to[0]), view.sy(w.to[1])]);
      if (d <= bestD) { best = i; bestD = d; }
    });
    return best;
  }

  function hitZone(px, py) {
    const p = view.toSite(px, py);
    // The smallest zone containing the point, so a room inside a wing can be picked.
    let best = null, bestArea = Infinity;
    for (const z of view.zones) {
      if (!pointInPolygon(p, z.polygon)) continue;
      const xs = z.polygon.map((q) => q[0]), ys = z.polygon.map((q) => q[1]);
      const area = (Math.max(...xs) - Math.min(...xs)) * (Math.max(...ys) - Math.min(...ys));
      if (area < bestArea) { best = z; bestArea = area; }
    }
    return best;
  }

  /** Show the deployment as saved (drops the preview of a drag). */
  function resetPreview() {
    view.anchors = anchorsHere();
    view.zones = zonesHere();
    view.invalidate();
  }

  // ------------------------------------------------------------ drawing tools

  function finishZone() {
    if (!draftZone || draftZone.points.length < 3) {
      hint("A zone needs at least three corners.");
      return;
    }
    const taken = new Set((ctx.deployment?.zones ?? []).map((z) => z.id));
    draftZone.zone = { id: nextId("Z", taken), floor: ctx.floorId, name: "", polygon: draftZone.points, los_set: [] };
    draftZone.closed = true;
    selection = { kind: "zone", id: draftZone.zone.id, draft: true };
    tool = "select";
    for (const b of document.querySelectorAll(".tools .tool")) b.setAttribute("aria-pressed", String(b.dataset.tool === "select"));
    hint("Name the zone and tick its LOS-set, then Add zone.");
    rebuildForm();
  }

  async function applyScale() {
    const f = floor();
    const input = $("scale-distance");
    const known = Number(input.value);
    input.removeAttribute("aria-invalid");
    if (!(known > 0) || scalePoints.length !== 2) {
      input.setAttribute("aria-invalid", "true");
      message("error", "Type the real distance between the two points, in metres (more than 0).");
      return;
    }
    const measured = Math.hypot(scalePoints[1][0] - scalePoints[0][0], scalePoints[1][1] - scalePoints[0][1]);
    if (!(measured > 0)) { message("error", "The two points are the same: click two different points."); return; }
    window.locus.lastScale = measured;
    // The image spans (0, 0) to (width_m, height_m): scaling both about the origin keeps it in place.
    const k = known / measured;
    const plan = f.floorplan;
    const floorplan = { ...plan, width_m: round3(plan.width_m * k), height_m: round3(plan.height_m * k) };
    if (await saveFloor({ floorplan }, `Scale set: the plan is ${floorplan.width_m} × ${floorplan.height_m} m.`)) {
      scalePoints = [];
      $("scale-box").hidden = true;
      view.resetView();
      setTool("select");
    }
  }
  $("scale-apply").onclick = applyScale;
  $("scale-distance").addEventListener("keydown", (e) => { if (e.key === "Enter") { e.preventDefault(); applyScale(); } });

  /** Upload a plan image: the floor first gets a provisional size (kept if it has one, else
   * 10 m wide with the image's proportions), which Set scale then corrects. */
  async function upload(file) {
    const f = floor();
    if (!f || !file) return;
    if (readOnly) { message("error", "Your key may not edit this site."); return; }
    let size;
    try {
      const bitmap = await createImageBitmap(file);
      size = { w: bitmap.width, h: bitmap.height };
      bitmap.close();
    } catch {
      message("error", `“${file.name}” is not an image this browser can read (PNG, JPEG or WebP).`);
      return;
    }
    const widthM = f.floorplan?.width_m ?? Math.max(10, round2(view.bounds.maxX));
    const floorplan = { width_m: round3(widthM), height_m: round3((widthM * size.h) / size.w) };
    busy = true;
    message("info", `Uploading ${file.name}…`);
    try {
      const first = await apiFetch(`/api/v1/sites/${enc(ctx.siteId)}/floors/${enc(f.id)}`, {
        method: "PUT", json: { ...f, floorplan: { ...floorplan } }, ifMatch: ctx.etag });
      await apiFetch(`/api/v1/sites/${enc(ctx.siteId)}/floors/${enc(f.id)}/floorplan`, {
        method: "PUT", body: file, headers: { "Content-Type": file.type || "application/octet-stream" },
        ifMatch: first.headers.get("ETag") });
    } catch (error) {
      busy = false;
      showError(error);
      await ctx.reloadDeployment();
      return;
    } finally {
      $("plan-file").value = "";
    }
    window.locus.editor.saves++;
    await ctx.reloadDeployment();
    busy = false;
    message("ok", `Plan uploaded, provisionally ${floorplan.width_m} × ${floorplan.height_m} m. Now set its scale: click two points a known distance apart.`);
    setTool("scale");
  }
  $("plan-file").addEventListener("change", () => upload($("plan-file").files[0]));


  // ------------------------------------------------------------ anchor self-calibration

  async function openCalibration() {
    const box = $("calib-pins");
    const anchors = [...anchorsHere()].sort((a, b) => a.index - b.index);
    const ticked = new Set([...box.querySelectorAll("input:checked")].map((i) => i.value));
    const defaults = ticked.size ? ticked : new Set(anchors.filter((a) => a.role !== "secondary").slice(0, 3).map((a) => a.id));
    box.replaceChildren(...anchors.map((a) => el("label", { class: "check" },
      el("input", { type: "checkbox", value: a.id, checked: defaults.has(a.id), "data-testid": "calib-pin" }),
      el("span", {}, a.id))));
    try {
      const summary = await (await apiFetch(`/api/v1/sites/${enc(ctx.siteId)}/anchor-ranges`)).json();
      $("calib-ranges").textContent = summary.samples
        ? `${summary.samples} anchor-to-anchor range samples over ${summary.pairs.length} pairs.`
        : "No anchor-to-anchor ranges yet: gateways post them to POST /api/v1/sites/{site}/anchor-ranges.";
    } catch (error) {
      $("calib-ranges").textContent = `Could not read the anchor ranges: ${error.message}`;
    }
  }
  $("calib").addEventListener("toggle", () => { if ($("calib").open) openCalibration(); });

  const cm = (m) => (m == null ? "—" : m < 1 ? `${Math.round(m * 100)} cm` : `${round2(m)} m`);

  async function runCalibration() {
    const pinned = [...$("calib-pins").querySelectorAll("input:checked")].map((i) => i.value);
    const out = $("calib-result");
    if (pinned.length < 3) {
      out.replaceChildren(el("p", { class: "field-error" }, "Pin at least three anchors whose positions you trust."));
      return;
    }
    out.replaceChildren(el("p", { class: "muted" }, "Solving…"));
    try {
      proposal = await (await apiFetch(`/api/v1/sites/${enc(ctx.siteId)}/anchors/calibrate`,
        { method: "POST", json: { pinned } })).json();
    } catch (error) {
      proposal = null;
      out.replaceChildren(el("p", { class: "field-error" }, `No proposal: ${error.message}`));
      ctx.redraw();
      return;
    }
    showProposal();
  }
  $("calib-run").onclick = runCalibration;

  function showProposal() {
    const out = $("calib-result");
    if (!proposal) { out.replaceChildren(); ctx.redraw(); return; }
    const placed = proposal.anchors.filter((a) => a.status === "placed");
    const rows = placed.map((a) => el("tr", { "data-testid": "calib-anchor", dataset: { anchorId: a.id } },
      el("td", {}, el("label", { class: "check" }, el("input", { type: "checkbox", value: a.id, checked: true,
        "aria-label": `Accept ${a.id}` }), el("span", {}, a.id))),
      el("td", { class: "num" }, cm(a.moved_m)),
      el("td", { class: "num" }, `± ${cm(a.sigma_xy_m)}`),
      el("td", { class: "num" }, String(a.links_used))));
    const table = el("table", { class: "calib-table" },
      el("thead", {}, el("tr", {}, el("th", {}, "Anchor"), el("th", { class: "num" }, "Moves"),
        el("th", { class: "num", title: "1-sigma horizontal" }, "± (1σ)"), el("th", { class: "num" }, "Links"))),
      el("tbody", {}, ...rows));
    const accept = el("button", { type: "button", class: "primary", "data-testid": "calib-apply" }, "Apply ticked");
    const reject = el("button", { type: "button", "data-testid": "calib-reject" }, "Reject");
    accept.onclick = applyProposal;
    reject.onclick = () => { proposal = null; showProposal(); message("info", "Proposal rejected: nothing changed."); };
    out.replaceChildren(
      el("p", {}, `Fit RMSE ${cm(proposal.rmse_m)} over ${proposal.links_used} links (${proposal.samples_used} samples). ` +
        "Proposed positions are drawn on the plan, each with its 1σ circle."),
      placed.length ? table : el("p", { class: "muted" }, "No anchor could be placed from these ranges."),
      ...(proposal.anchors_unplaced.length ? [el("p", { class: "muted small" }, "Not placed: "),
        el("ul", {}, ...proposal.anchors_unplaced.map((u) => el("li", {}, `${u.id}: ${u.reason}`)))] : []),
      ...(proposal.links_rejected.length ? [el("p", { class: "muted small" }, "Links left out: "),
        el("ul", {}, ...proposal.links_rejected.map((l) => el("li", {},
          `${l.from}–${l.to}: ${l.reason.replace("_", " ")}${l.residual_m != null ? ` (${cm(Math.abs(l.residual_m))} off)` : ""}`)))] : []),
      el("div", { class: "form-buttons" }, ...(placed.length ? [accept] : []), reject),
    );
    ctx.redraw();
  }

  async function applyProposal() {
    const ticked = new Set([...$("calib-result").querySelectorAll("tbody input:checked")].map((i) => i.value));
    const anchors = proposal.anchors.filter((a) => a.status === "placed" && ticked.has(a.id));
    if (!anchors.length) { message("error", "Tick at least one anchor to move, or Reject."); return; }
    busy = true;
    try {
      await apiFetch(`/api/v1/sites/${enc(ctx.siteId)}/anchors/calibrate/apply`,
        { method: "POST", json: { ...proposal, anchors } });
    } catch (error) {
      busy = false;
      if (error.status === 409) {
        message("conflict", [el("strong", {}, "The anchors changed since this proposal was computed."),
          el("p", {}, "Nothing was applied. Propose again to calibrate the anchors as they are now.")]);
      } else showError(error);
      return;
    }
    window.locus.editor.saves++;
    proposal = null;
    showProposal();
    await ctx.reloadDeployment();
    busy = false;
    message("ok", `Calibration applied: ${anchors.map((a) => a.id).join(", ")} moved.`);
  }

  function drawProposal(c, v) {
    if (!proposal || proposal.floor !== ctx.floorId) return;
    const current = new Map(v.anchors.map((a) => [a.id, a]));
    c.save();
    c.font = "600 11px system-ui, sans-serif";
    c.textBaseline = "top";
    c.textAlign = "left";
    // Labels keep off each other, the anchors' own ids and the canvas edge.
    const placer = new LabelPlacer(v.cssW, v.cssH);
    for (const box of v.staticLabels) placer.addBox(box);
    for (const a of proposal.anchors) placer.addBox({ x: v.sx(a.x_m) - 6, y: v.sy(a.y_m) - 6, w: 12, h: 12 });
    const labels = [];
    for (const a of proposal.anchors) {
      if (a.status !== "placed") continue;
      const px = v.sx(a.x_m), py = v.sy(a.y_m);
      const was = current.get(a.id);
      if (was) {
        c.beginPath();
        c.moveTo(v.sx(was.x_m), v.sy(was.y_m));
        c.lineTo(px, py);
        c.strokeStyle = "rgba(245, 185, 66, 0.9)";
        c.lineWidth = 1.5;
        c.setLineDash([3, 3]);
        c.stroke();
        c.setLineDash([]);
      }
      c.beginPath();
      c.arc(px, py, Math.max(4, a.sigma_xy_m * v.scale), 0, Math.PI * 2);
      c.fillStyle = "rgba(245, 185, 66, 0.12)";
      c.fill();
      c.strokeStyle = "rgba(245, 185, 66, 0.8)";
      c.lineWidth = 1;
      c.stroke();
      c.beginPath();
      c.moveTo(px, py - 6); c.lineTo(px + 6, py); c.lineTo(px, py + 6); c.lineTo(px - 6, py); c.closePath();
      c.fillStyle = "#f5b942";
      c.fill();
      const text = `${a.id} ±${cm(a.sigma_xy_m)}`;
      const w = c.measureText(text).width + 2, h = 13;
      const spot = placer.place([
        { x: px + 8, y: py - 8 - h, w, h }, { x: px - 8 - w, y: py - 8 - h, w, h },
        { x: px + 8, y: py + 8, w, h }, { x: px - 8 - w, y: py + 8, w, h },
        { x: px + 9, y: py - h / 2, w, h }, { x: px - 9 - w, y: py - h / 2, w, h },
        { x: px - w / 2, y: py - 10 - h, w, h }, { x: px - w / 2, y: py + 10, w, h },
      ], { optional: true });
      if (spot) labels.push([text, spot]);
    }
    // Drawn last, above every circle and line.
    for (const [text, spot] of labels) v.haloText(c, text, spot.x + 1, spot.y + 1, "#f5b942", 3);
    c.restore();
  }

  // ------------------------------------------------------------ overlay

  function overlay(c, v) {
    if (!active) return;
    drawProposal(c, v);
    if (!readOnly && tool !== "select" && document.activeElement === v.canvas) {
      // Where Space places the next point.
      c.save();
      c.strokeStyle = "rgba(230, 237, 243, 0.8)";
      c.lineWidth = 1;
      c.beginPath();
      c.moveTo(v.midX - 10, v.midY); c.lineTo(v.midX + 10, v.midY);
      c.moveTo(v.midX, v.midY - 10); c.lineTo(v.midX, v.midY + 10);
      c.stroke();
      c.restore();
    }
    c.save();
    const dot = (x, y, r, fill, stroke = "#0d1117") => {
      c.beginPath();
      c.arc(v.sx(x), v.sy(y), r, 0, Math.PI * 2);
      c.fillStyle = fill;
      c.fill();
      c.lineWidth = 1.5;
      c.strokeStyle = stroke;
      c.stroke();
    };
    if (selection?.kind === "anchor") {
      const a = selection.draft ? draftAnchor : v.anchors.find((x) => x.id === selection.id);
      if (a) {
        if (selection.draft) {
          c.fillStyle = "#4cc2ff";
          c.fillRect(v.sx(a.x_m) - 5, v.sy(a.y_m) - 5, 10, 10);
        }
        c.beginPath();
        c.arc(v.sx(a.x_m), v.sy(a.y_m), 12, 0, Math.PI * 2);
        c.strokeStyle = "#4cc2ff";
        c.lineWidth = 2;
        c.stroke();
      }
    }
    if (selection?.kind === "zone") {
      const z = selection.draft ? draftZone?.zone : v.zones.find((x) => x.id === selection.id);
      if (z) {
        v.tracePolygon(c, z.polygon);
        c.fillStyle = "rgba(76, 194, 255, 0.10)";
        c.fill();
        c.strokeStyle = "#4cc2ff";
        c.lineWidth = 2;
        c.stroke();
        for (const [x, y] of z.polygon) dot(x, y, 5, "#4cc2ff");
        const [cx, cy] = polygonCentroid(z.polygon);
        if (selection.draft) {
          c.font = "600 12px system-ui, sans-serif";
          c.textAlign = "center";
          c.fillStyle = "#e6edf3";
          c.fillText("new zone", v.sx(cx), v.sy(cy));
        }
      }
    }
    if (selection?.kind === "wall") {
      const w = floor()?.walls?.[selection.index];
      if (w) {
        c.beginPath();
        c.moveTo(v.sx(w.from[0]), v.sy(w.from[1]));
        c.lineTo(v.sx(w.to[0]), v.sy(w.to[1]));
        c.strokeStyle = "#4cc2ff";
        c.lineWidth = 5;
        c.lineCap = "round";
        c.stroke();
      }
    }
    if (draftZone && !draftZone.closed) {
      const pts = hover ? [...draftZone.points, hover] : draftZone.points;
      c.beginPath();
      pts.forEach(([x, y], i) => (i ? c.lineTo(v.sx(x), v.sy(y)) : c.moveTo(v.sx(x), v.sy(y))));
      c.strokeStyle = "#4cc2ff";
      c.setLineDash([5, 4]);
      c.lineWidth = 2;
      c.stroke();
      c.setLineDash([]);
      draftZone.points.forEach(([x, y], i) => dot(x, y, i === 0 ? 6 : 4, i === 0 ? "#f5b942" : "#4cc2ff"));
    }
    if (draftWall) {
      c.beginPath();
      c.moveTo(v.sx(draftWall.from[0]), v.sy(draftWall.from[1]));
      if (hover) c.lineTo(v.sx(hover[0]), v.sy(hover[1]));
      c.strokeStyle = "#f5b942";
      c.lineWidth = 4;
      c.lineCap = "round";
      c.stroke();
      dot(...draftWall.from, 4, "#f5b942");
    }
    if (scalePoints.length) {
      const pts = scalePoints.length === 1 && hover ? [scalePoints[0], hover] : scalePoints;
      c.beginPath();
      pts.forEach(([x, y], i) => (i ? c.lineTo(v.sx(x), v.sy(y)) : c.moveTo(v.sx(x), v.sy(y))));
      c.strokeStyle = "#3ddc97";
      c.lineWidth = 2;
      c.stroke();
      for (const [x, y] of scalePoints) dot(x, y, 5, "#3ddc97");
    }
    c.restore();
  }

  // ------------------------------------------------------------ pointer

  return {
    overlay,
    setReadOnly(value) {
      readOnly = value;
      $("editor-readonly").hidden = !value;
      $("editor-body").hidden = value;
      if (value) { selection = null; draftAnchor = draftZone = draftWall = null; }
      if (active) {
        if (value) hint("Read only: your key may not edit this site.");
        else setTool(tool);
        rebuildForm();
      }
      ctx.redraw();
    },
    enter() {
      active = true;
      resetPreview();
      setTool(tool);
      rebuildForm();
      if (readOnly) hint("Read only: your key may not edit this site.");
    },
    leave() {
      active = false;
      selection = null;
      draftAnchor = draftZone = draftWall = null;
      scalePoints = [];
      hint(null);
      message();
      resetPreview();
    },
    siteChanged() {
      proposal = null;
      showProposal();
      $("calib").open = false;
      selection = null;
      draftAnchor = draftZone = draftWall = null;
      message();
      if (active) rebuildForm();
    },
    floorChanged() {
      if (selection && !selection.draft) {
        const gone = selection.kind === "anchor" ? !anchorsHere().some((a) => a.id === selection.id)
          : selection.kind === "zone" ? !zonesHere().some((z) => z.id === selection.id) : !floor()?.walls?.[selection.index];
        if (gone) selection = null;
      }
      if (active) rebuildForm();
      $("editor-version").textContent = ctx.etag ? `version ${ctx.etag.replaceAll('"', "")}` : "";
    },
    escape() {
      if (draftZone || draftWall || scalePoints.length) { setTool(tool); return true; }
      if (selection) { clearSelection(); return true; }
      return false;
    },
    pointerHover(px, py) {
      if (!active) return;
      hover = view.toSite(px, py);
      if (draftZone || draftWall || scalePoints.length === 1) ctx.redraw();
      const canvas = view.canvas;
      canvas.style.cursor = readOnly ? "" : tool !== "select" ? "crosshair"
        : hitVertex(px, py) >= 0 || hitAnchor(px, py) ? "grab" : "";
    },
    /** True when the editor takes this pointer (a drag of an anchor or a zone corner). */
    pointerDown(px, py) {
      if (readOnly || busy || tool !== "select") return false;
      const vertex = hitVertex(px, py);
      if (vertex >= 0) { dragging = { kind: "vertex", id: selection.id, vertex, moved: false }; return true; }
      const a = hitAnchor(px, py);
      if (a) { dragging = { kind: "anchor", id: a.id, moved: false, sx: px, sy: py }; return true; }
      return false;
    },
    pointerMove(px, py) {
      if (!dragging) return;
      if (!dragging.moved && dragging.kind === "anchor" && Math.hypot(px - dragging.sx, py - dragging.sy) < 3) return;
      dragging.moved = true;
      const [x, y] = view.toSite(px, py);
      if (dragging.kind === "anchor") {
        view.anchors = view.anchors.map((a) => (a.id === dragging.id ? { ...a, x_m: round2(x), y_m: round2(y) } : a));
      } else {
        view.zones = view.zones.map((z) => (z.id === dragging.id
          ? { ...z, polygon: z.polygon.map((p, i) => (i === dragging.vertex ? [round2(x), round2(y)] : p)) } : z));
      }
      view.invalidate();
    },
    async pointerUp() {
      const d = dragging;
      dragging = null;
      if (!d) return;
      if (!d.moved) {
        if (d.kind === "anchor") select({ kind: "anchor", id: d.id });
        return;
      }
      if (d.kind === "anchor") {
        const a = view.anchors.find((x) => x.id === d.id);
        selection = { kind: "anchor", id: d.id };
        const ok = await save("PUT", `anchors/${enc(d.id)}`, a, { okText: `Anchor ${d.id} moved to (${a.x_m}, ${a.y_m}).` });
        if (!ok) resetPreview();
        rebuildForm();
      } else {
        const z = view.zones.find((x) => x.id === d.id);
        const body = { ...z };
        if (!body.los_set) delete body.los_set;
        if (!body.name) delete body.name;
        const ok = await save("PUT", `zones/${enc(d.id)}`, body, { okText: `Zone ${d.id} reshaped.` });
        if (!ok) resetPreview();
        rebuildForm();
      }
    },
    click(px, py) {
      if (!active) return;
      const p = view.toSite(px, py).map(round2);
      if (readOnly) return;
      message();
      if (tool === "anchor") {
        const all = ctx.deployment?.anchors ?? [];
        const taken = new Set(all.map((a) => a.id));
        const index = all.reduce((m, a) => Math.max(m, a.index), -1) + 1;
        draftAnchor = { id: nextId("A", taken), index, floor: ctx.floorId, x_m: p[0], y_m: p[1], z_m: 2.0, role: "primary" };
        select({ kind: "anchor", id: draftAnchor.id, draft: true });
        hint("Check the new anchor's id, index and height, then Add anchor.");
        return;
      }
      if (tool === "zone") {
        draftZone ??= { points: [], closed: false };
        const first = draftZone.points[0];
        if (first && draftZone.points.length >= 3 && Math.hypot(view.sx(first[0]) - px, view.sy(first[1]) - py) <= HIT_VERTEX_PX) {
          finishZone();
          return;
        }
        draftZone.points.push(p);
        hint(`${draftZone.points.length} corner${draftZone.points.length === 1 ? "" : "s"}. ${HINTS.zone}`);
        ctx.redraw();
        return;
      }
      if (tool === "wall") {
        if (!draftWall) { draftWall = { from: p }; ctx.redraw(); return; }
        const wall = { from: draftWall.from, to: p, attenuation_db: 5.0 };
        draftWall = null;
        if (Math.hypot(wall.to[0] - wall.from[0], wall.to[1] - wall.from[1]) < 0.05) return;
        const walls = [...(floor()?.walls ?? []), wall];
        saveFloor({ walls }, "Wall added (5 dB; select it to change).").then((ok) => {
          if (ok) hint(HINTS.wall);
        });
        return;
      }
      if (tool === "scale") {
        if (!floor()?.floorplan?.image) return;
        if (scalePoints.length >= 2) scalePoints = [];
        scalePoints.push(p);
        if (scalePoints.length === 2) {
          const d = Math.hypot(scalePoints[1][0] - scalePoints[0][0], scalePoints[1][1] - scalePoints[0][1]);
          $("scale-box").hidden = false;
          $("scale-distance").value = "";
          $("scale-distance").placeholder = `now ${round2(d)} m`;
          $("scale-distance").focus();
          hint("Type the real distance between the two points.");
        }
        ctx.redraw();
        return;
      }
      // Select tool: what is under the pointer.
      const a = hitAnchor(px, py);
      if (a) return select({ kind: "anchor", id: a.id });
      const w = hitWall(px, py);
      if (w >= 0) return select({ kind: "wall", index: w });
      const z = hitZone(px, py);
      if (z) return select({ kind: "zone", id: z.id });
      clearSelection();
    },
    doubleClick() {
      if (tool === "zone" && draftZone && !draftZone.closed) {
        // The double-click's two clicks added the same corner twice.
        const pts = draftZone.points;
        if (pts.length >= 2 && Math.hypot(pts.at(-1)[0] - pts.at(-2)[0], pts.at(-1)[1] - pts.at(-2)[1]) < 0.05) pts.pop();
        finishZone();
        return true;
      }
      return active;
    },
    /** True while a tool places points (Space on the focused map places one at its middle). */
    placesPoints() {
      return active && !readOnly && tool !== "select";
    },
    keyEnter() {
      if (tool === "zone" && draftZone && !draftZone.closed) { finishZone(); return true; }
      return false;
    },
  };
}
