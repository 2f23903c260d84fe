"""Several vehicles in one process, each on its own link and system id, all visible on the one
monitoring port; the paper scenario; the velocity-field fault against the truth log."""

import csv
import math
import struct
import time

import simtools as st


def test_four_vehicles_answer_on_four_ports_with_four_system_ids(processes, sim_bin, port_scheme):
    fleet = st.start_fleet(processes, sim_bin, port_scheme, n=4, gcs_listener=True)
    for i, link in enumerate(fleet.links):
        sysid = i + 1
        beats = [m for m in st.drain(link, 1.1) if m.get_type() == "HEARTBEAT"]
        assert beats and {m.get_srcSystem() for m in beats} == {sysid}, (i, [m.get_srcSystem() for m in beats])
        ack = st.command(link, st.CMD_REQUEST_MESSAGE, 148, target_system=sysid)
        assert ack is not None and ack.get_srcSystem() == sysid and ack.result == st.MAV_RESULT_ACCEPTED
        assert st.command(link, st.CMD_ARM_DISARM, 1, target_system=sysid % 4 + 1, timeout_s=0.5) is None

    seen = set()
    end = time.monotonic() + 3.0
    while time.monotonic() < end and len(seen) < 4:
        m = st.wait_msg(fleet.gcs, "HEARTBEAT", timeout_s=0.5)
        if m is not None:
            seen.add(m.get_srcSystem())
    assert seen == {1, 2, 3, 4}, "every vehicle on the monitoring port"
    st.drain(fleet.gcs)
    pos = [m for m in st.drain(fleet.gcs, 2.0) if m.get_type() == "LOCAL_POSITION_NED"]
    for s in range(1, 5):
        ms = [m.time_boot_ms for m in pos if m.get_srcSystem() == s]
        hz = (len(ms) - 1) * 1000.0 / (ms[-1] - ms[0])
        assert 9.0 <= hz <= 11.0, f"monitoring link of vehicle {s} at {hz:.1f} Hz"


def test_system_id_base_wraps_past_254_without_0_or_255(processes, sim_bin, port_scheme):
    fleet = st.start_fleet(processes, sim_bin, port_scheme, n=3, args=["--system-id-base", "253"])
    for link, sysid in zip(fleet.links, (253, 254, 1)):
        beats = [m for m in st.drain(link, 1.1) if m.get_type() == "HEARTBEAT"]
        assert beats and {m.get_srcSystem() for m in beats} == {sysid}
        ack = st.command(link, st.CMD_REQUEST_MESSAGE, 148, target_system=sysid)
        assert ack is not None and ack.get_srcSystem() == sysid and ack.result == st.MAV_RESULT_ACCEPTED
        link.mav.param_request_read_send(sysid, 1, b"MAV_SYS_ID", -1)
        p = st.wait_msg(link, "PARAM_VALUE", cond=lambda m: m.param_id == "MAV_SYS_ID")
        assert p is not None and int.from_bytes(struct.pack("<f", p.param_value), "little") == sysid


def _truth_rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_velocity_fields_nan_publishes_nan_there_and_truth_elsewhere(processes, sim_bin, port_scheme, tmp_path):
    log = tmp_path / "truth.csv"
    fleet = st.start_fleet(
        processes, sim_bin, port_scheme, n=4,
        args=["--scenario", "paper", "--velocity-fields", "nan", "--truth-log", log, "--truth-log-every", "5"],
    )
    got = {}
    for i, link in enumerate(fleet.links):
        m = st.wait_msg(link, "LOCAL_POSITION_NED", timeout_s=3.0)
        assert m is not None
        got[i + 1] = m
        att = st.wait_msg(link, "ATTITUDE_QUATERNION")
        assert all(math.isfinite(v) for v in (att.q1, att.q2, att.q3, att.q4))
        assert abs(att.q1 - 1.0) < 1e-6, "level"
    time.sleep(0.2)
    assert processes.stop(fleet.proc) == 0, "clean stop flushes the truth log"
    rows = _truth_rows(log)
    assert rows, "truth log written"
    table_i_p = {1: (14, 0, 2), 2: (10, -1, 2), 3: (6, 0, -2), 4: (9, -4, 1)}
    table_i_v = {1: (-0.1, 0.9, -0.1), 2: (-0.5, -0.8, 0.3), 3: (-0.2, 0.4, -0.4), 4: (0.8, -0.1, 0.1)}
    for sysid, m in got.items():
        assert st.is_nan(m.vx) and st.is_nan(m.vy) and st.is_nan(m.vz), m
        mine = [r for r in rows if int(r["system_id"]) == sysid]
        nearest = min(mine, key=lambda r: abs(float(r["t_s"]) * 1000 - m.time_boot_ms))
        truth_p = tuple(float(nearest[k]) for k in ("x_m", "y_m", "z_m"))
        truth_v = tuple(float(nearest[k]) for k in ("vx_mps", "vy_mps", "vz_mps"))
        assert all(abs(a - b) < 1e-4 for a, b in zip((m.x, m.y, m.z), truth_p)), (m, truth_p)
        assert all(abs(a - b) < 1e-9 for a, b in zip(truth_p, table_i_p[sysid])), "held at Table I"
        assert all(abs(a - b) < 1e-9 for a, b in zip(truth_v, table_i_v[sysid])), "truth keeps the velocity"
        assert nearest["frozen"] == "1"


def test_velocity_fields_zero_and_noise(processes, sim_bin, port_scheme):
    zero = st.start_fleet(processes, sim_bin, port_scheme, args=["--scenario", "paper", "--velocity-fields", "zero"])
    m = st.wait_msg(zero.link(), "LOCAL_POSITION_NED", timeout_s=3.0)
    assert (m.vx, m.vy, m.vz) == (0.0, 0.0, 0.0)
    assert (round(m.x, 3), round(m.y, 3), round(m.z, 3)) == (14.0, 0.0, 2.0)
    noisy = st.start_fleet(processes, sim_bin, port_scheme, args=["--scenario", "paper", "--velocity-fields", "noise"])
    msgs = [x for x in st.drain(noisy.link(), 1.5) if x.get_type() == "LOCAL_POSITION_NED"]
    vx = [x.vx for x in msgs]
    assert len(vx) > 20 and len(set(vx)) == len(vx), "fresh noise every message"
    assert max(abs(v + 0.1) for v in vx) > 0.5, "noise, not the truth (-0.1 m/s)"


def test_nan_attitude_fault_and_position_noise(processes, sim_bin, port_scheme):
    fleet = st.start_fleet(
        processes, sim_bin, port_scheme,
        args=["--scenario", "paper", "--nan-attitude", "0@1.5+1", "--position-noise-std-m", "0.2"],
    )
    link = fleet.link()
    msgs = []
    end = time.monotonic() + 5.0
    while time.monotonic() < end:
        m = st.wait_msg(link, ["ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"], timeout_s=0.5)
        if m is not None:
            msgs.append(m)
            if m.time_boot_ms > 3000:
                break
    att = [m for m in msgs if m.get_type() == "ATTITUDE_QUATERNION"]
    during = [m for m in att if 1550 <= m.time_boot_ms < 2450]
    outside = [m for m in att if m.time_boot_ms < 1450 or m.time_boot_ms >= 2550]
    assert during and all(st.is_nan(m.q1) for m in during)
    assert outside and all(math.isfinite(m.q1) for m in outside)
    xs = [m.x for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
    assert len(set(xs)) > 10 and 0.1 < max(abs(x - 14.0) for x in xs) < 1.5, "noisy around the frozen 14 m"
