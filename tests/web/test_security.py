"""The API's guards (docs/api.md §2) as a browser meets them, against the real service
(`gcs demo --api`):

- a token with `+ / =` in it, pasted into the dashboard, works for its HTTP requests and for the
  live view (the WebSocket's `?token=`, percent-encoded by the page, decoded by the service),
  rather than the page falling back to polling;
- a page on another origin of this machine cannot command the fleet: its no-preflight fetch, its
  form POST and its WebSocket reach the service and are refused;
- a page whose own name was rebound to the service's address (DNS rebinding) is refused too,
  though to the browser its requests are same-origin.

What the service answered is read from the browser's own network events (Playwright), and what
the fleet did from the API afterwards.
"""

import http.server
import json
import threading
import time
import urllib.error
import urllib.request

TOKEN = "ab+c/d="
VIEWPORT = {"width": 1440, "height": 900}


def get_json(url: str, token: str | None = None):
    req = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"} if token else {})
    with urllib.request.urlopen(req, timeout=5) as r:
        return json.loads(r.read().decode())


def status_of(url: str, token: str | None = None) -> int:
    try:
        get_json(url, token)
        return 200
    except urllib.error.HTTPError as e:
        return e.code


def dash(page, expr: str):
    return page.evaluate(f"() => {{ const d = window.gcsDashboard; return {expr}; }}")


def wait_until(what: str, fn, timeout_s: float, poll_s: float = 0.25):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = fn()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def wait_all_flying(base: str, token: str | None = None, timeout_s: float = 60.0):
    def flying():
        h = get_json(base + "api/health")
        if h["flying"] != h["vehicles"]:
            return None
        vs = get_json(base + "api/vehicles", token)
        return all(v["phase"] == "flying" for v in vs)

    wait_until("every vehicle flying", flying, timeout_s)


def test_a_token_with_plus_slash_equals_works_for_http_and_the_live_view(start_dashboard, browser):
    base = start_dashboard("--api-token", TOKEN)
    assert status_of(base + "api/state") == 401, "the service does not require its token"
    assert status_of(base + "api/state", TOKEN) == 200

    page = browser.new_page(viewport=VIEWPORT)
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    sockets = []  # [url, frames received]
    page.on("websocket", lambda ws: (sockets.append([ws.url, 0]),
                                     ws.on("framereceived", lambda _f, s=sockets[-1]: s.__setitem__(1, s[1] + 1))))
    page.goto(base)

    # Without the token the page is refused (HTTP and the socket) and asks for it.
    page.wait_for_selector("[data-testid=token-form]", state="visible", timeout=20_000)
    assert dash(page, "d.connection") != "open"
    assert dash(page, "d.snapshot") is None, "a snapshot was served without the token"

    page.fill("[data-testid=token-input]", TOKEN)
    page.click("[data-testid=token-save]")
    page.wait_for_function("() => window.gcsDashboard.connection === 'open' && window.gcsDashboard.hello !== null",
                           timeout=20_000)
    # The live view, not the 1 Hz polling: snapshots at ws_rate_hz (20 Hz).
    n0 = dash(page, "d.snapshots")
    time.sleep(2.0)
    n1 = dash(page, "d.snapshots")
    assert n1 - n0 >= 20, f"{n1 - n0} snapshots in 2 s: the live view is not running"
    assert page.inner_text("[data-testid=connection-state]") == "live"
    live = [s for s in sockets if s[1] > 0]
    assert live, f"no WebSocket received anything: {sockets}"
    assert all("token=ab%2Bc%2Fd%3D" in s[0] for s in live), f"the token is not sent percent-encoded: {live}"
    # The forms loaded once the token was given: no "refused 401" left on the page.
    page.wait_for_function("() => document.querySelectorAll('[data-status=\"401\"]').length === 0", timeout=10_000)

    # HTTP with the token: hold uav4 from the fleet table, then resume it.
    wait_all_flying(base, TOKEN)
    result = "[data-testid=command-result]"
    for action, phase in (("hold", "holding"), ("resume", None)):
        page.evaluate(f"() => {{ document.querySelector('{result}').dataset.state = ''; }}")
        page.click(f"[data-testid=vehicle-{action}-uav4]")
        page.wait_for_function(f"() => ['ok', 'refused'].includes(document.querySelector('{result}').dataset.state)",
                               timeout=15_000)
        text = page.inner_text(result)
        assert page.get_attribute(result, "data-state") == "ok", f"{action} refused: {text}"
        if phase:
            assert phase in text, text
    assert not errors, f"errors in the page: {errors}"


def serve_page(html: str) -> tuple[http.server.ThreadingHTTPServer, int]:
    """A web server on 127.0.0.1 (another origin of this machine) serving `html` at /."""

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 - the stdlib's name
            body = html.encode()
            self.send_response(200)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, server.server_address[1]


# What a hostile page can do without a preflight: a no-cors fetch with a text/plain body, a form
# POST, a WebSocket. `TARGET` is replaced by the service's origin.
HOSTILE = """<!doctype html><html><body>
<iframe name="sink"></iframe>
<form id="f" method="POST" action="TARGET/api/vehicles/uav4/land" enctype="text/plain" target="sink">
  <input name='{"x":' value='1}'></form>
<script>
window.outcome = {};
(async () => {
  try {
    await fetch('TARGET/api/fleet/hold', {method: 'POST', mode: 'no-cors',
                headers: {'Content-Type': 'text/plain'}, body: '{}'});
    outcome.fetch = 'sent';
  } catch (e) { outcome.fetch = 'error: ' + e; }
  document.getElementById('f').submit();
  const ws = new WebSocket('TARGET'.replace('http', 'ws') + '/api/ws');
  ws.onopen = () => { outcome.ws = 'open'; };
  ws.onmessage = () => { outcome.wsMessages = (outcome.wsMessages || 0) + 1; };
  ws.onclose = (e) => { outcome.ws = outcome.ws || ('closed ' + e.code); };
})();
</script></body></html>"""


def events_since(base: str, since: int) -> list:
    return get_json(base + f"api/events?since={since}")["events"]


def test_a_page_on_another_origin_cannot_command_the_fleet(start_dashboard, browser):
    base = start_dashboard()
    target = base.rstrip("/")
    wait_all_flying(base)
    since = get_json(base + "api/events?tail=1")["last_id"]

    server, port = serve_page(HOSTILE.replace("TARGET", target))
    try:
        page = browser.new_page(viewport=VIEWPORT)
        answers = {}  # path -> status, as the browser's network saw them
        page.on("response", lambda r: answers.__setitem__(r.url.removeprefix(target), r.status)
                if r.url.startswith(target) else None)
        sockets = []
        page.on("websocket", lambda ws: sockets.append(ws))
        page.goto(f"http://127.0.0.1:{port}/")
        wait_until("the hostile page's requests answered", lambda: dash_outcome(page).get("ws") and
                   "/api/fleet/hold" in answers and "/api/vehicles/uav4/land" in answers, 15)
        outcome = dash_outcome(page)
    finally:
        server.shutdown()
        server.server_close()

    # They reached the service, which refused them.
    assert answers["/api/fleet/hold"] == 403, answers
    assert answers["/api/vehicles/uav4/land"] == 403, answers
    assert outcome["ws"] != "open" and not outcome.get("wsMessages"), outcome
    assert sockets, "the page opened no WebSocket"
    # Nothing happened to the fleet.
    vs = get_json(base + "api/vehicles")
    assert all(v["phase"] == "flying" for v in vs), [(v["name"], v["phase"]) for v in vs]
    kinds = {e["kind"] for e in events_since(base, since)}
    assert not kinds & {"holding", "landing"}, kinds

    # The dashboard itself, from the service's own address, still commands it.
    page = browser.new_page(viewport=VIEWPORT)
    page.goto(base)
    page.wait_for_function("() => window.gcsDashboard.connection === 'open'", timeout=20_000)
    page.click("[data-testid=vehicle-hold-uav4]")
    result = "[data-testid=command-result]"
    page.wait_for_function(f"() => ['ok', 'refused'].includes(document.querySelector('{result}').dataset.state)",
                           timeout=15_000)
    assert page.get_attribute(result, "data-state") == "ok", page.inner_text(result)
    assert get_json(base + "api/vehicles/uav4")["phase"] == "holding"


def dash_outcome(page) -> dict:
    try:
        return page.evaluate("() => window.outcome || {}")
    except Exception:  # noqa: BLE001 - the page may be navigating
        return {}


def test_a_rebound_name_is_refused_though_same_origin_to_the_browser(start_dashboard, launch_browser):
    """DNS rebinding: the attacker's page is served as http://evil.test:PORT/, and then the
    name resolves to 127.0.0.1 (chromium's host resolver rule stands in for the attacker's DNS),
    so the page's requests go to the service, same-origin to the browser."""
    base = start_dashboard()
    port = int(base.rstrip("/").rsplit(":", 1)[1])
    wait_all_flying(base)
    since = get_json(base + "api/events?tail=1")["last_id"]
    evil = f"http://evil.test:{port}"
    attack = """<!doctype html><script>
    window.outcome = {};
    (async () => {
      for (const [method, path, body] of [['POST', '/api/fleet/hold', '{}'], ['PUT', '/api/gains', '{"k_d": 4.5}'],
                                          ['GET', '/api/state', null]]) {
        try {
          const r = await fetch(path, {method, body, headers: body ? {'Content-Type': 'application/json'} : {}});
          outcome[method + ' ' + path] = {status: r.status, body: await r.text()};
        } catch (e) { outcome[method + ' ' + path] = {error: String(e)}; }
      }
      outcome.done = true;
    })();
    </script>"""
    # Chromium's own guard against public pages reaching local addresses (Private/Local
    # Network Access) would stop these requests before the service sees them; other browsers
    # lack it, so it is switched off to test the service's own refusal.
    b = launch_browser("--host-resolver-rules=MAP evil.test 127.0.0.1",
                       "--disable-features=BlockInsecurePrivateNetworkRequests,PrivateNetworkAccessSendPreflights,"
                       "PrivateNetworkAccessRespectPreflightResults,LocalNetworkAccessChecks")
    page = b.new_page(viewport=VIEWPORT)
    # The service itself under the rebound name: refused.
    r = page.goto(evil + "/")
    assert r.status == 403, f"the dashboard was served as {evil}: {r.status}"
    # The attacker's page (served before the rebinding), then its requests.
    page.route(evil + "/attack", lambda route: route.fulfill(status=200, content_type="text/html", body=attack))
    page.goto(evil + "/attack")
    wait_until("the attack page's requests", lambda: dash_outcome(page).get("done"), 15)
    outcome = dash_outcome(page)
    for what in ("POST /api/fleet/hold", "PUT /api/gains", "GET /api/state"):
        got = outcome[what]
        assert got.get("status") == 403, f"{what}: {got}"
        assert json.loads(got["body"])["error"]["field"] == "host", f"{what}: {got}"
    vs = get_json(base + "api/vehicles")
    assert all(v["phase"] == "flying" for v in vs), [(v["name"], v["phase"]) for v in vs]
    assert get_json(base + "api/gains")["gains"]["k_d"] != 4.5
    kinds = {e["kind"] for e in events_since(base, since)}
    assert not kinds & {"holding", "gains_changed"}, kinds
