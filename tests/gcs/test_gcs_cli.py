"""The gcs command line: bad configurations are refused before anything goes on the wire, with
the key and the reason; every subcommand's --help names its options; `gcs paper` writes its
data, figures and summary."""

import csv
import socket
import subprocess
import time

import pytest

import gcstools as gt


def run(gcs_bin, *args, timeout=30):
    return subprocess.run([str(gcs_bin), *map(str, args)], capture_output=True, text=True, timeout=timeout)


class Listener:
    """A UDP socket the configuration points every vehicle at (udpout: the gcs sends its
    heartbeat there at once on start), to see whether anything was sent."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]

    def address(self, _i: int) -> str:
        return f"udpout:127.0.0.1:{self.port}"

    def received(self, timeout_s: float = 0.0) -> list:
        """Datagrams already queued, after waiting up to `timeout_s` for a first one."""
        got = []
        if timeout_s > 0:
            self.sock.settimeout(timeout_s)
            try:
                got.append(self.sock.recv(65536))
            except socket.timeout:
                return got
        self.sock.setblocking(False)
        try:
            while True:
                got.append(self.sock.recv(65536))
        except BlockingIOError:
            return got

    def close(self):
        self.sock.close()


@pytest.fixture
def listener():
    lst = Listener()
    yield lst
    lst.close()


def test_a_good_udpout_config_does_send(gcs_bin, processes, listener, tmp_path):
    """The control for the next test: the same setup without the error puts a GCS HEARTBEAT on
    the wire right away, so "nothing received" there means something."""
    cfg = gt.write_config(tmp_path / "good.toml", listener.address)
    proc = processes.start([gcs_bin, "run", "--config", cfg, "--land-timeout-s", 1], name="gcs")
    got = listener.received(timeout_s=10.0)
    assert got, f"no datagram from a valid udpout configuration:\n{processes.output(proc)}"
    assert got[0][0] == 0xFD, "a MAVLink 2 frame"
    assert proc.poll() is None, f"gcs exited:\n{processes.output(proc)}"


BAD_CONFIGS = [
    # (what, [(old, new) in demo.toml], strings stderr must contain)
    ("negative mass", [("mass_kg = 3.0", "mass_kg = -3.0")], ["vehicle[0] (uav1).mass_kg", "in (0, 10000]"]),
    ("edge to an unknown vehicle", [('b = "uav2"', 'b = "uav9"')], ["edge", "unknown vehicle", "uav9"]),
    ("vehicle with the GCS's id", [("system_id = 1", "system_id = 255")], ["system_id", "GCS's own"]),
    ("zero control rate", [("rate_hz = 50", "rate_hz = 0")], ["service.rate_hz", "in [1, 1000]"]),
    ("unknown key", [("rate_hz = 50", "rate_hz = 50\nrate_khz = 1")], ["rate_khz"]),
    ("too little thrust", [("thrust_max_n = 64.0", "thrust_max_n = 20.0")], ["thrust_max_n", "cannot lift"]),
    ("unsupported link", [("udpout:", "tcpout:")], ["address", "not built"]),
]


@pytest.mark.parametrize("what,edits,needles", BAD_CONFIGS, ids=[c[0] for c in BAD_CONFIGS])
def test_a_bad_config_is_refused_before_anything_is_sent(gcs_bin, listener, tmp_path, what, edits, needles):
    cfg = gt.write_config(tmp_path / "bad.toml", listener.address, edits)
    t0 = time.monotonic()
    out = run(gcs_bin, "run", "--config", cfg, "--duration-s", 5)
    assert out.returncode != 0, f"{what}: accepted (exit 0)\n{out.stdout}"
    assert time.monotonic() - t0 < 4.0, f"{what}: took {time.monotonic() - t0:.1f} s to refuse: it ran"
    for needle in needles:
        assert needle in out.stderr, f"{what}: {needle!r} not in stderr:\n{out.stderr}"
    assert str(cfg) in out.stderr, f"{what}: the file is not named:\n{out.stderr}"
    # Loopback delivery is synchronous: whatever the process sent before it exited is queued.
    assert listener.received() == [], f"{what}: the gcs sent datagrams before refusing"


def test_a_missing_config_file_and_a_bad_duration_are_refused(gcs_bin, listener, tmp_path):
    out = run(gcs_bin, "run", "--config", tmp_path / "nowhere.toml")
    assert out.returncode != 0 and "nowhere.toml" in out.stderr, out.stderr
    cfg = gt.write_config(tmp_path / "ok.toml", listener.address)
    for bad in ("--duration-s=-1", "--duration-s=0", "--duration-s=nan"):
        out = run(gcs_bin, "run", "--config", cfg, bad)
        assert out.returncode != 0, f"{bad} accepted"
        assert "--duration-s" in out.stderr and "(0, 10000000]" in out.stderr, (bad, out.stderr)
    assert listener.received() == [], "sent datagrams despite a bad --duration-s"


HELP = [
    ([], ["run", "demo", "paper"]),
    (["run"], ["--config", "--record", "--duration-s", "--land-timeout-s"]),
    (["demo"], ["--scenario", "--record", "--duration-s", "paper", "ground"]),
    (["paper"], ["--out", "--duration", "--dt", "--sample-dt", "--no-figures"]),
]


@pytest.mark.parametrize("sub,options", HELP, ids=["gcs", "run", "demo", "paper"])
def test_help_exits_0_and_names_the_options(gcs_bin, sub, options):
    out = run(gcs_bin, *sub, "--help")
    assert out.returncode == 0, f"gcs {' '.join(sub)} --help exit {out.returncode}: {out.stderr}"
    for opt in options:
        assert opt in out.stdout, f"gcs {' '.join(sub)} --help does not name {opt}:\n{out.stdout}"


def test_paper_writes_csv_figures_and_summary(gcs_bin, tmp_path):
    out_dir = tmp_path / "paper"
    # 20 s of simulated time takes well under a second; 60 s covers a loaded machine.
    out = run(gcs_bin, "paper", "--out", out_dir, "--duration", 20, timeout=60)
    assert out.returncode == 0, f"gcs paper exit {out.returncode}:\n{out.stderr}"

    for stem in ("fig1_velocity_errors", "fig2_formation_3d"):
        png = out_dir / f"{stem}.png"
        svg = out_dir / f"{stem}.svg"
        assert png.exists() and svg.exists(), f"{stem}: png {png.exists()}, svg {svg.exists()}"
        data = png.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{png.name} is not a PNG"
        # A blank canvas compresses to a few kB; a plot with four curves is hundreds of kB.
        assert len(data) > 20_000, f"{png.name} is only {len(data)} bytes"
        text = svg.read_text()
        assert "<svg" in text[:500] and len(text) > 10_000, f"{svg.name} is not a non-trivial SVG"
        assert str(png) in out.stdout and str(svg) in out.stdout, f"{stem} not reported"

    with open(out_dir / "paper_timeseries.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert rows, "paper_timeseries.csv is empty"
    for name in ("t_s", "formation_error_m", "uav1_p_x_m", "uav4_thrust_n"):
        assert name in rows[0], f"column {name} missing"
    t = [float(r["t_s"]) for r in rows]
    assert t[0] < 0.05 and 19.9 <= t[-1] <= 20.01, f"time span {t[0]}..{t[-1]} s"
    assert all(b > a for a, b in zip(t, t[1:])), "t_s not increasing"
    fe = [float(r["formation_error_m"]) for r in rows]
    # The paper's run: the error peaks (~16 m near 3 s) and is ~1e-3 m by 20 s.
    assert max(fe) > 5.0 and fe[-1] < 0.05, f"formation error peak {max(fe):.3f}, end {fe[-1]:.4f}"

    s = out.stdout
    assert "paper scenario" in s and "formation error" in s, f"no summary:\n{s}"
    for name in ("uav1", "uav2", "uav3", "uav4"):
        assert name in s, f"{name} not in the summary"
    assert "gain check" in s, "gain check not printed"
