#!/usr/bin/env python3
"""Benchmark (not a test) of the control tick's interval jitter while the API serves many
WebSocket clients and the recorder writes (issue 15 item 5: the tick runs on its own thread, so
with 1500 clients and the recorder its jitter p99 must stay under 2 ms at 50 Hz).

    cargo build --release --bins
    .venv/bin/python gcs/benches/tick_jitter.py [--gcs PATH] [--clients 1500] [--seconds 30]

It starts `gcs demo --record DIR` (the bundled simulator and the service, one process) on free
ports, waits until every vehicle flies, reads the service's own tick statistics
(`stats.jitter_p99_ms` of GET /api/state: the last 10-20 s of ticks) for `--seconds` with no
client, then opens `--clients` WebSocket clients that read everything and reads them again for
`--seconds`. It checks its own run before it prints a figure, and exits 1 otherwise: every
client connected and got at least half the snapshots `service.ws_rate_hz` promises, every
vehicle flew throughout, law time advanced with the wall clock, the recorder wrote. The
figure is the worst 1-s reading of the windowed p99 in each phase (and the run summary's p99
over the whole run when the service exits).
"""

import argparse
import asyncio
import json
import os
import resource
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import websockets

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def get_state(base: str) -> dict:
    with urllib.request.urlopen(f"{base}/api/state", timeout=5) as r:
        return json.load(r)


def sample(base: str, seconds: float):
    """Per second: (jitter p99 ms, t_law_s, phases), for `seconds`."""
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        s = get_state(base)
        out.append((s["stats"]["jitter_p99_ms"], s["t_law_s"], [v["phase"] for v in s["vehicles"]]))
        time.sleep(1.0)
    return out


async def clients(url: str, n: int, seconds: float, counts: list, connected: list):
    async def one(i):
        async with websockets.connect(url, max_size=2**22, open_timeout=60, ping_interval=None) as ws:
            connected[i] = True
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                try:
                    await asyncio.wait_for(ws.recv(), timeout=max(0.1, end - time.monotonic()))
                    counts[i] += 1
                except asyncio.TimeoutError:
                    break

    await asyncio.gather(*(one(i) for i in range(n)), return_exceptions=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--gcs", default=str(Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "release" / "gcs"))
    ap.add_argument("--clients", type=int, default=1500)
    ap.add_argument("--seconds", type=float, default=30.0)
    a = ap.parse_args()

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    need = a.clients + 256
    if soft < need:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(need, hard), hard))
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    rec = tempfile.mkdtemp(prefix="tick-jitter-")
    cmd = [a.gcs, "demo", "--api", f"127.0.0.1:{port}", "--api-ws-max-clients", str(a.clients + 8),
           "--api-rate-limit", "100000", "--api-rate-burst", "100000", "--record", rec,
           "--port-offset", "300", "--hold-after-s", "100000"]
    log = open(Path(rec) / "gcs.log", "w")
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    problems = []
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                s = get_state(base)
                if s["vehicles"] and all(v["phase"] == "flying" for v in s["vehicles"]):
                    break
            except Exception:
                pass
            if time.monotonic() > deadline or proc.poll() is not None:
                print("tick_jitter: the fleet never flew", file=sys.stderr)
                return 1
            time.sleep(0.5)
        # Let the first window fill with flying ticks only.
        time.sleep(12)
        idle = sample(base, a.seconds)
        ws_rate_hz = 20.0
        counts = [0] * a.clients
        connected = [False] * a.clients
        result = {}

        def run_clients():
            asyncio.run(clients(f"ws://127.0.0.1:{port}/api/ws", a.clients, a.seconds + 22, counts, connected))

        import threading
        t = threading.Thread(target=run_clients, daemon=True)
        t.start()
        t0 = time.monotonic()
        while sum(connected) < a.clients and time.monotonic() - t0 < 60:
            time.sleep(0.5)
        connect_s = time.monotonic() - t0
        # The service's window is 10-20 s: start reading once it holds only ticks with clients.
        time.sleep(12)
        busy = sample(base, a.seconds)
        t.join(timeout=a.seconds + 60)
        got = sum(connected)
        if got < a.clients:
            problems.append(f"only {got} of {a.clients} clients connected")
        low = sum(1 for c in counts if c < 0.5 * ws_rate_hz * a.seconds)
        if low:
            problems.append(f"{low} clients got fewer than half the snapshots promised")
        for name, series in (("idle", idle), ("clients", busy)):
            if any(p != "flying" for _, _, ph in series for p in ph):
                problems.append(f"a vehicle stopped flying during the {name} phase")
            dt_law = series[-1][1] - series[0][1]
            if not 0.8 * (len(series) - 1) <= dt_law <= 1.2 * (len(series) - 1) + 1:
                problems.append(f"law time advanced {dt_law:.1f} s in {len(series) - 1} s ({name})")
        result = {
            "idle_p99_ms": max(j for j, _, _ in idle),
            "clients_p99_ms": max(j for j, _, _ in busy),
            "connect_s": connect_s,
            "snapshots_per_client_per_s": sum(counts) / max(1, a.clients) / (a.seconds + 22),
        }
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
    text = (Path(rec) / "gcs.log").read_text()
    summary = [l for l in text.splitlines() if "interval jitter" in l]
    if not (Path(rec) / "law.csv").exists() or (Path(rec) / "law.csv").stat().st_size == 0:
        problems.append("the recorder wrote no law.csv")
    if problems:
        print("tick_jitter: run not valid: " + "; ".join(problems), file=sys.stderr)
        return 1
    print(f"clients {a.clients}, {a.seconds:.0f} s per phase, 50 Hz tick, recorder on")
    print(f"  no client:     tick interval jitter p99 (10-20 s windows, worst reading) {result['idle_p99_ms']:.3f} ms")
    print(f"  with clients:  tick interval jitter p99 (10-20 s windows, worst reading) {result['clients_p99_ms']:.3f} ms")
    print(f"  clients connected in {result['connect_s']:.1f} s, {result['snapshots_per_client_per_s']:.1f} snapshots/s each")
    if summary:
        print(f"  whole run (service's summary): {summary[-1].strip()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
