"""A run across network namespaces as plain data: which process lives in which namespace at
which address, the ``ip`` commands that build and remove that topology, and the network
faults a run injects on it (``--partition``, ``--router-restart``). Pure: nothing here runs a
command (``coordinator.run.hosts`` does).

The topology is a LAN: one namespace per process (the coordinator, the sim, every robot) and
one for the Zenoh router, which holds a bridge. Each process's namespace has one veth link,
``eth0``, whose other end is a port of the router's bridge; the router listens on the bridge's
address and every other process is a Zenoh client of it, as on several machines. A partition
takes a host's bridge port down (its ``eth0`` loses carrier too) and brings it back.

Namespace names carry the pid of the process that made them (``sf<pid>-robot-3``), so a run
whose owner died without cleaning up (SIGKILL) is recognised and removed by the next one.
"""

from __future__ import annotations

import ipaddress
import math
import re
from dataclasses import dataclass
from typing import Final

NETNS_PREFIX: Final = "sf"
SUBNET: Final = ipaddress.IPv4Network("10.77.0.0/16")
ZENOH_PORT: Final = 7447
BRIDGE: Final = "br0"
HOST_IFACE: Final = "eth0"
ROUTER: Final = "router"
COORDINATOR: Final = "coordinator"
SIM: Final = "sim"
IFNAMSIZ: Final = 15  # Linux's longest interface name
_OWNED: Final = re.compile(rf"^{NETNS_PREFIX}(\d+)-")


@dataclass(frozen=True, slots=True)
class Host:
    """One process's network: its namespace, its address on the run's subnet, and the bridge
    port in the router's namespace that links it (empty for the router itself)."""

    name: str  # the process: "router", "coordinator", "sim" or "robot-<i>"
    netns: str
    address: str
    port: str = ""


@dataclass(frozen=True, slots=True)
class HostsPlan:
    """The namespaces of one run, made by process ``owner_pid``."""

    owner_pid: int
    router: Host
    hosts: tuple[Host, ...]  # the coordinator, the sim and the robots, in that order

    @property
    def router_endpoint(self) -> str:
        """Where the router listens and every other process connects."""
        return f"tcp/{self.router.address}:{ZENOH_PORT}"

    def host(self, name: str) -> Host:
        if name == ROUTER:
            return self.router
        for host in self.hosts:
            if host.name == name:
                return host
        raise KeyError(f"no host {name!r} in this run")

    def exec_prefix(self, name: str) -> list[str]:
        """The command that runs a program in ``name``'s namespace (``ip netns exec`` execs
        it: the pid a caller sees is the program's)."""
        return ["ip", "netns", "exec", self.host(name).netns]

    def namespaces(self) -> list[str]:
        return [self.router.netns, *(h.netns for h in self.hosts)]

    def to_json(self) -> dict[str, object]:
        return {"owner_pid": self.owner_pid, "router": _host_json(self.router),
                "hosts": [_host_json(h) for h in self.hosts]}

    @staticmethod
    def from_json(data: dict[str, object]) -> HostsPlan:
        hosts = data["hosts"]
        router = data["router"]
        owner = data["owner_pid"]
        if not isinstance(hosts, list) or not isinstance(router, dict) \
                or not isinstance(owner, int):
            raise ValueError("not a hosts plan")
        return HostsPlan(owner_pid=owner, router=Host(**router),
                         hosts=tuple(Host(**h) for h in hosts))


def _host_json(host: Host) -> dict[str, str]:
    return {"name": host.name, "netns": host.netns, "address": host.address, "port": host.port}


def robot_name(robot: int) -> str:
    return f"robot-{robot}"


def plan_hosts(n_robots: int, owner_pid: int) -> HostsPlan:
    """The router at the subnet's first address, then the coordinator, the sim and robot
    0..n-1 at the next ones."""
    names = [COORDINATOR, SIM, *(robot_name(i) for i in range(n_robots))]
    if len(names) + 1 > SUBNET.num_addresses - 2:
        raise ValueError(f"{n_robots} robots do not fit in {SUBNET}")
    base = int(SUBNET.network_address)
    prefix = f"{NETNS_PREFIX}{owner_pid}-"
    router = Host(ROUTER, prefix + ROUTER, str(ipaddress.IPv4Address(base + 1)))
    hosts = []
    for k, name in enumerate(names):
        port = f"to-{name}"
        assert len(port) <= IFNAMSIZ, port  # robot-<i> up to 99999 robots
        hosts.append(Host(name, prefix + name, str(ipaddress.IPv4Address(base + 2 + k)), port))
    return HostsPlan(owner_pid=owner_pid, router=router, hosts=tuple(hosts))


def setup_commands(plan: HostsPlan) -> list[list[str]]:
    """The ``ip`` commands that build the topology, in order (each host's veth is created
    with its ends already in their namespaces, so nothing ever appears in the caller's)."""
    r = plan.router.netns
    cidr = f"/{SUBNET.prefixlen}"
    out = [["ip", "netns", "add", ns] for ns in plan.namespaces()]
    out += [["ip", "-n", r, "link", "set", "lo", "up"],
            ["ip", "-n", r, "link", "add", BRIDGE, "type", "bridge"],
            ["ip", "-n", r, "addr", "add", plan.router.address + cidr, "dev", BRIDGE],
            ["ip", "-n", r, "link", "set", BRIDGE, "up"]]
    for host in plan.hosts:
        out += [["ip", "link", "add", HOST_IFACE, "netns", host.netns, "type", "veth",
                 "peer", "name", host.port, "netns", r],
                ["ip", "-n", r, "link", "set", host.port, "master", BRIDGE],
                ["ip", "-n", r, "link", "set", host.port, "up"],
                ["ip", "-n", host.netns, "link", "set", "lo", "up"],
                ["ip", "-n", host.netns, "addr", "add", host.address + cidr, "dev", HOST_IFACE],
                ["ip", "-n", host.netns, "link", "set", HOST_IFACE, "up"]]
    return out


def link_command(plan: HostsPlan, name: str, *, up: bool) -> list[str]:
    """Take ``name``'s link down (a partition) or bring it back."""
    return ["ip", "-n", plan.router.netns, "link", "set", plan.host(name).port,
            "up" if up else "down"]


def owner_of(netns: str) -> int | None:
    """The pid that made a namespace of this module's naming, else None."""
    match = _OWNED.match(netns)
    return int(match.group(1)) if match else None


def parse_netns_list(text: str) -> list[str]:
    """The names in ``ip netns list`` output (``name (id: 3)`` or just ``name`` per line)."""
    return [line.split()[0] for line in text.splitlines() if line.strip()]


# --------------------------------------------------------------------------- network faults


@dataclass(frozen=True, slots=True)
class Partition:
    """Robot ``robot``'s link goes down at ``at_s`` of run time (the sim's clock, step x dt)
    and comes back ``duration_s`` wall-clock seconds later."""

    robot: int
    at_s: float
    duration_s: float

    @property
    def spec(self) -> str:
        return f"{self.robot}@{self.at_s:g}:{self.duration_s:g}"


_PARTITION: Final = re.compile(r"^\s*(\d+)\s*@\s*([^:]+):(.+)$")


def _seconds(text: str, what: str, *, positive: bool) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{what} must be a number of seconds, not {text.strip()!r}") from None
    if not math.isfinite(value) or value < 0.0 or (positive and value == 0.0):
        raise ValueError(f"{what} must be a {'positive' if positive else 'non-negative'} "
                         f"number of seconds, not {text.strip()!r}")
    return value


def parse_partition(text: str, n_robots: int) -> Partition:
    """``ROBOT@T:DURATION``, e.g. ``2@3:1`` (robot 2, at 3 s, for 1 s); raises ValueError
    with the option's name."""
    match = _PARTITION.match(text)
    if match is None:
        raise ValueError(f"--partition {text!r}: expected ROBOT@T:DURATION, e.g. 2@3.0:1.0")
    robot = int(match.group(1))
    if robot >= n_robots:
        raise ValueError(f"--partition {text!r}: no robot {robot} (the scenario has "
                         f"{n_robots}: 0..{n_robots - 1})")
    return Partition(robot, _seconds(match.group(2), f"--partition {text!r}: T",
                                     positive=False),
                     _seconds(match.group(3), f"--partition {text!r}: DURATION",
                              positive=True))


def parse_router_restart(text: str) -> float:
    """``T``: the run time (s, the sim's clock) at which the router is killed and started
    again on the same address."""
    return _seconds(text, f"--router-restart {text!r}", positive=False)
