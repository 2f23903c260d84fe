#!/usr/bin/env python3
"""Writes the fuzz targets' seed corpora (fuzz/corpus/<target>/), from real traffic and from the
tests' bad inputs. Run from anywhere with the project's venv (pymavlink):

    .venv/bin/python fuzz/seed_corpus.py RECORDING.tlog

RECORDING.tlog: a `gcs run --record DIR` flight against vehicle-sim (DIR/flight.tlog: every
frame sent and received, each after its 8-byte timestamp). The frame corpus keeps a few frames
of each message id and direction as they were on the wire, then the ways a datagram goes wrong
that the gcs and vehicle-sim tests use (garbage, truncation, bad CRC, unknown id, another
system id, several frames in one datagram, MAVLink 1, signed frames with a wrong key, frames
not truncated). Files are named by their SHA-1, as libFuzzer names them, so rerunning adds
nothing twice. The whole corpus stays a few hundred KB.
"""

import hashlib
import json
import random
import struct
import sys
from pathlib import Path

from pymavlink.dialects.v20 import common as mav2
from pymavlink.generator.mavcrc import x25crc

ROOT = Path(__file__).resolve().parents[1]
CORPUS = ROOT / "fuzz" / "corpus"
PER_ID = 3  # frames kept per (message id, source system)


def put(target: str, data: bytes) -> None:
    d = CORPUS / target
    d.mkdir(parents=True, exist_ok=True)
    (d / hashlib.sha1(data).hexdigest()).write_bytes(data)


def tlog_frames(path: Path):
    b = path.read_bytes()
    i = 0
    while i + 8 < len(b):
        i += 8  # timestamp
        stx = b[i]
        if stx == 0xFD:
            n = 10 + b[i + 1] + 2 + (13 if b[i + 2] & 1 else 0)
        elif stx == 0xFE:
            n = 6 + b[i + 1] + 2
        else:
            raise SystemExit(f"{path}: no frame at byte {i}")
        yield b[i:i + n]
        i += n


def crc(frame_wo_stx_crc: bytes, msgid: int) -> bytes:
    c = x25crc(frame_wo_stx_crc)
    # An id this dialect does not know has no CRC_EXTRA: any byte will do.
    c.accumulate(bytes([mav2.mavlink_map[msgid].crc_extra if msgid in mav2.mavlink_map else 0]))
    return struct.pack("<H", c.crc)


def v2(frame: bytes, *, payload=None, incompat=None, msgid=None) -> bytes:
    """`frame` with parts replaced and its CRC made good again (no signature)."""
    p = frame[10:10 + frame[1]] if payload is None else payload
    mid = int.from_bytes(frame[7:10], "little") if msgid is None else msgid
    head = bytes([len(p), frame[2] & ~1 if incompat is None else incompat]) + frame[3:7] + mid.to_bytes(3, "little")
    return b"\xfd" + head + p + crc(head + p, mid)


def signed(frame: bytes, rng: random.Random) -> bytes:
    """Signed with a key nobody has: link id, 6-byte timestamp, 6-byte signature."""
    f = v2(frame, incompat=1)
    return f + bytes([rng.randrange(256)]) + rng.randbytes(6) + rng.randbytes(6)


def v1(frame: bytes):
    """The same message as MAVLink 1 (ids < 256), its payload padded back to full length (with
    any extension fields: a MAVLink 1 sender that has them sends them)."""
    mid = int.from_bytes(frame[7:10], "little")
    if mid > 255:
        return None
    wire = mav2.mavlink_map[mid].unpacker.size
    full = (frame[10:10 + frame[1]] + bytes(wire))[:wire]
    head = bytes([len(full), frame[4], frame[5], frame[6], mid])
    return b"\xfe" + head + full + crc(head + full, mid)


def frames(tlog: Path) -> None:
    rng = random.Random(16)
    kept: dict = {}
    real = []
    for f in tlog_frames(tlog):
        key = (int.from_bytes(f[7:10], "little"), f[5])
        if kept.get(key, 0) < PER_ID:
            kept[key] = kept.get(key, 0) + 1
            real.append(f)
            put("frame_intake", f)
    by_id = {}
    for f in real:
        by_id.setdefault(int.from_bytes(f[7:10], "little"), f)
    sample = list(by_id.values())
    for f in sample:
        mid = int.from_bytes(f[7:10], "little")
        put("frame_intake", signed(f, rng))
        put("frame_intake", f[: len(f) - 3])  # truncated
        put("frame_intake", f[:-1] + bytes([f[-1] ^ 0x55]))  # bad CRC
        put("frame_intake", b"\x00\x11\x22" + f + f)  # garbage, then two frames
        put("frame_intake", v2(f, msgid=0xBEEF))  # unknown id (its CRC cannot check)
        put("frame_intake", v2(f, payload=f[10:10 + f[1]] + bytes(8)))  # not truncated
        if (o := v1(f)) is not None:
            put("frame_intake", o)
        other = bytearray(f)
        other[5] = 77  # another system id
        put("frame_intake", v2(bytes(other)))
    # Every kind in one datagram, as the flood test sends them.
    put("frame_intake", b"".join(sample[:8]) + rng.randbytes(40) + b"".join(signed(f, rng) for f in sample[:3]))


CONFIG_EDITS = [  # gcs/src/service/config.rs tests and tests/gcs/test_gcs_cli.py
    ("mass_kg = 3.0", "mass_kg = -3.0"),
    ('address = "udpin:127.0.0.1:14540"', 'address = "tcpout:1.2.3.4:5"'),
    ("system_id = 1", "system_id = 255"),
    ('b = "uav2"', 'b = "uav9"'),
    ("rate_hz = 50", "rate_hz = 0"),
    ('kind = "paper_sinusoid"', 'kind = "warp"'),
    ("gcs_system_id = 255", 'gcs_system_id = "x"'),
    ("thrust_max_n = 64.0", "thrust_max_n = 20.0"),
    ("k_theta1 = 2.0", "k_theta1 = 4.0"),
    ('kind = "paper_sinusoid"', 'kind = "sinusoid"\noffset_mps = [0.0, 0.0, 0.0]\namplitude_mps = [5.0, 0.0, 0.0]\nomega_radps = [1.0, 0.0, 0.0]'),
    ("rate_hz = 50", "rate_hz = 50\nrate_khz = 1"),
]


def configs() -> None:
    for p in sorted((ROOT / "config").glob("*.toml")):
        put("config_parse", p.read_bytes())
    demo = (ROOT / "config" / "demo.toml").read_text()
    for old, new in CONFIG_EDITS:
        assert old in demo, f"config/demo.toml lacks {old!r}"
        put("config_parse", demo.replace(old, new, 1).encode())
    sitl = (ROOT / "config" / "px4-sitl.toml").read_text()
    for model in ('model = "ramp"', 'model = "constant"', 'model = "quadratic"'):
        put("config_parse", "\n".join(l for l in sitl.splitlines() if not l.startswith("model =")).replace("[disturbance]", f"[disturbance]\n{model}", 1).encode())
    put("config_parse", b"")


SCENARIO_BAD = [  # vehicle-sim/src/scenario.rs and vehicle-sim/tests/bounds.rs
    "[[vehicle]]\nposition_ned_m = [0, 0, 0]\nmass_kg = -1\n",
    "[[vehicle]]\nposition_ned_m = [0, 0, 0]\nmass = 1\n",
    "",
    "[[vehicle]]\nposition_ned_m = [0, 0, 0]\n[[fault]]\nkind = \"nan_attitude\"\nvehicle = 0\nat_s = 1.0\n",
    "[[vehicle]]\nposition_ned_m = [0, 0, 0]\n[[fault]]\nkind = \"link_cut\"\nvehicle = 1.5\nat_s = 1.0\n",
    "[[vehicle]]\nposition_ned_m = [0, 0, 0]\nairframe = \"blimp\"\n",
    "[wind]\nmean_ned_mps = [1e9, 0, 0]\n[[vehicle]]\nposition_ned_m = [0, 0, 0]\n",
]


def scenarios() -> None:
    for p in sorted((ROOT / "vehicle-sim" / "scenarios").glob("*.toml")):
        put("scenario_parse", p.read_bytes())
    for s in SCENARIO_BAD:
        put("scenario_parse", s.encode())


SQUARE = {"uav1": [2.0, 2.0, 0.0], "uav2": [-2.0, 2.0, 0.0], "uav3": [-2.0, -2.0, 0.0], "uav4": [2.0, -2.0, 0.0]}
WIDE = {"uav1": [6, 6, 0], "uav2": [-6, 6, 0], "uav3": [-6, -6, 0], "uav4": [6, -6, 0]}
API = {  # gcs/tests/api.rs, api_bounds.rs, tests/gcs/test_gcs_api.py; endpoint: 0 formation,
    # 1 reference, 2 gains, 3 cancel
    0: [{"preset": "line"}, {"preset": "line", "transition_s": 0.5}, {"preset": "square"},
        {"preset": "hexagon"}, {"offsets_m": {"uav1": [1.0, 2.0]}}, {"preset": "line", "colour": "red"},
        {"edges": [{"a": "uav1", "b": "uav2", "k": 3.0, "weight": 1}]}, {},
        {"preset": "line", "offsets_m": SQUARE}, {"spacing_m": 3.0, "offsets_m": SQUARE},
        {"offsets_m": WIDE, "transition_s": 0.2}, {"offsets_m": WIDE, "transition_s": 20.0},
        {"offsets_m": SQUARE, "transition_s": 0.0, "force": True}, {"preset": "line", "spacing_m": -1},
        {"edges": [{"a": "uav1", "b": "uav2", "k": 1.0}, {"a": "uav3", "b": "uav4", "k": 1.0}]}],
    1: [{"reference": {"kind": "paper_sinusoid"}}, {"reference": {"kind": "warp"}},
        {"reference": {"kind": "constant", "velocity_mps": [0.5, 0.0, -0.5]}, "transition_s": 4.0},
        {"reference": {"kind": "hold"}, "speed": 3}, {"reference": {"kind": "hold"}, "transition_s": -1.0},
        {"reference": {"kind": "hold"}, "transition_s": 0.0},
        {"reference": {"kind": "sinusoid", "offset_mps": [0, 0, 0], "amplitude_mps": [5, 0, 0], "omega_radps": [2, 0, 0]}},
        {"reference": {"kind": "constant", "velocity_mps": [1000.0, 0.0, 0.0]}}],
    2: [{"k_d": 4.5}, {"k_d": "fast"}, {"k_d": 4.5, "k_dd": 4.0}, {"k_theta1": 3.0, "k_theta2": 3.0},
        {"g_mps2": 25.0}, {"lambda": 5.0, "l_p": 8.0, "l_v": 3.0, "k_d": 5.0}],
    3: [{}, {"what": "formation"}, {"what": "reference", "mode": "revert"}, {"what": "all", "mode": "hold"},
        {"what": "everything"}],
}


def api() -> None:
    for op, bodies in API.items():
        for b in bodies:
            body = json.dumps(b).encode()
            put("api_request", bytes([op, 0]) + body)  # before engagement: a step
            put("api_request", bytes([op | 0xC0, 4]) + body)  # engaged and flying: a blend
    # Sequences: a change under way, then another request or a cancel during it.
    seqs = [
        [(0xC0, 0, {"offsets_m": WIDE, "transition_s": 20.0}), (0xC3, 8, {"what": "formation", "mode": "revert"})],
        [(0xC1, 0, {"reference": {"kind": "constant", "velocity_mps": [0.5, 0, 0]}, "transition_s": 6}), (0xC0, 4, {"preset": "line"})],
        [(0xC1, 0, {"reference": {"kind": "hold"}}), (0xC2, 20, {"k_d": 4.0}), (0xC3, 1, {})],
    ]
    for s in seqs:
        put("api_request", b"\x00".join(bytes([op, dt]) + json.dumps(b).encode() for op, dt, b in s))


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    frames(Path(sys.argv[1]))
    configs()
    scenarios()
    api()
    total = sum(p.stat().st_size for p in CORPUS.rglob("*") if p.is_file())
    for d in sorted(CORPUS.iterdir()):
        print(f"{d.name}: {len(list(d.iterdir()))} files")
    print(f"total {total / 1024:.0f} KiB")
