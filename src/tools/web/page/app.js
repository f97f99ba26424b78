// emloc live map: reads the server's events (GET /events, Server-Sent
// Events, docs/WEB.md) and draws the map (canvas: tiles, grid, cloud,
// tracks; SVG overlay: estimate, ellipses, truth, receivers) and the error
// plot. Plain JavaScript, no library: it works offline.
'use strict';

const TRACK_POINTS = 1000;
const ERROR_POINTS = 4000;
const STALE_S = 3;
const COLORS = ['#1565c0', '#6a1b9a', '#00838f', '#ad1457', '#5d4037', '#558b2f', '#283593', '#e65100'];

const S = { scenarios: {}, current: null, page: {}, conn: 'connecting' };
// the map view: world point (cx, cy) at the canvas centre, metres per pixel
const view = { cx: 0, cy: 0, mpp: 200, mode: 'fit' };
const $ = (id) => document.getElementById(id);

// ---- geodetic: the exact ENU <-> WGS 84 conversion of src/model/geodetic.rs
const WGS84_A = 6378137.0, WGS84_F = 1 / 298.257223563, E2 = WGS84_F * (2 - WGS84_F);
const rad = (d) => d * Math.PI / 180, deg = (r) => r * 180 / Math.PI;
function toEcef(lat, lon, h) {
  const sl = Math.sin(rad(lat)), cl = Math.cos(rad(lat)), so = Math.sin(rad(lon)), co = Math.cos(rad(lon));
  const n = WGS84_A / Math.sqrt(1 - E2 * sl * sl);
  return [(n + h) * cl * co, (n + h) * cl * so, (n * (1 - E2) + h) * sl];
}
function frameOf(o) {
  const sl = Math.sin(rad(o.lat_deg)), cl = Math.cos(rad(o.lat_deg)), so = Math.sin(rad(o.lon_deg)), co = Math.cos(rad(o.lon_deg));
  return { o: toEcef(o.lat_deg, o.lon_deg, o.alt_m || 0), rot: [[-so, co, 0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]] };
}
function toGeodetic(f, e, n, u) {
  const p = [0, 1, 2].map((i) => f.o[i] + f.rot[0][i] * e + f.rot[1][i] * n + f.rot[2][i] * (u || 0));
  const r = Math.hypot(p[0], p[1]), lon = Math.atan2(p[1], p[0]);
  let lat = Math.atan2(p[2], r * (1 - E2)), h = 0;
  for (let k = 0; k < 5; k++) {
    const sl = Math.sin(lat), nn = WGS84_A / Math.sqrt(1 - E2 * sl * sl);
    h = Math.abs(Math.cos(lat)) > 1e-9 ? r / Math.cos(lat) - nn : Math.abs(p[2]) - nn * (1 - E2);
    lat = Math.atan2(p[2], r * (1 - E2 * nn / (nn + h)));
  }
  return { lat: deg(lat), lon: deg(lon), h };
}
function toEnu(f, lat, lon, h) {
  const p = toEcef(lat, lon, h || 0), d = [p[0] - f.o[0], p[1] - f.o[1], p[2] - f.o[2]];
  return f.rot.map((row) => row[0] * d[0] + row[1] * d[1] + row[2] * d[2]);
}

// ---- formatting
function metres(v) {
  if (v == null || !isFinite(v)) return '–';
  const a = Math.abs(v);
  if (a >= 10000) return (v / 1000).toFixed(1) + ' km';
  if (a >= 1000) return (v / 1000).toFixed(2) + ' km';
  if (a >= 10) return v.toFixed(0) + ' m';
  if (a >= 1) return v.toFixed(1) + ' m';
  return v.toFixed(2) + ' m';
}
function latlon(g, digits) {
  if (!g) return '–';
  const d = digits || 5;
  const la = g.lat != null ? g.lat : g.lat_deg, lo = g.lon != null ? g.lon : g.lon_deg;
  return Math.abs(la).toFixed(d) + '°' + (la >= 0 ? 'N' : 'S') + ' ' + Math.abs(lo).toFixed(d) + '°' + (lo >= 0 ? 'E' : 'W');
}
function niceStep(raw) {
  const p = Math.pow(10, Math.floor(Math.log10(raw))), m = raw / p;
  return (m < 1.5 ? 1 : m < 3.5 ? 2 : m < 7.5 ? 5 : 10) * p;
}
function setText(id, t) { const e = $(id); if (e.textContent !== t) e.textContent = t; }
function setStatus(id, s) { const e = $(id); setText(id, s || '–'); e.className = 'status ' + (s || ''); }

// ---- state from events
function emptyScenario() {
  return { estimate: null, cloud: null, truth: null, health: null, tracks: {}, errors: [], info: null, restarts: 0, estimateAt: 0 };
}
function fromState(st) {
  const sc = emptyScenario();
  sc.estimate = st.estimate; sc.cloud = st.cloud; sc.truth = st.truth; sc.health = st.health;
  sc.tracks = st.tracks || {}; sc.errors = st.errors || []; sc.info = st.info; sc.restarts = st.restarts || 0;
  sc.frame = sc.info && sc.info.origin ? frameOf(sc.info.origin) : null;
  sc.estimateAt = sc.estimate ? performance.now() : 0;
  return sc;
}
function scenario(name) {
  if (!S.scenarios[name]) { S.scenarios[name] = emptyScenario(); refreshSelect(); }
  return S.scenarios[name];
}
function handle(ev) {
  switch (ev.type) {
    case 'snapshot': {
      S.page = ev.page || {};
      const prevEst = S.current && S.scenarios[S.current] && S.scenarios[S.current].estimate;
      S.scenarios = {};
      for (const [k, st] of Object.entries(ev.scenarios || {})) S.scenarios[k] = fromState(st);
      const cur = S.current && S.scenarios[S.current];
      if (cur && prevEst && !cur.estimate) cur.estimate = prevEst;
      if (!S.scenarios[S.current]) S.current = Object.keys(S.scenarios).find((k) => S.scenarios[k].estimate) || Object.keys(S.scenarios)[0] || null;
      refreshSelect();
      break;
    }
    case 'scenario': S.scenarios[ev.scenario] = fromState(ev.state); refreshSelect(); break;
    case 'estimate': {
      const sc = scenario(ev.scenario);
      const last = sc.errors.length ? sc.errors[sc.errors.length - 1].seq : null;
      if (last != null && ev.estimate.seq < last) sc.errors = [];
      sc.estimate = ev; sc.restarts = ev.restarts; sc.estimateAt = performance.now();
      sc.errors.push(ev.error);
      if (sc.errors.length > ERROR_POINTS) sc.errors.splice(0, sc.errors.length - ERROR_POINTS);
      if (!S.current) { S.current = ev.scenario; refreshSelect(); }
      break;
    }
    case 'cloud': scenario(ev.scenario).cloud = ev; break;
    case 'truth': scenario(ev.scenario).truth = ev; break;
    case 'health': { const sc = scenario(ev.scenario); sc.health = ev; sc.restarts = ev.restarts; break; }
    case 'sample': {
      const sc = scenario(ev.scenario);
      const t = sc.tracks[ev.receiver] || (sc.tracks[ev.receiver] = []);
      t.push(ev.position_m);
      if (t.length > TRACK_POINTS) t.splice(0, t.length - TRACK_POINTS);
      break;
    }
    default: return;
  }
  dirty = true;
}
function refreshSelect() {
  const sel = $('scenario'), names = Object.keys(S.scenarios).sort();
  if (sel.options.length !== names.length || names.some((n, i) => sel.options[i].value !== n)) {
    sel.innerHTML = '';
    for (const n of names) { const o = document.createElement('option'); o.value = n; o.textContent = n; sel.appendChild(o); }
  }
  if (S.current) sel.value = S.current;
}

// ---- the connection: EventSource reconnects by itself
function connect() {
  const es = new EventSource('/events');
  es.onopen = () => { S.conn = 'live'; dirty = true; };
  es.onerror = () => { S.conn = es.readyState === EventSource.CLOSED ? 'closed' : 'reconnecting'; dirty = true;
    if (es.readyState === EventSource.CLOSED) setTimeout(connect, 2000); };
  es.onmessage = (m) => { try { handle(JSON.parse(m.data)); } catch (e) { console.warn('bad event', e); } };
}

// ---- map geometry
const canvas = $('map'), ctx = canvas.getContext('2d'), svg = $('overlay'), wrap = $('mapwrap');
function size() { return { w: wrap.clientWidth, h: wrap.clientHeight }; }
function toScreen(x, y) { const { w, h } = size(); return [w / 2 + (x - view.cx) / view.mpp, h / 2 - (y - view.cy) / view.mpp]; }
function toWorld(px, py) { const { w, h } = size(); return [view.cx + (px - w / 2) * view.mpp, view.cy - (py - h / 2) * view.mpp]; }

function fitBox(sc, estimateOnly) {
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  const add = (x, y) => { if (isFinite(x) && isFinite(y)) { x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y); } };
  const e = sc.estimate;
  if (e) {
    const [mx, my] = e.estimate.mean_m, r = 2 * Math.max(e.ellipse.a_m, 1);
    add(mx - r, my - r); add(mx + r, my + r);
  }
  if (!estimateOnly || !e) {
    for (const t of Object.values(sc.tracks)) for (const p of t) add(p[0], p[1]);
    if (sc.truth) add(sc.truth.position_m[0], sc.truth.position_m[1]);
    if (!e && sc.cloud) for (const p of sc.cloud.xy) add(p[0], p[1]);
  }
  return isFinite(x0) ? [x0, x1, y0, y1] : null;
}
function fit(sc) {
  const b = fitBox(sc, view.mode === 'follow');
  if (!b) return;
  const { w, h } = size();
  view.cx = (b[0] + b[1]) / 2; view.cy = (b[2] + b[3]) / 2;
  view.mpp = Math.max((b[1] - b[0]) / Math.max(w - 200, 50), (b[3] - b[2]) / Math.max(h - 110, 50), 0.001);
}

// ---- tiles (only with --tiles and a geodetic origin; local ones come from
// this server at tiles/{z}/{x}/{y}, with the zoom levels the source holds)
const tileCache = new Map();
function tile(z, x, y) {
  const key = z + '/' + x + '/' + y;
  let img = tileCache.get(key);
  if (!img) {
    img = new Image();
    img.onload = () => { dirty = true; };
    img.src = S.page.tiles.replace('{z}', z).replace('{x}', x).replace('{y}', y);
    tileCache.set(key, img);
    if (tileCache.size > 256) tileCache.delete(tileCache.keys().next().value);
  }
  return img;
}
function drawTiles(sc, w, h) {
  if (!S.page.tiles || !sc.frame) return;
  const c = toGeodetic(sc.frame, view.cx, view.cy, 0);
  // the level nearest the view's resolution, within the levels the source holds
  const zmin = S.page.tiles_min_zoom ?? 0, zmax = S.page.tiles_max_zoom ?? 19;
  const z = Math.max(zmin, Math.min(zmax, Math.round(Math.log2(156543.034 * Math.cos(rad(c.lat)) / view.mpp))));
  const n = Math.pow(2, z);
  const tx = (lon) => (lon + 180) / 360 * n;
  const ty = (lat) => (1 - Math.log(Math.tan(rad(lat)) + 1 / Math.cos(rad(lat))) / Math.PI) / 2 * n;
  const lon2 = (x) => x / n * 360 - 180;
  const lat2 = (y) => deg(Math.atan(Math.sinh(Math.PI * (1 - 2 * y / n))));
  const corners = [[0, 0], [w, 0], [0, h], [w, h]].map(([px, py]) => { const [x, y] = toWorld(px, py); return toGeodetic(sc.frame, x, y, 0); });
  const xs = corners.map((g) => tx(g.lon)), ys = corners.map((g) => ty(g.lat));
  const [xa, xb] = [Math.floor(Math.min(...xs)), Math.floor(Math.max(...xs))];
  const [ya, yb] = [Math.floor(Math.min(...ys)), Math.floor(Math.max(...ys))];
  if ((xb - xa + 1) * (yb - ya + 1) > 100) return;
  for (let x = xa; x <= xb; x++) for (let y = ya; y <= yb; y++) {
    if (y < 0 || y >= n) continue;
    const img = tile(z, ((x % n) + n) % n, y);
    if (!img.complete || !img.naturalWidth) continue;
    const nw = toEnu(sc.frame, lat2(y), lon2(x), 0), se = toEnu(sc.frame, lat2(y + 1), lon2(x + 1), 0);
    const [ax, ay] = toScreen(nw[0], nw[1]), [bx, by] = toScreen(se[0], se[1]);
    ctx.drawImage(img, ax, ay, bx - ax + 0.5, by - ay + 0.5);
  }
}

// ---- drawing
let dirty = true;
function drawGrid(sc, w, h) {
  const step = niceStep(view.mpp * 110);
  const [wx0, wy1] = toWorld(0, 0), [wx1, wy0] = toWorld(w, h);
  ctx.strokeStyle = S.page.tiles && sc.frame ? 'rgba(40,50,60,.25)' : '#e1e6eb';
  ctx.lineWidth = 1;
  ctx.fillStyle = '#4a5560';
  ctx.font = '11px system-ui, sans-serif';
  const km = step >= 1000;
  const label = (v) => km ? (v / 1000).toFixed(step >= 10000 ? 0 : step >= 1000 && step % 1000 ? 1 : 0) + ' km' : v.toFixed(step >= 1 ? 0 : 2) + ' m';
  const geo = sc.frame, digits = Math.max(0, Math.min(7, Math.ceil(-Math.log10(step / 111000)) + 1));
  ctx.beginPath();
  for (let x = Math.ceil(wx0 / step) * step; x <= wx1; x += step) { const [px] = toScreen(x, 0); ctx.moveTo(Math.round(px) + 0.5, 0); ctx.lineTo(Math.round(px) + 0.5, h); }
  for (let y = Math.ceil(wy0 / step) * step; y <= wy1; y += step) { const [, py] = toScreen(0, y); ctx.moveTo(0, Math.round(py) + 0.5); ctx.lineTo(w, Math.round(py) + 0.5); }
  ctx.stroke();
  // axis labels: east along the bottom, north along the left (longitude
  // and latitude with a geodetic origin)
  ctx.textAlign = 'center'; ctx.textBaseline = 'bottom';
  for (let x = Math.ceil(wx0 / step) * step; x <= wx1; x += step) {
    const [px] = toScreen(x, 0);
    const t = geo ? latlon(toGeodetic(geo, x, view.cy, 0), digits).split(' ')[1] : 'E ' + label(x);
    if (px > 40 && px < w - 40) ctx.fillText(t, px, h - 3);
  }
  ctx.textAlign = 'left'; ctx.textBaseline = 'middle';
  for (let y = Math.ceil(wy0 / step) * step; y <= wy1; y += step) {
    const [, py] = toScreen(0, y);
    const t = geo ? latlon(toGeodetic(geo, view.cx, y, 0), digits).split(' ')[0] : 'N ' + label(y);
    if (py > 40 && py < h - 60) ctx.fillText(t, 4, py - 7);
  }
}
function drawScaleBar(w, h) {
  const len = niceStep(view.mpp * 120), px = len / view.mpp, x = 14, y = h - 26;
  ctx.fillStyle = 'rgba(255,255,255,.85)'; ctx.fillRect(x - 6, y - 18, px + 12, 28);
  ctx.strokeStyle = '#1d2329'; ctx.lineWidth = 2;
  ctx.beginPath(); ctx.moveTo(x, y - 5); ctx.lineTo(x, y); ctx.lineTo(x + px, y); ctx.lineTo(x + px, y - 5); ctx.stroke();
  ctx.fillStyle = '#1d2329'; ctx.font = '12px system-ui, sans-serif'; ctx.textAlign = 'center'; ctx.textBaseline = 'bottom';
  ctx.fillText(metres(len), x + px / 2, y - 4);
}
function drawCloud(sc) {
  if (!sc.cloud || !sc.cloud.xy.length) return;
  const wmax = Math.max(...sc.cloud.w) || 1;
  for (let i = 0; i < sc.cloud.xy.length; i++) {
    const [px, py] = toScreen(sc.cloud.xy[i][0], sc.cloud.xy[i][1]);
    ctx.fillStyle = 'rgba(63,81,181,' + (0.18 + 0.7 * sc.cloud.w[i] / wmax).toFixed(3) + ')';
    ctx.fillRect(px - 1.5, py - 1.5, 3, 3);
  }
}
function receiverNames(sc) {
  const names = new Set(Object.keys(sc.tracks));
  if (sc.info) sc.info.receivers.forEach((r) => names.add(r));
  return [...names].sort();
}
function drawTracks(sc) {
  receiverNames(sc).forEach((name, i) => {
    const t = sc.tracks[name];
    if (!t || t.length < 2) return;
    ctx.strokeStyle = COLORS[i % COLORS.length]; ctx.lineWidth = 2; ctx.globalAlpha = 0.8;
    ctx.beginPath();
    t.forEach((p, k) => { const [px, py] = toScreen(p[0], p[1]); if (k) ctx.lineTo(px, py); else ctx.moveTo(px, py); });
    ctx.stroke(); ctx.globalAlpha = 1;
  });
}
function svgEl(tag, attrs) {
  const e = document.createElementNS('http://www.w3.org/2000/svg', tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  return e;
}
function drawOverlay(sc) {
  const { w, h } = size();
  svg.setAttribute('viewBox', '0 0 ' + w + ' ' + h);
  // receivers: a triangle at the latest position, coloured by health state
  const rxl = $('rx-layer');
  rxl.innerHTML = '';
  const states = {};
  if (sc.health) for (const r of sc.health.health.receivers || []) states[r.id] = r.state;
  receiverNames(sc).forEach((name, i) => {
    const t = sc.tracks[name];
    if (!t || !t.length) return;
    const [px, py] = toScreen(t[t.length - 1][0], t[t.length - 1][1]);
    const st = states[name];
    const fill = st === 'stale' || st === 'pending' ? '#ef8f00' : st === 'excluded' ? '#c62828' : COLORS[i % COLORS.length];
    rxl.appendChild(svgEl('path', { d: 'M' + px + ',' + (py - 9) + ' l8,14 l-16,0 z', fill, class: 'rx-mark' }));
    const lbl = svgEl('text', { x: px + 10, y: py - 6, class: 'rx-label', fill });
    lbl.textContent = name + (st && st !== 'active' ? ' (' + st + ')' : '');
    rxl.appendChild(lbl);
  });
  const tl = $('truth-layer');
  tl.innerHTML = '';
  if (sc.truth) {
    const [px, py] = toScreen(sc.truth.position_m[0], sc.truth.position_m[1]);
    tl.appendChild(svgEl('path', { d: 'M' + (px - 8) + ',' + (py - 8) + ' l16,16 m0,-16 l-16,16', class: 'truth', id: 'truth-marker' }));
  }
  const m = $('est-marker'), e1 = $('est-1s'), e2 = $('est-2s');
  if (sc.estimate) {
    const e = sc.estimate, [px, py] = toScreen(e.estimate.mean_m[0], e.estimate.mean_m[1]);
    m.setAttribute('cx', px); m.setAttribute('cy', py);
    m.dataset.seq = e.estimate.seq;
    const a = e.ellipse.a_m / view.mpp, b = e.ellipse.b_m / view.mpp, ang = -deg(e.ellipse.angle_rad);
    for (const [el, k] of [[e1, 1], [e2, 2]]) {
      el.setAttribute('cx', px); el.setAttribute('cy', py);
      el.setAttribute('rx', Math.min(k * a, 1e6)); el.setAttribute('ry', Math.min(k * b, 1e6));
      el.setAttribute('transform', 'rotate(' + ang + ' ' + px + ' ' + py + ')');
    }
  } else {
    m.setAttribute('cx', -100); m.setAttribute('cy', -100);
    e1.setAttribute('rx', 0); e2.setAttribute('rx', 0);
  }
}
function drawMap() {
  const dpr = window.devicePixelRatio || 1, { w, h } = size();
  if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) { canvas.width = Math.round(w * dpr); canvas.height = Math.round(h * dpr); }
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  const sc = S.current && S.scenarios[S.current];
  $('empty').classList.toggle('hidden', !!(sc && (sc.estimate || Object.keys(sc.tracks).length)));
  if (!sc) return;
  if (view.mode !== 'free') fit(sc);
  drawTiles(sc, w, h);
  drawGrid(sc, w, h);
  drawCloud(sc);
  drawTracks(sc);
  drawScaleBar(w, h);
  drawOverlay(sc);
  const att = $('attribution');
  att.classList.toggle('hidden', !(S.page.tiles && S.page.tiles_attribution));
  setText('attribution', S.page.tiles_attribution || '');
}

// ---- the error plot: log scale, error, bound and the filter's own sd
const plot = $('plot'), pctx = plot.getContext('2d');
function drawPlot(sc) {
  const dpr = window.devicePixelRatio || 1, w = plot.clientWidth, h = plot.clientHeight;
  if (plot.width !== Math.round(w * dpr)) { plot.width = Math.round(w * dpr); plot.height = Math.round(h * dpr); }
  pctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  pctx.clearRect(0, 0, w, h);
  const pts = sc ? sc.errors : [];
  const L = 56, R = 6, T = 6, B = 20;
  pctx.font = '10px system-ui, sans-serif'; pctx.fillStyle = '#5b6670';
  if (!pts.length) { pctx.fillText('no estimate yet', L, h / 2); return; }
  const vals = [];
  for (const p of pts) for (const v of [p.err_m, p.bound_m, p.sd_m]) if (v != null && v > 0 && isFinite(v)) vals.push(v);
  if (!vals.length) return;
  const lo = Math.floor(Math.log10(Math.min(...vals))), hi = Math.max(lo + 1, Math.ceil(Math.log10(Math.max(...vals))));
  const s0 = pts[0].seq, s1 = Math.max(pts[pts.length - 1].seq, s0 + 1);
  const X = (s) => L + (s - s0) / (s1 - s0) * (w - L - R), Y = (v) => T + (hi - Math.log10(v)) / (hi - lo) * (h - T - B);
  pctx.strokeStyle = '#e6eaee'; pctx.lineWidth = 1; pctx.textAlign = 'right'; pctx.textBaseline = 'middle';
  for (let d = lo; d <= hi; d++) {
    const y = Y(Math.pow(10, d));
    pctx.beginPath(); pctx.moveTo(L, y); pctx.lineTo(w - R, y); pctx.stroke();
    pctx.fillText(metres(Math.pow(10, d)), L - 4, y);
  }
  pctx.textAlign = 'center'; pctx.textBaseline = 'top';
  const xs = niceStep((s1 - s0) / 5);
  for (let s = Math.ceil(s0 / xs) * xs; s <= s1; s += xs) pctx.fillText('k ' + s, X(s), h - B + 4);
  const line = (key, color, dash) => {
    pctx.strokeStyle = color; pctx.lineWidth = 1.6; pctx.setLineDash(dash); pctx.beginPath();
    let pen = false, prev = 0;
    for (const p of pts) {
      const v = p[key];
      if (v == null || !(v > 0)) { pen = false; continue; }
      // a gap of steps (a daemon down, estimates dropped) breaks the line
      if (pen && p.seq - prev <= 2) pctx.lineTo(X(p.seq), Y(v)); else pctx.moveTo(X(p.seq), Y(v));
      pen = true; prev = p.seq;
    }
    pctx.stroke(); pctx.setLineDash([]);
  };
  line('sd_m', '#9aa4ad', []);
  line('bound_m', '#1565c0', [5, 3]);
  line('err_m', '#d32f2f', []);
}

// ---- the side panel
function ago(s) { return s == null ? '–' : s < 10 ? s.toFixed(1) + ' s' : s.toFixed(0) + ' s'; }
function drawPanel(sc) {
  const conn = $('conn');
  conn.textContent = S.conn === 'live' ? 'live' : S.conn;
  conn.className = 'badge ' + (S.conn === 'live' ? 'ok' : S.conn === 'connecting' ? 'wait' : 'bad');
  const fresh = $('fresh');
  if (!sc || !sc.estimate) { fresh.textContent = 'no estimate yet'; fresh.className = 'badge wait'; }
  else {
    const age = (performance.now() - sc.estimateAt) / 1000;
    fresh.textContent = age > STALE_S ? 'no estimate for ' + age.toFixed(0) + ' s' : 'estimates flowing';
    fresh.className = 'badge ' + (age > STALE_S ? 'warn' : 'ok');
  }
  if (!sc) return;
  const ev = sc.estimate;
  if (ev) {
    const e = ev.estimate;
    setText('seq', String(e.seq));
    setStatus('status', e.status);
    setText('t', e.t_s.toFixed(1) + ' s');
    setText('stage', (e.stage || 'n/a') + (e.stage_fell_back ? ' (fell back)' : ''));
    setText('ess', e.ess.toFixed(1) + ' / ' + e.particles);
    setText('samples', e.samples_tick + ' / ' + e.samples_total);
    setText('est-en', metres(e.mean_m[0]) + ', ' + metres(e.mean_m[1]));
    setText('est-ll', ev.geo ? latlon(ev.geo, 6) : (sc.info ? 'the scenario has no origin' : 'no origin (--config)'));
    setText('est-sd', metres(ev.ellipse.a_m) + ', ' + metres(ev.ellipse.b_m));
    setText('err', ev.error.err_m != null ? metres(ev.error.err_m) : (sc.truth ? 'no truth of this step' : 'no truth topic'));
    setText('bound', ev.error.bound_m != null ? metres(ev.error.bound_m) : (sc.info ? 'past the scenario\'s steps' : 'needs --config'));
  }
  const hm = sc.health && sc.health.health;
  setStatus('health-status', hm ? hm.status : 'no health yet');
  if (hm) {
    setText('uptime', ago(hm.uptime_s) + ' / ' + sc.restarts);
    const c = hm.counters || {};
    setText('counts', (c.used != null ? c.used : '–') + ' / ' + (c.rejected_total != null ? c.rejected_total : '–'));
    const rows = (hm.receivers || []).map((r) =>
      '<tr><td>' + esc(r.id) + '</td><td><span class="status ' + esc(r.state) + '">' + esc(r.state) + '</span></td><td class="n">' +
      (r.last_seq != null ? r.last_seq : '–') + '</td><td class="n">' + ago(r.last_seen_s_ago) + '</td><td class="n">' + r.used +
      '</td><td class="n">' + r.rejected + '</td></tr>').join('');
    const body = $('rx-body');
    if (body.dataset.html !== rows) { body.innerHTML = rows; body.dataset.html = rows; }
  }
}
function esc(s) { return String(s).replace(/[&<>"']/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;' }[c])); }

function frame() {
  if (dirty) {
    dirty = false;
    const sc = S.current && S.scenarios[S.current];
    drawMap();
    drawPlot(sc);
    drawPanel(sc);
    drawCursor();
  }
  requestAnimationFrame(frame);
}
setInterval(() => { dirty = true; }, 500); // ages and the freshness badge

// ---- interaction: drag to pan, wheel to zoom about the cursor
let drag = null, cursorPx = null;
function setMode(m) {
  view.mode = m;
  $('fit').classList.toggle('on', m === 'fit');
  $('follow').classList.toggle('on', m === 'follow');
  dirty = true;
}
wrap.addEventListener('mousedown', (e) => { drag = [e.clientX, e.clientY]; wrap.classList.add('drag'); });
window.addEventListener('mouseup', () => { drag = null; wrap.classList.remove('drag'); });
window.addEventListener('mousemove', (e) => {
  const r = wrap.getBoundingClientRect();
  cursorPx = [e.clientX - r.left, e.clientY - r.top];
  if (drag) {
    setMode('free');
    view.cx -= (e.clientX - drag[0]) * view.mpp; view.cy += (e.clientY - drag[1]) * view.mpp;
    drag = [e.clientX, e.clientY];
  }
  dirty = true;
});
wrap.addEventListener('wheel', (e) => {
  e.preventDefault();
  setMode('free');
  const r = wrap.getBoundingClientRect(), px = e.clientX - r.left, py = e.clientY - r.top;
  const [x, y] = toWorld(px, py), k = Math.exp(e.deltaY * 0.0015);
  view.mpp *= k;
  const [x2, y2] = toWorld(px, py);
  view.cx += x - x2; view.cy += y - y2;
  dirty = true;
}, { passive: false });
window.addEventListener('keydown', (e) => {
  if (e.key === 'f' || e.key === 'F') setMode('fit');
  if (e.key === 'e' || e.key === 'E') setMode('follow');
  if (e.key === '+' || e.key === '=') { setMode('free'); view.mpp /= 1.5; }
  if (e.key === '-') { setMode('free'); view.mpp *= 1.5; }
});
$('fit').onclick = () => setMode('fit');
$('follow').onclick = () => setMode('follow');
$('scenario').onchange = (e) => { S.current = e.target.value; setMode('fit'); };
window.addEventListener('resize', () => { dirty = true; });
function drawCursor() {
  const box = $('cursor'), sc = S.current && S.scenarios[S.current];
  if (!cursorPx) { setText('cursor', 'E, N: move the pointer over the map'); return; }
  const [x, y] = toWorld(cursorPx[0], cursorPx[1]);
  let t = 'E ' + metres(x) + '  N ' + metres(y);
  if (sc && sc.frame) t += '\n' + latlon(toGeodetic(sc.frame, x, y, 0), 6);
  if (box.textContent !== t) { box.textContent = t; box.style.whiteSpace = 'pre'; }
}

// for tests and scripts: the view and what the page shows
window.emlocView = () => {
  const r = canvas.getBoundingClientRect();
  return { cx: view.cx, cy: view.cy, mpp: view.mpp, left: r.left, top: r.top, width: r.width, height: r.height, mode: view.mode };
};

setMode('fit');
connect();
requestAnimationFrame(frame);
