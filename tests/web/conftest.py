"""Fixtures of the browser suite (on top of tests/conftest.py): a `gcs demo` serving the API and
the dashboard on a free port of 127.0.0.1, and a page in Debian's chromium driven by Playwright.

Chromium comes from Debian (`apt-get install chromium`), never from `playwright install`: browser
downloads are not possible here, so Playwright is pointed at /usr/bin/chromium. Without it the
suite is skipped, with the reason.

DASHBOARD_URL=http://127.0.0.1:PORT/ points the suite at an already running service (or a mock
of the API) instead of starting `gcs demo`, for developing the dashboard itself.
"""

import os
import signal
import socket
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = Path("/usr/bin/chromium")
# Headless and quiet: no sandbox (root in a container), software GL (no GPU here; WebGL still
# works through SwiftShader), and none of the background traffic a desktop browser starts.
LAUNCH_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
VIEWPORT = {"width": 1440, "height": 900}


def pytest_collection_modifyitems(config, items):
    if CHROMIUM.exists() or os.environ.get("GCS_REQUIRE_BROWSER") == "1":
        return
    skip = pytest.mark.skip(reason=f"{CHROMIUM} is missing: install Debian's chromium (apt-get install chromium) to run the browser tests")
    here = Path(__file__).parent
    for item in items:
        if here in Path(item.fspath).parents:
            item.add_marker(skip)


def _get_json(url: str, timeout_s: float = 2.0):
    import json

    with urllib.request.urlopen(url, timeout=timeout_s) as r:
        return json.loads(r.read().decode())


@pytest.fixture
def free_ports(port_scheme):
    """`free_ports(count, low, high)`: the first of `count` consecutive ports free for TCP and
    UDP on 127.0.0.1, from the root conftest's allocator, so that no port is handed out twice in
    a session. `port_scheme` is that conftest's `sim_ports`; its module globals hold
    `free_port_range` (importing `conftest` by name is ambiguous: every suite has one)."""
    return port_scheme.__globals__["free_port_range"]


def _udp_free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def demo_port_offset(free_ports) -> int:
    """K for `gcs demo --port-offset K` with every MAVLink port of the demo free, so that it runs
    beside PX4 SITL or another demo: PX4's scheme moved by K, i.e. 14540+K+i (vehicles),
    14550+K (monitoring), 14580+K+i and 18570+K+i for the four vehicles; K at most 40000."""
    for _ in range(50):
        k = free_ports(11, low=14540, high=54540) - 14540  # 14540+K .. 14550+K
        if all(_udp_free(base + k + i) for base in (14580, 18570) for i in range(4)):
            return k
    raise RuntimeError("no free port offset for gcs demo")


def _interrupt(proc: subprocess.Popen) -> None:
    """Ctrl-C twice: the first lands the vehicles, the second exits at once. The demo's paper
    scenario has no ground, so a landing would never finish; the vehicles are simulated."""
    for _ in range(2):
        if proc.poll() is not None:
            return
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=1.5)
        except subprocess.TimeoutExpired:
            pass


def _start_demo(processes, free_ports, gcs, extra_args) -> tuple[subprocess.Popen, str]:
    """`gcs demo --api 127.0.0.1:PORT EXTRA_ARGS` started by `processes`, once its API answers;
    returns the process and the dashboard's URL."""
    help_text = subprocess.run([gcs, "demo", "--help"], capture_output=True, text=True, timeout=10).stdout
    for option in ("--api", "--port-offset"):
        if option not in help_text:
            pytest.fail(f"{gcs} demo has no {option} option: the binary predates the HTTP API (rebuild it)")
    addr = f"127.0.0.1:{free_ports(1)}"
    proc = processes.start(
        [gcs, "demo", "--port-offset", demo_port_offset(free_ports), "--api", addr, *extra_args],
        name="gcs-demo", stop_timeout_s=5.0,
    )
    base = f"http://{addr}/"
    deadline = time.monotonic() + 30.0
    while True:
        if proc.poll() is not None:
            pytest.fail(f"gcs demo exited with {proc.returncode} before its API answered:\n{processes.output(proc)[-3000:]}")
        try:
            if _get_json(base + "api/health").get("status") == "ok":
                return proc, base
        except (urllib.error.URLError, OSError, ValueError):
            pass
        if time.monotonic() > deadline:
            pytest.fail(f"no answer from {base}api/health within 30 s:\n{processes.output(proc)[-3000:]}")
        time.sleep(0.2)


@pytest.fixture
def start_dashboard(request, processes, free_ports):
    """`start_dashboard(*extra_args)`: `gcs demo --api 127.0.0.1:PORT EXTRA_ARGS` started (and
    stopped after the test), once its API answers; returns the dashboard's URL."""
    started = []

    def start(*extra_args) -> str:
        proc, base = _start_demo(processes, free_ports, request.getfixturevalue("gcs_bin"), extra_args)
        started.append(proc)
        return base

    try:
        yield start
    finally:
        for proc in started:
            _interrupt(proc)


@pytest.fixture(scope="module")
def shared_dashboard(request, tmp_path_factory, gcs_bin):
    """One `gcs demo --api 127.0.0.1:PORT --hold-after-s 100000` for every test of a module that
    asks for it (in file order, each taking the fleet as the one before left it: a test waits
    for what it needs, e.g. no transition under way), stopped after the module; its URL. The
    demo keeps the paper's reference until a test changes it. DASHBOARD_URL overrides it."""
    if os.environ.get("DASHBOARD_URL"):
        yield os.environ["DASHBOARD_URL"].rstrip("/") + "/"
        return
    root_conftest = next(p for p in request.config.pluginmanager.get_plugins()
                         if getattr(p, "__file__", None) and Path(p.__file__) == ROOT / "tests" / "conftest.py")
    processes = root_conftest.Processes(tmp_path_factory.mktemp("shared-demo"))
    try:
        proc, base = _start_demo(processes, root_conftest.free_port_range, gcs_bin, ("--hold-after-s", "100000"))
        yield base
        _interrupt(proc)
    finally:
        processes.stop_all()


@pytest.fixture
def dashboard_url(start_dashboard):
    """The dashboard's URL: `gcs demo --api 127.0.0.1:PORT` started for this test (stopped after
    it), or DASHBOARD_URL when set."""
    if os.environ.get("DASHBOARD_URL"):
        return os.environ["DASHBOARD_URL"].rstrip("/") + "/"
    return start_dashboard()


@pytest.fixture
def launch_browser():
    """`launch_browser(*extra_args)`: Debian's chromium through Playwright, headless, with the
    suite's arguments and these; closed after the test."""
    from playwright.sync_api import sync_playwright

    pw = sync_playwright().start()
    launched = []

    def launch(*extra_args):
        b = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=[*LAUNCH_ARGS, *extra_args])
        launched.append(b)
        return b

    try:
        yield launch
    finally:
        for b in launched:
            b.close()
        pw.stop()


@pytest.fixture
def browser(launch_browser):
    """Chromium as `launch_browser()` starts it."""
    return launch_browser()


@pytest.fixture
def dashboard_page(dashboard_url, browser):
    """A chromium page on the dashboard; page errors are collected in `page.errors`."""
    page = browser.new_page(viewport=VIEWPORT)
    page.errors = []
    page.on("pageerror", lambda e: page.errors.append(str(e)))
    page.goto(dashboard_url)
    yield page


DEMO_CONFIG = ROOT / "config" / "demo.toml"


@pytest.fixture
def start_run(request, processes, port_scheme, free_ports, tmp_path):
    """`start_run(replacements=(), scenario=None, sim_args=())`: `vehicle-sim` and `gcs run` on
    config/demo.toml with each `(old, new)` of `replacements` applied once (a missing `old`
    fails: a change of demo.toml must not silently make a test a no-op), the vehicles on free
    ports, the API on a free port of 127.0.0.1; the simulator flies `scenario` (the text of a
    scenario file) or the paper scenario. Both stopped after the test. Returns the dashboard's
    URL once the API answers."""
    import re

    def start(replacements=(), scenario=None, sim_args=()) -> str:
        gcs = request.getfixturevalue("gcs_bin")
        sim = request.getfixturevalue("sim_bin")
        ports = port_scheme(4)
        text = DEMO_CONFIG.read_text()
        text, n = re.subn(r'"udpin:127\.0\.0\.1:1454(\d)"', lambda m: f'"udpin:127.0.0.1:{ports.onboard_remote + int(m.group(1))}"', text)
        assert n == 4, f"expected 4 vehicle addresses in {DEMO_CONFIG}, found {n}"
        for old, new in replacements:
            assert old in text, f"{DEMO_CONFIG} no longer contains {old!r}"
            text = text.replace(old, new, 1)
        config = tmp_path / "run.toml"
        config.write_text(text)
        addr = f"127.0.0.1:{free_ports(1)}"
        proc = processes.start([gcs, "run", "--config", config, "--api", addr, "--land-timeout-s", 2],
                               name="gcs-run", stop_timeout_s=10.0)
        scenario_arg = "paper"
        if scenario is not None:
            scenario_arg = tmp_path / "scenario.toml"
            scenario_arg.write_text(scenario)
        processes.start([sim, "--scenario", scenario_arg, "--ready-delay-s", 0.5, "--status-period-s", 0,
                         "--no-gcs-link", *ports.args(), *sim_args], name="vehicle-sim")
        base = f"http://{addr}/"
        deadline = time.monotonic() + 30.0
        while True:
            if proc.poll() is not None:
                pytest.fail(f"gcs run exited with {proc.returncode} before its API answered:\n{processes.output(proc)[-3000:]}")
            try:
                if _get_json(base + "api/health").get("status") == "ok":
                    return base
            except (urllib.error.URLError, OSError, ValueError):
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"no answer from {base}api/health within 30 s:\n{processes.output(proc)[-3000:]}")
            time.sleep(0.2)

    return start


@pytest.fixture
def open_page(browser):
    """`open_page(url)`: a chromium page on the dashboard at `url`; page errors are collected in
    `page.errors`."""

    def open_(url: str):
        page = browser.new_page(viewport=VIEWPORT)
        page.errors = []
        page.on("pageerror", lambda e: page.errors.append(str(e)))
        page.goto(url)
        return page

    return open_
