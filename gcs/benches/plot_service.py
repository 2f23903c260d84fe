#!/usr/bin/env python3
"""Plot of the service's cost against N from gcs/benches/service_latency.sh's table, as SVG
written by hand (no plotting library): CPU per vehicle per tick (µs, left axis) and tick compute
p50/p99 (ms, right axis) against N on a log axis. Validated rows (check "ok") are drawn as filled
points; with --unvalidated, a failed run whose logs the script kept (KEEP=1, or any failure) is
drawn from its --stats-json as a hollow point (its CPU is gcs's whole-run figure, its latency
the simulator's as much as the service's), for an N with no validated row.

    gcs/benches/service_latency.sh 20 4 100 1000 2000 | tee run.txt
    python3 gcs/benches/plot_service.py run.txt docs/service_cost.svg [--rate-hz 50]
"""
import argparse
import json
import math
import os
import sys


def rows(path, unvalidated):
    """(N, comp_p50_ms, comp_p99_ms, gcs_cpu_pct, validated) by N: the validated rows, then
    (with `unvalidated`) the kept failed runs' figures for the other N."""
    out = {}
    kept = []
    for line in open(path):
        f = line.split()
        if len(f) >= 15 and f[0].isdigit() and f[-1] == "ok":
            n = int(f[0])
            out[n] = (n, float(f[4]), float(f[5]), float(f[8]), True)
        if line.startswith("validation failed; logs kept in:"):
            kept = line.split(":", 1)[1].split()
    for d in kept if unvalidated else []:
        try:
            s = json.load(open(os.path.join(d, "stats.json")))
        except (OSError, ValueError):
            continue
        n, st = s["vehicles"], s["stats"]
        if n not in out:
            out[n] = (n, st["compute_s"]["p50"] * 1e3, st["compute_s"]["p99"] * 1e3,
                      100 * s["cpu_s"] / s["wall_s"], False)
    return [out[n] for n in sorted(out)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("table")
    ap.add_argument("svg")
    ap.add_argument("--rate-hz", type=float, default=50.0)
    ap.add_argument("--unvalidated", action="store_true")
    a = ap.parse_args()
    data = rows(a.table, a.unvalidated)
    if len(data) < 2:
        sys.exit(f"{a.table}: fewer than two runs to plot")
    cpu_us = [c / 100 / (a.rate_hz * n) * 1e6 for n, _, _, c, _ in data]
    valid = [d[4] for d in data]
    ns = [d[0] for d in data]

    w, h, l, r, t, b = 640, 400, 70, 70, 40, 60
    x0, x1 = math.log10(min(ns)) - 0.1, math.log10(max(ns)) + 0.1
    y_cpu = max(cpu_us) * 1.15
    y_ms = max(d[2] for d in data) * 1.15

    def x(n):
        return l + (math.log10(n) - x0) / (x1 - x0) * (w - l - r)

    def yl(v):
        return h - b - v / y_cpu * (h - t - b)

    def yr(v):
        return h - b - v / y_ms * (h - t - b)

    def line(points, color, dash=""):
        d = " ".join(f"{px:.1f},{py:.1f}" for px, py in points)
        marks = "".join(f'<circle cx="{px:.1f}" cy="{py:.1f}" r="3.5" fill="{color if ok else "white"}" stroke="{color}" stroke-width="1.5"/>'
                        for (px, py), ok in zip(points, valid))
        return f'<polyline points="{d}" fill="none" stroke="{color}" stroke-width="2" {dash}/>' + marks

    svg = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="12">',
           f'<rect width="{w}" height="{h}" fill="white"/>',
           f'<text x="{w / 2}" y="20" text-anchor="middle" font-size="14">gcs at {a.rate_hz:g} Hz against vehicle-sim: cost against N</text>',
           f'<line x1="{l}" y1="{h - b}" x2="{w - r}" y2="{h - b}" stroke="black"/>',
           f'<line x1="{l}" y1="{t}" x2="{l}" y2="{h - b}" stroke="black"/>',
           f'<line x1="{w - r}" y1="{t}" x2="{w - r}" y2="{h - b}" stroke="black"/>']
    for n in ns:
        svg.append(f'<line x1="{x(n):.1f}" y1="{h - b}" x2="{x(n):.1f}" y2="{h - b + 5}" stroke="black"/>'
                   f'<text x="{x(n):.1f}" y="{h - b + 18}" text-anchor="middle">{n}</text>')
    for k in range(6):
        v, m = y_cpu * k / 5, y_ms * k / 5
        svg.append(f'<text x="{l - 6}" y="{yl(v) + 4:.1f}" text-anchor="end" fill="#1f5fbf">{v:.1f}</text>'
                   f'<text x="{w - r + 6}" y="{yr(m) + 4:.1f}" fill="#bf3f1f">{m:.1f}</text>'
                   f'<line x1="{l}" y1="{yl(v):.1f}" x2="{w - r}" y2="{yl(v):.1f}" stroke="#ddd"/>')
    svg.append(f'<text x="{w / 2}" y="{h - 20}" text-anchor="middle">vehicles N (log scale)</text>')
    svg.append(f'<text x="18" y="{h / 2}" text-anchor="middle" fill="#1f5fbf" transform="rotate(-90 18 {h / 2})">'
               f'CPU per vehicle per tick, µs</text>')
    svg.append(f'<text x="{w - 18}" y="{h / 2}" text-anchor="middle" fill="#bf3f1f" transform="rotate(90 {w - 18} {h / 2})">'
               f'tick compute, ms</text>')
    svg.append(line([(x(n), yl(c)) for n, c in zip(ns, cpu_us)], "#1f5fbf"))
    svg.append(line([(x(n), yr(p50)) for n, p50, _, _, _ in data], "#bf3f1f"))
    svg.append(line([(x(n), yr(p99)) for n, _, p99, _, _ in data], "#bf3f1f", 'stroke-dasharray="5,4"'))
    lx = l + 10
    svg.append(f'<text x="{lx}" y="{t + 12}" fill="#1f5fbf">— CPU per vehicle per tick (whole process)</text>'
               f'<text x="{lx}" y="{t + 28}" fill="#bf3f1f">— tick compute p50   - - p99</text>')
    if not all(valid):
        svg.append(f'<text x="{lx}" y="{t + 44}">hollow: run not validated (figures from its --stats-json)</text>')
    svg.append("</svg>")
    open(a.svg, "w").write("\n".join(svg) + "\n")
    print(f"{a.svg}: N = " + ", ".join(f"{n}{'' if ok else ' (not validated)'}" for n, ok in zip(ns, valid)))


if __name__ == "__main__":
    main()
