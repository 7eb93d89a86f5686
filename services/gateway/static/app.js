// AgentVLN dashboard: submit an instruction, follow its events (SSE), see what the VLM saw and chose.
"use strict";

const $ = (id) => document.getElementById(id);
const state = { robot: null, task: null, source: null, frame: new Image(), lastDecision: null, mapTimer: null };

// The token comes from the URL fragment (#token=..., which `agentvln up` prints) or the field.
(function initToken() {
  const fromHash = new URLSearchParams(location.hash.slice(1)).get("token");
  if (fromHash) { sessionStorage.setItem("agentvln-token", fromHash); history.replaceState(null, "", location.pathname); }
  $("token").value = sessionStorage.getItem("agentvln-token") || "";
  $("token").addEventListener("change", () => sessionStorage.setItem("agentvln-token", $("token").value.trim()));
})();

function token() { return $("token").value.trim(); }

async function api(method, path, body) {
  const headers = { "Accept": "application/json" };
  if (token()) headers["Authorization"] = "Bearer " + token();
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const res = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  const data = res.headers.get("content-type")?.includes("json") ? await res.json() : null;
  if (!res.ok) throw new Error((data && data.detail) || `${res.status} ${res.statusText}`);
  return data;
}

function withToken(path) {
  return token() ? `${path}${path.includes("?") ? "&" : "?"}access_token=${encodeURIComponent(token())}` : path;
}

// -- robot status and e-stop -------------------------------------------------------------------

async function refreshRobot() {
  try {
    const robots = await api("GET", "/v1/robots");
    const robot = robots.find((r) => r.brain) || robots[0];
    if (!robot) return;
    state.robot = robot.robot;
    const pill = $("robot-status");
    pill.textContent = `${robot.robot}: brain ${robot.brain ? "up" : "down"}${robot.estop ? " · E-STOP" : ""}`;
    pill.className = "pill " + (robot.brain && !robot.estop ? "ok" : "down");
    setEstop(robot.estop);
  } catch (err) { $("robot-status").textContent = "gateway: " + err.message; }
}

function setEstop(engaged) {
  const b = $("estop");
  b.setAttribute("aria-pressed", String(engaged));
  b.textContent = engaged ? "RELEASE E-STOP" : "E-STOP";
}

$("estop").addEventListener("click", async () => {
  const engaged = $("estop").getAttribute("aria-pressed") === "true";
  try {
    const robot = state.robot ? `?robot=${encodeURIComponent(state.robot)}` : "";
    const status = engaged ? await api("DELETE", "/v1/estop" + robot)
                           : await api("POST", "/v1/estop", { robot: state.robot, reason: "dashboard" });
    setEstop(status.engaged);
    refreshRobot();
  } catch (err) { $("submit-error").textContent = "e-stop: " + err.message; }
});

// -- tasks -------------------------------------------------------------------------------------

$("submit-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  $("submit-error").textContent = "";
  const instruction = $("instruction").value.trim();
  if (!instruction) { $("submit-error").textContent = "type an instruction first"; return; }
  try {
    const task = await api("POST", "/v1/tasks", { instruction, robot: state.robot || undefined });
    await refreshTasks();
    selectTask(task.task_id);
  } catch (err) { $("submit-error").textContent = err.message; }
});

$("cancel").addEventListener("click", async () => {
  if (!state.task) return;
  try { await api("DELETE", `/v1/tasks/${state.task}`); } catch (err) { $("submit-error").textContent = err.message; }
});

async function refreshTasks() {
  try {
    const page = await api("GET", "/v1/tasks?limit=30");
    const list = $("tasks");
    list.replaceChildren(...page.data.map((t) => {
      const li = document.createElement("li");
      li.dataset.taskId = t.task_id;
      li.className = t.task_id === state.task ? "selected" : "";
      const when = new Date(t.created * 1000).toLocaleTimeString();
      li.innerHTML = `<span class="state ${t.state}"></span> <span class="text"></span><div class="when"></div>`;
      li.querySelector(".state").textContent = t.state;
      li.querySelector(".text").textContent = t.instruction || "(submitted elsewhere)";
      li.querySelector(".when").textContent = `${when} · ${t.decisions} decisions · ${t.task_id}`;
      li.addEventListener("click", () => selectTask(t.task_id));
      return li;
    }));
  } catch (err) { /* shown by the robot pill */ }
}

async function selectTask(taskId) {
  if (state.source) state.source.close();
  state.task = taskId;
  state.lastDecision = null;
  $("timeline").replaceChildren();
  $("event-count").textContent = "";
  document.querySelectorAll("#tasks li").forEach((li) => li.classList.toggle("selected", li.dataset.taskId === taskId));
  const task = await api("GET", `/v1/tasks/${taskId}`);
  showTask(task.state, task.reason, task.instruction, taskId);
  const source = new EventSource(withToken(`/v1/tasks/${taskId}/events`));
  state.source = source;
  let count = 0;
  const onEvent = (msg) => {
    const event = JSON.parse(msg.data);
    count += 1;
    $("event-count").textContent = `(${count} events)`;
    if (event.state) showTask(event.state, event.state === "running" ? "" : event.message);
    if (event.kind === "decision") addDecision(event);
    if (event.kind === "state" && ["succeeded", "failed", "cancelled"].includes(event.state)) {
      source.close();
      refreshTasks();
      refreshMap();
    }
  };
  source.addEventListener("state", onEvent);
  source.addEventListener("decision", onEvent);
  source.onerror = () => { if (source.readyState === EventSource.CLOSED) state.source = null; };
  refreshMap();
}

function showTask(taskState, reason, instruction, taskId) {
  const s = $("task-state");
  s.textContent = taskState;
  s.className = "state " + taskState;
  $("task-reason").textContent = reason || "";
  if (instruction !== undefined) $("task-instruction").textContent = instruction;
  if (taskId) $("task-id").textContent = taskId;
  $("cancel").disabled = !["queued", "running"].includes(taskState);
}

// -- decisions: timeline and the camera view ----------------------------------------------------

function addDecision(event) {
  const d = event.data;
  const li = document.createElement("li");
  li.className = "decision";
  const head = document.createElement("div");
  const lat = d.latency || {};
  head.innerHTML = `<span class="stage"></span> <span class="muted"></span>`;
  head.querySelector(".stage").textContent = `#${d.decision} ${event.message}`;
  head.querySelector(".muted").textContent =
    `policy ${ms(lat.policy_s)} · skill ${ms(lat.skill_s)} · perceive ${ms(lat.perceive_s)} · steps ${d.steps}`;
  li.appendChild(head);
  for (const q of d.queries || []) {
    const qa = document.createElement("div");
    qa.className = "qa";
    qa.textContent = `asked ${q.call.skill} ${JSON.stringify(q.call.arguments)} → ${q.answer}`;
    li.appendChild(qa);
  }
  li.appendChild(codeLine("VLM: ", d.raw));
  if (d.call) li.appendChild(codeLine("call: ", `${d.call.skill} ${JSON.stringify(d.call.arguments)}`));
  if (d.result) li.appendChild(codeLine("result: ", d.result.reason || d.result.error || JSON.stringify(d.result)));
  $("timeline").prepend(li);
  state.lastDecision = event;
  drawCamera(event);
}

function codeLine(label, text) {
  const div = document.createElement("div");
  const code = document.createElement("code");
  code.textContent = text === undefined || text === null ? "" : String(text);
  div.append(label, code);
  return div;
}

function ms(s) { return typeof s === "number" ? `${Math.round(s * 1000)} ms` : "–"; }

function chosenPixel(d) {
  if (d.parsed && Array.isArray(d.parsed.pixel)) return d.parsed.pixel;
  const args = (d.call && d.call.arguments) || {};
  if (Array.isArray(args.pixel)) return args.pixel;
  if (args.waypoint && Array.isArray(args.waypoint.pixel)) return args.waypoint.pixel;
  return null;
}

function drawCamera(event) {
  const d = event.data;
  const canvas = $("camera");
  const ctx = canvas.getContext("2d");
  const [w, h] = d.image_size || [640, 480];
  const paint = () => {
    canvas.width = w; canvas.height = h;
    if (state.frame.complete && state.frame.naturalWidth) ctx.drawImage(state.frame, 0, 0, w, h);
    else { ctx.fillStyle = "#000"; ctx.fillRect(0, 0, w, h); }
    ctx.lineWidth = 3;
    (d.candidates || []).forEach(([u, v], i) => {
      ctx.beginPath(); ctx.arc(u, v, 10, 0, 2 * Math.PI);
      ctx.fillStyle = "rgba(255, 214, 10, 0.85)"; ctx.fill();
      ctx.fillStyle = "#000"; ctx.font = "bold 12px sans-serif"; ctx.textAlign = "center"; ctx.fillText(String(i), u, v + 4);
    });
    const target = chosenPixel(d);
    if (target) {
      ctx.beginPath(); ctx.arc(target[0], target[1], 16, 0, 2 * Math.PI);
      ctx.strokeStyle = "#ff3b30"; ctx.stroke();
      ctx.beginPath(); ctx.moveTo(target[0] - 22, target[1]); ctx.lineTo(target[0] + 22, target[1]);
      ctx.moveTo(target[0], target[1] - 22); ctx.lineTo(target[0], target[1] + 22); ctx.stroke();
    }
    canvas.dataset.decision = String(d.decision);
  };
  if (d.frame_url) { state.frame = new Image(); state.frame.onload = paint; state.frame.src = withToken(d.frame_url); }
  paint();
}

function refreshMap() {
  if (!state.robot) return;
  $("map").src = withToken(`/v1/robots/${encodeURIComponent(state.robot)}/map.png?t=${Date.now()}`);
}

// -- polling for what SSE does not carry --------------------------------------------------------

async function tick() {
  await refreshRobot();
  if (state.source) refreshMap();
}

(async function start() {
  await refreshRobot();
  await refreshTasks();
  const first = document.querySelector("#tasks li");
  if (first) selectTask(first.dataset.taskId);
  setInterval(tick, 2000);
  setInterval(refreshTasks, 5000);
})();
