"""PX4 v1.15's takeoff as a ground station flies it before engaging its own controller: arm,
MAV_CMD_NAV_TAKEOFF with a NaN altitude (MIS_TAKEOFF_ALT, 2.5 m above the vehicle), HEARTBEAT
Takeoff then Hold (AUTO.LOITER), EXTENDED_SYS_STATE ON_GROUND → TAKEOFF → IN_AIR, PX4's
STATUSTEXTs, the altitude in LOCAL_POSITION_NED; then OFFBOARD from that hover once
SET_ATTITUDE_TARGET streams, on the built-in quad and on PX4 SIH's."""

import math
import time

import pytest

import simtools as st

NAN = float("nan")


@pytest.mark.parametrize("airframe", ["quad", "px4-sih"])
def test_arm_takeoff_hold_then_offboard_from_the_hover(processes, sim_bin, port_scheme, airframe):
    link = st.start_fleet(processes, sim_bin, port_scheme, args=["--airframe", airframe]).link()
    assert st.wait_msg(link, "ATTITUDE_QUATERNION", timeout_s=3.0) is not None, "ready"
    link.mav.param_request_read_send(1, 1, b"MIS_TAKEOFF_ALT", -1)
    assert st.wait_msg(link, "PARAM_VALUE", cond=lambda m: m.param_id == "MIS_TAKEOFF_ALT").param_value == 2.5
    link.mav.param_request_read_send(1, 1, b"MPC_THR_HOVER", -1)
    hover = st.wait_msg(link, "PARAM_VALUE", cond=lambda m: m.param_id == "MPC_THR_HOVER").param_value

    assert st.command(link, st.CMD_ARM_DISARM, 1).result == st.MAV_RESULT_ACCEPTED
    # As MAVSDK's action.takeoff(): every parameter NaN.
    link.mav.command_long_send(1, 1, st.CMD_NAV_TAKEOFF, 0, NAN, NAN, NAN, NAN, NAN, NAN, NAN)
    t0 = time.monotonic()
    seen = {"modes": [], "landed": [], "texts": [], "z": []}
    ack = None
    settled = None
    while time.monotonic() - t0 < 25.0 and settled is None:
        m = link.recv_match(blocking=True, timeout=0.2)
        if m is None:
            continue
        t = time.monotonic() - t0
        kind = m.get_type()
        if kind == "COMMAND_ACK" and m.command == st.CMD_NAV_TAKEOFF:
            ack = m
        elif kind == "HEARTBEAT":
            assert m.base_mode & st.ARMED_FLAG, "stays armed"
            if not seen["modes"] or seen["modes"][-1][1] != m.custom_mode:
                seen["modes"].append((t, m.custom_mode))
        elif kind == "EXTENDED_SYS_STATE":
            if not seen["landed"] or seen["landed"][-1][1] != m.landed_state:
                seen["landed"].append((t, m.landed_state))
        elif kind == "STATUSTEXT":
            seen["texts"].append((t, m.text))
        elif kind == "LOCAL_POSITION_NED":
            seen["z"].append((t, m.z, m.vz))
            in_hold = seen["modes"] and seen["modes"][-1][1] == st.MODE_HOLD and len(seen["modes"]) > 1
            if in_hold and abs(m.z + 2.5) < 0.05 and abs(m.vz) < 0.05:
                settled = t
    assert ack is not None and ack.result == st.MAV_RESULT_ACCEPTED
    assert settled is not None, (seen["modes"], seen["landed"], seen["z"][-3:])
    modes = [c for _, c in seen["modes"]]
    assert modes[-2:] == [st.MODE_TAKEOFF, st.MODE_HOLD], [hex(c) for c in modes]
    landed = [s for _, s in seen["landed"]]
    assert landed == [st.MAV_LANDED_STATE_ON_GROUND, st.MAV_LANDED_STATE_TAKEOFF, st.MAV_LANDED_STATE_IN_AIR], landed
    texts = [x for _, x in seen["texts"]]
    assert "Using default takeoff altitude: 2.5 m" in texts and "Takeoff detected" in texts, texts
    climb = max(-vz for _, _, vz in seen["z"])
    assert 0.6 < climb < 1.3, f"peak climb {climb:.2f} m/s"
    assert min(z for _, z, _ in seen["z"]) > -2.55, "no overshoot"
    assert settled < 15.0, f"settled at 2.5 m {settled:.1f} s after NAV_TAKEOFF"

    # The formation controller takes over from the hover: setpoints first, then OFFBOARD.
    st.stream_rates(link, hover, 0.5)
    st.send_rates(link, hover)
    assert st.command(link, st.CMD_DO_SET_MODE, 1, 6, 0).result == st.MAV_RESULT_ACCEPTED
    zs = []

    def on_message(m):
        if m.get_type() == "HEARTBEAT":
            zs.append(("hb", m.custom_mode, m.base_mode & st.ARMED_FLAG))
        elif m.get_type() == "LOCAL_POSITION_NED":
            zs.append(("z", m.z, None))

    st.stream_rates(link, hover, 2.5, on_message=on_message)
    hbs = [e for e in zs if e[0] == "hb"]
    assert hbs and all(c == st.MODE_OFFBOARD and armed for _, c, armed in hbs), hbs
    heights = [z for kind, z, _ in zs if kind == "z"]
    assert heights and all(z < -1.5 for z in heights), f"still in the air: {heights[-1]:.2f}"
    assert not math.isnan(heights[-1])
