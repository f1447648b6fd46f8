// The operator's view: one feeder's map, voltage profile, answer and violations.
// Plain JavaScript, no build step, nothing from the internet. The page polls
// /ui/api/feeders/{feeder}/latest?after=<seq> every config.poll_ms (fetch, so the bearer
// token goes with it as with every API call) and redraws when a newer estimate arrives.
"use strict";

const CONFIG = JSON.parse(document.getElementById("config").textContent);
const PHASES = ["a", "b", "c"];
const PHASE_STYLE = {a: {color: "#0b7285", dash: ""}, b: {color: "#d9480f", dash: "7 3"},
                     c: {color: "#6741d9", dash: "2 2.5"}};
const Z90 = 1.645;  // two-sided 90 % band
// cividis: lightness rises monotonically, so the scale reads in grey and for colour-blind eyes
const CIVIDIS = ["#00224e", "#123570", "#3b496c", "#575d6d", "#707173", "#8a8779", "#a69d75",
                 "#c4b56c", "#fee838"];
const NO_VALUE = "#ced4da";
const SVGNS = "http://www.w3.org/2000/svg";
const $ = (id) => document.getElementById(id);

const state = {
  feeder: null, view: null, est: null, meta: null, seq: 0, gen: 0,
  vmin: CONFIG.vmin_pu, vmax: CONFIG.vmax_pu,
  token: sessionStorage.getItem("dsse-token") || "",
  circles: [], classes: [], index: new Map(), profileSize: null, byBus: new Map(), lowest: [], highest: [], box: null, home: null, r: 1,
  sort: {key: "vm", dir: 1}, selected: -1,
};

// ---- API ----------------------------------------------------------------------------
async function api(path, options = {}) {
  for (let attempt = 0; attempt < 3; attempt++) {
    if (CONFIG.token_required && !state.token) await askToken();
    const headers = Object.assign({}, options.headers || {});
    if (state.token) headers.Authorization = "Bearer " + state.token;
    const response = await fetch(path, Object.assign({}, options, {headers, cache: "no-store"}));
    if (response.status !== 401) return response;
    state.token = "";
    sessionStorage.removeItem("dsse-token");
    CONFIG.token_required = true;
    $("token-why").textContent = "The server refused the token. Enter the right one.";
  }
  throw new Error("the server refused the token");
}

let tokenWaiters = null;
function askToken() {
  if (tokenWaiters) return tokenWaiters;
  tokenWaiters = new Promise((resolve) => {
    const dialog = $("token-dialog");
    const done = () => {
      const value = $("token-input").value.trim();
      if (!value) { dialog.showModal(); return; }
      state.token = value;
      sessionStorage.setItem("dsse-token", value);
      dialog.removeEventListener("close", done);
      tokenWaiters = null;
      resolve();
    };
    dialog.addEventListener("close", done);
    dialog.showModal();
    $("token-input").focus();
  });
  return tokenWaiters;
}

async function errorText(response) {
  try {
    const doc = await response.json();
    const e = doc.error || {};
    const details = (e.details || []).slice(0, 5).join("; ");
    return `${response.status} ${e.code || ""}: ${e.message || ""}${details ? " (" + details + ")" : ""}`;
  } catch (_) {
    return `${response.status} ${response.statusText}`;
  }
}

function notify(text, kind = "") {
  const n = $("notice");
  n.textContent = text;
  n.className = "notice " + kind;
  n.hidden = !text;
}

function setStatus(text, kind = "") {
  const s = $("status");
  s.textContent = text;
  s.className = "status " + kind;
}

// ---- start --------------------------------------------------------------------------
async function start() {
  const q = new URLSearchParams(location.search);
  const lo = parseFloat(q.get("vmin")), hi = parseFloat(q.get("vmax"));
  if (isFinite(lo) && isFinite(hi) && lo < hi) { state.vmin = lo; state.vmax = hi; }
  $("vmin").value = state.vmin;
  $("vmax").value = state.vmax;
  $("token-button").hidden = !CONFIG.token_required;
  wireControls();
  const response = await api("/v1/feeders");
  if (!response.ok) { setStatus("feeders: " + await errorText(response), "error"); return; }
  const feeders = (await response.json()).feeders;
  const select = $("feeder");
  select.innerHTML = "";
  for (const f of feeders) {
    const option = document.createElement("option");
    option.value = f.name;
    option.textContent = f.available ? f.name : `${f.name} (unavailable)`;
    option.disabled = !f.available;
    select.appendChild(option);
  }
  const query = new URLSearchParams(location.search);
  const wanted = query.get("feeder");
  const usable = feeders.filter((f) => f.available).map((f) => f.name);
  if (!usable.length) { setStatus("no feeder can be estimated", "error"); return; }
  select.value = usable.includes(wanted) ? wanted : usable[0];
  await loadFeeder(select.value);
}

async function loadFeeder(name) {
  const gen = ++state.gen;
  state.feeder = name; state.seq = 0; state.est = null; state.meta = null; state.selected = -1;
  const url = new URL(location.href);
  url.searchParams.set("feeder", name);
  history.replaceState(null, "", url);
  setStatus(`loading ${name}…`);
  const first = api(`/ui/api/feeders/${encodeURIComponent(name)}/latest?after=0`);
  first.catch(() => null);  // its failure is the poll's to report
  const response = await api(`/ui/api/feeders/${encodeURIComponent(name)}/view`);
  if (!response.ok) { setStatus("feeder: " + await errorText(response), "error"); return; }
  const view = await response.json();
  if (gen !== state.gen) return;
  performance.mark("dsse-view-fetched");
  state.view = view;
  drawMap();
  performance.mark("dsse-map-drawn");
  drawFacts();
  drawViolations();
  drawProfile();
  document.body.dataset.feeder = name;
  poll(gen, first);
}

const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

async function poll(gen, first) {
  while (gen === state.gen) {
    if (document.hidden && !first) { await sleep(1000); continue; }  // a background tab rests
    try {
      const response = first ? await first : await api(
        `/ui/api/feeders/${encodeURIComponent(state.feeder)}/latest?after=${state.seq}`);
      first = null;
      if (gen !== state.gen) return;
      if (response.status === 200) {
        const doc = await response.json();
        if (gen !== state.gen) return;
        performance.mark("dsse-estimate-fetched");
        state.seq = doc.seq;
        show(doc.estimate, {source: "live", seq: doc.seq, received: doc.received_unix_s * 1000});
      } else if (response.status !== 204) {
        setStatus("live updates: " + await errorText(response), "error");
        await sleep(2000);
        continue;
      }
      setLive();
    } catch (err) {
      setStatus("live updates: " + err.message, "error");
      await sleep(2000);
      continue;
    }
    await sleep(CONFIG.poll_ms);
  }
}

function setLive() {
  const m = state.meta;
  const when = m && m.received ? new Date(m.received).toLocaleTimeString() : null;
  setStatus(`${state.feeder} · live (polling every ${CONFIG.poll_ms} ms)` +
            (when ? ` · estimate #${m.seq} at ${when}` : " · waiting for an estimate"), "live");
}

// ---- controls -----------------------------------------------------------------------
function wireControls() {
  $("feeder").addEventListener("change", (e) => loadFeeder(e.target.value));
  const limits = () => {
    const lo = parseFloat($("vmin").value), hi = parseFloat($("vmax").value);
    const ok = isFinite(lo) && isFinite(hi) && lo < hi;
    $("vmin").setCustomValidity(ok ? "" : "min must be below max");
    if (!ok) return;
    state.vmin = lo; state.vmax = hi;
    recolour(); drawLegend(); drawViolations(); drawProfile(); drawFacts();
  };
  $("vmin").addEventListener("input", limits);
  $("vmax").addEventListener("input", limits);
  $("file").addEventListener("change", () => { $("post").disabled = !$("file").files.length; });
  $("post").addEventListener("click", postSnapshot);
  $("token-button").addEventListener("click", async () => {
    $("token-why").textContent = "Enter the bearer token for this server's API.";
    state.token = ""; await askToken(); loadFeeder(state.feeder);
  });
  $("token-form").addEventListener("submit", () => {});
  for (const b of document.querySelectorAll("#viol-table th button")) {
    b.addEventListener("click", () => {
      const key = b.dataset.key;
      state.sort = {key, dir: state.sort.key === key ? -state.sort.dir : 1};
      drawViolations();
    });
  }
  const tbody = document.querySelector("#viol-table tbody");
  tbody.addEventListener("click", (e) => {
    const tr = e.target.closest("tr[data-bus]");
    if (tr) selectBus(tr.dataset.bus, true);
  });
  tbody.addEventListener("keydown", (e) => {
    const tr = e.target.closest("tr[data-bus]");
    if (!tr) return;
    if (e.key === "Enter" || e.key === " ") { e.preventDefault(); selectBus(tr.dataset.bus, true); }
    if (e.key === "ArrowDown" && tr.nextElementSibling) { e.preventDefault(); tr.nextElementSibling.focus(); }
    if (e.key === "ArrowUp" && tr.previousElementSibling) { e.preventDefault(); tr.previousElementSibling.focus(); }
  });
  $("bus-search").addEventListener("focus", () => {
    const list = $("bus-list");
    if (state.view && !list.children.length) {
      list.innerHTML = state.view.buses.map((b) => `<option value="${esc(b)}">`).join("");
    }
  });
  $("bus-search").addEventListener("keydown", (e) => {
    if (e.key === "Enter") { e.preventDefault(); selectBus(e.target.value.trim(), true); }
  });
  $("bus-search").addEventListener("change", (e) => selectBus(e.target.value.trim(), true));
  wireMapNavigation();
}

async function postSnapshot() {
  const file = $("file").files[0];
  if (!file || !state.feeder) return;
  const method = $("method").value;
  notify(`estimating ${file.name} (${method})…`);
  try {
    const body = await file.text();
    const response = await api(
      `/v1/feeders/${encodeURIComponent(state.feeder)}/estimate?method=${method}`,
      {method: "POST", headers: {"Content-Type": "application/json"}, body});
    if (!response.ok) { notify(`${file.name}: ` + await errorText(response), "error"); return; }
    const answer = await response.json();
    show(answer, {source: `file ${file.name}`, received: Date.now(), seq: state.seq});
    notify(`${file.name}: estimated by ${answer.method_used}`);
  } catch (err) {
    notify(`${file.name}: ${err.message}`, "error");
  }
}

// ---- the estimate -------------------------------------------------------------------
function show(est, meta) {
  state.est = est; state.meta = meta;
  const byBus = new Map();
  for (const v of est.voltages) {
    let list = byBus.get(v.bus);
    if (!list) { list = []; byBus.set(v.bus, list); }
    list.push(v);
  }
  state.byBus = byBus;
  // a bus's value: its lowest phase magnitude (phases a, b, c; a neutral node is no phase)
  state.lowest = []; state.highest = [];
  for (const b of state.view.buses) {
    let low = null, high = null;
    for (const v of byBus.get(b) || []) {
      if (!PHASES.includes(v.phase) || v.vm_pu === null) continue;
      if (low === null || v.vm_pu < low) low = v.vm_pu;
      if (high === null || v.vm_pu > high) high = v.vm_pu;
    }
    state.lowest.push(low); state.highest.push(high);
  }
  state.circles.forEach((c, i) => {
    const low = state.lowest[i];
    if (low === null) c.removeAttribute("data-vm-pu");
    else c.setAttribute("data-vm-pu", String(low));
  });
  recolour();
  drawFacts();
  drawViolations();
  drawProfile();
  document.body.dataset.seq = String(meta.seq || 0);
  performance.mark("dsse-estimate-shown");
  if (!document.body.dataset.renderedMs) {  // the first estimate on screen: after its paint
    requestAnimationFrame(() => requestAnimationFrame(() => {
      document.body.dataset.renderedMs = performance.now().toFixed(0);
    }));
  }
}

function colourAt(t) {
  t = Math.max(0, Math.min(1, t)) * (CIVIDIS.length - 1);
  const k = Math.min(Math.floor(t), CIVIDIS.length - 2), f = t - k;
  const a = hex(CIVIDIS[k]), b = hex(CIVIDIS[k + 1]);
  return `rgb(${a.map((x, i) => Math.round(x + (b[i] - x) * f)).join(",")})`;
}
const hex = (h) => [1, 3, 5].map((i) => parseInt(h.slice(i, i + 2), 16));

// a bus is ringed when any of its phases is outside the limits
function busOutside(i) {
  const low = state.lowest[i], high = state.highest[i];
  return low !== null && (low < state.vmin || high > state.vmax);
}

// the scale in LEVELS classes (q0 .. q{LEVELS-1}): elements of one class share their style,
// which keeps a recolouring of thousands of buses cheap
const LEVELS = 48;
(function colourClasses() {
  const rules = [];
  for (let k = 0; k < LEVELS; k++) {
    rules.push(`#map circle.q${k}{fill:${colourAt(k / (LEVELS - 1))}}`);
  }
  const style = document.createElement("style");
  style.textContent = rules.join("\n");
  document.head.appendChild(style);
})();

function level(vm) {
  const t = (vm - state.vmin) / (state.vmax - state.vmin);
  return Math.round(Math.max(0, Math.min(1, t)) * (LEVELS - 1));
}

function recolour() {
  const shown = !!state.est, circles = state.circles, was = state.classes;
  for (let i = 0; i < circles.length; i++) {
    const low = shown ? state.lowest[i] : null;
    const cls = low === null ? "bus" : busOutside(i) ? `bus q${level(low)} out` : `bus q${level(low)}`;
    if (was[i] !== cls) { circles[i].setAttribute("class", cls); was[i] = cls; }
  }
}

// ---- map ----------------------------------------------------------------------------
function drawMap() {
  const v = state.view, n = v.buses.length;
  const X = v.x, Y = v.y.map((y) => -y);  // north up
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  for (let i = 0; i < n; i++) {
    if (X[i] < x0) x0 = X[i]; if (X[i] > x1) x1 = X[i];
    if (Y[i] < y0) y0 = Y[i]; if (Y[i] > y1) y1 = Y[i];
  }
  const extent = Math.max(x1 - x0, y1 - y0) || 1;
  const seg = v.edges.map(([i, j]) => Math.hypot(X[i] - X[j], Y[i] - Y[j])).filter((d) => d > 0)
    .sort((a, b) => a - b);
  const median = seg.length ? seg[Math.floor(seg.length / 2)] : extent / Math.sqrt(n || 1);
  const r = Math.min(Math.max(median * 0.22, extent * 0.0025), extent * 0.012);
  state.r = r;
  const pad = extent * 0.04 + r * 3;
  state.home = {x: x0 - pad, y: y0 - pad, w: x1 - x0 + 2 * pad, h: y1 - y0 + 2 * pad};
  state.box = Object.assign({}, state.home);
  state.X = X; state.Y = Y;
  const paths = {line: [], transformer: [], switch: []};
  for (const [i, j, kind] of v.edges) {
    const key = kind === "transformer" ? "transformer" : kind === "switch" ? "switch" : "line";
    paths[key].push(`M${X[i]} ${Y[i]}L${X[j]} ${Y[j]}`);
  }
  const index = new Map(v.buses.map((b, i) => [b, i]));
  state.index = index;
  const parts = [
    `<path class="edges" d="${paths.line.join("")}"/>`,
    `<path class="edges-xfmr" d="${paths.transformer.join("")}"/>`,
    `<path class="edges-switch" d="${paths.switch.join("")}"/>`,
  ];
  const open = v.open_switches.map((s) => {
    const i = index.get(s.bus1), j = index.get(s.bus2);
    return `M${X[i]} ${Y[i]}L${X[j]} ${Y[j]}`;
  });
  parts.push(`<path class="open-switch" d="${open.join("")}"/>`);
  const circles = new Array(n);
  for (let i = 0; i < n; i++) {
    circles[i] = `<circle class="bus" data-bus="${esc(v.buses[i])}" cx="${X[i]}" cy="${Y[i]}" r="${r}"/>`;
  }
  parts.push(`<g class="buses">${circles.join("")}</g>`);
  const marks = [];
  const src = index.get(v.source_bus);
  if (src !== undefined) marks.push(`<circle class="mark" cx="${X[src]}" cy="${Y[src]}" r="${r * 2.3}"/>`);
  for (const i of v.pmus) {
    const s = r * 1.7;
    marks.push(`<rect class="mark" x="${X[i] - s}" y="${Y[i] - s}" width="${2 * s}" height="${2 * s}"/>`);
  }
  for (const reg of v.regulators) {
    const i = index.get(reg.bus), s = r * 1.3, cx = X[i] + r * 1.9, cy = Y[i] - r * 1.9;
    marks.push(`<path class="mark mark-reg" d="M${cx} ${cy - s}L${cx + s} ${cy + s * 0.8}L${cx - s} ${cy + s * 0.8}Z"/>`);
  }
  for (const cap of v.capacitors) {
    const i = index.get(cap.bus), s = r * 1.1, cx = X[i] - r * 2.0, cy = Y[i] + r * 1.8;
    marks.push(`<path class="mark" d="M${cx - s} ${cy - s * 0.35}h${2 * s}M${cx - s} ${cy + s * 0.35}h${2 * s}M${cx} ${cy - s}v${s * 0.65}M${cx} ${cy + s * 0.35}v${s * 0.65}"/>`);
  }
  parts.push(`<g class="marks">${marks.join("")}</g>`);
  if (n <= 150) {  // small feeders: every bus named
    const fs = r * 1.9;
    const labels = v.buses.map((b, i) =>
      `<text class="label" x="${X[i] + r * 1.2}" y="${Y[i] - r * 1.1}" style="font-size:${fs}px;stroke-width:${fs * 0.3}px">${esc(b)}</text>`);
    parts.push(`<g class="labels">${labels.join("")}</g>`);
  }
  const svg = $("map");
  svg.style.setProperty("--ring", `${r * 0.16}px`);  // in the map's units: rings scale with zoom
  svg.classList.toggle("big", n > 2000);  // thousands of shapes: paint them without anti-aliasing
  svg.innerHTML = parts.join("");
  state.circles = Array.from(svg.querySelectorAll("circle.bus"));
  state.classes = new Array(n).fill("bus");
  setBox();
  const placed = {coordinates: "bus coordinates from the feeder", computed: "layout computed (no bus coordinates)",
                  mixed: "bus coordinates, missing ones placed beside their neighbours"}[v.placed] || "";
  $("map-note").textContent = `${n.toLocaleString()} buses · ${placed}`;
  $("bus-list").innerHTML = "";  // filled when the search box is first used
  drawLegend();
}

function esc(s) {
  return String(s).replace(/[&<>"']/g, (c) => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c]));
}

function setBox() {
  const b = state.box;
  $("map").setAttribute("viewBox", `${b.x} ${b.y} ${b.w} ${b.h}`);
}

function zoom(factor, cx, cy) {
  const b = state.box;
  if (cx === undefined) { cx = b.x + b.w / 2; cy = b.y + b.h / 2; }
  const w = Math.min(Math.max(b.w * factor, state.home.w / 400), state.home.w * 4);
  const h = b.h * (w / b.w);
  state.box = {x: cx - (cx - b.x) * (w / b.w), y: cy - (cy - b.y) * (h / b.h), w, h};
  setBox();
}

function svgPoint(evt) {
  const svg = $("map"), pt = svg.createSVGPoint();
  pt.x = evt.clientX; pt.y = evt.clientY;
  return pt.matrixTransform(svg.getScreenCTM().inverse());
}

function wireMapNavigation() {
  const wrap = $("map-wrap"), svg = $("map");
  wrap.addEventListener("wheel", (e) => {
    e.preventDefault();
    const p = svgPoint(e);
    zoom(e.deltaY > 0 ? 1.2 : 1 / 1.2, p.x, p.y);
  }, {passive: false});
  let drag = null;
  wrap.addEventListener("pointerdown", (e) => {
    drag = {x: e.clientX, y: e.clientY, box: Object.assign({}, state.box), moved: false};
  });
  window.addEventListener("pointermove", (e) => {
    if (!drag) return;
    const rect = svg.getBoundingClientRect();
    const k = Math.max(drag.box.w / rect.width, drag.box.h / rect.height);
    const dx = (e.clientX - drag.x) * k, dy = (e.clientY - drag.y) * k;
    if (Math.abs(dx) + Math.abs(dy) > 0) drag.moved = true;
    state.box = Object.assign({}, drag.box, {x: drag.box.x - dx, y: drag.box.y - dy});
    setBox();
  });
  window.addEventListener("pointerup", () => { drag = null; });
  wrap.addEventListener("keydown", (e) => {
    const b = state.box, step = 0.1;
    const moves = {ArrowLeft: [-b.w * step, 0], ArrowRight: [b.w * step, 0],
                   ArrowUp: [0, -b.h * step], ArrowDown: [0, b.h * step]};
    if (moves[e.key]) {
      e.preventDefault();
      state.box = Object.assign({}, b, {x: b.x + moves[e.key][0], y: b.y + moves[e.key][1]});
      setBox();
    } else if (e.key === "+" || e.key === "=") { zoom(1 / 1.25); }
    else if (e.key === "-") { zoom(1.25); }
    else if (e.key === "0") { state.box = Object.assign({}, state.home); setBox(); }
    else if (e.key === "Escape") { hideTooltip(); }
  });
  $("zoom-in").addEventListener("click", () => zoom(1 / 1.25));
  $("zoom-out").addEventListener("click", () => zoom(1.25));
  $("zoom-reset").addEventListener("click", () => { state.box = Object.assign({}, state.home); setBox(); });
  svg.addEventListener("mouseover", (e) => {
    const c = e.target.closest("circle.bus");
    if (c) showTooltip(state.index.get(c.dataset.bus), e.clientX, e.clientY);
  });
  svg.addEventListener("mousemove", (e) => {
    if (!$("tooltip").hidden && e.target.closest("circle.bus")) placeTooltip(e.clientX, e.clientY);
  });
  svg.addEventListener("mouseout", (e) => {
    if (e.target.closest("circle.bus") && state.selected < 0) hideTooltip();
  });
  svg.addEventListener("click", (e) => {
    const c = e.target.closest("circle.bus");
    if (c && !(drag && drag.moved)) selectBus(c.dataset.bus, false);
  });
}

function selectBus(name, centre) {
  const v = state.view;
  if (!v) return;
  const i = state.index.has(name) ? state.index.get(name) : -1;
  if (i < 0) { setStatus(`no bus ${name} on ${state.feeder}`, "error"); return; }
  if (state.selected >= 0 && state.circles[state.selected]) state.circles[state.selected].classList.remove("sel");
  state.selected = i;
  const c = state.circles[i];
  c.classList.add("sel");
  state.classes[i] = null;  // the next recolouring rewrites its class (and drops "sel")
  if (centre) {
    const b = state.box;
    const inside = state.X[i] > b.x && state.X[i] < b.x + b.w && state.Y[i] > b.y && state.Y[i] < b.y + b.h;
    if (!inside) { state.box = Object.assign({}, b, {x: state.X[i] - b.w / 2, y: state.Y[i] - b.h / 2}); setBox(); }
  }
  const rect = c.getBoundingClientRect();
  showTooltip(i, rect.right, rect.bottom);
}

function showTooltip(i, x, y) {
  const v = state.view, bus = v.buses[i];
  const tags = [];
  if (bus === v.source_bus) tags.push("source");
  if (v.pmus.includes(i)) tags.push("PMU");
  for (const r of v.regulators) if (r.bus === bus) tags.push("regulator " + r.name);
  for (const c of v.capacitors) if (c.bus === bus) tags.push(c.name);
  const d = v.distance[i];
  const rows = (state.byBus.get(bus) || []).map((n) =>
    `<tr><th>${esc(n.phase)}</th><td class="num">${fmt(n.vm_pu, 4)}</td><td class="num">${fmt(n.sigma_vm_pu, 4)}</td>` +
    `<td class="num">${fmt(n.va_deg, 2)}</td><td class="num">${fmt(n.sigma_va_deg, 3)}</td></tr>`).join("");
  const low = state.est ? state.lowest[i] : null;
  const high = state.est ? state.highest[i] : null;
  const verdict = low === null ? "" : low < state.vmin ? " · below min" : high > state.vmax ? " · a phase above max" : " · within limits";
  $("tooltip").innerHTML =
    `<h3>Bus ${esc(bus)}${tags.map((t) => `<span class="tag">${esc(t)}</span>`).join("")}</h3>` +
    `<div>${d === null ? "not connected to the source" : `${fmt(d, v.distance_unit === "km" ? 3 : 0)} ${v.distance_unit} from the source`}` +
    ` · phases ${esc((v.phases[i] || []).join(""))}</div>` +
    (state.est ? `<table><thead><tr><th>ph</th><th>vm (p.u.)</th><th>σ vm</th><th>va (°)</th><th>σ va</th></tr></thead><tbody>${rows}</tbody></table>` +
      `<div>lowest ${fmt(low, 4)} p.u.${verdict}</div>` : "<div>no estimate yet</div>");
  $("tooltip").hidden = false;
  placeTooltip(x, y);
}

function placeTooltip(x, y) {
  const t = $("tooltip");
  const w = t.offsetWidth, h = t.offsetHeight;
  // beside the pointer, on the side with room (above and to the left in the lower right)
  const left = x + 14 + w > window.innerWidth - 6 || x > window.innerWidth * 0.55 ? x - w - 14 : x + 14;
  const top = y + 14 + h > window.innerHeight - 6 || y > window.innerHeight * 0.5 ? y - h - 14 : y + 14;
  t.style.left = Math.max(6, left) + "px";
  t.style.top = Math.max(6, top) + "px";
}

function hideTooltip() { $("tooltip").hidden = true; }

function fmt(x, digits) {
  return x === null || x === undefined ? "—" : Number(x).toFixed(digits);
}

function drawLegend() {
  const w = 190, stops = CIVIDIS.map((c, k) => `<stop offset="${k / (CIVIDIS.length - 1)}" stop-color="${c}"/>`).join("");
  const mid = (state.vmin + state.vmax) / 2;
  $("legend").innerHTML =
    `<div class="scale"><span>bus colour: lowest phase vm (p.u.)</span>` +
    `<svg class="bar" width="${w + 44}" height="30" aria-hidden="true"><defs><linearGradient id="lg">${stops}</linearGradient></defs>` +
    `<rect x="22" y="2" width="${w}" height="12" fill="url(#lg)" stroke="#495057" stroke-width=".6"/>` +
    `<g font-size="11" text-anchor="middle" fill="#343a40"><text x="22" y="27">≤${state.vmin.toFixed(3)}</text>` +
    `<text x="${22 + w / 2}" y="27">${mid.toFixed(3)}</text><text x="${22 + w}" y="27">≥${state.vmax.toFixed(3)}</text></g></svg></div>` +
    `<ul>` +
    `<li>${sym('<circle cx="8" cy="8" r="5" fill="#707173" stroke="#000" stroke-width="2.6"/>')} a phase outside the limits</li>` +
    `<li>${sym(`<circle cx="8" cy="8" r="5" fill="${NO_VALUE}" stroke="#343a40"/>`)} no estimate</li>` +
    `<li>${sym('<rect x="2" y="2" width="12" height="12" fill="none" stroke="#111" stroke-width="1.6"/>')} PMU</li>` +
    `<li>${sym('<circle cx="8" cy="8" r="6.5" fill="none" stroke="#111" stroke-width="1.6"/>')} source</li>` +
    `<li>${sym('<path d="M8 2L14 13H2Z" fill="#fff" stroke="#111" stroke-width="1.5"/>')} regulator</li>` +
    `<li>${sym('<path d="M2 6h12M2 10h12M8 1v5M8 10v5" stroke="#111" stroke-width="1.5"/>')} capacitor</li>` +
    `<li>${sym('<path d="M1 8h14" stroke="#495057" stroke-width="3"/>')} transformer</li>` +
    `<li>${sym('<path d="M1 8h14" stroke="#c92a2a" stroke-width="2" stroke-dasharray="4 3"/>')} open switch</li>` +
    `</ul>`;
}
const sym = (body) => `<svg width="16" height="16" aria-hidden="true">${body}</svg>`;

// ---- facts --------------------------------------------------------------------------
function drawFacts() {
  const e = state.est, dl = $("facts");
  if (!e) {
    dl.innerHTML = `<dt>estimate</dt><dd>none yet for ${esc(state.feeder || "")}: post a snapshot (here or to the API)</dd>`;
    return;
  }
  const m = state.meta || {};
  const list = (items, empty) => items && items.length
    ? `<details><summary>${items.length}</summary><ul>${items.map((x) => `<li>${esc(x)}</li>`).join("")}</ul></details>`
    : empty;
  const wls = e.wls;
  const chi = wls ? `J = ${fmt(wls.objective, 2)} ${wls.chi2_passed ? "≤" : ">"} ${fmt(wls.chi2_threshold, 2)} (${wls.chi2_passed ? "passed" : "failed"}), ${wls.iterations} iterations` : "WLS did not run";
  const out = countOutside();
  const rows = [
    ["method used", `<strong>${esc(e.method_used)}</strong>`],
    ["reason", esc(e.reason || "—")],
    ["observable", e.observable === null || e.observable === undefined ? "not checked" : e.observable ? "yes" : "no"],
    ["chi-square", chi],
    ["bad data removed", wls ? list(wls.bad_data_removed, "none") : "—"],
  ];
  if (Array.isArray(e.warnings)) {
    rows.push(["warnings", e.warnings.length
      ? `<span class="warn">${e.warnings.length}</span><ul>${e.warnings.map((w) => `<li class="warn">${esc(typeof w === "string" ? w : JSON.stringify(w))}</li>`).join("")}</ul>`
      : "none"]);
  }
  rows.push(
    ["imputed inputs", list(e.imputed, "none")],
    ["ignored", list(e.ignored, "none")],
    ["elapsed", `${fmt(e.elapsed_ms, 2)} ms`],
    ["model version", e.model ? esc(`${e.model.version} (${e.model.arch || "?"}, scenario ${e.model.scenario ?? "?"})`) : "none"],
    ["outside limits", `${out} node(s) outside [${state.vmin}, ${state.vmax}] p.u.`],
    ["received", `${esc(m.source || "")}${m.seq ? ` #${m.seq}` : ""}${m.received ? " at " + new Date(m.received).toLocaleTimeString() : ""}`],
  );
  dl.innerHTML = rows.map(([k, v]) => `<dt>${k}</dt><dd data-fact="${k}">${v}</dd>`).join("");
}

// ---- violations ---------------------------------------------------------------------
function violations() {
  if (!state.est) return [];
  const out = [];
  for (const v of state.est.voltages) {
    if (!PHASES.includes(v.phase) || v.vm_pu === null) continue;
    if (v.vm_pu < state.vmin || v.vm_pu > state.vmax) {
      out.push({bus: v.bus, phase: v.phase, vm: v.vm_pu,
                band: v.sigma_vm_pu === null ? null : Z90 * v.sigma_vm_pu,
                by: v.vm_pu < state.vmin ? v.vm_pu - state.vmin : v.vm_pu - state.vmax});
    }
  }
  return out;
}
function countOutside() { return violations().length; }

function drawViolations() {
  const rows = violations();
  const {key, dir} = state.sort;
  const num = (x) => (x === null ? Infinity : x);
  rows.sort((p, q) => {
    const a = p[key], b = q[key];
    const c = typeof a === "string" ? a.localeCompare(b, undefined, {numeric: true}) : num(a) - num(b);
    return c * dir || p.bus.localeCompare(q.bus, undefined, {numeric: true}) || p.phase.localeCompare(q.phase);
  });
  for (const th of document.querySelectorAll("#viol-table th")) {
    const k = th.querySelector("button").dataset.key;
    th.setAttribute("aria-sort", k === key ? (dir > 0 ? "ascending" : "descending") : "none");
  }
  const tbody = document.querySelector("#viol-table tbody");
  tbody.innerHTML = rows.map((r) =>
    `<tr tabindex="0" data-bus="${esc(r.bus)}" data-phase="${esc(r.phase)}"><td>${esc(r.bus)}</td><td>${esc(r.phase)}</td>` +
    `<td class="num">${fmt(r.vm, 4)}</td><td class="num">${fmt(r.band, 4)}</td><td class="num">${r.by > 0 ? "+" : ""}${fmt(r.by, 4)}</td></tr>`).join("");
  $("viol-count").textContent = state.est
    ? `${rows.length} node(s) outside [${state.vmin}, ${state.vmax}] p.u.` : "";
}

// ---- profile ------------------------------------------------------------------------
function niceTicks(lo, hi, count) {
  const span = hi - lo || 1, raw = span / count, mag = Math.pow(10, Math.floor(Math.log10(raw)));
  const step = [1, 2, 2.5, 5, 10].map((s) => s * mag).find((s) => span / s <= count) || raw;
  const out = [];
  for (let t = Math.ceil(lo / step) * step; t <= hi + step * 1e-9; t += step) out.push(+t.toFixed(10));
  return out;
}

function drawProfile() {
  const svg = $("profile"), v = state.view;
  if (!v) return;
  if (!state.profileSize) state.profileSize = {w: svg.clientWidth || 600, h: svg.clientHeight || 260};
  const W = state.profileSize.w, H = state.profileSize.h;
  const L = 58, R = 16, T = 12, B = 40;
  const e = state.est;
  const dist = v.distance;
  let dmax = 0;
  for (const d of dist) if (d !== null && d > dmax) dmax = d;
  dmax = dmax || 1;
  let lo = state.vmin, hi = state.vmax;
  const nodes = [];
  if (e) {
    const index = state.index;
    for (const n of e.voltages) {
      if (!PHASES.includes(n.phase) || n.vm_pu === null) continue;
      const i = index.get(n.bus);
      if (i === undefined || dist[i] === null) continue;
      const band = n.sigma_vm_pu === null ? 0 : Z90 * n.sigma_vm_pu;
      lo = Math.min(lo, n.vm_pu - band); hi = Math.max(hi, n.vm_pu + band);
      nodes.push({i, phase: n.phase, vm: n.vm_pu, band});
    }
  }
  const padY = (hi - lo) * 0.06 || 0.01;
  lo -= padY; hi += padY;
  const x = (d) => L + (d / dmax) * (W - L - R);
  const y = (vm) => T + (hi - vm) / (hi - lo) * (H - T - B);
  const parts = [];
  for (const t of niceTicks(lo, hi, 6)) {
    parts.push(`<line class="grid" x1="${L}" x2="${W - R}" y1="${y(t)}" y2="${y(t)}"/>`,
               `<text class="tick" x="${L - 6}" y="${y(t) + 4}" text-anchor="end">${t.toFixed(3)}</text>`);
  }
  const xticks = niceTicks(0, dmax, 8);
  const xstep = xticks.length > 1 ? xticks[1] - xticks[0] : 1;
  const xdigits = v.distance_unit === "km" ? Math.max(0, Math.min(3, -Math.floor(Math.log10(xstep) + 1e-9))) + (String(xstep).includes("25") ? 1 : 0) : 0;
  for (const t of xticks) {
    parts.push(`<line class="axis" x1="${x(t)}" x2="${x(t)}" y1="${H - B}" y2="${H - B + 4}"/>`,
               `<text class="tick" x="${x(t)}" y="${H - B + 16}" text-anchor="middle">${t.toFixed(xdigits)}</text>`);
  }
  parts.push(`<line class="axis" x1="${L}" x2="${W - R}" y1="${H - B}" y2="${H - B}"/>`,
             `<line class="axis" x1="${L}" x2="${L}" y1="${T}" y2="${H - B}"/>`);
  const xlabel = v.distance_unit === "km" ? "distance from the source along the lines (km)"
    : "hops from the source (the feeder gives no line lengths)";
  parts.push(`<text class="title" x="${(L + W - R) / 2}" y="${H - 6}" text-anchor="middle">${xlabel}</text>`,
             `<text class="title" transform="translate(14 ${(T + H - B) / 2}) rotate(-90)" text-anchor="middle">vm (p.u.)</text>`);
  if (e) {
    const r1 = (z) => Math.round(z * 10) / 10;
    const nb = v.buses.length;
    const dotted = nodes.length <= 3000;  // a dot per node where they can be told apart
    for (const ph of PHASES) {
      const st = PHASE_STYLE[ph];
      const mine = nodes.filter((n) => n.phase === ph);
      const vmAt = new Float64Array(nb).fill(NaN);
      for (const n of mine) vmAt[n.i] = n.vm;
      const trace = [], dots = [], band = [];
      for (const n of mine) {
        const px = r1(x(dist[n.i])), py = r1(y(n.vm));
        if (dotted) dots.push("M" + px + " " + py + "h0");
        if (n.band > 0) band.push("M" + px + " " + r1(y(n.vm + n.band)) + "V" + r1(y(n.vm - n.band)));
        const p = v.parent[n.i];
        if (p >= 0 && !isNaN(vmAt[p])) trace.push("M" + r1(x(dist[p])) + " " + r1(y(vmAt[p])) + "L" + px + " " + py);
      }
      parts.push(`<path class="band" stroke="${st.color}" d="${band.join("")}"/>`,
                 `<path class="trace" stroke="${st.color}" stroke-dasharray="${st.dash}" d="${trace.join("")}"/>`,
                 `<path class="dots" stroke="${st.color}" d="${dots.join("")}"/>`);
    }
  } else {
    parts.push(`<text class="title" x="${(L + W) / 2}" y="${(T + H - B) / 2}" text-anchor="middle">no estimate yet</text>`);
  }
  for (const [val, name] of [[state.vmax, "max"], [state.vmin, "min"]]) {
    parts.push(`<line class="limit" x1="${L}" x2="${W - R}" y1="${y(val)}" y2="${y(val)}"/>`,
               `<text class="limit-label" x="${W - R - 4}" y="${y(val) + (name === "max" ? -5 : 13)}" text-anchor="end">${name} ${val}</text>`);
  }
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  svg.classList.toggle("big", nodes.length > 3000);
  svg.innerHTML = parts.join("");
  const anySigma = nodes.some((n) => n.band > 0);
  $("profile-legend").innerHTML = PHASES.map((ph) =>
    `<span><svg width="30" height="10"><path d="M2 5h26" stroke="${PHASE_STYLE[ph].color}" stroke-width="2" stroke-dasharray="${PHASE_STYLE[ph].dash}"/></svg> phase ${ph}</span>`).join("") +
    (anySigma ? `<span><svg width="14" height="14"><path d="M7 1V13" stroke="#495057" stroke-opacity=".4" stroke-width="5"/></svg> ±1.645σ (90 %)</span>`
      : (e ? "<span>no σ in this answer</span>" : "")) +
    `<span><svg width="30" height="10"><path d="M2 5h26" stroke="#c92a2a" stroke-width="1.4" stroke-dasharray="7 4"/></svg> limits</span>`;
}

new ResizeObserver((entries) => {
  const box = entries[entries.length - 1].contentRect;
  const size = {w: Math.round(box.width) || 600, h: Math.round(box.height) || 260};
  const old = state.profileSize;
  state.profileSize = size;
  if (old && (old.w !== size.w || old.h !== size.h)) drawProfile();
}).observe($("profile"));

start().catch((err) => setStatus("error: " + err.message, "error"));
