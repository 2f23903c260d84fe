"""HEARTBEAT fields, readiness, the streams and their rates, SET_MESSAGE_INTERVAL,
REQUEST_MESSAGE and the parameter protocol, as PX4 SITL presents them."""

import time

import simtools as st


def test_heartbeat_fields_and_rate(processes, sim_bin, port_scheme):
    fleet = st.start_fleet(processes, sim_bin, port_scheme)
    link = fleet.link()
    hb = st.wait_msg(link, "HEARTBEAT")
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.type == 2, "MAV_TYPE_QUADROTOR"
    assert hb.autopilot == 12, "MAV_AUTOPILOT_PX4"
    assert hb.base_mode & 1, "custom mode enabled"
    assert not hb.base_mode & st.ARMED_FLAG
    assert hb.custom_mode == st.MODE_HOLD, hex(hb.custom_mode)
    assert (hb.custom_mode >> 16) & 0xFF == 4 and (hb.custom_mode >> 24) & 0xFF == 3
    assert hb.system_status == 3, "MAV_STATE_STANDBY"
    assert hb.mavlink_version == 3

    t0 = time.monotonic()
    beats = [m for m in st.drain(link, 3.2) if m.get_type() == "HEARTBEAT"]
    assert 3 <= len(beats) <= 4, f"{len(beats)} heartbeats in {time.monotonic() - t0:.1f} s"

    ack = st.command(link, st.CMD_ARM_DISARM, 1)
    assert ack.result == st.MAV_RESULT_ACCEPTED
    assert (ack.target_system, ack.target_component) == (255, 190)
    armed = st.wait_msg(link, "HEARTBEAT", cond=lambda m: m.base_mode & st.ARMED_FLAG)
    assert armed is not None and armed.system_status == 4, "MAV_STATE_ACTIVE when armed"


def test_not_ready_no_attitude_and_no_arming(processes, sim_bin, port_scheme):
    fleet = st.start_fleet(processes, sim_bin, port_scheme, ready_delay_s=3.0)
    link = fleet.link()
    ack = st.command(link, st.CMD_ARM_DISARM, 1)
    assert ack.result == st.MAV_RESULT_TEMPORARILY_REJECTED
    text = st.wait_msg(link, "STATUSTEXT")
    assert text is not None and "Arming denied" in text.text
    early = st.drain(link, 0.8)
    assert not [m for m in early if m.get_type() in ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED")]
    assert st.wait_msg(link, "ATTITUDE_QUATERNION", timeout_s=4.0) is not None
    assert st.command(link, st.CMD_ARM_DISARM, 1).result == st.MAV_RESULT_ACCEPTED


PREARM_CHECK = 0x10000000  # MAV_SYS_STATUS_PREARM_CHECK


def test_sys_status_reports_armable_only_once_ready_as_px4_does(processes, sim_bin, port_scheme):
    # PX4 sets MAV_SYS_STATUS_PREARM_CHECK in onboard_control_sensors_health when arming would be
    # allowed in the current mode; MAVSDK's health().is_armable is exactly that bit.
    fleet = st.start_fleet(processes, sim_bin, port_scheme, ready_delay_s=1.5)
    link = fleet.link()
    early = st.wait_msg(link, "SYS_STATUS", timeout_s=1.0)
    assert early is not None and not early.onboard_control_sensors_health & PREARM_CHECK
    assert st.command(link, st.CMD_ARM_DISARM, 1).result == st.MAV_RESULT_TEMPORARILY_REJECTED
    ready = st.wait_msg(link, "SYS_STATUS", timeout_s=3.0,
                        cond=lambda m: m.onboard_control_sensors_health & PREARM_CHECK)
    assert ready is not None, "armable once the estimator is ready"
    assert st.command(link, st.CMD_ARM_DISARM, 1).result == st.MAV_RESULT_ACCEPTED


def _rates(msgs, types):
    """Rate of each type from the messages' own time_boot_ms, and their count."""
    out = {}
    for t in types:
        ms = [m.time_boot_ms for m in msgs if m.get_type() == t]
        assert len(ms) > 2, f"too few {t}: {len(ms)}"
        out[t] = ((len(ms) - 1) * 1000.0 / (ms[-1] - ms[0]), len(ms))
    return out


STATE_STREAMS = ("ATTITUDE_QUATERNION", "ATTITUDE", "LOCAL_POSITION_NED")


def test_state_streams_at_50_hz_and_as_set_by_set_message_interval(processes, sim_bin, port_scheme):
    fleet = st.start_fleet(processes, sim_bin, port_scheme)
    link = fleet.link()
    assert st.wait_msg(link, "ATTITUDE_QUATERNION", timeout_s=3.0) is not None
    window_s = 3.0
    t0 = time.monotonic()
    msgs = st.drain(link, window_s)
    wall = time.monotonic() - t0
    for t, (hz, count) in _rates(msgs, STATE_STREAMS).items():
        assert 45.0 <= hz <= 55.0, f"{t} at {hz:.1f} Hz"
        assert 0.85 * 50 * wall <= count <= 1.15 * 50 * wall, f"{t}: {count} in {wall:.2f} s of wall time"

    ack = st.command(link, st.CMD_SET_MESSAGE_INTERVAL, 31, 50_000)
    assert ack.result == st.MAV_RESULT_ACCEPTED
    ack = st.command(link, st.CMD_SET_MESSAGE_INTERVAL, 32, 100_000)
    assert ack.result == st.MAV_RESULT_ACCEPTED
    ack = st.command(link, st.CMD_SET_MESSAGE_INTERVAL, 30, -1)
    assert ack.result == st.MAV_RESULT_ACCEPTED
    st.drain(link, 0.3)
    msgs = st.drain(link, 3.0)
    rates = _rates(msgs, ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"))
    assert 18.0 <= rates["ATTITUDE_QUATERNION"][0] <= 22.0, rates
    assert 9.0 <= rates["LOCAL_POSITION_NED"][0] <= 11.0, rates
    assert not [m for m in msgs if m.get_type() == "ATTITUDE"], "stopped by interval -1"

    assert st.command(link, st.CMD_SET_MESSAGE_INTERVAL, 30, 0).result == st.MAV_RESULT_ACCEPTED
    st.drain(link, 0.3)
    hz, _ = _rates(st.drain(link, 2.0), ("ATTITUDE",))["ATTITUDE"]
    assert 45.0 <= hz <= 55.0, f"default restored: {hz:.1f} Hz"
    assert st.command(link, st.CMD_SET_MESSAGE_INTERVAL, 0, 100_000).result == st.MAV_RESULT_FAILED, "HEARTBEAT is fixed"


def test_request_message_and_connection_messages(processes, sim_bin, port_scheme):
    fleet = st.start_fleet(processes, sim_bin, port_scheme)
    link = fleet.link()
    assert st.wait_msg(link, "ATTITUDE_QUATERNION", timeout_s=3.0) is not None
    ack = st.command(link, st.CMD_REQUEST_MESSAGE, 148)
    assert ack.result == st.MAV_RESULT_ACCEPTED
    ver = st.wait_msg(link, "AUTOPILOT_VERSION")
    assert ver is not None
    assert ver.capabilities & 8192, "MAVLINK2"
    assert ver.capabilities & 64, "SET_ATTITUDE_TARGET"
    assert ver.capabilities & 8, "COMMAND_INT"
    assert st.command(link, st.CMD_REQUEST_MESSAGE, 242).result == st.MAV_RESULT_ACCEPTED
    home = st.wait_msg(link, "HOME_POSITION")
    assert home is not None and abs(home.latitude - 473977420) < 100
    state = st.wait_msg(link, "EXTENDED_SYS_STATE", timeout_s=2.5)
    assert state is not None and state.landed_state == 1, "MAV_LANDED_STATE_ON_GROUND"
    status = st.wait_msg(link, "SYS_STATUS", timeout_s=2.0)
    assert status is not None and status.onboard_control_sensors_health & 1
    assert st.command(link, st.CMD_REQUEST_MESSAGE, 9999).result == st.MAV_RESULT_DENIED

    link.mav.timesync_send(0, 123456789)
    ts = st.wait_msg(link, "TIMESYNC", cond=lambda m: m.ts1 == 123456789)
    assert ts is not None and ts.tc1 > 0


def test_parameter_protocol(processes, sim_bin, port_scheme):
    fleet = st.start_fleet(processes, sim_bin, port_scheme)
    link = fleet.link()
    link.mav.param_request_list_send(1, 1)
    params = {}
    count = None
    end = time.monotonic() + 3.0
    while time.monotonic() < end and (count is None or len(params) < count):
        m = st.wait_msg(link, "PARAM_VALUE", timeout_s=0.5)
        if m is not None:
            params[m.param_id] = m
            count = m.param_count
    assert count is not None and len(params) == count
    for name in ("COM_OF_LOSS_T", "MPC_THR_HOVER", "SIM_MASS", "SIM_THRUST_MAX", "MAV_SYS_ID"):
        assert name in params, name
    assert abs(params["COM_OF_LOSS_T"].param_value - 1.0) < 1e-6
    mass, thrust_max = params["SIM_MASS"].param_value, params["SIM_THRUST_MAX"].param_value
    assert abs(params["MPC_THR_HOVER"].param_value - mass * 9.81 / thrust_max) < 1e-3

    link.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 2.5, 9)
    v = st.wait_msg(link, "PARAM_VALUE", cond=lambda m: m.param_id == "COM_OF_LOSS_T")
    assert v is not None and abs(v.param_value - 2.5) < 1e-6
    link.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
    v = st.wait_msg(link, "PARAM_VALUE", cond=lambda m: m.param_id == "COM_OF_LOSS_T")
    assert abs(v.param_value - 2.5) < 1e-6

    link.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", -7.0, 9)
    msgs = st.drain(link, 0.5)
    values = [m for m in msgs if m.get_type() == "PARAM_VALUE" and m.param_id == "COM_OF_LOSS_T"]
    assert values and abs(values[-1].param_value - 2.5) < 1e-6, "out of range: value kept"
    texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
    assert any("COM_OF_LOSS_T" in t for t in texts), texts
