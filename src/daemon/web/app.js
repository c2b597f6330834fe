// The operator's page: the rig, a form that queues a scan, the sessions and the live
// view of the one running, the results, and the relighting viewer. Everything comes
// from the daemon's API (/api/v1); a token, where the daemon asks for one, is kept in
// this browser's local storage and sent with every request.

import { Viewer, parseModel } from './viewer.js';

const $ = (id) => document.getElementById(id);
const API = '/api/v1';
const FINAL = ['completed', 'aborted', 'failed'];
// What an operator may ask of a session (the transition table says when); `confirm`
// answers a waiting session's request (lay the white board, take it away).
const OPERATOR_ACTIONS = ['start', 'confirm', 'pause', 'resume', 'abort'];

// ---- the API -------------------------------------------------------------------

class Problem extends Error {}

async function api(path, options = {}) {
  const headers = { ...(options.headers || {}) };
  const token = localStorage.getItem('reflectd-token');
  if (token) headers.Authorization = `Bearer ${token}`;
  if (options.json !== undefined) {
    headers['Content-Type'] = 'application/json';
    options = { ...options, body: JSON.stringify(options.json) };
  }
  const r = await fetch(API + path, { ...options, headers });
  if (!r.ok) {
    let detail = `${r.status} ${r.statusText}`;
    try {
      const p = await r.json();
      detail = `${p.title}: ${p.detail}`;
    } catch (_) { /* not a problem document */ }
    throw new Problem(detail);
  }
  return r;
}

const getJson = async (path) => (await api(path)).json();

// An image from the API as an object URL (an <img> cannot send the token itself).
async function imageUrl(path) {
  const blob = await (await api(path)).blob();
  return URL.createObjectURL(blob);
}

async function setImage(img, path) {
  const url = await imageUrl(path);
  if (img.dataset.url) URL.revokeObjectURL(img.dataset.url);
  img.dataset.url = url;
  img.src = url;
  img.hidden = false;
}

// Server-sent events over fetch (so the token goes along): yields {event, data}.
async function* events(path, signal) {
  const r = await api(path, { signal, headers: { Accept: 'text/event-stream' } });
  const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = '';
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return;
    buffer += value;
    let end;
    while ((end = buffer.indexOf('\n\n')) >= 0) {
      const block = buffer.slice(0, end);
      buffer = buffer.slice(end + 2);
      let event = 'message';
      const data = [];
      for (const line of block.split('\n')) {
        const colon = line.indexOf(':');
        if (colon <= 0) continue; // a comment (keep-alive) or a bare field
        const field = line.slice(0, colon);
        const text = line.slice(colon + 1).replace(/^ /, '');
        if (field === 'event') event = text;
        if (field === 'data') data.push(text);
      }
      if (data.length) yield { event, data: JSON.parse(data.join('\n')) };
    }
  }
}

function element(tag, attributes = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attributes)) {
    if (k === 'dataset') Object.assign(e.dataset, v);
    else if (k.startsWith('on')) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v);
  }
  e.append(...children);
  return e;
}

const seconds = (s) => (s >= 90 ? `${Math.round(s / 60)} min` : `${Math.round(s)} s`);

// ---- the rig -------------------------------------------------------------------

let rig = null;

function showRig(view) {
  rig = view;
  $('rig-name').textContent = `${rig.profile}${rig.simulated ? ' (simulated)' : ''}`;
  const d = rig.devices;
  const device = (x) => `${x.kind}, ${x.link}${x.connected ? '' : ' (not connected)'}`;
  const facts = [
    ['Profile', rig.description || rig.profile],
    ['Lights', rig.arm ? `${rig.lights} lamp positions (arm)` : `${rig.lights} LEDs`],
    ['Lit now', rig.lit ? `light ${rig.lit.light} at ${rig.lit.current_ma} mA` : 'none', 'rig-lit'],
    ['Session', rig.session || 'none'],
    ['Light source', device(d.lights)],
    ...(d.arm ? [['Arm', `${device(d.arm)}; lamp at azimuth ${d.arm.azimuth_deg.toFixed(1)}°, zenith ${d.arm.zenith_deg.toFixed(1)}°${d.arm.homed ? '' : ', not homed'}`, 'rig-arm']] : []),
    ['Camera', `${device(d.camera)}, ${d.camera.width} x ${d.camera.height}`],
    ['Bracket', `${rig.bracket_s.map((s) => `${s * 1000} ms`).join(', ')}`],
  ];
  $('rig-facts').replaceChildren(...facts.flatMap(([k, v, id]) => [element('dt', {}, k), element('dd', id ? { id } : {}, v)]));
  const lights = $('lights');
  const count = rig.arm ? 1 : rig.lights;
  if (lights.children.length !== count) {
    lights.replaceChildren(...Array.from({ length: count }, (_, i) => element('div', { class: 'light', dataset: { light: i } }, rig.arm ? 'lamp' : String(i))));
  }
  showLit(rig.lit ? rig.lit.light : null);
  // What the form offers follows the rig.
  for (const e of document.querySelectorAll('.arm-only')) e.hidden = !rig.arm;
  $('bracket').placeholder = `the profile's: ${rig.bracket_s.join(', ')}`;
  if (rig.grid) {
    document.querySelector('input[name=grid_zenith]').placeholder = rig.grid.zenith_deg.join(', ');
    document.querySelector('input[name=grid_azimuths]').placeholder = String(rig.grid.azimuth_steps);
  }
}

function showLit(light) {
  for (const cell of $('lights').children) {
    cell.classList.toggle('lit', light !== null && Number(cell.dataset.light) === (rig.arm ? 0 : light));
  }
}

// The rig's own stream: the rig at every change, and every session's events.
async function followRig() {
  for (;;) {
    try {
      for await (const { event, data } of events('/rig/events')) {
        $('connection').textContent = 'online';
        $('connection').className = 'badge online';
        if (event === 'rig') showRig(data);
        else if (event === 'light') {
          const on = data.current_ma != null;
          // How many times a light went on while this page watched (the panel's title).
          if (on) $('lights').dataset.switchedOn = String(Number($('lights').dataset.switchedOn || 0) + 1);
          $('lights').title = `${$('lights').dataset.switchedOn || 0} light switchings seen`;
          showLit(on ? data.light : null);
        }
        else if (event === 'state') refreshSessions();
      }
    } catch (e) {
      $('connection').textContent = e instanceof Problem ? e.message : 'offline';
    }
    $('connection').className = 'badge';
    await new Promise((r) => setTimeout(r, 2000));
  }
}

$('estop').addEventListener('click', async () => {
  try {
    const r = await (await api('/rig/emergency-stop', { method: 'POST' })).json();
    log(r.stopping ? `emergency stop: session ${r.stopping} aborting, lights off` : 'emergency stop: nothing was running', 'warning');
  } catch (e) {
    log(`emergency stop refused: ${e.message}`, 'warning');
  }
  refreshSessions();
});

// ---- the queue form ------------------------------------------------------------

$('queue-form').addEventListener('submit', async (e) => {
  e.preventDefault();
  const f = new FormData(e.target);
  const numbers = (text) => text.split(/[\s,]+/).filter((t) => t !== '').map(Number);
  const plan = {
    artwork: {
      accession_number: f.get('accession_number').trim(),
      title: f.get('title').trim(),
      owner: f.get('owner').trim(),
      notes: f.get('notes').trim(),
    },
    profile: rig ? rig.profile : undefined,
    method: f.get('method'),
  };
  if (f.get('sensitivity')) plan.artwork.sensitivity = f.get('sensitivity');
  if (f.get('light_budget_lx_h').trim()) plan.artwork.light_budget_lx_h = Number(f.get('light_budget_lx_h'));
  const kind = f.get('light_kind');
  if (kind === 'subset') plan.lights = { kind, lights: numbers(f.get('subset')) };
  if (kind === 'grid') {
    plan.lights = { kind, zenith_deg: numbers(f.get('grid_zenith')), azimuth_steps: Number(f.get('grid_azimuths')) };
  }
  if (f.get('bracket').trim()) plan.bracket_s = numbers(f.get('bracket'));
  $('form-problem').textContent = '';
  const bad = [...(plan.lights?.lights || []), ...(plan.lights?.zenith_deg || []), ...(plan.bracket_s || []), plan.artwork.light_budget_lx_h ?? 0].some(Number.isNaN);
  if (bad) {
    $('form-problem').textContent = 'Lights, zenith angles, exposures and the light budget are numbers (lists separated by commas).';
    return;
  }
  try {
    const session = await (await api('/queue', { method: 'POST', json: plan })).json();
    e.target.reset();
    watch(session.id);
    refreshSessions();
  } catch (err) {
    $('form-problem').textContent = err.message;
  }
});

// ---- sessions and the gallery --------------------------------------------------

let sessions = [];

async function act(id, action) {
  try {
    await api(`/sessions/${id}/state`, { method: 'POST', json: { action } });
    if (action === 'start') watch(id);
  } catch (e) {
    log(`${action} refused: ${e.message}`, 'warning');
  }
  refreshSessions();
}

function actions(session) {
  return OPERATOR_ACTIONS
    .filter((a) => session.allowed.includes(a) && !(a === 'start' && session.queued))
    .map((a) => element('button', { type: 'button', dataset: { action: a }, onclick: () => act(session.id, a) }, a));
}

async function refreshSessions() {
  try {
    sessions = await getJson('/sessions');
  } catch (_) {
    return;
  }
  $('sessions').tBodies[0].replaceChildren(...sessions.slice().reverse().map((s) => element('tr', { dataset: { id: s.id, state: s.state } },
    element('td', {}, String(s.number)),
    element('td', {}, s.plan.artwork.accession_number),
    element('td', {}, s.plan.artwork.title),
    element('td', {}, element('span', { class: 'state', dataset: { state: s.state } }, s.queued && s.state === 'idle' ? 'queued' : s.state)),
    element('td', {}, `${s.progress.frames_done} / ${s.progress.frames_total}`),
    element('td', { class: 'actions' }, element('button', { type: 'button', onclick: () => watch(s.id) }, 'watch'), ...actions(s)),
  )));
  refreshGallery();
  // Follow the rig: a session that starts on its own (the queue) is shown live.
  const running = sessions.find((s) => !FINAL.includes(s.state) && s.state !== 'idle');
  const watched = sessions.find((s) => s.id === live.id);
  if (running && running.id !== live.id && (!watched || FINAL.includes(watched.state))) watch(running.id);
}

const galleryShown = new Set();

function refreshGallery() {
  const done = sessions.filter((s) => s.state === 'completed');
  const gallery = $('gallery');
  if (done.length && galleryShown.size === 0) gallery.replaceChildren();
  for (const s of done) {
    if (galleryShown.has(s.id)) continue;
    galleryShown.add(s.id);
    const img = element('img', { alt: `albedo of ${s.plan.artwork.accession_number}` });
    setImage(img, `/sessions/${s.id}/maps/albedo.png`).catch(() => {});
    // The photometric-sampling method's figures: σ1 (Fig. 4), the reflectance on the
    // paper's sphere (Fig. 7) and the retained variability (Fig. 11); ward-bump's: the
    // texture's variance across lights (Fig. 4), the pixels annealed, and the texture
    // before the bumps were found (Fig. 5(a); the card's albedo is Fig. 5(b)).
    const figures = (METHOD_FIGURES[s.plan.method] || []).map(([caption, path]) => {
      const figure = element('img', { alt: `${caption} of ${s.plan.artwork.accession_number}`, class: 'figure', title: caption });
      setImage(figure, `/sessions/${s.id}/${path}`).catch(() => {});
      return figure;
    });
    gallery.prepend(element('div', { class: 'card', dataset: { id: s.id } },
      img,
      ...figures,
      element('p', {}, element('strong', {}, s.plan.artwork.accession_number), ` ${s.plan.artwork.title}`),
      element('button', { type: 'button', class: 'open-viewer', onclick: () => openViewer(s) }, 'Relight'),
      element('p', { class: 'downloads' }, 'Download: ', ...EXPORTS.map(([file, label]) =>
        element('button', { type: 'button', class: 'link', dataset: { export: file }, onclick: () => download(s.id, file) }, label))),
    ));
  }
}

// Each method's own figures on a gallery card: caption, and path under the session.
const METHOD_FIGURES = {
  sampling: [
    ['σ1', 'sampling/sigma1.png'],
    ['on the sphere', 'sampling/sphere/sheet.png'],
    ['retained variability', 'sampling/retained_variability.png'],
  ],
  'ward-bump': [
    ['texture variance', 'maps/texture_variance.png'],
    ['displacement candidates', 'maps/displacement_candidates.png'],
    ['texture before the bumps', 'maps/texture_uncorrected.png'],
  ],
};

// What a finished session exports for the tools labs already use (the API's
// /sessions/{id}/exports/{file}).
const EXPORTS = [
  ['surface.ply', 'mesh (PLY)'],
  ['surface.obj', 'mesh (OBJ)'],
  ['surface.ptm', 'PTM'],
  ['surface-hsh3.rti', 'RTI (HSH)'],
  ['lights.lp', '.lp'],
  ['lights.dome', '.dome'],
];

// A download through fetch, so the token goes along (a plain link cannot send it).
async function download(id, file) {
  try {
    const blob = await (await api(`/sessions/${id}/exports/${file}`)).blob();
    const url = URL.createObjectURL(blob);
    const a = element('a', { href: url, download: `${id}-${file}` });
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(url), 60_000);
  } catch (e) {
    log(`export ${file}: ${e.message}`, 'error');
  }
}

// ---- the live session ----------------------------------------------------------

const live = { id: null, abort: null, progress: null };

function log(text, kind = '') {
  const list = $('live-log');
  list.prepend(element('li', { class: kind }, `${new Date().toLocaleTimeString()} ${text}`));
  while (list.children.length > 200) list.lastChild.remove();
}

function showState(session) {
  $('live').dataset.state = session.state;
  $('live-state').textContent = session.state;
  $('live-state').dataset.state = session.state;
  $('live-message').textContent = session.message || '';
  $('live-actions').replaceChildren(...actions(session));
  showProgress(session.progress, session.state);
  showDose(session.dose);
}

// The artwork's light dose: this session's, and its budget, used and left (lx·h).
function showDose(d) {
  if (!d) { $('live-dose').textContent = ''; return; }
  const lxh = (v) => `${v < 10 ? v.toFixed(4) : v.toFixed(1)} lx·h`;
  let text = `Light dose: ${lxh(d.session_lx_h)} this session`;
  if (d.predicted_lx_h != null) text += ` (predicted ${lxh(d.predicted_lx_h)})`;
  text += d.budget_lx_h == null
    ? ` · no budget (${d.budget_from})`
    : ` · budget ${lxh(d.budget_lx_h)} a year (${d.budget_from}), used ${lxh(d.used_lx_h)}, left ${lxh(d.left_lx_h)}`;
  $('live-dose').textContent = text;
}

function showProgress(p, state = $('live').dataset.state) {
  live.progress = p;
  $('live-progress').max = Math.max(1, p.frames_total);
  $('live-progress').value = p.frames_done;
  let text = `${p.frames_done} of ${p.frames_total} frames`;
  if (FINAL.includes(state)) {
    // Nothing runs: the counts are the whole story.
  } else if (p.reconstructing) text += ` · reconstructing${stageText(p.stage)}`;
  else if (p.eta_s != null && p.frames_done < p.frames_total) text += ` · about ${seconds(p.eta_s)} left`;
  $('live-counts').textContent = text;
}

function stageText(stage) {
  if (!stage) return '';
  if (stage.stage === 'fit') return `: fit ${Math.floor((100 * stage.done) / Math.max(1, stage.total))} %`;
  if (stage.stage === 'svd') return `: SVD ${Math.floor((100 * stage.done) / Math.max(1, stage.total))} %`;
  return `: ${stage.stage.replace('-', ' ')}`;
}

async function watch(id) {
  if (live.id === id) return;
  if (live.abort) live.abort.abort();
  live.id = id;
  live.abort = new AbortController();
  $('live-id').textContent = id;
  $('live-log').replaceChildren();
  $('live-frame').hidden = true;
  $('live-frame-caption').textContent = 'No frame yet';
  const signal = live.abort.signal;
  try {
    for await (const { event, data } of events(`/sessions/${id}/events`, signal)) {
      if (event === 'state') {
        showState(data.session);
        log(`state: ${data.session.state}${data.session.message ? ` (${data.session.message})` : ''}`);
        if (FINAL.includes(data.session.state)) refreshSessions();
      } else if (event === 'progress') {
        showProgress(data.progress);
      } else if (event === 'dose') {
        showDose(data.dose);
      } else if (event === 'reconstruction') {
        const p = { ...live.progress, reconstructing: true, stage: data };
        showProgress(p);
      } else if (event === 'frame') {
        const pass = data.stack_index == null ? 'white board: frame' : 'frame';
        log(`${pass} ${data.frame + 1} of ${data.of}${data.saturated_fraction > 0 ? `, ${(100 * data.saturated_fraction).toFixed(2)} % saturated` : ''}`);
        if (data.stack_index != null) {
          const index = data.stack_index;
          setImage($('live-frame'), `/sessions/${id}/frames/${index}`)
            .then(() => { $('live-frame-caption').textContent = `Frame ${index} of the stack`; })
            .catch(() => {});
        }
      } else if (event === 'warning') {
        log(data.message, 'warning');
      }
    }
  } catch (e) {
    if (!signal.aborted) log(`event stream: ${e.message}`, 'warning');
  }
}

// ---- the relighting viewer -----------------------------------------------------

let viewer = null;
let viewing = null;

async function openViewer(session) {
  $('viewer-panel').hidden = false;
  $('viewer-problem').textContent = '';
  $('viewer-title').textContent = `${session.plan.artwork.accession_number} ${session.plan.artwork.title}`;
  try {
    viewer = viewer || new Viewer($('viewer-canvas'), $('viewer-light'));
    const model = parseModel(await (await api(`/sessions/${session.id}/model`)).arrayBuffer());
    viewing = { session, header: model.header };
    viewer.show(model);
    buildModes(model.header.modes);
    for (const b of $('viewer-maps').children) {
      b.disabled = (b.dataset.map === 'f0' || b.dataset.map === 'roughness') && !model.header.specular;
    }
    showMap('relit');
    $('viewer-panel').dataset.ready = 'true';
    $('viewer-panel').scrollIntoView();
  } catch (e) {
    $('viewer-problem').textContent = e.message;
  }
}

// The modes' names and their parameters' labels on the page (the daemon's header gives
// each parameter's range and default).
const MODE_LABELS = {
  plain: 'Fitted model',
  specular: 'Specular enhancement',
  'diffuse-gain': 'Diffuse gain',
  unsharp: 'Normal unsharp masking',
  raking: 'Raking light',
};
const PARAM_LABELS = {
  kd: 'Diffuse colour', ks: 'Specularity', exponent: 'Highlight exponent', gain: 'Gain',
  radius: 'Radius (px)', elevation: 'Elevation (°)',
};
// Raking's azimuth is the light's, set by dragging: no field of its own.
const DRAGGED = ['azimuth'];

// The mode selector and, for the mode chosen, a field per parameter.
function buildModes(modes) {
  const select = $('viewer-mode');
  const chosen = select.value || 'plain';
  select.replaceChildren(...modes.map((m) => element('option', { value: m.name }, MODE_LABELS[m.name] || m.name)));
  select.value = modes.some((m) => m.name === chosen) ? chosen : 'plain';
  viewing.modes = modes;
  showParams();
}

function showParams() {
  const mode = viewing.modes.find((m) => m.name === $('viewer-mode').value);
  const fields = mode.params.filter((p) => !DRAGGED.includes(p.name)).map((p) => element('label', { title: p.what },
    `${PARAM_LABELS[p.name] || p.name} `,
    element('input', {
      type: 'number', name: p.name, min: p.min, max: p.max, value: p.default,
      step: p.max - p.min > 20 ? 1 : 0.05, required: true,
    })));
  $('viewer-params').replaceChildren(...fields);
  applyMode();
}

// Render in the chosen mode with the fields' values; a value out of its range is
// marked and not taken.
function applyMode() {
  if (!viewer || !viewing) return;
  const mode = viewing.modes.find((m) => m.name === $('viewer-mode').value);
  const params = {};
  for (const p of mode.params) {
    if (DRAGGED.includes(p.name)) continue;
    const input = $('viewer-params').querySelector(`input[name="${p.name}"]`);
    const value = Number(input.value);
    if (input.value === '' || !Number.isFinite(value) || value < p.min || value > p.max) {
      $('viewer-problem').textContent = `${PARAM_LABELS[p.name] || p.name}: give a value from ${p.min} to ${p.max}`;
      return;
    }
    params[p.name] = value;
  }
  $('viewer-problem').textContent = '';
  viewer.setMode(mode.name, params);
}

$('viewer-mode').addEventListener('change', () => viewing && showParams());
$('viewer-params').addEventListener('input', applyMode);

function showMap(name) {
  for (const b of $('viewer-maps').children) b.classList.toggle('on', b.dataset.map === name);
  const relit = name === 'relit';
  $('viewer-canvas').hidden = !relit;
  $('viewer-light').hidden = !relit;
  $('viewer-map').hidden = relit;
  if (!relit) {
    setImage($('viewer-map'), `/sessions/${viewing.session.id}/maps/${name}.png`)
      .catch((e) => { $('viewer-problem').textContent = e.message; });
  }
}

$('viewer-maps').addEventListener('click', (e) => {
  if (e.target.dataset.map && viewing) showMap(e.target.dataset.map);
});
$('viewer-exposure').addEventListener('input', (e) => viewer && viewer.setExposure(Number(e.target.value)));
$('viewer-close').addEventListener('click', () => { $('viewer-panel').hidden = true; });
$('viewer-canvas').addEventListener('light', (e) => {
  const { azimuthDeg, zenithDeg, light, mode } = e.detail;
  const shown = mode === 'plain' ? '' : `${MODE_LABELS[mode] || mode}. `;
  $('viewer-readout').textContent = `${shown}Light: azimuth ${azimuthDeg.toFixed(0)}°, zenith ${zenithDeg.toFixed(0)}°, at (${light.map((v) => v.toFixed(3)).join(', ')}) m. Drag on the image to move it.`;
});

// For tests and the console: the viewer, the session it shows, and the API.
window.reflectd = { get viewer() { return viewer; }, get viewing() { return viewing; }, api };

// ---- start ---------------------------------------------------------------------

const token = $('token');
token.value = localStorage.getItem('reflectd-token') || '';
token.addEventListener('change', () => {
  if (token.value) localStorage.setItem('reflectd-token', token.value.trim());
  else localStorage.removeItem('reflectd-token');
  refreshSessions();
});

followRig();
refreshSessions();
setInterval(refreshSessions, 2000);
