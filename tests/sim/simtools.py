"""Helpers for driving vehicle-sim with pymavlink: start a fleet on free ports, open the
ground-station side of each link, send commands and wait for their answers."""

import math
import time
from dataclasses import dataclass, field

from pymavlink import mavutil

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4

CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_ARM_DISARM = 400
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512

MODE_HOLD = (4 << 16) | (3 << 24)
MODE_TAKEOFF = (4 << 16) | (2 << 24)
MODE_LAND = (4 << 16) | (6 << 24)
MODE_OFFBOARD = 6 << 16

MAV_LANDED_STATE_ON_GROUND = 1
MAV_LANDED_STATE_IN_AIR = 2
MAV_LANDED_STATE_TAKEOFF = 3
MAV_LANDED_STATE_LANDING = 4

ARMED_FLAG = 128
TYPE_MASK_RATES = 128  # attitude ignored: body rates + thrust


def connect(port: int) -> mavutil.mavfile:
    """The ground-station end of a link: listens on `port`, answers whoever sends to it."""
    return mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{port}", source_system=255, source_component=190, dialect="common"
    )


@dataclass
class Fleet:
    proc: object
    ports: object
    links: list = field(default_factory=list)
    gcs: object = None

    def link(self, i: int = 0) -> mavutil.mavfile:
        return self.links[i]


def start_fleet(processes, sim_bin, port_scheme, n: int = 1, args=(), ready_delay_s: float = 0.5,
                gcs_listener: bool = False) -> Fleet:
    """Opens the listening sockets first (so nothing is lost), then starts the simulator on
    free ports and waits for every vehicle's first HEARTBEAT."""
    ports = port_scheme(n)
    links = [connect(ports.onboard_remote + i) for i in range(n)]
    gcs = connect(ports.gcs_port) if gcs_listener else None
    for c in links + ([gcs] if gcs else []):
        processes.on_teardown(c.close)
    cmd = [sim_bin, "--vehicles", n, "--ready-delay-s", ready_delay_s, "--status-period-s", "0"]
    cmd += ports.args() + [str(a) for a in args]
    proc = processes.start(cmd, name="vehicle-sim")
    fleet = Fleet(proc=proc, ports=ports, links=links, gcs=gcs)
    for i, link in enumerate(links):
        hb = wait_msg(link, "HEARTBEAT", timeout_s=5.0)
        assert hb is not None, f"no HEARTBEAT from vehicle {i}:\n{processes.output(proc)}"
    return fleet


def wait_msg(link, msg_type, timeout_s: float = 3.0, cond=None):
    """The next message of `msg_type` (a name or a list) that satisfies `cond`, or None."""
    end = time.monotonic() + timeout_s
    while True:
        left = end - time.monotonic()
        if left <= 0:
            return None
        m = link.recv_match(type=msg_type, blocking=True, timeout=min(left, 0.2))
        if m is not None and (cond is None or cond(m)):
            return m


def drain(link, seconds: float = 0.0) -> list:
    """Everything that arrives within `seconds` (at least what is already queued)."""
    got = []
    end = time.monotonic() + seconds
    while True:
        left = end - time.monotonic()
        # pymavlink returns at once, without reading, when given a zero timeout.
        m = link.recv_match(blocking=left > 0, timeout=min(0.05, left) if left > 0 else None)
        if m is not None:
            got.append(m)
        elif left <= 0:
            return got


def command(link, cmd: int, *params, target_system: int = 1, timeout_s: float = 2.0):
    """Sends COMMAND_LONG and returns its COMMAND_ACK (or None)."""
    p = list(params) + [0.0] * (7 - len(params))
    link.mav.command_long_send(target_system, 1, cmd, 0, *p)
    return wait_msg(link, "COMMAND_ACK", timeout_s, cond=lambda a: a.command == cmd)


def send_rates(link, thrust: float, rates=(0.0, 0.0, 0.0), type_mask: int = TYPE_MASK_RATES, target_system: int = 1):
    link.mav.set_attitude_target_send(0, target_system, 1, type_mask, [1.0, 0.0, 0.0, 0.0], rates[0], rates[1], rates[2], thrust)


def stream_rates(link, thrust: float, seconds: float, rate_hz: float = 50.0, on_message=None):
    """Streams rate + thrust setpoints for `seconds`, handing every received message to
    `on_message` (so the socket never backs up)."""
    end = time.monotonic() + seconds
    period = 1.0 / rate_hz
    next_send = time.monotonic()
    while time.monotonic() < end:
        now = time.monotonic()
        if now >= next_send:
            send_rates(link, thrust)
            next_send += period
        m = link.recv_match(blocking=True, timeout=max(0.0, min(period, next_send - time.monotonic())))
        if m is not None and on_message is not None:
            on_message(m)


def is_nan(x: float) -> bool:
    return isinstance(x, float) and math.isnan(x)
