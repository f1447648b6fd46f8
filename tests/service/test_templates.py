"""A snapshot body read by its template answers exactly what the ordinary reading answers.

The service's estimate route reads a body that repeats a known one with other numbers
without decoding it (service.templates); every answer and every error must be the ones
of a service that never does.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import orjson
import pytest
from fastapi.testclient import TestClient

from grid.feeder import Feeder
from grid.measurements import MeasurementBlock, load_scenario, make_plan
from service.routers.common import snapshot_header
from service.snapshot import SnapshotParser
from service.templates import SnapshotTemplates

URL = "/v1/feeders/ieee123/estimate?method=p2n2"
HEADERS = {"content-type": "application/json"}


def _raw(doc: dict[str, Any], **dumps: Any) -> bytes:
    return json.dumps(doc, **dumps).encode()


def _learnt(parser: SnapshotParser, raw: bytes) -> SnapshotTemplates:
    templates = SnapshotTemplates()
    body = orjson.loads(raw)
    named, problems = snapshot_header(body, "ieee123")
    assert not problems
    for _ in range(2):  # kept once its shape recurs
        templates.learn(raw, body, named, parser.parse(body))
    templates._last_learn_s = -1e9  # the tests teach bodies without waiting between them
    return templates


def _renumbered(doc: dict[str, Any], seed: int) -> dict[str, Any]:
    """The same snapshot with every value and sigma moved a little, index changed."""
    rng = np.random.default_rng(seed)
    out = json.loads(json.dumps(doc))
    out["index"] = int(rng.integers(0, 35040))
    for m in out["measurements"]:
        for k, v in m.items():
            if isinstance(v, float):
                m[k] = abs(v) * (1 + 0.01 * rng.random()) if k.startswith("sigma") or k in (
                    "vm_pu", "i_a") else v * (1 + 0.01 * rng.standard_normal())
    return out


@pytest.fixture(scope="module")
def parser(ieee123: Feeder) -> SnapshotParser:
    return SnapshotParser(ieee123, make_plan(ieee123, load_scenario("1")), max_measurements=400)


@pytest.mark.parametrize("dumps", [{"separators": (",", ":")}, {}, {"indent": 2}])
def test_a_renumbered_body_reads_as_the_parser_reads_it(
        parser: SnapshotParser, snapshot: Callable[..., dict[str, Any]],
        dumps: dict[str, Any]) -> None:
    doc = snapshot()
    templates = _learnt(parser, _raw(doc, **dumps))
    assert len(templates) == 1
    for seed in range(3):
        other = _renumbered(doc, seed)
        named, block = templates.read(_raw(other, **dumps))  # type: ignore[misc]
        want = parser.parse(orjson.loads(_raw(other, **dumps)))
        assert named is None and isinstance(block, MeasurementBlock)
        assert block.layout is want.layout  # type: ignore[attr-defined]
        np.testing.assert_array_equal(block.values, want.values)  # type: ignore[attr-defined]
        np.testing.assert_array_equal(block.sigmas, want.sigmas)  # type: ignore[attr-defined]
        assert list(block) == list(want)


def test_bodies_the_template_does_not_give_back_are_left_to_the_ordinary_reading(
        parser: SnapshotParser, snapshot: Callable[..., dict[str, Any]]) -> None:
    doc = snapshot()
    raw = _raw(doc, separators=(",", ":"))
    templates = _learnt(parser, raw)
    m0 = doc["measurements"][0]
    sig = "sigma_" + next(k for k in ("vm_pu", "i_a", "p_kw") if k in m0)
    changed = [
        raw.replace(b'"bus":"149"', b'"bus":"150"', 1),  # a string
        raw.replace(b'"phase":"a"', b'"phase":"b"', 1),
        raw.replace(b',"index":4242', b"", 1),  # a field less
        raw.replace(f'"{sig}":'.encode(), f'"{sig}":-'.encode(), 1),  # sigma negative
        raw.replace(f'"{sig}":'.encode(), f'"{sig}":0e'.encode(), 1),  # not a number
        raw.replace(b'"index":4242', b'"index":4242.5', 1),  # not an integer
        raw.replace(b'"index":4242', b'"index":1e999', 1),  # not finite
        raw.replace(b'"vm_pu":', b'"vm_pu":-', 1),  # a negative magnitude
        raw.replace(b'"vm_pu":', b'"vm_pu":00', 1),  # a leading zero is not JSON
        raw.replace(b'"vm_pu":', b'"vm_pu":1.2.', 1),
        raw[:-1],  # cut short
        raw + b" ",  # a byte more
    ]
    for body in changed:
        assert body != raw
        assert templates.read(body) is None, body[:80]
    assert templates.read(raw) is not None


def test_a_body_with_numbers_elsewhere_is_not_kept(parser: SnapshotParser,
                                                   snapshot: Callable[..., dict[str, Any]]
                                                   ) -> None:
    doc = snapshot()
    doc["measurements"][0]["note"] = 5  # a number the parser does not read as a value
    templates = SnapshotTemplates()
    raw = _raw(doc)
    body = orjson.loads(raw)
    for _ in range(2):
        templates.learn(raw, body, None, parser.parse(
            {**body, "measurements": [{k: v for k, v in m.items() if k != "note"}
                                      for m in body["measurements"]]}))
    assert len(templates) == 0


def test_the_service_answers_alike_with_and_without_templates(
        make_client: Callable[..., TestClient], standin_models: Path,
        snapshot: Callable[..., dict[str, Any]]) -> None:
    client = make_client(models_dir=standin_models, max_measurements=500)
    doc = snapshot()
    raw = _raw(doc, separators=(",", ":"))
    for _ in range(3):  # the second one teaches the template, the third reads by it
        assert client.post(URL, content=raw, headers=HEADERS).status_code == 200
    entry = client.app.state.registry.entries["ieee123"]  # type: ignore[attr-defined]
    assert len(entry.templates) == 1
    fresh = make_client(models_dir=standin_models, max_measurements=500)
    bodies = [_raw(_renumbered(doc, 7), separators=(",", ":"))]
    bad = _renumbered(doc, 8)
    bad["measurements"][0]["vm_pu"] = -0.5
    bodies.append(_raw(bad, separators=(",", ":")))
    bad = _renumbered(doc, 9)
    bad["index"] = 3.5
    bodies.append(_raw(bad, separators=(",", ":")))
    for body in bodies:
        a = client.post(URL, content=body, headers=HEADERS)
        b = fresh.post(URL, content=body, headers=HEADERS)
        assert a.status_code == b.status_code
        if a.status_code == 200:
            strip = ("elapsed_ms",)
            ja, jb = a.json(), b.json()
            assert {k: v for k, v in ja.items() if k not in strip} == \
                {k: v for k, v in jb.items() if k not in strip}
        else:
            assert a.json() == b.json()


def _both_ways(runs: list[bytes]) -> tuple[int, list[int], Any, Any]:
    """The runs between template text read by _values_of, those it leaves, what the
    template's reading gives (orjson read the left ones; True where it refused one), and
    what orjson gives of them all (or its error)."""
    from service.templates import _IS_NUMBER, _read, _values_of

    literal = b"".join(b'{"a":' if k == 0 else b',"a":' for k in range(len(runs))) + b"}"
    text = b"".join((b'{"a":' if k == 0 else b',"a":') + r for k, r in enumerate(runs)) + b"}"
    bounds = np.array([0, *(5 * (k + 1) for k in range(len(runs))), len(literal)])
    t = np.frombuffer(text, np.uint8)
    lit = np.frombuffer(literal, np.uint8)
    left: list[int] = []
    status, k, start, end = _values_of(t, lit, bounds, _IS_NUMBER, np.empty(len(runs)))
    while status == 1:
        assert text[start:end] == runs[k]
        left.append(k)
        status, k, start, end = _values_of(t, lit, bounds, _IS_NUMBER, np.empty(len(runs)),
                                           k + 1, end)
    assert status == 0
    tpl = SimpleNamespace(literal=lit, bounds=bounds)
    read = _read(text, t, tpl)  # type: ignore[arg-type]
    try:
        want: Any = np.array(orjson.loads(b"[" + b",".join(runs) + b"]"), dtype=float)
    except (orjson.JSONDecodeError, OverflowError, TypeError) as exc:
        want = exc
    return len(left), left, read, want


def test_the_compiled_reading_gives_orjsons_doubles() -> None:
    rng = np.random.default_rng(11)
    x = np.concatenate([rng.standard_normal(3000) * 10.0 ** rng.integers(-12, 12, 3000),
                        rng.integers(-10**6, 10**6, 200).astype(float), [0.0, 1.0, 2.0**53]])
    forms = [lambda v: repr(v), lambda v: f"{v:.10g}", lambda v: f"{v:.15g}",
             lambda v: f"{v:.6e}", lambda v: f"{v:.4E}", lambda v: f"{v:.9f}"]
    for form in forms:
        runs = [form(float(v)).replace("inf", "1").encode() for v in x]
        runs = [r for r in runs if r.lstrip(b"-")[:1].isdigit()]
        n, _, got, want = _both_ways(runs)
        assert isinstance(want, np.ndarray)
        assert 0 <= n < len(runs) and got.tobytes() == want.tobytes()


@pytest.mark.parametrize("run", [b"1E5", b"1e+05", b"2.5E-3", b"-7", b"0", b"0.000125",
                                 b"9007199254740992", b"1e22", b"-1e-22", b"0.0"])
def test_a_plain_run_is_read_in_the_compiled_pass(run: bytes) -> None:
    n, _, got, want = _both_ways([b"1.5", run])
    assert n == 0 and got.tobytes() == want.tobytes()


@pytest.mark.parametrize("run", [b"12345678901234567", b"1e23", b"1e-23", b"-0", b"-0.0",
                                 b"9007199254740993", b"01", b"1.", b".5", b"-", b"1e",
                                 b"1e+", b"--1", b"+1", b"1.2.3", b"1e5e5", b"0.1e-22"])
def test_a_run_outside_the_fast_path_is_left_to_orjson(run: bytes) -> None:
    n, left, got, want = _both_ways([b"1.5", run])
    assert n == 1 and left == [1]
    if isinstance(want, Exception):
        assert got is True  # refused, as orjson refuses it
    else:
        assert got.tobytes() == want.tobytes()
