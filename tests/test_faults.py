"""Network fault model, fault specs, in-process network and the live delayed delivery.

Statistical checks compare realised counts with the configuration using 5-sigma binomial bounds,
so a correct model fails them with probability well under 1e-5 per check; the seeds are fixed, so
the outcome is also reproducible.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
from pathlib import Path
from statistics import NormalDist

import msgpack
import pytest

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib

from transport.delivery import DeliveryQueue
from transport.fault_spec import (
    FaultSpecError,
    fault_change_from_cli,
    faults_from_cli,
    load_fault_plan,
    parse_burst,
    parse_duration,
    parse_fault_change,
    parse_probability,
    plan_from_dict,
)
from transport.faults import (
    FaultChange,
    FaultPlan,
    GilbertElliott,
    LinkFaults,
    Partition,
)
from transport.link_model import LinkModel

AGENTS = {1, 2, 3, 4}
LINE4 = [(1, 2), (2, 3), (3, 4)]
EDGES = {frozenset(e) for e in LINE4}
TS = 0.002

DESIGN_EXAMPLE = """\
[default]            # every directed link
delay = "5ms"
jitter = "2ms"
distribution = "uniform"
drop = 0.05
[[link]]
from = 1
to = 2
drop = 0.5
[[link]]
between = [2, 3]
burst = { p = 0.01, r = 0.3 }
[[partition]]
at = "10s"
until = "15s"
cut = [[2, 3]]
"""


def model(faults: LinkFaults, seed: int = 1, src: int = 1, dst: int = 2) -> LinkModel:
    return LinkModel(FaultPlan(default=faults, seed=seed), src, dst)


def run(link: LinkModel, n: int, dt: float = TS) -> list[list[float]]:
    return [link.transmit(k * dt) for k in range(n)]


def within_binomial(count: int, n: int, p: float, sigmas: float = 5.0) -> bool:
    return abs(count - n * p) <= sigmas * math.sqrt(n * p * (1 - p)) + 1


def digest(results: list[list[float]]) -> str:
    text = ";".join(",".join(f"{t:.9f}" for t in r) for r in results)
    return hashlib.sha256(text.encode()).hexdigest()


GOLDEN_FAULTS = LinkFaults(
    delay=0.01, jitter=0.002, distribution="normal", drop=0.1,
    burst=GilbertElliott(p=0.05, r=0.3), duplicate=0.05, reorder=True,
)


# --- durations, probabilities, bursts --------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "seconds"),
    [("5ms", 0.005), ("2.5s", 2.5), ("300us", 300e-6), ("300µs", 300e-6), ("1m", 60.0),
     ("0", 0.0), (3, 3.0), (0.25, 0.25), ("1.5", 1.5), (" 10 ms ", 0.01), ("2h", 7200.0),
     ("1e-3s", 1e-3)],
)
def test_duration_parses(text: object, seconds: float) -> None:
    assert parse_duration(text) == pytest.approx(seconds)


@pytest.mark.parametrize(
    ("value", "message"),
    [("-5ms", "negative duration"), (-1, "negative duration"), (float("nan"), "not a number"),
     ("5 parsecs", "unknown unit 'parsecs'"), ("fast", "malformed duration"),
     ("5m s", "malformed duration"), (True, "expected a duration"), ([5], "expected a duration"),
     (float("inf"), "infinite duration"), ("nan", "malformed duration")],
)
def test_duration_rejects(value: object, message: str) -> None:
    with pytest.raises(FaultSpecError, match=message):
        parse_duration(value, "delay")


def test_probability_parses_and_rejects() -> None:
    assert parse_probability(0.3) == 0.3
    assert parse_probability("5%") == pytest.approx(0.05)
    assert parse_probability("1") == 1.0
    for bad, message in [(1.5, "outside"), (-0.1, "outside"), ("lots", "expected"),
                         (float("nan"), "expected"), (True, "expected"), ("150%", "outside")]:
        with pytest.raises(FaultSpecError, match=message):
            parse_probability(bad, "drop")


def test_burst_forms_and_netem_defaults() -> None:
    assert parse_burst({"p": 0.01, "r": 0.3}) == GilbertElliott(0.01, 0.3, 1.0, 0.0)
    assert parse_burst("0.01,0.3") == GilbertElliott(0.01, 0.3)
    assert parse_burst("0.01,0.3,0.8,0.02") == GilbertElliott(0.01, 0.3, 0.8, 0.02)
    assert parse_burst({"p": 0.2}) == GilbertElliott(0.2, 0.8)  # netem: r = 1 - p
    assert parse_burst(False) is None
    with pytest.raises(FaultSpecError, match="'1-h'"):
        parse_burst({"p": 0.1, "h": 0.5})
    with pytest.raises(FaultSpecError, match="missing 'p'"):
        parse_burst({"r": 0.1})
    with pytest.raises(FaultSpecError, match=r"burst r: probability '2' is outside"):
        parse_burst("0.1,2")


# --- realised statistics ---------------------------------------------------------------------


def test_bernoulli_loss_rate() -> None:
    n, p = 20_000, 0.1
    link = model(LinkFaults(drop=p))
    results = run(link, n)
    lost = sum(1 for r in results if not r)
    assert within_binomial(lost, n, p)
    stats = link.stats()
    assert stats.sent == n
    assert stats.dropped == lost == stats.dropped_by["bernoulli"]
    assert stats.delivered == n - lost


def _quantile_bounds(q: float, n: int, quantile) -> tuple[float, float]:
    # The nearest-rank q-quantile of n samples lies between the true quantiles at q -/+ 5 sigma
    # of the binomial rank; the histogram adds ±0.6% relative.
    d = 5 * math.sqrt(q * (1 - q) / n)
    return quantile(q - d) * (1 - 0.006), quantile(min(q + d, 0.9999)) * (1 + 0.006)


@pytest.mark.parametrize(
    ("distribution", "standard_quantile"),
    [
        ("uniform", lambda q: 2 * q - 1),
        ("normal", lambda q: NormalDist().inv_cdf(q)),
        ("pareto", lambda q: (4 / 3) * ((1 - q) ** (-1 / 3) - 1.5)),
    ],
)
def test_delay_percentiles_match_distribution(distribution: str, standard_quantile) -> None:
    n, delay, jitter = 20_000, 0.010, 0.002
    link = model(LinkFaults(delay=delay, jitter=jitter, distribution=distribution, reorder=True))
    results = run(link, n)
    assert all(len(r) == 1 and r[0] >= k * TS for k, r in enumerate(results))
    stats = link.stats()

    def quantile(q: float) -> float:
        return delay + jitter * standard_quantile(q)

    for q, got in [(0.50, stats.delay_p50), (0.95, stats.delay_p95), (0.99, stats.delay_p99)]:
        lo, hi = _quantile_bounds(q, n, quantile)
        assert lo <= got <= hi, (distribution, q, lo, got, hi)


def test_delay_clipped_at_zero() -> None:
    n = 20_000
    link = model(LinkFaults(delay=0.001, jitter=0.002, reorder=True))
    results = run(link, n)
    delays = [r[0] - k * TS for k, r in enumerate(results)]
    assert min(delays) == 0.0
    # uniform in [-1 ms, 3 ms] clipped: P(0) = 1/4
    assert within_binomial(sum(1 for d in delays if d == 0.0), n, 0.25)
    assert link.stats().delay_p50 == pytest.approx(0.001, rel=0.05)


def _bursts(results: list[list[float]]) -> list[int]:
    runs, current = [], 0
    for r in results:
        if not r:
            current += 1
        elif current:
            runs.append(current)
            current = 0
    return runs


def test_gilbert_elliott_burst_length_and_stationary_loss() -> None:
    n, p, r = 100_000, 0.05, 0.3
    link = model(LinkFaults(burst=GilbertElliott(p=p, r=r)))
    results = run(link, n)
    lost = sum(1 for x in results if not x)
    pi = p / (p + r)
    # Losses are correlated: the variance of the mean grows by (1 + lambda) / (1 - lambda),
    # lambda = 1 - p - r the chain's second eigenvalue.
    lam = 1 - p - r
    sd = math.sqrt(n * pi * (1 - pi) * (1 + lam) / (1 - lam))
    assert abs(lost - n * pi) <= 5 * sd
    bursts = _bursts(results)
    mean_burst = sum(bursts) / len(bursts)
    # Burst length is geometric: mean 1/r, sd sqrt(1-r)/r.
    assert abs(mean_burst - 1 / r) <= 5 * math.sqrt(1 - r) / r / math.sqrt(len(bursts))
    assert link.stats().dropped_by["burst"] == lost
    assert GilbertElliott(p=p, r=r).stationary_loss == pytest.approx(pi)


def test_gilbert_elliott_partial_loss_states() -> None:
    n = 100_000
    ge = GilbertElliott(p=0.1, r=0.4, loss_bad=0.5, loss_good=0.02)
    link = model(LinkFaults(burst=ge))
    lost = sum(1 for x in run(link, n) if not x)
    expected = 0.2 * 0.5 + 0.8 * 0.02
    assert ge.stationary_loss == pytest.approx(expected)
    assert abs(lost / n - expected) < 0.01


def test_duplication_rate_and_counter_identity() -> None:
    n, p = 20_000, 0.05
    link = model(LinkFaults(delay=0.003, jitter=0.001, duplicate=p, drop=0.1))
    results = run(link, n)
    doubles = sum(1 for r in results if len(r) == 2)
    survivors = sum(1 for r in results if r)
    assert within_binomial(doubles, survivors, p)
    stats = link.stats()
    assert stats.duplicated == doubles
    assert stats.delivered == sum(len(r) for r in results)
    assert stats.sent == stats.delivered + stats.dropped - stats.duplicated


# --- determinism and independence ------------------------------------------------------------


def test_same_seed_same_sequence_different_seed_differs() -> None:
    a = run(model(GOLDEN_FAULTS, seed=7), 2000)
    b = run(model(GOLDEN_FAULTS, seed=7), 2000)
    c = run(model(GOLDEN_FAULTS, seed=8), 2000)
    assert a == b
    assert a != c
    # seeds of opposite sign are different streams (random.Random(int) alone would equate them)
    assert run(model(GOLDEN_FAULTS, seed=-7), 2000) != a


_SUBPROCESS = """
import hashlib, sys
from transport.faults import FaultPlan, GilbertElliott, LinkFaults
from transport.link_model import LinkModel
f = LinkFaults(delay=0.01, jitter=0.002, distribution="normal", drop=0.1,
               burst=GilbertElliott(p=0.05, r=0.3), duplicate=0.05, reorder=True)
m = LinkModel(FaultPlan(default=f, seed=1), 1, 2)
res = [m.transmit(k * 0.002) for k in range(2000)]
text = ";".join(",".join(f"{t:.9f}" for t in r) for r in res)
print(hashlib.sha256(text.encode()).hexdigest())
"""

# Delivery times of GOLDEN_FAULTS, seed 1, link 1->2, 2000 messages every 2 ms. If this changes,
# recorded experiments no longer replay identically: change it only on purpose.
GOLDEN_DIGEST = "1db75e2163af0bcefc25c4165da31d04d41d251a475afd63ffc38fc72952d871"


def test_identical_in_another_process_and_golden() -> None:
    here = digest(run(model(GOLDEN_FAULTS, seed=1), 2000))
    for hashseed in ("0", "12345"):
        env = {**os.environ, "PYTHONHASHSEED": hashseed}
        out = subprocess.run(
            [sys.executable, "-c", _SUBPROCESS], env=env, capture_output=True, text=True,
            check=True,
        )
        assert out.stdout.strip() == here
    assert here == GOLDEN_DIGEST


def test_links_independent_and_order_of_creation_irrelevant() -> None:
    n = 20_000
    plan = FaultPlan(default=LinkFaults(drop=0.5), seed=3)
    fwd = [bool(r) for r in run(LinkModel(plan, 1, 2), n)]
    back = [bool(r) for r in run(LinkModel(plan, 2, 1), n)]
    other = [bool(r) for r in run(LinkModel(plan, 3, 4), n)]
    for seq in (back, other):
        agree = sum(1 for x, y in zip(fwd, seq, strict=True) if x == y)
        assert within_binomial(agree, n, 0.5)

    def traffic(sources: list[int]) -> dict:
        queue = DeliveryQueue(2, sources, plan)
        for k in range(500):
            for src in sources:
                queue.arrive(src, k * TS, k, k)
        return {key: s.to_dict() for key, s in queue.stats().items()}

    assert traffic([1, 3]) == traffic([3, 1])


def test_common_random_numbers_more_drop_only_adds_losses() -> None:
    low = run(model(LinkFaults(delay=0.002, jitter=0.001, drop=0.1)), 5000)
    high = run(model(LinkFaults(delay=0.002, jitter=0.001, drop=0.3)), 5000)
    assert all(not h for lo, h in zip(low, high, strict=True) if not lo)
    assert sum(1 for h in high if not h) > sum(1 for lo in low if not lo)


# --- ordering --------------------------------------------------------------------------------


def test_no_reordering_unless_reorder() -> None:
    faults = LinkFaults(delay=0.005, jitter=0.004, distribution="normal", duplicate=0.1)
    times = [t for r in run(model(faults), 5000) for t in r]
    assert times == sorted(times)
    kept = model(faults)
    run(kept, 5000)
    assert kept.stats().reordered == 0

    free = model(LinkFaults(delay=0.005, jitter=0.004, distribution="normal", reorder=True))
    times = [t for r in run(free, 5000) for t in r]
    overtaken = sum(1 for i in range(1, len(times)) if times[i] < max(times[:i][-50:]))
    assert free.stats().reordered > 0
    assert overtaken > 0


def test_ideal_link_delivers_at_send_time_without_draws() -> None:
    link = model(LinkFaults())
    assert run(link, 100) == [[k * TS] for k in range(100)]
    stats = link.stats().to_dict()
    # No draw was spent: once faulty, the link continues exactly as a fresh faulty link starts.
    faulty = FaultPlan(default=LinkFaults(delay=0.01, jitter=0.005, drop=0.2), seed=1)
    link.set_plan(faulty)
    fresh = LinkModel(faulty, 1, 2)
    assert [link.transmit(1 + k * TS) for k in range(200)] == [
        fresh.transmit(1 + k * TS) for k in range(200)]
    assert stats == {
        "sent": 100, "delivered": 100, "dropped": 0, "duplicated": 0, "reordered": 0,
        "stale": 0, "delay_ms": {"p50": 0.0, "p95": 0.0, "p99": 0.0},
    }


# --- partitions and live changes -------------------------------------------------------------


def test_partition_cuts_exactly_in_interval_both_directions() -> None:
    plan = FaultPlan(
        partitions=(Partition(at=10.0, until=15.0, cut=frozenset({frozenset((2, 3))})),), seed=1
    )
    for src, dst in ((2, 3), (3, 2)):
        link = LinkModel(plan, src, dst)
        eps = 1e-9
        assert link.transmit(10.0 - eps) == [10.0 - eps]
        assert link.transmit(10.0) == []
        assert link.transmit(15.0 - eps) == []
        assert link.transmit(15.0) == [15.0]
        assert link.stats().dropped_by["cut"] == 2
    assert not plan.is_ideal
    assert plan.is_cut(2, 3, 12.0) and plan.is_cut(3, 2, 10.0)
    assert not plan.is_cut(1, 2, 12.0) and not plan.is_cut(2, 3, 15.0)
    assert LinkModel(plan, 1, 2).transmit(12.0) == [12.0]


def test_live_update_applies_from_its_time() -> None:
    plan = FaultPlan(seed=1)
    updated = plan.with_update(parse_fault_change({"drop": 1.0}), at=5.0)
    assert plan.changes == ()  # plans are values: the original is untouched
    assert not updated.is_ideal and plan.with_update(parse_fault_change({"drop": 0}), at=1.0).is_ideal
    assert updated.link(1, 2, 4.999) == LinkFaults()
    assert updated.link(1, 2, 5.0).drop == 1.0
    assert updated.link(1, 2).drop == 1.0
    assert updated.changes == ((5.0, FaultChange.of({"drop": 1.0})),)

    link = LinkModel(plan, 1, 2)
    assert link.transmit(4.0) == [4.0]
    link.set_plan(updated)
    assert link.transmit(4.5) == [4.5]
    assert link.transmit(5.0) == []
    assert link.transmit(6.0) == []
    assert updated.to_dict()["change"] == [{"at": 5.0, "drop": 1.0}]


def test_change_scopes_override_and_reset() -> None:
    plan = FaultPlan(
        default=LinkFaults(drop=0.1),
        links=(FaultChange.of({"drop": 0.5, "delay": 0.01}, [(1, 2)]),),
    )
    assert plan.link(1, 2).drop == 0.5 and plan.link(2, 1).drop == 0.1
    # every-link change wins over per-link overrides of the same key, keeps the others
    p = plan.with_update(parse_fault_change({"drop": 0.3}), at=1.0)
    assert p.link(1, 2, 2.0) == LinkFaults(drop=0.3, delay=0.01)
    assert p.link(2, 1, 2.0) == LinkFaults(drop=0.3)
    # a link change in both directions
    p = p.with_update(parse_fault_change({"between": [2, 3], "jitter": "1ms"}), at=3.0)
    assert p.link(2, 3).jitter == p.link(3, 2).jitter == 0.001
    assert p.link(1, 2).jitter == 0.0
    # reset a link: back to the default; reset everything: ideal
    p = p.with_update(parse_fault_change({"from": 1, "to": 2, "reset": True}), at=4.0)
    assert p.link(1, 2) == LinkFaults(drop=0.3)
    p = p.with_update(parse_fault_change({"reset": True}), at=5.0)
    assert p.link(2, 3) == LinkFaults() and p.link(1, 2) == LinkFaults()
    assert p.link(2, 3, 4.5).jitter == 0.001  # history is kept
    assert len(p.changes) == 4


def test_plan_to_dict_is_json_and_round_trips() -> None:
    plan = plan_from_dict(
        {**_toml(DESIGN_EXAMPLE), "change": [{"at": "20s", "from": 3, "to": 4, "delay": "1ms"}]},
        seed=9,
    ).with_update(parse_fault_change({"between": [1, 2], "duplicate": 0.2}), at=25.0)
    data = json.loads(json.dumps(plan.to_dict()))
    assert plan_from_dict(data) == plan
    assert data["seed"] == 9
    assert data["partition"] == [{"at": 10.0, "until": 15.0, "cut": [[2, 3]]}]


def test_describe_one_line_per_link() -> None:
    plan = plan_from_dict(_toml(DESIGN_EXAMPLE))
    lines = plan.describe().splitlines()
    assert lines[0] == "default: delay 5 ms ± 2 ms uniform, drop 5%, in order"
    assert "1->2: delay 5 ms ± 2 ms uniform, drop 50%, in order" in lines
    assert any(line.startswith("3->2:") and "burst p=0.01 r=0.3" in line for line in lines)
    assert "partition [10 s, 15 s): cut 2-3" in lines
    assert plan.describe(links=[(3, 4)]).splitlines()[0].startswith("3->4: delay 5 ms")


# --- the TOML file, CLI and live-change forms ------------------------------------------------


def _toml(text: str) -> dict:
    return tomllib.loads(text)


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "faults.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_design_example_file(tmp_path: Path) -> None:
    # a Topology's tuples work as well as sets
    path = _write(tmp_path, DESIGN_EXAMPLE)
    plan = load_fault_plan(path, seed=4, agents=(1, 2, 3, 4), edges=LINE4)
    assert plan == load_fault_plan(path, seed=4, agents=AGENTS, edges=EDGES)
    assert plan.seed == 4
    assert plan.default == LinkFaults(delay=0.005, jitter=0.002, drop=0.05)
    assert plan.link(1, 2).drop == 0.5 and plan.link(2, 1).drop == 0.05
    assert plan.link(2, 3).burst == plan.link(3, 2).burst == GilbertElliott(0.01, 0.3)
    assert plan.link(3, 4).burst is None
    assert plan.is_cut(3, 2, 12.0) and not plan.is_cut(3, 2, 16.0)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[default]\ndelay = "-5ms"\n', r"faults\.toml: \[default\]: delay: negative duration"),
        ("[default]\ndrop = 1.5\n", r"\[default\]: drop: probability 1.5 is outside \[0, 1\]"),
        ('[default]\njitter = "2 fortnights"\n', r"jitter: unknown unit 'fortnights'"),
        ('[default]\ndelay = "soon"\n', r"delay: malformed duration 'soon'"),
        ("[default]\ndorp = 0.1\n", r"\[default\]: unknown key 'dorp'"),
        ("[defaults]\ndrop = 0.1\n", r"unknown key 'defaults' at top level"),
        ("[[link]]\nfrom = 1\nto = 7\ndrop = 0.1\n",
         r"\[\[link\]\] #1: agent 7 is not in the topology \(agents 1, 2, 3, 4\)"),
        ("[[link]]\nfrom = 1\nto = 2\ndrop = 0.1\n[[link]]\nbetween = [1, 3]\ndrop = 0.1\n",
         r"\[\[link\]\] #2: 1-3 is not an edge of the topology"),
        ("[[link]]\nfrom = 1\nto = 2\ndrop = 0.1\nspeed = 3\n", r"#1: unknown key 'speed'"),
        ("[[link]]\nfrom = 1\ndrop = 0.1\n", r"#1: needs both 'from' and 'to'"),
        ("[[link]]\ndrop = 0.1\n", r"#1: needs 'from' and 'to', or 'between'"),
        ("[[link]]\nfrom = 1\nto = 2\n", r"#1: sets no fault field"),
        ("[[link]]\nfrom = 2\nto = 2\ndrop = 0.1\n", r"links an agent to itself"),
        ("[[link]]\nfrom = 1\nto = 2\nbetween = [1, 2]\ndrop = 0.1\n", r"not both"),
        ('[default]\ndistribution = "cauchy"\n', r"unknown distribution 'cauchy'"),
        ('[default]\nreorder = "yes"\n', r"reorder: expected true or false"),
        ('[[partition]]\nat = "15s"\nuntil = "10s"\ncut = [[2, 3]]\n',
         r"\[\[partition\]\] #1: until \(10 s\) must be after at \(15 s\)"),
        ('[[partition]]\nat = "1s"\ncut = [[1, 4]]\n', r"#1: cut: 1-4 is not an edge"),
        ('[[partition]]\nat = "1s"\ncut = []\n', r"cut must be a non-empty list"),
        ("[[change]]\ndrop = 0.1\n", r"\[\[change\]\] #1: needs 'at'"),
        ("seed = 1.5\n", r"seed must be an integer"),
        ("[default]\ndrop = \n", r"invalid TOML: .*line 2"),
    ],
)
def test_bad_files_rejected_with_located_message(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(FaultSpecError, match=message) as info:
        load_fault_plan(_write(tmp_path, text), agents=AGENTS, edges=EDGES)
    assert "\n" not in str(info.value)


def test_unreadable_file(tmp_path: Path) -> None:
    with pytest.raises(FaultSpecError, match=r"cannot read faults file .*missing\.toml"):
        load_fault_plan(tmp_path / "missing.toml")
    with pytest.raises(FaultSpecError, match="cannot read faults file"):
        load_fault_plan(tmp_path)  # a directory
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00drop")
    with pytest.raises(FaultSpecError, match="not a UTF-8 text file"):
        load_fault_plan(binary)


def test_cli_form() -> None:
    faults = faults_from_cli(delay="10ms", jitter="2ms", distribution="normal", drop="0.1",
                             burst="0.01,0.3", duplicate="0.01", reorder=True)
    assert faults == LinkFaults(delay=0.01, jitter=0.002, distribution="normal", drop=0.1,
                                burst=GilbertElliott(0.01, 0.3), duplicate=0.01, reorder=True)
    assert faults_from_cli() == LinkFaults()
    assert faults_from_cli().is_ideal and not faults.is_ideal
    with pytest.raises(FaultSpecError, match=r"^--drop: probability '2' is outside"):
        faults_from_cli(drop="2")
    with pytest.raises(FaultSpecError, match=r"^--delay: negative duration"):
        faults_from_cli(delay="-1ms")


def test_live_change_form_travels_and_applies() -> None:
    msg = fault_change_from_cli(link="1-2", drop="30%", delay="4ms", agents=AGENTS, edges=EDGES)
    assert msg == {"between": [1, 2], "drop": 0.3, "delay": 0.004}
    received = msgpack.unpackb(msgpack.packb({"v": 1, "k": 7, "t": 1.5, **msg}))
    change = parse_fault_change(received, agents=AGENTS, edges=EDGES)
    assert change.links == ((1, 2), (2, 1))
    plan = FaultPlan().with_update(change, at=2.0)
    assert plan.link(2, 1, 3.0) == LinkFaults(drop=0.3, delay=0.004)

    directed = fault_change_from_cli(link="3->4", reset=True)
    assert directed == {"from": 3, "to": 4, "reset": True}
    assert parse_fault_change(directed).links == ((3, 4),)
    assert fault_change_from_cli(burst="0.01,0.3")["burst"] == {
        "p": 0.01, "r": 0.3, "1-h": 1.0, "1-k": 0.0}

    with pytest.raises(FaultSpecError, match=r"--link: 1-3 is not an edge"):
        fault_change_from_cli(link="1-3", drop=0.1, agents=AGENTS, edges=EDGES)
    with pytest.raises(FaultSpecError, match=r"--link: expected 'a-b'"):
        fault_change_from_cli(link="one-two", drop=0.1)
    with pytest.raises(FaultSpecError, match="at least one fault flag"):
        fault_change_from_cli(link="1-2")
    with pytest.raises(FaultSpecError, match=r"fault change: agent 9 is not in the topology"):
        parse_fault_change({"from": 1, "to": 9, "drop": 0.1}, agents=AGENTS)
    with pytest.raises(FaultSpecError, match=r"fault change: unknown key 'dorp'"):
        parse_fault_change({"dorp": 0.1})
    with pytest.raises(FaultSpecError, match="unsupported version"):
        parse_fault_change({"v": 2, "drop": 0.1})
    with pytest.raises(FaultSpecError, match="unknown key"):
        FaultPlan().with_update(parse_fault_change({"speed": 1}), at=0.0)


# --- a receiver's delivery queue -------------------------------------------------------------


def test_ideal_links_deliver_at_send_time_once() -> None:
    queue = DeliveryQueue(1, [2], FaultPlan(seed=1))
    assert queue.arrive(2, 1.0, 500, "from 2") == 1
    assert queue.due(0.999, 501) == []
    assert queue.due(1.0, 501) == [(2, "from 2")]
    assert queue.due(5.0, 600) == []  # popped once
    assert list(queue.stats()) == ["2->1"] and queue.stats()["2->1"].sent == 1
    with pytest.raises(KeyError):
        queue.arrive(3, 1.0, 500, "not a neighbour")


def test_a_message_of_the_receivers_own_tick_waits_for_its_next_step() -> None:
    queue = DeliveryQueue(2, [1, 3], FaultPlan(seed=1))
    queue.arrive(3, 0.010, 5, "3 at tick 5")  # 3 stepped tick 5 before 2 did
    queue.arrive(1, 0.008, 4, "1 at tick 4")
    assert queue.due(0.010, 5) == [(1, "1 at tick 4")]
    assert queue.due(0.012, 6) == [(3, "3 at tick 5")]
    assert len(queue) == 0


def test_due_orders_by_delivery_time_then_sender_never_by_arrival() -> None:
    plan = FaultPlan(default=LinkFaults(delay=0.01, jitter=0.009, reorder=True), seed=2)
    queue = DeliveryQueue(2, [1, 3], plan)
    for k in range(400):
        queue.arrive(1, k * TS, k, k)
    link = LinkModel(plan, 1, 2)
    expected = sorted((t, k) for k in range(400) for t in link.transmit(k * TS))
    got = []
    for step in range(1, 100):
        got += [msg for _, msg in queue.due(step * 0.01, 10**6)]
    assert got == [k for _, k in expected]
    assert got != sorted(got)  # jitter did reorder
    assert len(queue) == 0

    # the same delivery time from two links: the sender's id decides, whatever came in first
    for first, second in ((3, 1), (1, 3)):
        tie = DeliveryQueue(2, [1, 3], FaultPlan(default=LinkFaults(delay=0.005), seed=1))
        tie.arrive(first, 0.0, 0, first)
        tie.arrive(second, 0.0, 0, second)
        assert tie.due(0.004, 1) == []
        assert tie.due(0.005, 1) == [(1, 1), (3, 3)]


def test_queue_duplicates_drops_and_updates() -> None:
    queue = DeliveryQueue(2, [1], FaultPlan(default=LinkFaults(duplicate=1.0), seed=1))
    assert queue.arrive(1, 0.0, 0, "m") == 2
    assert queue.due(0.0, 1) == [(1, "m"), (1, "m")]
    queue.update(parse_fault_change({"drop": 1.0, "duplicate": 0.0}), at=1.0)
    assert queue.arrive(1, 1.0, 500, "lost") == 0
    assert queue.due(10.0, 10**6) == []
    s = queue.stats()["1->2"]
    assert (s.sent, s.delivered, s.dropped, s.duplicated) == (2, 2, 1, 1)
    assert queue.plan.changes[0][0] == 1.0


def test_fast_path_after_faulty_period_keeps_order() -> None:
    # in-flight messages from a delayed period are not overtaken once the link becomes ideal
    plan = FaultPlan(default=LinkFaults(delay=0.05)).with_update(parse_fault_change({"reset": True}), at=1.0)
    link = LinkModel(plan, 1, 2)
    assert link.transmit(0.99) == [pytest.approx(1.04)]
    assert link.transmit(1.0) == [pytest.approx(1.04)]
    assert link.transmit(2.0) == [2.0]
    assert link.stats().reordered == 0
