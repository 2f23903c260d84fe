// The gcs API client (docs/api.md): JSON over HTTP for reads and changes, one WebSocket for the
// live snapshots and events. Nothing here touches the DOM: the client reports through events
// ('state', 'hello', 'snapshot', 'event', 'auth-required') and thrown ApiErrors.
//
// URLs are relative to the page, so the dashboard keeps working if the service is put behind a
// reverse proxy under a path prefix.

const TOKEN_KEY = 'gcs.apiToken';

/** A refused or failed request: the status and, from the error body, the field and the reason. */
export class ApiError extends Error {
  constructor(status, field, reason, body = null) {
    super(`${status}${field ? ` ${field}` : ''}: ${reason}`);
    this.status = status;
    this.field = field;
    this.reason = reason;
    this.body = body; // the whole JSON body when there was one (commands put results there)
  }
}

export class GcsClient extends EventTarget {
  constructor(base = new URL('.', location.href)) {
    super();
    this.base = base;
    this.ws = null;
    this.state = 'connecting'; // connecting | open | retrying
    this.retryDelayS = 0;
    this.failedOpens = 0; // WebSocket attempts in a row that never opened (a missing token looks like this)
    this.maxEventId = 0; // highest event id delivered: where a backfill starts after a reconnect
    this.seenEvents = new Set(); // ids delivered, so a backfill racing the socket shows none twice
    this.lastMessageAt = 0;
    this._retryTimer = null;
    this._watchdog = null;
    this._pollTimer = null;
    this.polling = false; // true while snapshots come from GET /api/state instead of the socket
    this.refused = false; // the last request was refused for want of the token: stop polling until a new one
  }

  // ---- token -----------------------------------------------------------------------------

  get token() { return sessionStorage.getItem(TOKEN_KEY) || ''; }

  set token(value) {
    if (value) sessionStorage.setItem(TOKEN_KEY, value);
    else sessionStorage.removeItem(TOKEN_KEY);
    this.refused = false;
    // A new token should be tried at once, not after the current back-off.
    this.reconnectNow();
  }

  // ---- HTTP ------------------------------------------------------------------------------

  /** fetch + JSON; throws ApiError with the service's field and reason when it refuses. */
  async request(method, path, body = undefined) {
    const headers = { Accept: 'application/json' };
    if (body !== undefined) headers['Content-Type'] = 'application/json';
    // With a token configured every API route but /api/health needs it (docs/api.md §2).
    if (this.token) headers.Authorization = `Bearer ${this.token}`;
    let resp;
    try {
      resp = await fetch(new URL(path, this.base), {
        method, headers, body: body === undefined ? undefined : JSON.stringify(body), cache: 'no-store',
      });
    } catch (e) {
      throw new ApiError(0, null, `service unreachable (${e.message})`);
    }
    const text = await resp.text();
    let json = null;
    try { json = text ? JSON.parse(text) : null; } catch { /* not JSON: reported below */ }
    if (resp.status === 401) {
      this.refused = true;
      this.dispatchEvent(new CustomEvent('auth-required'));
    }
    if (!resp.ok) {
      const err = json && json.error;
      throw new ApiError(
        (err && err.status) || resp.status,
        (err && err.field) || null,
        (err && err.reason) || text.trim() || resp.statusText || 'request failed',
        json,
      );
    }
    if (json === null && text) throw new ApiError(resp.status, null, 'answer is not JSON');
    return json;
  }

  get(path) { return this.request('GET', path); }
  put(path, body) { return this.request('PUT', path, body); }
  post(path, body = {}) { return this.request('POST', path, body); }

  /** Events after `maxEventId`, a page at a time until a page is not full (`last_id` is the
   *  page's last id, the `since` of the next page). */
  async backfillEvents() {
    const limit = 500;
    let since = this.maxEventId;
    for (let page = 0; page < 100; page++) {
      const ans = await this.get(`api/events?since=${since}&limit=${limit}`);
      const events = (ans && ans.events) || [];
      events.forEach((e) => this._deliverEvent(e));
      if (events.length < limit) return;
      since = Math.max(since, ans.last_id ?? events[events.length - 1].id);
    }
  }

  _deliverEvent(e) {
    if (!e || typeof e.id !== 'number' || this.seenEvents.has(e.id)) return;
    this.seenEvents.add(e.id);
    if (this.seenEvents.size > 20000) {
      // Ids only grow: forgetting the oldest half cannot let a duplicate through in practice.
      const keep = [...this.seenEvents].sort((a, b) => a - b).slice(-10000);
      this.seenEvents = new Set(keep);
    }
    this.maxEventId = Math.max(this.maxEventId, e.id);
    this.dispatchEvent(new CustomEvent('event', { detail: e }));
  }

  // ---- WebSocket -------------------------------------------------------------------------

  /** Opens the socket and keeps it open: reconnects with a capped back-off whenever it drops. */
  connect() {
    clearTimeout(this._retryTimer);
    const url = new URL('api/ws', this.base);
    url.protocol = url.protocol === 'https:' ? 'wss:' : 'ws:';
    // Browsers cannot set headers on a WebSocket: the contract accepts ?token= for that,
    // percent-encoded (URLSearchParams turns `+ / =` into %2B %2F %3D; the service decodes it).
    if (this.token) url.searchParams.set('token', this.token);
    this._setState('connecting');
    let ws;
    try {
      ws = new WebSocket(url);
    } catch (e) {
      this._scheduleRetry();
      return;
    }
    this.ws = ws;
    let opened = false;
    ws.onopen = () => {
      opened = true;
      this.failedOpens = 0;
      this.retryDelayS = 0;
      this.lastMessageAt = performance.now();
      this._setState('open');
      // Whatever happened while we were away: events since the last one we showed.
      this.backfillEvents().catch((e) => console.warn('event backfill failed', e));
      clearInterval(this._watchdog);
      // Snapshots come at ws_rate_hz (20 Hz by default): 3 s of silence is a dead link that
      // the browser has not noticed yet (e.g. a laptop that slept): drop it and reconnect.
      this._watchdog = setInterval(() => {
        if (performance.now() - this.lastMessageAt > 3000) ws.close();
      }, 1000);
    };
    ws.onmessage = (m) => {
      this.lastMessageAt = performance.now();
      let msg;
      try { msg = JSON.parse(m.data); } catch { return; }
      if (!msg || typeof msg !== 'object') return;
      if (msg.type === 'snapshot') this.dispatchEvent(new CustomEvent('snapshot', { detail: msg.data }));
      else if (msg.type === 'event') this._deliverEvent(msg.data);
      else if (msg.type === 'hello') this.dispatchEvent(new CustomEvent('hello', { detail: msg.data }));
      // The socket fell behind the service's events; the missed ones follow from its history.
      else if (msg.type === 'lagged') this.dispatchEvent(new CustomEvent('lagged', { detail: msg.data }));
    };
    ws.onclose = () => {
      if (this.ws !== ws) return; // an old socket closing after reconnectNow()
      clearInterval(this._watchdog);
      this.ws = null;
      if (!opened) {
        this.failedOpens++;
        // A refused upgrade is indistinguishable from a down service in the browser; if the
        // service answers HTTP, a missing or wrong token is the likely reason.
        if (this.failedOpens >= 2) this._probeAuth();
      }
      this._scheduleRetry();
    };
    ws.onerror = () => { /* onclose follows and handles it */ };
  }

  reconnectNow() {
    const old = this.ws;
    this.ws = null;
    clearInterval(this._watchdog);
    if (old) old.close();
    this.retryDelayS = 0;
    this.connect();
  }

  async _probeAuth() {
    try {
      await this.get('api/health');
      this.dispatchEvent(new CustomEvent('auth-required', { detail: { from: 'websocket' } }));
    } catch { /* the service is down: retrying is all we can do */ }
  }

  _scheduleRetry() {
    // 0.5 s, 1, 2, 4, then every 5 s, with jitter so that many tabs do not reconnect in step.
    this.retryDelayS = Math.min(5, this.retryDelayS ? this.retryDelayS * 2 : 0.5);
    const delay = this.retryDelayS * (0.8 + 0.4 * Math.random());
    this._setState('retrying', delay);
    this._retryTimer = setTimeout(() => this.connect(), delay * 1000);
  }

  /** While the socket is down, GET /api/state once a second, so that a viewer behind a proxy
   *  that drops WebSockets still sees the fleet. Not while the token is missing or wrong: every
   *  poll would be refused (and would count against the service's rate limit). */
  _pollWhileDown(state) {
    if (state === 'open') {
      clearInterval(this._pollTimer);
      this._pollTimer = null;
      this.polling = false;
      return;
    }
    if (this._pollTimer) return;
    this._pollTimer = setInterval(async () => {
      if (this.state === 'open' || this.refused) return;
      try {
        const snap = await this.get('api/state');
        this.polling = true;
        this.dispatchEvent(new CustomEvent('snapshot', { detail: snap }));
      } catch {
        this.polling = false;
      }
    }, 1000);
  }

  _setState(state, retryInS = null) {
    this.state = state;
    this._pollWhileDown(state);
    this.dispatchEvent(new CustomEvent('state', { detail: { state, retryInS, failedOpens: this.failedOpens } }));
  }
}
