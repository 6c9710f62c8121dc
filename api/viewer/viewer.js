// slam-service viewer (issue 3, "GET /viewer"): lists the sessions, or shows one session's trajectory,
// keyframes and landmarks (GET /v1/sessions/{id}/trajectory?format=json, .../map?format=json) and follows
// its events stream (GET /v1/sessions/{id}/events: pose, keyframe, tracking, session). The JSON shapes are
// api/schemas.py's TrajectoryResponse, MapResponse, Pose and the Event models.
//
// 3D with three.js when WebGL 2 works (render3d.js), else a top view on a 2D canvas (render2d.js).
// The API key, when the server needs one, is typed into the page (or passed as #key=... in the URL, which
// never reaches the server) and kept in sessionStorage; with a key the events stream is read with fetch,
// because EventSource cannot send headers. Both readers resume with Last-Event-ID.
//
// For tests and debugging: window.viewerState is a plain-JSON snapshot of what the page holds, and
// #view carries data-renderer, data-trajectory-points, data-keyframes, data-landmarks and data-renders.
import { bounds, poseMatrix } from "./geometry.js";

const KEY_STORAGE = "slam-viewer-api-key";
const DEFAULT_LIMIT = 100000; // MapQuery's default
const MAP_REFRESH_MS = 2000; // at most one map reload this often while keyframes arrive
const FPS_WINDOW_MS = 5000;
const EVENT_TYPES = ["pose", "keyframe", "tracking", "session"];
const NO_RGB = 176; // grey for landmarks without a colour

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);

class ViewerError extends Error {
  constructor(message, status = null) {
    super(message);
    this.status = status;
  }
}

const model = {
  mode: null, // "picker" | "session"
  sessionId: null,
  session: null,
  sessionState: null,
  up: "-y",
  origin: [0, 0, 0],
  originSet: false,
  poses: [], // {t, seq, p: [x, y, z]}, in time order
  trajectoryEpoch: 0, // bumped when the poses are replaced (renderers rewrite rather than append)
  keyframes: new Map(), // kf_id -> {kf_id, seq, t, T, landmarks}
  landmarks: { ids: [], xyz: new Float64Array(0), rgb: new Uint8Array(0), total: 0, truncated: false },
  current: null, // {T, tracking}: the latest pose
  frustumSize: 0.1,
  tracking: null,
  reason: null,
  lastSeq: null,
  lastEventId: 0,
  eventsApplied: 0,
  eventsIgnored: 0, // ids already seen (a resumed stream repeats none, but a replay might)
  eventsStale: 0, // poses not after the last one held (already in the loaded trajectory)
  arrivals: [], // performance.now() of recent live poses, for the fps
  fps: null,
  connection: "idle", // idle | connecting | live | reconnecting | ended | failed
  streamKind: null, // "EventSource" | "fetch"
  loaded: false,
  pending: [], // events that arrived while the initial data was loading
  renderer: null,
  rendererReason: null,
  renders: 0,
  mapLoads: 0,
  errors: [],
  onError: (msg) => showError(msg),
};

// ------------------------------------------------------------------------------------------ the API
function apiUrl(path) {
  // Relative to the page (/viewer -> /v1/...), so the viewer also works behind a path prefix.
  return new URL(path, document.baseURI).toString();
}

function apiKey() {
  try {
    return sessionStorage.getItem(KEY_STORAGE);
  } catch {
    return null;
  }
}

async function problemOf(response, what) {
  let detail = `HTTP ${response.status} ${response.statusText}`.trim();
  try {
    const body = await response.json();
    if (body && typeof body.detail === "string") detail = body.detail;
  } catch {
    // not a problem body: the status line says it
  }
  return new ViewerError(`${what}: ${detail}`, response.status);
}

async function getJSON(path, what) {
  const headers = { Accept: "application/json" };
  const key = apiKey();
  if (key) headers["X-API-Key"] = key;
  let r;
  try {
    r = await fetch(apiUrl(path), { headers, cache: "no-store" });
  } catch (e) {
    throw new ViewerError(`${what}: the server did not answer (${e.message})`);
  }
  if (!r.ok) throw await problemOf(r, what);
  try {
    return await r.json();
  } catch {
    throw new ViewerError(`${what}: the answer is not JSON`);
  }
}

// ------------------------------------------------------------------------------- checking the JSON
const isNum = (x) => typeof x === "number" && Number.isFinite(x);

function need(ok, message) {
  if (!ok) throw new ViewerError(message);
}

function vec(v, n, where) {
  need(Array.isArray(v) && v.length === n && v.every(isNum), `${where} is not ${n} finite numbers`);
  return v;
}

function mat4(T, where) {
  need(Array.isArray(T) && T.length === 4, `${where} is not 4 rows of 4 numbers`);
  T.forEach((row, i) => vec(row, 4, `${where}[${i}]`));
  return T;
}

/** TrajectoryResponse -> [{t, seq, p, T}]. */
function parseTrajectory(body, keyframes) {
  const what = keyframes ? "trajectory?keyframes=true" : "trajectory";
  need(body && Array.isArray(body.poses), `${what}: the answer has no poses list`);
  need(body.keyframes === keyframes, `${what}: keyframes is ${body.keyframes}, expected ${keyframes}`);
  return body.poses.map((pose, i) => {
    const where = `${what}: poses[${i}]`;
    need(isNum(pose.t), `${where}.t is not a number`);
    vec(pose.position, 3, `${where}.position`);
    vec(pose.quaternion, 4, `${where}.quaternion`);
    if (i > 0) need(pose.t > body.poses[i - 1].t, `${where} is not after poses[${i - 1}]`);
    return {
      t: pose.t,
      seq: null,
      p: pose.position.slice(),
      T: poseMatrix(pose.position, pose.quaternion),
      kf_id: pose.kf_id ?? null,
    };
  });
}

/** MapResponse -> {ids, xyz, rgb, total, truncated} (rgb of a point without a colour: grey). */
function parseMap(body) {
  need(body && Array.isArray(body.points), "map: the answer has no points list");
  need(Number.isInteger(body.total) && typeof body.truncated === "boolean", "map: no total / truncated");
  const n = body.points.length;
  const ids = new Array(n);
  const xyz = new Float64Array(3 * n);
  const rgb = new Uint8Array(3 * n).fill(NO_RGB);
  body.points.forEach((pt, i) => {
    need(Number.isInteger(pt.id), `map: points[${i}].id is not an integer`);
    vec(pt.xyz, 3, `map: points[${i}].xyz`);
    ids[i] = pt.id;
    xyz.set(pt.xyz, 3 * i);
    if (pt.rgb != null) {
      need(
        Array.isArray(pt.rgb) && pt.rgb.length === 3 && pt.rgb.every((c) => Number.isInteger(c) && c >= 0 && c <= 255),
        `map: points[${i}].rgb is not 3 integers in 0-255`,
      );
      rgb.set(pt.rgb, 3 * i);
    }
  });
  return { ids, xyz, rgb, total: body.total, truncated: body.truncated };
}

// ----------------------------------------------------------------------------------------- the page
function showError(message) {
  model.errors.push(message);
  const el = $("status-error");
  el.textContent = [...new Set(model.errors)].slice(-3).join("\n"); // the latest few, one a line
  el.hidden = false;
}

function fail(e) {
  if (e instanceof ViewerError && e.status === 401) {
    const form = $("key-form");
    form.hidden = false;
    $("key-input").focus();
  }
  showError(e.message);
}

function setStatus(id, value, text = value == null ? "–" : String(value)) {
  const el = $(id);
  el.dataset.value = value == null ? "" : String(value);
  el.textContent = text;
}

function updateFps() {
  const now = performance.now();
  model.arrivals = model.arrivals.filter((a) => now - a <= FPS_WINDOW_MS);
  const a = model.arrivals;
  if (a.length >= 2 && a[a.length - 1] > a[0]) model.fps = ((a.length - 1) * 1000) / (a[a.length - 1] - a[0]);
  else if (model.fps !== null && a.length === 0) model.fps = 0; // live poses stopped
}

function updateStatus() {
  updateFps();
  const s = model.session;
  setStatus("status-session", model.sessionId, s && s.setup && s.setup.name ? `${s.setup.name} (${model.sessionId})` : model.sessionId);
  setStatus("status-sensor", s && s.setup ? s.setup.sensor : null);
  setStatus("status-state", model.sessionState);
  setStatus("status-tracking", model.tracking);
  setStatus("status-reason", model.reason);
  setStatus("status-frames", model.poses.length);
  setStatus("status-seq", model.lastSeq);
  setStatus("status-fps", model.fps === null ? null : Number(model.fps.toFixed(2)), model.fps === null ? "–" : model.fps.toFixed(1));
  setStatus("status-keyframes", model.keyframes.size);
  const lm = model.landmarks;
  setStatus("status-landmarks", lm.ids.length, lm.truncated ? `${lm.ids.length} of ${lm.total}` : String(lm.ids.length));
  setStatus("status-connection", model.connection);
  setStatus("status-renderer", model.renderer ? model.renderer.kind : null,
    model.renderer ? (model.rendererReason ? `${model.renderer.kind} (${model.rendererReason})` : model.renderer.kind) : "–");
}

function setConnection(state) {
  model.connection = state;
  updateStatus();
}

// -------------------------------------------------------------------------------------- rendering
const dirty = new Set();
let flushScheduled = false;

function markDirty(...parts) {
  for (const p of parts) dirty.add(p);
  if (flushScheduled) return;
  flushScheduled = true;
  requestAnimationFrame(() => {
    flushScheduled = false;
    const parts = new Set(dirty);
    dirty.clear();
    if (model.renderer) model.renderer.update(parts);
    updateStatus();
  });
}

function onRender() {
  model.renders += 1;
  const c = model.renderer.counts();
  const view = $("view");
  view.dataset.trajectoryPoints = c.trajectory;
  view.dataset.keyframes = c.keyframes;
  view.dataset.landmarks = c.landmarks;
  view.dataset.renders = model.renders;
}

function hasWebGL2() {
  const gl = document.createElement("canvas").getContext("webgl2");
  if (!gl) return false;
  const lose = gl.getExtension("WEBGL_lose_context");
  if (lose) lose.loseContext();
  return true;
}

async function initRenderer() {
  const view = $("view");
  const wanted = params.get("renderer") || "auto"; // auto | 2d (validated by the server)
  let reason = null;
  if (wanted !== "2d" && hasWebGL2()) {
    try {
      const { createRenderer3d } = await import("./render3d.js");
      model.renderer = createRenderer3d(view, model, onRender);
    } catch (e) {
      reason = `WebGL renderer failed: ${e.message}`;
      view.replaceChildren();
    }
  } else {
    reason = wanted === "2d" ? "asked for with ?renderer=2d" : "WebGL 2 is not available";
  }
  if (!model.renderer) {
    const { createRenderer2d } = await import("./render2d.js");
    model.renderer = createRenderer2d(view, model, onRender);
  }
  model.rendererReason = reason;
  view.dataset.renderer = model.renderer.kind;
  document.body.dataset.renderer = model.renderer.kind;
  updateStatus();
}

function keyframePosition(kf) {
  return [kf.T[0][3], kf.T[1][3], kf.T[2][3]];
}

/** Frame the data (and size the frusta from the trajectory's extent). */
function fit() {
  const kfs = [...model.keyframes.values()].map(keyframePosition);
  const cur = model.current ? [keyframePosition(model.current)] : [];
  const path = bounds([model.poses.map((p) => p.p), kfs, cur]);
  const all = bounds([model.poses.map((p) => p.p), kfs, cur], [], [model.landmarks.xyz]);
  const diag = (b) => (b ? Math.hypot(b.max[0] - b.min[0], b.max[1] - b.min[1], b.max[2] - b.min[2]) : 0);
  const d = diag(path) > 0 ? diag(path) : diag(all) > 0 ? diag(all) : 2.5;
  model.frustumSize = 0.04 * d;
  const o = model.origin;
  const box = all ?? { min: [o[0] - 1, o[1] - 1, o[2] - 1], max: [o[0] + 1, o[1] + 1, o[2] + 1] };
  if (!model.renderer) return;
  model.renderer.update(new Set(["keyframes", "current"]));
  model.renderer.fit(box);
}

// The GPU gets coordinates relative to an origin near the data (float32 would round ECEF metres).
function setOrigin(p) {
  if (model.originSet || !p) return;
  model.origin = [p[0], p[1], p[2]];
  model.originSet = true;
  model.trajectoryEpoch += 1;
  markDirty("trajectory", "keyframes", "current", "landmarks");
}

// ------------------------------------------------------------------------------------------ events
function applyEvent(ev) {
  if (!ev || typeof ev !== "object") throw new ViewerError("an event is not a JSON object");
  if (isNum(ev.id)) {
    if (ev.id <= model.lastEventId) {
      model.eventsIgnored += 1;
      return;
    }
    model.lastEventId = ev.id;
  }
  const where = `${ev.type} event ${ev.id}`;
  switch (ev.type) {
    case "pose": {
      mat4(ev.T_w_c, `${where}: T_w_c`);
      need(isNum(ev.t), `${where}: t is not a number`);
      const last = model.poses[model.poses.length - 1];
      if (last && !(ev.t > last.t)) {
        model.eventsStale += 1; // already in the trajectory loaded at start
        break;
      }
      const p = [ev.T_w_c[0][3], ev.T_w_c[1][3], ev.T_w_c[2][3]];
      setOrigin(p);
      model.poses.push({ t: ev.t, seq: ev.seq, p });
      model.current = { T: ev.T_w_c, tracking: ev.tracking };
      model.tracking = ev.tracking;
      if (ev.tracking === "ok") model.reason = null;
      model.lastSeq = ev.seq;
      model.arrivals.push(performance.now());
      markDirty("trajectory", "current");
      break;
    }
    case "keyframe": {
      mat4(ev.T_w_c, `${where}: T_w_c`);
      need(Number.isInteger(ev.kf_id), `${where}: kf_id is not an integer`);
      setOrigin([ev.T_w_c[0][3], ev.T_w_c[1][3], ev.T_w_c[2][3]]);
      model.keyframes.set(ev.kf_id, { kf_id: ev.kf_id, seq: ev.seq, t: ev.t, T: ev.T_w_c, landmarks: ev.landmarks });
      markDirty("keyframes");
      scheduleMapReload();
      break;
    }
    case "tracking": {
      model.tracking = ev.state;
      model.reason = ev.reason ?? null;
      if (model.current) model.current = { ...model.current, tracking: ev.state };
      markDirty("current");
      break;
    }
    case "session": {
      model.sessionState = ev.state;
      if (ev.state === "closed" || ev.state === "failed") {
        closeStream("ended");
        if (ev.state === "failed") showError(`session ${model.sessionId} failed: ${ev.detail ?? "no detail"}`);
        scheduleMapReload();
      }
      break;
    }
    default:
      model.eventsIgnored += 1; // a type this page does not know
      return;
  }
  model.eventsApplied += 1;
  markDirty();
}

function onEventData(data, lastId) {
  let ev;
  try {
    ev = JSON.parse(data);
  } catch {
    showError(`events: event ${lastId || "?"} is not JSON`);
    return;
  }
  if (!model.loaded) {
    model.pending.push(ev);
    // the stream is over: close it now, or EventSource would reconnect while the data loads
    if (ev && ev.type === "session" && (ev.state === "closed" || ev.state === "failed")) closeStream("ended");
    return;
  }
  try {
    applyEvent(ev);
  } catch (e) {
    showError(`events: ${e.message}`);
  }
}

let stream = null;

function closeStream(state) {
  if (stream) stream.close();
  stream = null;
  setConnection(state);
}

function eventsUrl() {
  return apiUrl(`v1/sessions/${encodeURIComponent(model.sessionId)}/events`);
}

/** EventSource: reconnects and sends Last-Event-ID by itself. */
function eventSourceStream(url) {
  const es = new EventSource(url);
  setConnection("connecting");
  es.onopen = () => setConnection("live");
  es.onerror = () => {
    if (es.readyState === EventSource.CLOSED) {
      setConnection("failed");
      probeEvents(url); // EventSource does not tell why: ask once with fetch
    } else if (model.connection !== "ended") {
      setConnection("reconnecting");
    }
  };
  const handler = (e) => onEventData(e.data, e.lastEventId);
  for (const type of EVENT_TYPES) es.addEventListener(type, handler);
  es.addEventListener("message", handler);
  return { kind: "EventSource", close: () => es.close() };
}

async function probeEvents(url) {
  const ctl = new AbortController();
  try {
    const headers = { Accept: "text/event-stream" };
    const key = apiKey();
    if (key) headers["X-API-Key"] = key;
    const r = await fetch(url, { headers, signal: ctl.signal, cache: "no-store" });
    if (!r.ok) fail(await problemOf(r, "events"));
    else if (!(r.headers.get("content-type") || "").startsWith("text/event-stream"))
      showError(`events: the answer is ${r.headers.get("content-type")}, not text/event-stream`);
  } catch (e) {
    showError(`events: the server did not answer (${e.message})`);
  } finally {
    ctl.abort();
  }
}

/** Read a text/event-stream body (the HTML standard's parser): calls on.event(type, data, lastId). */
export async function readEventStream(body, on) {
  const reader = body.pipeThrough(new TextDecoderStream()).getReader();
  let buf = "";
  let data = [];
  let type = "";
  const line = (l) => {
    if (l === "") {
      on.id(on.lastId());
      if (data.length) on.event(type || "message", data.join("\n"), on.lastId());
      data = [];
      type = "";
      return;
    }
    if (l[0] === ":") return; // a comment (keep-alive)
    const i = l.indexOf(":");
    const field = i < 0 ? l : l.slice(0, i);
    let value = i < 0 ? "" : l.slice(i + 1);
    if (value[0] === " ") value = value.slice(1);
    if (field === "data") data.push(value);
    else if (field === "event") type = value;
    else if (field === "id" && !value.includes("\0")) on.setId(value);
    else if (field === "retry" && /^\d+$/.test(value)) on.retry(Number(value));
  };
  const eol = /\r\n|\r|\n/;
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return; // an event without its blank line is dropped, as the standard says
    buf += value;
    for (let m = eol.exec(buf); m; m = eol.exec(buf)) {
      if (m[0] === "\r" && m.index === buf.length - 1) break; // maybe the \r of a \r\n split across chunks
      line(buf.slice(0, m.index));
      buf = buf.slice(m.index + m[0].length);
    }
  }
}

/** fetch + readEventStream: for a server that needs X-API-Key (EventSource cannot send headers). */
function fetchStream(url, key) {
  const ctl = new AbortController();
  let closed = false;
  let retryMs = 1000;
  let lastId = "";
  let idBuffer = "";
  (async () => {
    setConnection("connecting");
    while (!closed) {
      try {
        const headers = { Accept: "text/event-stream", "X-API-Key": key };
        if (lastId !== "") headers["Last-Event-ID"] = lastId;
        const r = await fetch(url, { headers, cache: "no-store", signal: ctl.signal });
        if (r.status === 204) {
          setConnection("ended"); // the server says: do not reconnect
          return;
        }
        if (!r.ok) {
          const problem = await problemOf(r, "events");
          if (r.status < 500 && r.status !== 429) {
            setConnection("failed");
            fail(problem);
            return;
          }
          throw problem;
        }
        const ctype = r.headers.get("content-type") || "";
        if (!ctype.startsWith("text/event-stream")) {
          setConnection("failed");
          showError(`events: the answer is ${ctype || "untyped"}, not text/event-stream`);
          return;
        }
        setConnection("live");
        await readEventStream(r.body, {
          lastId: () => idBuffer,
          setId: (id) => (idBuffer = id),
          id: (id) => (lastId = id),
          retry: (ms) => (retryMs = ms),
          event: (_type, data, id) => onEventData(data, id),
        });
      } catch (e) {
        if (closed) return;
        if (e instanceof ViewerError) showError(e.message);
      }
      if (closed) return;
      setConnection("reconnecting");
      await new Promise((resolve) => setTimeout(resolve, retryMs));
    }
  })();
  return {
    kind: "fetch",
    close: () => {
      closed = true;
      ctl.abort();
    },
  };
}

function openStream() {
  const key = apiKey();
  stream = key ? fetchStream(eventsUrl(), key) : eventSourceStream(eventsUrl());
  model.streamKind = stream.kind;
}

// -------------------------------------------------------------------------------------------- map
let mapTimer = null;
let mapLoading = false;
let mapAgain = false;
let mapLastLoad = 0;

function mapPath() {
  const limit = Number.parseInt(params.get("limit") || "", 10);
  const n = Number.isInteger(limit) && limit > 0 ? limit : DEFAULT_LIMIT;
  return `v1/sessions/${encodeURIComponent(model.sessionId)}/map?format=json&limit=${n}`;
}

function setLandmarks(lm) {
  model.landmarks = lm;
  if (lm.ids.length) setOrigin(Array.from(lm.xyz.subarray(0, 3)));
  markDirty("landmarks");
}

/** Reload the map after new keyframes, at most once every MAP_REFRESH_MS. */
function scheduleMapReload() {
  if (mapLoading) {
    mapAgain = true;
    return;
  }
  if (mapTimer !== null) return;
  const wait = Math.max(0, mapLastLoad + MAP_REFRESH_MS - performance.now());
  mapTimer = setTimeout(async () => {
    mapTimer = null;
    mapLoading = true;
    try {
      setLandmarks(parseMap(await getJSON(mapPath(), "map")));
      model.mapLoads += 1;
    } catch (e) {
      fail(e);
    } finally {
      mapLoading = false;
      mapLastLoad = performance.now();
      if (mapAgain) {
        mapAgain = false;
        scheduleMapReload();
      }
    }
  }, wait);
}

// ------------------------------------------------------------------------------------ the two views
async function showSession(id) {
  model.mode = "session";
  model.sessionId = id;
  $("scene").hidden = false;
  $("title").textContent = `session ${id}`;
  document.title = `${id} · slam-service viewer`;
  updateStatus();
  const session = await getJSON(`v1/sessions/${encodeURIComponent(id)}`, `session ${id}`);
  model.session = session;
  model.sessionState = session.state;
  model.up = session.setup && String(session.setup.sensor).endsWith("-inertial") ? "+z" : "-y";
  $("up-axis").value = model.up;
  if (session.setup && session.setup.name) $("title").textContent = `${session.setup.name} (${id})`;
  await initRenderer();

  openStream(); // first, so that nothing happens between the loads and the stream; events wait in pending
  const sid = encodeURIComponent(id);
  const [traj, kfs, map, pose] = await Promise.allSettled([
    getJSON(`v1/sessions/${sid}/trajectory?format=json`, "trajectory").then((b) => parseTrajectory(b, false)),
    getJSON(`v1/sessions/${sid}/trajectory?format=json&keyframes=true`, "keyframes").then((b) =>
      parseTrajectory(b, true),
    ),
    getJSON(mapPath(), "map").then(parseMap),
    getJSON(`v1/sessions/${sid}/pose`, "pose"),
  ]);
  for (const r of [traj, kfs, map]) if (r.status === "rejected") fail(r.reason);

  if (traj.status === "fulfilled") {
    model.poses = traj.value.map(({ t, seq, p }) => ({ t, seq, p }));
    model.trajectoryEpoch += 1;
    setOrigin(model.poses.length ? model.poses[0].p : null);
  }
  if (kfs.status === "fulfilled") {
    kfs.value.forEach((kf, i) => {
      const kfId = kf.kf_id ?? i;
      model.keyframes.set(kfId, { kf_id: kfId, seq: null, t: kf.t, T: kf.T, landmarks: null });
    });
    if (kfs.value.length) setOrigin(kfs.value[0].p);
  }
  if (map.status === "fulfilled") {
    setLandmarks(map.value);
    model.mapLoads += 1;
    mapLastLoad = performance.now();
  }
  if (pose.status === "fulfilled" && pose.value && typeof pose.value.tracking === "string") {
    const p = pose.value;
    model.tracking = p.tracking;
    model.reason = p.reason ?? null;
    model.lastSeq = p.seq ?? null;
    if (p.T_w_c) model.current = { T: mat4(p.T_w_c, "pose: T_w_c"), tracking: p.tracking };
  }

  model.loaded = true;
  const pending = model.pending;
  model.pending = [];
  for (const ev of pending) {
    try {
      applyEvent(ev);
    } catch (e) {
      showError(`events: ${e.message}`);
    }
  }
  markDirty("trajectory", "keyframes", "current", "landmarks");
  fit();
  updateStatus();
}

async function showPicker() {
  model.mode = "picker";
  $("picker").hidden = false;
  const body = await getJSON("v1/sessions", "sessions");
  need(body && Array.isArray(body.sessions), "sessions: the answer has no sessions list");
  const rows = body.sessions.map((s) => {
    const tr = document.createElement("tr");
    tr.dataset.sessionId = s.id;
    const a = document.createElement("a");
    a.href = `?session=${encodeURIComponent(s.id)}`;
    a.textContent = s.setup && s.setup.name ? `${s.setup.name} (${s.id})` : s.id;
    const cells = [a, s.setup ? s.setup.sensor : "", s.state, String(s.frames), String(s.created_at).replace("T", " ")];
    for (const c of cells) {
      const td = document.createElement("td");
      if (c instanceof Node) td.appendChild(c);
      else td.textContent = c;
      tr.appendChild(td);
    }
    return tr;
  });
  $("sessions").replaceChildren(...rows);
  $("sessions-table").hidden = rows.length === 0;
  $("sessions-empty").hidden = rows.length !== 0;
}

function wireControls() {
  $("fit").addEventListener("click", fit);
  for (const layer of ["trajectory", "keyframes", "landmarks"]) {
    $(`show-${layer}`).addEventListener("change", (e) => model.renderer && model.renderer.setVisible(layer, e.target.checked));
  }
  $("up-axis").addEventListener("change", (e) => {
    model.up = e.target.value;
    markDirty("trajectory", "keyframes", "current", "landmarks");
    fit();
  });
  $("key-form").addEventListener("submit", (e) => {
    e.preventDefault();
    const key = $("key-input").value.trim();
    if (!key) return;
    sessionStorage.setItem(KEY_STORAGE, key);
    location.reload();
  });
  setInterval(updateStatus, 1000); // the fps decays when poses stop
}

function snapshot() {
  const lm = model.landmarks;
  return {
    mode: model.mode,
    sessionId: model.sessionId,
    sessionState: model.sessionState,
    sensor: model.session && model.session.setup ? model.session.setup.sensor : null,
    up: model.up,
    origin: [...model.origin],
    loaded: model.loaded,
    tracking: model.tracking,
    reason: model.reason,
    frames: model.poses.length,
    lastSeq: model.lastSeq,
    fps: model.fps,
    trajectory: model.poses.map((p) => p.p),
    trajectoryT: model.poses.map((p) => p.t),
    keyframes: [...model.keyframes.values()].sort((a, b) => a.kf_id - b.kf_id),
    current: model.current,
    frustumSize: model.frustumSize,
    landmarks: { ids: lm.ids, xyz: Array.from(lm.xyz), rgb: Array.from(lm.rgb), total: lm.total, truncated: lm.truncated },
    lastEventId: model.lastEventId,
    eventsApplied: model.eventsApplied,
    eventsIgnored: model.eventsIgnored,
    eventsStale: model.eventsStale,
    connection: model.connection,
    streamKind: model.streamKind,
    renderer: model.renderer ? model.renderer.kind : null,
    rendererInfo: model.renderer ? model.renderer.info() : null,
    rendererReason: model.rendererReason,
    renders: model.renders,
    mapLoads: model.mapLoads,
    errors: [...model.errors],
  };
}

async function main() {
  const hash = new URLSearchParams(location.hash.slice(1));
  if (hash.get("key")) {
    sessionStorage.setItem(KEY_STORAGE, hash.get("key"));
    history.replaceState(null, "", location.pathname + location.search); // the key leaves the address bar
  }
  wireControls();
  const id = params.get("session");
  try {
    if (id) await showSession(id);
    else await showPicker();
  } catch (e) {
    fail(e);
  }
}

Object.defineProperty(window, "viewerState", { get: snapshot });
window.viewer = { fit, snapshot, debug: () => (model.renderer ? model.renderer.debug() : null) };
main();
