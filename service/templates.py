"""The estimate route's fast path: a snapshot body read as a known one with new numbers.

A SCADA system posts the same snapshot again and again with only its numbers changed.
Once such a body has been read the ordinary way (orjson, the header check, the
:class:`~service.snapshot.SnapshotParser`) into a measurement block, its text is kept as
a template: the body's text between its JSON numbers. A later body is tried against the
templates first, in one compiled pass (:func:`_values_of`): the body must be the
template's text with a run of number characters in each gap, so that the template filled
with those runs gives the body back byte for byte, and each run is read as the double
orjson reads (where one IEEE operation gives it exactly; a run in any other form is read
by orjson, alone). The body is then the known one with other numbers: its measurements
are the known layout with these values, checked as the parser checks a block (finite,
magnitudes not negative, sigmas positive), and its header is the known one (``index``
checked to be an integer). Whatever else comes (a body no template gives back, a number
the checks refuse) is read the ordinary way, which gives every answer and every error.

What it saves: decoding the whole body into Python objects and walking its measurement
dicts. For the 21 kB IEEE 123 scenario-1 snapshot that is some 120 µs (orjson 52, the
parser 67) against some 50 µs here, measured on the bench machine;
``dsse bench --only http`` times both ways (``p2n2_request_ms``). The compiled pass
replaced splitting the body into its 1,537 runs (a bytes object each) and formatting the
template with the picked ones: 87 µs a body, and the server's P2N2 rate rose from 1,596
to 1,735 requests a second. Reading the numbers in the pass too, and comparing the text
with memcmp, took the rest of orjson's and NumPy's part out: in-process, 8 requests at a
time, a P2N2 request went from 248 to 205 µs.
"""

from __future__ import annotations

import bisect
import re
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from grid.measurements import CHANNELS, SIGMA_KEYS, Measurement, MeasurementBlock, MeasurementLayout

_NUMBER_CHARS = b"0123456789.eE+-"
_RUNS = bytes(c if c in _NUMBER_CHARS else 0x20 for c in range(256))  # the rest: spaces
_IS_NUMBER = np.array([c in _NUMBER_CHARS for c in range(256)])
_RUN = re.compile(b"[" + re.escape(_NUMBER_CHARS) + b"]+")  # a run of them
_QUOTE = re.compile(rb'"')
_MAGNITUDE_FIRST = frozenset({"voltage_phasor", "voltage_magnitude", "current_phasor"})


@dataclass(frozen=True, eq=False)
class _Template:
    """A body kept as text with ``%s`` for its numbers, and what each number is.

    Positions index the body's numbers in document order.
    """

    literal: np.ndarray  # the body's bytes without its numbers (uint8)
    bounds: np.ndarray  # where each stretch of ``literal`` between two numbers ends
    value_index: np.ndarray  # the block's values, in layout order
    sigma_index: np.ndarray  # its sigmas
    magnitude_index: np.ndarray  # numbers that must not be negative
    integer_index: np.ndarray  # numbers that must be integers (the header's index)
    layout: MeasurementLayout
    method: str | None  # the method the body names


class SnapshotTemplates:
    """The templates of one feeder's snapshot bodies (see the module docstring).

    Args:
        kept: templates kept (the oldest goes first).
    """

    _LEARN_EVERY_S = 0.1  # a client whose bodies never recur costs one template a 0.1 s

    def __init__(self, kept: int = 8) -> None:
        self.kept = kept
        self._order: list[_Template] = []
        self._last_miss_runs = -1
        self._last_learn_s = -1e9
        one = np.frombuffer(b"{", dtype=np.uint8)  # read-only, as a body's bytes are
        # loaded now, in both forms a read calls it (a compiled form a call's types ask for
        # and no warm-up made was compiled by the first request of a fresh install: 1.6 s)
        _values_of(one, one, np.array([0, 1]), _IS_NUMBER, np.zeros(0), 0, 0)
        _values_of(one, one, np.array([0, 1]), _IS_NUMBER, np.zeros(0))
        none = np.zeros(0, dtype=np.intp)
        _checked_block(np.zeros(0), none, none, none, none)

    def __len__(self) -> int:
        return len(self._order)

    def read(self, raw: bytes) -> tuple[str | None, MeasurementBlock] | None:
        """(the method the body names, its measurements) where a template gives it, else None.

        None as well for a body a template gives but whose numbers the checks refuse:
        the ordinary reading then says what is wrong.
        """
        if not self._order:
            return None
        text = np.frombuffer(raw, dtype=np.uint8)
        for tpl in self._order:
            arr = _read(raw, text, tpl)
            if arr is False:
                continue
            if arr is True:
                return None  # not a JSON number, or one beyond a double
            values, sigmas, ok = _checked_block(arr, tpl.value_index, tpl.sigma_index,
                                                tpl.magnitude_index, tpl.integer_index)
            if not ok:
                return None
            return tpl.method, MeasurementBlock(tpl.layout, values, sigmas)
        return None

    def learn(self, raw: bytes, body: Any, method: str | None,
              measurements: Sequence[Measurement]) -> None:
        """Keep ``raw`` as a template, read the ordinary way into ``measurements``.

        Only a body that recurs in shape (the same count of number runs as the last one
        no template gave) and whose measurements are a block is kept; and only where
        every number in it is a measurement's value or sigma, the header's ``index``, or
        in its ``truth``.
        """
        if not isinstance(measurements, MeasurementBlock) or b"\\" in raw:
            return  # an escaped quote would hide where strings end
        runs = raw.translate(_RUNS).split()
        now = time.monotonic()
        recurs, self._last_miss_runs = len(runs) == self._last_miss_runs, len(runs)
        if not recurs or now - self._last_learn_s < self._LEARN_EVERY_S:
            return
        self._last_learn_s = now
        tpl = _build(raw, body, method, measurements, len(runs))
        if tpl is None:
            return
        self._order.append(tpl)
        if len(self._order) > self.kept:
            self._order.pop(0)


def _leaves(node: Any, path: tuple[Any, ...]) -> Iterator[tuple[tuple[Any, ...], Any]]:
    """Every number of a decoded document with its path, in document order."""
    t = type(node)
    if t is dict:
        for k, v in node.items():
            yield from _leaves(v, (*path, k))
    elif t is list:
        for i, v in enumerate(node):
            yield from _leaves(v, (*path, i))
    elif t is int or t is float:
        yield path, node


def _build(raw: bytes, body: Any, method: str | None, block: MeasurementBlock,
           n_runs: int) -> _Template | None:
    """The template of ``raw`` (decoded ``body``, measurements ``block``), or None."""
    spans = [m.span() for m in _RUN.finditer(raw)]
    quotes = [m.start() for m in _QUOTE.finditer(raw)]
    numbers = [k for k, (a, _) in enumerate(spans) if bisect.bisect(quotes, a) % 2 == 0]
    leaves = list(_leaves(body, ()))
    if len(spans) != n_runs or len(numbers) != len(leaves) or not numbers:
        return None  # e.g. a run outside strings that is not a number (true, false)
    lay = block.layout
    value_at = [-1] * lay.n_values
    sigma_at = [-1] * lay.n_sigmas
    magnitudes: list[int] = []
    integers: list[int] = []
    for pos, ((a, b), (path, value)) in enumerate(zip((spans[k] for k in numbers), leaves,
                                                      strict=True)):
        try:
            same = orjson.loads(raw[a:b]) == value
        except orjson.JSONDecodeError:
            same = False
        if not same:
            return None
        if path == ("index",):
            integers.append(pos)
        elif path[0] == "truth":
            pass
        elif len(path) == 3 and path[0] == "measurements":
            i, key = path[1], path[2]
            kind = lay.kinds[i]
            if key in CHANNELS[kind]:
                c = CHANNELS[kind].index(key)
                value_at[lay.value_offsets[i] + c] = pos
                if c == 0 and kind in _MAGNITUDE_FIRST:
                    magnitudes.append(pos)
            elif key in SIGMA_KEYS[kind]:
                sigma_at[lay.sigma_offsets[i] + SIGMA_KEYS[kind].index(key)] = pos
            else:
                return None
        else:
            return None
    if -1 in value_at or -1 in sigma_at:
        return None
    arr = np.array([v for _, v in leaves], dtype=float)
    value_index, sigma_index = (np.asarray(x, dtype=np.intp) for x in (value_at, sigma_at))
    if not (np.array_equal(arr[value_index], block.values)
            and np.array_equal(arr[sigma_index], block.sigmas)):
        return None
    parts: list[bytes] = []
    end = 0
    for k in numbers:
        a, b = spans[k]
        parts.append(raw[end:a])
        end = b
    parts.append(raw[end:])
    bounds = np.cumsum([0] + [len(p) for p in parts], dtype=np.int64)
    return _Template(literal=np.frombuffer(b"".join(parts), dtype=np.uint8), bounds=bounds,
                     value_index=value_index, sigma_index=sigma_index,
                     magnitude_index=np.asarray(magnitudes, dtype=np.intp),
                     integer_index=np.asarray(integers, dtype=np.intp), layout=lay,
                     method=method)


@intrinsic
def _same(typingctx: Any, a: Any, a0: Any, b: Any, b0: Any, count: Any) -> Any:
    """``(a[a0:a0 + count] == b[b0:b0 + count]).all()`` for uint8 arrays, as memcmp.

    A body's text between its numbers is most of its 21 kB: compared a byte at a time
    that is some 8 µs of a read, with memcmp under 1.
    """
    sig = types.boolean(a, types.intp, b, types.intp, types.intp)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        x, x0, y, y0, n = args
        x_ary = context.make_array(signature.args[0])(context, builder, x)
        y_ary = context.make_array(signature.args[2])(context, builder, y)
        i8p = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.IntType(32), [i8p, i8p, cgutils.intp_t])
        memcmp = cgutils.get_or_insert_function(builder.module, fnty, "memcmp")
        px = builder.bitcast(builder.gep(x_ary.data, [x0]), i8p)
        py = builder.bitcast(builder.gep(y_ary.data, [y0]), i8p)
        r = builder.call(memcmp, [px, py, n])
        return builder.icmp_signed("==", r, ir.Constant(ir.IntType(32), 0))

    return sig, codegen


_POW10 = np.array([10.0 ** k for k in range(23)])  # exact doubles
_EXACT_MAX = 2 ** 53  # a significand up to this is an exact double


@njit(cache=True, nogil=True)
def _values_of(text: np.ndarray, literal: np.ndarray, bounds: np.ndarray,
               is_number: np.ndarray, values: np.ndarray, k0: int = 0, p0: int = 0
               ) -> tuple[int, int, int, int]:
    """A template's numbers in a body, read into ``values`` (float64), as orjson reads them.

    ``text`` (the body's bytes) must be the template's ``literal`` stretches, each
    between two numbers followed by one run of number characters (a stretch neither
    begins nor ends with one, so each run is a whole one, as the body it was learnt
    from had them): the check that the template filled with the body's runs gives the
    body back byte for byte. Each run is read as a JSON number where one IEEE operation
    gives the double exactly rounded: a significand of at most 2**53 and a decimal
    exponent within 22 (Clinger's fast path), the doubles orjson gives.

    Returns ``(status, k, start, end)``: status 0 once every number is read, -1 where
    the body is something else, 1 at a run in any other form (more digits, a negative
    zero, no JSON number at all), number ``k`` at ``text[start:end]``, for orjson. The
    pass starts at the text before number ``k0``, at ``p0`` (:func:`_read` goes on so
    after such a run).
    """
    n = text.shape[0]
    p = p0
    last = bounds.shape[0] - 2
    for k in range(k0, last + 1):
        a = bounds[k]
        b = bounds[k + 1]
        if p + (b - a) > n or not _same(text, p, literal, a, b - a):
            return -1, k, p, p
        p += b - a
        if k == last:
            break
        start = p
        while p < n and is_number[text[p]]:
            p += 1
        if p == start:
            return -1, k, p, p
        # -?(0|[1-9][0-9]*)(.[0-9]+)?([eE][+-]?[0-9]+)?
        i = start
        negative = text[i] == 45
        if negative:
            i += 1
        if i == p or not 48 <= text[i] <= 57 or (text[i] == 48 and i + 1 < p
                                                   and 48 <= text[i + 1] <= 57):
            return 1, k, start, p
        w = np.uint64(0)
        digits = 0
        while i < p and 48 <= text[i] <= 57:
            if w or text[i] != 48:
                digits += 1
            w = w * np.uint64(10) + np.uint64(text[i] - 48)
            i += 1
        q = 0
        if i < p and text[i] == 46:
            i += 1
            if i == p or not 48 <= text[i] <= 57:
                return 1, k, start, p
            while i < p and 48 <= text[i] <= 57:
                if w or text[i] != 48:
                    digits += 1
                w = w * np.uint64(10) + np.uint64(text[i] - 48)
                q -= 1
                i += 1
        if i < p and (text[i] == 101 or text[i] == 69):
            i += 1
            sign = 1
            if i < p and (text[i] == 43 or text[i] == 45):
                sign = -1 if text[i] == 45 else 1
                i += 1
            if i == p:
                return 1, k, start, p
            e = 0
            while i < p and 48 <= text[i] <= 57:
                if e < 10_000:
                    e = e * 10 + (text[i] - 48)
                i += 1
            q += sign * e
        if i != p or digits > 19 or w > np.uint64(_EXACT_MAX) or q < -22 or q > 22:
            return 1, k, start, p
        if w == 0 and negative:
            return 1, k, start, p
        v = float(w) / _POW10[-q] if q < 0 else float(w) * _POW10[q]
        values[k] = -v if negative else v
    if p != n:
        return -1, last, p, p
    return 0, last, p, p


def _read(raw: bytes, text: np.ndarray, tpl: _Template) -> np.ndarray | bool:
    """The body's numbers where it is ``tpl``'s text with other numbers (else False).

    :func:`_values_of` reads them; a run it does not read exactly is read by orjson
    alone, and the pass goes on after it. True where such a run is no JSON number a
    double holds: the body is the template's, but the ordinary reading must say what is
    wrong.
    """
    numbers = np.empty(tpl.bounds.size - 2, dtype=float)
    status, k, start, end = _values_of(text, tpl.literal, tpl.bounds, _IS_NUMBER, numbers)
    while status == 1:
        try:
            numbers[k] = float(orjson.loads(raw[start:end]))
        except (orjson.JSONDecodeError, OverflowError, TypeError):
            return True
        status, k, start, end = _values_of(text, tpl.literal, tpl.bounds, _IS_NUMBER,
                                           numbers, k + 1, end)
    return numbers if status == 0 else False


@njit(cache=True, nogil=True)
def _checked_block(numbers: np.ndarray, value_index: np.ndarray, sigma_index: np.ndarray,
                   magnitude_index: np.ndarray, integer_index: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, bool]:
    """A block's values and sigmas from a body's numbers, and whether they pass the checks.

    The parser's checks of a block: every number finite, magnitudes not negative, sigmas
    positive, the header's index an integer. One call for a dozen NumPy ones.
    """
    ok = True
    for k in range(numbers.shape[0]):
        ok &= np.isfinite(numbers[k])
    for k in magnitude_index:
        ok &= numbers[k] >= 0.0
    for k in integer_index:
        ok &= numbers[k] == np.floor(numbers[k])
    values = np.empty(value_index.shape[0])
    for j in range(value_index.shape[0]):
        values[j] = numbers[value_index[j]]
    sigmas = np.empty(sigma_index.shape[0])
    for j in range(sigma_index.shape[0]):
        sigmas[j] = numbers[sigma_index[j]]
        ok &= sigmas[j] > 0.0
    return values, sigmas, ok
