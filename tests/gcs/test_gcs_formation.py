"""`gcs run` flies Table I's square against `vehicle-sim --scenario paper`, seen from the
simulator's monitoring link: four vehicles armed in OFFBOARD whose formation error converges,
also while an impersonator and a garbage source hammer every one of the gcs's UDP ports."""

import random
import socket
import threading
import time

from pymavlink.dialects.v20 import common as mavlink2

import gcstools as gt

# The bound and the time allowed for it. In the paper scenario the error first grows (to
# ~11-14 m while θ builds up), then is ~0.4 m 10 s into the flight and ~0.01 m after 20 s. 0.2 m
# held for 2 s is typically reached ~12 s into the flight: 25 s leaves twice that for a loaded
# machine. Monitoring-link samples are interpolated to one instant (gcstools.Monitor), so the
# measurement itself adds well under 1 cm.
BOUND_M = 0.2
HOLD_S = 2.0
FLIGHT_BUDGET_S = 25.0
# The Table I start is ~7.5 m out of formation; a test that starts in formation proves nothing.
MIN_INITIAL_ERROR_M = 3.0


def _fly_until_converged(f: gt.Flight, t_flying: float) -> None:
    """Reads the monitoring link until the error has been under BOUND_M for HOLD_S, or the
    flight budget is spent (wall timeout with margin in case the simulator lags)."""
    m = f.monitor
    m.wait_until(
        lambda mon: mon.converged(BOUND_M, HOLD_S, since_s=t_flying)
        or mon.sim_time_s > t_flying + FLIGHT_BUDGET_S,
        timeout_s=FLIGHT_BUDGET_S + 15.0,
    )
    flown = [(t, e) for t, e in m.errors if t >= t_flying]
    assert flown, f"no aligned LOCAL_POSITION_NED from the four vehicles{f.diag()}"
    # Shown with -s / on failure: how the flight went.
    print(f"flight: initial {flown[0][1]:.3f} m, peak {max(e for _, e in flown):.3f} m, "
          f"last {flown[-1][1]:.4f} m at {flown[-1][0] - t_flying:.1f} s of flight")
    assert m.converged(BOUND_M, HOLD_S, since_s=t_flying), (
        f"formation error not below {BOUND_M} m for {HOLD_S} s within {FLIGHT_BUDGET_S} s of flight: "
        f"last {flown[-1][1]:.3f} m at {flown[-1][0] - t_flying:.1f} s, min {min(e for _, e in flown):.3f} m"
        f"{f.diag()}"
    )


def test_four_vehicles_fly_offboard_and_the_square_converges(flight):
    f = flight(name="converge")
    m = f.monitor
    t_flying = f.wait_all_flying()
    t_wall_flying = time.time()
    # The error when the law takes over (HEARTBEATs come at 1 Hz, so "all flying" is seen up to
    # a second late: take the first aligned sample from half a second before).
    m.wait_until(lambda mon: mon.error_at_or_after(t_flying - 0.5) is not None, 5.0)
    initial = m.error_at_or_after(t_flying - 0.5)
    assert initial is not None, f"no formation error sample around engagement{f.diag()}"
    assert initial[1] > MIN_INITIAL_ERROR_M, f"starts too close to the square: {initial[1]:.3f} m"

    _fly_until_converged(f, t_flying)

    assert m.sysids_seen == set(gt.SYSTEM_IDS), f"system ids on the monitoring link: {m.sysids_seen}"
    dropped_out = m.beats_not_offboard_since(t_wall_flying)
    assert not dropped_out, f"a vehicle left armed OFFBOARD while flying: {dropped_out[:4]}{f.diag()}"
    final = m.errors[-1][1]
    assert final < initial[1] / 20, f"error {final:.3f} m is not well below its initial {initial[1]:.3f} m"
    assert f.gcs.poll() is None, f"gcs exited during the flight{f.diag()}"
    log = f.gcs_log()
    for name in ("uav1", "uav2", "uav3", "uav4"):
        assert f"{name}: Engaged" in log, f"{name} never engaged the law{f.diag()}"


class Hammer(threading.Thread):
    """Sends to every gcs udpin port, at about `rate_hz` rounds per second for `seconds`:
    valid HEARTBEAT / LOCAL_POSITION_NED / ATTITUDE_QUATERNION frames from an unknown system id
    (5), random bytes, truncated frames, frames with a bad CRC that claim to be the port's own
    vehicle with a position 1 km away (accepted, they would wreck the formation), and datagrams
    mixing garbage with valid frames. Also records whatever the gcs sends back to it: a link
    whose reply address an impersonator could capture would send setpoints here."""

    def __init__(self, ports, seconds: float, rate_hz: float = 100.0, seed: int = 7):
        super().__init__(daemon=True)
        self.ports = list(ports)
        self.seconds = seconds
        self.period = 1.0 / rate_hz
        self.rng = random.Random(seed)
        self.sent = 0
        self.replies = 0
        self.error = None
        self.stop_now = threading.Event()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)

    def _frames(self, sysid_at_port: int):
        intruder = mavlink2.MAVLink(None, srcSystem=5, srcComponent=1)
        own = mavlink2.MAVLink(None, srcSystem=sysid_at_port, srcComponent=1)
        t_ms = int(time.monotonic() * 1000) & 0xFFFFFFFF
        valid = [
            intruder.heartbeat_encode(2, 12, 128 | 1, 6 << 16, 4, 3).pack(intruder),
            intruder.local_position_ned_encode(t_ms, 500.0, -500.0, -50.0, 9.0, 9.0, 9.0).pack(intruder),
            intruder.attitude_quaternion_encode(t_ms, 0.0, 1.0, 0.0, 0.0, 5.0, 5.0, 5.0).pack(intruder),
        ]
        spoof = bytearray(own.local_position_ned_encode(t_ms, 1000.0, 1000.0, -1000.0, 0, 0, 0).pack(own))
        spoof[-1] ^= 0xFF
        spoof_att = bytearray(own.attitude_quaternion_encode(t_ms, 0.0, 0.0, 1.0, 0.0, 9, 9, 9).pack(own))
        spoof_att[-2] ^= 0x5A
        return valid, [bytes(spoof), bytes(spoof_att)]

    def run(self) -> None:
        try:
            end = time.monotonic() + self.seconds
            k = 0
            while time.monotonic() < end and not self.stop_now.is_set():
                for i, port in enumerate(self.ports):
                    valid, bad_crc = self._frames(i + 1)
                    kind = k % 6
                    if kind == 0:
                        garbage = bytes(self.rng.randrange(256) for _ in range(self.rng.randrange(1, 300)))
                    elif kind == 1:
                        g = self.rng.choice(valid)
                        garbage = g[: self.rng.randrange(1, len(g) - 1)]  # truncated
                    elif kind == 2:
                        garbage = self.rng.choice(bad_crc)
                    elif kind == 3:
                        garbage = bytes([0xFD, 0xFF]) + bytes(self.rng.randrange(256) for _ in range(40))
                    elif kind == 4:
                        garbage = bad_crc[0] + valid[0][:9] + valid[1]  # mixed datagram
                    else:
                        garbage = b"".join(bad_crc) + bytes([0xFE, 0x09, 0x00])
                    for data in (self.rng.choice(valid), garbage):
                        self.sock.sendto(data, ("127.0.0.1", port))
                        self.sent += 1
                k += 1
                self._drain_replies()
                time.sleep(self.period)
            self._drain_replies()
        except Exception as e:  # surfaced by the test
            self.error = e

    def _drain_replies(self) -> None:
        while True:
            try:
                self.sock.recvfrom(65536)
                self.replies += 1
            except BlockingIOError:
                return

    def close(self) -> None:
        self.stop_now.set()
        self.sock.close()


def _status_drops(log: str) -> dict:
    """The last `dropped N` of each vehicle's status line in the gcs log."""
    out = {}
    for line in log.splitlines():
        for name in ("uav1", "uav2", "uav3", "uav4"):
            if f" {name} " in line and "dropped" in line:
                out[name] = int(line.rsplit("dropped", 1)[1].split()[0])
    return out


def test_impersonator_and_garbage_do_not_disturb_the_formation(flight, processes):
    f = flight(name="hammer")
    m = f.monitor
    t_flying = f.wait_all_flying()
    t_wall_flying = time.time()
    # 6 s of attack starting right at engagement, when the formation is most sensitive (error
    # and θ still growing), and covering at least one 5 s status line of the gcs.
    hammer = Hammer([f.ports.onboard_remote + i for i in range(4)], seconds=6.0)
    processes.on_teardown(hammer.close)
    hammer.start()
    m.wait_until(lambda mon: not hammer.is_alive(), timeout_s=20.0)
    assert not hammer.is_alive(), "hammer thread did not finish"
    assert hammer.error is None, f"hammer failed: {hammer.error!r}"
    # ~100 rounds/s x 4 ports x 2 datagrams x 6 s = 4800; a loaded machine may manage half.
    assert hammer.sent > 1000, f"only {hammer.sent} datagrams sent"
    assert f.gcs.poll() is None, f"gcs died under the attack{f.diag()}"
    assert m.all_flying_offboard(), f"not all flying after the attack{f.diag()}"

    _fly_until_converged(f, t_flying)

    dropped_out = m.beats_not_offboard_since(t_wall_flying)
    assert not dropped_out, f"a vehicle left armed OFFBOARD: {dropped_out[:4]}{f.diag()}"
    assert m.sysids_seen == set(gt.SYSTEM_IDS), f"system ids on the monitoring link: {m.sysids_seen}"
    assert hammer.replies == 0, f"the gcs sent {hammer.replies} datagrams to the impersonator"
    assert f.gcs.poll() is None, f"gcs exited{f.diag()}"
    # The frames did reach every link: each vehicle's status line counts drops. Status lines
    # come every 5 s; the attack spans one, the convergence wait more.
    ok = m.wait_until(
        lambda _: (d := _status_drops(f.gcs_log())) and all(d.get(n, 0) > 0 for n in ("uav1", "uav2", "uav3", "uav4")),
        timeout_s=8.0,
    )
    assert ok, f"status lines show no drops on some link: {_status_drops(f.gcs_log())}{f.diag()}"
    log = f.gcs_log()
    assert "panicked" not in log and "panic" not in log.lower(), f"panic in the gcs log{f.diag()}"
    for event in ("Stale", "GraphSplit", "Lost"):
        assert event not in log, f"{event} in the gcs log under attack{f.diag()}"
