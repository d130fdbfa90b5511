"""Seeded link fault model: latency and drops per directed link, pure (no IO, no clock).

Endpoints are ``"sim"``, ``"coordinator"`` and ``"robot/<i>"``. A link's faults are
``network.all_links`` unless an override in ``network.links`` matches the link; override
patterns are an exact endpoint, ``*`` or ``robot/*``, and the last matching override wins
(as a whole: fields it does not set take the ``LinkFaults`` defaults, not ``all_links``).
A robot's own links to its body are not part of the network: the sensor links ``sim ->
robot/<i>`` (its own state) have the faults of ``network.sensor`` alone and the actuator links
``robot/<i> -> sim`` (its control) those of ``network.actuator`` alone, both reliable by
default.

Every link draws from its own random streams, seeded from ``(seed, src, dst)`` with
``zlib.crc32`` of the endpoint names (Python's ``hash()`` of a str is salted per process), so a
link's fault sequence is the same in every process and does not depend on how often other
links were used. Drops, burst state and latency use separate streams and are drawn for every
message, so, for one seed, raising ``drop_probability`` only adds drops (the messages dropped
at p = 0.1 are also dropped at p = 0.2) and leaves the latency sequence alone.
"""

from __future__ import annotations

import math
import re
import zlib
from typing import Final

import numpy as np
from pydantic import ValidationError

from protocol.scenario import (
    BurstDrops,
    FixedLatency,
    LatencyKind,
    LinkFaults,
    LinkOverride,
    LognormalLatency,
    Network,
    UniformLatency,
)

_ENDPOINT: Final = re.compile(r"^(sim|coordinator|robot/(0|[1-9][0-9]*))$")
_PATTERN: Final = re.compile(r"^(\*|sim|coordinator|robot/\*|robot/(0|[1-9][0-9]*))$")
# Keeps these streams apart from other uses. The bytes name the module where the model first
# lived: changing them would change every seeded fault pattern.
_DOMAIN: Final = zlib.crc32(b"safeform.sim.channel")


def check_endpoint(name: str) -> str:
    """Validate a link endpoint name: ``sim``, ``coordinator`` or ``robot/<i>``."""
    if not _ENDPOINT.match(name):
        raise ValueError(f"link endpoint {name!r} must be 'sim', 'coordinator' or 'robot/<i>'")
    return name


def pattern_matches(pattern: str, endpoint: str) -> bool:
    """Whether an override pattern (exact, ``*`` or ``robot/*``) matches ``endpoint``."""
    if pattern == "*":
        return True
    if pattern == "robot/*":
        return endpoint.startswith("robot/")
    return pattern == endpoint


def _latency_is_zero(latency: FixedLatency | UniformLatency | LognormalLatency) -> bool:
    if isinstance(latency, FixedLatency):
        return latency.ms == 0.0
    if isinstance(latency, UniformLatency):
        return latency.high_ms == 0.0
    return False  # lognormal: median_ms > 0 by validation


def _burst_drops(burst: BurstDrops | None) -> bool:
    return burst is not None and burst.p_enter > 0.0 and burst.drop_probability > 0.0


# Lock-step over a perfect channel is deterministic: the run must equal the in-memory runner
# bit for bit, so no robot may cut its ADMM short because the machine is busy (a 2-core box
# at load 14 took more than the scenario's 1 s step deadline for one step). There, the agents'
# round timeout and step deadline, and the sim's wait for controls, use this bound instead.
# It only guards against a stalled process that is still alive; crashed and hung ones are
# dropped by their liveliness token and the 1 s lease long before it.
DETERMINISTIC_STEP_DEADLINE_S = 30.0


def is_deterministic(mode: str, channel: ChannelModel) -> bool:
    """Whether a run in ``mode`` over ``channel`` must reproduce the in-memory runner."""
    return mode == "lockstep" and channel.is_perfect


def faults_are_perfect(faults: LinkFaults) -> bool:
    """No latency and no drops at all."""
    return (
        _latency_is_zero(faults.latency)
        and faults.drop_probability == 0.0
        and not _burst_drops(faults.burst)
    )


class Link:
    """One directed link ``src -> dst`` with its own random streams and counters."""

    def __init__(self, src: str, dst: str, faults: LinkFaults, seed: int) -> None:
        self.src = src
        self.dst = dst
        self.faults = faults
        self.sent = 0
        self.dropped = 0
        self.in_burst = False  # Gilbert-Elliott state; every link starts in the good state
        # SeedSequence entropy must be non-negative: carry the sign of the seed separately.
        root = np.random.SeedSequence(
            [_DOMAIN, abs(seed), int(seed < 0), zlib.crc32(src.encode()), zlib.crc32(dst.encode())]
        )
        drop_ss, burst_ss, latency_ss = root.spawn(3)
        self._drop_rng = np.random.default_rng(drop_ss)
        self._burst_rng = np.random.default_rng(burst_ss)
        self._latency_rng = np.random.default_rng(latency_ss)
        # A fault-free link (the benchmark's and lock-step's case) needs no draws: its fate is
        # always "delivered now". Skipping them saves three numpy calls on every message; the
        # streams of links that do have faults are untouched.
        self._trivial = faults.burst is None and faults_are_perfect(faults)

    @property
    def is_perfect(self) -> bool:
        return faults_are_perfect(self.faults)

    def transmit(self) -> float | None:
        """Fate of the next message: its latency in seconds, or None if it is dropped."""
        self.sent += 1
        if self._trivial:
            return 0.0
        faults = self.faults
        lost = False
        burst = faults.burst
        if burst is not None:
            # The channel state moves first, then the message sees the state it is in.
            u_state, u_loss = self._burst_rng.random(2)
            if self.in_burst:
                self.in_burst = not u_state < burst.p_exit
            else:
                self.in_burst = bool(u_state < burst.p_enter)
            lost = self.in_burst and bool(u_loss < burst.drop_probability)
        # Always drawn, even at p = 0, so the streams stay aligned across settings.
        lost = bool(self._drop_rng.random() < faults.drop_probability) or lost
        latency_s = self._sample_latency_s()
        if lost:
            self.dropped += 1
            return None
        return latency_s

    def _sample_latency_s(self) -> float:
        lat = self.faults.latency
        if isinstance(lat, FixedLatency):
            return lat.ms / 1000.0
        if isinstance(lat, UniformLatency):
            return float(self._latency_rng.uniform(lat.low_ms, lat.high_ms)) / 1000.0
        return float(self._latency_rng.lognormal(math.log(lat.median_ms), lat.sigma)) / 1000.0


def _own_link(src: str, dst: str) -> str | None:
    """``"sensor"`` or ``"actuator"`` when an override's patterns match nothing but robots'
    own sensor (``sim -> robot/<i>``) or actuator (``robot/<i> -> sim``) links, else None."""
    if src == "sim" and dst.startswith("robot/"):
        return "sensor"
    if dst == "sim" and src.startswith("robot/"):
        return "actuator"
    return None


class ChannelModel:
    """All links of a run, created on first use from the scenario's ``Network`` and seed."""

    def __init__(self, network: Network, seed: int) -> None:
        for k, override in enumerate(network.links):
            for field in ("src", "dst"):
                pattern = getattr(override, field)
                if not _PATTERN.match(pattern):
                    raise ValueError(
                        f"network.links[{k}].{field} = {pattern!r}: use 'sim', 'coordinator', "
                        "'robot/<i>', 'robot/*' or '*'"
                    )
            own = _own_link(override.src, override.dst)
            if own is not None:
                raise ValueError(
                    f"network.links[{k}] ({override.src} -> {override.dst}) matches only "
                    f"robots' own {own} links, which the network faults never touch: set "
                    f"network.{own} instead")
        self.network = network
        self.seed = seed
        self._links: dict[tuple[str, str], Link] = {}

    def faults_for(self, src: str, dst: str) -> LinkFaults:
        """The faults configured for ``src -> dst``: a robot's sensor or actuator link its own
        (``network.sensor``, ``network.actuator``), any other the last matching override, else
        all_links."""
        check_endpoint(src)
        check_endpoint(dst)
        own = _own_link(src, dst)
        if own is not None:
            return self.network.sensor if own == "sensor" else self.network.actuator
        chosen: LinkFaults = self.network.all_links
        for override in self.network.links:
            if pattern_matches(override.src, src) and pattern_matches(override.dst, dst):
                chosen = override
        return chosen

    def link(self, src: str, dst: str) -> Link:
        found = self._links.get((src, dst))
        if found is None:
            found = Link(src, dst, self.faults_for(src, dst), self.seed)
            self._links[(src, dst)] = found
        return found

    def active_links(self) -> list[Link]:
        """The links used so far, in order of first use (for counters in a run summary)."""
        return list(self._links.values())

    @property
    def is_perfect(self) -> bool:
        """True when no link anywhere can delay or drop a message."""
        return faults_are_perfect(self.network.all_links) and all(
            faults_are_perfect(o) for o in self.network.links
        ) and faults_are_perfect(self.network.sensor) \
            and faults_are_perfect(self.network.actuator)

    def with_overrides(
        self,
        drop_probability: float | None = None,
        latency: LatencyKind | None = None,
    ) -> ChannelModel:
        """A fresh model (new streams, zero counters) whose ``all_links`` and every override use
        ``drop_probability`` and/or ``latency`` where given (CLI flags beat the scenario).
        Burst settings are kept. Raises ValueError for a probability outside [0, 1]."""
        update: dict[str, object] = {}
        if drop_probability is not None:
            update["drop_probability"] = drop_probability
        if latency is not None:
            update["latency"] = latency.model_dump()
        if not update:
            return ChannelModel(self.network, self.seed)
        try:
            all_links = LinkFaults.model_validate(self.network.all_links.model_dump() | update)
            links = [LinkOverride.model_validate(o.model_dump() | update)
                     for o in self.network.links]
        except ValidationError as err:
            raise ValueError(f"invalid channel override: {err.errors()[0]['msg']}") from None
        return ChannelModel(Network(all_links=all_links, links=links,
                                    sensor=self.network.sensor,
                                    actuator=self.network.actuator), self.seed)


def parse_latency_spec(spec: str) -> FixedLatency | UniformLatency | LognormalLatency:
    """A latency from a CLI string, in milliseconds: ``"10"`` (fixed), ``"5-20"`` (uniform
    between 5 and 20), ``"lognormal:10:0.5"`` (lognormal, median 10, log-sigma 0.5)."""
    text = spec.strip()
    usage = (
        f"latency {spec!r}: use '<ms>' (fixed), '<low_ms>-<high_ms>' (uniform) or "
        "'lognormal:<median_ms>:<sigma>'"
    )

    def number(part: str) -> float:
        try:
            value = float(part)
        except ValueError:
            raise ValueError(usage) from None
        if not math.isfinite(value):
            raise ValueError(f"{usage}; {part!r} is not a finite number")
        return value

    try:
        if text.startswith("lognormal:"):
            parts = text.split(":")
            if len(parts) != 3:
                raise ValueError(usage)
            return LognormalLatency(median_ms=number(parts[1]), sigma=number(parts[2]))
        if _is_float(text):  # before the range form: "1e-3" contains a '-'
            return FixedLatency(ms=number(text))
        # The '-' that splits a range is the one with a number on both sides ("1e-3-5").
        splits = [(text[:k], text[k + 1:]) for k, ch in enumerate(text) if ch == "-"]
        ranges = [(lo, hi) for lo, hi in splits if _is_float(lo) and _is_float(hi)]
        if len(ranges) != 1:
            raise ValueError(usage)
        low, high = ranges[0]
        return UniformLatency(low_ms=number(low), high_ms=number(high))
    except ValidationError as err:
        first = err.errors()[0]
        where = "".join(f"{x}: " for x in first["loc"])
        raise ValueError(f"latency {spec!r}: {where}{first['msg']}") from None


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True
