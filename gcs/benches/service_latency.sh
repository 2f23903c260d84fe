#!/usr/bin/env bash
# Benchmark (not a test) of the service at 50 Hz against the bundled simulator on this machine:
# tick compute time, telemetry-in to setpoint-out latency (p50/p99), CPU, tick jitter and peak
# resident memory of both processes, for N vehicles. Every run validates itself before any of
# its figures is printed.
#
#   gcs/benches/service_latency.sh [SECONDS] [N ...]      (default: 30 s, N = 4 100 1000)
#
#   environment: SYSTEM_ID_BASE (1..=254, default 1: vehicle-sim's --system-id-base),
#                KEEP=1 (keep every run's logs; a failed run's are always kept),
#                SKIP_BUILD=1 (use the release binaries as they are),
#                LAW_THREADS=K (gcs run --law-threads K; default: the service's own choice),
#                ALIGNED_STREAMS=1 (vehicle-sim --aligned-streams: every vehicle's telemetry at the
#                same phase, which the service's tick locks to; default: spread over the period),
#                VEHICLES_PER_SIM=M (default 1000: N vehicles are simulated by ceil(N / M)
#                vehicle-sim processes, each of consecutive vehicles, so that no one simulator
#                has to keep more than M in real time),
#                NICE=K (run both processes under `nice -n K`; a negative K, root only, lets them
#                preempt other work on a shared machine: a diagnostic, say so beside its figures),
#                CARGO_TARGET_DIR (where the release binaries are).
#
# One run, for each N:
#  1. Picks a free UDP port range for the service (udpin BASE..BASE+N-1) and one for the
#     simulator's onboard links (probed by binding every port on 127.0.0.1), and writes the
#     configuration with gen_config.py (ring graph, v_d = 0, system ids by the simulator's rule
#     1 + ((B - 1 + i) mod 254), so every one of the N vehicles matches its link).
#  2. Starts `gcs run --no-api` and, once the service has bound all N links, `vehicle-sim
#     --scenario hover` (N quadrotors armed in Hold at 10 m, one common local frame, no monitoring
#     link), as K = ceil(N / VEHICLES_PER_SIM) processes: process k simulates vehicles
#     i0..i0+M-1 (i0 = k M) with the ports and system ids those vehicles have in the configuration.
#  3. Waits until all N vehicles are in the law (N `Engaged` events; at most ready_timeout_s + 30
#     s), then measures for SECONDS: CPU of both processes (all threads, /proc/PID/stat utime +
#     stime) over exactly that window, then Ctrl-C (SIGINT) to gcs, which takes its figures
#     (`--stats-json`) before it starts landing. `--land-timeout-s 1` lets it exit 1 s later with
#     exit status 4 (landing not confirmed), the expected status here; the vehicles are then
#     descending in LAND, still armed and airborne, when the simulator is stopped (SIGTERM: it
#     finishes its step and prints its `--report`).
#  4. Validates, and counts no figure of a run that fails any check:
#     - gcs exited with 0 or 4 (1 = error, 3 = a vehicle lost/failed/never flew);
#     - all N vehicles reached Flying within the wait (`vehicles_flown == N`);
#     - the law ran for every vehicle that had flown on every engaged tick
#       (`ticks_all_in_law == ticks_engaged > 0`) and for all N on every tick after all had flown
#       (`min_in_law_after_all_flew == N`);
#     - no service task failed (`task_failures == 0`);
#     - no input frame dropped (all six `dropped` counters 0: on one loopback host with matching
#       system ids none is legitimate; a wrong-system drop is exactly the id mismatch this check
#       exists for);
#     - latency samples were taken; both processes were alive for the whole window;
#     - every simulator's report: all its vehicles armed and airborne at the end, no slip of its paced
#       loop (a slipped simulator streams late telemetry, so the latency would not be the
#       service's), no malformed datagram and no frame "not addressed to us" received.
#     Beside the figures, not failures by themselves (a loss that mattered shows in the in-law
#     checks): the datagrams the kernel dropped on a full receive buffer of the service's sockets
#     (/proc/net/udp "drops" until the stop; column kdrops) and of the simulator's, the datagrams
#     the simulator could not send, the system-wide UDP receive-buffer overflows during the run
#     (/proc/net/snmp, other processes included) and the service's achieved tick rate.
#
# Table (one row per run): load1 = 1-minute load average just before the run; window = measured
# seconds; engaged = ticks with the formation engaged / all ticks of the run (compute and jitter
# percentiles are over all ticks, latency over the law's setpoints only); gcs/sim cpu% = % of one
# core over the window (sim: all K processes together); RSS = peak resident memory (gcs: `peak_rss_bytes` of --stats-json,
# vehicle-sim: the sum of the K processes' "peak memory" of --report), MiB; sims = K; kdrops = datagrams the kernel dropped before the
# service read them. A run that fails a check prints FAILED and no figure; exit status 1 if any
# run failed.
set -euo pipefail
export LC_ALL=C
[ "${BASH_VERSINFO[0]}" -ge 5 ] || { echo "needs bash 5 (EPOCHREALTIME)" >&2; exit 2; }
cd "$(dirname "$0")/../.."
secs=${1:-30}
shift || true
sizes=("$@")
[ ${#sizes[@]} -gt 0 ] || sizes=(4 100 1000)
id_base=${SYSTEM_ID_BASE:-1}
case "$secs" in '' | *[!0-9]*) echo "SECONDS must be a positive integer, got '$secs'" >&2; exit 2 ;; esac
[ "$secs" -ge 1 ] || { echo "SECONDS must be at least 1" >&2; exit 2; }
case "${VEHICLES_PER_SIM:-1000}" in '' | *[!0-9]* | 0) echo "VEHICLES_PER_SIM must be a positive integer" >&2; exit 2 ;; esac
for n in "${sizes[@]}"; do
    case "$n" in '' | *[!0-9]* | 0) echo "N must be a positive integer, got '$n'" >&2; exit 2 ;; esac
done

[ "${SKIP_BUILD:-0}" = 1 ] || cargo build --release --workspace --bins -q
bin=${CARGO_TARGET_DIR:-target}/release
for b in gcs vehicle-sim; do [ -x "$bin/$b" ] || { echo "no $bin/$b: build it first" >&2; exit 2; }; done
ready_timeout_s=60 # gen_config.py's service.ready_timeout_s
nice=()
[ -z "${NICE:-}" ] || nice=(nice -n "$NICE")
clk_tck=$(getconf CLK_TCK)

gcs_pid=
sim_pids=()
run_dir=
keep_dirs=()

# Whether process $1 is running (a zombie, exited but not yet waited for, is not).
alive() {
    [ -n "$1" ] && [ -r "/proc/$1/stat" ] || return 1
    local state
    state=$(awk '{print $3}' "/proc/$1/stat" 2>/dev/null) || return 1
    [ -n "$state" ] && [ "$state" != Z ] && [ "$state" != X ]
}

# Wall clock in microseconds; seconds since such a time, to 0.1 s.
now_us() { echo "${EPOCHREALTIME/./}"; }
seconds_since() { local d=$(($(now_us) - $1)); printf '%d.%d' $((d / 1000000)) $((d % 1000000 / 100000)); }

# CPU seconds (utime + stime, all threads) of process $1 so far.
cpu_of() { awk -v hz="$clk_tck" '{printf "%.2f", ($14 + $15) / hz}' "/proc/$1/stat"; }

# Whether every simulator is running; their CPU seconds together.
sims_alive() {
    local pid
    for pid in "${sim_pids[@]}"; do alive "$pid" || return 1; done
}
sims_cpu() {
    local pid total=0 c
    for pid in "${sim_pids[@]}"; do
        c=$(cpu_of "$pid") || return 1
        total=$(awk -v a="$total" -v b="$c" 'BEGIN {printf "%.2f", a + b}')
    done
    echo "$total"
}

# Waits up to $2 s for process $1 (a child of this shell) to exit, then SIGKILL; its exit
# status in reaped_rc.
reaped_rc=
reap() {
    local pid=$1 limit=$2 i=0
    reaped_rc=0
    while alive "$pid" && [ "$i" -lt $((limit * 10)) ]; do sleep 0.1; i=$((i + 1)); done
    if alive "$pid"; then
        echo "pid $pid still running after ${limit} s: SIGKILL" >&2
        kill -KILL "$pid" 2>/dev/null || true
    fi
    wait "$pid" 2>/dev/null || reaped_rc=$?
}

# Ends this script's own processes (only those it started, by pid).
cleanup() {
    local pid
    for pid in $gcs_pid "${sim_pids[@]}"; do
        if alive "$pid"; then kill -TERM "$pid" 2>/dev/null || true; fi
    done
    for pid in $gcs_pid "${sim_pids[@]}"; do
        if [ -n "$pid" ]; then reap "$pid" 5; fi
    done
    gcs_pid= sim_pids=()
    if [ -n "$run_dir" ] && [ -d "$run_dir" ] && [ "${KEEP:-0}" != 1 ]; then
        rm -rf "$run_dir"
    fi
}
trap cleanup EXIT
trap 'echo "interrupted" >&2; exit 130' INT TERM

# The first base B (from 20000, step 5000) with UDP ports B..B+N-1 and L..L+N-1 free on
# 127.0.0.1, L = B + N rounded up to 1000 (the simulator's onboard links bind those).
free_bases() {
    python3 - "$1" <<'PY'
import socket, sys
n = int(sys.argv[1])
gap = -(-n // 1000) * 1000
def free(lo, hi):
    socks = []
    try:
        for p in range(lo, hi):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            s.bind(("127.0.0.1", p))
        return True
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()
for b in range(20000, 65536, 5000):
    l = b + gap
    if l + n <= 65536 and free(b, b + n) and free(l, l + n):
        print(b, l)
        sys.exit(0)
sys.exit(f"no free UDP port ranges for {n} vehicles")
PY
}

# Datagrams the kernel dropped (socket receive buffer full) on the UDP sockets bound to
# 127.0.0.1 ports $1..$1+$2-1 (/proc/net/udp "drops"), while they are open.
socket_drops() {
    python3 -c '
import sys
lo, n = int(sys.argv[1]), int(sys.argv[2])
d = 0
for line in open("/proc/net/udp").readlines()[1:]:
    f = line.split()
    ip, port = f[1].split(":")
    if ip == "0100007F" and lo <= int(port, 16) < lo + n:
        d += int(f[-1])
print(d)' "$1" "$2"
}

udp_rcvbuf_errors() { awk '/^Udp:/ { if (!h) { for (i = 1; i <= NF; i++) c[$i] = i; h = 1 } else print $c["RcvbufErrors"] }' /proc/net/snmp; }

rows=()
failed=0
for n in "${sizes[@]}"; do
    run_dir=$(mktemp -d "${TMPDIR:-/tmp}/service_latency.$n.XXXXXX")
    bases=$(free_bases "$n") || { echo "N = $n: no free UDP port ranges" >&2; exit 1; }
    read -r remote_base local_base <<<"$bases"
    python3 gcs/benches/gen_config.py "$n" "$remote_base" "$id_base" > "$run_dir/cfg.toml"
    load1=$(cut -d' ' -f1 /proc/loadavg)
    rcvbuf0=$(udp_rcvbuf_errors)
    echo "==> N = $n: $bin/gcs of $(date -r "$bin/gcs" '+%F %T'), $bin/vehicle-sim of $(date -r "$bin/vehicle-sim" '+%F %T')"
    echo "    load average $(cut -d' ' -f1-3 /proc/loadavg)${NICE:+; both processes at nice $NICE}; udpin $remote_base..$((remote_base + n - 1)), simulator $local_base..$((local_base + n - 1)); logs in $run_dir"

    # The service first, so that its ports are bound when the simulator starts sending. Its
    # --duration-s is only a backstop: the script stops it with SIGINT.
    "${nice[@]}" "$bin/gcs" run --config "$run_dir/cfg.toml" --no-api --duration-s "$((ready_timeout_s + secs + 120))" \
        --land-timeout-s 1 --stats-json "$run_dir/stats.json" ${LAW_THREADS:+--law-threads "$LAW_THREADS"} > "$run_dir/gcs.log" 2>&1 &
    gcs_pid=$!
    i=0
    while alive "$gcs_pid" && [ "$(grep -c ': link udpin:' "$run_dir/gcs.log" || true)" -lt "$n" ] && [ "$i" -lt 300 ]; do
        sleep 0.1; i=$((i + 1))
    done
    per_sim=${VEHICLES_PER_SIM:-1000}
    sims=$(((n + per_sim - 1) / per_sim))
    for ((k = 0; k < sims; k++)); do
        i0=$((k * per_sim))
        m=$((n - i0 < per_sim ? n - i0 : per_sim))
        # Vehicle i0's system id by the configuration's rule 1 + ((B - 1 + i) mod 254).
        sim_args=(--vehicles "$m" --scenario hover --local-origin common --no-gcs-link
                  --system-id-base "$((1 + (id_base - 1 + i0) % 254))"
                  --grid-vehicles "$n" --grid-first "$i0"
                  --onboard-remote-base "$((remote_base + i0))" --onboard-local-base "$((local_base + i0))"
                  --ready-delay-s 1 --duration-s "$((ready_timeout_s + secs + 180))" --report --status-period-s 0)
        [ "${ALIGNED_STREAMS:-0}" != 1 ] || sim_args+=(--aligned-streams)
        "${nice[@]}" "$bin/vehicle-sim" "${sim_args[@]}" > "$run_dir/sim.$k.log" 2>&1 &
        sim_pids+=($!)
    done

    # Until every vehicle is in the law (or either process died, or the wait ran out).
    t_start=$(now_us)
    engaged=0
    while alive "$gcs_pid" && sims_alive; do
        engaged=$(grep -c ' INFO v[0-9]*: Engaged$' "$run_dir/gcs.log" || true)
        [ "$engaged" -ge "$n" ] && break
        [ $(($(now_us) - t_start)) -lt $(((ready_timeout_s + 30) * 1000000)) ] || break
        sleep 0.2
    done
    echo "    $engaged of $n engaged after $(seconds_since "$t_start") s (since the $sims simulator(s) started); measuring ${secs} s"

    # The measured window, CPU of both processes over it.
    window_ok=1
    gcs_cpu0=$(cpu_of "$gcs_pid" 2>/dev/null || echo nan)
    sim_cpu0=$(sims_cpu 2>/dev/null || echo nan)
    w0=$(now_us)
    while [ $(($(now_us) - w0)) -lt $((secs * 1000000)) ]; do
        alive "$gcs_pid" && sims_alive || { window_ok=0; break; }
        sleep 0.1
    done
    gcs_cpu1=$(cpu_of "$gcs_pid" 2>/dev/null || echo nan)
    sim_cpu1=$(sims_cpu 2>/dev/null || echo nan)
    w1=$(now_us)

    echo "    window done; load average $(cut -d' ' -f1-3 /proc/loadavg); the tick's phase lock: $(grep -c 'tick locked to the telemetry' "$run_dir/gcs.log" || true) acquired, $(grep -c 'no longer locked to the telemetry' "$run_dir/gcs.log" || true) lost so far"
    gcs_kdrops=$(socket_drops "$remote_base" "$n")
    sim_kdrops=$(socket_drops "$local_base" "$n")

    # Stop: gcs first (its figures are taken at the signal), then the simulator.
    if alive "$gcs_pid"; then kill -INT "$gcs_pid"; fi
    reap "$gcs_pid" 30
    gcs_rc=$reaped_rc gcs_pid=
    sim_rcs=()
    for pid in "${sim_pids[@]}"; do
        if alive "$pid"; then kill -TERM "$pid"; fi
    done
    for pid in "${sim_pids[@]}"; do
        reap "$pid" 15
        sim_rcs+=("$reaped_rc")
    done
    sim_pids=()
    sim_rc=$(IFS=,; echo "${sim_rcs[*]}")
    rcvbuf1=$(udp_rcvbuf_errors)

    set +e
    python3 - "$run_dir/row" "$run_dir" "$n" "$secs" "$load1" "$engaged" "$window_ok" "$w0" "$w1" \
        "$gcs_cpu0" "$gcs_cpu1" "$sim_cpu0" "$sim_cpu1" "$gcs_rc" "$sim_rc" "$((rcvbuf1 - rcvbuf0))" "$gcs_kdrops" "$sim_kdrops" "$per_sim" <<'PY'
import json, math, os, re, sys

(row_file, run_dir, n, secs, load1, engaged, window_ok, w0, w1, gc0, gc1, sc0, sc1, gcs_rc, sim_rc,
 rcvbuf, gcs_kdrops, sim_kdrops, per_sim) = sys.argv[1:]
n, secs, engaged, window_ok = int(n), int(secs), int(engaged), window_ok == "1"
gcs_rc, rcvbuf = int(gcs_rc), int(rcvbuf)
sim_rcs = [int(x) for x in sim_rc.split(",")]
window = (int(w1) - int(w0)) * 1e-6
problems = []
ms = lambda x: f"{x * 1e3:.3f}"

def pct(c0, c1):
    try:
        v = 100 * (float(c1) - float(c0)) / window
        return v if math.isfinite(v) else float("nan")
    except ValueError:
        return float("nan")

gcs_cpu, sim_cpu = pct(gc0, gc1), pct(sc0, sc1)
if gcs_rc not in (0, 4):
    problems.append(f"gcs exited with {gcs_rc} (expected 0 or 4)")
for k, rc in enumerate(sim_rcs):
    if rc != 0:
        problems.append(f"vehicle-sim {k} exited with {rc}")
if engaged < n:
    problems.append(f"only {engaged} of {n} vehicles engaged before the measurement")
if not window_ok or window < 0.95 * secs:
    problems.append(f"a process ended during the {window:.1f} s window")

try:
    s = json.load(open(os.path.join(run_dir, "stats.json")))
except (OSError, ValueError) as e:
    s = None
    problems.append(f"no --stats-json: {e}")
if s is not None:
    st, d = s["stats"], s["dropped"]
    if s["vehicles"] != n:
        problems.append(f"the service had {s['vehicles']} vehicles, not {n}")
    if s["vehicles_flown"] != n:
        problems.append(f"vehicles_flown {s['vehicles_flown']} != {n}")
    if s["ticks_engaged"] <= 0 or s["ticks_all_in_law"] != s["ticks_engaged"]:
        problems.append(f"ticks_all_in_law {s['ticks_all_in_law']} != ticks_engaged {s['ticks_engaged']}")
    if s["min_in_law_after_all_flew"] != n:
        problems.append(f"min_in_law_after_all_flew {s['min_in_law_after_all_flew']} != {n}")
    if s["task_failures"] != 0:
        problems.append(f"{s['task_failures']} task failures")
    if sum(d.values()) != 0:
        problems.append("dropped input: " + ", ".join(f"{k} {v}" for k, v in d.items() if v))
    if st["latency_samples"] == 0:
        problems.append("no latency samples")

# Every simulator: the vehicles it was given (consecutive, VEHICLES_PER_SIM each but the last).
per_sim = int(per_sim)
sim_rss, send_errors, sim_lines = 0.0, 0, []
for k in range(len(sim_rcs)):
    m_k = min(per_sim, n - k * per_sim)
    name = f"simulator {k}" if len(sim_rcs) > 1 else "the simulator"
    try:
        sim = open(os.path.join(run_dir, f"sim.{k}.log")).read()
    except OSError as e:
        problems.append(f"{name}: no log: {e}")
        continue
    def grab(pattern, what):
        m = re.search(pattern, sim, re.M)
        if not m:
            problems.append(f"{name}'s report has no {what}")
        return m
    m = grab(r"^at the end\s+(\d+) of (\d+) armed, (\d+) airborne", "fleet state at the end")
    if m:
        armed, total, airborne = map(int, m.groups())
        if total != m_k or armed != m_k or airborne != m_k:
            problems.append(f"{name}: {armed} of {total} armed, {airborne} airborne at the end (want {m_k})")
    m = grab(r"^late steps\s+(\d+) \(max lag ([0-9.]+) ms\), slips (\d+)", "late steps")
    if m and int(m.group(3)) != 0:
        problems.append(f"{name}'s loop slipped {m.group(3)} times")
    m = grab(r"^peak memory\s+([0-9.]+) MiB", "peak memory")
    sim_rss += float(m.group(1)) if m else float("nan")
    m = grab(r"^sent\s+\d+ datagrams, \d+ bytes, (\d+) send errors, (\d+) dropped", "send counters")
    send_errors += int(m.group(1)) if m else 0
    m = grab(r"^received\s+\d+ datagrams, \d+ frames, (\d+) malformed", "receive counters")
    if m and int(m.group(1)) != 0:
        problems.append(f"{name} received {m.group(1)} malformed frames")
    m = grab(r"(\d+) not addressed to us\s*$", "protocol counters")
    if m and int(m.group(1)) != 0:
        problems.append(f"{name} got {m.group(1)} frames not addressed to it")
    sim_lines.append(f"    sim {k}: " + "; ".join(l.strip() for l in sim.splitlines()
                     if re.match(r"(real-time factor|at the end|late steps|cpu \(sim|sent|received|protocol)", l)))

if s is not None:
    print(f"    gcs: {s['vehicles_flown']}/{n} flew, ticks {st['ticks']} (engaged {s['ticks_engaged']}, all in law "
          f"{s['ticks_all_in_law']}), min in law after all flew {s['min_in_law_after_all_flew']}, task failures "
          f"{s['task_failures']}, frames in {s['frames_received']} out {s['frames_sent']}, dropped {sum(s['dropped'].values())}, "
          f"whole-run CPU {100 * s['cpu_s'] / s['wall_s']:.1f} % over {s['wall_s']:.1f} s "
          f"({st['ticks'] / s['wall_s']:.1f} ticks/s of {s['rate_hz']:g} Hz, interval p99 {ms(st['interval_s']['p99'])} ms), exit {gcs_rc}")
for l in sim_lines:
    print(l)
print(f"    datagrams the kernel dropped on a full receive buffer (/proc/net/udp, until the stop): "
      f"{gcs_kdrops} to gcs, {sim_kdrops} to vehicle-sim; the simulator could not send {send_errors}; "
      f"UDP receive-buffer overflows system-wide (/proc/net/snmp, other processes included): {rcvbuf}")
if problems:
    for p in problems:
        print(f"    CHECK FAILED for N = {n}: {p}")
verdict = "ok" if not problems else "FAILED"
if s is None or problems:
    # No figure of a failed run is printed.
    open(row_file, "w").write(f"{n:>6} {load1:>6} {window:>7.1f} {'-':>11} " + " ".join(f"{'-':>9}" for _ in range(9)) + f" {'-':>7} {len(sim_rcs):>4}  {verdict}")
    sys.exit(1)
mib = lambda b: b / (1024 * 1024)
open(row_file, "w").write(f"{n:>6} {load1:>6} {window:>7.1f} {str(s['ticks_engaged']) + '/' + str(st['ticks']):>11} "
      f"{ms(st['compute_s']['p50']):>9} {ms(st['compute_s']['p99']):>9} "
      f"{ms(st['latency_s']['p50']):>9} {ms(st['latency_s']['p99']):>9} "
      f"{gcs_cpu:>9.1f} {sim_cpu:>9.1f} {ms(st['jitter_s']['p99']):>9} "
      f"{mib(s['peak_rss_bytes']):>9.1f} {sim_rss:>9.1f} {gcs_kdrops:>7} {len(sim_rcs):>4}  {verdict}")
PY
    rc=$?
    set -e
    rows+=("$(cat "$run_dir/row" 2>/dev/null || printf '%6s  FAILED (the validation itself failed)' "$n")")
    if [ "$rc" -ne 0 ]; then
        failed=1
        keep_dirs+=("$run_dir")
        run_dir= # kept
    fi
    cleanup
done

echo
printf '%6s %6s %7s %11s %9s %9s %9s %9s %9s %9s %9s %9s %9s %7s %4s  %s\n' N load1 window engaged \
    comp_p50 comp_p99 lat_p50 lat_p99 gcs_cpu% sim_cpu% jit_p99 gcs_MiB sim_MiB kdrops sims check
printf '%6s %6s %7s %11s %9s %9s %9s %9s %9s %9s %9s %9s %9s %7s\n' '' '' s ticks ms ms ms ms core core ms RSS RSS 'to gcs' 
printf '%s\n' "${rows[@]}"
if [ "$failed" -ne 0 ]; then
    echo "validation failed; logs kept in: ${keep_dirs[*]}" >&2
fi
exit "$failed"
