"""Request bodies: reading them within limits, decoding JSON, and parsing snapshots fast.

:class:`SnapshotParser` gives exactly what :func:`grid.measurements.parse_snapshot`
gives, faster on the hot path. A SCADA system sends the same measurements every time,
described the same way; only the numbers change. For each measurement of a known plan
the parser keeps what ``parse_snapshot`` resolved from its description (bus, phase,
element, nodes) and, when a snapshot's measurement is described identically and
carries all its values and sigmas, only checks the numbers. Anything else (an id it
has not seen, another spelling, a missing sigma, any problem at all) goes through
``parse_snapshot`` itself, so the answers and the error messages are the core's.
"""

from __future__ import annotations

import json
import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from itertools import chain
from operator import call, itemgetter
from typing import Any

import numpy as np
import orjson
from starlette.requests import Request

from grid.errors import InvalidMeasurement
from grid.feeder import Feeder
from grid.measurements import (
    CHANNELS,
    MAX_MEASUREMENTS,
    SIGMA_KEYS,
    SOURCES,
    Measurement,
    MeasurementBlock,
    MeasurementLayout,
    MeasurementPlan,
    parse_snapshot,
)
from service.errors import ApiError

JSON_MEDIA_TYPES = ("application/json",)

# The fields parse_snapshot reads to resolve a measurement of each kind (besides numbers).
_DESCRIPTION: dict[str, tuple[str, ...]] = {
    "voltage_phasor": ("type", "bus", "phase"),
    "voltage_magnitude": ("type", "bus", "phase"),
    "current_phasor": ("type", "bus", "phase", "element"),
    "power": ("type", "load"),
    "zero_injection": ("type", "bus"),
}
_MAGNITUDE_FIRST = ("voltage_phasor", "voltage_magnitude", "current_phasor")
_NUMBER_TYPES = frozenset({float, int})


def check_json_content_type(request: Request) -> None:
    """Refuse bodies that are not declared as JSON.

    Raises:
        ApiError: 415.
    """
    ctype = request.headers.get("content-type", "")
    media = ctype.split(";", 1)[0].strip().lower()
    if media in JSON_MEDIA_TYPES or (media.startswith("application/") and media.endswith("+json")):
        return
    raise ApiError(415, "unsupported_media_type",
                   f"content type must be application/json, got {ctype or 'none'!r}",
                   ["send the header 'Content-Type: application/json'"])


async def read_body(request: Request, limit_bytes: int) -> bytes:
    """The request body, refusing more than ``limit_bytes``.

    The declared ``Content-Length`` is checked first and the bytes received are counted
    while reading, so a client that lies or streams gets the same answer.

    Raises:
        ApiError: 400 for a malformed Content-Length, 413 beyond the limit.
    """
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            n = int(declared)
        except ValueError:
            raise ApiError(400, "bad_request", f"Content-Length {declared!r} is not a number") \
                from None
        if n > limit_bytes:
            raise _too_large(limit_bytes, n)
    chunks: list[bytes] = []
    size = 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit_bytes:
            raise _too_large(limit_bytes, None)
        chunks.append(chunk)
    return b"".join(chunks)


def _too_large(limit_bytes: int, declared: int | None) -> ApiError:
    got = f"{declared} bytes" if declared is not None else "more"
    return ApiError(413, "body_too_large",
                    f"request body is {got}; the limit is {limit_bytes} bytes")


class _NonFinite(ValueError):
    pass


def _reject_constant(name: str) -> float:
    raise _NonFinite(name)


def decode_json(raw: bytes) -> Any:
    """Decode a JSON body: strict JSON, no NaN or Infinity.

    orjson decodes; where it refuses, the standard library looks again to tell a
    non-finite number (NaN, Infinity, 1e999: 422) from text that is not JSON (400).

    Raises:
        ApiError: 400 or 422.
    """
    try:
        return orjson.loads(raw)
    except orjson.JSONDecodeError as exc:
        first = str(exc)
    if not raw.strip():
        raise ApiError(400, "invalid_json", "request body is empty; expected a JSON object")
    try:
        # Integers become floats so that a huge one is infinity, refused like 1e999.
        return json.loads(raw, parse_constant=_reject_constant, parse_int=float)
    except _NonFinite as exc:
        raise ApiError(422, "non_finite_number",
                       f"the body holds the non-finite number {exc.args[0]}; every value must "
                       "be a finite number", [str(exc.args[0])]) from None
    except (ValueError, RecursionError):
        raise ApiError(400, "invalid_json", f"request body is not valid JSON: {first}") from None


@dataclass(frozen=True)
class _Template:
    """What parse_snapshot resolved for one measurement of the plan."""

    keys: tuple[str, ...]
    expected: tuple[Any, ...]
    channels: tuple[str, ...]
    sigma_keys: tuple[str, ...]
    magnitude_first: bool
    kind: str
    power: bool
    bus: str
    phase: str | None
    element: str | None
    nodes: tuple[int, ...]
    value_keys: tuple[str, ...]  # channels, then sigmas
    n_channels: int
    n_values: int
    describe: Callable[[dict[str, Any]], tuple[Any, ...]]  # itemgetter of keys
    numbers: Callable[[dict[str, Any]], tuple[Any, ...]]  # itemgetter of value_keys


@dataclass(frozen=True, eq=False)
class _FastLayout:
    """A layout of template measurements, and how a snapshot of it is read.

    ``describe``, ``numbers`` and ``expected`` are per measurement, in order: reading a
    snapshot of the layout maps them over its items (one C-level pass each). The numbers
    gathered are each measurement's channels then its sigmas; ``value_index`` and
    ``sigma_index`` pick the values and the sigmas out of them, ``magnitudes`` the values
    that must not be negative. ``power_items`` picks the power measurements' items, whose
    ``source`` must be ``sources``.
    """

    layout: MeasurementLayout
    describe: tuple[Callable[[dict[str, Any]], tuple[Any, ...]], ...]
    expected: list[tuple[Any, ...]]
    numbers: tuple[Callable[[dict[str, Any]], tuple[Any, ...]], ...]
    power_items: Callable[[list[Any]], tuple[Any, ...]]
    sources: tuple[str, ...]
    magnitudes: np.ndarray
    value_index: np.ndarray
    sigma_index: np.ndarray


class _Fallback(Exception):
    pass


class SnapshotParser:
    """``parse_snapshot`` for one feeder, with the hot path of known measurements.

    Snapshots on the hot path come back as a :class:`~grid.measurements.MeasurementBlock`
    whose layout is interned: every snapshot with the same measurements, described the
    same way, shares one layout object (what the estimators key their per-layout work by).

    Args:
        feeder: the feeder.
        defaults: the plan whose sigmas fill missing ones (the model's scenario); also
            the measurements taken onto the fast path.
        max_measurements: refuse larger snapshots.
    """

    _LAYOUTS_KEPT = 64

    def __init__(self, feeder: Feeder, defaults: MeasurementPlan,
                 max_measurements: int = MAX_MEASUREMENTS) -> None:
        self.feeder = feeder
        self.defaults = defaults
        self.max_measurements = max_measurements
        self._templates = self._build_templates(defaults)
        self._fast_layouts: OrderedDict[tuple[Any, ...], _FastLayout | None] = OrderedDict()
        self._by_ids: dict[tuple[str, ...], _FastLayout] = {}  # the last layout of these ids
        self._layouts: OrderedDict[tuple[Any, ...], MeasurementLayout] = OrderedDict()
        self._lock = threading.Lock()  # the batch routes parse in worker threads

    def _build_templates(self, plan: MeasurementPlan) -> dict[str, _Template]:
        items = []
        for pm in plan.measurements:
            item: dict[str, Any] = {"id": pm.id, "type": pm.kind}
            if pm.kind == "power":
                item["load"] = pm.element
            else:
                item["bus"] = pm.bus
            if pm.phase is not None:
                item["phase"] = pm.phase
            if pm.kind == "current_phasor":
                item["element"] = pm.element
            for key in CHANNELS[pm.kind] + SIGMA_KEYS[pm.kind]:
                item[key] = 1.0
            items.append(item)
        out: dict[str, _Template] = {}
        for item in items:
            try:
                (m,) = parse_snapshot(self.feeder, {"measurements": [item]}, self.defaults)
            except InvalidMeasurement:
                continue  # a plan entry the core refuses stays on the slow path
            keys = _DESCRIPTION[m.kind]
            out[m.id] = _Template(
                keys=keys, expected=tuple(item.get(k) for k in keys), channels=CHANNELS[m.kind],
                sigma_keys=SIGMA_KEYS[m.kind], magnitude_first=m.kind in _MAGNITUDE_FIRST,
                kind=m.kind, power=m.kind == "power", bus=m.bus, phase=m.phase,
                element=m.element, nodes=m.nodes,
                value_keys=CHANNELS[m.kind] + SIGMA_KEYS[m.kind], n_channels=len(CHANNELS[m.kind]),
                n_values=len(CHANNELS[m.kind]) + len(SIGMA_KEYS[m.kind]),
                describe=_getter(keys), numbers=_getter(CHANNELS[m.kind] + SIGMA_KEYS[m.kind]))
        return out

    def parse(self, body: Any) -> Sequence[Measurement]:
        """Validate a snapshot body; the same result and errors as ``parse_snapshot``.

        Returns:
            The measurements: a :class:`~grid.measurements.MeasurementBlock` on the hot
            path, else the list ``parse_snapshot`` gives (equal either way).

        Raises:
            InvalidMeasurement: with one line per problem.
        """
        try:
            return self._parse_fast(body)
        except _Fallback:
            return parse_snapshot(self.feeder, body, self.defaults, self.max_measurements)

    def layout_of(self, measurements: Sequence[Measurement]) -> MeasurementLayout:
        """The interned layout of parsed measurements (one object per distinct layout)."""
        key = tuple((m.id, m.kind, m.bus, m.phase, m.element, m.source, m.nodes)
                    for m in measurements)
        with self._lock:
            lay = self._layouts.get(key)
            if lay is not None:
                self._layouts.move_to_end(key)
                return lay
        lay = MeasurementLayout(measurements)
        with self._lock:
            lay = self._layouts.setdefault(key, lay)
            if len(self._layouts) > self._LAYOUTS_KEPT:
                self._layouts.popitem(last=False)
        return lay

    def _parse_fast(self, body: Any) -> Sequence[Measurement]:
        if type(body) is not dict:
            raise _Fallback
        items = body.get("measurements")
        if type(items) is not list or not items or len(items) > self.max_measurements:
            raise _Fallback
        try:
            ids = tuple(map(_ID, items))
            fast = self._by_ids.get(ids)
        except (KeyError, TypeError):  # an item without an id, not an object, a list as id
            return self._parse_each(items)
        if fast is None:
            return self._parse_first(items)
        try:
            same = list(map(call, fast.describe, items)) == fast.expected
            sources = tuple(map(_source, fast.power_items(items))) if fast.sources else ()
            numbers = list(chain.from_iterable(map(call, fast.numbers, items)))
        except (KeyError, TypeError):  # a field missing (e.g. a sigma)
            return self._parse_each(items)
        if not same:
            return self._parse_each(items)
        if sources != fast.sources:
            return self._parse_first(items)  # the same ids with other sources
        return self._block(fast, numbers, items)

    def _parse_first(self, items: list[Any]) -> Sequence[Measurement]:
        """Item by item: find the layout of template measurements the snapshot has."""
        templates = self._templates
        ids: list[str] = []
        sources: list[Any] = []
        numbers: list[Any] = []
        try:
            for item in items:
                mid = item["id"]
                t = templates[mid]
                if t.describe(item) != t.expected:
                    break
                numbers += t.numbers(item)
                ids.append(mid)
                if t.power:
                    sources.append(item.get("source", "pseudo"))
        except (KeyError, TypeError):  # unknown id, a field missing, or not an object
            pass
        if len(ids) < len(items):
            return self._parse_each(items)
        fast = self._fast_layout(tuple(ids), tuple(sources))
        if fast is None:
            return self._parse_each(items)  # a duplicate id or a bad source
        return self._block(fast, numbers, items)

    def _block(self, fast: _FastLayout, numbers: list[Any], items: list[Any]
               ) -> Sequence[Measurement]:
        """The snapshot as a block, if every number is valid; else item by item."""
        if not set(map(type, numbers)) <= _NUMBER_TYPES:
            return self._parse_each(items)  # a missing sigma (None) or a wrong type
        arr = np.array(numbers, dtype=float)
        if not (np.isfinite(arr).all() and (arr[fast.magnitudes] >= 0).all()
                and (arr[fast.sigma_index] > 0).all()):
            return self._parse_each(items)
        return MeasurementBlock(fast.layout, arr[fast.value_index], arr[fast.sigma_index])

    def _fast_layout(self, ids: tuple[str, ...], sources: tuple[Any, ...]) -> _FastLayout | None:
        """The layout of these template ids (None: duplicates or an unknown source)."""
        key = (ids, sources)
        with self._lock:
            if key in self._fast_layouts:
                self._fast_layouts.move_to_end(key)
                fast = self._fast_layouts[key]
                if fast is not None:
                    self._by_ids[ids] = fast
                return fast
        fast = self._build_fast_layout(ids, sources)
        with self._lock:
            self._fast_layouts[key] = fast
            if fast is not None:
                self._by_ids[ids] = fast
            if len(self._fast_layouts) > self._LAYOUTS_KEPT:
                old_ids, _ = self._fast_layouts.popitem(last=False)[0]
                if old_ids not in {k[0] for k in self._fast_layouts}:
                    self._by_ids.pop(old_ids, None)
        return fast

    def _build_fast_layout(self, ids: tuple[str, ...], sources: tuple[Any, ...]
                           ) -> _FastLayout | None:
        if len(set(ids)) != len(ids) or any(s not in SOURCES for s in sources):
            return None
        power_source = iter(sources)
        templates = [self._templates[mid] for mid in ids]
        measurements: list[Measurement] = []
        mags: list[int] = []
        sigs: list[int] = []
        vals: list[int] = []
        k = 0
        for mid, t in zip(ids, templates, strict=True):
            measurements.append(Measurement(mid, t.kind, t.bus, t.phase, t.element,
                                            next(power_source) if t.power else None, (), (),
                                            t.nodes))
            if t.magnitude_first:
                mags.append(k)
            vals.extend(range(k, k + t.n_channels))
            sigs.extend(range(k + t.n_channels, k + t.n_values))
            k += t.n_values
        powers = [i for i, t in enumerate(templates) if t.power]
        idx = [np.asarray(x, dtype=np.intp) for x in (mags, vals, sigs)]
        return _FastLayout(
            layout=self.layout_of(measurements), describe=tuple(t.describe for t in templates),
            expected=[t.expected for t in templates], numbers=tuple(t.numbers for t in templates),
            power_items=_items_at(powers), sources=sources, magnitudes=idx[0],
            value_index=idx[1], sigma_index=idx[2])

    def _parse_each(self, items: list[Any]) -> list[Measurement]:
        """Measurement by measurement: a template where it fits, else the core."""
        templates = self._templates
        out: list[Measurement] = []
        seen: set[str] = set()
        for item in items:
            if type(item) is not dict:
                raise _Fallback
            mid = item.get("id")
            t = templates.get(mid) if type(mid) is str else None
            m = _fast_one(item, mid, t) if t is not None else None
            if m is None:
                m = self._slow_one(item)
            if m.id in seen:
                raise _Fallback
            seen.add(m.id)
            out.append(m)
        return out

    def _slow_one(self, item: Mapping[str, Any]) -> Measurement:
        try:
            (m,) = parse_snapshot(self.feeder, {"measurements": [item]}, self.defaults)
        except InvalidMeasurement:
            raise _Fallback from None
        return m


def _fast_one(item: dict[str, Any], mid: str, t: _Template) -> Measurement | None:
    """The measurement if it is described as its template and every number is valid."""
    if tuple(map(item.get, t.keys)) != t.expected:
        return None
    vals: list[float] = []
    for c in t.channels:
        v = item.get(c)
        tv = type(v)
        if not (tv is float or tv is int) or not math.isfinite(v):  # type: ignore[arg-type]
            return None
        vals.append(float(v))  # type: ignore[arg-type]
    if t.magnitude_first and vals[0] < 0:
        return None
    sigmas: list[float] = []
    for c in t.sigma_keys:
        s = item.get(c)
        ts = type(s)
        if not (ts is float or ts is int) or not math.isfinite(s) or s <= 0:  # type: ignore
            return None
        sigmas.append(float(s))  # type: ignore[arg-type]
    source = None
    if t.kind == "power":
        source = item.get("source", "pseudo")
        if source != "pseudo" and source != "smart_meter":
            return None
    return Measurement(id=mid, kind=t.kind, bus=t.bus, phase=t.phase, element=t.element,
                       source=source, values=tuple(vals), sigmas=tuple(sigmas), nodes=t.nodes)


_ID = itemgetter("id")


def _source(item: dict[str, Any]) -> Any:
    return item.get("source", "pseudo")


def _items_at(positions: list[int]) -> Callable[[list[Any]], tuple[Any, ...]]:
    """``items -> tuple of items[i]`` for these positions (a tuple even for one)."""
    if not positions:
        return lambda items: ()
    get = itemgetter(*positions)
    return get if len(positions) > 1 else (lambda items: (get(items),))


def _getter(keys: tuple[str, ...]) -> Callable[[dict[str, Any]], tuple[Any, ...]]:
    """``item -> tuple of item[k]`` (a tuple even for one key)."""
    get = itemgetter(*keys)
    return get if len(keys) > 1 else (lambda item: (get(item),))
