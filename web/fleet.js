// The fleet panel: one row per vehicle (link badge, phase with why it holds, PX4 mode,
// altitude, velocity error, thrust, disturbance estimate, per-vehicle hold/resume/land; while it
// saturates, a warning badge on the vehicle and the service's words in a line beneath its row) and the fleet-wide start/hold/resume/land buttons, with each
// command's per-vehicle results (COMMAND_ACK) or its refusal shown below the table.

import { colourOf } from './palette.js';
import { h, fmt, vec, isNum, showResult, busy } from './ui.js';

const LINK_TEXT = { ok: 'ok', stale: 'stale', lost: 'lost', waiting: 'waiting' };
// Why a vehicle holds (the snapshot's `hold`), and who brings it back (docs/api.md §3).
const HOLD_TEXT = {
  operator: ['operator', 'held by the operator: back when resumed'],
  pilot: ['pilot', 'left OFFBOARD by a decision not ours (RC, another ground station, its failsafe): back only when resumed'],
  lone: ['no neighbour', 'no neighbour in the law: back by itself once one flies'],
  law_error: ['law error', 'the law failed for it: back by itself after a back-off'],
  safety: ['safety', 'taken out by the safety guard: back only when resumed'],
};

// What a station of a decentralised fleet cannot do (GET /api/health `mode: station`, docs/api.md
// §12): the service refuses these with the same words; the buttons say so before a click.
export const STATION_VEHICLE_TEXT = "decentralised fleet: each vehicle's gcs agent holds its own link; use the fleet's hold, resume and land";
export const STATION_START_TEXT = 'decentralised fleet: every gcs agent starts its vehicle by itself';

export class FleetPanel {
  constructor(client, { body, result, fleetButtons }) {
    this.client = client;
    this.body = body;
    this.result = result;
    this.rows = new Map();
    this.station = false;
    this.fleetButtons = [...fleetButtons];
    for (const b of fleetButtons) {
      b.addEventListener('click', () => this.command(`api/fleet/${b.dataset.fleetAction}`, b.dataset.fleetAction, b));
    }
  }

  _row(name) {
    let r = this.rows.get(name);
    if (r) return r;
    const cell = () => h('td');
    r = {
      badge: h('span', { class: 'badge', dataset: { testid: `link-badge-${name}`, state: 'waiting' } }, 'waiting'),
      phase: h('span', { dataset: { testid: `phase-${name}` } }, '—'),
      mode: h('span', { class: 'mode', dataset: { testid: `mode-${name}` } }, ''),
      alt: cell(), verr: cell(), thrust: cell(),
      hold: h('span', { class: 'hold', dataset: { testid: `hold-${name}` }, hidden: true }),
      flag: h('span', { class: 'warn-flag', hidden: true, title: 'saturated: see the line below' }, '⚠'),
      warning: h('span', { class: 'warn-badge', dataset: { testid: `saturated-${name}` }, role: 'status' }),
      dfrac: h('span', { class: 'dfrac', dataset: { testid: `dhat-fraction-${name}` } }, '—'),
      dvec: h('span', { class: 'dvec', dataset: { testid: `dhat-${name}` } }, ''),
    };
    const btn = (action, cls) => h('button', {
      type: 'button', class: `small ${cls || ''}`, dataset: { testid: `vehicle-${action}-${name}` },
      onclick: (ev) => this.command(`api/vehicles/${encodeURIComponent(name)}/${action}`, `${name} ${action}`, ev.currentTarget),
    }, action);
    r.buttons = [btn('hold'), btn('resume'), btn('land', 'danger')];
    for (const b of r.buttons) this._stationButton(b, STATION_VEHICLE_TEXT);
    r.tr = h('tr', { dataset: { testid: `vehicle-row-${name}`, vehicle: name } },
      h('td', { class: 'name-cell' }, h('span', { class: 'swatch', style: `background:${colourOf(name)}` }), name, r.flag),
      h('td', {}, r.badge), h('td', { class: 'phase-cell' }, r.phase, r.hold, r.mode), r.alt, r.verr, r.thrust,
      h('td', { class: 'dhat-cell' }, r.dfrac, r.dvec),
      h('td', { class: 'actions' }, ...r.buttons));
    r.warnRow = h('tr', { class: 'warning-row', hidden: true, dataset: { testid: `warning-row-${name}` } },
      h('td', { colspan: 8 }, r.warning));
    this.body.append(r.tr, r.warnRow);
    this.rows.set(name, r);
    return r;
  }

  // The service is a decentralised fleet's station: per-vehicle commands and the fleet's start
  // are not its to give (the rows made later are made so too).
  setStation() {
    this.station = true;
    for (const r of this.rows.values()) for (const b of r.buttons) this._stationButton(b, STATION_VEHICLE_TEXT);
    for (const b of this.fleetButtons) if (b.dataset.fleetAction === 'start') this._stationButton(b, STATION_START_TEXT);
  }

  _stationButton(b, why) {
    if (!this.station) return;
    b.disabled = true;
    b.title = why;
    b.dataset.station = 'refused';
  }

  update(snap) {
    for (const v of snap.vehicles || []) {
      const r = this._row(v.name);
      const link = LINK_TEXT[v.link] ? v.link : 'waiting';
      if (r.badge.dataset.state !== link) {
        r.badge.dataset.state = link;
        r.badge.textContent = LINK_TEXT[link];
      }
      r.badge.title = isNum(v.telemetry_age_s) ? `telemetry ${fmt(v.telemetry_age_s, 3)} s old, ${v.frames_received ?? 0} frames` : 'no telemetry yet';
      r.phase.textContent = v.phase || '—';
      r.phase.className = `phase phase-${v.phase}`;
      r.mode.textContent = v.mode ? `${v.mode}${v.armed ? '' : ' · disarmed'}` : '';
      r.alt.textContent = Array.isArray(v.p_m) && isNum(v.p_m[2]) ? fmt(-v.p_m[2], 1) : '—';
      r.verr.textContent = isNum(v.v_err_mps) ? fmt(v.v_err_mps, 3) : '—';
      r.thrust.textContent = isNum(v.thrust_norm) ? fmt(v.thrust_norm, 2) : '—';
      r.thrust.classList.toggle('clamped', !!v.clamped);
      r.thrust.title = `${isNum(v.thrust_n) ? fmt(v.thrust_n, 1) + ' N' : ''}${v.thrust_clamps ? `, clamped ${v.thrust_clamps}×` : ''}`;
      r.tr.classList.toggle('out-of-law', !v.in_law);
      const [holdText, holdWhy] = (v.phase === 'holding' && v.hold && (HOLD_TEXT[v.hold] || [v.hold, v.hold])) || [];
      r.hold.hidden = !holdText;
      r.hold.textContent = holdText ? ` (${holdText})` : '';
      r.hold.title = holdWhy || '';
      r.hold.dataset.cause = v.phase === 'holding' && v.hold ? v.hold : '';
      // The estimate: its share of the limit, and the vector (NED, m/s²) beneath.
      const frac = isNum(v.disturbance_fraction) ? v.disturbance_fraction : null;
      r.dfrac.textContent = frac === null ? '—' : `${Math.round(frac * 100)} %`;
      r.dfrac.classList.toggle('at-limit', frac !== null && frac >= 0.999);
      r.dvec.textContent = Array.isArray(v.disturbance_mps2) ? vec(v.disturbance_mps2, 1) : '';
      r.dvec.title = Array.isArray(v.disturbance_mps2) ? `sat(d̂) = ${vec(v.disturbance_mps2, 3)} m/s², NED` : '';
      // The service's warning while a saturation lasts (the `saturated` event has the advice).
      const warn = typeof v.saturated === 'string' && v.saturated ? v.saturated : null;
      r.warnRow.hidden = !warn;
      r.flag.hidden = !warn;
      r.warning.textContent = warn ? `⚠ ${v.name}: ${warn}` : '';
      r.warning.title = warn ? 'the saturated event in the log says what to change' : '';
      r.tr.classList.toggle('saturated', !!warn);
    }
  }

  async command(path, what, button) {
    await busy(button, async () => {
      try {
        const ans = await this.client.post(path);
        showResult(this.result, null, describe(what, ans));
        this.result.classList.toggle('partial', !allOk(ans));
      } catch (e) {
        showResult(this.result, e);
        // A 502 may still carry the per-vehicle results: show them after the reason.
        if (e.body && (e.body.vehicles || e.body.results)) this.result.append(h('div', {}, describe(what, e.body)));
      }
    });
  }
}

function allOk(ans) {
  if (!ans) return true;
  if (Array.isArray(ans.vehicles)) return ans.vehicles.every((v) => v.ok !== false);
  return ans.ok !== false;
}

function acks(results) {
  return (results || []).map((r) => `${(r.command || '').replace(/^MAV_CMD_/, '')} ${(r.result || '').replace(/^MAV_RESULT_/, '')}`).join(', ');
}

/** One line per vehicle: ✓/✗, the phase it is in now, the acks or the reason. */
function describe(what, ans) {
  if (!ans) return `${what}: done`;
  const one = (v) => `${v.ok === false ? '✗' : '✓'} ${v.vehicle}${v.phase ? ` → ${v.phase}` : ''}${v.reason ? `: ${v.reason}` : ''}${v.results && v.results.length ? ` (${acks(v.results)})` : ''}`;
  if (Array.isArray(ans.vehicles)) return `${ans.action || what}: ${ans.vehicles.length ? ans.vehicles.map(one).join('; ') : 'no vehicle it applies to'}`;
  return `${ans.action || what}: ${one(ans)}`;
}
