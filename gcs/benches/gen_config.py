#!/usr/bin/env python3
"""Writes a gcs configuration for N of vehicle-sim's `hover` quadrotors (1.5 kg, 30 N, one common
local frame with --local-origin common) on udpin ports BASE..BASE+N-1: a ring graph (plus the
chord 0-2 so that a vehicle is never alone for N = 3), offsets on the simulator's 3 m spawn grid,
v_d = 0. Used by service_latency.sh.

    gen_config.py N PORT_BASE [SYSTEM_ID_BASE]        (SYSTEM_ID_BASE: 1..=254, default 1)

Vehicle i (from 0) gets the system id the simulator gives it (vehicle-sim/README.md, "Ports and
system ids"; `vehicle_sim::config::system_id_for`):

    system_id(i) = 1 + ((B - 1 + i) mod 254)        B = vehicle-sim's --system-id-base

so ids never take 0 (broadcast) or 255 (the usual ground station) and repeat every 254 vehicles,
which is harmless because every vehicle has a link of its own. Pass the same B as the simulator's
--system-id-base (both default to 1); a mismatch makes gcs drop every frame as `wrong_system`."""

import math
import sys


def system_id(i: int, base: int = 1) -> int:
    """vehicle-sim's system id of vehicle `i` (from 0) for --system-id-base `base`."""
    return 1 + ((base - 1 + i) % 254)


def main() -> None:
    if len(sys.argv) not in (3, 4):
        sys.exit(f"usage: {sys.argv[0]} N PORT_BASE [SYSTEM_ID_BASE]")
    n, base = int(sys.argv[1]), int(sys.argv[2])
    id_base = int(sys.argv[3]) if len(sys.argv) == 4 else 1
    if n < 1:
        sys.exit(f"N must be at least 1, got {n}")
    if not 1 <= id_base <= 254:
        sys.exit(f"SYSTEM_ID_BASE must be in 1..=254 (as vehicle-sim's --system-id-base), got {id_base}")
    if not 1 <= base or base + n - 1 > 65535:
        sys.exit(f"ports {base}..{base + n - 1} do not fit in 1..=65535")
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
            f"system_id = {system_id(i, id_base)}",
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
