#!/usr/bin/env python3
"""Plot of the service's cost against N from gcs/benches/service_latency.sh's table, as SVG
written by hand (no plotting library): CPU per vehicle per tick (µs, left axis) and tick compute
p50/p99 (ms, right axis) against N on a log axis. Only validated rows (check "ok") are drawn.

    gcs/benches/service_latency.sh 20 4 100 1000 2000 | tee run.txt
    python3 gcs/benches/plot_service.py run.txt docs/service_cost.svg [--rate-hz 50]
"""
import argparse
import math
import sys


def rows(path):
    """(N, comp_p50_ms, comp_p99_ms, gcs_cpu_pct) of every validated row, by N."""
    out = {}
    for line in open(path):
        f = line.split()
        if len(f) >= 15 and f[0].isdigit() and f[-1] == "ok":
            n = int(f[0])
            out[n] = (n, float(f[4]), float(f[5]), float(f[8]))
    return [out[n] for n in sorted(out)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("table")
    ap.add_argument("svg")
    ap.add_argument("--rate-hz", type=float, default=50.0)
    a = ap.parse_args()
    data = rows(a.table)
    if len(data) < 2:
        sys.exit(f"{a.table}: fewer than two validated rows (check 'ok') to plot")
    cpu_us = [c / 100 / (a.rate_hz * n) * 1e6 for n, _, _, c in data]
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
        marks = "".join(f'<circle cx="{px:.1f}" cy="{py:.1f}" r="3" fill="{color}"/>' for px, py in points)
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
    svg.append(line([(x(n), yr(p50)) for n, p50, _, _ in data], "#bf3f1f"))
    svg.append(line([(x(n), yr(p99)) for n, _, p99, _ in data], "#bf3f1f", 'stroke-dasharray="5,4"'))
    lx = l + 10
    svg.append(f'<text x="{lx}" y="{t + 12}" fill="#1f5fbf">— CPU per vehicle per tick (whole process)</text>'
               f'<text x="{lx}" y="{t + 28}" fill="#bf3f1f">— tick compute p50   - - p99</text>')
    svg.append("</svg>")
    open(a.svg, "w").write("\n".join(svg) + "\n")
    print(f"{a.svg}: {len(data)} points, N = {', '.join(map(str, ns))}")


if __name__ == "__main__":
    main()
