#!/usr/bin/env bash
# Benchmark (not a test) of the decentralised mode as processes on this machine: N `gcs agent`
# processes (one per vehicle, a Zenoh peer session each) against `vehicle-sim --vehicles N
# --scenario hover --local-origin common`, at 50 Hz, for SECONDS of flight, then every agent
# lands at one law time. Prints, from the agents' own summaries: CPU per agent (over its whole
# run), the law's time per tick, and the age of a neighbour's state at pick-up (publication to
# the receiving agent's tick, one clock), p50 and p99 over all agents and neighbours, with the
# states each agent dropped as not its neighbours'.
#
#   gcs/benches/agents.sh [SECONDS] [N ...]      (default: 20 s, N = 4 16)
#
#   environment: CARGO_TARGET_DIR (where the release binaries are, built with
#                `cargo build --release -p gcs --features zenoh` and `-p vehicle-sim`),
#                KEEP=1 (keep the run's directory).
#
# The configuration is gen_config.py's (ring graph, offsets on the simulator's spawn grid,
# v_d = 0); the agents connect in a full mesh (agent i to every agent before it), ports picked
# free on 127.0.0.1.
set -euo pipefail
cd "$(dirname "$0")/../.."
SECONDS_FLY=${1:-20}
shift || true
SIZES=("${@:-4 16}")
read -r -a SIZES <<<"${SIZES[*]}"
BIN=${CARGO_TARGET_DIR:-target}/release
[ -x "$BIN/gcs" ] && [ -x "$BIN/vehicle-sim" ] || {
    echo "agents.sh: build first: cargo build --release -p gcs --features zenoh && cargo build --release -p vehicle-sim" >&2
    exit 1
}

# N consecutive free UDP ports (outside 14540-14543), then N free TCP ports, on 127.0.0.1.
free_ports() { # N
    python3 - "$1" <<'EOF'
import socket, sys
n = int(sys.argv[1])
for _ in range(500):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1", 0))
    base = s.getsockname()[1]; s.close()
    if base + n > 65535 or (base <= 14543 and base + n > 14540):
        continue
    held = []
    try:
        for i in range(n):
            u = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); u.bind(("127.0.0.1", base + i)); held.append(u)
    except OSError:
        for u in held: u.close()
        continue
    tcp = []
    for i in range(n):
        t = socket.socket(); t.bind(("127.0.0.1", 0)); tcp.append(t)
    print(base, " ".join(str(t.getsockname()[1]) for t in tcp))
    for x in held + tcp: x.close()
    sys.exit(0)
sys.exit("no free ports")
EOF
}

for n in "${SIZES[@]}"; do
    dir=$(mktemp -d)
    read -r udp_base tcp_ports <<<"$(free_ports "$n")"
    read -r -a tcp <<<"$tcp_ports"
    python3 gcs/benches/gen_config.py "$n" "$udp_base" >"$dir/fleet.toml"
    epoch=$(python3 -c 'import time; print(f"{time.time():.6f}")')
    land_at=$((SECONDS_FLY + 8))
    pids=()
    for ((i = 0; i < n; i++)); do
        args=(agent --config "$dir/fleet.toml" --vehicle "v$((i + 1))" --fleet bench
            --epoch-unix-s "$epoch" --land-at-law-s "$land_at" --land-timeout-s 40
            --listen "tcp/127.0.0.1:${tcp[$i]}" --stats-json "$dir/v$((i + 1)).json")
        for ((k = 0; k < i; k++)); do args+=(--connect "tcp/127.0.0.1:${tcp[$k]}"); done
        RUST_LOG=warn "$BIN/gcs" "${args[@]}" >"$dir/v$((i + 1)).log" 2>&1 &
        pids+=($!)
    done
    "$BIN/vehicle-sim" --vehicles "$n" --scenario hover --local-origin common --no-gcs-link \
        --ready-delay-s 0.5 --status-period-s 0 --onboard-local-base 0 \
        --onboard-remote-base "$udp_base" >"$dir/sim.log" 2>&1 &
    sim=$!
    # Whatever ends this script ends its processes too.
    trap 'kill -KILL "${pids[@]}" "$sim" 2>/dev/null || true' EXIT
    failed=0
    for p in "${pids[@]}"; do wait "$p" || failed=$((failed + 1)); done
    kill -TERM "$sim" && wait "$sim" || true
    trap - EXIT
    python3 - "$dir" "$n" "$failed" <<'EOF'
import json, sys, pathlib, statistics
d, n, failed = pathlib.Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
runs = [json.loads((d / f"v{i + 1}.json").read_text()) for i in range(n) if (d / f"v{i + 1}.json").exists()]
cpu = [100 * r["cpu_s"] / r["wall_s"] for r in runs]
p50 = [nb["apparent_offset_latency_p50_ms"] for r in runs for nb in r["neighbours"]]
p99 = [nb["apparent_offset_latency_p99_ms"] for r in runs for nb in r["neighbours"]]
law99 = [r["law_p99_ms"] for r in runs]
drops = [r["dropped_states"]["not_neighbour"] for r in runs]
flew = sum(r["flew"] for r in runs)
print(f"N = {n}: {len(runs)} summaries, {flew} flew, {failed} exited non-zero; "
      f"CPU per agent mean {statistics.mean(cpu):.1f} % max {max(cpu):.1f} % of a core "
      f"over {statistics.mean(r['wall_s'] for r in runs):.0f} s; law p99 max {max(law99):.3f} ms; "
      f"neighbour state age p50 median {statistics.median(p50):.2f} ms (max {max(p50):.2f}), "
      f"p99 median {statistics.median(p99):.2f} ms (max {max(p99):.2f}); "
      f"not-neighbour states dropped per agent {statistics.mean(drops):.0f}")
EOF
    if [ "${KEEP:-0}" = 1 ] || [ "$failed" -gt 0 ]; then echo "kept $dir"; else rm -rf "$dir"; fi
done
