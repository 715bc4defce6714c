// The demo page: plays a clip over WS /v1/stream and draws now, predicted and true future.
//
// On load the page fetches the bundled clip and the model list, picks the model for the clip, and draws the
// clip's first frame (grey) on both canvases; nothing streams until Play.
//
// ?autoplay: with the parameter present in the address (any value or none: /?autoplay, and even ?autoplay=0),
// the page presses Play itself once the clip and the model list have loaded, with what the controls hold then:
// the model picked for the clip, the 400 ms horizon and no API key. It does not start if the model list could
// not be loaded (the status line says why). Without it, the page waits for Play.
"use strict";

const demoStats = { connected: false, model: null, predictions: 0, latencyMs: null, mpjpeMm: null, drawn: 0, halos: 0,
                    observedCoverage: null, previewed: false, error: null };
// the halo around each predicted joint holds its true position with this probability; the service corrects the
// radii online from this stream's own scored predictions and reports how often they held
const COVERAGE = 0.9;
window.demoStats = demoStats;

const $ = (id) => document.getElementById(id);
const FPS = 25;
let models = [];
let clip = null;          // { name, frames: [T][J][3] (mm), parents }
let socket = null;
let timer = null;
let latest = null;        // { seq, frames }

function setStatus(text) { $("status").textContent = text; }

async function loadModels() {
  // true once the model list is in; false (and the status says why) if the service refused it
  const key = $("key").value;
  const response = await fetch("/v1/models", { headers: key ? { "X-API-Key": key } : {} });
  if (!response.ok) { setStatus("models: " + response.status); return false; }
  // the demo draws joint positions: angle models are served through the API, not drawn here
  models = (await response.json()).models.filter((m) => m.representation === "positions");
  $("model").innerHTML = models.map((m) => `<option value="${m.name}">${m.name} (${m.dataset}, ${m.skeleton.joint_names.length} joints)</option>`).join("");
  pickModelFor(clip);
  preview();  // a clip without its own bones is drawn with the picked model's
  return true;
}

function pickModelFor(c) {
  if (!c || !models.length) return;
  const joints = c.frames[0].length;
  const fitting = models.filter((m) => m.skeleton.joint_names.length === joints);
  // as the service's defaults: a joined forecast (the 10-frame network's 400 ms, then the 25-frame one's), else
  // one pass a window; ensembles and mirrored models are there to be picked by hand
  const joined = fitting.filter((m) => m.joined_from && m.pose_frame === "model" && Math.max(...m.horizons) >= 25);
  const onePass = fitting.filter((m) => m.passes === 1);
  const pool = onePass.length ? onePass : fitting;
  const best = joined[0] || pool.find((m) => Math.max(...m.horizons) >= 25) || pool[0];
  if (best) $("model").value = best.name;
}

function parseNpy(buffer) {
  // .npy v1/v2: magic, version, header length, a Python-dict header, then the raw array
  const bytes = new Uint8Array(buffer);
  const major = bytes[6];
  const view = new DataView(buffer);
  const headerLength = major === 1 ? view.getUint16(8, true) : view.getUint32(8, true);
  const start = major === 1 ? 10 : 12;
  const header = new TextDecoder().decode(bytes.slice(start, start + headerLength));
  const descr = /'descr':\s*'([^']+)'/.exec(header)[1];
  const shape = /'shape':\s*\(([^)]*)\)/.exec(header)[1].split(",").filter((s) => s.trim()).map(Number);
  if (/True/.test(/'fortran_order':\s*(\w+)/.exec(header)[1])) throw new Error("fortran-ordered .npy is not supported");
  const offset = start + headerLength;
  const data = descr === "<f4" ? new Float32Array(buffer.slice(offset)) : descr === "<f8" ? new Float64Array(buffer.slice(offset)) : null;
  if (!data) throw new Error("only little-endian float32/float64 .npy files");
  if (shape.length !== 3 || shape[2] !== 3) throw new Error("expected an array (frames, joints, 3)");
  const frames = [];
  for (let t = 0; t < shape[0]; t++) {
    const pose = [];
    for (let j = 0; j < shape[1]; j++) { const i = (t * shape[1] + j) * 3; pose.push([data[i], data[i + 1], data[i + 2]]); }
    frames.push(pose);
  }
  return frames;
}

async function loadFile(file) {
  const buffer = await file.arrayBuffer();
  const frames = file.name.endsWith(".npy") ? parseNpy(buffer) : JSON.parse(new TextDecoder().decode(buffer)).frames;
  stop();
  clip = { name: file.name, frames, parents: null, box: viewBox(frames) };
  $("clipname").textContent = file.name;
  pickModelFor(clip);
  preview();
}

async function loadBundledClip() {
  const body = await (await fetch("/web/clip_cmu_walking.json")).json();
  clip = { name: body.name, frames: body.frames, parents: body.parents, box: viewBox(body.frames) };
  $("clipname").textContent = body.name;
}

function parentsFor(modelName) {
  const model = models.find((m) => m.name === modelName);
  return (clip && clip.parents) || (model ? model.skeleton.parents : []);
}

function viewBox(frames) {
  // one scale for the whole clip, so the figure fits and does not breathe
  let min = [Infinity, Infinity, Infinity], max = [-Infinity, -Infinity, -Infinity];
  for (const pose of frames) for (const q of pose) for (let a = 0; a < 3; a++) {
    min[a] = Math.min(min[a], q[a], 0); max[a] = Math.max(max[a], q[a], 0);
  }
  return { min, max };
}

function horizonFrames() { return Math.round(Number($("horizon").value) * FPS / 1000); }

function stop() {
  if (timer) clearInterval(timer);
  timer = null;
  if (socket) socket.close(1000);
  socket = null;
}

function preview() {
  // before Play (or after Stop): the clip's first frame, so the canvases show what will play
  if (!clip || socket) return;
  $("frame").textContent = 0;
  render(clip.frames[0], null, null, null);
  demoStats.previewed = true;
}

function play() {
  stop();
  if (!clip) return;
  latest = null;  // a prediction of an earlier run is not one of this run's
  const modelName = $("model").value;
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  socket = new WebSocket(`${scheme}://${location.host}/v1/stream`);
  const errors = [];
  let frame = 0;
  const sentAt = new Map();
  socket.onopen = () => {
    const hello = { type: "hello", model: modelName, horizon: 25, every: 1 };
    const chosen = models.find((m) => m.name === modelName);
    const levels = chosen ? chosen.uncertainty_levels || [] : [];
    if (levels.length && levels[0] <= COVERAGE && COVERAGE <= levels[levels.length - 1]) hello.uncertainty = COVERAGE;
    if ($("key").value) hello.api_key = $("key").value;
    socket.send(JSON.stringify(hello));
  };
  socket.onmessage = (event) => {
    const message = JSON.parse(event.data);
    if (message.type === "ready") {
      demoStats.connected = true;
      demoStats.model = modelName;
      setStatus("streaming");
      timer = setInterval(() => {
        if (frame >= clip.frames.length) { clearInterval(timer); timer = null; setStatus("done"); return; }
        sentAt.set(frame, performance.now());
        socket.send(JSON.stringify({ type: "pose", seq: frame, joints: clip.frames[frame] }));
        draw(frame, errors);
        frame += 1;
      }, 1000 / FPS);
    } else if (message.type === "prediction") {
      latest = { seq: message.seq, frames: message.frames, radius: message.radius || null };
      demoStats.predictions += 1;
      showCoverage(message);
      demoStats.latencyMs = performance.now() - (sentAt.get(message.seq) || performance.now());
      $("count").textContent = demoStats.predictions;
      $("latency").textContent = demoStats.latencyMs.toFixed(1);
    } else if (message.type === "error") {
      demoStats.error = message.code;
      setStatus("error: " + message.message);
    }
  };
  socket.onclose = (event) => { demoStats.connected = false; if (timer) setStatus("closed " + event.code); };
}

function showCoverage(message) {
  // how often this stream's radii held so far, at the horizon drawn (null until one is scored there)
  if (!message.observed_coverage) return;
  const k = Math.min(horizonFrames(), message.observed_coverage.length) - 1;
  const held = message.observed_coverage[k];
  demoStats.observedCoverage = held;
  $("held").textContent = held === null ? "–" : `${held.toFixed(3)} of ${message.scored[k]}`;
}

function meanJointError(a, b) {
  let sum = 0;
  for (let j = 0; j < a.length; j++) sum += Math.hypot(a[j][0] - b[j][0], a[j][1] - b[j][1], a[j][2] - b[j][2]);
  return sum / a.length;
}

function draw(frame, errors) {
  // one frame of a playing clip: now, its true future at the horizon, and the prediction for that frame
  $("frame").textContent = frame;
  const k = horizonFrames();
  const now = clip.frames[frame];
  const truth = clip.frames[frame + k];
  let predicted = null;
  let radius = null;
  if (latest && latest.frames.length >= k) {
    // the prediction made at seq s covers frames s+1..s+T; re-index it to the same future frame
    const offset = frame + k - latest.seq - 1;
    if (offset >= 0 && offset < latest.frames.length) {
      predicted = latest.frames[offset];
      radius = latest.radius ? latest.radius[offset] : null;
    }
  }
  if (predicted && truth) {
    errors.push(meanJointError(predicted, truth));
    if (errors.length > 50) errors.shift();
    demoStats.mpjpeMm = errors.reduce((a, b) => a + b, 0) / errors.length;
    $("mpjpe").textContent = demoStats.mpjpeMm.toFixed(1);
  }
  render(now, truth, predicted, radius);
  demoStats.drawn += 1;
}

function render(now, truth, predicted, radius) {
  // the poses given (null: not drawn) on both canvases, with the predicted joints' halos where radii are given
  const parents = parentsFor($("model").value);
  for (const [id, axis] of [["front", 0], ["side", 2]]) {
    const canvas = $(id);
    const ctx = canvas.getContext("2d");
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    for (const [pose, colour] of [[now, "#888"], [truth, "#1f77b4"], [predicted, "#d62728"]]) {
      if (!pose) continue;
      ctx.strokeStyle = colour;
      ctx.lineWidth = 3;
      const { min, max } = clip.box;
      const scale = 0.9 * Math.min(canvas.width / (max[axis] - min[axis]), canvas.height / (max[1] - min[1]));
      const project = (q) => [canvas.width / 2 + (q[axis] - (min[axis] + max[axis]) / 2) * scale,
                              canvas.height / 2 - (q[1] - (min[1] + max[1]) / 2) * scale];
      for (let j = 0; j < pose.length; j++) {
        const p = parents[j];
        if (p === undefined) continue;
        // a joint whose parent the model does not predict hangs from the root, which sits at the origin
        const [x1, y1] = project(pose[j]);
        const [x2, y2] = project(p < 0 ? [0, 0, 0] : pose[p]);
        ctx.beginPath(); ctx.moveTo(x1, y1); ctx.lineTo(x2, y2); ctx.stroke();
      }
      if (pose === predicted && radius) {  // where each joint may be, at the chosen coverage
        ctx.fillStyle = "rgba(214, 39, 40, 0.12)";
        for (let j = 0; j < pose.length; j++) {
          const [x, y] = project(pose[j]);
          ctx.beginPath(); ctx.arc(x, y, radius[j] * scale, 0, 2 * Math.PI); ctx.fill();
        }
        demoStats.halos += 1;
      }
    }
  }
}

$("play").addEventListener("click", play);
$("stop").addEventListener("click", stop);
$("file").addEventListener("change", (e) => { if (e.target.files[0]) loadFile(e.target.files[0]).catch((err) => setStatus("clip: " + err.message)); });
$("key").addEventListener("change", () => loadModels().then((listed) => { if (listed) setStatus("ready"); }));
$("model").addEventListener("change", preview);  // a clip without its own bones takes the model's

(async () => {
  await loadBundledClip();
  preview();
  if (!(await loadModels())) return;
  setStatus("ready");
  if (new URLSearchParams(location.search).has("autoplay")) play();  // presence alone: see the top of this file
})().catch((err) => { demoStats.error = String(err); setStatus("error: " + err.message); });
