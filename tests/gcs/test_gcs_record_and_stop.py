"""How a `gcs run` ends: by `--duration-s` with `--record` (the .tlog and law.csv it leaves
behind, read back with pymavlink as a user would), and by Ctrl-C (the vehicles are told to land
before the process exits)."""

import csv
import math
import time

import gcstools as gt

# The paper scenario has no ground: a landing never completes, so every run here uses a short
# --land-timeout-s and expects the gcs to give up on the landings and still exit with 0.
LAND_TIMEOUT_S = 3.0


def test_duration_with_record_writes_a_readable_tlog_and_law_csv(flight, tmp_path):
    rec = tmp_path / "rec"
    duration_s = 12.0
    t_start = time.time()
    f = flight(name="record", gcs_args=["--record", rec, "--duration-s", duration_s],
               land_timeout_s=LAND_TIMEOUT_S)
    f.wait_all_flying()
    # After the duration: land requests (up to ~4 s of command retries and mode confirmation),
    # then the land timeout; 20 s more than that is generous for a loaded machine.
    code = f.wait_gcs_exit(timeout_s=duration_s + LAND_TIMEOUT_S + 20.0)
    t_end = time.time()
    # The paper scenario has no ground: no landing can be confirmed, and the exit status says so.
    assert code == 4, f"gcs exit code {code}{f.diag()}"
    log = f.gcs_log()
    assert "duration reached" in log, f"did not stop on --duration-s{f.diag()}"

    msgs = gt.read_tlog(rec / "flight.tlog")
    assert len(msgs) > 1000, f"only {len(msgs)} messages in flight.tlog"
    bad = [m for m in msgs if m.get_type() == "BAD_DATA"]
    assert not bad, f"{len(bad)} undecodable records in flight.tlog, e.g. {bad[0]}"

    # Timestamps: µs since the epoch, within the test's wall-clock window, in file order. The
    # recorder stamps a frame in the task that sends or receives it and then queues it, so two
    # tasks racing may swap order by microseconds: allow 1 ms backwards, no more.
    stamps = [m._timestamp for m in msgs]
    assert t_start - 1.0 <= stamps[0] and stamps[-1] <= t_end + 1.0, (
        f"timestamps {stamps[0]:.3f}..{stamps[-1]:.3f} outside the run {t_start:.3f}..{t_end:.3f}"
    )
    worst_back = max((a - b for a, b in zip(stamps, stamps[1:])), default=0.0)
    assert worst_back < 1e-3, f"timestamps go back by {worst_back * 1e3:.3f} ms"

    setpoints = [m for m in msgs if m.get_type() == "SET_ATTITUDE_TARGET"]
    assert setpoints, "no SET_ATTITUDE_TARGET in flight.tlog"
    for m in setpoints:
        assert m.get_srcSystem() == gt.GCS_SYSTEM_ID, f"setpoint from system {m.get_srcSystem()}"
        assert m.type_mask == gt.TYPE_MASK_RATES, f"type_mask {m.type_mask}, want {gt.TYPE_MASK_RATES}"
        assert m.target_system in gt.SYSTEM_IDS, f"target_system {m.target_system}"
        assert math.isfinite(m.thrust) and 0.0 <= m.thrust <= 1.0, f"thrust {m.thrust}"
        rates = (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate)
        assert all(math.isfinite(r) for r in rates), f"rates {rates}"
    for s in gt.SYSTEM_IDS:
        ts = [m._timestamp for m in setpoints if m.target_system == s]
        span = ts[-1] - ts[0] if len(ts) > 1 else 0.0
        # Streamed from the warm-up (1.5 s before offboard) until the landing: of the 12 s,
        # ~3-4 s go to start-up, so at least 5 s of stream even on a slow start.
        assert span > 5.0, f"vehicle {s}: setpoints over only {span:.1f} s"
        hz = (len(ts) - 1) / span
        # 50 Hz control tick; a loaded machine may skip some ticks, never add any.
        assert 40.0 <= hz <= 55.0, f"vehicle {s}: setpoints at {hz:.1f} Hz, want ~50"
        thrusts = [m.thrust for m in setpoints if m.target_system == s]
        assert max(thrusts) - min(thrusts) > 0.01, f"vehicle {s}: constant thrust, the law never ran"

    for kind in ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"):
        for s in gt.SYSTEM_IDS:
            n = sum(1 for m in msgs if m.get_type() == kind and m.get_srcSystem() == s)
            # Asked for at 50 Hz (config) over ~10 s of readiness; 100 is a loose floor.
            assert n > 100, f"only {n} {kind} from vehicle {s} in flight.tlog"
    others = {m.get_srcSystem() for m in msgs} - set(gt.SYSTEM_IDS) - {gt.GCS_SYSTEM_ID}
    assert not others, f"frames of unexpected system ids recorded: {others}"

    with open(rec / "law.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    assert header[:3] == ["t_law_s", "vehicle", "active"], f"law.csv header {header[:5]}"
    body = rows[1:]
    assert all(len(r) == len(header) for r in body), "law.csv rows with the wrong column count"
    per_vehicle = {}
    for r in body:
        per_vehicle.setdefault(r[1], []).append(r)
    assert set(per_vehicle) == {"uav1", "uav2", "uav3", "uav4"}, f"law.csv vehicles {set(per_vehicle)}"
    col = {name: i for i, name in enumerate(header)}
    for name, vrows in per_vehicle.items():
        # ~8 s of law at 50 Hz; 200 rows is a loose floor.
        assert len(vrows) > 200, f"{name}: only {len(vrows)} law.csv rows"
        t = [float(r[col["t_law_s"]]) for r in vrows]
        assert all(b >= a for a, b in zip(t, t[1:])), f"{name}: t_law_s goes backwards"
        assert all(0.0 <= float(r[col["thrust_norm"]]) <= 1.0 for r in vrows), f"{name}: thrust_norm"


def test_ctrl_c_lands_every_vehicle_before_exiting(flight, tmp_path):
    rec = tmp_path / "rec"
    land_timeout_s = 5.0
    f = flight(name="ctrlc", gcs_args=["--record", rec], land_timeout_s=land_timeout_s)
    m = f.monitor
    t_flying = f.wait_all_flying()
    # Let the law fly for a second first (sim time, read off the link, not a sleep).
    assert m.wait_until(lambda mon: mon.sim_time_s > t_flying + 1.0, timeout_s=10.0)
    assert not any(b.landing for b in m.beats), "a vehicle was landing before Ctrl-C"
    assert m.all_flying_offboard(), f"not all flying before Ctrl-C{f.diag()}"

    t_sig = f.interrupt_gcs()
    # The LAND switch goes out at once; its HEARTBEAT comes within ~1 s (1 Hz heartbeats). 8 s
    # allows the gcs's own retries (1 s ack timeout) on a loaded machine.
    ok = m.wait_until(lambda mon: mon.all_landing(), timeout_s=8.0)
    assert ok, (f"not every vehicle in AUTO.LAND after Ctrl-C: {[m.last_beat(s) for s in gt.SYSTEM_IDS]}"
                f"{f.diag()}")
    first_land = min(b.t_wall for b in m.beats if b.landing)
    assert first_land >= t_sig, "LAND seen before the signal"
    # It then waits up to the land timeout for landings that never come (no ground here).
    code = f.wait_gcs_exit(timeout_s=land_timeout_s + 15.0)
    # No ground in the paper scenario: exit 4, landing not confirmed (README, exit status).
    assert code == 4, f"gcs exit code {code} after Ctrl-C{f.diag()}"
    log = f.gcs_log()
    assert "exit 4: landing not confirmed" in log, f"no reason for the exit status{f.diag()}"
    assert "Ctrl-C" in log, f"the gcs did not report the Ctrl-C{f.diag()}"
    assert "panic" not in log.lower(), f"panic in the gcs log{f.diag()}"

    # What it sent: DO_SET_MODE (custom, AUTO, LAND) to each vehicle, after the signal.
    lands = [
        x for x in gt.read_tlog(rec / "flight.tlog")
        if x.get_type() == "COMMAND_LONG" and x.command == gt.CMD_DO_SET_MODE
        and (round(x.param1), round(x.param2), round(x.param3)) == (1, gt.MAIN_AUTO, gt.SUB_LAND)
    ]
    assert {x.target_system for x in lands} == set(gt.SYSTEM_IDS), (
        f"DO_SET_MODE(AUTO.LAND) sent to {sorted({x.target_system for x in lands})}"
    )
    assert all(x._timestamp >= t_sig - 0.01 for x in lands), "a land command before Ctrl-C"
