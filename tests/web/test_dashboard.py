"""The dashboard in a browser against the real service (`gcs demo --api`): it shows the four
vehicles with green link badges, follows the paper's square until it has converged, then the
formation is switched to `line` from the UI, and the page's own state shows the vehicles moving
into a line while the plotted formation error (measured against the moving offsets) stays small.

Everything is read from what the page holds (window.gcsDashboard, the DOM), i.e. what a person
looking at it would see; a screenshot is saved to out/test-artifacts/dashboard.png.
"""

import math
import time
from pathlib import Path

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


def test_switch_to_line_from_the_dashboard(dashboard_page):
    page = dashboard_page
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
    time.sleep(1.0)  # a second of flight in the line, into the plotted window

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
