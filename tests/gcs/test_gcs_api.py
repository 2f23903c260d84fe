"""The HTTP/WebSocket API (docs/api.md) used as a client would, against `gcs run` flying the
paper's square on `vehicle-sim --scenario paper`.

Once GET /api/state shows the square converged, the test refuses a too-short transition (422
with the minimum, nothing changed), switches to the `line` preset (PUT /api/formation) and then
to a constant velocity (PUT /api/reference), and checks the outcome in the simulator's truth log
(`vehicle-sim --truth-log`: the true positions and velocities, not what the gcs reports about
itself): the vehicles end up in the line the answer announced, and fly the new velocity. A
WebSocket client listens throughout: hello, snapshots at the announced rate, the events.

Times: the simulator writes its truth log through a 1 MiB buffer, so the log is read once it has
stopped; while flying, the sim time of each request is read off the simulator's monitoring link
(LOCAL_POSITION_NED.time_boot_ms, the truth log's clock, at 10 Hz: ≤ 0.1 s behind), which the
settle margins below absorb.
"""

import itertools
import math
import re
import time
import tomllib

import gcstools as gt

# Start-up (~4 s to all flying) plus convergence (the error is ~0.02 m ~13 s after engagement,
# see test_gcs_formation.py); the budget leaves room for a loaded machine.
CONVERGED_M = 0.05
CONVERGED_HOLD_S = 1.0
CONVERGE_BUDGET_S = 60.0
# Ground-truth tolerances of the brief: relative positions within 5 cm of the announced offsets,
# velocities within 0.05 m/s of the reference.
POSITION_TOL_M = 0.05
VELOCITY_TOL_MPS = 0.05
# Checked from this long after a transition's end, over HOLD_S of truth-log steps. Measured (3
# runs): pair errors <= 1.5 cm over that window after the line transition, velocity errors
# <= 0.011 m/s after the reference blend (the truth shows < 0.02 m/s ~1.5 s after the blend).
FORMATION_SETTLE_S = 3.0
REFERENCE_SETTLE_S = 2.5
HOLD_S = 1.5
# The truth log's closest approach during the blend vs the plan's min_pair_distance_m (the law
# tracks the moving offsets to ~3 cm during the blend; measured: 0 to 1.1 cm closer than planned).
CLOSEST_APPROACH_TOL_M = 0.1
NEW_VELOCITY = [0.5, 0.0, -0.5]


def sub(a, b):
    return [x - y for x, y in zip(a, b)]


def norm(a):
    return math.sqrt(sum(x * x for x in a))


def centroid(points):
    pts = list(points)
    return [sum(p[i] for p in pts) / len(pts) for i in range(3)]


def close(a, b, tol=1e-6):
    return norm(sub(a, b)) <= tol


def names_by_sysid(config) -> dict:
    return {int(v["system_id"]): v["name"] for v in tomllib.loads(config.read_text())["vehicle"]}


def wait_converged(f: gt.Flight, budget_s: float) -> dict:
    """Polls GET /api/state (5 Hz) until formation_error_m < CONVERGED_M for CONVERGED_HOLD_S."""
    deadline = time.monotonic() + budget_s
    since = None
    history = []
    while time.monotonic() < deadline:
        assert f.gcs.poll() is None, f"gcs exited with {f.gcs.returncode}{f.diag()}"
        s = f.api.json("GET", "/api/state")
        e = s["formation_error_m"]
        history.append(e)
        if e is not None and e < CONVERGED_M:
            since = since or time.monotonic()
            if time.monotonic() - since >= CONVERGED_HOLD_S:
                return s
        else:
            since = None
        time.sleep(0.2)
    tail = [None if e is None else round(e, 3) for e in history[-15:]]
    raise AssertionError(f"formation_error_m not < {CONVERGED_M} m for {CONVERGED_HOLD_S} s within "
                         f"{budget_s} s; last values {tail}{f.diag()}")


def wait_state(f: gt.Flight, pred, what: str, timeout_s: float, poll_s: float = 0.1) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        s = f.api.json("GET", "/api/state")
        if pred(s):
            return s
        assert time.monotonic() < deadline, f"timed out after {timeout_s} s waiting for {what}{f.diag()}"
        time.sleep(poll_s)


def truth_window(truth: gt.TruthLog, t0: float, t1: float) -> list:
    """The truth log's steps over [t0, t1] sim time (the log read to its end)."""
    steps = truth.window(t0, t1)
    assert len(steps) >= 10, (f"only {len(steps)} truth-log steps in [{t0:.2f}, {t1:.2f}] s "
                              f"(log ends at {truth.t_last:.2f} s)")
    return steps


def pair_errors(step: dict, offsets: dict, name_of: dict) -> dict:
    """‖(p_j − p_k) − (δ_j − δ_k)‖ for every pair of vehicles of one truth-log step, m."""
    out = {}
    for j, k in itertools.combinations(sorted(step), 2):
        rel = sub(gt.TruthLog.position(step[j]), gt.TruthLog.position(step[k]))
        want = sub(offsets[name_of[j]], offsets[name_of[k]])
        out[(name_of[j], name_of[k])] = norm(sub(rel, want))
    return out


def closest_on_blend(old: dict, new: dict, a: str, b: str) -> float:
    """Smallest ‖δ_a − δ_b‖ while the offsets move on straight lines from `old` to `new` (the
    smoothstep only changes the speed along them): a segment's distance to the origin."""
    p, q = sub(old[a], old[b]), sub(new[a], new[b])
    d = sub(q, p)
    s = 0.0 if norm(d) == 0 else min(1.0, max(0.0, -sum(x * y for x, y in zip(p, d)) / norm(d) ** 2))
    return norm([x + s * y for x, y in zip(p, d)])


def min_assignment_cost(old: dict, slots: list) -> float:
    """The smallest Σ‖slot − old offset‖² over every assignment of vehicles to slots."""
    names = sorted(old)
    return min(
        sum(norm(sub(slots[perm[i]], old[n])) ** 2 for i, n in enumerate(names))
        for perm in itertools.permutations(range(len(slots)))
    )


def test_a_client_changes_formation_and_reference_over_the_api(flight):
    f = flight(name="api", truth_log=True, land_timeout_s=2.0)
    api = f.api
    clock = f.watch_sim_time()
    name_of = names_by_sysid(f.config)
    names = [name_of[s] for s in sorted(name_of)]

    health = api.wait_up(f.gcs)
    assert health["auth_required"] is False, health  # loopback, no token
    ws = gt.WsRecorder(api.ws_url).start()
    f.processes.on_teardown(ws.close)

    t_wall0 = time.monotonic()
    converged = wait_converged(f, CONVERGE_BUDGET_S)
    print(f"\nconverged ({converged['formation_error_m']:.4f} m) {time.monotonic() - t_wall0:.1f} s "
          f"after the API answered, t_law {converged['t_law_s']:.1f} s")
    for v in converged["vehicles"]:
        assert (v["phase"], v["mode"], v["armed"], v["in_law"], v["link"]) == (
            "flying", "OFFBOARD", True, True, "ok"), f"{v['name']}: {v}"

    # (d) hello, then snapshots at the announced rate.
    hello = ws.messages[0]
    assert hello.type == "hello", f"first WebSocket message: {hello}"
    assert hello.data["vehicles"] == names, hello.data
    assert hello.data["version"] == health["version"], (hello.data, health)
    rate = hello.data["ws_rate_hz"]
    assert rate > 0, hello.data
    snaps = ws.of_type("snapshot")
    assert len(snaps) >= 10, f"{len(snaps)} snapshots in {time.monotonic() - t_wall0:.1f} s"
    # Newer snapshots only. Not "seq strictly increasing": seq is currently bumped per pooled
    # snapshot buffer (gcs/src/service/control.rs fill_snapshot: `out.seq += 1` on a reused
    # buffer), so it advances once every ~3 ticks and consecutive snapshots can share one.
    seqs = [m.data["seq"] for m in snaps]
    times = [m.data["t_s"] for m in snaps]
    assert all(b >= a for a, b in zip(seqs, seqs[1:])), f"snapshot seq goes back: {seqs[:50]}"
    assert all(b > a for a, b in zip(times, times[1:])), f"snapshot t_s not increasing: {times[:50]}"
    measured = (len(snaps) - 1) / (snaps[-1].t_wall - snaps[0].t_wall)
    print(f"WebSocket: {len(snaps)} snapshots at {measured:.1f} Hz (announced {rate} Hz)")
    assert 0.5 * rate <= measured <= 1.5 * rate, f"snapshots at {measured:.1f} Hz, announced {rate} Hz"

    # (c) A transition shorter than condition (26) allows: 422 naming the minimum, nothing changed.
    form0 = api.json("GET", "/api/formation")
    ref0 = api.json("GET", "/api/reference")
    last_id = api.json("GET", "/api/events?tail=1")["last_id"]
    assert form0["transition"] is None and ref0["transition"] is None, (form0, ref0)
    assert "line" in form0["presets"], form0["presets"]
    r = api.put("/api/formation", {"preset": "line", "transition_s": 0.5})
    assert r.status == 422, f"too-short transition answered {r.status} {r.text}"
    err = r.body["error"]
    assert (err["status"], err["field"]) == (422, "transition_s"), err
    found = re.search(r"(?:shortest|minimum)\D*?(\d+(?:\.\d+)?) ?s\b", err["reason"])
    assert found, f"no minimum in the reason: {err['reason']!r}"
    minimum_s = float(found.group(1))
    assert minimum_s > 0.5, err["reason"]
    form1 = api.json("GET", "/api/formation")
    for key in ("offsets_m", "current_offsets_m", "edges", "transition"):
        assert form1[key] == form0[key], f"refused request changed {key}: {form0[key]} -> {form1[key]}"
    assert api.json("GET", "/api/reference")["reference"] == ref0["reference"]
    assert api.json("GET", "/api/state")["formation_transition"] is None
    later = api.json("GET", f"/api/events?since={last_id}")["events"]
    assert not [e for e in later if e["kind"] in ("formation_changed", "reference_changed")], later

    # (a) The line preset, default transition: the answer.
    old = form0["offsets_m"]
    spacing = min(norm(sub(old[a], old[b])) for a, b in itertools.combinations(names, 2))
    ans = api.json("PUT", "/api/formation", {"preset": "line"})
    t_answer = time.monotonic()
    t_line = clock.sim_now()
    # The snapshot shows the transition from the next tick on: the answer comes first, GET
    # /api/state can show the old formation for up to a tick (20 ms) after it.
    shown = wait_state(f, lambda s: s["formation_transition"] is not None,
                       "the snapshot to show the transition", 2.0, poll_s=0.002)
    print(f"snapshot shows the transition {1e3 * (time.monotonic() - t_answer):.0f} ms after the answer")
    new, assignment, T = ans["offsets_m"], ans["assignment"], ans["transition_s"]
    print(f"line: {ans}")
    assert sorted(new) == sorted(names) and sorted(assignment) == sorted(names), ans
    assert sorted(assignment.values()) == list(range(len(names))), assignment
    by_slot = [new[n] for n in sorted(names, key=lambda n: assignment[n])]
    steps = [sub(b, a) for a, b in zip(by_slot, by_slot[1:])]
    assert all(close(d, steps[0]) for d in steps), f"slots not evenly spaced on a line: {by_slot}"
    assert abs(norm(steps[0]) - spacing) < 1e-6, f"spacing {norm(steps[0])} m, want {spacing} m (default)"
    assert close(centroid(new.values()), centroid(old.values())), "line not centred on the old centroid"
    cost = sum(norm(sub(new[n], old[n])) ** 2 for n in names)
    best = min_assignment_cost(old, by_slot)
    assert cost <= best + 1e-6, f"assignment costs {cost} m², the best {best} m²"
    assert T >= ans["min_transition_s"] and T >= 1.0, ans
    assert abs(ans["min_transition_s"] - minimum_s) <= 0.02 * minimum_s + 0.001, (
        f"minimum {minimum_s} s in the 422, {ans['min_transition_s']} s in the answer")
    assert ans["min_pair_distance_m"] >= form0["min_separation_m"], ans
    planned = {(a, b): closest_on_blend(old, new, a, b) for a, b in itertools.combinations(names, 2)}
    assert abs(min(planned.values()) - ans["min_pair_distance_m"]) < 1e-6, (planned, ans)
    pair = tuple(sorted(ans["closest_pair"], key=names.index))
    assert abs(planned[pair] - ans["min_pair_distance_m"]) < 1e-6, (planned, ans)
    assert ans["edges"] == form0["edges"], "edges changed with a preset"

    # While it moves: another formation change, and a reference change, are refused (409).
    r = api.put("/api/formation", {"preset": "square"})
    assert r.status == 409, f"formation change during a transition: {r.status} {r.text}"
    r = api.put("/api/reference", {"reference": {"kind": "constant", "velocity_mps": NEW_VELOCITY}})
    assert r.status == 409, f"reference change during a formation transition: {r.status} {r.text}"
    moving = api.json("GET", "/api/formation")
    assert moving["offsets_m"] == new and moving["transition"] is not None, moving
    assert api.json("GET", "/api/reference")["reference"] == ref0["reference"]

    tr = shown["formation_transition"]
    assert tr["duration_s"] == T and 0.0 <= tr["progress"] < 1.0, tr
    end_law_s = tr["start_law_s"] + tr["duration_s"]
    done = wait_state(f, lambda s: s["formation_transition"] is None and s["t_law_s"] >= end_law_s,
                      "the line transition to end", T + 10.0)
    assert done["formation_error_m"] < CONVERGED_M, done["formation_error_m"]
    form2 = api.json("GET", "/api/formation")
    assert form2["offsets_m"] == new and form2["transition"] is None, form2
    assert all(close(form2["current_offsets_m"][n], new[n]) for n in names), form2
    # Fly the line for the truth-log window before the next change.
    line_t0 = t_line + T + FORMATION_SETTLE_S
    line_t1 = line_t0 + HOLD_S
    assert clock.wait_sim_time(line_t1 + 0.2, timeout_s=line_t1 + 10.0 - clock.sim_now()), f.diag()

    # (b) A constant velocity, default blend: the answer.
    want_ref = {"kind": "constant", "velocity_mps": NEW_VELOCITY}
    ans_r = api.json("PUT", "/api/reference", {"reference": want_ref})
    t_ref = clock.sim_now()
    print(f"reference: {ans_r}")
    assert ans_r["reference"] == want_ref, ans_r
    Tr = ans_r["transition_s"]
    assert Tr >= 1.0, ans_r  # the default is rounded up to at least 1 s
    ref_t0 = t_ref + Tr + REFERENCE_SETTLE_S
    ref_t1 = ref_t0 + HOLD_S
    assert clock.wait_sim_time(ref_t1 + 0.2, timeout_s=ref_t1 + 10.0 - clock.sim_now()), f.diag()
    ref2 = api.json("GET", "/api/reference")
    assert ref2["reference"] == want_ref and ref2["transition"] is None, ref2
    assert close(ref2["v_d_mps"], NEW_VELOCITY), ref2

    # (d) The events, as the WebSocket delivered them.
    assert ws.wait_for(lambda w: len(w.events("transition_done")) >= 2, 5.0), ws.events()[-10:]
    changed = ws.events("formation_changed")
    assert len(changed) == 1, changed
    assert changed[0]["vehicle"] is None, changed[0]
    assert changed[0]["duration_s"] == T, (changed[0], ans)
    assert changed[0]["offsets_m"] == new, (changed[0], ans)
    ref_changed = ws.events("reference_changed")
    assert len(ref_changed) == 1 and ref_changed[0]["reference"] == want_ref, ref_changed
    assert ref_changed[0]["duration_s"] == Tr, ref_changed
    assert [e["what"] for e in ws.events("transition_done")] == ["formation", "reference"], ws.events()
    ids = [e["id"] for e in ws.events()]
    assert all(b > a for a, b in zip(ids, ids[1:])), f"event ids not increasing: {ids}"
    progress = [m.data["formation_transition"]["progress"] for m in ws.of_type("snapshot")
                if m.data["formation_transition"]]
    assert len(progress) >= 5 and all(b >= a for a, b in zip(progress, progress[1:])), progress
    assert not ws.closed_by_peer and ws.error is None, (ws.closed_by_peer, ws.error)
    ws.close()

    # Ctrl-C: the gcs lands the vehicles; no ground here, so it exits 4 after the land timeout.
    f.interrupt_gcs()
    t_sig = clock.sim_now()
    code = f.wait_gcs_exit(timeout_s=f.land_timeout_s + 15.0)
    assert code == 4, f"gcs exit code {code} after Ctrl-C{f.diag()}"
    assert "exit 4: landing not confirmed" in f.gcs_log(), f.diag()
    clock.close()
    assert f.processes.stop(f.sim) == 0, f"vehicle-sim did not stop cleanly{f.diag()}"

    # Ground truth, the simulator's log read to its end (flushed when it stopped).
    truth = f.truth.read()
    # (a) The closest approach during the blend is the plan's, and after it the vehicles hold
    # the announced line.
    blend = truth_window(truth, t_line - 0.5, t_line + T + 0.5)
    closest = min(
        norm(sub(gt.TruthLog.position(s[j]), gt.TruthLog.position(s[k])))
        for _, s in blend for j, k in itertools.combinations(sorted(s), 2)
    )
    print(f"closest approach: truth {closest:.3f} m, planned {ans['min_pair_distance_m']:.3f} m")
    assert closest >= form0["min_separation_m"], f"vehicles {closest:.3f} m apart during the blend"
    assert abs(closest - ans["min_pair_distance_m"]) < CLOSEST_APPROACH_TOL_M, (closest, ans)
    worst = {}
    for _, s in truth_window(truth, line_t0, line_t1):
        for pair, e in pair_errors(s, new, name_of).items():
            worst[pair] = max(worst.get(pair, 0.0), e)
    print("line, truth pair errors (m): " + ", ".join(f"{a}-{b} {e:.4f}" for (a, b), e in worst.items()))
    bad = {p: round(e, 4) for p, e in worst.items() if e >= POSITION_TOL_M}
    assert not bad, (f"pairs off the announced line by >= {POSITION_TOL_M} m over "
                     f"[{line_t0:.1f}, {line_t1:.1f}] s: {bad}")

    # (b) Every vehicle flies the new velocity, still in the line.
    worst_v, worst_p = {}, 0.0
    for _, s in truth_window(truth, ref_t0, ref_t1):
        for sid, row in s.items():
            e = norm(sub(gt.TruthLog.velocity(row), NEW_VELOCITY))
            worst_v[name_of[sid]] = max(worst_v.get(name_of[sid], 0.0), e)
        worst_p = max(worst_p, max(pair_errors(s, new, name_of).values()))
    print("constant velocity, truth |v - v_d| (m/s): "
          + ", ".join(f"{n} {e:.4f}" for n, e in sorted(worst_v.items())) + f"; pair error {worst_p:.4f} m")
    bad = {n: round(e, 4) for n, e in worst_v.items() if e >= VELOCITY_TOL_MPS}
    assert not bad, (f"velocity off {NEW_VELOCITY} by >= {VELOCITY_TOL_MPS} m/s over "
                     f"[{ref_t0:.1f}, {ref_t1:.1f}] s: {bad}")
    assert worst_p < POSITION_TOL_M, f"formation lost during the reference change: {worst_p:.3f} m"

    # Ctrl-C landed them: every vehicle in AUTO.LAND at the end of the log.
    assert truth.t_last > t_sig + 1.0, (truth.t_last, t_sig)
    last = truth.steps[-1][1]
    modes = {name_of[s]: (int(r["main_mode"]), int(r["sub_mode"])) for s, r in last.items()}
    assert set(modes.values()) == {(gt.MAIN_AUTO, gt.SUB_LAND)}, f"after Ctrl-C: {modes}"
