"""The dashboard on the station of a decentralised fleet (docs/api.md §12), in a browser: four
`gcs agent`s fly `vehicle-sim --vehicles 4` over Zenoh on loopback and `gcs run` on the same
configuration (its `[decentralised]` section) is their station, serving the API and the
dashboard. The page says it is a station, shows every vehicle flying with its position, offers
no per-vehicle command and no start (each agent holds its own vehicle: the buttons are disabled
and say why), and its formation, hold, resume and land buttons fly the fleet through the
station's plans.
"""

import json
import time
import urllib.error

from test_dashboard import api_get, api_send, clear_result, dash, submitted, wait_flying, wait_for

NAMES = ["uav1", "uav2", "uav3", "uav4"]
# The agents' formation: vehicle-sim's 3 m spawn grid spread to a 3.5 m square (as
# gcs/tests/support/processes.rs flies it), on a square graph, no reference velocity.
OFFSETS_M = [(0.0, 0.0), (0.0, 3.5), (3.5, 0.0), (3.5, 3.5)]
EDGES = [(0, 1), (1, 3), (3, 2), (2, 0)]
# Converged from the spawn grid about 15 s after engaging, and after a blend about 12 s after
# its end (docs/design.md §19.5); the error's bound once there, m.
CONVERGED_M = 0.05
CONVERGE_BUDGET_S = 60.0
# The ports this test picks: below Linux's ephemeral range (32768-60999), which every outgoing
# connection draws from (an agent's to another could take a listener's port before it binds).
BELOW_EPHEMERAL = (20000, 32000)


def fleet_config(udp_base: int, zenoh_ports: list[int], epoch_s: float) -> str:
    text = (
        "[service]\nrate_hz = 50\ntelemetry_rate_hz = 50\nstale_after_s = 0.5\n"
        "setpoint_warmup_s = 1.5\nready_timeout_s = 60\nstatus_every_s = 5\napi = \"off\"\n\n"
        "[reference]\nkind = \"hold\"\n\n[safety]\nmin_separation_m = 0.0\n\n"
        "[gains]\nlambda = 5.0\nl_p = 8.0\nl_v = 3.0\nk_d = 5.0\nk_beta = 20.0\nk_q = 20.0\n"
        "k_omega = 30.0\nk_theta1 = 2.0\nk_theta2 = 2.0\ng_mps2 = 9.81\n\n"
    )
    for j, name in enumerate(NAMES):
        text += (
            f"[[vehicle]]\nname = \"{name}\"\naddress = \"udpin:127.0.0.1:{udp_base + j}\"\n"
            f"system_id = {j + 1}\nmass_kg = 1.5\nthrust_max_n = 30.0\n"
            f"inertia_kgm2 = [0.029, 0.029, 0.055]\noffset_m = [{OFFSETS_M[j][0]}, {OFFSETS_M[j][1]}, 0.0]\n\n"
        )
    for a, b in EDGES:
        text += f"[[edge]]\na = \"{NAMES[a]}\"\nb = \"{NAMES[b]}\"\nk = 1.0\n\n"
    endpoints = [f"\"tcp/127.0.0.1:{p}\"" for p in zenoh_ports]
    text += f"[decentralised]\nfleet = \"web\"\nepoch_unix_s = {epoch_s:.6f}\nconnect = [{', '.join(endpoints)}]\n"
    # A full mesh of peers: each agent listens on its port and connects to those before it.
    for j, name in enumerate(NAMES):
        text += f"[decentralised.agents.{name}]\nlisten = [{endpoints[j]}]\nconnect = [{', '.join(endpoints[:j])}]\n"
    return text


def start_station_fleet(processes, free_ports, gcs_bin, sim_bin, tmp_path) -> str:
    """The simulator, the four agents and the station; the dashboard's URL once the API answers."""
    udp_base = free_ports(4, *BELOW_EPHEMERAL)
    zenoh_ports = [free_ports(1, *BELOW_EPHEMERAL) for _ in NAMES]
    config = tmp_path / "fleet.toml"
    config.write_text(fleet_config(udp_base, zenoh_ports, time.time()))
    for name in NAMES:
        processes.start([gcs_bin, "agent", "--config", config, "--vehicle", name, "--land-at-law-s", 100000,
                         "--land-timeout-s", 40], name=f"agent-{name}", stop_timeout_s=10.0)
    processes.start([sim_bin, "--vehicles", 4, "--scenario", "hover", "--local-origin", "common",
                     "--ready-delay-s", 0.5, "--status-period-s", 0, "--no-gcs-link",
                     "--onboard-local-base", 0, "--onboard-remote-base", udp_base], name="vehicle-sim")
    addr = f"127.0.0.1:{free_ports(1, *BELOW_EPHEMERAL)}"
    station = processes.start([gcs_bin, "run", "--config", config, "--api", addr], name="station",
                              stop_timeout_s=10.0)
    base = f"http://{addr}/"
    deadline = time.monotonic() + 30.0
    while True:
        assert station.poll() is None, f"the station exited with {station.returncode}:\n{processes.output(station)[-3000:]}"
        try:
            if api_get(base, "api/health")["mode"] == "station":
                return base
        except (urllib.error.URLError, OSError, ValueError, KeyError):
            pass
        assert time.monotonic() < deadline, f"no answer from {base}api/health within 30 s:\n{processes.output(station)[-3000:]}"
        time.sleep(0.2)


def wait_converged(page, what: str, budget_s: float = CONVERGE_BUDGET_S):
    wait_for(page, what, f"d.snapshot.formation_transition === null && d.snapshot.formation_error_m !== null "
                         f"&& d.snapshot.formation_error_m < {CONVERGED_M}", budget_s)


def test_the_dashboard_flies_a_decentralised_fleet_from_its_station(processes, free_ports, gcs_bin, sim_bin,
                                                                   tmp_path, open_page):
    base = start_station_fleet(processes, free_ports, gcs_bin, sim_bin, tmp_path)
    page = open_page(base)
    wait_flying(page)
    # It says what it is, and what it cannot do says why before a click.
    wait_for(page, "the header to name the station", "document.getElementById('connection').textContent === 'live · station'", 10)
    for n in NAMES:
        row = page.locator(f"[data-testid=vehicle-row-{n}]")
        for action in ("hold", "resume", "land"):
            b = row.locator(f"[data-testid=vehicle-{action}-{n}]")
            assert b.is_disabled(), f"{n} {action} is offered"
            assert "gcs agent holds its own link" in b.get_attribute("title"), b.get_attribute("title")
        assert page.locator(f"[data-testid=link-badge-{n}]").get_attribute("data-state") == "ok"
    start = page.locator("[data-testid=fleet-start]")
    assert start.count() == 0 or start.is_disabled(), "the fleet's start is offered"
    # Every vehicle's position, from the agents' law states.
    positions = dash(page, "d.snapshot.vehicles.map(v => v.p_m)")
    assert all(isinstance(p, list) and len(p) == 3 for p in positions), positions
    # And what each vehicle's law computes, as its agent sends it: the thrust column filled.
    wait_for(page, "every vehicle's thrust shown",
             "d.snapshot.vehicles.every(v => typeof v.thrust_norm === 'number' && Array.isArray(v.v_est_mps))", 5)
    for n in NAMES:
        cell = page.locator(f"[data-testid=vehicle-row-{n}] td").nth(5).inner_text().strip()
        assert 0.3 < float(cell) < 0.7, f"{n}: thrust cell {cell!r}"

    wait_converged(page, "the spawn grid to converge to the square")

    # A formation change from the page: the line preset, published as a plan, flown.
    page.click("[data-testid=preset-line]")
    page.fill("[data-testid=preset-spacing]", "3.5")
    clear_result(page, "formation-result")
    page.click("[data-testid=apply-formation]")
    r = submitted(page, "formation-result")
    assert r["state"] == "ok", r
    answer = dash(page, "d.lastFormationAnswer")
    assert api_get(base, "api/formation")["offsets_m"] == answer["answer"]["offsets_m"]
    wait_for(page, "the line's blend to start", "d.snapshot.formation_transition !== null", 10)
    wait_converged(page, "the fleet to fly the line", answer["answer"]["transition_s"] + CONVERGE_BUDGET_S)
    line_error = dash(page, "d.snapshot.formation_error_m")
    print(f"the line from the station's page: {r['text']}; error {line_error:.4f} m")

    # The fleet's hold and resume, answered per vehicle by the plan that carries them.
    clear_result(page, "command-result")
    page.click("[data-testid=fleet-hold]")
    r = submitted(page, "command-result")
    assert r["state"] == "ok" and all(f"✓ {n}" in r["text"] for n in NAMES), r
    assert "published as plan" in r["text"], r
    wait_for(page, "every vehicle held", "d.snapshot.vehicles.every(v => v.phase === 'holding' && !v.in_law)", 15)
    clear_result(page, "command-result")
    page.click("[data-testid=fleet-resume]")
    r = submitted(page, "command-result")
    assert r["state"] == "ok" and all(f"✓ {n}" in r["text"] for n in NAMES), r
    wait_flying(page, 40)
    wait_converged(page, "the line again after the resume")

    # A per-vehicle command sent anyway (a script, not the page) is refused with the reason.
    status, body = api_send(base, "POST", "api/vehicles/uav1/hold", {})
    assert status == 422, (status, body)
    assert "no MAVLink link" in json.dumps(body), body

    # Landed from the page.
    page.on("dialog", lambda d: d.accept())
    clear_result(page, "command-result")
    page.click("[data-testid=fleet-land]")
    r = submitted(page, "command-result")
    assert r["state"] == "ok", r
    wait_for(page, "every vehicle landing or landed",
             "d.snapshot.vehicles.every(v => !v.in_law && ['landing', 'lost', 'ready'].includes(v.phase))", 20)
    assert not page.errors, f"errors in the page: {page.errors}"
