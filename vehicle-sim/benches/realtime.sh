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
# the figures are the simulator's own cost. Prints each run's report and a summary table:
# real-time factor, CPU seconds of the simulator thread (getrusage), CPU per vehicle.
set -euo pipefail
cd "$(dirname "$0")/../.."

duration=${1:-20}
shift || true
counts=("$@")
[ ${#counts[@]} -gt 0 ] || counts=(4 100 1000)

cargo build --release -p vehicle-sim --quiet
bin=target/release/vehicle-sim

summary=()
for n in "${counts[@]}"; do
    # Ports far from PX4's, one range per role, wide enough for n vehicles.
    args=(--scenario hover --vehicles "$n" --duration-s "$duration" --report --status-period-s 0
          --onboard-remote-base 20000 --onboard-local-base 23000 --gcs-local-base 26000 --gcs-port 29000
          ${EXTRA:-})
    echo "==> $bin ${args[*]}"
    out=$("$bin" "${args[@]}")
    echo "$out" | sed -n '/^vehicles/,$p'
    rtf=$(echo "$out" | awk '/^real-time factor/ {print $3}')
    cpu=$(echo "$out" | awk '/^cpu \(sim thread\)/ {print $4}')
    core=$(echo "$out" | awk '/^cpu \(sim thread\)/ {print $7}')
    per=$(echo "$out" | awk '/^cpu per vehicle/ {print $4}')
    summary+=("$(printf '%6s  %8s  %9s  %8s  %10s' "$n" "$rtf" "$cpu" "$core" "$per")")
done
echo
printf '%6s  %8s  %9s  %8s  %10s\n' N RTF "CPU s" "% core" "us/veh/s"
printf '%s\n' "${summary[@]}"
