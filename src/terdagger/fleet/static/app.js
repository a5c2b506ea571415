// terdagger fleet dashboard: renders the websocket's snapshots; "take over" drives a robot's goal pose.
"use strict";
const params = new URLSearchParams(location.search);
const tokenInput = document.getElementById("token");
tokenInput.value = params.get("token") || "";
let controlled = null; // the robot this page took over
let last = null;

function message(text) { document.getElementById("message").textContent = text; }

async function control(robot, action, body) {
  const res = await fetch(`/api/robots/${robot}/${action}`, {
    method: "POST",
    headers: { "Authorization": `Bearer ${tokenInput.value}`, "Content-Type": "application/json" },
    body: JSON.stringify(body || {}),
  });
  if (!res.ok) {
    const detail = await res.json().catch(() => ({}));
    message(`${action} robot ${robot}: ${res.status} ${detail.detail || ""}`);
    return null;
  }
  return res.json();
}

async function takeOver(robot) {
  if (await control(robot, "takeover")) { controlled = robot; message(`you drive robot ${robot}`); }
}

async function handBack(robot) {
  if (await control(robot, "handback")) { controlled = null; message(`robot ${robot} handed back`); }
}

function tile(r) {
  let el = document.getElementById(`robot-${r.robot}`);
  if (!el) {
    el = document.createElement("div");
    el.className = "tile";
    el.id = `robot-${r.robot}`;
    el.innerHTML = `<div class="head"><span>robot ${r.robot}</span><span class="state"></span></div>
      <img class="thumb" alt="robot ${r.robot} front camera">
      <canvas class="spark" width="200" height="40"></canvas>
      <div class="info"></div>
      <button class="takeover">take over</button> <button class="handback">hand back</button>`;
    el.querySelector(".takeover").onclick = () => takeOver(r.robot);
    el.querySelector(".handback").onclick = () => handBack(r.robot);
    document.getElementById("tiles").appendChild(el);
  }
  return el;
}

function sparkline(canvas, scores, threshold) {
  const ctx = canvas.getContext("2d");
  const w = canvas.width, h = canvas.height;
  ctx.clearRect(0, 0, w, h);
  if (!scores.length) return;
  const top = Math.max(threshold * 1.5, ...scores, 1e-9);
  const y = (v) => h - 2 - (h - 4) * Math.max(0, v) / top;
  ctx.strokeStyle = "#c0392b"; ctx.setLineDash([3, 3]); ctx.beginPath();
  ctx.moveTo(0, y(threshold)); ctx.lineTo(w, y(threshold)); ctx.stroke(); ctx.setLineDash([]);
  ctx.strokeStyle = "#2e86de"; ctx.beginPath();
  scores.forEach((v, k) => { const x = (k / Math.max(1, scores.length - 1)) * w; k ? ctx.lineTo(x, y(v)) : ctx.moveTo(x, y(v)); });
  ctx.stroke();
}

function fmt(v, d = 2) { return v === null || v === undefined ? "–" : (typeof v === "number" ? v.toFixed(d) : String(v)); }

function render(s) {
  last = s;
  const slow = !s.slowdown ? "" : s.slowdown >= 1 ? `${s.slowdown.toFixed(2)}x slower than real time`
    : `${(1 / s.slowdown).toFixed(2)}x faster than real time`;
  document.getElementById("clock").textContent =
    `sim ${s.t_s.toFixed(1)} s · wall ${s.wall_s.toFixed(1)} s · ${slow}${s.done ? " · done" : ""}`;
  document.getElementById("clock").dataset.slowdown = s.slowdown || "";
  for (const r of s.robots) {
    const el = tile(r);
    el.dataset.state = r.state;
    el.dataset.updates = String(Number(el.dataset.updates || 0) + 1);
    el.classList.toggle("next", s.next === r.robot);
    el.classList.toggle("spacemouse", !!s.spacemouse && s.spacemouse.robot === r.robot);
    el.querySelector(".state").textContent = r.state;
    el.querySelector(".info").textContent =
      `episode ${Math.min(r.episode + 1, r.episodes)}/${r.episodes} · seed ${r.seed} · step ${r.step} · ` +
      `idle ${r.idle_s.toFixed(1)} s` + (r.human !== null ? ` · human ${r.human}` : "") +
      (r.goal_pose ? ` · goal ${r.goal_pose.slice(0, 3).map((v) => (1000 * v).toFixed(1)).join(", ")} mm` : "");
    el.dataset.simTime = String(s.t_s);
    sparkline(el.querySelector(".spark"), r.scores, r.threshold);
    el.querySelector(".takeover").disabled = !(r.state === "waiting" || r.state === "running");
    el.querySelector(".handback").disabled = !(r.state === "helped" && controlled === r.robot);
  }
  const sm = document.getElementById("spacemouse");
  sm.hidden = !s.spacemouse;
  if (s.spacemouse) {
    sm.textContent = "A SpaceMouse on the server drives " +
      (s.spacemouse.robot === null ? "the robot taken over last (none now)" : `robot ${s.spacemouse.robot}`) +
      "; its left button hands it back.";
  }
  const q = document.getElementById("queue");
  q.innerHTML = "";
  for (const r of s.queue) {
    const li = document.createElement("li");
    li.textContent = `robot ${r.robot}: score ${fmt(r.score)} at ${r.t_s.toFixed(1)} s${r.constraint ? " (force limit)" : ""}`;
    q.appendChild(li);
  }
  const m = s.metrics;
  const rows = [["policy", m.policy], ["episodes", m.episodes], ["successes", m.successes],
    ["idle fraction", fmt(m.idle_fraction, 3)], ["human s / robot-hour", fmt(m.human_s_per_robot_hour, 0)],
    ["successes / human-minute", fmt(m.successes_per_human_minute)], ["insertions / hour", fmt(m.successes_per_hour, 1)],
    ["false alarms / episode", fmt(m.false_alarms_per_episode)], ["ROHE", fmt(m.rohe)],
    ["corrections stored", s.corrections]];
  document.getElementById("metrics").innerHTML = rows.map(([k, v]) => `<tr><td>${k}</td><td>${v}</td></tr>`).join("");
  if (controlled !== null && s.robots[controlled].state !== "helped") {
    message(`robot ${controlled}: ${s.robots[controlled].last_outcome || "released"}`);
    controlled = null;
  }
}

function refreshThumbs() {
  if (last) for (const r of last.robots) {
    const img = document.querySelector(`#robot-${r.robot} .thumb`);
    if (img && (r.state !== "done" || !img.src)) img.src = `/api/robots/${r.robot}/thumbnail.jpg?t=${Date.now()}`;
  }
}
setInterval(refreshThumbs, 1000);

function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.onmessage = (ev) => render(JSON.parse(ev.data));
  ws.onclose = () => { document.getElementById("clock").textContent = "disconnected; retrying…"; setTimeout(connect, 1000); };
}
connect();

// keys (by code, so Shift / Alt do not change them): translation and rotation of the goal, base frame
const MOVES = { ArrowUp: [1, 0, 0], ArrowDown: [-1, 0, 0], ArrowLeft: [0, 1, 0], ArrowRight: [0, -1, 0],
  PageUp: [0, 0, 1], PageDown: [0, 0, -1], KeyW: [0, 0, 1], KeyS: [0, 0, -1] };
const TURNS = { KeyA: [1, 0, 0], KeyD: [-1, 0, 0], KeyZ: [0, 1, 0], KeyC: [0, -1, 0], KeyQ: [0, 0, 1], KeyE: [0, 0, -1] };
let pending = Promise.resolve();
document.addEventListener("keydown", (ev) => {
  if (controlled === null || ev.target === tokenInput || !(ev.code in MOVES || ev.code in TURNS)) return;
  ev.preventDefault();
  const scale = ev.shiftKey ? 10 : ev.altKey ? 0.1 : 1; // 1 mm or 0.5 degree per press
  const robot = controlled;
  let body;
  if (ev.code in MOVES) {
    const [x, y, z] = MOVES[ev.code].map((v) => v * 0.001 * scale);
    body = { dx_m: x, dy_m: y, dz_m: z };
  } else {
    const [x, y, z] = TURNS[ev.code].map((v) => v * (0.5 * Math.PI / 180) * scale);
    body = { drx_rad: x, dry_rad: y, drz_rad: z };
  }
  pending = pending.then(() => control(robot, "jog", body));
});

// Gamepad API: left stick x / y, right stick vertical z, 20 mm/s at full deflection, sent at 10 Hz.
setInterval(() => {
  if (controlled === null || !navigator.getGamepads) return;
  const pad = [...navigator.getGamepads()].find((p) => p);
  if (!pad) return;
  const dead = (v) => (Math.abs(v) < 0.15 ? 0 : v);
  const v = 0.020 * 0.1; // m per 100 ms at full deflection
  const d = [-dead(pad.axes[1] || 0) * v, -dead(pad.axes[0] || 0) * v, -dead(pad.axes[3] || 0) * v];
  if (d.some((x) => x !== 0)) control(controlled, "jog", { dx_m: d[0], dy_m: d[1], dz_m: d[2] });
}, 100);
