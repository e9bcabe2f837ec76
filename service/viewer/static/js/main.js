// The viewer: choose a model, drag the target, see the natural posture, pick among candidates,
// play a clip. Every posture comes from the service's public API; `window.iikViewer` exposes
// what is drawn and the measured times, for the browser tests and for the curious.
import { getJson, hasApiKey, postJson, resultOf, setApiKey, Stream } from "./api.js";
import { afterFrame, msToNextFrame } from "./frames.js";
import { formatNumber, LimbScene, THREE } from "./scene.js";
import { ChangePlot, largestRotationChange } from "./plot.js";

const $ = (id) => document.getElementById(id);
const REACH_STEPS = 15;      // reach grid: 15 points a side over the limb's bounding cube
const MAX_FRAMES_PER_MESSAGE = 32;
const KEPT_TIMES = 200;
const TARGET_ALONE_MS = 50;  // an answer later than this: the target is drawn without it first
const FRAME_GUARD_MS = 4;    // a solve sent before a frame leaves at least this long for its answer

const state = {
  model: null,         // the model's detail
  answer: null,        // the Solution drawn
  candidates: [],
  picked: null,
  supports: { tracking: false, orientation: false },
  inFlight: false,
  pending: null,       // the newest target not yet sent: { target, at }
  clip: null,
  clips: null,         // the clips offered for the model: { model, names, leftOut }
  resetTrack: true,    // the next tracked drag request starts its track afresh
  redrawFrom: null,    // the input time of the oldest answer not yet in a frame handed over
  undrawn: [],         // records of the answers set in the scene that no frame has drawn yet
};
let plotChanged = false;
// Times in ms. `answers`: one record per answer drawn (request id, performance.now() times of
// the input, the send, the answer's arrival and the end of the frame that drew it).
const stats = { rtt: [], redraw: [], render: [], frame: [], answers: [], solves: 0 };
let view = null;  // the LimbScene, made in start() (it needs WebGL)
const plot = new ChangePlot($("plot"), $("plot-legend"));
const stream = new Stream((s) => setConnection(s));

window.iikViewer = {
  ready: false,
  state, stats,
  get view() { return view; },
  get requestsSent() { return stream.sent; },
  get mostInFlight() { return stream.mostInFlight; },
  drawnLimb: () => view.limb && view.limb.drawn(),
  drawnGhosts: () => view.drawnGhosts(),
  drawnCaptured: () => view.captured && view.captured.drawn(),
  targetScreen: () => view.toScreen(view.targetPosition()),
  pointScreen: (p) => view.toScreen(p),
  plotPoints: () => plot.points,
  plotSeries: () => ({ current: plot.current, previous: plot.previous }),
  hintShown: () => (view.hint && view.hint.visible ? view.hint.position.toArray() : null),
};

// --- status line -------------------------------------------------------------------------------
function setStatus(text, kind = "info") {
  const el = $("status");
  el.textContent = text;
  el.className = `status ${kind}`;
}

function setConnection(s) { $("connection").textContent = s; $("connection").className = `pill ${s}`; }

function showError(err) {
  const hint = err.code === "unauthorized" ? ": enter the key under the title and press Use key" : "";
  setStatus((err.message || String(err)) + hint, "error");
}

function keep(list, value) { list.push(value); if (list.length > KEPT_TIMES) list.shift(); }

function median(values) {
  if (!values.length) return null;
  const s = [...values].sort((a, b) => a - b);
  return s[Math.floor(s.length / 2)];
}

// --- models ------------------------------------------------------------------------------------
async function loadModels() {
  const { models } = await getJson("v1/models");
  const select = $("model");
  select.replaceChildren(...models.map((m) => new Option(`${m.id}  (${m.joints.length} joints, ${m.dof} DOF)`, m.id)));
  if (!models.length) throw new Error("the service has no model loaded");
  const wanted = new URLSearchParams(location.search).get("model");
  // The paper's limb (a right leg) when there is one, else the first model.
  const leg = models.find((m) => m.limb === "right_leg");
  select.value = models.some((m) => m.id === wanted) ? wanted : (leg || models[0]).id;
  await chooseModel(select.value);
}

async function chooseModel(id) {
  stopClip();
  setStatus(`loading ${id}…`);
  const detail = await getJson(`v1/models/${id}`);
  state.model = detail;
  state.answer = null;
  state.candidates = [];
  state.picked = null;
  state.resetTrack = true;
  const L = detail.limb_length;
  view.setModel(L);
  $("model-info").textContent =
    `${detail.joints.join(" → ")} → ${detail.end_effector_joint} · ${detail.neurons} neurons · limb length ${formatNumber(L)} units`;
  $("units").textContent = `limb space, model units · grid cell ${formatNumber(view.gridStep)} units · limb length ${formatNumber(L)}`;
  $("candidate-list").replaceChildren();
  $("refine-here").disabled = true;
  await probeSupport(id);
  const [start] = await Promise.all([firstTarget(id, L), loadClips(detail).catch((err) => clipListFailed(detail, err))]);
  if (state.model !== detail) return;  // another model was chosen meanwhile
  setTarget(start, performance.now());
  loadReach(id, L).catch(showError);
}

// The first target is the end effector of a posture inside the model's joint regions (a
// refined answer with strict limits), so it is within reach whatever the skeleton's axes, units
// and rest posture. The posture is the one that comes nearest a point 70 % of the limb's length
// below the first joint: a bent leg or arm on a Y-up skeleton.
async function firstTarget(id, L) {
  const { answer } = await stream.send({ op: "solve", model: id, target: [0, -0.7 * L, 0.15 * L], refine: true,
                                         limits: "strict" });
  return resultOf(answer).end_effector;
}

// Tracking and 6-DOF targets came with the contract's v1.1: enable their toggles only when the
// server answers with them.
async function probeSupport(id) {
  // Fixed track names, each started afresh with reset: a connection may hold at most 64 tracks.
  const track = "viewer-probe";
  const target = [0, -0.7 * state.model.limb_length, 0];
  let result = null;
  try {
    const { answer } = await stream.send({ op: "solve", model: id, target, track, reset: true });
    result = answer.result || null;
  } catch { /* treated as no support */ }
  // A track's first answer is untracked (tracked: false); a server without tracking has no such field.
  state.supports.tracking = !!(result && "tracked" in result);
  state.supports.orientation = !!(result && "end_effector_orientation_wxyz" in result);
  for (const [box, ok] of [["track", state.supports.tracking], ["orient", state.supports.orientation], ["use-hint", state.supports.orientation]]) {
    $(box).disabled = !ok;
    if (!ok) $(box).checked = false;
    $(box).closest("label").title = ok ? "" : "this server does not support it yet (contract v1.1)";
  }
  updateOptionInputs();
}

// The reach: the points of a grid over the limb's bounding ball that the service answers
// `reachable`, asked in one batch in the background (the ball holds half the cube's points).
async function loadReach(id, L) {
  const targets = [];
  const f = (n) => -L + (2 * L * n) / (REACH_STEPS - 1);
  for (let i = 0; i < REACH_STEPS; i++) for (let j = 0; j < REACH_STEPS; j++) for (let k = 0; k < REACH_STEPS; k++) {
    const p = [f(i), f(j), f(k)];
    if (Math.hypot(...p) <= L) targets.push(p);
  }
  const { solutions } = await postJson(`v1/models/${id}/solve/batch`, { targets });
  if (state.model.id !== id) return;
  view.setReach(targets.filter((_, n) => solutions[n].reachable));
}

// --- the target and the solve loop -------------------------------------------------------------
// As in an engine's frame loop: at most one solve is in flight, and moves made while it is out
// only replace the newest target, which goes out when the answer is in (sendNext). So a fast
// drag never queues stale targets. A request never leaves inside a frame (see frames.js) nor
// just before a frame the page asked for: the page's drawing does not stand between a request
// and its answer.
function setTarget(target, at) {
  view.setTarget(target, false);
  showTargetInputs(target);
  state.pending = { target, at };
  sendWhenFree();
  // The target moves in the frame that draws its answer, so that target and limb move
  // together; only an answer slower than a few frames lets the target be drawn alone first.
  // One timer for the oldest move not yet drawn (raw pointer events can come at 1 kHz).
  if (targetTimer === null) {
    targetTimer = setTimeout(() => { targetTimer = null; if (view.lastRender < at) view.requestRender(); }, TARGET_ALONE_MS);
  }
}
let targetTimer = null;

// After the current task (or frame), if nothing is in flight.
function sendWhenFree() {
  if (!state.inFlight) afterFrame(sendNext);
}

// The newest target goes out as soon as the answer before it is in, so that its answer can be
// drawn by the same frame, unless that frame begins too soon: its answer would then wait for the
// frame's drawing, and it goes out right after that frame instead (onRender). A clip's next
// frames go out once the answer before them has been drawn.
function sendNext() {
  if (state.inFlight) return;
  const drawing = state.redrawFrom !== null || view.renderPending;
  if (state.pending) {
    if (!drawing || msToNextFrame(performance.now()) >= FRAME_GUARD_MS) pump();
  } else if (state.clip && !drawing) {
    sendDueClipFrames();
  }
}

function showTargetInputs(target) {
  ["tx", "ty", "tz"].forEach((id, i) => { if (document.activeElement !== $(id)) $(id).value = target[i].toFixed(3); });
}

function solveOptions() {
  const out = {};
  if ($("refine").checked) out.refine = true;
  if ($("track").checked) {
    out.track = "viewer-drag";
    if (state.resetTrack) { out.reset = true; state.resetTrack = false; }
  }
  if ($("orient").checked) out.orientation = readVector(["ow", "ox", "oy", "oz"]);
  if ($("use-hint").checked) out.hint = readVector(["hx", "hy", "hz"]);
  return out;
}

function readVector(ids) { return ids.map((id) => Number($(id).value)); }

async function pump() {
  const job = state.pending;
  if (!job || !state.model) return;
  state.pending = null;
  state.inFlight = true;
  const model = state.model.id;
  try {
    const sent = await stream.send({ op: "solve", model, target: job.target, ...solveOptions() });
    if (state.model.id === model) {
      const result = resultOf(sent.answer);
      draw(result, { ...sent, at: job.at });
      if ($("auto-candidates").checked && !state.dragging) showCandidates().catch(showError);
    }
  } catch (err) {
    showError(err);
  } finally {
    state.inFlight = false;
  }
  sendWhenFree();  // nothing to draw first (an error, a stale answer)
}

// An answer changes the scene at once and is drawn at the next animation frame (drawing it
// inside the message handler made the browser composite an extra frame per answer). `sent` is
// what Stream.send resolved with; a picked candidate has no request (rtt null).
function draw(result, { rtt = null, id = null, sentAt = null, receivedAt = null, at, label = "solve" }) {
  state.answer = result;
  view.setLimb(result.positions);
  stats.solves += 1;
  if (rtt !== null) {
    keep(stats.rtt, rtt);
    stats.lastRtt = rtt;
  }
  if (state.redrawFrom === null || at < state.redrawFrom) state.redrawFrom = at;
  state.undrawn.push({ id, label, inputAt: at, sentAt, receivedAt, rtt });
  view.requestRender();
  showNumbers(result, label);
  $("refine-here").disabled = false;
}

// Input to redraw: from the input event that asked for the answer to the end of the frame that
// drew it (handed to the compositor: its drawing, style, layout, paint and commit done). Of the
// answers that came since the frame before, the frame draws the newest; the others were
// replaced before any frame drew them (superseded: no redraw time). A request held back by
// the frame goes out from there.
function onRender(started, finished, scale) {
  keep(stats.render, finished - started);
  if (plotChanged) { plot.draw(); plotChanged = false; }
  const drawn = state.undrawn;
  state.undrawn = [];
  afterFrame(() => {
    const now = performance.now();
    if (drawn.length) {
      keep(stats.frame, now - started);
      const shown = drawn[drawn.length - 1];
      stats.lastRedraw = now - shown.inputAt;
      keep(stats.redraw, stats.lastRedraw);
      for (const r of drawn.slice(0, -1)) keep(stats.answers, { ...r, drawnAt: null, redraw: null, superseded: true });
      keep(stats.answers, { ...shown, drawnAt: now, redraw: stats.lastRedraw, superseded: false, scale });
    }
    state.redrawFrom = state.undrawn.length ? Math.min(...state.undrawn.map((r) => r.inputAt)) : null;
    sendNext();
    // Changing the page now would make the browser start a frame while the request just sent
    // is out: then the figure is shown with its answer (showNumbers).
    if (drawn.length && !state.inFlight) showRedraw();
  });
}

function showRedraw() {
  if (stats.lastRedraw === undefined || !stats.redraw.length) return;
  $("n-redraw").textContent = `${stats.lastRedraw.toFixed(2)} ms · median ${median(stats.redraw).toFixed(2)}`;
}

function showNumbers(r, label) {
  const units = " units";
  $("n-error").textContent = formatNumber(r.error) + units;
  $("n-reachable").textContent = r.reachable ? "yes" : "no: closest posture shown";
  $("n-reachable").className = r.reachable ? "ok" : "warn";
  $("n-iterations").textContent = String(r.iterations);
  $("n-neuron").textContent = r.neuron === null ? "—" : String(r.neuron);
  $("n-kind").textContent = `${label}${r.refined ? ", refined" : ""}${r.tracked ? ", tracked" : ""}`;
  $("n-orientation").textContent = r.orientation_error_deg == null ? "—" : `${r.orientation_error_deg.toFixed(2)}°`;
  if (stats.lastRtt !== undefined) $("n-rtt").textContent = `${stats.lastRtt.toFixed(2)} ms · median ${median(stats.rtt).toFixed(2)}`;
  showRedraw();  // the answer drawn before this one
  if (!state.clip) setStatus(r.reachable ? "" : "the target is out of reach: the closest natural posture is shown", r.reachable ? "info" : "warn");
}

// --- dragging the target on a plane facing the camera -------------------------------------------
function installDrag() {
  const canvas = view.renderer.domElement;
  let plane = null;
  canvas.addEventListener("pointerdown", (event) => {
    if (event.button !== 0 || !state.model) return;
    const ray = view.rayAt(event);
    if (!ray.intersectObject(view.target).length) return;  // not on the target: the camera orbits
    event.preventDefault();
    event.stopImmediatePropagation();
    view.controls.enabled = false;
    state.dragging = true;
    view.setInteracting("drag", true);
    plane = new THREE.Plane().setFromNormalAndCoplanarPoint(view.cameraDirection(), view.target.position);
    canvas.setPointerCapture(event.pointerId);
    canvas.classList.add("dragging");
  }, { capture: true });
  const move = (event) => {
    const hit = view.rayAt(event).ray.intersectPlane(plane, new THREE.Vector3());
    if (hit) setTarget(hit.toArray(), event.timeStamp);
  };
  // pointerrawupdate (secure contexts, such as loopback) comes as soon as the pointer moves;
  // pointermove waits for the next frame, which would hold the drag's request back by one.
  const raw = "onpointerrawupdate" in window;
  if (raw) canvas.addEventListener("pointerrawupdate", (event) => { if (plane) move(event); });
  canvas.addEventListener("pointermove", (event) => {
    if (plane) { if (!raw) move(event); return; }
    canvas.classList.toggle("over-target", !!(state.model && view.rayAt(event).intersectObject(view.target).length));
  });
  const end = (event) => {
    if (!plane) return;
    plane = null;
    state.dragging = false;
    view.setInteracting("drag", false);
    view.controls.enabled = true;
    canvas.classList.remove("dragging");
    if (canvas.hasPointerCapture(event.pointerId)) canvas.releasePointerCapture(event.pointerId);
    if ($("auto-candidates").checked) showCandidates().catch(showError);
  };
  canvas.addEventListener("pointerup", end);
  canvas.addEventListener("pointercancel", end);
}

// --- candidates ---------------------------------------------------------------------------------
async function showCandidates() {
  if (!state.model) return;
  const target = view.targetPosition();
  const max = Math.max(1, Math.min(32, Number($("max-candidates").value) || 6));
  const { answer, rtt } = await stream.send({ op: "candidates", model: state.model.id, target, max_candidates: max });
  const { candidates } = resultOf(answer);
  state.candidates = candidates;
  state.picked = null;
  view.setGhosts(candidates, " units", pickCandidate);
  const list = $("candidate-list");
  list.replaceChildren(...candidates.map((c, i) => {
    const button = document.createElement("button");
    button.type = "button";
    button.dataset.candidate = String(i);
    button.textContent = `#${i + 1}  error ${formatNumber(c.error)} · neuron ${c.neuron ?? "—"}`;
    button.addEventListener("click", () => pickCandidate(i));
    return button;
  }));
  view.requestRender();
  setStatus(`${candidates.length} candidate posture${candidates.length === 1 ? "" : "s"} (round trip ${rtt.toFixed(2)} ms): click one to pick it`);
}

function pickCandidate(i) {
  const c = state.candidates[i];
  if (!c) return;
  const at = performance.now();
  state.picked = i;
  view.markPicked(i);
  [...$("candidate-list").children].forEach((b, n) => b.classList.toggle("picked", n === i));
  draw(c, { at, label: `candidate #${i + 1}` });
  setStatus(`candidate #${i + 1} picked: "refine from here" refines it onto the target`);
}

async function refineFromHere() {
  if (!state.answer || !state.model) return;
  const at = performance.now();
  const request = { op: "refine", model: state.model.id, target: view.targetPosition(), dofs: state.answer.dofs };
  if ($("orient").checked) request.orientation = readVector(["ow", "ox", "oy", "oz"]);
  if ($("use-hint").checked) request.hint = readVector(["hx", "hy", "hz"]);
  const sent = await stream.send(request);
  draw(resultOf(sent.answer), { ...sent, at, label: "refined from the picked posture" });
}

// --- clips --------------------------------------------------------------------------------------
// Only the clips that can drive the model are offered: the service checks each clip's skeleton
// for the model's chain (GET viewer/clips?model=).
async function loadClips(detail) {
  $("play").disabled = true;  // until the list for this model is in
  const { clips, left_out: leftOut } = await getJson(`viewer/clips?model=${encodeURIComponent(detail.id)}`);
  if (state.model !== detail) return;
  const names = clips.map((c) => c.name);
  state.clips = { model: detail.id, names, leftOut };
  const select = $("clip");
  const info = $("clip-info");
  $("play").disabled = !names.length;
  select.disabled = !names.length;
  info.classList.toggle("warn", !names.length);
  if (names.length) {
    select.replaceChildren(...names.map((n) => new Option(n, n)));
    selectClipFor(detail.id);
    const of = leftOut ? ` (${names.length} of the ${names.length + leftOut} listed fit this model)` : "";
    info.textContent = `The captured limb is drawn faint, beside the answer${of}.`;
  } else if (leftOut) {
    select.replaceChildren(new Option("no clip fits this model", ""));
    const chain = [...detail.joints, detail.end_effector_joint].join(" → ");
    const which = leftOut === 1 ? "the one listed clip does not have" : `none of the ${leftOut} listed clips has`;
    info.textContent = `No listed clip fits ${detail.id}: ${which} its chain ${chain} with the same channels ` +
      "and bone lengths. Add clips of its skeleton to IIK_VIEWER_CLIPS.";
  } else {
    select.replaceChildren(new Option("no clip", ""));
    info.textContent = "No clip is configured (IIK_VIEWER_CLIPS).";
  }
}

// Shown in the clip section: the status line belongs to the answers, which would overwrite it.
function clipListFailed(detail, err) {
  if (state.model !== detail) return;
  $("clip").replaceChildren(new Option("no clip", ""));
  $("clip-info").textContent = `The clip list could not be loaded: ${err.message || err}`;
  $("clip-info").classList.add("warn");
}

// Prefer a clip of the model's own skeleton (clips in a folder named like it).
function selectClipFor(modelId) {
  const skeleton = modelId.split("/")[0];
  const option = [...$("clip").options].find((o) => o.value.startsWith(`${skeleton}/`));
  if (option) $("clip").value = option.value;
}

async function playClip() {
  stopClip();
  const name = $("clip").value;
  if (!name || !state.model) return;
  setStatus(`loading clip ${name}…`);
  const clip = await getJson(`viewer/clips/${name.split("/").map(encodeURIComponent).join("/")}?model=${encodeURIComponent(state.model.id)}`);
  const tracked = $("track").checked;
  state.clip = { ...clip, startedAt: performance.now(), next: 0, shown: -1, previous: null, tracked,
    track: "viewer-clip", model: state.model.id };
  view.clearGhosts();
  view.setPath(clip.targets);
  plot.start(tracked ? "tracked" : "stateless");
  view.setInteracting("clip", true);
  $("stop").disabled = false;
  setStatus(`playing ${name}: ${clip.frames} frames at ${(1 / clip.frame_time).toFixed(0)} fps, ${tracked ? "tracked" : "stateless"}`);
  sendWhenFree();
}

function stopClip() {
  if (!state.clip) return;
  clearTimeout(state.clip.timer);
  state.clip = null;
  state.resetTrack = true;  // dragging again starts from wherever the clip left the limb
  view.setInteracting("clip", false);
  $("stop").disabled = true;
  view.setCaptured(null);
  view.setPath(null);
  view.requestRender();
  setStatus("clip stopped");
}

// Every clip frame that is due goes out as one array message, in order, once the previous
// answer has been drawn (sendNext); when none is due yet, a timer waits for the next one.
// No animation loop: a frame is drawn only when an answer came.
function sendDueClipFrames() {
  const clip = state.clip;
  if (!clip || state.inFlight) return;
  if (clip.next >= clip.frames) { clipEnded(clip); return; }
  const now = performance.now();
  const due = Math.min(clip.frames - 1, Math.floor((now - clip.startedAt) / 1000 / clip.frame_time));
  if (clip.next > due) {
    clearTimeout(clip.timer);
    clip.timer = setTimeout(sendWhenFree, clip.startedAt + clip.next * clip.frame_time * 1000 - now);
    return;
  }
  const first = clip.next;
  const last = Math.min(due, first + MAX_FRAMES_PER_MESSAGE - 1);
  clip.next = last + 1;
  sendClipFrames(clip, first, last);
}

function clipEnded(clip) {
  if ($("loop").checked) {
    clip.startedAt = performance.now(); clip.next = 0; clip.previous = null;
    sendWhenFree();
    return;
  }
  $("clip-info").textContent = `${clip.clip}: done, ${clip.frames} frames`;
  state.clip = null;
  view.setInteracting("clip", false);
  $("stop").disabled = true;
}

async function sendClipFrames(clip, first, last) {
  const requests = [];
  for (let f = first; f <= last; f++) {
    const r = { op: "solve", model: clip.model, target: clip.targets[f] };
    if ($("refine").checked) r.refine = true;
    if (clip.tracked) { r.track = clip.track; if (f === 0) r.reset = true; }
    requests.push(r);
  }
  state.inFlight = true;
  const at = performance.now();
  try {
    const sent = await stream.send(requests);
    const { answer } = sent;
    if (state.clip !== clip) return;
    answer.forEach((a, n) => {
      const result = resultOf(a);
      if (clip.previous) plot.push(largestRotationChange(clip.previous, result));
      clip.previous = result;
      if (n === answer.length - 1) {
        clip.shown = first + n;
        view.setTarget(clip.targets[clip.shown]);
        showTargetInputs(clip.targets[clip.shown]);  // the boxes follow the clip, not its first frame
        view.setCaptured(clip.positions[clip.shown]);
        draw(result, { ...sent, at, label: `clip frame ${clip.shown + 1}` });
      }
    });
    plotChanged = true;  // drawn with the frame
    $("clip-info").textContent = `${clip.clip}: frame ${clip.shown + 1} / ${clip.frames} · ${answer.length} per message`;
  } catch (err) {
    showError(err);
    stopClip();
  } finally {
    state.inFlight = false;
    sendWhenFree();
  }
}

// --- the panel's controls ----------------------------------------------------------------------
function updateOptionInputs() {
  for (const id of ["ow", "ox", "oy", "oz"]) $(id).disabled = !$("orient").checked;
  for (const id of ["hx", "hy", "hz"]) $(id).disabled = !$("use-hint").checked;
  view.setHint($("use-hint").checked ? readVector(["hx", "hy", "hz"]) : null);
}

function resolveAgain() { setTarget(view.targetPosition(), performance.now()); }

function installControls() {
  $("model").addEventListener("change", (e) => chooseModel(e.target.value).catch(showError));
  $("target-form").addEventListener("submit", (e) => {
    e.preventDefault();
    const t = readVector(["tx", "ty", "tz"]);
    if (t.some((v) => !Number.isFinite(v))) { setStatus("each coordinate must be a number", "error"); return; }
    setTarget(t, performance.now());
  });
  for (const id of ["refine", "orient", "use-hint"]) $(id).addEventListener("change", () => { updateOptionInputs(); resolveAgain(); });
  $("track").addEventListener("change", () => { state.resetTrack = true; resolveAgain(); });
  for (const id of ["ow", "ox", "oy", "oz", "hx", "hy", "hz"]) $(id).addEventListener("change", () => { updateOptionInputs(); resolveAgain(); });
  $("orient-current").addEventListener("click", () => {
    const q = state.answer && state.answer.end_effector_orientation_wxyz;
    if (q) ["ow", "ox", "oy", "oz"].forEach((id, i) => { $(id).value = q[i].toFixed(4); });
  });
  $("candidates").addEventListener("click", () => showCandidates().catch(showError));
  $("refine-here").addEventListener("click", () => refineFromHere().catch(showError));
  $("play").addEventListener("click", () => playClip().catch((err) => { showError(err); stopClip(); }));
  $("stop").addEventListener("click", stopClip);
  $("key-form").addEventListener("submit", (event) => {
    event.preventDefault();
    useKey($("api-key").value.trim()).catch(showError);
  });
}

// Another API key: a new WebSocket with it, and the models read again (choosing a model reads
// its clip list).
async function useKey(key) {
  setApiKey(key);
  $("api-key").value = "";
  $("api-key").placeholder = hasApiKey() ? "a key is in use (enter another to change it)" : "API key, if the server needs one";
  stream.reconnect();
  await loadModels();
  setStatus(hasApiKey() ? "the key is accepted" : "no key in use");
  window.iikViewer.ready = true;
}

async function start() {
  try {
    view = new LimbScene($("view"));
  } catch {
    throw new Error("this browser cannot draw WebGL, so the 3-D view cannot be shown (try another browser, or enable hardware acceleration)");
  }
  view.onRender = onRender;
  installControls();
  installDrag();
  await loadModels();
  window.iikViewer.ready = true;
}

start().catch(showError);
