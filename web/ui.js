// Small DOM helpers shared by the panels: building elements, number formatting, and the one
// way every answer or refusal of the service is shown (status, field, reason), so that no
// refusal is ever swallowed or shown differently in different panels.

import { ApiError } from './api.js';

/** h('td', {class: 'x', dataset: {testid: 'y'}}, 'text', child) */
export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === 'class') el.className = v;
    else if (k === 'dataset') Object.assign(el.dataset, v);
    else if (k.startsWith('on')) el.addEventListener(k.slice(2), v);
    else if (k in el && typeof v !== 'string') el[k] = v;
    else el.setAttribute(k, v === true ? '' : v);
  }
  for (const c of children.flat()) if (c !== null && c !== undefined) el.append(c instanceof Node ? c : String(c));
  return el;
}

export const isNum = (x) => typeof x === 'number' && Number.isFinite(x);

/** A number for people: `null` (the service's NaN/∞) as an em dash. */
export function fmt(x, digits = 2) {
  if (!isNum(x)) return '—';
  const s = x.toFixed(digits);
  return /^-0(\.0*)?$/.test(s) ? s.slice(1) : s; // "-0.00" of a tiny negative is just 0
}

/** Significant digits, for report numbers that span decades. */
export function sig(x, n = 4) {
  if (!isNum(x)) return x === null ? '—' : String(x);
  if (x === 0) return '0';
  const a = Math.abs(x);
  return a >= 1e5 || a < 1e-3 ? x.toExponential(n - 1) : String(Number(x.toPrecision(n)));
}

/** A number as a form shows it: at most `digits` decimals, no float noise (2.828, not
 *  2.8284271247461903; 0, not 3.03e-16). */
export function shown(x, digits = 3) {
  if (!isNum(x)) return '';
  const r = +x.toFixed(digits);
  return String(Object.is(r, -0) ? 0 : r);
}

export const vec = (v, digits = 2) => (Array.isArray(v) ? `[${v.map((x) => fmt(x, digits)).join(', ')}]` : '—');

/** A value that was not sent: the field and why (a limit the service publishes, a cell that
 *  is not a number). Shown like a refusal, with `data-state="invalid"`. */
export class InputError extends Error {
  constructor(field, reason) {
    super(`${field}: ${reason}`);
    this.field = field;
    this.reason = reason;
  }
}

/** Shows an answer (ok) or a refusal (ApiError) in a panel's result line. */
export function showResult(el, outcome, okText = '') {
  el.replaceChildren();
  el.classList.remove('ok', 'refused');
  el.dataset.state = '';
  if (outcome instanceof Error) {
    const e = outcome;
    el.classList.add('refused');
    el.dataset.state = 'refused';
    if (e instanceof ApiError) {
      el.dataset.status = String(e.status);
      el.dataset.field = e.field || '';
      el.append(
        h('span', { class: 'status' }, e.status ? `refused ${e.status}` : 'failed'),
        e.field ? h('code', { class: 'field', dataset: { testid: 'refusal-field' } }, e.field) : '',
        h('span', { class: 'reason', dataset: { testid: 'refusal-reason' } }, e.reason),
      );
    } else if (e instanceof InputError) {
      el.dataset.state = 'invalid';
      el.dataset.field = e.field;
      el.append(
        h('span', { class: 'status' }, 'not sent'),
        h('code', { class: 'field', dataset: { testid: 'refusal-field' } }, e.field),
        h('span', { class: 'reason', dataset: { testid: 'refusal-reason' } }, e.reason),
      );
    } else {
      el.append(h('span', { class: 'status' }, 'error'), h('span', { class: 'reason' }, e.message));
    }
  } else {
    el.classList.add('ok');
    el.dataset.state = 'ok';
    el.append(okText);
  }
  el.title = new Date().toLocaleTimeString();
}

/** A button that disables itself while its request runs (no double submissions). */
export async function busy(button, fn) {
  if (button) button.disabled = true;
  try { return await fn(); } finally { if (button) button.disabled = false; }
}
