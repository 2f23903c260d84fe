"""Shared fixtures for the end-to-end suites: where the binaries are, free UDP ports on
127.0.0.1, and processes that are always stopped (SIGINT, then SIGKILL) when a test ends."""

import os
import random
import signal
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

# pymavlink picks its MAVLink version at import: speak MAVLink 2 like the simulator and PX4.
os.environ.setdefault("MAVLINK20", "1")

ROOT = Path(__file__).resolve().parents[1]


def _binary(env_name: str, name: str) -> Path:
    return Path(os.environ.get(env_name) or ROOT / "target" / "release" / name)


SIM_BIN = _binary("SIM_BIN", "vehicle-sim")
GCS_BIN = _binary("GCS_BIN", "gcs")


def _udp_free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def _tcp_free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


_rng = random.Random(os.getpid() ^ int(time.time()))
_handed_out: set[int] = set()


def free_port_range(count: int, low: int = 20000, high: int = 60000) -> int:
    """First port of `count` consecutive ports free for UDP and TCP on 127.0.0.1, never handed
    out before in this session (so parallel processes of one suite do not collide)."""
    for _ in range(500):
        base = _rng.randrange(low, high - count)
        ports = range(base, base + count)
        if any(p in _handed_out for p in ports):
            continue
        if all(_udp_free(p) and _tcp_free(p) for p in ports):
            _handed_out.update(ports)
            return base
    raise RuntimeError(f"no {count} consecutive free ports found")


@dataclass
class SimPorts:
    """PX4's port scheme, moved: vehicle i sends from onboard_local+i to onboard_remote+i and
    from gcs_local+i to gcs_port."""

    onboard_remote: int
    onboard_local: int
    gcs_local: int
    gcs_port: int

    def args(self) -> list[str]:
        return [
            "--onboard-remote-base", str(self.onboard_remote),
            "--onboard-local-base", str(self.onboard_local),
            "--gcs-local-base", str(self.gcs_local),
            "--gcs-port", str(self.gcs_port),
        ]


def sim_ports(n: int) -> SimPorts:
    return SimPorts(
        onboard_remote=free_port_range(n),
        onboard_local=free_port_range(n),
        gcs_local=free_port_range(n),
        gcs_port=free_port_range(1),
    )


def stop_process(proc: subprocess.Popen, timeout_s: float = 5.0) -> int:
    """SIGINT (clean stop), then SIGKILL if it does not exit in time. Returns the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=timeout_s)
    return proc.returncode


class Processes:
    """Starts processes for one test and stops every one of them at teardown."""

    def __init__(self, tmp_path: Path):
        self.tmp_path = tmp_path
        self.procs: list[subprocess.Popen] = []
        self.logs: list[Path] = []
        self.cleanups: list = []
        self.stop_timeouts: dict[int, float] = {}

    def on_teardown(self, fn) -> None:
        """Runs `fn()` after the processes are stopped (e.g. to close sockets)."""
        self.cleanups.append(fn)

    def start(self, args: list, name: str = "proc", stop_timeout_s: float = 5.0) -> subprocess.Popen:
        """Starts `args` with stdout and stderr into one log file. `stop_timeout_s` is how long
        the teardown waits after SIGINT before it kills (a gcs lands its vehicles first)."""
        log = self.tmp_path / f"{name}-{len(self.procs)}.out"
        with open(log, "w") as out:
            proc = subprocess.Popen(
                [str(a) for a in args], stdout=out, stderr=subprocess.STDOUT, cwd=ROOT, stdin=subprocess.DEVNULL
            )
        self.procs.append(proc)
        self.logs.append(log)
        self.stop_timeouts[proc.pid] = stop_timeout_s
        return proc

    def stop(self, proc: subprocess.Popen) -> int:
        """Stops one process now (SIGINT first) and returns its exit code."""
        return stop_process(proc, self.stop_timeouts.get(proc.pid, 5.0))

    def output(self, proc: subprocess.Popen) -> str:
        """What the process printed so far (stdout and stderr)."""
        return self.logs[self.procs.index(proc)].read_text()

    def stop_all(self) -> None:
        for p in self.procs:
            stop_process(p, self.stop_timeouts.get(p.pid, 5.0))
        for fn in self.cleanups:
            try:
                fn()
            except Exception:
                pass


@pytest.fixture
def processes(tmp_path):
    p = Processes(tmp_path)
    try:
        yield p
    finally:
        p.stop_all()


@pytest.fixture
def port_scheme():
    """Factory: a moved PX4 port scheme with every port free, for `n` vehicles."""
    return sim_ports


@pytest.fixture(scope="session")
def sim_bin() -> Path:
    if not SIM_BIN.exists():
        pytest.fail(f"{SIM_BIN} does not exist: build it (cargo build --release) or set SIM_BIN")
    return SIM_BIN


@pytest.fixture(scope="session")
def gcs_bin() -> Path:
    if not GCS_BIN.exists():
        pytest.fail(f"{GCS_BIN} does not exist: build it (cargo build --release) or set GCS_BIN")
    return GCS_BIN
