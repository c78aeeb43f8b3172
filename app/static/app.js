// panoloc web page: locate a photo, see the panoramas and the results on a map, upload
// panoramas. Plain JS; the one library is Leaflet, vendored under vendor/ (no CDN: the page
// works offline). It talks to the JSON API of the same server (relative URLs).
"use strict";

const $ = (sel) => document.querySelector(sel);
const SVG_NS = "http://www.w3.org/2000/svg";
const KEY_STORAGE = "panoloc.apiKey";
const VIEW_WIDTH_PX = 480;
const POLL_MS = 1000;
// How often the page checks for panoramas added or removed elsewhere (CLI, other pages).
const REFRESH_MS = 5000;
// The view cone of the best result, in screen pixels; the map keeps this much margin around
// the results so that the cone stays inside the frame.
const CONE_RADIUS_PX = 42;
const FIT_PADDING_PX = CONE_RADIUS_PX + 8;
const MAX_ZOOM = 21;
const FIT_MAX_ZOOM = 18;
// Above this many panoramas the dots go on a canvas: thousands of SVG nodes make panning slow.
const SVG_DOTS_MAX = 5000;
// The manifest columns `panoloc ingest` reads (app/cli.py), first match wins.
const FILE_COLUMNS = ["file", "path", "image", "filename"];
const EXTERNAL_ID_COLUMNS = ["external_id", "place_id"];
const TIMING_ORDER = ["decode", "cnn", "search", "load", "rank", "verify"];
const TIMING_LABELS = { cnn: "CNN" };
const FOV_SOURCES = { request: "as given", exif: "from the photo's EXIF", default: "unknown, so the default" };

const state = {
  panoramas: [], results: [], queryFovDeg: null, queryUrl: null, queryFile: null,
  listingSignature: null, loading: null, manifest: null,
};
const map = { leaflet: null, dots: null, hits: null, svg: null, canvas: null, fitted: false };

// ---------------------------------------------------------------- helpers

function el(tag, attrs = {}, ...children) {
  const node = tag.startsWith("svg:")
    ? document.createElementNS(SVG_NS, tag.slice(4))
    : document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === null || v === undefined || v === false) continue;
    if (k === "text") node.textContent = v;
    else node.setAttribute(k, v);
  }
  for (const c of children) node.append(c);
  return node;
}

function headers() {
  const key = $("#api-key").value.trim();
  return key ? { "X-API-Key": key } : {};
}

// A readable message from a FastAPI error body: detail is a string, or a list of
// validation errors ({loc, msg}) for 422s produced by FastAPI itself.
function errorMessage(status, body) {
  const detail = body && body.detail;
  if (typeof detail === "string" && detail) return detail;
  if (Array.isArray(detail) && detail.length) {
    return detail
      .map((d) => {
        if (typeof d === "string") return d;
        const loc = (d.loc || []).filter((p) => p !== "body" && p !== "query").join(".");
        return (loc ? loc + ": " : "") + (d.msg || JSON.stringify(d));
      })
      .join("; ");
  }
  if (detail) return JSON.stringify(detail);
  return `The server answered HTTP ${status}.`;
}

class ApiError extends Error {
  constructor(status, message) {
    super(message);
    this.status = status;
  }
}

async function api(path, options = {}) {
  let resp;
  try {
    resp = await fetch(path, { ...options, headers: { ...headers(), ...(options.headers || {}) } });
  } catch (err) {
    throw new ApiError(0, `Cannot reach the server (${err.message}).`);
  }
  let body = null;
  const text = await resp.text();
  try { body = text ? JSON.parse(text) : null; } catch (_) { body = { detail: text.slice(0, 300) }; }
  if (!resp.ok) {
    let msg = errorMessage(resp.status, body);
    if (resp.status === 401 || resp.status === 403) msg += " (Check the API key at the top of the page.)";
    throw new ApiError(resp.status, msg);
  }
  return body;
}

function showError(node, message) {
  node.textContent = message || "";
  node.hidden = !message;
}

const fmt = (x, digits) => (x === null || x === undefined ? "—" : Number(x).toFixed(digits));
const plural = (n, word) => `${n} ${word}${n === 1 ? "" : "s"}`;

function compass(headingDeg, sizePx = 44) {
  const svg = el("svg:svg", {
    class: "compass", viewBox: "-22 -22 44 44", width: sizePx, height: sizePx,
    role: "img", "aria-label": `heading ${fmt(headingDeg, 0)}° from north`,
  });
  svg.append(el("svg:circle", { r: 20, class: "dial" }));
  svg.append(el("svg:text", { x: 0, y: -12, class: "north", "text-anchor": "middle", text: "N" }));
  svg.append(el("svg:path", {
    d: "M0,-17 L5,4 L0,1 L-5,4 Z", class: "needle",
    transform: `rotate(${Number(headingDeg) || 0})`,
  }));
  return svg;
}

// ---------------------------------------------------------------- tabs

function selectTab(tab) {
  for (const t of document.querySelectorAll('[role="tab"]')) {
    const on = t === tab;
    t.setAttribute("aria-selected", String(on));
    t.tabIndex = on ? 0 : -1;
    document.getElementById(t.getAttribute("aria-controls")).hidden = !on;
  }
  // Leaflet measures its box when it draws: a map that was hidden must measure again.
  if (tab.id === "tab-locate" && map.leaflet) map.leaflet.invalidateSize();
}

function initTabs() {
  const tabs = [...document.querySelectorAll('[role="tab"]')];
  tabs.forEach((tab, i) => {
    tab.addEventListener("click", () => selectTab(tab));
    tab.addEventListener("keydown", (e) => {
      const step = e.key === "ArrowRight" ? 1 : e.key === "ArrowLeft" ? -1 : 0;
      if (!step) return;
      const next = tabs[(i + step + tabs.length) % tabs.length];
      selectTab(next);
      next.focus();
    });
  });
}

// ---------------------------------------------------------------- map

// Faint squares that pan and zoom with the map: a sense of movement and scale without tiles.
const PaperLayer = L.GridLayer.extend({
  createTile() { return el("div", { class: "paper-tile" }); },
});

function initMap(config) {
  const leaflet = L.map("map", {
    zoomSnap: 0.25, maxZoom: MAX_ZOOM, minZoom: 1, worldCopyJump: true, zoomControl: true,
  });
  leaflet.attributionControl.setPrefix('<a href="https://leafletjs.com">Leaflet</a>');
  leaflet.setView([20, 0], 1);
  new PaperLayer({ tileSize: 128 }).addTo(leaflet);
  if (config.map_tile_url) addBaseLayer(leaflet, config.map_tile_url);
  L.control.scale({ imperial: false, maxWidth: 130, position: "bottomleft" }).addTo(leaflet);
  const FitControl = L.Control.extend({
    onAdd() {
      const button = el("button", {
        type: "button", class: "map-fit", title: "Show all panoramas", "aria-label": "Show all panoramas",
        text: "⤢",
      });
      L.DomEvent.disableClickPropagation(button);
      button.addEventListener("click", () => fitAll());
      return el("div", { class: "leaflet-bar" }, button);
    },
  });
  new FitControl({ position: "topleft" }).addTo(leaflet);
  map.leaflet = leaflet;
  map.svg = L.svg();
  map.canvas = L.canvas();
  map.dots = L.layerGroup().addTo(leaflet);
  map.hits = L.layerGroup().addTo(leaflet);
}

function addBaseLayer(leaflet, url) {
  let host = url;
  try { host = new URL(url.replace(/\{[a-z]+\}/g, "0"), document.baseURI).host; } catch (_) { /* shown as given */ }
  const credit = el("span", { text: `base map: ${host}` });
  const layer = L.tileLayer(url, {
    maxNativeZoom: 19, maxZoom: MAX_ZOOM, attribution: credit.outerHTML, className: "base-tiles",
  });
  let failed = false;
  layer.on("tileerror", () => {
    if (failed) return;
    failed = true;
    $("#map-note").textContent = `The base map (${host}) does not load here; the panoramas are drawn anyway.`;
  });
  layer.addTo(leaflet);
}

async function loadPanoramas() {
  // One listing at a time: the periodic check and an upload may both ask for one.
  if (state.loading) return state.loading;
  state.loading = (async () => {
    const byId = new Map();
    let signature = null;
    for (let offset = 0; ; offset += 500) {
      const page = await api(`panoramas?status=ready&limit=500&offset=${offset}`);
      if (offset === 0) signature = listingSignature(page);
      for (const p of page.items) byId.set(p.id, p);
      if (!page.items.length || offset + page.items.length >= page.total) break;
    }
    state.panoramas = [...byId.values()];
    state.listingSignature = signature;
    drawPanoramas();
  })();
  try { await state.loading; } finally { state.loading = null; }
}

// Newest first: a change shows in the count or in the newest id (one small request).
const listingSignature = (page) => `${page.total}:${page.items.length ? page.items[0].id : ""}`;

async function refreshIfChanged() {
  if (document.hidden || state.loading) return;
  const page = await api("panoramas?status=ready&limit=1");
  if (listingSignature(page) !== state.listingSignature) await loadPanoramas();
}

function fitAll() {
  const points = [...state.panoramas, ...state.results].map((p) => [p.lat, p.lon]);
  if (!points.length) return false;
  map.leaflet.fitBounds(L.latLngBounds(points), {
    padding: [FIT_PADDING_PX, FIT_PADDING_PX], maxZoom: FIT_MAX_ZOOM, animate: false,
  });
  map.fitted = true;
  return true;
}

function drawPanoramas() {
  const n = state.panoramas.length;
  if (!map.fitted) fitAll();
  map.dots.clearLayers();
  const renderer = n > SVG_DOTS_MAX ? map.canvas : map.svg;
  for (const p of state.panoramas) {
    const label = p.external_id ? `${p.id} (${p.external_id})` : String(p.id);
    const dot = L.circleMarker([p.lat, p.lon], {
      renderer, radius: 5, className: "pano", color: "#ffffff", weight: 1.5,
      fillColor: "#2f6fc4", fillOpacity: 1,
    }).bindPopup(() => el("div", {}, el("strong", { text: `panorama ${label}` }), el("br"),
      `${fmt(p.lat, 6)}, ${fmt(p.lon, 6)}`));  // elements, not HTML: external ids are anyone's text
    dot.addTo(map.dots);
    const path = renderer === map.svg && dot.getElement();
    if (path) {
      path.setAttribute("data-id", p.id);
      path.append(el("svg:title", { text: `${label}\n${fmt(p.lat, 6)}, ${fmt(p.lon, 6)}` }));
    }
  }
  drawResults();
  $("#map-caption").textContent = n
    ? `${plural(n, "indexed panorama")} · drag to pan, scroll or ± to zoom` +
      (state.results.length ? ` · numbered: the results; cone: the best one's heading and your photo's ${fmt(state.queryFovDeg, 0)}° FOV` : "")
    : "No panoramas indexed yet: add some on the Upload tab.";
}

// A wedge from the position towards headingDeg, fovDeg wide (north up, clockwise).
function coneSvg(headingDeg, fovDeg) {
  const r = CONE_RADIUS_PX, rad = (deg) => (deg * Math.PI) / 180;
  const at = (deg) => `${(r * Math.sin(rad(deg))).toFixed(2)},${(-r * Math.cos(rad(deg))).toFixed(2)}`;
  const half = Math.min(fovDeg, 359) / 2;
  const wedge = `M0,0 L${at(headingDeg - half)} A${r},${r} 0 ${2 * half > 180 ? 1 : 0} 1 ${at(headingDeg + half)} Z`;
  return `<svg viewBox="${-r} ${-r} ${2 * r} ${2 * r}" width="${2 * r}" height="${2 * r}" aria-hidden="true">` +
    `<path class="cone" d="${wedge}"/><path class="heading-line" d="M0,0 L${at(headingDeg)}"/></svg>`;
}

function drawResults() {
  map.hits.clearLayers();
  state.results.forEach((r, i) => {
    if (i === 0) {
      const fov = state.queryFovDeg || r.fov_deg;
      const cone = L.marker([r.lat, r.lon], {
        icon: L.divIcon({
          className: "view-cone", html: coneSvg(r.heading_deg, fov),
          iconSize: [2 * CONE_RADIUS_PX, 2 * CONE_RADIUS_PX],
        }),
        interactive: false, keyboard: false, zIndexOffset: -1000,
      }).addTo(map.hits);
      cone.getElement().setAttribute("data-heading-deg", r.heading_deg);
      cone.getElement().setAttribute("data-fov-deg", fov);
    }
    const hit = L.marker([r.lat, r.lon], {
      icon: L.divIcon({ className: i === 0 ? "hit best" : "hit", html: `<span>${i + 1}</span>`, iconSize: [20, 20] }),
      title: `#${i + 1} panorama ${r.panorama_id} · score ${fmt(r.score, 3)}`,
      zIndexOffset: 1000 - i, keyboard: false,
    }).addTo(map.hits);
    hit.getElement().setAttribute("data-id", r.panorama_id);
    hit.on("click", () => {
      const item = document.querySelector(`#results .result[data-panorama-id="${r.panorama_id}"]`);
      if (item) item.scrollIntoView({ behavior: "smooth", block: "nearest" });
    });
  });
}

// The results (with the best one's cone) inside the frame; else the view that shows all.
function showResults() {
  if (!state.results.length) return;
  const size = map.leaflet.getSize();
  const inside = state.results.every((r) => {
    const p = map.leaflet.latLngToContainerPoint([r.lat, r.lon]);
    return p.x >= FIT_PADDING_PX && p.y >= FIT_PADDING_PX &&
      p.x <= size.x - FIT_PADDING_PX && p.y <= size.y - FIT_PADDING_PX;
  });
  if (!inside) fitAll();
}

// ---------------------------------------------------------------- locate

function setQueryFile(file) {
  if (state.queryUrl) URL.revokeObjectURL(state.queryUrl);
  state.queryFile = file || null;
  state.queryUrl = file ? URL.createObjectURL(file) : null;
  const img = $("#query-preview");
  img.hidden = !file;
  if (file) img.src = state.queryUrl;
  $("#drop-hint").firstChild.textContent = file ? `${file.name} — drop another, or ` : "Drop a photo here, or ";
}

function initDropZone() {
  const zone = $("#drop-zone"), input = $("#query-file");
  input.addEventListener("change", () => setQueryFile(input.files[0]));
  zone.addEventListener("keydown", (e) => {
    if (e.key === "Enter" || e.key === " ") { e.preventDefault(); input.click(); }
  });
  zone.addEventListener("dragover", (e) => { e.preventDefault(); zone.classList.add("over"); });
  zone.addEventListener("dragleave", () => zone.classList.remove("over"));
  zone.addEventListener("drop", (e) => {
    e.preventDefault();
    zone.classList.remove("over");
    const file = e.dataTransfer.files[0];
    if (file) setQueryFile(file);
  });
}

function viewSrc(viewUrl) {
  const url = new URL(viewUrl, document.baseURI);
  url.searchParams.set("width", String(VIEW_WIDTH_PX));
  return url.toString();
}

// A view: a plain <img src> when no key is typed; with one (PANOLOC_READ_API_KEY may protect
// views, and an <img> cannot send a header) it is fetched with the key, shown from a blob: URL.
function viewImage(viewUrl, attrs) {
  const src = viewSrc(viewUrl);
  const key = headers();
  if (!Object.keys(key).length) return el("img", { ...attrs, src });
  const img = el("img", attrs);
  fetch(src, { headers: key })
    .then((resp) => (resp.ok ? resp.blob() : null))
    .then((blob) => {
      if (!blob) return;
      img.addEventListener("load", () => URL.revokeObjectURL(img.src), { once: true });
      img.src = URL.createObjectURL(blob);
    })
    .catch(() => {});
  return img;
}

function timingsText(timings) {
  const t = timings || {};
  const names = [...TIMING_ORDER.filter((k) => k in t),
    ...Object.keys(t).filter((k) => k !== "total" && !TIMING_ORDER.includes(k)), "total"];
  return names.map((k) => `${TIMING_LABELS[k] || k} ${fmt(t[k], 0)} ms`).join(" · ");
}

function renderResults(data) {
  const list = $("#results");
  list.replaceChildren();
  data.results.forEach((r, i) => {
    const members = (r.member_panorama_ids || []).filter((m) => m !== r.panorama_id);
    const known = state.panoramas.find((p) => String(p.id) === String(r.panorama_id));
    const title = `${i + 1}. panorama ${r.panorama_id}` + (known && known.external_id ? ` · ${known.external_id}` : "");
    const li = el("li", { class: "result card", "data-panorama-id": r.panorama_id });
    li.append(
      el("div", { class: "rank", "aria-hidden": "true", text: String(i + 1) }),
      el("figure", { class: "pair" },
        el("figcaption", { text: "your photo · the panorama seen at the estimated heading" }),
        el("img", { class: "query-thumb", src: state.queryUrl, alt: "Your photo" }),
        viewImage(r.view_url, {
          class: "view", loading: "lazy",
          alt: `View from panorama ${r.panorama_id} at heading ${fmt(r.heading_deg, 0)}°`,
        })),
      el("div", { class: "facts" },
        el("h2", { class: "pano-id", text: title }),
        el("dl", {},
          el("dt", { text: "score" }), el("dd", { class: "score", text: fmt(r.score, 3) }),
          el("dt", {
            text: "confidence (P right place)",
            title: "Calibrated probability that this position is the right place",
          }),
          el("dd", { class: "confidence", text: r.confidence == null ? "—" : `${fmt(100 * r.confidence, 0)} %` }),
          el("dt", {
            text: "heading margin",
            title: "How much better the best heading scores than the best one at least 30° away " +
              "(the heading's reliability, not a probability)",
          }),
          el("dd", { class: "heading-margin", text: fmt(r.heading_margin, 3) }),
          el("dt", { text: "position" }), el("dd", { class: "latlon", text: `${fmt(r.lat, 6)}, ${fmt(r.lon, 6)}` }),
          el("dt", { text: "heading" }),
          el("dd", { class: "heading" }, compass(r.heading_deg), ` ${fmt(r.heading_deg, 1)}°`),
          el("dt", { text: "FOV" }),
          el("dd", { class: "fov" },
            el("span", { class: "part", text: `your photo ${fmt(data.fov_deg, 0)}°` }), " ",
            el("span", { class: "part", text: `· window ${fmt(r.fov_deg, 0)}°` })),
          ...(members.length ? [el("dt", { text: "same spot" }), el("dd", { class: "members", text: members.join(", ") })] : []))));
    list.append(li);
  });
  $("#timings").textContent = `${timingsText(data.timings_ms)} · model ${data.model || "?"} · ` +
    `${plural(data.n_panoramas, "panorama")} searched`;
}

function clearResults() {
  state.results = [];
  state.queryFovDeg = null;
  $("#results").replaceChildren();
  $("#timings").textContent = "";
  drawPanoramas();
}

async function onLocate(e) {
  e.preventDefault();
  const errorNode = $("#error"), button = $("#locate"), status = $("#status");
  showError(errorNode, "");
  if (!state.queryFile) { showError(errorNode, "Choose or drop a photo first."); return; }
  const form = new FormData();
  form.append("image", state.queryFile, state.queryFile.name);
  const fov = $("#fov").value.trim(), topN = $("#top-n").value.trim();
  if (fov) form.append("fov_deg", fov);
  if (topN) form.append("top_n", topN);
  button.disabled = true;
  status.textContent = "Locating…";
  try {
    const data = await api("query", { method: "POST", body: form });
    state.results = data.results;
    state.queryFovDeg = data.fov_deg;
    renderResults(data);
    const fovNote = `your photo's FOV ${fmt(data.fov_deg, 0)}° (${FOV_SOURCES[data.fov_source] || data.fov_source})`;
    status.textContent = data.results.length
      ? `${plural(data.results.length, "result")}, best first · ${fovNote}.`
      : "No results: the database has no ready panoramas yet.";
    drawPanoramas();
    showResults();
  } catch (err) {
    // The old answer is not the answer to this photo: take it away.
    clearResults();
    status.textContent = "";
    showError(errorNode, err.message);
  } finally {
    button.disabled = false;
  }
}

// ---------------------------------------------------------------- upload

const ROW_FIELDS = [
  { name: "lat", label: "Latitude", type: "number", min: -90, max: 90, required: true },
  { name: "lon", label: "Longitude", type: "number", min: -180, max: 180, required: true },
  { name: "heading_deg", label: "Heading", type: "number" },
  { name: "captured_at", label: "Captured on", type: "text", placeholder: "YYYY-MM-DD" },
  { name: "external_id", label: "External id", type: "text", maxlength: 200 },
];

const baseName = (path) => path.split(/[\\/]/).pop();

// RFC 4180 CSV: quoted fields may hold commas, quotes ("") and line breaks.
function parseCsv(text) {
  const rows = [];
  let row = [], field = "", quoted = false;
  text = text.replace(/^\uFEFF/, "");
  for (let i = 0; i < text.length; i++) {
    const c = text[i];
    if (quoted) {
      if (c === '"' && text[i + 1] === '"') { field += '"'; i++; } else if (c === '"') quoted = false; else field += c;
    } else if (c === '"') quoted = true;
    else if (c === ",") { row.push(field); field = ""; } else if (c === "\n" || c === "\r") {
      if (c === "\r" && text[i + 1] === "\n") i++;
      row.push(field); rows.push(row); row = []; field = "";
    } else field += c;
  }
  if (field || row.length) { row.push(field); rows.push(row); }
  return rows.filter((r) => r.some((v) => v.trim()));
}

// The manifest as a Map: file name (without folders) -> {lat, lon, heading_deg, ...}.
function readManifest(text) {
  const [head, ...rows] = parseCsv(text);
  const columns = (head || []).map((c) => c.trim().toLowerCase());
  const col = (names) => names.map((n) => columns.indexOf(n)).find((i) => i >= 0);
  const fileCol = col(FILE_COLUMNS), extCol = col(EXTERNAL_ID_COLUMNS);
  if (fileCol === undefined || !columns.includes("lat") || !columns.includes("lon")) {
    throw new Error(`the manifest needs the columns file, lat, lon (has: ${columns.join(", ") || "none"})`);
  }
  const value = (row, i) => (i === undefined || i < 0 ? "" : (row[i] || "").trim());
  const entries = new Map();
  for (const row of rows) {
    const file = value(row, fileCol);
    if (!file) continue;
    entries.set(baseName(file), {
      lat: value(row, columns.indexOf("lat")), lon: value(row, columns.indexOf("lon")),
      heading_deg: value(row, columns.indexOf("heading_deg")),
      captured_at: value(row, columns.indexOf("captured_at")), external_id: value(row, extCol),
    });
  }
  return entries;
}

function rowValues(tr) {
  const values = {};
  for (const f of ROW_FIELDS) values[f.name] = tr.querySelector(`input[name="${f.name}"]`).value.trim();
  return values;
}

// One table row per chosen file; what was typed for a file name is kept when the choice changes.
function renderRows() {
  const tbody = $("#pano-rows tbody");
  const typed = new Map([...tbody.rows].map((tr) => [tr.dataset.file, rowValues(tr)]));
  const files = [...$("#pano-files").files];
  tbody.replaceChildren();
  for (const file of files) {
    const values = typed.get(file.name) || (state.manifest && state.manifest.get(file.name)) || {};
    const tr = el("tr", { "data-file": file.name }, el("th", { scope: "row", class: "file", text: file.name }));
    for (const f of ROW_FIELDS) {
      const input = el("input", {
        name: f.name, type: f.type, step: f.type === "number" ? "any" : null, min: f.min, max: f.max,
        maxlength: f.maxlength, placeholder: f.placeholder, required: f.required ? "" : null,
        "aria-label": `${f.label} of ${file.name}`,
      });
      input.value = values[f.name] || "";
      input.addEventListener("input", () => input.removeAttribute("aria-invalid"));
      tr.append(el("td", {}, input));
    }
    tbody.append(tr);
  }
  $("#pano-rows").hidden = !files.length;
  noteManifest();
}

function noteManifest() {
  const note = $("#manifest-note");
  if (!state.manifest) { note.textContent = ""; return; }
  const names = [...$("#pano-files").files].map((f) => f.name);
  const missing = names.filter((n) => !state.manifest.has(n));
  note.textContent = `Manifest: ${plural(state.manifest.size, "row")}` +
    (names.length ? `; ${names.length - missing.length} of ${plural(names.length, "chosen file")} found in it` : "") +
    (missing.length ? `; fill in the others below (${missing.join(", ")})` : "") + ".";
}

async function onManifest() {
  const file = $("#pano-manifest").files[0];
  showError($("#upload-error"), "");
  if (!file) { state.manifest = null; noteManifest(); return; }
  try {
    state.manifest = readManifest(await file.text());
  } catch (err) {
    state.manifest = null;
    showError($("#upload-error"), `${file.name}: ${err.message}`);
    noteManifest();
    return;
  }
  // The manifest overrides the table for the files it names.
  for (const tr of $("#pano-rows tbody").rows) {
    const values = state.manifest.get(tr.dataset.file);
    if (!values) continue;
    for (const f of ROW_FIELDS) if (values[f.name]) tr.querySelector(`input[name="${f.name}"]`).value = values[f.name];
  }
  noteManifest();
}

function uploadRow(file) {
  const li = el("li", { class: "upload" });
  li.append(el("span", { class: "name", text: file.name }), el("span", { class: "state", text: "uploading…" }),
    el("span", { class: "detail" }));
  $("#upload-list").prepend(li);
  return li;
}

function setRow(li, status, detail = "") {
  li.dataset.status = status;
  li.querySelector(".state").textContent = status;
  li.querySelector(".detail").textContent = detail;
}

async function pollStatus(li, id) {
  for (;;) {
    let pano;
    try {
      pano = await api(`panoramas/${encodeURIComponent(id)}`);
    } catch (err) {
      setRow(li, "error", err.message);
      return;
    }
    setRow(li, pano.status, pano.status === "failed" ? pano.error || "failed without a reason" : "");
    if (pano.status === "ready") { loadPanoramas().catch(() => {}); return; }
    if (pano.status === "failed") return;
    await new Promise((r) => setTimeout(r, POLL_MS));
  }
}

async function onUpload(e) {
  e.preventDefault();
  const errorNode = $("#upload-error");
  showError(errorNode, "");
  const files = [...$("#pano-files").files];
  if (!files.length) { showError(errorNode, "Please choose a panorama file."); return; }
  const rows = [...$("#pano-rows tbody").rows];
  const incomplete = [];
  for (const tr of rows) {
    let missing = false;
    for (const name of ["lat", "lon"]) {
      const input = tr.querySelector(`input[name="${name}"]`);
      if (!input.value.trim()) { input.setAttribute("aria-invalid", "true"); missing = true; }
    }
    if (missing) incomplete.push(tr.dataset.file);
  }
  if (incomplete.length) {
    showError(errorNode, `Please give the latitude and longitude of ${incomplete.join(", ")}.`);
    return;
  }
  const button = $("#upload");
  button.disabled = true;
  try {
    for (const file of files) {
      const tr = rows.find((r) => r.dataset.file === file.name);
      const li = uploadRow(file);
      const form = new FormData();
      form.append("image", file, file.name);
      for (const [name, value] of Object.entries(rowValues(tr))) if (value) form.append(name, value);
      try {
        const res = await api("panoramas", { method: "POST", body: form });
        li.dataset.id = res.id;
        li.querySelector(".name").textContent = `${file.name} → ${res.id}`;
        setRow(li, res.status);
        pollStatus(li, res.id);
      } catch (err) {
        setRow(li, "rejected", err.message);
        showError(errorNode, `${file.name}: ${err.message}`);
      }
    }
  } finally {
    button.disabled = false;
  }
}

// ---------------------------------------------------------------- start

async function init() {
  const key = $("#api-key");
  key.value = localStorage.getItem(KEY_STORAGE) || "";
  key.addEventListener("input", () => localStorage.setItem(KEY_STORAGE, key.value.trim()));
  initTabs();
  initDropZone();
  $("#locate-form").addEventListener("submit", onLocate);
  $("#upload-form").addEventListener("submit", onUpload);
  $("#pano-files").addEventListener("change", renderRows);
  $("#pano-manifest").addEventListener("change", onManifest);
  // A server without the page settings (or one that cannot answer) just gets no base layer.
  const config = await api("page-config").catch(() => ({}));
  initMap(config || {});
  try {
    await loadPanoramas();
  } catch (err) {
    $("#map-caption").textContent = `Cannot load panoramas: ${err.message}`;
  }
  setInterval(() => refreshIfChanged().catch(() => {}), REFRESH_MS);
}

document.addEventListener("DOMContentLoaded", init);
