#!/usr/bin/env bash
# Benchmark (not a test) of the decentralised mode as processes on this machine: N `gcs agent`
# processes (one per vehicle, a Zenoh session each) against `vehicle-sim --vehicles N
# --scenario hover --local-origin common`, at 50 Hz, for SECONDS of flight, then every agent
# lands at one law time. Prints, from the agents' own summaries: CPU per agent (over its whole
# run), the law's time per tick, the age of a neighbour's state at pick-up (publication to
# the receiving agent's tick, one clock), p50 and p99 over all agents and neighbours, the
# states each agent dropped as not its neighbours', how late the ticks started (p99); and,
# sampled mid-flight, each agent's resident memory, the CPU of vehicle-sim and of the router,
# and the load average. Its own check: exits non-zero unless every agent flew and exited 0.
# The simulator and the router run at nice -10 when the script runs as root (see below).
#
#   gcs/benches/agents.sh [SECONDS] [N ...]      (default: 20 s, N = 4 16)
#
#   environment: CARGO_TARGET_DIR (where the release binaries are, built with
#                `cargo build --release -p gcs` and `-p vehicle-sim`),
#                KEEP=1 (keep the run's directory),
#                ZENOH=neighbours (default): peer mode, agent i connects to its graph
#                  neighbours before it (one connection per edge);
#                ZENOH=mesh: peer mode, agent i connects to every agent before it (N(N-1)/2);
#                ZENOH=router: `gcs router` on one port, every agent a client of it.
#
# The configuration is gen_config.py's (ring graph, offsets on the simulator's spawn grid,
# v_d = 0); ports picked free on 127.0.0.1.
set -euo pipefail
cd "$(dirname "$0")/../.."
SECONDS_FLY=${1:-20}
shift || true
SIZES=("${@:-4 16}")
read -r -a SIZES <<<"${SIZES[*]}"
ZENOH=${ZENOH:-neighbours}
case $ZENOH in
neighbours | mesh | router) ;;
*)
    echo "agents.sh: ZENOH=$ZENOH: expected neighbours, mesh or router" >&2
    exit 2
    ;;
esac
BIN=${CARGO_TARGET_DIR:-target}/release
[ -x "$BIN/gcs" ] && [ -x "$BIN/vehicle-sim" ] || {
    echo "agents.sh: build first: cargo build --release -p gcs && cargo build --release -p vehicle-sim" >&2
    exit 1
}
HERE=gcs/benches

# N consecutive free UDP ports (outside 14540-14543), then N + 1 free TCP ports, on 127.0.0.1.
free_ports() { # N
    python3 - "$1" <<'PY'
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
    for i in range(n + 1):
        t = socket.socket(); t.bind(("127.0.0.1", 0)); tcp.append(t)
    print(base, " ".join(str(t.getsockname()[1]) for t in tcp))
    for x in held + tcp: x.close()
    sys.exit(0)
sys.exit("no free ports")
PY
}

# Line i: the indices of agent i's graph neighbours before it in the configuration.
neighbours_before() { # FLEET.toml
    python3 - "$1" <<'PY'
import sys, tomllib
cfg = tomllib.load(open(sys.argv[1], "rb"))
idx = {v["name"]: i for i, v in enumerate(cfg["vehicle"])}
before = [[] for _ in cfg["vehicle"]]
for e in cfg.get("edge", []):
    a, b = sorted((idx[e["a"]], idx[e["b"]]))
    before[b].append(a)
for ks in before:
    print(" ".join(map(str, ks)))
PY
}

ticks() { awk '{print $14 + $15}' "/proc/$1/stat" 2>/dev/null || echo 0; }

status=0
for n in "${SIZES[@]}"; do
    dir=$(mktemp -d)
    read -r udp_base tcp_ports <<<"$(free_ports "$n")"
    read -r -a tcp <<<"$tcp_ports"
    python3 "$HERE/gen_config.py" "$n" "$udp_base" >"$dir/fleet.toml"
    mapfile -t before < <(neighbours_before "$dir/fleet.toml")
    router_ep="tcp/127.0.0.1:${tcp[$n]}"
    # The simulator stands for N autopilots on their own hardware: at the same priority as N
    # agents (about 8 threads each) on 2 cores it got 1-5 % of a core where it needs 18 % at
    # N = 100, and every agent saw its telemetry stale. As root it runs at nice -10.
    sim_nice=()
    [ "$(id -u)" != 0 ] || sim_nice=(nice -n -10)
    router=
    if [ "$ZENOH" = router ]; then
        # The router stands for a machine of the network's, as the simulator for the
        # autopilots: nice -10 as root (below).
        "${sim_nice[@]}" "$BIN/gcs" router --listen "$router_ep" >"$dir/router.log" 2>&1 &
        router=$!
        for _ in $(seq 100); do
            grep -q "router listening" "$dir/router.log" && break
            sleep 0.05
        done
    fi
    epoch=$(python3 -c 'import time; print(f"{time.time():.6f}")')
    land_at=$((SECONDS_FLY + 8))
    pids=()
    for ((i = 0; i < n; i++)); do
        args=(agent --config "$dir/fleet.toml" --vehicle "v$((i + 1))" --fleet bench
            --epoch-unix-s "$epoch" --land-at-law-s "$land_at" --land-timeout-s 40
            --stats-json "$dir/v$((i + 1)).json")
        case $ZENOH in
        router) args+=(--zenoh-mode client --connect "$router_ep") ;;
        mesh)
            args+=(--listen "tcp/127.0.0.1:${tcp[$i]}")
            for ((k = 0; k < i; k++)); do args+=(--connect "tcp/127.0.0.1:${tcp[$k]}"); done
            ;;
        neighbours)
            args+=(--listen "tcp/127.0.0.1:${tcp[$i]}")
            for k in ${before[$i]}; do args+=(--connect "tcp/127.0.0.1:${tcp[$k]}"); done
            ;;
        esac
        RUST_LOG=warn "$BIN/gcs" "${args[@]}" >"$dir/v$((i + 1)).log" 2>&1 &
        pids+=($!)
    done
    "${sim_nice[@]}" "$BIN/vehicle-sim" --vehicles "$n" --scenario hover --local-origin common --no-gcs-link \
        --ready-delay-s 0.5 --status-period-s 0 --onboard-local-base 0 \
        --onboard-remote-base "$udp_base" >"$dir/sim.log" 2>&1 &
    sim=$!
    # Whatever ends this script ends its processes too.
    trap 'kill -KILL "${pids[@]}" "$sim" $router 2>/dev/null || true' EXIT
    # Mid-flight, over 5 s: the CPU of vehicle-sim and the router (clock ticks of
    # /proc/PID/stat), the load average, each agent's resident memory.
    (
        sleep $((SECONDS_FLY / 2 + 6))
        s0=$(ticks "$sim")
        r0=$([ -n "$router" ] && ticks "$router" || echo 0)
        sleep 5
        s1=$(ticks "$sim")
        r1=$([ -n "$router" ] && ticks "$router" || echo 0)
        hz=$(getconf CLK_TCK)
        echo "sim_cpu_pct $(((s1 - s0) * 100 / (5 * hz)))"
        echo "router_cpu_pct $(((r1 - r0) * 100 / (5 * hz)))"
        echo "load $(cut -d' ' -f1-3 /proc/loadavg)"
        for p in "${pids[@]}"; do awk '/VmRSS/ {print "rss_kb", $2}' "/proc/$p/status" 2>/dev/null || true; done
    ) >"$dir/mid.txt" &
    sampler=$!
    failed=0
    for p in "${pids[@]}"; do wait "$p" || failed=$((failed + 1)); done
    wait "$sampler" || true
    kill -TERM "$sim" && wait "$sim" || true
    [ -z "$router" ] || { kill -TERM "$router" && wait "$router" || true; }
    trap - EXIT
    ok=0
    python3 - "$dir" "$n" "$failed" "$ZENOH" <<'PY' || ok=1
import json, sys, pathlib, statistics
d, n, failed, zenoh = pathlib.Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
runs = [json.loads((d / f"v{i + 1}.json").read_text()) for i in range(n) if (d / f"v{i + 1}.json").exists()]
mid = {}
for line in (d / "mid.txt").read_text().splitlines():
    k, v = line.split(" ", 1)
    mid.setdefault(k, []).append(v)
rss = [int(v) / 1024 for v in mid.get("rss_kb", [])]
cpu = [100 * r["cpu_s"] / r["wall_s"] for r in runs]
p50 = [nb["apparent_offset_latency_p50_ms"] for r in runs for nb in r["neighbours"]]
p99 = [nb["apparent_offset_latency_p99_ms"] for r in runs for nb in r["neighbours"]]
law99 = [r["law_p99_ms"] for r in runs]
late = [r["tick_late_p99_ms"] for r in runs]
drops = [r["dropped_states"]["not_neighbour"] for r in runs]
flew = sum(r["flew"] for r in runs)
if not runs:
    sys.exit(f"N = {n}, {zenoh}: no summaries, {failed} exited non-zero")
print(f"N = {n}, {zenoh}: {len(runs)} summaries, {flew} flew, {failed} exited non-zero; "
      f"CPU per agent mean {statistics.mean(cpu):.2f} % max {max(cpu):.2f} % of a core "
      f"over {statistics.mean(r['wall_s'] for r in runs):.0f} s; law p99 max {max(law99):.3f} ms; "
      f"neighbour state age p50 median {statistics.median(p50):.2f} ms (max {max(p50):.2f}), "
      f"p99 median {statistics.median(p99):.2f} ms (max {max(p99):.2f}); "
      f"tick late p99 median {statistics.median(late):.2f} ms (max {max(late):.2f}); "
      f"not-neighbour states dropped per agent {statistics.mean(drops):.0f}; "
      f"RSS per agent mid-flight mean {statistics.mean(rss) if rss else 0:.1f} MiB "
      f"(max {max(rss, default=0):.1f}); vehicle-sim {mid.get('sim_cpu_pct', ['?'])[0]} % "
      f"of a core, router {mid.get('router_cpu_pct', ['?'])[0]} %; "
      f"load mid-flight {mid.get('load', ['?'])[0]}")
sys.exit(0 if flew == n and failed == 0 and len(runs) == n else 1)
PY
    if [ "${KEEP:-0}" = 1 ] || [ "$ok" -ne 0 ]; then echo "kept $dir"; else rm -rf "$dir"; fi
    status=$((status | ok))
done
exit "$status"
