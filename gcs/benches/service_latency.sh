#!/usr/bin/env bash
# Benchmark (not a test) of the service at 50 Hz against the bundled simulator on this machine:
# tick compute time, telemetry-in to setpoint-out latency (p50/p99) and CPU, for N vehicles.
#
#   gcs/benches/service_latency.sh [SECONDS] [N ...]      (default: 30 s, N = 4 100 1000)
#
# Each run starts `vehicle-sim --scenario hover` (N quadrotors armed in Hold at 10 m, one common
# local frame, no monitoring link) and `gcs run` on a generated config (ring graph, v_d = 0), lets
# the formation fly SECONDS, and prints the figures `gcs run --stats-json` wrote. Note that
# system ids repeat past 250: every vehicle has its own link, so ids need not be unique.
set -euo pipefail
cd "$(dirname "$0")/../.."
secs=${1:-30}
shift || true
sizes=("$@")
[ ${#sizes[@]} -gt 0 ] || sizes=(4 100 1000)
cargo build --release --bins -q
tmp=$(mktemp -d)
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$tmp"' EXIT
remote_base=20000
local_base=23000
printf '%6s %12s %12s %12s %12s %10s %10s %12s\n' N compute_p50 compute_p99 latency_p50 latency_p99 gcs_cpu% sim_cpu% jitter_p99
for n in "${sizes[@]}"; do
    python3 gcs/benches/gen_config.py "$n" "$remote_base" > "$tmp/cfg.toml"
    # The service first, so that its ports are bound when the simulator starts sending.
    ./target/release/gcs run --config "$tmp/cfg.toml" --duration-s "$((secs + 15))" --land-timeout-s 1 \
        --stats-json "$tmp/stats.json" > "$tmp/gcs.log" 2>&1 &
    gcs_pid=$!
    sleep 1
    ./target/release/vehicle-sim --vehicles "$n" --scenario hover --local-origin common --no-gcs-link \
        --onboard-remote-base "$remote_base" --onboard-local-base "$local_base" --ready-delay-s 1 \
        --duration-s "$((secs + 18))" --report --status-period-s 1000 > "$tmp/sim.log" 2>&1 &
    sim_pid=$!
    wait "$gcs_pid" || { echo "gcs failed:"; tail -20 "$tmp/gcs.log"; exit 1; }
    wait "$sim_pid" || true
    python3 - "$tmp/stats.json" "$tmp/sim.log" "$n" <<'PY'
import json, re, sys
s = json.load(open(sys.argv[1]))
st = s["stats"]
sim = open(sys.argv[2]).read()
m = re.search(r"([0-9.]+)\s*% of one core", sim)
sim_cpu = m.group(1) if m else "?"
ms = lambda x: f"{x * 1e3:.3f} ms"
print(f"{sys.argv[3]:>6} {ms(st['compute_s']['p50']):>12} {ms(st['compute_s']['p99']):>12} "
      f"{ms(st['latency_s']['p50']):>12} {ms(st['latency_s']['p99']):>12} "
      f"{100 * s['cpu_s'] / s['wall_s']:>9.1f}% {sim_cpu:>9}% {ms(st['jitter_s']['p99']):>12}")
PY
done
