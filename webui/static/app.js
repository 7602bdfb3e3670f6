// capnav physician UI: login, the workflow, the live 3-D view, goals, tele-op, telemetry,
// history. The daemon is the single source of truth: this page shows /api/status (polled)
// and the WebSocket telemetry, and every button maps to one documented API call.

import { Api, ApiError, Live, storedToken, storeToken } from "./api.js";
import { View3D } from "./view3d.js";
import { StripChart } from "./plots.js";
import { Teleop } from "./teleop.js";
import { GoalList, ProgressTable, parseVisits } from "./goals.js";
import { History } from "./history.js";
import { ACTUATION_NAMES, METHOD_NAMES } from "./names.js";

const $ = (id) => document.getElementById(id);

const STATUS_PERIOD_MS = 500;
const LEASE_RENEW_MS = 10000;
const DOM_PERIOD_MS = 125; // text readouts refresh at 8 Hz
const CHART_PERIOD_MS = 100; // the charts scroll through 30 s: 10 redraws a second are smooth
// The 3-D view redraws on the animation frame after each telemetry frame (up to 30 Hz).
const TELEMETRY_RATE_HZ = Number(new URLSearchParams(location.search).get("rate")) || 30;
const LOOP_NAMES = ["sensor", "localization", "control", "robot", "motor"];

const STEPS = ["insertion", "path", "goals", "withdrawal"];
const STEP_OF_STATE = {
  idle: "insertion",
  ready: "insertion",
  insertion: "insertion",
  path: "path",
  goals: "goals",
  withdrawal: "withdrawal",
  complete: "withdrawal",
};
const PATH_STATES = new Set(["goals", "withdrawal", "complete"]);
// Before an insertion starts there is nothing recorded to draw.
const NO_TRAIL_STATES = new Set(["idle", "ready"]);
const STEP_ACTIONS = {
  insertion: ["calibrate", "register", "start_insertion", "pause", "resume", "finish_insertion", "abort"],
  path: ["generate_path", "abort", "end_examination"],
  goals: ["start_withdrawal", "abort", "end_examination"],
  withdrawal: [
    "start_withdrawal", "pause", "resume", "set_method", "confirm_goal", "abort", "reset", "end_examination",
  ],
};
const ACTION_LABELS = {
  calibrate: "Calibrate",
  register: "Register arm",
  start_insertion: "Start insertion",
  pause: "Pause",
  resume: "Resume",
  finish_insertion: "Finish insertion",
  generate_path: "Generate path",
  start_withdrawal: "Start withdrawal",
  set_method: "Apply method",
  confirm_goal: "Confirm goal reached",
  abort: "Abort",
  reset: "Go again",
  end_examination: "End examination",
  acknowledge: "Acknowledge",
};
const STEP_HINTS = {
  insertion:
    "Insertion: calibrate first, with the capsule and the actuator's magnet away from the sensor array " +
    "(it captures the background field). Once per set-up, with the patient and the capsule away, register the arm " +
    "(it carries the magnet over the array and measures where it really is). " +
    "Automatic propulsion then pushes the capsule through the tube and records its positions. " +
    "Start, pause and resume as needed; finish when the capsule has reached the far end.",
  path: "Path: the recorded positions become a smooth path. Generate it.",
  goals:
    "Goals: click on the green path in the 3-D view to add a goal (it snaps to the path). " +
    "Name, reorder or delete goals, choose the withdrawal method, then start withdrawal.",
  withdrawal:
    "Withdrawal: the capsule is driven to each goal in turn; the results appear below. " +
    "With tele-operation, drive it with the jog pad or the keys and confirm each goal. " +
    "End the examination (it stays in the history) to start the next.",
};

// ----- page state -----
const ui = {
  api: null,
  live: null,
  me: null,
  status: null,
  telemetry: null,
  examinationId: undefined,
  pathLoaded: false,
  pathLoading: false,
  goals: [],
  results: [],
  timers: [],
  statusBusy: false,
  ticks: 0,
  lastDom: 0,
  lastCharts: 0,
  methodShown: null, // the daemon's method when the select last followed it
  statusFailures: 0, // status polls failed in a row
  offline: false, // the daemon cannot be reached: the display is frozen
  jogRefused: null, // {detail, at}: the daemon's last refusal of a jog
  jogIds: 0,
  pendingGoals: [], // {s, name} of goals picked but not yet in the list
};
const stats = { telemetry: 0, frames: 0, renderMs: 0, renderMax: 0, jogs: 0 };

const view = new View3D($("view3d"));
const charts = {
  speed: new StripChart($("plot-speed"), [{ name: "|v|" }], { min: 0, digits: 2 }),
  residual: new StripChart($("plot-residual"), [{ name: "residual" }], { min: 0, digits: 2 }),
  quality: new StripChart($("plot-quality"), [{ name: "quality" }], { min: 0, max: 1, digits: 2 }),
  force: new StripChart($("plot-force"), [{ name: "|F|" }, { name: "Fx" }, { name: "Fy" }, { name: "Fz" }], {
    digits: 1,
  }),
  loops: new StripChart($("plot-loops"), LOOP_NAMES.map((name) => ({ name })), { min: 0, digits: 1 }),
};
const goalList = new GoalList($("goal-list"), {
  rename: (goal, name) =>
    command(() => operation("rename_goal", { id: goal.id, name }, () => ui.api.patch(`/api/goals/${goal.id}`, { name })), refreshGoals),
  remove: (goal) =>
    command(() => operation("delete_goal", { id: goal.id }, () => ui.api.del(`/api/goals/${goal.id}`)), refreshGoals),
  reorder: (ids) =>
    command(() => operation("order_goals", { ids }, () => ui.api.put("/api/goals/order", { ids })), refreshGoals),
});
const progress = new ProgressTable($("progress").querySelector("tbody"));
const history = new History($("history-table").querySelector("tbody"), $("history-detail"), () => ui.api, logEvent);
const teleop = new Teleop($("jogpad"), $("jog-speed"), $("jog-speed-text"), $("jog-active"), sendJog, jogReason);

window.capnav = { ui, view, charts, stats, teleop };

// ----- small helpers -----
function mm(v, digits = 1) {
  return (v * 1000).toFixed(digits);
}
function vecMm(p) {
  return p ? `(${mm(p[0])}, ${mm(p[1])}, ${mm(p[2])}) mm` : "—";
}
function vecUnit(p) {
  return p ? `(${p[0].toFixed(2)}, ${p[1].toFixed(2)}, ${p[2].toFixed(2)})` : "—";
}
function norm(v) {
  return v ? Math.hypot(v[0], v[1], v[2]) : NaN;
}
function distance(a, b) {
  return Math.hypot(a[0] - b[0], a[1] - b[1], a[2] - b[2]);
}
function isObserver() {
  return ui.me !== null && ui.me.role !== "operator";
}
function lease() {
  return ui.status ? ui.status.lease : null;
}
function iHoldLease() {
  const l = lease();
  return l !== null && l !== undefined && ui.me !== null && l.holder === ui.me.name;
}
function leaseHeldByOther() {
  const l = lease();
  return l !== null && l !== undefined && ui.me !== null && l.holder !== ui.me.name;
}

export function logEvent(text, kind = "info") {
  const list = $("events");
  const li = document.createElement("li");
  li.className = kind;
  // Offline the station's clock is not known: its last reading would date the line wrongly.
  const t = ui.offline ? "(offline)" : ui.status ? `${ui.status.t_s.toFixed(1)} s` : "";
  li.textContent = `${t}  ${text}`;
  list.prepend(li);
  while (list.children.length > 60) list.lastChild.remove();
}

// One daemon operation: over the WebSocket when it is open (a refusal comes back as a result
// frame, not as an HTTP error the browser logs), else through its REST route.
async function operation(name, params, rest) {
  if (ui.live && ui.live.open) {
    const result = await ui.live.action(name, params);
    if (!result.ok) throw new ApiError(result.status, result.detail);
    return result.data;
  }
  return rest();
}

// Runs an API call; errors are shown, never thrown into the page.
async function command(call, then) {
  try {
    await ensureLease();
    const result = await call();
    if (then) await then();
    return result;
  } catch (error) {
    const text = error instanceof ApiError ? `refused: ${error.detail}` : String(error);
    logEvent(text, "error");
    showRefusal(text);
    return null;
  } finally {
    refreshStatus();
  }
}

// ----- login -----
function showLogin(message) {
  $("login").hidden = false;
  $("login-error").textContent = message || "";
  $("login-token").focus();
}

async function login(token) {
  const api = new Api(token);
  let me;
  try {
    me = await api.get("/api/whoami");
  } catch (error) {
    storeToken(null);
    showLogin(error.status === 401 ? "This token is not valid." : `Cannot log in: ${error.detail}`);
    return;
  }
  storeToken(token);
  ui.api = api;
  ui.me = me;
  $("login").hidden = true;
  $("user").textContent = `${me.name} (${me.role})`;
  document.body.classList.toggle("observer", isObserver());
  $("observer-note").hidden = !isObserver();
  // An observer's choices would apply to nothing.
  for (const id of ["method", "visits", "jog-speed"]) $(id).disabled = isObserver();
  await start();
}

async function start() {
  try {
    view.setGeometry(await ui.api.get("/api/geometry"));
  } catch (error) {
    logEvent(`geometry: ${error.detail || error}`, "error");
  }
  ui.live = new Live(ui.api.token, TELEMETRY_RATE_HZ, {
    telemetry: onTelemetry,
    event: onEvent,
    result: onResult,
    open: () => setConnected(true),
    close: () => setConnected(false),
  });
  await refreshStatus();
  ui.timers.push(setInterval(refreshStatus, STATUS_PERIOD_MS));
  ui.timers.push(setInterval(renewLease, LEASE_RENEW_MS));
}

function logout() {
  if (iHoldLease()) ui.api.del("/api/lease").catch(() => {});
  for (const t of ui.timers) clearInterval(t);
  ui.timers = [];
  if (ui.live) ui.live.close();
  ui.live = null;
  ui.me = null;
  ui.status = null;
  storeToken(null);
  setConnected(false);
  showLogin();
}

function setConnected(ok) {
  const pill = $("conn");
  pill.dataset.ok = String(ok);
  pill.textContent = ok ? `live ${TELEMETRY_RATE_HZ} Hz` : "offline";
}

// ----- status -----
// Status polls failed in a row before the page says the daemon is unreachable (1 s).
const OFFLINE_AFTER_FAILURES = 2;
const OFFLINE_REASON = "no connection to the daemon";

async function refreshStatus() {
  if (!ui.api || ui.statusBusy) return;
  ui.statusBusy = true;
  try {
    const status = await ui.api.get("/api/status");
    ui.statusFailures = 0;
    const wasOffline = ui.offline;
    const before = ui.status;
    setOffline(false);
    applyStatus(status);
    if (wasOffline) reportReconnection(before, status);
  } catch (error) {
    if (error.status === 401) logout();
    else if (++ui.statusFailures >= OFFLINE_AFTER_FAILURES) setOffline(true);
  } finally {
    ui.statusBusy = false;
  }
}

// Back in touch: what changed meanwhile. The station's clock starts again at a daemon's
// start, and a daemon resumes an interrupted examination in its goals step.
function reportReconnection(before, now) {
  let text = `connection to the daemon restored: the station is in ${now.state}`;
  if (before && now.t_s < before.t_s) {
    text = `the daemon was restarted while the connection was lost; the station is in ${now.state}`;
    if (before.state === "insertion" || before.state === "withdrawal") {
      text += `: the ${before.state} that was running was stopped`;
    }
  } else if (before && before.state !== now.state) {
    text += ` (it was in ${before.state})`;
  }
  logEvent(text, "error");
  showRefusal(text);
}

// The daemon cannot be reached: nothing on the page is live any more. Say so where it cannot
// be missed, and disable every command but STOP (which still tries both ways).
function setOffline(on) {
  if (ui.offline === on) return;
  ui.offline = on;
  document.body.classList.toggle("offline", on);
  const banner = $("offline-banner");
  banner.hidden = !on;
  if (!on) return;
  const t = ui.status ? ` since t = ${ui.status.t_s.toFixed(1)} s` : "";
  $("offline-text").textContent =
    `No connection to the daemon${t}: the display is frozen and commands are disabled. ` +
    "STOP still tries to reach it.";
  logEvent("connection to the daemon lost", "error");
  for (const { button, why } of actionButtons.values()) {
    button.disabled = true;
    button.title = OFFLINE_REASON;
    why.textContent = OFFLINE_REASON;
  }
  $("can-now").textContent = "Nothing can be done until the daemon answers again.";
  $("banner-ack").disabled = true;
  renderJog();
  goalList.render(ui.goals, OFFLINE_REASON, OFFLINE_REASON);
}

function applyStatus(status) {
  const previous = ui.status;
  ui.status = status;
  ui.ticks += 1;
  if (status.examination_id !== ui.examinationId) {
    // A new examination: forget the old path, trail, goals and results. The first status
    // of a page opened during one: draw the trail the insertion has recorded so far.
    if (ui.examinationId !== undefined) newExamination();
    else if (status.examination_id !== null && !NO_TRAIL_STATES.has(status.phase || status.state)) {
      loadRecordedTrail();
    }
    ui.examinationId = status.examination_id;
  }
  if (previous && previous.state !== "insertion" && status.state === "insertion" && !previous.paused
    && (previous.state === "idle" || previous.state === "ready")) {
    view.clearTrail();
  }
  // "phase" is the state under a latched fault or e-stop (the daemon's extension).
  const phase = status.phase || status.state;
  if (PATH_STATES.has(phase) && !ui.pathLoaded) loadPath();
  if (ui.pathLoaded && (phase === "idle" || phase === "ready" || phase === "insertion")) {
    ui.pathLoaded = false;
    view.setPath(null);
  }
  const stateChanged = !previous || previous.state !== status.state;
  if (ui.pathLoaded && (stateChanged || ui.ticks % 2 === 0)) refreshGoals();
  if ((status.state === "withdrawal" || status.state === "complete") && (stateChanged || ui.ticks % 2 === 0)) {
    refreshResults();
  }
  renderStatus();
}

function newExamination() {
  ui.pathLoaded = false;
  refreshGoals.forget();
  refreshResults.forget();
  ui.goals = [];
  ui.results = [];
  view.setPath(null);
  view.setRecorded([]);
  view.setGoals([]);
  view.clearTrail();
  goalList.render([], "");
  progress.render([], [], null, []);
}

async function loadRecordedTrail() {
  try {
    const recorded = await ui.api.get("/api/insertion");
    view.prependTrail(recorded.points_m);
  } catch (error) {
    logEvent(`could not load the insertion's trail: ${error.detail || error}`, "error");
  }
}

async function loadPath() {
  if (ui.pathLoading) return;
  ui.pathLoading = true;
  try {
    const path = await ui.api.get("/api/path");
    view.setPath(path);
    if (Array.isArray(path.insertion_m)) view.setRecorded(path.insertion_m);
    view.frame(path.points_m);
    ui.pathLoaded = true;
    await refreshGoals();
  } catch (error) {
    logEvent(`path: ${error.detail || error}`, "error");
  } finally {
    ui.pathLoading = false;
  }
}

// The periodic refresh and a command's follow-up refresh can be in flight together and
// answer in either order: only an answer newer than the last one applied is used, or a list
// fetched before a change (a reorder, a rename) would put the old list back after it.
function newestOnly(what, fetch, apply) {
  let issued = 0;
  let applied = 0;
  const refresh = async () => {
    const id = ++issued;
    try {
      const data = await fetch();
      if (id <= applied) return;
      applied = id;
      apply(data);
    } catch (error) {
      logEvent(`${what}: ${error.detail || error}`, "error");
    }
  };
  // Drops the answers still in flight (a new examination began).
  refresh.forget = () => {
    applied = issued;
  };
  return refresh;
}

const refreshGoals = newestOnly(
  "goals",
  () => ui.api.get("/api/goals"),
  (data) => {
    ui.goals = data.goals;
    renderGoals();
  },
);

const refreshResults = newestOnly(
  "results",
  () => ui.api.get("/api/results"),
  (data) => {
    ui.results = data.results;
    renderGoals();
  },
);

// ----- permissions: why something cannot be done now -----
function actionEntry(action) {
  return ui.status ? ui.status.actions.find((a) => a.action === action) : undefined;
}

function controlReason() {
  if (ui.offline) return OFFLINE_REASON;
  if (!ui.me) return "not logged in";
  if (isObserver()) return "Observer mode: read-only";
  const l = lease();
  if (leaseHeldByOther()) return `control is held by ${l.holder}`;
  return "";
}

function actionReason(action) {
  if (ui.offline) return OFFLINE_REASON;
  if (isObserver()) return "Observer mode: read-only";
  const entry = actionEntry(action);
  if (!entry) return ui.status ? "not offered by the daemon" : "no status yet";
  if (!entry.allowed) return entry.reason || "not allowed now";
  return controlReason();
}

// Goals are edited in the goals step, and again once a withdrawal is complete; a goal can
// also be renamed during a withdrawal (as the daemon allows).
const GOAL_EDIT_STATES = new Set(["goals", "complete"]);
const GOAL_RENAME_STATES = new Set(["goals", "complete", "withdrawal"]);

function goalsRenameReason() {
  const why = controlReason();
  if (why) return why;
  if (!ui.status || !GOAL_RENAME_STATES.has(ui.status.state)) return "goals are renamed once the path is generated";
  return "";
}

function goalsEditReason() {
  const why = controlReason();
  if (why) return why;
  if (ui.status && ui.status.state === "withdrawal") {
    return "during a withdrawal goals can only be renamed; the other edits in the Goals step (or after it)";
  }
  if (!ui.status || !GOAL_EDIT_STATES.has(ui.status.state)) {
    return "goals can be edited in the Goals step (or after a withdrawal)";
  }
  return "";
}

function jogReason() {
  const why = controlReason();
  if (why) return why;
  if (!ui.status) return "no status yet";
  if (ui.status.state === "fault" || ui.status.state === "estop") return "the station is stopped";
  // The daemon's rule: jogging drives a tele-operated visit. The status's method is the one
  // for the visits still to start; the running visit keeps its own (visit_method).
  const entry = actionEntry("jog");
  if (entry && !entry.allowed) return entry.reason || "jogging is not allowed now";
  const running = ui.status.visit_method;
  if (ui.status.state === "withdrawal" && running && running !== "teleop") {
    const next = ui.status.method === "teleop" ? "; tele-operation starts with the next visit" : "";
    return `the running visit is driven by ${METHOD_NAMES[running] || running}${next}`;
  }
  if (!entry && !(ui.status.state === "withdrawal" && (running || ui.status.method) === "teleop")) {
    return "jog needs a tele-operated withdrawal: choose Tele-operation and start withdrawal";
  }
  if (ui.status.paused) return "the withdrawal is paused";
  if (!ui.live || !ui.live.open) return "no live link";
  return "";
}

// ----- lease -----
async function ensureLease() {
  if (!ui.me || isObserver() || iHoldLease()) return;
  if (leaseHeldByOther()) throw new ApiError(409, `control is held by ${lease().holder}`);
  const got = await ui.api.post("/api/lease");
  if (ui.status) ui.status.lease = got;
}

async function renewLease() {
  if (iHoldLease()) {
    try {
      ui.status.lease = await ui.api.post("/api/lease");
    } catch (error) {
      logEvent(`lease: ${error.detail}`, "error");
    }
  }
}

// ----- workflow actions -----
const actionButtons = new Map();

function buildActionButtons() {
  const box = $("actions");
  for (const action of Object.keys(ACTION_LABELS)) {
    if (action === "acknowledge") continue;
    const wrap = document.createElement("div");
    wrap.className = "action";
    const button = document.createElement("button");
    button.type = "button";
    button.dataset.action = action;
    button.textContent = ACTION_LABELS[action];
    if (action === "abort") button.classList.add("danger");
    const why = document.createElement("span");
    why.className = "why";
    wrap.append(button, why);
    box.append(wrap);
    button.addEventListener("click", () => runAction(action));
    actionButtons.set(action, { wrap, button, why });
  }
}

function actionParams(action) {
  if (action === "start_withdrawal") {
    const params = { method: $("method").value };
    // The physician types list positions (from 1); the daemon takes goal ids.
    const visits = parseVisits($("visits").value, ui.goals.length);
    if (visits.error) throw new ApiError(422, visits.error);
    if (visits.value) params.visits = visits.value.map((i) => ui.goals[i].id);
    return params;
  }
  if (action === "set_method") return { method: $("method").value };
  // Asked in CONFIRM before anything is sent.
  if (action === "register") return { patient_and_capsule_away: true };
  return {};
}

// The last refusal, under the buttons that were pressed (the event list may be out of sight).
const REFUSAL_SHOWN_MS = 8000;

function showRefusal(text) {
  const line = $("last-refusal");
  line.textContent = text;
  line.hidden = false;
  clearTimeout(ui.refusalTimer);
  ui.refusalTimer = setTimeout(() => {
    line.hidden = true;
  }, REFUSAL_SHOWN_MS);
}

// Actions that cannot be undone ask first; a stop (abort, STOP) never does.
const CONFIRM = {
  register:
    "Register the arm? It carries the magnet through 27 poses 18\u201330 cm above the whole sensor array " +
    "for about two minutes. The patient and the capsule must be away from the array.",
  end_examination:
    "End this examination? It is closed for good (it stays in the history) and cannot be resumed.",
};

function describeResult(action, data) {
  if (action === "calibrate" && data && data.sensors !== undefined) {
    const dead = data.dead && data.dead.length ? `; dead: ${data.dead.join(", ")}` : "";
    const parked = data.actuator_field_T
      ? `; the parked magnet's ${(data.actuator_field_T * 1e6).toFixed(0)} µT subtracted`
      : "";
    return `${data.healthy} of ${data.sensors} sensors healthy, noise ${(data.noise_T * 1e6).toFixed(2)} µT${dead}${parked}`;
  }
  if (action === "register" && data && data.poses !== undefined) {
    return `started, ${data.poses} poses (its end is announced here)`;
  }
  return "done";
}

const REGISTRATION_PHASES = {
  moving: "moving to",
  measuring: "measuring at",
  returning: "returning from",
  fitting: "fitting",
};

// While the arm is registered, the step hint follows it pose by pose.
function registeringText(registration) {
  if (!registration || registration.state !== "running") return "";
  const phase = REGISTRATION_PHASES[registration.phase] || "starting";
  const where = registration.phase === "fitting" ? "" : ` pose ${registration.pose} of ${registration.poses}`;
  return `Registering the arm: ${phase}${where}. STOP ends it; nothing of it is then used.`;
}

async function runAction(action) {
  let params;
  try {
    params = actionParams(action);
  } catch (error) {
    logEvent(`${ACTION_LABELS[action]}: ${error.detail}`, "error");
    showRefusal(`${ACTION_LABELS[action]}: ${error.detail}`);
    return;
  }
  if (CONFIRM[action] && !window.confirm(CONFIRM[action])) return;
  await command(async () => {
    const data = await operation(action, params, () => ui.api.post(`/api/workflow/${action}`, params));
    logEvent(`${ACTION_LABELS[action] || action}: ${describeResult(action, data)}`);
    $("last-refusal").hidden = true;
  });
}

async function estop() {
  const sentWs = ui.live ? ui.live.send({ type: "estop" }) : false;
  logEvent("STOP pressed", "error");
  if (ui.api) {
    try {
      await ui.api.post("/api/estop");
    } catch (error) {
      if (!sentWs) logEvent(`STOP failed: ${error.detail}`, "error");
    }
  }
  refreshStatus();
}

// A goal closer than this to another along the path would be the same place (a double
// click picks twice, before the first goal is even in the list).
const GOAL_MIN_SPACING_M = 0.002;

function pathLengthM() {
  const pts = view.path ? view.path.points : [];
  let total = 0;
  for (let i = 1; i < pts.length; i++) total += distance(pts[i], pts[i - 1]);
  return total;
}

// "Goal N", N one more than any goal so named (a count would repeat a name after a delete).
function nextGoalName() {
  const goals = [...ui.goals, ...ui.pendingGoals];
  let n = goals.length;
  for (const g of goals) {
    const m = /^Goal (\d+)$/.exec(g.name || "");
    if (m) n = Math.max(n, Number(m[1]));
  }
  return `Goal ${n + 1}`;
}

function onPick(s) {
  const reason = goalsEditReason();
  if (reason) {
    logEvent(`cannot add a goal: ${reason}`, "error");
    return;
  }
  const length = pathLengthM();
  const near = [...ui.goals, ...ui.pendingGoals].find((g) => Math.abs(g.s - s) * length < GOAL_MIN_SPACING_M);
  if (near) {
    logEvent(`a goal is already there: ${near.name}`, "error");
    return;
  }
  const name = nextGoalName();
  const pending = { s, name };
  ui.pendingGoals.push(pending);
  const done = () => {
    ui.pendingGoals = ui.pendingGoals.filter((g) => g !== pending);
  };
  // The daemon snaps s onto its path and announces the goal (a "goal-added" event).
  command(
    () => operation("add_goal", { s, name }, () => ui.api.post("/api/goals", { s, name })),
    async () => {
      await refreshGoals();
      done();
    },
  ).finally(done);
}

function sendJog(frame) {
  if (!iHoldLease()) {
    ensureLease().catch((error) => logEvent(`jog: ${error.detail || error}`, "error"));
  }
  // An id, so that the daemon's answer can be told apart (a refusal is shown at the pad).
  const ok = ui.live ? ui.live.send({ ...frame, id: `jog-${++ui.jogIds}` }) : false;
  if (ok) stats.jogs += 1;
  return ok;
}

const JOG_REFUSAL_SHOWN_MS = 3000;

function onResult(frame) {
  if (typeof frame.id !== "string" || !frame.id.startsWith("jog-") || frame.ok) return;
  const repeated = ui.jogRefused && ui.jogRefused.detail === frame.detail;
  ui.jogRefused = { detail: frame.detail, at: performance.now() };
  if (!repeated) logEvent(`jog refused: ${frame.detail}`, "error");
  teleop.releaseAll();
  renderJog();
}

function renderJog() {
  const why = jogReason();
  teleop.setEnabled(why);
  const refused = ui.jogRefused && performance.now() - ui.jogRefused.at < JOG_REFUSAL_SHOWN_MS
    ? `jog refused: ${ui.jogRefused.detail}` : "";
  $("jog-why").textContent = why || refused;
  $("jog-why").dataset.refused = String(Boolean(refused) && !why);
}

// ----- telemetry -----
function onTelemetry(frame) {
  ui.telemetry = frame;
  stats.telemetry += 1;
  view.setLive(frame.estimate, frame.actuator, frame.reference_point_m);
  const t = frame.t_s;
  const e = frame.estimate;
  charts.speed.push(t, [e ? norm(e.velocity_m_s) * 1000 : null]);
  charts.residual.push(t, [e && e.residual_T !== null ? e.residual_T * 1e6 : null]);
  charts.quality.push(t, [e ? e.quality : null]);
  const f = frame.state === "estop" || frame.state === "fault" ? null : frame.force_N;
  charts.force.push(t, f ? [norm(f) * 1000, f[0] * 1000, f[1] * 1000, f[2] * 1000] : [null, null, null, null]);
  const loops = frame.loops || {};
  charts.loops.push(t, LOOP_NAMES.map((n) => (loops[n] ? loops[n].lateness_p99_ms : null)));
  if (ui.status && frame.state !== ui.status.state) refreshStatus();
}

function onEvent(frame) {
  const { type, event, message, t_s: t, ...rest } = frame;
  const details = message !== undefined
    ? message
    : Object.entries(rest)
      .map(([k, v]) => `${k}=${typeof v === "number" ? +v.toFixed(4) : JSON.stringify(v)}`)
      .join(" ");
  logEvent(`${event}: ${details}`, event.includes("fault") || event.includes("estop") ? "error" : "event");
  if (event.startsWith("goal") || event.startsWith("withdrawal") || event.startsWith("visit")) refreshResults();
  refreshStatus();
}

// ----- rendering -----
function renderStatus() {
  const s = ui.status;
  if (!s) return;
  const pill = $("state-pill");
  pill.textContent = s.paused ? `${s.state} (paused)` : s.state;
  pill.dataset.state = s.state;
  document.body.dataset.state = s.state;
  const actuation = $("actuation");
  actuation.textContent = s.actuation.toUpperCase();
  actuation.title = `Actuation: ${ACTUATION_NAMES[s.actuation] || s.actuation}`;

  // The step sequence; a fault or e-stop keeps the step it interrupted.
  const step = STEP_OF_STATE[s.phase || s.state] || ui.lastStep || "insertion";
  ui.lastStep = step;
  const at = STEPS.indexOf(step);
  for (const li of $("steps").children) {
    const i = STEPS.indexOf(li.dataset.step);
    li.classList.toggle("current", i === at);
    li.classList.toggle("done", i < at || (s.state === "complete" && i === at));
  }
  $("steps").dataset.current = step;
  $("step-hint").textContent = s.state === "complete"
    ? "Withdrawal complete: see the results. \u201cGo again\u201d returns to the goals; " +
      "\u201cEnd examination\u201d closes it (it stays in the history) for the next."
    : registeringText(s.registration) || STEP_HINTS[step];
  for (const box of document.querySelectorAll(".stepbox")) {
    box.hidden = !box.dataset.for.split(" ").includes(step);
  }

  // Buttons of this step, each enabled or with its reason.
  const shown = new Set(STEP_ACTIONS[step]);
  const canNow = [];
  for (const [action, { wrap, button, why }] of actionButtons) {
    wrap.hidden = !shown.has(action);
    const reason = actionReason(action);
    button.disabled = Boolean(reason);
    button.title = reason || ACTION_LABELS[action];
    // The daemon's reasons start with the action's name; the button already says it. That a
    // button is for another step's state goes to its tooltip only ("You can now" lists what
    // can be done): written out under every button it pushed the goals and the results
    // below the fold of a laptop's screen.
    const text = reason.startsWith(`${action}: `) ? reason.slice(action.length + 2) : reason;
    why.textContent = /\(state is [a-z]+\)$/.test(text) ? "" : text;
    if (!reason && shown.has(action)) canNow.push(ACTION_LABELS[action]);
  }
  $("can-now").textContent = canNow.length ? `You can now: ${canNow.join(", ")}.` : "Nothing to do now.";

  // Fault / e-stop banner.
  const banner = $("banner");
  const stopped = s.state === "fault" || s.state === "estop";
  banner.hidden = !stopped;
  if (stopped) {
    banner.dataset.kind = s.state;
    $("banner-title").textContent = s.state === "estop" ? "EMERGENCY STOP" : "FAULT";
    const reason = s.fault && s.fault.reason ? s.fault.reason : s.state === "estop" ? "STOP was pressed" : "";
    $("banner-reason").textContent = reason;
    const why = actionReason("acknowledge");
    $("banner-ack").disabled = Boolean(why);
    $("banner-ack").title = why || "Acknowledge and clear";
    $("banner-ack-why").textContent = why;
  }

  renderLease();
  renderGoals();
  renderJog();
  renderDevices(s.devices, s.loops);
  if (!ui.telemetry) renderReadouts(s.estimate, s.actuator, s.t_s);
}

function renderLease() {
  const l = lease();
  let text = "lease: free";
  if (l) text = `lease: ${iHoldLease() ? "you" : l.holder} (${Math.round(l.expires_in_s)} s)`;
  $("lease-text").textContent = text;
  $("lease").dataset.mine = String(iHoldLease());
  const acquire = $("lease-acquire");
  const release = $("lease-release");
  const base = isObserver() ? "Observer mode: read-only" : "";
  acquire.disabled = Boolean(base) || iHoldLease() || leaseHeldByOther();
  acquire.title = base || (iHoldLease() ? "you hold the lease" : leaseHeldByOther() ? `held by ${l.holder}` : "Take control");
  release.disabled = !iHoldLease();
  release.title = iHoldLease() ? "Release control" : "you do not hold the lease";
}

function goalStatuses() {
  const s = ui.status;
  const statuses = new Map();
  for (const r of ui.results) {
    statuses.set(r.goal_id, r.reached ? (r.reason === "operator-done" ? "confirmed" : "reached") : "failed");
  }
  // status.visits holds the goal ids of the withdrawal's visits, in order.
  if (s && s.state === "withdrawal" && s.visit !== null && s.visits && s.visits[s.visit] !== undefined) {
    statuses.set(s.visits[s.visit], "active");
  }
  return statuses;
}

function renderGoals() {
  const statuses = goalStatuses();
  view.setGoals(ui.goals.map((g) => ({ ...g, status: statuses.get(g.id) })));
  const reason = goalsEditReason();
  goalList.render(ui.goals, reason, goalsRenameReason());
  $("goals-why").textContent = ui.pathLoaded ? reason : "the path is not generated yet";
  const s = ui.status;
  progress.render(ui.goals, ui.results, s ? s.visit : null, s && s.visits ? s.visits : [], s ? s.state : "");
  // The daemon's method is shown when it changes; a method the physician picked stays
  // picked until applied (the 0.5 s status poll put the daemon's back, and an automatic
  // withdrawal started where tele-operation had been chosen).
  if (s && s.method && s.method !== ui.methodShown) {
    ui.methodShown = s.method;
    $("method").value = s.method;
  }
}

function renderDevices(devices, loops) {
  if (devices) {
    const body = $("devices").querySelector("tbody");
    body.replaceChildren(
      ...Object.entries(devices).map(([name, d]) => {
        const tr = document.createElement("tr");
        tr.dataset.device = name;
        const ok = /^(ok|enabled|connected|ready|running|active)$/i.test(d.state);
        tr.innerHTML = `<td>${name}</td><td class="${ok ? "ok" : "bad"}"></td><td class="muted"></td>`;
        tr.children[1].textContent = d.state;
        tr.children[2].textContent = d.detail || "";
        return tr;
      }),
    );
  }
  if (loops) {
    const body = $("loops").querySelector("tbody");
    body.replaceChildren(
      ...Object.entries(loops).map(([name, l]) => {
        const tr = document.createElement("tr");
        const cells = [
          name,
          l.rate_hz !== undefined && l.rate_hz !== null ? l.rate_hz.toFixed(0) : "—",
          l.lateness_p99_ms !== undefined && l.lateness_p99_ms !== null ? l.lateness_p99_ms.toFixed(1) : "—",
          l.missed ?? "—",
          l.overruns ?? "—",
        ];
        for (const c of cells) {
          const td = document.createElement("td");
          td.textContent = String(c);
          tr.append(td);
        }
        return tr;
      }),
    );
  }
}

// "estop" or "fault" while a latch holds the station (the last control step's mode and
// force are then history, not what is commanded), else "".
function stoppedState() {
  const state = (ui.telemetry && ui.telemetry.state) || (ui.status && ui.status.state);
  return state === "estop" || state === "fault" ? state : "";
}

// During a visit: the estimated distance from the capsule to the goal being visited.
function renderGoalDistance(e) {
  const s = ui.status;
  let text = "—";
  if (e && e.position_m && s && s.state === "withdrawal" && s.visit !== null && s.visits) {
    const goal = ui.goals.find((g) => g.id === s.visits[s.visit]);
    if (goal && goal.point_m) text = `${mm(distance(goal.point_m, e.position_m))} mm`;
  }
  $("goal-distance").textContent = text;
}

function renderReadouts(e, a, t) {
  $("clock").textContent = `t = ${t.toFixed(1)} s`;
  $("ro-capsule").textContent = e ? vecMm(e.position_m) : "—";
  $("ro-heading").textContent = e ? vecUnit(e.heading) : "—";
  $("ro-actuator").textContent = a ? vecMm(a.position_m) : "—";
  $("ro-speed").textContent = e ? `${(norm(e.velocity_m_s) * 1000).toFixed(2)} mm/s` : "—";
  const f = ui.telemetry || ui.status;
  const hold = f && f.hold_reason ? ` (hold: ${f.hold_reason})` : "";
  const stopped = stoppedState();
  $("ro-mode").textContent = stopped
    ? `stopped (${stopped === "estop" ? "e-stop" : "fault"})`
    : f && f.mode ? `${f.mode}${hold}` : hold ? hold.trim() : "—";
  renderGoalDistance(e);
  // Without an estimate, why: the localizer's reason (a stale actuator registration shows as
  // "actuator correction beyond its prior").
  const why = e && e.failure && (e.status === "lost" || e.status === "no_data") ? ` (${e.failure})` : "";
  $("ro-loc").textContent = e
    ? `${e.status}${why}, residual ${e.residual_T !== null ? (e.residual_T * 1e6).toFixed(2) : "—"} µT, quality ${e.quality !== null ? e.quality.toFixed(2) : "—"}`
    : "—";
  $("trail-count").textContent = `${view.trail.length} points`;
  $("trail-length").textContent = `${mm(view.trailLength(), 0)} mm`;
}

// One animation-frame loop draws every canvas that changed; text readouts at 8 Hz.
function frameLoop(now) {
  stats.frames += 1;
  const t0 = performance.now();
  view.draw();
  if (now - ui.lastCharts >= CHART_PERIOD_MS) {
    ui.lastCharts = now;
    for (const chart of Object.values(charts)) chart.draw();
  }
  if (ui.telemetry && now - ui.lastDom >= DOM_PERIOD_MS) {
    ui.lastDom = now;
    const f = ui.telemetry;
    renderReadouts(f.estimate, f.actuator, f.t_s);
    if (f.devices || f.loops) renderDevices(f.devices, f.loops);
    if (ui.status && f.lease !== undefined) {
      ui.status.lease = f.lease;
      renderLease();
    }
  }
  const dt = performance.now() - t0;
  stats.renderMs += dt;
  stats.renderMax = Math.max(stats.renderMax, dt);
  requestAnimationFrame(frameLoop);
}

// ----- wiring -----
function wire() {
  buildActionButtons();
  // The banners stick below the top bar, whose height depends on the window's width.
  const topbar = $("topbar");
  new ResizeObserver(() => {
    document.documentElement.style.setProperty("--topbar-height", `${topbar.offsetHeight}px`);
  }).observe(topbar);
  view.onPick = onPick;
  view.pickEnabled = () => ui.pathLoaded && !goalsEditReason();
  $("estop").addEventListener("click", estop);
  // Escape stops from anywhere, even while typing in a field.
  window.addEventListener(
    "keydown",
    (e) => {
      if (e.key === "Escape") {
        e.preventDefault();
        estop();
      }
    },
    true,
  );
  $("banner-ack").addEventListener("click", () => runAction("acknowledge"));
  $("lease-acquire").addEventListener("click", () => command(async () => {}));
  $("lease-release").addEventListener("click", async () => {
    try {
      await ui.api.del("/api/lease");
      logEvent("lease released");
    } catch (error) {
      logEvent(`lease: ${error.detail}`, "error");
    }
    refreshStatus();
  });
  $("logout").addEventListener("click", logout);
  $("login-form").addEventListener("submit", (e) => {
    e.preventDefault();
    login($("login-token").value.trim());
  });
  for (const [name, id] of [["3d", "view-3d"], ["top", "view-top"], ["side", "view-side"], ["front", "view-front"]]) {
    $(id).addEventListener("click", () => view.setView(name));
  }
  $("view-fit").addEventListener("click", () => view.frame(view.path ? view.path.points : view.trail));
  $("view-all").addEventListener("click", () => view.frameStation());
  $("show-trail").addEventListener("change", (e) => {
    view.showTrail = e.target.checked;
    view.dirty = true;
  });
  for (const tab of document.querySelectorAll("#tabs .tab")) {
    tab.addEventListener("click", () => {
      for (const other of document.querySelectorAll("#tabs .tab")) other.classList.toggle("active", other === tab);
      $("exam").hidden = tab.dataset.tab !== "exam";
      $("history").hidden = tab.dataset.tab !== "history";
      // Off the examination screen nothing may jog: the pad and the view are out of sight.
      teleop.setSuspended(tab.dataset.tab !== "exam");
      if (tab.dataset.tab === "history") history.refresh();
      else view.resize();
    });
  }
  $("history-refresh").addEventListener("click", () => history.refresh());
  requestAnimationFrame(frameLoop);
}

wire();
const token = storedToken();
if (token) login(token);
else showLogin();
