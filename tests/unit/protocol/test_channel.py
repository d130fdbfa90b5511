from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

from protocol.channel import ChannelModel, Link, parse_latency_spec
from protocol.scenario import (
    BurstDrops,
    FixedLatency,
    LinkFaults,
    LinkOverride,
    LognormalLatency,
    Network,
    UniformLatency,
    load_scenario,
)

N_SAMPLES = 20_000


def _net(drop: float = 0.0, latency: FixedLatency | UniformLatency | LognormalLatency | None = None,
         burst: BurstDrops | None = None, links: list[LinkOverride] | None = None) -> Network:
    faults = LinkFaults(latency=latency or FixedLatency(), drop_probability=drop, burst=burst)
    return Network(all_links=faults, links=links or [])


def _fates(link: Link, n: int) -> list[float | None]:
    return [link.transmit() for _ in range(n)]


def _drops(fates: list[float | None]) -> np.ndarray:
    return np.array([f is None for f in fates])


LOSSY = _net(drop=0.3, latency=UniformLatency(low_ms=1, high_ms=30))


# --------------------------------------------------------------------------- reproducibility


def test_same_seed_same_fates() -> None:
    a = ChannelModel(LOSSY, seed=5).link("robot/1", "robot/2")
    b = ChannelModel(LOSSY, seed=5).link("robot/1", "robot/2")
    assert _fates(a, 1000) == _fates(b, 1000)


def test_other_seed_other_fates() -> None:
    a = ChannelModel(LOSSY, seed=5).link("robot/1", "robot/2")
    b = ChannelModel(LOSSY, seed=6).link("robot/1", "robot/2")
    assert _fates(a, 200) != _fates(b, 200)


def test_negative_seed_is_accepted_and_distinct() -> None:
    a = ChannelModel(LOSSY, seed=-5).link("robot/9", "robot/0")
    b = ChannelModel(LOSSY, seed=5).link("robot/9", "robot/0")
    assert _fates(a, 200) != _fates(b, 200)


def test_links_are_independent_of_use_of_other_links() -> None:
    alone = ChannelModel(LOSSY, seed=1)
    busy = ChannelModel(LOSSY, seed=1)
    expected = _fates(alone.link("robot/0", "coordinator"), 500)
    got = []
    for _ in range(500):
        busy.link("robot/9", "robot/0").transmit()  # interleaved traffic on other links
        busy.link("robot/1", "coordinator").transmit()
        got.append(busy.link("robot/0", "coordinator").transmit())
    assert got == expected


def test_each_direction_and_pair_has_its_own_stream() -> None:
    model = ChannelModel(LOSSY, seed=1)
    pairs = [("robot/1", "robot/2"), ("robot/2", "robot/1"), ("robot/1", "robot/3"),
             ("sim", "robot/1")]
    seqs = [tuple(_fates(model.link(s, d), 100)) for s, d in pairs]
    assert len(set(seqs)) == len(seqs)


def test_endpoint_names_do_not_collide_in_the_seed() -> None:
    names = ["sim", "coordinator"] + [f"robot/{i}" for i in range(200)]
    assert len({zlib.crc32(n.encode()) for n in names}) == len(names)


_CHILD = """
import json, sys
from protocol.scenario import Network, LinkFaults, UniformLatency
from protocol.channel import ChannelModel
net = Network(all_links=LinkFaults(latency=UniformLatency(low_ms=1, high_ms=30),
                                   drop_probability=0.3))
link = ChannelModel(net, seed=5).link("robot/1", "robot/2")
print(json.dumps([link.transmit() for _ in range(200)]))
"""


def test_fates_are_the_same_in_another_process() -> None:
    # A different PYTHONHASHSEED changes str hashes; the fates must not change.
    env = dict(os.environ, PYTHONHASHSEED="12345")
    out = subprocess.run([sys.executable, "-c", _CHILD], env=env, check=True,
                         capture_output=True, text=True).stdout
    here = _fates(ChannelModel(LOSSY, seed=5).link("robot/1", "robot/2"), 200)
    assert json.loads(out) == here


# --------------------------------------------------------------------------- drops


def test_empirical_drop_rate() -> None:
    p = 0.2
    link = ChannelModel(_net(drop=p), seed=42).link("robot/3", "robot/4")
    rate = _drops(_fates(link, N_SAMPLES)).mean()
    assert abs(rate - p) < 4 * math.sqrt(p * (1 - p) / N_SAMPLES)
    assert link.sent == N_SAMPLES
    assert link.dropped == round(rate * N_SAMPLES)


def test_drop_probability_extremes() -> None:
    never = ChannelModel(_net(drop=0.0), seed=1).link("robot/9", "robot/0")
    always = ChannelModel(_net(drop=1.0), seed=1).link("robot/9", "robot/0")
    assert all(f is not None for f in _fates(never, 2000))
    assert all(f is None for f in _fates(always, 2000))
    assert (never.dropped, always.dropped) == (0, 2000)


def test_more_drop_probability_only_adds_drops() -> None:
    low = _drops(_fates(ChannelModel(_net(drop=0.1), seed=3).link("robot/9", "robot/1"), 5000))
    high = _drops(_fates(ChannelModel(_net(drop=0.2), seed=3).link("robot/9", "robot/1"), 5000))
    assert np.all(high[low])
    assert high.sum() > low.sum()


def test_gilbert_elliott_bursts() -> None:
    p_enter, p_exit = 0.05, 0.25
    burst = BurstDrops(p_enter=p_enter, p_exit=p_exit, drop_probability=1.0)
    link = ChannelModel(_net(burst=burst), seed=11).link("robot/0", "robot/1")
    drops = _drops(_fates(link, N_SAMPLES))
    # Stationary share of the bad state, and mean burst length 1/p_exit.
    assert abs(drops.mean() - p_enter / (p_enter + p_exit)) < 0.02
    edges = np.flatnonzero(np.diff(np.concatenate([[0], drops.astype(int), [0]])))
    run_lengths = edges[1::2] - edges[::2]
    assert abs(run_lengths.mean() - 1 / p_exit) < 0.4
    # Independent drops at the same rate would make bursts of mean length ~1.2.
    assert run_lengths.mean() > 3.0


def test_burst_and_bernoulli_drops_add_up() -> None:
    burst = BurstDrops(p_enter=0.05, p_exit=0.25, drop_probability=0.5)
    link = ChannelModel(_net(drop=0.1, burst=burst), seed=2).link("robot/9", "robot/2")
    rate = _drops(_fates(link, N_SAMPLES)).mean()
    bad = 0.05 / 0.30
    expected = 1 - (1 - 0.1) * (1 - bad * 0.5)
    assert abs(rate - expected) < 0.02


# --------------------------------------------------------------------------- latency


def test_fixed_latency_is_in_seconds() -> None:
    link = ChannelModel(_net(latency=FixedLatency(ms=10)), seed=0).link("robot/9", "robot/0")
    assert _fates(link, 10) == [0.010] * 10


def test_uniform_latency_range_and_mean() -> None:
    link = ChannelModel(_net(latency=UniformLatency(low_ms=5, high_ms=20)), seed=0).link(
        "robot/0", "robot/1")
    lat = np.array(_fates(link, N_SAMPLES), dtype=float)
    assert lat.min() >= 0.005 and lat.max() <= 0.020
    assert abs(lat.mean() - 0.0125) < 0.0002
    assert lat.max() - lat.min() > 0.0145  # spans the range


def test_lognormal_latency_median_and_spread() -> None:
    link = ChannelModel(_net(latency=LognormalLatency(median_ms=10, sigma=0.5)), seed=0).link(
        "robot/0", "robot/1")
    lat = np.array(_fates(link, N_SAMPLES), dtype=float)
    assert np.all(lat > 0)
    assert abs(np.median(lat) - 0.010) < 0.0003
    assert abs(np.std(np.log(lat)) - 0.5) < 0.02
    assert lat.max() > 0.04  # heavy right tail: beyond median * e^(2.7 sigma)


def test_latency_draws_do_not_depend_on_drops() -> None:
    lat = UniformLatency(low_ms=1, high_ms=9)
    clean = _fates(ChannelModel(_net(latency=lat), seed=4).link("robot/9", "robot/0"), 3000)
    lossy = _fates(ChannelModel(_net(drop=0.4, latency=lat), seed=4).link("robot/9", "robot/0"),
                   3000)
    assert all(b is None or a == b for a, b in zip(clean, lossy, strict=True))


# --------------------------------------------------------------------------- overrides


def test_overrides_last_match_wins() -> None:
    robots_to_coord = LinkOverride(src="robot/*", dst="coordinator", drop_probability=0.1)
    robot2_out = LinkOverride(src="robot/2", dst="*", drop_probability=0.2)
    to_robot5 = LinkOverride(src="*", dst="robot/5", drop_probability=0.3)
    model = ChannelModel(_net(drop=0.05, links=[robots_to_coord, robot2_out, to_robot5]),
                         seed=0)
    assert model.faults_for("robot/1", "coordinator") == robots_to_coord
    assert model.faults_for("robot/2", "coordinator") == robot2_out  # both match: the later
    assert model.faults_for("robot/2", "robot/4") == robot2_out
    assert model.faults_for("robot/2", "robot/5") == to_robot5
    assert model.faults_for("robot/3", "robot/1").drop_probability == 0.05  # all_links
    assert model.faults_for("robot/12", "robot/1").drop_probability == 0.05  # not robot/1*
    reordered = ChannelModel(_net(drop=0.05, links=[robot2_out, robots_to_coord]), seed=0)
    assert reordered.faults_for("robot/2", "coordinator") == robots_to_coord


@pytest.mark.parametrize(("src", "dst", "field"), [("robot/*", "sim", "actuator"),
                                                   ("robot/3", "sim", "actuator"),
                                                   ("sim", "robot/*", "sensor"),
                                                   ("sim", "robot/0", "sensor")])
def test_an_override_that_could_only_touch_a_robots_own_link_is_refused(
        src: str, dst: str, field: str) -> None:
    """It would be ignored (those links are ``network.sensor``'s and ``network.actuator``'s):
    the scenario is refused, naming the field to use instead."""
    with pytest.raises(ValueError, match=rf"network\.links\[1\].*network\.{field}"):
        ChannelModel(_net(links=[LinkOverride(src="*", dst="*"),
                                 LinkOverride(src=src, dst=dst)]), seed=0)


def test_an_override_replaces_all_links_as_a_whole() -> None:
    override = LinkOverride(src="robot/3", dst="*", drop_probability=0.5)
    model = ChannelModel(_net(latency=FixedLatency(ms=7), links=[override]), seed=0)
    assert model.faults_for("robot/3", "robot/0").latency == FixedLatency(ms=0)
    assert model.faults_for("robot/0", "coordinator").latency == FixedLatency(ms=7)


def test_a_sensor_link_has_the_sensor_faults_alone() -> None:
    """A robot's own sensor (``sim -> robot/<i>``) is no network link: neither all_links nor
    an override that matches it touches it; ``network.sensor`` does."""
    everywhere = LinkOverride(src="*", dst="*", drop_probability=0.5)
    net = _net(drop=0.3, latency=FixedLatency(ms=7), links=[everywhere])
    model = ChannelModel(net, seed=0)
    assert model.faults_for("sim", "robot/2") == LinkFaults()
    assert model.faults_for("robot/2", "robot/0") == everywhere
    assert model.is_perfect is False
    sensing = net.model_copy(update={"sensor": LinkFaults(drop_probability=0.2)})
    assert ChannelModel(sensing, seed=0).faults_for("sim", "robot/0").drop_probability == 0.2
    clean = ChannelModel(_net(), seed=0)
    assert clean.is_perfect
    lossy_sensor = _net().model_copy(update={"sensor": LinkFaults(drop_probability=0.1)})
    assert not ChannelModel(lossy_sensor, seed=0).is_perfect
    kept = ChannelModel(lossy_sensor, seed=0).with_overrides(drop_probability=0.4)
    assert kept.faults_for("sim", "robot/1").drop_probability == 0.1  # CLI faults: network


def test_an_actuator_link_has_the_actuator_faults_alone() -> None:
    """A robot's control to its own body (``robot/<i> -> sim``) is no network link either:
    ``network.actuator`` alone faults it, and a CLI fault (the network's) leaves it alone."""
    everywhere = LinkOverride(src="*", dst="*", drop_probability=0.5)
    net = _net(drop=0.3, latency=FixedLatency(ms=7), links=[everywhere])
    assert ChannelModel(net, seed=0).faults_for("robot/2", "sim") == LinkFaults()
    assert ChannelModel(net, seed=0).faults_for("robot/2", "robot/0") == everywhere
    lossy = _net().model_copy(update={"actuator": LinkFaults(drop_probability=0.1)})
    assert ChannelModel(lossy, seed=0).faults_for("robot/0", "sim").drop_probability == 0.1
    assert not ChannelModel(lossy, seed=0).is_perfect
    kept = ChannelModel(lossy, seed=0).with_overrides(drop_probability=0.4,
                                                      latency=FixedLatency(ms=20))
    assert kept.faults_for("robot/1", "sim") == LinkFaults(drop_probability=0.1)


def test_link_is_cached_and_uses_its_faults() -> None:
    override = LinkOverride(src="robot/3", dst="robot/1", drop_probability=1.0)
    model = ChannelModel(_net(links=[override]), seed=0)
    link = model.link("robot/3", "robot/1")
    assert model.link("robot/3", "robot/1") is link
    assert link.faults == override
    assert link.transmit() is None
    assert model.link("robot/3", "robot/0").transmit() == 0.0
    used = [(x.src, x.dst) for x in model.active_links()]
    assert used == [("robot/3", "robot/1"), ("robot/3", "robot/0")]


@pytest.mark.parametrize(
    "pattern", ["robot", "robot/", "robot/x", "robot/01", "robots/*", "agent/1"]
)
def test_bad_override_patterns_are_refused(pattern: str) -> None:
    with pytest.raises(ValueError, match=r"network\.links\[0\]\.src"):
        ChannelModel(_net(links=[LinkOverride(src=pattern)]), seed=0)


@pytest.mark.parametrize("endpoint", ["*", "robot/*", "robot/-1", "", "Sim"])
def test_bad_endpoints_are_refused(endpoint: str) -> None:
    model = ChannelModel(_net(), seed=0)
    with pytest.raises(ValueError, match="endpoint"):
        model.link(endpoint, "sim")
    with pytest.raises(ValueError, match="endpoint"):
        model.link("sim", endpoint)


@pytest.mark.parametrize(
    "path", sorted((Path(__file__).parents[3] / "scenarios").glob("*.toml")), ids=lambda p: p.stem
)
def test_shipped_scenario_networks_build(path: Path) -> None:
    sc = load_scenario(path)
    model = ChannelModel(sc.network, sc.seed)
    last = f"robot/{sc.n_robots - 1}"
    for src, dst in [("sim", "robot/0"), ("robot/0", "sim"), ("robot/0", last)]:
        assert model.link(src, dst).faults in [sc.network.all_links, *sc.network.links]


def test_is_perfect() -> None:
    assert ChannelModel(Network(), seed=0).is_perfect
    assert ChannelModel(_net(latency=UniformLatency(low_ms=0, high_ms=0)), seed=0).is_perfect
    assert ChannelModel(_net(burst=BurstDrops(p_enter=0.0, p_exit=1.0)), seed=0).is_perfect
    assert not ChannelModel(_net(drop=0.01), seed=0).is_perfect
    assert not ChannelModel(_net(latency=FixedLatency(ms=1)), seed=0).is_perfect
    assert not ChannelModel(_net(latency=LognormalLatency(median_ms=1)), seed=0).is_perfect
    assert not ChannelModel(_net(burst=BurstDrops(p_enter=0.1, p_exit=0.5)), seed=0).is_perfect
    lossy_override = [LinkOverride(src="sim", drop_probability=0.5)]
    assert not ChannelModel(_net(links=lossy_override), seed=0).is_perfect
    assert ChannelModel(_net(), seed=0).link("sim", "robot/0").is_perfect


def test_with_overrides_applies_to_all_links_and_every_override() -> None:
    burst = BurstDrops(p_enter=0.1, p_exit=0.5)
    links = [LinkOverride(src="sim", drop_probability=0.5, latency=FixedLatency(ms=3), burst=burst),
             LinkOverride(dst="robot/*", drop_probability=0.7)]
    model = ChannelModel(_net(drop=0.1, links=links), seed=9)
    model.link("sim", "robot/0").transmit()
    lat = UniformLatency(low_ms=2, high_ms=4)
    new = model.with_overrides(drop_probability=0.25, latency=lat)
    assert new.seed == 9
    assert new.network.all_links.drop_probability == 0.25
    assert new.network.all_links.latency == lat
    for o, old in zip(new.network.links, links, strict=True):
        assert (o.drop_probability, o.latency) == (0.25, lat)
        assert (o.src, o.dst, o.burst) == (old.src, old.dst, old.burst)  # kept
    assert new.active_links() == []  # fresh counters and streams
    assert model.network.all_links.drop_probability == 0.1  # the original is unchanged


def test_with_overrides_one_value_keeps_the_other() -> None:
    model = ChannelModel(_net(drop=0.1, latency=FixedLatency(ms=5)), seed=0)
    only_drop = model.with_overrides(drop_probability=0.0)
    assert only_drop.network.all_links.latency == FixedLatency(ms=5)
    only_latency = model.with_overrides(latency=FixedLatency(ms=0))
    assert only_latency.network.all_links.drop_probability == 0.1
    assert model.with_overrides(0.0, FixedLatency(ms=0)).is_perfect
    assert model.with_overrides().network == model.network


def test_with_overrides_rejects_a_bad_probability() -> None:
    with pytest.raises(ValueError, match="override"):
        ChannelModel(Network(), seed=0).with_overrides(drop_probability=1.5)


# --------------------------------------------------------------------------- latency specs


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("10", FixedLatency(ms=10)),
        (" 2.5 ", FixedLatency(ms=2.5)),
        ("0", FixedLatency(ms=0)),
        ("1e-3", FixedLatency(ms=0.001)),
        ("5-20", UniformLatency(low_ms=5, high_ms=20)),
        ("0.5-0.5", UniformLatency(low_ms=0.5, high_ms=0.5)),
        ("1e-3-5", UniformLatency(low_ms=0.001, high_ms=5)),
        ("lognormal:10:0.5", LognormalLatency(median_ms=10, sigma=0.5)),
    ],
)
def test_parse_latency_spec(spec: str, expected: object) -> None:
    assert parse_latency_spec(spec) == expected


@pytest.mark.parametrize(
    ("spec", "needle"),
    [
        ("", "use '<ms>'"),
        ("fast", "use '<ms>'"),
        ("10ms", "use '<ms>'"),
        ("5-", "use '<ms>'"),
        ("5-20-30", "use '<ms>'"),
        ("lognormal:10", "use '<ms>'"),
        ("lognormal:a:b", "use '<ms>'"),
        ("nan", "not a finite number"),
        ("inf", "not a finite number"),
        ("-5", "greater than or equal to 0"),
        ("-5-10", "low_ms"),
        ("20-5", "high_ms must be >= low_ms"),
        ("lognormal:0:0.5", "median_ms"),
        ("lognormal:10:0", "sigma"),
    ],
)
def test_parse_latency_spec_errors(spec: str, needle: str) -> None:
    with pytest.raises(ValueError, match="latency") as info:
        parse_latency_spec(spec)
    assert needle in str(info.value)
    assert repr(spec) in str(info.value)
