// The event log (docs/api.md §9): events from the WebSocket as they happen, and the ones missed
// while disconnected from GET /api/events?since= (the client backfills and de-duplicates).
// Kept in id order even when a backfill lands after newer live events; newest shown first.
// Each event is one short sentence (its kind's words, numbers rounded); the event as the
// service sent it is one click away, in the sentence's <details>.

import { h, fmt, vec, isNum } from './ui.js';

const MAX_SHOWN = 500;
const MAX_KEPT = 2000;
// Kinds that mean something went wrong, and kinds a pilot should notice.
const BAD = new Set(['command_failed', 'law_error', 'task_failed', 'stall', 'graph_split', 'safety_breach']);
const WARN = new Set(['stale', 'holding', 'thrust_clamped', 'landing', 'disarmed', 'saturated']);
const BASE_KEYS = new Set(['id', 't_s', 'vehicle', 'kind']);
const SEVERITY = ['emergency', 'alert', 'critical', 'error', 'warning', 'notice', 'info', 'debug'];

const s1 = (x) => fmt(x, 1);
const s2 = (x) => fmt(x, 2);
const shortCmd = (c) => String(c ?? '').replace(/^MAV_CMD_/, '');
const shortResult = (r) => String(r ?? '').replace(/^MAV_RESULT_/, '');

/** The reference as a few words: "hold", "constant [1.00, 0.00, -0.50] m/s", "sinusoid". */
export function describeReference(r) {
  if (!r || !r.kind) return '—';
  if (r.kind === 'constant' && Array.isArray(r.velocity_mps)) return `constant ${vec(r.velocity_mps, 2)} m/s`;
  if (r.kind === 'paper_sinusoid') return 'the paper’s sinusoid';
  if (r.kind === 'sinusoid' && Array.isArray(r.amplitude_mps)) return `sinusoid, amplitude ${vec(r.amplitude_mps, 2)} m/s`;
  return r.kind.replace(/_/g, ' ');
}

// One sentence per kind, from the event's own fields; a kind not listed here is shown by its
// name and its fields.
const SENTENCES = {
  connected: () => 'link up: first heartbeat',
  ready: () => 'ready: position and attitude received',
  mode_changed: (e) => `PX4 mode ${e.mode}`,
  command_result: (e) => `${shortCmd(e.command)}: ${shortResult(e.result)}`,
  command_failed: (e) => `${shortCmd(e.command)} failed: ${e.reason}`,
  engaged: () => 'engaged: flying in the formation law',
  stale: (e) => `telemetry stale (${isNum(e.age_s) ? `${s2(e.age_s)} s old` : 'old'}): out of the law`,
  back: () => 'telemetry back',
  thrust_clamped: (e) => `thrust clamped: ${s1(e.thrust_n)} N asked, T_max ${s1(e.thrust_max_n)} N`,
  graph_split: (e) => `graph split into ${e.components}`,
  graph_joined: () => 'graph connected again',
  holding: (e) => `holding (${String(e.cause ?? '?').replace(/_/g, ' ')}): ${e.reason}`,
  saturated: (e) => (e.what === 'disturbance'
    ? `disturbance estimate at its limit (${s2(e.value)} of ${s2(e.limit)} m/s²) — ${e.advice}`
    : `${e.what} at its limit (${s1(e.value)} of ${s1(e.limit)} ${e.what === 'thrust' ? 'N' : ''}) — ${e.advice}`),
  safety_breach: (e) => `safety guard: ${String(e.rule ?? '').replace(/_/g, ' ')} — ${e.detail}; ${e.action === 'land' ? 'landing it' : 'holding it'}`,
  landing: () => 'landing',
  landed: () => 'landed',
  disarmed: () => 'disarmed',
  law_error: (e) => `law error: ${e.reason}`,
  status_text: (e) => `says (${SEVERITY[e.severity] ?? `severity ${e.severity}`}): ${e.text}`,
  reference_changed: (e) => `reference → ${describeReference(e.reference)} over ${s1(e.duration_s)} s`,
  formation_changed: (e) => `formation change over ${s1(e.duration_s)} s` +
    (e.offsets_m && typeof e.offsets_m === 'object' ? ` (${Object.keys(e.offsets_m).length} offsets)` : ''),
  gains_changed: () => 'gains changed',
  transition_done: (e) => (e.what === 'reference' ? 'reference blend done' : e.what === 'formation' ? 'formation change done' : `${e.what} transition done`),
  stall: (e) => `control tick held up: ${isNum(e.interval_s) ? `${fmt(e.interval_s * 1e3, 0)} ms` : '?'} between ticks`,
  task_failed: (e) => `task ${e.task} failed: ${e.reason}`,
  info: (e) => String(e.text ?? ''),
};

function fields(e) {
  return Object.entries(e)
    .filter(([k]) => !BASE_KEYS.has(k))
    .map(([k, v]) => `${k}=${typeof v === 'object' && v !== null ? JSON.stringify(v) : v}`)
    .join(' ');
}

/** The event as a short sentence (without the vehicle's name: the log shows it beside). */
export function sentence(e) {
  const f = SENTENCES[e.kind];
  if (f) {
    try { return f(e); } catch { /* a field of another shape: fall back to the raw fields */ }
  }
  const rest = fields(e);
  return `${String(e.kind ?? 'event').replace(/_/g, ' ')}${rest ? `: ${rest}` : ''}`;
}

export class EventLog {
  constructor(list, counter) {
    this.list = list;
    this.counter = counter;
    this.events = []; // sorted by id
  }

  add(e) {
    const level = BAD.has(e.kind) ? 'bad' : WARN.has(e.kind) ? 'warn' : '';
    const item = h('li', { class: `ev ${level}`, dataset: { id: e.id, kind: e.kind, testid: 'event' } },
      h('span', { class: 't' }, typeof e.t_s === 'number' ? e.t_s.toFixed(1) : '—'),
      h('span', { class: 'who' }, e.vehicle || 'formation'),
      h('details', { class: 'what' },
        h('summary', { class: 'sentence', dataset: { testid: 'event-sentence' }, title: e.kind }, sentence(e)),
        h('pre', { class: 'raw', dataset: { testid: 'event-json' } }, JSON.stringify(e, null, 1))));
    // Usually the newest: goes on top. A backfilled older one goes to its place by id.
    const last = this.events.length ? this.events[this.events.length - 1].id : -Infinity;
    if (e.id > last) {
      this.events.push(e);
      this.list.prepend(item);
    } else {
      const i = this.events.findIndex((x) => x.id > e.id);
      this.events.splice(i, 0, e);
      // DOM is newest first: the element of the first newer event's predecessor position.
      const newer = this.list.querySelector(`li[data-id="${this.events[i + 1].id}"]`);
      if (newer) newer.after(item); else this.list.append(item);
    }
    if (this.events.length > MAX_KEPT) this.events.splice(0, this.events.length - MAX_KEPT);
    while (this.list.childElementCount > MAX_SHOWN) this.list.lastElementChild.remove();
    this.counter.textContent = `${this.events.length} events, last #${this.events[this.events.length - 1].id}`;
  }
}
