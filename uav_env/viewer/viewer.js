// The uav_env replay viewer: one or more recorded fleets in 3-D (three.js), a timeline to
// scrub and play at any speed, and D_T, D_I, d_min plotted under the view with a cursor at the
// current time. Everything it needs is inside the page: the replays as base64 arrays in the
// #uav-data JSON, three.js as gzip+base64 text in the #three-* blocks (see load_three).
//
// World frame: ENU, z up, metres (as the simulator). Quaternions arrive as (w, x, y, z).
//
// window.uavViewer is a small scripting interface (used by the tests and handy in the
// console): ready, readyMs, duration, time(), seek(t), play(), pause(), setSpeed(x),
// project(), plotPanels(), setDronesVisible(bool), errors.

const api = { ready: false, readyMs: null, errors: [] };
window.uavViewer = api;

const errorBox = document.getElementById('error');
function fail(message) {
  api.errors.push(String(message));
  errorBox.hidden = false;
  errorBox.textContent = 'viewer error: ' + message;
}
window.addEventListener('error', (e) => fail(e.message));
window.addEventListener('unhandledrejection', (e) => fail((e.reason && e.reason.stack) || e.reason));

// Drone colours: Tableau-10, as the 2-D renderer (uav_env/render.py).
const PALETTE = [0x1f77b4, 0x2ca02c, 0x9467bd, 0x17becf, 0xbcbd22, 0x8c564b, 0xe377c2, 0x7f7f7f,
  0xff7f0e, 0xd62728];
// Status codes (uav_env.STATUS): 0 active, 1 failing, 2 landed, 3 crashed.
const STATUS_NAMES = ['active', 'failing', 'landed', 'crashed'];
const STATUS_COLOURS = [null, 0xff7f0e, 0x969696, 0xd62728];
// One colour per replay in the metric plots.
const REPLAY_COLOURS = ['#1f77b4', '#d62728', '#2ca02c', '#ff7f0e', '#9467bd', '#8c564b',
  '#e377c2', '#17becf'];
// The columns of a replay's `metrics` as the page gets them (viewer/__init__.py picks them by
// name, whatever else the file holds).
const METRICS = [
  { key: 0, name: 'D_T', title: 'D_T: mean distance to target (m)' },
  { key: 1, name: 'D_I', title: 'D_I: mean inter-agent distance (m)' },
  { key: 2, name: 'd_min', title: 'd_min: closest pair (m)' },
];

function bytes(b64) {
  const bin = atob(b64);
  const out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out;
}

function floats(b64) {
  const u = bytes(b64);
  return new Float32Array(u.buffer, 0, u.byteLength / 4);
}

async function gunzipText(id) {
  const stream = new Blob([bytes(document.getElementById(id).textContent.trim())])
    .stream()
    .pipeThrough(new DecompressionStream('gzip'));
  return new Response(stream).text();
}

function moduleUrl(source) {
  return URL.createObjectURL(new Blob([source], { type: 'text/javascript' }));
}

function relink(source, specifier, url, file) {
  if (!source.includes(specifier)) throw new Error(`${file} does not import ${specifier}`);
  return source.replaceAll(specifier, JSON.stringify(url));
}

// three.js ships as ES modules that import each other by relative path and by the bare name
// 'three'. A page opened from disk cannot fetch files next to it, so the vendored modules are
// embedded compressed, turned into blob: URLs, and each import specifier is pointed at the
// blob of the module it names.
async function loadThree() {
  const [core, module, orbit] = await Promise.all(
    ['three-core', 'three-module', 'three-orbit'].map(gunzipText));
  const coreUrl = moduleUrl(core);
  const threeUrl = moduleUrl(relink(module, "'./three.core.js'", coreUrl, 'three.module.js'));
  const orbitUrl = moduleUrl(relink(orbit, "'three'", threeUrl, 'OrbitControls.js'));
  const THREE = await import(threeUrl);
  const { OrbitControls } = await import(orbitUrl);
  return { THREE, OrbitControls };
}

function decode(r) {
  return {
    ...r,
    time: floats(r.time),
    pos: floats(r.positions),
    att: floats(r.attitudes),
    tgt: floats(r.targets),
    status: bytes(r.status),
    metrics: floats(r.metrics),
    desiredDI: floats(r.desired_d_i),
  };
}

// Frame k with time[k] <= t < time[k + 1] and the fraction alpha of the way to k + 1.
function frameAt(r, t) {
  const T = r.time;
  const last = r.frames - 1;
  if (!(t > T[0])) return [0, 0];
  if (t >= T[last]) return [last, 0];
  let lo = 0;
  let hi = last;
  while (hi - lo > 1) {
    const mid = (lo + hi) >> 1;
    if (T[mid] <= t) lo = mid;
    else hi = mid;
  }
  return [lo, (t - T[lo]) / (T[hi] - T[lo])];
}

// The frame nearest to time t: the one whose status the drones are drawn with and whose
// metrics the HUD shows. (The frame before t would do for neither: a seek to a frame's own
// time, t = k·dt, lands a hair before time[k] whenever the float time is above k·dt.)
function nearestFrame(r, t) {
  const [k, a] = frameAt(r, t);
  return a < 0.5 ? k : Math.min(k + 1, r.frames - 1);
}

// A round axis step near `raw`: 1, 2 or 5 × 10^k.
function niceStep(raw) {
  if (!(raw > 0)) return 1;
  const p = 10 ** Math.floor(Math.log10(raw));
  const m = raw / p;
  return (m < 1.5 ? 1 : m < 3.5 ? 2 : m < 7.5 ? 5 : 10) * p;
}

function fmt(x, digits = 3) {
  return Number.isFinite(x) ? x.toFixed(digits) : '—';
}

async function main() {
  const data = JSON.parse(document.getElementById('uav-data').textContent);
  const { THREE, OrbitControls } = await loadThree();
  const replays = data.replays.map(decode);
  const duration = Math.max(...replays.map((r) => r.time[r.frames - 1]));
  const dt = replays[0].frames > 1 ? replays[0].time[1] - replays[0].time[0] : 0.1;

  // --- scene ------------------------------------------------------------------------------
  const canvas = document.getElementById('scene');
  const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0xf7f7f4);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x8a8a80, 2.2));
  const sun = new THREE.DirectionalLight(0xffffff, 1.6);
  sun.position.set(-3, -5, 10);
  scene.add(sun);

  // Replays side by side along x, each centred on its own extent (drones and ring).
  const extents = replays.map((r) => {
    let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity, z1 = 0;
    for (let k = 0; k < r.pos.length; k += 3) {
      x0 = Math.min(x0, r.pos[k]); x1 = Math.max(x1, r.pos[k]);
      y0 = Math.min(y0, r.pos[k + 1]); y1 = Math.max(y1, r.pos[k + 1]);
      z1 = Math.max(z1, r.pos[k + 2]);
    }
    const m = r.target_distance + 0.5;
    for (let k = 0; k < r.tgt.length; k += 3) {
      x0 = Math.min(x0, r.tgt[k] - m); x1 = Math.max(x1, r.tgt[k] + m);
      y0 = Math.min(y0, r.tgt[k + 1] - m); y1 = Math.max(y1, r.tgt[k + 1] + m);
    }
    return { cx: (x0 + x1) / 2, cy: (y0 + y1) / 2, w: x1 - x0 + 1, h: y1 - y0 + 1, z1 };
  });
  const cell = Math.max(...extents.map((e) => e.w)) + 2;
  const spanX = cell * replays.length;
  const spanY = Math.max(...extents.map((e) => e.h));
  const top = Math.max(...extents.map((e) => e.z1), 1);

  const grid = new THREE.GridHelper(Math.ceil(Math.max(spanX, spanY) + 4), Math.ceil(Math.max(spanX, spanY) + 4), 0xc9c9c0, 0xe2e2da);
  grid.rotation.x = Math.PI / 2; // GridHelper lies in x–z; the floor is x–y (z up)
  scene.add(grid);

  const tmpA = new THREE.Quaternion();
  const tmpB = new THREE.Quaternion();
  const dark = new THREE.MeshStandardMaterial({ color: 0x333333, roughness: 0.7 });

  function makeDrone(arm, colour) {
    const g = new THREE.Group();
    const bodyMat = new THREE.MeshStandardMaterial({ color: colour, roughness: 0.55 });
    g.add(new THREE.Mesh(new THREE.BoxGeometry(arm * 0.75, arm * 0.5, arm * 0.25), bodyMat));
    for (const s of [1, -1]) { // the X frame: arms at ±45° to body x
      const bar = new THREE.Mesh(new THREE.BoxGeometry(2 * arm, arm * 0.09, arm * 0.07), dark);
      bar.rotation.z = (s * Math.PI) / 4;
      g.add(bar);
    }
    const discMat = new THREE.MeshStandardMaterial({
      color: colour, transparent: true, opacity: 0.45, side: THREE.DoubleSide, depthWrite: false,
    });
    const disc = new THREE.CylinderGeometry(arm * 0.5, arm * 0.5, arm * 0.03, 28);
    disc.rotateX(Math.PI / 2); // cylinder axis along body z
    for (const [sx, sy] of [[1, 1], [1, -1], [-1, 1], [-1, -1]]) {
      const d = new THREE.Mesh(disc, discMat);
      d.position.set((sx * arm) / Math.SQRT2, (sy * arm) / Math.SQRT2, arm * 0.1);
      g.add(d);
    }
    const nose = new THREE.Mesh(new THREE.ConeGeometry(arm * 0.14, arm * 0.45, 12), dark);
    nose.rotation.z = -Math.PI / 2; // cone axis +y → body +x: the heading
    nose.position.x = arm * 0.6;
    g.add(nose);
    return { group: g, bodyMat, discMat, colour };
  }

  function makeCross(size) {
    const g = new THREE.Group();
    const mat = new THREE.MeshBasicMaterial({ color: 0xff7f0e });
    for (const s of [1, -1]) {
      const bar = new THREE.Mesh(new THREE.BoxGeometry(size, size * 0.18, size * 0.18), mat);
      bar.rotation.z = (s * Math.PI) / 4;
      g.add(bar);
    }
    return { group: g, mat };
  }

  function label(text, colour) {
    const c = document.createElement('canvas');
    const ctx = c.getContext('2d');
    ctx.font = '600 44px system-ui, sans-serif';
    c.width = Math.ceil(ctx.measureText(text).width) + 24;
    c.height = 64;
    ctx.font = '600 44px system-ui, sans-serif';
    ctx.fillStyle = colour;
    ctx.textBaseline = 'middle';
    ctx.fillText(text, 12, 32);
    const tex = new THREE.CanvasTexture(c);
    tex.colorSpace = THREE.SRGBColorSpace;
    const s = new THREE.Sprite(new THREE.SpriteMaterial({ map: tex, depthTest: false }));
    s.scale.set((0.4 * c.width) / c.height, 0.4, 1);
    return s;
  }

  const views = replays.map((r, i) => {
    const e = extents[i];
    const group = new THREE.Group();
    group.position.set((i - (replays.length - 1) / 2) * cell - e.cx, -e.cy, 0);
    scene.add(group);
    const arm = r.arm;
    const target = new THREE.Mesh(new THREE.SphereGeometry(Math.max(0.06, arm * 0.5), 20, 12),
      new THREE.MeshStandardMaterial({ color: 0xd62728 }));
    group.add(target);
    const ringPts = [];
    for (let k = 0; k < 96; k++) {
      const a = (2 * Math.PI * k) / 96;
      ringPts.push(new THREE.Vector3(r.target_distance * Math.cos(a), r.target_distance * Math.sin(a), 0));
    }
    const ring = new THREE.LineLoop(new THREE.BufferGeometry().setFromPoints(ringPts),
      new THREE.LineBasicMaterial({ color: 0xf09696 }));
    group.add(ring);
    const pole = new THREE.Line(new THREE.BufferGeometry().setFromPoints([new THREE.Vector3(), new THREE.Vector3()]),
      new THREE.LineBasicMaterial({ color: 0xe0a0a0 }));
    group.add(pole);
    if (replays.length > 1) {
      const l = label(r.label, REPLAY_COLOURS[i % REPLAY_COLOURS.length]);
      l.position.set(e.cx, e.cy + e.h / 2 + 0.3, 0.2);
      group.add(l);
    }
    const shadowGeo = new THREE.CircleGeometry(arm * 1.1, 24);
    const shadowMat = new THREE.MeshBasicMaterial({ color: 0x000000, transparent: true, opacity: 0.12, depthWrite: false });
    const drones = [];
    for (let j = 0; j < r.n; j++) {
      const colour = PALETTE[j % PALETTE.length];
      const d = makeDrone(arm, colour);
      group.add(d.group);
      const trailPos = new Float32Array(r.frames * 3);
      for (let k = 0; k < r.frames; k++) {
        for (let c = 0; c < 3; c++) trailPos[3 * k + c] = r.pos[(k * r.n + j) * 3 + c];
      }
      const trailGeo = new THREE.BufferGeometry();
      trailGeo.setAttribute('position', new THREE.BufferAttribute(trailPos, 3));
      const trail = new THREE.Line(trailGeo, new THREE.LineBasicMaterial({
        color: new THREE.Color(colour).lerp(new THREE.Color(0xffffff), 0.35),
      }));
      group.add(trail);
      const shadow = new THREE.Mesh(shadowGeo, shadowMat);
      group.add(shadow);
      const drop = new THREE.Line(new THREE.BufferGeometry().setFromPoints([new THREE.Vector3(), new THREE.Vector3()]),
        new THREE.LineBasicMaterial({ color: 0xb8b8b0 }));
      group.add(drop);
      const cross = makeCross(arm * 1.6);
      group.add(cross.group);
      drones.push({ ...d, trail, shadow, drop, cross, world: new THREE.Vector3() });
    }
    return { r, group, target, ring, pole, drones };
  });

  const camera = new THREE.PerspectiveCamera(40, 1, 0.05, 1000);
  camera.up.set(0, 0, 1);
  const centre = new THREE.Vector3(0, 0, Math.min(top, 2) / 2);
  // Fit the scene's width in the horizontal field of view and its depth (foreshortened by
  // the elevation) in the vertical one.
  const view = document.getElementById('view');
  const aspect = Math.max(view.clientWidth, 1) / Math.max(view.clientHeight, 1);
  const half = Math.tan(THREE.MathUtils.degToRad(20));
  const dist = 1.05 * Math.max(spanX / (2 * half * aspect), (0.75 * spanY) / (2 * half), 4);
  const el = THREE.MathUtils.degToRad(50);
  const az = THREE.MathUtils.degToRad(20);
  camera.position.set(centre.x + dist * Math.cos(el) * Math.sin(az),
    centre.y - dist * Math.cos(el) * Math.cos(az), centre.z + dist * Math.sin(el));
  const controls = new OrbitControls(camera, canvas);
  controls.target.copy(centre);
  controls.update();

  // --- state ------------------------------------------------------------------------------
  let t = 0;
  let playing = false;
  let speed = 1;
  let dirty = true;
  let trailSeconds = Infinity; // how much of the past each trail shows (0: none)
  const requestRender = () => { dirty = true; };
  controls.addEventListener('change', requestRender);

  function update() {
    for (const v of views) {
      const r = v.r;
      const [k, a] = frameAt(r, t);
      const k1 = Math.min(k + 1, r.frames - 1);
      const kn = nearestFrame(r, t);
      const tb = 3 * k, tb1 = 3 * k1;
      const tx = r.tgt[tb] + a * (r.tgt[tb1] - r.tgt[tb]);
      const ty = r.tgt[tb + 1] + a * (r.tgt[tb1 + 1] - r.tgt[tb + 1]);
      const tz = r.tgt[tb + 2] + a * (r.tgt[tb1 + 2] - r.tgt[tb + 2]);
      v.target.position.set(tx, ty, tz);
      v.ring.position.set(tx, ty, tz);
      v.pole.geometry.attributes.position.setXYZ(0, tx, ty, 0);
      v.pole.geometry.attributes.position.setXYZ(1, tx, ty, tz);
      v.pole.geometry.attributes.position.needsUpdate = true;
      for (let j = 0; j < r.n; j++) {
        const d = v.drones[j];
        const p = (k * r.n + j) * 3, p1 = (k1 * r.n + j) * 3;
        const x = r.pos[p] + a * (r.pos[p1] - r.pos[p]);
        const y = r.pos[p + 1] + a * (r.pos[p1 + 1] - r.pos[p + 1]);
        const z = r.pos[p + 2] + a * (r.pos[p1 + 2] - r.pos[p + 2]);
        d.group.position.set(x, y, z);
        const q = (k * r.n + j) * 4, q1 = (k1 * r.n + j) * 4;
        tmpA.set(r.att[q + 1], r.att[q + 2], r.att[q + 3], r.att[q]);
        tmpB.set(r.att[q1 + 1], r.att[q1 + 2], r.att[q1 + 3], r.att[q1]);
        d.group.quaternion.slerpQuaternions(tmpA, tmpB, a);
        const s = r.status[kn * r.n + j];
        d.bodyMat.color.setHex(s === 0 ? d.colour : STATUS_COLOURS[s]);
        d.discMat.opacity = s === 0 || s === 1 ? 0.45 : 0.15;
        d.cross.group.visible = s !== 0 && d.group.visible;
        if (s !== 0) d.cross.mat.color.setHex(STATUS_COLOURS[s]);
        d.cross.group.position.set(x, y, z + r.arm * 1.4);
        d.shadow.position.set(x, y, 0.003);
        d.drop.geometry.attributes.position.setXYZ(0, x, y, 0);
        d.drop.geometry.attributes.position.setXYZ(1, x, y, z);
        d.drop.geometry.attributes.position.needsUpdate = true;
        const first = Number.isFinite(trailSeconds) ? frameAt(r, t - trailSeconds)[0] : 0;
        d.trail.visible = trailSeconds > 0;
        d.trail.geometry.setDrawRange(first, k + 1 - first);
      }
    }
  }

  // --- metrics plot -----------------------------------------------------------------------
  const plot = document.getElementById('plot');
  const pctx = plot.getContext('2d');
  let plotStatic = null;
  let panels = [];

  function drawPlotStatic() {
    const ratio = window.devicePixelRatio || 1;
    const W = plot.clientWidth, H = plot.clientHeight;
    plot.width = Math.round(W * ratio);
    plot.height = Math.round(H * ratio);
    plotStatic = document.createElement('canvas');
    plotStatic.width = plot.width;
    plotStatic.height = plot.height;
    const c = plotStatic.getContext('2d');
    c.scale(ratio, ratio);
    c.fillStyle = '#fff';
    c.fillRect(0, 0, W, H);
    const pw = W / METRICS.length;
    panels = METRICS.map((m, i) => ({ ...m, x0: i * pw + 42, x1: (i + 1) * pw - 10, y0: 20, y1: H - 22 }));
    for (const p of panels) {
      let lo = Infinity, hi = -Infinity;
      const see = (x) => { if (Number.isFinite(x)) { lo = Math.min(lo, x); hi = Math.max(hi, x); } };
      for (const r of replays) {
        for (let k = 0; k < r.frames; k++) see(r.metrics[METRICS.length * k + p.key]);
        if (p.key === 0) see(r.target_distance);
        if (p.key === 1) for (let k = 0; k < r.frames; k++) see(r.desiredDI[k]);
        if (p.key === 2) see(r.collision_distance);
      }
      if (!Number.isFinite(lo)) { lo = 0; hi = 1; }
      const pad = Math.max((hi - lo) * 0.08, 0.05);
      p.lo = Math.max(0, lo - pad);
      p.hi = hi + pad;
      const X = (tt) => p.x0 + ((p.x1 - p.x0) * tt) / (duration || 1);
      const Y = (v) => p.y1 - ((p.y1 - p.y0) * (v - p.lo)) / (p.hi - p.lo);
      c.strokeStyle = '#ddd';
      c.lineWidth = 1;
      c.strokeRect(p.x0, p.y0, p.x1 - p.x0, p.y1 - p.y0);
      c.fillStyle = '#444';
      c.font = '11px system-ui, sans-serif';
      c.textBaseline = 'alphabetic';
      c.fillText(p.title, p.x0, p.y0 - 6);
      c.fillStyle = '#777';
      c.textBaseline = 'middle';
      for (const v of [p.lo, (p.lo + p.hi) / 2, p.hi]) c.fillText(v.toFixed(2), p.x0 - 36, Y(v));
      c.textBaseline = 'top';
      const tick = niceStep(duration / 5);
      for (let m = 0; m * tick <= duration + 1e-9; m++) {
        c.fillText(String(+(m * tick).toPrecision(6)), X(m * tick) - 4, p.y1 + 4);
      }
      const dashed = (ys, colour) => {
        c.save();
        c.setLineDash([4, 3]);
        c.strokeStyle = colour;
        c.beginPath();
        ys.forEach(([tt, v], i) => (i ? c.lineTo(X(tt), Y(v)) : c.moveTo(X(tt), Y(v))));
        c.stroke();
        c.restore();
      };
      // Each replay's own reference (desired d_p and D_I, collision distance): replays of
      // different fleet sizes or airframes have different ones. One shared by every replay
      // (a shorter replay's being the start of the longest's) is drawn once in dark grey;
      // otherwise each is drawn in its replay's colour.
      const refs = replays.map((r) => {
        if (p.key === 0) return [[0, r.target_distance], [duration, r.target_distance]];
        if (p.key === 1) return Array.from(r.time, (tt, k) => [tt, r.desiredDI[k]]).filter(([, v]) => Number.isFinite(v));
        return [[0, r.collision_distance], [duration, r.collision_distance]];
      });
      const longest = refs.reduce((a, b) => (b.length > a.length ? b : a));
      const shared = refs.every((ys) => ys.every(([tt, v], k) => longest[k][0] === tt && longest[k][1] === v));
      if (shared) dashed(longest, '#333');
      else refs.forEach((ys, i) => dashed(ys, REPLAY_COLOURS[i % REPLAY_COLOURS.length]));
      replays.forEach((r, i) => {
        c.strokeStyle = REPLAY_COLOURS[i % REPLAY_COLOURS.length];
        c.lineWidth = 1.5;
        c.beginPath();
        let pen = false;
        for (let k = 0; k < r.frames; k++) {
          const v = r.metrics[METRICS.length * k + p.key];
          if (!Number.isFinite(v)) { pen = false; continue; }
          if (pen) c.lineTo(X(r.time[k]), Y(v));
          else c.moveTo(X(r.time[k]), Y(v));
          pen = true;
        }
        c.stroke();
      });
      p.X = X;
    }
  }

  function drawPlotCursor() {
    if (!plotStatic) drawPlotStatic();
    const ratio = window.devicePixelRatio || 1;
    pctx.setTransform(1, 0, 0, 1, 0, 0);
    pctx.drawImage(plotStatic, 0, 0);
    pctx.setTransform(ratio, 0, 0, ratio, 0, 0);
    pctx.strokeStyle = '#000';
    pctx.lineWidth = 1;
    for (const p of panels) {
      const x = p.X(t);
      pctx.beginPath();
      pctx.moveTo(x, p.y0);
      pctx.lineTo(x, p.y1);
      pctx.stroke();
    }
  }

  function seekFromPlot(ev) {
    const rect = plot.getBoundingClientRect();
    const x = ev.clientX - rect.left;
    const p = panels.find((q) => x >= q.x0 - 30 && x <= q.x1 + 5) || panels[0];
    seek((Math.min(Math.max(x, p.x0), p.x1) - p.x0) / (p.x1 - p.x0) * duration);
  }
  plot.addEventListener('pointerdown', (ev) => { plot.setPointerCapture(ev.pointerId); seekFromPlot(ev); });
  plot.addEventListener('pointermove', (ev) => { if (ev.buttons & 1) seekFromPlot(ev); });

  // --- controls ---------------------------------------------------------------------------
  const timeline = document.getElementById('timeline');
  const timeLabel = document.getElementById('time-label');
  const playButton = document.getElementById('play');
  const speedInput = document.getElementById('speed');
  const hud = document.getElementById('hud');
  timeline.max = String(duration);

  // One HUD block per replay, in its plot colour: the metrics now and the drones not active.
  const hudRows = views.map((v, i) => {
    const row = document.createElement('div');
    row.style.borderLeft = `3px solid ${REPLAY_COLOURS[i % REPLAY_COLOURS.length]}`;
    row.style.paddingLeft = '5px';
    hud.appendChild(row);
    return row;
  });
  function describe() {
    views.forEach((v, i) => {
      const r = v.r;
      const k = nearestFrame(r, t);
      const m = r.metrics.subarray(METRICS.length * k, METRICS.length * (k + 1));
      let text = `${r.label}  ·  D_T ${fmt(m[0])}  D_I ${fmt(m[1])}  d_min ${fmt(m[2])} m`;
      // A shorter replay stays on its last frame: say so, its values are not those of now.
      const end = r.time[r.frames - 1];
      if (t > end + 1e-6) text += `  (ended at ${end.toFixed(1)} s)`;
      const gone = [];
      for (let j = 0; j < r.n; j++) {
        const s = r.status[k * r.n + j];
        if (s !== 0) gone.push(`uav_${j} ${STATUS_NAMES[s] || s}`);
      }
      if (gone.length) text += '\n' + gone.join(', ');
      hudRows[i].textContent = text;
    });
  }

  function draw() {
    update();
    renderer.render(scene, camera);
    timeLabel.textContent = `t = ${t.toFixed(2)} s / ${duration.toFixed(1)} s`;
    timeline.value = String(t);
    describe();
    drawPlotCursor();
  }

  function shareTime() {
    // The current time in the address (#t=12.30): a link to this moment of this file.
    try {
      history.replaceState(null, '', '#t=' + t.toFixed(2));
    } catch (e) {
      /* some browsers refuse history changes on file:// pages; the link is a convenience */
    }
  }

  function seek(value) {
    const x = Number(value);
    if (!Number.isFinite(x)) throw new Error(`seek(${value}): expected a time in seconds`);
    t = Math.min(Math.max(x, 0), duration);
    draw();
    dirty = false;
    if (!playing) shareTime();
    return t;
  }

  function setPlaying(on) {
    if (on && t >= duration) t = 0;
    playing = on;
    playButton.textContent = on ? '❚❚' : '▶';
    if (!on) shareTime();
    dirty = true;
  }

  function setSpeed(x) {
    const v = Number(x);
    if (!(v > 0)) return speed;
    speed = v;
    speedInput.value = String(+v.toPrecision(4));
    return speed;
  }

  playButton.addEventListener('click', () => setPlaying(!playing));
  timeline.addEventListener('input', () => seek(timeline.value));
  speedInput.addEventListener('change', () => setSpeed(speedInput.value));
  document.getElementById('trails').addEventListener('change', (ev) => {
    trailSeconds = Number(ev.target.value);
    dirty = true;
  });
  window.addEventListener('keydown', (ev) => {
    if (ev.target instanceof HTMLInputElement && ev.target.type === 'number') return;
    if (ev.key === ' ') setPlaying(!playing);
    else if (ev.key === 'ArrowRight') seek(t + dt);
    else if (ev.key === 'ArrowLeft') seek(t - dt);
    else if (ev.key === '+' || ev.key === '=') setSpeed(speed * 2);
    else if (ev.key === '-') setSpeed(speed / 2);
    else if (ev.key === 'Home') seek(0);
    else if (ev.key === 'End') seek(duration);
    else return;
    ev.preventDefault();
  });

  function resize() {
    const w = Math.max(1, view.clientWidth), h = Math.max(1, view.clientHeight);
    renderer.setSize(w, h, false);
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
    plotStatic = null;
    dirty = true;
  }
  new ResizeObserver(resize).observe(view);
  resize();

  let last = performance.now();
  function loop(now) {
    requestAnimationFrame(loop);
    const wall = Math.min((now - last) / 1000, 0.25);
    last = now;
    if (playing) {
      t += wall * speed;
      if (t >= duration) {
        t = duration;
        setPlaying(false);
      }
      dirty = true;
    }
    if (dirty) {
      dirty = false;
      draw();
    }
  }

  // --- scripting interface ----------------------------------------------------------------
  Object.assign(api, {
    duration,
    replays: replays.map((r) => ({ label: r.label, scenario: r.scenario, n: r.n, frames: r.frames })),
    time: () => t,
    seek,
    play: () => setPlaying(true),
    pause: () => setPlaying(false),
    setSpeed,
    playing: () => playing,
    // The metric panels of the plot: their CSS-pixel box on the plot canvas and value range.
    plotPanels: () => panels.map(({ name, x0, x1, y0, y1, lo, hi }) => ({ name, x0, x1, y0, y1, lo, hi })),
    // Where each drone is drawn now, in CSS pixels of the viewport.
    project() {
      const rect = canvas.getBoundingClientRect();
      const out = [];
      views.forEach((v, i) => v.drones.forEach((d, j) => {
        d.world.copy(d.group.position).add(v.group.position).project(camera);
        out.push({
          replay: i, drone: j,
          x: rect.left + ((d.world.x + 1) / 2) * rect.width,
          y: rect.top + ((1 - d.world.y) / 2) * rect.height,
        });
      }));
      return out;
    },
    // Hide or show the drone bodies and their markers (a page without them for comparison).
    setDronesVisible(on) {
      for (const v of views) {
        for (const d of v.drones) {
          d.group.visible = on;
          d.shadow.visible = on;
          d.drop.visible = on;
        }
      }
      draw();
      return on;
    },
  });

  const start = /(?:^#|&)t=([0-9.]+)/.exec(location.hash);
  if (start) t = Math.min(Number(start[1]), duration);
  draw();
  api.ready = true;
  api.readyMs = performance.now();
  requestAnimationFrame(loop);
}

main().catch((e) => fail((e && e.stack) || e));
