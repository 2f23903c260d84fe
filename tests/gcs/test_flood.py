"""A flood of bad MAVLink at every UDP port of both binaries for 30 s while they fly Table I's
square: random bytes, malformed MAVLink 2 and MAVLink 1 (bad CRC, truncated, wrong length,
unknown id, short MAVLink 1 payloads with a good CRC), valid frames from another system or
addressed to another system, frames with values the service must refuse (NaN, non-unit
quaternion) and frames signed with keys nobody holds. Both must keep flying the formation
within the suite's bound, the API must keep answering, and both sides must have counted what
they dropped: the gcs in GET /api/state (`dropped.*` per vehicle), the simulator in its
`--report` at exit.

Ports: the gcs's four vehicle links (udpin), the simulator's four onboard sockets (which the gcs
talks to) and its four GCS-link sockets. A gcs link answers only the address its vehicle is heard
from, and drops everything else unread (`dropped.other_source`); so that the flood also reaches
the gcs's frame checks, it is sent a second time with the vehicle's own source address when raw
sockets are available (root), as an attacker on the path would.
"""

import os
import random
import socket
import struct
import threading
import time

from pymavlink.dialects.v20 import common as mavlink2

import gcstools as gt

FLOOD_S = 30.0
# The flood starts once the formation is in its steady state (Table I's square reaches ~0.01 m
# 20 s into the flight: test_gcs_formation), so that what it measures is the flood's effect and
# not the end of the convergence. STEADY_M held for HOLD_S, within CONVERGE_BUDGET_S of flight.
STEADY_M = 0.05
HOLD_S = 2.0
CONVERGE_BUDGET_S = 45.0
# The bound during the flood, on the simulator's ground truth (10 Hz). Measured (2-core machine
# shared with other builds): 0.017 m when the flood starts, at most 0.022 m during it; 0.1 m is
# well clear of that and far below what one forged sample does (a 1 km jump).
FLOOD_BOUND_M = 0.1
INTRUDER = 77


def _crc(head_and_payload: bytes, msgid: int, extra=None) -> bytes:
    from pymavlink.generator.mavcrc import x25crc

    c = x25crc(head_and_payload)
    e = mavlink2.mavlink_map[msgid].crc_extra if extra is None else extra
    c.accumulate(bytes([e]))
    return struct.pack("<H", c.crc)


def _v2(sysid: int, msgid: int, payload: bytes, seq: int = 0, incompat: int = 0, extra=None) -> bytes:
    head = bytes([len(payload), incompat, 0, seq & 0xFF, sysid, 1]) + msgid.to_bytes(3, "little")
    return b"\xfd" + head + payload + _crc(head + payload, msgid, extra)


def _v1(sysid: int, msgid: int, payload: bytes, seq: int = 0) -> bytes:
    head = bytes([len(payload), seq & 0xFF, sysid, 1, msgid])
    return b"\xfe" + head + payload + _crc(head + payload, msgid)


class Flood(threading.Thread):
    """Sends a round of every kind of bad input to every port, as fast as `rate_hz` allows, for
    `seconds`; counts what it sent by kind."""

    def __init__(self, ports, spoof_from, seconds: float, rate_hz: float = 10.0, seed: int = 16):
        super().__init__(daemon=True)
        self.ports = list(ports)  # [(port, the system id of the vehicle behind it)]
        self.spoof_from = spoof_from  # {gcs port: the vehicle's source port} for raw sends
        self.seconds = seconds
        self.period = 1.0 / rate_hz
        self.rng = random.Random(seed)
        self.sent = {}
        self.error = None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.raw = None
        if spoof_from:
            try:
                self.raw = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)
            except PermissionError:
                self.raw = None
        self.keys = [os.urandom(32) for _ in range(3)]

    def close(self) -> None:
        self.sock.close()
        if self.raw:
            self.raw.close()

    def _signed(self, frame_fn, sysid, msgid, payload, seq) -> bytes:
        """A frame signed with a key nobody holds: link id, timestamp now, SHA-256 signature."""
        import hashlib

        f = frame_fn(sysid, msgid, payload, seq, incompat=1)
        key = self.rng.choice(self.keys)
        ts = int((time.time() - 1420070400) * 100000)
        tail = bytes([self.rng.randrange(256)]) + ts.to_bytes(6, "little")
        sig = hashlib.sha256(key + f + tail).digest()[:6]
        return f + tail + sig

    def _round(self, k: int, sysid: int) -> list:
        """(kind, datagram) of one round for the vehicle `sysid`. Nothing here may be accepted:
        a frame with the vehicle's own system id has a bad CRC, a bad length, an unknown id or
        a value the service refuses (its timestamp is in the future, so one accepted by mistake
        would make every real sample look old and show)."""
        rng = self.rng
        t_ms = (int(time.monotonic() * 1000) + 600_000) & 0xFFFFFFFF
        pos = struct.pack("<Iffffff", t_ms, 1000.0, -1000.0, -500.0, 0.0, 0.0, 0.0)
        nan_pos = struct.pack("<Iffffff", t_ms, float("nan"), 0.0, 0.0, 0.0, 0.0, 0.0)
        non_unit = struct.pack("<Ifffffff", t_ms, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0)
        # COMMAND_LONG disarm (force) for another system: a vehicle must ignore it.
        disarm_other = struct.pack("<fffffffHBBB", 0.0, 21196.0, 0, 0, 0, 0, 0, 400, 99, 1, 0)
        hb = struct.pack("<IBBBBB", 6 << 16, 2, 12, 128 | 1, 4, 3)
        # Frames with the vehicle's own system id carry a NaN: a 16-bit CRC is no
        # authentication, and over a 30 s flood a broken frame's CRC does match by chance (a
        # run with a finite position here had one accepted: a 1 km jump the safety guard held
        # the vehicle for). Only signing stops a sender on the path; this test is about bad
        # input, so what a chance match lets in is still refused by validation.
        good = _v2(sysid, 32, nan_pos, k)
        out = [
            ("random", bytes(rng.randrange(256) for _ in range(rng.randrange(1, 280)))),
            ("v2_bad_crc", good[:-1] + bytes([good[-1] ^ 0x5A])),
            ("v2_truncated", good[: rng.randrange(3, len(good) - 1)]),
            ("v2_bad_length", bytes([0xFD, 0xFF]) + good[2:]),
            ("v2_unknown_id", _v2(sysid, 0xBEEF, nan_pos, k, extra=0)),
            ("v2_bad_flags", _v2(sysid, 32, nan_pos, k, incompat=0x40)),
            ("v1_bad_crc", (lambda f: f[:-1] + bytes([f[-1] ^ 0xA5]))(_v1(sysid, 32, nan_pos, k))),
            ("v1_short_payload", _v1(sysid, 32, pos[:4], k)),
            ("wrong_system", _v2(INTRUDER, 32, pos, k)),
            ("wrong_system_v1", _v1(INTRUDER, 0, hb, k)),
            ("for_another_system", _v2(INTRUDER, 76, disarm_other, k)),
            ("nan_position", _v2(sysid, 32, nan_pos, k)),
            ("non_unit_quaternion", _v2(sysid, 31, non_unit, k)),
            ("signed_wrong_key", self._signed(_v2, INTRUDER, 32, pos, k)),
            ("signed_wrong_key_for_another", self._signed(_v2, INTRUDER, 76, disarm_other, k)),
            ("mixed", bytes(rng.randrange(256) for _ in range(20)) + good[:-2] + _v2(INTRUDER, 0, hb, k)),
        ]
        return out

    def _raw_send(self, data: bytes, src_port: int, dst_port: int) -> None:
        udp = struct.pack("!HHHH", src_port, dst_port, 8 + len(data), 0) + data
        ip = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), 0, 0, 64, socket.IPPROTO_UDP, 0,
                         socket.inet_aton("127.0.0.1"), socket.inet_aton("127.0.0.1"))
        self.raw.sendto(ip + udp, ("127.0.0.1", 0))

    def run(self) -> None:
        try:
            end = time.monotonic() + self.seconds
            k = 0
            while time.monotonic() < end:
                t0 = time.monotonic()
                for port, sysid in self.ports:
                    for kind, data in self._round(k, sysid):
                        self.sock.sendto(data, ("127.0.0.1", port))
                        self.sent[kind] = self.sent.get(kind, 0) + 1
                        if self.raw and port in self.spoof_from:
                            self._raw_send(data, self.spoof_from[port], port)
                            self.sent["spoofed"] = self.sent.get("spoofed", 0) + 1
                k += 1
                time.sleep(max(0.0, self.period - (time.monotonic() - t0)))
        except BaseException as e:  # noqa: BLE001 - reported by the test
            self.error = e


def _sim_report(text: str) -> dict:
    """The counters of vehicle-sim's --report `received` and `protocol` lines."""
    import re

    m = re.search(r"received\s+(\d+) datagrams, (\d+) frames, (\d+) malformed \((\d+) bad CRC, "
                  r"(\d+) truncated, (\d+) unknown id, (\d+) undecodable\), (\d+) junk bytes", text)
    p = re.search(r"protocol\s+(\d+) commands, (\d+) setpoints \((\d+) ignored\), (\d+) not addressed to us", text)
    assert m and p, f"no --report lines in the simulator's output:\n{text[-3000:]}"
    keys = ("datagrams", "frames", "malformed", "bad_crc", "truncated", "unknown_id", "undecodable", "junk_bytes")
    out = dict(zip(keys, map(int, m.groups())))
    out["not_for_us"] = int(p.group(4))
    return out


def test_a_flood_of_bad_mavlink_at_every_port_changes_nothing_and_is_counted(flight, processes):
    # The formation is measured on the simulator's truth log (10 Hz): the flood also hits the
    # simulator's GCS-link sockets, which (like PX4's) answer whoever sent last, so the
    # monitoring link goes to the flood while it lasts.
    f = flight(name="flood", sim_args=["--report"], truth_log=True, truth_log_every=25)
    m = f.monitor
    t_flying = f.wait_all_flying()
    assert f.api is not None
    f.api.wait_up(f.gcs)
    m.wait_until(lambda mon: mon.converged(STEADY_M, HOLD_S, since_s=t_flying)
                 or mon.sim_time_s > t_flying + CONVERGE_BUDGET_S, timeout_s=CONVERGE_BUDGET_S + 15.0)
    assert m.converged(STEADY_M, HOLD_S, since_s=t_flying), (
        f"not within {STEADY_M} m for {HOLD_S} s before the flood: last {m.errors[-1:]}{f.diag()}")
    before = {v["name"]: v["dropped"] for v in f.api.json("GET", "/api/state")["vehicles"]}

    p = f.ports
    gcs_ports = [(p.onboard_remote + i, i + 1) for i in range(4)]
    sim_ports = [(p.onboard_local + i, i + 1) for i in range(4)] + [(p.gcs_local + i, i + 1) for i in range(4)]
    # The gcs hears vehicle i from the simulator's onboard socket onboard_local + i.
    spoof = {p.onboard_remote + i: p.onboard_local + i for i in range(4)}
    flood = Flood(gcs_ports + sim_ports, spoof, FLOOD_S)
    processes.on_teardown(flood.close)
    t_sim_start = m.sim_time_s
    flood.start()
    api_answers, api_failures = 0, []
    while flood.is_alive():
        m.wait_until(lambda _: False, timeout_s=1.0)  # keep reading the monitoring link
        for path in ("/api/health", "/api/state"):
            try:
                r = f.api.get(path)
                api_answers += 1
                if r.status != 200:
                    api_failures.append((path, r.status, r.text[:200]))
            except gt.ApiError as e:
                api_failures.append((path, str(e)))
    flood.join()
    t_wall_end = time.time()
    assert flood.error is None, f"flood failed: {flood.error!r}"
    total = sum(v for k, v in flood.sent.items() if k != "spoofed")
    # 10 rounds/s x 12 ports x 16 datagrams x 30 s = 57 600 (and 19 200 spoofed). At 60
    # rounds/s (~12 000 datagrams/s) on a loaded 2-core machine the real telemetry and
    # setpoints starve: vehicles go Stale and PX4's offboard-loss failsafe lands them (an open
    # finding of this test, not a bound to loosen: see the report that added it).
    assert total > 40_000, f"only {total} datagrams sent: {flood.sent}"
    assert f.gcs.poll() is None and f.sim.poll() is None, f"a binary died under the flood{f.diag()}"
    assert not api_failures, f"the API failed under the flood: {api_failures[:5]}"
    assert api_answers >= FLOOD_S, f"only {api_answers} API answers in {FLOOD_S} s"

    # The monitoring link takes the simulator's GCS links back with one HEARTBEAT each.
    me = mavlink2.MAVLink(None, srcSystem=254, srcComponent=190)
    hb = me.heartbeat_encode(6, 8, 0, 0, 4, 3).pack(me)
    for i in range(4):
        m.conn.port.sendto(hb, ("127.0.0.1", p.gcs_local + i))
    back = m.wait_until(lambda mon: all((b := mon.last_beat(s)) is not None and b.t_wall > t_wall_end
                                        for s in gt.SYSTEM_IDS), timeout_s=10.0)
    assert back, f"the monitoring link did not come back after the flood{f.diag()}"
    t_sim_end = m.sim_time_s
    assert m.all_flying_offboard(), f"not all flying offboard after the flood{f.diag()}"

    # The gcs counted them per vehicle.
    after = {v["name"]: v["dropped"] for v in f.api.json("GET", "/api/state")["vehicles"]}
    for name, d in after.items():
        grew = {k: d[k] - before[name][k] for k in d}
        assert grew["other_source"] > 0, f"{name}: {grew}"
        if flood.raw:
            for k in ("undecodable", "unknown_message", "wrong_system", "non_finite", "non_unit"):
                assert grew[k] > 0, f"{name}: spoofed frames not counted as {k}: {grew}"
    log = f.gcs_log()
    assert "panic" not in log.lower(), f"panic in the gcs log{f.diag()}"

    # The simulator counted them (its --report, printed when it stops).
    code = processes.stop(f.sim)
    rep = _sim_report(processes.output(f.sim))
    print(f"vehicle-sim: {rep}")
    steps = f.truth.read().window(t_sim_start, t_sim_end)
    assert len(steps) > 10 * FLOOD_S * 0.5, f"only {len(steps)} truth steps during the flood"
    during = [gt.formation_error({s: gt.TruthLog.position(v[s]) for s in gt.SYSTEM_IDS}) for _, v in steps]
    worst = max(during)
    t_worst = steps[during.index(worst)][0] - t_sim_start
    print(f"flood: {total} datagrams ({flood.sent}), formation error {during[0]:.4f} m at its start, "
          f"max {worst:.4f} m {t_worst:.1f} s in, over {t_sim_end - t_sim_start:.1f} s of flight, "
          f"{api_answers} API answers")
    assert worst < FLOOD_BOUND_M, (
        f"formation error {worst:.3f} m {t_worst:.1f} s into the flood (bound {FLOOD_BOUND_M} m){f.diag()}")
    assert code == 0, f"vehicle-sim exited {code}"
    assert rep["bad_crc"] > 0 and rep["truncated"] > 0 and rep["unknown_id"] > 0, rep
    assert rep["junk_bytes"] > 0 and rep["not_for_us"] > 0, rep

