// The dashboard's wiring: one GcsClient (api.js) feeds every view; this file connects them,
// keeps the header (connection, clock, formation error) up to date, handles the token form and
// the tabs, and publishes the state for tests on window.gcsDashboard:
//
//   ready          true once the first snapshot has been drawn
//   connection     'connecting' | 'open' | 'retrying' (the WebSocket)
//   hello          the WebSocket's hello (version, vehicles, ws_rate_hz)
//   snapshot       the latest snapshot, as the service sent it (docs/api.md §3)
//   snapshots      how many snapshots were received
//   series         [t, value] pairs over the plots' window: formationError, velocityError[name],
//                  thrustNorm[name], rateSp[name] ([t, [p, q, r]]), disturbanceFraction[name], t
//   plotData       what each uPlot chart was last given ({ferr, verr, thrust, rates, dhat}: x first)
//   history        null until GET /api/history answered, then {samples (put in the plots),
//                  from_s, to_s} or {error}
//   events         the events shown, oldest first
//   lastFormationAnswer  the last accepted PUT /api/formation answer ({answer, request})
//   lastCancelAnswer     the last accepted POST /api/transition/cancel answer
//   scene          { ok, software (WebGL without a GPU: fewer, cheaper frames), frames,
//                  vehicles: [names drawn] }
//   mode           'live' or 'replay' (GET /api/health), null until it answered
//   replay         in a replay, the last GET/PUT /api/replay answer ({playing, speed, t_s,
//                  duration_s, dir, ...}); seek(t_s) moves the cursor as the slider does

import { GcsClient } from './api.js';
import { SceneView } from './scene.js';
import { Plots, SeriesStore } from './plots.js';
import { FleetPanel } from './fleet.js';
import { FormationControls, ReferenceControls, GainControls } from './controls.js';
import { EventLog } from './eventlog.js';
import { ReplayBar } from './replay.js';
import { assignColours } from './palette.js';
import { fmt, sig, vec, isNum } from './ui.js';
import { WINDOW_S } from './plots.js';

const $ = (id) => document.getElementById(id);

const client = new GcsClient();
const store = new SeriesStore();
const scene = new SceneView($('scene'));
const plots = new Plots({
  ferr: $('plot-ferr'), verr: $('plot-verr'), thrust: $('plot-thrust'), rates: $('plot-rates'), ratesSelect: $('rates-vehicle'),
  dhat: $('plot-dhat'), dhatNote: $('dhat-note'),
}, store);
const fleet = new FleetPanel(client, { body: $('fleet-body'), result: $('command-result'), fleetButtons: document.querySelectorAll('[data-fleet-action]') });
const eventLog = new EventLog($('event-log'), $('event-count'));

const dash = {
  ready: false,
  connection: client.state,
  hello: null,
  snapshot: null,
  snapshots: 0,
  series: store.view(),
  get plotData() { return plots.data(); },
  history: null,
  get events() { return eventLog.events.slice(); },
  lastFormationAnswer: null,
  lastCancelAnswer: null,
  get scene() { return { ok: scene.ok, software: scene.software, frames: scene.frames, vehicles: [...scene.vehicles.keys()] }; },
  mode: null,
  get replay() { return replayBar.state; },
  seek(t_s) { return replayBar.seek(t_s); },
};
window.gcsDashboard = dash;

const formation = new FormationControls(client, {
  form: $('tab-formation'), presets: $('presets'), spacing: $('preset-spacing'), transition: $('formation-transition'),
  force: $('formation-force'), source: $('formation-source'), body: $('offset-body'), revert: $('formation-revert'),
  progress: $('formation-progress'), cancelHold: $('formation-cancel-hold'), cancelRevert: $('formation-cancel-revert'),
  result: $('formation-result'),
}, (answer, request) => { dash.lastFormationAnswer = { answer, request }; }, (answer) => { dash.lastCancelAnswer = answer; });
const reference = new ReferenceControls(client, {
  form: $('tab-reference'), kind: $('reference-kind'), transition: $('reference-transition'), fields: $('reference-fields'),
  progress: $('reference-progress'), cancelHold: $('reference-cancel-hold'), cancelRevert: $('reference-cancel-revert'),
  info: $('reference-info'), result: $('reference-result'),
}, (answer) => { dash.lastCancelAnswer = answer; });
// A seek jumps the clock: the plots and trails start again from the history before the cursor.
const replayBar = new ReplayBar(client, {
  bar: $('replay-bar'), play: $('replay-play'), speed: $('replay-speed'), slider: $('replay-slider'),
  time: $('replay-time'), source: $('replay-source'), result: $('replay-result'),
}, (state) => { store.reset(); scene.clearTrails(); plots.redrawSoon(); loadHistory(state.t_s); formation.load(); reference.load(); });
const gains = new GainControls(client, { form: $('tab-gains'), fields: $('gain-fields'), report: $('gain-report'), reload: $('gains-reload'), result: $('gains-result') });

// ---- vehicles and snapshots ----------------------------------------------------------------

let vehicleNames = [];
function setVehicles(names) {
  if (names.join() === vehicleNames.join()) return;
  vehicleNames = [...names];
  assignColours(names);
  store.setVehicles(names);
  plots.setVehicles(names);
}

function onSnapshot(snap) {
  if (!snap || !Array.isArray(snap.vehicles)) return;
  setVehicles(snap.vehicles.map((v) => v.name));
  dash.snapshot = snap;
  dash.snapshots++;
  if (store.push(snap)) plots.redrawSoon();
  scene.update(snap);
  fleet.update(snap);
  formation.update(snap);
  reference.update(snap);
  header(snap);
  replayBar.update(snap);
  if (!dash.ready) {
    // "Drawn": after the frame that shows it (the scene renders in the next animation frame).
    requestAnimationFrame(() => requestAnimationFrame(() => { dash.ready = true; document.body.dataset.ready = 'true'; }));
  }
}

function refDescription(r) {
  if (!r || !r.kind) return '—';
  if (r.kind === 'constant' && Array.isArray(r.velocity_mps)) return `constant ${vec(r.velocity_mps, 1)}`;
  return r.kind;
}

function header(s) {
  $('hdr-t').textContent = isNum(s.t_s) ? `${fmt(s.t_s, 1)} s` : '—';
  $('hdr-tlaw').textContent = isNum(s.t_law_s) ? `${fmt(s.t_law_s, 1)} s` : '—';
  $('hdr-rate').textContent = isNum(s.rate_hz) ? `${fmt(s.rate_hz, 0)} Hz` : '—';
  const fe = $('hdr-ferr');
  fe.textContent = isNum(s.formation_error_m) ? `${sig(s.formation_error_m, 3)} m` : '—';
  fe.dataset.level = !isNum(s.formation_error_m) ? '' : s.formation_error_m < 0.05 ? 'good' : s.formation_error_m < 0.5 ? 'warn' : 'bad';
  $('hdr-vd').textContent = vec(s.v_d_mps, 2);
  const tr = s.reference_transition;
  $('hdr-ref').textContent = refDescription(s.reference) + (tr && isNum(tr.progress) ? ` (blending ${Math.round(tr.progress * 100)} %)` : '');
  const st = s.stats || {};
  $('hdr-stats').textContent = isNum(st.compute_p99_ms) ? `${sig(st.compute_p99_ms, 2)} ms, jitter ${sig(st.jitter_p99_ms, 2)} ms` : '—';
}

// ---- the client's events ---------------------------------------------------------------------

let openedBefore = false;
const STATE_TEXT = { connecting: 'connecting…', open: 'live', retrying: 'reconnecting' };
// How an open connection is named when the service is not the one flying the fleet.
const MODE_TEXT = { replay: 'replay', station: 'live · station' };

client.addEventListener('state', ({ detail }) => {
  dash.connection = detail.state;
  const el = $('connection');
  el.dataset.state = detail.state;
  el.textContent = detail.state === 'retrying' && detail.retryInS !== null
    ? `disconnected — retry in ${detail.retryInS.toFixed(1)} s${client.polling ? ' (polling state)' : ''}` : (detail.state === 'open' && MODE_TEXT[dash.mode] || STATE_TEXT[detail.state] || detail.state);
  if (detail.state === 'open') {
    if (openedBefore) loadForms(); // a reconnect: the service may have changed, or restarted, meanwhile
    openedBefore = true;
  }
});

client.addEventListener('hello', ({ detail }) => {
  dash.hello = detail;
  if (detail && Array.isArray(detail.vehicles)) setVehicles(detail.vehicles);
});

client.addEventListener('snapshot', ({ detail }) => onSnapshot(detail));

// Live events also tell when a form's GET is out of date (someone else changed it, or a blend
// ended). Old ones from a backfill do not: the forms are reloaded on (re)connecting anyway.
const RELOAD_ON = {
  formation_changed: () => formation.load(),
  reference_changed: () => reference.load(),
  gains_changed: () => gains.load(),
  transition_done: (e) => (e.what === 'reference' ? reference : formation).load(),
};
client.addEventListener('event', ({ detail }) => {
  eventLog.add(detail);
  const live = client.state === 'open' && detail.t_s >= (dash.snapshot?.t_s ?? 0) - 2;
  if (live && RELOAD_ON[detail.kind]) RELOAD_ON[detail.kind](detail);
});

client.addEventListener('auth-required', () => showTokenForm(client.token ? 'The token was refused. Paste the right one:' : null));

function loadForms() {
  formation.load();
  reference.load();
  gains.load();
}

// ---- token ---------------------------------------------------------------------------------

function showTokenForm(message) {
  const f = $('token-form');
  if (message) f.querySelector('label').textContent = message;
  f.hidden = false;
  $('token-input').focus();
}

$('token-button').addEventListener('click', () => { $('token-form').hidden ? showTokenForm() : ($('token-form').hidden = true); });
$('token-form').addEventListener('submit', (ev) => {
  ev.preventDefault();
  client.token = $('token-input').value.trim();
  $('token-input').value = '';
  $('token-form').hidden = true;
  $('token-button').classList.toggle('set', !!client.token);
  // Refused without the token, the first snapshot and the forms were never loaded; their
  // "refused 401" notes are out of date.
  for (const el of document.querySelectorAll('[data-state=refused][data-status="401"]')) {
    el.replaceChildren();
    el.classList.remove('refused');
    el.dataset.state = '';
    delete el.dataset.status;
    delete el.dataset.field;
  }
  client.get('api/state').then((snap) => { onSnapshot(snap); return loadHistory(snap && snap.t_s); })
    .catch(() => { /* the socket's state says why */ });
  loadForms();
});
$('token-clear').addEventListener('click', () => { client.token = ''; $('token-button').classList.remove('set'); });
$('token-close').addEventListener('click', () => { $('token-form').hidden = true; });
$('token-button').classList.toggle('set', !!client.token);

// ---- view toggles and tabs --------------------------------------------------------------------

$('view-top').addEventListener('change', (e) => scene.setTopDown(e.target.checked));
$('view-follow').addEventListener('change', (e) => { scene.follow = e.target.checked; });
$('view-trails').addEventListener('change', (e) => scene.setTrails(e.target.checked));
$('view-desired').addEventListener('change', (e) => scene.setDesired(e.target.checked));
$('view-reset').addEventListener('click', () => scene.resetView());

for (const tab of document.querySelectorAll('[data-tab]')) {
  tab.addEventListener('click', () => {
    for (const t of document.querySelectorAll('[data-tab]')) {
      t.classList.toggle('active', t === tab);
      t.setAttribute('aria-selected', String(t === tab));
      $(`tab-${t.dataset.tab}`).hidden = t !== tab;
    }
  });
}

// ---- start -----------------------------------------------------------------------------------

/** The flight so far into the plots: the history's samples of the plots' window before the
 *  newest snapshot, put in front of whatever live snapshots came meanwhile. */
async function loadHistory(nowS) {
  try {
    const since = isNum(nowS) ? Math.max(0, nowS - WINDOW_S) : null;
    const page = await client.get(since === null ? 'api/history' : `api/history?since_s=${since}`);
    const samples = store.fill(page);
    dash.history = { samples, from_s: page.t_s[0] ?? null, to_s: page.t_s[page.t_s.length - 1] ?? null };
    if (samples) plots.redrawSoon();
  } catch (e) {
    dash.history = { error: e.message };
  }
}

// One snapshot and the forms over HTTP first, so the page shows the fleet before the socket is
// up (a service with a token refuses them until one is given: the token form then opens); then
// the flight so far.
client.get('api/state').then((snap) => { onSnapshot(snap); return loadHistory(snap && snap.t_s); })
  .catch(() => { /* the socket's state says why */ });
loadForms();
client.connect();
client.get('api/health').then((health) => {
  dash.mode = health && (health.mode === 'replay' || health.mode === 'station') ? health.mode : 'live';
  document.body.dataset.service = dash.mode;
  if (client.state === 'open' && MODE_TEXT[dash.mode]) $('connection').textContent = MODE_TEXT[dash.mode];
  if (dash.mode === 'station') {
    // The agents fly the fleet; this service is their station (docs/api.md §12).
    $('connection').title = 'the station of a decentralised fleet: every vehicle flies its own law in its gcs agent';
    fleet.setStation();
    return null;
  }
  if (dash.mode !== 'replay') return null;
  return replayBar.start();
}).catch(() => { /* the socket's state says why */ });
