"""The exit status of `gcs run` says how the flight went (README, `gcs --help`): 0 when every
vehicle flew and is down, 3 when a vehicle was lost on the way (and every vehicle is down all
the same). Both flights start on the ground, as PX4 SIH does: config/px4-sitl.toml against
`vehicle-sim --airframe px4-sih`, with PX4's takeoff, the formation, and the landing."""

import re
import time

from gcstools import ROOT

PX4_SITL = ROOT / "config" / "px4-sitl.toml"


def _config(tmp_path, ports):
    text = PX4_SITL.read_text()
    text, n = re.subn(
        r'"udpin:127\.0\.0\.1:1454(\d)"',
        lambda m: f'"udpin:127.0.0.1:{ports.onboard_remote + int(m.group(1))}"',
        text,
    )
    assert n == 4, f"expected 4 vehicle addresses in {PX4_SITL}, found {n}"
    path = tmp_path / "px4-sitl.toml"
    path.write_text(text)
    return path


def _fly(processes, sim_bin, gcs_bin, port_scheme, tmp_path, sim_args=()):
    ports = port_scheme(4)
    cfg = _config(tmp_path, ports)
    gcs = processes.start(
        [gcs_bin, "run", "--config", cfg, "--duration-s", 32, "--land-timeout-s", 60, "--no-api"],
        name="gcs", stop_timeout_s=70.0,
    )
    sim = processes.start(
        [sim_bin, "--airframe", "px4-sih", "--vehicles", 4, "--ready-delay-s", 0.5,
         "--status-period-s", 0, *ports.args(), *sim_args],
        name="sim",
    )
    t0 = time.monotonic()
    code = gcs.wait(timeout=110)
    log = processes.output(gcs)
    return code, log, time.monotonic() - t0, sim


def test_a_flight_from_the_ground_that_lands_everywhere_exits_0(processes, sim_bin, gcs_bin, port_scheme, tmp_path):
    code, log, took, _ = _fly(processes, sim_bin, gcs_bin, port_scheme, tmp_path)
    assert code == 0, f"exit {code} after {took:.0f} s:\n{log[-4000:]}"
    assert log.count("NAV_TAKEOFF") >= 4 or "took off" in log, f"no takeoff in the log:\n{log[-3000:]}"
    assert "every vehicle is down" in log


def test_a_vehicle_lost_on_the_way_makes_the_exit_3(processes, sim_bin, gcs_bin, port_scheme, tmp_path):
    # uav2's link is cut for 3 s once the formation flies: it goes stale, PX4's failsafe holds
    # it, its telemetry returns and it rejoins; at the end every vehicle lands.
    code, log, took, _ = _fly(
        processes, sim_bin, gcs_bin, port_scheme, tmp_path, sim_args=["--link-cut", "1@22+3"]
    )
    assert "uav2: Stale" in log, f"uav2 was never lost:\n{log[-4000:]}"
    assert code == 3, f"exit {code} after {took:.0f} s:\n{log[-4000:]}"
    assert "exit 3: vehicles lost, failed or never flown: uav2" in log
