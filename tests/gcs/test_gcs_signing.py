"""The shipped signed configuration (config/demo-signed.toml) flown by the real binaries over
UDP: `gcs run` and `vehicle-sim --signing-key-file` with one key, while a process without the key
sends every vehicle a forced disarm, a switch to Land and a zero-thrust setpoint (unsigned and
signed with another key, from the service's own system id) and sends the service unsigned and
wrongly signed positions 1 km away. The formation converges as unsigned (tests/gcs/
test_gcs_formation.py's bound and time), no vehicle leaves armed OFFBOARD, and both sides count
what they dropped: the service in GET /api/state, the simulator in its closing report."""

import re
import secrets
import socket
import threading
import time

from pymavlink.dialects.v20 import common as mavlink2

import gcstools as gt

SIGNED_CONFIG = gt.ROOT / "config" / "demo-signed.toml"
BOUND_M = 0.2  # as the unsigned flight (test_gcs_formation.py)
HOLD_S = 2.0
FLIGHT_BUDGET_S = 25.0
ATTACK_S = 8.0


def _key_file(path, key: bytes):
    path.write_text(key.hex() + "\n")
    path.chmod(0o600)
    return path


def _mav(sysid: int, key=None) -> mavlink2.MAVLink:
    m = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=190 if sysid == 255 else 1)
    if key is not None:
        m.signing.secret_key = key
        m.signing.link_id = 7
        m.signing.sign_outgoing = True
        # Now in 10 µs since 2015: a timestamp the vehicle would accept, were the key right.
        m.signing.timestamp = int((time.time() - 1420070400) * 100000)
    return m


class Forger(threading.Thread):
    """Without the key: commands and setpoints to each vehicle's port, telemetry to each of the
    service's ports, unsigned and signed with `wrong_key`, about 20 rounds per second."""

    def __init__(self, vehicle_ports, service_ports, wrong_key: bytes, seconds: float):
        super().__init__(daemon=True)
        self.vehicle_ports = list(vehicle_ports)
        self.service_ports = list(service_ports)
        self.wrong_key = wrong_key
        self.seconds = seconds
        self.sent = 0
        self.error = None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))

    def _to_vehicle(self, mav, sysid):
        return [
            mav.command_long_encode(sysid, 1, 400, 0, 0.0, 21196.0, 0, 0, 0, 0, 0).pack(mav),
            mav.command_long_encode(sysid, 1, 176, 0, 1.0, 4.0, 6.0, 0, 0, 0, 0).pack(mav),
            mav.set_attitude_target_encode(0, sysid, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.0).pack(mav),
        ]

    def run(self):
        try:
            end = time.monotonic() + self.seconds
            while time.monotonic() < end:
                for i, (vp, sp) in enumerate(zip(self.vehicle_ports, self.service_ports)):
                    sysid = i + 1
                    for key in (None, self.wrong_key):
                        gcs_like = _mav(255, key)
                        for data in self._to_vehicle(gcs_like, sysid):
                            self.sock.sendto(data, ("127.0.0.1", vp))
                            self.sent += 1
                        vehicle_like = _mav(sysid, key)
                        t_ms = int(time.monotonic() * 1000) & 0xFFFFFFFF
                        data = vehicle_like.local_position_ned_encode(
                            t_ms, 1000.0, 1000.0, -1000.0, 0, 0, 0).pack(vehicle_like)
                        self.sock.sendto(data, ("127.0.0.1", sp))
                        self.sent += 1
                time.sleep(0.05)
        except Exception as e:  # surfaced by the test
            self.error = e

    def close(self):
        self.sock.close()


def _sim_signing_lines(report: str) -> dict:
    """vehicle index -> (unsigned, bad signature, replayed) from the simulator's closing report."""
    out = {}
    for m in re.finditer(r"vehicle (\d+)\s+dropped (\d+) unsigned, (\d+) bad signature, (\d+) replayed", report):
        out[int(m.group(1))] = tuple(int(g) for g in m.groups()[1:])
    return out


def test_the_signed_config_flies_the_square_and_forgeries_never_reach_a_vehicle(flight, processes, tmp_path):
    key = secrets.token_bytes(32)
    # The shipped file names its key relative to itself: the copy sits next to the key.
    _key_file(tmp_path / "demo-signing.key", key)
    f = flight(name="signed", config_source=SIGNED_CONFIG,
               sim_args=["--signing-key-file", tmp_path / "demo-signing.key", "--report"])
    m = f.monitor
    t_flying = f.wait_all_flying()
    t_wall_flying = time.time()
    forger = Forger([f.ports.onboard_local + i for i in range(4)],
                    [f.ports.onboard_remote + i for i in range(4)],
                    wrong_key=secrets.token_bytes(32), seconds=ATTACK_S)
    processes.on_teardown(forger.close)
    forger.start()
    m.wait_until(
        lambda mon: (not forger.is_alive() and mon.converged(BOUND_M, HOLD_S, since_s=t_flying))
        or mon.sim_time_s > t_flying + FLIGHT_BUDGET_S,
        timeout_s=FLIGHT_BUDGET_S + 15.0,
    )
    forger.join(timeout=5.0)
    assert forger.error is None, f"forger failed: {forger.error!r}"
    assert forger.sent > 500, f"only {forger.sent} forged datagrams sent"
    flown = [(t, e) for t, e in m.errors if t >= t_flying]
    assert flown, f"no aligned positions from the four vehicles{f.diag()}"
    print(f"signed flight: peak {max(e for _, e in flown):.3f} m, last {flown[-1][1]:.4f} m "
          f"at {flown[-1][0] - t_flying:.1f} s; {forger.sent} forged datagrams")
    assert m.converged(BOUND_M, HOLD_S, since_s=t_flying), (
        f"signed: formation error not below {BOUND_M} m for {HOLD_S} s within {FLIGHT_BUDGET_S} s"
        f"{f.diag()}")
    left = m.beats_not_offboard_since(t_wall_flying)
    assert not left, f"a vehicle left armed OFFBOARD under forged commands: {left[:4]}{f.diag()}"

    # The forged positions come from another address than the vehicle's, which the service
    # drops before it even looks at a signature (`other_source`); its signature check is driven
    # frame by frame in gcs/tests/signing_flight.rs and end to end below, against unsigned vehicles.
    state = f.api.json("GET", "/api/state")
    for v in state["vehicles"]:
        d = v["dropped"]
        assert d["other_source"] > 0, f"{v['name']}: {d}"
        assert (d["unsigned"], d["bad_signature"], d["replayed"]) == (0, 0, 0), f"{v['name']}: {d}"
        assert v["phase"] == "flying", f"{v['name']}: {v['phase']}"

    processes.stop(f.sim)
    report = processes.output(f.sim)
    lines = _sim_signing_lines(report)
    assert sorted(lines) == [0, 1, 2, 3], f"no signing lines in the simulator's report:\n{report[-2000:]}"
    for i, (unsigned, bad, _replayed) in lines.items():
        assert unsigned > 0 and bad > 0, f"vehicle {i}: {lines[i]}"


def test_the_signed_config_against_vehicles_without_the_key_flies_nothing_and_counts_why(flight, tmp_path):
    """What the signed configuration does against PX4 v1.15 (no signing): every frame of the
    vehicles is dropped as unsigned, none is armed, and the API says why."""
    _key_file(tmp_path / "demo-signing.key", secrets.token_bytes(32))
    f = flight(name="unsigned-vehicles", config_source=SIGNED_CONFIG)
    f.api.wait_up(f.gcs)
    deadline = time.time() + 15.0
    while time.time() < deadline:
        state = f.api.json("GET", "/api/state")
        if all(v["dropped"]["unsigned"] > 100 for v in state["vehicles"]):
            break
        time.sleep(0.5)
    for v in state["vehicles"]:
        assert v["dropped"]["unsigned"] > 100, f"{v['name']}: {v['dropped']}"
        assert not v["in_law"] and v["phase"] != "flying", f"{v['name']}: {v['phase']}"
    assert not any(b.armed for b in f.monitor.beats), f"a vehicle was armed{f.diag()}"
