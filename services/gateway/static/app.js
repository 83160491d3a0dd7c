// splatpilot operator dashboard: plain JS, no build step, no network beyond this gateway.
// Everything it knows is in `window.dashboard.state` (the browser test reads it).
"use strict";
(() => {
  const TOKEN_KEY = "splatpilot.token";
  const MAX_SAMPLES = 1500;   // time-series ring (ctrl.telemetry comes at the control rate)
  const MAX_PATH = 4000;
  const $ = (id) => document.getElementById(id);

  const state = {
    token: localStorage.getItem(TOKEN_KEY) || "",
    ws: "connecting", wsRecords: 0, telemetryCount: 0,
    robot: null, heading: null, path: [], paused: null,
    goal: null,            // {id, position, tolerance, status, reason}
    map: null,             // /map/points body
    mapError: null, mapVersion: null,
    eig: null,             // latest eig.directions body (small fields)
    nbv: null,             // latest {position, yaw} an eig.directions carried (every N-th update)
    samples: [],           // [{t, h_s, ...}]
    health: null, params: null, schema: null, paramErrors: {},
    recorder: null,        // GET /recorder body (web_url: the rerun live view), while a recorder is alive
    lastTelemetry: null, plotDraws: 0, mapDraws: 0,
    plan: null,            // newest plan.path (GET /plan): {goal_id, plan_version, ok, reason, detail, map_version,
                           //   points [[x,y,z]...], ended: null | the final status of its goal}
    alerts: [],            // what the banner shows: [{kind, text}], kind in status | h_s | unreachable | aborted | no_progress
    progress: null,        // {goal, d, t}: the best distance to the active goal and when it last improved
  };
  // banner thresholds (seconds of control ticks, metres); tests may shorten them through window.dashboard.config
  const config = {
    badWindowS: 2.0,       // look at this much of the newest ticks ...
    badS: 1.0,             // ... and alarm when more than this much of it was not "ok"
    noProgressS: 20.0,     // an active goal whose distance has not shrunk by noProgressM in this long
    noProgressM: 0.05,
  };
  const BAD_STATUSES = { safety_infeasible: "safety row infeasible", solver_failed: "QP solver failed",
                         brake_no_safety: "braking: no safety terms" };
  const FINAL_GOAL = new Set(["reached", "aborted", "canceled", "unreachable"]);

  // ------------------------------------------------------------------ HTTP
  async function api(method, path, body) {
    const headers = {};
    if (body !== undefined) headers["Content-Type"] = "application/json";
    if (method !== "GET" && state.token) headers["Authorization"] = "Bearer " + state.token;
    const r = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
    let data = null;
    try { data = await r.json(); } catch (_) { data = null; }
    if (r.status === 401) askToken("the gateway refused the token (401); enter the right one");
    return { status: r.status, ok: r.ok, data };
  }
  function errorText(res) {
    const d = res.data && res.data.detail;
    if (Array.isArray(d)) return d.map((e) => (e.field ? e.field + ": " : "") + e.error).join("; ");
    if (typeof d === "string") return d;
    return "HTTP " + res.status;
  }

  // ------------------------------------------------------------------ token
  function askToken(message) {
    $("token-box").hidden = false;
    $("token-error").textContent = message || "";
    $("token-input").value = state.token;
    $("token-input").focus();
  }
  $("token-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const t = $("token-input").value.trim();
    if (!t) { $("token-error").textContent = "the token is empty"; return; }
    state.token = t;
    localStorage.setItem(TOKEN_KEY, t);
    $("token-box").hidden = true;
  });
  $("token-change").addEventListener("click", () => askToken(""));

  // ------------------------------------------------------------------ map view
  const mapCanvas = $("map");
  const view = { cx: 0, cy: 0, scale: 50 };  // world (x, y) -> canvas px
  let mapLayer = null;                         // offscreen canvas with the splats
  function worldToCanvas(x, y) {
    return [mapCanvas.width / 2 + (x - view.cx) * view.scale, mapCanvas.height / 2 - (y - view.cy) * view.scale];
  }
  function canvasToWorld(px, py) {
    return [view.cx + (px - mapCanvas.width / 2) / view.scale, view.cy - (py - mapCanvas.height / 2) / view.scale];
  }
  function worldToClient(x, y) {  // world -> viewport CSS px (what a mouse event carries)
    const r = mapCanvas.getBoundingClientRect(), [px, py] = worldToCanvas(x, y);
    return [r.left + px * r.width / mapCanvas.width, r.top + py * r.height / mapCanvas.height];
  }
  function eventToWorld(ev) {  // CSS px (the canvas may be scaled) -> world
    const r = mapCanvas.getBoundingClientRect();
    return canvasToWorld((ev.clientX - r.left) * mapCanvas.width / r.width, (ev.clientY - r.top) * mapCanvas.height / r.height);
  }
  function fitView(lo, hi) {
    const w = Math.max(hi[0] - lo[0], 0.1), h = Math.max(hi[1] - lo[1], 0.1);
    view.cx = (lo[0] + hi[0]) / 2; view.cy = (lo[1] + hi[1]) / 2;
    view.scale = 0.92 * Math.min(mapCanvas.width / w, mapCanvas.height / h);
  }
  function withRobot(lo, hi) {  // the map's x-y bounds grown to hold the robot, its path and the goal
    lo = [lo[0], lo[1]]; hi = [hi[0], hi[1]];
    const pts = state.path.slice(-1);
    if (state.robot) pts.push(state.robot);
    if (state.goal && state.goal.position) pts.push(state.goal.position);
    for (const p of pts) { lo = [Math.min(lo[0], p[0] - 0.2), Math.min(lo[1], p[1] - 0.2)]; hi = [Math.max(hi[0], p[0] + 0.2), Math.max(hi[1], p[1] + 0.2)]; }
    return [lo, hi];
  }
  function keepRobotInView() {  // refit (and redraw the splats) when the robot leaves the view
    if (!state.robot || !state.map || !state.map.bounds_min) return;
    const [px, py] = worldToCanvas(state.robot[0], state.robot[1]);
    if (px >= 8 && py >= 8 && px <= mapCanvas.width - 8 && py <= mapCanvas.height - 8) return;
    fitView(...withRobot(state.map.bounds_min, state.map.bounds_max)); renderMapLayer();
  }
  function viridis(t) {  // a 5-stop approximation, t in [0, 1]
    const s = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
    t = Math.min(1, Math.max(0, t)) * (s.length - 1);
    const i = Math.min(Math.floor(t), s.length - 2), f = t - i;
    return s[i].map((a, k) => Math.round(a + f * (s[i + 1][k] - a)));
  }
  function renderMapLayer() {
    const m = state.map;
    mapLayer = document.createElement("canvas");
    mapLayer.width = mapCanvas.width; mapLayer.height = mapCanvas.height;
    if (!m || !m.n) return;
    const g = mapLayer.getContext("2d");
    const byVar = $("color-by-var").checked && m.pos_var;
    let vlo = 0, vhi = 1;
    if (byVar) {
      const logs = m.pos_var.map((v) => Math.log10(Math.max(v, 1e-12))).sort((a, b) => a - b);
      vlo = logs[Math.floor(0.02 * (logs.length - 1))]; vhi = logs[Math.floor(0.98 * (logs.length - 1))];
      if (vhi - vlo < 1e-9) vhi = vlo + 1;
    }
    const size = Math.max(1.5, Math.min(4, view.scale * 0.04));
    for (let i = 0; i < m.n; i++) {
      const [px, py] = worldToCanvas(m.xyz[3 * i], m.xyz[3 * i + 1]);
      let c;
      if (byVar) c = viridis((Math.log10(Math.max(m.pos_var[i], 1e-12)) - vlo) / (vhi - vlo));
      else c = [m.rgb[3 * i], m.rgb[3 * i + 1], m.rgb[3 * i + 2]];
      g.globalAlpha = 0.25 + 0.75 * (m.opacity ? m.opacity[i] : 1);
      g.fillStyle = `rgb(${c[0]},${c[1]},${c[2]})`;
      g.fillRect(px - size / 2, py - size / 2, size, size);
    }
    g.globalAlpha = 1;
    $("map-info").textContent = `${m.n} of ${m.n_total} splats (every ${m.stride}), map v${m.version}` +
      (m.pos_var ? (byVar ? ", colour: log10 pos_var" : ", colour: rgb") : ", colour: rgb (no pos_var)");
  }
  async function loadMap() {
    const res = await api("GET", "map/points?max=20000");
    if (!res.ok) { state.mapError = errorText(res); $("map-info").textContent = "map: " + state.mapError; return; }
    state.map = res.data; state.mapError = null; state.mapVersion = res.data.version;
    if (res.data.bounds_min && res.data.bounds_max) fitView(...withRobot(res.data.bounds_min, res.data.bounds_max));
    const cb = $("color-by-var"), hasVar = !!res.data.pos_var;  // unticked and disabled on a map without pos_var
    if (!hasVar) cb.checked = false;
    else if (cb.disabled) cb.checked = true;  // a map with pos_var: coloured by it until the user unticks it
    cb.disabled = !hasVar;
    cb.parentElement.title = hasVar ? "colour the splats by their position variance (log10)" : "this map has no pos_var";
    renderMapLayer(); dirty.map = true;
  }
  $("color-by-var").addEventListener("change", () => { renderMapLayer(); dirty.map = true; });

  function drawMarker(g, x, y, color, r) {
    const [px, py] = worldToCanvas(x, y);
    g.beginPath(); g.arc(px, py, r, 0, 2 * Math.PI); g.fillStyle = color; g.fill();
    g.lineWidth = 1.5; g.strokeStyle = "#fff"; g.stroke();
    return [px, py];
  }
  function arrow(g, x, y, dx, dy, lenPx, color) {
    const n = Math.hypot(dx, dy); if (n < 1e-9) return;
    const [px, py] = worldToCanvas(x, y);
    const ex = px + lenPx * dx / n, ey = py - lenPx * dy / n;
    g.beginPath(); g.moveTo(px, py); g.lineTo(ex, ey); g.strokeStyle = color; g.lineWidth = 2; g.stroke();
  }
  function drawMap() {
    const g = mapCanvas.getContext("2d");
    g.fillStyle = "#0b0e13"; g.fillRect(0, 0, mapCanvas.width, mapCanvas.height);
    if (mapLayer) g.drawImage(mapLayer, 0, 0);
    // scale bar: 1 m
    g.strokeStyle = "#ccc"; g.lineWidth = 2; g.beginPath();
    g.moveTo(10, mapCanvas.height - 12); g.lineTo(10 + view.scale, mapCanvas.height - 12); g.stroke();
    g.fillStyle = "#ccc"; g.font = "11px sans-serif"; g.fillText("1 m", 14, mapCanvas.height - 16);
    // masked region / NBV from eig.directions
    const e = state.eig;
    if (e) {
      const center = e.mask_center || (state.robot && state.robot.slice(0, 3));
      const rad = e.mask_radius ?? e.r_mask;
      if (center && typeof rad === "number") {
        const [px, py] = worldToCanvas(center[0], center[1]);
        g.beginPath(); g.arc(px, py, rad * view.scale, 0, 2 * Math.PI);
        g.fillStyle = "rgba(255,210,77,0.10)"; g.fill(); g.strokeStyle = "rgba(255,210,77,0.8)"; g.lineWidth = 1; g.stroke();
      }
      if (state.robot && Array.isArray(e.d_pi)) arrow(g, state.robot[0], state.robot[1], e.d_pi[0], e.d_pi[1], 30, "#ffd24d");
      g.fillStyle = "#ffd24d"; g.font = "11px sans-serif";
      g.fillText(`EIG ${e.backend || ""} masked ${e.n_masked ?? "?"} splats, eig=${typeof e.eig === "number" ? e.eig.toPrecision(3) : "-"}` +
                 `, |grad|=${typeof e.grad_norm === "number" ? e.grad_norm.toPrecision(3) : "-"}`, 10, 16);
    }
    if (state.nbv) {
      const p = state.nbv.position, [px, py] = worldToCanvas(p[0], p[1]);
      if (typeof state.nbv.yaw === "number") arrow(g, p[0], p[1], Math.cos(state.nbv.yaw), Math.sin(state.nbv.yaw), 16, "#ffd24d");
      g.fillStyle = "#ffd24d"; g.font = "16px sans-serif"; g.fillText("\u2605", px - 6, py + 6);
    }
    drawPlan(g);
    // path
    if (state.path.length > 1) {
      g.beginPath();
      state.path.forEach((p, i) => { const [px, py] = worldToCanvas(p[0], p[1]); i ? g.lineTo(px, py) : g.moveTo(px, py); });
      g.strokeStyle = "#2d6cc0"; g.lineWidth = 2; g.stroke();
    }
    // goal
    const goal = state.goal;
    if (goal && goal.position) {
      const [px, py] = worldToCanvas(goal.position[0], goal.position[1]);
      g.beginPath(); g.arc(px, py, Math.max(3, (goal.tolerance || 0.2) * view.scale), 0, 2 * Math.PI);
      g.strokeStyle = goal.status === "active" || goal.status === "pending" || goal.status === "planning" ? "#ff4d4d" : "#aa6666"; g.lineWidth = 2; g.stroke();
      g.beginPath(); g.moveTo(px - 6, py - 6); g.lineTo(px + 6, py + 6); g.moveTo(px + 6, py - 6); g.lineTo(px - 6, py + 6); g.stroke();
    }
    // robot
    if (state.robot) {
      const r = state.robot;
      if (state.heading) arrow(g, r[0], r[1], state.heading[0], state.heading[1], 18, "#fff");
      else if (r.length >= 6) arrow(g, r[0], r[1], r[3], r[4], 18, "#9cc4ff");
      drawMarker(g, r[0], r[1], "#5aa0ff", 6);
    }
    state.mapDraws++;
  }
  function drawPlan(g) {  // the planner's route: solid green while its goal runs, dashed grey once it ended
    const plan = state.plan;
    if (!plan) return;
    const live = !plan.ended && plan.ok;
    const pts = plan.points || [];
    if (pts.length > 1) {
      g.save();
      g.beginPath();
      pts.forEach((p, i) => { const [px, py] = worldToCanvas(p[0], p[1]); i ? g.lineTo(px, py) : g.moveTo(px, py); });
      g.strokeStyle = live ? "rgba(107,214,138,0.9)" : "rgba(150,150,150,0.6)"; g.lineWidth = live ? 2.5 : 1.5;
      if (!live) g.setLineDash([6, 5]);
      g.stroke(); g.restore();
      for (const p of pts) {  // a dot every sample (20 cm): the spacing shows the scale
        const [px, py] = worldToCanvas(p[0], p[1]);
        g.fillStyle = live ? "#6bd68a" : "#888"; g.fillRect(px - 1, py - 1, 2, 2);
      }
    }
    if (plan.viewpoint) {  // a look-then-pass route's viewpoint (a ring; the look's heading while it holds)
      const [vx, vy] = worldToCanvas(plan.viewpoint[0], plan.viewpoint[1]);
      g.save(); g.strokeStyle = "#50c8ff"; g.lineWidth = 2;
      g.beginPath(); g.arc(vx, vy, 7, 0, 2 * Math.PI); g.stroke();
      if (plan.look_yaw != null) {
        const [ax, ay] = worldToCanvas(plan.viewpoint[0] + 0.6 * Math.cos(plan.look_yaw),
                                       plan.viewpoint[1] + 0.6 * Math.sin(plan.look_yaw));
        g.beginPath(); g.moveTo(vx, vy); g.lineTo(ax, ay); g.stroke();
      }
      g.restore();
    }
    g.font = "11px sans-serif"; g.fillStyle = live ? "#6bd68a" : "#999";
    const label = planLabel();
    g.fillText(label, mapCanvas.width - 10 - g.measureText(label).width, 16);
    if (plan.decision) {  // the decision's words (direct / look-then-pass / fallback: why)
      const words = plan.decision.length > 110 ? plan.decision.slice(0, 107) + "..." : plan.decision;
      g.fillStyle = "#9cc"; g.fillText(words, mapCanvas.width - 10 - g.measureText(words).width, 30);
    }
  }
  function planLabel() {
    const plan = state.plan;
    if (!plan) return "no plan";
    let len = 0;
    const pts = plan.points || [];
    for (let i = 1; i < pts.length; i++) len += Math.hypot(pts[i][0] - pts[i - 1][0], pts[i][1] - pts[i - 1][1], pts[i][2] - pts[i - 1][2]);
    const head = `plan v${plan.plan_version}`;
    if (!plan.ok) return `${head}: no route (${plan.reason || "no reason given"})`;
    return `${head}: ${len.toFixed(1)} m` + (plan.map_version != null ? `, map v${plan.map_version}` : "") +
      (plan.plan_kind ? `, ${plan.plan_kind}` : "") + (plan.ended ? ` (goal ${plan.ended})` : "");
  }
  function planInfo() {  // the label, then the decision's words (issue 32: why this route)
    const plan = state.plan;
    return planLabel() + (plan && plan.decision ? ` | ${plan.decision}` : "");
  }
  function setPlan(b) {  // a plan.path record or the GET /plan body; older versions of the same goal are ignored
    const cur = state.plan;
    if (cur && b.goal_id === cur.goal_id && !(b.plan_version > cur.plan_version)) return false;
    state.plan = { goal_id: b.goal_id, plan_version: b.plan_version, ok: !!b.ok, reason: b.reason || "",
                   detail: b.detail || "", map_version: b.map_version ?? null,
                   points: Array.isArray(b.points) ? b.points : [], ended: null, seq: ++seq,
                   plan_kind: b.plan_kind || null, decision: b.decision || "",
                   viewpoint: Array.isArray(b.viewpoint) && b.viewpoint.length === 3 ? b.viewpoint : null,
                   look_yaw: typeof b.look_yaw === "number" ? b.look_yaw : null };
    markPlan();
    dirty.map = true;
    return true;
  }
  let seq = 0;  // arrival order of plans and goals: a plan for a goal the page has not heard of yet is not stale
  function markPlan() {  // a plan whose goal ended (or was replaced by a newer goal) is kept, marked
    const plan = state.plan, goal = state.goal;
    if (!plan || !goal) return;
    if (goal.id === plan.goal_id) plan.ended = FINAL_GOAL.has(goal.status) ? goal.status : null;
    else plan.ended = goal.seq > plan.seq ? "replaced" : null;
  }
  let planFetching = false;
  async function loadPlan() {
    if (planFetching) return;
    planFetching = true;
    try {
      const res = await api("GET", "plan");
      if (res.ok && res.data) setPlan(res.data);
    } finally { planFetching = false; }
  }
  async function loadGoals() {  // the newest goal the gateway knows (a reload, or a goal set elsewhere)
    const res = await api("GET", "goals");
    if (!res.ok || !Array.isArray(res.data) || !res.data.length) return;
    const g = res.data[res.data.length - 1];
    if (state.goal && state.goal.id !== g.id && !FINAL_GOAL.has(state.goal.status)) return;  // ours is newer
    setGoal({ id: g.id, position: g.position, tolerance: g.tolerance, status: g.status, reason: g.reason || null });
  }
  const retiredGoals = new Set();  // goals a newer one replaced: late records about them do not bring them back
  function setGoal(g) {
    const old = state.goal;
    if (retiredGoals.has(g.id)) return;
    if (old && old.id === g.id) {
      if (FINAL_GOAL.has(old.status) && !FINAL_GOAL.has(g.status)) g = { ...g, status: null };  // a late tick
      for (const k of ["status", "position", "tolerance"]) if (g[k] != null) old[k] = g[k];
      if ("reason" in g) old.reason = g.reason;  // a status record says why (or null); telemetry does not
    } else {
      if (old) retiredGoals.add(old.id);
      state.goal = { id: g.id, position: g.position || null, tolerance: g.tolerance ?? null,
                     status: g.status || "pending", reason: g.reason || null, seq: ++seq };
      state.progress = null;
      if (!state.goal.position) fetchGoalPosition(g.id);
    }
    markPlan(); dirty.map = true;
  }
  async function fetchGoalPosition(id) {
    const res = await api("GET", "goals/" + encodeURIComponent(id));
    if (res.ok && res.data && state.goal && state.goal.id === id && !state.goal.position && res.data.position) {
      state.goal.position = res.data.position; state.goal.tolerance = res.data.tolerance ?? state.goal.tolerance;
      dirty.map = true;
    }
  }
  mapCanvas.addEventListener("click", (ev) => {
    const [x, y] = eventToWorld(ev);
    $("goal-x").value = x.toFixed(3); $("goal-y").value = y.toFixed(3);
    sendGoal();
  });

  // ------------------------------------------------------------------ goals
  async function sendGoal() {
    $("goal-error").textContent = "";
    const position = ["goal-x", "goal-y", "goal-z"].map((id) => parseFloat($(id).value));
    const tolerance = parseFloat($("goal-tol").value);
    if (position.some((v) => !Number.isFinite(v))) { $("goal-error").textContent = "x, y and z must be numbers"; return; }
    if (!state.token) { askToken("a goal needs the gateway token"); return; }
    const body = { position, tolerance: Number.isFinite(tolerance) ? tolerance : 0.2 };
    const res = await api("POST", "goals", body);
    if (!res.ok) {
      $("goal-error").textContent = "goal refused: " + errorText(res);
      if (res.status === 422) loadGoals();  // unreachable at submission: the gateway keeps it, with its reason
      return;
    }
    setGoal({ id: res.data.id, position, tolerance: body.tolerance, status: res.data.status, reason: res.data.reason || null });
    showGoal();
  }
  async function cancelGoal() {
    $("goal-error").textContent = "";
    if (!state.goal) { $("goal-error").textContent = "no goal to cancel"; return; }
    const res = await api("DELETE", "goals/" + encodeURIComponent(state.goal.id));
    if (!res.ok) { $("goal-error").textContent = "cancel failed: " + errorText(res); return; }
    setGoal({ id: state.goal.id, status: res.data.status, reason: res.data.reason || null }); showGoal();
  }
  function showGoal() {
    const g = state.goal;
    if (!g) { $("goal-status").textContent = "no goal"; return; }
    let dist = "";
    if (state.robot && g.position) dist = `, ${Math.hypot(state.robot[0] - g.position[0], state.robot[1] - g.position[1], state.robot[2] - g.position[2]).toFixed(2)} m to go`;
    const what = g.status === "planning" ? "planning (waiting for a route)" : g.status;
    const el = $("goal-status");
    el.textContent = `goal ${g.id}: ${what}${g.reason ? " (" + g.reason + ")" : ""}` +
      (g.position ? ` at [${g.position.map((v) => v.toFixed(2)).join(", ")}]` : "") + dist;
    el.dataset.status = g.status;
  }
  $("goal-form").addEventListener("submit", (ev) => { ev.preventDefault(); sendGoal(); });
  $("goal-cancel").addEventListener("click", cancelGoal);

  // ------------------------------------------------------------------ simulator
  document.querySelectorAll("button.sim").forEach((b) => b.addEventListener("click", async () => {
    $("sim-error").textContent = "";
    if (!state.token) { askToken("simulator control needs the gateway token"); return; }
    const res = await api("POST", "sim/" + b.dataset.op);
    if (!res.ok) { $("sim-error").textContent = b.dataset.op + " failed: " + errorText(res); return; }
    if (b.dataset.op === "reset") { state.path = []; dirty.map = true; }
    state.paused = !!res.data.paused;
    $("sim-status").textContent = (res.data.paused ? "paused" : "running") + (res.data.t !== undefined ? `, t=${Number(res.data.t).toFixed(1)} s` : "");
  }));

  // ------------------------------------------------------------------ health
  // One row per service: liveliness dot, name, a STALL badge (the gateway's stall flag, by the
  // graph's rules), a DEGRADED badge (its heartbeat's `degraded`, e.g. disk: a write it stopped;
  // the reasons in the tooltip), its last heartbeat's age and counters (sent / received /
  // handled, summed over keys; per key in the tooltip) and gauges. The line under the list names
  // every degraded service, the supervisor included (it has no row).
  const sumCounts = (o) => Object.values(o || {}).reduce((a, b) => a + Number(b), 0);
  const perKey = (o) => Object.entries(o || {}).map(([k, v]) => `${k}: ${v}`).join(", ") || "-";
  const degradedOf = (hb) => (hb && hb.degraded && typeof hb.degraded === "object" ? hb.degraded : {});
  function renderHealth(data) {
    const ul = $("health"); ul.innerHTML = "";
    const hbs = data.heartbeats || {};
    const names = [...new Set([...Object.keys(data.services || {}), ...Object.keys(hbs)])].sort();
    for (const name of names) {
      if (name.startsWith("tester") || name === "supervisor") continue;
      const s = (data.services || {})[name] || {}, hb = hbs[name];
      const alive = !!s.alive;
      const li = document.createElement("li");
      li.dataset.service = name; li.dataset.alive = alive ? "1" : "0";
      li.dataset.stalled = hb && hb.stalled ? "1" : "0";
      const dot = document.createElement("span"); dot.className = `dot ${alive ? (hb && hb.stalled ? "stall" : "up") : "down"}`;
      li.appendChild(dot);
      const nm = document.createElement("span"); nm.className = "hb-name"; nm.textContent = name; li.appendChild(nm);
      if (hb && hb.stalled) {
        const badge = document.createElement("span"); badge.className = "hb-stall"; badge.textContent = "STALL";
        badge.title = hb.stall_reason || ""; li.appendChild(badge);
      }
      const why = degradedOf(hb);
      li.dataset.degraded = Object.keys(why).join(",");
      if (li.dataset.degraded) {
        const badge = document.createElement("span"); badge.className = "hb-degraded"; badge.textContent = "DEGRADED";
        badge.title = perKey(why); li.appendChild(badge);
      }
      const info = document.createElement("span"); info.className = "hb-info mono";
      if (hb) {
        const gauges = Object.entries(hb.gauges || {}).map(([k, v]) => `${k}=${Number(v).toFixed(Number.isInteger(v) ? 0 : 2)}`);
        info.textContent = ` hb ${Number(hb.heartbeat_age_s).toFixed(1)} s, out ${sumCounts(hb.sent)}, in ${sumCounts(hb.received)}` +
          `, handled ${sumCounts(hb.handled)}` + (gauges.length ? `, ${gauges.join(" ")}` : "");
        info.title = `sent: ${perKey(hb.sent)}\nreceived: ${perKey(hb.received)}\nhandled: ${perKey(hb.handled)}` +
          (hb.stall_reason ? `\nstalled: ${hb.stall_reason}` : "");
        li.dataset.hbAge = String(hb.heartbeat_age_s);
      } else {
        info.textContent = " no heartbeat";
      }
      li.appendChild(info);
      ul.appendChild(li);
    }
    const stalled = data.stalled || [];
    $("health-stalled").textContent = stalled.length ? `stalled: ${stalled.join(", ")}` : "";
    const degraded = Object.keys(hbs).sort().filter((n) => Object.keys(degradedOf(hbs[n])).length)
      .map((n) => `${n} (${Object.keys(degradedOf(hbs[n])).join(", ")})`);
    $("health-degraded").textContent = degraded.length ? `degraded: ${degraded.join(", ")}` : "";
  }

  async function pollHealth() {
    try {
      const res = await api("GET", "health");
      if (!res.ok) throw new Error(errorText(res));
      state.health = res.data;
      renderHealth(res.data);
      $("health-extra").textContent = `params v${res.data.params_version}, map v${res.data.map_version ?? "?"}, ` +
        `ws clients ${res.data.ws_clients}, dropped ${res.data.ws_dropped}`;
      if (state.params && res.data.params_version !== state.params.version && !anyParamEdited()) loadParams();
      if (res.data.map_version != null && res.data.map_version !== state.mapVersion) loadMap();
      else if (!state.map) loadMap();
      pollRecorder();
    } catch (err) {
      $("health").innerHTML = `<li><span class="dot down"></span>gateway unreachable: ${err.message}</li>`;
    }
  }

  // ------------------------------------------------------------------ recorder (the .rrd and its rerun live view)
  let lastRecorderPoll = -Infinity;
  async function pollRecorder() {  // every 5 s while the health shows a live recorder
    const s = state.health && state.health.services && state.health.services.recorder;
    const box = $("recorder"), link = $("rerun-live");
    if (!s || !s.alive) { box.hidden = true; state.recorder = null; return; }
    if (performance.now() - lastRecorderPoll < 5000) return;
    lastRecorderPoll = performance.now();
    try {
      const res = await api("GET", "recorder");
      state.recorder = res.ok ? res.data : null;
    } catch (_) { state.recorder = null; }
    const r = state.recorder;
    box.hidden = !r;
    if (!r) return;
    $("recorder-path").textContent = r.path || "";
    link.hidden = !r.web_url;
    if (r.web_url) link.href = r.web_url; else link.removeAttribute("href");
    link.title = r.web_url ? "the rerun web viewer, live on this run's recording" : (r.web_error || "");
  }

  // ------------------------------------------------------------------ parameters
  function paramInputs() { return Array.from($("params-form").querySelectorAll("[data-param]")); }
  function anyParamEdited() { return paramInputs().some((el) => el.dataset.edited === "1"); }
  function buildParamsForm(schema) {
    const form = $("params-form"); form.innerHTML = "";
    for (const s of schema) {
      const row = document.createElement("div"); row.className = "param"; row.id = "param-" + s.name;
      const label = document.createElement("label"); label.textContent = s.name + (s.unit ? ` [${s.unit}]` : "");
      label.title = s.doc + (s.min !== null ? ` (min ${s.min}` : "") + (s.max !== null ? `, max ${s.max})` : s.min !== null ? ")" : "");
      let input;
      if (s.choices) {
        input = document.createElement("select");
        for (const c of s.choices) { const o = document.createElement("option"); o.value = String(c); o.textContent = String(c); input.appendChild(o); }
      } else if (s.type === "bool") {
        input = document.createElement("input"); input.type = "checkbox";
      } else {
        input = document.createElement("input"); input.type = "text"; input.inputMode = "decimal";
        input.placeholder = `${s.min ?? ""}..${s.max ?? ""}`;
      }
      input.dataset.param = s.name; input.dataset.type = s.type; input.id = "param-input-" + s.name;
      input.title = label.title; label.htmlFor = input.id;
      input.addEventListener("input", () => { input.dataset.edited = "1"; row.classList.add("changed"); });
      const range = document.createElement("span"); range.className = "range muted"; range.id = "param-range-" + s.name;
      range.textContent = s.choices ? s.choices.join(" | ") : s.type === "bool" ? "on/off"
        : (s.min !== null || s.max !== null) ? `[${s.min ?? "-inf"}, ${s.max ?? "inf"}]${s.unit ? " " + s.unit : ""}` : "";
      const err = document.createElement("span"); err.className = "error"; err.id = "param-error-" + s.name;
      row.append(label, input, range, err); form.appendChild(row);
    }
  }
  function fillParams(body) {
    state.params = body;
    $("params-version").textContent = `version ${body.version}`;
    for (const el of paramInputs()) {
      const v = body.params[el.dataset.param];
      if (el.type === "checkbox") el.checked = !!v; else el.value = String(v);
      el.dataset.edited = "0"; el.classList.remove("invalid");
      el.closest(".param").classList.remove("changed");
      $("param-error-" + el.dataset.param).textContent = "";
    }
  }
  async function loadParams() {
    if (!state.schema) {
      const s = await api("GET", "params/schema");
      if (!s.ok) { $("params-error").textContent = "schema: " + errorText(s); return; }
      state.schema = s.data; buildParamsForm(s.data);
    }
    const p = await api("GET", "params");
    if (!p.ok) { $("params-error").textContent = "params: " + errorText(p); return; }
    fillParams(p.data);
  }
  function parseValue(el) {
    const t = el.dataset.type, raw = el.type === "checkbox" ? el.checked : el.value.trim();
    if (t === "bool") return raw;
    if (t === "str") return raw;
    if (raw === "") return raw;  // sent as is: the gateway names the field
    const n = Number(raw);
    if (!Number.isFinite(n)) return raw;
    return t === "int" && Number.isInteger(n) ? Math.trunc(n) : n;
  }
  async function applyParams() {
    $("params-error").textContent = ""; $("params-ok").textContent = "";
    state.paramErrors = {};
    const changes = {};
    for (const el of paramInputs()) {
      $("param-error-" + el.dataset.param).textContent = ""; el.classList.remove("invalid");
      if (el.dataset.edited !== "1") continue;
      const v = parseValue(el);
      if (state.params && v === state.params.params[el.dataset.param]) continue;
      changes[el.dataset.param] = v;
    }
    if (!Object.keys(changes).length) { $("params-ok").textContent = "nothing changed"; return; }
    if (!state.token) { askToken("changing parameters needs the gateway token"); return; }
    const res = await api("PATCH", "params", changes);
    if (res.status === 422 && res.data && Array.isArray(res.data.detail)) {
      for (const d of res.data.detail) {
        const span = $("param-error-" + d.field);
        state.paramErrors[d.field] = d.error;
        if (span) { span.textContent = d.error; $("param-input-" + d.field).classList.add("invalid"); }
        else $("params-error").textContent += (d.field ? d.field + ": " : "") + d.error + " ";
      }
      $("params-error").textContent = $("params-error").textContent || "not applied (all or nothing): fix the marked fields";
      return;
    }
    if (!res.ok) { $("params-error").textContent = "not applied: " + errorText(res); return; }
    fillParams(res.data);
    $("params-ok").textContent = `applied ${Object.keys(changes).join(", ")} (version ${res.data.version})`;
  }
  $("params-apply").addEventListener("click", applyParams);
  $("params-reload").addEventListener("click", () => { paramInputs().forEach((el) => (el.dataset.edited = "0")); loadParams(); });

  // ------------------------------------------------------------------ plots
  const PLOTS = [
    { title: "barriers", series: [["h_s", "#5aa0ff"], ["psi1", "#9cc4ff"]], zero: true },
    // the perception rows on their own scale (h_pi in [-1, 1], h_eta in [-1 - cos phi_max, 1 - cos phi_max]):
    // beside h_s in metres they are hard to read; the strip shows when the controller used them
    { title: "perception rows", series: [["h_pi", "#6bd68a"], ["h_eta", "#ffd24d"]], zero: true, active: true },
    { title: "slacks", series: [["delta_pi", "#6bd68a"], ["delta_eta", "#ffd24d"]], zero: true },
    { title: "multipliers", series: [["lambda_s", "#5aa0ff"], ["lambda_pi", "#6bd68a"], ["lambda_eta", "#ffd24d"]], zero: true },
    { title: "QP solve [ms] and status", series: [["qp_ms", "#ff9f5a"]], status: true },
  ];
  const STATUS_COLORS = { ok: "#2e8b57", brake_no_safety: "#ff4d4d", safety_infeasible: "#ff9f1a", infeasible: "#ff9f1a",
                          solver_failed: "#ff6bd6" };
  const plotCanvases = PLOTS.map((p) => {
    const c = document.createElement("canvas"); c.width = 560; c.height = 150; c.dataset.plot = p.title;
    $("plots").appendChild(c); return c;
  });
  function drawPlot(c, spec) {
    const g = c.getContext("2d"), W = c.width, H = c.height, L = 46, R = 6, T = 16, B = (spec.status || spec.active) ? 22 : 14;
    g.fillStyle = "#0b0e13"; g.fillRect(0, 0, W, H);
    const S = state.samples;
    g.fillStyle = "#8a94a6"; g.font = "11px sans-serif"; g.fillText(spec.title, L, 11);
    if (S.length < 2) { g.fillText("waiting for telemetry", L, H / 2); return; }
    const t0 = S[0].t, t1 = S[S.length - 1].t, dt = Math.max(t1 - t0, 1e-3);
    // the range: 1st..99th percentile of the values shown, so one spike does not squash the plot (points
    // beyond it are drawn at the edge); the full range when there are few values
    const vals = [];
    for (const [k] of spec.series) for (const s of S) { const v = s[k]; if (typeof v === "number" && Number.isFinite(v)) vals.push(v); }
    vals.sort((a, b) => a - b);
    const q = (f) => vals[Math.min(vals.length - 1, Math.max(0, Math.round(f * (vals.length - 1))))];
    let lo = vals.length ? (vals.length >= 50 ? q(0.01) : vals[0]) : Infinity;
    let hi = vals.length ? (vals.length >= 50 ? q(0.99) : vals[vals.length - 1]) : -Infinity;
    const clipped = vals.length > 0 && (vals[0] < lo || vals[vals.length - 1] > hi);
    if (!Number.isFinite(lo)) { g.fillText("no values yet (" + spec.series.map((s) => s[0]).join(", ") + ")", L, H / 2); lo = 0; hi = 1; }
    if (spec.zero) { lo = Math.min(lo, 0); hi = Math.max(hi, 0); }
    if (hi - lo < 1e-9) { hi += 0.5; lo -= 0.5; }
    const pad = 0.05 * (hi - lo); lo -= pad; hi += pad;
    const X = (t) => L + (W - L - R) * (t - t0) / dt;
    const Y = (v) => T + (H - T - B) * (1 - (Math.min(hi, Math.max(lo, v)) - lo) / (hi - lo));
    c.dataset.range = `${lo},${hi}`; c.dataset.clipped = clipped ? "1" : "0";
    g.strokeStyle = "#2c3442"; g.lineWidth = 1; g.beginPath(); g.moveTo(L, Y(0)); g.lineTo(W - R, Y(0)); g.stroke();
    g.fillStyle = "#8a94a6"; g.fillText(hi.toPrecision(3), 2, T + 4); g.fillText(lo.toPrecision(3), 2, H - B);
    g.fillText(`${dt.toFixed(1)} s`, W - 40, H - 2);
    if (clipped) g.fillText("spikes clipped", W - 130, H - 2);
    let lx = L + g.measureText(spec.title).width + 14;
    for (const [k, color] of spec.series) {
      g.strokeStyle = color; g.lineWidth = 1.5; g.beginPath(); let pen = false;
      for (const s of S) { const v = s[k]; if (typeof v !== "number") { pen = false; continue; } pen ? g.lineTo(X(s.t), Y(v)) : g.moveTo(X(s.t), Y(v)); pen = true; }
      g.stroke();
      const last = S[S.length - 1][k];
      g.fillStyle = color; const label = `${k}=${typeof last === "number" ? last.toPrecision(3) : "-"}`;
      g.fillText(label, lx, 11); lx += g.measureText(label).width + 12;
    }
    if (spec.status) {
      for (let i = 0; i < S.length - 1; i++) {
        g.fillStyle = STATUS_COLORS[S[i].status] || "#b36bff";
        g.fillRect(X(S[i].t), H - B + 4, Math.max(1, X(S[i + 1].t) - X(S[i].t)), 6);
      }
      g.fillStyle = "#8a94a6"; g.fillText(`status: ${S[S.length - 1].status}`, lx, 11);
    }
    if (spec.active) {  // green where the perception rows were in the QP, grey where not (no directions, off)
      let n = 0;
      for (let i = 0; i < S.length - 1; i++) {
        n += S[i].perception === true;
        g.fillStyle = S[i].perception === true ? "#6bd68a" : "#3a4250";
        g.fillRect(X(S[i].t), H - B + 4, Math.max(1, X(S[i + 1].t) - X(S[i].t)), 6);
      }
      const frac = S.length > 1 ? n / (S.length - 1) : 0;
      c.dataset.activeFrac = frac.toFixed(3);
      g.fillStyle = "#8a94a6"; g.fillText(`rows active ${(100 * frac).toFixed(0)}%`, lx, 11);
    }
  }
  function drawPlots() { PLOTS.forEach((p, i) => drawPlot(plotCanvases[i], p)); state.plotDraws++; }

  // ------------------------------------------------------------------ telemetry
  const dirty = { map: true, plots: true };
  function onTelemetry(b) {
    state.telemetryCount++; state.lastTelemetry = b;
    if (Array.isArray(b.x)) {
      state.robot = b.x;
      const last = state.path[state.path.length - 1];
      if (!last || Math.hypot(b.x[0] - last[0], b.x[1] - last[1]) > 0.01) {
        state.path.push([b.x[0], b.x[1], b.x[2]]);
        if (state.path.length > MAX_PATH) state.path.splice(0, state.path.length - MAX_PATH);
      }
    }
    const s = { t: typeof b.t_wall === "number" ? b.t_wall : Date.now() / 1000, status: b.status, perception: b.perception === true };
    for (const k of ["h_s", "psi1", "h_pi", "h_eta", "delta_pi", "delta_eta", "lambda_s", "lambda_pi", "lambda_eta", "qp_ms"]) s[k] = b[k];
    state.samples.push(s);
    if (state.samples.length > MAX_SAMPLES) state.samples.splice(0, state.samples.length - MAX_SAMPLES);
    if (b.goal_id && b.goal_status) {
      if (!state.goal || b.goal_id !== state.goal.id) setGoal({ id: b.goal_id, status: b.goal_status });
      else if (state.goal.status !== b.goal_status) setGoal({ id: b.goal_id, status: b.goal_status });
    }
    // a newer plan than the page has (a dropped record, a reload): fetch it
    if (typeof b.plan_version === "number" && b.plan_version > 0 && b.goal_id &&
        (!state.plan || state.plan.goal_id !== b.goal_id || b.plan_version > state.plan.plan_version)) loadPlan();
    trackProgress(s.t);
    dirty.map = dirty.plots = true;
  }
  function trackProgress(t) {  // the best distance to the running goal (active or replanning), and when it last shrank
    const g = state.goal, r = state.robot;
    if (!g || FINAL_GOAL.has(g.status) || !g.position || !r || state.paused) { state.progress = null; return; }
    const d = Math.hypot(r[0] - g.position[0], r[1] - g.position[1], r[2] - g.position[2]);
    const p = state.progress;
    if (!p || p.goal !== g.id || d < p.d - config.noProgressM) state.progress = { goal: g.id, d, t, last: t };
    else p.last = t;
  }

  // ------------------------------------------------------------------ banner (trapped / unsafe)
  function evaluateAlerts() {
    const alerts = [];
    const S = state.samples;
    if (S.length) {
      const tEnd = S[S.length - 1].t, t0 = tEnd - config.badWindowS;
      const bad = {};
      for (let i = S.length - 1; i >= 0 && S[i].t >= t0; i--) {
        if (!BAD_STATUSES[S[i].status]) continue;
        const dt = i + 1 < S.length ? Math.min(S[i + 1].t - S[i].t, 0.25) : 0.02;  // a tick's share of the time
        bad[S[i].status] = (bad[S[i].status] || 0) + Math.max(dt, 0);
      }
      const total = Object.values(bad).reduce((a, b) => a + b, 0);
      if (total > config.badS) {
        const names = Object.entries(bad).sort((a, b) => b[1] - a[1]).map(([k, v]) => `${k} (${BAD_STATUSES[k]}) ${v.toFixed(1)} s`);
        alerts.push({ kind: "status", text: `filter not ok for ${total.toFixed(1)} s of the last ${config.badWindowS} s: ${names.join(", ")}` });
      }
      const b = state.lastTelemetry;
      if (b && typeof b.h_s === "number" && b.h_s < 0) alerts.push({ kind: "h_s", text: `inside the unsafe set: h_s = ${b.h_s.toFixed(3)} < 0` });
    }
    const g = state.goal;
    if (g && g.status === "unreachable") alerts.push({ kind: "unreachable", text: `goal ${g.id} unreachable: ${g.reason || "no route"}` });
    if (g && g.status === "aborted") alerts.push({ kind: "aborted", text: `goal ${g.id} aborted: ${g.reason || "no reason given"}` });
    const p = state.progress;
    if (g && !FINAL_GOAL.has(g.status) && p && p.goal === g.id && p.last - p.t > config.noProgressS)
      alerts.push({ kind: "no_progress", text: `no progress to goal ${g.id} for ${(p.last - p.t).toFixed(0)} s (${p.d.toFixed(2)} m to go): trapped?` });
    state.alerts = alerts;
    const el = $("alert-banner");
    const text = alerts.map((a) => a.text).join(" \u00b7 ");
    el.hidden = !alerts.length;
    el.dataset.kinds = alerts.map((a) => a.kind).join(" ");
    if ($("alert-text").textContent !== text) $("alert-text").textContent = text;
  }
  // the goal's z: the robot's flying height (its z when first heard of: the graph starts it at the
  // scene's fly height), until the user types one
  $("goal-z").addEventListener("input", () => { $("goal-z").dataset.edited = "1"; });
  function defaultGoalZ(z) {
    const el = $("goal-z");
    if (el.dataset.edited === "1" || state.goalZSet || !Number.isFinite(z)) return;
    state.goalZSet = true; el.value = String(Math.round(z * 100) / 100);
  }
  function onRecord(rec) {
    state.wsRecords++;
    const b = rec.body || {};
    switch (rec.topic) {
      case "ctrl.telemetry": onTelemetry(b); break;
      case "sim.state":
        state.heading = Array.isArray(b.heading) ? b.heading : null; state.paused = !!b.paused;
        if (!state.lastTelemetry && Array.isArray(b.x)) { state.robot = b.x; dirty.map = true; }
        if (Array.isArray(b.x) && b.x.length >= 3) defaultGoalZ(b.x[2]);
        if (typeof b.t === "number") {  // the simulator line follows the simulated time
          state.simT = b.t;
          $("sim-status").textContent = (state.paused ? "paused" : "running") + `, t=${b.t.toFixed(1)} s`;
        }
        break;
      case "ctrl.goal_status":  // this page's goal, or a newer one set elsewhere (CLI, another page)
        setGoal({ id: b.id, status: b.status, reason: b.reason || null, position: b.position, tolerance: b.tolerance });
        break;
      case "plan.path": setPlan(b); break;
      case "map.version": if (b.version !== state.mapVersion) loadMap(); break;
      case "eig.directions":
        state.eig = b;
        if (Array.isArray(b.nbv_position)) state.nbv = { position: b.nbv_position, yaw: b.nbv_yaw };
        dirty.map = true; break;
    }
  }
  let wsDelay = 500;
  function connect() {
    const url = new URL("telemetry", location.href); url.protocol = location.protocol === "https:" ? "wss:" : "ws:";
    const ws = new WebSocket(url);
    ws.onopen = () => { state.ws = "open"; wsDelay = 500; setWs(); loadGoals().then(loadPlan); };
    ws.onmessage = (ev) => { try { onRecord(JSON.parse(ev.data)); } catch (err) { console.warn("bad record", err); } };
    ws.onclose = () => { state.ws = "closed"; setWs(); setTimeout(connect, wsDelay); wsDelay = Math.min(wsDelay * 2, 5000); };
  }
  function setWs() {
    const el = $("ws-state");
    el.textContent = "telemetry: " + (state.ws === "open" ? "live" : state.ws === "closed" ? "reconnecting" : state.ws);
    el.className = "pill " + (state.ws === "open" ? "on" : "off");
  }

  // ------------------------------------------------------------------ frame loop (~15 Hz: cheap on small machines)
  setInterval(() => {
    evaluateAlerts();
    if (dirty.map) { dirty.map = false; keepRobotInView(); drawMap(); showGoal(); $("plan-info").textContent = planInfo(); }
    if (dirty.plots) {
      dirty.plots = false; drawPlots();
      const r = state.robot;
      $("robot-readout").textContent = r ? `robot [${r.slice(0, 3).map((v) => v.toFixed(2)).join(", ")}]` +
        (state.lastTelemetry ? `  ${state.lastTelemetry.status}  h_s=${state.lastTelemetry.h_s == null ? "-" : state.lastTelemetry.h_s.toFixed(3)}` : "") : "";
      $("plot-info").textContent = `${state.samples.length} samples, ${state.telemetryCount} telemetry records`;
    }
  }, 66);

  window.dashboard = { state, config, view, worldToCanvas, canvasToWorld, worldToClient, loadMap, loadParams, loadPlan, drawPlots,
                       loadGoals, sendGoal, applyParams, evaluateAlerts };
  if (!state.token) askToken("");
  connect(); loadParams(); pollHealth(); setInterval(pollHealth, 2000);
  loadGoals().then(loadPlan);  // a reload keeps the goal and its route (again on every WebSocket (re)connect)
})();
