#!/usr/bin/env bash
# Real-time benchmark of vehicle-sim (not a test): one process, N vehicles flying in Hold
# (scenario `hover`: position, attitude and rate loops, motor lag, RK4 at 250 Hz), 50 Hz
# ATTITUDE_QUATERNION + ATTITUDE + LOCAL_POSITION_NED per vehicle on the onboard link, the
# monitoring link at its default 10 Hz, one MAVLink message per datagram as PX4 does.
#
#   vehicle-sim/benches/realtime.sh [DURATION_S] [N ...]      (defaults: 20 s, N = 4 100 1000)
#   EXTRA="--pack-datagrams" vehicle-sim/benches/realtime.sh   (extra options for every run)
#
# Nobody listens on the destination ports (the kernel drops the datagrams after the send), so
# the figures are the simulator's own cost. Each run checks itself before its figures count:
# every vehicle must still be armed and airborne at the end (they all flew the whole run) and the
# loop must never have slipped (given up catching up with the wall clock); datagrams the kernel
# refused or an impairment dropped are counted and printed beside the figures. A run that fails
# a check is reported and the script exits 1 after the summary. Prints each run's report and a
# summary: real-time factor, CPU seconds of the simulator thread (getrusage), CPU per vehicle,
# peak resident memory (getrusage ru_maxrss), datagrams dropped.
set -euo pipefail
cd "$(dirname "$0")/../.."

duration=${1:-20}
shift || true
counts=("$@")
[ ${#counts[@]} -gt 0 ] || counts=(4 100 1000)

cargo build --release -p vehicle-sim --quiet
bin=${CARGO_TARGET_DIR:-target}/release/vehicle-sim

# The value after `label` on the report line that starts with it, field `k` counted after it.
field() { awk -v label="$2" -v k="$3" 'index($0, label) == 1 { n = split(substr($0, length(label) + 1), f, " "); print f[k] }' <<<"$1"; }

summary=()
failed=0
for n in "${counts[@]}"; do
    # Ports far from PX4's, one range per role, wide enough for n vehicles.
    args=(--scenario hover --vehicles "$n" --duration-s "$duration" --report --status-period-s 0
          --onboard-remote-base 20000 --onboard-local-base 23000 --gcs-local-base 26000 --gcs-port 29000
          ${EXTRA:-})
    echo "==> $bin ${args[*]}"
    out=$("$bin" "${args[@]}")
    echo "$out" | sed -n '/^vehicles/,$p'

    rtf=$(field "$out" "real-time factor" 1)
    cpu=$(field "$out" "cpu (sim thread)" 1)
    core=$(field "$out" "cpu (sim thread)" 4)
    per=$(field "$out" "cpu per vehicle" 1)
    rss=$(field "$out" "peak memory" 1)
    armed=$(field "$out" "at the end" 1)
    airborne=$(field "$out" "at the end" 5)
    slips=$(field "$out" "late steps" 7)
    send_errors=$(field "$out" "sent" 5)
    impaired=$(field "$out" "sent" 8)
    dropped=$((send_errors + impaired))

    problems=()
    [ "$armed" = "$n" ] || problems+=("only $armed of $n armed at the end")
    [ "$airborne" = "$n" ] || problems+=("only $airborne of $n airborne at the end")
    [ "$slips" = "0" ] || problems+=("the loop slipped $slips times")
    verdict=ok
    if [ ${#problems[@]} -gt 0 ]; then
        verdict=FAILED
        failed=1
        printf 'CHECK FAILED for N = %s: %s\n' "$n" "$(printf '%s; ' "${problems[@]}")" >&2
    fi
    summary+=("$(printf '%6s  %8s  %9s  %8s  %10s  %9s  %8s  %s' \
        "$n" "$rtf" "$cpu" "$core" "$per" "$rss" "$dropped" "$verdict")")
done
echo
printf '%6s  %8s  %9s  %8s  %10s  %9s  %8s  %s\n' N RTF "CPU s" "% core" "us/veh/s" "RSS MiB" dropped check
printf '%s\n' "${summary[@]}"
exit "$failed"
