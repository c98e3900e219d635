// Yonder's operator console. Everything it shows comes from the operator process over one
// WebSocket (state ≥ 20 times a second); this script draws it and sends the person's input.
// It computes nothing of the model: poses, cells, life-times, backlog, plan and link figures
// are the operator core's. `window.yonder` exposes the page's state for tests.
'use strict';

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
const token = params.get('token');

const Y = (window.yonder = {
  hello: null, state: null, control: null, you: null, report: null,
  frames: 0, redraws: 0, messages: 0, states: 0, fullStates: 0, refused: [], log: [], connected: false,
  trailV: [], trailR: [], delays: [], cells: [],
  view: { scale: 1, ox: 0, oy: 0, fitted: false },
  send: (m) => send(m),
  sendRaw: (text) => ws && ws.readyState === 1 && ws.send(text),
  worldToScreen: (x, y) => worldToScreen(x, y),
  // Where a map point is in the page (CSS pixels from the window's top left).
  toPage: (x, y) => { const r = canvas.getBoundingClientRect(); const [sx, sy] = worldToScreen(x, y); return [r.left + sx, r.top + sy]; },
});
const TRAIL_MAX = 6000;
let ws = null;
let ended = false;
// The map is redrawn on the next animation frame after anything it shows changed.
let dirty = true;
const redraw = () => { dirty = true; };

// ---------------------------------------------------------------------------------------
// Connection

function connect() {
  const url = (location.protocol === 'https:' ? 'wss://' : 'ws://') + location.host + '/ws' +
    (token ? '?token=' + encodeURIComponent(token) : '');
  ws = new WebSocket(url);
  ws.onopen = () => { Y.connected = true; setConn(); };
  ws.onclose = () => {
    Y.connected = false; setConn();
    if (!ended) setTimeout(connect, 2000);
  };
  ws.onmessage = (ev) => {
    Y.messages++;
    dirty = true;
    let m;
    try { m = JSON.parse(ev.data); } catch (e) { return; }
    if (m.t === 'hello') onHello(m);
    else if (m.t === 'state') onState(m);
    else if (m.t === 'control') onControl(m);
    else if (m.t === 'refused') { Y.refused.push(m.why); hint(m.why); }
    else if (m.t === 'report') onReport(m);
  };
}

function send(m) {
  if (ws && ws.readyState === 1) ws.send(JSON.stringify(m));
}

function setConn() {
  const c = $('conn');
  c.textContent = Y.connected ? 'connected' : (ended ? 'operator ended' : 'offline');
  c.className = 'conn ' + (Y.connected ? 'up' : 'down');
}

function driving() { return Y.control && Y.you != null && Y.control.driver === Y.you; }

function onHello(m) {
  Y.hello = m; Y.you = m.you;
  Y.trailV = []; Y.trailR = []; Y.delays = [];
  $('scenario').textContent = m.scenario;
  $('arch').textContent = 'architecture ' + m.arch;
  $('archv').textContent = m.arch + (m.supervisor ? ' (supervisor on)' : '');
  onControl(m.control, true);
  if (!Y.view.fitted) fit();
}

function onControl(c, quiet) {
  const before = Y.control;
  Y.control = c;
  const me = Y.you;
  const role = $('role');
  if (c.driver === me) { role.textContent = 'DRIVING (tab ' + me + ')'; role.className = 'role driving'; }
  else if (c.driver != null) { role.textContent = 'watching · tab ' + c.driver + ' drives'; role.className = 'role'; }
  else { role.textContent = 'watching · nobody drives'; role.className = 'role'; }
  $('take').disabled = c.driver === me;
  $('release').disabled = c.driver !== me;
  if (quiet || !before) return;
  let text = null;
  if (c.why === 'take' && c.prev === me && c.by !== me) text = 'Control taken by tab ' + c.by + '. This tab now watches.';
  else if (c.why === 'take' && c.by === me) text = 'You drive from this tab.';
  else if (c.why === 'take') text = 'Tab ' + c.by + ' took control.';
  else if (c.why === 'left') text = 'The driving tab ' + c.by + ' went away; the robot was stopped.';
  else if (c.why === 'release') text = 'Tab ' + c.by + ' released control.';
  if (text) { banner(text, c.why === 'take' && c.prev === me); addLog({ t_ms: c.at_ms, cls: 'control', text }); }
}

function onState(m) {
  Y.states++;
  if (m.full) {
    Y.fullStates++;
    Y.trailV = m.trail.v.slice(); Y.trailR = m.trail.r.slice();
    Y.delays = m.delays.slice();
    $('log').innerHTML = ''; Y.log = [];
  } else {
    for (const p of m.trail.v) Y.trailV.push(p);
    for (const p of m.trail.r) Y.trailR.push(p);
    for (const d of m.delays) Y.delays.push(d);
  }
  if (Y.trailV.length > TRAIL_MAX) Y.trailV.splice(0, Y.trailV.length - TRAIL_MAX);
  if (Y.trailR.length > TRAIL_MAX) Y.trailR.splice(0, Y.trailR.length - TRAIL_MAX);
  while (Y.delays.length && m.now_ms - Y.delays[0].t_ms > 70000) Y.delays.shift();
  if (m.cells) Y.cells = m.cells;
  for (const e of m.events) addEvent(e);
  Y.state = m;
  // Text is for reading: five times a second is plenty, and it spares the browser layout work.
  const t = performance.now();
  if (t - panelsAt >= 200 || m.phase !== lastPhase) { panelsAt = t; lastPhase = m.phase; panels(m); }
}
let panelsAt = 0, lastPhase = null;

function onReport(m) {
  Y.report = m;
  $('show-report').disabled = false;
  $('report-label').textContent = '(' + m.label + ')';
  const x = m.metrics;
  const rows = [
    ['path error rms / max', x.path_error_rms_cm.toFixed(2) + ' / ' + x.path_error_max_cm.toFixed(2) + ' cm'],
    ['time difference final / max', x.time_diff_final_s.toFixed(2) + ' / ' + x.time_diff_max_s.toFixed(2) + ' s'],
    ['commands executed', x.commands_executed + ' / ' + x.commands_issued],
    ['resyncs', x.resyncs], ['supervisor cells hit', x.cells_hit],
    ['goal reached', x.goal_reached == null ? '–' : (x.goal_reached ? 'yes' : 'no')],
  ];
  const t = $('metrics'); t.innerHTML = '';
  for (const [k, v] of rows) {
    const tr = document.createElement('tr');
    const a = document.createElement('td'); a.textContent = k;
    const b = document.createElement('td'); b.textContent = v;
    tr.append(a, b); t.append(tr);
  }
  const plots = $('plots'); plots.innerHTML = '';
  for (const k of ['paths', 'time_difference']) {
    if (!m.plots[k]) continue;
    // As images: an SVG in an <img> runs no script.
    const img = document.createElement('img');
    img.alt = k;
    img.src = URL.createObjectURL(new Blob([m.plots[k]], { type: 'image/svg+xml' }));
    plots.append(img);
  }
  $('report').classList.remove('hidden');
  addLog({ t_ms: Y.state ? Y.state.now_ms : 0, cls: 'control', text: 'run report: ' + m.label });
}

// ---------------------------------------------------------------------------------------
// Panels

const f1 = (v, u) => (v == null ? '–' : v.toFixed(1) + (u || ''));
const f2 = (v, u) => (v == null ? '–' : v.toFixed(2) + (u || ''));
const DRIVERS = {
  'script': 'scenario script', 'waypoint': 'scenario waypoint operator', 'keyboard': 'terminal keyboard',
  'console-manual': 'console (manual)', 'console-goal': 'console (goal)', 'console-idle': 'console (holding still)',
};
const PHASES = { 'running': 'running', 'scenario-done': 'scenario done · drive from the page', 'draining': 'draining', 'ended': 'ended' };

// Sets an element's text only when it changes.
function text(id, value) {
  const e = $(id);
  if (e.textContent !== value) e.textContent = value;
  return e;
}

function panels(m) {
  text('phase', PHASES[m.phase] || m.phase);
  if (m.phase === 'ended') { ended = true; }
  text('driver', DRIVERS[m.driver_kind] || m.driver_kind);
  text('cmd', f1(m.cmd[0], ' cm/s') + ', ' + f2(m.cmd[1], ' rad/s'));
  text('step', (m.step == null ? '–' : m.step) + ' / ' + m.epoch + (m.resyncs ? ' · ' + m.resyncs + ' resyncs' : ''));
  text('fb', m.fb ? 'j = ' + m.fb.j + ', ' + m.fb.age_ms.toFixed(0) + ' ms' + (m.fb.synced ? '' : ' (unsynced)') : '–');
  text('err', f2(m.err_cm, ' cm'));
  text('backlog', m.backlog_len + ' command' + (m.backlog_len === 1 ? '' : 's'));
  text('cells', Y.hello && Y.hello.supervisor ? String(m.cells_total) : 'no supervisor');
  const st = $('stopstate');
  if (m.stop.state === 'sent') { st.textContent = 'STOP sent (step ' + m.stop.index + ', ' + (m.stop.age_ms / 1000).toFixed(1) + ' s ago), resent until the robot acknowledges'; st.style.color = '#ff8787'; }
  else if (m.stop.state === 'acknowledged') { st.textContent = 'STOPPED, acknowledged (step ' + m.stop.index + ')'; st.style.color = '#ff8787'; }
  else { st.textContent = 'driving'; st.style.color = ''; }
  const l = m.link;
  const ls = $('linkstate');
  ls.textContent = l.up ? 'up' : 'DOWN';
  ls.style.background = l.up ? '#173a22' : '#5c1a1a';
  text('rtt', f1(l.rtt_ms, ' ms'));
  text('offset', f1(l.offset_ms, ' ms'));
  text('oneway', f1(l.up_ms, ' ms') + ' / ' + f1(l.down_ms, ' ms'));
  const pct = (a, b) => (b ? (100 * a / b).toFixed(1) + ' %' : '–');
  text('loss', pct(l.down_lost, l.down_expected) + ' / ' + l.pings_unanswered + ' of ' + l.pings_sent + ' unanswered');
  text('robot', f1(l.robot_rtt_ms, ' ms') + ', ' + l.robot_overruns);
  text('readout', 'P_e (' + m.vp[0].toFixed(1) + ', ' + m.vp[1].toFixed(1) + ') cm, ' +
    (m.vp[2] * 180 / Math.PI).toFixed(0) + '°' + (m.fb ? '   P_r(' + m.fb.j + ') (' + m.fb.pose[0].toFixed(1) + ', ' + m.fb.pose[1].toFixed(1) + ')' : ''));
}

function addEvent(e) {
  let text, cls = e.kind;
  if (e.kind === 'notice') text = 'robot: ' + e.reason + ' (command ' + e.index + ', epoch ' + e.epoch + ')';
  else if (e.kind === 'resync') text = 'resync: epoch ' + e.epoch + ', virtual robot placed at (' + e.pose[0].toFixed(1) + ', ' + e.pose[1].toFixed(1) + ')';
  else if (e.kind === 'link') { text = 'link ' + (e.up ? 'up' : 'DOWN'); cls = e.up ? 'link-up' : 'link-down'; }
  else if (e.kind === 'stop-sent') { text = 'STOP sent at step ' + e.index; cls = 'stop'; }
  else if (e.kind === 'stop-acknowledged') { text = 'STOP ' + e.stop_id + ' acknowledged by the robot'; cls = 'stop'; }
  else text = JSON.stringify(e);
  addLog({ t_ms: e.t_ms, cls, text, id: e.id });
}

function addLog(entry) {
  Y.log.push(entry);
  const li = document.createElement('li');
  li.className = entry.cls;
  const t = document.createElement('span'); t.className = 't'; t.textContent = (entry.t_ms / 1000).toFixed(1) + ' s';
  li.append(t, document.createTextNode(entry.text));
  const ol = $('log');
  ol.prepend(li);
  while (ol.children.length > 200) ol.lastChild.remove();
}

let bannerTimer = null;
function banner(text, warn) {
  const b = $('banner');
  b.textContent = text; b.className = 'banner' + (warn ? ' warn' : '');
  clearTimeout(bannerTimer);
  bannerTimer = setTimeout(() => b.classList.add('hidden'), 6000);
}
let hintTimer = null;
function hint(text) {
  $('hint').textContent = text;
  clearTimeout(hintTimer);
  hintTimer = setTimeout(() => { $('hint').textContent = ''; }, 4000);
}

// ---------------------------------------------------------------------------------------
// The map: world in cm, y up; pan and zoom.

const canvas = $('map');
const ctx = canvas.getContext('2d');

function worldToScreen(x, y) {
  const v = Y.view;
  return [v.ox + x * v.scale, v.oy - y * v.scale];
}
function screenToWorld(sx, sy) {
  const v = Y.view;
  return [(sx - v.ox) / v.scale, (v.oy - sy) / v.scale];
}

function fit() {
  if (!Y.hello) return;
  const r = canvas.getBoundingClientRect();
  const { w, h } = Y.hello.map;
  const m = 40;
  const s = Math.min((r.width - 2 * m) / w, (r.height - 2 * m - 150) / h);
  Y.view.scale = Math.max(s, 0.05);
  Y.view.ox = (r.width - w * Y.view.scale) / 2;
  Y.view.oy = m + h * Y.view.scale + Math.max(0, (r.height - 150 - 2 * m - h * Y.view.scale) / 2);
  Y.view.fitted = true;
}

function niceStep(px) {
  // The smallest of 1, 2, 5 × 10^k cm that is at least `px` pixels on screen.
  const cm = px / Y.view.scale;
  const e = Math.pow(10, Math.floor(Math.log10(cm)));
  for (const k of [1, 2, 5, 10]) if (k * e >= cm) return k * e;
  return 10 * e;
}

function draw() {
  Y.frames++;
  pollGamepad();
  requestAnimationFrame(draw);
  const dpr = window.devicePixelRatio || 1;
  const r = canvas.getBoundingClientRect();
  if (canvas.width !== Math.round(r.width * dpr) || canvas.height !== Math.round(r.height * dpr)) {
    canvas.width = Math.round(r.width * dpr); canvas.height = Math.round(r.height * dpr);
    if (!Y.view.fitted) fit();
    dirty = true;
  }
  if (!dirty) return;
  dirty = false;
  Y.redraws++;
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.fillStyle = '#0b1117';
  ctx.fillRect(0, 0, r.width, r.height);
  if (Y.hello) {
    drawMap(r);
    if (Y.state) drawState(Y.state);
    drawScale(r);
  }
}

function drawMap(r) {
  const m = Y.hello.map;
  const [x0, y0] = worldToScreen(0, m.h);
  const [x1, y1] = worldToScreen(m.w, 0);
  ctx.fillStyle = '#121c26';
  ctx.fillRect(x0, y0, x1 - x0, y1 - y0);
  // Grid: minor and major lines, labelled in cm.
  const minor = niceStep(14), major = niceStep(70);
  ctx.lineWidth = 1;
  for (const [step, color] of [[minor, '#17222d'], [major, '#22313f']]) {
    ctx.strokeStyle = color;
    ctx.beginPath();
    for (let x = 0; x <= m.w + 1e-6; x += step) { const [sx] = worldToScreen(x, 0); ctx.moveTo(Math.round(sx) + .5, y0); ctx.lineTo(Math.round(sx) + .5, y1); }
    for (let y = 0; y <= m.h + 1e-6; y += step) { const [, sy] = worldToScreen(0, y); ctx.moveTo(x0, Math.round(sy) + .5); ctx.lineTo(x1, Math.round(sy) + .5); }
    ctx.stroke();
  }
  ctx.fillStyle = '#6b7d90'; ctx.font = '11px "DejaVu Sans", sans-serif';
  ctx.textAlign = 'center'; ctx.textBaseline = 'top';
  for (let x = 0; x <= m.w + 1e-6; x += major) { const [sx] = worldToScreen(x, 0); ctx.fillText(String(Math.round(x)), sx, y1 + 4); }
  ctx.textAlign = 'right'; ctx.textBaseline = 'middle';
  for (let y = 0; y <= m.h + 1e-6; y += major) { const [, sy] = worldToScreen(0, y); ctx.fillText(String(Math.round(y)), x0 - 5, sy); }
  ctx.textAlign = 'left'; ctx.textBaseline = 'bottom';
  ctx.fillText('cm', x1 + 6, y1 + 16);
  // Obstacles of the virtual map.
  ctx.fillStyle = '#56687a'; ctx.strokeStyle = '#8799ab';
  for (const [x, y, w, h] of m.rects) {
    const [sx, sy] = worldToScreen(x, y + h);
    ctx.fillRect(sx, sy, w * Y.view.scale, h * Y.view.scale);
  }
  for (const [x, y, rr] of m.circles) {
    const [sx, sy] = worldToScreen(x, y);
    ctx.beginPath(); ctx.arc(sx, sy, rr * Y.view.scale, 0, 2 * Math.PI); ctx.fill();
  }
  ctx.lineWidth = 2;
  ctx.beginPath();
  for (const [ax, ay, bx, by] of m.segments) {
    const a = worldToScreen(ax, ay), b = worldToScreen(bx, by);
    ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]);
  }
  ctx.stroke();
  ctx.strokeStyle = '#9fb0c2'; ctx.lineWidth = 2;
  ctx.strokeRect(x0, y0, x1 - x0, y1 - y0);
}

function polyline(points, color, width, dash) {
  if (points.length < 2) return;
  ctx.strokeStyle = color; ctx.lineWidth = width; ctx.setLineDash(dash || []);
  ctx.beginPath();
  points.forEach((p, i) => { const [sx, sy] = worldToScreen(p[0], p[1]); if (i) ctx.lineTo(sx, sy); else ctx.moveTo(sx, sy); });
  ctx.stroke(); ctx.setLineDash([]);
}

function robot(pose, fill, stroke, dashed) {
  const body = (Y.hello.robot.body_cm || 7.5) * Y.view.scale;
  const [sx, sy] = worldToScreen(pose[0], pose[1]);
  ctx.save();
  ctx.translate(sx, sy); ctx.rotate(-pose[2]);
  const b = Math.max(body, 8);
  if (fill) { ctx.fillStyle = fill; ctx.fillRect(-b / 2, -b / 2, b, b); }
  ctx.strokeStyle = stroke; ctx.lineWidth = 2; ctx.setLineDash(dashed ? [4, 3] : []);
  ctx.strokeRect(-b / 2, -b / 2, b, b); ctx.setLineDash([]);
  // Heading.
  ctx.strokeStyle = fill ? '#ffffff' : stroke; ctx.lineWidth = 2;
  ctx.beginPath(); ctx.moveTo(0, 0); ctx.lineTo(b * 0.9, 0); ctx.stroke();
  ctx.beginPath(); ctx.moveTo(b * 0.9, 0); ctx.lineTo(b * 0.6, -b * 0.22); ctx.lineTo(b * 0.6, b * 0.22); ctx.closePath();
  ctx.fillStyle = ctx.strokeStyle; ctx.fill();
  ctx.restore();
}

function drawState(m) {
  const h = Y.hello;
  // Supervisor cells, shaded by their remaining life.
  const c = Y.cells, cell = h.cell_cm * Y.view.scale, lth = h.l_th;
  for (let k = 0; k + 3 < c.length; k += 4) {
    const life = c[k + 2] / 1000;
    const a = 0.18 + 0.77 * Math.max(0, Math.min(1, (life - lth) / (1 - lth)));
    ctx.fillStyle = 'rgba(255,77,79,' + a.toFixed(3) + ')';
    const [sx, sy] = worldToScreen(c[k] * h.cell_cm, (c[k + 1] + 1) * h.cell_cm);
    ctx.fillRect(sx, sy, Math.max(cell, 1), Math.max(cell, 1));
  }
  polyline(Y.trailR, 'rgba(255,169,77,0.75)', 2);
  polyline(Y.trailV, 'rgba(77,163,255,0.55)', 1.5);
  // The plan and its goals.
  polyline(m.plan.path, '#51cf66', 2, [7, 4]);
  m.plan.goals.forEach((g, i) => {
    const [sx, sy] = worldToScreen(g[0], g[1]);
    ctx.strokeStyle = '#51cf66'; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.arc(sx, sy, 8, 0, 2 * Math.PI); ctx.stroke();
    ctx.beginPath(); ctx.moveTo(sx - 4, sy); ctx.lineTo(sx + 4, sy); ctx.moveTo(sx, sy - 4); ctx.lineTo(sx, sy + 4); ctx.stroke();
    ctx.fillStyle = '#51cf66'; ctx.font = 'bold 11px "DejaVu Sans", sans-serif'; ctx.textAlign = 'left'; ctx.textBaseline = 'bottom';
    ctx.fillText(i === 0 ? 'goal' : String(i + 1), sx + 9, sy - 6);
  });
  // The backlog: from the real robot through the commands it has not started yet.
  const path = [];
  if (m.fb) path.push(m.fb.pose);
  for (const b of m.backlog) path.push([b[1], b[2]]);
  path.push(m.vp);
  polyline(path, '#d67bff', 2, [5, 4]);
  ctx.fillStyle = '#d67bff';
  for (const b of m.backlog) { const [sx, sy] = worldToScreen(b[1], b[2]); ctx.fillRect(sx - 2, sy - 2, 4, 4); }
  if (m.fb) {
    robot(m.fb.pose, null, '#ffa94d', true);
    const [sx, sy] = worldToScreen(m.fb.pose[0], m.fb.pose[1]);
    label(sx + 12, sy + 16, 'P_r(' + m.fb.j + ') · ' + m.fb.age_ms.toFixed(0) + ' ms old', '#ffa94d');
  }
  robot(m.vp, '#4da3ff', '#cfe5ff', false);
  const [vx, vy] = worldToScreen(m.vp[0], m.vp[1]);
  label(vx + 12, vy - 12, 'P_e · ' + m.cmd[0].toFixed(0) + ' cm/s', '#9ccbff');
  const t = performance.now();
  if (t - delaysAt >= 500) { delaysAt = t; drawDelays(m); }
}
let delaysAt = 0;

function label(x, y, text, color) {
  ctx.font = '11px "DejaVu Sans", sans-serif'; ctx.textAlign = 'left'; ctx.textBaseline = 'middle';
  const w = ctx.measureText(text).width;
  ctx.fillStyle = 'rgba(10,16,22,0.8)'; ctx.fillRect(x - 3, y - 8, w + 6, 16);
  ctx.fillStyle = color; ctx.fillText(text, x, y);
}

function drawScale(r) {
  const cm = niceStep(90);
  const px = cm * Y.view.scale;
  const x = r.width - 150 - px, y = r.height - 28;
  ctx.fillStyle = 'rgba(10,16,22,0.86)'; ctx.fillRect(x - 8, y - 18, px + 16, 28);
  ctx.strokeStyle = '#d8e1ea'; ctx.lineWidth = 2;
  ctx.beginPath(); ctx.moveTo(x, y - 4); ctx.lineTo(x, y); ctx.lineTo(x + px, y); ctx.lineTo(x + px, y - 4); ctx.stroke();
  ctx.fillStyle = '#d8e1ea'; ctx.font = '11px "DejaVu Sans", sans-serif'; ctx.textAlign = 'center'; ctx.textBaseline = 'bottom';
  ctx.fillText(cm >= 100 ? (cm / 100) + ' m' : cm + ' cm', x + px / 2, y - 5);
}

// The last minute of one-way delays, from the operator's clock-sync exchanges.
const dcv = $('delays'), dctx = dcv.getContext('2d');
function drawDelays(m) {
  const W = dcv.width, H = dcv.height, L = 46, B = 16;
  dctx.clearRect(0, 0, W, H);
  const t1 = m.now_ms, t0 = t1 - 60000;
  const pts = Y.delays.filter((d) => d.t_ms >= t0);
  let max = 10;
  for (const d of pts) max = Math.max(max, d.up_ms || 0, d.down_ms || 0);
  max = Math.ceil(max / 10) * 10;
  dctx.font = '10px "DejaVu Sans", sans-serif'; dctx.fillStyle = '#6b7d90'; dctx.strokeStyle = '#22313f';
  dctx.textAlign = 'right';
  for (const f of [0, 0.5, 1]) {
    const y = H - B - f * (H - B - 6);
    dctx.beginPath(); dctx.moveTo(L, y + .5); dctx.lineTo(W - 4, y + .5); dctx.stroke();
    dctx.textBaseline = f === 0 ? 'bottom' : 'middle';
    dctx.fillText((max * f).toFixed(0) + ' ms', L - 3, y);
  }
  dctx.textAlign = 'center'; dctx.textBaseline = 'top';
  for (const s of [60, 30, 0]) {
    dctx.textAlign = s === 60 ? 'left' : (s === 0 ? 'right' : 'center');
    dctx.fillText(s === 0 ? 'now' : '−' + s + ' s', L + (W - 4 - L) * (1 - s / 60), H - B + 2);
  }
  for (const [key, color] of [['up_ms', '#4da3ff'], ['down_ms', '#ffa94d']]) {
    dctx.strokeStyle = color; dctx.lineWidth = 1.5; dctx.beginPath();
    let started = false;
    for (const d of pts) {
      if (d[key] == null) continue;
      const x = L + (W - 4 - L) * (d.t_ms - t0) / 60000;
      const y = H - B - Math.max(0, d[key]) / max * (H - B - 6);
      if (started) dctx.lineTo(x, y); else { dctx.moveTo(x, y); started = true; }
    }
    dctx.stroke();
  }
}

// Pan, zoom, click for a goal.
let drag = null;
canvas.addEventListener('pointerdown', (e) => { drag = { x: e.clientX, y: e.clientY, ox: Y.view.ox, oy: Y.view.oy, moved: false }; canvas.setPointerCapture(e.pointerId); });
canvas.addEventListener('pointermove', (e) => {
  if (!drag) return;
  const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
  if (Math.abs(dx) + Math.abs(dy) > 4) drag.moved = true;
  if (drag.moved) { Y.view.ox = drag.ox + dx; Y.view.oy = drag.oy + dy; redraw(); }
});
canvas.addEventListener('pointerup', (e) => {
  const d = drag; drag = null;
  if (!d || d.moved || !Y.hello) return;
  const r = canvas.getBoundingClientRect();
  const [x, y] = screenToWorld(e.clientX - r.left, e.clientY - r.top);
  if (x < 0 || y < 0 || x > Y.hello.map.w || y > Y.hello.map.h) return;
  if (!driving()) { hint('Watching: take control to set a goal.'); return; }
  send({ t: 'goal', x: Math.round(x * 10) / 10, y: Math.round(y * 10) / 10 });
});
canvas.addEventListener('wheel', (e) => {
  e.preventDefault();
  const r = canvas.getBoundingClientRect();
  const sx = e.clientX - r.left, sy = e.clientY - r.top;
  const [wx, wy] = screenToWorld(sx, sy);
  Y.view.scale = Math.min(80, Math.max(0.05, Y.view.scale * Math.exp(-e.deltaY * 0.0015)));
  Y.view.ox = sx - wx * Y.view.scale; Y.view.oy = sy + wy * Y.view.scale;
  redraw();
}, { passive: false });
canvas.addEventListener('dblclick', () => { fit(); redraw(); });
window.addEventListener('resize', () => { Y.view.fitted = false; redraw(); });

// ---------------------------------------------------------------------------------------
// Input: keys, WASD, joystick, gamepad, STOP.

function stop() { send({ t: 'stop' }); }
$('stop').addEventListener('click', stop);
$('take').addEventListener('click', () => send({ t: 'take' }));
$('release').addEventListener('click', () => send({ t: 'release' }));
$('show-report').addEventListener('click', () => $('report').classList.remove('hidden'));
$('close-report').addEventListener('click', () => $('report').classList.add('hidden'));

function drive(msg) {
  if (!driving()) { hint('Watching: press "Take control" to drive from this tab.'); return false; }
  send(msg); return true;
}

const ARROWS = { ArrowUp: 'up', ArrowDown: 'down', ArrowLeft: 'left', ArrowRight: 'right' };
const held = new Set();
let hold = { v: 0, w: 0, active: false, source: null };

window.addEventListener('keydown', (e) => {
  if (e.target && (e.target.tagName === 'INPUT' || e.target.tagName === 'TEXTAREA')) return;
  if (e.code === 'Space') { e.preventDefault(); stop(); return; }
  if (ARROWS[e.key]) { e.preventDefault(); drive({ t: 'key', k: ARROWS[e.key] }); return; }
  const k = e.key.toLowerCase();
  if ('wasd'.includes(k) && k.length === 1) { e.preventDefault(); held.add(k); wasd(); }
});
window.addEventListener('keyup', (e) => {
  const k = e.key.toLowerCase();
  if (held.delete(k)) wasd();
});
window.addEventListener('blur', () => { if (held.size) { held.clear(); wasd(); } });

function wasd() {
  const v = (held.has('w') ? 1 : 0) - (held.has('s') ? 1 : 0);
  const w = (held.has('a') ? 1 : 0) - (held.has('d') ? 1 : 0);
  setHold(v, w, 'keys');
}

function setHold(v, w, source) {
  const active = v !== 0 || w !== 0;
  if (!active && !hold.active) return;
  // Unchanged: the 100 ms refresh below keeps it alive.
  if (active && hold.active && hold.v === v && hold.w === w && hold.source === source) return;
  if (!active && hold.source && hold.source !== source) return;
  hold = { v, w, active, source: active ? source : null };
  drive({ t: 'hold', v: +v.toFixed(3), w: +w.toFixed(3) });
}
// A held command must be refreshed, or the operator falls back to zero.
setInterval(() => { if (hold.active && driving()) send({ t: 'hold', v: +hold.v.toFixed(3), w: +hold.w.toFixed(3) }); }, 100);

// On-screen joystick: up = forward, left = turn left.
const jcv = $('joystick'), jctx = jcv.getContext('2d');
let stick = null;
function drawStick() {
  const W = jcv.width, R = W / 2 - 6;
  jctx.clearRect(0, 0, W, W);
  jctx.fillStyle = '#0f161e'; jctx.strokeStyle = '#34465c'; jctx.lineWidth = 2;
  jctx.beginPath(); jctx.arc(W / 2, W / 2, R, 0, 2 * Math.PI); jctx.fill(); jctx.stroke();
  jctx.strokeStyle = '#22313f'; jctx.beginPath();
  jctx.moveTo(W / 2, 8); jctx.lineTo(W / 2, W - 8); jctx.moveTo(8, W / 2); jctx.lineTo(W - 8, W / 2); jctx.stroke();
  const [x, y] = stick ? [stick.x, stick.y] : [0, 0];
  jctx.fillStyle = stick ? '#4da3ff' : '#34465c';
  jctx.beginPath(); jctx.arc(W / 2 + x * R, W / 2 + y * R, 14, 0, 2 * Math.PI); jctx.fill();
}
function stickAt(e) {
  const r = jcv.getBoundingClientRect();
  let x = (e.clientX - r.left) / r.width * 2 - 1, y = (e.clientY - r.top) / r.height * 2 - 1;
  const n = Math.hypot(x, y); if (n > 1) { x /= n; y /= n; }
  stick = { x, y }; drawStick();
  setHold(-y, -x, 'stick');
}
jcv.addEventListener('pointerdown', (e) => { jcv.setPointerCapture(e.pointerId); stickAt(e); });
jcv.addEventListener('pointermove', (e) => { if (stick) stickAt(e); });
const stickUp = () => { if (!stick) return; stick = null; drawStick(); setHold(0, 0, 'stick'); };
jcv.addEventListener('pointerup', stickUp);
jcv.addEventListener('pointercancel', stickUp);
drawStick();

// Gamepad API: left stick → v, ω; A or B → stop.
let padButton = false;
function pollGamepad() {
  const pads = navigator.getGamepads ? navigator.getGamepads() : [];
  const p = Array.from(pads || []).find((g) => g && g.connected);
  const el = $('gamepad');
  if (!p) { if (el.textContent !== 'gamepad: none') el.textContent = 'gamepad: none'; return; }
  el.textContent = 'gamepad: ' + p.id.slice(0, 28);
  const dz = (a) => (Math.abs(a) < 0.12 ? 0 : a);
  const v = -dz(p.axes[1] || 0), w = -dz(p.axes[0] || 0);
  const button = !!((p.buttons[0] && p.buttons[0].pressed) || (p.buttons[1] && p.buttons[1].pressed));
  if (button && !padButton) stop();
  padButton = button;
  if (v !== 0 || w !== 0) setHold(v, w, 'pad');
  else if (hold.source === 'pad') setHold(0, 0, 'pad');
}

connect();
requestAnimationFrame(draw);
