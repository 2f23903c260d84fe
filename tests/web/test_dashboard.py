"""The dashboard in a browser against the real service (`gcs demo --api`): it shows the four
vehicles with green link badges, follows the paper's square until it has converged, then the
formation is switched to `line` from the UI, and the page's own state shows the vehicles moving
into a line while the plotted formation error (measured against the moving offsets) stays small.

Everything is read from what the page holds (window.gcsDashboard, the DOM), i.e. what a person
looking at it would see; a screenshot is saved to out/test-artifacts/dashboard.png.
"""

import json
import math
import re
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

# The tests on `shared_dashboard` take the fleet as the one before left them: scripts/test-all
# spreads tests over pytest-xdist workers (--dist loadgroup), and this keeps the module's tests on
# one worker, in file order.
pytestmark = pytest.mark.xdist_group("test_dashboard")

ARTIFACTS = Path(__file__).resolve().parents[2] / "out" / "test-artifacts"  # git-ignored (/out/)

# The paper scenario starts ~7.5 m out of formation; the error is ~0.01 m after ~20 s of flight
# (tests/gcs/test_gcs_formation.py). 90 s covers start-up and a loaded machine.
CONVERGED_M = 0.05
CONVERGED_HOLD_S = 1.0
CONVERGE_BUDGET_S = 90.0
# During the change to the line the law is fed the moving offsets: the error against them stays
# small throughout.
TRANSITION_BOUND_M = 0.1
# At the end: every vehicle within this of the line through the two outermost ones, and of its
# slot (centroid + offset − mean offset).
LINE_TOLERANCE_M = 0.15
# web/scene.js: the 3-D view's frame rate cap without a GPU.
SOFTWARE_FPS = 10
# The plots' window (web/plots.js WINDOW_S) and the service's history rate (docs/api.md §4).
PLOT_WINDOW_S = 60.0
HISTORY_HZ = 5.0


def dash(page, expr: str):
    return page.evaluate(f"() => {{ const d = window.gcsDashboard; return {expr}; }}")


def wait_for(page, what: str, expr: str, timeout_s: float, poll_s: float = 0.25):
    """Polls a JS expression over window.gcsDashboard (`d`) until truthy; fails with `what`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = dash(page, expr)
        if value:
            return value
        time.sleep(poll_s)
    snap = dash(page, "d && d.snapshot && {t_s: d.snapshot.t_s, err: d.snapshot.formation_error_m, "
                      "phases: d.snapshot.vehicles.map(v => v.name + ':' + v.phase + '/' + v.link)}")
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; page state: {snap}; "
                         f"page errors: {page.errors}")


def sub(a, b):
    return [x - y for x, y in zip(a, b)]


def norm(a):
    return math.sqrt(sum(x * x for x in a))


def off_line(points):
    """Largest distance of a point from the line through the two points farthest apart."""
    a, b = max(((p, q) for p in points for q in points), key=lambda pq: norm(sub(pq[0], pq[1])))
    ab = sub(b, a)
    ab_len = norm(ab)
    u = [x / ab_len for x in ab]
    worst = 0.0
    for p in points:
        ap = sub(p, a)
        along = sum(x * y for x, y in zip(ap, u))
        worst = max(worst, norm([ap[i] - along * u[i] for i in range(3)]))
    return worst


def positions(page):
    return dash(page, "Object.fromEntries(d.snapshot.vehicles.map(v => [v.name, v.p_m]))")


def test_switch_to_line_from_the_dashboard(shared_dashboard, open_page):
    """First of the module's tests on its one service (`shared_dashboard`): it needs the
    paper's start, the square still to converge."""
    page = open_page(shared_dashboard)
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    try:
        _fly_and_switch_to_line(page)
    except BaseException:
        page.screenshot(path=str(ARTIFACTS / "dashboard-failure.png"), full_page=True)
        raise
    page.screenshot(path=str(ARTIFACTS / "dashboard.png"), full_page=True)
    assert not page.errors, f"errors in the page: {page.errors}"


def _fly_and_switch_to_line(page):
    wait_for(page, "the first snapshot drawn", "d && d.ready", 30)

    # Four vehicles: in the page's state, in the fleet table and in the 3-D view.
    names = wait_for(page, "four vehicles", "d.snapshot.vehicles.length === 4 && d.snapshot.vehicles.map(v => v.name)", 20)
    assert page.locator("[data-testid^=vehicle-row-]").count() == 4
    scene = dash(page, "d.scene")
    assert scene["ok"], "the 3-D view did not start (no WebGL)"
    assert sorted(scene["vehicles"]) == sorted(names), f"3-D view draws {scene['vehicles']}"
    wait_for(page, "the WebSocket to open", "d.connection === 'open' && d.hello !== null", 15)

    # Green link badges, as the page shows them.
    green = ",".join(f"[data-testid=link-badge-{n}][data-state=ok]" for n in names)
    page.wait_for_function(f"() => document.querySelectorAll({green!r}).length === 4", timeout=30_000)
    for n in names:
        badge = page.locator(f"[data-testid=link-badge-{n}]")
        colour = badge.evaluate("el => getComputedStyle(el).backgroundColor")
        r, g, b = (int(x) for x in colour[colour.index("(") + 1:colour.index(")")].split(",")[:3])
        assert g > 150 and g > r + 60 and g > b + 40, f"{n}'s link badge is not green: {colour}"

    # Converged: the error below CONVERGED_M for CONVERGED_HOLD_S (in the service's time).
    deadline = time.monotonic() + CONVERGE_BUDGET_S
    below_since = None
    while True:
        s = dash(page, "({t: d.snapshot.t_s, e: d.snapshot.formation_error_m, "
                       "flying: d.snapshot.vehicles.every(v => v.phase === 'flying')})")
        if s["flying"] and s["e"] is not None and s["e"] < CONVERGED_M:
            below_since = s["t"] if below_since is None else below_since
            if s["t"] - below_since >= CONVERGED_HOLD_S:
                break
        else:
            below_since = None
        assert time.monotonic() < deadline, (
            f"formation error not below {CONVERGED_M} m for {CONVERGED_HOLD_S} s within {CONVERGE_BUDGET_S} s: {s}")
        time.sleep(0.2)
    square = positions(page)
    assert off_line(list(square.values())) > 1.0, f"the vehicles are already in a line: {square}"

    # Switch to the line from the UI: the preset, then apply (default spacing and transition).
    t_click = dash(page, "d.snapshot.t_s")
    page.click("[data-testid=preset-line]")
    assert page.get_attribute("[data-testid=preset-line]", "aria-pressed") == "true"
    page.click("[data-testid=apply-formation]")
    result = page.locator("[data-testid=formation-result]")
    page.wait_for_function("() => ['ok', 'refused'].includes(document.querySelector('[data-testid=formation-result]').dataset.state)", timeout=15_000)
    assert result.get_attribute("data-state") == "ok", f"the service refused the line: {result.inner_text()}"
    answer = dash(page, "d.lastFormationAnswer")
    assert answer["request"].get("preset") == "line", answer
    duration = answer["answer"]["transition_s"]
    print(f"line accepted: {result.inner_text()}")

    # The transition runs (formation_transition set) and ends (null again).
    wait_for(page, "the formation transition to start", "d.snapshot.formation_transition !== null || d.snapshot.t_s > "
             f"{t_click} + {duration} + 2", 10)
    wait_for(page, "the formation transition to end",
             f"d.snapshot.formation_transition === null && d.snapshot.t_s > {t_click}", duration + 30)
    t_done = dash(page, "d.snapshot.t_s")
    # The event log shows the change (from the WebSocket, docs/api.md §9).
    wait_for(page, "a formation_changed event in the event log",
             f"d.events.some(e => e.kind === 'formation_changed' && e.t_s >= {t_click} - 1) && "
             "document.querySelector('[data-testid=event-log] [data-kind=formation_changed]')", 5)
    # A second of flight in the line, into the plotted window. The 3-D view draws meanwhile: on
    # software WebGL (no GPU here: SwiftShader) at most SOFTWARE_FPS frames a second, not one per
    # 20 Hz snapshot.
    f0, t0 = dash(page, "[d.scene.frames, performance.now()]")
    time.sleep(1.0)
    f1, t1, software = dash(page, "[d.scene.frames, performance.now(), d.scene.software]")
    fps = (f1 - f0) / ((t1 - t0) / 1000)
    print(f"3-D view: {fps:.1f} frames/s (software WebGL: {software})")
    assert f1 > f0, "the 3-D view stopped drawing"
    if software:
        assert fps <= SOFTWARE_FPS + 2, f"{fps:.1f} frames/s on software WebGL"

    # The plotted error from the click on: never missing, always under the bound.
    flown = dash(page, f"d.series.formationError.filter(([t]) => t >= {t_click})")
    assert flown and flown[-1][0] >= t_done, f"no plotted formation error after the change: {flown[-3:]}"
    missing = [t for t, e in flown if e is None]
    assert not missing, f"formation error missing (null) at t = {missing[:5]} during the change"
    worst_t, worst = max(flown, key=lambda te: te[1])
    print(f"formation error during the change ({len(flown)} samples over {flown[-1][0] - t_click:.1f} s): "
          f"max {worst:.4f} m at t = {worst_t:.1f} s")
    assert worst < TRANSITION_BOUND_M, f"formation error {worst:.3f} m at t = {worst_t:.1f} s, above {TRANSITION_BOUND_M} m"

    # The vehicles are in a line: collinear, and each at its slot of the new offsets.
    snap = dash(page, "d.snapshot")
    by_name = {v["name"]: v for v in snap["vehicles"]}
    pts = [by_name[n]["p_m"] for n in names]
    assert off_line(pts) < LINE_TOLERANCE_M, f"not a line: {off_line(pts):.3f} m off it; positions {pts}"
    offsets = answer["answer"]["offsets_m"]
    mean_off = [sum(offsets[n][a] for n in names) / len(names) for a in range(3)]
    for n in names:
        slot = [snap["centroid_m"][a] + offsets[n][a] - mean_off[a] for a in range(3)]
        d = norm(sub(by_name[n]["p_m"], slot))
        assert d < LINE_TOLERANCE_M, f"{n} is {d:.3f} m from its slot in the line ({by_name[n]['p_m']} vs {slot})"
        assert norm(sub(by_name[n]["offset_m"], offsets[n])) < 1e-6, f"{n}'s offset is not the line's: {by_name[n]['offset_m']}"


# ---- issue 17: every form any number of times, refusals shown, the flight so far, saturation ----


def api_get(base: str, path: str):
    """GET from the service as a script would (no Origin: the guard lets it through)."""
    with urllib.request.urlopen(base + path.lstrip("/"), timeout=5) as r:
        return json.loads(r.read().decode())


def api_send(base: str, method: str, path: str, body: dict) -> tuple[int, dict]:
    """A JSON request as a script sends it; (status, JSON answer), refusals included."""
    req = urllib.request.Request(base + path.lstrip("/"), data=json.dumps(body).encode(), method=method,
                                 headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read().decode())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read().decode())


def clear_result(page, testid: str):
    """Forgets a result line's last state, so the next answer is told from the one before."""
    page.evaluate(f"() => {{ const el = document.querySelector('[data-testid={testid}]'); el.dataset.state = ''; }}")


def submitted(page, testid: str, timeout_s: float = 20.0) -> dict:
    """Waits for the result line `testid` to show an answer (ok), a refusal of the service
    (refused) or a value not sent (invalid); returns its state, status, field and text."""
    page.wait_for_function(
        f"() => ['ok', 'refused', 'invalid'].includes(document.querySelector('[data-testid={testid}]').dataset.state)",
        timeout=timeout_s * 1000)
    return page.evaluate(f"""() => {{ const el = document.querySelector('[data-testid={testid}]');
        return {{state: el.dataset.state, status: el.dataset.status || null, field: el.dataset.field || null, text: el.innerText}}; }}""")


def wait_flying(page, timeout_s: float = 60.0):
    wait_for(page, "the first snapshot drawn", "d && d.ready", 30)
    wait_for(page, "every vehicle flying in the law",
             "d.snapshot.vehicles.length === 4 && d.snapshot.vehicles.every(v => v.phase === 'flying' && v.in_law)", timeout_s)


def wait_no_transition(page, timeout_s: float):
    wait_for(page, "no formation or reference transition under way",
             "d.snapshot.formation_transition === null && d.snapshot.reference_transition === null", timeout_s)


def wait_transition(page, what: str, timeout_s: float = 90.0):
    """After an accepted formation change: waits for its transition to show in the snapshot
    (at the next tick), then to end."""
    wait_for(page, f"the {what} transition to start", "d.snapshot.formation_transition !== null", 10)
    wait_for(page, f"the {what} transition to end", "d.snapshot.formation_transition === null", timeout_s)


def offsets_close(a: dict, b: dict, tol: float) -> bool:
    return a.keys() == b.keys() and all(abs(x - y) <= tol for n in a for x, y in zip(a[n], b[n]))


def test_a_page_opened_30_s_into_a_flight_shows_the_flight_so_far(shared_dashboard, open_page):
    """The service has flown for at least 30 s before the page opens (the module's earlier
    tests flew it; alone, this one waits); as soon as its history arrived, the plots (uPlot's
    own data) already reach back over the flight so far, within the plots' window, not just the
    seconds since the page opened."""
    base = shared_dashboard
    while api_get(base, "api/health")["uptime_s"] < 30.0:
        time.sleep(0.5)
    t_open = api_get(base, "api/state")["t_s"]
    # What the plots can hold: the last PLOT_WINDOW_S of the flight.
    window_start = max(0.0, t_open - PLOT_WINDOW_S)
    page = open_page(base)
    wait_for(page, "the history put in the plots", "d.history !== null", 15)
    wait_for(page, "the plots drawn from the history",
             f"d.plotData.ferr && d.plotData.ferr[0].length && d.plotData.ferr[0][0] < {t_open} - 5", 5)
    history = dash(page, "d.history")
    data = dash(page, "d.plotData")
    t_read = dash(page, "d.snapshot.t_s")
    assert "error" not in history, history
    x = data["ferr"][0]
    print(f"page opened at t = {t_open:.1f} s; read at {t_read:.1f} s; plots from {x[0]:.1f} s to {x[-1]:.1f} s, "
          f"{len(x)} points, {history['samples']} from the history")
    assert t_read - t_open < 10, f"the page took {t_read - t_open:.1f} s: live data alone could fill the plots"
    assert x[0] <= window_start + 2.0 and x[-1] >= t_open, f"plots span {x[0]}..{x[-1]} s, the flight {t_open} s"
    assert history["samples"] >= 0.8 * HISTORY_HZ * (t_open - window_start), history
    earlier = [i for i, t in enumerate(x) if t < t_open - 1]
    assert len(earlier) >= 0.8 * HISTORY_HZ * (t_open - 1 - window_start), f"{len(earlier)} points before the page opened"
    # The flight shows in every plot before the page opened: the formation error once two
    # neighbours flew (engaged ~5 s in), each vehicle's velocity error and thrust.
    flown = [i for i in earlier if x[i] > max(10.0, window_start)]
    assert flown, x[:10]
    for chart, series in (("ferr", 1), ("verr", 4), ("thrust", 4), ("rates", 12)):
        for s in range(1, series + 1):
            col = data[chart][s]
            assert len(col) == len(x), (chart, s)
            have = sum(col[i] is not None for i in flown)
            assert have >= 0.9 * len(flown), f"{chart} series {s}: {have} of {len(flown)} values before the page opened"
    assert not page.errors, f"errors in the page: {page.errors}"


def test_presets_an_edited_table_and_a_reference_apply_one_after_another(shared_dashboard, open_page):
    """Issue 17: after `circle` the table held 2.8284271247461903 in step=0.1 inputs and the
    browser refused every later submit. Three presets in a row (the second with a spacing off
    any 0.1 step), then an edited offset table, then a reference with a velocity off any 0.05
    step, each applied from the UI and each seen in GET /api/formation or /api/reference."""
    base = shared_dashboard
    page = open_page(base)
    try:
        _presets_table_reference(page, base)
    except BaseException:
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "dashboard-forms-failure.png"), full_page=True)
        raise
    assert not page.errors, f"errors in the page: {page.errors}"


def _presets_table_reference(page, base):
    wait_flying(page)
    for preset, spacing in (("circle", None), ("wedge", "2.25"), ("line", None)):
        wait_no_transition(page, 60)
        page.click(f"[data-testid=preset-{preset}]")
        assert page.get_attribute(f"[data-testid=preset-{preset}]", "aria-pressed") == "true"
        page.fill("[data-testid=preset-spacing]", spacing or "")
        # The browser's own constraint check passes whatever the table holds (the trap).
        invalid = page.evaluate("() => [...document.querySelectorAll('#tab-formation input')].filter(i => !i.checkValidity()).map(i => i.dataset.testid + '=' + i.value)")
        assert not invalid, f"inputs the browser holds invalid before applying {preset}: {invalid}"
        clear_result(page, "formation-result")
        page.click("[data-testid=apply-formation]")
        r = submitted(page, "formation-result")
        assert r["state"] == "ok", f"{preset}: {r}"
        answer = dash(page, "d.lastFormationAnswer")
        assert answer["request"].get("preset") == preset, answer
        if spacing:
            assert answer["request"].get("spacing_m") == float(spacing), answer
        got = api_get(base, "api/formation")
        assert got["offsets_m"] == answer["answer"]["offsets_m"], f"{preset}: GET {got['offsets_m']} vs the answer {answer['answer']['offsets_m']}"
        # Rounded at the service to 1e-9 m; the table shows them to the mm.
        for n, v in got["offsets_m"].items():
            for x in v:
                assert abs(x * 1e9 - round(x * 1e9)) < 1e-3, f"{preset}: {n} offset {x} not rounded to 1e-9 m"
        table = dash(page, "Object.fromEntries(['uav1', 'uav2', 'uav3', 'uav4'].map(n => [n, ['x', 'y', 'z'].map(a => "
                           "document.querySelector(`[data-testid=offset-${n}-${a}]`).value)]))")
        for n, cells in table.items():
            for cell, x in zip(cells, got["offsets_m"][n]):
                decimals = cell.partition(".")[2]
                assert len(decimals) <= 3 and "e" not in cell, f"{n}: the table shows {cell} for {x}"
                assert abs(float(cell) - x) <= 5e-4, f"{n}: the table shows {cell} for {x}"
        print(f"{preset}: {r['text']}")
        wait_transition(page, preset)

    # The table, edited: uav1 0.37 m up (clear of every other vehicle), every other cell as filled;
    # a preset selected before the edit gives way to the table.
    wait_no_transition(page, 60)
    before = api_get(base, "api/formation")["offsets_m"]
    page.click("[data-testid=preset-grid]")
    page.fill("[data-testid=offset-uav1-z]", "-0.37")
    assert page.get_attribute("[data-testid=preset-grid]", "aria-pressed") == "false", "an edit means: fly the table"
    clear_result(page, "formation-result")
    page.click("[data-testid=apply-formation]")
    r = submitted(page, "formation-result")
    assert r["state"] == "ok", f"edited table: {r}"
    after = api_get(base, "api/formation")["offsets_m"]
    assert after["uav1"][2] == -0.37, after["uav1"]
    want = {n: list(v) for n, v in before.items()}
    want["uav1"][2] = -0.37
    # The untouched cells went back as the service's own values, not the table's rounding.
    assert offsets_close(after, want, 1e-12), f"GET {after} vs {want}"
    wait_transition(page, "edited table")

    # The reference: a constant velocity off any 0.05 step.
    page.click("[data-testid=tab-reference]")
    page.select_option("[data-testid=reference-kind]", "constant")
    for i, x in enumerate(("0.123", "0", "-0.25")):
        page.fill(f"[data-testid=ref-velocity_mps-{i}]", x)
    clear_result(page, "reference-result")
    page.click("[data-testid=apply-reference]")
    r = submitted(page, "reference-result")
    assert r["state"] == "ok", f"reference: {r}"
    ref = api_get(base, "api/reference")
    assert ref["reference"] == {"kind": "constant", "velocity_mps": [0.123, 0.0, -0.25]}, ref

    # The event log says it in words; the event itself is one click away.
    wait_for(page, "the reference change in the event log",
             "[...document.querySelectorAll('[data-testid=event-log] li[data-kind=reference_changed] summary')]"
             ".some(s => /^reference → constant \\[0\\.12, 0\\.00, -0\\.25\\] m\\/s over \\d+\\.\\d s$/.test(s.textContent))", 10)
    sentences = dash(page, "[...document.querySelectorAll('[data-testid=event-log] li[data-kind=formation_changed] summary')].map(s => s.textContent)")
    assert len(sentences) >= 4, sentences
    assert all(re.fullmatch(r"formation change over \d+\.\d s \(4 offsets\)", s) for s in sentences), sentences
    li = page.locator("[data-testid=event-log] li[data-kind=formation_changed]").first
    raw = li.locator("[data-testid=event-json]")
    assert not raw.is_visible(), "the raw event shows before a click"
    li.locator("summary").click()
    assert raw.is_visible()
    ev = json.loads(raw.inner_text())
    assert ev["kind"] == "formation_changed" and set(ev["offsets_m"]) == {"uav1", "uav2", "uav3", "uav4"}, ev


def test_a_transition_too_short_or_an_absurd_number_shows_the_services_refusal(shared_dashboard, open_page):
    """A formation change asked over 0.5 s while flying: the service's 422 (field, and the
    shortest it accepts) is in the form, and nothing changed. One longer than the published
    max_transition_s is not sent, and the form says why with the service's number. An absurd
    reference velocity (1e6 m/s) is sent, and the form shows the service's own reason, word for
    word as a script asking the same gets it."""
    base = shared_dashboard
    page = open_page(base)
    wait_flying(page)
    wait_no_transition(page, 30)
    before = api_get(base, "api/formation")
    page.click("[data-testid=preset-line]")
    page.fill("[data-testid=formation-transition]", "0.5")
    clear_result(page, "formation-result")
    page.click("[data-testid=apply-formation]")
    r = submitted(page, "formation-result")
    assert r["state"] == "refused" and r["status"] == "422" and r["field"] == "transition_s", r
    assert "shortest acceptable" in r["text"], r
    print(f"refused: {r['text']}")
    after = api_get(base, "api/formation")
    assert after["offsets_m"] == before["offsets_m"] and after["transition"] is None, after

    too_long = before["max_transition_s"] + 1
    assert page.get_attribute("[data-testid=formation-transition]", "max") == f"{before['max_transition_s']:g}"
    page.fill("[data-testid=formation-transition]", f"{too_long:g}")
    clear_result(page, "formation-result")
    page.click("[data-testid=apply-formation]")
    r = submitted(page, "formation-result")
    assert r["state"] == "invalid" and r["field"] == "transition_s", r
    assert f"{before['max_transition_s']:g} s (service.max_transition_s)" in r["text"], r
    assert api_get(base, "api/formation")["offsets_m"] == before["offsets_m"]

    # An absurd number: the browser sends it (step="any", novalidate), the service refuses it.
    ref_before = api_get(base, "api/reference")["reference"]
    page.click("[data-testid=tab-reference]")
    page.select_option("[data-testid=reference-kind]", "constant")
    for i, x in enumerate(("1e6", "0", "0")):
        page.fill(f"[data-testid=ref-velocity_mps-{i}]", x)
    clear_result(page, "reference-result")
    page.click("[data-testid=apply-reference]")
    r = submitted(page, "reference-result")
    status, body = api_send(base, "PUT", "api/reference", {"reference": {"kind": "constant", "velocity_mps": [1e6, 0, 0]}})
    assert status == 422, (status, body)
    reason = body["error"]["reason"]
    print(f"refused: {r['text']}")
    assert r["state"] == "refused" and r["status"] == "422" and r["field"] == body["error"]["field"], r
    assert page.locator("[data-testid=reference-result] [data-testid=refusal-reason]").inner_text() == reason, (r, reason)
    assert "1000000.00 m/s" in reason, reason
    assert api_get(base, "api/reference")["reference"] == ref_before
    page.click("[data-testid=tab-formation]")

    # The same form then applies a valid change (nothing stuck).
    page.fill("[data-testid=formation-transition]", "")
    clear_result(page, "formation-result")
    page.click("[data-testid=apply-formation]")
    r = submitted(page, "formation-result")
    assert r["state"] == "ok", r
    assert api_get(base, "api/formation")["offsets_m"] != before["offsets_m"]
    assert not page.errors, f"errors in the page: {page.errors}"


def visible(page, testid: str) -> bool:
    return page.locator(f"[data-testid={testid}]").is_visible()


def distance_m(a: dict, b: dict) -> float:
    """Largest distance between two offset sets' vehicles."""
    return max(norm(sub(a[n], b[n])) for n in a)


def test_a_running_transition_is_cancelled_from_its_buttons(shared_dashboard, open_page):
    """A 12 s formation change, stopped 40 % in with "stop here": the service holds offsets that
    are neither the old nor the new (those of the cancel's answer), the blend ends, the buttons
    go. Another, to a second preset, undone with "go back": the offsets come back to those held
    before it. A reference blend stopped with its own "stop here" holds the velocity reached."""
    base = shared_dashboard
    page = open_page(base)
    try:
        _cancel(page, base)
    except BaseException:
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "dashboard-cancel-failure.png"), full_page=True)
        raise
    assert not page.errors, f"errors in the page: {page.errors}"


def _start_change(page, preset: str, transition_s: str) -> dict:
    page.click(f"[data-testid=preset-{preset}]")
    page.fill("[data-testid=preset-spacing]", "")
    page.fill("[data-testid=formation-transition]", transition_s)
    clear_result(page, "formation-result")
    page.click("[data-testid=apply-formation]")
    r = submitted(page, "formation-result")
    assert r["state"] == "ok", f"{preset}: {r}"
    page.fill("[data-testid=formation-transition]", "")
    page.locator("[data-testid=cancel-formation-hold]").wait_for(state="visible", timeout=10_000)
    return dash(page, "d.lastFormationAnswer.answer")


def _cancel(page, base):
    wait_flying(page)
    wait_no_transition(page, 90)
    assert not visible(page, "cancel-formation-hold") and not visible(page, "cancel-formation-revert"), \
        "cancel buttons shown with no transition under way"
    old = api_get(base, "api/formation")["offsets_m"]

    # "stop here", 40 % into a 12 s blend: the septic smoothstep has moved the offsets ~30 % of
    # the way by then (at 10 % of the time it is still at 0.2 %, too close to tell).
    target = _start_change(page, "circle", "12")["offsets_m"]
    assert distance_m(old, target) > 1.0, "circle is too close to the current offsets to tell a cancel"
    wait_for(page, "40 % of the change", "d.snapshot.formation_transition && d.snapshot.formation_transition.progress > 0.4", 10)
    clear_result(page, "formation-result")
    page.click("[data-testid=cancel-formation-hold]")
    r = submitted(page, "formation-result")
    assert r["state"] == "ok" and "cancelled: coming to rest where it was" in r["text"], r
    print(f"cancel (hold): {r['text']}")
    cancel = dash(page, "d.lastCancelAnswer")["formation"]
    got = api_get(base, "api/formation")
    assert got["offsets_m"] == cancel["offsets_m"], (got["offsets_m"], cancel)
    held = got["offsets_m"]
    assert distance_m(held, old) > 0.2 and distance_m(held, target) > 0.2, f"held {held}: old {old}, target {target}"
    wait_for(page, "the cancel's blend to end", "d.snapshot.formation_transition === null", cancel["transition_s"] + 15)
    assert api_get(base, "api/formation")["offsets_m"] == held
    page.locator("[data-testid=cancel-formation-hold]").wait_for(state="hidden", timeout=5_000)
    assert not visible(page, "cancel-formation-revert")

    # "go back", 2 s into 30 s: back to `held`.
    target = _start_change(page, "wedge", "30")["offsets_m"]
    assert distance_m(held, target) > 1.0
    time.sleep(2.0)
    clear_result(page, "formation-result")
    page.click("[data-testid=cancel-formation-revert]")
    r = submitted(page, "formation-result")
    assert r["state"] == "ok" and "cancelled: going back to what was held before" in r["text"], r
    print(f"cancel (revert): {r['text']}")
    cancel = dash(page, "d.lastCancelAnswer")["formation"]
    assert offsets_close(api_get(base, "api/formation")["offsets_m"], held, 1e-9)
    wait_for(page, "the revert's blend to end", "d.snapshot.formation_transition === null", cancel["transition_s"] + 15)
    assert offsets_close(api_get(base, "api/formation")["offsets_m"], held, 1e-9)

    # The reference: a 20 s blend to 0.8 m/s north, stopped 2 s in, holds a velocity short of it.
    page.click("[data-testid=tab-reference]")
    page.select_option("[data-testid=reference-kind]", "constant")
    for i, x in enumerate(("0.8", "0", "0")):
        page.fill(f"[data-testid=ref-velocity_mps-{i}]", x)
    page.fill("[data-testid=reference-transition]", "20")
    clear_result(page, "reference-result")
    page.click("[data-testid=apply-reference]")
    r = submitted(page, "reference-result")
    page.fill("[data-testid=reference-transition]", "")
    assert r["state"] == "ok", r
    page.locator("[data-testid=cancel-reference-hold]").wait_for(state="visible", timeout=10_000)
    time.sleep(2.0)
    clear_result(page, "reference-result")
    page.click("[data-testid=cancel-reference-hold]")
    r = submitted(page, "reference-result")
    assert r["state"] == "ok" and "reference transition cancelled" in r["text"], r
    cancel = dash(page, "d.lastCancelAnswer")["reference"]
    ref = api_get(base, "api/reference")["reference"]
    assert ref == cancel["reference"] and ref["kind"] == "constant", (ref, cancel)
    assert ref["velocity_mps"] != [0.8, 0.0, 0.0], f"the blend was not stopped: {ref}"
    wait_for(page, "the reference cancel's blend to end", "d.snapshot.reference_transition === null", cancel["transition_s"] + 15)
    page.locator("[data-testid=cancel-reference-hold]").wait_for(state="hidden", timeout=5_000)
    page.click("[data-testid=tab-formation]")


# After a fleet hold and resume the law re-engages from where PX4's Hold left the vehicles; the
# paper scenario converges to ~0.01 m (see CONVERGED_M above).
REFORMED_M = CONVERGED_M
REFORM_BUDGET_S = 60.0


def test_fleet_hold_then_resume_from_the_buttons_re_forms_the_formation(shared_dashboard, open_page):
    """The fleet's hold button puts every vehicle in PX4 Hold (out of the law, "operator" shown
    beside its phase); resume brings them back, and the formation error in GET /api/state comes
    back below REFORMED_M (where it was before the hold) and stays there for CONVERGED_HOLD_S."""
    base = shared_dashboard
    page = open_page(base)
    wait_flying(page)
    wait_no_transition(page, 90)
    names = [v["name"] for v in api_get(base, "api/vehicles")]
    # In formation before the hold, so that the resume has one to come back to.
    wait_for(page, f"the formation error below {REFORMED_M} m before the hold",
             f"d.snapshot.formation_error_m !== null && d.snapshot.formation_error_m < {REFORMED_M}", CONVERGE_BUDGET_S)

    clear_result(page, "command-result")
    page.click("[data-testid=fleet-hold]")
    r = submitted(page, "command-result")
    assert r["state"] == "ok" and all(f"✓ {n} → holding" in r["text"] for n in names), r
    vs = api_get(base, "api/vehicles")
    assert all(v["phase"] == "holding" and v["hold"] == "operator" and not v["in_law"] for v in vs), vs
    for n in names:
        page.wait_for_function(f"() => document.querySelector('[data-testid=hold-{n}]').dataset.cause === 'operator'", timeout=5_000)
        assert page.locator(f"[data-testid=hold-{n}]").inner_text().strip() == "(operator)"
    time.sleep(2.0)  # held: the reference goes on, the vehicles stay in PX4 Hold
    assert all(v["phase"] == "holding" for v in api_get(base, "api/vehicles"))

    clear_result(page, "command-result")
    page.click("[data-testid=fleet-resume]")
    r = submitted(page, "command-result")
    assert r["state"] == "ok" and all(f"✓ {n}" in r["text"] for n in names), r
    print(f"resume: {r['text']}")
    deadline = time.monotonic() + REFORM_BUDGET_S
    below_since = None
    worst = 0.0
    while True:
        s = api_get(base, "api/state")
        e = s["formation_error_m"]
        in_law = all(v["phase"] == "flying" and v["in_law"] for v in s["vehicles"])
        if e is not None:
            worst = max(worst, e)
        if in_law and e is not None and e < REFORMED_M:
            below_since = s["t_s"] if below_since is None else below_since
            if s["t_s"] - below_since >= CONVERGED_HOLD_S:
                break
        else:
            below_since = None
        assert time.monotonic() < deadline, (
            f"formation error not below {REFORMED_M} m for {CONVERGED_HOLD_S} s within {REFORM_BUDGET_S} s of the resume: "
            f"{e}, phases {[(v['name'], v['phase'], v['in_law']) for v in s['vehicles']]}")
        time.sleep(0.2)
    print(f"re-formed after the resume: error {e:.4f} m (worst {worst:.4f} m)")
    wait_for(page, "the page to show the vehicles flying again",
             "d.snapshot.vehicles.every(v => v.phase === 'flying' && v.in_law)", 5)
    assert all(not page.locator(f"[data-testid=hold-{n}]").is_visible() for n in names)
    assert not page.errors, f"errors in the page: {page.errors}"

# uav2 drags 3 N/(m/s) in 2 m/s of east wind: 6 N on 3 kg, 2 m/s² against the estimate's 1.5;
# the others drag 1 N/(m/s) (0.67 m/s²). gcs/tests/saturation.rs is the lockstep version.
SATURATING_SCENARIO = """
local_origin = "common"
[defaults]
airframe = "paper"
drag_n_per_mps = 1.0
[[vehicle]]
position_ned_m = [14.0, 0.0, 2.0]
velocity_ned_mps = [-0.1, 0.9, -0.1]
frozen_until_offboard = true
[[vehicle]]
position_ned_m = [10.0, -1.0, 2.0]
velocity_ned_mps = [-0.5, -0.8, 0.3]
frozen_until_offboard = true
drag_n_per_mps = 3.0
[[vehicle]]
position_ned_m = [6.0, 0.0, -2.0]
velocity_ned_mps = [-0.2, 0.4, -0.4]
frozen_until_offboard = true
[[vehicle]]
position_ned_m = [9.0, -4.0, 1.0]
velocity_ned_mps = [0.8, -0.1, 0.1]
frozen_until_offboard = true
[wind]
mean_ned_mps = [0.0, 2.0, 0.0]
"""
SATURATING_CONFIG = (
    ('kind = "paper_sinusoid"', 'kind = "hold"'),
    ("k_theta1 = 2.0", "k_theta1 = 1.0"),
    ("k_theta2 = 2.0", "k_theta2 = 1.0"),
    ("[gains]", "[disturbance]\nenabled = true\nmodel = \"constant\"\nbandwidth_radps = 3.0\nmax_mps2 = 1.5\n\n[gains]"),
)


def test_a_saturating_vehicle_shows_the_warning_and_the_others_do_not(start_run, open_page):
    base = start_run(SATURATING_CONFIG, SATURATING_SCENARIO)
    page = open_page(base)
    try:
        _saturation(page)
    except BaseException:
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "dashboard-saturation-failure.png"), full_page=True)
        raise
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "dashboard-saturation.png"), full_page=True)
    assert not page.errors, f"errors in the page: {page.errors}"


def _saturation(page):
    wait_flying(page)
    badge = page.locator("[data-testid=saturated-uav2]")
    badge.wait_for(state="visible", timeout=30_000)
    assert "disturbance estimate at its limit" in badge.inner_text(), badge.inner_text()
    colour = badge.evaluate("el => getComputedStyle(el).backgroundColor")
    r, g, b = (int(x) for x in colour[colour.index("(") + 1:colour.index(")")].split(",")[:3])
    assert r > 200 and 120 < g < 200 and b < 80, f"the warning is not amber: {colour}"
    # The others settle well within their limit (the first seconds of convergence ask more).
    wait_for(page, "the other vehicles' estimates within 90 % of the limit",
             "d.snapshot.vehicles.filter(v => v.name !== 'uav2').every(v => v.disturbance_fraction < 0.9)", 40)
    assert badge.is_visible(), "uav2's warning went while it still drags beyond the limit"
    for n in ("uav1", "uav3", "uav4"):
        assert not page.locator(f"[data-testid=saturated-{n}]").is_visible(), f"{n} shows a saturation warning"
    snap = dash(page, "d.snapshot")
    by = {v["name"]: v for v in snap["vehicles"]}
    assert by["uav2"]["saturated"] and all(by[n]["saturated"] is None for n in ("uav1", "uav3", "uav4")), by
    # The d̂ column: each vehicle's share of the limit as the snapshot has it, and the vector.
    cells = dash(page, "({snap: d.snapshot.vehicles.map(v => [v.name, v.disturbance_fraction, v.disturbance_mps2]), "
                       "shown: d.snapshot.vehicles.map(v => [document.querySelector(`[data-testid=dhat-fraction-${v.name}]`).textContent, "
                       "document.querySelector(`[data-testid=dhat-${v.name}]`).textContent])})")
    for (n, frac, d), (pct, vec_text) in zip(cells["snap"], cells["shown"]):
        assert pct == f"{round(frac * 100)} %", f"{n}: shows {pct} for {frac}"
        # One decimal, and a tiny negative shown as 0.0 rather than -0.0.
        want = "[" + ", ".join("0.0" if f"{x:.1f}" == "-0.0" else f"{x:.1f}" for x in d) + "]"
        assert vec_text == want, f"{n}: shows {vec_text} for {d}"
    # With every column filled the table still fits its panel (the page does not scroll sideways).
    widths = dash(page, "({table: document.querySelector('[data-testid=fleet-table]').scrollWidth, "
                        "panel: document.querySelector('[data-testid=fleet-table]').parentElement.clientWidth, "
                        "page: document.documentElement.scrollWidth, view: window.innerWidth})")
    assert widths["table"] <= widths["panel"] and widths["page"] <= widths["view"], widths
    assert page.locator("[data-testid=warning-row-uav2]").is_visible()
    assert page.locator("[data-testid=vehicle-row-uav2] .warn-flag").is_visible()
    # The event, as a sentence naming the value, the limit and the advice.
    wait_for(page, "the saturated event in the log",
             "document.querySelector('[data-testid=event-log] li[data-kind=saturated]')", 10)
    li = page.locator("[data-testid=event-log] li[data-kind=saturated]").first
    assert li.locator(".who").inner_text() == "uav2"
    text = li.locator("summary").inner_text()
    assert text.startswith("disturbance estimate at its limit (1.50 of 1.50 m/s²) — "), text
    assert "max_mps2" in text, text
    assert "warn" in li.get_attribute("class")
    # The plot of d̂ / limit: uav2's series (the second) reached 1, the others are below 0.9 now.
    data = dash(page, "d.plotData.dhat")
    peak = max(v for v in data[2] if v is not None)
    latest = [next(v for v in reversed(col) if v is not None) for col in data[1:]]
    assert peak > 0.999, f"uav2's estimate peaked at {peak} of its limit in the plot"
    assert all(v < 0.9 for i, v in enumerate(latest) if i != 1), latest
