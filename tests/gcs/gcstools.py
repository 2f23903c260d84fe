"""Helpers for the gcs end-to-end suite: start `vehicle-sim` and `gcs run` as a pair on free
ports, listen to the simulator's monitoring link the way a second ground station (QGroundControl)
would, and compute the formation error from what that link shows.

Why the monitoring link: it is the simulator's own account of the vehicles (mode, arming,
position), independent of anything the gcs says about itself in its log.
"""

import csv
import json
import math
import re
import signal
import subprocess
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from pymavlink import mavutil

ROOT = Path(__file__).resolve().parents[2]
DEMO_CONFIG = ROOT / "config" / "demo.toml"

SYSTEM_IDS = (1, 2, 3, 4)
GCS_SYSTEM_ID = 255
ARMED_FLAG = 128  # MAV_MODE_FLAG_SAFETY_ARMED in HEARTBEAT.base_mode
MAIN_AUTO = 4
MAIN_OFFBOARD = 6
SUB_LAND = 6
CMD_DO_SET_MODE = 176
TYPE_MASK_RATES = 128  # SET_ATTITUDE_TARGET: attitude ignored, body rates + thrust

# Table I's square and graph (config/demo.toml): δ_j per system id, edges by system id.
OFFSETS = {1: (2.0, 2.0, 0.0), 2: (-2.0, 2.0, 0.0), 3: (-2.0, -2.0, 0.0), 4: (2.0, -2.0, 0.0)}
EDGES = ((1, 2), (1, 3), (2, 3), (2, 4))


def formation_error(p: dict) -> float:
    """max over the graph's edges of ‖p_j − p_k − (δ_j − δ_k)‖, positions by system id, m."""
    worst = 0.0
    for j, k in EDGES:
        e = [p[j][a] - p[k][a] - (OFFSETS[j][a] - OFFSETS[k][a]) for a in range(3)]
        worst = max(worst, math.sqrt(sum(x * x for x in e)))
    return worst


def write_config(path: Path, address_of, replacements=(), source: Path = DEMO_CONFIG) -> Path:
    """`source` (config/demo.toml) with vehicle i's address replaced by `address_of(i)` (i from
    0), and each (old, new) of `replacements` applied once; fails if a pattern is missing, so a
    change of the shipped file cannot silently turn a test into a no-op."""
    text = source.read_text()
    text, n = re.subn(
        r'"udpin:127\.0\.0\.1:1454(\d)"', lambda m: f'"{address_of(int(m.group(1)))}"', text
    )
    assert n == 4, f"expected 4 vehicle addresses in {source}, found {n}"
    for old, new in replacements:
        assert old in text, f"{source} no longer contains {old!r}"
        text = text.replace(old, new, 1)
    path.write_text(text)
    return path


@dataclass
class Beat:
    """One HEARTBEAT of a vehicle as the monitoring link showed it."""

    t_wall: float  # time.time() when read
    sysid: int
    main: int
    sub: int
    armed: bool

    @property
    def flying_offboard(self) -> bool:
        return self.armed and self.main == MAIN_OFFBOARD

    @property
    def landing(self) -> bool:
        return self.main == MAIN_AUTO and self.sub == SUB_LAND


class Monitor:
    """The simulator's monitoring link (every vehicle sends to one port at 10 Hz).

    Keeps every vehicle's HEARTBEATs and LOCAL_POSITION_NED samples. The vehicles publish at
    staggered instants (tens of ms apart) while moving at about 1.2 m/s, so positions are
    interpolated to vehicle 1's sample times before they are compared: comparing the latest
    sample of each would add up to ~0.1 m of skew to the formation error."""

    def __init__(self, port: int):
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=254, source_component=190, dialect="common"
        )
        self.beats: list[Beat] = []
        self.sysids_seen: set[int] = set()
        self.pos: dict[int, list] = {}  # sysid -> [(t_s, (x, y, z))]
        self.errors: list = []  # [(t_s, formation error m)] at vehicle 1's sample times
        self.sim_time_s = 0.0
        self._next = 0
        self._cursor = {s: 0 for s in SYSTEM_IDS}

    def close(self) -> None:
        self.conn.close()

    def last_beat(self, sysid: int):
        for b in reversed(self.beats):
            if b.sysid == sysid:
                return b
        return None

    def all_flying_offboard(self) -> bool:
        return all((b := self.last_beat(s)) is not None and b.flying_offboard for s in SYSTEM_IDS)

    def all_landing(self) -> bool:
        return all((b := self.last_beat(s)) is not None and b.landing for s in SYSTEM_IDS)

    def _handle(self, m) -> None:
        t = m.get_type()
        sysid = m.get_srcSystem()
        if t == "HEARTBEAT" and m.get_srcComponent() == 1:
            self.sysids_seen.add(sysid)
            self.beats.append(
                Beat(time.time(), sysid, (m.custom_mode >> 16) & 0xFF, (m.custom_mode >> 24) & 0xFF,
                     bool(m.base_mode & ARMED_FLAG))
            )
        elif t == "LOCAL_POSITION_NED" and sysid in SYSTEM_IDS:
            ts = m.time_boot_ms / 1000.0
            self.sim_time_s = max(self.sim_time_s, ts)
            self.pos.setdefault(sysid, []).append((ts, (m.x, m.y, m.z)))
            self._update_errors()

    def _at(self, sysid: int, t: float):
        """Position of `sysid` at sim time t (linear interpolation), or None if not bracketed."""
        samples = self.pos.get(sysid, [])
        i = self._cursor[sysid]
        while i + 1 < len(samples) and samples[i + 1][0] < t:
            i += 1
        self._cursor[sysid] = i
        if i + 1 >= len(samples) or samples[i][0] > t:
            return None
        (t0, p0), (t1, p1) = samples[i], samples[i + 1]
        if not t0 <= t <= t1:
            return None
        w = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
        return tuple(a + w * (b - a) for a, b in zip(p0, p1))

    def _update_errors(self) -> None:
        ref = self.pos.get(1, [])
        while self._next < len(ref):
            t, p1 = ref[self._next]
            if any(not self.pos.get(s) or self.pos[s][-1][0] < t for s in SYSTEM_IDS[1:]):
                return  # wait until every other vehicle has a sample at or after t
            p = {1: p1}
            for s in SYSTEM_IDS[1:]:
                p[s] = self._at(s, t)
            if all(v is not None for v in p.values()):
                self.errors.append((t, formation_error(p)))
            self._next += 1

    def wait_until(self, pred, timeout_s: float) -> bool:
        """Reads the link until `pred(self)` holds (True) or `timeout_s` of wall time passes."""
        end = time.monotonic() + timeout_s
        while True:
            if pred(self):
                return True
            left = end - time.monotonic()
            if left <= 0:
                return False
            m = self.conn.recv_match(blocking=True, timeout=min(left, 0.1))
            if m is not None:
                self._handle(m)

    def error_at_or_after(self, t_s: float):
        return next(((t, e) for t, e in self.errors if t >= t_s), None)

    def converged(self, bound_m: float, hold_s: float, since_s: float = 0.0) -> bool:
        """The formation error has stayed below `bound_m` over the last `hold_s` of samples."""
        recent = [(t, e) for t, e in self.errors if t >= since_s]
        if not recent or recent[-1][0] - recent[0][0] < hold_s:
            return False
        t_end = recent[-1][0]
        window = [e for t, e in recent if t >= t_end - hold_s]
        return len(window) >= 5 and max(window) < bound_m

    def beats_not_offboard_since(self, t_wall: float) -> list:
        """HEARTBEATs after `t_wall` that show a vehicle disarmed or out of OFFBOARD."""
        return [b for b in self.beats if b.t_wall >= t_wall and not b.flying_offboard]


@dataclass
class Flight:
    """A vehicle-sim + `gcs run` pair on ports of their own, with the monitoring link open."""

    processes: object
    sim: subprocess.Popen
    gcs: subprocess.Popen
    ports: object
    config: Path
    monitor: Monitor
    land_timeout_s: float
    api: Optional["Api"] = None  # the gcs's HTTP API (None with --no-api or api=False)
    truth: Optional["TruthLog"] = None  # vehicle-sim's --truth-log (None unless truth_log=True)

    def gcs_log(self) -> str:
        return self.processes.output(self.gcs)

    def watch_sim_time(self) -> "MonitorThread":
        """Starts reading the monitoring link in a thread (see MonitorThread); it is stopped
        before the link is closed at teardown."""
        t = MonitorThread(self.monitor).start()
        self.processes.cleanups.insert(0, t.close)
        return t

    def diag(self) -> str:
        """The tails of both logs, for assertion messages."""
        def tail(p):
            return "\n".join(self.processes.output(p).splitlines()[-40:])
        return f"\n--- gcs log (tail) ---\n{tail(self.gcs)}\n--- vehicle-sim log (tail) ---\n{tail(self.sim)}"

    def wait_all_flying(self, timeout_s: float = 40.0) -> float:
        """Waits until every vehicle's HEARTBEAT shows armed in OFFBOARD; returns the sim time.
        With --ready-delay-s 0.5 this takes 3-5 s; the timeout leaves room for a loaded machine
        (and for the gcs's command retries)."""
        ok = self.monitor.wait_until(lambda m: m.all_flying_offboard(), timeout_s)
        assert ok, (
            f"not all of {SYSTEM_IDS} armed in OFFBOARD within {timeout_s} s; last beats: "
            f"{[self.monitor.last_beat(s) for s in SYSTEM_IDS]}{self.diag()}"
        )
        return self.monitor.sim_time_s

    def wait_gcs_exit(self, timeout_s: float) -> int:
        """Waits for the gcs to exit by itself (no signal); fails the test if it does not."""
        try:
            return self.gcs.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"gcs still running after {timeout_s} s{self.diag()}") from None

    def interrupt_gcs(self) -> float:
        """One SIGINT (Ctrl-C) to the gcs; returns the wall time it was sent."""
        t = time.time()
        self.gcs.send_signal(signal.SIGINT)
        return t


def _free_tcp_port(port_scheme) -> int:
    """A free port from the root conftest's allocator (never handed out twice in a session).
    `port_scheme` is that conftest's `sim_ports`; its module globals hold `free_port_range`
    (importing `conftest` by name is ambiguous: every suite has one)."""
    return port_scheme.__globals__["free_port_range"](1)


def start_flight(processes, sim_bin, gcs_bin, port_scheme, tmp_path: Path, name: str = "flight",
                 gcs_args=(), sim_args=(), land_timeout_s: float = 3.0, api: bool = True,
                 truth_log: bool = False, truth_log_every: int = 5,
                 config_source: Path = DEMO_CONFIG) -> Flight:
    """Starts the paper scenario and `gcs run` on it, on free ports of 127.0.0.1.

    The monitoring socket opens first so that no HEARTBEAT is missed. `land_timeout_s` is short
    by default: the paper scenario has no ground, so a landing never completes, and the gcs
    waits that long after SIGINT (teardown included) before it exits.

    `api`: the gcs serves its HTTP API on a free port (`--api 127.0.0.1:PORT`, reachable as
    `flight.api`) rather than on the default 127.0.0.1:8080, which another process may hold;
    skipped when `gcs_args` already has `--api` or `--no-api`. `truth_log`: the simulator writes
    its ground truth every `truth_log_every` physics steps (250 Hz) to a CSV, read as
    `flight.truth`. `config_source`: the shipped configuration flown (its addresses moved to the
    test's ports), written next to the test's other files."""
    ports = port_scheme(4)
    monitor = Monitor(ports.gcs_port)
    processes.on_teardown(monitor.close)
    config = write_config(
        tmp_path / f"{name}.toml", lambda i: f"udpin:127.0.0.1:{ports.onboard_remote + i}",
        source=config_source,
    )
    gcs_args = [str(a) for a in gcs_args]
    client = None
    if api and "--api" not in gcs_args and "--no-api" not in gcs_args:
        addr = f"127.0.0.1:{_free_tcp_port(port_scheme)}"
        gcs_args += ["--api", addr]
        client = Api(f"http://{addr}")
    sim_args = [str(a) for a in sim_args]
    truth = None
    if truth_log:
        truth = TruthLog(tmp_path / f"{name}-truth.csv")
        sim_args += ["--truth-log", truth.path, "--truth-log-every", truth_log_every]
    gcs = processes.start(
        [gcs_bin, "run", "--config", config, "--land-timeout-s", land_timeout_s, *gcs_args],
        name=f"{name}-gcs", stop_timeout_s=land_timeout_s + 8.0,
    )
    sim = processes.start(
        [sim_bin, "--scenario", "paper", "--ready-delay-s", 0.5, "--status-period-s", 0,
         *ports.args(), *sim_args],
        name=f"{name}-sim",
    )
    return Flight(processes, sim, gcs, ports, config, monitor, land_timeout_s, client, truth)


class ApiError(AssertionError):
    """The API could not be reached (no HTTP answer at all)."""


@dataclass
class Reply:
    """One HTTP answer of the API: status and JSON body (None if the body is not JSON)."""

    status: int
    body: object
    text: str

    def ok(self) -> bool:
        return 200 <= self.status < 300


class Api:
    """A plain JSON client of the gcs's HTTP API (docs/api.md), on the standard library."""

    def __init__(self, base: str, token: Optional[str] = None, timeout_s: float = 5.0):
        self.base = base.rstrip("/")
        self.token = token
        self.timeout_s = timeout_s

    @property
    def ws_url(self) -> str:
        return "ws" + self.base[len("http"):] + "/api/ws"

    def request(self, method: str, path: str, body=None) -> Reply:
        data = None if body is None else json.dumps(body).encode()
        headers = {"Accept": "application/json"}
        if data is not None:
            headers["Content-Type"] = "application/json"
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        req = urllib.request.Request(self.base + path, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as r:
                status, raw = r.status, r.read()
        except urllib.error.HTTPError as e:
            status, raw = e.code, e.read()
        except (urllib.error.URLError, OSError) as e:
            raise ApiError(f"{method} {self.base}{path}: no answer ({e})") from e
        text = raw.decode(errors="replace")
        try:
            parsed = json.loads(text) if text else None
        except ValueError:
            parsed = None
        return Reply(status, parsed, text)

    def get(self, path: str) -> Reply:
        return self.request("GET", path)

    def put(self, path: str, body) -> Reply:
        return self.request("PUT", path, body)

    def post(self, path: str, body=None) -> Reply:
        return self.request("POST", path, {} if body is None else body)

    def json(self, method: str, path: str, body=None, status: int = 200):
        """The body of a request that must answer `status`; fails with the answer otherwise."""
        r = self.request(method, path, body)
        assert r.status == status, f"{method} {path} {json.dumps(body)}: {r.status} {r.text[:2000]}"
        return r.body

    def wait_up(self, proc: subprocess.Popen, timeout_s: float = 20.0) -> dict:
        """Polls GET /api/health until it answers ok; fails if `proc` exits first."""
        deadline = time.monotonic() + timeout_s
        last = None
        while time.monotonic() < deadline:
            assert proc.poll() is None, f"gcs exited with {proc.returncode} before its API answered"
            try:
                r = self.get("/api/health")
                if r.status == 200 and isinstance(r.body, dict) and r.body.get("status") == "ok":
                    return r.body
                last = f"{r.status} {r.text[:200]}"
            except ApiError as e:
                last = str(e)
            time.sleep(0.1)
        raise AssertionError(f"no ok from {self.base}/api/health within {timeout_s} s: {last}")


class TruthLog:
    """vehicle-sim's --truth-log CSV: one row per vehicle per logged physics step with the true
    position, velocity, attitude, rates, thrust, mode and arming of each vehicle.

    The simulator writes it through a 1 MiB buffer (flushed when full and when it stops), so read
    it once the simulator has stopped, or expect it to trail by up to a megabyte; `read()` takes
    what is there since the last call and keeps a partial last line back. Rows are grouped by sim
    time: one group is every vehicle at one physics step (no interpolation needed)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.columns: list = []
        self.steps: list = []  # [(t_s, {system_id: row dict of floats})], in time order
        self._pos = 0
        self._partial = ""

    def read(self) -> "TruthLog":
        """Reads what the simulator has written since the last call."""
        if not self.path.exists():
            return self
        with open(self.path, "rb") as f:
            f.seek(self._pos)
            chunk = f.read()
        self._pos += len(chunk)
        lines = (self._partial + chunk.decode("ascii")).split("\n")
        self._partial = lines.pop()  # "" when the chunk ended on a newline
        for row in csv.reader(lines):
            if not row:
                continue
            if not self.columns:
                self.columns = row
                continue
            r = {k: float(v) for k, v in zip(self.columns, row)}
            t = r["t_s"]
            if not self.steps or self.steps[-1][0] != t:
                self.steps.append((t, {}))
            self.steps[-1][1][int(r["system_id"])] = r
        return self

    @property
    def t_last(self) -> float:
        """The sim time of the newest step read (-inf before any)."""
        return self.steps[-1][0] if self.steps else float("-inf")

    def window(self, t0: float, t1: float, sysids=SYSTEM_IDS) -> list:
        """Steps with t0 <= t <= t1 in which every one of `sysids` has a row."""
        return [(t, v) for t, v in self.steps if t0 <= t <= t1 and all(s in v for s in sysids)]

    @staticmethod
    def position(row: dict) -> tuple:
        return (row["x_m"], row["y_m"], row["z_m"])

    @staticmethod
    def velocity(row: dict) -> tuple:
        return (row["vx_mps"], row["vy_mps"], row["vz_mps"])


class MonitorThread:
    """Reads a Monitor in a thread of its own, so that its idea of the simulator's time
    (`sim_time_s`, from LOCAL_POSITION_NED.time_boot_ms: the truth log's clock) stays current
    while the test talks to the API. Nothing else may read the Monitor meanwhile."""

    def __init__(self, monitor: Monitor):
        self.monitor = monitor
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="monitor", daemon=True)
        self.error: Optional[BaseException] = None

    def start(self) -> "MonitorThread":
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self.monitor.wait_until(lambda m: self._stop.is_set(), timeout_s=1.0)
        except BaseException as e:  # noqa: BLE001 - reported through sim_now()
            self.error = e

    def sim_now(self) -> float:
        """The newest sim time the monitoring link has shown (≤ 0.1 s behind at 10 Hz)."""
        assert self.error is None, f"monitor thread failed: {self.error!r}"
        return self.monitor.sim_time_s

    def wait_sim_time(self, t_s: float, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while self.sim_now() < t_s:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.05)
        return True

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=3.0)


@dataclass
class WsMessage:
    t_wall: float  # time.time() when received
    type: str
    data: object


@dataclass
class WsRecorder:
    """A WebSocket client of GET /api/ws (docs/api.md §8) in a thread of its own: keeps every
    message (snapshots stripped to a few fields, events and hello whole) until `close()`."""

    url: str
    headers: dict = field(default_factory=dict)
    messages: list = field(default_factory=list)
    error: Optional[BaseException] = None
    closed_by_peer: bool = False

    def __post_init__(self):
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._opened = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ws-recorder", daemon=True)

    def start(self, timeout_s: float = 5.0) -> "WsRecorder":
        self._thread.start()
        self._opened.wait(timeout_s)
        if self.error is not None:
            raise AssertionError(f"WebSocket {self.url}: {self.error!r}")
        assert self._opened.is_set(), f"WebSocket {self.url} not open within {timeout_s} s"
        return self

    def _run(self) -> None:
        from websockets.exceptions import ConnectionClosed
        from websockets.sync.client import connect

        try:
            with connect(self.url, additional_headers=self.headers or None, open_timeout=5,
                         max_size=4 * 1024 * 1024) as ws:
                self._opened.set()
                while not self._stop.is_set():
                    try:
                        raw = ws.recv(timeout=0.2)
                    except TimeoutError:
                        continue
                    except ConnectionClosed:
                        self.closed_by_peer = not self._stop.is_set()
                        return
                    t = time.time()
                    msg = json.loads(raw)
                    data = msg.get("data")
                    if msg.get("type") == "snapshot" and isinstance(data, dict):
                        data = {k: data.get(k) for k in ("seq", "t_s", "t_law_s", "formation_error_m",
                                                          "formation_transition", "reference_transition")}
                    with self._lock:
                        self.messages.append(WsMessage(t, msg.get("type"), data))
        except BaseException as e:  # noqa: BLE001 - reported by start() / the test
            self.error = e
            self._opened.set()

    def of_type(self, kind: str) -> list:
        with self._lock:
            return [m for m in self.messages if m.type == kind]

    def events(self, kind: Optional[str] = None) -> list:
        return [m.data for m in self.of_type("event") if kind is None or m.data.get("kind") == kind]

    def wait_for(self, pred, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if pred(self):
                return True
            if not self._thread.is_alive():
                return bool(pred(self))
            time.sleep(0.05)
        return bool(pred(self))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=3.0)


def read_tlog(path: Path) -> list:
    """Every message of a .tlog, in file order (pymavlink's own reader, as a user would)."""
    conn = mavutil.mavlink_connection(str(path), dialect="common")
    msgs = []
    try:
        while (m := conn.recv_match()) is not None:
            msgs.append(m)
    finally:
        conn.close()
    return msgs
