"""Replay: a recorded flight replays in the browser; the positions shown at a chosen time equal
those in the tlog; every mutating request is refused.

A `gcs demo --record DIR` flies the paper scenario for RECORD_S and is stopped; `gcs replay DIR`
then serves the dashboard from that recording (no --config: the vehicle names come from law.csv).
In chromium the replay bar is driven like a person would: the slider is moved to a chosen time,
and the positions the page then holds (window.gcsDashboard.snapshot, the fleet table's altitude)
are compared with the tlog's own LOCAL_POSITION_NED, read here independently with pymavlink: per
vehicle the last sample at or before that time, to 1e-3 m. Play and pause move and stop the
clock. Every request that would change a flight (formation, reference, gains, fleet, vehicle,
transition cancel) is refused with 409 and the replay's reason, over HTTP and from the page's own
fleet buttons, and changes nothing.
"""

import json
import math
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "out" / "test-artifacts"  # git-ignored (/out/)

RECORD_S = 15.0
POSITION_TOLERANCE_M = 1e-3
# The paper demo's vehicles: system id i is uav<i> (config/demo.toml).
NAMES = {1: "uav1", 2: "uav2", 3: "uav3", 4: "uav4"}
REFUSAL = "nothing can be changed"


def web_conftest(request):
    """The browser suite's conftest module (importing `conftest` by name is ambiguous)."""
    here = Path(__file__).parent / "conftest.py"
    return next(p for p in request.config.pluginmanager.get_plugins()
                if getattr(p, "__file__", None) and Path(p.__file__) == here)


def http(method: str, url: str, body=None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method,
                                 headers={"Content-Type": "application/json"} if data is not None else {})
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, json.loads(r.read().decode() or "null")
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read().decode() or "null")


def tlog_positions(path: Path):
    """{sysid: [(t_us since the first record, (x, y, z))]} of every LOCAL_POSITION_NED from an
    autopilot (component 1), by pymavlink; and the recording's length, µs."""
    from pymavlink import mavutil

    first_us = int.from_bytes(path.read_bytes()[:8], "big")
    log = mavutil.mavlink_connection(str(path), dialect="common", robust_parsing=True)
    out = {}
    last_us = first_us
    while True:
        m = log.recv_match(blocking=False)
        if m is None:
            break
        t_us = round(m._timestamp * 1e6)
        last_us = max(last_us, t_us)
        if m.get_type() == "LOCAL_POSITION_NED" and m.get_srcComponent() == 1:
            out.setdefault(m.get_srcSystem(), []).append((t_us - first_us, (m.x, m.y, m.z)))
    return out, last_us - first_us


def at_or_before(samples, t_us):
    best = None
    for t, p in samples:
        if t <= t_us:
            best = (t, p)
        else:
            break
    return best


def quiet_time_us(series, around_us: int) -> int:
    """A time near `around_us` with no sample of any vehicle within 2 ms of it, so that the
    tlog's µs stamps read back through a float (pymavlink's `_timestamp`) cannot put a sample on
    the other side of it."""
    stamps = sorted(t for s in series.values() for t, _ in s)
    t = around_us
    while any(abs(s - t) < 2_000 for s in stamps):
        t += 997
    return t


def dash(page, expr: str):
    return page.evaluate(f"() => {{ const d = window.gcsDashboard; return {expr}; }}")


def wait_for(page, what: str, expr: str, timeout_s: float):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = dash(page, expr)
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; page errors: {page.errors}; "
                         f"replay: {dash(page, 'd.replay')}")


def record_flight(request, processes, free_ports, gcs, rec_dir: Path) -> None:
    conf = web_conftest(request)
    proc, base = conf._start_demo(processes, free_ports, gcs, ("--record", rec_dir, "--hold-after-s", "100000"))
    deadline = time.monotonic() + 60
    while True:
        s = json.loads(urllib.request.urlopen(base + "api/state", timeout=5).read())
        if s.get("t_law_s") is not None and s["t_law_s"] >= RECORD_S:
            break
        assert time.monotonic() < deadline, f"the demo did not fly {RECORD_S} s of law time: {s.get('t_law_s')}"
        time.sleep(0.5)
    conf._interrupt(proc)
    assert proc.poll() is not None, "gcs demo did not stop"
    assert (rec_dir / "flight.tlog").stat().st_size > 0


def start_replay(processes, free_ports, gcs, rec_dir: Path) -> str:
    help_text = __import__("subprocess").run([gcs, "replay", "--help"], capture_output=True, text=True, timeout=10).stdout
    for option in ("--api", "--paused", "--speed", "--config"):
        assert option in help_text, f"gcs replay --help does not mention {option}"
    addr = f"127.0.0.1:{free_ports(1)}"
    proc = processes.start([gcs, "replay", rec_dir, "--api", addr, "--paused"], name="gcs-replay")
    base = f"http://{addr}/"
    deadline = time.monotonic() + 30
    while True:
        assert proc.poll() is None, f"gcs replay exited with {proc.returncode}:\n{processes.output(proc)[-3000:]}"
        try:
            status, health = http("GET", base + "api/health")
            if status == 200:
                assert health["mode"] == "replay", health
                return base
        except (urllib.error.URLError, OSError):
            pass
        assert time.monotonic() < deadline, f"no answer from {base}api/health:\n{processes.output(proc)[-3000:]}"
        time.sleep(0.2)


def test_a_recorded_flight_replays_in_the_browser(request, processes, free_ports, gcs_bin, open_page, tmp_path):
    rec_dir = tmp_path / "recording"
    record_flight(request, processes, free_ports, gcs_bin, rec_dir)
    series, length_us = tlog_positions(rec_dir / "flight.tlog")
    assert sorted(series) == sorted(NAMES), f"vehicles in the tlog: {sorted(series)}"

    base = start_replay(processes, free_ports, gcs_bin, rec_dir)
    page = open_page(base)
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    try:
        _replay_in_the_page(page, base, rec_dir, series, length_us)
    except BaseException:
        page.screenshot(path=str(ARTIFACTS / "replay-failure.png"), full_page=True)
        raise
    page.screenshot(path=str(ARTIFACTS / "replay.png"), full_page=True)
    assert not page.errors, f"errors in the page: {page.errors}"


def _replay_in_the_page(page, base, rec_dir, series, length_us):
    wait_for(page, "the first snapshot drawn", "d && d.ready", 30)
    wait_for(page, "the replay bar", "d.mode === 'replay' && d.replay !== null", 15)
    assert page.locator("[data-testid=replay-bar]").is_visible()
    state = dash(page, "d.replay")
    assert state["dir"] == str(rec_dir), state
    assert abs(state["duration_s"] * 1e6 - length_us) <= 2, (state["duration_s"], length_us)
    # law.csv named the vehicles by their system ids (found through the setpoints they were sent).
    assert {v["system_id"]: v["name"] for v in state["vehicles"]} == NAMES, state["vehicles"]
    assert all(v["law_rows"] > 0 for v in state["vehicles"]), state["vehicles"]
    assert page.locator("[data-testid^=vehicle-row-]").count() == 4

    # A chosen time in the formation flight, moved to with the slider.
    t_us = quiet_time_us(series, int(0.6 * length_us) if length_us < 25e6 else 12_345_678)
    t_s = t_us / 1e6
    page.evaluate("""(t) => { const s = document.querySelector('[data-testid=replay-slider]');
        s.value = String(t); s.dispatchEvent(new Event('input')); s.dispatchEvent(new Event('change')); }""", t_s)
    wait_for(page, f"the page at t = {t_s} s", f"d.snapshot && Math.abs(d.snapshot.t_s - {t_s}) < 1e-6 && d.replay.t_s === d.snapshot.t_s", 10)
    shown = dash(page, "Object.fromEntries(d.snapshot.vehicles.map(v => [v.name, v.p_m]))")
    for sysid, name in NAMES.items():
        expected = at_or_before(series[sysid], t_us)
        assert expected is not None, f"no position of {name} before {t_s} s"
        assert t_us - expected[0] < 100_000, f"{name}'s last position is {(t_us - expected[0]) / 1e3} ms old at {t_s} s"
        got = shown[name]
        assert got is not None, f"the page shows no position of {name}"
        err = max(abs(a - b) for a, b in zip(got, expected[1]))
        assert err <= POSITION_TOLERANCE_M, f"{name} at {t_s} s: page {got}, tlog {expected[1]} (off by {err} m)"
        alt = page.locator(f"[data-testid=vehicle-row-{name}] td").nth(3).inner_text()
        assert alt == f"{-expected[1][2]:.1f}", f"{name}'s altitude shown as {alt!r}, tlog {-expected[1][2]:.1f}"
    assert dash(page, "d.snapshot.vehicles.every(v => v.phase === 'flying' && v.in_law)"), \
        dash(page, "d.snapshot.vehicles.map(v => v.phase)")
    # The plots start again from the history before the cursor.
    wait_for(page, "the history up to the cursor", f"d.history && d.history.to_s !== null && Math.abs(d.history.to_s - {t_s}) < 0.21", 10)

    # Play moves the clock, pause stops it.
    page.click("[data-testid=replay-play]")
    wait_for(page, "the clock to move", f"d.replay.playing && d.snapshot.t_s > {t_s} + 0.3", 10)
    page.click("[data-testid=replay-play]")
    wait_for(page, "the pause", "d.replay && !d.replay.playing", 5)
    paused_at = dash(page, "d.replay.t_s")
    time.sleep(0.6)
    assert dash(page, "d.snapshot.t_s") == paused_at, "the clock moved while paused"
    snap_before = json.dumps(http("GET", base + "api/state")[1]["vehicles"], sort_keys=True)

    # Every mutating request is refused, with the reason, and changes nothing.
    mutating = [
        ("PUT", "api/formation", {"preset": "line"}),
        ("PUT", "api/reference", {"reference": {"kind": "hold"}}),
        ("PUT", "api/gains", {"k_d": 4.0}),
        ("POST", "api/transition/cancel", {}),
        *[("POST", f"api/fleet/{a}", {}) for a in ("start", "hold", "resume", "land")],
        *[("POST", f"api/vehicles/uav1/{a}", {}) for a in ("hold", "resume", "land")],
        # Whatever the body or the route, before anything is read.
        ("PUT", "api/formation", {"no such field": 1}),
        ("POST", "api/fleet/bogus", None),
    ]
    for method, path, body in mutating:
        status, answer = http(method, base + path, body)
        assert status == 409, f"{method} /{path}: {status} {answer}"
        err = answer["error"]
        assert err["status"] == 409 and err["field"] == "replay", f"{method} /{path}: {answer}"
        assert f"this is a replay of {rec_dir}; {REFUSAL}" in err["reason"], f"{method} /{path}: {answer}"
    # From the page's own fleet button too: the refusal is shown with its reason.
    page.click("[data-fleet-action=land]")
    result = page.locator("#command-result")
    result.locator("[data-testid=refusal-reason]").wait_for(timeout=5000)
    assert REFUSAL in result.inner_text(), result.inner_text()
    assert "409" in result.inner_text(), result.inner_text()
    status, after = http("GET", base + "api/state")
    assert json.dumps(after["vehicles"], sort_keys=True) == snap_before, "a refused request changed the state"
    assert http("GET", base + "api/replay")[1]["t_s"] == paused_at
    # The replay's own control refuses what is out of the recording.
    status, answer = http("PUT", base + "api/replay", {"t_s": length_us / 1e6 + 5})
    assert status == 422 and answer["error"]["field"] == "t_s", answer
    assert not math.isnan(paused_at)
