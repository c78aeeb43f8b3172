// panoloc web page: locate a photo, see all panoramas on a local map, upload panoramas.
// Plain JS, no dependencies: talks to the JSON API of the same server (relative URLs).
"use strict";

const $ = (sel) => document.querySelector(sel);
const SVG_NS = "http://www.w3.org/2000/svg";
const KEY_STORAGE = "panoloc.apiKey";
const VIEW_WIDTH_PX = 480;
const POLL_MS = 1000;

const state = { panoramas: [], results: [], queryUrl: null, queryFile: null };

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

async function loadPanoramas() {
  const items = [];
  for (let offset = 0; ; offset += 500) {
    const page = await api(`panoramas?status=ready&limit=500&offset=${offset}`);
    items.push(...page.items);
    if (!page.items.length || items.length >= page.total) break;
  }
  state.panoramas = items;
  drawMap();
}

// Equirectangular projection over the data's bounding box: x = lon * cos(mid lat), y = -lat.
function makeProjection(points, widthPx, heightPx, marginPx) {
  const lats = points.map((p) => p.lat), lons = points.map((p) => p.lon);
  const midLat = (Math.min(...lats) + Math.max(...lats)) / 2;
  const k = Math.cos((midLat * Math.PI) / 180);
  const xs = lons.map((l) => l * k), ys = lats.map((l) => -l);
  let [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  const minSpan = 0.0005; // ~50 m, so a single panorama sits in the middle
  if (x1 - x0 < minSpan) { const c = (x0 + x1) / 2; x0 = c - minSpan / 2; x1 = c + minSpan / 2; }
  if (y1 - y0 < minSpan) { const c = (y0 + y1) / 2; y0 = c - minSpan / 2; y1 = c + minSpan / 2; }
  const scale = Math.min((widthPx - 2 * marginPx) / (x1 - x0), (heightPx - 2 * marginPx) / (y1 - y0));
  const ox = (widthPx - scale * (x1 - x0)) / 2, oy = (heightPx - scale * (y1 - y0)) / 2;
  return (lat, lon) => [ox + (lon * k - x0) * scale, oy + (-lat - y0) * scale];
}

function drawMap() {
  const svg = $("#map");
  const [w, h, margin] = [400, 300, 24];
  for (const node of [...svg.children]) if (node.tagName !== "title") node.remove();
  const pts = [...state.panoramas, ...state.results];
  const caption = $("#map-caption");
  if (!pts.length) {
    caption.textContent = "No panoramas indexed yet: add some on the Upload tab.";
    return;
  }
  const project = makeProjection(pts, w, h, margin);
  svg.append(el("svg:rect", { x: 0, y: 0, width: w, height: h, class: "map-bg" }));
  const dots = el("svg:g", { class: "dots" });
  for (const p of state.panoramas) {
    const [x, y] = project(p.lat, p.lon);
    const dot = el("svg:circle", { cx: x, cy: y, r: 3.5, class: "pano", "data-id": p.id });
    const label = p.external_id ? `${p.id} (${p.external_id})` : p.id;
    dot.append(el("svg:title", { text: `${label}\n${fmt(p.lat, 6)}, ${fmt(p.lon, 6)}` }));
    dots.append(dot);
  }
  svg.append(dots);
  const hits = el("svg:g", { class: "hits" });
  state.results.forEach((r, i) => {
    const [x, y] = project(r.lat, r.lon);
    if (i === 0) {
      hits.append(el("svg:path", {
        d: "M0,-30 L6,-16 L-6,-16 Z M-1.5,-16 L1.5,-16 L1.5,-9 L-1.5,-9 Z", class: "hit-arrow",
        transform: `translate(${x},${y}) rotate(${r.heading_deg})`,
      }));
    }
    const g = el("svg:g", { class: i === 0 ? "hit top" : "hit", "data-id": r.panorama_id });
    const c = el("svg:circle", { cx: x, cy: y, r: 8, class: "hit-dot" });
    c.append(el("svg:title", { text: `#${i + 1} ${r.panorama_id} score ${fmt(r.score, 3)}` }));
    g.append(c, el("svg:text", { x, y: y + 3.5, "text-anchor": "middle", text: String(i + 1) }));
    hits.append(g);
  });
  svg.append(hits);
  const n = state.panoramas.length;
  caption.textContent = `${n} indexed panorama${n === 1 ? "" : "s"}` +
    (state.results.length ? `; numbered: the results, arrow: heading of the best` : "");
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
        el("img", {
          class: "view", src: viewSrc(r.view_url), loading: "lazy",
          alt: `View from panorama ${r.panorama_id} at heading ${fmt(r.heading_deg, 0)}°`,
        })),
      el("div", { class: "facts" },
        el("h2", { class: "pano-id", text: title }),
        el("dl", {},
          el("dt", { text: "score" }), el("dd", { class: "score", text: fmt(r.score, 3) }),
          el("dt", { text: "confidence" }), el("dd", { class: "confidence", text: fmt(r.confidence, 3) }),
          el("dt", { text: "position" }), el("dd", { class: "latlon", text: `${fmt(r.lat, 6)}, ${fmt(r.lon, 6)}` }),
          el("dt", { text: "heading" }),
          el("dd", { class: "heading" }, compass(r.heading_deg), ` ${fmt(r.heading_deg, 1)}° · FOV ${fmt(r.fov_deg, 0)}°`),
          ...(members.length ? [el("dt", { text: "same spot" }), el("dd", { class: "members", text: members.join(", ") })] : []))));
    list.append(li);
  });
  const t = data.timings_ms || {};
  $("#timings").textContent = `decode ${fmt(t.decode, 0)} ms · CNN ${fmt(t.cnn, 0)} ms · ` +
    `search ${fmt(t.search, 0)} ms · total ${fmt(t.total, 0)} ms · model ${data.model || "?"}`;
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
    renderResults(data);
    status.textContent = data.results.length
      ? `${data.results.length} result${data.results.length === 1 ? "" : "s"}, best first.`
      : "No results: the database has no ready panoramas yet.";
    drawMap();
  } catch (err) {
    status.textContent = "";
    showError(errorNode, err.message);
  } finally {
    button.disabled = false;
  }
}

// ---------------------------------------------------------------- upload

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
  const lat = $("#pano-lat").value.trim(), lon = $("#pano-lon").value.trim();
  const missing = [!files.length && "a panorama file", !lat && "latitude", !lon && "longitude"].filter(Boolean);
  if (missing.length) { showError(errorNode, `Please give ${missing.join(", ")}.`); return; }
  const optional = { heading_deg: "#pano-heading", captured_at: "#pano-captured", external_id: "#pano-external" };
  const button = $("#upload");
  button.disabled = true;
  try {
    for (const file of files) {
      const li = uploadRow(file);
      const form = new FormData();
      form.append("image", file, file.name);
      form.append("lat", lat);
      form.append("lon", lon);
      for (const [name, sel] of Object.entries(optional)) {
        const v = $(sel).value.trim();
        if (v) form.append(name, v);
      }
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

function init() {
  const key = $("#api-key");
  key.value = localStorage.getItem(KEY_STORAGE) || "";
  key.addEventListener("input", () => localStorage.setItem(KEY_STORAGE, key.value.trim()));
  initTabs();
  initDropZone();
  $("#locate-form").addEventListener("submit", onLocate);
  $("#upload-form").addEventListener("submit", onUpload);
  loadPanoramas().catch((err) => { $("#map-caption").textContent = `Cannot load panoramas: ${err.message}`; });
}

document.addEventListener("DOMContentLoaded", init);
