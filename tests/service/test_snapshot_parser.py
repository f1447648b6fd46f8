"""The service's snapshot parser answers exactly what grid.measurements.parse_snapshot does."""

from __future__ import annotations

import copy
import random
from collections.abc import Callable
from itertools import pairwise
from typing import Any

import pytest

from grid.errors import InvalidMeasurement
from grid.feeder import Feeder
from grid.measurements import MeasurementBlock, load_scenario, make_plan, parse_snapshot
from service.snapshot import SnapshotParser


@pytest.fixture(scope="module")
def parser(ieee123: Feeder) -> SnapshotParser:
    return SnapshotParser(ieee123, make_plan(ieee123, load_scenario("1")), max_measurements=400)


def outcome(fn: Callable[[], Any]) -> Any:
    try:
        return fn()
    except InvalidMeasurement as exc:
        return ("error", exc.problems)


MUTATIONS: list[Callable[[dict[str, Any], random.Random], None]] = [
    lambda m, r: m.pop("sigma_" + next(k for k in m if k in ("vm_pu", "i_a", "p_kw")), None)
    if any(k in m for k in ("vm_pu", "i_a", "p_kw")) else None,
    lambda m, r: m.update(bus=m["bus"].upper()) if "bus" in m else None,
    lambda m, r: m.update(element=m["element"].split(".", 1)[1]) if "element" in m else None,
    lambda m, r: m.update(load=m["load"].lower()) if "load" in m else None,
    lambda m, r: m.update(source="smart_meter") if m["type"] == "power" else None,
    lambda m, r: m.pop("source", None),
    lambda m, r: m.update(vm_pu=round(m["vm_pu"])) if "vm_pu" in m else None,
    lambda m, r: m.update(vm_pu=-0.5) if "vm_pu" in m else None,
    lambda m, r: m.update(p_kw=True) if "p_kw" in m else None,
    lambda m, r: m.update(phase="d") if "phase" in m else None,
    lambda m, r: m.update(type="power") if m["type"] != "power" else None,
    lambda m, r: m.update(id=r.choice(["", None, 5, "fresh-id"])),
    lambda m, r: m.update(extra_key="ignored"),
    lambda m, r: m.update(sigma_i_pu=0) if m["type"] == "zero_injection" else None,
    lambda m, r: m.update(sigma_i_pu=1e-7) if m["type"] == "zero_injection" else None,
    lambda m, r: m.update(bus="60") if m["type"] == "zero_injection" else None,
    lambda m, r: m.update(id="load-S1a"),
    lambda m, r: m.pop("id"),
    lambda m, r: m.pop("sigma_i_pu", None),
    lambda m, r: m.update(id=["list"]),
]


def test_equal_on_simulated_snapshots(parser: SnapshotParser, ieee123: Feeder,
                                      snapshot: Callable[..., dict[str, Any]]) -> None:
    for scenario in ("1", "2", "3"):
        body = snapshot(scenario, 4242)
        assert parser.parse(body) == parse_snapshot(ieee123, body, parser.defaults, 400)


def test_equal_on_mutated_snapshots(parser: SnapshotParser, ieee123: Feeder,
                                    snapshot: Callable[..., dict[str, Any]]) -> None:
    base = snapshot("1", 4242)
    rng = random.Random(7)
    seen_errors = seen_ok = 0
    for _ in range(300):
        body = copy.deepcopy(base)
        ms = body["measurements"]
        for _ in range(rng.randint(1, 4)):
            rng.choice(MUTATIONS)(rng.choice(ms), rng)
        if rng.random() < 0.2:
            rng.shuffle(ms)
        if rng.random() < 0.1:
            del ms[rng.randrange(len(ms))]
        fast = outcome(lambda b=body: parser.parse(b))
        core = outcome(lambda b=body: parse_snapshot(ieee123, b, parser.defaults, 400))
        assert fast == core
        seen_errors += isinstance(fast, tuple)
        seen_ok += not isinstance(fast, tuple)
    assert seen_errors > 30 and seen_ok > 30


@pytest.mark.parametrize("body", [None, [], {}, {"measurements": None}, {"measurements": []},
                                  {"measurements": [{}] * 401}, {"measurements": [[]]}])
def test_equal_on_malformed_bodies(parser: SnapshotParser, ieee123: Feeder, body: Any) -> None:
    assert outcome(lambda: parser.parse(body)) == outcome(
        lambda: parse_snapshot(ieee123, body, parser.defaults, 400))


def test_known_snapshots_come_as_blocks_of_one_layout(parser: SnapshotParser,
                                                      snapshot: Callable[..., dict[str, Any]]
                                                      ) -> None:
    a, b = parser.parse(snapshot("1", 4242)), parser.parse(snapshot("1", 100, seed=3))
    assert isinstance(a, MeasurementBlock) and isinstance(b, MeasurementBlock)
    assert a.layout is b.layout  # interned: what the estimators key their work by
    assert len(a.values) == a.layout.n_values and len(a.sigmas) == a.layout.n_sigmas
    assert [m.values for m in a] == [tuple(a.values[i:j]) for i, j in
                                     pairwise(a.layout.value_offsets)]
    body = snapshot("1", 4242)
    body["measurements"][0]["source"] = "x"  # not a power: ignored, still the same layout
    assert parser.parse(body) == parse_snapshot(parser.feeder, body, parser.defaults, 400)
    power = next(m for m in body["measurements"] if m["type"] == "power")
    power["source"] = "smart_meter"  # the same ids, another layout
    c = parser.parse(body)
    assert isinstance(c, MeasurementBlock) and c.layout is not a.layout
    assert c == parse_snapshot(parser.feeder, body, parser.defaults, 400)
    assert parser.parse(snapshot("1", 4242)).layout is a.layout
