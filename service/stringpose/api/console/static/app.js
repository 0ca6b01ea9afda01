// The stringpose operator console: the live view (three.js), the plots (uPlot), the workflows and the health
// panel. Plain ES module, no build step. Every URL is relative to the page (/<prefix>/console/), so the console
// works unchanged behind a reverse proxy under a sub-path.
import * as THREE from 'three';
import { OrbitControls } from './vendor/three/OrbitControls.js';

const API = '../api/v1/';
const METRICS = '../metrics';
const TOKEN_KEY = 'stringpose-console-token';
const WINDOW_S = 10;            // the plots show the last 10 s
const STREAM_LOST_S = 1.0;      // no frame for this long: the stream is lost, nothing shown is current
const STATE_COLOURS = { in_range: 0x2e7d32, out_of_range: 0xef6c00, jump_latched: 0xc62828, not_homed: 0x9e9e9e,
  excluded: 0xd500f9, inconsistent: 0xc62828 };
const STATE_WORDS = { in_range: 'in range', out_of_range: 'out of range', jump_latched: 'jump latched', not_homed: 'not homed',
  excluded: 'excluded (disagrees with the others)', inconsistent: 'over its tolerance' };

// what the page shows, readable by people debugging it (and by the browser tests)
const state = window.consoleState = {
  frames: 0, lastFrame: null, lastFrameAt: 0, streamLost: false, banner: null,
  view3d: { ok: false, error: null, stringColours: [] }, settings: null, geometryId: null,
};

const $ = (sel, root = document) => root.querySelector(sel);
const $$ = (sel, root = document) => Array.from(root.querySelectorAll(sel));
const fmt = (v, d = 3) => (v === null || v === undefined || Number.isNaN(v)) ? '—' : Number(v).toFixed(d);
const esc = (s) => String(s).replace(/[&<>"']/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;' }[c]));

// ------------------------------------------------------------------ REST
class ApiError extends Error {
  constructor(status, body) {
    super((body && body.error) || `HTTP ${status}`);
    this.status = status; this.body = body || {};
  }
}

function token() { return sessionStorage.getItem(TOKEN_KEY); }

async function api(method, path, body, { contentType, raw } = {}) {
  const headers = {};
  const t = token();
  if (t && method !== 'GET') headers.Authorization = `Bearer ${t}`;
  let payload;
  if (body !== undefined) {
    if (contentType) { headers['Content-Type'] = contentType; payload = body; }
    else { headers['Content-Type'] = 'application/json'; payload = JSON.stringify(body); }
  }
  let r;
  try {
    r = await fetch(path.startsWith('../') ? path : API + path, { method, headers, body: payload });
  } catch (exc) {
    throw new ApiError(0, { error: `the API did not answer (${exc.message})` });
  }
  if (raw && r.ok) return r;
  const text = await r.text();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch { data = { error: text }; }
  if (!r.ok) throw new ApiError(r.status, data);
  return data;
}

// A number typed into a form; anything that is not one goes to the API as typed, so that its own message
// (not a guess of ours) says what is wrong.
function num(v) {
  const s = String(v).trim();
  return s !== '' && Number.isFinite(Number(s)) ? Number(s) : s;
}

function clearErrors(form) {
  $$('.field-error, .form-error', form).forEach((e) => { e.textContent = ''; });
  $$('.invalid', form).forEach((e) => e.classList.remove('invalid'));
}

// The API's error beside the field it names (detail.errors[].loc), else beside the form's button.
function showError(form, err) {
  clearErrors(form);
  const errors = (err.body && err.body.detail && err.body.detail.errors) || [];
  let placed = false;
  for (const e of errors) {
    const parts = String(e.loc || '').split('.').filter((p) => !/^\d+$/.test(p));
    const field = parts[parts.length - 1];
    const span = field && $(`[data-error-for="${field}"]`, form);
    if (span) {
      span.textContent = e.msg;
      const input = $(`[data-field="${field}"]`, form);
      if (input) input.classList.add('invalid');
      placed = true;
    }
  }
  const formSpan = $('[data-error-for="_form"]', form);
  if (formSpan && !placed) {
    formSpan.textContent = err.status === 401 ? `log in first: ${err.message}` : err.message;
  }
}

async function pollJob(id, onProgress) {
  for (;;) {
    const j = await api('GET', `jobs/${encodeURIComponent(id)}?wait_s=1`);
    onProgress(j);
    if (['succeeded', 'failed', 'cancelled'].includes(j.state)) return j;
  }
}

function showProgress(prefix, j) {
  const p = j.progress || {};
  const bar = $(`#${prefix}-progress`);
  bar.max = Math.max(1, p.total || 1); bar.value = p.step || 0;
  const eta = p.eta_s ? `, about ${Math.round(p.eta_s)} s left` : '';
  let msg = `${j.state}: ${p.message || ''} (${p.step || 0} of ${p.total || '?'}${eta})`;
  if (j.state === 'failed') msg = `failed: ${j.error}`;
  const el = $(`#${prefix}-msg`);
  el.textContent = msg;
  el.className = j.state === 'failed' ? 'bad-text' : (j.state === 'succeeded' ? 'ok-text' : '');
}

// ------------------------------------------------------------------ login
function setLoggedIn(on) {
  const who = $('#who');
  who.textContent = on ? 'logged in' : 'read only';
  who.classList.toggle('logged-in', on);
  $('#logout').hidden = !on;
  $('#login').hidden = on;
  $('#token').hidden = on;
  document.body.dataset.auth = on ? 'yes' : 'no';
}

function setupLogin() {
  const form = $('#login-form');
  form.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    clearErrors(form);
    const t = $('#token').value.trim();
    sessionStorage.setItem(TOKEN_KEY, t);
    try {
      await api('POST', 'console/login');
      $('#token').value = '';
      setLoggedIn(true);
    } catch (err) {
      sessionStorage.removeItem(TOKEN_KEY);
      $('[data-error-for="token"]', form).textContent = err.message;
      setLoggedIn(false);
    }
  });
  $('#logout').addEventListener('click', () => { sessionStorage.removeItem(TOKEN_KEY); setLoggedIn(false); });
  setLoggedIn(Boolean(token()));
}

// ------------------------------------------------------------------ 3D view
const view = { scene: null, camera: null, renderer: null, controls: null, helmet: null, strings: [], B: null, H: null };

function setupView() {
  const el = $('#view3d');
  try {
    const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    renderer.setSize(el.clientWidth, el.clientHeight);
    el.appendChild(renderer.domElement);
    const scene = new THREE.Scene();
    scene.background = new THREE.Color(0x10161d);
    const camera = new THREE.PerspectiveCamera(40, el.clientWidth / el.clientHeight, 1, 5000);
    camera.up.set(0, 0, 1);
    camera.position.set(520, -420, 300);
    scene.add(new THREE.AmbientLight(0xffffff, 0.6));
    const sun = new THREE.DirectionalLight(0xffffff, 1.2);
    sun.position.set(300, -200, 500);
    scene.add(sun);
    scene.add(new THREE.AxesHelper(60));
    const controls = new OrbitControls(camera, renderer.domElement);
    Object.assign(view, { scene, camera, renderer, controls });
    state.view3d.ok = true;
    const loop = () => { controls.update(); renderer.render(scene, camera); requestAnimationFrame(loop); };
    loop();
  } catch (exc) {
    state.view3d.error = String(exc);
    el.textContent = `3D view unavailable in this browser: ${exc.message}`;
  }
}

function buildGeometry(geometry) {
  if (!view.scene) return;
  for (const o of view.scene.children.filter((c) => c.userData.rig)) view.scene.remove(o);
  const B = geometry.legs.map((l) => new THREE.Vector3(...l.B_mm));
  const H = geometry.legs.map((l) => new THREE.Vector3(...l.H_mm));
  const centre = B.reduce((a, b) => a.clone().add(b), new THREE.Vector3()).multiplyScalar(1 / B.length);
  const radius = B.reduce((a, b) => a + Math.hypot(b.x - centre.x, b.y - centre.y), 0) / B.length;
  const ring = new THREE.Mesh(new THREE.TorusGeometry(radius, 6, 12, 96),
    new THREE.MeshStandardMaterial({ color: 0x5c6b7a, metalness: 0.3, roughness: 0.6 }));
  ring.position.copy(centre);
  ring.userData.rig = true;
  view.scene.add(ring);
  for (const b of B) {
    const m = new THREE.Mesh(new THREE.SphereGeometry(5), new THREE.MeshStandardMaterial({ color: 0xb0bec5 }));
    m.position.copy(b); m.userData.rig = true; view.scene.add(m);
  }
  const helmet = new THREE.Group();
  helmet.userData.rig = true;
  // the head under the helmet: an ellipsoid below the anchors' plane, the helmet's rim through the anchors
  const hz = H.reduce((a, h) => a + h.z, 0) / H.length;
  const hr = H.reduce((a, h) => a + Math.hypot(h.x, h.y), 0) / H.length;
  const head = new THREE.Mesh(new THREE.SphereGeometry(hr * 0.62, 32, 16),
    new THREE.MeshStandardMaterial({ color: 0xd7c9a8, transparent: true, opacity: 0.85 }));
  head.scale.set(1.0, 0.85, 1.1);
  head.position.set(0, 0, hz - hr * 0.45);
  helmet.add(head);
  const rim = new THREE.LineLoop(new THREE.BufferGeometry().setFromPoints(H),
    new THREE.LineBasicMaterial({ color: 0xffe082 }));
  helmet.add(rim);
  for (const h of H) {
    const m = new THREE.Mesh(new THREE.SphereGeometry(4), new THREE.MeshStandardMaterial({ color: 0xffb300 }));
    m.position.copy(h); helmet.add(m);
    const arm = new THREE.BufferGeometry().setFromPoints([new THREE.Vector3(0, 0, hz - hr * 0.1), h]);
    helmet.add(new THREE.Line(arm, new THREE.LineBasicMaterial({ color: 0x8d6e63 })));
  }
  view.scene.add(helmet);
  // the strings: thin cylinders (WebGL draws lines one pixel wide), coloured by their state
  view.strings = H.map(() => {
    const mesh = new THREE.Mesh(new THREE.CylinderGeometry(2.2, 2.2, 1, 8),
      new THREE.MeshStandardMaterial({ color: STATE_COLOURS.not_homed }));
    mesh.userData.rig = true;
    view.scene.add(mesh);
    return mesh;
  });
  Object.assign(view, { helmet, B, H });
  view.controls.target.set(centre.x, centre.y, centre.z * 0.5);
  view.camera.position.set(centre.x + radius * 2.6, centre.y - radius * 2.2, centre.z + radius * 2.0);
}

function updateView(frame, current) {
  if (!view.helmet || !frame.pose) return;
  const p = frame.pose;
  if (p.pos_mm.every(Number.isFinite) && p.euler_zyx_deg.every(Number.isFinite)) {
    const [az, ay, ax] = p.euler_zyx_deg.map(THREE.MathUtils.degToRad);
    view.helmet.position.set(...p.pos_mm);
    view.helmet.rotation.set(ax, ay, az, 'ZYX');   // intrinsic ZYX: R = Rz(az) Ry(ay) Rx(ax)
    view.helmet.updateMatrixWorld(true);
  }
  state.view3d.stringColours = [];
  view.strings.forEach((mesh, i) => {
    // a string of the geometry the frame does not report (another rig's sample): shown as unknown, grey
    const s = frame.strings[i] || { state: 'not_homed' };
    const tip = view.H[i].clone().applyMatrix4(view.helmet.matrixWorld);
    const dir = tip.clone().sub(view.B[i]);
    mesh.position.copy(view.B[i]).addScaledVector(dir, 0.5);
    mesh.scale.set(1, Math.max(dir.length(), 1e-3), 1);
    mesh.quaternion.setFromUnitVectors(new THREE.Vector3(0, 1, 0), dir.normalize());
    const colour = current ? STATE_COLOURS[s.state] : STATE_COLOURS.not_homed;
    mesh.material.color.setHex(colour);
    state.view3d.stringColours.push(colour);
  });
  view.helmet.children[0].material.opacity = current ? 0.85 : 0.3;
}

// ------------------------------------------------------------------ plots
const plots = {};
const buf = { t: [], x: [], y: [], z: [], az: [], ay: [], ax: [], res: [], p50: [], p99: [] };

function makePlot(id, title, unit, series, yFromZero = false) {
  const el = $(`#${id}`);
  const y = yFromZero ? { range: (u, min, max) => [0, Math.max(max || 0, 1e-6) * 1.1] } : {};
  const opts = {
    title, width: Math.max(280, el.clientWidth), height: 150,
    scales: { x: { time: true }, y },
    series: [{}, ...series.map(([label, stroke]) => ({ label, stroke, width: 1.5, spanGaps: false }))],
    axes: [{}, { label: unit, size: 55 }],
    legend: { live: false },
  };
  plots[id] = { u: new uPlot(opts, [[], ...series.map(() => [])], el), keys: series.map((s) => s[2]) };
}

function setupPlots() {
  makePlot('plot-pos', 'position', 'mm', [['x', '#d32f2f', 'x'], ['y', '#388e3c', 'y'], ['z', '#1976d2', 'z']]);
  makePlot('plot-rot', 'rotation', 'deg', [['a_z', '#d32f2f', 'az'], ['a_y', '#388e3c', 'ay'], ['a_x', '#1976d2', 'ax']]);
  makePlot('plot-res', 'FK residual', 'mm', [['residual', '#6a1b9a', 'res']], true);
  makePlot('plot-late', 'loop lateness', 'µs', [['p50', '#00838f', 'p50'], ['p99', '#ef6c00', 'p99']], true);
}

function pushPlots(frame, current) {
  const p = frame.pose;
  const ok = current && p && p.valid;
  const v = (x) => (ok && Number.isFinite(x) ? x : null);   // invalid or stale samples leave a gap
  buf.t.push(frame.t_ns / 1e9);
  buf.x.push(v(p && p.pos_mm[0])); buf.y.push(v(p && p.pos_mm[1])); buf.z.push(v(p && p.pos_mm[2]));
  buf.az.push(v(p && p.euler_zyx_deg[0])); buf.ay.push(v(p && p.euler_zyx_deg[1])); buf.ax.push(v(p && p.euler_zyx_deg[2]));
  buf.res.push(current && p && Number.isFinite(p.residual_mm) ? p.residual_mm : null);
  const st = frame.status;
  buf.p50.push(st && !frame.stale ? st.lateness_p50_us : null);
  buf.p99.push(st && !frame.stale ? st.lateness_p99_us : null);
  const cut = buf.t[buf.t.length - 1] - WINDOW_S;
  let k = 0;
  while (k < buf.t.length && buf.t[k] < cut) k++;
  if (k) for (const a of Object.values(buf)) a.splice(0, k);
}

let plotQueued = false;
function redrawPlots() {
  if (plotQueued) return;
  plotQueued = true;
  requestAnimationFrame(() => {
    plotQueued = false;
    for (const { u, keys } of Object.values(plots)) u.setData([buf.t, ...keys.map((k) => buf[k])]);
  });
}

// ------------------------------------------------------------------ the live stream
function setBanner(level, st, text) {
  const b = $('#banner');
  b.className = `banner ${level}`;
  b.dataset.state = st;
  b.textContent = text;
  state.banner = { level, state: st, text };
}

function showNumbers(frame, current) {
  const p = frame.pose;
  // numbers only for a current, valid pose: an invalid or stale one is no measurement (the banner says why)
  const show = Boolean(current && p && p.valid);
  $('#pose-table').classList.toggle('stale-values', !show);
  const put = (id, v, d) => { $(id).textContent = show ? fmt(v, d) : '—'; };
  put('#p-x', p && p.pos_mm[0], 3); put('#p-y', p && p.pos_mm[1], 3); put('#p-z', p && p.pos_mm[2], 3);
  put('#p-az', p && p.euler_zyx_deg[0], 3); put('#p-ay', p && p.euler_zyx_deg[1], 3); put('#p-ax', p && p.euler_zyx_deg[2], 3);
  put('#p-res', p && p.residual_mm, 4);
  $('#p-seq').textContent = p ? p.seq : '—';
  $('#p-age').textContent = p && p.age_s !== null ? fmt(p.age_s * 1000, 0) : '—';
  $('#p-cal').textContent = p ? p.calibration : '—';
  $('#p-flags').textContent = current && p ? (p.flag_words.length ? p.flag_words.join('; ') : 'none') : '—';
  // a stale frame's string states are as old as its pose: not shown as the strings' state now
  // seven or eight strings: each string's residual too (measured minus fitted length at the pose)
  const redundant = frame.strings.length > 6;
  const res = (s) => (redundant ? `<td>${current ? fmt(s.residual_mm, 3) : '—'}</td>` : '');
  const rows = frame.strings.map((s) => current
    ? `<tr data-leg="${s.leg}" data-state="${s.state}"><td>${s.leg}</td><td>${fmt(s.length_mm, 2)}</td>${res(s)}` +
      `<td><span class="dot ${s.state}"></span>${STATE_WORDS[s.state]}</td></tr>`
    : `<tr data-leg="${s.leg}" data-state="unknown"><td>${s.leg}</td><td>—</td>${res(s)}<td>unknown (no current sample)</td></tr>`);
  const head = `<tr><th>string</th><th>length (mm)</th>${redundant ? '<th>residual (mm)</th>' : ''}<th>state</th></tr>`;
  $('#strings').innerHTML = head + rows.join('');
}

function onFrame(frame) {
  state.frames += 1;
  state.lastFrame = frame;
  state.lastFrameAt = performance.now();
  state.streamLost = false;
  const current = !frame.stale;
  setBanner(frame.banner.level, frame.banner.state, frame.banner.text);
  showNumbers(frame, current);
  const cal = frame.status && frame.status.calibration;
  if (cal && cal !== state.geometryId) {
    state.geometryId = cal;
    api('GET', `calibrations/${encodeURIComponent(cal)}`).then((rec) => buildGeometry(rec.geometry)).catch(() => { state.geometryId = null; });
  }
  updateView(frame, current);
  pushPlots(frame, current);
  redrawPlots();
}

function setupStream() {
  const rate = (state.settings && state.settings.stream_rate_hz) || 30;
  const es = new EventSource(`${API}console/stream?rate_hz=${rate}`);
  es.addEventListener('frame', (ev) => onFrame(JSON.parse(ev.data)));
  setInterval(() => {   // the browser's own check: a stream that stopped shows nothing as current
    const age = (performance.now() - state.lastFrameAt) / 1000;
    if (state.lastFrame && age > STREAM_LOST_S && !state.streamLost) {
      state.streamLost = true;
      const f = { ...state.lastFrame, stale: true };
      setBanner('bad', 'stream_lost', `STREAM LOST: no frame from the API for ${age.toFixed(1)} s; nothing shown is current`);
      showNumbers(f, false);
      updateView(f, false);
    }
  }, 250);
}

// ------------------------------------------------------------------ health
const HEALTH = [
  ['core', (s) => (s.core.alive ? 'alive' : 'GONE'), (s) => !s.core.alive],
  ['board link', (s) => s.board_link || '—', (s) => s.board_link !== 'ok'],
  ['real-time (core loop)', (s) => !s.realtime ? '—' : (s.realtime.granted ? `SCHED_FIFO ${s.realtime.priority}` : `NO: normal priority (${s.realtime.reason || 'refused'})`), (s) => Boolean(s.realtime) && !s.realtime.granted],
  ['loop rate', (s) => s.loop ? `${fmt(s.loop.rate_hz, 1)} / ${fmt(s.loop.target_rate_hz, 0)} Hz` : '—'],
  ['lateness p50 / p99 / max', (s) => s.loop ? `${fmt(s.loop.lateness_p50_us, 0)} / ${fmt(s.loop.lateness_p99_us, 0)} / ${fmt(s.loop.lateness_max_us, 0)} µs` : '—'],
  ['missed ticks', (s) => s.loop ? s.loop.missed_ticks : '—'],
  ['late ticks', (s) => s.loop ? s.loop.late_ticks : '—'],
  ['board timeouts / errors', (s) => s.loop ? `${s.loop.board_timeouts} / ${s.loop.board_errors}` : '—'],
  ['FK failures', (s) => s.loop ? s.loop.fk_failures : '—'],
  ['valid fraction', (s) => s.loop ? fmt(s.loop.valid_fraction, 3) : '—'],
  ['homed', (s) => (s.homed === null ? '—' : (s.homed ? 'yes' : 'NO')) + (s.homing_mode ? ' (homing mode)' : ''), (s) => s.homed === false],
  ['calibration (core / store)', (s) => `${s.calibration.core || '—'} / ${s.calibration.store_active || '—'}`],
  ['positioner', (s) => s.positioner.kind + (s.positioner.error ? `: ${s.positioner.error}` : ''), (s) => Boolean(s.positioner.error)],
  ['job', (s) => s.job ? `${s.job.kind} ${s.job.state}` : 'none'],
  ['samples received', (s) => s.samples_received],
];
const METRIC_NAMES = ['stringpose_loop_rate_hz', 'stringpose_lateness_p99_us', 'stringpose_missed_ticks_total',
  'stringpose_valid_fraction', 'stringpose_board_timeouts_total', 'stringpose_ambiguous_samples_total',
  'stringpose_pose_age_seconds', 'stringpose_console_streams', 'stringpose_core_realtime'];

async function refreshHealth() {
  try {
    const s = await api('GET', 'status');
    $('#rig-id').textContent = s.rig_id;
    $('#health-list').innerHTML = HEALTH.map(([k, f, bad]) =>
      `<dt>${esc(k)}</dt><dd class="${bad && bad(s) ? 'bad' : ''}" data-key="${esc(k)}">${esc(f(s))}</dd>`).join('');
  } catch (err) {
    $('#health-list').innerHTML = `<dt>API</dt><dd class="bad">${esc(err.message)}</dd>`;
  }
}

async function refreshMetrics() {
  try {
    const r = await api('GET', METRICS, undefined, { raw: true });
    const text = await r.text();
    const values = {};
    for (const line of text.split('\n')) {
      if (!line || line.startsWith('#')) continue;
      const m = line.match(/^([a-zA-Z_:][\w:]*)(\{[^}]*\})?\s+(\S+)/);
      if (m && METRIC_NAMES.includes(m[1])) values[m[1]] = Number(m[3]);
    }
    $('#metrics-list').innerHTML = METRIC_NAMES.filter((n) => n in values)
      .map((n) => `<dt>${esc(n.replace('stringpose_', ''))}</dt><dd>${esc(fmt(values[n], n.endsWith('total') || n.endsWith('streams') ? 0 : 3))}</dd>`).join('');
  } catch (err) {
    $('#metrics-list').innerHTML = `<dt>/metrics</dt><dd class="bad">${esc(err.message)}</dd>`;
  }
}

// ------------------------------------------------------------------ homing
function setupHoming() {
  const form = $('#home-form');
  form.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    clearErrors(form);
    const body = { timeout_s: num(form.timeout_s.value), gesture: form.gesture.checked };
    let ref;
    try { ref = await api('POST', 'homing', body); } catch (err) { showError(form, err); return; }
    const j = await pollJob(ref.id, (job) => {
      showProgress('home', job);
      const strings = (job.progress.detail && job.progress.detail.strings) || [];
      $('#home-strings').innerHTML = strings.map((s) =>
        `<li class="${s.latched ? 'done' : ''}" data-leg="${s.leg}">${s.leg} ${s.latched ? '✓' : '·'}</li>`).join('');
    });
    $('#home-result').innerHTML = j.state === 'succeeded'
      ? `<span class="ok-text">homed</span>: offsets ${esc(j.result.offsets_counts.join(', '))} counts`
      : `<span class="bad-text">${esc(j.error || j.state)}</span>`;
  });
}

// ------------------------------------------------------------------ calibration
function paramTable(params) {
  const pm = (v, se, d = 3) => `${fmt(v, d)} ± ${fmt(se, d)}`;
  const rows = params.map((p) => `<tr><th>${p.leg}</th>` +
    [0, 1, 2].map((i) => `<td>${pm(p.B_mm[i], p.std_errors.B_mm[i])}</td>`).join('') +
    [0, 1, 2].map((i) => `<td>${pm(p.H_mm[i], p.std_errors.H_mm[i])}</td>`).join('') +
    `<td>${pm(p.dL_mm, p.std_errors.dL_mm)}</td></tr>`);
  return '<table class="params"><tr><th>leg</th><th>B x</th><th>B y</th><th>B z</th><th>H x</th><th>H y</th><th>H z</th>' +
    `<th>dL</th></tr>${rows.join('')}</table><p class="muted">mm, ± one standard error</p>`;
}

function validationTable(v) {
  if (!v || !v.calibrated) return '';
  const keys = Object.keys(v.calibrated).filter((k) => typeof v.calibrated[k] === 'number');
  const rows = keys.map((k) => `<tr><th>${esc(k)}</th><td>${fmt(v.calibrated[k], 4)}</td><td>${v.initial ? fmt(v.initial[k], 4) : '—'}</td></tr>`);
  return `<h3>held-out validation</h3><table class="params" id="cal-validation"><tr><th></th><th>calibrated</th><th>initial</th></tr>${rows.join('')}</table>`;
}

function setupCalibration() {
  const form = $('#cal-form');
  for (const r of $$('input[name="cal-source"]', form)) {
    r.addEventListener('change', () => {
      const upload = form['cal-source'].value === 'upload';
      $('.plan-fields', form).hidden = upload;
      $('.upload-fields', form).hidden = !upload;
    });
  }
  form.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    clearErrors(form);
    let ref;
    try {
      if (form['cal-source'].value === 'upload') {
        const file = form.dataset_file.files[0];
        if (!file) { $('[data-error-for="dataset_file"]', form).textContent = 'choose a dataset file first'; return; }
        const q = new URLSearchParams({ holdout_every: form.holdout_every.value.trim(), activate: form.activate.checked, note: form.note.value });
        const ct = file.name.toLowerCase().endsWith('.json') ? 'application/json' : 'text/csv';
        ref = await api('POST', `calibrations/upload?${q}`, await file.arrayBuffer(), { contentType: ct });
      } else {
        ref = await api('POST', 'calibrations', {
          plan: {
            kind: 'paper', radius_mm: num(form.radius_mm.value), spacing_mm: num(form.spacing_mm.value),
            rotation_sets: num(form.rotation_sets.value), rotation_per: 'pose', seed: num(form.seed.value),
            acquisition: { samples: num(form.samples.value), settle_s: 0.0 },
          },
          holdout_every: num(form.holdout_every.value), activate: form.activate.checked, note: form.note.value,
        });
      }
    } catch (err) { showError(form, err); return; }
    $('#cal-result').innerHTML = '';
    const j = await pollJob(ref.id, (job) => showProgress('cal', job));
    if (j.state !== 'succeeded') { $('#cal-result').innerHTML = `<span class="bad-text">${esc(j.error || j.state)}</span>`; return; }
    const r = j.result;
    $('#cal-result').innerHTML = `<p>stored as <b id="cal-new-id">${esc(r.calibration_id)}</b> from ${r.n_poses} poses ` +
      `(${r.n_fit} fitted, ${r.n_holdout} held out)</p>` + paramTable(r.parameters) + validationTable(r.validation);
    refreshStore();
  });
}

// ------------------------------------------------------------------ the store
async function refreshStore() {
  const err = $('#store-error');
  try {
    const list = await api('GET', 'calibrations');
    $('#store-active').textContent = list.active || '—';
    $('#store-table tbody').innerHTML = list.calibrations.map((c) =>
      `<tr data-id="${esc(c.id)}" class="${c.id === list.active ? 'active-row' : ''}"><td><input type="checkbox" class="cmp" value="${esc(c.id)}"></td>` +
      `<td>${esc(c.id)}${c.id === list.active ? ' (active)' : ''}</td><td>${esc(c.created_at)}</td><td>${esc(c.source)}</td>` +
      `<td>${esc(c.note)}</td><td><button type="button" class="activate needs-token" data-id="${esc(c.id)}">Activate</button></td></tr>`).join('');
    const opts = '<option value="">(active)</option>' + list.calibrations.map((c) => `<option value="${esc(c.id)}">${esc(c.id)}</option>`).join('');
    for (const sel of $$('#eval-form select, #ws-form select')) { const v = sel.value; sel.innerHTML = opts; sel.value = v; }
  } catch (e) { err.textContent = e.message; }
}

async function activate(id) {
  const err = $('#store-error');
  err.textContent = '';
  try {
    const r = await api('POST', `calibrations/${encodeURIComponent(id)}/activate`);
    err.innerHTML = `<span class="ok-text">activated ${esc(r.id)} (previous ${esc(r.previous || '—')})</span>`;
  } catch (e) { err.textContent = e.status === 401 ? `log in first: ${e.message}` : e.message; }
  refreshStore();
}

async function compare() {
  const ids = $$('#store-table .cmp:checked').map((c) => c.value);
  const out = $('#compare-result');
  if (ids.length !== 2) { out.innerHTML = '<span class="bad-text">select exactly two calibrations to compare</span>'; return; }
  try {
    const [a, b] = await Promise.all(ids.map((id) => api('GET', `calibrations/${encodeURIComponent(id)}`)));
    const d = (u, v) => Math.hypot(u[0] - v[0], u[1] - v[1], u[2] - v[2]);
    const rows = a.geometry.legs.map((la, i) => {
      const lb = b.geometry.legs[i];
      return `<tr><th>${i + 1}</th><td>${fmt(d(la.B_mm, lb.B_mm))}</td><td>${fmt(d(la.H_mm, lb.H_mm))}</td><td>${fmt(lb.dL_mm - la.dL_mm)}</td></tr>`;
    });
    out.innerHTML = `<h3>${esc(b.id)} minus ${esc(a.id)} (mm)</h3><table class="params" id="compare-table"><tr><th>leg</th><th>|ΔB|</th><th>|ΔH|</th><th>ΔdL</th></tr>${rows.join('')}</table>`;
  } catch (e) { out.innerHTML = `<span class="bad-text">${esc(e.message)}</span>`; }
}

function setupStore() {
  $('#store-refresh').addEventListener('click', refreshStore);
  $('#store-table').addEventListener('click', (ev) => { const b = ev.target.closest('button.activate'); if (b) activate(b.dataset.id); });
  $('#compare').addEventListener('click', compare);
  $('#rollback').addEventListener('click', async () => {
    const err = $('#store-error');
    try {
      const act = await api('GET', 'calibrations/active');
      const hist = act.pointer.history || [];
      // the activation before the current one; before the first, the core ran the designed geometry
      const prev = hist.length >= 2 ? hist[hist.length - 2].id : (act.pointer.id !== 'designed' ? 'designed' : null);
      if (!prev) { err.textContent = 'nothing to roll back to: the store has no earlier activation'; return; }
      await activate(prev);
    } catch (e) { err.textContent = e.message; }
  });
  refreshStore();
}

// ------------------------------------------------------------------ evaluation
function accuracyPlot(id, kind, report) {
  // eps per shell: the designed and the calibrated geometry, then every model side by side (report.models), each
  // against the robot's report (solid) and, on the twin, against the truth (dashed)
  const el = $(`#${id}`);
  el.innerHTML = '';
  const cal = report.calibrated[kind], unc = report.uncalibrated[kind];
  if (!cal || !unc) return;
  const xs = cal.rows.map((r) => r.displacement);
  const unit = kind === 'translation' ? 'mm' : 'deg';
  const colours = ['#1565c0', '#6a1b9a', '#ef6c00', '#00838f', '#5d4037', '#ad1457'];
  const series = [{ label: `displacement (${unit})` },
    { label: 'designed geometry', stroke: '#c62828', width: 2, points: { show: true } },
    { label: 'calibrated', stroke: '#2e7d32', width: 2, points: { show: true } }];
  const data = [xs, unc.rows.map((r) => r.epsilon_mm), cal.rows.map((r) => r.epsilon_mm)];
  if (cal.against_truth) {
    series.push({ label: 'calibrated, against the truth', stroke: '#2e7d32', width: 2, dash: [6, 4], points: { show: true } });
    data.push(cal.against_truth.rows.map((r) => r.epsilon_mm));
  }
  const models = ((report.models || {}).models || []).filter((m) => !m.error && m[kind]);
  models.forEach((m, k) => {
    const stroke = colours[k % colours.length];
    series.push({ label: `${m.label} (robot)`, stroke, width: 1, points: { show: true } });
    data.push(m[kind].rows.map((r) => r.epsilon_mm));
    if (m[kind].against_truth) {
      series.push({ label: `${m.label} (truth)`, stroke, width: 1, dash: [6, 4], points: { show: true } });
      data.push(m[kind].against_truth.rows.map((r) => r.epsilon_mm));
    }
  });
  new uPlot({
    title: `${kind}: ε against displacement`, width: Math.max(300, el.clientWidth), height: 200,
    scales: { x: { time: false } },
    series,
    axes: [{ label: `displacement (${unit})` }, { label: 'ε (mm)', size: 55 }],
    legend: { live: false },
  }, data, el);
}

function setupEvaluation() {
  const form = $('#eval-form');
  form.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    clearErrors(form);
    const shells = form.shells.value.split(',').map((s) => s.trim()).filter((s) => s !== '').map(num);
    const body = { shells, acquisition: { samples: num(form.samples.value), settle_s: 0.0 } };
    if (form.calibration_id.value) body.calibration_id = form.calibration_id.value;
    let ref;
    try { ref = await api('POST', 'evaluations', body); } catch (err) { showError(form, err); return; }
    const j = await pollJob(ref.id, (job) => showProgress('eval', job));
    if (j.state !== 'succeeded') { $('#eval-summary').innerHTML = `<span class="bad-text">${esc(j.error || j.state)}</span>`; return; }
    const eid = j.result.evaluation_id;
    const [report, table] = await Promise.all([
      api('GET', `evaluations/${encodeURIComponent(eid)}`),
      api('GET', `evaluations/${encodeURIComponent(eid)}/table`, undefined, { raw: true }).then((r) => r.text()),
    ]);
    const s = report.summary;
    $('#eval-summary').innerHTML = `<p>evaluation <b id="eval-id">${esc(eid)}</b>: ` + Object.entries(s).map(([k, v]) =>
      `${esc(k)} ε ${fmt(v.epsilon_uncalibrated_mm)} → ${fmt(v.epsilon_calibrated_mm)} mm (reduced ${fmt(100 * v.epsilon_reduction, 0)} %)` +
      (v.epsilon_calibrated_against_truth_mm !== undefined ? `, against the truth ${fmt(v.epsilon_calibrated_against_truth_mm)} mm` : '')).join('; ') + '</p>';
    accuracyPlot('eval-plot-t', 'translation', report);
    accuracyPlot('eval-plot-r', 'rotation', report);
    $('#eval-table').textContent = table;
    const img = $('#eval-png');
    img.src = `${API}evaluations/${encodeURIComponent(eid)}/plot.png`;
    img.hidden = false;
  });
}

// ------------------------------------------------------------------ workspace
function setupWorkspace() {
  const form = $('#ws-form');
  form.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    clearErrors(form);
    const cal = form.calibration.value;
    const q = cal ? `?calibration=${encodeURIComponent(cal)}` : '';
    $('#ws-summary').textContent = 'computing (a few seconds)…';
    try {
      const r = await api('GET', `workspace${q}`);
      const f = r.fractions;
      $('#ws-summary').innerHTML = `<p>${esc(r.calibration_id)}: valid ${fmt(100 * f.valid, 1)} %, ambiguous ${fmt(100 * f.ambiguous, 1)} %, ` +
        `singular ${fmt(100 * f.singular, 1)} % of the workspace (${r.monte_carlo.poses} poses)</p>` +
        (r.warnings.length ? `<p class="bad-text">${r.warnings.map(esc).join('<br>')}</p>` : '');
      const img = $('#ws-png');
      img.src = `${API}workspace/plot.png${q}`;
      img.hidden = false;
    } catch (err) { $('#ws-summary').textContent = ''; showError(form, err); }
  });
}

// ------------------------------------------------------------------ start
async function main() {
  try { state.settings = await api('GET', 'console/settings'); } catch { state.settings = null; }
  setupLogin();
  setupView();
  setupPlots();
  setupStream();
  setupHoming();
  setupCalibration();
  setupStore();
  setupEvaluation();
  setupWorkspace();
  refreshHealth(); refreshMetrics();
  setInterval(refreshHealth, 1000);
  setInterval(refreshMetrics, 2000);
  document.body.dataset.ready = 'yes';
}

main();
