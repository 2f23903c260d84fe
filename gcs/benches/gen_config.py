#!/usr/bin/env python3
"""Writes a gcs configuration for N of vehicle-sim's `hover` quadrotors (1.5 kg, 30 N, one common
local frame with --local-origin common) on udpin ports BASE..BASE+N-1: a ring graph (plus the
chord 0-2 so that a vehicle is never alone for N = 3), offsets on the simulator's 3 m spawn grid,
v_d = 0. Used by service_latency.sh."""

import math
import sys


def main() -> None:
    n, base = int(sys.argv[1]), int(sys.argv[2])
    cols = max(1, math.ceil(math.sqrt(n)))
    out = [
        "[service]",
        "rate_hz = 50",
        "telemetry_rate_hz = 50",
        "status_every_s = 10",
        "ready_timeout_s = 60",
        "",
        "[reference]",
        'kind = "hold"',
        "",
        "[gains]",
        "lambda = 5.0\nl_p = 8.0\nl_v = 3.0\nk_d = 5.0\nk_beta = 20.0\nk_q = 20.0\nk_omega = 30.0",
        "k_theta1 = 2.0\nk_theta2 = 2.0\ng_mps2 = 9.81",
        "",
    ]
    for i in range(n):
        x, y = (i // cols) * 3.0, (i % cols) * 3.0
        out += [
            "[[vehicle]]",
            f'name = "v{i + 1}"',
            f'address = "udpin:127.0.0.1:{base + i}"',
            f"system_id = {(i % 250) + 1}",
            "mass_kg = 1.5",
            "thrust_max_n = 30.0",
            "inertia_kgm2 = [0.029, 0.029, 0.055]",
            f"offset_m = [{x}, {y}, 0.0]",
            "",
        ]
    edges = {(i, (i + 1) % n) for i in range(n)} if n > 2 else {(0, 1)} if n == 2 else set()
    if n == 3:
        edges = {(0, 1), (1, 2), (0, 2)}
    for a, b in sorted({(min(a, b), max(a, b)) for a, b in edges}):
        out += ["[[edge]]", f'a = "v{a + 1}"', f'b = "v{b + 1}"', "k = 1.0", ""]
    sys.stdout.write("\n".join(out))


if __name__ == "__main__":
    main()
