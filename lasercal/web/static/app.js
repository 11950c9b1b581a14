// lasercal pick: the page only draws what the server sends and sends back clicks. Every decision (which 3D point a
// click is, snapping, ids, poses, residuals, files) is made by lasercal/pipeline/workbench.py.
"use strict";

const TOKEN = document.body.dataset.token;
const CLICK_SLOP_PX = 4;      // a press that moves less than this is a click, not a drag
const HIT_PX = 9;             // a press this close to a drawn point grabs it

let STATE = null;
let active = null;            // the selected label (a target id)
let selected = null;          // {view, id}: the point Delete removes
const viewers = {};

function api(path) { return path + (path.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(TOKEN); }

async function post(name, body) {
  const r = await fetch(api("/api/" + name), {
    method: "POST", headers: {"Content-Type": "application/json", "X-Lasercal-Token": TOKEN},
    body: JSON.stringify(body)});
  const answer = await r.json();
  if (answer.state) apply(answer.state);
  status(answer.error ? "error: " + answer.error : "");
  return answer;
}

function status(text) { document.getElementById("status").textContent = text; }

// --- a zoomable, pannable view of one picture with an overlay ------------------------------------------------------
class Viewer {
  constructor(canvas, name, overlay, onClick, onMove) {
    this.canvas = canvas; this.name = name; this.overlay = overlay; this.onClick = onClick; this.onMove = onMove;
    this.img = null; this.scale = 1; this.ox = 0; this.oy = 0; this.fitted = false; this.drag = null;
    canvas.addEventListener("wheel", e => this.wheel(e), {passive: false});
    canvas.addEventListener("mousedown", e => this.down(e));
    window.addEventListener("mousemove", e => this.move(e));
    window.addEventListener("mouseup", e => this.up(e));
    new ResizeObserver(() => this.resize()).observe(canvas);
  }
  load(url) {
    const img = new Image();
    img.onload = () => { this.img = img; this.fitted = false; this.resize(); };
    img.src = url;
  }
  resize() {
    const r = this.canvas.getBoundingClientRect();
    this.canvas.width = Math.max(1, Math.round(r.width)); this.canvas.height = Math.max(1, Math.round(r.height));
    if (!this.fitted) this.fit();
    this.draw();
  }
  fit() {
    if (!this.img) return;
    const s = Math.min(this.canvas.width / this.img.width, this.canvas.height / this.img.height);
    this.scale = s; this.ox = (this.canvas.width - s * this.img.width) / 2;
    this.oy = (this.canvas.height - s * this.img.height) / 2; this.fitted = true;
  }
  // picture pixel (OpenCV convention: centre of the top-left pixel is (0, 0)) <-> canvas pixel
  toScreen(x, y) { return [this.ox + (x + 0.5) * this.scale, this.oy + (y + 0.5) * this.scale]; }
  toImage(sx, sy) { return [(sx - this.ox) / this.scale - 0.5, (sy - this.oy) / this.scale - 0.5]; }
  eventXY(e) { const r = this.canvas.getBoundingClientRect(); return [e.clientX - r.left, e.clientY - r.top]; }
  wheel(e) {
    e.preventDefault();
    const [sx, sy] = this.eventXY(e);
    const f = Math.exp(-e.deltaY * 0.0015);
    this.ox = sx - (sx - this.ox) * f; this.oy = sy - (sy - this.oy) * f; this.scale *= f; this.draw();
  }
  down(e) {
    if (e.button !== 0) return;
    const [sx, sy] = this.eventXY(e);
    this.drag = {sx, sy, ox: this.ox, oy: this.oy, moved: false, hit: this.hit(sx, sy), at: null};
    e.preventDefault();
  }
  move(e) {
    if (!this.drag) return;
    const [sx, sy] = this.eventXY(e);
    const d = this.drag;
    if (Math.hypot(sx - d.sx, sy - d.sy) > CLICK_SLOP_PX) d.moved = true;
    if (!d.moved) return;
    if (d.hit) { d.at = this.toImage(sx, sy); } else { this.ox = d.ox + sx - d.sx; this.oy = d.oy + sy - d.sy; }
    this.draw();
  }
  up(e) {
    const d = this.drag;
    if (!d) return;
    this.drag = null;
    const [sx, sy] = this.eventXY(e);
    if (d.hit && d.moved && d.at) { this.onMove(d.hit, d.at[0], d.at[1]); return; }
    if (!d.moved) {
      const [x, y] = this.toImage(sx, sy);
      this.onClick(x, y, d.hit);
    }
  }
  points() { return []; }       // [{id, x, y}] the grabbable points, set by the owner
  hit(sx, sy) {
    let best = null, bd = HIT_PX;
    for (const p of this.points()) {
      const [px, py] = this.toScreen(p.x, p.y);
      const dd = Math.hypot(px - sx, py - sy);
      if (dd < bd) { bd = dd; best = p.id; }
    }
    return best;
  }
  draw() {
    const ctx = this.canvas.getContext("2d");
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.fillStyle = "#000"; ctx.fillRect(0, 0, this.canvas.width, this.canvas.height);
    if (!this.img) return;
    ctx.imageSmoothingEnabled = this.scale < 2;
    ctx.drawImage(this.img, this.ox, this.oy, this.img.width * this.scale, this.img.height * this.scale);
    this.overlay(ctx, this);
  }
}

function mark(ctx, v, x, y, {color, r = 5, label = null, fill = false, cross = false, width = 1.5}) {
  const [sx, sy] = v.toScreen(x, y);
  ctx.strokeStyle = color; ctx.fillStyle = color; ctx.lineWidth = width;
  ctx.beginPath();
  if (cross) { ctx.moveTo(sx - r, sy); ctx.lineTo(sx + r, sy); ctx.moveTo(sx, sy - r); ctx.lineTo(sx, sy + r); }
  else ctx.arc(sx, sy, r, 0, 2 * Math.PI);
  fill ? ctx.fill() : ctx.stroke();
  if (label) { ctx.font = "11px sans-serif"; ctx.fillText(label, sx + r + 2, sy - r - 1); }
}

// --- the scan panorama ----------------------------------------------------------------------------------------------
function part() { return Number(document.getElementById("part").value || 0); }
function snap() { return document.getElementById("snap").checked; }

function panoPoints() {
  if (!STATE) return [];
  return STATE.targets.filter(t => t.source === "picked" && t.pano[part()])
    .map(t => ({id: t.id, x: t.pano[part()][0], y: t.pano[part()][1]}));
}

function drawPano(ctx, v) {
  if (!STATE) return;
  for (const t of STATE.targets) {
    const p = t.pano[part()];
    if (!p) continue;
    const on = t.id === active;
    if (t.source === "detected") mark(ctx, v, p[0], p[1], {color: on ? "#fff" : "#4cf", r: 7, label: t.id});
    else mark(ctx, v, p[0], p[1], {color: on ? "#fff" : "#e6c", r: 4, fill: true,
                                   label: t.id + (t.snapped ? ` (snapped, σ ${(t.sigma_m * 1000).toFixed(1)} mm)`
                                                            : "")});
  }
  const d = v.drag;
  if (d && d.hit && d.at) mark(ctx, v, d.at[0], d.at[1], {color: "#ff0", r: 5});
}

async function panoClick(x, y, hit) {
  if (hit) { select("pano", hit); return; }
  const a = await post("scan-pick", {part: part(), x, y, snap: snap()});
  if (a.result) { select("pano", a.result.id); }
}

async function panoMove(id, x, y) {
  const a = await post("scan-pick", {part: part(), x, y, id, snap: snap()});
  if (a.result) select("pano", id);
}

// --- the images -----------------------------------------------------------------------------------------------------
function captureId() { return document.getElementById("capture").value; }
function camState(cid, cam) {
  const c = STATE && STATE.captures.find(c => c.id === cid);
  return c ? c.cameras.find(k => k.camera === cam) : null;
}

function drawImage(cid, cam) {
  return (ctx, v) => {
    const c = camState(cid, cam);
    if (!c) return;
    for (const d of c.detections || []) mark(ctx, v, d.uv[0], d.uv[1], {color: "#4cf", r: 3});
    const pose = c.pose || {};
    const rep = pose.reprojected || {};
    for (const [id, uv] of Object.entries(rep)) mark(ctx, v, uv[0], uv[1], {color: "#fc3", r: 5, cross: true,
                                                                          label: id});
    for (const p of c.picks) {
      const res = (pose.residuals || {})[p.id];
      const bad = res && res.suspect;
      if (rep[p.id]) {
        const [a, b] = v.toScreen(p.uv[0], p.uv[1]), [e, f] = v.toScreen(rep[p.id][0], rep[p.id][1]);
        ctx.strokeStyle = bad ? "#f44" : "#fc3"; ctx.beginPath(); ctx.moveTo(a, b); ctx.lineTo(e, f); ctx.stroke();
      }
      mark(ctx, v, p.uv[0], p.uv[1], {color: p.id === active ? "#fff" : (bad ? "#f44" : "#e6c"), r: 4,
                                      label: rep[p.id] ? null : p.id});
    }
    const d = v.drag;
    if (d && d.hit && d.at) mark(ctx, v, d.at[0], d.at[1], {color: "#ff0", r: 5});
  };
}

function nextLabel(cid, cam) {
  const c = camState(cid, cam);
  const have = new Set(c.picks.map(p => p.id));
  const rep = (c.pose && c.pose.reprojected) || {};
  const order = STATE.targets.map(t => t.id);
  const ids = order.filter(id => !have.has(id));
  const seen = ids.filter(id => id in rep);
  return (seen.length ? seen : ids)[0] || null;
}

function imageClick(cid, cam) {
  return async (x, y, hit) => {
    if (hit) { select(cid + "/" + cam, hit); return; }
    if (!active) { status("choose a label first (a button under the scan)"); return; }
    const a = await post("image-pick", {capture: cid, camera: cam, id: active, u: x, v: y, snap: snap()});
    if (a.result) { select(cid + "/" + cam, a.result.id); setActive(nextLabel(cid, cam)); }
  };
}

function imageMove(cid, cam) {
  return (id, x, y) => post("image-pick", {capture: cid, camera: cam, id, u: x, v: y, snap: snap()});
}

function buildImages() {
  const box = document.getElementById("images");
  box.textContent = "";
  for (const k of Object.keys(viewers)) if (k !== "pano") delete viewers[k];
  const cid = captureId();
  const cap = STATE.captures.find(c => c.id === cid);
  if (!cap) return;
  for (const c of cap.cameras) {
    const div = document.createElement("div");
    div.className = "cam";
    const bar = document.createElement("div");
    bar.className = "bar";
    bar.textContent = `${c.camera} (${c.modality}, ${c.width}x${c.height})`;
    const canvas = document.createElement("canvas");
    canvas.className = "view";
    canvas.dataset.view = cid + "/" + c.camera;
    const pose = document.createElement("div");
    pose.className = "pose";
    pose.id = "pose-" + c.camera;
    div.append(bar, canvas, pose);
    box.append(div);
    const v = new Viewer(canvas, cid + "/" + c.camera, drawImage(cid, c.camera), imageClick(cid, c.camera),
                         imageMove(cid, c.camera));
    v.points = () => { const s = camState(cid, c.camera); return s ? s.picks.map(p => ({id: p.id, x: p.uv[0],
                                                                                        y: p.uv[1]})) : []; };
    v.load(api(`/api/image/${encodeURIComponent(cid)}/${encodeURIComponent(c.camera)}.png`));
    viewers[v.name] = v;
  }
}

// --- labels, selection, state ---------------------------------------------------------------------------------------
function setActive(id) {
  active = id;
  document.getElementById("active").textContent = id || "(none)";
  renderLabels(); redraw();
}

function select(view, id) { selected = {view, id}; setActive(id); }

function renderLabels() {
  const box = document.getElementById("labels");
  box.textContent = "";
  if (!STATE) return;
  const cap = STATE.captures.find(c => c.id === captureId());
  const done = new Set(cap ? cap.cameras.flatMap(c => c.picks.map(p => p.id)) : []);
  for (const t of STATE.targets) {
    const b = document.createElement("button");
    b.type = "button"; b.textContent = t.id; b.dataset.id = t.id;
    b.title = `${t.source} ${t.kind}, sigma ${(t.sigma_m * 1000).toFixed(1)} mm`;
    b.className = [t.source === "picked" ? "picked" : "", t.id === active ? "active" : "",
                   done.has(t.id) ? "done" : ""].join(" ");
    b.onclick = () => setActive(t.id);
    box.append(b);
  }
}

function redraw() { for (const v of Object.values(viewers)) v.draw(); }

function apply(state) {
  const first = STATE === null;
  STATE = state;
  document.getElementById("session").textContent = state.session;
  const saved = document.getElementById("saved");
  saved.textContent = state.saved ? "saved" : "unsaved changes (kept in the journal)";
  saved.className = state.saved ? "" : "dirty";
  if (state.message && first) status(state.message);
  const nPicked = state.targets.filter(t => t.source === "picked").length;
  document.getElementById("scan-info").textContent =
    `${nPicked} scan picks, ${state.targets.length - nPicked} detected targets; picking sigma ` +
    `${(state.sigma.scan_m * 1000).toFixed(1)} mm in the scan, ${state.sigma.image_px} px in images`;
  if (first) {
    const ps = document.getElementById("part");
    for (const p of state.parts) ps.add(new Option(`${p.name} (${p.kind}, ${p.width}x${p.height})`, p.index));
    const cs = document.getElementById("capture");
    for (const c of state.captures) cs.add(new Option(c.id, c.id));
    viewers.pano.load(api(`/api/panorama/${part()}.png`));
    buildImages();
  }
  for (const c of (state.captures.find(c => c.id === captureId()) || {cameras: []}).cameras) {
    const el = document.getElementById("pose-" + c.camera);
    if (!el) continue;
    const p = c.pose || {};
    let text = `${c.picks.length} picks; ` + (c.detections === null ? "detecting targets…" :
                                              `${c.detections.length} detected (snap)`) + "\n" + (p.status || "");
    const sigma = q => q.sigma_px ? `σ ${q.sigma_px[0].toFixed(2)}, ${q.sigma_px[1].toFixed(2)} px (snapped)`
                                  : `σ ${state.sigma.image_px} px (default)`;
    for (const q of c.picks) {
      const r = (p.residuals || {})[q.id];
      text += `\n  ${q.id} (${q.uv[0].toFixed(2)}, ${q.uv[1].toFixed(2)}) ${sigma(q)}` +
              (r ? `, residual ${r.px.toFixed(2)} px` + (r.suspect ? "  ← check this pick" : "") : "");
    }
    el.textContent = text;
  }
  renderLabels(); redraw();
}

async function refresh() {
  const r = await fetch(api("/api/state"));
  apply(await r.json());
}

function init() {
  const pano = new Viewer(document.getElementById("pano"), "pano", drawPano, panoClick, panoMove);
  pano.points = panoPoints;
  viewers.pano = pano;
  document.getElementById("part").onchange = () => viewers.pano.load(api(`/api/panorama/${part()}.png`));
  document.getElementById("capture").onchange = () => { buildImages(); apply(STATE); };
  document.getElementById("save").onclick = async () => {
    const a = await post("save", {});
    if (a.result) status("saved: " + a.result.written.join(", "));
  };
  window.addEventListener("keydown", async e => {
    if ((e.key === "Delete" || e.key === "Backspace") && selected) {
      if (selected.view === "pano") await post("scan-delete", {id: selected.id});
      else { const [cid, cam] = selected.view.split("/"); await post("image-delete", {capture: cid, camera: cam,
                                                                                       id: selected.id}); }
      selected = null;
    }
    if (e.key === "s" && (e.ctrlKey || e.metaKey)) { e.preventDefault(); document.getElementById("save").click(); }
  });
  refresh();
  // detections arrive in the background: poll until every shown image has them
  setInterval(() => {
    const cap = STATE && STATE.captures.find(c => c.id === captureId());
    if (cap && cap.cameras.some(c => c.detections === null)) refresh();
  }, 1500);
}

// for tests and scripts: where a picture pixel is on screen, and the state the page shows
window.lasercal = {
  viewers, state: () => STATE, ready: () => STATE !== null && Object.values(viewers).every(v => v.img !== null),
  toClient(view, x, y) {
    const v = viewers[view]; const r = v.canvas.getBoundingClientRect(); const [sx, sy] = v.toScreen(x, y);
    return [r.left + sx, r.top + sy];
  },
  setActive,
};
init();
