// jitfleet dashboard: one hand-written script, no framework, no build step.
// Reads /api/live (server-sent events: `snapshot` 4 times a second, `fleet` for each event) and draws
// the map on a canvas, the robots and tasks tables and the event feed; the controls call the HTTP API.
"use strict";

const S = { map: null, img: null, snap: null, events: [], sort: {}, mode: null, pick: [], drag: null,
            lastMsg: 0, es: null };
const $ = (q) => document.querySelector(q);
window.drawn = { robots: [], closures: [], failed: [] };  // what the last frame showed (tests read it)
window.seen = {};                                            // event key -> Date.now() when it was shown
window.seenLog = [];  // [kind, task, robot, t, server's receipt wall ms, Date.now() shown] per event (the bench reads it)

function token() { return localStorage.getItem("jitfleet-token") || ""; }
function withToken(url) { const t = token(); return t ? url + (url.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(t) : url; }

async function api(method, path, body) {
  const opt = { method, headers: {} };
  if (token()) opt.headers["Authorization"] = "Bearer " + token();
  if (body !== undefined) { opt.headers["Content-Type"] = "application/json"; opt.body = JSON.stringify(body); }
  const r = await fetch(path, opt);
  if (r.status === 401) { askToken(); throw new Error("this dashboard needs its token"); }
  let data = {};
  try { data = await r.json(); } catch (e) { data = { error: "HTTP " + r.status }; }
  return { status: r.status, data };
}

function askToken() {
  const t = prompt("This dashboard needs its bearer token (jitfleet dashboard --token):", token());
  if (t !== null) { localStorage.setItem("jitfleet-token", t); connect(); }
}

// --- geometry --------------------------------------------------------------------------------------------
const cv = $("#map"), ctx = cv.getContext("2d");
let scale = 1;
function fit() {
  const m = S.map; if (!m) return;
  scale = Math.min(900 / m.width, 560 / m.height);
  cv.width = Math.round(m.width * scale); cv.height = Math.round(m.height * scale);
}
function px(x, y) { const m = S.map; return [(x - m.origin[0]) * scale, cv.height - (y - m.origin[1]) * scale]; }
function world(cx, cy) { const m = S.map; return [cx / scale + m.origin[0], (cv.height - cy) / scale + m.origin[1]]; }

const CLASS_COLOURS = ["#1f6feb", "#8250df", "#bf8700", "#1a7f37", "#cf222e", "#0a7ea4", "#9a6700"];
const classIds = {};
function classOf(r) { return `${r.speed ?? "?"} m/s r${r.radius ?? "?"}${(r.skills || []).length ? " " + r.skills.join("+") : ""}`; }
function colourOf(r) {
  const c = classOf(r);
  if (!(c in classIds)) classIds[c] = Object.keys(classIds).length;
  return CLASS_COLOURS[classIds[c] % CLASS_COLOURS.length];
}
function modeOf(rid, r) {
  if (r.mode === "failed") return "failed";
  if (!r.live) return "unreachable";
  if (r.decommissioned) return "decommissioned";
  return r.mode === "rest" ? "resting" : "active";
}

// --- drawing ---------------------------------------------------------------------------------------------
function draw() {
  const m = S.map; if (!m) return;
  ctx.clearRect(0, 0, cv.width, cv.height);
  if (S.img) ctx.drawImage(S.img, 0, 0, cv.width, cv.height);
  const snap = S.snap || {}, st = snap.status, mp = snap.map || {};
  // closures
  window.drawn.closures = [];
  (mp.closures || []).forEach((c, i) => {
    const [x0, y0] = px(c[0], c[3]), [x1, y1] = px(c[2], c[1]);
    ctx.fillStyle = "rgba(207,34,46,0.45)"; ctx.fillRect(x0, y0, x1 - x0, y1 - y0);
    ctx.strokeStyle = "#cf222e"; ctx.lineWidth = 2; ctx.strokeRect(x0, y0, x1 - x0, y1 - y0);
    const id = (mp.ids || [])[i] || "?";
    ctx.fillStyle = "#7d0a12"; ctx.font = "11px sans-serif"; ctx.fillText(id, x0 + 2, y0 + 11);
    window.drawn.closures.push(id);
  });
  // stations
  for (const [kind, named] of Object.entries(m.stations || {})) {
    for (const [name, p] of Object.entries(named)) {
      const [x, y] = px(p[0], p[1]);
      ctx.fillStyle = kind === "charging" ? "#1a7f37" : kind === "packing" ? "#bf8700" : "#57606a";
      ctx.fillRect(x - 3, y - 3, 6, 6);
      ctx.font = "9px sans-serif"; ctx.fillText(name, x + 4, y - 3);
    }
  }
  // open tasks: pick-up -> delivery, countdown
  const tasks = st ? st.tasks : {};
  const now = st ? st.t : 0;
  for (const [tid, t] of Object.entries(tasks)) {
    if (!["accepted", "planned", "started", "picked"].includes(t.state)) continue;
    const [ax, ay] = px(t.pickup[0], t.pickup[1]), [bx, by] = px(t.delivery[0], t.delivery[1]);
    ctx.strokeStyle = "rgba(87,96,106,0.5)"; ctx.setLineDash([4, 3]); ctx.lineWidth = 1;
    ctx.beginPath(); ctx.moveTo(ax, ay); ctx.lineTo(bx, by); ctx.stroke(); ctx.setLineDash([]);
    ctx.fillStyle = "#0969da"; ctx.beginPath(); ctx.arc(ax, ay, 4, 0, 7); ctx.fill();
    ctx.fillStyle = "#cf222e"; ctx.beginPath(); ctx.moveTo(bx, by - 5); ctx.lineTo(bx + 5, by + 4); ctx.lineTo(bx - 5, by + 4); ctx.fill();
    const left = t.delivery_time - now;
    const arr = (t.planned || {}).arrive_delivery;
    ctx.fillStyle = "#222"; ctx.font = "10px sans-serif";
    ctx.fillText(`${tid} ${left >= 0 ? "in " + left.toFixed(0) : (-left).toFixed(0) + " over"} s${arr != null ? " (arr " + arr.toFixed(0) + ")" : ""}`, bx + 6, by + 4);
  }
  // robots at their footprint, chains
  window.drawn.robots = []; window.drawn.failed = [];
  const poses = {}; ((snap.poses || {}).robots || []).forEach((p) => { poses[p.id] = p; });
  const robots = st ? st.robots : {};
  const ids = new Set([...Object.keys(robots), ...Object.keys(poses)]);
  for (const rid of ids) {
    const r = robots[rid] || { mode: "unknown", live: false, pose: [poses[rid].x, poses[rid].y] };
    const p = poses[rid] ? [poses[rid].x, poses[rid].y] : r.pose;
    if (!p) continue;
    const [x, y] = px(p[0], p[1]);
    const rad = Math.max(3, (poses[rid] ? poses[rid].radius : (r.radius || 0.3)) * scale);
    const mode = poses[rid] && poses[rid].failed ? "failed" : modeOf(rid, r);
    // chain: current task then the planned ones
    const chain = [r.current, ...(r.chain || [])].filter((t) => t && tasks[t]);
    if (chain.length && mode !== "failed") {
      ctx.strokeStyle = colourOf(r); ctx.lineWidth = 1.5; ctx.beginPath(); ctx.moveTo(x, y);
      for (const tid of chain) {
        const t = tasks[tid];
        if (t.state !== "picked") { const q = px(t.pickup[0], t.pickup[1]); ctx.lineTo(q[0], q[1]); }
        const q = px(t.delivery[0], t.delivery[1]); ctx.lineTo(q[0], q[1]);
      }
      ctx.stroke();
    }
    ctx.beginPath(); ctx.arc(x, y, rad, 0, 7);
    ctx.fillStyle = mode === "failed" ? "#6e7781" : colourOf(r);
    ctx.globalAlpha = mode === "resting" || mode === "decommissioned" ? 0.45 : 1; ctx.fill(); ctx.globalAlpha = 1;
    ctx.lineWidth = 2; ctx.strokeStyle = mode === "failed" ? "#cf222e" : mode === "unreachable" ? "#bf8700" : "#111";
    if (mode === "unreachable" || mode === "decommissioned") ctx.setLineDash([3, 2]);
    ctx.stroke(); ctx.setLineDash([]);
    if (mode === "failed") {  // a failed body: a red cross over it
      ctx.beginPath(); ctx.moveTo(x - rad, y - rad); ctx.lineTo(x + rad, y + rad); ctx.moveTo(x + rad, y - rad); ctx.lineTo(x - rad, y + rad); ctx.stroke();
      window.drawn.failed.push(rid);
    }
    ctx.fillStyle = "#111"; ctx.font = "bold 10px sans-serif"; ctx.fillText(rid, x + rad + 2, y - rad);
    window.drawn.robots.push(rid);
  }
  // a road being dragged
  if (S.drag) {
    const d = S.drag; ctx.strokeStyle = "#cf222e"; ctx.setLineDash([5, 3]);
    ctx.strokeRect(d.x0, d.y0, d.x1 - d.x0, d.y1 - d.y0); ctx.setLineDash([]);
  }
  const legend = Object.entries(classIds).map(([c, i]) => `<span><i style="background:${CLASS_COLOURS[i % CLASS_COLOURS.length]}"></i>${c}</span>`);
  $("#legend").innerHTML = legend.join("") + "<span>○ solid: active · faded: resting/decommissioned · dashed: unreachable · ✕ failed</span>";
}

// --- tables ----------------------------------------------------------------------------------------------
function fmt(v, d = 1) { return v === null || v === undefined || v === "" ? "–" : typeof v === "number" ? v.toFixed(d) : String(v); }
function esc(s) { return String(s).replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c])); }

function sorted(table, rows) {
  const s = S.sort[table]; if (!s) return rows;
  return rows.slice().sort((a, b) => {
    const x = a[s.k], y = b[s.k];
    const c = (x === null || x === undefined) ? 1 : (y === null || y === undefined) ? -1 : (x < y ? -1 : x > y ? 1 : 0);
    return s.dir * c;
  });
}

function renderRobots(st) {
  const util = (st.utilisation || {}).robot_active_seconds || {}, total = (st.utilisation || {}).seconds || 0;
  const rows = Object.entries(st.robots).map(([id, r]) => ({
    id, r, mode: modeOf(id, r), cls: classOf(r), current: r.current || "", next: (r.chain || [])[0] || "",
    last_seen: r.last_seen, distance: r.distance || 0, util: total > 0 ? (util[id] || 0) / total : 0 }));
  $("#robots tbody").innerHTML = sorted("robots", rows).map((x) => {
    const b = [];
    if (x.mode === "failed") b.push(`<button data-act="clear" data-id="${esc(x.id)}">clear body</button>`);
    else if (x.r.decommissioned) b.push(`<button data-act="recommission" data-id="${esc(x.id)}">recommission</button>`);
    else b.push(`<button data-act="decommission" data-id="${esc(x.id)}">decommission</button>`);
    return `<tr data-robot="${esc(x.id)}" class="${x.mode}"><td>${esc(x.id)}</td><td class="mode">${x.mode}</td>` +
      `<td>${esc(x.cls)}</td><td class="current">${esc(x.current || "–")}</td><td>${esc(x.next || "–")}</td>` +
      `<td>${fmt(x.last_seen)}</td><td>${fmt(x.distance)}</td><td>${(x.util * 100).toFixed(0)} %</td><td>${b.join(" ")}</td></tr>`;
  }).join("");
}

function renderTasks(st) {
  const now = st.t;
  const rows = Object.entries(st.tasks).map(([id, t]) => ({
    id, t, state: t.state, robot: t.robot || "", delivery_time: t.delivery_time,
    countdown: ["accepted", "planned", "started", "picked"].includes(t.state) ? t.delivery_time - now : null,
    planned: (t.planned || {}).arrive_delivery ?? null, actual: t.actual,
    lateness: t.actual != null ? t.actual - t.delivery_time : null, reason: t.reason || "" }));
  $("#tasks tbody").innerHTML = sorted("tasks", rows).map((x) => {
    const can = ["accepted", "planned", "started"].includes(x.state);
    return `<tr data-task="${esc(x.id)}"><td>${esc(x.id)}</td><td class="state state-${x.state}">${x.state}</td>` +
      `<td class="robot">${esc(x.robot || "–")}</td><td>${fmt(x.delivery_time)}</td><td>${fmt(x.countdown, 0)}</td>` +
      `<td>${fmt(x.planned)}</td><td>${fmt(x.actual)}</td><td>${fmt(x.lateness, 2)}</td><td>${esc(x.reason)}</td>` +
      `<td>${can ? `<button data-act="cancel" data-id="${esc(x.id)}">cancel</button>` : ""}</td></tr>`;
  }).join("");
}

function renderHeader(snap) {
  const st = snap.status, h = $("#health"), banner = $("#banner");
  let problem = "";
  if (!snap.router) problem = "Router unreachable: " + snap.problem;
  else if (!snap.coordinator) problem = "Coordinator unreachable: " + snap.problem;
  if (problem) {
    h.className = "bad"; h.textContent = snap.router ? "coordinator unreachable" : "router unreachable";
    banner.textContent = problem + (st ? " — showing the last known state" : ""); banner.classList.remove("hidden");
  } else { h.className = "ok"; h.textContent = "live"; banner.classList.add("hidden"); }
  if (st) {
    $("#clock").textContent = `fleet time ${st.t.toFixed(1)} s`;
    const lp = st.last_plan || {};
    $("#plan").textContent = lp.id != null ? `last plan: ${lp.robots_used} robot(s) used, ${lp.tasks} open task(s), rows ${fmt(lp.rows_ms)} ms, ` +
      `solve ${fmt(lp.solve_ms)} ms, missing ${(lp.missing || []).join(", ") || "none"}` : "no plan yet";
  }
  const mp = snap.map || {};
  $("#roads").innerHTML = (mp.ids || []).map((id, i) => `<li data-road="${esc(id)}">${esc(id)} [${mp.closures[i].map((v) => v.toFixed(1)).join(", ")}] ` +
    `<button data-act="open" data-id="${esc(id)}">reopen</button></li>`).join("") || "<li>none</li>";
}

function addEvent(ev) {
  S.events.push(ev); if (S.events.length > 200) S.events.shift();
  window.seen[`${ev.kind}:${ev.task || ""}:${ev.robot || ""}`] = Date.now();
  window.seen["seq:" + ev.seq] = Date.now();
  window.seenLog.push([ev.kind, ev.task || "", ev.robot || "", ev.t, (ev.wall || 0) * 1000, Date.now()]);
  if (window.seenLog.length > 20000) window.seenLog.splice(0, 10000);
  const li = document.createElement("li");
  li.dataset.kind = ev.kind;
  li.textContent = `${ev.t.toFixed(1)} ${ev.kind}${ev.robot ? " " + ev.robot : ""}${ev.task ? " " + ev.task : ""} ${ev.detail || ""}`;
  const ol = $("#events"); ol.insertBefore(li, ol.firstChild);
  while (ol.children.length > 200) ol.removeChild(ol.lastChild);
}

function render() {
  const snap = S.snap; if (!snap) return;
  renderHeader(snap);
  if (snap.status) { renderRobots(snap.status); renderTasks(snap.status); }
  draw();
}

// --- live channel ----------------------------------------------------------------------------------------
function connect() {
  if (S.es) S.es.close();
  const es = S.es = new EventSource(withToken("/api/live"));
  es.addEventListener("snapshot", (e) => { S.lastMsg = Date.now(); S.snap = JSON.parse(e.data); render(); });
  es.addEventListener("fleet", (e) => { S.lastMsg = Date.now(); addEvent(JSON.parse(e.data)); });
  es.onerror = () => {  // the browser reconnects by itself; say so meanwhile
    const h = $("#health"); h.className = "bad"; h.textContent = "dashboard server unreachable";
    const b = $("#banner"); b.textContent = "The dashboard server cannot be reached: reconnecting…"; b.classList.remove("hidden");
  };
}
setInterval(() => {  // a stream that went silent counts as lost
  if (S.lastMsg && Date.now() - S.lastMsg > 3000) { const h = $("#health"); h.className = "bad"; h.textContent = "no data for " + ((Date.now() - S.lastMsg) / 1000).toFixed(0) + " s"; }
  if (S.lastMsg && Date.now() - S.lastMsg > 8000) { S.lastMsg = Date.now(); connect(); }
}, 1000);

// --- controls --------------------------------------------------------------------------------------------
document.addEventListener("click", async (e) => {
  const b = e.target.closest("button[data-act]"); if (!b) return;
  const id = b.dataset.id, act = b.dataset.act;
  let r;
  if (act === "cancel") r = await api("POST", `/api/tasks/${encodeURIComponent(id)}/cancel`);
  else if (act === "open") r = await api("DELETE", `/api/roads/${encodeURIComponent(id)}`);
  else r = await api("POST", `/api/robots/${encodeURIComponent(id)}/${act}`);
  note(r.data.ok ? r.data.reason : (r.data.error || r.data.reason), !!r.data.ok);
});

function note(text, ok) { const el = $("#submit-result"); el.textContent = text; el.className = ok ? "ok" : "bad"; }

function pointOrStation(v) {
  v = v.trim();
  if (v.includes(",")) { const p = v.split(",").map(Number); return p; }
  return v;
}

$("#submit").addEventListener("submit", async (e) => {
  e.preventDefault();
  const f = e.target, tval = Number(f.time.value);
  const body = { pickup: pointOrStation(f.pickup.value), delivery: pointOrStation(f.delivery.value),
                 delivery_time: f.when.value === "in" ? "+" + tval : tval, load_time: Number(f.load.value || 0),
                 unload_time: Number(f.unload.value || 0),
                 skills: f.skills.value.split(",").map((s) => s.trim()).filter(Boolean) };
  if (f.id.value.trim()) body.id = f.id.value.trim();
  note("submitting…", true);
  try {
    const r = await api("POST", "/api/tasks", body), d = r.data;
    if (d.accepted) note(`accepted ${d.task}: robot ${d.robot}, planned arrival ${fmt(d.planned.arrive_delivery)} s`, true);
    else note(`${d.task ? "rejected " + d.task : "error"} (${d.code || r.status}): ${d.reason || d.error}`, false);
  } catch (err) { note(String(err), false); }
});

for (const [btn, mode, hint] of [["#mode-pick", "pick", "click the pick-up point"], ["#mode-road", "road", "drag a rectangle to close"]]) {
  $(btn).addEventListener("click", () => {
    S.mode = S.mode === mode ? null : mode; S.pick = [];
    document.querySelectorAll(".tools button").forEach((b) => b.classList.remove("on"));
    if (S.mode) $(btn).classList.add("on");
    $("#mode-hint").textContent = S.mode ? hint : "";
  });
}
function canvasXY(e) { const r = cv.getBoundingClientRect(); return [e.clientX - r.left, e.clientY - r.top]; }
cv.addEventListener("mousedown", (e) => {
  if (S.mode !== "road") return;
  const [x, y] = canvasXY(e); S.drag = { x0: x, y0: y, x1: x, y1: y };
});
cv.addEventListener("mousemove", (e) => { if (S.drag) { const [x, y] = canvasXY(e); S.drag.x1 = x; S.drag.y1 = y; draw(); } });
cv.addEventListener("mouseup", async (e) => {
  if (!S.drag) return;
  const d = S.drag; S.drag = null;
  const [ax, ay] = world(Math.min(d.x0, d.x1), Math.max(d.y0, d.y1)), [bx, by] = world(Math.max(d.x0, d.x1), Math.min(d.y0, d.y1));
  if (bx - ax < 0.05 || by - ay < 0.05) return;
  const r = await api("POST", "/api/roads", { rect: [ax, ay, bx, by].map((v) => Math.round(v * 100) / 100) });
  note(r.data.ok ? r.data.reason : r.data.error, !!r.data.ok);
});
cv.addEventListener("click", (e) => {
  if (S.mode !== "pick") return;
  const [x, y] = world(...canvasXY(e)), txt = `${x.toFixed(2)},${y.toFixed(2)}`, f = $("#submit");
  if (S.pick.length === 0) { f.pickup.value = txt; S.pick.push(txt); $("#mode-hint").textContent = "click the delivery point"; }
  else { f.delivery.value = txt; S.pick = []; S.mode = null; $("#mode-pick").classList.remove("on"); $("#mode-hint").textContent = "set the time and submit"; }
});
document.querySelectorAll("table.sortable th[data-k]").forEach((th) => th.addEventListener("click", () => {
  const table = th.closest("table").id, k = th.dataset.k, cur = S.sort[table];
  S.sort[table] = { k, dir: cur && cur.k === k ? -cur.dir : 1 };
  th.closest("tr").querySelectorAll("th").forEach((x) => x.classList.remove("asc", "desc"));
  th.classList.add(S.sort[table].dir > 0 ? "asc" : "desc");
  render();
}));

// --- start -----------------------------------------------------------------------------------------------
async function start() {
  try {
    const r = await api("GET", "/api/map");
    if (r.status !== 200) throw new Error(r.data.error);
    S.map = r.data; fit();
    const img = new Image(); img.onload = () => { S.img = img; draw(); }; img.src = withToken("/api/map.png");
  } catch (err) { note("cannot load the map: " + err, false); setTimeout(start, 2000); return; }
  connect();
}
start();
