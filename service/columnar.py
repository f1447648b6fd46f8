"""The columnar batch: many snapshots of one measurement layout as a matrix of values.

A SCADA system sends the same measurements every time; only the numbers change. The
columnar form says the measurements once and the numbers as rows::

    {"layout": [{"id", "type", "bus" | "load", "phase", "element", "source",
                 sigma keys (optional, then fixed for every row)}, ...],
     "values": [[every channel value of snapshot 0, in layout order], ...],
     "sigmas": [[the sigma of every channel value of snapshot 0], ...],   (optional)
     "method": "auto" | "p2n2" | "wls"}                                  (optional)

A row holds each measurement's channels (:data:`grid.measurements.CHANNELS`: ``vm_pu,
va_deg`` for a voltage phasor, ``p_kw, q_kvar`` for a power, none for a zero injection)
one after the other. Sigmas come from ``sigmas`` (same shape as ``values``), else from the
layout's sigma keys, else as a snapshot without them would get them (the model's
scenario); a zero injection's ``sigma_i_pu`` only from the layout. Row ``k`` is answered
exactly as the snapshot with the layout's descriptions and row ``k``'s numbers would be.

The layout is checked once, by :func:`grid.measurements.parse_snapshot` on a snapshot of
the descriptions with placeholder numbers (so its errors name the measurement); the
numbers are checked as matrices (shape, types, finite, magnitudes not negative, sigmas
positive), naming row and measurement. The answer is columnar too::

    {"feeder", "nodes": [{"bus", "phase"}, ...],
     "method_used": [...], "observable": [...], "reason": [...],
     "vm_pu": [[every node of snapshot 0], ...], "va_deg": [[...], ...],
     "sigma_vm_pu": [[...] | null, ...], "sigma_va_deg": [[...] | null, ...],
     "wls": [{...} | null, ...], "model": [{...} | null, ...],
     "imputed": [[...], ...], "ignored": [[...], ...], "warnings": [[...], ...], "elapsed_ms"}
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import chain
from typing import Any

import numpy as np
import orjson
import simdjson

from grid.errors import InvalidMeasurement
from grid.estimate import Estimate, round_significant
from grid.feeder import Feeder
from grid.measurements import (
    CHANNELS,
    SIGMA_KEYS,
    Measurement,
    MeasurementBlock,
    MeasurementLayout,
    default_sigma_rules,
    parse_snapshot,
)
from grid.util import OwnerCache
from service.errors import ApiError
from service.policy import METHODS
from service.snapshot import SnapshotParser

KEYS = ("layout", "values", "sigmas", "method")
_MAGNITUDE_FIRST = ("voltage_phasor", "voltage_magnitude", "current_phasor")
_NUMBER_TYPES = frozenset({float, int})
_PROBLEMS_SHOWN = 20


def decode_columnar(raw: bytes) -> dict[str, Any] | None:
    """A columnar batch body with its rows of numbers decoded straight into matrices.

    simdjson parses the body and hands each row of ``values`` (and ``sigmas``) over as
    float64 numbers, without a Python float per number: for 1,000 snapshots that takes a
    third of the time of decoding with orjson and converting the lists with NumPy, and
    gives the same numbers. Only a plain columnar body takes this way: an object with a
    ``layout``, no key twice, no escape in any string, and rows of numbers (lists of equal
    length holding numbers only). For anything else (text that is not JSON, another
    shape, a string, boolean or null among the numbers, a number beyond a double) the
    answer is None, and the caller decodes the body as any other, so that every problem
    is found and named as before.

    Returns:
        The body, ``values`` and ``sigmas`` as (rows, columns) float arrays; or None.
    """
    # a list of snapshot objects (or anything not columnar) is not parsed twice
    if b'"snapshots"' in raw[:4096] or b'"layout"' not in raw:
        return None
    if b"\\" in raw:  # an escape: then the text of a string may differ from its value
        return None
    parser = simdjson.Parser()
    try:
        doc = parser.parse(raw)
        if not isinstance(doc, simdjson.Object) or "layout" not in doc:
            return None
        keys = list(doc.keys())
        if len(set(keys)) != len(keys):
            return None
        out: dict[str, Any] = {}
        for key in keys:
            item = doc[key]
            if key in ("values", "sigmas"):
                rows = _number_rows(item) if isinstance(item, simdjson.Array) else None
                if rows is None:
                    return None
                out[key] = rows
            elif isinstance(item, simdjson.Object):
                out[key] = item.as_dict()
            elif isinstance(item, simdjson.Array):
                out[key] = item.as_list()
            else:
                out[key] = item
    except (ValueError, TypeError, RuntimeError, KeyError):  # simdjson's own refusals
        return None
    # A row's numbers would hide an array of one number nested in it: every "[" of the
    # text must open the rows, a row, or be one of the other keys' own (strings included).
    rest = orjson.dumps({k: v for k, v in out.items() if k not in ("values", "sigmas")})
    opened = sum(1 + len(out[k]) for k in ("values", "sigmas") if k in out)
    return out if raw.count(b"[") == opened + rest.count(b"[") else None


def _number_rows(rows: Any) -> np.ndarray | None:
    """A simdjson array of rows as a float matrix, or None unless rows of numbers only."""
    n = len(rows)
    if not n:
        return None
    width = -1
    out: np.ndarray | None = None
    for r, row in enumerate(rows):
        if not isinstance(row, simdjson.Array):
            return None
        # a row's buffer holds its numbers and those of arrays nested in it
        numbers = np.frombuffer(row.as_buffer(of_type="d"), dtype=np.float64)
        if out is None:
            width = len(row)
            out = np.empty((n, width))
        if len(row) != width or numbers.size != width:
            return None
        out[r] = numbers
    return out


def is_columnar(body: Any) -> bool:
    """Whether a batch body is the columnar form (it has a ``layout``)."""
    return isinstance(body, dict) and "layout" in body


@dataclass
class ColumnarBatch:
    """A checked columnar batch.

    Attributes:
        layout: the measurements' layout (interned by the feeder's parser).
        values: (snapshots, ``layout.n_values``) channel values.
        sigmas: (snapshots, ``layout.n_sigmas``) resolved sigmas.
        method: the method the body names, or None.
    """

    layout: MeasurementLayout
    values: np.ndarray
    sigmas: np.ndarray
    method: str | None

    def blocks(self) -> list[MeasurementBlock]:
        """Each snapshot as a measurement block (rows of the matrices, not copies)."""
        return [MeasurementBlock(self.layout, v, s)
                for v, s in zip(self.values, self.sigmas, strict=True)]


def parse_columnar(parser: SnapshotParser, body: dict[str, Any], max_batch: int
                   ) -> ColumnarBatch:
    """Check a columnar batch body and resolve it against the parser's feeder.

    Args:
        parser: the feeder's snapshot parser (its feeder, default sigmas and limits).
        body: the decoded body.
        max_batch: most rows accepted.

    Raises:
        ApiError: 422 for a malformed body or too many rows.
        InvalidMeasurement: the layout, values or sigmas cannot be used (every problem
            named, at most 20 of the numbers).
    """
    problems = [f"unknown field {k!r}; a columnar batch has {', '.join(KEYS)}"
                for k in sorted(body) if k not in KEYS]
    layout_in, values, sigmas = body.get("layout"), body.get("values"), body.get("sigmas")
    if type(layout_in) is not list or not layout_in:
        problems.append("'layout' must be a non-empty list of measurement descriptions")
    if not _is_rows(values) or not len(values):
        problems.append("'values' must be a non-empty list of rows, one per snapshot")
    if sigmas is not None and not _is_rows(sigmas):
        problems.append("'sigmas' must be a list of rows like 'values'")
    method = body.get("method")
    if method is not None and method not in METHODS:
        problems.append(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if problems:
        raise ApiError(422, "invalid_request", problems[0], problems)
    if len(values) > max_batch:
        raise ApiError(422, "too_many_snapshots", f"{len(values)} snapshots; the limit is "
                       f"{max_batch}", [f"send at most {max_batch} per batch"])
    if sigmas is not None and len(sigmas) != len(values):
        raise InvalidMeasurement([f"'sigmas' has {len(sigmas)} rows but 'values' has "
                                  f"{len(values)}"])
    measurements, given = _parse_layout(parser, layout_in, sigmas is not None)
    layout = parser.layout_of(measurements)
    labels = layout.channel_labels()
    vals = _matrix(values, "values", labels)
    mags = [layout.value_offsets[k] for k, kind in enumerate(layout.kinds)
            if kind in _MAGNITUDE_FIRST]
    _refuse(vals[:, mags] < 0, "values", [labels[c] for c in mags],
            "magnitude {c!r} must not be negative")
    sig_rows = None
    if sigmas is not None:
        sig_rows = _matrix(sigmas, "sigmas", labels)
        _refuse(sig_rows <= 0, "sigmas", labels, "the sigma of {c!r} must be positive")
    return ColumnarBatch(layout, vals, _resolve_sigmas(parser, measurements, given, vals,
                                                       sig_rows), method)


_Parsed = tuple[list[Measurement], list[tuple[bool, ...]]]
_parsed_layouts = OwnerCache(16)  # per parser: the latest layout texts' parses


def _parse_layout(parser: SnapshotParser, layout_in: list[Any], sigma_rows: bool) -> _Parsed:
    """The layout's measurements, and which sigma keys each description gives.

    A layout is parsed once: the answer is kept per parser and layout text (a SCADA
    system sends the same one every time).

    Raises:
        InvalidMeasurement: naming each description that cannot be used.
    """
    try:
        key = (orjson.dumps(layout_in), sigma_rows)
    except TypeError:  # not JSON-like (cannot come from a decoded body): not kept
        return _parse_layout_now(parser, layout_in, sigma_rows)
    return _parsed_layouts.get(parser, key,
                               lambda: _parse_layout_now(parser, layout_in, sigma_rows))


def _parse_layout_now(parser: SnapshotParser, layout_in: list[Any], sigma_rows: bool
                      ) -> _Parsed:
    problems: list[str] = []
    synthetic: list[Any] = []
    for k, d in enumerate(layout_in):
        if type(d) is not dict:
            synthetic.append(d)  # parse_snapshot says what is wrong with it
            continue
        kind = d.get("type")
        channels = CHANNELS.get(kind, ()) if isinstance(kind, str) else ()
        where = f"measurement {d['id']!r}" if isinstance(d.get("id"), str) else f"layout[{k}]"
        inside = [c for c in channels if c in d]
        if inside:
            problems.append(f"{where}: {', '.join(map(repr, inside))} belong in 'values', "
                            "not in the layout")
        if sigma_rows and channels:
            both = [s for s in SIGMA_KEYS[kind] if d.get(s) is not None]
            if both:
                problems.append(f"{where}: {', '.join(map(repr, both))} given both in the "
                                "layout and in 'sigmas'")
        synthetic.append({**d, **dict.fromkeys(channels, 1.0)})
    try:
        measurements = parse_snapshot(parser.feeder, {"measurements": synthetic},
                                      parser.defaults, parser.max_measurements)
    except InvalidMeasurement as exc:
        problems += [p.replace("measurements[", "layout[", 1) for p in exc.problems]
        measurements = []
    if problems:
        raise InvalidMeasurement(problems)
    given = [tuple(layout_in[k].get(s) is not None for s in SIGMA_KEYS[m.kind])
             for k, m in enumerate(measurements)]
    return measurements, given


def _is_rows(rows: Any) -> bool:
    """Whether ``rows`` is a list (of rows, checked later) or an already decoded matrix."""
    return type(rows) is list or (isinstance(rows, np.ndarray) and rows.ndim == 2)


def _matrix(rows: list[Any] | np.ndarray, name: str, labels: Sequence[tuple[str, str]]
            ) -> np.ndarray:
    """Rows of finite numbers, one per label, as a float matrix.

    NumPy builds the matrix from the decoded rows; only numbers (or booleans) make it an
    integer or float matrix, and a boolean becomes 0 or 1 there, so only the values equal
    to 0 or 1 have their type looked at. Anything else goes value by value, to say which.
    Rows decoded as a matrix already (:func:`decode_columnar`) only have their width and
    numbers checked.

    Raises:
        InvalidMeasurement: a row of the wrong length, a value that is not a number, or a
            non-finite one.
    """
    width = len(labels)
    decoded = isinstance(rows, np.ndarray)
    if decoded:
        bad = list(range(len(rows))) if rows.shape[1] != width else []
    else:
        bad = [r for r, row in enumerate(rows) if type(row) is not list or len(row) != width]
    if bad:
        raise InvalidMeasurement(_capped([
            f"{name}[{r}] must be a list of {width} numbers (the layout's channels in "
            f"order), got {_shape(rows[r])}" for r in bad]))
    if decoded:
        out = rows.astype(float, copy=False)  # type: ignore[union-attr]
        _refuse(~np.isfinite(out), name, labels, "{c!r} must be a finite number")
        return out
    try:
        out = np.array(rows)
    except (ValueError, TypeError, OverflowError):
        out = None
    if out is not None and out.dtype.kind in "fiu" and out.shape == (len(rows), width):
        out = out.astype(float, copy=False)
        suspects = np.flatnonzero((out == 0) | (out == 1)).tolist()
        if not any(type(rows[i // width][i % width]) is bool for i in suspects):
            _refuse(~np.isfinite(out), name, labels, "{c!r} must be a finite number")
            return out
    if not set(map(type, chain.from_iterable(rows))) <= _NUMBER_TYPES:
        wrong = [(r, c, v) for r, row in enumerate(rows) for c, v in enumerate(row)
                 if type(v) not in _NUMBER_TYPES]
        raise InvalidMeasurement(_capped([
            f"{name}[{r}]: measurement {labels[c][0]!r}: {labels[c][1]!r} must be a finite "
            f"number, got {v!r}" for r, c, v in wrong]))
    try:
        out = np.array(rows, dtype=float).reshape(len(rows), width)
    except OverflowError:  # an integer beyond any float
        out = np.array([[float(v) if abs(v) < 1e308 else np.inf for v in row] for row in rows])
    _refuse(~np.isfinite(out), name, labels, "{c!r} must be a finite number")
    return out


def _refuse(bad: np.ndarray, name: str, labels: Sequence[tuple[str, str]], what: str) -> None:
    """Raise naming every (row, column) where ``bad`` holds (at most 20 of them)."""
    if not bad.any():
        return
    rows, cols = np.nonzero(bad)
    raise InvalidMeasurement(_capped([
        f"{name}[{r}]: measurement {labels[c][0]!r}: " + what.format(c=labels[c][1])
        for r, c in zip(rows.tolist(), cols.tolist(), strict=True)]))


def _capped(problems: list[str]) -> list[str]:
    if len(problems) <= _PROBLEMS_SHOWN:
        return problems
    return [*problems[:_PROBLEMS_SHOWN], f"... and {len(problems) - _PROBLEMS_SHOWN} more"]


def _shape(row: Any) -> str:
    return f"{len(row)} values" if isinstance(row, list | np.ndarray) else type(row).__name__


def _resolve_sigmas(parser: SnapshotParser, measurements: list[Measurement],
                    given: list[tuple[bool, ...]], vals: np.ndarray,
                    sig_rows: np.ndarray | None) -> np.ndarray:
    """Every snapshot's sigmas, as ``parse_snapshot`` would resolve them row by row.

    A sigma is the layout's where it gives one (a zero injection's: the layout's or its
    default), else the row's from ``sigmas``, else its default rule applied to the row's
    value: ``max(|value| * scale, floor)`` (:func:`grid.measurements.default_sigma_rules`).
    """
    plan_by_id = parser.defaults.by_id()
    scenario = parser.defaults.scenario
    n = len(vals)
    columns: list[np.ndarray] = []
    v0 = 0
    for m, has in zip(measurements, given, strict=True):
        rules = default_sigma_rules(m.kind, plan_by_id.get(m.id), scenario)
        for i, (scale, floor) in enumerate(rules):
            c = v0 + i
            if has[i] or m.kind == "zero_injection":
                columns.append(np.full(n, m.sigmas[i]))
            elif sig_rows is not None:
                columns.append(sig_rows[:, c])
            elif scale:
                columns.append(np.maximum(np.abs(vals[:, c]) * scale, floor))
            else:
                columns.append(np.full(n, floor))
        v0 += len(CHANNELS[m.kind])
    if not columns:
        return np.zeros((n, 0))
    return np.stack(columns, axis=1)


def columnar_answer(feeder: Feeder, estimates: Sequence[Estimate], elapsed_ms: float) -> bytes:
    """The columnar answer (see the module docstring) as JSON bytes.

    Each row holds what the single estimate's JSON holds, the numbers rounded the same
    way (:func:`grid.estimate.round_significant`, all rows at once).
    """
    vm = np.stack([e.vm_pu for e in estimates])
    va = np.stack([e.va_deg for e in estimates])
    doc: dict[str, Any] = {
        "feeder": feeder.name,
        "nodes": [{"bus": b, "phase": p}
                  for b, p in zip(feeder.node_bus, feeder.node_phase, strict=True)],
        "method_used": [e.method for e in estimates],
        "observable": [e.observable for e in estimates],
        "reason": [e.reason for e in estimates],
        "vm_pu": round_significant(vm),
        "va_deg": round_significant(va),
        "sigma_vm_pu": _rows([e.sigma_vm_pu for e in estimates]),
        "sigma_va_deg": _rows([e.sigma_va_deg for e in estimates]),
        "wls": [e.wls.to_json() if e.wls else None for e in estimates],
        "model": [e.model for e in estimates],
        "imputed": [list(e.imputed) for e in estimates],
        "ignored": [list(e.ignored) for e in estimates],
        "warnings": [list(e.warnings) for e in estimates],
        "elapsed_ms": round(elapsed_ms, 4),
    }
    # orjson writes arrays natively and NaN (a non-finite number) as null
    return orjson.dumps(doc, option=orjson.OPT_SERIALIZE_NUMPY)


def _rows(arrays: list[np.ndarray | None]) -> list[np.ndarray | None]:
    """Rounded rows where an estimate has them (rounded together), None elsewhere."""
    have = [k for k, a in enumerate(arrays) if a is not None]
    out: list[np.ndarray | None] = [None] * len(arrays)
    if have:
        rounded = round_significant(np.stack([arrays[k] for k in have]))  # type: ignore
        for k, row in zip(have, rounded, strict=True):
            out[k] = row
    return out
