// The live plots (uPlot) over a sliding window of the service's time t_s: the formation error,
// each vehicle's velocity error, normalised thrust with the clamp at 1, commanded body rates,
// and each vehicle's disturbance estimate as a fraction of its limit (1: saturated).
//
// The samples live in one columnar store (what uPlot draws, and what window.gcsDashboard.series
// shows to tests); charts are redrawn at most ~8 times a second whatever the snapshot rate, so
// a 20 Hz stream costs little CPU on the machine that also runs the control loop. A page opened
// mid-flight fills the store from GET /api/history (5 Hz samples) before the live snapshots.

import uPlot from './vendor/uplot-1.6.32/dist/uPlot.esm.js';
import { colourOf } from './palette.js';

export const WINDOW_S = 60;
const REDRAW_MS = 125;
const PLOT_H = 130;
const AXIS = { stroke: '#9aa7b8', grid: { stroke: 'rgba(255,255,255,0.07)', width: 1 }, ticks: { stroke: 'rgba(255,255,255,0.12)', width: 1 } };
const RATE_DASH = [[], [6, 4], [2, 3]]; // p solid, q dashed, r dotted
const num = (x) => (typeof x === 'number' && Number.isFinite(x) ? x : null);

/** The sliding window of samples, one column per plotted quantity. */
export class SeriesStore {
  constructor(windowS = WINDOW_S) {
    this.windowS = windowS;
    this.names = [];
    this.reset();
  }

  reset() {
    this.t = [];
    this.ferr = [];
    this.verr = {};
    this.thrust = {};
    this.rates = {}; // name → [p[], q[], r[]]
    this.dfrac = {};
    for (const n of this.names) this._addColumns(n);
    this.lastSeq = null;
  }

  setVehicles(names) {
    this.names = [...names];
    this.reset();
  }

  _addColumns(n) {
    this.verr[n] = [];
    this.thrust[n] = [];
    this.rates[n] = [[], [], []];
    this.dfrac[n] = [];
  }

  /** Every column, each vehicle's in name order (all of one length). */
  _columns() {
    const cols = [this.t, this.ferr];
    for (const n of this.names) cols.push(this.verr[n], this.thrust[n], ...this.rates[n], this.dfrac[n]);
    return cols;
  }

  /** Puts the samples of a GET /api/history answer (docs/api.md §4) that are older than the
   *  store's first before it, within the window of the newest; returns how many. */
  fill(page) {
    if (!page || !Array.isArray(page.t_s)) return 0;
    const first = this.t.length ? this.t[0] : Infinity;
    const newest = this.t.length ? this.t[this.t.length - 1] : page.t_s[page.t_s.length - 1];
    const idx = [];
    page.t_s.forEach((t, i) => { if (num(t) !== null && t < first && t >= newest - this.windowS) idx.push(i); });
    if (!idx.length) return 0;
    const byName = new Map((page.vehicles || []).map((v) => [v.name, v]));
    const pick = (col) => idx.map((i) => (Array.isArray(col) ? num(col[i]) : null));
    const pickAxis = (col, a) => idx.map((i) => (Array.isArray(col) && Array.isArray(col[i]) ? num(col[i][a]) : null));
    const head = [idx.map((i) => page.t_s[i]), pick(page.formation_error_m)];
    for (const n of this.names) {
      const v = byName.get(n) || {};
      head.push(pick(v.v_err_mps), pick(v.thrust_norm), ...[0, 1, 2].map((a) => pickAxis(v.rate_sp_radps, a)), pick(v.disturbance_fraction));
    }
    this._columns().forEach((c, k) => c.unshift(...head[k]));
    return idx.length;
  }

  /** Appends one snapshot; returns false when it was not new. */
  push(snap) {
    const t = num(snap.t_s);
    if (t === null || snap.seq === this.lastSeq) return false;
    const last = this.t.length ? this.t[this.t.length - 1] : null;
    if (last !== null && t <= last) {
      if (t < last - 1) this.reset(); // the service restarted: its clock began again
      else return false;
    }
    this.lastSeq = snap.seq;
    const byName = new Map((snap.vehicles || []).map((v) => [v.name, v]));
    this.t.push(t);
    this.ferr.push(num(snap.formation_error_m));
    for (const n of this.names) {
      const v = byName.get(n) || {};
      this.verr[n].push(num(v.v_err_mps));
      this.thrust[n].push(num(v.thrust_norm));
      const r = Array.isArray(v.rate_sp_radps) ? v.rate_sp_radps : [];
      for (let a = 0; a < 3; a++) this.rates[n][a].push(num(r[a]));
      this.dfrac[n].push(num(v.disturbance_fraction));
    }
    // Drop what fell out of the window (all columns by the same count).
    let drop = 0;
    while (drop < this.t.length && this.t[drop] < t - this.windowS) drop++;
    if (drop) for (const c of this._columns()) c.splice(0, drop);
    return true;
  }

  pairs(col) { return this.t.map((t, i) => [t, col[i]]); }

  /** The test hook: [t, value] pairs per quantity. */
  view() {
    const store = this;
    const perVehicle = (cols) => Object.fromEntries(store.names.map((n) => [n, store.pairs(cols[n])]));
    return {
      get t() { return store.t.slice(); },
      get formationError() { return store.pairs(store.ferr); },
      get velocityError() { return perVehicle(store.verr); },
      get thrustNorm() { return perVehicle(store.thrust); },
      get disturbanceFraction() { return perVehicle(store.dfrac); },
      get rateSp() {
        return Object.fromEntries(store.names.map((n) => [n, store.t.map((t, i) => [t, store.rates[n].map((c) => c[i])])]));
      },
    };
  }
}

const positive = (col) => col.map((v) => (v !== null && v > 0 ? v : null)); // for log scales

/** y-axis width from its longest label, so that "-0.001" is not cut to "0.001". */
function axisSize(u, values, axisIdx, cycleNum) {
  const axis = u.axes[axisIdx];
  if (cycleNum > 1) return axis._size;
  let size = axis.ticks.size + axis.gap;
  const longest = (values || []).reduce((acc, v) => (v && v.length > acc.length ? v : acc), '');
  if (longest) {
    u.ctx.font = axis.font[0];
    size += u.ctx.measureText(longest).width / (window.devicePixelRatio || 1);
  }
  return Math.ceil(Math.max(size, 36));
}

/** Linear tick labels with as many decimals as the tick step needs (uPlot's default shows
 *  "-0" for steps below its precision). */
function linearValues(u, splits, axisIdx, space, incr) {
  if (!(incr > 0)) return splits.map(String);
  if (incr < 1e-3) return splits.map((v) => (v === 0 ? '0' : v.toExponential(1)));
  let digits = 0; // the fewest that show the step exactly: 0.25 → 2, 0.5 → 1, 5 → 0
  while (digits < 6 && Math.abs(incr * 10 ** digits - Math.round(incr * 10 ** digits)) > 1e-6) digits++;
  return splits.map((v) => (Math.abs(v) < incr / 2 ? '0' : v.toFixed(digits)));
}

// Log axes: label and grid the decades only (uPlot's minor splits would crowd a 130 px plot).
const isDecade = (v) => v > 0 && Math.abs(Math.log10(v) - Math.round(Math.log10(v))) < 1e-9;
// At most ~4 labelled decades: over a wide range every 2nd or 3rd (a 130 px plot has room for 4).
function decades(u, splits) {
  const ds = splits.filter(isDecade);
  const step = Math.max(1, Math.ceil(ds.length / 4));
  return splits.map((v) => (isDecade(v) && Math.round(Math.log10(v)) % step === 0 ? v : null));
}
const LOG_AXIS = {
  filter: decades,
  grid: { ...AXIS.grid, filter: decades },
  ticks: { ...AXIS.ticks, filter: decades },
  values: (u, splits) => splits.map((v) => (v == null ? '' : v >= 1 ? String(v) : v >= 1e-3 ? String(+v.toPrecision(1)) : v.toExponential(0))),
};

/** uPlot hook: a dashed red line at y = `at` (the thrust clamp), drawn over the series. */
function limitLine(at) {
  return (u) => {
    const y = Math.round(u.valToPos(at, 'y', true)) + 0.5;
    const ctx = u.ctx;
    ctx.save();
    ctx.strokeStyle = '#ff5d5d';
    ctx.lineWidth = 1;
    ctx.setLineDash([5, 5]);
    ctx.beginPath();
    ctx.moveTo(u.bbox.left, y);
    ctx.lineTo(u.bbox.left + u.bbox.width, y);
    ctx.stroke();
    ctx.restore();
  };
}

function chart(el, { series, scaleY, legend = true, hooks = {} }) {
  const opts = {
    hooks,
    width: Math.max(200, el.clientWidth),
    height: PLOT_H,
    pxAlign: false,
    cursor: { drag: { x: false, y: false } },
    legend: { show: legend, live: true },
    scales: {
      // Always the last WINDOW_S seconds, also while the window is still filling up.
      x: { time: false, range: (u, min, max) => [Math.max(0, max - WINDOW_S), Math.max(max, WINDOW_S)] },
      y: scaleY,
    },
    axes: [
      { ...AXIS, size: 28, values: (u, vals) => vals.map((v) => `${v}s`) },
      { ...AXIS, space: 18, size: axisSize, values: linearValues, ...(scaleY.distr === 3 ? LOG_AXIS : {}) },
    ],
    series: [{ label: 't', value: (u, v) => (v == null ? '—' : `${v.toFixed(1)} s`) }, ...series],
  };
  const u = new uPlot(opts, [[]].concat(series.map(() => [])), el);
  new ResizeObserver(() => u.setSize({ width: Math.max(200, el.clientWidth), height: PLOT_H })).observe(el);
  return u;
}

const fmt = (digits) => (u, v) => (v == null ? '—' : v.toFixed(digits));
const fmtSmall = (u, v) => (v == null ? '—' : v < 0.01 ? v.toExponential(1) : v.toFixed(3));

export class Plots {
  constructor(els, store) {
    this.els = els; // { ferr, verr, thrust, rates, dhat, ratesSelect, dhatNote }
    this.store = store;
    this.charts = null;
    this.ratesFilter = '*';
    this._dirty = false;
    this._timer = null;
    els.ratesSelect.addEventListener('change', () => { this.ratesFilter = els.ratesSelect.value; this._applyRatesFilter(); });
  }

  /** (Re)builds the charts for these vehicles: the series count is fixed per chart. */
  setVehicles(names) {
    if (this.charts) for (const c of Object.values(this.charts)) c.destroy();
    for (const el of [this.els.ferr, this.els.verr, this.els.thrust, this.els.rates, this.els.dhat]) el.replaceChildren();
    const perVehicle = (extra = {}) => names.map((n) => ({ label: n, stroke: colourOf(n), width: 1.5, ...extra }));
    // Log scales where the quantities converge exponentially: 10 m and 1 mm both readable.
    this.charts = {
      ferr: chart(this.els.ferr, {
        series: [{ label: 'max over edges', stroke: '#e0e6f0', width: 1.8, value: fmtSmall }],
        scaleY: { distr: 3, log: 10 },
      }),
      verr: chart(this.els.verr, { series: perVehicle({ value: fmtSmall }), scaleY: { distr: 3, log: 10 } }),
      thrust: chart(this.els.thrust, {
        series: perVehicle({ value: fmt(3) }),
        scaleY: { range: [0, 1.1] },
        hooks: { draw: [limitLine(1)] },
      }),
      rates: chart(this.els.rates, {
        series: names.flatMap((n) => ['p', 'q', 'r'].map((ax, a) => ({ label: `${n} ${ax}`, stroke: colourOf(n), width: 1.2, dash: RATE_DASH[a], value: fmt(3) }))),
        scaleY: { auto: true },
        legend: false,
      }),
      dhat: chart(this.els.dhat, {
        series: perVehicle({ value: fmt(2) }),
        scaleY: { range: [0, 1.1] },
        hooks: { draw: [limitLine(1)] },
      }),
    };
    this.names = [...names];
    const sel = this.els.ratesSelect;
    sel.replaceChildren(new Option('all vehicles', '*'), ...names.map((n) => new Option(n, n)));
    sel.value = names.includes(this.ratesFilter) ? this.ratesFilter : '*';
    this.ratesFilter = sel.value;
    this._applyRatesFilter();
    this.redrawSoon();
  }

  /** The test hook: what each chart was last given (uPlot's own data: x first). */
  data() {
    return Object.fromEntries(Object.entries(this.charts || {}).map(([k, u]) => [k, u.data.map((c) => Array.from(c))]));
  }

  _applyRatesFilter() {
    if (!this.charts) return;
    this.names.forEach((n, i) => {
      for (let a = 0; a < 3; a++) this.charts.rates.setSeries(1 + i * 3 + a, { show: this.ratesFilter === '*' || this.ratesFilter === n });
    });
  }

  redrawSoon() {
    if (this._timer) { this._dirty = true; return; }
    this._draw();
    this._timer = setTimeout(() => {
      this._timer = null;
      if (this._dirty) { this._dirty = false; this.redrawSoon(); }
    }, REDRAW_MS);
  }

  _draw() {
    if (!this.charts) return;
    // Copies: the store's columns grow and shift between draws, and uPlot must keep what it
    // drew (its x and y columns of one length) until the next draw.
    const s = this.store, t = s.t.slice();
    const copy = (col) => col.slice();
    this.charts.ferr.setData([t, positive(s.ferr)]);
    this.charts.verr.setData([t, ...this.names.map((n) => positive(s.verr[n]))]);
    this.charts.thrust.setData([t, ...this.names.map((n) => copy(s.thrust[n]))]);
    this.charts.rates.setData([t, ...this.names.flatMap((n) => s.rates[n].map(copy))]);
    this.charts.dhat.setData([t, ...this.names.map((n) => copy(s.dfrac[n]))]);
    if (this.els.dhatNote) {
      const any = this.names.some((n) => s.dfrac[n].some((x) => x !== null));
      this.els.dhatNote.hidden = any || !t.length;
    }
    // Without a cursor over it, a legend shows the latest values rather than dashes.
    for (const u of Object.values(this.charts)) if (u.cursor.left == null || u.cursor.left < 0) u.setLegend({ idx: t.length - 1 });
  }
}
