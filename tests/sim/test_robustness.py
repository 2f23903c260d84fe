"""Malformed input never stops the simulator: random bytes, truncated frames and frames with a
bad CRC are dropped and counted, and the next COMMAND_LONG is still answered. Unknown commands
get UNSUPPORTED; commands for another system are ignored."""

import random
import socket
import time

import simtools as st


def _frame(link, msg) -> bytes:
    return msg.pack(link.mav)


def test_garbage_truncated_and_bad_crc_frames_do_not_stop_it(processes, sim_bin, port_scheme):
    fleet = st.start_fleet(processes, sim_bin, port_scheme)
    link = fleet.link()
    sim_addr = ("127.0.0.1", fleet.ports.onboard_local)
    assert st.command(link, st.CMD_REQUEST_MESSAGE, 148).result == st.MAV_RESULT_ACCEPTED

    good = _frame(link, link.mav.command_long_encode(1, 1, st.CMD_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    rng = random.Random(42)
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for i in range(300):
            kind = i % 5
            if kind == 0:
                data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 400)))
            elif kind == 1:
                data = bytes([0xFD]) + bytes(rng.randrange(256) for _ in range(rng.randrange(0, 300)))
            elif kind == 2:
                data = good[: rng.randrange(1, len(good) - 1)]
            elif kind == 3:
                data = bytes(bad_crc)
            else:
                data = bytes(bad_crc) + good[:7] + bytes([0xFE, 0x09])
            junk.sendto(data, sim_addr)
        # The same garbage from the ground station's own socket, too.
        for _ in range(50):
            link.write(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))))
    finally:
        junk.close()
    time.sleep(0.3)
    assert fleet.proc.poll() is None, "still running"

    # A bad-CRC arm must not have armed the vehicle.
    hb = st.wait_msg(link, "HEARTBEAT")
    assert not hb.base_mode & st.ARMED_FLAG

    ack = st.command(link, st.CMD_REQUEST_MESSAGE, 148)
    assert ack is not None and ack.result == st.MAV_RESULT_ACCEPTED
    assert st.command(link, st.CMD_ARM_DISARM, 1).result == st.MAV_RESULT_ACCEPTED
    status = st.wait_msg(link, "SYS_STATUS", timeout_s=2.0)
    assert status.errors_comm > 0, "malformed frames are counted"


def test_unknown_command_is_unsupported(processes, sim_bin, port_scheme):
    link = st.start_fleet(processes, sim_bin, port_scheme).link()
    for cmd in (31999, 246, 42_000):
        ack = st.command(link, cmd, 1, 2, 3)
        assert ack is not None, f"no ACK for {cmd}"
        assert ack.result == st.MAV_RESULT_UNSUPPORTED, (cmd, ack.result)


def test_commands_for_another_system_are_ignored(processes, sim_bin, port_scheme):
    link = st.start_fleet(processes, sim_bin, port_scheme).link()
    assert st.wait_msg(link, "ATTITUDE_QUATERNION", timeout_s=3.0) is not None
    assert st.command(link, st.CMD_ARM_DISARM, 1, target_system=7, timeout_s=1.0) is None
    hb = st.wait_msg(link, "HEARTBEAT")
    assert not hb.base_mode & st.ARMED_FLAG
    assert st.command(link, st.CMD_ARM_DISARM, 1, target_system=0).result == st.MAV_RESULT_ACCEPTED, "broadcast"


def test_disarm_in_the_air_needs_the_force_code(processes, sim_bin, port_scheme):
    link = st.start_fleet(processes, sim_bin, port_scheme, args=["--scenario", "hover"]).link()
    assert st.wait_msg(link, "ATTITUDE_QUATERNION", timeout_s=3.0) is not None
    ack = st.command(link, st.CMD_ARM_DISARM, 0)
    assert ack.result == st.MAV_RESULT_TEMPORARILY_REJECTED
    assert "not landed" in st.wait_msg(link, "STATUSTEXT").text
    assert st.command(link, st.CMD_ARM_DISARM, 0, 21196).result == st.MAV_RESULT_ACCEPTED
    hb = st.wait_msg(link, "HEARTBEAT", cond=lambda m: not m.base_mode & st.ARMED_FLAG)
    assert hb is not None


def test_latency_and_loss_impairments(processes, sim_bin, port_scheme):
    slow = st.start_fleet(processes, sim_bin, port_scheme, args=["--up-latency-s", "0.2", "--down-latency-s", "0.15"])
    link = slow.link()
    t0 = time.monotonic()
    ack = st.command(link, st.CMD_REQUEST_MESSAGE, 148)
    rtt = time.monotonic() - t0
    assert ack is not None and ack.result == st.MAV_RESULT_ACCEPTED
    assert 0.33 <= rtt <= 0.8, f"round trip {rtt:.3f} s with 0.35 s of latency"

    deaf = st.start_fleet(processes, sim_bin, port_scheme, args=["--up-loss", "1.0"])
    assert st.command(deaf.link(), st.CMD_REQUEST_MESSAGE, 148, timeout_s=1.0) is None, "every command lost"

    lossy = st.start_fleet(processes, sim_bin, port_scheme, args=["--down-loss", "0.5", "--seed", "3"])
    st.drain(lossy.link())
    msgs = [m for m in st.drain(lossy.link(), 2.0) if m.get_type() == "ATTITUDE_QUATERNION"]
    assert 30 <= len(msgs) <= 70, f"{len(msgs)} of about 100 sent"
