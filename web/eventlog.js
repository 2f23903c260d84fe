// The event log (docs/api.md §9): events from the WebSocket as they happen, and the ones missed
// while disconnected from GET /api/events?since= (the client backfills and de-duplicates).
// Kept in id order even when a backfill lands after newer live events; newest shown first.

import { h } from './ui.js';

const MAX_SHOWN = 500;
const MAX_KEPT = 2000;
// Kinds that mean something went wrong, and kinds a pilot should notice.
const BAD = new Set(['command_failed', 'law_error', 'task_failed', 'stall', 'graph_split']);
const WARN = new Set(['stale', 'holding', 'thrust_clamped', 'landing', 'disarmed']);
const BASE_KEYS = new Set(['id', 't_s', 'vehicle', 'kind']);

function details(e) {
  return Object.entries(e)
    .filter(([k]) => !BASE_KEYS.has(k))
    .map(([k, v]) => `${k}=${typeof v === 'object' && v !== null ? JSON.stringify(v) : v}`)
    .join(' ');
}

export class EventLog {
  constructor(list, counter) {
    this.list = list;
    this.counter = counter;
    this.events = []; // sorted by id
  }

  add(e) {
    const item = h('li', { class: `ev ${BAD.has(e.kind) ? 'bad' : WARN.has(e.kind) ? 'warn' : ''}`, dataset: { id: e.id, kind: e.kind, testid: 'event' } },
      h('span', { class: 't' }, typeof e.t_s === 'number' ? e.t_s.toFixed(1) : '—'),
      h('span', { class: 'who' }, e.vehicle || 'formation'),
      h('span', { class: 'kind' }, e.kind),
      h('span', { class: 'details' }, details(e)));
    // Usually the newest: goes on top. A backfilled older one goes to its place by id.
    const last = this.events.length ? this.events[this.events.length - 1].id : -Infinity;
    if (e.id > last) {
      this.events.push(e);
      this.list.prepend(item);
    } else {
      let i = this.events.findIndex((x) => x.id > e.id);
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
