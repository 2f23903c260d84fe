"""Offboard as PX4 v1.15 does it: refused without a recent setpoint (with a STATUSTEXT), accepted
once a valid setpoint arrived less than COM_OF_LOSS_T ago (one is enough: PX4 checks recency, not
a stream), flown with rates + thrust, and on setpoint loss: hold, then land, then disarm."""

import time

import simtools as st


def test_offboard_is_refused_without_a_recent_setpoint_and_accepted_after_one(processes, sim_bin, port_scheme):
    link = st.start_fleet(processes, sim_bin, port_scheme).link()
    assert st.wait_msg(link, "ATTITUDE_QUATERNION", timeout_s=3.0) is not None
    assert st.command(link, st.CMD_ARM_DISARM, 1).result == st.MAV_RESULT_ACCEPTED
    st.drain(link)
    link.mav.command_long_send(1, 1, st.CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
    msgs = st.drain(link, 0.6)
    acks = [m for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == st.CMD_DO_SET_MODE]
    assert len(acks) == 1 and acks[0].result == st.MAV_RESULT_TEMPORARILY_REJECTED
    texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
    assert any("Offboard" in t for t in texts), texts
    hb = st.wait_msg(link, "HEARTBEAT")
    assert hb.custom_mode == st.MODE_HOLD

    # A setpoint older than COM_OF_LOSS_T (1 s) is no offboard signal.
    st.send_rates(link, 0.0)
    time.sleep(1.3)
    assert st.command(link, st.CMD_DO_SET_MODE, 1, 6, 0).result == st.MAV_RESULT_TEMPORARILY_REJECTED

    # One fresh setpoint is (PX4 v1.15's commander: now < t_setpoint + COM_OF_LOSS_T).
    st.send_rates(link, 0.0)
    assert st.command(link, st.CMD_DO_SET_MODE, 1, 6, 0).result == st.MAV_RESULT_ACCEPTED
    hb = st.wait_msg(link, "HEARTBEAT", cond=lambda m: m.custom_mode == st.MODE_OFFBOARD, timeout_s=1.5)
    assert hb is not None, "HEARTBEAT shows Offboard"


def test_stream_offboard_arm_then_climb_under_thrust_above_hover(processes, sim_bin, port_scheme):
    link = st.start_fleet(processes, sim_bin, port_scheme).link()
    assert st.wait_msg(link, "ATTITUDE_QUATERNION", timeout_s=3.0) is not None
    link.mav.param_request_read_send(1, 1, b"MPC_THR_HOVER", -1)
    hover = st.wait_msg(link, "PARAM_VALUE", cond=lambda m: m.param_id == "MPC_THR_HOVER").param_value
    thrust = min(1.0, hover * 1.4)

    st.stream_rates(link, 0.0, 1.2)
    st.send_rates(link, 0.0)
    assert st.command(link, st.CMD_DO_SET_MODE, 1, 6, 0).result == st.MAV_RESULT_ACCEPTED
    st.send_rates(link, 0.0)
    assert st.command(link, st.CMD_ARM_DISARM, 1).result == st.MAV_RESULT_ACCEPTED

    seen = {"hb": [], "z": []}

    def on_message(m):
        if m.get_type() == "HEARTBEAT":
            seen["hb"].append(m)
        elif m.get_type() == "LOCAL_POSITION_NED":
            seen["z"].append((m.time_boot_ms, m.z))

    st.stream_rates(link, thrust, 2.5, on_message=on_message)
    assert seen["hb"], "heartbeats during the flight"
    for hb in seen["hb"]:
        assert hb.custom_mode == st.MODE_OFFBOARD and hb.base_mode & st.ARMED_FLAG
    zs = [z for _, z in seen["z"]]
    assert zs[0] > -0.05, f"started on the ground: {zs[0]}"
    assert zs[-1] < -1.0, f"climbed: z = {zs[-1]:.2f} m"
    late = zs[len(zs) // 2:]
    assert all(b < a for a, b in zip(late, late[1:])), "still climbing"


def test_offboard_loss_holds_then_lands_then_disarms(processes, sim_bin, port_scheme):
    fleet = st.start_fleet(
        processes, sim_bin, port_scheme,
        args=["--param", "SIM_OBL_HOLD_T=1.5", "--param", "MPC_LAND_SPEED=1.5", "--param", "COM_DISARM_LAND=0.5"],
    )
    link = fleet.link()
    assert st.wait_msg(link, "ATTITUDE_QUATERNION", timeout_s=3.0) is not None
    link.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 0.5, 9)
    assert st.wait_msg(link, "PARAM_VALUE", cond=lambda m: m.param_id == "COM_OF_LOSS_T").param_value == 0.5

    st.stream_rates(link, 0.0, 1.2)
    assert st.command(link, st.CMD_DO_SET_MODE, 1, 6, 0).result == st.MAV_RESULT_ACCEPTED
    st.send_rates(link, 0.0)
    assert st.command(link, st.CMD_ARM_DISARM, 1).result == st.MAV_RESULT_ACCEPTED
    st.stream_rates(link, 0.65, 1.5)

    # Setpoints stop: record what the vehicle says until it has disarmed.
    t_stop = time.monotonic()
    events = []
    end = t_stop + 15.0
    while time.monotonic() < end:
        m = link.recv_match(blocking=True, timeout=0.2)
        if m is None:
            continue
        t = time.monotonic() - t_stop
        kind = m.get_type()
        if kind == "HEARTBEAT":
            events.append((t, "mode", m.custom_mode, bool(m.base_mode & st.ARMED_FLAG)))
            if not m.base_mode & st.ARMED_FLAG:
                # EXTENDED_SYS_STATE comes at 1 Hz: give it time to report the ground.
                end = min(end, time.monotonic() + 1.2)
        elif kind == "EXTENDED_SYS_STATE":
            events.append((t, "landed", m.landed_state, None))
        elif kind == "STATUSTEXT":
            events.append((t, "text", m.text, None))
        elif kind == "LOCAL_POSITION_NED":
            events.append((t, "z", m.z, None))

    def first(pred):
        return next((e for e in events if pred(e)), None)

    hold = first(lambda e: e[1] == "mode" and e[2] == st.MODE_HOLD)
    land = first(lambda e: e[1] == "mode" and e[2] == st.MODE_LAND)
    landing = first(lambda e: e[1] == "landed" and e[2] == 4)
    on_ground = first(lambda e: e[1] == "landed" and e[2] == 1)
    disarmed = first(lambda e: e[1] == "mode" and not e[3])
    assert hold and land and on_ground and disarmed, events[-20:]
    assert hold[0] < 0.5 + 1.2, f"hold {hold[0]:.2f} s after the last setpoint"
    assert hold[0] < land[0] < disarmed[0], (hold, land, disarmed)
    assert on_ground[0] > land[0], on_ground
    assert land[0] - hold[0] > 1.0, "held before landing"
    assert landing is None or landing[0] >= land[0] - 0.1
    assert any(e[1] == "text" and "offboard" in e[2].lower() for e in events), "failsafe STATUSTEXT"
    zs_in_hold = [e[2] for e in events if e[1] == "z" and hold[0] + 0.5 < e[0] < land[0]]
    assert zs_in_hold and max(zs_in_hold) < -0.5, "in the air during hold"
    z_final = [e[2] for e in events if e[1] == "z"][-1]
    assert abs(z_final) < 0.05, f"on the ground at the end: z = {z_final}"


def test_setpoints_with_an_ignored_rate_are_not_a_proof_of_life(processes, sim_bin, port_scheme):
    link = st.start_fleet(processes, sim_bin, port_scheme).link()
    assert st.wait_msg(link, "ATTITUDE_QUATERNION", timeout_s=3.0) is not None
    end = time.monotonic() + 1.3
    while time.monotonic() < end:
        # Rates with the roll rate ignored: PX4 publishes no setpoint at all.
        st.send_rates(link, 0.0, type_mask=128 | 1)
        # rust-mavlink's SET_ATTITUDE_TARGET default: mask 1 and an all-zero quaternion.
        link.mav.set_attitude_target_send(0, 1, 1, 1, [0.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.5)
        time.sleep(0.02)
    assert st.command(link, st.CMD_DO_SET_MODE, 1, 6, 0).result == st.MAV_RESULT_TEMPORARILY_REJECTED
