"""The command line: --help names every option, bad input is refused with a clear message,
Ctrl-C stops cleanly (report printed, truth log complete), status lines, scenario files."""

import csv
import signal
import subprocess
import time

import simtools as st

OPTIONS = [
    "--vehicles", "--scenario", "--physics-hz", "--speed", "--duration-s", "--ready-delay-s",
    "--telemetry-hz", "--gcs-telemetry-hz", "--pack-datagrams", "--port-offset",
    "--onboard-local-base", "--onboard-remote-base", "--gcs-local-base", "--gcs-port", "--no-gcs-link",
    "--local-origin", "--velocity-fields", "--position-noise-std-m", "--attitude-noise-std-rad",
    "--up-loss", "--up-latency-s", "--up-jitter-s", "--up-duplicate",
    "--down-loss", "--down-latency-s", "--down-jitter-s", "--down-duplicate",
    "--link-cut", "--nan-attitude", "--wind-ned-mps", "--gust-std-mps", "--truth-log",
    "--truth-log-every", "--status-period-s", "--param", "--seed", "--report",
    "--system-id-base", "--airframe",
]


def run(sim_bin, *args, timeout=10):
    return subprocess.run([str(sim_bin), *map(str, args)], capture_output=True, text=True, timeout=timeout)


def test_help_names_every_option(sim_bin):
    out = run(sim_bin, "--help")
    assert out.returncode == 0
    for opt in OPTIONS:
        assert opt in out.stdout, opt
    assert "14580" in out.stdout and "14540" in out.stdout and "14550" in out.stdout


def test_bad_input_is_refused_clearly(sim_bin):
    cases = [
        (["--vehicles", "11"], "overlap"),
        (["--scenario", "nowhere"], "scenario"),
        (["--scenario", "paper", "--vehicles", "5"], "4 vehicles"),
        (["--link-cut", "9@1"], "vehicle 9"),
        (["--param", "NOT_A_PARAM=1"], "NOT_A_PARAM"),
        (["--velocity-fields", "maybe"], "velocity"),
        (["--scenario", "missing.toml"], "missing.toml"),
        (["--physics-hz", "5"], "physics"),
        (["--system-id-base", "255"], "1..=254"),
        (["--system-id-base", "0"], "--system-id-base"),
        (["--status-period-s=-1"], "--status-period-s"),
        (["--speed", "nan"], "--speed"),
        (["--airframe", "iris"], "px4-sih"),
    ]
    for args, needle in cases:
        out = run(sim_bin, *args)
        assert out.returncode != 0, args
        assert needle in out.stderr, (args, out.stderr)


def test_ctrl_c_stops_cleanly_with_report_status_lines_and_truth_log(processes, sim_bin, port_scheme, tmp_path):
    ports = port_scheme(2)
    log = tmp_path / "truth.csv"
    proc = processes.start(
        [sim_bin, "--vehicles", 2, "--scenario", "hover", "--status-period-s", 0.5, "--report",
         "--truth-log", log, "--ready-delay-s", 0.2, *ports.args()],
        name="vehicle-sim",
    )
    time.sleep(1.8)
    assert proc.poll() is None
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=5) == 0
    out = processes.output(proc)
    assert "real-time factor" in out and "cpu" in out
    status = [line for line in out.splitlines() if "] vehicle " in line]
    assert len(status) >= 4, out
    assert any("Hold" in line and "armed" in line and "alt" in line for line in status), status
    with open(log) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) >= 2 * 250, len(rows)
    last = rows[-1]
    assert abs(float(last["z_m"]) + 10.0) < 0.5, "the hover scenario holds 10 m"
    assert last["armed"] == "1" and last["main_mode"] == "4" and last["sub_mode"] == "3"


def test_duration_ends_the_run_and_reports_real_time(sim_bin, port_scheme):
    ports = port_scheme(3)
    out = run(sim_bin, "--vehicles", 3, "--duration-s", 2, "--report", "--status-period-s", 0, *ports.args(), timeout=15)
    assert out.returncode == 0, out.stderr
    factor = next(line for line in out.stdout.splitlines() if line.startswith("real-time factor"))
    assert 0.97 < float(factor.split()[-1]) <= 1.01, factor


def test_scenario_file(processes, sim_bin, port_scheme, tmp_path):
    scenario = tmp_path / "two.toml"
    scenario.write_text(
        """
local_origin = "common"
[defaults]
mass_kg = 2.0
thrust_max_n = 40.0
[[vehicle]]
position_ned_m = [1.0, 2.0, 0.0]
[[vehicle]]
position_ned_m = [5.0, -3.0, -4.0]
preset = "paper"
frozen_until_offboard = true
"""
    )
    fleet = st.start_fleet(processes, sim_bin, port_scheme, n=2, args=["--scenario", scenario])
    for link, (x, y, z) in zip(fleet.links, [(1.0, 2.0, 0.0), (5.0, -3.0, -4.0)]):
        m = st.wait_msg(link, "LOCAL_POSITION_NED", timeout_s=3.0)
        assert (round(m.x, 3), round(m.y, 3), round(m.z, 3)) == (x, y, z)
    link = fleet.link(0)
    link.mav.param_request_read_send(1, 1, b"SIM_MASS", -1)
    assert st.wait_msg(link, "PARAM_VALUE", cond=lambda m: m.param_id == "SIM_MASS").param_value == 2.0


def test_px4_sih_airframe_spawns_every_vehicle_on_one_spot(processes, sim_bin, port_scheme):
    fleet = st.start_fleet(processes, sim_bin, port_scheme, n=3, args=["--airframe", "px4-sih"])
    homes = set()
    for link in fleet.links:
        m = st.wait_msg(link, "LOCAL_POSITION_NED", timeout_s=3.0)
        assert (m.x, m.y, m.z) == (0.0, 0.0, 0.0)
        home = st.wait_msg(link, "HOME_POSITION", timeout_s=3.0)
        homes.add((home.latitude, home.longitude, home.altitude))
        link.mav.param_request_read_send(0, 1, b"SIM_MASS", -1)  # to any system
        mass = st.wait_msg(link, "PARAM_VALUE", cond=lambda m: m.param_id == "SIM_MASS")
        assert mass.param_value == 1.0, "PX4 SIH's 1 kg quad"
    assert len(homes) == 1, f"one home for all, as SIH instances have: {homes}"


def test_scheduled_link_cut(processes, sim_bin, port_scheme):
    fleet = st.start_fleet(processes, sim_bin, port_scheme, n=2, args=["--link-cut", "1@1.5+1.5"])
    # Simulated time from vehicle 0's own timestamps: past the start of the cut.
    assert st.wait_msg(fleet.link(0), "ATTITUDE", timeout_s=4.0, cond=lambda m: m.time_boot_ms >= 1600)
    st.drain(fleet.link(1))
    st.drain(fleet.link(0))
    quiet = st.drain(fleet.link(1), 1.0)
    alive = st.drain(fleet.link(0), 0.1)
    assert not quiet, "vehicle 1 is cut"
    assert alive, "vehicle 0 is not"
    assert st.wait_msg(fleet.link(1), "HEARTBEAT", timeout_s=2.5) is not None, "back after the cut"
